"""Tests of corepp.meshing on analytic SDFs with closed-form volumes."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import trimesh

from corepp.errors import CoreppError
from corepp.meshing import MeshingConfig, QueryCube, StarConfig, grid_points_m, mesh_sdf, mesh_sdf_batch
from corepp.metrics import is_watertight, mesh_volume_ml

# --- analytic shapes (metres; every SDF below is 1-Lipschitz with the exact zero set) -------------------

#: The grid mesher with narrow-band refinement (the default mesher is star).
ADAPTIVE = MeshingConfig(mode="adaptive")

ELLIPSOID_AXES_M = np.array([0.050, 0.030, 0.0225])
ELLIPSOID_ML = 4 / 3 * np.pi * ELLIPSOID_AXES_M.prod() * 1e6  # 141.37 ml


def ellipsoid(p: np.ndarray) -> np.ndarray:
    p = p.astype(np.float64)
    return ELLIPSOID_AXES_M.min() * (np.linalg.norm(p / ELLIPSOID_AXES_M, axis=1) - 1.0)


def sphere(radius_m: float, centre_m=(0.0, 0.0, 0.0)):
    c = np.asarray(centre_m)
    return lambda p: np.linalg.norm(p.astype(np.float64) - c, axis=1) - radius_m


def _lens_m3(big: float, small: float, d: float) -> float:
    """Volume of the intersection of two spheres (radii big, small; centres d apart)."""
    poly = d * d + 2 * d * small - 3 * small**2 + 2 * d * big + 6 * small * big - 3 * big**2
    return np.pi * (big + small - d) ** 2 * poly / (12 * d)


# A sphere with a spherical bite out of its side: a dented, kidney-like tuber.
DENT = (0.045, 0.035, 0.035)  # big radius, bite radius, bite centre offset (m)
DENT_ML = (4 / 3 * np.pi * DENT[0] ** 3 - _lens_m3(*DENT)) * 1e6  # 282.9 ml


def dented(p: np.ndarray) -> np.ndarray:
    p = p.astype(np.float64)
    big, bite, d = DENT
    return np.maximum(np.linalg.norm(p, axis=1) - big, bite - np.linalg.norm(p - [d, 0, 0], axis=1))


TORUS_R, TORUS_r = 0.035, 0.015
TORUS_ML = 2 * np.pi**2 * TORUS_R * TORUS_r**2 * 1e6  # 155.4 ml


def torus(p: np.ndarray) -> np.ndarray:
    p = p.astype(np.float64)
    ring = np.linalg.norm(p[:, :2], axis=1) - TORUS_R
    return np.hypot(ring, p[:, 2]) - TORUS_r


def rel_err(v: float, true: float) -> float:
    return (v - true) / true


class Counting:
    """An SDF wrapper that counts the points it is asked about and the largest batch."""

    def __init__(self, fn):
        self.fn, self.n, self.max_batch = fn, 0, 0

    def __call__(self, p):
        assert p.dtype == np.float32 and p.ndim == 2 and p.shape[1] == 3
        self.n += len(p)
        self.max_batch = max(self.max_batch, len(p))
        return self.fn(p)


# --- query cube and grid -----------------------------------------------------------------------------------


def test_query_cube_defaults_and_grid():
    cube = QueryCube()
    assert cube.centre_m == (0.0, 0.0, 0.0) and cube.half_extent_m == 0.077
    pts = grid_points_m(cube, 20)
    assert pts.shape == (8000, 3) and pts.dtype == np.float32
    assert pts.min() == pytest.approx(-0.077) and pts.max() == pytest.approx(0.077)
    grid = pts.reshape(20, 20, 20, 3)
    assert grid[1, 0, 0, 0] - grid[0, 0, 0, 0] == pytest.approx(0.154 / 19)  # ≈8.1 mm spacing
    assert grid[0, 0, 1, 2] > grid[0, 0, 0, 2]  # x-major order: the last index moves z


def test_query_cube_from_training_meshes_and_round_trip():
    a = trimesh.creation.box(extents=[0.10, 0.06, 0.04])
    b = trimesh.creation.icosphere(radius=0.03)
    cube = QueryCube.from_meshes([a, b], margin=0.1)
    assert cube.half_extent_m == pytest.approx(0.05 * 1.1)
    assert QueryCube.from_dict(cube.to_dict()) == cube
    with pytest.raises(CoreppError):
        QueryCube.from_meshes([])
    with pytest.raises(CoreppError):
        QueryCube(half_extent_m=0.0)
    with pytest.raises(CoreppError):
        QueryCube.from_dict({"centre_m": [0, 0]})


def test_config_validation():
    with pytest.raises(CoreppError, match="power of two"):
        MeshingConfig(mode="adaptive", coarse_resolution=16, target_resolution=48)
    with pytest.raises(CoreppError, match="mode"):
        MeshingConfig(mode="poisson")  # type: ignore[arg-type]
    assert MeshingConfig(mode="adaptive", target_resolution=128).levels == 3
    assert MeshingConfig().mode == "star" and MeshingConfig().to_dict()["star"] == StarConfig().to_dict()


# --- the hull mesher shrinks a 141 ml ellipsoid (corepp.meshing's docstring) ------------------------------


def test_ellipsoid_hull_shrinks_and_interpolating_meshers_do_not():
    results = {m: mesh_sdf(ellipsoid, config=MeshingConfig(mode=m)) for m in ("hull", "mcubes", "adaptive")}
    for mode, res in results.items():
        assert res.ok and res.watertight and is_watertight(res.mesh), mode
        assert res.seconds > 0
    vol = {m: mesh_volume_ml(r.mesh) for m, r in results.items()}
    assert -0.40 < rel_err(vol["hull"], ELLIPSOID_ML) < -0.20  # measured −28 %
    assert abs(rel_err(vol["mcubes"], ELLIPSOID_ML)) < 0.06  # measured −4.4 %
    assert abs(rel_err(vol["adaptive"], ELLIPSOID_ML)) < 0.01  # measured −0.4 %
    # Independent volume: trimesh agrees.
    assert vol["adaptive"] == pytest.approx(results["adaptive"].mesh.volume * 1e6, rel=1e-9)


def test_query_counts_are_exact_and_adaptive_is_sparse():
    for mode in ("hull", "mcubes"):
        fn = Counting(ellipsoid)
        res = mesh_sdf(fn, config=MeshingConfig(mode=mode))
        assert res.n_queries == fn.n == 8000 == res.dense_queries
    fn = Counting(ellipsoid)
    res = mesh_sdf(fn, config=MeshingConfig(mode="adaptive", target_resolution=64))
    assert res.n_queries == fn.n
    assert res.dense_queries == 65**3
    assert res.dense_queries / res.n_queries > 6  # measured ≈10.5x (26k vs 275k queries)


def test_adaptive_on_the_hull_budget_is_far_more_accurate():
    # coarse 8 -> target 32 queries fewer points than the published 20³ grid and still interpolates the surface.
    hull = mesh_sdf(ellipsoid, config=MeshingConfig(mode="hull"))
    cheap = mesh_sdf(ellipsoid, config=MeshingConfig(mode="adaptive", coarse_resolution=8, target_resolution=32))
    assert cheap.ok and cheap.n_queries < hull.n_queries  # measured ≈7k vs 8k
    assert abs(rel_err(mesh_volume_ml(cheap.mesh), ELLIPSOID_ML)) < 0.03  # measured ≈ −1 %, hull −28 %


def test_batches_respect_the_batch_size_and_do_not_change_the_mesh():
    fn = Counting(ellipsoid)
    small = mesh_sdf(fn, config=MeshingConfig(mode="adaptive", query_batch_size=1000))
    assert fn.max_batch == 1000
    big = mesh_sdf(ellipsoid, config=ADAPTIVE)
    assert np.array_equal(small.mesh.vertices, big.mesh.vertices)
    assert np.array_equal(small.mesh.faces, big.mesh.faces)


# --- concave shapes ----------------------------------------------------------------------------------------


def test_dented_shape_adaptive_within_two_percent_and_better_than_hull():
    res = {m: mesh_sdf(dented, config=MeshingConfig(mode=m)) for m in ("hull", "mcubes", "adaptive")}
    assert all(r.ok and r.watertight for r in res.values())
    err = {m: abs(rel_err(mesh_volume_ml(r.mesh), DENT_ML)) for m, r in res.items()}
    assert err["adaptive"] < 0.02  # measured 0.2 %
    assert err["adaptive"] <= err["hull"] and err["adaptive"] <= err["mcubes"]


def test_hull_overestimates_concave_shapes_where_adaptive_does_not():
    # A fine grid isolates the hull's convexity error from its grid shrinkage: it fills the dent / the hole.
    fine_hull = MeshingConfig(mode="hull", grid_resolution=64)
    for fn, true in ((dented, DENT_ML), (torus, TORUS_ML)):
        hull = mesh_sdf(fn, config=fine_hull)
        adaptive = mesh_sdf(fn, config=MeshingConfig(mode="adaptive"))
        assert hull.ok and adaptive.ok and adaptive.watertight
        assert rel_err(mesh_volume_ml(hull.mesh), true) > 0.04
        assert abs(rel_err(mesh_volume_ml(adaptive.mesh), true)) < 0.02
    torus_hull = mesh_sdf(torus, config=fine_hull)
    assert rel_err(mesh_volume_ml(torus_hull.mesh), TORUS_ML) > 0.1  # the hole is filled: measured +16 %


def test_adaptive_finer_target_converges():
    res = mesh_sdf(dented, config=MeshingConfig(mode="adaptive", target_resolution=128))
    assert res.ok and res.dense_queries == 129**3
    assert abs(rel_err(mesh_volume_ml(res.mesh), DENT_ML)) < 0.003  # measured 0.06 %
    assert res.dense_queries / res.n_queries > 15  # measured ≈24x


def test_adaptive_tolerates_an_sdf_that_overestimates_distance():
    # Twice the true distance: a learned SDF need not be 1-Lipschitz. Same zero set, same volume expected.
    res = mesh_sdf(lambda p: 2.0 * dented(p), config=ADAPTIVE)
    assert res.ok and abs(rel_err(mesh_volume_ml(res.mesh), DENT_ML)) < 0.02


def test_adaptive_finds_a_shape_smaller_than_the_coarse_spacing():
    # A 4 mm sphere between the 9.6 mm coarse nodes: no coarse node is inside, the band still refines.
    centre = (0.0048, 0.0048, 0.0048)
    fn = sphere(0.004, centre)
    coarse = grid_points_m(QueryCube(), 17)
    assert (fn(coarse) > 0).all()
    res = mesh_sdf(fn, config=MeshingConfig(mode="adaptive", target_resolution=128))
    assert res.ok, res.reason
    assert mesh_volume_ml(res.mesh) == pytest.approx(4 / 3 * np.pi * 0.004**3 * 1e6, rel=0.1)


# --- failures and edge cases -------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", ["hull", "mcubes", "adaptive", "star"])
def test_positive_everywhere_fails_with_a_reason(mode):
    res = mesh_sdf(lambda p: np.full(len(p), 0.5, dtype=np.float32), config=MeshingConfig(mode=mode))
    assert res.status == "failed" and not res.ok
    assert res.mesh is None and not res.watertight
    assert "inside" in res.reason
    assert res.n_queries > 0


def test_hull_needs_four_inside_points():
    pts = grid_points_m(QueryCube(), 20)
    chosen = set(map(tuple, pts[[4000, 4001, 4020]].tolist()))

    def three_inside(p):
        return np.array([-1.0 if tuple(q) in chosen else 1.0 for q in p.tolist()])

    res = mesh_sdf(three_inside, config=MeshingConfig(mode="hull"))
    assert res.status == "failed" and "only 3 of 8000" in res.reason


@pytest.mark.parametrize("mode", ["hull", "mcubes", "adaptive", "star"])
def test_nan_sdf_is_a_failed_completion(mode):
    def nan_sdf(p):
        out = ellipsoid(p)
        out[::7] = np.nan
        return out

    res = mesh_sdf(nan_sdf, config=MeshingConfig(mode=mode))
    assert res.status == "failed" and "NaN" in res.reason


def test_wrong_sdf_output_shape_is_a_programming_error():
    with pytest.raises(CoreppError, match="sdf_fn returned shape"):
        mesh_sdf(lambda p: np.zeros((len(p), 2)))


@pytest.mark.parametrize("mode", ["mcubes", "adaptive"])
def test_shape_larger_than_the_cube_is_closed_at_the_cube_and_flagged(mode):
    # An infinite cylinder along x: clipped by the cube's x faces, it must close there.
    radius = 0.03

    def cylinder(p):
        return np.hypot(p[:, 1].astype(np.float64), p[:, 2].astype(np.float64)) - radius

    res = mesh_sdf(cylinder, config=MeshingConfig(mode=mode))
    assert res.ok and res.watertight
    assert "clipped" in res.reason
    assert mesh_volume_ml(res.mesh) == pytest.approx(np.pi * radius**2 * 0.154 * 1e6, rel=0.03)


def test_floating_blob_is_dropped_by_default():
    def two_bodies(p):
        return np.minimum(sphere(0.03)(p), sphere(0.008, (0.06, 0.06, 0.0))(p))

    kept = mesh_sdf(two_bodies, config=ADAPTIVE)
    assert kept.ok and kept.n_components == 2
    assert mesh_volume_ml(kept.mesh) == pytest.approx(4 / 3 * np.pi * 0.03**3 * 1e6, rel=0.01)
    both = mesh_sdf(two_bodies, config=MeshingConfig(mode="adaptive", largest_component_only=False))
    expected = 4 / 3 * np.pi * (0.03**3 + 0.008**3) * 1e6
    assert both.ok and mesh_volume_ml(both.mesh) == pytest.approx(expected, rel=0.02)


def test_meshing_is_deterministic():
    a = mesh_sdf(dented, config=ADAPTIVE)
    b = mesh_sdf(dented, config=ADAPTIVE)
    assert a.n_queries == b.n_queries
    assert a.mesh.vertices.tobytes() == b.mesh.vertices.tobytes()
    assert a.mesh.faces.tobytes() == b.mesh.faces.tobytes()


def test_mesh_is_in_metres_in_the_cube_frame():
    centre = (0.01, -0.02, 0.005)
    cube = QueryCube(centre_m=centre, half_extent_m=0.06)
    res = mesh_sdf(sphere(0.03, centre), cube=cube, config=ADAPTIVE)
    assert res.ok
    np.testing.assert_allclose(res.mesh.vertices.mean(axis=0), centre, atol=5e-4)
    np.testing.assert_allclose(res.mesh.extents, [0.06] * 3, atol=1e-3)
    # Faces point outwards (positive signed volume).
    assert res.mesh.volume > 0


# --- the star (ray) mesher ---------------------------------------------------------------------------------


def clamped(fn, clamp_m=0.01):
    """A DeepSDF-style decoder's view of an SDF: distances beyond the training clamp saturate."""
    return lambda p: np.clip(fn(p), -clamp_m, clamp_m)


