"""``corepp compare``: the published per-frame results beside ours, joined by tuber and frame number, and
``corepp evaluate`` on a public-layout dataset carrying the real tables (extracts in shared/data/real-tables/)."""

from __future__ import annotations

import csv
import logging
import math
import shutil
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from conftest import build_real_tables, real_tables_dir, reference_frame_keys

from corepp import layout
from corepp.cli import main
from corepp.compare import compare, join_reference, read_reference
from corepp.errors import CoreppError

REFERENCE = real_tables_dir() / "reference_results_corepp.csv"


def _reference_rows() -> list[dict[str, str]]:
    with REFERENCE.open(newline="") as fh:
        return list(csv.DictReader(fh))


def _ours(frames: list[tuple[str, str, float, str]]) -> pd.DataFrame:
    """A minimal evaluate table: (tuber, frame key as on disk, true volume, season); corepp predicts 100 ml."""
    return pd.DataFrame([{"tuber_id": t, "frame_key": k, "frame": f"{t}_{k}", "season": s, "true_volume_ml": v,
                          "corepp_volume_ml": 100.0, "corepp_error_ml": 100.0 - v,
                          "corepp_rel_error_pct": 100.0 * (100.0 - v) / v, "corepp_chamfer_mm": 2.0,
                          "corepp_fscore": 90.0, "corepp_total_ms": 5.0, "corepp_status": "ok"}
                         for t, k, v, s in frames])


def test_join_on_frame_numbers_zero_padded_and_not(tmp_path: Path) -> None:
    rows = {(r["unique_id"], Path(r["file_name"]).stem.rsplit("_", 1)[1]): r for r in _reference_rows()}
    # Ours: 2025-000's frames named without padding ("65"), 2R3-1's padded as in the reference; one frame of ours
    # the reference lacks.
    ref_keys = reference_frame_keys()
    t25, t23 = ref_keys["2025-000"][:3], ref_keys["2R3-1"][:2]
    assert all(k.startswith("0") for k in t25[:1])  # the reference pads: 065
    ours = _ours([("2025-000", str(int(k)), 155.1429522, "2025") for k in t25]
                 + [("2R3-1", k, 222.1685222983116, "2023") for k in t23] + [("2R3-1", "700", 222.17, "2023")])
    joined, counts = join_reference(ours, read_reference(REFERENCE, "published"))
    assert counts == {"matched": 5, "reference_only": len(rows) - 5, "ours_only": 1, "gt_mismatch": 0}
    got = joined.set_index("frame")
    assert got.loc["2025-000_65", "published_volume_ml"] == float(rows["2025-000", "065"]["pred_volume_ml"])
    assert got.loc[f"2R3-1_{t23[0]}", "published_fscore"] == float(rows["2R3-1", t23[0]]["f1"])
    # ...and the other way round: the reference unpadded, ours padded.
    text = REFERENCE.read_text().replace("2025-000_065.png", "2025-000_65.png")
    unpadded = tmp_path / "unpadded.csv"
    unpadded.write_text(text)
    ours_padded = _ours([("2025-000", "065", 155.1429522, "2025")])
    joined, counts = join_reference(ours_padded, read_reference(unpadded))
    assert counts["matched"] == 1 and joined["unpadded_volume_ml"].iloc[0] == 39.13
    # Nothing in common is an error, not an empty table.
    with pytest.raises(CoreppError, match="no frame in common"):
        join_reference(_ours([("R1-1", "200", 80.0, "2023")]), read_reference(REFERENCE))


