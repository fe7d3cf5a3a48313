"""Tests of corepp.synth: layout, determinism, masks, clouds, poses, shapes, statistics."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import open3d as o3d
import pytest
import trimesh

from corepp import camera, layout
from corepp.errors import CoreppError
from corepp.synth import SynthConfig, synthesize, tuber_id_for
from corepp.synth.shapes import CULTIVAR_SHAPES, generate_tuber_mesh

TINY = SynthConfig(tubers=2, seed=5, frames_per_tuber=(3, 3), neighbours=(2, 3), progress=False)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    synthesize(root, TINY)
    return root


TINY_EXACT = SynthConfig(tubers=1, seed=5, frames_per_tuber=(3, 3), neighbours=(2, 3), mask="exact", progress=False)


@pytest.fixture(scope="module")
def tiny_exact(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Tuber 0 of ``tiny`` (same stream) with exact masks."""
    root = tmp_path_factory.mktemp("synth_exact")
    synthesize(root, TINY_EXACT)
    return root


def _rows(root: Path) -> list[dict[str, str]]:
    with (root / layout.GROUND_TRUTH_CSV).open(newline="") as fh:
        return list(csv.DictReader(fh))


def _frames(root: Path, tid: str) -> dict[str, np.ndarray]:
    doc = json.loads(layout.pose_path(root, tid).read_text())
    assert doc["tuber_id"] == tid and "mesh (metres) -> camera (metres)" in doc["convention"]
    return {k: np.asarray(v) for k, v in doc["frames"].items()}


def _principal_to_sfm(root: Path, tid: str) -> np.ndarray:
    doc = json.loads(layout.pose_path(root, tid).read_text())
    assert "principal frame" in doc["principal_to_sfm_convention"]
    return np.asarray(doc["principal_to_sfm"])


def _load(root: Path, tid: str, key: str) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rgba = cv2.imread(str(layout.rgb_path(root, tid, key)), cv2.IMREAD_UNCHANGED)
    depth = cv2.imread(str(layout.depth_path(root, tid, key)), cv2.IMREAD_UNCHANGED)
    rgb = rgba[..., [2, 1, 0]]
    return rgb, depth, rgba[..., 3]


def test_layout_is_complete(tiny: Path) -> None:
    rows = _rows(tiny)
    assert [r["label"] for r in rows] == [tuber_id_for(5, 0), tuber_id_for(5, 1)]
    assert list(rows[0].keys()) == layout.GROUND_TRUTH_COLUMNS
    intr = camera.load_intrinsics(layout.intrinsics_path(tiny))
    assert intr == camera.D405_1280x720
    for row in rows:
        tid = row["label"]
        assert row["unique_id"] == tid and row["cultivar"] in CULTIVAR_SHAPES
        assert row["split"] in ("train", "val", "test")
        assert row["measurement_day"].startswith("2023-")  # the default set-up
        vol = float(row["volume_metashape"])
        mesh = trimesh.load(layout.mesh_path(tiny, tid), force="mesh", process=False)
        assert mesh.is_watertight
        assert vol == pytest.approx(mesh.volume * 1e6, rel=1e-3)
        assert float(row["volume_ml"]) == pytest.approx(vol, rel=0.1)
        assert float(row["weight_g_inctack"]) == pytest.approx(1.07 * vol, rel=0.06)
        principal = mesh.copy()
        principal.apply_transform(np.linalg.inv(_principal_to_sfm(tiny, tid)))
        ext = principal.extents * 1000  # x longest, z shortest in the principal frame
        assert ext[0] >= ext[1] >= ext[2] * 0.98
        for col, e in zip(("x1_length_mm", "x2_width_mm", "x3_depth_mm"), ext):
            assert float(row[col]) == pytest.approx(e, abs=5.0)
        gt_pts = np.asarray(o3d.io.read_point_cloud(str(layout.gt_points_path(tiny, tid))).points)
        assert gt_pts.shape == (20000, 3)
        assert np.abs(mesh.nearest.signed_distance(gt_pts[:200])).max() < 1e-5
        frames = _frames(tiny, tid)
        assert len(frames) >= 2
        for key in frames:
            rgb, depth, alpha = _load(tiny, tid, key)
            assert rgb.shape == (720, 1280, 3) and rgb.dtype == np.uint8
            assert depth.shape == (720, 1280) and depth.dtype == np.uint16
            assert set(np.unique(alpha)) <= {0, 255}
            assert layout.pcd_path(tiny, tid, key).is_file()