STAR = MeshingConfig.for_learned_sdf("star", clamp_m=0.01)


def test_star_is_exact_on_the_ellipsoid_with_a_tenth_of_the_grid_queries():
    for fn in (ellipsoid, clamped(ellipsoid)):
        res = mesh_sdf(Counting(fn), config=STAR)
        assert res.ok and res.watertight and is_watertight(res.mesh)
        assert res.n_queries <= 800  # the 20^3 grid: 8,000; measured 577
        assert abs(rel_err(mesh_volume_ml(res.mesh), ELLIPSOID_ML)) < 0.002  # measured -0.01 %
        assert res.star.star_shaped and res.star.fallback == ""
        # The mesh encloses exactly the Lebedev quadrature volume that is reported.
        assert mesh_volume_ml(res.mesh) == pytest.approx(res.star.volume_quadrature_ml, rel=1e-9)
    adaptive = mesh_sdf(clamped(ellipsoid), config=MeshingConfig.for_learned_sdf("adaptive", clamp_m=0.01))
    assert abs(rel_err(mesh_volume_ml(res.mesh), ELLIPSOID_ML)) < abs(
        rel_err(mesh_volume_ml(adaptive.mesh), ELLIPSOID_ML)
    )


def test_star_rotated_off_centre_ellipsoid():
    rot = np.linalg.qr(np.random.default_rng(0).normal(size=(3, 3)))[0]
    shift = np.array([0.006, -0.004, 0.003])

    def fn(p):
        return ELLIPSOID_AXES_M.min() * (
            np.linalg.norm(((p.astype(np.float64) - shift) @ rot) / ELLIPSOID_AXES_M, axis=1) - 1
        )

    res = mesh_sdf(clamped(fn), config=STAR)
    assert res.ok and res.star.star_shaped
    assert abs(rel_err(mesh_volume_ml(res.mesh), ELLIPSOID_ML)) < 0.003


