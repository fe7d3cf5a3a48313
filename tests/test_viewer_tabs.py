"""Each tab component of the viewer on its own: built from ``(client, state, ...)`` on a browserless client,
driven through its handles, checked through what it shows. No model runs here: completions, interpolation
shapes and result rows are made up (the whole app with the real models is tested in ``test_viewer``).
"""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
import trimesh
from test_viewer import viewer_data  # noqa: F401  (session fixture)
from test_viewer_results import _predict_output, _rows
from viewer_helpers import HeadlessClient

from corepp.data import open_dataset
from corepp.errors import CoreppError
from corepp.records import MeshTraits
from corepp_viewer import results as rs
from corepp_viewer import scene as sc
from corepp_viewer.config import ViewerConfig
from corepp_viewer.frames import FrameResult
from corepp_viewer.interpolation import LatentShape, stop_positions
from corepp_viewer.nodes import SceneNodes
from corepp_viewer.serve import start_viser
from corepp_viewer.state import SharedState
from corepp_viewer.tabs import TabBar
from corepp_viewer.tabs.comparison import ComparisonTab
from corepp_viewer.tabs.frame import FrameTab
from corepp_viewer.tabs.latent import LatentTab
from corepp_viewer.tabs.regions import RegionsTab
from corepp_viewer.tabs.tubers import TubersTab, first_frame


@pytest.fixture(scope="module")
def server():
    s = start_viser("127.0.0.1", 0, verbose=False)
    yield s
    s.stop()


@pytest.fixture
def client(server):
    return HeadlessClient(server)


def _no_models(*_, **__):
    raise CoreppError("no models in these tests")


def _state(data, results_dir, *, rows: bool = True) -> SharedState:
    st = SharedState(ViewerConfig(evaluate=False), results_dir=results_dir)
    st.models.completer = _no_models  # type: ignore[method-assign]
    st.set_dataset(open_dataset(data))
    if rows:
        st.set_results(rs.ResultsTable.from_rows(_rows(st.tubers, failed_tuber=st.tubers[0].tuber_id),
                                                 st.frame_index))
    return st


@pytest.fixture
def state(viewer_data, tmp_path):  # noqa: F811
    return _state(viewer_data, tmp_path / "res")


@pytest.fixture
def predict_state(viewer_data, tmp_path):  # noqa: F811
    """A predict output over a dataset that has ground truth: the viewer must still show none."""
    probe = [t for t in open_dataset(viewer_data).tubers(split="test") if t.frames]
    return _state(viewer_data, _predict_output(tmp_path / "pred", probe), rows=False)


def _sphere(radius_m: float) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=2, radius=radius_m)


# ---------------------------------------------------------------------------------------------- tab bar
def test_tab_bar_shows_one_folder_and_says_which(client):
    seen = []
    bar = TabBar(client.gui, ("A", "B", "C"), seen.append)
    assert [f.visible for f in bar.folders.values()] == [True, False, False] and bar.current == "A"
    bar.show("C")
    assert [f.visible for f in bar.folders.values()] == [False, False, True] and seen == ["C"]
    with pytest.raises(ValueError, match="no tab 'D'"):
        bar.show("D")


