"""From a signed-distance function to a watertight triangle mesh, counting every SDF query.

Three meshers share one interface, :func:`mesh_sdf`:

- ``"hull"`` — the published CoRe++ mesher (reference-facts §5): query a 20³ grid over the query cube, keep
  the points with sdf ≤ 0, take their convex hull, apply one Loop subdivision, drop degenerate/duplicate
  faces and, when the result is not watertight, voxel-downsample the inside points (1 cm, 2 cm, …) and
  retry. It is kept for faithful comparisons: it cannot represent concavities, and because every inside
  grid point lies up to one grid step *inside* the surface it shrinks volumes (≈ −34 % on a 141 ml
  ellipsoid with the 8 mm grid).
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

import json
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from skimage.measure import marching_cubes

from corepp.errors import CoreppError
from corepp.metrics import MeshLike, as_vertices_faces, is_watertight, open_edge_count

__all__ = [
    "SdfFn",
    "QueryCube",
    "MeshingConfig",
    "MeshResult",
    "grid_points_m",
    "mesh_sdf",
    "config_to_dict",
]

#: Nx3 float32 points (metres) -> N signed distances (metres, negative inside).
SdfFn = Callable[[np.ndarray], np.ndarray]


@dataclass(frozen=True)
class QueryCube:
    """The axis-aligned cube in which an SDF is queried (metres).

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
    ) -> "QueryCube":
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

    def to_dict(self) -> dict[str, object]:
        """JSON-serialisable form (stored beside the model weights)."""
        return {"centre_m": list(self.centre_m), "half_extent_m": self.half_extent_m}

    @classmethod
    def from_dict(cls, doc: dict[str, object]) -> "QueryCube":
        """Inverse of :meth:`to_dict`."""
        try:
            return cls(centre_m=tuple(float(c) for c in doc["centre_m"]), half_extent_m=float(doc["half_extent_m"]))
        except (KeyError, TypeError, ValueError) as err:
            raise CoreppError(f"not a query cube description: {json.dumps(doc, default=str)[:200]}") from err


@dataclass(frozen=True)
class MeshingConfig:
    """How to turn an SDF into a mesh.

    Measured on 40 random ellipsoids (±77 mm cube; volume error mean / worst, median queries): ``hull`` 20³
    −28 % / −50 %, 8,000; ``mcubes`` 20³ −3.5 % / −8 %, 8,000; ``adaptive`` 16→64 −0.3 % / 0.5 %, ≈29k
    (a dense 65³ grid: 274,625); 8→32 −1.1 % / 2 %, ≈7k (cheaper than the published grid); 16→128 −0.07 %,
    ≈106k (dense: 2.1 M).

    Attributes:
        mode: ``"hull"`` (published CoRe++), ``"mcubes"`` (CoRe) or ``"adaptive"`` (ours, the default).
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
    """

    mode: Literal["hull", "mcubes", "adaptive"] = "adaptive"
    grid_resolution: int = 20
    coarse_resolution: int = 16
    target_resolution: int = 64
    band_factor: float = 1.0
    max_band_m: float | None = None
    dilate_cells: int = 0
    largest_component_only: bool = True
    hull_voxel_sizes_m: tuple[float, ...] = (0.01, 0.02, 0.03, 0.04, 0.05)
    query_batch_size: int = 65_536

    def __post_init__(self) -> None:
        if self.mode not in ("hull", "mcubes", "adaptive"):
            raise CoreppError(f"unknown meshing mode {self.mode!r}: use 'hull', 'mcubes' or 'adaptive'")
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

    @classmethod
    def for_learned_sdf(
        cls, mode: Literal["hull", "mcubes", "adaptive"], *, clamp_m: float | None, **overrides: object
    ) -> "MeshingConfig":
        """The mesher for a decoder trained with its loss clamped at ``±clamp_m`` (None: treat as a true SDF).

        Only ``adaptive`` changes: its band is capped at half the clamp, with one ring of dilation.
        ``overrides`` set other fields (e.g. ``coarse_resolution=8, target_resolution=32``).
        """
        if mode != "adaptive" or clamp_m is None:
            return cls(mode=mode, **overrides)  # type: ignore[arg-type]
        return cls(mode=mode, max_band_m=0.5 * float(clamp_m), dilate_cells=1, **overrides)  # type: ignore[arg-type]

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
    from scipy.ndimage import binary_dilation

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


_MESHERS = {"hull": _mesh_hull, "mcubes": _mesh_mcubes, "adaptive": _mesh_adaptive}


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


def config_to_dict(config: MeshingConfig) -> dict[str, object]:
    """JSON-serialisable form of a :class:`MeshingConfig` (for manifests and result tables)."""
    doc = asdict(config)
    doc["hull_voxel_sizes_m"] = list(config.hull_voxel_sizes_m)
    return doc
