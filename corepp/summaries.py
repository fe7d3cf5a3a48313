"""The analysis tables of an evaluation, computed from its per-frame table (``corepp evaluate``'s
``summary.md`` and ``summary_<table>.csv``; ``corepp compare`` scores published rows with the same
:func:`group_stats`).

The tables: ``methods`` (paper Table 3), ``seasons`` (the methods table per growing season, when the tables give
seasons), ``season_ratios`` (each later season's RMSE over the first's, in ml and relative to each season's mean
volume), ``size_classes`` (Table 4), ``cultivars`` (Table 5), ``bands`` (13 image bands), ``worst`` (worst
tubers). Failures are never dropped silently: each group has ``n``, ``n_failed``, the RMSE over the successful
frames and ``rmse_failed_as_zero_ml`` (a failed frame counted as predicting 0 ml, which is what the reference
implementation records before silently dropping such frames).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import numpy as np
import pandas as pd

from corepp.bands import BAND_LABELS, SIZE_LABELS
from corepp.outdir import write_atomic, write_text_atomic

__all__ = ["WEIGHT_ONLY", "TITLES", "volume_slope", "group_stats", "season_ratios", "summary_tables",
           "markdown_text", "write_summaries"]

#: ``volume_source`` of a tuber with a weight and no volume in any table: its frames are listed, not scored.
WEIGHT_ONLY = "weight only"


def volume_slope(true_ml: np.ndarray, predicted_ml: np.ndarray) -> float:
    """Least-squares slope of predicted on true volume: 1 when the errors do not grow or shrink with size, below
    1 when large tubers come out too small and small ones too large (NaN for fewer than 2 distinct truths)."""
    if len(true_ml) < 2 or float(np.ptp(true_ml)) == 0.0:
        return math.nan
    return float(np.polyfit(true_ml, predicted_ml, 1)[0])


def group_stats(df: pd.DataFrame, m: str) -> dict:
    """Accuracy and time of method ``m`` over the frames of ``df`` (skipped frames are not counted).

    Besides the RMSE in ml it gives the RMSE as a percentage of the group's mean true volume and the slope of
    predicted on true volume, because two groups with different size mixes (the 2023 and 2025 seasons: the
    2025 Kitahime are larger) cannot be compared by their RMSE in ml alone: a method whose error grows with
    size has the larger RMSE on the group of larger tubers.
    """
    status = df.get(f"{m}_status", pd.Series(["skipped"] * len(df), index=df.index))
    ran = df[status != "skipped"]
    ok_all = ran[ran[f"{m}_status"] == "ok"] if len(ran) else ran
    # A frame without a ground-truth volume has no error: it counts in n (and in the times) but in no
    # accuracy number, so it can neither read as error 0 nor turn a whole RMSE into NaN.
    has_gt = ran["true_volume_ml"].notna() if len(ran) else pd.Series([], dtype=bool)
    scored = ran[has_gt]
    ok = scored[scored[f"{m}_status"] == "ok"] if len(scored) else scored
    n, n_ok = len(ran), len(ok)
    err = ok[f"{m}_error_ml"].to_numpy(dtype=float) if n_ok else np.zeros(0)
    failed_true = (
        scored.loc[scored[f"{m}_status"] != "ok", "true_volume_ml"].to_numpy(dtype=float)
        if len(scored)
        else np.zeros(0)
    )
    err_zero = np.concatenate([err, -failed_true])
    true = ok["true_volume_ml"].to_numpy(dtype=float) if n_ok else np.zeros(0)
    mean_true = float(np.mean(true)) if n_ok else math.nan
    rmse = float(np.sqrt(np.mean(err**2))) if n_ok else math.nan
    def mean(col: str) -> float:  # surface metrics and times: every successful frame (no volume needed)
        return (float(np.nanmean(ok_all[col].to_numpy(dtype=float)))
                if len(ok_all) and col in ok_all and ok_all[col].notna().any() else math.nan)
    return {
        "n": n, "n_failed": n - len(ok_all), "n_no_gt": n - len(scored),
        "rmse_ml": rmse,
        "rmse_failed_as_zero_ml": float(np.sqrt(np.mean(err_zero**2))) if len(err_zero) else math.nan,
        "bias_ml": float(np.mean(err)) if n_ok else math.nan,
        "mean_true_volume_ml": mean_true,
        "rmse_pct_of_mean": 100.0 * rmse / mean_true if n_ok and mean_true else math.nan,
        "slope": volume_slope(true, true + err),
        "mae_ml": float(np.mean(np.abs(err))) if n_ok else math.nan,
        "mean_abs_rel_error_pct": float(np.mean(np.abs(ok[f"{m}_rel_error_pct"]))) if n_ok else math.nan,
        "chamfer_mm": mean(f"{m}_chamfer_mm"), "precision_pct": mean(f"{m}_precision"),
        "recall_pct": mean(f"{m}_recall"), "fscore_pct": mean(f"{m}_fscore"),
        "time_ms": mean(f"{m}_total_ms"),
        "time_p90_ms": float(np.nanpercentile(ok_all[f"{m}_total_ms"], 90)) if len(ok_all) else math.nan,
    }


def season_ratios(seasons: pd.DataFrame, methods: Sequence[str]) -> pd.DataFrame:
    """Each later season's RMSE over the first season's, per method: in ml, and as a share of each season's
    mean true volume. The second takes out the seasons' size mix (the 2025 Kitahime are larger than 2023's, so
    an error that grows with size alone makes the first ratio exceed 1); what is left is the set-up and whatever
    else differs between the seasons' tubers (their cultivars, their shapes at a given size)."""
    def ratio(a: float, b: float) -> float:
        return float(a) / float(b) if math.isfinite(a) and math.isfinite(b) and b > 0 else math.nan
    rows = []
    for m in methods:
        per = seasons[seasons["method"] == m].set_index("season")
        first = per.index[0]
        for season in per.index[1:]:
            rows.append({"method": m, "season": season, "against": first, **{
                f"{col.removesuffix('_ml')}_ratio": ratio(per.at[season, col], per.at[first, col])
                for col in ("rmse_ml", "rmse_pct_of_mean", "mean_true_volume_ml")}})
    return pd.DataFrame(rows)


