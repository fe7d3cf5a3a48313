"""Tests of corepp.metrics against closed-form answers and independent implementations (trimesh, Open3D)."""

from __future__ import annotations

import time

import numpy as np
import pytest
import trimesh

from corepp.errors import CoreppError
from corepp.metrics import (
    SurfaceMetrics,
    chamfer_distance_mm,
    concavity_factor_mm,
    convex_hull_volume_ml,
    convexity,
    elongation_factor,
    is_watertight,
    mesh_area_m2,
    mesh_volume_ml,
    nearest_distances_m,
    open_edge_count,
    precision_recall_fscore,
    principal_axes_m,
    relative_error_pct,
    rmse,
    sample_surface_points_m,
    sphericity,
    surface_metrics,
)


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def _plane_grid_m(n: int = 41, spacing_m: float = 0.002) -> np.ndarray:
    axis = (np.arange(n) - n // 2) * spacing_m
    x, y = np.meshgrid(axis, axis, indexing="ij")
    return np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)


# --- volume, area, watertightness -------------------------------------------------------------------------


def test_sphere_volume_and_area_match_closed_form():
    r = 0.04
    sphere = trimesh.creation.icosphere(subdivisions=5, radius=r)
    assert mesh_volume_ml(sphere) == pytest.approx(4 / 3 * np.pi * r**3 * 1e6, rel=2e-3)
    assert mesh_area_m2(sphere) == pytest.approx(4 * np.pi * r**2, rel=2e-3)
    # Independent implementation: trimesh's own volume, exactly.
    assert mesh_volume_ml(sphere) == pytest.approx(sphere.volume * 1e6, rel=1e-10)


def test_box_volume_is_exact_and_translation_and_winding_invariant():
    box = trimesh.creation.box(extents=[0.1, 0.05, 0.02])
    assert mesh_volume_ml(box) == pytest.approx(100.0, rel=1e-12)
    moved = (box.vertices + [3.0, -2.0, 1.0], box.faces)  # far from the origin: centring keeps accuracy
    assert mesh_volume_ml(moved) == pytest.approx(100.0, rel=1e-9)
    inside_out = (box.vertices, box.faces[:, ::-1])
    assert mesh_volume_ml(inside_out) == pytest.approx(100.0, rel=1e-12)


def test_open_mesh_is_refused_with_the_open_edge_count():
    box = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    open_box = (box.vertices, box.faces[1:])  # one triangle removed: 3 open edges
    assert not is_watertight(open_box)
    assert open_edge_count(open_box) == 3
    with pytest.raises(CoreppError, match="mesh is not watertight: 3 open edges"):
        mesh_volume_ml(open_box)
    assert mesh_volume_ml(open_box, require_watertight=False) > 0


def test_inconsistent_winding_is_refused():
    box = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    faces = box.faces.copy()
    faces[0] = faces[0, ::-1]
    assert is_watertight((box.vertices, faces))  # closed, but one face points inwards
    with pytest.raises(CoreppError, match="consistently wound"):
        mesh_volume_ml((box.vertices, faces))


def test_triangle_soup_is_not_watertight():
    box = trimesh.creation.box(extents=[0.1, 0.1, 0.1])
    soup = (box.vertices[box.faces].reshape(-1, 3), np.arange(len(box.faces) * 3).reshape(-1, 3))
    assert is_watertight(box)
    assert not is_watertight(soup)


@pytest.mark.parametrize(
    "bad",
    [
        "not a mesh",
        (np.zeros((0, 3)), np.zeros((0, 3), dtype=int)),
        (np.zeros((4, 3)), np.array([[0, 1, 7]])),
        (np.full((3, 3), np.nan), np.array([[0, 1, 2]])),
        (np.zeros((3, 3)), np.array([[0.0, 1.0, 2.0]])),
    ],
)
def test_bad_meshes_raise_corepp_error(bad):
    with pytest.raises(CoreppError):
        mesh_volume_ml(bad)


# --- Chamfer, precision, recall ---------------------------------------------------------------------------


def test_chamfer_of_known_point_sets_both_variants():
    pred = np.array([[0.0, 0.0, 0.0], [0.010, 0.0, 0.0]])
    gt = np.array([[0.0, 0.0, 0.002]])
    # pred->gt: 2 mm and sqrt(104) mm; gt->pred: 2 mm.
    expected_ref = 0.5 * ((2.0 + np.sqrt(104.0)) / 2 + 2.0)
    expected_sq = (4.0 + 104.0) / 2 + 4.0
    assert chamfer_distance_mm(pred, gt) == pytest.approx(expected_ref, rel=1e-12)
    assert chamfer_distance_mm(pred, gt, variant="squared") == pytest.approx(expected_sq, rel=1e-12)
    with pytest.raises(CoreppError, match="variant"):
        chamfer_distance_mm(pred, gt, variant="l1")  # type: ignore[arg-type]


