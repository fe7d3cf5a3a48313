"""Real-browser tests of the viewer: Debian Chromium driven by Python playwright (never ``playwright install``).

They open the viewer on the tiny synthetic set of ``test_viewer``, pick the worst tuber in the dropdown, toggle
a layer, drag the latent slider and see the mesh node replaced, and find the region chart. Scene nodes are read
from the page's ``window.__viserMutable.nodeRefFromName``; the Python side is read from the app's sessions.
"""

from __future__ import annotations

import os
import time

import cv2
import numpy as np
import pytest
from test_viewer import _results_table, viewer_assets, viewer_data  # noqa: F401  (session fixtures)

from corepp_viewer.scene import DISPLAY_MAX_FACES

pytestmark = pytest.mark.browser

CHROMIUM = "/usr/lib/chromium/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync", "--use-gl=angle",
        "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]
# What the browser draws per frame: shadow-casting lights and meshes, the environment map, visible triangles.
DRAW_COST = ("() => { const m = window.__viserMutable; const out = {shadow_lights: 0, shadow_meshes: 0, "
             "environment: m.scene.environment !== null, triangles: 0, largest: 0}; "
             "m.scene.traverse(o => { let shown = true; for (let p = o; p; p = p.parent) shown = shown && p.visible; "
             "if (!shown) return; if (o.isLight && o.castShadow) out.shadow_lights += 1; "
             "if (o.isMesh && o.material && o.material.type === 'MeshStandardMaterial') { "
             "if (o.castShadow || o.receiveShadow) out.shadow_meshes += 1; "
             "const n = o.geometry.index ? o.geometry.index.count / 3 : o.geometry.attributes.position.count / 3; "
             "out.triangles += n; out.largest = Math.max(out.largest, n); } }); return out; }")
# The first vertices of the first geometry under a node: changes when the mesh is replaced by another shape.
GEOMETRY = ("(() => { let c = null; n.traverse(o => { if (c === null && o.geometry) "
            "c = Array.from(o.geometry.attributes.position.array.slice(0, 9)).join(','); }); return c; })()")


@pytest.fixture(scope="module")
def browser_app(viewer_data, viewer_assets, tmp_path_factory):  # noqa: F811
    from corepp_viewer.app import ViewerApp, ViewerConfig

    app = ViewerApp(ViewerConfig(data=viewer_data, results=tmp_path_factory.mktemp("browser_results"), port=0,
                                 evaluate=False, fast_meshing=True, chamfer_points=5000)).start()
    assert app.wait_ready(60)
    app.state.set_results(_results_table(app))  # real results, computed by the viewer's own completer
    yield app
    app.stop()


@pytest.fixture(scope="module")
def page(browser_app):
    if not os.path.exists(CHROMIUM):
        pytest.skip("Debian chromium is not installed")
    sync_api = pytest.importorskip("playwright.sync_api")
    with sync_api.sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        pg = browser.new_page(viewport={"width": 1400, "height": 860})
        pg.set_default_timeout(90_000)  # a loaded 2-core machine can take over 30 s to settle a click
        pg.goto(browser_app.url)
        pg.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=60_000)
        yield pg
        browser.close()


def _session(app, timeout_s: float = 30):
    deadline = time.monotonic() + timeout_s
    while not app.sessions and time.monotonic() < deadline:
        time.sleep(0.05)
    session = next(iter(app.sessions.values()))
    assert session.wait_idle(180), session.frame_worker.errors
    return session


def _tab(page, name: str) -> None:
    """Click the tab bar's button ``name`` (the viewer's tabs are buttons the server hears: see corepp_viewer.tabs)."""
    page.get_by_role("button", name=name, exact=True).click()


def _node(page, name: str, expr: str = "n.visible"):
    return page.evaluate(f"() => {{ const n = window.__viserMutable.nodeRefFromName[{name!r}]; "
                         f"return n == null ? null : {expr}; }}")