def summary_tables(table: pd.DataFrame, methods: Sequence[str]) -> dict[str, pd.DataFrame]:
    """The paper's analysis tables computed from the per-frame table (``seasons``: the methods table of each
    season, when the tables give seasons; ``season_ratios``: with two seasons or more)."""
    methods_rows = [{"method": m, **group_stats(table, m)} for m in methods]
    out = {"methods": pd.DataFrame(methods_rows)}
    seasons = sorted(s for s in table["season"].dropna().unique() if s) if "season" in table else []
    if seasons:
        out["seasons"] = pd.DataFrame([{"season": season, "method": m,
                                        **group_stats(table[table["season"] == season], m)}
                                       for season in seasons for m in methods])
        if len(seasons) > 1:
            out["season_ratios"] = season_ratios(out["seasons"], methods)
    for name, col, labels in (("size_classes", "size_class", SIZE_LABELS), ("cultivars", "cultivar", None),
                              ("bands", "band", BAND_LABELS)):
        keys = labels if labels is not None else sorted(table[col].dropna().unique())
        rows = []
        for key in keys:
            part = table[table[col] == key]
            row = {col: key, "n_frames": len(part)}
            for m in methods:
                s = group_stats(part, m)
                row.update({f"{m}_rmse_ml": s["rmse_ml"], f"{m}_n_failed": s["n_failed"], f"{m}_n": s["n"]})
                if name != "bands":
                    row.update({f"{m}_chamfer_mm": s["chamfer_mm"], f"{m}_fscore_pct": s["fscore_pct"]})
            rows.append(row)
        out[name] = pd.DataFrame(rows)
    primary = next((m for m in ("corepp", *methods) if m in methods), None)
    if primary is not None and f"{primary}_error_ml" in table:
        t = table.assign(_abs=table[f"{primary}_error_ml"].abs())
        if "volume_source" in t:
            t = t[t["volume_source"] != WEIGHT_ONLY]  # not scored: neither worst nor best
        worst = (t.groupby("tuber_id")
                  .agg(cultivar=("cultivar", "first"), true_volume_ml=("true_volume_ml", "first"),
                       n_frames=("frame", "size"), mean_abs_error_ml=("_abs", "mean"),
                       mean_error_ml=(f"{primary}_error_ml", "mean"))
                  .reset_index())
        # The worst frame of tubers with an error at all (a tuber whose frames all failed, or a weight-only
        # tuber, has none: idxmax refuses an all-NaN group).
        worst_idx = t.dropna(subset=["_abs"]).groupby("tuber_id")["_abs"].idxmax()
        worst["worst_frame"] = [table.loc[worst_idx[i], "frame"] if i in worst_idx.index else ""
                                for i in worst["tuber_id"]]
        worst = worst.sort_values("mean_abs_error_ml", ascending=False, na_position="first").head(10)
        worst.insert(0, "method", primary)
        out["worst"] = worst.reset_index(drop=True)
    return out


def markdown_text(df: pd.DataFrame) -> str:
    """``df`` as a markdown table (floats to two decimals, NaN as ``nan``): the summaries' and
    ``corepp compare``'s one table format."""
    cols = list(df.columns)
    def fmt(v) -> str:
        if isinstance(v, float):
            return "nan" if not math.isfinite(v) else f"{v:.2f}"
        return str(v)
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(fmt(v) for v in row) + " |" for row in df.itertuples(index=False)]
    return "\n".join(lines)


TITLES = {
    "methods": "Methods: accuracy and time per tuber (paper Table 3)",
    "seasons": "Methods per growing season",
    "season_ratios": "Seasons against the first: RMSE ratio in ml and as a share of each season's mean volume",
    "size_classes": "Size classes (paper Table 4)",
    "cultivars": "Cultivars (paper Table 5)",
    "bands": "13 image bands by vertical position: volume RMSE per region",
    "worst": "Worst tubers (mean absolute volume error over their frames)",
}


def write_summaries(table: pd.DataFrame, methods: Sequence[str], out_dir: Path) -> dict[str, pd.DataFrame]:
    """Write ``summary.md`` and one ``summary_<name>.csv`` per table."""
    tables = summary_tables(table, methods)
    parts = ["# corepp evaluation", "",
             f"{len(table)} frames of {table['tuber_id'].nunique()} tubers. RMSE over successful frames; "
             "failures are counted in n_failed and in rmse_failed_as_zero_ml. Chamfer distance: the reference "
             "variant (mean unsquared nearest-neighbour distance in each direction, the two averaged, mm)."]
    if "volume_source" in table:
        sources = table.drop_duplicates("tuber_id")["volume_source"].value_counts()
        named = {"mesh_traits": "mesh_traits.csv volume (cm3)", "volume_metashape": "ground_truth.csv volume_metashape",
                 WEIGHT_ONLY: "weight only (no volume: not scored)", "": "no volume"}
        parts += ["", "True volumes, tubers by source: " + "; ".join(
            f"{named.get(k, k)} {v}" for k, v in sources.items()) + "."]
    for name, df in tables.items():
        write_atomic(out_dir / f"summary_{name}.csv", partial(df.to_csv, index=False))
        parts += ["", f"## {TITLES[name]}", "", markdown_text(df)]
    write_text_atomic(out_dir / "summary.md", "\n".join(parts) + "\n")
    return tables
