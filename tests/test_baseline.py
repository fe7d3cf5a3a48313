"""Tests of corepp.baseline: oriented-box dimensions and the linear volume regression."""

from __future__ import annotations

import json

import numpy as np
import pytest
import trimesh

from corepp.baseline import VolumeRegression, oriented_box_dims_mm, partial_cloud_dims_mm
from corepp.camera import D405_1280x720, render_points_to_depth
from corepp.errors import CoreppError
from corepp.metrics import sample_surface_points_m


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


@pytest.mark.parametrize("method", ["open3d", "minimal", "pca"])
def test_dims_of_a_rotated_box_cloud(method):
    box = trimesh.creation.box(extents=[0.080, 0.050, 0.030])
    pts = sample_surface_points_m(box, 20_000, seed=0) @ _rotation(3).T + [0.1, -0.05, 0.3]
    pts = np.concatenate([pts, box.vertices @ _rotation(3).T + [0.1, -0.05, 0.3]])  # include the corners
    # The PCA of 20k samples tilts by sampling noise (measured up to 0.7 mm); the hull-based boxes do not.
    atol = 1.5 if method == "pca" else 0.5
    np.testing.assert_allclose(oriented_box_dims_mm(pts, method=method), [80.0, 50.0, 30.0], atol=atol)


def test_dims_are_sorted_descending():
    rng = np.random.default_rng(1)
    pts = rng.uniform(-1, 1, (5000, 3)) * [0.01, 0.04, 0.02]
    length, width, depth = oriented_box_dims_mm(pts)
    assert length >= width >= depth
    # Open3D's box (PCA of the hull) is only near-minimal: measured 82.2 x .. x 23.8 mm for an 80 x 40 x 20 box.
    assert length == pytest.approx(80.0, abs=4.0) and depth == pytest.approx(20.0, abs=5.0)
    np.testing.assert_allclose(oriented_box_dims_mm(pts, method="minimal"), [80.0, 40.0, 20.0], atol=1.0)


def test_degenerate_clouds_raise():
    with pytest.raises(CoreppError, match="at least 4"):
        oriented_box_dims_mm(np.zeros((3, 3)))
    flat = np.c_[np.random.default_rng(0).uniform(size=(100, 2)), np.zeros(100)]
    with pytest.raises(CoreppError):
        oriented_box_dims_mm(flat)
    with pytest.raises(CoreppError, match="NaN"):
        oriented_box_dims_mm(np.full((10, 3), np.nan))
    with pytest.raises(CoreppError, match="method"):
        oriented_box_dims_mm(np.random.default_rng(0).normal(size=(10, 3)), method="obb")  # type: ignore[arg-type]


def test_partial_cloud_dims_of_a_rendered_half_ellipsoid():
    # The camera sees the upper half of an ellipsoid lying 0.30 m away: the partial cloud's box is
    # 2a x 2b x c (the visible cap), up to pixel quantisation (≈0.5 mm at 0.3 m) and depth rounding (1 mm).
    a, b, c = 0.045, 0.030, 0.025
    rng = np.random.default_rng(0)
    u = rng.normal(size=(400_000, 3))
    u /= np.linalg.norm(u, axis=1, keepdims=True)
    pts = u * [a, b, c]
    pts = pts[pts[:, 2] < 0] + [0.0, 0.0, 0.30]  # the half facing the camera (z towards the camera is -)
    depth_mm = render_points_to_depth(pts, D405_1280x720)
    dims = partial_cloud_dims_mm(depth_mm, D405_1280x720, method="pca")
    np.testing.assert_allclose(dims, [2000 * a, 2000 * b, 1000 * c], atol=2.5)
    np.testing.assert_allclose(partial_cloud_dims_mm(depth_mm, D405_1280x720), dims, atol=3.0)


def test_partial_cloud_errors():
    with pytest.raises(CoreppError, match="valid depth pixels"):
        partial_cloud_dims_mm(np.zeros((720, 1280), np.uint16), D405_1280x720)
    with pytest.raises(CoreppError, match="640x480"):
        partial_cloud_dims_mm(np.zeros((480, 640), np.uint16), D405_1280x720)


