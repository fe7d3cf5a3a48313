"""From a signed-distance function to a watertight triangle mesh, counting every SDF query.

Four meshers share one interface, :func:`mesh_sdf` (and :func:`mesh_sdf_batch` for many shapes at once):

- ``"star"`` — ours, the default everywhere in corepp (:mod:`corepp.meshing.star`): one root per ray from the
  query-cube centre, 26 coarse rays scanned end to end and 110 fine rays on a Lebedev rule, the volume by
  Lebedev quadrature and an icosphere mesh carrying the radii (watertight by construction), ≈520-650 decoder
  queries per tuber; where the shape is not star-shaped about the centre it falls back to ``adaptive``.
  Its settings are :class:`StarConfig` (``MeshingConfig.star``).
- ``"hull"`` — the published CoRe++ mesher (paper, section 2.2.2, its postprocessing paragraph): query a 20³ grid
  over the query cube, keep
  the points with sdf ≤ 0, take their convex hull, apply one Loop subdivision, drop degenerate/duplicate
  faces and, when the result is not watertight, voxel-downsample the inside points (1 cm, 2 cm, …) and
  retry. It is kept for faithful comparisons: it cannot represent concavities, and because every inside
  grid point lies up to one grid step *inside* the surface it shrinks volumes (≈ −28 % on a 141 ml
  ellipsoid with the 8 mm grid, measured by tests/test_meshing.py).
- ``"mcubes"`` — CoRe's mesher: marching cubes (level 0) on the same grid. The grid is padded with a
  positive border so that a surface cut by the cube still closes (watertight).
- ``"adaptive"`` — ours: a coarse grid everywhere, then only the cells near the zero level set are split
  (in as many octree levels as needed) and evaluated at the finer spacing; cells far from the surface are
  filled by trilinear interpolation of the coarser level, which keeps their sign. Marching cubes then runs on
  the (lazily filled) fine grid, whose spacing is that of a dense ``target_resolution``³ voxel grid, at a
  fraction of the queries (:attr:`MeshResult.dense_queries` says how many a dense grid would need).

The last three are the grid meshers (:mod:`corepp.meshing.grid`). Why the narrow band of ``adaptive`` is safe:
a true SDF is 1-Lipschitz, so if a cell corner has ``|sdf| ≥`` the cell diagonal, no point of the cell can be
on the surface. A learned SDF is only approximately Lipschitz, hence ``band_factor`` (≥ 1 widens the band).

A decoder trained DeepSDF-style with its loss clamped at ``±clamp`` only knows the distance up to about the
clamp: further away it reports "at least that far", never the true, larger value. When the coarse cell
diagonal exceeds the clamp, every cell would then look "near" and be refined, which is as costly as a dense
grid. ``max_band_m`` caps the band for such SDFs (about half the training clamp is right); cells are then
refined where their corners disagree in sign or lie within the capped band, plus ``dilate_cells`` rings of
neighbours, which catches a surface that grazes a cell without changing the sign of its corners. Only
features smaller than a coarse cell that touch no sign-changing cell can be missed; a tuber is several
coarse cells across.

The SDF convention: ``sdf_fn(points)`` takes an Nx3 float32 array in **metres** and returns N signed
distances in metres, negative inside. Meshes come out in the same metric frame.

The package's parts: :mod:`~corepp.meshing.config` (:class:`QueryCube`, :class:`MeshingConfig`,
:class:`StarConfig`), :mod:`~corepp.meshing.result` (:class:`MeshResult`, :class:`StarReport`, the query
counters), :mod:`~corepp.meshing.grid`, :mod:`~corepp.meshing.star` and :mod:`~corepp.meshing.mesh` (the two
entry points). Callers import the public names from here.
"""

from __future__ import annotations

from corepp.meshing.config import MESH_MODES, MeshingConfig, MeshMode, QueryCube, StarConfig
from corepp.meshing.grid import grid_points_m
from corepp.meshing.mesh import mesh_sdf, mesh_sdf_batch
from corepp.meshing.result import BatchSdfFn, MeshResult, SdfFn, StarReport

__all__ = [
    "SdfFn",
    "QueryCube",
    "MeshingConfig",
    "StarConfig",
    "MeshResult",
    "grid_points_m",
    "mesh_sdf",
    "mesh_sdf_batch",
    "StarReport",
    "BatchSdfFn",
    "MESH_MODES",
    "MeshMode",
]
