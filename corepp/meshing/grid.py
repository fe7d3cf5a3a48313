"""The grid meshers: ``hull`` (the published CoRe++ mesher), ``mcubes`` (CoRe's) and ``adaptive`` (ours).

All three query the SDF on a regular grid over the query cube (``adaptive`` only near the surface, see
:mod:`corepp.meshing`); ``hull`` takes the convex hull of the inside grid points, the other two run marching
cubes. The ``star`` mesher (:mod:`corepp.meshing.star`) falls back to one of them where a shape is not
star-shaped.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import trimesh
from scipy.ndimage import binary_dilation
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components
from skimage.measure import marching_cubes

from corepp.meshing.config import MeshingConfig, QueryCube
from corepp.meshing.result import CountingSdf, MeshingFailed, MeshResult
from corepp.metrics import is_watertight, open_edge_count

__all__ = ["grid_points_m", "GRID_MESHERS", "GridMesher"]

#: A grid mesher: fills ``result`` (mesh, watertight, notes) from the SDF on the cube; raises MeshingFailed.
GridMesher = Callable[[CountingSdf, QueryCube, MeshingConfig, MeshResult], None]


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
# The meshers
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


def _mesh_hull(sdf: CountingSdf, cube: QueryCube, config: MeshingConfig, result: MeshResult) -> None:
    res = config.grid_resolution
    points = grid_points_m(cube, res)
    values = sdf(points)
    result.dense_queries = res**3
    result.notes += _clip_note(values.reshape(res, res, res))
    inside = points[values <= 0].astype(np.float64)
    if len(inside) < 4:
        raise MeshingFailed(f"only {len(inside)} of {len(points)} grid points are inside (sdf <= 0); a hull needs 4")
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
    raise MeshingFailed(f"{last} after {result.retries} retries")


def _mesh_mcubes(sdf: CountingSdf, cube: QueryCube, config: MeshingConfig, result: MeshResult) -> None:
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
        raise MeshingFailed(f"no grid point is inside the shape (sdf > 0 at all {values.size} points)")
    if n_inside == values.size:
        raise MeshingFailed(f"every grid point is inside the shape (sdf <= 0 at all {values.size} points)")
    result.notes += _clip_note(values)
    verts, faces = _marching_cubes(values, lower_m=lower_m, spacing_m=spacing_m)
    if len(faces) == 0:
        raise MeshingFailed("marching cubes found no surface")
    mesh, n_comp = _finish_surface(verts, faces, largest_only=config.largest_component_only)
    result.mesh, result.n_components = mesh, n_comp
    if len(mesh.faces) == 0:
        raise MeshingFailed("mesh is empty after clean-up")
    result.watertight = is_watertight(mesh)
    if not result.watertight:
        raise MeshingFailed(f"marching-cubes mesh is not watertight: {open_edge_count(mesh)} open edges")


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


def _mesh_adaptive(sdf: CountingSdf, cube: QueryCube, config: MeshingConfig, result: MeshResult) -> None:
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

GRID_MESHERS: dict[str, GridMesher] = {"hull": _mesh_hull, "mcubes": _mesh_mcubes, "adaptive": _mesh_adaptive}
