"""Latent slider → mesh latency, measured in a real browser (headless Debian Chromium via playwright).

    python benchmarks/slider_latency.py [--data DIR] [--steps 30] [--viewport 1400x860] [--gl-compositing]

Starts the viewer (no background evaluation), opens it in Chromium, shows the Latent tab and presses the
slider's arrow key ``--steps`` times, waiting after each press until the browser's scene holds a different
``/latent/mesh`` geometry. The latency is taken in the page: ``performance.now()`` just before the key press
to the first animation frame whose mesh differs (the server's request → flush time is printed beside it).
Chromium draws WebGL with SwiftShader (software GL) either way; by default it also composites the page in
software, as the browser tests do, and ``--gl-compositing`` composites with GL as a desktop Chromium does.
A benchmark: it prints numbers, it asserts nothing. Needs the test extra (playwright) and Debian chromium.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

from playwright.sync_api import sync_playwright

from corepp.accel import native_bf16
from corepp_viewer.app import ViewerApp
from corepp_viewer.config import ViewerConfig

CHROMIUM = "/usr/lib/chromium/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync", "--use-gl=angle",
        "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]

# Signature of the first geometry under /latent/mesh (changes when the mesh is replaced by another shape).
SIGNATURE = ("(() => { const n = window.__viserMutable.nodeRefFromName['/latent/mesh']; if (n == null) return null; "
             "let c = null; n.traverse(o => { if (c === null && o.geometry) "
             "c = Array.from(o.geometry.attributes.position.array.slice(0, 9)).join(','); }); return c; })()")
# Polls the signature every animation frame; resolves with the ms from window.__t0 to the first change.
WAIT_CHANGE = ("(before) => new Promise(resolve => { const tick = () => { const s = " + SIGNATURE + "; "
               "if (s !== null && s !== before) resolve(performance.now() - window.__t0); "
               "else requestAnimationFrame(tick); }; tick(); })")



def cpu_name() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=None, help="dataset (default: the built-in demo)")
    p.add_argument("--steps", type=int, default=30, help="slider steps to time")
    p.add_argument("--viewport", default="1400x860", help="browser window WIDTHxHEIGHT (software GL draws a small "
                   "one faster)")
    p.add_argument("--gl-compositing", action="store_true", help="composite the page with GL (SwiftShader here), as "
                   "a desktop Chromium with a GPU does, instead of the software compositor (--disable-gpu, the "
                   "browser tests' setting), which reads the WebGL canvas back to memory every frame")
    a = p.parse_args()
    results = Path(tempfile.mkdtemp(prefix="corepp-latency-"))
    app = ViewerApp(ViewerConfig(data=a.data, results=results, port=0, evaluate=False)).start()
    try:
        if not app.wait_ready(600):
            raise SystemExit("the viewer did not become ready in 10 min")
        with sync_playwright() as pw:
            args = ARGS if a.gl_compositing else [*ARGS, "--disable-gpu"]
            browser = pw.chromium.launch(executable_path=CHROMIUM, args=args)
            width, height = (int(x) for x in a.viewport.lower().split("x"))
            page = browser.new_page(viewport={"width": width, "height": height})
            page.set_default_timeout(120_000)
            page.goto(app.url)
            page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=120_000)
            page.get_by_role("button", name="Latent", exact=True).click()
            page.wait_for_function(f"() => {SIGNATURE} !== null", timeout=300_000)
            session = next(iter(app.sessions.values()))
            session.wait_idle(300)
            slider = page.get_by_role("slider").first
            slider.focus()
            page.keyboard.press("Home")  # t = 0, then step right: every step a new shape
            page.wait_for_timeout(2000)
            session.wait_idle(300)
            # Long main-thread tasks: with software GL each draw of the scene is one (their median is the time
            # this browser takes to draw one frame of the scene).
            page.evaluate("() => { window.__long = []; new PerformanceObserver(l => l.getEntries().forEach("
                          "e => window.__long.push(e.duration))).observe({type: 'longtask'}); }")
            server_before = len(list(session.latent.shape.latencies_ms))
            # Where the time goes: the server's clock when the slider's update arrives (same machine, so the
            # page's Date.now() and time.time() share an epoch to within a millisecond).
            received: list[float] = []
            tab, request = session.latent, session.latent.request
            tab.request = lambda *args, **kw: (received.append(time.time() * 1000), request(*args, **kw))[1]
            browser_ms: list[float] = []
            to_server_ms: list[float] = []
            for _ in range(a.steps):
                before = page.evaluate(f"() => {SIGNATURE}")
                sent = float(page.evaluate("() => { window.__t0 = performance.now(); return Date.now(); }"))
                n = len(received)
                page.keyboard.press("ArrowRight")
                browser_ms.append(float(page.evaluate(WAIT_CHANGE, before)))
                if len(received) > n:
                    to_server_ms.append(received[n] - sent)
                session.wait_idle(60)
            server_ms = list(session.latent.shape.latencies_ms)[server_before:]  # a bounded deque
            long_ms = [float(x) for x in page.evaluate("() => window.__long")]
            browser.close()
    finally:
        app.stop()
    bf16 = "native" if native_bf16("cpu") else "emulated"
    print(f"CPU: {cpu_name()} ({os.cpu_count()} cores), bf16 {bf16}")
    q = statistics.quantiles(browser_ms, n=10)
    print(f"slider -> mesh in the browser over {len(browser_ms)} steps: median {statistics.median(browser_ms):.0f} ms, "
          f"p10 {q[0]:.0f} ms, p90 {q[-1]:.0f} ms, max {max(browser_ms):.0f} ms")
    if to_server_ms:
        print(f"  of which key press -> the server has the new value: median {statistics.median(to_server_ms):.0f} ms")
    if server_ms:
        print(f"  server: request -> mesh sent: median {statistics.median(server_ms):.0f} ms "
              f"over {len(server_ms)} requests")
    if long_ms:
        print(f"  the rest: the websocket and the browser drawing the new mesh; {len(long_ms)} long main-thread tasks "
              f"(median {statistics.median(long_ms):.0f} ms), i.e. the scene drawn by software GL (headless Chromium, "
              f"SwiftShader, {'GL' if a.gl_compositing else 'software'} compositing) at {a.viewport}")


if __name__ == "__main__":
    main()
