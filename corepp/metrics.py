"""Shape and volume metrics: Chamfer distance, precision/recall/F-score, mesh volume, RMSE, shape factors.

Units are part of every name: points are in metres (``points_m``), distances are reported in millimetres
(``_mm``), volumes in millilitres (``_ml``; 1 m³ = 1e6 ml).

Chamfer distance — which variant we report
------------------------------------------
The paper (its Eq. for d_CD) writes the *sum* of the two mean squared nearest-neighbour distances; the
published reference implementation instead reports the *average* of the two mean **unsquared** Euclidean
nearest-neighbour distances, in mm. Our tables use the reference variant (``variant="reference"``) so that
numbers are comparable with the published ones:

    d_CD = ½ · ( mean_{p ∈ P} min_{g ∈ G} ‖p − g‖  +  mean_{g ∈ G} min_{p ∈ P} ‖g − p‖ )   [mm]

``variant="squared"`` gives the paper's equation literally:

    d_CD² = mean_{p ∈ P} min_{g ∈ G} ‖p − g‖²  +  mean_{g ∈ G} min_{p ∈ P} ‖g − p‖²       [mm²]

Precision/recall follow Tatarchenko et al. (the F-score the paper cites): precision = % of predicted points
whose nearest GT point is *strictly* closer than the threshold, recall = % of GT points whose nearest
predicted point is strictly closer than the threshold, F = harmonic mean. The predicted mesh is sampled with
1,000,000 area-uniform surface points (deterministic seed), the GT is its 20,000-point cloud, as in the
reference evaluation. All nearest-neighbour searches are exact (``scipy.spatial.cKDTree``, all cores).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Literal

import numpy as np
import trimesh
from numpy.typing import ArrayLike
from scipy.spatial import ConvexHull, QhullError, cKDTree

from corepp.arrays import Float64Array, FloatArray, Int64Array, IntArray
from corepp.errors import CoreppError

__all__ = [
    "MeshLike",
    "SurfaceMetrics",
    "as_vertices_faces",
    "sample_surface_points_m",
    "nearest_distances_m",
    "chamfer_distance_mm",
    "precision_recall_fscore",
    "surface_metrics",
    "open_edge_count",
    "is_watertight",
    "mesh_volume_ml",
    "mesh_area_m2",
    "convex_hull_volume_ml",
    "rmse",
    "relative_error_pct",
    "elongation_factor",
    "concavity_factor_mm",
    "sphericity",
    "convexity",
    "principal_axes_m",
]

M3_TO_ML = 1e6  # 1 m³ = 1,000 l = 1,000,000 ml
M_TO_MM = 1e3

#: A triangle mesh: a trimesh object or a ``(vertices Nx3 float, faces Mx3 int)`` pair of arrays (metres).
MeshLike = trimesh.Trimesh | tuple[FloatArray, IntArray]


# ----------------------------------------------------------------------------------------------------------
# Input handling
# ----------------------------------------------------------------------------------------------------------


def as_vertices_faces(mesh: MeshLike) -> tuple[Float64Array, Int64Array]:
    """Return ``(vertices float64 Nx3, faces int64 Mx3)`` of a mesh given as trimesh or as an array pair.

    Raises:
        CoreppError: when the input is not a triangle mesh, is empty, has non-finite vertices or face
            indices out of range.
    """
    vertices: FloatArray
    faces: IntArray
    if isinstance(mesh, trimesh.Trimesh):
        vertices, faces = mesh.vertices, mesh.faces
    elif isinstance(mesh, (tuple, list)) and len(mesh) == 2:
        vertices, faces = mesh
    else:
        raise CoreppError(f"expected a trimesh.Trimesh or a (vertices, faces) pair, got {type(mesh).__name__}")
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)
    if v.ndim != 2 or v.shape[1] != 3 or len(v) == 0:
        raise CoreppError(f"mesh vertices must be a non-empty Nx3 array, got shape {v.shape}")
    if f.ndim != 2 or f.shape[1] != 3 or len(f) == 0:
        raise CoreppError(f"mesh faces must be a non-empty Mx3 array of triangles, got shape {f.shape}")
    if not np.issubdtype(f.dtype, np.integer):
        raise CoreppError(f"mesh faces must be integer indices, got dtype {f.dtype}")
    f = f.astype(np.int64)
    if not np.isfinite(v).all():
        raise CoreppError("mesh has non-finite vertex coordinates")
    if f.min() < 0 or f.max() >= len(v):
        raise CoreppError(f"mesh face indices out of range [0, {len(v)})")
    return v, f


def _as_points(points_m: FloatArray, what: str) -> Float64Array:
    p = np.asarray(points_m, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise CoreppError(f"{what} must be an Nx3 array of points, got shape {p.shape}")
    if len(p) == 0:
        raise CoreppError(f"{what} is empty")
    if not np.isfinite(p).all():
        raise CoreppError(f"{what} has non-finite coordinates")
    return p


def _is_mesh(obj: object) -> bool:
    return isinstance(obj, trimesh.Trimesh) or (isinstance(obj, (tuple, list)) and len(obj) == 2)


def _triangles(mesh: MeshLike) -> Float64Array:
    v, f = as_vertices_faces(mesh)
    return v[f]  # M x 3 x 3


# ----------------------------------------------------------------------------------------------------------
# Surface sampling and nearest-neighbour distances
# ----------------------------------------------------------------------------------------------------------


def sample_surface_points_m(mesh: MeshLike, n_points: int, *, seed: int = 0) -> Float64Array:
    """Sample ``n_points`` points (``(n_points, 3)``, the mesh's unit) uniformly by area on a triangle mesh (same
    seed -> same points).

    Faces are drawn with probability proportional to their area, points inside a face with the
    square-root barycentric rule, which is exactly uniform on each triangle. Points come grouped by face
    (shuffle them if the order matters).

    Raises:
        CoreppError: when the mesh has zero surface area or ``n_points`` < 1.
    """
    if n_points < 1:
        raise CoreppError(f"n_points must be >= 1, got {n_points}")
    tri = _triangles(mesh)
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    total = float(area.sum())
    if not total > 0:
        raise CoreppError("cannot sample a mesh with zero surface area")
    rng = np.random.default_rng(seed)
    # How many points each face gets (multinomial by area), then the points face by face: the same
    # distribution as drawing a face per point, but cache-friendly (≈3x faster for 1M points).
    counts = rng.multinomial(n_points, area / total)
    t = np.repeat(tri, counts, axis=0)  # n_points x 3 x 3
    r1 = np.sqrt(rng.random(n_points))[:, None]
    r2 = rng.random(n_points)[:, None]
    return t[:, 0] * (1.0 - r1) + t[:, 1] * (r1 * (1.0 - r2)) + t[:, 2] * (r1 * r2)


def nearest_distances_m(pred_points_m: FloatArray, gt_points_m: FloatArray) -> tuple[Float64Array, Float64Array]:
    """Exact nearest-neighbour distances in both directions between ``(N, 3)`` and ``(M, 3)`` points, in metres.

    Each set is queried against a KD-tree of the *other* set (the large predicted set against the small GT
    tree, and the GT against the predicted tree), using all cores.

    Returns:
        ``(pred_to_gt_m (N,), gt_to_pred_m (M,))``: for every predicted point its distance to the closest GT point,
        and for every GT point its distance to the closest predicted point.
    """
    pred = _as_points(pred_points_m, "predicted points")
    gt = _as_points(gt_points_m, "ground-truth points")
    # Unbalanced trees (sliding-midpoint splits) build twice as fast on 1M surface samples; the distances
    # are the same, exact nearest neighbours either way.
    pred_to_gt, _ = cKDTree(gt, balanced_tree=False).query(pred, k=1, workers=-1)
    gt_to_pred, _ = cKDTree(pred, balanced_tree=False).query(gt, k=1, workers=-1)
    return np.asarray(pred_to_gt), np.asarray(gt_to_pred)


def _chamfer_from_distances(
    pred_to_gt_m: Float64Array, gt_to_pred_m: Float64Array, variant: Literal["reference", "squared"]
) -> float:
    if variant == "reference":
        return float(0.5 * (pred_to_gt_m.mean() + gt_to_pred_m.mean()) * M_TO_MM)
    if variant == "squared":
        return float(((pred_to_gt_m * M_TO_MM) ** 2).mean() + ((gt_to_pred_m * M_TO_MM) ** 2).mean())
    raise CoreppError(f"unknown Chamfer variant {variant!r}: use 'reference' or 'squared'")


def _prf_from_distances(
    pred_to_gt_m: Float64Array, gt_to_pred_m: Float64Array, threshold_mm: float
) -> tuple[float, float, float]:
    if not threshold_mm > 0:
        raise CoreppError(f"threshold_mm must be > 0, got {threshold_mm}")
    t = threshold_mm / M_TO_MM
    precision = 100.0 * float(np.mean(pred_to_gt_m < t))
    recall = 100.0 * float(np.mean(gt_to_pred_m < t))
    fscore = 0.0 if precision + recall == 0 else 2.0 * precision * recall / (precision + recall)
    return precision, recall, fscore


def chamfer_distance_mm(
    pred_points_m: FloatArray,
    gt_points_m: FloatArray,
    *,
    variant: Literal["reference", "squared"] = "reference",
) -> float:
    """Chamfer distance between two point clouds given in metres.

    Args:
        pred_points_m: Nx3 predicted points (metres).
        gt_points_m: Mx3 ground-truth points (metres).
        variant: ``"reference"`` (default): the mean unsquared nearest-neighbour distance of each direction,
            the two means averaged, in **mm** — what the reference implementation reports and what our
            tables show. ``"squared"``: the paper's equation, the *sum* of the two mean squared
            nearest-neighbour distances, in **mm²**.

    Returns:
        The Chamfer distance (mm for ``"reference"``, mm² for ``"squared"``).
    """
    d_pred, d_gt = nearest_distances_m(pred_points_m, gt_points_m)
    return _chamfer_from_distances(d_pred, d_gt, variant)


def precision_recall_fscore(
    pred_points_m: FloatArray, gt_points_m: FloatArray, *, threshold_mm: float = 5.0
) -> tuple[float, float, float]:
    """Precision, recall and F-score of ``(N, 3)`` predicted against ``(M, 3)`` GT points (metres) at a distance
    threshold, each in percent (0–100).

    precision = % of predicted points with a GT point strictly closer than ``threshold_mm``;
    recall = % of GT points with a predicted point strictly closer than ``threshold_mm``;
    F = 2PR / (P + R) (0 when both are 0).
    """
    d_pred, d_gt = nearest_distances_m(pred_points_m, gt_points_m)
    return _prf_from_distances(d_pred, d_gt, threshold_mm)


@dataclass(frozen=True)
class SurfaceMetrics:
    """Surface accuracy of one completion against its ground truth.

    Attributes:
        chamfer_mm: Chamfer distance, reference variant (average of the two mean unsquared NN distances).
        precision: % of predicted surface points within the threshold of the GT.
        recall: % of GT points within the threshold of the predicted surface.
        fscore: Harmonic mean of precision and recall (%).
        threshold_mm: The threshold used for precision/recall.
    """

    chamfer_mm: float
    precision: float
    recall: float
    fscore: float
    threshold_mm: float = 5.0

    def to_dict(self) -> dict[str, float]:
        """The metrics as a flat dict (handy for a results-table row)."""
        return asdict(self)


def surface_metrics(
    pred_mesh_or_points: MeshLike | FloatArray,
    gt_points_m: FloatArray,
    *,
    n_pred_points: int = 1_000_000,
    threshold_mm: float = 5.0,
    seed: int = 0,
) -> SurfaceMetrics:
    """Chamfer distance and precision/recall/F-score of a predicted surface against ``(M, 3)`` GT points (metres).

    A mesh prediction is sampled with ``n_pred_points`` area-uniform points (deterministic ``seed``), as the
    reference evaluation does (1M predicted points against the 20k GT points); an Nx3 array is used as is.
    Both metrics share one pair of nearest-neighbour searches (≈1–2 s for 1M vs 20k points on 2 cores).
    """
    if isinstance(pred_mesh_or_points, np.ndarray):
        pred = pred_mesh_or_points
    elif _is_mesh(pred_mesh_or_points):
        pred = sample_surface_points_m(pred_mesh_or_points, n_pred_points, seed=seed)
    else:
        raise CoreppError(
            f"prediction must be a mesh or an Nx3 array of points, got {type(pred_mesh_or_points).__name__}"
        )
    d_pred, d_gt = nearest_distances_m(pred, gt_points_m)
    precision, recall, fscore = _prf_from_distances(d_pred, d_gt, threshold_mm)
    return SurfaceMetrics(
        chamfer_mm=_chamfer_from_distances(d_pred, d_gt, "reference"),
        precision=precision,
        recall=recall,
        fscore=fscore,
        threshold_mm=float(threshold_mm),
    )


# ----------------------------------------------------------------------------------------------------------
# Watertightness, volume, area
# ----------------------------------------------------------------------------------------------------------


def _edge_stats(faces: Int64Array) -> tuple[int, int, int]:
    """(open edges, non-manifold edges, edges whose two faces disagree on the winding)."""
    n = int(faces.max()) + 1
    a = np.concatenate([faces[:, 0], faces[:, 1], faces[:, 2]])
    b = np.concatenate([faces[:, 1], faces[:, 2], faces[:, 0]])
    # One int64 key per edge (sorting 1-D keys is far faster than np.unique(axis=0) on rows).
    undirected = np.sort(np.minimum(a, b) * n + np.maximum(a, b))
    _, counts = _run_lengths(undirected)
    open_edges = int(np.sum(counts == 1))
    non_manifold = int(np.sum(counts > 2))
    # A consistently wound closed surface uses every directed edge exactly once.
    _, dcounts = _run_lengths(np.sort(a * n + b))
    flipped = int(np.sum(dcounts > 1))
    return open_edges, non_manifold, flipped


def _run_lengths(sorted_keys: Int64Array) -> tuple[Int64Array, Int64Array]:
    """Unique values and their counts of a sorted 1-D array."""
    starts = np.flatnonzero(np.r_[True, sorted_keys[1:] != sorted_keys[:-1]])
    counts = np.diff(np.r_[starts, len(sorted_keys)])
    return sorted_keys[starts], counts


def open_edge_count(mesh: MeshLike) -> int:
    """Number of edges used by exactly one triangle (0 for a closed surface)."""
    _, f = as_vertices_faces(mesh)
    return _edge_stats(f)[0]


def is_watertight(mesh: MeshLike) -> bool:
    """True when every edge is shared by exactly two triangles (closed, edge-manifold surface).

    Vertices must be merged for this to hold (a mesh whose triangles each own their vertices is "open").
    """
    try:
        _, f = as_vertices_faces(mesh)
    except CoreppError:
        return False
    open_edges, non_manifold, _ = _edge_stats(f)
    return open_edges == 0 and non_manifold == 0


def _signed_volume_m3(v: Float64Array, f: Int64Array) -> float:
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    # Centre first: the sum is translation-invariant for a closed surface, and centring keeps it accurate.
    centre = v.mean(axis=0)
    a, b, c = a - centre, b - centre, c - centre
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


def mesh_volume_ml(mesh: MeshLike, *, require_watertight: bool = True) -> float:
    """Enclosed volume of a triangle mesh in millilitres, by signed tetrahedra: Σ v1·(v2×v3)/6.

    The sign of the sum only says whether the faces point outwards or inwards, so the absolute value is
    returned. The formula is only meaningful for a closed, consistently wound surface, hence the check.

    Args:
        mesh: A trimesh or a ``(vertices, faces)`` pair, in metres.
        require_watertight: Raise instead of returning a meaningless number when the surface is open,
            non-manifold or inconsistently wound.

    Raises:
        CoreppError: ``"mesh is not watertight: N open edges"`` (and similar) when ``require_watertight``.
    """
    v, f = as_vertices_faces(mesh)
    if require_watertight:
        open_edges, non_manifold, flipped = _edge_stats(f)
        if open_edges:
            raise CoreppError(f"mesh is not watertight: {open_edges} open edges")
        if non_manifold:
            raise CoreppError(f"mesh is not watertight: {non_manifold} edges shared by more than two faces")
        if flipped:
            raise CoreppError(f"mesh is not consistently wound: {flipped} edges traversed twice the same way")
    return abs(_signed_volume_m3(v, f)) * M3_TO_ML


def mesh_area_m2(mesh: MeshLike) -> float:
    """Total surface area of a triangle mesh in m²."""
    tri = _triangles(mesh)
    return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())


def _hull(points_m: Float64Array) -> ConvexHull:
    try:
        return ConvexHull(points_m)
    except (QhullError, ValueError) as err:
        raise CoreppError(f"convex hull failed (degenerate or too few points: {len(points_m)})") from err


def convex_hull_volume_ml(mesh_or_points: MeshLike | FloatArray) -> float:
    """Volume of the convex hull of a mesh's vertices (or of an ``(N, 3)`` point cloud, metres), in ml."""
    pts = mesh_or_points if isinstance(mesh_or_points, np.ndarray) else as_vertices_faces(mesh_or_points)[0]
    return float(_hull(_as_points(pts, "points")).volume) * M3_TO_ML