def test_chamfer_of_a_shifted_plane_is_the_shift():
    gt = _plane_grid_m()
    pred = gt + [0.0, 0.0, 0.001]
    assert chamfer_distance_mm(pred, gt) == pytest.approx(1.0, rel=1e-9)
    assert chamfer_distance_mm(pred, gt, variant="squared") == pytest.approx(2.0, rel=1e-9)
    assert chamfer_distance_mm(gt, gt) == 0.0


def test_chamfer_matches_open3d_point_cloud_distance():
    import open3d as o3d

    rng = np.random.default_rng(3)
    a = rng.normal(scale=0.03, size=(3000, 3))
    b = rng.normal(scale=0.03, size=(2000, 3)) + 0.005
    pa = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(a))
    pb = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(b))
    d_ab = np.asarray(pa.compute_point_cloud_distance(pb))
    d_ba = np.asarray(pb.compute_point_cloud_distance(pa))
    assert chamfer_distance_mm(a, b) == pytest.approx(0.5 * (d_ab.mean() + d_ba.mean()) * 1000, rel=1e-9)
    mine_ab, mine_ba = nearest_distances_m(a, b)
    np.testing.assert_allclose(mine_ab, d_ab, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(mine_ba, d_ba, rtol=1e-9, atol=1e-12)


def test_precision_recall_fscore_at_threshold():
    rng = np.random.default_rng(0)
    region_a = np.c_[rng.uniform(0, 0.05, (300, 2)), np.zeros(300)]
    region_b = np.c_[rng.uniform(0.5, 0.55, (200, 2)), np.zeros(200)]
    gt = np.concatenate([region_a, region_b])
    # All of A predicted 3 mm off (inside 5 mm), 100 points of B predicted 20 mm off (outside).
    pred = np.concatenate([region_a + [0, 0, 0.003], region_b[:100] + [0, 0, 0.020]])
    p, r, f = precision_recall_fscore(pred, gt, threshold_mm=5.0)
    assert p == pytest.approx(75.0)
    assert r == pytest.approx(60.0)
    assert f == pytest.approx(2 * 75 * 60 / 135)
    assert precision_recall_fscore(pred, gt, threshold_mm=25.0) == (100.0, 100.0, 100.0)
    assert precision_recall_fscore(pred, gt, threshold_mm=1.0) == (0.0, 0.0, 0.0)
    with pytest.raises(CoreppError, match="threshold"):
        precision_recall_fscore(pred, gt, threshold_mm=0.0)


@pytest.mark.parametrize("bad", [np.zeros((0, 3)), np.zeros((5, 2)), np.array([[0.0, np.nan, 0.0]])])
def test_bad_point_sets_raise(bad):
    with pytest.raises(CoreppError):
        chamfer_distance_mm(bad, np.zeros((3, 3)))


def test_surface_metrics_of_a_sphere_against_offset_spheres():
    r = 0.035
    rng = np.random.default_rng(1)
    gt = rng.normal(size=(20_000, 3))
    gt = r * gt / np.linalg.norm(gt, axis=1, keepdims=True)  # exact sphere surface
    exact = surface_metrics(trimesh.creation.icosphere(subdivisions=4, radius=r), gt, n_pred_points=100_000)
    assert isinstance(exact, SurfaceMetrics)
    assert exact.chamfer_mm < 0.4 and exact.fscore == 100.0
    bigger = surface_metrics(trimesh.creation.icosphere(subdivisions=4, radius=r + 0.002), gt, n_pred_points=100_000)
    assert bigger.chamfer_mm == pytest.approx(2.0, abs=0.3)
    assert bigger.precision == 100.0 and bigger.recall == 100.0
    far = surface_metrics(trimesh.creation.icosphere(subdivisions=4, radius=r + 0.006), gt, n_pred_points=100_000)
    assert far.precision == 0.0 and far.recall == 0.0 and far.fscore == 0.0
    assert far.to_dict()["chamfer_mm"] == pytest.approx(6.0, abs=0.3)


def test_surface_metrics_are_deterministic_per_seed():
    mesh = trimesh.creation.icosphere(subdivisions=3, radius=0.03)
    gt = sample_surface_points_m(trimesh.creation.box(extents=[0.05] * 3), 2000, seed=9)
    a = surface_metrics(mesh, gt, n_pred_points=20_000, seed=4)
    b = surface_metrics(mesh, gt, n_pred_points=20_000, seed=4)
    c = surface_metrics(mesh, gt, n_pred_points=20_000, seed=5)
    assert a == b
    assert a.chamfer_mm != c.chamfer_mm
    # An Nx3 prediction is used as is.
    pts = sample_surface_points_m(mesh, 20_000, seed=4)
    assert surface_metrics(pts, gt) == a


def test_sampling_is_uniform_by_area():
    box = trimesh.creation.box(extents=[0.10, 0.05, 0.02])
    pts = sample_surface_points_m(box, 200_000, seed=0)
    assert np.array_equal(pts, sample_surface_points_m(box, 200_000, seed=0))
    on_x_faces = np.isclose(np.abs(pts[:, 0]), 0.05).mean()  # faces of area 0.05*0.02, two of them
    total = 2 * (0.10 * 0.05 + 0.10 * 0.02 + 0.05 * 0.02)
    assert on_x_faces == pytest.approx(2 * 0.05 * 0.02 / total, abs=0.005)


@pytest.mark.slow
def test_one_million_points_against_twenty_thousand_is_fast():
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=0.04)
    gt = sample_surface_points_m(mesh, 20_000, seed=1)
    start = time.perf_counter()
    result = surface_metrics(mesh, gt, n_pred_points=1_000_000)
    assert time.perf_counter() - start < 20.0  # ≈2.5 s measured on 2 shared cores
    assert result.fscore == 100.0