def test_compare_reports_rmse_bias_mae_chamfer_f_per_season_and_the_frames_that_differ_most(tmp_path: Path) -> None:
    keys = reference_frame_keys()
    frames = [("2025-000", k, 155.1429522, "2025") for k in keys["2025-000"]]
    frames += [("2R3-1", k, 222.1685222983116, "2023") for k in keys["2R3-1"]]
    results = tmp_path / "results"
    results.mkdir()
    _ours(frames).to_parquet(results / "frames.parquet", index=False)
    tables = compare(results, [read_reference(REFERENCE, "published")], top=3)
    ref = pd.read_csv(REFERENCE)
    ref["tuber"] = ref["unique_id"]
    methods = tables["methods"].set_index(["season", "method"])
    for season, tuber in (("2025", "2025-000"), ("2023", "2R3-1")):
        part = ref[ref["tuber"] == tuber]
        err = part["pred_volume_ml"] - part["gt_volume_ml"]
        row = methods.loc[(season, "published")]
        assert row["n"] == len(part)
        assert row["rmse_ml"] == pytest.approx(math.sqrt(float(np.mean(err**2))), rel=1e-9)
        assert row["bias_ml"] == pytest.approx(float(err.mean()))
        assert row["mae_ml"] == pytest.approx(float(err.abs().mean()))
        assert row["bias_pct"] == pytest.approx(float((100 * err / part["gt_volume_ml"]).mean()))
        assert row["chamfer_mm"] == pytest.approx(float(part["chamfer_mm"].mean()))
        assert row["fscore_pct"] == pytest.approx(float(part["f1"].mean()))
        ours = methods.loc[(season, "corepp")]
        assert ours["rmse_ml"] == pytest.approx(abs(100.0 - part["gt_volume_ml"].iloc[0]))
    assert methods.loc[("all", "published"), "n"] == len(frames)
    differ = tables["differ"]
    assert len(differ) == 3
    gaps = (100.0 - ref.loc[ref["tuber"].isin(["2025-000", "2R3-1"]), "pred_volume_ml"]).abs()
    assert differ["volume_gap_ml"].abs().iloc[0] == pytest.approx(gaps.max())
    # Tubers by how much we beat the reference: sorted, best first.
    adv = tables["tubers"]
    assert list(adv["advantage_ml"]) == sorted(adv["advantage_ml"], reverse=True)
    md = (results / "comparison.md").read_text()
    assert f"{len(frames)} frames matched" in md and "differ most" in md
    for name in ("comparison_methods.csv", "comparison_frames.csv", "comparison_differ.csv", "comparison_tubers.csv"):
        assert (results / name).is_file()


def test_bad_reference_files_are_one_line_errors(tmp_path: Path, capsys) -> None:
    results = tmp_path / "results"
    results.mkdir()
    _ours([("2025-000", "65", 155.14, "2025")]).to_parquet(results / "frames.parquet", index=False)
    no_column = tmp_path / "a.csv"
    no_column.write_text("file_name,unique_id\nx/2025-000_065.png,2025-000\n")
    assert main(["compare", str(results), str(no_column)]) == 1
    err = capsys.readouterr().err
    assert "lack the column(s) pred_volume_ml" in err and str(no_column) in err and len(err.splitlines()) == 1
    twice = tmp_path / "b.csv"
    twice.write_text("file_name,pred_volume_ml\nx/2025-000_065.png,3\ny/2025-000_65.png,4\n")
    with pytest.raises(CoreppError, match="line 3: frame 65 of tuber 2025-000 already on line 2"):
        read_reference(twice)
    bad_name = tmp_path / "c.csv"
    bad_name.write_text("file_name,pred_volume_ml\nfoo.png,3\n")
    with pytest.raises(CoreppError, match="does not end in <id>_<NNN>.png"):
        read_reference(bad_name)
    with pytest.raises(CoreppError, match="not a corepp evaluate folder"):
        compare(tmp_path, [read_reference(REFERENCE)])


def _extract_dataset(root: Path, **kwargs) -> Path:
    """The extracts' tables with frames of our own making: the reference's frame numbers for its four tubers
    (2R3-1 written unpadded), two frames for the others; B3R1-1 (no mesh volume anywhere) left off the disk."""
    keys = reference_frame_keys()
    keys["2R3-1"] = [str(int(k)) for k in keys["2R3-1"]]
    build_real_tables(root, frame_keys=keys, **kwargs)
    for folder in (layout.IMAGE_DIR, layout.MESH_DIR, layout.GT_PCD_DIR):
        shutil.rmtree(root / folder / "B3R1-1")
    return root


@pytest.fixture(scope="module")
def compared(tmp_path_factory) -> tuple[Path, Path, str]:
    """``corepp evaluate --split all --methods linear`` then ``corepp compare`` on the extracts' dataset:
    (data, results, the evaluation's log)."""
    tmp = tmp_path_factory.mktemp("compared")
    data = _extract_dataset(tmp / "data")
    out = tmp / "results"
    handler = logging.Handler()
    seen: list[str] = []
    handler.emit = lambda record: seen.append(record.getMessage())  # type: ignore[method-assign]
    logging.getLogger("corepp.data").addHandler(handler)
    try:
        assert main(["evaluate", "--data", str(data), "--split", "all", "--methods", "linear", "--out", str(out)]) == 0
    finally:
        logging.getLogger("corepp.data").removeHandler(handler)
    assert main(["compare", str(out), str(REFERENCE), "--name", "CoRe++ published"]) == 0
    return data, out, "\n".join(seen)


