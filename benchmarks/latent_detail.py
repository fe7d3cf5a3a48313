"""The Latent tab's detailed shapes on a fresh server, in a real browser (headless Debian Chromium).

    python benchmarks/latent_detail.py [--data DIR] [--steps 40] [--evaluate]

Starts the viewer (by default without the background evaluation; ``--evaluate`` runs it), opens it in
Chromium, shows the Latent tab and reports:

- when the strip shown is detailed (every stop the adaptive mesher's), in seconds from the server's start;
- the vertex and triangle counts of the light and the detailed shapes;
- the slider's step latency (the server's request -> mesh sent, median and p90) while a strip is refining
  (the endpoints are changed to a pair nothing has meshed yet, then the slider is stepped every 100 ms with
  the arrow key), and, in the same run, once the refinement is over.

A benchmark: it prints numbers, it asserts nothing. Needs the test extra (playwright) and Debian chromium.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

from corepp_viewer.app import ViewerApp
from corepp_viewer.config import ViewerConfig
from corepp_viewer.tabs.latent import LatentTab

CHROMIUM = "/usr/lib/chromium/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-quic", "--no-first-run", "--disable-background-networking",
        "--disable-component-update", "--disable-sync", "--use-gl=angle", "--use-angle=swiftshader",
        "--enable-unsafe-swiftshader", "--disable-gpu"]


def quantiles(values: list[float]) -> str:
    if len(values) < 2:
        return f"{len(values)} step(s)"
    q = statistics.quantiles(values, n=10)
    return f"median {statistics.median(values):.0f} ms, p90 {q[-1]:.0f} ms, max {max(values):.0f} ms over {len(values)}"


def step(page, tab: LatentTab, n: int, interval_s: float) -> tuple[list[float], int]:
    """Press the slider's right arrow ``n`` times; the server latencies of these steps and how many of them
    came while the strip was still refining."""
    before = len(tab.shape.latencies_ms)
    refining = 0
    for _ in range(n):
        refining += tab.strip.detailed_at is None
        page.keyboard.press("ArrowRight")
        time.sleep(interval_s)
    tab.shape.worker.wait_idle(120)
    return list(tab.shape.latencies_ms)[before:], refining


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=None, help="dataset (default: the built-in demo)")
    p.add_argument("--steps", type=int, default=40, help="slider steps per phase")
    p.add_argument("--evaluate", action="store_true", help="run the background evaluation meanwhile")
    a = p.parse_args()
    t_start = time.perf_counter()
    app = ViewerApp(ViewerConfig(data=a.data, results=Path(tempfile.mkdtemp(prefix="corepp-detail-")), port=0,
                                 evaluate=a.evaluate)).start()
    try:
        if not app.wait_ready(600):
            raise SystemExit("the viewer did not become ready in 10 min")
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
            page = browser.new_page(viewport={"width": 1400, "height": 860})
            page.set_default_timeout(300_000)
            page.goto(app.url)
            page.wait_for_function("() => !document.body.innerText.includes('Connecting...')")
            while not app.sessions:
                time.sleep(0.05)
            session = next(iter(app.sessions.values()))
            while not session.built:
                time.sleep(0.05)
            t_click = time.perf_counter()
            page.get_by_role("button", name="Latent", exact=True).click()
            tab = session.latent
            while not tab.strip.stops:
                time.sleep(0.01)
            t_strip = time.perf_counter()
            tab.wait_detail(600)
            detailed_at = tab.strip.detailed_at
            page.wait_for_function("() => document.body.innerText.includes('Detailed meshes')")
            print(f"server start -> Latent tab clicked {t_click - t_start:.1f} s; click -> strip drawn "
                  f"{t_strip - t_click:.2f} s; server start -> strip detailed "
                  f"{(detailed_at or time.perf_counter()) - t_start:.1f} s "
                  f"(click -> detailed {(detailed_at or time.perf_counter()) - t_click:.1f} s)")
            interp, (ea, eb) = app.state.interpolation, (tab.end_a.value, tab.end_b.value)
            light = interp.peek(ea, eb, 0.5)
            print(f"stops: {', '.join(str(len(s.mesh.vertices)) for s in tab.strip.stops if s.mesh)} vertices "
                  f"({', '.join(str(len(s.mesh.faces)) for s in tab.strip.stops if s.mesh)} triangles), all detailed: "
                  f"{all(s.detail for s in tab.strip.stops)}; the light shape: "
                  f"{len(light.mesh.vertices) if light and light.mesh else '-'} vertices; the slider at rest: "
                  f"{tab.shape.latent_mesh_vertices} vertices (detailed: {tab.shape.latent_detail})")
            # A pair nothing has meshed: its strip refines while the slider is stepped.
            ids = [t.tuber_id for t in app.state.tubers]
            other = next(t for t in ids if t not in (ea, eb))
            tab.end_b.value = other  # the tab redraws its strip, light, and refines it
            tab.shape.worker.wait_idle(120)
            slider = page.get_by_role("slider").first
            slider.focus()
            page.keyboard.press("Home")
            during, refining = step(page, tab, a.steps, 0.1)
            tab.wait_detail(600)
            after, _ = step(page, tab, a.steps, 0.1)
            print(f"{a.steps} slider steps every 100 ms, server request -> mesh sent (a request the next one "
                  f"overtook is not served): while the strip refines ({refining} of the {a.steps} presses came "
                  f"before it was detailed) {quantiles(during)}; once it is detailed {quantiles(after)}")
            browser.close()
    finally:
        app.stop()


if __name__ == "__main__":
    main()
