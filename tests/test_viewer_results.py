"""The viewer's results table: long rows in, every summary by groupby, the same numbers as the library's.

No models: rows are written here (an evaluation's rows.jsonl, a prediction's frames.parquet).
"""

from __future__ import annotations

import json
import math

import numpy as np
import pandas as pd
import pytest
from test_viewer import viewer_data  # noqa: F401  (session fixture)
from viewer_helpers import fake_rows

from corepp.data import open_dataset
from corepp.evaluate import frame_table
from corepp.summaries import summary_tables
from corepp_viewer import results as rs
from corepp_viewer.config import ViewerConfig, build_parser, parse_args


@pytest.fixture(scope="module")
def tubers(viewer_data):  # noqa: F811
    return [t for t in open_dataset(viewer_data).tubers(split="test") if t.frames]


class _State:  # what fake_rows reads
    def __init__(self, tubers):
        self.tubers = tubers


def _rows(tubers, failed_tuber=None):
    rows = fake_rows(_State(tubers), failed_tuber=failed_tuber)
    rng = np.random.default_rng(0)
    for r in rows:  # distinct errors per frame and method, so that the RMSEs differ
        if r["volume_ml"] is not None:
            r["volume_ml"] *= float(rng.uniform(0.8, 1.2))
    return rows


def test_summaries_match_the_library_tables(tubers):
    """Band, size-class and cultivar RMSE, counts and failures: the groupby of the long rows gives the numbers
    of the library's summary tables (summary_bands.csv etc.) on the same rows, partial or failed ones too."""
    rows = _rows(tubers, failed_tuber=tubers[0].tuber_id)[:-4]  # a partial run, one tuber all-failed
    frames = [f for t in tubers for f in t.frames]
    wide = frame_table(frames, {t.tuber_id: t for t in tubers}, rows, rs.TABLE_METHODS)
    for m in rs.TABLE_METHODS:  # the library's worst-tuber table (not compared) needs an error on every tuber
        wide.loc[(wide[f"{m}_status"] != "ok") & wide[f"{m}_error_ml"].isna(), f"{m}_error_ml"] = 0.0
    lib = summary_tables(wide, rs.TABLE_METHODS)
    table = rs.ResultsTable.from_rows(rows, rs.frame_index(tubers, ground_truth=True))
    for by, name in (("band", "bands"), ("size_class", "size_classes"), ("cultivar", "cultivars")):
        ours = table.summary(by)
        for m in rs.TABLE_METHODS:
            mine = ours[ours["method"] == m].set_index(by)
            theirs = lib[name].set_index(by)
            assert list(mine.index) == list(theirs.index), by
            np.testing.assert_allclose(mine["rmse_ml"], theirs[f"{m}_rmse_ml"], equal_nan=True, err_msg=f"{by} {m}")
            assert list(mine["n"]) == list(theirs[f"{m}_n"]) and list(mine["n_failed"]) == list(theirs[f"{m}_n_failed"])
            assert list(mine["n_frames"]) == list(theirs["n_frames"])
    assert table.frames_evaluated() == len(frames) - 1 and not table.covers(rs.TABLE_METHODS)


def test_partial_rows_sort_worst_first_and_skip_a_cut_line(tubers):
    rows = _rows(tubers, failed_tuber=tubers[0].tuber_id)
    n_first = 3 * (len(tubers[0].frames) + 2)  # tuber 0 (CoRe++ failed everywhere) and 2 frames of tuber 1
    text = "".join(json.dumps(r) + "\n" for r in rows[:n_first]) + '{"frame": "cut by a ki'
    table = rs.ResultsTable.from_rows(rs.parse_rows_jsonl(text), rs.frame_index(tubers, ground_truth=True))
    assert table.n_rows == n_first and table.frames_evaluated() == len(tubers[0].frames) + 2
    summary = table.tuber_summary(tubers)
    assert summary["abs_error_ml"].notna().tolist() == [False, True] + [False] * (len(tubers) - 2)
    part = table.rows[(table.rows["tuber_id"] == tubers[1].tuber_id) & (table.rows["method"] == "corepp")]
    assert summary.iloc[1]["worst_frame"] == part.loc[part["abs_error_ml"].idxmax(), "frame"]
    assert table.row(tubers[0].frames[0].name, "corepp")["status"] == "failed"
    assert table.row(tubers[-1].frames[0].name, "corepp") is None
    csv = table.to_csv().decode().splitlines()
    assert csv[0].startswith("tuber_id,") and "true_volume_ml" in csv[0] and len(csv) == n_first + 1