def _synthetic_dims(n: int, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    dims = np.sort(rng.uniform(30, 110, (n, 3)), axis=1)[:, ::-1]
    return dims


def test_fit_recovers_known_coefficients():
    dims = _synthetic_dims(50)
    volume = dims @ [1.2, 0.8, 2.1] - 50.0
    model = VolumeRegression().fit(dims, volume)
    np.testing.assert_allclose(model.coef, [1.2, 0.8, 2.1], rtol=1e-9)
    assert model.intercept_ml == pytest.approx(-50.0, abs=1e-7)
    assert model.train_rmse_ml < 1e-8 and model.n_train == 50
    np.testing.assert_allclose(model.predict(dims), volume, atol=1e-8)
    assert model.predict(np.array([100.0, 60.0, 40.0])).shape == (1,)


def test_noisy_fit_is_close_and_product_feature_recovers_the_ellipsoid_factor():
    dims = _synthetic_dims(400, seed=2)
    noise = np.random.default_rng(3).normal(scale=2.0, size=400)
    lwd_ml = dims.prod(axis=1) / 1000
    volume = np.pi / 6 * lwd_ml + noise  # an ellipsoid fills π/6 of its box
    product = VolumeRegression(features="product").fit(dims, volume)
    assert product.coef[0] == pytest.approx(np.pi / 6, abs=0.01)
    assert product.train_rmse_ml == pytest.approx(2.0, abs=0.3)
    linear = VolumeRegression().fit(dims, volume)
    assert linear.train_rmse_ml > product.train_rmse_ml  # the product is the better feature for ellipsoids
    both = VolumeRegression(features="dims_and_product").fit(dims, volume)
    assert len(both.coef) == 4 and both.train_rmse_ml <= product.train_rmse_ml + 1e-9


def test_fit_and_predict_errors():
    with pytest.raises(CoreppError, match="not fitted"):
        VolumeRegression().predict(np.ones((2, 3)))
    with pytest.raises(CoreppError, match="at least 4"):
        VolumeRegression().fit(np.ones((3, 3)), np.ones(3))
    with pytest.raises(CoreppError, match="5 dimension rows but 4"):
        VolumeRegression().fit(_synthetic_dims(5), np.ones(4))
    with pytest.raises(CoreppError, match="collinear"):
        VolumeRegression().fit(np.tile([[80.0, 50.0, 30.0]], (10, 1)), np.arange(10.0))
    with pytest.raises(CoreppError, match="Nx3"):
        VolumeRegression().fit(np.ones((10, 2)), np.ones(10))
    with pytest.raises(CoreppError, match="features"):
        VolumeRegression(features="quadratic")  # type: ignore[arg-type]


@pytest.mark.parametrize("features", ["dims", "product", "dims_and_product"])
def test_save_load_round_trip(tmp_path, features):
    dims = _synthetic_dims(30, seed=5)
    volume = dims.prod(axis=1) / 2000 + dims[:, 0]
    model = VolumeRegression(features=features, box_method="pca").fit(dims, volume)
    path = model.save(tmp_path / "sub" / "baseline.json")
    doc = json.loads(path.read_text())
    assert doc["format"] == "corepp.volume_regression" and doc["version"] == 1
    loaded = VolumeRegression.load(path)
    assert loaded == model
    np.testing.assert_array_equal(loaded.predict(dims), model.predict(dims))
    assert VolumeRegression.from_dict(model.to_dict()) == model


def test_bad_files_raise_naming_the_file(tmp_path):
    missing = tmp_path / "missing.json"
    with pytest.raises(CoreppError, match="missing.json"):
        VolumeRegression.load(missing)
    garbage = tmp_path / "garbage.json"
    garbage.write_text("{not json")
    with pytest.raises(CoreppError, match="garbage.json.*not valid JSON"):
        VolumeRegression.load(garbage)
    good = VolumeRegression().fit(_synthetic_dims(10), np.arange(10.0)).to_dict()
    for name, patch in {
        "format": {"format": "something.else"},
        "coef": {"coef": [1.0, 2.0]},
        "nan": {"intercept_ml": float("nan")},
        "version": {"version": 99},
    }.items():
        path = tmp_path / f"{name}.json"
        path.write_text(json.dumps({**good, **patch}))
        with pytest.raises(CoreppError, match=f"{name}.json"):
            VolumeRegression.load(path)
    with pytest.raises(CoreppError, match="unfitted"):
        VolumeRegression().save(tmp_path / "x.json")
