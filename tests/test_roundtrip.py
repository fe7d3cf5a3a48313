"""Round trip: what :mod:`corepp.synth` writes, :mod:`corepp.data` reads back complete, typed and consistent.

The generator writes the public layout; every field the data layer exposes must be present, and the files
must agree with each other: each partial cloud is the back-projection of its depth image, and the pose
sidecar puts the ground-truth surface where the depth image saw it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from corepp import layout
from corepp.camera import depth_to_points
from corepp.data import load_partial_cloud, open_dataset

synth = pytest.importorskip("corepp.synth")

CULTIVARS = {"Sayaka", "Kitahime", "Corolle"}


@pytest.fixture(scope="module")
def synthetic_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Two synthetic tubers with three frames each, written once for this module."""
    root = tmp_path_factory.mktemp("synth") / "dataset"
    synth.synthesize(root, synth.SynthConfig(tubers=2, seed=1, frames_per_tuber=(3, 3)))
    return root


def test_synthetic_dataset_reads_back_complete(synthetic_root: Path) -> None:
    ds = open_dataset(synthetic_root)
    assert ds.layout == "public"
    assert ds.intrinsics_path == layout.intrinsics_path(synthetic_root)
    k = ds.intrinsics
    assert k.width > 0 and k.height > 0 and k.fx > 0 and k.fy > 0 and k.depth_scale > 0
    tubers = ds.tubers()
    assert len(tubers) == 2 and len(ds) == 6
    assert len({t.tuber_id for t in tubers}) == 2
    for t in tubers:
        assert isinstance(t.tuber_id, str) and t.tuber_id
        assert t.cultivar in CULTIVARS
        assert t.split in ("train", "val", "test")
        for value in (t.volume_ml, t.volume_water_ml, t.length_mm, t.width_mm, t.depth_mm, t.weight_g):
            assert isinstance(value, float) and value > 0
        assert t.length_mm >= t.width_mm > 0
        assert t.mesh_path == layout.mesh_path(synthetic_root, t.tuber_id)
        assert t.gt_points_path == layout.gt_points_path(synthetic_root, t.tuber_id)
        mesh = t.load_mesh()
        assert mesh.is_watertight
        assert mesh.volume * 1e6 == pytest.approx(t.volume_ml, rel=0.02)  # volume_metashape = mesh volume, ml
        gt = t.load_gt_points()
        assert gt.shape == (20000, 3) and gt.dtype == np.float64
        assert len(t.frames) == 3
        assert [f.vertical_px for f in t.frames] == sorted(f.vertical_px for f in t.frames)
    ds.frames(require_ground_truth=True)  # no ground-truth gaps


def test_synthetic_frames_are_typed_and_consistent(synthetic_root: Path) -> None:
    from scipy.spatial import cKDTree

    ds = open_dataset(synthetic_root)
    k = ds.intrinsics
    for t in ds.tubers():
        gt_points = t.load_gt_points()
        for f in t.frames:
            assert (f.tuber_id, f.split, f.cultivar, f.intrinsics) == (t.tuber_id, t.split, t.cultivar, k)
            assert 0 <= f.vertical_px <= k.height
            images = f.load()
            assert images.rgb.shape == (k.height, k.width, 3) and images.rgb.dtype == np.uint8
            assert images.depth_mm.shape == (k.height, k.width) and images.depth_mm.dtype == np.uint16
            assert images.mask.shape == (k.height, k.width) and images.mask.dtype == bool
            assert images.mask.any() and (images.depth_mm[images.mask] > 0).any()

            # The written partial cloud is the back-projection of the written depth (float32 on disk).
            assert f.pcd_path == layout.pcd_path(synthetic_root, t.tuber_id, f.frame_key)
            points, colors = load_partial_cloud(f.pcd_path)
            expected, expected_colors = depth_to_points(images.depth_mm, k, images.mask, images.rgb)
            assert points.shape == expected.shape
            np.testing.assert_allclose(points, expected, rtol=1e-6, atol=1e-7)
            assert colors is not None
            np.testing.assert_allclose(colors, expected_colors, atol=1.0 / 255 / 2)

            # The pose puts the ground-truth surface where the camera saw it: the file-frame pose with the file's
            # points, and the canonical pose (what every consumer uses) with the canonical points.
            pose = f.pose_mesh_to_camera
            assert isinstance(pose, np.ndarray) and pose.shape == (4, 4) and pose.dtype == np.float64
            np.testing.assert_allclose(pose[:3, :3] @ pose[:3, :3].T, np.eye(3), atol=1e-6)  # rigid
            for surface, p in ((t.load_gt_points(frame="file"), pose), (gt_points, t.pose_canonical_to_camera(f))):
                surface_cam = surface @ p[:3, :3].T + p[:3, 3]
                distance_m, _ = cKDTree(surface_cam).query(points)
                assert np.median(distance_m) < 0.003, f"{f.name}: median {np.median(distance_m) * 1e3:.1f} mm"