# ---------------------------------------------------------------------------------------------- Tubers
def test_tubers_tab_lists_worst_first_and_selects_the_worst_frame(client, state):
    picked = []
    tab = TubersTab(client, state, on_frame=picked.append)
    tab.refresh()
    table = state.results.rows
    corepp = table[table["method"] == "corepp"]
    errs = corepp.groupby("tuber_id")["abs_error_ml"].mean()
    assert tab.tuber_order() == list(errs.sort_values(ascending=False).index)
    assert tab.tuber_order()[-1] == state.tubers[0].tuber_id  # every CoRe++ row failed: no error, listed last
    worst = tab.tuber_order()[0]
    frames = corepp[corepp["tuber_id"] == worst]
    assert picked[-1].name == frames.loc[frames["abs_error_ml"].idxmax(), "frame"] == tab.frame_name
    tab.frame_slider.value = 1  # the slider counts 1..n, as the text under it does
    assert picked[-1].name == state.tuber(worst).frames[0].name and "(1 of " in tab.frame_info.content
    n = len(state.tuber(worst).frames)
    assert (tab.frame_slider.min, tab.frame_slider.max) == (1, n)
    tab.frame_slider.value = n
    assert picked[-1].name == state.tuber(worst).frames[-1].name and f"({n} of {n}," in tab.frame_info.content
    tab.select_worst_frame()
    assert picked[-1].name == frames.loc[frames["abs_error_ml"].idxmax(), "frame"]
    assert tab.frame_info.content.count("of") and f"({int(tab.frame_slider.value)} of {n}," in tab.frame_info.content
    # a tuber without a CoRe++ error (every CoRe++ row failed): Worst frame says so, and shows a frame
    before = len(client.notifications)
    tab.select_tuber(state.tubers[0].tuber_id)
    tab.select_worst_frame()
    assert len(client.notifications) == before + 1 and client.notifications[-1][0] == "No worst frame yet"
    assert picked[-1].tuber_id == state.tubers[0].tuber_id
    tab.size.value = state.tuber_summary()["size_class"].iloc[0]
    assert all(state.tuber_summary().set_index("tuber_id").loc[t, "size_class"] == tab.size.value
               for t in tab.tuber_order())
    tab.download_csv()
    assert client.downloads[-1][0] == "corepp_results.csv"
    assert client.download_options[-1].get("save_immediately") is True  # a download, not a toast with a link


def test_tubers_tab_of_a_prediction_sorts_by_predicted_volume_and_hides_ground_truth(client, predict_state):
    picked = []
    tab = TubersTab(client, predict_state, on_frame=picked.append)
    tab.refresh()
    assert tab.sort_by.options == ("predicted volume", "cultivar", "id")
    assert not tab.size.visible and not tab.worst_button.visible
    volumes = predict_state.tuber_summary().set_index("tuber_id")["predicted_volume_ml"]
    assert tab.tuber_order() == list(volumes.sort_values(ascending=False).index)
    assert all("ml predicted" in label and "|err|" not in label for label in tab.tuber.options)
    frame = picked[-1]
    results = {m: FrameResult(m, "ok", "", 101.0) for m in rs.TABLE_METHODS}
    tab.readout.show(frame, results, "pose")
    text = tab.readout.metrics.content
    assert "| volume ml |" in text and "results table" in text
    assert not any(k in text for k in ("true ml", "error ml", "Chamfer", "F-score", "true volume"))
    # the per-tuber figure of the list is named as such beside the frame's own
    per_tuber = predict_state.tuber_summary().set_index("tuber_id").loc[frame.tuber_id, "predicted_volume_ml"]
    assert f"{per_tuber:.1f} ml predicted** (per tuber" in text and "computed now" not in text


def test_prediction_shows_only_its_own_methods(client, predict_state, tmp_path):
    """A prediction of CoRe++ alone: the readout and the comparison show CoRe++ only, nothing "computed now"."""
    import pandas as pd

    path = predict_state.results_dir / rs.PREDICT_FRAMES
    rows = pd.read_parquet(path)
    rows[rows["method"] == "corepp"].to_parquet(path)
    predict_state.set_results(predict_state.read_predict_rows())
    assert predict_state.shown_methods() == ("corepp",)
    tab = TubersTab(client, predict_state, on_frame=lambda f: None)
    tab.refresh()
    frame = predict_state.tuber(tab.tuber_id).frames[0]
    tab.readout.show(frame, {"corepp": FrameResult("corepp", "ok", "", 101.0)}, "pose")
    assert "CoRe++" in tab.readout.metrics.content and "| CoRe |" not in tab.readout.metrics.content
    assert "Linear" not in tab.readout.metrics.content and "computed now" not in tab.readout.metrics.content
    nodes = SceneNodes(client, "/cmp_pred", up=predict_state.up_vector(), visible=True)
    cmp = ComparisonTab(client, predict_state, nodes, on_change=lambda: None)
    cmp.draw(frame, {"corepp": FrameResult("corepp", "ok", "", 101.0, mesh=_sphere(0.03))})
    assert nodes.labels["/cmp_pred/core_label"] == "CoRe: not in this prediction"


