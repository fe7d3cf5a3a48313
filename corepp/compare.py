"""``corepp compare RESULTS FILE.csv``: our evaluation beside published per-frame results, on the frames both have.

A published results file has one row per frame (the published CoRe++ code's rerun on the real test frames is
one): ``file_name`` ending in ``<id>_<NNN>.png`` (``NNN`` the frame number of the public layout's
``<id>_rgb_<NNN>.png``), ``unique_id``, ``gt_volume_ml``, ``pred_volume_ml``, ``chamfer_mm``, ``precision``,
``recall``, ``f1`` (in %), and timings. It is joined to a ``corepp evaluate`` folder's ``frames.parquet`` by tuber
and frame *number* (``045`` and ``45`` are the same frame: the copies pad differently).

A separate command rather than an ``evaluate`` option: the join is cheap and evaluation is not, so a reference
can be added, renamed or replaced without touching (or invalidating) the resumable results, and the evaluation's
settings stay the settings that made its rows.

Both sides are scored against *our* true volume (``mesh_traits.csv``'s ``volume (cm3)``, which the published
files' ``gt_volume_ml`` equals); where the two truths differ by more than :data:`GT_TOLERANCE_ML` the frames are
counted and named. Outputs in ``--out`` (default RESULTS): ``comparison.md``, ``comparison_methods.csv`` (per
reference, season and method: n, RMSE, bias, MAE, Chamfer, F), ``comparison_frames.csv`` (the joined frames) and
``comparison_differ.csv`` (the frames where our volume and the reference's differ most).
"""

from __future__ import annotations

import csv
import math
import re
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from corepp.checks import check_output_dir
from corepp.errors import CoreppError
from corepp.summaries import group_stats, markdown_text

__all__ = ["Reference", "read_reference", "join_reference", "compare", "frame_number", "GT_TOLERANCE_ML",
           "REQUIRED_COLUMNS", "tuber_advantage"]

#: Truths further apart than this (ml) are reported: the two sides would not be scored against the same volume.
GT_TOLERANCE_ML = 0.5
REQUIRED_COLUMNS = ("file_name", "pred_volume_ml")
_NAME = re.compile(r"^(?P<id>.+)_(?:rgb_)?(?P<number>\d+)$")
_NA = {"", "nan", "na", "n/a", "none", "null", "-"}
# reference column -> our per-method column suffix
_COLUMNS = {"pred_volume_ml": "volume_ml", "chamfer_mm": "chamfer_mm", "precision": "precision", "recall": "recall",
            "f1": "fscore", "exec_time_ms": "total_ms"}
_STATS = ("n", "n_failed", "rmse_ml", "bias_ml", "bias_pct", "mae_ml", "chamfer_mm", "fscore_pct")


@dataclass(frozen=True)
class Reference:
    """A published per-frame results file, read: ``frames`` has ``tuber_id, frame_number, ref_file_name,
    ref_season, ref_gt_volume_ml`` and one column per :data:`_COLUMNS` value, prefixed ``ref_``."""

    name: str
    path: Path
    frames: pd.DataFrame


def frame_number(text: str) -> int:
    """The frame number of a frame key or file stem's end (``"045"`` and ``"45"`` -> 45)."""
    return int(text)


def _number(text: str, column: str, *, path: Path, line: int) -> float:
    text = (text or "").strip()
    if text.lower() in _NA:
        return math.nan
    try:
        return float(text)
    except ValueError:
        raise CoreppError(f"line {line}: column {column} is {text!r}, not a number", path=path) from None


