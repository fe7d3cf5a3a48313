"""The results table: the LONG rows (one per frame and method) and every summary the pages show.

Two kinds of results folder are read (formats agreed in the project's formats note):

- an evaluation (``corepp evaluate --out``): ``rows.jsonl``, one JSON row per (frame, method), appended as
  they finish; a line cut by a kill is skipped (and recomputed by the resumed run);
- a prediction (``corepp predict --out``, marked by ``predict.json``): ``frames.parquet``, the same long rows
  without ground truth, and ``tubers.parquet``, each tuber's predicted volume (median of its used frames).

The rows are joined with the dataset's frame metadata (band, cultivar, true volume, size class), and every
summary (per band, size class and cultivar; per tuber) is a pandas groupby of those rows. The wide
``{method}_{key}`` columns of ``frames.csv`` are the library's export format and are not used here.
Ground-truth columns exist only for an evaluation; the pages hide them for a prediction.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any, Literal

import numpy as np
import pandas as pd

from corepp.bands import BAND_LABELS, SIZE_LABELS, band_label, size_class
from corepp.records import Tuber

Kind = Literal["evaluation", "predict"]
TABLE_METHODS: tuple[str, ...] = ("corepp", "core", "linear")
METHOD_TITLES: dict[str, str] = {"corepp": "CoRe++", "core": "CoRe", "linear": "Linear regression"}
ROWS_FILE = "rows.jsonl"
PREDICT_MANIFEST = "predict.json"
PREDICT_FRAMES = "frames.parquet"
PREDICT_TUBERS = "tubers.parquet"
GT_COLUMNS: tuple[str, ...] = ("true_volume_ml", "size_class", "error_ml", "abs_error_ml", "rel_error_pct",
                               "chamfer_mm", "precision", "recall", "fscore")
FRAME_COLUMNS: tuple[str, ...] = ("tuber_id", "frame", "frame_key", "vertical_px", "band", "cultivar",
                                  "true_volume_ml", "size_class")
ROW_NUMBERS: tuple[str, ...] = ("volume_ml", "chamfer_mm", "precision", "recall", "fscore", "n_queries",
                                "load_ms", "preprocess_ms", "encoder_ms", "decoder_ms", "meshing_ms", "volume_ms",
                                "total_ms")


def frame_index(tubers: Sequence[Tuber], *, ground_truth: bool) -> pd.DataFrame:
    """One row per frame of ``tubers``: :data:`FRAME_COLUMNS` (no true volume without ground truth)."""
    records = []
    for t in tubers:
        true = t.volume_ml if (ground_truth and t.volume_ml is not None) else math.nan
        for f in t.frames:
            records.append({"tuber_id": t.tuber_id, "frame": f.name, "frame_key": f.frame_key,
                            "vertical_px": f.vertical_px, "band": band_label(f.vertical_px), "cultivar": f.cultivar,
                            "true_volume_ml": true, "size_class": size_class(true)})
    return pd.DataFrame.from_records(records, columns=list(FRAME_COLUMNS))


def is_predict_output(results_dir: Path) -> bool:
    """Whether ``results_dir`` holds a ``corepp predict`` output (its ``predict.json`` says so)."""
    return _manifest(results_dir).get("kind") == "corepp-predict"


def predict_data_roots(results_dir: Path) -> list[Path]:
    """The dataset folders a ``corepp predict`` output was made from: its manifest's ``data`` where those are
    folders, else the dataset roots its frames came from (the ``source`` column; ``data`` may be globs)."""
    roots = [Path(p) for p in _manifest(results_dir).get("data", []) if Path(p).is_dir()]
    if roots:
        return roots
    try:
        sources = pd.read_parquet(Path(results_dir) / PREDICT_FRAMES, columns=["source"])["source"]
    except (OSError, ValueError, KeyError):  # no table yet, or one without the column
        return []
    return [Path(p) for p in dict.fromkeys(sources.dropna().astype(str)) if Path(p).is_dir()]


def predict_n_frames(results_dir: Path) -> int | None:
    """How many frames a ``corepp predict`` output's manifest says were predicted (None when it does not say)."""
    n = _manifest(results_dir).get("n_frames")
    return int(n) if isinstance(n, int) else None