def test_readout_says_computing_for_a_frame_without_rows(client, viewer_data, tmp_path):  # noqa: F811
    st = _state(viewer_data, tmp_path / "res", rows=False)
    tab = TubersTab(client, st, on_frame=lambda f: None)
    frame = st.tubers[0].frames[0]
    assert tab.readout.show_computing(frame)
    assert "computing CoRe++, CoRe, Linear regression" in tab.readout.metrics.content
    st.set_results(rs.ResultsTable.from_rows(_rows(st.tubers), st.frame_index))
    assert not tab.readout.show_computing(frame)  # the table has its rows: nothing to wait for


def test_readout_fills_in_method_by_method(client, viewer_data, tmp_path):  # noqa: F811
    """A frame without rows shows CoRe++'s numbers as soon as it is completed, the other methods "computing…"
    until theirs are (the whole readout waited for all three before: 1.7 s warm here, CoRe++ alone ~1 s)."""
    st = _state(viewer_data, tmp_path / "res", rows=False)
    tab = TubersTab(client, st, on_frame=lambda f: None)
    frame = st.tubers[0].frames[0]
    tab.readout.show(frame, {"corepp": FrameResult("corepp", "ok", "", 101.25)}, "pose")
    table = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]]
             for line in tab.readout.metrics.content.splitlines() if line.startswith("| ")}
    assert table[""] == ["CoRe++", "CoRe", "Linear regression"]
    assert table["status"] == ["ok", "computing…", "computing…"] and table["volume ml"][0] == "101.2"
    assert table["source"] == ["computed now", "computing now", "computing now"]


def test_first_frame_is_the_one_a_new_page_shows(client, state):
    """The frame the app completes at start is the one the Tubers tab selects first (worst-first list, its
    worst frame)."""
    shown = []
    tab = TubersTab(client, state, on_frame=shown.append)
    tab.refresh()
    assert shown and first_frame(state) == shown[0]
    assert shown[0].name == state.tuber_summary().set_index("tuber_id").loc[tab.tuber_id, "worst_frame"]


def _traits(label: str, sphericity: float) -> MeshTraits:
    return MeshTraits(label=label, year="2023", volume_ml=None, minor_axis_cm=4.0, middle_axis_cm=5.0,
                      major_axis_cm=7.0, area_cm2=None, aspect_ratio=1.4, volume_surface_ratio=None,
                      sphericity=sphericity, convexity=0.98, line=2)


def test_tubers_tab_filters_by_a_mesh_trait_and_counts_the_tubers_without_it(client, state, predict_state):
    """A trait (mesh_traits.csv) narrows the list to a range; tubers without the trait are counted as hidden,
    not dropped silently; without traits (the synthetic sets) or ground truth (a prediction) there is no filter."""
    synthetic = TubersTab(client, state, on_frame=lambda f: None)
    assert not synthetic.traits.dropdown.visible  # synthetic: no mesh_traits.csv
    assert not TubersTab(client, predict_state, on_frame=lambda f: None).traits.dropdown.visible
    spheric = {t.tuber_id: 0.60 + 0.03 * k for k, t in enumerate(state.tubers[1:])}  # the first has no traits
    state.tubers = [dataclasses.replace(t, traits=_traits(t.tuber_id, spheric[t.tuber_id]))
                    if t.tuber_id in spheric else t for t in state.tubers]
    tab = TubersTab(client, state, on_frame=lambda f: None)
    tab.refresh()
    assert tab.traits.dropdown.visible and "sphericity" in tab.traits.dropdown.options and not tab.traits.range.visible
    everyone = set(tab.tuber_order())
    tab.traits.dropdown.value = "sphericity"
    assert tab.traits.range.visible and tab.traits.column() == "sphericity"
    lo, hi = tab.traits.range.value
    assert lo <= min(spheric.values()) and hi >= max(spheric.values())
    assert set(tab.tuber_order()) == set(spheric)  # the whole range: all but the tuber without traits
    assert "1 without it hidden" in tab.traits.md.content
    tab.traits.range.value = (0.62, 0.67)
    want = {tid for tid, v in spheric.items() if 0.62 <= v <= 0.67}
    assert want and set(tab.tuber_order()) == want and tab.tuber_id in want
    assert f"{len(want)} tuber(s) listed with sphericity 0.62-0.67" in tab.traits.md.content
    tab.traits.dropdown.value = "none"
    assert set(tab.tuber_order()) == everyone and not tab.traits.range.visible


