"""In-process tests of the viewer: drive the GUI handles (setting ``.value`` fires the callbacks) and check what
the session shows (visible nodes, labels, volumes, images, downloads).

The data is a tiny synthetic set written here (ellipsoid tubers, ray-cast 640x360 frames with true poses),
independent of the generator's evolving options; the weights are the shipped ones when ``assets/`` (or
``$COREPP_ASSETS``) has all of them, else smoke weights trained once per session on that set. No test
depends on the weights being good: they check the viewer's behaviour, not the model's accuracy.
"""

from __future__ import annotations

import csv
import json
import math
import os
import time
from pathlib import Path

import numpy as np
import pytest

from corepp import layout
from corepp.camera import Intrinsics, save_intrinsics

N_TRAIN, N_VAL, N_TEST, FRAMES = 4, 1, 3, 3


def write_tiny_dataset(root: Path, *, seed: int = 0) -> Path:
    """Ellipsoid tubers in the public layout: meshes, 20k GT points, RGBA+depth frames and true poses."""
    import cv2
    import open3d as o3d
    import trimesh

    from corepp.data import write_points_ply

    rng = np.random.default_rng(seed)
    cam = Intrinsics(640, 360, 325.0, 325.0, 320.0, 180.0)
    save_intrinsics(cam, layout.intrinsics_path(root))
    u, w = np.meshgrid(np.arange(cam.width), np.arange(cam.height))
    dirs = np.stack([(u - cam.cx) / cam.fx, (w - cam.cy) / cam.fy, np.ones(u.shape)], -1).reshape(-1, 3)
    rays = np.concatenate([np.zeros_like(dirs), dirs], 1).astype(np.float32)
    rows = []
    splits = ["train"] * N_TRAIN + ["val"] * N_VAL + ["test"] * N_TEST
    for i, split in enumerate(splits):
        tid = f"V{i:02d}"
        axes = np.sort(rng.uniform([0.026, 0.021, 0.017], [0.05, 0.034, 0.027]))[::-1]
        mesh = trimesh.creation.icosphere(subdivisions=3)
        mesh.vertices = mesh.vertices * axes
        mesh.export(_mkparent(layout.mesh_path(root, tid)))
        write_points_ply(layout.gt_points_path(root, tid), trimesh.sample.sample_surface(mesh, 20000, seed=0)[0])
        vol = mesh.volume * 1e6
        rows.append({"label": tid, "split": split, "cultivar": ["Alpha", "Beta"][i % 2], "volume_ml": f"{vol:.2f}",
                     "volume_metashape": f"{vol:.2f}", "x1_length_mm": f"{2000 * axes[0]:.1f}",
                     "x2_width_mm": f"{2000 * axes[1]:.1f}", "x3_depth_mm": f"{2000 * axes[2]:.1f}"})
        poses = {}
        for v in np.linspace(70, 290, FRAMES):
            yaw = rng.uniform(-0.5, 0.5)
            z = 0.36 - axes[2]
            pose = np.eye(4)
            pose[:3, :3] = [[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]]
            pose[:3, 3] = [rng.uniform(-0.02, 0.02), (v - cam.cy) / cam.fy * z, z]
            key = layout.frame_key_for(v)
            poses[key] = pose.tolist()
            placed = mesh.copy().apply_transform(pose)
            scene = o3d.t.geometry.RaycastingScene()
            scene.add_triangles(o3d.core.Tensor(placed.vertices.astype(np.float32)),
                                o3d.core.Tensor(placed.faces.astype(np.uint32)))
            t_hit = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy().reshape(cam.height, cam.width)
            mask = np.isfinite(t_hit)
            depth = np.where(mask, t_hit * 1000, 360.0 + rng.normal(0, 1, t_hit.shape))
            rgb = np.full((cam.height, cam.width, 3), 90, np.uint8)
            shade = np.clip(1.3 - (depth - depth[mask].min()) / 40, 0.5, 1.2)[..., None]
            rgb = np.where(mask[..., None], np.clip(np.array([150, 115, 70]) * shade, 0, 255), rgb).astype(np.uint8)
            rgba = np.dstack([rgb, mask.astype(np.uint8) * 255])
            cv2.imwrite(str(_mkparent(layout.rgb_path(root, tid, key))), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
            cv2.imwrite(str(layout.depth_path(root, tid, key)), np.clip(depth, 0, 65535).astype(np.uint16))
        _mkparent(layout.pose_path(root, tid)).write_text(
            json.dumps({"tuber_id": tid, "convention": "mesh_to_camera", "frames": poses}))
    with (root / layout.GROUND_TRUTH_CSV).open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=layout.GROUND_TRUTH_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return root


def _mkparent(path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    return path


def _shipped_assets() -> Path | None:
    from corepp import weights

    root = weights.assets_dir()
    names = ["decoder.json", "encoder_corepp.json", "encoder_core.json", "baseline.json"]
    return root if all((root / n).is_file() for n in names) else None


def train_smoke_weights(data: Path, out: Path) -> Path:
    """Smoke-preset weights trained on ``data`` (decoder, both encoders, baseline) in ``out``."""
    import shutil

    from corepp.baseline import VolumeRegression, partial_cloud_dims_mm
    from corepp.cli import train as cli
    from corepp.data import open_dataset
    from corepp.preprocess import preprocess_frame

    run, assets = out / "run", out / "assets"
    assets.mkdir(parents=True, exist_ok=True)
    assert cli.train_decoder_main(["--data", str(data), "--out", str(run), "--preset", "smoke", "--epochs", "30",
                                   "--threads", "2"]) == 0
    for arch in ("corepp", "core"):
        assert cli.train_encoder_main(["--data", str(data), "--arch", arch, "--decoder", str(run / "decoder"),
                                       "--latents", str(run / "train_latents"), "--out", str(out / arch),
                                       "--preset", "smoke", "--epochs", "2", "--threads", "2"]) == 0
        for f in (out / arch).glob(f"encoder_{arch}.*"):
            shutil.copy(f, assets / f.name)
    for f in run.glob("decoder.*"):
        shutil.copy(f, assets / f.name)
    dims, vols = [], []
    for t in open_dataset(data).tubers(split="train"):
        for fr in t.frames:
            im = fr.load()
            pre = preprocess_frame(im.rgb, im.depth_mm, im.mask)
            dims.append(partial_cloud_dims_mm(pre.filtered_depth_mm, fr.intrinsics))
            vols.append(t.volume_ml)
    VolumeRegression().fit(np.array(dims), np.array(vols)).save(assets / "baseline.json")
    return assets


@pytest.fixture(scope="session")
def viewer_data(tmp_path_factory) -> Path:
    return write_tiny_dataset(tmp_path_factory.mktemp("viewer_data"))


def _smoke_cache_dir(request) -> Path:
    """A pytest-cache folder for smoke weights, keyed by the code that defines and trains the models."""
    import hashlib

    import corepp

    h = hashlib.sha256()
    pkg = Path(corepp.__file__).parent
    for rel in ("models.py", "weights.py", "preprocess.py", "train/decoder.py", "train/encoder.py", "train/config.py"):
        if (pkg / rel).is_file():
            h.update((pkg / rel).read_bytes())
    import inspect

    h.update(inspect.getsource(write_tiny_dataset).encode() + inspect.getsource(train_smoke_weights).encode())
    folder = Path(request.config.cache.mkdir(f"corepp_viewer_smoke_weights_{h.hexdigest()[:12]}"))
    import shutil

    for stale in folder.parent.glob("corepp_viewer_smoke_weights_*"):  # weights of older code
        if stale != folder:
            shutil.rmtree(stale, ignore_errors=True)
    return folder


@pytest.fixture(scope="session")
def viewer_assets(viewer_data, request) -> Path:
    """Shipped weights when complete, else smoke weights trained once and kept in the pytest cache (sets
    ``COREPP_ASSETS`` for the session)."""
    root = _shipped_assets()
    if root is None:
        cache = _smoke_cache_dir(request)
        root = cache / "assets"
        if not (root / "baseline.json").is_file():
            root = train_smoke_weights(viewer_data, cache)
    old = os.environ.get("COREPP_ASSETS")
    os.environ["COREPP_ASSETS"] = str(root)
    yield root
    if old is None:
        os.environ.pop("COREPP_ASSETS", None)
    else:
        os.environ["COREPP_ASSETS"] = old


@pytest.fixture(scope="module")
def app(viewer_data, viewer_assets, tmp_path_factory):
    from corepp_viewer.app import ViewerApp, ViewerConfig

    application = ViewerApp(ViewerConfig(data=viewer_data, results=tmp_path_factory.mktemp("viewer_results"),
                                         port=0, evaluate=False, fast_meshing=True, chamfer_points=5000)).start()
    assert application.wait_ready(60), application.state.error
    yield application
    application.stop()


@pytest.fixture(scope="module")
def session(app):
    from viewer_helpers import session_for

    s = session_for(app)
    assert s.wait_idle(180), s.frame_worker.errors
    yield s
    s.close()


_TABLES: dict[str, object] = {}


def _results_table(app):
    """The results table (long rows) of the test split built from the viewer's own live results (real numbers).

    CoRe++ and the linear regression only (CoRe shows as not evaluated): the sort and the charts need no more,
    and it halves the test's time.
    """
    from corepp_viewer.results import ResultsTable

    st = app.state
    key = str(st.dataset.root)
    if key in _TABLES:  # computed once per test session (the browser tests reuse it)
        return _TABLES[key]
    rows = []
    for t in st.tubers:
        for f in t.frames:
            for m in ("corepp", "linear"):
                r = st.frames.result(f, t, m)
                rows.append({"frame": f.name, "method": m, "status": r.status, "reason": r.reason,
                             "volume_ml": r.volume_ml, "n_queries": 0,
                             **{f"{k}_ms": v for k, v in r.timings_ms.items()}, **r.metrics})
    _TABLES[key] = ResultsTable.from_rows(rows, st.frame_index)
    return _TABLES[key]


# ---------------------------------------------------------------------------------------------- pure helpers
def test_images_are_uint8_rgb_and_downscaled():
    from corepp_viewer import scene as sc

    rgb = np.zeros((720, 1280, 3), np.uint8)
    mask = np.zeros((720, 1280), bool)
    mask[300:400, 500:700] = True
    out = sc.downscale(sc.rgb_with_mask_outline(rgb, mask))
    assert out.shape == (270, 480, 3) and out.dtype == np.uint8
    assert out[..., 1].max() == 255 and out[..., 0].max() == 0  # a green outline, nothing else
    depth = np.zeros((720, 1280), np.uint16)
    depth[mask] = np.linspace(300, 340, mask.sum()).astype(np.uint16)
    col = sc.colorize_depth(depth)
    assert col.shape == (720, 1280, 3) and col.dtype == np.uint8
    assert not col[~mask].any() and col[mask].any()
    tensor = np.zeros((4, 304, 304), np.float32)
    tensor[:3] = 0.5
    tensor[3, 100:200, 100:200] = np.linspace(0.1, 0.9, 100)[None]
    net_rgb, net_depth = sc.network_input_images(tensor)
    assert net_rgb.shape == net_depth.shape == (304, 304, 3)
    assert net_rgb[0, 0, 0] == 127 and not net_depth[0, 0].any() and net_depth[150, 150].any()


def test_distance_colours_run_from_blue_to_red():
    from corepp_viewer import scene as sc

    c = sc.distance_colors(np.array([0.0, sc.DISTANCE_CMAP_MAX_MM, 100.0]))
    assert c.dtype == np.uint8 and c.shape == (3, 3)
    assert c[0, 2] > c[0, 0] and c[1, 0] > c[1, 2]  # near = blue, far = red
    assert (c[1] == c[2]).all()  # clipped at the legend's maximum
    # 0 mm is a clear blue, not turbo's near-black violet (black reads as a shadow, or as "0 mm")
    assert c[0, 2] >= 150 and c[0].max() - c[0].min() >= 80
    small = sc.distance_colors(np.linspace(0.0, 3.5, 8))  # the undersides' 1.6-3.2 mm: blue to cyan, bright
    assert (small.max(axis=1) >= 150).all()
    bar = sc.colorbar_image()
    assert bar.shape == (40, 320, 3)
    # the legend's first colour is the colour of 0 mm and its last that of the maximum; ticks under the bar
    assert np.abs(bar[5, 14].astype(int) - c[0]).max() <= 3 and np.abs(bar[5, 320 - 15].astype(int) - c[1]).max() <= 3
    assert (bar[19:22] < 60).all(axis=2).sum() >= len(sc.DISTANCE_TICKS_MM)


def test_distance_colours_measure_to_the_ground_truth_surface_not_its_samples():
    """A completion 2 mm outside a sphere is 2 mm from it everywhere: measured to the surface, not to the nearest of
    a sampled cloud, whose spacing drew rings of false distance."""
    import trimesh

    from corepp_viewer import scene as sc

    truth = trimesh.creation.icosphere(subdivisions=5, radius=0.03)
    shell = trimesh.creation.icosphere(subdivisions=4, radius=0.032)
    d = sc.vertex_distances_to_surface_mm(shell.vertices, truth)
    assert abs(float(d.mean()) - 2.0) < 0.05 and float(d.std()) < 0.05
    sampled = sc.vertex_distances_mm(shell.vertices, trimesh.sample.sample_surface(truth, 2000, seed=0)[0])
    assert float(sampled.std()) > 4 * float(d.std())  # what the colours showed before


def test_display_mesh_keeps_small_meshes_and_decimates_big_ones_to_the_budget():
    """A scanned ground truth (tens of thousands of triangles) is drawn with at most DISPLAY_MAX_FACES: a browser
    without a GPU pays per triangle. The drawn shape stays the shape: closed, same volume to 1 %."""
    import trimesh

    from corepp_viewer import scene as sc

    big = trimesh.creation.icosphere(subdivisions=6)  # 81,920 triangles
    big.vertices = big.vertices * [0.045, 0.032, 0.024]
    small = sc.display_mesh(big)
    assert len(small.faces) <= sc.DISPLAY_MAX_FACES < len(big.faces)
    assert small.is_watertight and small.volume == pytest.approx(big.volume, rel=0.01)
    assert np.allclose(small.bounds, big.bounds, atol=5e-4)
    assert len(sc.display_mesh(big, max_faces=1000).faces) <= 1000
    star = trimesh.creation.icosphere(subdivisions=4)  # a star mesh: 5,120, drawn as it is
    assert sc.display_mesh(star) is star


def test_partial_cloud_placement_inverts_the_pose_and_registers_without_one():
    from corepp_viewer import scene as sc

    rng = np.random.default_rng(0)
    surface = rng.normal(size=(3000, 3))
    surface = 0.03 * surface / np.linalg.norm(surface, axis=1, keepdims=True)
    top = surface[surface[:, 2] > 0]
    pose = np.eye(4)
    c, s = np.cos(0.4), np.sin(0.4)
    pose[:3, :3] = [[c, -s, 0], [s, c, 0], [0, 0, 1]]
    pose[:3, 3] = [0.05, -0.1, 0.33]
    cam = sc.transform_points(top, pose)
    exact = sc.place_partial_cloud(cam, pose_mesh_to_camera=pose, target_points_m=None)
    assert exact.method == "pose" and np.allclose(exact.points_m, top, atol=1e-9)
    shifted = top + [0.2, 0.1, -0.3]  # no pose: registered onto the surface
    reg = sc.place_partial_cloud(shifted, pose_mesh_to_camera=None, target_points_m=surface)
    assert reg.method == "icp"
    assert sc.vertex_distances_mm(reg.points_m, surface).mean() < 3.0


def test_latest_worker_drops_stale_requests():
    from corepp_viewer.workers import LatestWorker

    seen = []

    def slow(v):
        time.sleep(0.05)
        seen.append(v)

    w = LatestWorker(slow)
    for v in range(20):
        w.submit(v)
    assert w.wait_idle(5)
    w.close()
    assert seen[-1] == 19 and len(seen) < 5


def test_band_chart_marks_the_best_band():
    import pandas as pd

    from corepp_viewer import charts

    bands = pd.DataFrame({"band": ["0-100", "100-150", "150-200"] * 2, "method": ["corepp"] * 3 + ["core"] * 3,
                          "n_frames": [3, 4, 0] * 2, "n": [3, 4, 0, 2, 4, 0],
                          "rmse_ml": [9.0, 4.0, math.nan, 12.0, 8.0, math.nan]})
    assert charts.best_band(bands) == "100-150"
    fig = charts.band_figure(bands, ("corepp", "core"))
    assert [t.name for t in fig.data][:2] == ["CoRe++", "CoRe"]
    assert fig.layout.annotations[0].x == "100-150"
    assert [t for t in fig.data if t.name == "frames"][0].text == ("3/3", "4/4", "0")
    counts = [a for a in fig.layout.annotations if a.text in ("3/3", "4/4", "0")]
    assert len(counts) == 3 and all(a.textangle == -90 for a in counts)  # upright they ran together
    assert fig.layout.title.y < 0.97 and fig.layout.title.yanchor == "top"  # not cut by the panel's edge


def test_vertex_coloured_meshes_are_not_metallic():
    """glTF's default material is fully metallic: without an environment map such a mesh rendered black."""
    import io
    import json

    import trimesh

    from corepp_viewer.nodes import vertex_colored_mesh

    m = trimesh.creation.icosphere(subdivisions=1)
    glb = io.BytesIO()
    vertex_colored_mesh(m.vertices, m.faces, np.zeros((len(m.vertices), 3), np.uint8)).export(glb, file_type="glb")
    data = glb.getvalue()
    doc = json.loads(data[20:20 + int.from_bytes(data[12:16], "little")])
    prim = doc["meshes"][0]["primitives"][0]
    assert {"COLOR_0", "NORMAL"} <= set(prim["attributes"])
    assert doc["materials"][prim["material"]]["pbrMetallicRoughness"]["metallicFactor"] == 0.0


def test_comparison_meshes_are_first_light_then_detailed(app, monkeypatch):
    """The Comparison tab draws each neural completion with the star mesher's mesh at once, says "refining…" and
    shows the readout while the detailed mesh is still being made (on its own worker), then swaps in the
    detailed mesh with its own distance-to-GT colours; the volume, metrics and label stay the star mesher's."""
    import threading

    from viewer_helpers import session_for

    import corepp_viewer.frames as frames_mod
    from corepp_viewer.scene import DISPLAY_MAX_FACES
    from corepp_viewer.workers import LruCache

    st = app.state
    monkeypatch.setattr(st.frames, "detailed", LruCache(64))  # no frame refined yet
    release, real = threading.Event(), frames_mod.detailed_mesh

    def held(completer, latent):  # the detailed mesher, held until the test has seen the star meshes
        assert release.wait(120)
        return real(completer, latent)

    monkeypatch.setattr(frames_mod, "detailed_mesh", held)
    s = session_for(app)
    drawn: list[dict[str, bool]] = []
    draw = s.comparison.draw

    def spy(frame, results):
        drawn.append({m: r.detail for m, r in results.items() if m in ("core", "corepp")})
        draw(frame, results)

    s.comparison.draw = spy
    try:
        assert s.frame_worker.wait_idle(180) and not s.frame_worker.errors
        frame = st.frames_by_name[s.frame_name]
        tuber = st.tuber(frame.tuber_id)
        star = {m: st.frames.result(frame, tuber, m) for m in ("core", "corepp")}
        assert all(frames_mod.refinable(r) for r in star.values()), {m: r.reason for m, r in star.items()}
        s.redraw()  # drawn again while the detailed meshes are held back: the star ones, and the readout
        assert s.frame_worker.wait_idle(120) and drawn[-1] == {"core": False, "corepp": False}
        assert "refining…" in s.comparison.detail_md.content
        assert f"{star['corepp'].volume_ml:.1f}" in s.tubers.readout.metrics.content
        release.set()
        assert s.wait_idle(300) and not s.detail_worker.errors
        assert drawn[-1] == {"core": True, "corepp": True}
        assert "refining" not in s.comparison.detail_md.content and "Detailed meshes" in s.comparison.detail_md.content
        for m, light in star.items():
            detailed = st.frames.peek_detailed(frame, m)
            assert detailed is not None and detailed.detail and 0 < len(detailed.mesh.faces) <= DISPLAY_MAX_FACES
            v0, v1 = np.asarray(light.mesh.vertices), np.asarray(detailed.mesh.vertices)
            assert v0.shape != v1.shape or not np.allclose(v0, v1)  # another mesh ...
            assert detailed.volume_ml == light.volume_ml and detailed.metrics == light.metrics  # ... same numbers
            assert detailed.vertex_distance_mm is not None and light.vertex_distance_mm is not None
            assert len(detailed.vertex_distance_mm) == len(detailed.mesh.vertices)  # its own colours
            assert float(np.median(detailed.vertex_distance_mm)) < 50
            assert s.labels[f"/compare/{m}_label"].endswith(f"{light.volume_ml:.1f} ml")
            assert f"/compare/{m}" in s.visible_nodes()
    finally:
        release.set()
        s.close()


def test_the_latent_stops_are_prefetched_before_any_page_asks(viewer_data, viewer_assets, tmp_path):  # noqa: F811
    """Once the dataset is open the app completes the first frame a page shows (loading every model), then
    meshes the Latent tab's default stops, light and detailed, in the background, so neither the first readout
    nor the tab's first visit waits for them (it took 2-7 s on a fresh server)."""
    from viewer_helpers import wait_for

    from corepp_viewer.app import ViewerApp, ViewerConfig
    from corepp_viewer.interpolation import SLIDER_START_T, T_UNITS, stop_positions
    from corepp_viewer.scene import DISPLAY_MAX_FACES
    from corepp_viewer.tabs.latent import default_endpoints
    from corepp_viewer.tabs.tubers import first_frame

    application = ViewerApp(ViewerConfig(data=viewer_data, results=tmp_path, port=0, evaluate=False)).start()
    try:
        assert application.wait_ready(60)
        st = application.state
        a, b = default_endpoints(st)
        positions = [*stop_positions(), SLIDER_START_T]  # the strip and the slider's first shape
        keys = [(a, b, round(t * T_UNITS), detail) for t in positions for detail in (False, True)]
        assert wait_for(lambda: all(st.interpolation.meshes.peek(k) is not None for k in keys), 180)
        assert not application.sessions  # no page was open
        assert len(st.interpolation.meshes) == len(set(keys))  # not the line: it is meshed on the tab's visit
        # the strip's and the slider's detailed meshes are the decoder's own surface, within the display budget
        detailed = [st.interpolation.peek(a, b, t, detail=True) for t in positions]
        assert all(s is not None and s.detail and len(s.mesh.faces) <= DISPLAY_MAX_FACES for s in detailed)
        for t, shape in zip(positions, detailed):
            light = st.interpolation.peek(a, b, t)
            assert light is not None and not light.detail and shape.volume_ml == light.volume_ml
        # the endpoints' ground truths, decimated for display, are ready too
        assert all(st.frames.display_meshes.peek(t) is not None for t in (a, b))
        # and first of all the frame a page shows first, with every method (its models loaded and warm)
        frame = first_frame(st)
        assert all(st.frames.results.peek((frame.name, m)) is not None for m in st.shown_methods())
        assert st.frames.display_meshes.peek(frame.tuber_id) is not None
    finally:
        application.stop()


def test_the_console_names_the_data_a_prediction_was_made_from(tmp_path):
    from corepp_viewer.app import startup_text

    text = startup_text(tmp_path / "season", tmp_path / "volumes", True)
    assert "built-in demo" not in text and f"data: {tmp_path / 'season'}" in text
    assert f"corepp predict output: {tmp_path / 'volumes'}" in text
    assert startup_text(None, tmp_path, False).startswith("data: built-in demo; results:")


def test_a_resumed_evaluation_says_how_far_it_already_is():
    from corepp_viewer.evaluation import resume_text

    text = resume_text(72, 144)
    assert "72 of 144 frames already done, 72 to go" in text and "evaluating 144 frames" not in text
    assert resume_text(0, 144).startswith("evaluating 144 frames")


# ---------------------------------------------------------------------------------------------- the app
def test_serves_at_once_and_prints_url(viewer_data, viewer_assets, tmp_path):
    from corepp_viewer.app import ViewerApp, ViewerConfig

    t0 = time.perf_counter()
    application = ViewerApp(ViewerConfig(data=viewer_data, results=tmp_path, port=0, evaluate=False)).start()
    try:
        serving_s = time.perf_counter() - t0
        assert application.url.startswith("http://127.0.0.1:")
        assert serving_s < 10
        assert application.wait_ready(30)
    finally:
        application.stop()


def test_session_shows_the_frame_and_all_layers(session, app):
    st = app.state
    assert session.frame_name in st.frames_by_name
    assert session.tuber_id == st.frames_by_name[session.frame_name].tuber_id
    visible = session.visible_nodes()
    assert {"/compare/partial", "/compare/gt", "/compare/gt_label", "/compare/core_label",
            "/compare/corepp_label"} <= visible
    tuber = st.tuber(session.tuber_id)
    assert session.labels["/compare/gt_label"] == f"ground truth {tuber.volume_ml:.1f} ml"
    frame = st.frames_by_name[session.frame_name]
    r = st.frames.result(frame, tuber, "corepp")
    expected = f"CoRe++ {r.volume_ml:.1f} ml" if r.volume_ml is not None else "CoRe++ failed"
    assert session.labels["/compare/corepp_label"].startswith(expected)
    if r.mesh is not None:
        assert "/compare/corepp" in visible
    assert session.comparison.placement_method == "pose"  # synthetic frames carry their true pose
    assert session.frame.img_rgb.image.shape[2] == 3 and session.frame.img_rgb.image.shape[1] <= 480
    assert session.frame.img_net_rgb.image.shape == (304, 304, 3)
    text = session.tubers.readout.metrics.content
    assert "| volume ml |" in text and "| true ml |" in text and "computed now" in text


def test_layer_toggles_and_layout(session):
    cmp = session.comparison
    cmp.layer["core"].value = False
    cmp.layer["partial"].value = False
    assert session.wait_idle(60)
    visible = session.visible_nodes()
    assert "/compare/core" not in visible and "/compare/core_label" not in visible
    assert "/compare/partial" not in visible and "/compare/gt" in visible
    cmp.layer["core"].value = True
    cmp.layer["partial"].value = True
    cmp.layout.value = "overlaid"
    assert session.wait_idle(60)
    assert np.allclose(session.nodes["/compare/gt"].position, 0)
    cmp.layout.value = "side by side"
    cmp.wireframe.value = True
    assert session.wait_idle(60)
    assert session.nodes["/compare/gt"].position[0] < 0
    if "/compare/corepp" in session.nodes:
        assert session.nodes["/compare/corepp"].wireframe is True
    cmp.wireframe.value = False
    assert session.wait_idle(60)


def test_frame_slider_and_worst_frame(session, app):
    tuber = app.state.tuber(session.tuber_id)
    session.tubers.frame_slider.value = len(tuber.frames)  # counts 1..n
    assert session.wait_idle(120)
    assert session.frame_name == tuber.frames[-1].name == session.frame.frame_name
    assert f"frame **{tuber.frames[-1].frame_key}**" in session.tubers.frame_info.content


def test_results_table_sorts_worst_first_and_fills_the_charts(session, app):
    st = app.state
    st.set_results(_results_table(app))
    session._refresh_tables()
    rows = st.results.rows[st.results.rows["method"] == "corepp"]
    per_tuber = rows.groupby("tuber_id")["abs_error_ml"].mean()
    expected = list(per_tuber.sort_values(ascending=False).index)
    tubers = session.tubers
    assert tubers.tuber_order() == expected
    tubers.sort_by.value = "volume"
    vols = {t.tuber_id: t.volume_ml for t in st.tubers}
    assert tubers.tuber_order() == sorted(vols, key=lambda k: -vols[k])
    tubers.cultivar.value = "Beta"
    assert all(st.tuber(t).cultivar == "Beta" for t in tubers.tuber_order())
    tubers.cultivar.value = "all"
    tubers.sort_by.value = "error"
    worst = expected[0]
    tubers.select_tuber(worst)
    tubers.select_worst_frame()
    assert session.wait_idle(120)
    frames = rows[rows["tuber_id"] == worst]
    assert session.frame_name == frames.loc[frames["abs_error_ml"].idxmax(), "frame"]
    assert "results table" in tubers.readout.metrics.content
    fig = session.regions.band_plot.figure
    assert {t.name for t in fig.data} >= {"CoRe++", "CoRe", "Linear regression"}
    assert "Best CoRe++ band" in session.regions.size_md.content
    assert "Cultivars" in session.regions.cultivar_md.content


def test_latent_tab_shows_the_seven_stops_and_the_slider(session, app):
    from corepp_viewer.interpolation import stop_positions

    session.show_tab("Latent")  # the tab in front decides what the 3D view shows
    assert session.wait_idle(180)
    lat = session.latent
    visible = session.visible_nodes()
    assert not any(n.startswith("/compare/") for n in visible)
    stops = {f"/latent/strip/stop_{k}_label" for k in range(7)}
    assert {"/latent/gt_a", "/latent/gt_b", "/latent/label"} | stops <= visible
    by_vol = sorted(app.state.tubers, key=lambda t: t.volume_ml)
    assert (lat.end_a.value, lat.end_b.value) == (by_vol[0].tuber_id, by_vol[-1].tuber_id)
    assert [s.t for s in lat.strip.stops] == stop_positions(7)
    for k, s in enumerate(lat.strip.stops):  # each stop labelled with its own volume, side by side
        expected = f"{s.volume_ml:.1f} ml" if s.volume_ml is not None else "failed"
        assert session.labels[f"/latent/strip/stop_{k}_label"].endswith(expected)
        assert expected.split()[0] in lat.strip_md.content
    xs = [float(np.asarray(session.nodes[f"/latent/strip/stop_{k}_label"].position) @ lat.nodes.side)
          for k in range(7)]
    assert xs == sorted(xs) and xs[0] < 0 < xs[-1]
    labels = []
    for t in (0.0, 1.0):
        lat.t_slider.value = t
        assert session.wait_idle(120)
        assert lat.shape.latent_t == t
        labels.append(session.labels["/latent/label"])
        assert labels[-1].startswith(f"t = {t:.2f}:")
    assert labels[0] != labels[1]
    if lat.strip.stops[0].volume_ml is not None:  # the slider at t = 0 is the strip's first stop
        assert labels[0].endswith(f"{lat.strip.stops[0].volume_ml:.1f} ml")
    lat.show_ends.value = False
    assert "/latent/gt_a" not in session.visible_nodes()
    lat.show_ends.value = True
    session.show_tab("Comparison")
    visible = session.visible_nodes()
    assert "/compare/gt" in visible and not any(n.startswith("/latent/") for n in visible)


def test_latent_play_sweeps_t_and_the_strip_png_downloads(session, app, monkeypatch):
    from corepp_viewer.tabs import latent as latent_tab

    monkeypatch.setattr(latent_tab, "PLAY_INTERVAL_S", 0.01)
    session.show_tab("Latent")
    lat = session.latent
    lat.t_slider.value = 0.3
    assert session.wait_idle(120)
    seen = []
    lat.t_slider.on_update(lambda _: seen.append(lat.t_slider.value))
    lat.toggle_play()
    assert lat.wait_play(120) and session.wait_idle(120)
    assert lat.shape.latent_t == 1.0 and lat.play_button.label == "Play"
    assert seen[0] == 0.0 and seen[-1] == 1.0 and len(seen) > 10
    lat.save_strip_png()
    name, content = session.client.downloads[-1]
    assert name == f"latent_strip_{lat.end_a.value}_to_{lat.end_b.value}.png" and content[:8] == b"\x89PNG\r\n\x1a\n"
    render = session.client.renders[-1]
    assert render["transport_format"] == "png" and render["width"] > render["height"]
    assert "/latent/mesh" in session.visible_nodes()  # the slider row is back after the render
    session.show_tab("Tubers")


def test_exports_mesh_and_csv(session, app):
    session.tubers.download_csv()
    name, content = session.client.downloads[-1]
    assert name == "corepp_results.csv" and content.decode().startswith("tuber_id,")
    session.tubers.download_mesh()
    r = app.state.frames.results.peek((session.frame_name, "corepp"))
    if r is not None and r.mesh is not None:
        name, content = session.client.downloads[-1]
        assert name == f"{session.frame_name}_corepp.ply" and content.startswith(b"ply")
    else:
        assert session.client.notifications


def test_two_clients_keep_their_own_selection(app, session):
    from viewer_helpers import session_for

    other = session_for(app)
    try:
        assert other.wait_idle(120)
        ids = other.tubers.tuber_order()
        target = next(t for t in ids if t != session.tuber_id)
        before = session.tuber_id
        other.tubers.select_tuber(target)
        assert other.wait_idle(120)
        assert other.tuber_id == target and session.tuber_id == before
    finally:
        other.close()


def test_failed_model_shows_reason_not_crash(viewer_data, tmp_path, monkeypatch):
    from viewer_helpers import session_for

    from corepp_viewer.app import ViewerApp, ViewerConfig

    monkeypatch.setenv("COREPP_ASSETS", str(tmp_path / "no_weights"))
    application = ViewerApp(ViewerConfig(data=viewer_data, results=tmp_path / "r", port=0, evaluate=False)).start()
    try:
        assert application.wait_ready(30)
        s = session_for(application)
        assert s.wait_idle(60) and not s.frame_worker.errors
        assert s.labels["/compare/corepp_label"].startswith("CoRe++ failed: cannot load the corepp model")
        assert "/compare/gt" in s.visible_nodes() and "/compare/partial" in s.visible_nodes()
        s.show_tab("Latent")
        assert s.wait_idle(60) and not s.latent.shape.worker.errors
        assert "failed" in s.labels["/latent/label"]
        assert s.labels["/latent/strip/stop_0_label"] == "0: failed"
        s.close()
    finally:
        application.stop()


def test_cli_rejects_missing_data_folder(tmp_path, capsys):
    from corepp_viewer.app import main

    assert main(["--data", str(tmp_path / "nope")]) == 1
    assert "does not exist" in capsys.readouterr().err


@pytest.mark.slow
def test_background_evaluation_fills_the_table(viewer_data, viewer_assets, tmp_path):
    from corepp_viewer.app import ViewerApp, ViewerConfig

    application = ViewerApp(ViewerConfig(data=viewer_data, results=tmp_path, port=0, chamfer_points=5000)).start()
    try:
        deadline = time.monotonic() + 600
        while not application.state.progress.done and time.monotonic() < deadline:
            time.sleep(0.5)
        st = application.state
        assert st.progress.percent == 100 and st.results is not None and not st.error
        assert st.results.frames_evaluated() == N_TEST * FRAMES and st.results_complete()
        assert (tmp_path / "frames.parquet").is_file()
    finally:
        application.stop()


def test_demo_and_results_folders_live_in_the_cache(tmp_path, monkeypatch):
    from corepp import __version__
    from corepp_viewer.demo import DemoConfig, demo_dir, results_dir_for

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert demo_dir() == tmp_path / "corepp" / f"demo-{__version__}-{DemoConfig.seed}"
    assert demo_dir(DemoConfig(tubers=2, frames_per_tuber=3)).name.endswith("-2x3")
    a, b = results_dir_for(tmp_path / "a", "test"), results_dir_for(tmp_path / "b", "test")
    assert a != b and a.parent == tmp_path / "corepp" / "results"
    assert results_dir_for(tmp_path / "a", "test") == a  # stable: a restart resumes the same rows


@pytest.mark.slow
def test_demo_dataset_is_generated_once(tmp_path, monkeypatch):
    from corepp.data import open_dataset
    from corepp_viewer.demo import DemoConfig, ensure_demo_dataset

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    config = DemoConfig(tubers=1, frames_per_tuber=2, seed=5)
    seen = []
    root = ensure_demo_dataset(config, progress=lambda p, text: seen.append(p))
    tubers = open_dataset(root).tubers(split="test")
    assert len(tubers) == 1 and len(tubers[0].frames) == 2
    stamp = (root / ".complete").stat().st_mtime
    assert ensure_demo_dataset(config) == root and (root / ".complete").stat().st_mtime == stamp


def test_a_follow_up_job_never_replaces_a_newer_request():
    """The latent slider's "draw it finer at rest" job is submitted only when nothing newer waits: replacing a
    newer slider value lost it (a load test ended on an older t)."""
    import threading

    from corepp_viewer.workers import LatestWorker

    seen, gate = [], threading.Event()

    def fn(v):
        gate.wait(5)
        seen.append(v)

    w = LatestWorker(fn)
    w.submit("first")
    time.sleep(0.1)  # the worker is busy with "first"
    w.submit("newer")
    assert not w.submit_if_idle("follow-up")  # "newer" waits: the follow-up is dropped
    gate.set()
    assert w.wait_idle(5)
    assert seen == ["first", "newer"]
    assert w.submit_if_idle("follow-up") and w.wait_idle(5) and seen[-1] == "follow-up"
    w.close()