def test_a_predict_output_has_no_ground_truth_columns(tubers, tmp_path):
    out = _predict_output(tmp_path / "pred", tubers)
    assert rs.is_predict_output(out) and not rs.is_predict_output(tmp_path)
    frames = rs.frame_index(tubers, ground_truth=False)
    table = rs.read_predict_output(out, frames)
    assert table.kind == "predict" and not table.ground_truth
    assert not set(rs.GT_COLUMNS) & set(table.rows.columns)
    assert "true_volume_ml" not in table.to_csv().decode().splitlines()[0]
    summary = table.tuber_summary(tubers)
    assert summary["abs_error_ml"].isna().all() and summary["true_volume_ml"].isna().all()
    expected = {t.tuber_id: 100.0 + 10 * i for i, t in enumerate(tubers)}  # tubers.parquet wins over frames
    assert dict(zip(summary["tuber_id"], summary["predicted_volume_ml"])) == expected
    bands = table.summary("band")
    assert bands["n"].sum() == len(table.rows) and bands["median_volume_ml"].notna().any()


def test_predict_rows_named_by_frame_key_are_matched(tubers, tmp_path):
    rows = pd.DataFrame([{"tuber_id": f.tuber_id, "frame": f.frame_key, "method": "corepp", "status": "ok",
                          "reason": "", "volume_ml": 90.0} for t in tubers for f in t.frames])
    table = rs.ResultsTable.from_rows(rows, rs.frame_index(tubers, ground_truth=False), kind="predict")
    assert table.n_rows == len(rows) and set(table.rows["frame"]) == {f.name for t in tubers for f in t.frames}


def _predict_output(out, tubers):
    """A ``corepp predict`` output as the formats note fixes it: predict.json, frames.parquet, tubers.parquet."""
    out.mkdir(parents=True)
    rows = []
    for i, t in enumerate(tubers):
        for j, f in enumerate(t.frames):
            for m in ("corepp", "core", "linear"):
                failed = m == "core" and j == 0
                rows.append({"tuber_id": t.tuber_id, "frame": f.name, "vertical_px": float(f.vertical_px),
                             "band": "", "method": m, "status": "failed" if failed else "ok",
                             "reason": "no depth" if failed else "",
                             "volume_ml": math.nan if failed else 95.0 + 10 * i + j,
                             "volume_mesh_ml": 95.0, "volume_head_ml": math.nan, "n_queries": 550, "load_ms": 1.0,
                             "preprocess_ms": 2.0, "encoder_ms": 3.0, "decoder_ms": 4.0, "meshing_ms": 5.0,
                             "volume_ms": 0.1, "total_ms": 15.0})
    pd.DataFrame(rows).to_parquet(out / "frames.parquet")
    pd.DataFrame([{"tuber_id": t.tuber_id, "method": "corepp", "volume_ml": 100.0 + 10 * i, "volume_spread_ml": 2.0,
                   "n_frames": len(t.frames), "n_used": len(t.frames), "frames_used": "", "band_policy": "all"}
                  for i, t in enumerate(tubers)]).to_parquet(out / "tubers.parquet")
    (out / "predict.json").write_text(json.dumps({"kind": "corepp-predict", "version": 1, "config": {}, "weights": {},
                                                  "methods": ["corepp", "core", "linear"], "data": []}))
    return out


def test_cli_defaults_are_the_config_defaults():
    """Written once: every option's default is the dataclass field's default (no second literal)."""
    assert parse_args([]) == ViewerConfig()
    parser = build_parser()
    for action in parser._actions:
        if action.dest in ViewerConfig.__dataclass_fields__:
            assert action.default == ViewerConfig.__dataclass_fields__[action.dest].default, action.dest
    a = parse_args(["--no-evaluate", "--fast", "--port", "0", "--chamfer-points", "7", "--split", "val"])
    assert (a.evaluate, a.fast_meshing, a.port, a.chamfer_points, a.split) == (False, True, 0, 7, "val")