def test_readout_lists_every_stage_and_dashes_the_missing_ones(client, state):
    """Stages add up to the total (loading is listed), and a stage a method lacks reads "–", not "0.0"."""
    from corepp_viewer import charts

    rows = {"corepp": {"status": "ok", "volume_ml": 100.0, "load_ms": 700.0, "preprocess_ms": 20.0,
                       "encoder_ms": 30.0, "decoder_ms": 40.0, "meshing_ms": 35.0, "volume_ms": 5.0, "total_ms": 830.0},
            "linear": {"status": "ok", "volume_ml": 90.0, "load_ms": 700.0, "preprocess_ms": 20.0, "encoder_ms": 0.0,
                       "decoder_ms": 0.0, "meshing_ms": 0.0, "volume_ms": 1.0, "total_ms": 721.0}}
    text = charts.metrics_markdown(rows, 95.0)
    cells = {line.split("|")[1].strip(): [c.strip() for c in line.split("|")[2:-1]] for line in text.splitlines()
             if line.startswith("| ") and not line.startswith("| |")}
    assert cells["load ms"] == ["700.0", "700.0"]
    assert cells["encoder ms"] == ["30.0", "–"]
    assert cells["decoder ms"] == ["40.0", "–"] and cells["meshing ms"] == ["35.0", "–"]
    stages = [k for k in cells if k.endswith(" ms") and k != "total ms"]
    for j, m in enumerate(rows):
        listed = sum(float(cells[k][j]) for k in stages if cells[k][j] != "–")
        assert abs(listed - float(cells["total ms"][j])) < 0.5, m


# ---------------------------------------------------------------------------------------------- Frame
def test_frame_tab_shows_the_images_and_says_why_not(client, state, tmp_path):
    tab = FrameTab(client, state)
    frame = state.tubers[0].frames[0]
    tab.show(frame)
    assert tab.img_rgb.image.shape[1] <= 480 and tab.img_net_rgb.image.shape == (304, 304, 3)
    lo, hi = tab.depth_range_mm  # the depth image has a colour scale, spanning this frame's depths
    assert 0 < lo < hi and tab.depth_scale.image.shape[1] == 320
    assert tab.frame_name == frame.name and "failed" not in tab.notes.content
    broken = dataclasses.replace(frame, frame_key="999", rgb_path=tmp_path / "missing_rgb_999.png")
    tab.show(broken)
    assert tab.notes.content.startswith("**cannot read this frame:**")


