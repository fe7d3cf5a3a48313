"""Save a screenshot of the viewer (the README's ``assets/viewer.png``, ``assets/latent_strip.png``) with
headless Chromium.

``python -m corepp_viewer.screenshot [--data DIR] [--tab Latent] [--out assets/viewer.png]`` serves the
viewer in-process (without the background evaluation), opens it in Debian's Chromium through playwright,
waits for the first frame's completions (and, with ``--tab``, clicks that tab and waits for it: the Latent
tab's seven stops), and writes a PNG. Needs ``playwright`` (Python) and ``/usr/lib/chromium/chromium``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

from corepp_viewer.app import ViewerApp
from corepp_viewer.config import ViewerConfig

CHROMIUM = "/usr/lib/chromium/chromium"
CHROMIUM_ARGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync",
                 "--use-gl=angle", "--use-angle=swiftshader", "--enable-unsafe-swiftshader")


def save_screenshot(out: Path, *, data: Path | None = None, tab: str | None = None, width_px: int = 1280,
                    height_px: int = 760, timeout_s: float = 600.0) -> Path:
    """Serve the viewer on ``data`` (None = the demo), wait for the first frame (and tab ``tab``), and write
    ``out`` (PNG)."""
    # playwright is an optional extra (the test extra installs it): imported only when a screenshot is made.
    from playwright.sync_api import sync_playwright

    app = ViewerApp(ViewerConfig(data=data, port=0, evaluate=False)).start()
    try:
        if not app.wait_ready(timeout_s):
            error = app.state.error if app.state is not None else "not started"
            raise RuntimeError(f"the viewer's data did not load: {error}")
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, args=list(CHROMIUM_ARGS))
            page = browser.new_page(viewport={"width": width_px, "height": height_px})
            page.goto(app.url)
            page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=60_000)
            deadline = time.monotonic() + 30
            while not app.sessions and time.monotonic() < deadline:
                time.sleep(0.05)
            session = next(iter(app.sessions.values()))
            session.wait_idle(timeout_s)
            if tab is not None:
                page.get_by_role("button", name=tab, exact=True).click()
                deadline = time.monotonic() + timeout_s
                while session.front != tab and time.monotonic() < deadline:
                    time.sleep(0.05)
                session.wait_idle(timeout_s)
                while tab == "Latent" and len(session.latent.stops) < 7 and time.monotonic() < deadline:
                    time.sleep(0.1)
            for close in page.locator(".mantine-Notification-closeButton").all():
                close.click()
            time.sleep(2.0)  # let the renderer settle
            out.parent.mkdir(parents=True, exist_ok=True)
            page.screenshot(path=str(out), type="png")
            browser.close()
    finally:
        app.stop()
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m corepp_viewer.screenshot", description=__doc__)
    p.add_argument("--data", type=Path, default=None, help="dataset root (default: the built-in demo)")
    p.add_argument("--tab", default=None, help="click this tab first (e.g. Latent)")
    p.add_argument("--out", type=Path, default=Path("assets/viewer.png"))
    a = p.parse_args(sys.argv[1:] if argv is None else argv)
    print(save_screenshot(a.out, data=a.data, tab=a.tab))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
