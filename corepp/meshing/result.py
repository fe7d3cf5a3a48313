"""What a mesher returns and how it calls the SDF: :class:`MeshResult`, :class:`StarReport`, the query counters.

Every mesher (:mod:`corepp.meshing.grid`, :mod:`corepp.meshing.star`) calls the user's SDF only through
:class:`CountingSdf` / :class:`CountingBatchSdf`, which batch the points, check what comes back and count the
queries (the cost a mesher is measured by). A failure of the completion itself is a :class:`MeshingFailed`,
turned into ``status="failed"`` with its reason by :func:`corepp.meshing.mesh_sdf`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import trimesh

from corepp.errors import CoreppError

__all__ = ["SdfFn", "BatchSdfFn", "MeshResult", "StarReport", "MeshingFailed", "CountingSdf", "CountingBatchSdf"]

#: Nx3 float32 points (metres) -> N signed distances (metres, negative inside).
SdfFn = Callable[[np.ndarray], np.ndarray]

#: (points (N, 3), shape index (N,)) -> N signed distances: many shapes' SDFs in one call (one decoder batch).
BatchSdfFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@dataclass
class MeshResult:
    """The outcome of one meshing.

    Attributes:
        mesh: The mesh in metres, or None when meshing failed before producing one.
        n_queries: How many points the SDF was evaluated at.
        watertight: Whether ``mesh`` is closed and edge-manifold (volume is meaningful).
        status: ``"ok"`` only when a watertight mesh was produced; ``"failed"`` otherwise (never a silent 0).
        reason: Why it failed, or notes on a success (e.g. the surface was clipped by the query cube).
        retries: ``hull`` only: how many voxel-downsampled retries were needed.
        seconds: Wall time of the whole meshing, SDF queries included.
        dense_queries: Queries a dense grid of the same spacing needs (the ``adaptive`` saving is the ratio
            ``dense_queries / n_queries``).
        n_components: Connected components before ``largest_component_only`` filtering.
        star: ``star`` only: rays, star-shapedness counts (multi-crossing / grazing rays), quadrature volume
            and whether the grid fallback was used.
    """

    mesh: trimesh.Trimesh | None
    n_queries: int
    watertight: bool
    status: Literal["ok", "failed"]
    reason: str = ""
    retries: int = 0
    seconds: float = 0.0
    dense_queries: int = 0
    n_components: int = 0
    notes: list[str] = field(default_factory=list, repr=False)
    star: StarReport | None = None

    @property
    def ok(self) -> bool:
        """True when a watertight mesh was produced."""
        return self.status == "ok"


class StarReport:
    """Per-mesh diagnostics of the ``star`` mesher (also in :attr:`MeshResult.star`).

    Attributes:
        n_rays: Rays whose surface point was solved (coarse scan + fine set).
        multi_crossing_rays: Coarse rays whose full scan from the centre to the cube crosses the surface more
            than once (the shape is not star-shaped about the centre there).
        grazing_rays: Fine rays where the ray meets the surface at a grazing angle (radial derivative of the
            SDF below ``StarConfig.min_slope``): the surface folds back near there, so a second crossing is likely.
        unconverged_rays: Fine rays whose root did not converge to ``StarConfig.tol_m`` in ``max_evals``.
        clipped_rays: Rays still inside the shape where they leave the query cube.
        evals_per_ray: Decoder evaluations per fine ray (mean).
        centre_sdf_m: The SDF at the centre (must be < 0).
        volume_quadrature_ml: ⅓ Σ wᵢ rᵢ³ over the fine Lebedev rule.
        fallback: The grid mesher used instead (``""`` when the star mesh was kept).
    """

    n_rays: int = 0
    multi_crossing_rays: int = 0
    grazing_rays: int = 0
    unconverged_rays: int = 0
    clipped_rays: int = 0
    evals_per_ray: float = 0.0
    centre_sdf_m: float = float("nan")
    volume_quadrature_ml: float = float("nan")
    fallback: str = ""

    @property
    def suspect_rays(self) -> int:
        """Rays where star-shapedness fails or is doubtful."""
        return self.multi_crossing_rays + self.grazing_rays + self.unconverged_rays

    @property
    def star_shaped(self) -> bool:
        return self.suspect_rays == 0



class MeshingFailed(Exception):
    """Meshing failed for a reason that belongs in MeshResult.reason."""


class CountingSdf:
    """Calls the user's SDF in batches, checks what it returns and counts the queries."""

    def __init__(self, fn: SdfFn, batch_size: int) -> None:
        self.fn = fn
        self.batch_size = batch_size
        self.n_queries = 0

    def __call__(self, points_m: np.ndarray) -> np.ndarray:
        pts = np.ascontiguousarray(points_m, dtype=np.float32)
        out = np.empty(len(pts), dtype=np.float64)
        for start in range(0, len(pts), self.batch_size):
            chunk = pts[start : start + self.batch_size]
            values = np.asarray(self.fn(chunk))
            if values.shape not in ((len(chunk),), (len(chunk), 1)):
                raise CoreppError(
                    f"sdf_fn returned shape {values.shape} for {len(chunk)} points, expected ({len(chunk)},)"
                )
            values = values.reshape(-1).astype(np.float64)
            bad = int(np.count_nonzero(~np.isfinite(values)))
            if bad:
                raise MeshingFailed(f"sdf_fn returned NaN/inf for {bad} of {len(chunk)} points")
            out[start : start + len(chunk)] = values
            self.n_queries += len(chunk)
        return out


class CountingBatchSdf:
    """Calls a many-shape SDF in batches, checks what it returns and counts the queries per shape."""

    def __init__(self, fn: BatchSdfFn, n_shapes: int, batch_size: int) -> None:
        self.fn = fn
        self.batch_size = batch_size
        self.n_queries = np.zeros(n_shapes, dtype=np.int64)
        self.failed: dict[int, str] = {}

    def __call__(self, points_m: np.ndarray, shape_index: np.ndarray) -> np.ndarray:
        pts = np.ascontiguousarray(points_m, dtype=np.float32)
        idx = np.asarray(shape_index, dtype=np.int64)
        out = np.empty(len(pts), dtype=np.float64)
        for start in range(0, len(pts), self.batch_size):
            chunk, ids = pts[start : start + self.batch_size], idx[start : start + self.batch_size]
            values = np.asarray(self.fn(chunk, ids))
            if values.shape not in ((len(chunk),), (len(chunk), 1)):
                raise CoreppError(
                    f"sdf_fn returned shape {values.shape} for {len(chunk)} points, expected ({len(chunk)},)"
                )
            values = values.reshape(-1).astype(np.float64)
            bad = ~np.isfinite(values)
            for i in np.unique(ids[bad]):  # a NaN fails only its own shape; the others go on
                self.failed.setdefault(int(i), f"sdf_fn returned NaN/inf for {int((ids[bad] == i).sum())} points")
            out[start : start + len(chunk)] = np.where(bad, 1.0, values)
            self.n_queries += np.bincount(ids, minlength=len(self.n_queries))
        return out

    def for_shape(self, i: int) -> CountingSdf:
        """A one-shape SDF (for a grid fallback) whose queries are added to shape ``i``'s count."""
        owner = self

        class _One(CountingSdf):
            def __call__(self, points_m: np.ndarray) -> np.ndarray:
                values = super().__call__(points_m)
                owner.n_queries[i] += len(points_m)
                return values

        return _One(lambda p: self.fn(p, np.full(len(p), i, dtype=np.int64)), self.batch_size)
