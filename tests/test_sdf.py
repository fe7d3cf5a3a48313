"""Tests of corepp.sdf: true signed distances, augmentation limits, the sample cache."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from corepp.errors import CoreppError
from corepp.sdf import (
    AugmentConfig,
    SdfSampleConfig,
    SdfSamples,
    augment_mesh,
    build_sample_cache,
    load_samples,
    sample_sdf,
    signed_distance,
)

SMALL = SdfSampleConfig(n_samples=4000)


def _sphere(radius: float = 0.03, offset=(0.0, 0.0, 0.0)) -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=4, radius=radius)
    m.apply_translation(offset)
    return m


def _tuber() -> trimesh.Trimesh:
    m = trimesh.creation.icosphere(subdivisions=3)
    m.apply_scale([0.045, 0.03, 0.025])
    return m


def test_sphere_sdf_matches_closed_form_and_sign_convention() -> None:
    r = 0.03
    s = sample_sdf(_sphere(r), config=SMALL, seed=0)
    assert s.points_m.dtype == np.float32 and s.sdf_m.dtype == np.float32 and len(s) == 4000
    exact = np.linalg.norm(s.points_m, axis=1) - r
    # icosphere (5120 faces) deviates from the sphere by < 0.1 mm
    assert np.max(np.abs(s.sdf_m - exact)) < 1e-4
    assert np.all(s.sdf_m[exact < -2e-4] < 0)  # negative inside
    assert np.all(s.sdf_m[exact > 2e-4] > 0)
    # both sides are well represented and points stay in the query cube
    assert 0.2 < np.mean(s.sdf_m < 0) < 0.8
    assert np.abs(s.points_m).max() <= SMALL.cube_half_m


def test_signed_distance_of_an_inside_out_mesh_is_fixed_by_sampling() -> None:
    m = _sphere(0.02, (0, 0, 0))
    m.invert()
    s = sample_sdf(m, config=SMALL, seed=0)
    exact = np.linalg.norm(s.points_m, axis=1) - 0.02
    assert np.max(np.abs(s.sdf_m - exact)) < 1e-4
    assert signed_distance(_sphere(0.02, (0, 0, 0)), np.zeros((1, 3)))[0] == pytest.approx(-0.02, abs=1e-4)


def test_samples_are_reproducible_and_seed_dependent() -> None:
    a = sample_sdf(_tuber(), config=SMALL, seed=3)
    b = sample_sdf(_tuber(), config=SMALL, seed=3)
    c = sample_sdf(_tuber(), config=SMALL, seed=4)
    assert a.points_m.tobytes() == b.points_m.tobytes() and a.sdf_m.tobytes() == b.sdf_m.tobytes()
    assert not np.array_equal(a.points_m, c.points_m)


def test_sample_mix_near_surface_and_uniform() -> None:
    cfg = SdfSampleConfig(n_samples=10_000, uniform_share=0.1)
    s = sample_sdf(_sphere(0.03, (0, 0, 0)), config=cfg, seed=0)
    near = np.abs(s.sdf_m) < 0.005
    assert 0.5 < near.mean() < 0.8  # 2.5 mm shell all near, 10 mm shell partly, uniform rarely
    assert np.mean(np.abs(s.sdf_m) > 0.04) > 0.03  # the uniform share reaches far into the cube


def test_bad_meshes() -> None:
    with pytest.raises(CoreppError, match="no faces"):
        sample_sdf(trimesh.Trimesh(), config=SMALL, seed=0)
    big = trimesh.creation.icosphere(subdivisions=2, radius=30.0)  # millimetres by mistake
    with pytest.raises(CoreppError, match="query cube"):
        sample_sdf(big, config=SMALL, seed=0)
    with pytest.raises(CoreppError):
        SdfSampleConfig(n_rays=2)


def test_augmentation_stays_tuber_like_and_inside_the_cube() -> None:
    rng = np.random.default_rng(0)
    cfg = AugmentConfig()
    base = _tuber()
    volumes = []
    for _ in range(20):
        a = augment_mesh(base, rng, config=cfg)
        assert a.is_watertight and a.volume > 0
        assert np.linalg.norm(a.vertices, axis=1).max() <= cfg.max_half_extent_m + 1e-9
        np.testing.assert_allclose(a.center_mass, 0, atol=1e-9)
        volumes.append(a.volume)
    assert np.std(volumes) > 0.1 * np.mean(volumes)  # augmentation really varies the shape
    a1 = augment_mesh(base, np.random.default_rng(5))
    a2 = augment_mesh(base, np.random.default_rng(5))
    np.testing.assert_array_equal(a1.vertices, a2.vertices)


def test_subsample_is_balanced() -> None:
    s = sample_sdf(_tuber(), config=SMALL, seed=0)
    sub = s.subsample(1000, np.random.default_rng(0))
    assert len(sub) == 1000
    assert np.sum(sub.sdf_m > 0) == 500 and np.sum(sub.sdf_m <= 0) == 500
    # one side only: all from the other side
    only = SdfSamples(np.zeros((3, 3), np.float32), np.array([0.1, 0.2, 0.3], np.float32))
    assert np.all(only.subsample(10, np.random.default_rng(0)).sdf_m > 0)


def test_cache_reuses_files_and_is_order_independent(tmp_path: Path) -> None:
    meshes = [("R9-9", _tuber()), ("2R3/10", _sphere(0.025, (0, 0, 0)))]
    paths = build_sample_cache(meshes, tmp_path, config=SMALL, seed=1, augment_copies=1, progress=False)
    assert len(paths) == 4 and all(p.is_file() for p in paths)
    assert paths[0].name == "R9-9__00.npz" and paths[3].name == "2R3_10__01.npz"
    mtimes = [p.stat().st_mtime_ns for p in paths]
    again = build_sample_cache(meshes[::-1], tmp_path, config=SMALL, seed=1, augment_copies=1, progress=False)
    assert sorted(again) == sorted(paths)
    assert [p.stat().st_mtime_ns for p in paths] == mtimes  # reused, not rewritten
    # order independence: a fresh cache built in the other order has identical bytes
    other = build_sample_cache(meshes[::-1], tmp_path / "x", config=SMALL, seed=1, augment_copies=1, progress=False)
    for p in paths:
        q = next(o for o in other if o.name == p.name)
        a, b = load_samples(p), load_samples(q)
        assert a.sdf_m.tobytes() == b.sdf_m.tobytes()
    # copy 0 is the original shape, copy 1 an augmented one
    s0, s1 = load_samples(paths[2]), load_samples(paths[3])
    assert np.max(np.abs(s0.sdf_m - (np.linalg.norm(s0.points_m, axis=1) - 0.025))) < 2e-4
    assert not np.allclose(s1.sdf_m, np.linalg.norm(s1.points_m, axis=1) - 0.025, atol=1e-3)
    # another seed -> another cache folder
    seeded = build_sample_cache(meshes[:1], tmp_path, config=SMALL, seed=2, augment_copies=0, progress=False)
    assert seeded[0].parent != paths[0].parent
    # a changed mesh under the same name is rebuilt
    changed = [("R9-9", _sphere(0.02, (0, 0, 0)))]
    new = build_sample_cache(changed, tmp_path, config=SMALL, seed=1, augment_copies=0, progress=False)
    assert new[0] == paths[0]
    s = load_samples(new[0])
    assert np.max(np.abs(s.sdf_m - (np.linalg.norm(s.points_m, axis=1) - 0.02))) < 2e-4


def test_cache_rejects_colliding_names(tmp_path: Path) -> None:
    meshes = [("a/b", _tuber()), ("a_b", _tuber())]
    with pytest.raises(CoreppError, match="collide"):
        build_sample_cache(meshes, tmp_path, config=SMALL, seed=0, augment_copies=0, progress=False)
    with pytest.raises(CoreppError, match="unique"):
        build_sample_cache([("a", _tuber())] * 2, tmp_path, config=SMALL, seed=0, progress=False)


def test_load_samples_errors(tmp_path: Path) -> None:
    with pytest.raises(CoreppError, match="not found"):
        load_samples(tmp_path / "none.npz")
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"garbage")
    with pytest.raises(CoreppError, match="cannot read"):
        load_samples(bad)


def test_samples_stay_in_the_given_frame_and_an_uncentred_mesh_is_refused() -> None:
    # Centring is the data layer's job (corepp.canonical); a mesh left in its file frame (real GT sits
    # ~0.11 m above the origin) must be refused with a clear message, not silently re-centred.
    with pytest.raises(CoreppError, match="canonical frame"):
        sample_sdf(_sphere(0.03, offset=(0.004, -0.003, 0.11)), config=SMALL, seed=0)
    s = sample_sdf(_sphere(0.03, offset=(0.002, 0.0, 0.0)), config=SMALL, seed=0)
    exact = np.linalg.norm(s.points_m - [0.002, 0.0, 0.0], axis=1) - 0.03
    assert np.max(np.abs(s.sdf_m - exact)) < 1e-4
