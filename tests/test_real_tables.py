"""The real dataset's tables as published (extracts in shared/data/real-tables/): split file, mesh_traits.csv,
both copies of ground_truth.csv, seasons, "weight only" tubers."""

from __future__ import annotations

import csv
import json
import logging
import shutil
import subprocess
from pathlib import Path

import pytest
from conftest import build_public, build_real_tables, real_tables_dir

from corepp.data import open_dataset
from corepp.data.tables import PAPER_SPLIT, read_mesh_traits, read_split_json
from corepp.errors import CoreppError
from corepp.predict import PredictConfig, list_frames, select_season

TABLES = real_tables_dir()
REPO = Path(__file__).resolve().parents[1]


def _csv_rows(name: str) -> dict[str, dict[str, str]]:
    with (TABLES / name).open(newline="") as fh:
        return {r["label"]: r for r in csv.DictReader(fh)}


def test_the_shipped_paper_split_is_the_published_one() -> None:
    assert PAPER_SPLIT.read_bytes() == (TABLES / "split.json").read_bytes()
    counts: dict[str, int] = {}
    for split in read_split_json(PAPER_SPLIT).values():
        counts[split] = counts.get(split, 0) + 1
    assert counts == {"train": 237, "val": 51, "test": 51}


def test_split_json_at_the_root_of_a_public_layout_is_its_split(tmp_path: Path, caplog) -> None:
    root = build_real_tables(tmp_path / "real")
    with caplog.at_level(logging.WARNING, logger="corepp.data"):
        ds = open_dataset(root)
    assert ds.layout == "public" and ds.split_path == root / "split.json"
    paper = read_split_json(TABLES / "split.json")
    column = {label: r["split"] for label, r in _csv_rows("ground_truth.csv").items()}
    for t in ds.tubers():
        assert t.split == paper.get(t.tuber_id, ""), t.tuber_id
        assert all(f.split == t.split for f in t.frames)
    assert {t.tuber_id for t in ds.tubers(split="test")} == {"R12-1", "2R3-1", "2R3-2", "3R2-1", "4R9-1"}
    # One warning, with the count of tubers whose column value differs from the file's.
    expected = sum(1 for label, c in column.items() if (c or "") != paper.get(label, ""))
    assert expected == 9  # B3R1-1 train -> none, R1-2 test -> val, and seven train/val -> test/val
    warnings = [r.getMessage() for r in caplog.records if "split column" in r.getMessage()]
    assert len(warnings) == 1
    assert f"{expected} of {len(column)} tubers have another split" in warnings[0]
    assert "2R2-1 (train -> val)" in warnings[0]


def test_without_a_split_file_the_column_is_the_split_and_split_file_paper_overrides_it(tmp_path: Path) -> None:
    root = build_real_tables(tmp_path / "real", split_json=False)
    ds = open_dataset(root)
    assert ds.split_path is None
    assert ds.tuber("R1-2").split == "test" and ds.tuber("R12-1").split == "train"
    paper = open_dataset(root, split_file="paper")
    assert paper.split_path == PAPER_SPLIT
    assert paper.tuber("R1-2").split == "val" and paper.tuber("R12-1").split == "test"
    assert paper.tuber("2025-000").split == ""  # the paper's split is 2023 only


def test_a_given_split_file_wins_over_the_root_one_and_must_match_the_dataset(tmp_path: Path) -> None:
    root = build_real_tables(tmp_path / "real")
    own = tmp_path / "mine.json"
    own.write_text(json.dumps({"train": ["R1-2"], "val": [], "test": ["R1-1"]}))
    ds = open_dataset(root, split_file=own)
    assert ds.tuber("R1-2").split == "train" and ds.tuber("R1-1").split == "test" and ds.tuber("R9-9").split == ""
    with pytest.raises(CoreppError, match="--split-file: no such file"):
        open_dataset(root, split_file=tmp_path / "nope.json")
    # A split file that names none of the tubers on disk is the wrong file, not an empty split.
    other = tmp_path / "other.json"
    other.write_text(json.dumps({"train": ["syn1-000"], "val": [], "test": ["syn1-001"]}))
    with pytest.raises(CoreppError, match="lists none of the 6 tubers here"):
        open_dataset(build_public(tmp_path / "tiny"), split_file=other)


