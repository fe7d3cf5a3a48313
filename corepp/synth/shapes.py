"""Irregular, watertight potato tuber meshes drawn from per-cultivar shape statistics.

A tuber is the zero level set of an implicit function: a super-ellipsoid with the cultivar's axes whose
radius is modulated by low-order smooth noise over directions (asymmetry), a softly flattened resting side,
small Gaussian eye dents and, now and then, knobs or a pinched (bilobed) waist. It is meshed at about 1 mm
with marching cubes, centred at its centre of mass and turned into its principal frame (x longest, z
shortest), then scaled along those axes to the sampled principal extents, so the axis statistics follow the
target distribution exactly while the irregularity only changes volume, sphericity and convexity.

The sizes come from a Gaussian copula: each axis' marginal is the real data's quantile function
(5/25/50/75/95 %, log-linearly interpolated, which keeps the real skew), and the axes are correlated
so that volume and aspect ratio spread like the real ones. The parameters below were calibrated against
``/work/shared/spec/real-tuber-stats.md`` (see :mod:`corepp.synth.report`) and are frozen here.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.ndimage import map_coordinates
from scipy.special import erfinv, ndtr
from scipy.stats import qmc
from skimage.measure import marching_cubes

from corepp.arrays import Float64Array
from corepp.errors import CoreppError
from corepp.synth import real_stats

__all__ = [
    "CultivarShape", "CULTIVAR_SHAPES", "generate_tuber_mesh", "sample_extents_mm", "stratified_size_normals",
    "principal_frame", "mesh_defects", "season_sizes", "season_volume_ml",
]

_VOXEL_MM = 1.0
# Field values closer to the level than this (fraction of a voxel) are pushed off it before marching cubes.
# A grid corner exactly on the surface makes marching cubes emit zero-area triangles (several output vertices
# at that corner) which, once coincident vertices are merged, pinch the surface into edges shared by four
# faces and tiny separate bodies. Moving the surface by at most 2 % of a voxel (0.02 mm) is invisible.
_LEVEL_CLEARANCE = 0.02
# Faces below this area (1 um^2; a 1 mm marching-cubes face is ~0.5 mm^2) count as zero-area: they are what
# coincident marching-cubes vertices leave, and what rounding to the OBJ's 0.1 um turns into pinches.
_ZERO_AREA_M2 = 1e-12


@dataclass(frozen=True)
class CultivarShape:
    """Shape parameters of one cultivar (calibrated, frozen).

    Attributes:
        rho_major_middle, rho_major_minor, rho_middle_minor: Copula correlations between the axes' log sizes.
        exponent: Super-ellipsoid exponent (2 = ellipsoid; < 2 pointier ends, > 2 boxier).
        low_noise: Amplitude of the low-order radial modulation (fraction of the radius).
        flatten: How far the resting side is cut (fraction of the minor semi-axis).
        eyes: Range of the number of eye dents.
        eye_depth_mm: Depth of an eye dent.
        knob_prob: Probability of one to three knobs.
        pinch_prob: Probability of a pinched, bilobed (concave) tuber.
        bump_amp: Amplitude (fraction of the radius) of the mid-frequency bumps and hollows.
        exponent_size_slope: Change of ``exponent`` per standard deviation of size: larger tubers are fuller,
            which the real volume quantiles need (volume spreads more than the product of the axes).
        axis_scale: Multipliers on the (major, middle, minor) marginals, compensating the bias that sorting
            the middle and minor axis (which are nearly equal) puts into their quantiles.
        exponent_small_slope: The slope for smaller-than-median tubers (None = ``exponent_size_slope``).
        irregularity_sd: Standard deviation of a per-tuber log factor on ``low_noise`` and ``bump_amp``
            (0 = the same irregularity for all): smooth and lumpy tubers widen the sphericity tails.
        volume_tail_gamma: Compression of the volume above the real 75th percentile, in log volume (1 = none):
            a tuber whose volume exceeds the real q75 by a factor F is shrunk uniformly to F**gamma times it.
            The real upper tails are shorter than a copula with the quartiles' correlations gives (Kitahime:
            q75 213 ml, q95 246 ml, although its q75 -> q95 axes grow by 9-13 % each).
    """

    rho_major_middle: float
    rho_major_minor: float
    rho_middle_minor: float
    exponent: float
    low_noise: float
    flatten: float
    eyes: tuple[int, int]
    eye_depth_mm: float
    knob_prob: float
    pinch_prob: float
    bump_amp: float
    exponent_size_slope: float = 0.0
    axis_scale: tuple[float, float, float] = (1.0, 1.0, 1.0)
    exponent_small_slope: float | None = None
    irregularity_sd: float = 0.0
    volume_tail_gamma: float = 1.0


CULTIVAR_SHAPES: dict[str, CultivarShape] = {
    # Calibrated on the 5/25/50/75/95 % quantiles (``corepp synth --report -``). Fullness no longer grows
    # below the median: the slimmer small tubers it gave put the volume q5 at 50 ml against the real 60.
    "Sayaka": CultivarShape(0.90, 0.85, 0.95, 2.00, 0.06, 0.20, (8, 16), 3.0, 0.12, 0.04, 0.06, 0.05,
                            (1.0, 1.0, 1.0), 0.0, irregularity_sd=0.25, volume_tail_gamma=0.85),
    "Kitahime": CultivarShape(0.93, 0.93, 0.95, 1.65, 0.05, 0.18, (8, 14), 3.0, 0.06, 0.02, 0.07, 0.5,
                              (1.0, 1.0, 1.0), -0.35, volume_tail_gamma=0.5),
    # Corolle's real volumes have a long lower tail (q25 65 ml against a 103 ml median): small Corolle
    # tubers are slimmer-ended than large ones, hence the steeper slope below the median (no steeper, or
    # the q5 falls to 43 ml against the real 52).
    "Corolle": CultivarShape(0.85, 0.85, 0.95, 1.95, 0.09, 0.18, (10, 18), 3.0, 0.10, 0.05, 0.075, 0.03,
                             (1.0, 1.02, 0.98), 0.15, volume_tail_gamma=0.72),
}


def _check_cultivar(cultivar: str) -> CultivarShape:
    if cultivar not in CULTIVAR_SHAPES:
        raise CoreppError(f"unknown cultivar {cultivar!r}; known: {sorted(CULTIVAR_SHAPES)}")
    return CULTIVAR_SHAPES[cultivar]


def _quantile_function(levels: Float64Array, values: Float64Array, u: Float64Array) -> Float64Array:
    """Inverse CDF through the given quantiles, linear in (normal score, log value), extrapolated gently."""
    z_levels = np.sqrt(2.0) * erfinv(2.0 * levels - 1.0)
    z = np.sqrt(2.0) * erfinv(np.clip(2.0 * u - 1.0, -0.999, 0.999))
    log_v = np.log(values)
    out = np.interp(z, z_levels, log_v)
    lo_slope = (log_v[1] - log_v[0]) / (z_levels[1] - z_levels[0])
    hi_slope = (log_v[-1] - log_v[-2]) / (z_levels[-1] - z_levels[-2])
    out = np.where(z < z_levels[0], log_v[0] + 0.6 * lo_slope * (z - z_levels[0]), out)
    out = np.where(z > z_levels[-1], log_v[-1] + 0.6 * hi_slope * (z - z_levels[-1]), out)
    return np.exp(out)


def stratified_size_normals(
    n: int, rng: np.random.Generator, quantiles: tuple[float, float] = (0.0, 1.0)
) -> Float64Array:
    """``n`` x 3 standard-normal size scores from a Latin hypercube: every marginal is stratified, so the
    size quantiles of a modest sample (a dataset's tubers of one cultivar, a calibration sample) sit close
    to the target ones instead of wandering by +-10 % as independent draws do at n = 60.

    ``quantiles`` narrows every marginal to that band of the standard normal (the hypercube's strata are
    spread over it), so (0.85, 1) gives only the large tubers; the default is the whole distribution."""
    lo, hi = quantiles
    u = lo + (hi - lo) * qmc.LatinHypercube(d=3, seed=rng).random(n)
    return np.sqrt(2.0) * erfinv(np.clip(2.0 * u - 1.0, -0.9999, 0.9999))


def sample_extents_mm(
    cultivar: str, rng: np.random.Generator, *, size_normal: Float64Array | None = None
) -> tuple[Float64Array, float]:
    """Principal extents (major, middle, minor) in mm of one tuber of ``cultivar``, sorted descending, and
    its size score (mean normal score of the axes, about N(0, 1)).

    ``size_normal`` (3 independent standard-normal scores, e.g. from :func:`stratified_size_normals`)
    replaces the random draw."""
    shape = _check_cultivar(cultivar)
    corr = np.array(
        [
            [1.0, shape.rho_major_middle, shape.rho_major_minor],
            [shape.rho_major_middle, 1.0, shape.rho_middle_minor],
            [shape.rho_major_minor, shape.rho_middle_minor, 1.0],
        ]
    )
    e = rng.standard_normal(3) if size_normal is None else np.asarray(size_normal, dtype=float)
    z = np.linalg.cholesky(corr) @ e
    u = ndtr(z)
    stats = real_stats.REAL_STATS[cultivar]
    levels = np.asarray(real_stats.QUANTILE_LEVELS)
    out = np.array(
        [
            _quantile_function(levels, np.asarray(stats[name]) * 10.0, np.array([u[i]]))[0] * shape.axis_scale[i]
            for i, name in enumerate(("major_cm", "middle_cm", "minor_cm"))
        ]
    )
    out = np.sort(out)[::-1]
    out[1] = min(out[1], out[0] * 0.97)  # never a body of revolution about the major axis
    return out, float(np.mean(z))


def _random_directions(rng: np.random.Generator, n: int) -> Float64Array:
    v = rng.standard_normal((n, 3))
    return v / np.linalg.norm(v, axis=1, keepdims=True)


_TABLE_THETA = 121  # polar samples (0..pi) of the radial table; the pole axis is y (away from the tuber's ends)
_TABLE_PHI = 240  # azimuth samples (0..2pi), wrapping


def _table_directions() -> tuple[Float64Array, Float64Array, Float64Array]:
    theta = np.linspace(0.0, np.pi, _TABLE_THETA)
    phi = np.linspace(0.0, 2 * np.pi, _TABLE_PHI, endpoint=False)
    t, f = np.meshgrid(theta, phi, indexing="ij")
    # Pole along +y: y = cos(theta); x, z on the equator circle.
    return np.sin(t) * np.cos(f), np.cos(t), np.sin(t) * np.sin(f)


def _bumps(dx: Float64Array, dy: Float64Array, dz: Float64Array, centres: Float64Array, amps: Float64Array,
           widths: Float64Array) -> Float64Array:
    """Sum of Gaussian bumps in angle: amp * exp(-(1 - cos angle) / width^2)."""
    out = np.zeros_like(dx)
    for centre, amp, width in zip(centres, amps, widths):
        cos = dx * centre[0] + dy * centre[1] + dz * centre[2]
        out += amp * np.exp(-(1.0 - cos) / (width * width))
    return out


def _radius_table(
    shape: CultivarShape, semi_mm: Float64Array, size_score: float, rng: np.random.Generator
) -> tuple[Float64Array, Float64Array]:
    """Surface radius (mm) as a function of direction on a (theta, phi) table, and the eye directions.

    The tuber is star-shaped about its centre: along each direction d the surface lies at
    ``R(d) = m(d) / q(d)`` with ``q`` the super-ellipsoid's homogeneous norm and ``m`` the modulation
    (low-order asymmetry, mid-frequency bumps, knobs, pinch, eye dents), then softly cut by the resting plane.
    """
    a, b, c = semi_mm
    dx, dy, dz = _table_directions()
    slope = shape.exponent_size_slope
    if size_score < 0 and shape.exponent_small_slope is not None:
        slope = shape.exponent_small_slope
    p = float(np.clip(shape.exponent + slope * size_score, 1.5, 2.6))
    q = (np.abs(dx / a) ** p + np.abs(dy / b) ** p + np.abs(dz / c) ** p) ** (1.0 / p)
    coef2 = rng.normal(0.0, 1.0, 6)
    coef3 = rng.normal(0.0, 1.0, 4)
    low = (
        coef2[0] * dx * dy + coef2[1] * dy * dz + coef2[2] * dx * dz
        + coef2[3] * (dx * dx - dy * dy) + coef2[4] * (2 * dz * dz - dx * dx - dy * dy) / 2 + coef2[5] * dx
        + coef3[0] * dx * dx * dx + coef3[1] * dx * dy * dy + coef3[2] * dx * dz * dz + coef3[3] * dy * dy * dy
    )
    irregular = float(np.exp(shape.irregularity_sd * rng.standard_normal())) if shape.irregularity_sd > 0 else 1.0
    m = 1.0 + irregular * shape.low_noise * low / 2.0
    n_bumps = 40
    m = m + _bumps(
        dx, dy, dz, _random_directions(rng, n_bumps),
        rng.normal(0.0, irregular * shape.bump_amp, n_bumps), rng.uniform(0.18, 0.35, n_bumps),
    )
    if rng.random() < shape.pinch_prob:
        depth = rng.uniform(0.08, 0.18)
        centre = rng.uniform(-0.25, 0.25)
        m = m * (1.0 - depth * np.exp(-((dx - centre) ** 2) / 0.04))
    n_knobs = int(rng.integers(1, 4)) if rng.random() < shape.knob_prob else 0
    if n_knobs:
        m = m + _bumps(
            dx, dy, dz, _random_directions(rng, n_knobs),
            rng.uniform(0.06, 0.18, n_knobs), rng.uniform(0.12, 0.25, n_knobs),
        )
    radius = m / q
    n_eyes = int(rng.integers(shape.eyes[0], shape.eyes[1] + 1))
    eyes = _random_directions(rng, n_eyes)
    radius = radius - _bumps(
        dx, dy, dz, eyes,
        shape.eye_depth_mm * rng.uniform(0.6, 1.4, n_eyes),
        rng.uniform(2.0, 3.5, n_eyes) / float(np.mean(semi_mm)),
    )
    # Flattened resting side (-z): soft minimum with the distance to the plane z = -(1 - flatten) c.
    with np.errstate(divide="ignore"):
        r_plane = np.where(dz < -1e-6, (1.0 - shape.flatten) * c / np.maximum(-dz, 1e-6), np.inf)
    k = 0.08 * c
    diff = np.clip(r_plane - radius, -10 * k, 10 * k)
    soft = radius - k * np.log1p(np.exp(-diff / k)) + k * np.log1p(np.exp(-10.0))
    radius = np.where(np.isfinite(r_plane), np.minimum(soft, radius), radius)
    return radius, eyes


def _implicit(
    shape: CultivarShape, semi_mm: Float64Array, size_score: float, rng: np.random.Generator, voxel_mm: float
) -> tuple[Float64Array, Float64Array, Float64Array]:
    """The field |p| - R(p/|p|) on a 1 mm grid (negative inside), its grid origin (mm) and eye points (mm)."""
    table, eyes = _radius_table(shape, semi_mm, size_score, rng)
    dirs = np.stack(_table_directions(), axis=-1)
    half = (np.abs(dirs) * table[..., None]).reshape(-1, 3).max(axis=0) + 3.0 * voxel_mm
    axes = [np.arange(-h, h + voxel_mm, voxel_mm) for h in half]
    x, y, z = np.meshgrid(*axes, indexing="ij", sparse=True)
    r = np.sqrt(x * x + y * y + z * z) + 1e-9
    theta = np.arccos(np.clip(y / r, -1.0, 1.0)) * ((_TABLE_THETA - 1) / np.pi)
    phi = np.mod(np.arctan2(z, x), 2 * np.pi) * (_TABLE_PHI / (2 * np.pi))
    # Wrap phi by appending the first column.
    padded = np.concatenate([table, table[:, :1]], axis=1)
    coords = np.stack(np.broadcast_arrays(theta, phi)).reshape(2, -1)
    surface = map_coordinates(padded, coords, order=1, mode="nearest").reshape(r.shape if r.ndim == 3 else theta.shape)
    field = np.broadcast_to(r, surface.shape) - surface
    origin = np.array([ax[0] for ax in axes])
    # Eye points: along each eye direction at the table radius.
    et = np.arccos(np.clip(eyes[:, 1], -1, 1)) * ((_TABLE_THETA - 1) / np.pi)
    ep = np.mod(np.arctan2(eyes[:, 2], eyes[:, 0]), 2 * np.pi) * (_TABLE_PHI / (2 * np.pi))
    er = map_coordinates(padded, np.stack([et, ep]), order=1, mode="nearest")
    return field, origin, eyes * er[:, None]


def principal_frame(mesh: trimesh.Trimesh) -> Float64Array:
    """4x4 transform putting ``mesh`` at its centre of mass with principal axes x (longest), y, z (shortest).

    Axis signs are fixed so the transform is a proper rotation and deterministic: x points to the side with the
    larger third moment, and z to the rounder side (the flatter side lies at -z).
    """
    centre = mesh.center_mass
    inertia = mesh.moment_inertia
    _, evecs = np.linalg.eigh(inertia)  # ascending: smallest moment = longest axis first
    rot = evecs.T.copy()
    pts = (mesh.vertices - centre) @ rot.T
    if np.sum(pts[:, 0] ** 3) < 0:
        rot[0] *= -1
        pts[:, 0] *= -1
    # Flatter side: more area close to the extreme plane.
    zmin, zmax = pts[:, 2].min(), pts[:, 2].max()
    near_lo = np.count_nonzero(pts[:, 2] < zmin + 2.5e-3 * (zmax - zmin) / 0.05)
    near_hi = np.count_nonzero(pts[:, 2] > zmax - 2.5e-3 * (zmax - zmin) / 0.05)
    if near_hi > near_lo:
        rot[2] *= -1
    rot[1] = np.cross(rot[2], rot[0])
    transform = np.eye(4)
    transform[:3, :3] = rot
    transform[:3, 3] = -rot @ centre
    return transform


def season_sizes(cultivar: str, season: str) -> bool:
    """Whether ``cultivar`` in ``season`` draws its volume from that season's own table
    (:data:`corepp.synth.real_stats.SEASON_2025_VOLUME_ML`) rather than from the 2023 statistics."""
    return season == "2025" and cultivar in real_stats.SEASON_2025_VOLUME_ML


def season_volume_ml(cultivar: str, size_normal: float) -> float:
    """The 2025 volume (ml) of ``cultivar`` at standard-normal score ``size_normal``: the 2025 table's quantile
    function (log-linear between the quantiles, gently extrapolated), capped at the season's largest tuber
    + :data:`corepp.synth.real_stats.MAX_VOLUME_MARGIN`."""
    levels = np.asarray(real_stats.QUANTILE_LEVELS)
    values = np.asarray(real_stats.SEASON_2025_VOLUME_ML[cultivar])
    volume = float(_quantile_function(levels, values, np.array([ndtr(size_normal)]))[0])
    cap = real_stats.SEASON_2025_MAX_VOLUME_ML[cultivar] * (1.0 + real_stats.MAX_VOLUME_MARGIN)
    return min(volume, cap * 0.999)


def generate_tuber_mesh(
    cultivar: str,
    rng: np.random.Generator,
    *,
    voxel_mm: float = _VOXEL_MM,
    size_normal: Float64Array | None = None,
    check: bool = True,
    season: str = "2023",
) -> trimesh.Trimesh:
    """One random tuber of ``cultivar``: watertight, metres, centred at its centroid, principal frame.

    ``mesh.metadata["eye_points_m"]`` holds the eye positions (on the surface, same frame), used to darken
    the skin around them when rendering.

    Args:
        cultivar: One of :data:`CULTIVAR_SHAPES` (Sayaka, Kitahime, Corolle).
        rng: The random generator; the same state gives the same mesh.
        voxel_mm: Marching-cubes cell size; 1 mm for ground truth, coarser is fine for background tubers.
        size_normal: Optional 3 standard-normal size scores (stratified sampling); None = drawn from ``rng``.
        check: Require one clean manifold body (:func:`mesh_defects`, retried with a wider level clearance,
            else :class:`CoreppError`). Ground truth needs it; a background tuber that is only ray cast does
            not, and skipping the check saves a tenth of a second per mesh.
        season: ``2023`` or ``2025``: where :func:`season_sizes` holds (2025 Kitahime), the shape is drawn as
            usual and then scaled uniformly to a volume from the 2025 table (:func:`season_volume_ml`, at
            the first size score, so stratified sizes stay stratified), instead of the 2023 volume tail.
    """
    shape = _check_cultivar(cultivar)
    extents_mm, size_score = sample_extents_mm(cultivar, rng, size_normal=size_normal)
    field, origin, eye_points = _implicit(shape, extents_mm / 2.0, size_score, rng, voxel_mm)
    # A wider clearance is the (deterministic, draw-free) fallback should a surface still come out unclean.
    for clearance_voxels in (_LEVEL_CLEARANCE, 2.5 * _LEVEL_CLEARANCE, 6 * _LEVEL_CLEARANCE):
        mesh = _surface(field, origin, voxel_mm, clearance_voxels * voxel_mm)
        defects = mesh_defects(mesh) if check else []
        if not defects:
            break
    else:
        raise CoreppError(f"generated {cultivar} tuber is not one clean manifold body: {'; '.join(defects)} "
                          "(internal error)")
    transform = principal_frame(mesh)
    mesh.apply_transform(transform)
    eye_points = (eye_points / 1000.0) @ transform[:3, :3].T + transform[:3, 3]
    # Scale along the principal axes to the sampled extents (keeps the axes principal).
    scale = (extents_mm / 1000.0) / mesh.extents
    mesh.vertices = mesh.vertices * scale
    eye_points = eye_points * scale
    shift = mesh.center_mass
    mesh.vertices = mesh.vertices - shift
    eye_points = eye_points - shift
    if season_sizes(cultivar, season):
        score = float(size_normal[0]) if size_normal is not None else float(rng.standard_normal())
        factor = (season_volume_ml(cultivar, score) / (float(mesh.volume) * 1e6)) ** (1.0 / 3.0)
        mesh.vertices = mesh.vertices * factor
        eye_points = eye_points * factor
    else:
        eye_points = _limit_volume(mesh, eye_points, cultivar, shape.volume_tail_gamma)
    idx = np.argmin(((mesh.vertices[None, :, :] - eye_points[:, None, :]) ** 2).sum(-1), axis=1)
    mesh.metadata["eye_points_m"] = mesh.vertices[idx].copy()
    mesh.metadata["cultivar"] = cultivar
    return mesh


def _surface(field: Float64Array, origin_mm: Float64Array, voxel_mm: float, clearance_mm: float) -> trimesh.Trimesh:
    """Marching cubes of the zero level of ``field`` (mm grid at ``origin_mm``), outward-facing, metres."""
    field = np.where(np.abs(field) < clearance_mm, np.where(field < 0, -clearance_mm, clearance_mm), field)
    verts, faces, _, _ = marching_cubes(field, level=0.0, spacing=(voxel_mm,) * 3)
    verts = (verts + origin_mm) / 1000.0
    # marching_cubes orients faces for increasing field = outward here; trimesh wants CCW from outside.
    mesh = trimesh.Trimesh(vertices=verts, faces=faces[:, ::-1], process=False)
    mesh.merge_vertices()
    if mesh.euler_number != 2:  # a stray sub-voxel island: keep the tuber itself
        mesh = max(mesh.split(only_watertight=False), key=lambda part: len(part.faces))
        mesh.remove_unreferenced_vertices()
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def _limit_volume(mesh: trimesh.Trimesh, eye_points_m: Float64Array, cultivar: str, gamma: float) -> Float64Array:
    """Compress the upper volume tail (``gamma``, see :class:`CultivarShape`) and cap the volume at the
    cultivar's real maximum + :data:`corepp.synth.real_stats.MAX_VOLUME_MARGIN`, shrinking ``mesh``
    uniformly in place (about its centre of mass at the origin); returns the eye points scaled alike.

    The size copula's upper tail is extrapolated beyond the real 95th percentile, and irregularity adds
    volume on top of the axes, so without a cap a few tubers per thousand exceed the largest real tuber
    (Sayaka 458 ml) by far; no real tuber does.
    """
    cap_ml = real_stats.MAX_VOLUME_ML[cultivar] * (1.0 + real_stats.MAX_VOLUME_MARGIN)
    knee_ml = float(real_stats.REAL_STATS[cultivar]["volume_ml"][real_stats.QUANTILE_LEVELS.index(0.75)])
    volume_ml = float(mesh.volume) * 1e6
    target_ml = volume_ml
    if volume_ml > knee_ml and gamma != 1.0:
        target_ml = knee_ml * (volume_ml / knee_ml) ** gamma
    target_ml = min(target_ml, cap_ml * 0.999)
    if target_ml >= volume_ml:
        return eye_points_m
    factor = (target_ml / volume_ml) ** (1.0 / 3.0)
    mesh.vertices = mesh.vertices * factor
    return eye_points_m * factor


def mesh_defects(mesh: trimesh.Trimesh) -> list[str]:
    """What keeps ``mesh`` from being one watertight, consistently wound manifold body without degenerate
    faces, as trimesh checks it; empty when it is clean."""
    out = []
    if not mesh.is_watertight:
        out.append("not watertight")
    if not mesh.is_winding_consistent:
        out.append("inconsistent winding")
    edges = np.asarray(mesh.edges_sorted, dtype=np.int64)
    _, counts = np.unique(edges[:, 0] * (len(mesh.vertices) + 1) + edges[:, 1], return_counts=True)
    if (counts > 2).any():
        out.append(f"{int((counts > 2).sum())} edges shared by more than 2 faces")
    n_degenerate = int((~mesh.nondegenerate_faces()).sum())
    if n_degenerate:
        out.append(f"{n_degenerate} degenerate faces")
    n_zero = int((mesh.area_faces < _ZERO_AREA_M2).sum())
    if n_zero:
        out.append(f"{n_zero} zero-area faces")
    n_bodies = int(mesh.body_count)
    if n_bodies != 1:
        out.append(f"{n_bodies} bodies")
    if len(mesh.vertices) and len(np.unique(mesh.faces)) != len(mesh.vertices):
        out.append("unreferenced vertices")
    return out
