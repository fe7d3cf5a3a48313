"""The one canonical frame of ground truth: metrics, SDF samples and overlays do not depend on where the GT sits.

Real 3DPotatoTwin GT lies in the structure-from-motion frame (centroid ~0.11 m above the origin, long axis
near vertical, an arbitrary turn): everything that reads GT must give the same answer for any rigid move of it.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import trimesh

from corepp import layout
from corepp.canonical import canonical_frame, surface_centroid_m
from corepp.complete import CompleterConfig
from corepp.data import open_dataset
from corepp.data.ply import read_ply_vertices
from corepp.errors import CoreppError
from corepp.evaluate import EvaluateConfig, evaluate
from corepp.synth.writer import write_obj, write_ply

SHIFT_M = np.array([0.004, -0.003, 0.110])  # the move the issue measured: Chamfer 1.5 mm -> 86.7 mm before


def _rotation(seed: int) -> np.ndarray:
    q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))  # a proper rotation


def _rigid(seed: int) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = _rotation(seed)
    m[:3, 3] = SHIFT_M
    return m


def _egg(n: int = 20_000) -> np.ndarray:
    """Surface points of an asymmetric egg (distinct axes, skew on x and z) so the frame is well defined."""
    mesh = trimesh.creation.icosphere(subdivisions=4)
    v = mesh.vertices * [0.045, 0.032, 0.024]
    v[:, 0] *= 1 + 0.25 * (v[:, 0] > 0)
    v[:, 2] = np.where(v[:, 2] < -0.012, -0.012 - 0.3 * (v[:, 2] + 0.012), v[:, 2])  # a flattened resting side
    pts, _ = trimesh.sample.sample_surface(trimesh.Trimesh(v, mesh.faces), n, seed=1)
    return np.asarray(pts)


def test_canonical_frame_is_the_same_for_any_rigid_move_of_the_gt() -> None:
    pts = _egg()
    ref = canonical_frame(pts).to_canonical(pts)
    for seed in range(5):
        m = _rigid(seed)
        moved = pts @ m[:3, :3].T + m[:3, 3]
        frame = canonical_frame(moved)
        np.testing.assert_allclose(frame.to_canonical(moved), ref, atol=1e-9)
        assert np.linalg.det(frame.rotation) == pytest.approx(1.0)
        np.testing.assert_allclose(frame.from_canonical(frame.to_canonical(moved)), moved, atol=1e-12)
    ext = ref.max(axis=0) - ref.min(axis=0)
    assert ext[0] > ext[1] > ext[2]  # longest axis along x, shortest along z
    assert np.abs(ref.mean(axis=0)).max() < 1e-12
    assert np.mean(ref[:, 2] ** 3) >= 0 and np.mean(ref[:, 0] ** 3) >= 0  # the sign convention
    # The flattened resting side ends up at -z: the dome is towards +z.
    assert -ref[:, 2].min() < ref[:, 2].max()


def test_canonical_frame_rejects_degenerate_points() -> None:
    with pytest.raises(CoreppError, match="N >= 4"):
        canonical_frame(np.zeros((3, 3)))
    flat = np.random.default_rng(0).normal(size=(100, 3)) * [0.03, 0.02, 0.0]
    with pytest.raises(CoreppError, match="degenerate"):
        canonical_frame(flat)
    with pytest.raises(CoreppError, match="NaN"):
        canonical_frame(np.full((10, 3), np.nan))


def test_surface_centroid_is_the_expectation_of_the_cloud_mean() -> None:
    mesh = trimesh.creation.icosphere(subdivisions=3)
    mesh.apply_scale([0.04, 0.03, 0.02])
    mesh.apply_translation([0.01, 0.02, 0.11])
    pts, _ = trimesh.sample.sample_surface(mesh, 200_000, seed=3)
    np.testing.assert_allclose(surface_centroid_m(mesh), np.asarray(pts).mean(axis=0), atol=2e-4)


def move_ground_truth(root: Path, transform: np.ndarray) -> None:
    """Move every tuber's GT mesh and 20k cloud by ``transform`` and keep the pose sidecars exact."""
    inv = np.linalg.inv(transform)
    for tuber in open_dataset(root).tubers():
        mesh = tuber.load_mesh(frame="file")
        mesh.apply_transform(transform)
        write_obj(tuber.mesh_path, mesh)
        cols = read_ply_vertices(tuber.gt_points_path)
        pts = np.stack([cols["x"], cols["y"], cols["z"]], axis=1).astype(np.float64)
        write_ply(tuber.gt_points_path, pts @ transform[:3, :3].T + transform[:3, 3])
        pose_file = layout.pose_path(root, tuber.tuber_id)
        if pose_file.is_file():
            doc = json.loads(pose_file.read_text())
            doc["frames"] = {k: (np.asarray(v) @ inv).tolist() for k, v in doc["frames"].items()}
            pose_file.write_text(json.dumps(doc))


@pytest.fixture()
def moved_copy(tiny_assets, tmp_path):
    root = tmp_path / "moved"
    shutil.copytree(tiny_assets.root, root)
    move_ground_truth(root, _rigid(7))
    return root


def test_evaluation_metrics_do_not_depend_on_where_the_gt_sits(tiny_assets, moved_copy, tmp_path):
    a = tiny_assets.assets
    paths = {"corepp": {"decoder_path": a / "decoder", "encoder_path": a / "encoder_corepp"}}
    config = EvaluateConfig(methods=("corepp",), completion=CompleterConfig(meshing="mcubes"), chamfer_points=20_000)
    tables = []
    for root, name in ((tiny_assets.root, "orig"), (moved_copy, "moved")):
        tubers = open_dataset(root).tubers(split="test")
        tables.append(evaluate(tubers, tmp_path / name, config=config, model_paths=paths, progress=False))
    before, after = (t.set_index("frame").sort_index() for t in tables)
    ok = before["corepp_status"] == "ok"
    assert ok.any()
    np.testing.assert_allclose(after.loc[ok, "corepp_chamfer_mm"], before.loc[ok, "corepp_chamfer_mm"], atol=0.05)
    np.testing.assert_allclose(after.loc[ok, "corepp_fscore"], before.loc[ok, "corepp_fscore"], atol=0.5)
    np.testing.assert_allclose(after["corepp_volume_ml"], before["corepp_volume_ml"], rtol=1e-9)


def test_moved_gt_lands_on_the_same_canonical_mesh_and_pose(tiny_assets, moved_copy):
    orig = open_dataset(tiny_assets.root).tubers()[0]
    moved = open_dataset(moved_copy).tuber(orig.tuber_id)
    assert np.linalg.norm(moved.load_mesh(frame="file").vertices.mean(axis=0)) > 0.1  # really moved
    np.testing.assert_allclose(moved.load_mesh().vertices, orig.load_mesh().vertices, atol=1e-6)
    np.testing.assert_allclose(moved.load_gt_points(), orig.load_gt_points(), atol=1e-6)
    frame_o, frame_m = orig.frames[0], moved.frames[0]
    if frame_o.pose_mesh_to_camera is not None:
        np.testing.assert_allclose(moved.pose_canonical_to_camera(frame_m), orig.pose_canonical_to_camera(frame_o),
                                   atol=1e-6)