def test_star_tolerates_a_bf16_like_staircase_sdf():
    # A bf16 decoder's output moves in steps of about 0.07 mm and is offset by a few hundredths of a mm.
    def staircase(p):
        return np.round((ellipsoid(p) - 3e-5) / 7e-5) * 7e-5

    res = mesh_sdf(clamped(staircase), config=STAR)
    assert res.ok and res.star.unconverged_rays == 0 and res.star.grazing_rays == 0
    assert abs(rel_err(mesh_volume_ml(res.mesh), ELLIPSOID_ML)) < 0.006


def test_star_counts_rays_that_cross_the_surface_twice_and_falls_back_when_told():
    # A body with a satellite along +x: the ray towards it leaves the body, enters the satellite, leaves again.
    def body_and_satellite(p):
        return np.minimum(sphere(0.025)(p), sphere(0.012, (0.045, 0.0, 0.0))(p))

    kept = mesh_sdf(clamped(body_and_satellite), config=STAR)
    assert kept.ok and kept.star.multi_crossing_rays >= 1 and kept.star.fallback == ""
    assert "star-shapedness doubtful" in kept.reason
    strict = mesh_sdf(clamped(body_and_satellite),
                      config=replace(STAR, star=StarConfig(max_suspect_fraction=0.0)))
    assert strict.ok and strict.star.fallback == "adaptive" and "fell back to adaptive" in strict.reason
    assert strict.n_queries > kept.n_queries  # the fallback's grid queries are counted too