def _manifest(results_dir: Path) -> dict[str, Any]:
    try:
        data = json.loads((Path(results_dir) / PREDICT_MANIFEST).read_text())
    except (OSError, ValueError):
        return {}
    return data if isinstance(data, dict) else {}


@dataclass(frozen=True, eq=False)
class ResultsTable:
    """An immutable snapshot of the long rows; a growing evaluation replaces it with a new one.

    Attributes:
        rows: One row per (frame, method): the frame metadata, ``method, status, reason``, the numbers of
            :data:`ROW_NUMBERS` and, with ground truth, ``error_ml, abs_error_ml, rel_error_pct``.
        frames: The frame index (:func:`frame_index`): every frame shown, evaluated or not.
        kind: ``evaluation`` or ``predict``.
        tuber_volumes: A prediction's per-tuber volumes (``tubers.parquet``), or None.
    """

    rows: pd.DataFrame
    frames: pd.DataFrame
    kind: Kind = "evaluation"
    tuber_volumes: pd.DataFrame | None = None

    @classmethod
    def from_rows(cls, rows: Iterable[dict[str, Any]] | pd.DataFrame, frames: pd.DataFrame, *,
                  kind: Kind = "evaluation", tuber_volumes: pd.DataFrame | None = None) -> ResultsTable | None:
        """The table of ``rows`` on the frames of ``frames`` (rows of other frames are left out; the last row
        of a (frame, method) pair wins, as in a resumed run). None when no row is left."""
        raw = rows.copy() if isinstance(rows, pd.DataFrame) else pd.DataFrame.from_records(list(rows))
        if raw.empty or not {"frame", "method", "status"} <= set(raw.columns):
            return None
        if "tuber_id" in raw:  # a predictor that names frames by key: <tuber>_<key> is the dataset's name
            known = set(frames["frame"])
            alt = raw["tuber_id"].astype(str) + "_" + raw["frame"].astype(str)
            raw["frame"] = raw["frame"].where(raw["frame"].isin(known) | ~alt.isin(known), alt)
        raw = raw.drop_duplicates(["frame", "method"], keep="last")
        keep = ["frame", "method", "status", "reason", *[c for c in ROW_NUMBERS if c in raw]]
        raw = raw.reindex(columns=keep)
        raw["reason"] = raw["reason"].fillna("").astype(str)
        for c in ROW_NUMBERS:
            raw[c] = pd.to_numeric(raw[c], errors="coerce") if c in raw else math.nan
        merged = frames.merge(raw, on="frame", how="inner")
        if merged.empty:
            return None
        if kind == "evaluation":
            ok = merged["status"] == "ok"
            merged["error_ml"] = (merged["volume_ml"] - merged["true_volume_ml"]).where(ok)
            merged["abs_error_ml"] = merged["error_ml"].abs()
            merged["rel_error_pct"] = 100.0 * merged["error_ml"] / merged["true_volume_ml"]
        else:
            merged = merged.drop(columns=[c for c in GT_COLUMNS if c in merged])
        return cls(merged.reset_index(drop=True), frames, kind, tuber_volumes)

    # ------------------------------------------------------------------ what there is
    @property
    def ground_truth(self) -> bool:
        """Whether the rows carry ground-truth columns (an evaluation with true volumes)."""
        return self.kind == "evaluation" and bool(self.rows["true_volume_ml"].notna().any())

    @property
    def n_rows(self) -> int:
        """Distinct (frame, method) rows."""
        return len(self.rows)

    @cached_property
    def methods(self) -> tuple[str, ...]:
        """The methods of the summaries: an evaluation's every table method (one not evaluated yet has n = 0,
        so a chart's legend does not change as rows arrive), a prediction's methods present."""
        present = set(self.rows["method"])
        ours = TABLE_METHODS if self.kind == "evaluation" else tuple(m for m in TABLE_METHODS if m in present)
        return ours + tuple(sorted(present - set(TABLE_METHODS)))

    def frames_evaluated(self, method: str = "corepp") -> int:
        """Frames with a row of ``method``."""
        return int(self.rows.loc[self.rows["method"] == method, "frame"].nunique())

    def covers(self, methods: Sequence[str]) -> bool:
        """Whether every frame has a row of every one of ``methods`` (nothing left to evaluate)."""
        return all(self.frames_evaluated(m) == len(self.frames) for m in methods)

    @cached_property
    def _by_key(self) -> dict[tuple[str, str], dict[str, Any]]:
        return {(r["frame"], r["method"]): r for r in self.rows.to_dict("records")}

    def row(self, frame: str, method: str) -> dict[str, Any] | None:
        """The row of ``method`` on ``frame`` (None when not evaluated yet)."""
        return self._by_key.get((frame, method))

    # ------------------------------------------------------------------ summaries (groupby)
    def summary(self, by: Literal["band", "size_class", "cultivar"]) -> pd.DataFrame:
        """One row per (group, method): ``n`` rows, ``n_failed``, ``rmse_ml`` / ``mae_ml`` / ``bias_ml`` over
        the successful rows with a true volume, mean ``chamfer_mm`` / ``fscore`` over the successful rows,
        ``median_volume_ml``, and ``n_frames`` (the group's frames, evaluated or not). Every band and size
        class is listed, empty ones with n = 0 (as the library's summary tables do)."""
        cache = self._summary_cache
        if by not in cache:  # computed once per snapshot, for every client (a race computes it twice: harmless)
            cache[by] = self._summarise(by)
        return cache[by]

    @cached_property
    def _summary_cache(self) -> dict[str, pd.DataFrame]:
        return {}

    def _summarise(self, by: str) -> pd.DataFrame:
        r = self.rows
        ok = r["status"] == "ok"
        err = r["error_ml"] if "error_ml" in r else pd.Series(math.nan, index=r.index)
        work = pd.DataFrame({by: r[by], "method": r["method"], "failed": ~ok, "sq": err**2, "abs": err.abs(),
                             "err": err, "volume": r["volume_ml"].where(ok),
                             "chamfer": r["chamfer_mm"].where(ok) if "chamfer_mm" in r else math.nan,
                             "fscore": r["fscore"].where(ok) if "fscore" in r else math.nan})
        agg = (work.groupby([by, "method"], observed=True)
               .agg(n=("method", "size"), n_failed=("failed", "sum"), mse=("sq", "mean"), mae_ml=("abs", "mean"),
                    bias_ml=("err", "mean"), chamfer_mm=("chamfer", "mean"), fscore_pct=("fscore", "mean"),
                    median_volume_ml=("volume", "median"))
               .reset_index())
        agg["rmse_ml"] = np.sqrt(agg.pop("mse"))
        labels = {"band": list(BAND_LABELS), "size_class": list(SIZE_LABELS)}.get(by)
        if labels is None:
            labels = sorted(k for k in self.frames[by].dropna().unique() if k)
        grid = pd.MultiIndex.from_product([labels, list(self.methods)], names=[by, "method"]).to_frame(index=False)
        out = grid.merge(agg, on=[by, "method"], how="left")
        out[["n", "n_failed"]] = out[["n", "n_failed"]].fillna(0).astype(int)
        out["n_frames"] = out[by].map(self.frames[by].value_counts()).fillna(0).astype(int)
        return out

    def tuber_summary(self, tubers: Sequence[Tuber]) -> pd.DataFrame:
        """One row per tuber: see :func:`tuber_summary`."""
        return tuber_summary(tubers, self)

    # ------------------------------------------------------------------ export
    def to_csv(self) -> bytes:
        """The rows as CSV, one per (frame, method), frame metadata first (ground-truth columns only for an
        evaluation)."""
        return self.rows.to_csv(index=False).encode()


