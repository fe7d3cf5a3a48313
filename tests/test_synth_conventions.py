"""Tests of the real-data conventions corepp.synth writes: SfM-like GT frame, set-ups, pins, flank depth (holes
and skirt, drawn per recording), the 2025 sizes, size cap, clean manifold meshes, and refusing / overwriting a
non-empty output folder."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import open3d as o3d
import pytest
import trimesh
from scipy.special import ndtr

from corepp import camera, layout
from corepp.errors import CoreppError
from corepp.synth import SynthConfig, synthesize, tuber_id_for
from corepp.synth.flank import FlankStats, flank_stats
from corepp.synth.noise import DepthNoise, DepthNoiseRanges
from corepp.synth.pipeline import _plan_tasks
from corepp.synth.real_stats import (
    MAX_VOLUME_MARGIN,
    MAX_VOLUME_ML,
    QUANTILE_LEVELS,
    SEASON_2025_MAX_VOLUME_ML,
    SEASON_2025_VOLUME_ML,
)
from corepp.synth.shapes import (
    CULTIVAR_SHAPES,
    generate_tuber_mesh,
    mesh_defects,
    season_volume_ml,
    stratified_size_normals,
)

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


def _flank_frames(depth_noise: DepthNoise | None, setup: str, n_recordings: int, seed: int) -> list[FlankStats]:
    """Flank measurements of two frames of each of ``n_recordings`` recordings at ``setup``'s camera height,
    with ``depth_noise`` (None = each recording's own random draw)."""
    from corepp.synth.scene import plan_recording, render_frame

    height_mm = 330.0 if setup == "2023" else 450.0
    out = []
    for i in range(n_recordings):
        rng = np.random.default_rng([seed, i])
        cultivar = sorted(CULTIVAR_SHAPES)[i % 3]
        mesh = generate_tuber_mesh(cultivar, rng, season=setup)
        rec = plan_recording(cultivar=cultivar, rng=rng, intrinsics=INTR, n_frames=6, camera_height_mm=height_mm,
                             n_neighbours=3, tare=False, marked_mesh=mesh, pin_color="green", season=setup)
        if depth_noise is not None:
            rec.depth_noise = depth_noise
        for k in (2, 3):
            frame = render_frame(rec, k, INTR)
            stats = flank_stats(frame.depth_mm, frame.mask)
            assert stats is not None
            assert abs(stats.belt_mm - rec.belt_depth_m * 1000.0) <= 2.0  # the belt estimate finds the belt
            out.append(stats)
    return out


def test_flank_holes_and_skirt_are_the_two_mechanisms() -> None:
    """Holes at grazing incidence leave about half the tuber's height in depth (real 2023 frame: 0.49; a plain
    ray caster sees two thirds); the skirt (edge depth smoothed toward the belt) shows the flanks down near
    the belt (real 2025 frame: 0.86, 7 mm above the belt)."""
    holes = _flank_frames(DepthNoise(grazing_cos=0.4, skirt_prob=0.0), "2025", 2, seed=100)
    skirt = _flank_frames(DepthNoise(grazing_cos=0.4, skirt_prob=0.8, skirt_sigma_px=4.0, skirt_outer_reach=1.0),
                          "2025", 2, seed=100)
    hole_ext = float(np.median([s.extent_over_height for s in holes]))
    skirt_ext = float(np.median([s.extent_over_height for s in skirt]))
    assert 0.3 < hole_ext < 0.62
    assert skirt_ext > hole_ext + 0.15 and skirt_ext > 0.7
    assert np.median([s.lowest_above_belt_mm for s in skirt]) < np.median([s.lowest_above_belt_mm for s in holes]) - 10


@pytest.mark.slow
@pytest.mark.parametrize("setup", ["2023", "2025"])
def test_flank_depth_spreads_over_the_real_range(setup: str) -> None:
    """Drawn per recording, the flank depth spreads from the real 2023 frame's (extent over height 0.49, lowest
    point 29 mm above the belt) toward the real 2025 frame's (0.86, 7 mm) at either camera height, and past
    the 2025 frame at the 2025 range, where the stereo smoothing is wider."""
    stats = _flank_frames(None, setup, 15, seed=5)
    extent = np.array([s.extent_over_height for s in stats])
    lowest = np.array([s.lowest_above_belt_mm for s in stats])
    assert extent.min() < 0.49 and lowest.max() > 29.0
    if setup == "2025":
        assert extent.max() > 0.86 and lowest.min() < 7.0
    else:
        assert extent.max() > 0.75 and lowest.min() < 15.0
    assert 0.55 < float(np.median(extent)) < 0.85  # spread, not piled at either end


def test_depth_nuisances_are_drawn_per_recording() -> None:
    draws = [DepthNoise.random(np.random.default_rng(i)) for i in range(40)]
    ranges = DepthNoiseRanges()
    for name in DepthNoiseRanges.__dataclass_fields__:
        values = np.array([getattr(d, name) for d in draws])
        lo, hi = getattr(ranges, name)
        assert values.min() >= lo and values.max() <= hi
        assert values.max() - values.min() > 0.5 * (hi - lo), name  # spread over the range, not one value
    assert DepthNoise.random(np.random.default_rng(3)) == DepthNoise.random(np.random.default_rng(3))


def test_2025_kitahime_sizes_follow_the_2025_table() -> None:
    """2025 Kitahime volumes come from the 2025 table (q05 20, median 153, q95 424 ml, at most 588 + 10 %);
    2023 Kitahime keep the 2023 statistics (largest real one 324 ml)."""
    from scipy.special import ndtri

    for level, real in zip(QUANTILE_LEVELS, SEASON_2025_VOLUME_ML["Kitahime"]):
        assert season_volume_ml("Kitahime", float(ndtri(level))) == pytest.approx(real, rel=1e-6)
    cap = SEASON_2025_MAX_VOLUME_ML["Kitahime"] * (1 + MAX_VOLUME_MARGIN)
    assert 588.0 < season_volume_ml("Kitahime", 4.0) <= cap
    for score, want in ((-1.645, 20.0), (0.0, 153.0), (1.645, 424.0), (3.5, None)):
        mesh = generate_tuber_mesh("Kitahime", np.random.default_rng(1), size_normal=np.array([score, 0.0, 0.0]),
                                   season="2025")
        volume = mesh.volume * 1e6
        assert volume == pytest.approx(want, rel=0.01) if want else 588.0 < volume <= cap
        assert not mesh_defects(mesh)
    big_2023 = generate_tuber_mesh("Kitahime", np.random.default_rng(1), size_normal=np.full(3, 3.5))
    assert big_2023.volume * 1e6 <= MAX_VOLUME_ML["Kitahime"] * (1 + MAX_VOLUME_MARGIN)
    # Sayaka and Corolle have no 2025 table: the same draw gives the same tuber in either season.
    a = generate_tuber_mesh("Sayaka", np.random.default_rng(2), season="2025")
    b = generate_tuber_mesh("Sayaka", np.random.default_rng(2), season="2023")
    assert np.array_equal(a.vertices, b.vertices)


def test_size_quantiles_band_the_stratified_sizes() -> None:
    """``size_quantiles`` puts every size score of every tuber inside the band, one stratum per tuber (so a
    band's tubers still spread over it), and the default band is the whole distribution, draw for draw."""
    assert np.array_equal(stratified_size_normals(9, np.random.default_rng(4)),
                          stratified_size_normals(9, np.random.default_rng(4), (0.0, 1.0)))
    u = ndtr(stratified_size_normals(10, np.random.default_rng(4), (0.8, 1.0)))
    assert u.min() >= 0.8 - 1e-9
    for axis in range(3):  # Latin hypercube: one tuber in each tenth of the band
        assert sorted(np.floor((u[:, axis] - 0.8) / 0.02).astype(int)) == list(range(10))
    config = SynthConfig(tubers=8, seed=5, cultivars=("Kitahime",), setup="2025", size_quantiles=(0.8, 1.0))
    tasks = _plan_tasks(Path("unused"), config)
    assert min(ndtr(np.asarray([t.size_normal for t in tasks])).ravel()) >= 0.8 - 1e-9
    # 2025 Kitahime take their volume from the first score: every one is at least the table's 80th percentile.
    q80 = season_volume_ml("Kitahime", 0.8416)
    volume_ml = generate_tuber_mesh("Kitahime", np.random.default_rng(1), size_normal=np.asarray(tasks[0].size_normal),
                                    season="2025").volume * 1e6
    assert volume_ml >= q80 * 0.99
    for bad in ((0.5, 0.5), (0.9, 0.2), (-0.1, 1.0), (0.0, 1.1)):
        with pytest.raises(CoreppError, match="size_quantiles"):
            SynthConfig(size_quantiles=bad)


@pytest.mark.slow
def test_2025_kitahime_sample_passes_the_report() -> None:
    from corepp.synth.report import SEASON_2025_SUFFIX, compare, sample_stats

    stats = sample_stats(150, seed=0, cultivars=("Kitahime",), progress=False)
    cells = [c for c in compare(stats) if c.cultivar == "Kitahime" + SEASON_2025_SUFFIX]
    assert [c.metric for c in cells] == ["volume_ml"] * 6 + ["aspect"] and all(c.ok for c in cells), cells
    # The median aspect passes, but short of the published 1.28 (the 2025 shapes are 2023 shapes scaled).
    assert 1.15 < cells[-1].synthetic < 1.28
    volumes = np.array([s.volume_ml for s in stats["Kitahime" + SEASON_2025_SUFFIX]])
    assert (volumes < 50).mean() > 0.15 and (volumes > 400).mean() > 0.04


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