def test_star_falls_back_to_the_grid_when_the_centre_is_outside():
    res = mesh_sdf(clamped(torus), config=STAR)  # the centre is in the hole: no ray from it works
    assert res.ok and res.star.fallback == "adaptive" and "centre is outside" in res.reason
    assert rel_err(mesh_volume_ml(res.mesh), TORUS_ML) == pytest.approx(0.0, abs=0.03)
    off = mesh_sdf(clamped(torus), config=replace(STAR, star=StarConfig(fallback="none")))
    assert off.status == "failed" and "centre is outside" in off.reason


def test_star_dented_shape_falls_back_or_stays_accurate():
    res = mesh_sdf(clamped(dented), config=STAR)
    assert res.ok and res.watertight
    assert abs(rel_err(mesh_volume_ml(res.mesh), DENT_ML)) < 0.02


def test_star_clipped_by_the_cube_is_flagged_and_watertight():
    res = mesh_sdf(sphere(0.09), config=STAR)  # larger than the ±77 mm cube
    assert res.ok and res.watertight and res.star.clipped_rays > 0 and "clipped" in res.reason


def test_star_batch_matches_single_shapes_and_batches_the_rays():
    radii = (0.02, 0.03, 0.04)
    calls = []

    def batch_fn(p, idx):
        calls.append(len(p))
        r = np.asarray(radii)[idx]
        return np.clip(np.linalg.norm(p.astype(np.float64), axis=1) - r, -0.01, 0.01)

    results = mesh_sdf_batch(batch_fn, 3, config=STAR)
    assert len(calls) <= 9  # centre + scan, 2 coarse steps, at most 6 fine steps, whatever the shape count
    for r, res in zip(radii, results):
        single = mesh_sdf(clamped(sphere(r)), config=STAR)
        assert res.ok and res.n_queries == single.n_queries
        np.testing.assert_allclose(res.mesh.vertices, single.mesh.vertices, atol=1e-7)
        assert mesh_volume_ml(res.mesh) == pytest.approx(4 / 3 * np.pi * r**3 * 1e6, rel=2e-3)