def test_frames_move_bottom_to_top(tiny: Path) -> None:
    for row in _rows(tiny):
        frames = _frames(tiny, row["label"])
        rows_px = [int(k) for k in frames]  # written in frame order
        assert rows_px == sorted(rows_px, reverse=True)
        centroid_file = _principal_to_sfm(tiny, row["label"])[:, 3]  # centre of mass, mesh file frame
        for key, pose in frames.items():  # the key is the centre's row
            centre = (pose @ centroid_file)[:3]
            v = centre[1] * camera.D405_1280x720.fy / centre[2] + camera.D405_1280x720.cy
            assert layout.frame_key_for(v) == key


def test_partial_cloud_is_the_back_projection(tiny: Path) -> None:
    tid = _rows(tiny)[0]["label"]
    key = next(iter(_frames(tiny, tid)))
    rgb, depth, alpha = _load(tiny, tid, key)
    expected, colours = camera.depth_to_points(depth, camera.D405_1280x720, alpha > 0, rgb)
    cloud = o3d.io.read_point_cloud(str(layout.pcd_path(tiny, tid, key)))
    assert len(expected) > 1000
    np.testing.assert_allclose(np.asarray(cloud.points), expected, atol=1e-12)
    np.testing.assert_allclose(np.asarray(cloud.colors), colours, atol=1e-6)


