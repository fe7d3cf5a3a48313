"""The ``star`` mesher: one root per ray from the query-cube centre, Lebedev quadrature for the volume.

Why it is fast and when it is trusted: :func:`corepp.meshing.mesh_sdf_batch`. Its settings are
:class:`corepp.meshing.StarConfig` (``MeshingConfig.star``); where a shape is not star-shaped about the centre
it hands over to a grid mesher (:data:`corepp.meshing.grid.GRID_MESHERS`, ``StarConfig.fallback``).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import trimesh
from scipy.integrate import lebedev_rule
from scipy.special import sph_harm_y

from corepp.meshing.config import MeshingConfig, QueryCube
from corepp.meshing.grid import GRID_MESHERS
from corepp.meshing.result import CountingSdf, MeshingFailed, MeshResult, StarReport

__all__ = ["star_solve", "star_finish", "mesh_star"]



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



def star_solve(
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
    dirs_c, _ = _lebedev(config.star.coarse_order)
    exit_c = _ray_exit_m(centre, dirs_c, cube)
    k = config.star.scan_samples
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
    sep = config.star.min_separation_m
    rays = _Rays.start(np.where(has_exit, hi, exit_c[None]), np.where(has_exit, fhi, -1.0), min_separation_m=sep)
    rays.lo, rays.hi = np.where(has_exit, lo, np.nan), np.where(has_exit, hi, np.nan)
    with np.errstate(divide="ignore", invalid="ignore"):
        rays.s = np.where(has_exit, (fhi - flo) / (hi - lo), np.nan)  # the bracket's secant
    exit_c_b = np.broadcast_to(exit_c[None], rays.r.shape)
    for _ in range(config.star.coarse_evals):
        r_new = rays.proposal(max_step_m=max_step, r_max=exit_c_b, min_slope=config.star.min_slope)
        rays.update(r_new, evaluate(dirs_c, r_new, has_exit), has_exit)
    r_coarse = np.where(has_exit, rays.proposal(max_step_m=max_step, r_max=exit_c_b,
                                                min_slope=config.star.min_slope), exit_c[None])

    # 3. Fine rays, warm-started from the smooth (spherical-harmonic) interpolation of the coarse radii.
    dirs_f, _ = _lebedev(config.star.order)
    exit_f = np.broadcast_to(_ray_exit_m(centre, dirs_f, cube)[None], (n_shapes, len(dirs_f)))
    interp = _hyperinterpolation(config.star.coarse_order, ("lebedev", config.star.order))
    r0 = np.clip(r_coarse @ interp.T, 0.05 * exit_f, exit_f)
    all_rays = np.ones(r0.shape, dtype=bool)
    rays = _Rays.start(r0, evaluate(dirs_f, r0, all_rays), min_separation_m=sep)
    evals = np.ones(r0.shape, dtype=np.int64)
    done = np.zeros(r0.shape, dtype=bool)
    r_final = r0.copy()
    for n_eval in range(1, config.star.max_evals + 1):
        r_new = rays.proposal(max_step_m=max_step, r_max=exit_f, min_slope=config.star.min_slope)
        if n_eval >= config.star.min_evals:
            newly = ~done & (np.abs(r_new - rays.r) < config.star.tol_m)
            r_final = np.where(newly, r_new, r_final)
            done |= newly
        if done.all() or n_eval == config.star.max_evals:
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
        rep.grazing_rays = int((~clipped_f[i] & (slope[i] <= config.star.min_slope)).sum())
        rep.unconverged_rays = int((~done[i]).sum())
        rep.evals_per_ray = float(evals[i].mean())
    return r_final, reports


def _star_mesh(radii: np.ndarray, centre: np.ndarray, config: MeshingConfig) -> tuple[trimesh.Trimesh, float]:
    """The display mesh and the quadrature volume (m³) of one shape from its fine-ray radii.

    The icosphere with ``StarConfig.mesh_subdivisions`` carries the smooth interpolation of the radii; it is
    watertight by construction (the icosphere's faces, every vertex moved along its own direction). An
    inscribed polyhedron loses volume (−0.35 % for a 2,562-vertex icosphere on an ellipsoid), so the mesh is
    scaled about the centre, by (V_quadrature / V_mesh)^⅓ (about +0.1 % in radius), to enclose exactly the
    quadrature volume: mesh volume and reported volume are then the same number.
    """
    _, weights = _lebedev(config.star.order)
    volume = float((weights * radii**3).sum() / 3.0)
    dirs, faces = _icosphere(config.star.mesh_subdivisions)
    interp = _hyperinterpolation(config.star.order, ("icosphere", config.star.mesh_subdivisions))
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
    if frac > config.star.max_suspect_fraction:
        return (f"not star-shaped about the centre: {rep.multi_crossing_rays} rays cross the surface more than "
                f"once, {rep.grazing_rays} graze it, {rep.unconverged_rays} did not converge "
                f"({100 * frac:.1f} % of {rep.n_rays} rays)")
    return ""


def star_finish(
    result: MeshResult,
    radii: np.ndarray,
    report: StarReport,
    shape_sdf: Callable[[], CountingSdf],
    cube: QueryCube,
    config: MeshingConfig,
) -> None:
    """Fill ``result`` for one shape from its star solution, or from the grid fallback; raises _Failed."""
    result.star = report
    why = _star_fails_badly(report, config)
    if why and config.star.fallback != "none":
        report.fallback = config.star.fallback
        result.notes.append(f"star mesher fell back to {config.star.fallback}: {why}")
        GRID_MESHERS[config.star.fallback](shape_sdf(), cube, replace(config, mode=config.star.fallback), result)
        return
    if why and not report.centre_sdf_m < 0:
        raise MeshingFailed(why)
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


def mesh_star(sdf: CountingSdf, cube: QueryCube, config: MeshingConfig, result: MeshResult) -> None:
    radii, reports = star_solve(lambda p, _s: sdf(p), 1, cube, config)
    star_finish(result, radii[0], reports[0], lambda: sdf, cube, config)