def test_evaluate_and_compare_on_the_extracts_tables(compared) -> None:
    data, out, log = compared
    # split.json at the root is the split: 8 of the 16 tubers on disk disagree with the csv column.
    assert "8 of 16 tubers have another split in the split column" in log
    table = pd.read_parquet(out / "frames.parquet")
    t = table[table["tuber_id"] == "2025-000"]
    assert (t["true_volume_ml"] == 155.1429522).all() and (t["volume_source"] == "mesh_traits").all()
    assert set(table["season"]) == {"2023", "2025"}
    summary = (out / "summary.md").read_text()
    assert "## Methods per growing season" in summary and "| 2025 | linear |" in summary
    methods = pd.read_csv(out / "comparison_methods.csv", dtype={"season": str})
    ref = methods[methods["method"] == "CoRe++ published"].set_index("season")
    assert ref.loc["all", "n"] == 128 and ref.loc["2025", "n"] == 73 and ref.loc["2023", "n"] == 55
    assert "128 frames matched; 0 of the reference's frames are not in our table" in (out / "comparison.md").read_text()


def test_viewer_shows_the_reference_beside_ours_and_sorts_by_it(compared) -> None:
    from viewer_helpers import HeadlessClient

    from corepp.data import open_dataset
    from corepp_viewer import results as rs
    from corepp_viewer.config import ViewerConfig
    from corepp_viewer.frames import FrameResult
    from corepp_viewer.serve import start_viser
    from corepp_viewer.state import SharedState
    from corepp_viewer.tabs.tubers import TubersTab

    data, out, _ = compared
    st = SharedState(ViewerConfig(evaluate=False, split="all"), results_dir=out)
    st.set_dataset(open_dataset(data))
    assert st.reference is not None and st.reference.name == "CoRe++ published"
    server = start_viser("127.0.0.1", 0, verbose=False)
    try:
        picked: list = []
        tab = TubersTab(HeadlessClient(server), st, on_frame=picked.append)
        assert "beats reference most" in tab.sort_by.options
        advantage = pd.read_csv(out / "comparison_tubers.csv").set_index("tuber_id")["advantage_ml"]
        for sort, ascending in (("beats reference most", False), ("beats reference least", True)):
            tab.sort_by.value = sort
            tab.refresh()
            compared_ids = [t for t in tab.tuber_order() if t in advantage.index]
            assert compared_ids == list(advantage.sort_values(ascending=ascending).index)
            assert tab.tuber_order()[: len(compared_ids)] == compared_ids  # tubers without a reference last
        frame = st.tuber("2025-000").frames[0]
        live = {m: FrameResult(m, "ok", "", 100.0) for m in rs.TABLE_METHODS}
        tab.readout.show(frame, live, "pose")
        published = next(r for r in _reference_rows()
                         if r["unique_id"] == "2025-000" and r["file_name"].endswith(f"_{frame.frame_key}.png"))
        assert "CoRe++ published" in tab.readout.metrics.content
        assert f"{float(published['pred_volume_ml']):.1f}" in tab.readout.metrics.content
    finally:
        server.stop()


def test_weight_only_tubers_are_counted_not_scored(tmp_path: Path, capsys) -> None:
    data = _extract_dataset(tmp_path / "data", mesh_traits=False)  # the 2025 rows then have a weight only
    out = tmp_path / "results"
    assert main(["evaluate", "--data", str(data), "--split", "all", "--season", "2025", "--methods", "linear",
                 "--out", str(out)]) == 1
    assert "all 6 selected tubers are weight only" in capsys.readouterr().err
    assert main(["evaluate", "--data", str(data), "--split", "all", "--methods", "linear", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "6 weight-only tubers (" in captured.err + captured.out
    table = pd.read_parquet(out / "frames.parquet")
    weight_only = table[table["volume_source"] == "weight only"]
    assert set(weight_only["tuber_id"]) == {f"2025-00{i}" for i in range(6)}
    assert (weight_only["linear_status"] == "skipped").all() and weight_only["true_volume_ml"].isna().all()
    assert (table.loc[table["volume_source"] != "weight only", "linear_status"] == "ok").all()
    assert "weight only (no volume: not scored) 6" in (out / "summary.md").read_text()