# --- errors on volumes ------------------------------------------------------------------------------------


def test_rmse_and_relative_error():
    assert rmse([110.0, 90.0, 100.0], [100.0, 100.0, 100.0]) == pytest.approx(np.sqrt(200 / 3))
    np.testing.assert_allclose(relative_error_pct(np.array([110.0, 75.0]), np.array([100.0, 100.0])), [10.0, -25.0])
    assert relative_error_pct(93.0, 141.4) == pytest.approx(100 * (93.0 - 141.4) / 141.4)
    with pytest.raises(CoreppError, match="2 predictions but 3"):
        rmse([1.0, 2.0], [1.0, 2.0, 3.0])
    with pytest.raises(CoreppError, match="NaN"):
        rmse([np.nan], [1.0])
    with pytest.raises(CoreppError, match="true value of 0"):
        relative_error_pct(1.0, 0.0)


# --- shape factors ----------------------------------------------------------------------------------------


def test_elongation_of_a_box():
    box = trimesh.creation.box(extents=[0.10, 0.05, 0.02])
    assert elongation_factor(box) == pytest.approx(5.0)
    assert elongation_factor(np.asarray(box.vertices)) == pytest.approx(5.0)


def test_sphericity_closed_forms():
    assert sphericity(trimesh.creation.icosphere(subdivisions=5, radius=0.04)) == pytest.approx(1.0, abs=1e-3)
    # Cube: π^⅓ (6 a³)^⅔ / (6 a²) = (π/6)^⅓.
    assert sphericity(trimesh.creation.box(extents=[0.03] * 3)) == pytest.approx((np.pi / 6) ** (1 / 3), rel=1e-9)


def test_convexity_and_concavity_factor():
    box = trimesh.creation.box(extents=[0.10, 0.05, 0.02])
    assert convexity(box) == pytest.approx(1.0, rel=1e-9)
    assert convex_hull_volume_ml(box) == pytest.approx(100.0)
    assert concavity_factor_mm(box, n_points=20_000) < 0.5
    torus = trimesh.creation.torus(major_radius=0.03, minor_radius=0.01, major_sections=64, minor_sections=32)
    assert convexity(torus) < 0.7
    # The hull's caps over the hole lie up to 1 cm from the torus; measured ≈2.0 mm (the box: ≈0.2 mm).
    assert concavity_factor_mm(torus, n_points=20_000) > 1.5


def test_principal_axes_of_a_rotated_box():
    box = trimesh.creation.box(extents=[0.10, 0.05, 0.02])
    rot = _rotation(7)
    rotated = (box.vertices @ rot.T + [0.3, 0.1, -0.2], box.faces)
    np.testing.assert_allclose(principal_axes_m(rotated), [0.10, 0.05, 0.02], atol=1e-9)
    cloud = sample_surface_points_m(rotated, 50_000, seed=0)
    np.testing.assert_allclose(principal_axes_m(cloud), [0.10, 0.05, 0.02], atol=1e-3)