def _cast_alone(mesh: trimesh.Trimesh, pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    intr = camera.D405_1280x720
    scene = o3d.t.geometry.RaycastingScene()
    verts = (mesh.vertices @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
    scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(mesh.faces.astype(np.uint32)))
    v, u = np.mgrid[0 : intr.height, 0 : intr.width]
    d = np.stack([(u - intr.cx) / intr.fx, (v - intr.cy) / intr.fy, np.ones(u.shape)], -1)
    rays = np.concatenate([np.zeros_like(d), d], -1).astype(np.float32)
    t = scene.cast_rays(o3d.core.Tensor(rays))["t_hit"].numpy()
    return np.isfinite(t), np.where(np.isfinite(t), t * 1000.0, 0.0)


def test_mask_is_the_visible_marked_tuber_and_pose_maps_mesh_onto_depth(tiny_exact: Path) -> None:
    tiny = tiny_exact
    for row in _rows(tiny):
        tid = row["label"]
        mesh = trimesh.load(layout.mesh_path(tiny, tid), force="mesh", process=False)
        for key, pose in _frames(tiny, tid).items():
            _, depth, alpha = _load(tiny, tid, key)
            mask = alpha > 0
            hit_alone, depth_alone = _cast_alone(mesh, pose)
            assert mask.sum() > 1500
            # Visible pixels are a subset of where the posed mesh projects (occluders can only remove pixels).
            assert (mask & ~hit_alone).sum() <= 0.002 * mask.sum()
            ok = mask & hit_alone & (depth > 0)
            diff = np.abs(depth[ok].astype(float) - depth_alone[ok])
            assert np.median(diff) < 1.0
            assert np.mean(diff < 3.0) > 0.9
            # The tuber rests on the belt: its lowest point is at the belt depth.
            lowest_mm = (mesh.vertices @ pose[:3, :3].T + pose[:3, 3])[:, 2].max() * 1000
            assert lowest_mm == pytest.approx(330.0 + 15.0, abs=0.01)


def test_polygon_masks_trace_the_exact_ones_and_bleed(tiny: Path, tiny_exact: Path) -> None:
    """The default masks are annotator polygons around the exact visible pixels: same frames, nearly the
    same pixels, a few cut off and a few bled onto the belt or a neighbour, whose depth the cloud keeps."""
    tid = tuber_id_for(5, 0)
    assert _frames(tiny, tid).keys() == _frames(tiny_exact, tid).keys()
    bled = 0
    for key in _frames(tiny, tid):
        rgb_p, depth_p, alpha_p = _load(tiny, tid, key)
        rgb_e, depth_e, alpha_e = _load(tiny_exact, tid, key)
        assert np.array_equal(rgb_p, rgb_e) and np.array_equal(depth_p, depth_e)  # only the mask differs
        poly, exact = alpha_p > 0, alpha_e > 0
        assert (poly & exact).sum() / (poly | exact).sum() > 0.85
        assert (poly != exact).any()
        # Straight edges: the outline simplifies to few vertices, unlike the pixel-exact one.
        contours, _ = cv2.findContours(poly.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        assert sum(len(cv2.approxPolyDP(c, 1.5, True)) for c in contours) <= 60
        bleed = poly & ~exact
        bled += int((bleed & (depth_p > 0)).sum())
        cloud = o3d.io.read_point_cloud(str(layout.pcd_path(tiny, tid, key)))
        assert len(cloud.points) == int((poly & (depth_p > 0)).sum())  # one point per masked depth pixel
    assert bled > 0


def test_same_seed_same_bytes_and_ids_differ_by_seed(tmp_path: Path, tiny: Path) -> None:
    cfg = SynthConfig(tubers=1, seed=5, frames_per_tuber=(3, 3), neighbours=(2, 3), progress=False)
    # Tuber 0 of seed 5 is the same whether the dataset has 1 or 2 tubers (per-tuber streams).
    synthesize(tmp_path / "a", cfg)
    tid = tuber_id_for(5, 0)
    key = next(iter(_frames(tiny, tid)))
    for path_fn in (layout.rgb_path, layout.depth_path, layout.pcd_path):
        assert path_fn(tmp_path / "a", tid, key).read_bytes() == path_fn(tiny, tid, key).read_bytes()
    assert layout.mesh_path(tmp_path / "a", tid).read_bytes() == layout.mesh_path(tiny, tid).read_bytes()
    row_a = _rows(tmp_path / "a")[0]
    row_b = _rows(tiny)[0]
    assert {k: v for k, v in row_a.items() if k != "split"} == {k: v for k, v in row_b.items() if k != "split"}
    assert tuber_id_for(5, 0) != tuber_id_for(6, 0)


def test_csv_is_byte_deterministic(tmp_path: Path) -> None:
    cfg = SynthConfig(tubers=1, seed=11, frames_per_tuber=(1, 1), neighbours=(0, 0), progress=False)
    synthesize(tmp_path / "a", cfg)
    synthesize(tmp_path / "b", cfg)
    assert (tmp_path / "a/ground_truth.csv").read_bytes() == (tmp_path / "b/ground_truth.csv").read_bytes()
    tid = tuber_id_for(11, 0)
    key = next(iter(_frames(tmp_path / "a", tid)))
    assert (
        layout.rgb_path(tmp_path / "a", tid, key).read_bytes() == layout.rgb_path(tmp_path / "b", tid, key).read_bytes()
    )


@pytest.mark.parametrize("cultivar", sorted(CULTIVAR_SHAPES))
def test_shapes_are_watertight_centred_and_canonical(cultivar: str) -> None:
    rng = np.random.default_rng(3)
    for _ in range(3):
        mesh = generate_tuber_mesh(cultivar, rng)
        assert mesh.is_watertight and mesh.volume > 0
        np.testing.assert_allclose(mesh.center_mass, 0.0, atol=1e-6)
        ext = mesh.extents
        assert ext[0] >= ext[1] >= ext[2] * 0.98
        assert 0.03 < ext[0] < 0.16  # metres
        # Not a plain ellipsoid: measurably non-convex.
        assert mesh.volume / mesh.convex_hull.volume < 0.999


def test_split_auto_is_70_15_15() -> None:
    from corepp.synth.pipeline import _splits

    labels = _splits(20, SynthConfig(tubers=20), np.random.default_rng(0))
    assert (labels.count("train"), labels.count("val"), labels.count("test")) == (14, 3, 3)


def test_bad_config_raises_coreppError() -> None:
    with pytest.raises(CoreppError):
        SynthConfig(cultivars=("Nope",))
    with pytest.raises(CoreppError):
        SynthConfig(frames_per_tuber=(5, 2))
    with pytest.raises(CoreppError):
        SynthConfig(tubers=0)


def test_report_cli_prints_table(tiny: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from corepp.cli.synth import main

    main(["--report", str(tiny), "--quiet"])
    out = capsys.readouterr().out
    assert "volume_ml" in out and "cells within tolerance" in out
    assert "q5 syn/real" in out and "q95 syn/real" in out and "max syn/real" in out
    assert "flank depth of 2 frames per tuber" in out and "extent/height" in out and "0.49, 29 mm" in out
    with pytest.raises(CoreppError):
        main(["--report", str(tiny / "nope"), "--quiet"])


def test_report_checks_tails_and_the_maximum() -> None:
    from corepp.synth.report import MAX_LEVEL, REPORT_LEVELS, ShapeStats, compare

    def stats(volume_ml: float) -> ShapeStats:
        return ShapeStats(7.0, 6.0, 5.0, volume_ml, 1.4, 0.95, 0.98)

    cells = compare({"Kitahime": [stats(v) for v in np.linspace(90, 250, 50)]})
    volume = {c.level: c for c in cells if c.metric == "volume_ml"}
    assert set(volume) == {*REPORT_LEVELS, MAX_LEVEL}
    assert volume[MAX_LEVEL].real == 324.0 and volume[MAX_LEVEL].ok
    too_big = compare({"Kitahime": [stats(v) for v in [*np.linspace(90, 250, 50), 360.0]]})
    assert not next(c for c in too_big if c.metric == "volume_ml" and c.level == MAX_LEVEL).ok


def test_report_checks_2025_kitahime_against_the_2025_table() -> None:
    from corepp.synth.report import MAX_LEVEL, SEASON_2025_SUFFIX, ShapeStats, compare

    def stats(volumes: np.ndarray) -> list[ShapeStats]:
        return [ShapeStats(7.0, 6.0, 5.0, float(v), 1.3, 0.95, 0.98) for v in volumes]

    group = "Kitahime" + SEASON_2025_SUFFIX
    like_2025 = np.exp(np.interp(np.linspace(0, 1, 201), [0, 0.05, 0.25, 0.5, 0.75, 0.95, 1.0],
                                 np.log([12, 20, 48, 153, 273, 424, 560])))
    cells = compare({group: stats(like_2025)})
    assert [c.metric for c in cells] == ["volume_ml"] * 6 + ["aspect"] and all(c.ok for c in cells)
    assert next(c for c in cells if c.level == MAX_LEVEL).real == 588.0
    # The median aspect against the 2025 median, 1.28: 1.3 passes, a round 1.1 (2023's q05) fails.
    assert cells[-1].level == 0.5 and cells[-1].real == 1.28 and cells[-1].synthetic == pytest.approx(1.3)
    round_ones = [ShapeStats(7.0, 6.0, 5.0, float(v), 1.1, 0.95, 0.98) for v in like_2025]
    assert [c.ok for c in compare({group: round_ones})] == [True] * 6 + [False]
    # The 2023 Kitahime sizes (86-324 ml) fail the 2025 table at both ends.
    failed = {c.level for c in compare({group: stats(np.linspace(90, 250, 60))}) if not c.ok}
    assert {0.05, 0.25, 0.95} <= failed
