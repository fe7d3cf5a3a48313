"""Screenshots of the viewer (the README's ``assets/``) and an animated sweep of the latent strip, made in
headless Chromium.

``python -m corepp_viewer.screenshot [--data DIR] [--tabs all] [--out-dir assets] [--gif assets/latent_sweep.gif]``
serves the viewer in-process (without the background evaluation), opens it in Debian's Chromium through
playwright, waits for the first frame's completions, and writes one PNG per tab (``tab_<name>.png``: each tab
clicked and waited for: the Latent tab's seven detailed stops, the Regions chart) and, with ``--gif``, a GIF of the
latent slider swept from t = 0 to 1 and back. ``--tab T --out FILE`` writes one tab's screenshot. The browser
tests take their tab screenshots with :func:`capture_tabs` too. Needs ``playwright`` (Python) and
``/usr/lib/chromium/chromium``.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from PIL import Image

from corepp_viewer.app import ViewerApp
from corepp_viewer.config import ViewerConfig
from corepp_viewer.interpolation import N_STOPS
from corepp_viewer.tabs import TAB_NAMES

CHROMIUM = "/usr/lib/chromium/chromium"
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader")
PANEL_PX = 420  # the control panel floats over the window's right edge; the GIF keeps the 3D view left of it
GIF_WIDTH_PX = 720
GIF_FRAME_MS = 110


def _wait(cond: Any, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while not cond() and time.monotonic() < deadline:
        time.sleep(0.05)
    return bool(cond())


def _close_notifications(page: Any) -> None:
    for close in page.locator(".mantine-Notification-closeButton").all():
        try:
            close.click(timeout=2_000)
        except Exception:  # noqa: BLE001 - a toast that went away by itself
            pass


def show_tab(page: Any, session: Any, tab: str, *, timeout_s: float = 600.0) -> None:
    """Click tab ``tab`` in ``page`` and wait until ``session`` shows it (the Latent tab: its seven stops; the
    Regions tab: its chart)."""
    page.get_by_role("button", name=tab, exact=True).click()
    _wait(lambda: session.front == tab, timeout_s)
    session.wait_idle(timeout_s)
    if tab == "Latent":
        _wait(lambda: len(session.latent.strip.stops) == N_STOPS, timeout_s)
        session.latent.wait_detail(timeout_s)  # the detailed stops, not the light ones drawn first
        session.wait_idle(timeout_s)
    if tab == "Regions":
        page.wait_for_selector(".js-plotly-plot", timeout=timeout_s * 1000)


def capture_tabs(page: Any, session: Any, out_dir: Path, tabs: Sequence[str] = TAB_NAMES, *,
                 settle_s: float = 2.0) -> list[Path]:
    """One PNG per tab of ``tabs`` (``tab_<name>.png`` in ``out_dir``), each shown and waited for first."""
    out_dir.mkdir(parents=True, exist_ok=True)
    paths = []
    for tab in tabs:
        show_tab(page, session, tab)
        _close_notifications(page)
        time.sleep(settle_s)  # let the renderer settle (the camera moves to the tab's view)
        path = out_dir / f"tab_{tab.lower()}.png"
        page.screenshot(path=str(path), type="png")
        paths.append(path)
    return paths


def capture_latent_sweep(page: Any, session: Any, out: Path, *, steps: int = 21, settle_s: float = 0.6) -> Path:
    """A GIF of the Latent tab's 3D view while its slider goes from t = 0 to 1 in ``steps`` and back (the slider
    is set as a drag does; each frame is taken once the new shape is drawn)."""
    show_tab(page, session, "Latent")
    _close_notifications(page)
    lat = session.latent
    views: list[np.ndarray] = []
    for t in np.linspace(0.0, 1.0, steps):
        lat.t_slider.value = round(float(t), 2)
        _wait(lambda t=t: lat.shape.latent_t is not None and abs(lat.shape.latent_t - round(float(t), 2)) < 1e-9, 60)
        session.wait_idle(60)
        time.sleep(settle_s)
        bgr = cv2.imdecode(np.frombuffer(page.screenshot(type="png"), np.uint8), cv2.IMREAD_COLOR)
        if bgr is None:  # pragma: no cover - Chromium always returns a PNG
            raise RuntimeError("the browser's screenshot is not a PNG")
        rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        views.append(rgb[:, : max(1, rgb.shape[1] - PANEL_PX)])
    # Cropped to what any frame shows (the shapes and labels), with a margin: the 3D view is mostly white.
    ink = np.any(np.stack([v.min(axis=2) < 235 for v in views]), axis=0)
    ink[-80:, :80] = False  # the axes gizmo in the corner
    ys, xs = np.nonzero(ink)
    y0, y1 = max(0, int(ys.min()) - 24), min(ink.shape[0], int(ys.max()) + 24)
    x0, x1 = max(0, int(xs.min()) - 24), min(ink.shape[1], int(xs.max()) + 24)
    frames: list[Image.Image] = []
    for view in views:
        crop = view[y0:y1, x0:x1]
        size = (GIF_WIDTH_PX, round(crop.shape[0] * GIF_WIDTH_PX / crop.shape[1]))
        small = cv2.resize(crop, size, interpolation=cv2.INTER_AREA)
        frames.append(Image.fromarray(small).quantize(colors=96, method=Image.Quantize.MEDIANCUT))
    loop = frames + frames[-2:0:-1]  # there and back
    out.parent.mkdir(parents=True, exist_ok=True)
    loop[0].save(out, save_all=True, append_images=loop[1:], duration=GIF_FRAME_MS, loop=0, optimize=True)
    return out


def save_screenshots(out_dir: Path | None, *, data: Path | None = None, tabs: Sequence[str] = TAB_NAMES,
                     single: tuple[str, Path] | None = None, gif: Path | None = None, width_px: int = 1400,
                     height_px: int = 860, timeout_s: float = 600.0) -> list[Path]:
    """Serve the viewer on ``data`` (None = the demo), wait for the first frame, and write the tabs'
    screenshots into ``out_dir`` (and ``single``: one tab into one file; ``gif``: the latent sweep)."""
    # playwright is an optional extra (the test extra installs it): imported only when a screenshot is made.
    from playwright.sync_api import sync_playwright

    app = ViewerApp(ViewerConfig(data=data, port=0, evaluate=False)).start()
    written: list[Path] = []
    try:
        if not app.wait_ready(timeout_s):
            error = app.state.error if app.state is not None else "not started"
            raise RuntimeError(f"the viewer's data did not load: {error}")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))
            page = browser.new_page(viewport={"width": width_px, "height": height_px})
            page.set_default_timeout(timeout_s * 1000)
            page.goto(app.url)
            page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=60_000)
            _wait(lambda: bool(app.sessions), 30)
            session = next(iter(app.sessions.values()))
            session.wait_idle(timeout_s)
            if out_dir is not None:
                written += capture_tabs(page, session, out_dir, tabs)
            if single is not None:
                tab, path = single
                show_tab(page, session, tab)
                _close_notifications(page)
                time.sleep(2.0)
                path.parent.mkdir(parents=True, exist_ok=True)
                page.screenshot(path=str(path), type="png")
                written.append(path)
            if gif is not None:
                written.append(capture_latent_sweep(page, session, gif))
            browser.close()
    finally:
        app.stop()
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m corepp_viewer.screenshot", description=__doc__)
    p.add_argument("--data", type=Path, default=None, help="dataset root (default: the built-in demo)")
    p.add_argument("--tabs", default=None, help="comma-separated tabs, or 'all', written into --out-dir")
    p.add_argument("--out-dir", type=Path, default=Path("assets"))
    p.add_argument("--tab", default=None, help="one tab (e.g. Latent) written to --out")
    p.add_argument("--out", type=Path, default=None, help="the file of --tab")
    p.add_argument("--gif", type=Path, default=None, help="also write the latent sweep GIF here")
    a = p.parse_args(sys.argv[1:] if argv is None else argv)
    tabs: Sequence[str] = ()
    if a.tabs:
        tabs = TAB_NAMES if a.tabs == "all" else tuple(t.strip() for t in a.tabs.split(","))
        unknown = [t for t in tabs if t not in TAB_NAMES]
        if unknown:
            p.error(f"--tabs: no tab {', '.join(unknown)}; tabs: {', '.join(TAB_NAMES)}")
    if (a.tab is None) != (a.out is None):
        p.error("--tab and --out go together")
    if a.tab is not None and a.tab not in TAB_NAMES:
        p.error(f"--tab: no tab {a.tab}; tabs: {', '.join(TAB_NAMES)}")
    if not tabs and a.tab is None and a.gif is None:
        tabs = TAB_NAMES
    for path in save_screenshots(a.out_dir if tabs else None, data=a.data, tabs=tabs,
                                 single=(a.tab, a.out) if a.tab else None, gif=a.gif):
        print(path)
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
