"""Compare synthetic tuber shapes with the real per-cultivar statistics: the 5/25/50/75/95 % quantiles and
the largest volume.

The tails matter as much as the quartiles: the 2023 test set spans 49-299 ml, and a generator whose
largest tubers are far beyond any real one (or whose 95th percentile is short) teaches the completion
network sizes it never meets, or never the ones it does. The largest volume may exceed the real
maximum of the cultivar by at most :data:`corepp.synth.real_stats.MAX_VOLUME_MARGIN`.

Metrics come from :mod:`corepp.metrics` (volume by signed tetrahedra, sphericity, convexity, principal-axis
extents), so the synthetic data is judged by the same code that evaluates completions.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
from tqdm import tqdm

from corepp import layout, metrics
from corepp.arrays import Float64Array
from corepp.errors import CoreppError
from corepp.synth.real_stats import (
    ABSOLUTE_TOLERANCE,
    MAX_VOLUME_MARGIN,
    MAX_VOLUME_ML,
    METRICS,
    QUANTILE_LEVELS,
    REAL_STATS,
    RELATIVE_TOLERANCE,
    SEASON_2025_MAX_VOLUME_ML,
    SEASON_2025_MEDIAN_ASPECT,
    SEASON_2025_VOLUME_ML,
)
from corepp.synth.shapes import generate_tuber_mesh, season_sizes, stratified_size_normals

__all__ = ["ShapeStats", "shape_stats", "compare", "dataset_stats", "sample_stats", "format_table", "ReportCell",
           "SEASON_2025_SUFFIX"]

# A group of 2025 tubers whose sizes follow the 2025 table (``Kitahime 2025``): their volumes are compared with
# the 2025 quantiles and maximum, and their median aspect with the 2025 median (the 2025 statistics published).
SEASON_2025_SUFFIX = " 2025"

REPORT_LEVELS = (0.05, 0.25, 0.50, 0.75, 0.95)
MAX_LEVEL = 1.0  # the ``level`` of a maximum cell


@dataclass(frozen=True)
class ShapeStats:
    """The real-stats metrics of one mesh."""

    major_cm: float
    middle_cm: float
    minor_cm: float
    volume_ml: float
    aspect: float
    sphericity: float
    convexity: float


@dataclass(frozen=True)
class ReportCell:
    """One comparison: ``level`` is a quantile level, or :data:`MAX_LEVEL` for the maximum (where ``real`` is
    the real maximum and ``ok`` means at most ``1 + MAX_VOLUME_MARGIN`` times it)."""

    cultivar: str
    metric: str
    level: float
    synthetic: float
    real: float
    ok: bool


def shape_stats(mesh: trimesh.Trimesh) -> ShapeStats:
    """Principal extents (cm), volume (ml), aspect, sphericity and convexity of a watertight mesh."""
    axes_cm = metrics.principal_axes_m(mesh) * 100.0
    return ShapeStats(
        major_cm=float(axes_cm[0]), middle_cm=float(axes_cm[1]), minor_cm=float(axes_cm[2]),
        volume_ml=metrics.mesh_volume_ml(mesh), aspect=float(axes_cm[0] / axes_cm[2]),
        sphericity=metrics.sphericity(mesh), convexity=metrics.convexity(mesh),
    )


def compare(stats_by_cultivar: dict[str, list[ShapeStats]]) -> list[ReportCell]:
    """Quantile cells (synthetic vs real) with pass/fail: ±10 % for sizes and aspect, ±0.01 for shape; and
    per cultivar the largest volume against the real maximum (+10 %)."""
    cells = []
    for cultivar, stats in stats_by_cultivar.items():
        base = cultivar.removesuffix(SEASON_2025_SUFFIX)
        if cultivar != base and base in SEASON_2025_VOLUME_ML and stats:
            cells += _season_2025_cells(cultivar, base, stats)
            continue
        if cultivar not in REAL_STATS or not stats:
            continue
        for metric in METRICS:
            values = np.array([getattr(s, metric) for s in stats])
            for level in REPORT_LEVELS:
                real = float(REAL_STATS[cultivar][metric][QUANTILE_LEVELS.index(level)])
                cells.append(_quantile_cell(cultivar, metric, level, values, real))
            if metric == "volume_ml" and cultivar in MAX_VOLUME_ML:
                syn_max, real_max = float(values.max()), MAX_VOLUME_ML[cultivar]
                cells.append(ReportCell(cultivar, metric, MAX_LEVEL, syn_max, real_max,
                                        syn_max <= real_max * (1.0 + MAX_VOLUME_MARGIN)))
    return cells


def _quantile_cell(group: str, metric: str, level: float, values: Float64Array, real: float) -> ReportCell:
    """The ``level`` quantile of ``values`` against ``real``, within the metric's tolerance (relative for sizes
    and aspect, absolute for the [0, 1] shape metrics): the one pass/fail rule of every quantile cell."""
    syn = float(np.quantile(values, level))
    if metric in RELATIVE_TOLERANCE:
        ok = abs(syn / real - 1.0) <= RELATIVE_TOLERANCE[metric]
    else:
        ok = abs(syn - real) <= ABSOLUTE_TOLERANCE[metric]
    return ReportCell(group, metric, level, syn, real, ok)


def _season_2025_cells(group: str, cultivar: str, stats: list[ShapeStats]) -> list[ReportCell]:
    """Volume cells of a 2025 group against the 2025 table (±10 %) and its maximum (+10 %), and the median
    aspect against the 2025 median (±10 %, the aspect's tolerance for 2023)."""
    volumes = np.array([s.volume_ml for s in stats])
    cells = [_quantile_cell(group, "volume_ml", level, volumes,
                            float(SEASON_2025_VOLUME_ML[cultivar][QUANTILE_LEVELS.index(level)]))
             for level in REPORT_LEVELS]
    syn_max, real_max = float(volumes.max()), SEASON_2025_MAX_VOLUME_ML[cultivar]
    cells.append(ReportCell(group, "volume_ml", MAX_LEVEL, syn_max, real_max,
                            syn_max <= real_max * (1.0 + MAX_VOLUME_MARGIN)))
    if cultivar in SEASON_2025_MEDIAN_ASPECT:
        cells.append(_quantile_cell(group, "aspect", 0.5, np.array([s.aspect for s in stats]),
                                    SEASON_2025_MEDIAN_ASPECT[cultivar]))
    return cells


def dataset_stats(root: Path, *, progress: bool = True) -> dict[str, list[ShapeStats]]:
    """Shape statistics of every ground-truth mesh of a dataset, grouped by cultivar; the 2025 recordings
    (``measurement_day``) of a cultivar with 2025 sizes form their own group, ``<cultivar> 2025``."""
    gt = Path(root) / layout.GROUND_TRUTH_CSV
    if not gt.is_file():
        raise CoreppError("no ground_truth.csv (is this a dataset root?)", path=gt)
    with gt.open(newline="") as fh:
        rows = list(csv.DictReader(fh))
    if not rows or "label" not in rows[0] or "cultivar" not in rows[0]:
        raise CoreppError("ground_truth.csv lacks the label/cultivar columns or is empty", path=gt)
    out: dict[str, list[ShapeStats]] = {}
    for row in tqdm(rows, desc="report meshes", unit="mesh", disable=not progress):
        path = layout.mesh_path(Path(root), row["label"])
        if not path.is_file():
            continue
        try:
            mesh = trimesh.load(path, force="mesh", process=False)
        except Exception as err:  # trimesh raises many kinds
            raise CoreppError(f"cannot read mesh ({err})", path=path) from err
        if not isinstance(mesh, trimesh.Trimesh):
            raise CoreppError(f"not a triangle mesh ({type(mesh).__name__})", path=path)
        season = (row.get("measurement_day") or "")[:4]
        group = row["cultivar"] + (SEASON_2025_SUFFIX if season_sizes(row["cultivar"], season) else "")
        out.setdefault(group, []).append(shape_stats(mesh))
    if not out:
        raise CoreppError("no ground-truth meshes found", path=Path(root))
    return out


def sample_stats(
    n_per_cultivar: int, *, seed: int = 0, cultivars: tuple[str, ...] = ("Sayaka", "Kitahime", "Corolle"),
    progress: bool = True,
) -> dict[str, list[ShapeStats]]:
    """Statistics of ``n_per_cultivar`` freshly generated shapes per cultivar (no rendering; sizes from a
    Latin hypercube, as :func:`corepp.synth.synthesize` draws them), and as many of the 2025 set-up for each
    cultivar with 2025 sizes (group ``<cultivar> 2025``)."""
    groups = [(c, "2023") for c in cultivars] + [(c, "2025") for c in cultivars if season_sizes(c, "2025")]
    streams = np.random.SeedSequence(seed).spawn(len(groups))
    out: dict[str, list[ShapeStats]] = {}
    for (cultivar, season), stream in zip(groups, streams):
        rng = np.random.default_rng(stream)
        sizes = stratified_size_normals(n_per_cultivar, rng)
        name = cultivar + (SEASON_2025_SUFFIX if season == "2025" else "")
        out[name] = [
            shape_stats(generate_tuber_mesh(cultivar, rng, size_normal=sizes[j], season=season))
            for j in tqdm(range(n_per_cultivar), desc=f"shapes {name}", disable=not progress)
        ]
    return out


def format_table(cells: list[ReportCell], counts: dict[str, int]) -> str:
    """A plain-text table: per cultivar and metric, synthetic/real at 5/25/50/75/95 % and the maximum (volume
    only: the real maxima are the only extremes published) with pass/fail marks."""
    columns = [f"q{int(round(level * 100))}" for level in REPORT_LEVELS] + ["max"]
    lines = [f"{'cultivar':13s} {'n':>4s} {'metric':11s} " + " ".join(f"{f'{c} syn/real':>19s}" for c in columns)]
    by_key: dict[tuple[str, str], dict[float, ReportCell]] = {}
    for cell in cells:
        by_key.setdefault((cell.cultivar, cell.metric), {})[cell.level] = cell
    for (cultivar, metric), row in by_key.items():
        fmt = "{:.3f}" if metric in ABSOLUTE_TOLERANCE else "{:.2f}" if metric != "volume_ml" else "{:.1f}"
        parts = []
        for level in (*REPORT_LEVELS, MAX_LEVEL):
            c = row.get(level)
            parts.append(
                "-" if c is None else f"{fmt.format(c.synthetic)}/{fmt.format(c.real)} {'ok' if c.ok else 'FAIL'}"
            )
        lines.append(f"{cultivar:13s} {counts.get(cultivar, 0):4d} {metric:11s} "
                     + " ".join(f"{p:>19s}" for p in parts))
    n_ok = sum(c.ok for c in cells)
    lines.append(f"{n_ok}/{len(cells)} cells within tolerance (±10 % sizes/aspect, ±0.01 sphericity/convexity; "
                 f"max volume <= real max +{MAX_VOLUME_MARGIN:.0%})")
    return "\n".join(lines)