def test_volumes_come_from_mesh_traits_with_volume_metashape_as_fallback(tmp_path: Path) -> None:
    root = build_real_tables(tmp_path / "real")
    traits = read_mesh_traits(TABLES / "mesh_traits.csv")
    ds = open_dataset(root)
    t = ds.tuber("2025-000")  # no volume_metashape: scored against its mesh_traits.csv volume
    assert t.volume_ml == pytest.approx(155.1429522) and t.volume_source == "mesh_traits"
    assert t.season == "2025" and t.weight_g == pytest.approx(165.56)
    assert t.traits is not None and t.traits.sphericity == pytest.approx(0.889875892)
    assert t.traits.columns()["major_axis_cm"] == pytest.approx(10.05199999)
    # The file's three axis columns are principal extents in the mesh's axis order, not sorted by length:
    # 2025-002's longest (13.6 cm) is under "middle axis length". Read longest first, they agree with the
    # published aspect ratio (longest / shortest) on every row.
    t2 = ds.tuber("2025-002").traits
    assert t2 is not None and t2.major_axis_cm == pytest.approx(13.5962002, rel=1e-6)
    assert t2.middle_axis_cm == pytest.approx(8.699699864, rel=1e-6)
    assert t2.minor_axis_cm == pytest.approx(7.118500024, rel=1e-6)
    for row in traits.values():
        assert row.major_axis_cm >= row.middle_axis_cm >= row.minor_axis_cm, row.label
        assert row.major_axis_cm / row.minor_axis_cm == pytest.approx(row.aspect_ratio, rel=1e-6), row.label
    r12 = ds.tuber("R12-1")
    assert r12.volume_ml == pytest.approx(traits["R12-1"].volume_ml) and r12.volume_source == "mesh_traits"
    # B3R1-1 has no mesh_traits row and no volume_metashape: no mesh volume, but a water volume (not weight only).
    b3 = ds.tuber("B3R1-1")
    assert b3.volume_ml is None and b3.volume_source == "" and not b3.weight_only
    # Without mesh_traits.csv: volume_metashape for 2023, and the 2025 tubers have a weight only.
    bare = open_dataset(build_real_tables(tmp_path / "bare", mesh_traits=False))
    assert bare.tuber("R12-1").volume_ml == 99.0 and bare.tuber("R12-1").volume_source == "volume_metashape"
    weight_only = [t.tuber_id for t in bare.tubers() if t.weight_only]
    assert weight_only == [f"2025-00{i}" for i in range(6)]
    assert not any(t.weight_only for t in ds.tubers())
    # Weight-only tubers are not ground-truth problems (evaluation counts them); B3R1-1 is one.
    with pytest.raises(CoreppError, match="B3R1-1: no mesh volume") as err:
        bare.tubers(require_ground_truth=True)
    assert "2025-00" not in str(err.value)


def test_mesh_traits_axes_sorted_only_when_all_three_are_given(tmp_path: Path) -> None:
    """A row with all three axis lengths is read longest first; a row missing one keeps its cells as named
    (there is nothing to sort it against)."""
    path = tmp_path / "mesh_traits.csv"
    path.write_text("label,minor axis length (cm),middle axis length (cm),major axis length (cm)\n"
                    "A,7.0,9.0,8.0\nB,7.0,9.0,\n")
    traits = read_mesh_traits(path)
    a, b = traits["A"], traits["B"]
    assert (a.major_axis_cm, a.middle_axis_cm, a.minor_axis_cm) == (9.0, 8.0, 7.0)
    assert (b.major_axis_cm, b.middle_axis_cm, b.minor_axis_cm) == (None, 9.0, 7.0)


def test_seasons_from_growing_season_measurement_day_or_mesh_traits_year(tmp_path: Path) -> None:
    ds = open_dataset(build_real_tables(tmp_path / "real"))
    assert ds.seasons == ["2023", "2025"]
    assert {t.tuber_id for t in ds.tubers(season="2025")} == {f"2025-00{i}" for i in range(6)}
    assert all(f.season == "2025" for t in ds.tubers(season="2025") for f in t.frames)
    assert len(ds.tubers(season="2023", split="test")) == 5
    assert len(ds.tubers(split="all")) == 17
    with pytest.raises(CoreppError, match="--season 2024: no tuber of that season"):
        ds.tubers(season="2024")
    with pytest.raises(CoreppError, match="expected a year"):
        ds.tubers(season="last")
    # The 2023-only copy: growing_season, weight_class, no split column (no disagreement to warn about).
    variant = open_dataset(build_real_tables(tmp_path / "v", ground_truth="ground_truth_2023_variant.csv",
                                             split_json=False))
    assert variant.seasons == ["2023"] and len(variant.tubers()) == 12
    assert variant.tuber("R1-3").volume_ml == 143.0 and variant.tuber("R1-3").volume_source == "volume_metashape"
    assert variant.tuber("R1-1").volume_ml == pytest.approx(79.7198675285296)  # mesh_traits.csv has R1-1
    assert all(t.split == "" for t in variant.tubers())
    # No growing_season, no measurement_day: the mesh_traits.csv year.
    gt = root_without_dates = tmp_path / "nodates"
    build_real_tables(gt)
    text = (gt / "ground_truth.csv").read_text().replace("28-09-2025", "")
    (gt / "ground_truth.csv").write_text(text)
    assert open_dataset(root_without_dates).tuber("2025-003").season == "2025"


