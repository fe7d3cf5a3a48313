"""Tests of corepp.camera: Open3D intrinsics JSON, back-projection, and its inverse."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from corepp.camera import (
    D405_1280x720,
    Intrinsics,
    depth_to_points,
    load_intrinsics,
    points_to_pixels,
    render_points_to_depth,
    save_intrinsics,
)
from corepp.errors import CoreppError

# The D405 JSON as the public dataset ships it (column-major K, float32-ish values, no depth_scale).
D405_JSON = {
    "width": 1280,
    "height": 720,
    "intrinsic_matrix": [653.763, 0, 0, 0, 652.116, 0, 643.484, 366.065, 1],
}


def _write(path: Path, doc) -> Path:
    path.write_text(json.dumps(doc) if not isinstance(doc, str) else doc)
    return path


def test_column_major_json_without_depth_scale(tmp_path: Path) -> None:
    k = load_intrinsics(_write(tmp_path / "k.json", D405_JSON))
    assert k == D405_1280x720  # fx, fy from the diagonal; cx, cy from the third *column*; depth_scale 1000
    np.testing.assert_array_equal(k.matrix, np.reshape(D405_JSON["intrinsic_matrix"], (3, 3), order="F"))
    with_scale = dict(D405_JSON, depth_scale=999.99993896484375)
    assert load_intrinsics(_write(tmp_path / "s.json", with_scale)).depth_scale == pytest.approx(1000, rel=1e-6)


def test_save_load_round_trip(tmp_path: Path) -> None:
    k = Intrinsics(width=64, height=48, fx=60.5, fy=61.25, cx=31.5, cy=23.0, depth_scale=4000.0)
    save_intrinsics(k, tmp_path / "deep" / "k.json")
    assert load_intrinsics(tmp_path / "deep" / "k.json") == k
    # What we write is what Open3D writes: a flat column-major list.
    doc = json.loads((tmp_path / "deep" / "k.json").read_text())
    assert doc["intrinsic_matrix"] == [60.5, 0, 0, 0, 61.25, 0, 31.5, 23.0, 1]


@pytest.mark.parametrize(
    "doc, fragment",
    [
        ("{not json", "not an Open3D intrinsics JSON"),
        ({"width": 1280, "height": 720}, "not an Open3D intrinsics JSON"),
        (dict(D405_JSON, intrinsic_matrix=[1, 2, 3]), "3 values, expected 9"),
        (dict(D405_JSON, intrinsic_matrix=[653.763, 0, 643.484, 0, 652.116, 366.065, 0, 0, 1]), "row-major"),
        (dict(D405_JSON, intrinsic_matrix=[-1, 0, 0, 0, 652.1, 0, 643.4, 366.0, 1]), "implausible"),
        (dict(D405_JSON, depth_scale=None), "not an Open3D intrinsics JSON"),
        (dict(D405_JSON, depth_scale=0), "implausible"),
        ([1, 2, 3], "not an Open3D intrinsics JSON"),
    ],
    ids=["not-json", "no-matrix", "short", "row-major", "negative-fx", "null-scale", "zero-scale", "list"],
)
def test_bad_intrinsics_json_names_the_file(tmp_path: Path, doc, fragment: str) -> None:
    path = _write(tmp_path / "k.json", doc)
    with pytest.raises(CoreppError, match=fragment) as err:
        load_intrinsics(path)
    assert str(path) in str(err.value)
    with pytest.raises(CoreppError, match="missing"):
        load_intrinsics(tmp_path / "absent.json")


def test_depth_to_points_matches_a_hand_computed_pixel() -> None:
    k = Intrinsics(width=20, height=10, fx=100.0, fy=200.0, cx=10.0, cy=5.0)
    depth = np.zeros((10, 20), np.uint16)
    depth[7, 13] = 500  # row 7, column 13, 0.5 m
    depth[2, 4] = 250
    rgb = np.zeros((10, 20, 3), np.uint8)
    rgb[7, 13] = (255, 51, 0)
    points, colors = depth_to_points(depth, k, rgb=rgb)
    # Row-major order: (2, 4) comes first. x = (u - cx) z / fx, y = (v - cy) z / fy.
    np.testing.assert_allclose(points, [[(4 - 10) * 0.25 / 100, (2 - 5) * 0.25 / 200, 0.25],
                                        [(13 - 10) * 0.5 / 100, (7 - 5) * 0.5 / 200, 0.5]])
    np.testing.assert_allclose(colors[1], [1.0, 0.2, 0.0])
    mask = np.zeros((10, 20), bool)
    mask[7, 13] = True
    only, none = depth_to_points(depth, k, mask)
    np.testing.assert_allclose(only, [[0.015, 0.005, 0.5]])
    assert none is None
    scaled = depth_to_points(depth, Intrinsics(**{**k.__dict__, "depth_scale": 4000.0}), mask)[0]
    np.testing.assert_allclose(scaled[0, 2], 0.125)


def test_depth_to_points_rejects_mismatched_inputs() -> None:
    k = Intrinsics(width=4, height=3, fx=1.0, fy=1.0, cx=1.0, cy=1.0)
    depth = np.ones((3, 4), np.uint16)
    with pytest.raises(CoreppError, match="mask shape"):
        depth_to_points(depth, k, np.ones((4, 3), bool))
    with pytest.raises(CoreppError, match="rgb shape"):
        depth_to_points(depth, k, rgb=np.zeros((4, 3, 3), np.uint8))
    with pytest.raises(CoreppError, match="HxW"):
        depth_to_points(np.ones((3, 4, 1)), k)


def test_render_points_to_depth_inverts_depth_to_points() -> None:
    k = Intrinsics(width=64, height=48, fx=60.0, fy=61.0, cx=31.5, cy=23.25)
    rng = np.random.default_rng(0)
    depth = rng.integers(200, 600, size=(48, 64)).astype(np.uint16)
    depth[rng.random((48, 64)) < 0.2] = 0  # holes stay holes
    points, _ = depth_to_points(depth, k)
    np.testing.assert_array_equal(render_points_to_depth(points, k), depth)
    u, v = points_to_pixels(points, k)
    rows, cols = np.nonzero(depth)
    np.testing.assert_allclose(u, cols, atol=1e-9)
    np.testing.assert_allclose(v, rows, atol=1e-9)


def test_render_keeps_the_nearest_point_and_drops_unrepresentable_ones() -> None:
    k = Intrinsics(width=8, height=6, fx=10.0, fy=10.0, cx=4.0, cy=3.0)
    points = np.array([
        [0.0, 0.0, 0.5],  # pixel (3, 4) at 500 mm
        [0.0, 0.0, 0.3],  # same pixel, nearer: wins
        [0.0, 0.0, -0.3],  # behind the camera
        [0.0, 0.0, 70.0],  # beyond uint16 millimetres: dropped, not wrapped around
        [10.0, 0.0, 0.5],  # outside the image
        [np.nan, 0.0, 0.4],
    ])
    depth = render_points_to_depth(points, k)
    assert depth.dtype == np.uint16 and depth.shape == (6, 8)
    assert depth[3, 4] == 300 and np.count_nonzero(depth) == 1


def test_scaled_keeps_the_principal_point_on_the_same_scene_point() -> None:
    half = D405_1280x720.scaled(0.5)
    assert (half.width, half.height) == (640, 360)
    assert half.fx == pytest.approx(D405_1280x720.fx / 2)
    # Pixel centres: pixel 0..1 at full resolution is half a pixel at half resolution.
    assert half.cx == pytest.approx((D405_1280x720.cx + 0.5) / 2 - 0.5)