def _wait_node(page, name: str, expr: str, expected, timeout_s: float = 30) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if _node(page, name, expr) == expected:
            return
        time.sleep(0.1)
    raise AssertionError(f"{name}: {expr} != {expected!r} (is {_node(page, name, expr)!r})")


def test_pick_worst_tuber_and_toggle_layers(page, browser_app):
    session = _session(browser_app)
    worst = session.state.tuber_summary().sort_values("abs_error_ml", ascending=False).iloc[0]["tuber_id"]
    page.get_by_label("Tuber", exact=True).click()
    page.get_by_role("option").filter(has_text=worst).first.click()
    deadline = time.monotonic() + 30
    while session.tuber_id != worst and time.monotonic() < deadline:
        time.sleep(0.1)
    assert session.tuber_id == worst and session.wait_idle(180)
    _wait_node(page, "/compare/gt", "n.visible", True)
    _wait_node(page, "/compare/partial", "n.visible", True)
    _tab(page, "Comparison")
    page.get_by_label("Ground truth", exact=True).click()
    _wait_node(page, "/compare/gt", "n.visible", False)
    page.get_by_label("Ground truth", exact=True).click()
    _wait_node(page, "/compare/gt", "n.visible", True)
    _tab(page, "Tubers")
    page.get_by_role("button", name="Worst frame").click()
    assert session.wait_idle(180)
    rows = session.state.results.rows
    frames = rows[(rows["tuber_id"] == worst) & (rows["method"] == "corepp")]
    assert session.frame_name == frames.loc[frames["abs_error_ml"].idxmax(), "frame"]


def test_drag_latent_slider_changes_the_mesh(page, browser_app):
    session = _session(browser_app)
    _tab(page, "Latent")  # the tab alone switches the 3D view (no separate scene control)
    lat = session.latent
    deadline = time.monotonic() + 60
    while lat.shape.latent_t is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert session.wait_idle(120)
    _wait_node(page, "/latent", "n.visible", True)
    _wait_node(page, "/compare", "n.visible", False)
    before = _node(page, "/latent/mesh", GEOMETRY)
    before_t = lat.shape.latent_t
    thumb = page.get_by_role("slider").first
    thumb.focus()
    for _ in range(10):
        page.keyboard.press("ArrowRight")
    page.keyboard.press("End")
    deadline = time.monotonic() + 60
    while lat.shape.latent_t != 1.0 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert session.wait_idle(120)
    assert lat.shape.latent_t == 1.0 != before_t
    assert session.labels["/latent/label"].startswith("t = 1.00:")
    deadline = time.monotonic() + 30
    while _node(page, "/latent/mesh", GEOMETRY) == before and time.monotonic() < deadline:
        time.sleep(0.1)
    if lat.shape.latent_mesh_vertices:
        after = _node(page, "/latent/mesh", GEOMETRY)
        assert after is not None and after != before
    # At rest the slider's shape and the strip's stops are the detailed meshes (the adaptive mesher's, decimated
    # to the display budget), in the page too; only while the slider moved was its shape the light one.
    assert lat.wait_detail(180) and not lat.shape.rest_worker.errors and not lat.strip.refiner.errors
    assert lat.shape.latent_detail and all(s.detail for s in lat.strip.stops if s.mesh)
    light = session.state.interpolation.peek(lat.end_a.value, lat.end_b.value, 1.0)
    assert light is not None and lat.shape.latent_mesh_vertices != len(light.mesh.vertices)
    _wait_node(page, "/latent/mesh", "(() => { let c = 0; n.traverse(o => { if (o.geometry) "
               "c += o.geometry.attributes.position.count; }); return c; })()", lat.shape.latent_mesh_vertices, 60)
    # Cheap to draw for a browser without a GPU (this one: SwiftShader): no shadow maps, no environment map;
    # the 8 detailed latent shapes and the two ground truths are within the display budget.
    cost = page.evaluate(DRAW_COST)
    assert cost["shadow_lights"] == cost["shadow_meshes"] == 0 and not cost["environment"], cost
    assert cost["triangles"] <= 10 * DISPLAY_MAX_FACES, cost


