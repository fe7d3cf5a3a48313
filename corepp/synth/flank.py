"""How much of a tuber's flanks a frame's depth shows: the measurement behind ``corepp synth --report DIR``'s
flank table (README "Synthetic harvester recordings").

Two numbers per frame, from the partial cloud (every masked pixel with depth, as the real
``<id>_pcd_<NNN>.ply`` files hold): the depth extent (0.5-99.5 percentiles of the masked depth) over the
tuber's height above the belt (belt depth minus the 0.5 percentile), and the lowest point's height above the
belt (belt depth minus the 99.5 percentile). The belt depth is estimated from the frame by the preprocessing's
own estimate (:func:`corepp.preprocess.estimate_belt_depth_mm`). Real D405 frames differ a lot here: a 2023
frame shows 0.49 of the height and stops 29 mm above the belt, a 2025 frame 0.86 and 7 mm
(:data:`REAL_FRAMES`); a network trained on frames that show only one of these reads the other as a
different tuber.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm import tqdm

from corepp import layout
from corepp.arrays import BoolArray, FloatArray, UInt16Array
from corepp.data import open_dataset
from corepp.errors import CoreppError
from corepp.preprocess import estimate_belt_depth_mm

__all__ = ["FlankStats", "REAL_FRAMES", "flank_stats", "dataset_flank_stats", "format_flank_table"]

# Frames with fewer masked depth pixels than this are not measured (a percentile of a handful means nothing).
_MIN_POINTS = 200


@dataclass(frozen=True)
class FlankStats:
    """One frame's flank measurement (module docstring)."""

    extent_over_height: float
    lowest_above_belt_mm: float
    height_mm: float
    belt_mm: float


#: The two real D405 frames measured on their published partial clouds (set-up -> extent over height, lowest
#: point above the belt in mm).
REAL_FRAMES: dict[str, tuple[float, float]] = {"2023": (0.49, 29.0), "2025": (0.86, 7.0)}


def flank_stats(depth_mm: UInt16Array | FloatArray, mask: BoolArray, *,
                belt_mm: float | None = None) -> FlankStats | None:
    """The flank measurement of one frame (HxW depth in mm, 0 = no depth; HxW mask); None when the frame has
    fewer than 200 masked depth pixels, no belt in view (and ``belt_mm`` not given) or no height above it."""
    depth = np.asarray(depth_mm, dtype=np.float32)
    sel = np.asarray(mask, dtype=bool) & (depth > 0)
    if int(sel.sum()) < _MIN_POINTS:
        return None
    belt = belt_mm if belt_mm is not None else estimate_belt_depth_mm(depth, mask)
    if belt is None:
        return None
    top, bottom = (float(v) for v in np.percentile(depth[sel], [0.5, 99.5]))
    height = float(belt) - top
    if height <= 1.0:
        return None
    return FlankStats(extent_over_height=(bottom - top) / height, lowest_above_belt_mm=float(belt) - bottom,
                      height_mm=height, belt_mm=float(belt))


def dataset_flank_stats(
    root: Path, *, frames_per_tuber: int = 2, progress: bool = True
) -> dict[str, list[FlankStats]]:
    """Flank measurements of up to ``frames_per_tuber`` frames per tuber (evenly spaced along its recording)
    of the dataset at ``root``, grouped by set-up (the year of ground_truth.csv's ``measurement_day``)."""
    gt = Path(root) / layout.GROUND_TRUTH_CSV
    if not gt.is_file():
        raise CoreppError("no ground_truth.csv (is this a dataset root?)", path=gt)
    with gt.open(newline="") as fh:
        years = {row.get("label") or "": (row.get("measurement_day") or "")[:4] or "unknown"
                 for row in csv.DictReader(fh)}
    out: dict[str, list[FlankStats]] = {}
    for tuber in tqdm(open_dataset(root).tubers(), desc="report flanks", unit="tuber", disable=not progress):
        frames = tuber.frames
        if not frames:
            continue
        picks = sorted({int(i) for i in np.linspace(0, len(frames) - 1, min(frames_per_tuber, len(frames)))})
        for i in picks:
            images = frames[i].load()
            stats = flank_stats(images.depth_mm, images.mask)
            if stats is not None:
                out.setdefault(years.get(tuber.tuber_id, "unknown"), []).append(stats)
    return out


def format_flank_table(stats_by_setup: dict[str, list[FlankStats]]) -> str:
    """Per set-up, the extent-over-height and lowest-point distributions (q10 / q50 / q90, min-max) beside the
    real frames' numbers."""
    lines = [f"{'set-up':7s} {'frames':>6s}  {'extent/height q10/q50/q90 (min-max)':38s}  "
             f"{'lowest above belt mm q10/q50/q90 (min-max)':44s}  real frame"]
    for setup in sorted(stats_by_setup):
        stats = stats_by_setup[setup]
        if not stats:
            continue
        ext = np.array([s.extent_over_height for s in stats])
        low = np.array([s.lowest_above_belt_mm for s in stats])
        e10, e50, e90 = np.quantile(ext, [0.1, 0.5, 0.9])
        l10, l50, l90 = np.quantile(low, [0.1, 0.5, 0.9])
        real = REAL_FRAMES.get(setup)
        real_txt = f"{real[0]:.2f}, {real[1]:.0f} mm" if real else "-"
        ext_txt = f"{e10:.2f}/{e50:.2f}/{e90:.2f} ({ext.min():.2f}-{ext.max():.2f})"
        low_txt = f"{l10:.1f}/{l50:.1f}/{l90:.1f} ({low.min():.1f}-{low.max():.1f})"
        lines.append(f"{setup:7s} {len(stats):6d}  {ext_txt:38s}  {low_txt:44s}  {real_txt}")
    return "\n".join(lines)