# ---------------------------------------------------------------------------------------------- Comparison
def test_comparison_tab_draws_side_by_side_or_overlaid(client, state, monkeypatch):
    monkeypatch.setattr(sc, "DISPLAY_MAX_FACES", 500)  # the tiny ground truths have 1,280 triangles
    nodes = SceneNodes(client, "/cmp_test", up=state.up_vector(), visible=True)
    changes = []
    tab = ComparisonTab(client, state, nodes, on_change=lambda: changes.append(1))
    frame = state.tubers[0].frames[0]
    results = {"core": FrameResult("core", "ok", "", 80.0, mesh=_sphere(0.03)),
               "corepp": FrameResult("corepp", "failed", "no grid point is inside the shape")}
    tab.draw(frame, results)
    assert {"/cmp_test/gt", "/cmp_test/core", "/cmp_test/partial", "/cmp_test/corepp_label"} <= nodes.visible_names()
    assert nodes.labels["/cmp_test/core_label"] == "CoRe 80.0 ml"
    assert nodes.labels["/cmp_test/corepp_label"].startswith("CoRe++ failed: no grid point")
    # side by side, every layer has its own slot (the partial cloud hides no completion), the row centred
    x = {k: float(np.asarray(nodes.nodes[f"/cmp_test/{k}"].position) @ nodes.side) for k in ("partial", "gt", "core")}
    assert x["partial"] < x["gt"] < x["core"] and tab.slot_order() == ("partial", "gt", "core", "corepp")
    assert abs(x["partial"] + x["core"] + tab.step_m(tab.extent_m)) < 1e-9
    assert nodes.labels["/cmp_test/partial_label"].startswith("partial cloud")
    # the legend is shown only while the completions are coloured by distance
    assert tab.legend.visible and tab.legend_text.visible and not tab.solid_note.visible
    for handle, value, back in ((tab.wireframe, True, False), (tab.opacity, 0.5, 1.0), (tab.color_mode, "solid",
                                                                                       "distance to GT")):
        handle.value = value
        assert not tab.legend.visible and not tab.legend_text.visible and tab.solid_note.visible, handle.label
        handle.value = back
        assert tab.legend.visible
    # the camera frames the row: every slot inside the picture, left of the control panel, the row wide
    view = tab.home_view(1400 / 860, 1.0)
    world = sc.rotation_matrix(sc.quat_to_z(nodes.up))
    us = []
    for k in tab.slot_order():  # each slot's label (the failed CoRe++ has no mesh, but its label)
        z, u, _ = _project(view.wxyz, view.position, view.fov_rad, 1400, 860,
                           world @ np.asarray(nodes.nodes[f"/cmp_test/{k}_label"].position))
        assert z > 0
        us.append(u)
    assert len(us) == 4 and us == sorted(us)
    assert 0.08 * 1400 < min(us) and max(us) < 0.68 * 1400 and max(us) - min(us) > 0.35 * 1400, us
    changes.clear()
    # the ground truth is drawn decimated to the display budget (its metrics use the full mesh)
    full = state.frames.gt_mesh(state.tuber(frame.tuber_id))
    assert len(nodes.nodes["/cmp_test/gt"].faces) <= 500 < len(full.faces)
    assert tab.placement_method == "pose"
    tab.layer["gt"].value = False
    tab.layout.value = "overlaid"
    assert len(changes) == 2
    tab.draw(frame, results)
    assert "/cmp_test/gt" not in nodes.visible_names()
    assert np.allclose(nodes.nodes["/cmp_test/gt"].position, 0)


def test_comparison_tab_of_a_prediction_has_no_ground_truth(client, predict_state):
    nodes = SceneNodes(client, "/cmp_pred", up=predict_state.up_vector(), visible=True)
    tab = ComparisonTab(client, predict_state, nodes, on_change=lambda: None)
    assert not tab.layer["gt"].visible and not tab.color_mode.visible
    frame = predict_state.tubers[0].frames[0]
    tab.draw(frame, {"corepp": FrameResult("corepp", "ok", "", 90.0, mesh=_sphere(0.03))})
    assert not any("gt" in n for n in nodes.nodes) and "/cmp_pred/corepp" in nodes.visible_names()


# ---------------------------------------------------------------------------------------------- Latent
class FakeInterpolation:
    """Spheres that grow along the line (volume = the sphere's), instantly; detailed ones take ``detail_s``."""

    def __init__(self, detail_s: float = 0.0):
        self.prefilled = []
        self.asked: list[tuple[float, bool]] = []
        self.detail_s = detail_s
        self.made: dict[tuple[float, bool], LatentShape] = {}

    def shape_at(self, a, b, t, *, detail=False):
        """Light shapes are icospheres of level 1, detailed ones of level 2 (the same volume)."""
        self.asked.append((t, detail))
        if detail:
            time.sleep(self.detail_s)
        mesh = trimesh.creation.icosphere(subdivisions=2 if detail else 1, radius=0.02 + 0.01 * t)
        shape = LatentShape(t, mesh, float(4 / 3 * math.pi * (0.02 + 0.01 * t) ** 3 * 1e6), detail=detail)
        self.made[(t, detail)] = shape
        return shape

    def peek(self, a, b, t, *, detail=False):
        return self.made.get((t, detail))

    def stop(self, a, b, t, *, detail):
        return self.shape_at(a, b, t, detail=detail)

    def prefill(self, a, b):
        self.prefilled.append((a, b))


