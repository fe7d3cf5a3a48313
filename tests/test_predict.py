"""``corepp predict``: recordings without ground truth in, per-frame and per-tuber volumes out.

What matters: the volumes are the ones ``corepp evaluate`` reports for the same frames (one completion path),
failures are rows, a rerun resumes by shard and refuses other settings, an interrupted shard write leaves no
corrupt file, and every bad input is one line and a non-zero exit.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
import torch

from corepp import complete
from corepp.cli import main
from corepp.complete import CompleterConfig
from corepp.data import open_dataset
from corepp.errors import CoreppError
from corepp.evaluate import EvaluateConfig, evaluate
from corepp.predict import BEST_BAND, PredictConfig, predict, tuber_table
from corepp.preprocess import BORDER_WARNING

TIMING = [f"{s}_ms" for s in (*complete.STAGES, "total")]


def _paths(tiny) -> dict:
    a = tiny.assets
    return {m: {"decoder_path": a / "decoder", "encoder_path": a / f"encoder_{m}", "baseline_path": a / "baseline.json"}
            for m in ("corepp", "core", "linear")}


@pytest.fixture()
def one_thread():
    """Both sides of a comparison on one torch thread (a float32 sum's last bits depend on the split)."""
    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture()
def no_gt(tiny_assets, tmp_path) -> Path:
    """The tiny synthetic recordings with every piece of ground truth removed: a harvester's recording."""
    root = tmp_path / "recording"
    shutil.copytree(tiny_assets.root, root)
    (root / "ground_truth.csv").unlink()
    shutil.rmtree(root / "2_sfm")
    return root


def test_predict_without_ground_truth_gives_evaluates_volumes(tiny_assets, no_gt, tmp_path, one_thread):
    methods = ("corepp", "linear")
    tubers = open_dataset(tiny_assets.root).tubers(split="test")
    ev = evaluate(tubers, tmp_path / "eval", config=EvaluateConfig(methods=methods, chamfer_points=2_000),
                  model_paths=_paths(tiny_assets), progress=False)
    # The same frames in the same batches as evaluate's: the very same numbers.
    globs = [str(no_gt / "1_rgbd" / "1_image" / t.tuber_id / "*_rgb_*.png") for t in tubers]
    exact = predict(globs, tmp_path / "pred", config=PredictConfig(methods=methods, batch_size=EvaluateConfig.batch),
                    model_paths=_paths(tiny_assets), progress=False)
    frames = exact.frames.set_index(["frame", "method"])
    for m in methods:
        want = ev.set_index("frame")[f"{m}_volume_ml"]
        got = frames.xs(m, level="method").loc[want.index, "volume_ml"]
        assert got.notna().all()
        np.testing.assert_array_equal(got.to_numpy(), want.to_numpy())
    # The whole recording in the default batches of 16: float32 products batched otherwise round otherwise.
    batched = predict([no_gt], tmp_path / "pred16", config=PredictConfig(methods=methods),
                      model_paths=_paths(tiny_assets), progress=False)
    assert len(batched.frames) == 2 * len(open_dataset(no_gt))  # every frame, every method
    same = batched.frames.set_index(["frame", "method"]).loc[frames.index, "volume_ml"]
    np.testing.assert_allclose(same.to_numpy(), frames["volume_ml"].to_numpy(), rtol=1e-5)
    assert set(batched.frames.columns) >= {"tuber_id", "frame", "vertical_px", "band", "method", "status", "reason",
                                           "volume_ml", "volume_mesh_ml", "volume_head_ml", "n_queries", *TIMING}
    assert not any(c.startswith(("true_", "chamfer", "fscore")) for c in batched.frames.columns)
    t = batched.tubers
    assert len(t) == 2 * len(open_dataset(no_gt).tubers()) and (t["status"] == "ok").all()
    one = t[(t.tuber_id == tubers[0].tuber_id) & (t.method == "corepp")].iloc[0]
    rows = batched.frames
    used = rows[rows["frame"].isin(one["frames_used"].split(";")) & (rows.method == "corepp")]
    assert one["volume_ml"] == pytest.approx(float(np.median(used["volume_ml"])))
    manifest = (tmp_path / "pred16" / "predict.json").read_text()
    assert '"kind": "corepp-predict"' in manifest and '"complete": true' in manifest


def test_failed_frames_are_rows_and_the_tuber_keeps_its_row(tiny_assets, no_gt, tmp_path):
    frame = open_dataset(no_gt).frames()[0]
    frame.rgb_path.write_bytes(b"not a png")
    res = predict([no_gt], tmp_path / "out", config=PredictConfig(methods=("linear",)),
                  model_paths=_paths(tiny_assets), progress=False)
    row = res.frames.set_index("frame").loc[frame.name]
    assert row["status"] == "failed" and np.isnan(row["volume_ml"]) and frame.rgb_path.name in row["reason"]
    tuber = res.tubers.set_index("tuber_id").loc[frame.tuber_id]
    assert tuber["n_frames"] == len(open_dataset(no_gt).frames(tuber_id=frame.tuber_id))
    assert frame.name not in tuber["frames_used"].split(";")


def test_resume_skips_finished_shards_refuses_other_settings_and_survives_a_cut_write(tiny_assets, no_gt, tmp_path,
                                                                                     monkeypatch):
    out, paths = tmp_path / "out", _paths(tiny_assets)
    config = PredictConfig(methods=("linear",), shard_frames=4, batch_size=2)
    real_write = pd.DataFrame.to_parquet
    writes = {"n": 0}

    def cut_after_two(self, path, *a, **k):
        writes["n"] += 1
        if writes["n"] == 3:  # the third shard's write is interrupted half-way
            Path(path).write_bytes(b"PAR1 half a file")
            raise KeyboardInterrupt
        return real_write(self, path, *a, **k)

    monkeypatch.setattr(pd.DataFrame, "to_parquet", cut_after_two)
    with pytest.raises(KeyboardInterrupt):
        predict([no_gt], out, config=config, model_paths=paths, progress=False)
    monkeypatch.setattr(pd.DataFrame, "to_parquet", real_write)
    shards = sorted((out / "shards").iterdir())
    assert [p.suffix for p in shards] == [".parquet", ".parquet"]  # two whole shards, no temporary file left
    for p in shards:
        pd.read_parquet(p)

    calls = {"frames": 0}
    real = complete.Completer.complete_prepared

    def counting(self, prepared, **k):
        calls["frames"] += len(prepared)
        return real(self, prepared, **k)

    monkeypatch.setattr(complete.Completer, "complete_prepared", counting)
    n = len(open_dataset(no_gt))
    res = predict([no_gt], out, config=config, model_paths=paths, progress=False)
    assert res.n_shards_skipped == 2 and calls["frames"] == n - 8  # only the shards not yet written
    calls["frames"] = 0
    again = predict([no_gt], out, config=config, model_paths=paths, progress=False)
    assert calls["frames"] == 0 and again.n_shards_skipped == again.n_shards
    pd.testing.assert_frame_equal(again.frames.drop(columns=TIMING), res.frames.drop(columns=TIMING))

    other = PredictConfig(methods=("linear",), shard_frames=4, batch_size=2,
                          completion=CompleterConfig(belt_depth_mm=460.0))
    with pytest.raises(CoreppError, match=r"other settings \(completion.belt_depth_mm=None, now 460.0\).*--restart"):
        predict([no_gt], out, config=other, model_paths=paths, progress=False)
    # How the run is scheduled (batch, threads) changes no row: not a different setting (corepp.resume).
    predict([no_gt], out, config=PredictConfig(methods=("linear",), shard_frames=4, batch_size=3, threads=2),
            model_paths=paths, progress=False)
    fresh = predict([no_gt], out, config=other, model_paths=paths, progress=False, restart=True)
    assert fresh.n_shards_skipped == 0 and len(list((out / "shards").iterdir())) == fresh.n_shards


def test_frame_globs_select_frames_inside_a_root(tiny_assets, no_gt, tmp_path):
    tuber = open_dataset(no_gt).tubers()[0]
    pattern = str(no_gt / "1_rgbd" / "1_image" / tuber.tuber_id / "*.png")  # depth images match too: ignored
    res = predict([pattern, str(no_gt / "1_rgbd" / "1_image" / tuber.tuber_id / tuber.frames[0].rgb_path.name)],
                  tmp_path / "out", config=PredictConfig(methods=("linear",)), model_paths=_paths(tiny_assets),
                  progress=False)
    assert list(res.frames["frame"]) == [f.name for f in tuber.frames]  # each frame once, in order
    assert set(res.frames["source"]) == {str(no_gt.absolute())}


def _rows(tuber: str, bands: dict[str, float], *, failed: tuple[str, ...] = (),
          border: tuple[str, ...] = ()) -> list[dict]:
    rows = []
    for band, volume in bands.items():
        lo = int(band.split("-")[0])
        ok = band not in failed
        rows.append({"source": "/d", "tuber_id": tuber, "frame": f"{tuber}_{lo:03d}", "vertical_px": lo + 1.0,
                     "band": band, "method": "corepp", "status": "ok" if ok else "failed",
                     "volume_ml": volume if ok else np.nan,
                     "reason": BORDER_WARNING if band in border else ("" if ok else "preprocess: empty mask")})
    return rows


def test_tuber_volume_prefers_the_central_band_and_widens_symmetrically():
    assert BEST_BAND == "350-400"
    frames = pd.DataFrame(
        _rows("a", {"0-100": 10.0, "300-350": 101.0, "350-400": 100.0, "400-450": 103.0, "650-720": 500.0})
        + _rows("b", {"350-400": 80.0, "400-450": 82.0, "450-500": 84.0, "500-550": 86.0}, border=("350-400",))
        + _rows("c", {"350-400": 1.0, "400-450": 1.0}, failed=("350-400", "400-450")))
    t = tuber_table(frames, min_frames=3).set_index("tuber_id")
    a = t.loc["a"]
    assert a["bands_used"] == "300-350;350-400;400-450" and a["n_used"] == 3 and a["volume_ml"] == 101.0
    assert a["volume_spread_ml"] == pytest.approx(1.5) and a["n_ok"] == 5
    b = t.loc["b"]  # the border-cut frame is left out although it is in the best band
    assert b["bands_used"] == "400-450;450-500;500-550" and b["volume_ml"] == 84.0
    c = t.loc["c"]
    assert c["status"] == "failed" and np.isnan(c["volume_ml"]) and c["reason"] == "preprocess: empty mask"
    one = tuber_table(frames, min_frames=1).set_index("tuber_id").loc["a"]
    assert one["frames_used"] == "a_350" and one["volume_ml"] == 100.0
    everything = tuber_table(frames, band_policy="all").set_index("tuber_id").loc["a"]
    assert everything["n_used"] == 5 and everything["volume_ml"] == 101.0


# --- bad input: one line, non-zero exit, nothing computed -------------------------------------------------------


def _one_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def test_bad_inputs_are_one_line_and_a_nonzero_exit(tmp_path, capsys, tiny_public):
    no_gt, out = tiny_public, str(tmp_path / "out")
    assert main(["predict", str(tmp_path / "missing"), "--out", out]) == 1
    assert "missing" in _one_line(capsys)
    assert main(["predict", str(tmp_path / "nothing" / "*_rgb_*.png"), "--out", out]) == 1
    assert "matches no file" in _one_line(capsys)
    empty = tmp_path / "empty"
    (empty / "1_rgbd" / "1_image").mkdir(parents=True)
    assert main(["predict", str(empty), "--out", out]) == 1
    assert "no frames found" in _one_line(capsys)
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "notes.txt").write_text("x")
    assert main(["predict", str(plain), "--out", out]) == 1
    assert "not a dataset folder" in _one_line(capsys)
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main(["predict", str(no_gt), "--out", str(blocker / "sub")]) == 1
    assert "is a file" in _one_line(capsys)
    for methods, problem in (("corepp,magic", "invalid choice 'magic'"), (",", "needs at least one value")):
        with pytest.raises(SystemExit) as exit_:  # the parser checks the methods (choices from PredictConfig)
            main(["predict", str(no_gt), "--out", out, "--methods", methods])
        assert exit_.value.code == 2 and f"argument --methods: {problem}" in _one_line(capsys)
    assert main(["predict", str(no_gt), "--out", out, "--methods", "corepp,corepp"]) == 1
    assert "names a method twice" in _one_line(capsys)
    with pytest.raises(SystemExit) as exit_:  # argparse's own check of the number
        main(["predict", str(no_gt), "--out", out, "--batch-size", "0"])
    assert exit_.value.code == 2 and "--batch-size" in _one_line(capsys)
    assert not Path(out).exists()  # nothing was written for any of them


def test_engine_ray_without_ray_is_one_line(monkeypatch, tmp_path, capsys, tiny_public):
    no_gt = tiny_public
    monkeypatch.setitem(sys.modules, "ray", None)  # import ray -> ImportError, as where it is not installed
    assert main(["predict", str(no_gt), "--out", str(tmp_path / "out"), "--engine", "ray"]) == 1
    assert "pip install 'corepp[ray]'" in _one_line(capsys)
    assert main(["evaluate", "--data", str(no_gt), "--out", str(tmp_path / "ev"), "--engine", "ray"]) == 1
    assert "pip install 'corepp[ray]'" in _one_line(capsys)
    assert main(["bench", "--data", str(no_gt), "--engine", "ray"]) == 1
    assert "pip install 'corepp[ray]'" in _one_line(capsys)