def test_latent_strip_shows_seven_stops_and_saves_a_png(page, browser_app):
    """The Latent tab shows the paper's 7 stops side by side with their volumes, in the browser; "Save strip as
    PNG" renders the strip in this browser and offers it as a download. The page's screenshot goes to
    ``$COREPP_SCREENSHOT_DIR`` when set (the README's ``assets/tab_latent.png`` is made by
    ``python -m corepp_viewer.screenshot --tabs all``)."""
    from pathlib import Path

    import numpy as np

    from corepp_viewer import scene as sc

    session = _session(browser_app)
    _tab(page, "Latent")
    lat = session.latent
    deadline = time.monotonic() + 120
    while len(lat.strip.stops) != 7 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert session.wait_idle(120) and len(lat.strip.stops) == 7
    xs = []
    for k, stop in enumerate(lat.strip.stops):
        if stop.mesh is not None:  # each stop's mesh is in the page's scene, shown, left to right
            _wait_node(page, f"/latent/strip/stop_{k}", "n.visible", True)
            xs.append(_node(page, f"/latent/strip/stop_{k}", "(() => { const v = new n.position.constructor(); "
                            "n.getWorldPosition(v); return v.x; })()"))
    assert xs == sorted(xs) and len(set(xs)) == len(xs), xs
    # the panel says when the stops are detailed (it said "refining…" while they were light)
    assert lat.wait_detail(180) and lat.strip.detailed_at is not None
    page.wait_for_function("() => document.body.innerText.includes('Detailed meshes')", timeout=60_000)
    body = page.inner_text("body")
    assert "7 stops" in body and "CoRe++ ml" in body and "CoRe++ predictions" in body and "refining" not in body
    for stop in lat.strip.stops:
        if stop.volume_ml is not None:
            assert f"{stop.volume_ml:.1f}" in body  # the stops' table in the panel
    page.get_by_role("button", name="Save strip as PNG").click()
    deadline = time.monotonic() + 120
    while lat.last_download is None and time.monotonic() < deadline:
        time.sleep(0.1)
    assert lat.last_download is not None and lat.last_download[0].endswith(".png")
    image = lat.last_render
    assert image.ndim == 3 and image.shape[1] > image.shape[0]
    if any(s.mesh is not None for s in lat.strip.stops):
        assert float(np.asarray(image[..., :3], np.float32).std()) > 2.0  # shapes, not a blank frame
    shots = Path(os.environ.get("COREPP_SCREENSHOT_DIR") or browser_app.state.results_dir)
    shots.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(shots / "latent_strip_page.png"))
    (shots / lat.last_download[0]).write_bytes(sc.png_bytes(image))
    _tab(page, "Tubers")
    _wait_node(page, "/compare", "n.visible", True)


def test_region_chart(page, browser_app):
    session = _session(browser_app)
    session._refresh_tables()
    _tab(page, "Regions")
    page.wait_for_selector(".js-plotly-plot", timeout=30_000)
    assert "Volume RMSE per image band" in page.locator(".js-plotly-plot").first.inner_text()
    assert "Best CoRe++ band" in page.inner_text("body")


# The Regions tab as the page shows it: the chart's per-band "evaluated/all" counts and every table with a
# "frames evaluated/all" column (size classes, cultivars), as lists of cell texts.
REGION_COUNTS = ("() => { const p = document.querySelector('.js-plotly-plot'); "
                 "const tr = p && p.data ? p.data.find(t => t.name === 'frames') : null; "
                 "const tables = Array.from(document.querySelectorAll('table')).map(t => "
                 "Array.from(t.querySelectorAll('tr')).map(r => Array.from(r.cells).map(c => c.innerText.trim()))) "
                 ".filter(rows => rows.length && rows[0][1] === 'frames evaluated/all'); "
                 "return {chart: tr ? Array.from(tr.text) : null, tables: tables}; }")


def _done(cells) -> int:
    return sum(int(c.split("/")[0]) for c in cells if "/" in c)