def _project(view_wxyz, position, fov, width, height, point):
    r = sc.rotation_matrix(view_wxyz)
    p = r.T @ (np.asarray(point) - np.asarray(position))
    f = (height / 2) / math.tan(fov / 2)
    return p[2], f * p[0] / p[2] + width / 2, f * p[1] / p[2] + height / 2


def test_latent_tab_strip_slider_play_and_png(client, state, monkeypatch):
    from corepp_viewer.tabs import latent as latent_module

    monkeypatch.setattr(latent_module, "PLAY_INTERVAL_S", 0.0)
    state.interpolation = FakeInterpolation()
    nodes = SceneNodes(client, "/lat_test", up=state.up_vector(), visible=True)
    strips = []
    tab = LatentTab(client, state, nodes, on_strip=lambda: strips.append(1))
    by_vol = sorted(state.tubers, key=lambda t: t.volume_ml)
    assert (tab.end_a.value, tab.end_b.value) == (by_vol[0].tuber_id, by_vol[-1].tuber_id)
    tab.request(0.25)
    assert tab.shape.worker.wait_idle(30) and not tab.shape.worker.errors
    assert strips == [1] and state.interpolation.prefilled == [(tab.end_a.value, tab.end_b.value)]
    assert [s.t for s in tab.strip.stops] == stop_positions(7)
    volumes = [s.volume_ml for s in tab.strip.stops]
    assert volumes == sorted(volumes)
    labels = [nodes.labels[f"/lat_test/strip/stop_{k}_label"] for k in range(7)]
    assert labels[0] == f"0: {volumes[0]:.1f} ml" and labels[1] == f"1/6: {volumes[1]:.1f} ml"
    assert labels[-1] == f"1: {volumes[-1]:.1f} ml"
    xs = [float(np.asarray(nodes.nodes[f"/lat_test/strip/stop_{k}"].position) @ nodes.side) for k in range(7)]
    assert np.allclose(np.diff(xs), tab.strip.spacing_m) and abs(sum(xs)) < 1e-9  # evenly spaced, centred
    assert nodes.labels["/lat_test/label"] == f"t = 0.25: {FakeInterpolation().shape_at('', '', 0.25).volume_ml:.1f} ml"
    assert all(f"{v:.1f}" in tab.strip_md.content for v in volumes)
    # the stops are said to be CoRe++ predictions, beside the endpoints' ground truths (which may differ)
    assert "CoRe++ predictions" in tab.strip_md.content
    rows = [[c.strip() for c in line.split("|")[1:-1]] for line in tab.strip_md.content.splitlines()
            if line.startswith("| ")]
    assert rows[0] == ["t", "CoRe++ ml", "ground truth ml"] and len(rows) == 8  # one row per stop
    assert [r[1] for r in rows[1:]] == [f"{v:.1f}" for v in volumes]
    truths = [r[2] for r in rows[1:]]
    assert truths[0] == f"{by_vol[0].volume_ml:.1f}" and truths[-1] == f"{by_vol[-1].volume_ml:.1f}"
    assert not any(truths[1:-1])
    assert nodes.labels["/lat_test/gt_b_label"] == f"{by_vol[-1].tuber_id} ground truth: {by_vol[-1].volume_ml:.1f} ml"
    # play: the slider sweeps 0 -> 1
    seen = []
    tab.t_slider.on_update(lambda _: seen.append(tab.t_slider.value))
    tab.toggle_play()
    assert tab.wait_play(30) and tab.shape.worker.wait_idle(30)
    assert seen[0] == 0.0 and seen[-1] == 1.0 and seen == sorted(seen) and tab.shape.latent_t == 1.0
    # the PNG: rendered by the client with a camera on which every stop lies inside the picture
    tab.save_strip_png()
    name, data = client.downloads[-1]
    assert name == f"latent_strip_{tab.end_a.value}_to_{tab.end_b.value}.png" and data[:4] == b"\x89PNG"
    assert client.download_options[-1].get("save_immediately") is True
    render = client.renders[-1]
    world = sc.rotation_matrix(sc.quat_to_z(nodes.up))
    for k in range(7):
        local = np.asarray(nodes.nodes[f"/lat_test/strip/stop_{k}"].position)
        z, u, v = _project(render["wxyz"], render["position"], render["fov"], render["width"], render["height"],
                           world @ local)
        assert z > 0 and 0 < u < render["width"] and 0 < v < render["height"], (k, u, v)
    assert "/lat_test/mesh" in nodes.visible_names()  # the slider row is shown again after the render
    tab.show_strip.value = False
    assert not any("strip" in n for n in nodes.visible_names())
    tab.close()


