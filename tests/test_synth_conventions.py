"""Tests of the real-data conventions corepp.synth writes: SfM-like GT frame, set-ups, pins, depth dropout,
size cap, clean manifold meshes, and refusing / overwriting a non-empty output folder."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh

from corepp import camera, layout
from corepp.errors import CoreppError
from corepp.synth import SynthConfig, synthesize, tuber_id_for
from corepp.synth.real_stats import MAX_VOLUME_MARGIN, MAX_VOLUME_ML
from corepp.synth.shapes import CULTIVAR_SHAPES, generate_tuber_mesh, mesh_defects

INTR = camera.D405_1280x720


def _rows(root: Path) -> list[dict[str, str]]:
    with (root / layout.GROUND_TRUTH_CSV).open(newline="") as fh:
        return list(csv.DictReader(fh))


def _sidecar(root: Path, tid: str) -> tuple[dict[str, np.ndarray], np.ndarray]:
    doc = json.loads(layout.pose_path(root, tid).read_text())
    return {k: np.asarray(v) for k, v in doc["frames"].items()}, np.asarray(doc["principal_to_sfm"])


@pytest.fixture(scope="module")
def mixed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four one-frame recordings, set-ups mixed."""
    root = tmp_path_factory.mktemp("synth_mixed")
    synthesize(root, SynthConfig(tubers=4, seed=3, frames_per_tuber=(2, 2), neighbours=(1, 2), setup="mixed",
                                 progress=False))
    return root


def test_ground_truth_is_in_an_sfm_like_frame(mixed: Path) -> None:
    for row in _rows(mixed):
        tid = row["label"]
        mesh = trimesh.load(layout.mesh_path(mixed, tid), force="mesh", process=False)
        frames, to_sfm = _sidecar(mixed, tid)
        np.testing.assert_allclose(to_sfm[:3, :3] @ to_sfm[:3, :3].T, np.eye(3), atol=1e-6)
        # Not centred: about 0.11 m above the origin, like the real clouds.
        gt = np.asarray(o3d.io.read_point_cloud(str(layout.gt_points_path(mixed, tid))).points)
        centroid = gt.mean(axis=0)
        assert abs(centroid[0]) < 0.015 and abs(centroid[1]) < 0.015 and 0.095 < centroid[2] < 0.125
        np.testing.assert_allclose(mesh.center_mass, to_sfm[:3, 3], atol=2e-6)
        # Long axis near vertical.
        _, vecs = np.linalg.eigh(np.cov((gt - centroid).T))
        assert abs(vecs[2, -1]) > np.cos(np.deg2rad(25))
        # Back in the principal frame: centred, x longest, z shortest.
        principal = mesh.copy()
        principal.apply_transform(np.linalg.inv(to_sfm))
        np.testing.assert_allclose(principal.center_mass, 0.0, atol=2e-6)
        ext = principal.extents
        assert ext[0] >= ext[1] >= ext[2] * 0.98
        # The poses map the file's mesh onto the belt: its lowest point on the belt plane, its top above.
        belt_mm = 345.0 if row["measurement_day"].startswith("2023") else None
        for pose in frames.values():
            z_mm = (mesh.vertices @ pose[:3, :3].T + pose[:3, 3])[:, 2] * 1000
            if belt_mm is not None:
                assert z_mm.max() == pytest.approx(belt_mm, abs=0.01)
            else:
                assert 460.0 <= z_mm.max() <= 470.0


def test_mixed_setups_half_each_with_measurement_days(mixed: Path) -> None:
    years = sorted(r["measurement_day"][:4] for r in _rows(mixed))
    assert years == ["2023", "2023", "2025", "2025"]
    for row in _rows(mixed):
        assert len(row["measurement_day"]) == 10 and row["measurement_day"][4] == "-"


def test_setup_2025_and_camera_height_override(tmp_path: Path) -> None:
    base = dict(tubers=1, seed=4, frames_per_tuber=(1, 1), neighbours=(0, 0), progress=False)
    synthesize(tmp_path / "a", SynthConfig(**base, setup="2025"))
    synthesize(tmp_path / "b", SynthConfig(**base, setup="2025", camera_height_mm=400.0))
    tid = tuber_id_for(4, 0)
    for root, check in (
        (tmp_path / "a", lambda z: 460.0 <= z <= 470.0),
        (tmp_path / "b", lambda z: abs(z - 415.0) < 0.01),
    ):
        assert _rows(root)[0]["measurement_day"].startswith("2025-")
        mesh = trimesh.load(layout.mesh_path(root, tid), force="mesh", process=False)
        frames, _ = _sidecar(root, tid)
        for pose in frames.values():
            assert check(float((mesh.vertices @ pose[:3, :3].T + pose[:3, 3])[:, 2].max() * 1000))
    with pytest.raises(CoreppError):
        SynthConfig(setup="2024")  # type: ignore[arg-type]


