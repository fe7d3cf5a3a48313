"""The two entry points of the meshers: :func:`mesh_sdf` (one shape) and :func:`mesh_sdf_batch` (many at once)."""

from __future__ import annotations

import functools
import time

import numpy as np

from corepp.errors import CoreppError
from corepp.meshing.config import MeshingConfig, QueryCube
from corepp.meshing.grid import GRID_MESHERS, GridMesher
from corepp.meshing.result import BatchSdfFn, CountingBatchSdf, CountingSdf, MeshingFailed, MeshResult, SdfFn
from corepp.meshing.star import mesh_star, star_finish, star_solve

__all__ = ["mesh_sdf", "mesh_sdf_batch", "MESHERS"]

#: Every mesher by its mode (:data:`corepp.meshing.MESH_MODES`).
MESHERS: dict[str, GridMesher] = {**GRID_MESHERS, "star": mesh_star}


def mesh_sdf(
    sdf_fn: SdfFn,
    *,
    cube: QueryCube | None = None,
    config: MeshingConfig | None = None,
) -> MeshResult:
    """Mesh the zero level set of ``sdf_fn`` inside ``cube``.

    Failures of the completion itself (no inside point, a degenerate hull, NaNs from the network, a
    non-watertight result) do not raise: they come back as ``status="failed"`` with the reason, so a batch
    evaluation can count them. A wrongly shaped ``sdf_fn`` output is a programming error and raises.

    Args:
        sdf_fn: Nx3 float32 points (metres) -> N signed distances (metres, negative inside).
        cube: Where to query; defaults to the published ±77 mm cube at the origin.
        config: Which mesher and its resolutions; defaults to :class:`MeshingConfig` (``star``).

    Returns:
        A :class:`MeshResult` with the mesh, the query count and the timing.
    """
    cube = cube or QueryCube()
    config = config or MeshingConfig()
    start = time.perf_counter()
    sdf = CountingSdf(sdf_fn, config.query_batch_size)
    result = MeshResult(mesh=None, n_queries=0, watertight=False, status="failed")
    try:
        MESHERS[config.mode](sdf, cube, config, result)
        result.status = "ok"
    except MeshingFailed as err:
        result.status = "failed"
        result.notes.insert(0, str(err))
    result.n_queries = sdf.n_queries
    result.reason = "; ".join(result.notes)
    result.seconds = time.perf_counter() - start
    return result


def mesh_sdf_batch(
    sdf_fn: BatchSdfFn,
    n_shapes: int,
    *,
    cube: QueryCube | None = None,
    config: MeshingConfig | None = None,
) -> list[MeshResult]:
    """Mesh many shapes at once: ``sdf_fn(points, shape_index)`` answers for all of them in one call.

    With ``mode="star"`` (the point of this function) every step of the ray solver sends the rays of all
    shapes to the SDF together: a decoder then runs one large GEMM per layer and step, at its throughput
    limit, instead of one small call per shape. Other modes mesh the shapes one after another.

    Why ``star`` is fast: the decoder costs a fixed ≈3.7 MFLOP per query and already runs at the CPU's GEMM
    limit, so only fewer queries help. A tuber is star-shaped about its centroid (near the cube centre in
    the decoder's canonical frame), so its surface is one radius per direction: 26 coarse rays are scanned
    end to end (8 samples each, with the centre in the same call; this brackets the surface and counts
    crossings), refined by 2 bracketed secant steps, and their smooth interpolation warm-starts 110 fine rays
    on a Lebedev rule, which converge in 2-3 chord/secant steps. That is about 520-650 queries per shape in
    6-8 SDF calls (the 20³ grid: 8,000; measured on the shipped decoder's test latents), the volume is the
    Lebedev quadrature ⅓ Σ wᵢ rᵢ³, and the mesh (an icosphere carrying the interpolated radii) is watertight
    by construction. Where a ray crosses the surface more than once or grazes it (:class:`StarReport`), the
    result says so, and beyond ``StarConfig.max_suspect_fraction`` the grid mesher ``StarConfig.fallback`` is used.

    Args:
        sdf_fn: (N, 3) float32 points (metres) and (N,) int shape indices -> N signed distances (metres).
        n_shapes: How many shapes (indices 0..n_shapes-1).
        cube: Where to query; defaults to the published ±77 mm cube at the origin.
        config: The mesher; defaults to :class:`MeshingConfig` (``star``).

    Returns:
        One :class:`MeshResult` per shape (``n_queries`` counts that shape's queries; ``seconds`` is the
        batch's wall time divided by ``n_shapes``).
    """
    if isinstance(n_shapes, bool) or not isinstance(n_shapes, (int, np.integer)) or n_shapes < 1:
        raise CoreppError(f"n_shapes must be a positive integer, got {n_shapes!r}")
    cube = cube or QueryCube()
    config = config or MeshingConfig()
    start = time.perf_counter()
    sdf = CountingBatchSdf(sdf_fn, int(n_shapes), config.query_batch_size)
    results = [MeshResult(mesh=None, n_queries=0, watertight=False, status="failed") for _ in range(n_shapes)]
    if config.mode == "star":
        radii, reports = star_solve(sdf, int(n_shapes), cube, config)
    for i, result in enumerate(results):
        try:
            if i in sdf.failed:
                raise MeshingFailed(sdf.failed[i])
            if config.mode == "star":
                star_finish(result, radii[i], reports[i], functools.partial(sdf.for_shape, i), cube, config)
            else:
                MESHERS[config.mode](sdf.for_shape(i), cube, config, result)
            if i in sdf.failed:  # NaN in a fallback's queries
                raise MeshingFailed(sdf.failed[i])
            result.status = "ok"
        except MeshingFailed as err:
            result.status, result.mesh, result.watertight = "failed", None, False
            result.notes.insert(0, str(err))
        result.reason = "; ".join(result.notes)
    seconds = (time.perf_counter() - start) / n_shapes
    for i, result in enumerate(results):
        result.n_queries = int(sdf.n_queries[i])
        result.seconds = seconds
    return results
