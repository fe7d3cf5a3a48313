"""From a signed-distance function to a watertight triangle mesh, counting every SDF query.

Three meshers share one interface, :func:`mesh_sdf`:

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

Why the narrow band is safe: a true SDF is 1-Lipschitz, so if a cell corner has ``|sdf| ≥`` the cell
diagonal, no point of the cell can be on the surface. A learned SDF is only approximately Lipschitz, hence
``band_factor`` (≥ 1 widens the band).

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
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
import trimesh
from scipy.integrate import lebedev_rule
from scipy.ndimage import binary_dilation
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from scipy.special import sph_harm_y
from skimage.measure import marching_cubes

from corepp.config_io import DictConfig
from corepp.errors import CoreppError
from corepp.metrics import MeshLike, as_vertices_faces, is_watertight, open_edge_count

__all__ = [
    "SdfFn",
    "QueryCube",
    "MeshingConfig",
    "MeshResult",
    "grid_points_m",
    "mesh_sdf",
    "mesh_sdf_batch",
    "StarReport",
    "BatchSdfFn",
    "MESH_MODES",
    "MeshMode",
]

#: Nx3 float32 points (metres) -> N signed distances (metres, negative inside).
SdfFn = Callable[[np.ndarray], np.ndarray]

MESH_MODES: tuple[str, ...] = ("hull", "mcubes", "adaptive", "star")
MeshMode = Literal["hull", "mcubes", "adaptive", "star"]


@dataclass(frozen=True)
class QueryCube(DictConfig):
    """The axis-aligned cube in which an SDF is queried (metres); stored in the decoder's manifest
    (``to_dict``/``from_dict``: :mod:`corepp.config_io`).

    The default (centred at the origin, ±77 mm) is the published one. The cube must be derived from the
    *training* shapes (:meth:`from_meshes`) and stored with the model — deriving it from the test ground
    truth, as the reference implementation does, leaks the answer into the prediction.
    """

    centre_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    half_extent_m: float = 0.077

    def __post_init__(self) -> None:
        if len(self.centre_m) != 3 or not all(math.isfinite(c) for c in self.centre_m):
            raise CoreppError(f"query cube centre must be 3 finite numbers, got {self.centre_m!r}")
        if not (math.isfinite(self.half_extent_m) and self.half_extent_m > 0):
            raise CoreppError(f"query cube half extent must be > 0 m, got {self.half_extent_m!r}")
        object.__setattr__(self, "centre_m", tuple(float(c) for c in self.centre_m))
        object.__setattr__(self, "half_extent_m", float(self.half_extent_m))

    @property
    def lower_m(self) -> np.ndarray:
        """The cube's minimum corner (metres)."""
        return np.asarray(self.centre_m) - self.half_extent_m

    @classmethod
    def from_meshes(
        cls,
        train_meshes: Sequence[MeshLike],
        *,
        margin: float = 0.05,
        centre_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> QueryCube:
        """The smallest cube around ``centre_m`` that holds every training mesh, enlarged by ``margin``.

        Args:
            train_meshes: The (centred) training shapes, in metres. Never the test shapes.
            margin: Relative enlargement (0.05 = 5 % larger half extent), so shapes slightly larger than any
                training shape are not cut by the cube.
            centre_m: The cube's centre; the shapes are expected centred at it.
        """
        if not len(train_meshes):
            raise CoreppError("cannot derive a query cube from zero training meshes")
        if not margin >= 0:
            raise CoreppError(f"margin must be >= 0, got {margin}")
        centre = np.asarray(centre_m, dtype=np.float64)
        half = 0.0
        for mesh in train_meshes:
            v, _ = as_vertices_faces(mesh)
            half = max(half, float(np.abs(v - centre).max()))
        return cls(centre_m=tuple(centre.tolist()), half_extent_m=half * (1.0 + margin))



@dataclass(frozen=True)
class MeshingConfig(DictConfig):
    """How to turn an SDF into a mesh (``to_dict`` for manifests and result tables: :mod:`corepp.config_io`).

    Measured on 40 random ellipsoids (±77 mm cube; volume error mean / worst, median queries): ``hull`` 20³
    −28 % / −50 %, 8,000; ``mcubes`` 20³ −3.5 % / −8 %, 8,000; ``adaptive`` 16→64 −0.3 % / 0.5 %, ≈29k
    (a dense 65³ grid: 274,625); 8→32 −1.1 % / 2 %, ≈7k (cheaper than the published grid); 16→128 −0.07 %,
    ≈106k (dense: 2.1 M).

    Attributes:
        mode: ``"hull"`` (published CoRe++), ``"mcubes"`` (CoRe), ``"adaptive"`` (ours, the default) or
            ``"star"`` (ours: rays from the cube centre, for star-shaped bodies; see :func:`mesh_sdf_batch`).
        grid_resolution: Grid points per axis for ``hull`` and ``mcubes`` (20 → 8,000 queries, as published).
        coarse_resolution: Cells per axis of the first ``adaptive`` level (16 → 17³ = 4,913 queries).
        target_resolution: Cells per axis of the finest ``adaptive`` level; ``coarse_resolution`` times a
            power of two (64 → the spacing of a 64³ voxel grid, 65³ nodes when dense).
        band_factor: A cell is refined when its corners change sign or the smallest corner |sdf| is below
            ``band_factor`` × the cell diagonal (1.0 is the Lipschitz-safe band of a true SDF).
        max_band_m: Cap of that band, for SDFs that saturate away from the surface (decoders trained with a
            clamped loss; see the module docstring). None = no cap (exact for true SDFs).
        dilate_cells: Rings of neighbouring cells added to the refined set at every level (use 1 with
            ``max_band_m``).
        largest_component_only: Keep only the connected component enclosing the largest volume (a tuber is
            one body; a learned SDF may add floating blobs). ``mcubes`` and ``adaptive`` only.
        hull_voxel_sizes_m: Voxel sizes of the ``hull`` retries when the hull is not watertight.
        query_batch_size: The SDF is called with at most this many points at a time.
        sdf_clamp_m: The clamp of the decoder's training loss (None: a true SDF). ``star`` caps its
            sphere-tracing steps at it, since beyond it the decoder only says "at least that far".
        star_order: Lebedev order of the ``star`` mesher's fine rays (17 → 110 directions; the volume is the
            quadrature ⅓ Σ wᵢ rᵢ³, exact for radius functions whose cube has degree ≤ 17).
        star_coarse_order: Lebedev order of the coarse rays that are scanned end to end (7 → 26).
        star_scan_samples: Samples per coarse ray from the centre to the cube (brackets the outermost exit and
            counts the crossings).
        star_coarse_evals: Bracketed secant steps per coarse ray.
        star_min_evals, star_max_evals: Decoder evaluations per fine ray before the convergence test, and at
            most (a ray stops when its next secant step is below ``star_tol_m``).
        star_tol_m: Convergence tolerance of a ray's radius: the last step is below it (50 µm, under the
            ≈70 µm output staircase of a bf16 decoder; the unevaluated final step makes float32 far better).
        star_min_separation_m: The slope ∂sdf/∂r is estimated only from evaluations at least this far apart.
        star_min_slope: A fine ray whose radial SDF derivative (∇sdf·d, the cosine of the angle between ray
            and normal) is below this grazes the surface and is counted as doubtful.
        star_mesh_subdivisions: Icosphere subdivisions of the ``star`` display mesh (4 → 2,562 vertices).
        star_max_suspect_fraction: Above this fraction of doubtful rays (multi-crossing, grazing,
            unconverged) the shape is taken as not star-shaped and ``star_fallback`` meshes it.
        star_fallback: Grid mesher used when the star mesh is not trusted (``"none"``: keep it with a note).
    """

    mode: MeshMode = "adaptive"
    grid_resolution: int = 20
    coarse_resolution: int = 16
    target_resolution: int = 64
    band_factor: float = 1.0
    max_band_m: float | None = None
    dilate_cells: int = 0
    largest_component_only: bool = True
    hull_voxel_sizes_m: tuple[float, ...] = (0.01, 0.02, 0.03, 0.04, 0.05)
    query_batch_size: int = 65_536
    sdf_clamp_m: float | None = None
    star_order: int = 17
    star_coarse_order: int = 7
    star_scan_samples: int = 8
    star_coarse_evals: int = 2
    star_min_evals: int = 2
    star_max_evals: int = 6
    star_tol_m: float = 5e-5
    star_min_separation_m: float = 2e-4
    star_min_slope: float = 0.2
    star_mesh_subdivisions: int = 4
    star_max_suspect_fraction: float = 0.05
    star_fallback: Literal["adaptive", "mcubes", "none"] = "adaptive"

    def __post_init__(self) -> None:
        if self.mode not in MESH_MODES:
            raise CoreppError(f"unknown meshing mode {self.mode!r}: use {', '.join(map(repr, MESH_MODES))}")
        if self.grid_resolution < 2:
            raise CoreppError(f"grid_resolution must be >= 2, got {self.grid_resolution}")
        if self.coarse_resolution < 1 or self.target_resolution < self.coarse_resolution:
            raise CoreppError(
                f"need 1 <= coarse_resolution <= target_resolution, got {self.coarse_resolution}, "
                f"{self.target_resolution}"
            )
        ratio = self.target_resolution // self.coarse_resolution
        if ratio * self.coarse_resolution != self.target_resolution or ratio & (ratio - 1):
            raise CoreppError(
                f"target_resolution ({self.target_resolution}) must be coarse_resolution "
                f"({self.coarse_resolution}) times a power of two"
            )
        if not self.band_factor > 0:
            raise CoreppError(f"band_factor must be > 0, got {self.band_factor}")
        if self.max_band_m is not None and not self.max_band_m > 0:
            raise CoreppError(f"max_band_m must be > 0 or None, got {self.max_band_m}")
        if self.dilate_cells < 0:
            raise CoreppError(f"dilate_cells must be >= 0, got {self.dilate_cells}")
        if self.query_batch_size < 1:
            raise CoreppError(f"query_batch_size must be >= 1, got {self.query_batch_size}")
        if self.sdf_clamp_m is not None and not self.sdf_clamp_m > 0:
            raise CoreppError(f"sdf_clamp_m must be > 0 or None, got {self.sdf_clamp_m}")
        for name in ("star_order", "star_coarse_order"):
            if getattr(self, name) not in LEBEDEV_DIRECTIONS:
                raise CoreppError(f"{name} must be a Lebedev order ({', '.join(map(str, LEBEDEV_DIRECTIONS))}), "
                                  f"got {getattr(self, name)}")
        if self.star_scan_samples < 2:
            raise CoreppError(f"star_scan_samples must be >= 2, got {self.star_scan_samples}")
        if self.star_coarse_evals < 0:
            raise CoreppError(f"star_coarse_evals must be >= 0, got {self.star_coarse_evals}")
        if not 1 <= self.star_min_evals <= self.star_max_evals:
            raise CoreppError(f"need 1 <= star_min_evals <= star_max_evals, got {self.star_min_evals}, "
                              f"{self.star_max_evals}")
        if not self.star_tol_m > 0:
            raise CoreppError(f"star_tol_m must be > 0, got {self.star_tol_m}")
        if not self.star_min_separation_m > 0:
            raise CoreppError(f"star_min_separation_m must be > 0, got {self.star_min_separation_m}")
        if not 0 < self.star_min_slope < 1:
            raise CoreppError(f"star_min_slope must be in (0, 1), got {self.star_min_slope}")
        if not 0 <= self.star_mesh_subdivisions <= 6:
            raise CoreppError(f"star_mesh_subdivisions must be in 0..6, got {self.star_mesh_subdivisions}")
        if not 0 <= self.star_max_suspect_fraction <= 1:
            raise CoreppError(f"star_max_suspect_fraction must be in [0, 1], got {self.star_max_suspect_fraction}")
        if self.star_fallback not in ("adaptive", "mcubes", "none"):
            raise CoreppError(f"star_fallback must be 'adaptive', 'mcubes' or 'none', got {self.star_fallback!r}")

    @classmethod
    def for_learned_sdf(
        cls, mode: MeshMode, *, clamp_m: float | None, **overrides: Any
    ) -> MeshingConfig:
        """The mesher for a decoder trained with its loss clamped at ``±clamp_m`` (None: treat as a true SDF).

        ``adaptive`` (and ``star``, for its grid fallback) cap the band at half the clamp, with one ring of
        dilation; ``star`` also caps its sphere-tracing steps at the clamp. ``overrides`` set other fields
        (e.g. ``coarse_resolution=8, target_resolution=32``).
        """
        if mode not in ("adaptive", "star") or clamp_m is None:
            return cls(mode=mode, **overrides)
        return cls(mode=mode, max_band_m=0.5 * float(clamp_m), dilate_cells=1, sdf_clamp_m=float(clamp_m), **overrides)

    @property
    def levels(self) -> int:
        """Number of refinement levels of ``adaptive`` after the coarse one."""
        return int(round(math.log2(self.target_resolution // self.coarse_resolution)))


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


class _Failed(Exception):
    """Internal: meshing failed for a reason that belongs in MeshResult.reason."""


class _CountingSdf:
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
                raise _Failed(f"sdf_fn returned NaN/inf for {bad} of {len(chunk)} points")
            out[start : start + len(chunk)] = values
            self.n_queries += len(chunk)
        return out


def grid_points_m(cube: QueryCube, resolution: int) -> np.ndarray:
    """The ``resolution``³ regular grid spanning the cube (corners included), as (res³, 3) float32 in x-major
    order, i.e. ``points.reshape(res, res, res, 3)[i, j, k]`` is the point with indices (i, j, k)."""
    axis = np.linspace(-cube.half_extent_m, cube.half_extent_m, resolution)
    grid = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1).reshape(-1, 3)
    return (grid + np.asarray(cube.centre_m)).astype(np.float32)


# ----------------------------------------------------------------------------------------------------------
# Mesh clean-up shared by the meshers
# ----------------------------------------------------------------------------------------------------------


def _clean(vertices: np.ndarray, faces: np.ndarray) -> trimesh.Trimesh:
    """Merge duplicate vertices, drop degenerate and duplicate faces and unreferenced vertices."""
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=True)
    keep = mesh.nondegenerate_faces() & mesh.unique_faces()
    if not keep.all():
        mesh.update_faces(keep)
    mesh.remove_unreferenced_vertices()
    return mesh


def _signed_volumes_per_face(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    c = v.mean(axis=0)
    a, b, d = v[f[:, 0]] - c, v[f[:, 1]] - c, v[f[:, 2]] - c
    return np.einsum("ij,ij->i", a, np.cross(b, d)) / 6.0


def _components(v: np.ndarray, f: np.ndarray) -> tuple[int, np.ndarray]:
    """(number of face-connected components, component label per face) — faces sharing a vertex connect."""
    edges = f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    graph = coo_matrix((np.ones(len(edges), dtype=np.int8), (edges[:, 0], edges[:, 1])), shape=(len(v), len(v)))
    _, labels = connected_components(graph, directed=False)
    face_label = labels[f[:, 0]]
    uniq, face_label = np.unique(face_label, return_inverse=True)
    return len(uniq), face_label


def _finish_surface(
    vertices: np.ndarray, faces: np.ndarray, *, largest_only: bool
) -> tuple[trimesh.Trimesh, int]:
    """Orient outwards, optionally keep the largest component. Returns (mesh, n_components).

    Marching cubes already shares each vertex between the triangles that use it, so vertices are *not*
    merged by position: merging would fuse the distinct vertices that sit within float tolerance of a grid
    node where the SDF is nearly zero, and the faces collapsed by that would leave holes.
    """
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    n_comp, label = _components(v, f)
    vol = _signed_volumes_per_face(v, f)
    if vol.sum() < 0:  # inward-facing (orientation of marching cubes depends on the sign convention)
        f = f[:, ::-1].copy()
        vol = -vol
    if largest_only and n_comp > 1:
        per_comp = np.bincount(label, weights=vol, minlength=n_comp)
        f = f[label == int(np.argmax(np.abs(per_comp)))]
    mesh = trimesh.Trimesh(vertices=v, faces=f, process=False)
    mesh.remove_unreferenced_vertices()
    return mesh, n_comp


def _marching_cubes(values: np.ndarray, *, lower_m: np.ndarray, spacing_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Marching cubes at level 0 on a grid of SDF values whose node (0,0,0) is at ``lower_m``.

    The grid is padded with one layer of large positive values so that a surface reaching the cube's faces
    closes (within a few percent of a cell) on them; exact zeros are nudged outwards, which keeps marching
    cubes from emitting non-manifold "touching" configurations.
    """
    vals = np.where(values == 0.0, 1e-9 * spacing_m, values)
    pad = 100.0 * max(float(np.abs(vals).max()), spacing_m)
    vals = np.pad(vals, 1, mode="constant", constant_values=pad)
    verts, faces, _, _ = marching_cubes(
        vals.astype(np.float32), level=0.0, spacing=(spacing_m,) * 3, allow_degenerate=False
    )
    return verts + (lower_m - spacing_m), faces


def _boundary_inside(values: np.ndarray) -> int:
    """How many nodes on the faces of the grid are inside (sdf ≤ 0): the surface is clipped by the cube."""
    inner = values[1:-1, 1:-1, 1:-1] if min(values.shape) > 2 else np.zeros((0,))
    return int(np.count_nonzero(values <= 0) - np.count_nonzero(inner <= 0))


def _clip_note(values: np.ndarray) -> list[str]:
    n = _boundary_inside(values)
    return [f"surface clipped by the query cube: {n} grid points on its faces are inside"] if n else []


# ----------------------------------------------------------------------------------------------------------
# The three meshers
# ----------------------------------------------------------------------------------------------------------


def _voxel_downsample(points: np.ndarray, voxel_m: float) -> np.ndarray:
    """Average the points falling in each voxel of a grid anchored at the points' minimum (like Open3D)."""
    keys = np.floor((points - points.min(axis=0)) / voxel_m).astype(np.int64)
    _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
    inverse = inverse.reshape(-1)
    sums = np.zeros((len(counts), 3))
    np.add.at(sums, inverse, points)
    return sums / counts[:, None]


def _hull_mesh(points: np.ndarray) -> trimesh.Trimesh | None:
    """Convex hull + one Loop subdivision + clean-up; None when the points are degenerate (coplanar...)."""
    try:
        hull = trimesh.convex.convex_hull(points)
    except Exception:  # qhull raises its own error types on coplanar/degenerate input
        return None
    if len(hull.faces) < 4:
        return None
    v, f = trimesh.remesh.subdivide_loop(hull.vertices, hull.faces, iterations=1)
    return _clean(v, f)


def _mesh_hull(sdf: _CountingSdf, cube: QueryCube, config: MeshingConfig, result: MeshResult) -> None:
    res = config.grid_resolution
    points = grid_points_m(cube, res)
    values = sdf(points)
    result.dense_queries = res**3
    result.notes += _clip_note(values.reshape(res, res, res))
    inside = points[values <= 0].astype(np.float64)
    if len(inside) < 4:
        raise _Failed(f"only {len(inside)} of {len(points)} grid points are inside (sdf <= 0); a hull needs 4")
    candidates = [inside] + [_voxel_downsample(inside, s) for s in config.hull_voxel_sizes_m]
    last = "degenerate inside points (coplanar)"
    for retry, pts in enumerate(candidates):
        if len(pts) < 4:
            last = f"only {len(pts)} points left after voxel downsampling"
            break
        mesh = _hull_mesh(pts)
        result.retries = retry
        if mesh is None:
            continue
        if is_watertight(mesh):
            result.mesh, result.watertight, result.n_components = mesh, True, 1
            return
        last = f"hull not watertight ({open_edge_count(mesh)} open edges)"
        result.mesh = mesh
    raise _Failed(f"{last} after {result.retries} retries")


def _mesh_mcubes(sdf: _CountingSdf, cube: QueryCube, config: MeshingConfig, result: MeshResult) -> None:
    res = config.grid_resolution
    values = sdf(grid_points_m(cube, res)).reshape(res, res, res)
    result.dense_queries = res**3
    _surface_from_grid(values, lower_m=cube.lower_m, spacing_m=2 * cube.half_extent_m / (res - 1),
                       config=config, result=result)


def _surface_from_grid(
    values: np.ndarray, *, lower_m: np.ndarray, spacing_m: float, config: MeshingConfig, result: MeshResult
) -> None:
    n_inside = int(np.count_nonzero(values <= 0))
    if n_inside == 0:
        raise _Failed(f"no grid point is inside the shape (sdf > 0 at all {values.size} points)")
    if n_inside == values.size:
        raise _Failed(f"every grid point is inside the shape (sdf <= 0 at all {values.size} points)")
    result.notes += _clip_note(values)
    verts, faces = _marching_cubes(values, lower_m=lower_m, spacing_m=spacing_m)
    if len(faces) == 0:
        raise _Failed("marching cubes found no surface")
    mesh, n_comp = _finish_surface(verts, faces, largest_only=config.largest_component_only)
    result.mesh, result.n_components = mesh, n_comp
    if len(mesh.faces) == 0:
        raise _Failed("mesh is empty after clean-up")
    result.watertight = is_watertight(mesh)
    if not result.watertight:
        raise _Failed(f"marching-cubes mesh is not watertight: {open_edge_count(mesh)} open edges")


def _upsample(a: np.ndarray) -> np.ndarray:
    """Trilinear 2x upsampling of a node grid: n nodes per axis -> 2n - 1 (old nodes kept exactly)."""
    for axis in range(3):
        a = np.moveaxis(a, axis, 0)
        out = np.empty((2 * a.shape[0] - 1,) + a.shape[1:], dtype=a.dtype)
        out[0::2] = a
        out[1::2] = 0.5 * (a[:-1] + a[1:])
        a = np.moveaxis(out, 0, axis)
    return a


def _cell_corners(a: np.ndarray) -> list[np.ndarray]:
    """The 8 corner-value arrays of the cells of a node grid (each of shape (n-1)³)."""
    return [a[i : a.shape[0] - 1 + i, j : a.shape[1] - 1 + j, k : a.shape[2] - 1 + k]
            for i in (0, 1) for j in (0, 1) for k in (0, 1)]


def _active_cells(values: np.ndarray, band_m: float) -> np.ndarray:
    """Cells that may hold the surface: corners disagree in sign, or some corner is within the band."""
    corners = _cell_corners(values)
    lo = np.minimum.reduce(corners)
    hi = np.maximum.reduce(corners)
    far = np.maximum.reduce([np.abs(c) for c in corners])
    return ((lo <= 0) & (hi > 0)) | (far < band_m)


def _band_m(config: MeshingConfig, spacing_m: float) -> float:
    band = config.band_factor * spacing_m * math.sqrt(3.0)
    return band if config.max_band_m is None else min(band, config.max_band_m)


def _dilate(cells: np.ndarray, rings: int) -> np.ndarray:
    """Add ``rings`` layers of face/edge/corner neighbours to a boolean cell grid."""
    if rings <= 0:
        return cells
    return binary_dilation(cells, structure=np.ones((3, 3, 3), dtype=bool), iterations=rings)


def _cells_to_nodes(cells: np.ndarray) -> np.ndarray:
    """Nodes (n+1 per axis) touched by the given cells (n per axis)."""
    nodes = np.zeros(tuple(s + 1 for s in cells.shape), dtype=bool)
    for i in (0, 1):
        for j in (0, 1):
            for k in (0, 1):
                nodes[i : i + cells.shape[0], j : j + cells.shape[1], k : k + cells.shape[2]] |= cells
    return nodes


def _mesh_adaptive(sdf: _CountingSdf, cube: QueryCube, config: MeshingConfig, result: MeshResult) -> None:
    cells = config.coarse_resolution
    spacing = 2 * cube.half_extent_m / cells
    lower = cube.lower_m
    values = sdf(grid_points_m(cube, cells + 1)).reshape((cells + 1,) * 3)
    known = np.ones(values.shape, dtype=bool)
    active = _dilate(_active_cells(values, _band_m(config, spacing)), config.dilate_cells)
    for level in range(config.levels):
        if not active.any():
            break
        # Split every active cell into 8 and evaluate the new nodes of those children only.
        values = _upsample(values)
        known_fine = np.zeros(values.shape, dtype=bool)
        known_fine[::2, ::2, ::2] = known
        known = known_fine
        cells *= 2
        spacing /= 2
        children = np.repeat(np.repeat(np.repeat(active, 2, axis=0), 2, axis=1), 2, axis=2)
        todo = _cells_to_nodes(children) & ~known
        idx = np.argwhere(todo)
        if len(idx):
            values[todo] = sdf(lower + idx * spacing)  # argwhere and boolean indexing share C order
            known |= todo
        if level + 1 < config.levels:  # the finest level is not split again
            active = _dilate(children & _active_cells(values, _band_m(config, spacing)), config.dilate_cells)
    # Dense-equivalent cost is measured at the target spacing, even if refinement stopped early.
    result.dense_queries = (config.target_resolution + 1) ** 3
    _surface_from_grid(values, lower_m=lower, spacing_m=spacing, config=config, result=result)


# ----------------------------------------------------------------------------------------------------------
# The star mesher: one root per ray from the centre, Lebedev quadrature for the volume
# ----------------------------------------------------------------------------------------------------------

#: Lebedev orders scipy provides (``scipy.integrate.lebedev_rule``) -> number of directions.
LEBEDEV_DIRECTIONS: dict[int, int] = {
    3: 6, 5: 14, 7: 26, 9: 38, 11: 50, 13: 74, 15: 86, 17: 110, 19: 146, 21: 170, 23: 194, 25: 230,
    27: 266, 29: 302, 31: 350, 35: 434, 41: 590, 47: 770, 53: 974, 59: 1202,
}

#: (points (N, 3), shape index (N,)) -> N signed distances: many shapes' SDFs in one call (one decoder batch).
BatchSdfFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


@functools.cache
def _lebedev(order: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit directions (N, 3) and weights (N,) summing to 4π of the Lebedev rule of ``order``: exact for
    polynomials of degree ≤ ``order`` on the sphere."""
    x, w = lebedev_rule(order)
    d = np.ascontiguousarray(x.T, dtype=np.float64)
    return d / np.linalg.norm(d, axis=1, keepdims=True), np.asarray(w, dtype=np.float64)


def _real_sh(dirs: np.ndarray, degree: int) -> np.ndarray:
    """Orthonormal real spherical harmonics up to ``degree`` at unit ``dirs``: (N, (degree + 1)²)."""
    theta = np.arccos(np.clip(dirs[:, 2], -1.0, 1.0))
    phi = np.arctan2(dirs[:, 1], dirs[:, 0])
    cols = []
    for n in range(degree + 1):
        for m in range(-n, n + 1):
            y = sph_harm_y(n, abs(m), theta, phi)
            cols.append(y.real if m == 0 else math.sqrt(2.0) * (y.real if m > 0 else y.imag))
    return np.stack(cols, axis=1)


@functools.cache
def _hyperinterpolation(order: int, targets_key: tuple[str, int]) -> np.ndarray:
    """The linear map from values at the Lebedev nodes of ``order`` to values at other directions, through
    the spherical-harmonic expansion of degree ⌊order/2⌋ that the rule integrates exactly (hyperinterpolation:
    exact for any function of that degree, a least-squares-like smooth fit otherwise)."""
    kind, n = targets_key
    targets = _lebedev(n)[0] if kind == "lebedev" else _icosphere(n)[0]
    nodes, weights = _lebedev(order)
    degree = order // 2
    return _real_sh(targets, degree) @ (_real_sh(nodes, degree).T * weights[None, :])


@functools.cache
def _icosphere(subdivisions: int) -> tuple[np.ndarray, np.ndarray]:
    """Unit vertices and outward faces of the icosphere with ``subdivisions`` (10·4^s + 2 vertices)."""
    ico = trimesh.creation.icosphere(subdivisions=subdivisions)
    v = np.asarray(ico.vertices, dtype=np.float64)
    return v / np.linalg.norm(v, axis=1, keepdims=True), np.asarray(ico.faces, dtype=np.int64)


def _ray_exit_m(centre: np.ndarray, dirs: np.ndarray, cube: QueryCube) -> np.ndarray:
    """Distance from ``centre`` (inside the cube) along each unit direction to the cube's boundary."""
    lo = np.asarray(cube.centre_m) - cube.half_extent_m
    hi = np.asarray(cube.centre_m) + cube.half_extent_m
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(dirs > 0, (hi - centre) / dirs, np.where(dirs < 0, (lo - centre) / dirs, np.inf))
    return t.min(axis=-1) * (1.0 - 1e-6)


@dataclass
class _Rays:
    """Root-finding state of many rays (any leading shape): the last evaluation, a sign bracket and a slope.

    The slope ∂sdf/∂r is re-estimated only from evaluations at least ``min_separation_m`` apart: a bf16
    decoder's output is a staircase with steps of ≈0.07 mm (measured), so a secant over a shorter interval
    is noise; with a slope from a wider pair the iteration is a chord (fixed-slope Newton) method that
    converges linearly at rate |1 − s_true/s| (≈0.01) and does not amplify the noise.
    """

    r: np.ndarray
    f: np.ndarray
    lo: np.ndarray  # largest radius known inside (f < 0) below the root, or NaN
    hi: np.ndarray  # smallest radius known outside (f > 0) above the root, or NaN
    s: np.ndarray  # slope estimate, NaN until a wide enough pair was seen
    min_separation_m: float

    @classmethod
    def start(cls, r: np.ndarray, f: np.ndarray, *, min_separation_m: float) -> _Rays:
        nan = np.full_like(r, np.nan)
        rays = cls(r=r, f=f, lo=nan.copy(), hi=nan.copy(), s=nan.copy(), min_separation_m=min_separation_m)
        rays._bracket(r, f)
        return rays

    def _bracket(self, r: np.ndarray, f: np.ndarray) -> None:
        inside = (f < 0) & ~(r >= self.hi) & ~(r <= self.lo)
        outside = (f > 0) & ~(r <= self.lo) & ~(r >= self.hi)
        self.lo = np.where(inside, r, self.lo)
        self.hi = np.where(outside, r, self.hi)

    def update(self, r: np.ndarray, f: np.ndarray, mask: np.ndarray) -> None:
        with np.errstate(divide="ignore", invalid="ignore"):
            s = (f - self.f) / (r - self.r)
        wide = mask & (np.abs(r - self.r) >= self.min_separation_m) & np.isfinite(s)
        self.s = np.where(wide, s, self.s)
        self.r = np.where(mask, r, self.r)
        self.f = np.where(mask, f, self.f)
        self._bracket(np.where(mask, r, np.nan), np.where(mask, f, 0.0))

    def proposal(self, *, max_step_m: float, r_max: np.ndarray, min_slope: float) -> np.ndarray:
        """The next radius: a chord/secant step where the slope is trustworthy, else a sphere-tracing step
        (−sdf, which cannot overshoot a 1-Lipschitz SDF), capped at ``max_step_m`` and bisected back into
        the bracket when it leaves it."""
        trusted = np.isfinite(self.s) & (self.s > min_slope)
        step = np.where(trusted, -self.f / np.where(trusted, self.s, 1.0), -self.f)
        r_new = self.r + np.clip(step, -max_step_m, max_step_m)
        bracketed = np.isfinite(self.lo) & np.isfinite(self.hi)
        outside_bracket = bracketed & ~((r_new > self.lo) & (r_new < self.hi))
        r_new = np.where(outside_bracket, 0.5 * (self.lo + self.hi), r_new)
        return np.clip(r_new, 1e-4 * r_max, r_max)


@dataclass
class StarReport:
    """Per-mesh diagnostics of the ``star`` mesher (also in :attr:`MeshResult.star`).

    Attributes:
        n_rays: Rays whose surface point was solved (coarse scan + fine set).
        multi_crossing_rays: Coarse rays whose full scan from the centre to the cube crosses the surface more
            than once (the shape is not star-shaped about the centre there).
        grazing_rays: Fine rays where the ray meets the surface at a grazing angle (radial derivative of the
            SDF below ``star_min_slope``): the surface folds back near there, so a second crossing is likely.
        unconverged_rays: Fine rays whose root did not converge to ``star_tol_m`` in ``star_max_evals``.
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


def _star_solve(
    sdf: Callable[[np.ndarray, np.ndarray], np.ndarray],
    n_shapes: int,
    cube: QueryCube,
    config: MeshingConfig,
) -> tuple[np.ndarray, list[StarReport]]:
    """Radii (n_shapes, n_fine) of the surface along the fine Lebedev directions from the cube centre.

    All rays of all shapes go to ``sdf`` together, once per step (a coarse scan, coarse refinement, then
    warm-started fine steps), so a decoder runs a few large GEMMs instead of many small ones.
    """
    centre = np.asarray(cube.centre_m, dtype=np.float64)
    reports = [StarReport() for _ in range(n_shapes)]
    max_step = config.sdf_clamp_m if config.sdf_clamp_m is not None else 0.25 * cube.half_extent_m
    shape_ids = np.arange(n_shapes)

    def evaluate(dirs: np.ndarray, radii: np.ndarray, which: np.ndarray) -> np.ndarray:
        """SDF at centre + r·d for the (shape, ray) pairs where ``which``; NaN elsewhere."""
        out = np.full(radii.shape, np.nan)
        s_idx, ray_idx = np.nonzero(which)
        if len(s_idx):
            pts = centre + radii[s_idx, ray_idx, None] * dirs[ray_idx]
            out[s_idx, ray_idx] = sdf(pts.astype(np.float32), s_idx)
        return out

    # 1. Centre and coarse scan: K samples per coarse ray from the centre to the cube; the sign pattern says
    #    how often each ray crosses the surface and brackets the outermost exit.
    dirs_c, _ = _lebedev(config.star_coarse_order)
    exit_c = _ray_exit_m(centre, dirs_c, cube)
    k = config.star_scan_samples
    t_scan = exit_c[None, :, None] * (np.arange(1, k + 1) / k)[None, None, :]  # (1, Nc, K)
    t_scan = np.broadcast_to(t_scan, (n_shapes, len(dirs_c), k))
    pts = centre + t_scan.reshape(n_shapes, -1)[..., None] * np.repeat(dirs_c, k, axis=0)[None]
    pts = np.concatenate([np.broadcast_to(centre, (n_shapes, 1, 3)), pts], axis=1)  # the centre goes first
    f_all = sdf(pts.reshape(-1, 3).astype(np.float32), np.repeat(shape_ids, 1 + len(dirs_c) * k))
    f_all = f_all.reshape(n_shapes, 1 + len(dirs_c) * k)
    f_centre, f_scan = f_all[:, 0], f_all[:, 1:].reshape(n_shapes, len(dirs_c), k)
    for rep, fc in zip(reports, f_centre):
        rep.centre_sdf_m = float(fc)
    inside = np.concatenate([np.broadcast_to((f_centre < 0)[:, None, None], (n_shapes, len(dirs_c), 1)),
                             f_scan < 0], axis=2)
    exits = inside[..., :-1] & ~inside[..., 1:]  # (S, Nc, K): exit between sample j and j+1
    n_exits = exits.sum(axis=2)
    clipped_c = inside[..., -1]
    last_exit = k - 1 - np.argmax(exits[..., ::-1], axis=2)  # index j of the outermost exit
    t_full = np.concatenate([np.zeros((n_shapes, len(dirs_c), 1)), t_scan], axis=2)
    f_full = np.concatenate([np.broadcast_to(f_centre[:, None, None], (n_shapes, len(dirs_c), 1)), f_scan], axis=2)
    j = last_exit[..., None]
    lo, hi = np.take_along_axis(t_full, j, 2)[..., 0], np.take_along_axis(t_full, j + 1, 2)[..., 0]
    flo, fhi = np.take_along_axis(f_full, j, 2)[..., 0], np.take_along_axis(f_full, j + 1, 2)[..., 0]
    has_exit = n_exits > 0

    # 2. Coarse refinement inside the bracket (secant from the bracket ends, bisection safeguard).
    sep = config.star_min_separation_m
    rays = _Rays.start(np.where(has_exit, hi, exit_c[None]), np.where(has_exit, fhi, -1.0), min_separation_m=sep)
    rays.lo, rays.hi = np.where(has_exit, lo, np.nan), np.where(has_exit, hi, np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        rays.s = np.where(has_exit, (fhi - flo) / (hi - lo), np.nan)  # the bracket's secant
    exit_c_b = np.broadcast_to(exit_c[None], rays.r.shape)
    for _ in range(config.star_coarse_evals):
        r_new = rays.proposal(max_step_m=max_step, r_max=exit_c_b, min_slope=config.star_min_slope)
        rays.update(r_new, evaluate(dirs_c, r_new, has_exit), has_exit)
    r_coarse = np.where(has_exit, rays.proposal(max_step_m=max_step, r_max=exit_c_b,
                                                min_slope=config.star_min_slope), exit_c[None])

    # 3. Fine rays, warm-started from the smooth (spherical-harmonic) interpolation of the coarse radii.
    dirs_f, _ = _lebedev(config.star_order)
    exit_f = np.broadcast_to(_ray_exit_m(centre, dirs_f, cube)[None], (n_shapes, len(dirs_f)))
    interp = _hyperinterpolation(config.star_coarse_order, ("lebedev", config.star_order))
    r0 = np.clip(r_coarse @ interp.T, 0.05 * exit_f, exit_f)
    all_rays = np.ones(r0.shape, dtype=bool)
    rays = _Rays.start(r0, evaluate(dirs_f, r0, all_rays), min_separation_m=sep)
    evals = np.ones(r0.shape, dtype=np.int64)
    done = np.zeros(r0.shape, dtype=bool)
    r_final = r0.copy()
    for n_eval in range(1, config.star_max_evals + 1):
        r_new = rays.proposal(max_step_m=max_step, r_max=exit_f, min_slope=config.star_min_slope)
        if n_eval >= config.star_min_evals:
            newly = ~done & (np.abs(r_new - rays.r) < config.star_tol_m)
            r_final = np.where(newly, r_new, r_final)
            done |= newly
        if done.all() or n_eval == config.star_max_evals:
            r_final = np.where(done, r_final, r_new)
            break
        todo = ~done
        rays.update(r_new, evaluate(dirs_f, r_new, todo), todo)
        evals += todo
    slope = rays.s
    clipped_f = (rays.f < 0) & (r_final >= exit_f * (1 - 1e-5))
    for i, rep in enumerate(reports):
        rep.n_rays = len(dirs_c) + len(dirs_f)
        rep.multi_crossing_rays = int((n_exits[i] > 1).sum())
        rep.clipped_rays = int(clipped_c[i].sum() + clipped_f[i].sum())
        rep.grazing_rays = int((~clipped_f[i] & (slope[i] <= config.star_min_slope)).sum())
        rep.unconverged_rays = int((~done[i]).sum())
        rep.evals_per_ray = float(evals[i].mean())
    return r_final, reports


def _star_mesh(radii: np.ndarray, centre: np.ndarray, config: MeshingConfig) -> tuple[trimesh.Trimesh, float]:
    """The display mesh and the quadrature volume (m³) of one shape from its fine-ray radii.

    The icosphere with ``star_mesh_subdivisions`` carries the smooth interpolation of the radii; it is
    watertight by construction (the icosphere's faces, every vertex moved along its own direction). An
    inscribed polyhedron loses volume (−0.35 % for a 2,562-vertex icosphere on an ellipsoid), so the mesh is
    scaled about the centre, by (V_quadrature / V_mesh)^⅓ (about +0.1 % in radius), to enclose exactly the
    quadrature volume: mesh volume and reported volume are then the same number.
    """
    _, weights = _lebedev(config.star_order)
    volume = float((weights * radii**3).sum() / 3.0)
    dirs, faces = _icosphere(config.star_mesh_subdivisions)
    interp = _hyperinterpolation(config.star_order, ("icosphere", config.star_mesh_subdivisions))
    r_mesh = np.maximum(interp @ radii, 1e-3 * float(radii.max()))
    v = dirs * r_mesh[:, None]
    a, b, c = v[faces[:, 0]], v[faces[:, 1]], v[faces[:, 2]]
    mesh_volume = float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)
    scale = (volume / mesh_volume) ** (1.0 / 3.0) if mesh_volume > 0 else 1.0
    return trimesh.Trimesh(vertices=centre + v * scale, faces=faces, process=False), volume


def _star_fails_badly(rep: StarReport, config: MeshingConfig) -> str:
    """Why the star mesh should not be trusted (then the grid mesher takes over), or ""."""
    if not rep.centre_sdf_m < 0:
        return f"the query-cube centre is outside the shape (sdf {rep.centre_sdf_m * 1000:.1f} mm)"
    frac = rep.suspect_rays / max(rep.n_rays, 1)
    if frac > config.star_max_suspect_fraction:
        return (f"not star-shaped about the centre: {rep.multi_crossing_rays} rays cross the surface more than "
                f"once, {rep.grazing_rays} graze it, {rep.unconverged_rays} did not converge "
                f"({100 * frac:.1f} % of {rep.n_rays} rays)")
    return ""


def _star_finish(
    result: MeshResult,
    radii: np.ndarray,
    report: StarReport,
    shape_sdf: Callable[[], _CountingSdf],
    cube: QueryCube,
    config: MeshingConfig,
) -> None:
    """Fill ``result`` for one shape from its star solution, or from the grid fallback; raises _Failed."""
    result.star = report
    why = _star_fails_badly(report, config)
    if why and config.star_fallback != "none":
        report.fallback = config.star_fallback
        result.notes.append(f"star mesher fell back to {config.star_fallback}: {why}")
        _MESHERS[config.star_fallback](shape_sdf(), cube, replace(config, mode=config.star_fallback), result)
        return
    if why and not report.centre_sdf_m < 0:
        raise _Failed(why)
    if why:
        result.notes.append(f"star mesh kept (no fallback) although {why}")
    elif report.suspect_rays:
        result.notes.append(
            f"star-shapedness doubtful on {report.suspect_rays} of {report.n_rays} rays "
            f"({report.multi_crossing_rays} multi-crossing, {report.grazing_rays} grazing, "
            f"{report.unconverged_rays} unconverged)")
    if report.clipped_rays:
        result.notes.append(f"surface clipped by the query cube on {report.clipped_rays} rays")
    mesh, volume = _star_mesh(radii, np.asarray(cube.centre_m, dtype=np.float64), config)
    report.volume_quadrature_ml = volume * 1e6
    result.mesh, result.n_components, result.watertight = mesh, 1, True


def _mesh_star(sdf: _CountingSdf, cube: QueryCube, config: MeshingConfig, result: MeshResult) -> None:
    radii, reports = _star_solve(lambda p, _s: sdf(p), 1, cube, config)
    _star_finish(result, radii[0], reports[0], lambda: sdf, cube, config)


_MESHERS = {"hull": _mesh_hull, "mcubes": _mesh_mcubes, "adaptive": _mesh_adaptive, "star": _mesh_star}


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
        config: Which mesher and its resolutions; defaults to :class:`MeshingConfig` (``adaptive``).

    Returns:
        A :class:`MeshResult` with the mesh, the query count and the timing.
    """
    cube = cube or QueryCube()
    config = config or MeshingConfig()
    start = time.perf_counter()
    sdf = _CountingSdf(sdf_fn, config.query_batch_size)
    result = MeshResult(mesh=None, n_queries=0, watertight=False, status="failed")
    try:
        _MESHERS[config.mode](sdf, cube, config, result)
        result.status = "ok"
    except _Failed as err:
        result.status = "failed"
        result.notes.insert(0, str(err))
    result.n_queries = sdf.n_queries
    result.reason = "; ".join(result.notes)
    result.seconds = time.perf_counter() - start
    return result


class _CountingBatchSdf:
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

    def for_shape(self, i: int) -> _CountingSdf:
        """A one-shape SDF (for a grid fallback) whose queries are added to shape ``i``'s count."""
        owner = self

        class _One(_CountingSdf):
            def __call__(self, points_m: np.ndarray) -> np.ndarray:
                values = super().__call__(points_m)
                owner.n_queries[i] += len(points_m)
                return values

        return _One(lambda p: self.fn(p, np.full(len(p), i, dtype=np.int64)), self.batch_size)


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
    result says so, and beyond ``star_max_suspect_fraction`` the grid mesher ``star_fallback`` is used.

    Args:
        sdf_fn: (N, 3) float32 points (metres) and (N,) int shape indices -> N signed distances (metres).
        n_shapes: How many shapes (indices 0..n_shapes-1).
        cube: Where to query; defaults to the published ±77 mm cube at the origin.
        config: The mesher; defaults to :class:`MeshingConfig` with ``mode="star"``.

    Returns:
        One :class:`MeshResult` per shape (``n_queries`` counts that shape's queries; ``seconds`` is the
        batch's wall time divided by ``n_shapes``).
    """
    if isinstance(n_shapes, bool) or not isinstance(n_shapes, (int, np.integer)) or n_shapes < 1:
        raise CoreppError(f"n_shapes must be a positive integer, got {n_shapes!r}")
    cube = cube or QueryCube()
    config = config or MeshingConfig(mode="star")
    start = time.perf_counter()
    sdf = _CountingBatchSdf(sdf_fn, int(n_shapes), config.query_batch_size)
    results = [MeshResult(mesh=None, n_queries=0, watertight=False, status="failed") for _ in range(n_shapes)]
    if config.mode == "star":
        radii, reports = _star_solve(sdf, int(n_shapes), cube, config)
    for i, result in enumerate(results):
        try:
            if i in sdf.failed:
                raise _Failed(sdf.failed[i])
            if config.mode == "star":
                _star_finish(result, radii[i], reports[i], functools.partial(sdf.for_shape, i), cube, config)
            else:
                _MESHERS[config.mode](sdf.for_shape(i), cube, config, result)
            if i in sdf.failed:  # NaN in a fallback's queries
                raise _Failed(sdf.failed[i])
            result.status = "ok"
        except _Failed as err:
            result.status, result.mesh, result.watertight = "failed", None, False
            result.notes.insert(0, str(err))
        result.reason = "; ".join(result.notes)
    seconds = (time.perf_counter() - start) / n_shapes
    for i, result in enumerate(results):
        result.n_queries = int(sdf.n_queries[i])
        result.seconds = seconds
    return results