def test_the_2023_copy_with_the_paper_split(tmp_path: Path, caplog) -> None:
    root = build_real_tables(tmp_path / "v", ground_truth="ground_truth_2023_variant.csv", split_json=False)
    with caplog.at_level(logging.WARNING, logger="corepp.data"):
        ds = open_dataset(root, split_file="paper")
    assert not [r for r in caplog.records if "split column" in r.getMessage()]  # that copy has no split column
    assert {t.tuber_id for t in ds.tubers(split="train")} == {"R2-1", "R2-2"}
    assert len(ds.tubers(split="val")) == 10


def test_predict_keeps_one_season(tmp_path: Path) -> None:
    root = build_real_tables(tmp_path / "real")
    frames = list_frames([root])
    kept = select_season(frames, "2025")
    assert {r.frame.tuber_id for r in kept} == {f"2025-00{i}" for i in range(6)}
    assert select_season(frames, None) == frames
    with pytest.raises(CoreppError, match=r"--season 2024: none of the 34 frames is of that season \(seasons here"):
        select_season(frames, "2024")
    (root / "ground_truth.csv").unlink()
    (root / "mesh_traits.csv").unlink()
    (root / "split.json").unlink()
    with pytest.raises(CoreppError, match="no tuber has a season"):
        select_season(list_frames([root]), "2025")
    with pytest.raises(CoreppError, match="expected a year"):
        PredictConfig(season="25")


@pytest.mark.skipif(shutil.which("make") is None, reason="make is not installed")
@pytest.mark.parametrize("real", [True, False])
def test_make_weights_uses_the_papers_split_on_the_real_dataset(tmp_path: Path, real: bool) -> None:
    data = tmp_path / "data"
    data.mkdir()
    if real:  # the real tables as published, no split.json: the paper's split
        (data / "ground_truth.csv").write_bytes((TABLES / "ground_truth.csv").read_bytes())
    else:  # our synthetic recordings (the note column says so): their own split column
        (data / "ground_truth.csv").write_text("label,split,note\nsyn1-000,train,synthetic\n")
    proc = subprocess.run(["make", "-n", "-C", str(REPO), "weights", f"DATA={data}", f"RUNS={tmp_path / 'runs'}"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    lines = [ln for ln in proc.stdout.splitlines()
             if ln.startswith(("corepp train-decoder", "corepp reconstruct", "corepp train-encoder",
                               "corepp fit-baseline"))]
    assert len(lines) == 5
    assert all(("--split-file paper" in ln) == real for ln in lines), lines
    (data / "split.json").write_text("{}")  # the dataset's own split.json wins (open_dataset reads it)
    proc = subprocess.run(["make", "-n", "-C", str(REPO), "weights", f"DATA={data}", f"RUNS={tmp_path / 'runs'}"],
                          capture_output=True, text=True, timeout=60)
    assert "--split-file" not in proc.stdout


def test_viewer_takes_split_file_and_season_and_passes_them_to_its_evaluation(tmp_path: Path) -> None:
    from corepp.cli.evaluate import parse_args as parse_evaluate
    from corepp.evaluate import EvaluateConfig
    from corepp_viewer.config import parse_args
    from corepp_viewer.demo import results_dir_for
    from corepp_viewer.results import TABLE_METHODS
    from corepp_viewer.state import SharedState

    root = build_real_tables(tmp_path / "real", split_json=False)
    config = parse_args(["--data", str(root), "--split", "all", "--split-file", "paper", "--season", "2025"])
    assert (config.split_file, config.season) == ("paper", "2025")
    st = SharedState(config, results_dir=tmp_path / "results")
    st.set_dataset(open_dataset(root, split_file=config.split_file))
    assert [t.tuber_id for t in st.tubers] == [f"2025-00{i}" for i in range(6)]
    command = st.job.command(st.dataset.root)
    assert command[command.index("--split-file") + 1] == "paper" and command[command.index("--season") + 1] == "2025"
    # The child's settings are the EvaluateConfig the viewer built (corepp.cli_config.to_argv), read back whole.
    assert command[1:4] == ["-m", "corepp.cli", "evaluate"]
    options, child = parse_evaluate(command[4:])
    assert child == EvaluateConfig(methods=TABLE_METHODS, chamfer_points=config.chamfer_points)
    assert (options.split, options.split_file, options.season) == ("all", "paper", "2025")
    # Another split file or season is another evaluation: another cache folder.
    assert results_dir_for(root, "all") != results_dir_for(root, "all", season="2025")
    assert results_dir_for(root, "all", split_file="paper") != results_dir_for(root, "all")


def test_split_json_beside_a_partial_public_download_keeps_it_public(tmp_path: Path) -> None:
    root = build_real_tables(tmp_path / "real")
    shutil.rmtree(root / "1_rgbd" / "1_image")
    shutil.rmtree(root / "2_sfm" / "1_mesh")  # only the ground-truth clouds (2_sfm/2_pcd) are left
    ds = open_dataset(root)
    assert ds.layout == "public" and ds.split_path == root / "split.json"
    assert ds.tuber("R12-1").split == "test" and ds.tuber("R12-1").gt_points_path is not None
