"""The summary tables of ``corepp evaluate``, recomputed independently from a per-frame table."""

from __future__ import annotations

import math

import numpy as np
import pandas as pd
import pytest

from corepp.bands import BAND_LABELS, band_label, size_class
from corepp.summaries import summary_tables, write_summaries


def test_band_and_size_class_edges():
    assert band_label(0) == "0-100"
    assert band_label(99.9) == "0-100"
    assert band_label(100) == "100-150"
    assert band_label(649) == "600-650"
    assert band_label(650) == "650-720"
    assert band_label(720) == "650-720"
    assert len(BAND_LABELS) == 13
    assert size_class(99.0) == "0-100"
    assert size_class(100.0) == "100-150"
    assert size_class(499.0) == "200-500"
    assert size_class(None) == ""


def _table(seed: int = 0, n: int = 120) -> pd.DataFrame:
    rng = np.random.default_rng(seed)
    true = rng.uniform(50, 300, n)
    vpos = rng.integers(0, 720, n)
    df = pd.DataFrame({
        "tuber_id": [f"t{i // 6}" for i in range(n)],
        "frame": [f"t{i // 6}_{v:03d}" for i, v in enumerate(vpos)],
        "vertical_px": vpos,
        "band": [band_label(v) for v in vpos],
        "cultivar": rng.choice(["Sayaka", "Corolle"], n),
        "true_volume_ml": true,
        "size_class": [size_class(t) for t in true],
    })
    for m, sd in (("corepp", 10.0), ("linear", 30.0)):
        pred = true + rng.normal(0, sd, n)
        status = np.where(rng.random(n) < 0.05, "failed", "ok")
        df[f"{m}_volume_ml"] = np.where(status == "ok", pred, np.nan)
        df[f"{m}_error_ml"] = df[f"{m}_volume_ml"] - true
        df[f"{m}_rel_error_pct"] = 100 * df[f"{m}_error_ml"] / true
        df[f"{m}_chamfer_mm"] = np.where(status == "ok", rng.uniform(1, 4, n), np.nan) if m == "corepp" else np.nan
        df[f"{m}_fscore"] = np.where(status == "ok", rng.uniform(70, 99, n), np.nan) if m == "corepp" else np.nan
        df[f"{m}_precision"] = df[f"{m}_fscore"]
        df[f"{m}_recall"] = df[f"{m}_fscore"]
        df[f"{m}_total_ms"] = rng.uniform(5, 50, n)
        df[f"{m}_status"] = status
    return df


def _rmse(err) -> float:
    err = np.asarray(err, dtype=float)
    err = err[np.isfinite(err)]
    return float(np.sqrt(np.mean(err**2))) if len(err) else math.nan


def test_method_table_matches_an_independent_computation():
    df = _table()
    tables = summary_tables(df, ["corepp", "linear"])
    methods = tables["methods"].set_index("method")
    for m in ("corepp", "linear"):
        ok = df[df[f"{m}_status"] == "ok"]
        assert methods.loc[m, "n"] == len(df)
        assert methods.loc[m, "n_failed"] == int((df[f"{m}_status"] != "ok").sum()) > 0
        assert methods.loc[m, "rmse_ml"] == pytest.approx(_rmse(ok[f"{m}_volume_ml"] - ok["true_volume_ml"]))
        # a failure counts as predicting 0 ml in the second RMSE: never dropped silently
        with_zero = np.where(
            df[f"{m}_status"] == "ok", df[f"{m}_volume_ml"] - df["true_volume_ml"], -df["true_volume_ml"]
        )
        assert methods.loc[m, "rmse_failed_as_zero_ml"] == pytest.approx(_rmse(with_zero))
    assert methods.loc["corepp", "chamfer_mm"] == pytest.approx(
        df.loc[df.corepp_status == "ok", "corepp_chamfer_mm"].mean()
    )


def test_slope_and_share_of_the_mean_volume():
    """A method that shrinks every volume toward 150 ml by a fifth has slope 0.8 and an RMSE of known share."""
    df = _table(4)
    true = df["true_volume_ml"]
    df["corepp_volume_ml"] = np.where(df.corepp_status == "ok", 150.0 + 0.8 * (true - 150.0), np.nan)
    df["corepp_error_ml"] = df["corepp_volume_ml"] - true
    row = summary_tables(df, ["corepp"])["methods"].set_index("method").loc["corepp"]
    ok = df[df.corepp_status == "ok"]
    assert row["slope"] == pytest.approx(0.8)
    assert row["mean_true_volume_ml"] == pytest.approx(ok.true_volume_ml.mean())  # over the scored frames only
    assert row["rmse_pct_of_mean"] == pytest.approx(100 * _rmse(ok.corepp_error_ml) / ok.true_volume_ml.mean())


