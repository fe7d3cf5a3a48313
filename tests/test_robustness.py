"""The perturbation benchmark (corepp bench --robustness): its statistics, its options, and a run end to end."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

from corepp.cli import main
from corepp.robustness import BASELINE, RobustnessConfig, perturbations, season_table, summarise


def _rows(perturbation: str, volumes: list[float | None], statuses: list[str], truth: list[float]) -> list[dict]:
    return [{"frame": f"f{i}", "tuber": f"t{i}", "season": "2023" if i < 2 else "2025", "perturbation": perturbation,
             "method": "corepp", "status": s, "volume_ml": v, "true_volume_ml": t, "reason": ""}
            for i, (v, s, t) in enumerate(zip(volumes, statuses, truth))]


def test_summary_compares_each_frame_with_its_own_recorded_prediction():
    truth = [100.0, 100.0, 100.0, 100.0, 100.0]
    table = pd.DataFrame(
        _rows(BASELINE, [100.0, 200.0, 50.0, 100.0, 100.0], ["ok"] * 5, truth)
        + _rows("skirt", [110.0, 180.0, 55.0, None, None], ["ok", "ok", "ok", "failed", "not applied"], truth))
    row = summarise(table).iloc[0]
    assert (row["frames"], row["compared"], row["failed"], row["not_applied"]) == (5, 3, 1, 1)
    # |dV|/V of the compared frames: 10 %, 10 %, 10 % (the not-applied frame is not counted as unchanged).
    assert row["median_abs_dv_pct"] == pytest.approx(10.0)
    assert row["median_dv_pct"] == pytest.approx(10.0)  # +10, -10, +10
    rmse0 = np.sqrt((0 + 100**2 + 50**2) / 3)
    rmse1 = np.sqrt((10**2 + 80**2 + 45**2) / 3)
    assert row["rmse_recorded_ml"] == pytest.approx(rmse0)
    assert row["rmse_change_ml"] == pytest.approx(rmse1 - rmse0)
    # By season: f0, f1 are 2023 (+10 %, -10 %), f2-f4 2025 (+10 %; one failed, one not applied).
    seasons = summarise(table, by_season=True).set_index("season")
    assert seasons.loc["2023", "median_dv_pct"] == pytest.approx(0.0)
    assert (seasons.loc["2025", "median_dv_pct"], seasons.loc["2025", "compared"]) == (pytest.approx(10.0), 1)
    assert "| skirt | +0.0 | +10.0 |" in season_table(summarise(table, by_season=True), ["corepp"])


def test_every_perturbation_of_the_issue_is_in_the_table():
    names = [p.name for p in perturbations(RobustnessConfig())]
    assert names == ["flank-skirt", "more-holes", "mask-eroded-3px", "mask-dilated-3px", "depth-noise-x2",
                     "camera-higher-10mm", "camera-lower-10mm", "pin-hidden", "brighter-20pct", "darker-20pct"]
    assert [p.name for p in perturbations(RobustnessConfig(mask_px=2, camera_shift_mm=5.0))][2:6] == [
        "mask-eroded-2px", "mask-dilated-2px", "depth-noise-x2", "camera-higher-5mm"]


@pytest.mark.parametrize("args, option", [(["--methods", "corepp,nope"], "--methods"),
                                          (["--holes-share", "1.5"], "--holes-share"),
                                          (["--mask-px", "0"], "--mask-px")])
def test_bad_robustness_options_are_one_line_before_anything_runs(args, option, capsys, tmp_path):
    # The dataset does not exist: had anything been loaded first, the error would be about it.
    try:
        code = main(["bench", "--robustness", "--data", str(tmp_path / "missing"), *args])
    except SystemExit as exc:  # refused by the parser
        code = exc.code
    err = capsys.readouterr().err.strip()
    assert code not in (0, None)
    assert len(err.splitlines()) == 1 and option in err


def test_robustness_options_without_robustness_are_refused_not_ignored(capsys, tmp_path):
    code = main(["bench", "--data", str(tmp_path / "missing"), "--methods", "core"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1 and "--methods" in err and "--robustness" in err
    code = main(["bench", "--data", str(tmp_path / "missing"), "--robustness", "--clouds", "3"])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1 and "--clouds" in err


def test_the_pin_is_not_applied_where_its_colour_is_unknown():
    from corepp.camera import D405_1280x720
    from corepp.errors import CoreppError
    from corepp.records import FrameImages
    from corepp.robustness import FrameContext

    pin = next(p for p in perturbations(RobustnessConfig()) if p.name == "pin-hidden")
    images = FrameImages(np.zeros((720, 1280, 3), np.uint8), np.zeros((720, 1280), np.uint16),
                         np.ones((720, 1280), bool))
    for colour in (None, "magenta"):
        with pytest.raises(CoreppError, match="not a known pin colour"):
            pin.apply(images, FrameContext(D405_1280x720, colour), np.random.default_rng(0))


def test_robustness_bench_end_to_end(tiny_assets, tmp_path, monkeypatch, capsys):
    from corepp.complete import Completer, CompleterConfig
    from corepp.data import open_dataset

    monkeypatch.setenv("COREPP_ASSETS", str(tiny_assets.assets))
    out = tmp_path / "robust"
    code = main(["bench", "--robustness", "--data", str(tiny_assets.root), "--frames", "3", "--threads", "1",
                 "--methods", "corepp,linear", "--quiet", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    summary = pd.read_csv(out / "robustness.csv")
    frames = pd.read_csv(out / "robustness_frames.csv", dtype={"season": str})
    by_season = pd.read_csv(out / "robustness_by_season.csv", dtype={"season": str})
    assert set(frames["season"]) == {"2023"}  # the tiny set is recorded with the 2023 set-up
    assert len(by_season) == len(summary)
    names = [p.name for p in perturbations(RobustnessConfig())]
    assert list(summary["perturbation"].unique()) == names
    assert set(summary["method"]) == {"corepp", "linear"}
    assert (summary["frames"] == 3).all()
    assert (summary["compared"] + summary["failed"] + summary["not_applied"] == summary["frames"]).all()
    assert len(frames) == (len(names) + 1) * 3 * 2
    for name in names:
        assert name in printed and name in (out / "robustness.md").read_text()
    settings = json.loads((out / "robustness.json").read_text())
    assert settings["robustness"]["methods"] == ["corepp", "linear"] and settings["frames"] == 3
    assert set(settings["weights"]) == {"corepp", "linear"}  # which weights made these numbers

    # The recorded frames' volumes are those of the one inference path, run directly.
    tubers = open_dataset(tiny_assets.root).tubers(split="test", require_ground_truth=True)
    test_frames = [f for t in tubers for f in t.frames][:3]
    direct = Completer(CompleterConfig(method="corepp")).complete_batch(test_frames)
    base = frames[(frames["perturbation"] == BASELINE) & (frames["method"] == "corepp")].set_index("frame")
    for f, r in zip(test_frames, direct):
        assert base.loc[f.name, "volume_ml"] == pytest.approx(r.volume_ml, rel=1e-6)
    # The skirt reaches the networks and the box regression: their volumes move.
    skirt = summary[summary["perturbation"] == "flank-skirt"].set_index("method")
    assert (skirt["compared"] > 0).all() and (skirt["median_abs_dv_pct"] > 0).all()


def test_robustness_tables_of_other_settings_are_not_replaced_without_restart(tiny_assets, tmp_path, monkeypatch,
                                                                             capsys):
    """A rerun into a folder whose tables other weights or settings made is refused before it runs, naming the
    difference, and the old tables are left as they were; ``--restart`` replaces them; the same settings (the
    thread count may differ) simply make the tables again."""
    monkeypatch.setenv("COREPP_ASSETS", str(tiny_assets.assets))
    out = tmp_path / "robust"
    args = ["bench", "--robustness", "--data", str(tiny_assets.root), "--frames", "2", "--methods", "linear",
            "--quiet", "--out", str(out)]
    assert main([*args, "--threads", "1"]) == 0
    table = (out / "robustness.csv").read_bytes()
    assert main([*args, "--threads", "2"]) == 0  # a schedule setting: allowed, same numbers
    assert (out / "robustness.csv").read_bytes() == table
    capsys.readouterr()
    assert main([*args, "--seed", "7"]) != 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "robustness.json" in err[0] and "robustness.seed=0, now 7" in err[0]
    assert "--restart" in err[0] and (out / "robustness.csv").read_bytes() == table
    json_path = out / "robustness.json"
    stored = json.loads(json_path.read_text())
    stored["weights"]["linear"] = {"baseline": "0" * 64}  # as if other weights had made them
    json_path.write_text(json.dumps(stored))
    assert main(args) != 0
    assert "linear weights differ" in capsys.readouterr().err
    assert main([*args, "--seed", "7", "--restart"]) == 0
    assert json.loads(json_path.read_text())["robustness"]["seed"] == 7
    assert main(["bench", "--data", str(tiny_assets.root), "--restart"]) != 0  # not a timing-bench option
    assert "--restart is an option of --robustness" in capsys.readouterr().err