def test_star_batch_nan_fails_only_its_shape_and_grid_modes_work_too():
    def batch_fn(p, idx):
        out = np.linalg.norm(p.astype(np.float64), axis=1) - 0.03
        out[idx == 1] = np.nan
        return out

    a, b = mesh_sdf_batch(batch_fn, 2, config=STAR)
    assert a.ok and b.status == "failed" and "NaN" in b.reason
    grid = mesh_sdf_batch(lambda p, idx: np.linalg.norm(p.astype(np.float64), axis=1) - 0.03, 2,
                          config=MeshingConfig(mode="mcubes"))
    assert all(r.ok and r.n_queries == 8000 for r in grid)
    with pytest.raises(CoreppError, match="n_shapes"):
        mesh_sdf_batch(batch_fn, 0)


def test_star_config_validation_and_learned_sdf_defaults():
    with pytest.raises(CoreppError, match=r"star\.order"):
        StarConfig(order=16)
    with pytest.raises(CoreppError, match=r"star\.min_evals"):
        StarConfig(min_evals=4, max_evals=3)
    with pytest.raises(CoreppError, match=r"star\.fallback"):
        StarConfig(fallback="hull")  # type: ignore[arg-type]
    with pytest.raises(CoreppError, match=r"meshing\.json: star\.order"):  # stored settings: key and file named
        MeshingConfig.from_dict({"mode": "star", "star": {"order": 16}}, path="meshing.json")
    assert STAR.sdf_clamp_m == 0.01 and STAR.max_band_m == 0.005 and STAR.dilate_cells == 1
    assert STAR.to_dict()["mode"] == "star"