def test_regions_tab_fills_in_live_in_the_browser(page, viewer_data, viewer_assets, tmp_path,  # noqa: F811
                                                  monkeypatch):
    """While rows arrive, the Regions tab in the browser shows more evaluated frames each time, never a raw
    library message, and its chart and its size-class and cultivar tables count the same frames evaluated (the
    tables once counted every frame of a group beside an RMSE of the evaluated ones); screenshots go to
    ``$COREPP_SCREENSHOT_DIR`` when set (else the test's folder).

    A second page of the module's browser (playwright's sync API allows one driver per thread)."""
    import re
    from pathlib import Path

    from test_viewer_robustness import RAW_MARKERS, dataset_state
    from viewer_helpers import fake_evaluator, fake_rows

    from corepp_viewer import session as session_module
    from corepp_viewer.app import ViewerApp, ViewerConfig
    from corepp_viewer.evaluation import EvaluationJob

    monkeypatch.setattr(session_module, "TABLE_REFRESH_S", 0.5)
    probe = dataset_state(viewer_data, tmp_path)
    rows = fake_rows(probe, failed_tuber=probe.tubers[-1].tuber_id)  # the tuber that broke the old tables
    n_frames = len(probe.frames_by_name)
    res = tmp_path / "res"
    gate = tmp_path / "go"  # rows start once the browser shows the Regions tab
    cmd = fake_evaluator(tmp_path, rows, res / "rows.jsonl", delay_s=0.8, gate=gate)
    monkeypatch.setattr(EvaluationJob, "command", lambda self, data_root: cmd)
    shots = Path(os.environ.get("COREPP_SCREENSHOT_DIR") or tmp_path)
    shots.mkdir(parents=True, exist_ok=True)
    app = ViewerApp(ViewerConfig(data=viewer_data, results=res, port=0, fast_meshing=True,
                                 chamfer_points=2000)).start()
    try:
        assert app.wait_ready(60)
        pg = page.context.browser.new_page(viewport={"width": 1400, "height": 900})
        try:
            pg.goto(app.url)
            pg.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=60_000)
            _tab(pg, "Regions")
            pg.wait_for_selector(".js-plotly-plot", timeout=30_000)
            gate.write_text("go")
            counts: list[int] = []
            agreeing: list[int] = []  # partial snapshots where the chart and both tables count the same frames
            deadline = time.monotonic() + 180
            while time.monotonic() < deadline:
                body = pg.inner_text("body")
                assert not any(k in body for k in RAW_MARKERS), body[-1500:]
                shown = pg.evaluate(REGION_COUNTS)
                if shown["chart"] and len(shown["tables"]) == 2:
                    chart = _done(shown["chart"])
                    tables = [_done(row[1] for row in t[1:]) for t in shown["tables"]]
                    if 0 < chart < n_frames:
                        assert all(t < n_frames for t in tables), (chart, tables, shown)  # not every frame
                        if tables == [chart, chart]:
                            agreeing.append(chart)
                m = re.search(r"(\d+) of (\d+) frames evaluated so far", body)
                if m and (not counts or int(m.group(1)) != counts[-1]):
                    counts.append(int(m.group(1)))
                    pg.screenshot(path=str(shots / f"regions_live_{len(counts):02d}_{m.group(1)}of{m.group(2)}.png"))
                if "results ready" in body and "evaluated so far" not in body:
                    break
                time.sleep(0.3)
            pg.screenshot(path=str(shots / "regions_live_final.png"))
            body = pg.inner_text("body")
        finally:
            pg.close()
        partial = [c for c in counts if 0 < c < n_frames]
        assert len(partial) >= 2 and partial == sorted(partial), counts
        assert agreeing, counts
        assert "results ready" in body and "Best CoRe++ band" in body, body[-1500:]
        assert f"{n_frames}/" in body or "Volume RMSE per image band" in body
    finally:
        app.stop()


