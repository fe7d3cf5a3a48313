"""The viewer on a ``corepp predict`` output (no ground truth): tubers by predicted volume, their frames and
completions, no ground-truth column, layer or number anywhere, and no background evaluation.

The output is a fixture written here in the agreed format (predict.json, frames.parquet, tubers.parquet).
Two datasets: one without ``ground_truth.csv`` (what predict runs on) and one with it (the viewer must still
show no ground truth: the results say there is none).
"""

from __future__ import annotations

import shutil

from test_viewer import viewer_assets, viewer_data  # noqa: F401  (session fixtures)
from test_viewer_results import _predict_output
from viewer_helpers import session_for

from corepp import layout
from corepp.data import open_dataset

GT_WORDS = ("ground truth", "true ml", "error ml", "Chamfer", "F-score", "|err|", "true volume")


def _app(**kw):
    from corepp_viewer.app import ViewerApp, ViewerConfig

    app = ViewerApp(ViewerConfig(port=0, fast_meshing=True, chamfer_points=2000, **kw)).start()
    assert app.wait_ready(60), app.state.error
    return app


def test_predict_output_on_a_dataset_with_ground_truth_shows_none(viewer_data, viewer_assets, tmp_path):  # noqa: F811
    tubers = [t for t in open_dataset(viewer_data).tubers(split="test") if t.frames]
    out = _predict_output(tmp_path / "pred", tubers)
    app = _app(data=viewer_data, results=out)  # evaluation on by default: a prediction is never evaluated
    try:
        st = app.state
        assert st.predict and not st.ground_truth and st.job.proc is None
        assert "corepp predict output" in st.progress.text and st.progress.done
        assert not (out / "rows.jsonl").exists()
        s = session_for(app)
        try:
            assert s.wait_idle(180) and not s.frame_worker.errors
            order = s.tubers.tuber_order()
            volumes = st.tuber_summary().set_index("tuber_id")["predicted_volume_ml"]
            assert order == list(volumes.sort_values(ascending=False).index) and order[0] == tubers[-1].tuber_id
            assert s.tuber_id == order[0] and s.frame.frame_name == s.frame_name  # its frames are shown
            assert "/compare/corepp_label" in s.visible_nodes() and "/compare/partial" in s.visible_nodes()
            assert not any(n.startswith("/compare/gt") for n in s.nodes)
            text = "\n".join([s.tubers.readout.metrics.content, *s.labels.values(), *s.tubers.tuber.options])
            assert "| volume ml |" in text and "results table" in text
            assert not any(w in text for w in GT_WORDS), text
            assert s.regions.size_md.content.startswith("**No ground truth**")
            s.show_tab("Latent")
            assert s.wait_idle(180) and len(s.latent.strip.stops) == 7
            assert (s.latent.end_a.value, s.latent.end_b.value) == (order[-1], order[0])  # by predicted volume
            assert not any(n.startswith("/latent/gt_") for n in s.nodes)
        finally:
            s.close()
    finally:
        app.stop()


def test_predict_output_opens_its_own_data_without_ground_truth_csv(viewer_data, viewer_assets, tmp_path):  # noqa: F811
    data = tmp_path / "no_gt"
    shutil.copytree(viewer_data, data)
    (data / layout.GROUND_TRUTH_CSV).unlink()
    tubers = [t for t in open_dataset(viewer_data).tubers(split="test") if t.frames]
    out = _predict_output(tmp_path / "pred", tubers)
    manifest = (out / "predict.json").read_text().replace('"data": []', f'"data": ["{data}"]')
    (out / "predict.json").write_text(manifest)
    app = _app(results=out)  # no --data: the manifest names it
    try:
        st = app.state
        assert st.dataset.root == data and not st.ground_truth
        assert [t.tuber_id for t in st.tubers] == [t.tuber_id for t in tubers]  # only the predicted ones
        assert st.frames_evaluated() == sum(len(t.frames) for t in tubers)
    finally:
        app.stop()


def test_predict_output_without_a_dataset_is_one_line(tmp_path, capsys):
    from corepp_viewer.app import main

    out = _predict_output(tmp_path / "pred", [])
    assert main(["--results", str(out), "--port", "0"]) == 1
    err = capsys.readouterr().err.strip()
    assert err.startswith("corepp-viewer: error: --results") and "give --data" in err and "\n" not in err


def test_predict_output_of_frame_globs_finds_its_dataset_from_the_frames(tmp_path):
    """``corepp predict "<root>/1_rgbd/1_image/*/*_rgb_*.png"`` records the glob, not a folder; the frames'
    ``source`` column names the dataset root, so the viewer still opens it without ``--data``."""
    import json

    import pandas as pd

    from corepp_viewer.results import predict_data_roots

    root = tmp_path / "season"
    root.mkdir()
    out = tmp_path / "pred"
    out.mkdir()
    (out / "predict.json").write_text(json.dumps({"kind": "corepp-predict", "data": [f"{root}/1_rgbd/*/*_rgb_*.png"]}))
    assert predict_data_roots(out) == []  # no table yet: nothing to go on (the app then asks for --data)
    pd.DataFrame({"source": [str(root), str(root), str(tmp_path / "gone")], "frame": ["a_001", "a_002", "b_001"]}
                 ).to_parquet(out / "frames.parquet")
    assert predict_data_roots(out) == [root]  # once, and only folders that exist