# ----------------------------------------------------------------------------------------------------------
# Volume errors
# ----------------------------------------------------------------------------------------------------------


def _paired(pred: ArrayLike, true: ArrayLike) -> tuple[Float64Array, Float64Array]:
    p = np.asarray(pred, dtype=np.float64).reshape(-1)
    t = np.asarray(true, dtype=np.float64).reshape(-1)
    if p.shape != t.shape:
        raise CoreppError(f"{p.size} predictions but {t.size} true values")
    if p.size == 0:
        raise CoreppError("no values to compare")
    if not (np.isfinite(p).all() and np.isfinite(t).all()):
        raise CoreppError("predictions or true values contain NaN/inf: drop failed completions first")
    return p, t


def rmse(pred: ArrayLike, true: ArrayLike) -> float:
    """Root mean squared error √(mean((pred − true)²)), in the inputs' unit (ml for volumes)."""
    p, t = _paired(pred, true)
    return float(np.sqrt(np.mean((p - t) ** 2)))


def relative_error_pct(pred: ArrayLike, true: ArrayLike) -> Float64Array | float:
    """Signed relative error 100·(pred − true)/true, element-wise, in percent (negative = underestimate).

    Returns a float for scalar inputs, an array otherwise.
    """
    scalar = np.ndim(pred) == 0 and np.ndim(true) == 0
    p, t = _paired(pred, true)
    if np.any(t == 0):
        raise CoreppError("relative error is undefined for a true value of 0")
    err = 100.0 * (p - t) / t
    return float(err[0]) if scalar else err