def tuber_summary(tubers: Sequence[Tuber], results: ResultsTable | None, *, primary: str = "corepp") -> pd.DataFrame:
    """One row per tuber: ``tuber_id, cultivar, true_volume_ml, size_class, abs_error_ml`` (the ``primary``
    method's mean |error|, NaN when unknown), ``predicted_volume_ml`` (a prediction's per-tuber volume, else
    the median over the frames), ``worst_frame`` (largest |error|, else the frame nearest the image centre)
    and ``n_frames``."""
    gt = results is None or results.kind == "evaluation"
    frames = results.rows[results.rows["method"] == primary] if results is not None else pd.DataFrame()
    per_tuber: dict[str, pd.DataFrame] = dict(tuple(frames.groupby("tuber_id"))) if len(frames) else {}
    given: dict[str, float] = {}
    if results is not None and results.tuber_volumes is not None:
        tv = results.tuber_volumes
        tv = tv[tv["method"] == primary] if "method" in tv else tv
        given = dict(zip(tv["tuber_id"].astype(str), pd.to_numeric(tv["volume_ml"], errors="coerce")))
    out = []
    for t in tubers:
        part = per_tuber.get(t.tuber_id)
        err, worst, predicted = math.nan, "", given.get(t.tuber_id, math.nan)
        if part is not None:
            if gt and part["abs_error_ml"].notna().any():
                err = float(part["abs_error_ml"].mean())
                worst = str(part.loc[part["abs_error_ml"].idxmax(), "frame"])
            if t.tuber_id not in given:
                vols = part.loc[part["status"] == "ok", "volume_ml"]
                predicted = float(vols.median()) if vols.notna().any() else math.nan
        if not worst:
            centre = t.frames[0].intrinsics.height / 2
            worst = min(t.frames, key=lambda f: abs(f.vertical_px - centre)).name
        true = t.volume_ml if (gt and t.volume_ml is not None) else math.nan
        out.append({"tuber_id": t.tuber_id, "cultivar": t.cultivar, "true_volume_ml": true,
                    "size_class": size_class(true), "abs_error_ml": err, "predicted_volume_ml": predicted,
                    "worst_frame": worst, "n_frames": len(t.frames)})
    return pd.DataFrame(out)