def read_reference(path: str | Path, name: str | None = None) -> Reference:
    """Read a published per-frame results CSV (module docstring).

    The tuber is ``unique_id`` when the file has it, else the id in ``file_name``; the season is ``year``, else
    ``growing_season``.

    Raises:
        CoreppError: Unreadable file, a required column missing, a ``file_name`` without ``_<NNN>`` at its end, a
            non-numeric cell, or a frame listed twice (naming the file and the line).
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            columns = [c.strip() for c in (reader.fieldnames or [])]
            rows = [{(k or "").strip(): (v or "") for k, v in r.items()} for r in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise CoreppError(f"reference results cannot be read ({err})", path=path) from err
    missing = [c for c in REQUIRED_COLUMNS if c not in columns]
    if missing:
        raise CoreppError(f"reference results lack the column(s) {', '.join(missing)} (columns: {columns})", path=path)
    records: list[dict] = []
    seen: dict[tuple[str, int], int] = {}
    for line, r in enumerate(rows, start=2):
        file_name = r["file_name"].strip()
        if not file_name:
            continue
        m = _NAME.match(Path(file_name.replace("\\", "/")).stem)
        if m is None:
            raise CoreppError(f"line {line}: file_name {file_name!r} does not end in <id>_<NNN>.png", path=path)
        tuber_id = r.get("unique_id", "").strip() or m["id"]
        key = (tuber_id, frame_number(m["number"]))
        if key in seen:
            raise CoreppError(f"line {line}: frame {key[1]} of tuber {tuber_id} already on line {seen[key]}", path=path)
        seen[key] = line
        rec = {"tuber_id": tuber_id, "frame_number": key[1], "ref_file_name": file_name,
               "ref_season": (r.get("year", "").strip() or r.get("growing_season", "").strip()).split(".")[0],
               "ref_gt_volume_ml": _number(r.get("gt_volume_ml", ""), "gt_volume_ml", path=path, line=line)}
        for column, suffix in _COLUMNS.items():
            rec[f"ref_{suffix}"] = _number(r.get(column, ""), column, path=path, line=line)
        records.append(rec)
    if not records:
        raise CoreppError("reference results have no rows", path=path)
    return Reference(name or path.stem, path, pd.DataFrame.from_records(records))


def _methods_of(table: pd.DataFrame) -> list[str]:
    return [c[: -len("_status")] for c in table.columns if c.endswith("_status")]


def join_reference(table: pd.DataFrame, reference: Reference) -> tuple[pd.DataFrame, dict[str, int]]:
    """Our per-frame table joined to ``reference`` on (tuber, frame number): the frames both have, with the
    reference as one more method named ``reference.name`` (its errors against our true volume), and the counts
    ``matched``, ``reference_only`` (its frames we lack), ``ours_only`` and ``gt_mismatch``.

    Raises:
        CoreppError: Not one frame in common (naming a few ids of each side), or the name is one of our methods.
    """
    name = reference.name
    if name in _methods_of(table):
        raise CoreppError(f"--name {name}: that is one of our methods; name the reference otherwise")
    ours = table.assign(frame_number=[frame_number(k) for k in table["frame_key"].astype(str)])
    ours["tuber_id"] = ours["tuber_id"].astype(str)
    joined = ours.merge(reference.frames, on=["tuber_id", "frame_number"], how="inner")
    counts = {"matched": len(joined), "reference_only": len(reference.frames) - len(joined),
              "ours_only": len(ours) - len(joined)}
    if joined.empty:
        raise CoreppError(
            f"no frame in common: our tubers {sorted(ours['tuber_id'].unique())[:3]}..., the reference's "
            f"{sorted(reference.frames['tuber_id'].unique())[:3]}... (joined on tuber id and frame number)",
            path=reference.path,
        )
    true = joined["true_volume_ml"].to_numpy(dtype=float)
    ours_season = joined["season"] if "season" in joined else pd.Series([""] * len(joined), index=joined.index)
    joined["season"] = [s if isinstance(s, str) and s else r for s, r in zip(ours_season, joined["ref_season"])]
    pred = joined["ref_volume_ml"].to_numpy(dtype=float)
    joined[f"{name}_status"] = np.where(np.isfinite(pred), "ok", "failed")
    for suffix in _COLUMNS.values():
        joined[f"{name}_{suffix}"] = joined[f"ref_{suffix}"]
    joined[f"{name}_error_ml"] = pred - true
    joined[f"{name}_rel_error_pct"] = 100.0 * (pred - true) / true
    gt_diff = np.abs(joined["ref_gt_volume_ml"].to_numpy(dtype=float) - true)
    counts["gt_mismatch"] = int(np.sum(np.isfinite(gt_diff) & (gt_diff > GT_TOLERANCE_ML)))
    return joined, counts


def _stats(df: pd.DataFrame, method: str) -> dict:
    s = group_stats(df, method)
    ok = df[(df[f"{method}_status"] == "ok") & df["true_volume_ml"].notna()]
    s["bias_pct"] = float(np.mean(ok[f"{method}_rel_error_pct"])) if len(ok) else math.nan
    return {k: s[k] for k in _STATS}


def tuber_advantage(joined: pd.DataFrame, method: str, name: str) -> pd.DataFrame:
    """Per tuber: mean absolute volume error of ``method`` and of the reference ``name`` on the frames both have,
    and ``advantage_ml`` = theirs - ours (positive: we beat the reference by that much)."""
    both = joined[(joined[f"{method}_status"] == "ok") & (joined[f"{name}_status"] == "ok")]
    out = both.assign(_ours=both[f"{method}_error_ml"].abs(), _ref=both[f"{name}_error_ml"].abs()).groupby(
        "tuber_id").agg(season=("season", "first"), n_frames=("frame", "size"), ours_mae_ml=("_ours", "mean"),
                        reference_mae_ml=("_ref", "mean")).reset_index()
    out["advantage_ml"] = out["reference_mae_ml"] - out["ours_mae_ml"]
    return out.sort_values(["advantage_ml", "tuber_id"], ascending=[False, True]).reset_index(drop=True)


def compare(results: str | Path, references: Sequence[Reference], out_dir: str | Path | None = None, *,
            top: int = 10) -> dict[str, pd.DataFrame]:
    """Compare the evaluation in ``results`` with each reference; write the tables to ``out_dir`` (module
    docstring) and return them (``methods``, ``frames``, ``differ``, ``tubers``, ``counts``).

    Raises:
        CoreppError: ``results`` is not a ``corepp evaluate`` folder, or a reference shares no frame with it.
    """
    results = Path(results)
    path = results / "frames.parquet"
    if not path.is_file():
        raise CoreppError("not a corepp evaluate folder (no frames.parquet)", path=results)
    table = pd.read_parquet(path)
    for column in ("tuber_id", "frame_key", "true_volume_ml"):
        if column not in table:
            raise CoreppError(f"frames.parquet has no {column} column: not a corepp evaluate table", path=path)
    out = Path(out_dir) if out_dir is not None else results
    check_output_dir(out)
    methods = _methods_of(table)
    primary = "corepp" if "corepp" in methods else methods[0]
    method_rows, frames, differ, tubers, counts = [], [], [], [], []
    parts = ["# corepp beside published per-frame results", "",
             f"Ours: {results}. Joined on tuber id and frame number; every method scored against our true volume, "
             "on the frames both sides have. Bias % is the mean signed relative error."]
    for ref in references:
        joined, n = join_reference(table, ref)
        seasons = sorted(s for s in joined["season"].unique() if s)
        rows = [{"reference": ref.name, "season": season, "method": m,
                 **_stats(joined if season == "all" else joined[joined["season"] == season], m)}
                for season in ["all", *seasons] for m in [*methods, ref.name]]
        method_rows += rows
        counts.append({"reference": ref.name, "file": str(ref.path), **n})
        gap = joined.assign(reference=ref.name,
                            volume_gap_ml=joined[f"{primary}_volume_ml"] - joined[f"{ref.name}_volume_ml"])
        gap = gap.assign(_abs=gap["volume_gap_ml"].abs()).sort_values(["_abs", "frame"], ascending=[False, True])
        keep = ["reference", "frame", "season", "true_volume_ml", f"{primary}_volume_ml", f"{ref.name}_volume_ml",
                "volume_gap_ml", f"{primary}_error_ml", f"{ref.name}_error_ml"]
        differ.append(gap.head(top)[keep].rename(columns={f"{ref.name}_volume_ml": "reference_volume_ml",
                                                          f"{ref.name}_error_ml": "reference_error_ml"}))
        frames.append(joined.assign(reference=ref.name))
        adv = tuber_advantage(joined, primary, ref.name)
        tubers.append(adv.assign(reference=ref.name))
        parts += ["", f"## {ref.name} ({ref.path.name})", "",
                  f"{n['matched']} frames matched; {n['reference_only']} of the reference's frames are not in our "
                  f"table, {n['ours_only']} of ours are not in the reference."
                  + (f" **{n['gt_mismatch']} matched frames have a reference gt_volume_ml more than "
                     f"{GT_TOLERANCE_ML} ml from our true volume.**" if n["gt_mismatch"] else
                     " The reference's gt_volume_ml equals our true volume on every matched frame."),
                  "", markdown_text(pd.DataFrame(rows).drop(columns=["reference"])),
                  "", f"Frames where our {primary} volume and the reference's differ most:", "",
                  markdown_text(differ[-1].drop(columns=["reference"])),
                  "", f"Tubers by how much {primary} beats the reference (mean absolute error, ml):", "",
                  markdown_text(adv)]
    tables = {"methods": pd.DataFrame(method_rows), "frames": pd.concat(frames, ignore_index=True),
              "differ": pd.concat(differ, ignore_index=True), "tubers": pd.concat(tubers, ignore_index=True),
              "counts": pd.DataFrame(counts)}
    out.mkdir(parents=True, exist_ok=True)
    for key in ("methods", "frames", "differ", "tubers"):
        tables[key].to_csv(out / f"comparison_{key}.csv", index=False)
    (out / "comparison.md").write_text("\n".join(parts) + "\n")
    return tables