# ----------------------------------------------------------------------------------------------------------
# Shape descriptors
# ----------------------------------------------------------------------------------------------------------


def _points_of(mesh_or_points: MeshLike | FloatArray) -> Float64Array:
    if isinstance(mesh_or_points, np.ndarray):
        return _as_points(mesh_or_points, "points")
    return as_vertices_faces(mesh_or_points)[0]


def elongation_factor(gt_mesh: MeshLike | FloatArray) -> float:
    """Longest / shortest side of the axis-aligned bounding box of the GT mesh (or cloud), ≥ 1.

    The paper's definition; GT meshes are stored in a canonical frame, so the axis-aligned box is what the
    paper measured (see :func:`principal_axes_m` for a rotation-invariant alternative).
    """
    pts = _points_of(gt_mesh)
    sides = pts.max(axis=0) - pts.min(axis=0)
    if not sides.min() > 0:
        raise CoreppError(f"degenerate bounding box (sides {sides.tolist()} m): elongation undefined")
    return float(sides.max() / sides.min())


def concavity_factor_mm(gt_mesh: MeshLike, *, n_points: int = 100_000, seed: int = 0) -> float:
    """Chamfer distance (reference variant, mm) between the GT mesh and its convex hull.

    0 for a convex shape; grows with the depth and extent of the concavities. Both surfaces are sampled with
    ``n_points`` area-uniform points (deterministic ``seed``).
    """
    v, f = as_vertices_faces(gt_mesh)
    hull = _hull(v)
    hull_mesh = (hull.points, hull.simplices)
    a = sample_surface_points_m((v, f), n_points, seed=seed)
    b = sample_surface_points_m(hull_mesh, n_points, seed=seed + 1)
    return chamfer_distance_mm(a, b, variant="reference")