def test_season_ratios_take_out_the_size_mix():
    """Errors proportional to the volume, a 2025 season of tubers twice as large: the RMSE doubles (ratio 2),
    its share of each season's mean volume does not (ratio 1)."""
    rng = np.random.default_rng(5)
    base, rel_base = rng.uniform(50, 250, 100), rng.normal(0, 0.08, 100)
    n = 200
    season = np.repeat(["2023", "2025"], 100)
    true = np.concatenate([base, 2 * base])
    rel = np.concatenate([rel_base, rel_base])  # the same relative errors in both seasons
    df = pd.DataFrame({"tuber_id": [f"t{i}" for i in range(n)], "frame": [f"t{i}_000" for i in range(n)],
                       "season": season, "true_volume_ml": true, "corepp_volume_ml": true * (1 + rel),
                       "corepp_status": "ok", "corepp_total_ms": 1.0})
    df["corepp_error_ml"] = df.corepp_volume_ml - true
    df["corepp_rel_error_pct"] = 100 * rel
    df = df.assign(band="0-100", cultivar="Kitahime", size_class=[size_class(t) for t in true], vertical_px=50)
    tables = summary_tables(df, ["corepp"])
    r = tables["season_ratios"].iloc[0]
    assert (r["season"], r["against"]) == ("2025", "2023")
    assert r["rmse_ratio"] == pytest.approx(2.0)
    assert r["rmse_pct_of_mean_ratio"] == pytest.approx(1.0)
    assert r["mean_true_volume_ratio"] == pytest.approx(2.0)
    seasons = tables["seasons"].set_index("season")
    assert seasons.loc["2025", "rmse_ml"] == pytest.approx(_rmse(df.corepp_error_ml[season == "2025"]))
    one_season = summary_tables(df[season == "2023"], ["corepp"])
    assert "season_ratios" not in one_season


def test_band_size_and_cultivar_tables_match_groupby():
    df = _table(1)
    tables = summary_tables(df, ["corepp", "linear"])
    bands = tables["bands"].set_index("band")
    assert list(bands.index) == list(BAND_LABELS)
    assert bands["n_frames"].sum() == len(df)
    for band, part in df.groupby("band"):
        ok = part[part.corepp_status == "ok"]
        assert bands.loc[band, "corepp_rmse_ml"] == pytest.approx(_rmse(ok.corepp_error_ml))
        assert bands.loc[band, "corepp_n_failed"] == int((part.corepp_status != "ok").sum())
    sizes = tables["size_classes"].set_index("size_class")
    for cls, part in df.groupby("size_class"):
        ok = part[part.linear_status == "ok"]
        assert sizes.loc[cls, "linear_rmse_ml"] == pytest.approx(_rmse(ok.linear_error_ml))
    cultivars = tables["cultivars"].set_index("cultivar")
    assert set(cultivars.index) == {"Sayaka", "Corolle"}
    assert cultivars["n_frames"].sum() == len(df)


def test_worst_tubers_are_sorted_by_mean_absolute_error():
    df = _table(2)
    worst = summary_tables(df, ["corepp", "linear"])["worst"]
    expected = df.assign(a=df.corepp_error_ml.abs()).groupby("tuber_id")["a"].mean().sort_values(ascending=False)
    assert list(worst["tuber_id"]) == list(expected.index[:10])
    assert worst["mean_abs_error_ml"].iloc[0] == pytest.approx(expected.iloc[0])
    row = worst.iloc[0]
    frames = df[df.tuber_id == row.tuber_id]
    assert row.worst_frame == frames.loc[frames.corepp_error_ml.abs().idxmax(), "frame"]


def test_summaries_are_written_as_markdown_and_csv(tmp_path):
    df = _table(3)
    write_summaries(df, ["corepp", "linear"], tmp_path)
    text = (tmp_path / "summary.md").read_text()
    for title in ("Table 3", "Table 4", "Table 5", "13 image bands", "Worst tubers"):
        assert title in text
    for name in ("methods", "size_classes", "cultivars", "bands", "worst"):
        assert (tmp_path / f"summary_{name}.csv").exists()
    back = pd.read_csv(tmp_path / "summary_methods.csv")
    assert set(back["method"]) == {"corepp", "linear"}
