"""``corepp evaluate`` end to end: all frames, failures recorded, resumable."""

from __future__ import annotations

import shutil

import pandas as pd
import pytest

from corepp import complete
from corepp.data import open_dataset
from corepp.evaluate import EvaluateConfig, evaluate


def _paths(tiny):
    a = tiny.assets
    return {m: {"decoder_path": a / "decoder", "encoder_path": a / f"encoder_{m}", "baseline_path": a / "baseline.json"}
            for m in ("corepp", "core", "linear")}


@pytest.fixture()
def broken_copy(tiny_assets, tmp_path):
    """The tiny dataset with one test frame's RGB file corrupted."""
    root = tmp_path / "data"
    shutil.copytree(tiny_assets.root, root)
    frame = open_dataset(root).frames(split="test")[0]
    frame.rgb_path.write_bytes(b"not a png")
    return root, frame


def test_evaluate_records_failures_and_resumes(tiny_assets, broken_copy, tmp_path, monkeypatch):
    root, broken = broken_copy
    tubers = open_dataset(root).tubers(split="test")
    n_frames = sum(len(t.frames) for t in tubers)
    config = EvaluateConfig(methods=("corepp", "linear"), chamfer_points=20_000)
    out = tmp_path / "results"
    table = evaluate(tubers, out, config=config, model_paths=_paths(tiny_assets), progress=False)
    assert len(table) == n_frames  # nothing dropped
    row = table.set_index("frame").loc[broken.name]
    assert row["corepp_status"] == "failed" and broken.rgb_path.name in row["corepp_reason"]
    assert row["linear_status"] == "failed"
    methods = pd.read_csv(out / "summary_methods.csv").set_index("method")
    assert methods.loc["corepp", "n"] == n_frames and methods.loc["corepp", "n_failed"] >= 1
    for name in ("frames.parquet", "frames.csv", "summary.md", "summary_bands.csv", "summary_worst.csv"):
        assert (out / name).exists()
    assert pd.read_parquet(out / "frames.parquet").shape == table.shape

    calls = {"n": 0}
    real = complete.Completer.complete_batch

    def counting(self, items, **kwargs):
        calls["n"] += len(items)
        return real(self, items, **kwargs)

    monkeypatch.setattr(complete.Completer, "complete_batch", counting)
    again = evaluate(tubers, out, config=config, model_paths=_paths(tiny_assets), progress=False)
    assert calls["n"] == 0  # every (frame, method) row was reused
    pd.testing.assert_frame_equal(again, table)


def test_cli_evaluate_refuses_tubers_without_ground_truth(tiny_assets, tmp_path, capsys):
    from corepp.cli import main

    root = tmp_path / "data"
    shutil.copytree(tiny_assets.root, root)
    gt = pd.read_csv(root / "ground_truth.csv", keep_default_na=False)
    gt["volume_metashape"] = gt["volume_metashape"].astype(object)
    gt.loc[gt["split"] == "test", "volume_metashape"] = ""  # the test tuber's mesh volume is missing
    gt.to_csv(root / "ground_truth.csv", index=False)
    code = main(["evaluate", "--data", str(root), "--split", "test", "--out", str(tmp_path / "r")])
    assert code == 1
    assert "ground-truth problem" in capsys.readouterr().err


def test_unevaluated_ground_truth_follows_the_split_file(tiny_public):
    """The warning about tubers with ground truth but no frames takes each row's split from the split file when
    there is one (it wins over the table's column, as everywhere), not from the column."""
    import json

    from conftest import CSV_ONLY

    from corepp.selection import ground_truth_without_frames

    ds = open_dataset(tiny_public)
    # the column: test
    assert CSV_ONLY in ground_truth_without_frames(ds, "test", ds.tubers(split="test"), consequence="-")
    splits = {t.tuber_id: t.split or "test" for t in ds.tubers()} | {CSV_ONLY: "train"}
    path = tiny_public / "moved.json"
    path.write_text(json.dumps({s: [i for i, v in splits.items() if v == s] for s in ("train", "val", "test")}))
    moved = open_dataset(tiny_public, split_file=path)
    assert CSV_ONLY not in ground_truth_without_frames(moved, "test", moved.tubers(split="test"), consequence="-")
    assert CSV_ONLY in ground_truth_without_frames(moved, "train", moved.tubers(split="train"), consequence="-")