# What the page shows of a mesh node: its material(s) and, per sampled vertex, where it lands on the screen (CSS
# px) and whether it faces the camera. ``k`` samples every k-th vertex.
MESH_ON_SCREEN = """(args) => { const [name, k] = args; const m = window.__viserMutable;
  const n = m.nodeRefFromName[name];
  if (n == null) return null; const cam = m.camera; const rect = m.canvas.getBoundingClientRect();
  let mesh = null; n.traverse(o => { if (mesh === null && o.isMesh) mesh = o; }); if (mesh === null) return null;
  mesh.updateWorldMatrix(true, false); const pos = mesh.geometry.attributes.position;
  const nor = mesh.geometry.attributes.normal;
  const V = cam.position.constructor; const out = []; const camPos = new V(); cam.getWorldPosition(camPos);
  const normalMatrix = new (mesh.normalMatrix.constructor)().getNormalMatrix(mesh.matrixWorld);
  for (let i = 0; i < pos.count; i += k) {
    const w = new V().fromBufferAttribute(pos, i).applyMatrix4(mesh.matrixWorld);
    const nw = new V().fromBufferAttribute(nor, i).applyMatrix3(normalMatrix).normalize();
    const facing = nw.dot(new V().subVectors(camPos, w).normalize());
    const p = w.clone().project(cam);
    out.push([i, rect.left + (p.x + 1) / 2 * rect.width, rect.top + (1 - p.y) / 2 * rect.height, facing]); }
  return {metalness: mesh.material.metalness, vertexColors: mesh.material.vertexColors, points: out,
          width: rect.width, height: rect.height}; }"""


def _screen_pixels(page) -> np.ndarray:
    png = page.screenshot(type="png")
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def test_distance_coloured_meshes_are_not_black_where_the_distance_is_small(page, browser_app):
    """The CoRe++ completion in "distance to GT" colours, read back from the page's pixels: where a vertex is
    close to the ground truth (< 5 mm: blue to green) and faces the camera, the pixel is a clear colour, not the
    black a metallic material without an environment map gave (which on this scale reads as "0 mm"). Seen from
    the usual camera and from below (the undersides that were pitch black), on the detailed mesh the tab shows
    once the refinement is over."""
    from corepp_viewer import scene as sc

    session = _session(browser_app)
    _tab(page, "Comparison")
    cmp = session.comparison
    assert cmp.distance_colored() and session.wait_idle(180)
    frames = browser_app.state.frames
    r = frames.peek_detailed(browser_app.state.frames_by_name[session.frame_name], "corepp")  # the mesh drawn
    assert r is not None and r.detail and r.mesh is not None and r.vertex_distance_mm is not None
    for layer in ("partial", "gt", "core"):  # the CoRe++ mesh alone, nothing in front of it
        page.get_by_label(sc_title(layer), exact=True).click()
    deadline = time.monotonic() + 60
    while any(cmp.layer[k].value for k in ("partial", "gt", "core")) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert session.wait_idle(180)
    _wait_node(page, "/compare/corepp", "n.visible", True)
    try:
        centre = np.asarray(session.compare_nodes.nodes["/compare/corepp"].position, np.float64)
        world_centre = sc.rotation_matrix(sc.quat_to_z(session.compare_nodes.up)) @ centre
        span = float(np.max(r.mesh.extents))
        views = {"front": sc.CameraView(tuple(world_centre + [0.0, -3.2 * span, 1.4 * span]), tuple(world_centre)),
                 "below": sc.CameraView(tuple(world_centre + [0.0, -3.2 * span, -2.2 * span]), tuple(world_centre))}
        near = r.vertex_distance_mm < 5.0  # blue to green on the scale
        assert near.mean() > 0.1  # the test checks something: part of the completion is near the truth
        for what, view in views.items():
            session._move_camera(view)
            time.sleep(2.0)  # the browser draws the new camera
            info = page.evaluate(MESH_ON_SCREEN, ["/compare/corepp", 3])
            assert info is not None and info["metalness"] == 0 and info["vertexColors"], info and info["metalness"]
            image = _screen_pixels(page)
            h, w = image.shape[:2]
            samples = []
            for i, x, y, facing in info["points"]:
                xi, yi = int(round(x)), int(round(y))
                if near[i] and facing > 0.35 and 2 <= xi < min(w - 2, 0.6 * w) and 2 <= yi < h - 2:
                    samples.append(np.median(image[yi - 1:yi + 2, xi - 1:xi + 2].reshape(-1, 3), axis=0))
            assert len(samples) >= 20, (what, len(samples))
            brightest = np.max(np.asarray(samples), axis=1)
            shots = os.environ.get("COREPP_SCREENSHOT_DIR")
            if shots:
                cv2.imwrite(os.path.join(shots, f"distance_colours_{what}.png"), image[..., ::-1])
            assert np.mean(brightest < 60) <= 0.02, (what, np.percentile(brightest, [1, 5, 50]))
            assert np.median(brightest) > 120, (what, np.percentile(brightest, [1, 5, 50]))
    finally:
        for layer in ("partial", "gt", "core"):
            if not cmp.layer[layer].value:
                page.get_by_label(sc_title(layer), exact=True).click()
        deadline = time.monotonic() + 60
        while not all(cmp.layer[k].value for k in ("partial", "gt", "core")) and time.monotonic() < deadline:
            time.sleep(0.1)
        session.wait_idle(180)
        _tab(page, "Tubers")