def test_pin_is_visible_in_its_colour() -> None:
    from corepp.synth.scene import plan_recording, render_frame

    rng = np.random.default_rng(0)
    mesh = generate_tuber_mesh("Sayaka", rng)
    rec = plan_recording(cultivar="Sayaka", rng=rng, intrinsics=INTR, n_frames=3, camera_height_mm=330.0,
                         n_neighbours=0, tare=False, marked_mesh=mesh, pin_color="green")
    frame = render_frame(rec, 1, INTR, mask_mode="exact")
    rgb = frame.rgb[frame.mask_exact].astype(float)
    green = (rgb[:, 1] > 1.4 * rgb[:, 0]) & (rgb[:, 1] > 1.4 * rgb[:, 2])
    assert green.sum() > 80  # a 8-10 mm head is ~150-300 px at 0.33 m


def test_depth_loses_the_steep_flanks() -> None:
    """The partial cloud's depth extent (0.5-99.5 percentiles) is about half the tuber's height, as on the
    real 2023 frame (48 %), not the two thirds a plain ray caster sees."""
    from corepp.synth.scene import plan_recording, render_frame

    ratios = []
    for i in range(3):
        rng = np.random.default_rng(100 + i)
        cultivar = sorted(CULTIVAR_SHAPES)[i]
        mesh = generate_tuber_mesh(cultivar, rng)
        rec = plan_recording(cultivar=cultivar, rng=rng, intrinsics=INTR, n_frames=4, camera_height_mm=330.0,
                             n_neighbours=3, tare=False, marked_mesh=mesh, pin_color="green")
        for k in (1, 2):
            frame = render_frame(rec, k, INTR)
            z = (mesh.vertices @ frame.pose[:3, :3].T + frame.pose[:3, 3])[:, 2] * 1000
            d = frame.depth_mm[frame.mask & (frame.depth_mm > 0)].astype(float)
            lo, hi = np.percentile(d, [0.5, 99.5])
            ratios.append((hi - lo) / (z.max() - z.min()))
    assert 0.35 < float(np.median(ratios)) < 0.62


@pytest.mark.parametrize("cultivar", sorted(CULTIVAR_SHAPES))
def test_no_tuber_beyond_the_real_maximum(cultivar: str) -> None:
    cap_ml = MAX_VOLUME_ML[cultivar] * (1 + MAX_VOLUME_MARGIN)
    mesh = generate_tuber_mesh(cultivar, np.random.default_rng(0), size_normal=np.full(3, 3.5))
    assert mesh.volume * 1e6 <= cap_ml
    assert mesh.volume * 1e6 > 0.9 * MAX_VOLUME_ML[cultivar]  # the cap shrinks the giant, no more


def test_meshes_are_clean_manifold_bodies(tmp_path: Path) -> None:
    """Every ground-truth mesh is one watertight manifold body without degenerate faces, also as trimesh
    reads the written OBJ back (merging coincident vertices), over enough streams to catch the pinched
    bodies marching cubes used to make (``corepp synth OUT --tubers 6 --seed 7``, tuber 0, among them)."""
    from corepp.synth.pipeline import _plan_tasks
    from corepp.synth.sfm import sfm_transform
    from corepp.synth.writer import write_obj

    tasks = []
    for seed in (7, 0, 1, 2):
        tasks += _plan_tasks(tmp_path, SynthConfig(tubers=6, seed=seed))
    for task in tasks:
        rng = np.random.default_rng(task.seed)
        mesh = generate_tuber_mesh(task.cultivar, rng, size_normal=np.asarray(task.size_normal))
        assert not mesh_defects(mesh), (task.tuber_id, mesh_defects(mesh))
        mesh.apply_transform(sfm_transform(rng))
        path = tmp_path / f"{task.tuber_id}.obj"
        write_obj(path, mesh)
        for process in (False, True):
            back = trimesh.load(path, force="mesh", process=process)
            assert not mesh_defects(back), (task.tuber_id, process, mesh_defects(back))


def test_non_empty_output_is_refused_unless_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from corepp.cli import main

    out = tmp_path / "ds"
    base = dict(seed=2, frames_per_tuber=(1, 1), neighbours=(0, 0), progress=False)
    synthesize(out, SynthConfig(tubers=3, **base))
    (out / "notes.txt").write_text("mine")
    before = sorted(p.relative_to(out) for p in out.rglob("*"))
    with pytest.raises(CoreppError, match="not empty"):
        synthesize(out, SynthConfig(tubers=1, **base))
    code = main(["synth", str(out), "--tubers", "1", "--seed", "2", "--quiet"])
    err = capsys.readouterr().err
    assert code != 0 and len(err.strip().splitlines()) == 1 and "--overwrite" in err
    assert sorted(p.relative_to(out) for p in out.rglob("*")) == before  # nothing touched
    # A tuber folder whose row is gone is the old dataset's too.
    (out / layout.GROUND_TRUTH_CSV).write_text((out / layout.GROUND_TRUTH_CSV).read_text().rsplit("\n", 2)[0] + "\n")
    synthesize(out, SynthConfig(tubers=1, **base, overwrite=True, setup="2025"))
    kept = [tuber_id_for(2, 0)]
    for folder in (layout.IMAGE_DIR, layout.PCD_DIR, layout.POSE_DIR, layout.MESH_DIR, layout.GT_PCD_DIR):
        assert sorted(p.name for p in (out / folder).iterdir()) == kept
    assert [r["label"] for r in _rows(out)] == kept
    assert (out / "notes.txt").read_text() == "mine"  # not the dataset's
