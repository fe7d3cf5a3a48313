"""Published per-frame results beside ours: what ``corepp compare`` wrote into the results folder.

``corepp compare RESULTS FILE.csv`` leaves ``comparison_frames.csv`` (the joined frames) and
``comparison_tubers.csv`` (per tuber, how much our mean absolute error beats the reference's) in RESULTS; when
they are there the Tubers tab shows the reference's volume beside ours for a frame and can sort tubers by
"beats the reference most / least" (README, "Using the real 3DPotatoTwin data"). The first reference of the
comparison is the one shown.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import pandas as pd

__all__ = ["COMPARISON_FRAMES", "COMPARISON_TUBERS", "Reference", "read_comparison"]

COMPARISON_FRAMES = "comparison_frames.csv"
COMPARISON_TUBERS = "comparison_tubers.csv"
_READOUT = {"volume_ml": "volume_ml", "error_ml": "error_ml", "chamfer_mm": "chamfer_mm", "precision": "precision",
            "recall": "recall", "fscore": "fscore", "total_ms": "total_ms"}


@dataclass(frozen=True)
class Reference:
    """One reference of a comparison: its name, its readout row per frame name, and per tuber the advantage
    (reference's mean |error| minus ours, ml; positive = we beat it)."""

    name: str
    frames: dict[str, dict[str, object]]
    advantage_ml: dict[str, float]


def _number(value: object) -> float:
    try:
        number = float(value)  # type: ignore[arg-type]
    except (TypeError, ValueError):
        return math.nan
    return number if math.isfinite(number) else math.nan


def read_comparison(results_dir: Path) -> Reference | None:
    """The first reference ``corepp compare`` wrote into ``results_dir``, or None when there is none.

    Raises:
        OSError, ValueError: The comparison files are there but unreadable (the page says so).
    """
    frames_path, tubers_path = results_dir / COMPARISON_FRAMES, results_dir / COMPARISON_TUBERS
    if not frames_path.is_file() or not tubers_path.is_file():
        return None
    frames = pd.read_csv(frames_path, dtype={"frame": str, "reference": str}, keep_default_na=False,
                         na_values=[""])
    if frames.empty or "reference" not in frames or "frame" not in frames:
        return None
    name = str(frames["reference"].iloc[0])
    frames = frames[frames["reference"] == name]
    rows = {}
    for record in frames.to_dict("records"):
        row: dict[str, object] = {key: _number(record.get(f"{name}_{col}")) for key, col in _READOUT.items()}
        row.update(status=record.get(f"{name}_status", "ok"), source=f"published ({name})")
        rows[str(record["frame"])] = row
    tubers = pd.read_csv(tubers_path, dtype={"tuber_id": str, "reference": str})
    tubers = tubers[tubers["reference"] == name] if "reference" in tubers else tubers
    advantage = {str(t): _number(a) for t, a in zip(tubers["tuber_id"], tubers["advantage_ml"])}
    return Reference(name, rows, advantage)