def sc_title(layer: str) -> str:
    from corepp_viewer.tabs.comparison import LAYER_TITLES

    return LAYER_TITLES[layer]


def test_each_download_button_downloads_a_file(page, browser_app, tmp_path):
    """PLY, CSV and PNG: a click starts a real download in the browser (not a toast with a link)."""
    session = _session(browser_app)
    _tab(page, "Tubers")
    assert session.wait_idle(180)
    got = {}
    for tab, button in (("Tubers", "Download CoRe++ mesh (PLY)"), ("Tubers", "Download results (CSV)"),
                        ("Latent", "Save strip as PNG")):
        _tab(page, tab)
        if tab == "Latent":
            deadline = time.monotonic() + 120
            while len(session.latent.strip.stops) != 7 and time.monotonic() < deadline:
                time.sleep(0.1)
            assert session.wait_idle(120)
        with page.expect_download(timeout=120_000) as info:
            page.get_by_role("button", name=button).click()
        download = info.value
        path = tmp_path / download.suggested_filename
        download.save_as(str(path))
        got[button] = (download.suggested_filename, path.read_bytes())
    name, data = got["Download CoRe++ mesh (PLY)"]
    assert name == f"{session.frame_name}_corepp.ply" and data.startswith(b"ply")
    name, data = got["Download results (CSV)"]
    assert name == "corepp_results.csv" and data.decode().startswith("tuber_id,")
    name, data = got["Save strip as PNG"]
    assert name.startswith("latent_strip_") and data[:8] == b"\x89PNG\r\n\x1a\n"
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_UNCHANGED)
    assert image.shape[:2] == (480, 1600)  # the asked size, not the window's width
    _tab(page, "Tubers")


def test_a_screenshot_of_each_tab(page, browser_app, tmp_path):
    """Every tab shown in the browser and photographed (into ``$COREPP_SCREENSHOT_DIR`` when set): the README's
    ``assets/tab_*.png`` are made by the same function on the demo (``python -m corepp_viewer.screenshot``)."""
    from pathlib import Path

    from corepp_viewer.screenshot import capture_tabs
    from corepp_viewer.tabs import TAB_NAMES

    session = _session(browser_app)
    out = Path(os.environ.get("COREPP_SCREENSHOT_DIR") or tmp_path)
    paths = capture_tabs(page, session, out, settle_s=1.0)
    assert [p.name for p in paths] == [f"tab_{t.lower()}.png" for t in TAB_NAMES]
    for path in paths:
        image = cv2.imread(str(path))
        assert image is not None and image.shape[:2] == (860, 1400) and float(image.std()) > 5.0, path
    _tab(page, "Tubers")