# ---------------------------------------------------------------------------------------------- reading
def parse_rows_jsonl(text: str) -> list[dict[str, Any]]:
    """The complete rows of a ``rows.jsonl`` text (a line cut by a kill, or anything not a row, is skipped)."""
    rows = []
    for line in text.splitlines():
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            continue
        if isinstance(row, dict) and "frame" in row and "method" in row and "status" in row:
            rows.append(row)
    return rows


def read_evaluation_rows(results_dir: Path, frames: pd.DataFrame) -> ResultsTable | None:
    """The table of an evaluation's ``rows.jsonl`` (its complete rows) on ``frames``; None when the file does
    not exist yet or holds no row of these frames.

    Raises:
        OSError: The file exists but cannot be read (the caller says so on the page).
    """
    path = Path(results_dir) / ROWS_FILE
    if not path.is_file():
        return None
    return ResultsTable.from_rows(parse_rows_jsonl(path.read_text(encoding="utf-8", errors="replace")), frames)


def read_predict_output(results_dir: Path, frames: pd.DataFrame) -> ResultsTable | None:
    """A ``corepp predict`` output's rows (``frames.parquet``) and tuber volumes (``tubers.parquet``).

    Raises:
        OSError, ValueError: A file cannot be read or parsed (the caller says so on the page).
    """
    rows = pd.read_parquet(Path(results_dir) / PREDICT_FRAMES)
    tubers_path = Path(results_dir) / PREDICT_TUBERS
    volumes = pd.read_parquet(tubers_path) if tubers_path.is_file() else None
    return ResultsTable.from_rows(rows, frames, kind="predict", tuber_volumes=volumes)


def predicted_tuber_ids(results_dir: Path) -> set[str]:
    """The tuber ids a ``corepp predict`` output has rows for."""
    return set(pd.read_parquet(Path(results_dir) / PREDICT_FRAMES, columns=["tuber_id"])["tuber_id"].astype(str))