def sphericity(mesh: MeshLike) -> float:
    """Wadell sphericity π^⅓·(6V)^⅔ / A: 1 for a sphere, smaller for anything else (watertight mesh)."""
    volume_m3 = mesh_volume_ml(mesh) / M3_TO_ML
    area_m2 = mesh_area_m2(mesh)
    if not area_m2 > 0:
        raise CoreppError("mesh has zero surface area")
    return float(np.pi ** (1.0 / 3.0) * (6.0 * volume_m3) ** (2.0 / 3.0) / area_m2)


def convexity(mesh: MeshLike) -> float:
    """Volume / convex-hull volume: 1 for a convex shape, smaller for concave ones (watertight mesh)."""
    hull_ml = convex_hull_volume_ml(mesh)
    if not hull_ml > 0:
        raise CoreppError("convex hull has zero volume")
    return float(mesh_volume_ml(mesh) / hull_ml)


def principal_axes_m(mesh_or_points: MeshLike | FloatArray) -> Float64Array:
    """Extents (max − min, metres; shape ``(3,)``) of a shape along its principal axes, sorted descending.

    The axes are the eigenvectors of the second-moment matrix of the *surface* (area-weighted, computed in
    closed form per triangle, so vertex density does not bias it); for a point cloud, of the points. The
    extents are measured on the vertices / points along those axes, so for an axis-aligned box they are
    exactly its sides.
    """
    if isinstance(mesh_or_points, np.ndarray):
        pts = _as_points(mesh_or_points, "points")
        centred = pts - pts.mean(axis=0)
        cov = centred.T @ centred / len(pts)
    else:
        v, f = as_vertices_faces(mesh_or_points)
        pts = v
        tri = v[f]
        area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
        total = area.sum()
        if not total > 0:
            raise CoreppError("mesh has zero surface area")
        mean = (area[:, None] * tri.mean(axis=1)).sum(axis=0) / total
        t = tri - mean
        s = t.sum(axis=1)  # M x 3
        # E[x xᵀ] on a uniform triangle = (Σ vᵢvᵢᵀ + s sᵀ) / 12 with s = Σ vᵢ (about the centroid `mean`).
        second = np.einsum("mki,mkj->mij", t, t) + np.einsum("mi,mj->mij", s, s)
        cov = np.einsum("m,mij->ij", area, second) / (12.0 * total)
    _, vecs = np.linalg.eigh(cov)
    proj = (pts - pts.mean(axis=0)) @ vecs
    extents = proj.max(axis=0) - proj.min(axis=0)
    return np.sort(extents)[::-1]