# ---------------------------------------------------------------------------------------------- Regions
def test_regions_tab_with_and_without_ground_truth(client, state, predict_state):
    tab = RegionsTab(client, state)
    tab.refresh()
    assert "Best CoRe++ band" in tab.size_md.content and "Size classes" in tab.size_md.content
    assert "Cultivars" in tab.cultivar_md.content and tab.shown_rows == state.results.n_rows
    counts = [t for t in tab.band_plot.figure.data if t.name == "frames"][0].text
    assert sum(int(c.split("/")[0]) for c in counts) == len(state.frames_by_name)
    pred = RegionsTab(client, predict_state)
    pred.refresh()
    assert "No ground truth" in pred.size_md.content and "Best" not in pred.size_md.content
    assert "Median predicted volume" in pred.band_plot.figure.layout.title.text
    assert "median predicted ml" in pred.cultivar_md.content
    # a prediction's counts are frames predicted, not "evaluated"
    assert "evaluated" not in pred.size_md.content + pred.cultivar_md.content
    assert "frames predicted" in pred.band_plot.figure.layout.title.text


def _table_counts(markdown: str) -> dict[str, tuple[int, int]]:
    """``group -> (evaluated, all)`` from a Regions table's "frames evaluated/all" column."""
    out = {}
    for line in markdown.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) > 1 and "/" in cells[1] and cells[0] != "group":
            done, total = cells[1].split("/")
            out[cells[0].replace("\u2011", "-")] = (int(done), int(total))
    return out


def test_regions_tab_counts_agree_between_tables_and_chart_on_partial_results(client, state):
    """On a partial table, the size-class and cultivar tables count the frames evaluated (of all the group's),
    as the band chart does, and their RMSE comes from exactly those frames."""
    all_rows = _rows(state.tubers)
    evaluated = {f.name for t in state.tubers for f in t.frames[: len(t.frames) // 2]}
    state.set_results(rs.ResultsTable.from_rows([r for r in all_rows if r["frame"] in evaluated], state.frame_index))
    tab = RegionsTab(client, state)
    tab.refresh()
    fi = state.frame_index
    chart = [t for t in tab.band_plot.figure.data if t.name == "frames"][0].text
    assert sum(int(c.split("/")[0]) for c in chart) == len(evaluated) < len(fi)
    for key, md in (("size_class", tab.size_md.content), ("cultivar", tab.cultivar_md.content)):
        counts = _table_counts(md.split("**Size classes**")[-1])
        want = {g: (int(part["frame"].isin(evaluated).sum()), len(part)) for g, part in fi.groupby(key)}
        assert {g: c for g, c in counts.items() if g in want} == want, key
        assert sum(d for d, _ in counts.values()) == len(evaluated)
    assert "100\u2011150" in tab.size_md.content or "100-150" not in tab.size_md.content  # cells do not wrap


def test_latent_strip_is_drawn_light_then_refined_with_a_visible_refining_state(client, state):
    """The strip appears at once with the light meshes and says "refining…"; the detailed stops replace them in
    the background, the endpoints first, and the panel says when every stop is detailed. The slider's worker is
    never the one that makes a detailed stop, so it answers a new value while the strip is refining, and the
    refinement waits while the slider moves."""
    fake = FakeInterpolation(detail_s=0.5)
    state.interpolation = fake
    nodes = SceneNodes(client, "/lat_refine", up=state.up_vector(), visible=True)
    tab = LatentTab(client, state, nodes)
    light, fine = len(_ico(1).vertices), len(_ico(2).vertices)
    tab.request(0.1)
    assert tab.shape.worker.wait_idle(30) and not tab.shape.worker.errors
    assert len(tab.strip.stops) == 7 and tab.strip.detailed_at is None
    assert "refining" in tab.mesh_md.content
    # the slider answers while the strip refines (each detailed stop takes 0.5 s here)
    t0 = time.perf_counter()
    tab.request(0.4)
    assert tab.shape.worker.wait_idle(30) and tab.shape.latent_t == 0.4
    assert time.perf_counter() - t0 < 0.45 and tab.strip.refiner.has_pending() is False
    assert tab.strip.detailed_at is None  # still refining: the answer did not wait for it
    # while the slider moves the refinement holds back (at most the stop under way when the drag began finishes)
    before = sum(d for _, d in fake.asked)
    for k in range(20):
        tab.request(0.4 + 0.01 * k)
        time.sleep(0.05)
    assert sum(d for _, d in fake.asked) - before <= 1 and tab.strip.detailed_at is None
    assert tab.wait_detail(60) and not tab.strip.refiner.errors and not tab.shape.rest_worker.errors
    assert all(s.detail and len(s.mesh.vertices) == fine for s in tab.strip.stops)
    assert tab.strip.detailed_at is not None and "refining" not in tab.mesh_md.content
    for k in range(7):  # the scene holds the detailed meshes
        assert len(nodes.nodes[f"/lat_refine/strip/stop_{k}"].vertices) == fine
    made = [t for t, d in fake.asked if d and t in stop_positions(7)]
    assert made[:2] == [0.0, 1.0]  # the endpoints first
    assert light != fine
    tab.close()


def test_latent_slider_draws_light_shapes_while_moving_and_a_detailed_one_at_rest(client, state, monkeypatch):
    """While values keep coming the slider's shape is the light mesh; once the slider rests (REST_S without a new
    value) the same shape is drawn detailed, on the rest worker, and not over a newer value."""
    from corepp_viewer.tabs import latent_slider

    monkeypatch.setattr(latent_slider, "REST_S", 1.0)  # a drag's values come far faster than this, even here
    fake = FakeInterpolation()
    state.interpolation = fake
    nodes = SceneNodes(client, "/lat_rest", up=state.up_vector(), visible=True)
    tab = LatentTab(client, state, nodes)
    light, fine = len(_ico(1).vertices), len(_ico(2).vertices)
    tab.request(0.1)
    assert tab.shape.worker.wait_idle(30) and not tab.shape.worker.errors
    assert tab.shape.latent_mesh_vertices == light and not tab.shape.latent_detail  # drawn light first
    assert tab.wait_detail(30)
    assert tab.shape.latent_mesh_vertices == fine and tab.shape.latent_detail and (0.1, True) in fake.asked
    assert len(nodes.nodes["/lat_rest/mesh"].vertices) == fine
    fake.asked.clear()
    for k in range(8):  # a drag: a new value well within REST_S each time
        tab.request(0.2 + 0.05 * k)
        time.sleep(0.05)
        assert not tab.shape.latent_detail or k == 0  # light while it moves
    assert tab.wait_detail(30) and not tab.shape.worker.errors and not tab.shape.rest_worker.errors
    assert [x for x in fake.asked if x[1]] == [(0.55, True)], fake.asked  # nothing detailed while it moved
    assert fake.asked[-1] == (0.55, True) and tab.shape.latent_mesh_vertices == fine and tab.shape.latent_detail
    assert tab.shape.latent_t == 0.55 and nodes.labels["/lat_rest/label"].startswith("t = 0.55:")
    assert len(tab.shape.latencies_ms) == 1 + sum(not d for _, d in fake.asked)  # the rest redraw is not a request
    tab.close()


def _ico(level: int) -> trimesh.Trimesh:
    return trimesh.creation.icosphere(subdivisions=level)
