"""Tests of corepp.data: layout detection, lazy listing, selection, loading with checks, 3D file readers."""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import (
    CSV_ONLY,
    NO_ROW,
    PUBLIC_TUBERS,
    REORGANISED_TUBERS,
    TINY_INTRINSICS,
    frame_pixels,
    tuber_mask,
    write_png,
)

from corepp import layout
from corepp.camera import D405_1280x720, Intrinsics, save_intrinsics
from corepp.data import (
    detect_layout,
    load_frame_images,
    load_mesh,
    load_partial_cloud,
    load_points,
    load_poses,
    load_sdf_samples,
    open_dataset,
    read_ply_vertices,
    write_points_ply,
)
from corepp.errors import CoreppError


@contextlib.contextmanager
def _raises_naming(path: Path, *fragments: str) -> Iterator[pytest.ExceptionInfo[CoreppError]]:
    """Expect a CoreppError whose message names ``path`` and contains every fragment."""
    with pytest.raises(CoreppError) as info:
        yield info
    message = str(info.value)
    assert str(path) in message, message
    for fragment in fragments:
        assert fragment in message, message


# --------------------------------------------------------------------------------------------- layout detection


def test_detects_both_layouts(tiny_public: Path, tiny_reorganised: Path) -> None:
    assert detect_layout(tiny_public) == "public"
    assert detect_layout(tiny_reorganised) == "reorganised"
    assert open_dataset(tiny_public).layout == "public"
    assert open_dataset(str(tiny_reorganised)).layout == "reorganised"


def test_folder_in_neither_layout_is_one_clear_error(tmp_path: Path) -> None:
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "a.png").write_bytes(b"x")
    with _raises_naming(tmp_path / "photos", "1_rgbd/1_image", "ground_truth.csv", "split.json",
                        "realsense/color", "laser/fruit.ply"):
        open_dataset(tmp_path / "photos")
    with _raises_naming(tmp_path / "nowhere", "does not exist"):
        open_dataset(tmp_path / "nowhere")
    with _raises_naming(tmp_path / "photos" / "a.png", "not a dataset folder"):
        open_dataset(tmp_path / "photos" / "a.png")


def test_sub_folder_of_a_public_dataset_points_to_its_root(tiny_public: Path) -> None:
    with _raises_naming(tiny_public / "1_rgbd", f"open {tiny_public.resolve()} instead"):
        open_dataset(tiny_public / "1_rgbd")


# --------------------------------------------------------------------------------------------- public listing


def test_public_lists_tubers_in_natural_order_with_their_ground_truth(tiny_public: Path) -> None:
    ds = open_dataset(tiny_public)
    ids = [t.tuber_id for t in ds.tubers()]
    assert ids == ["M-1", "R1-1", "R1-2", "R1-10", "R2-1", NO_ROW]  # R1-10 after R1-2; csv-only row absent
    assert CSV_ONLY not in ids
    assert len(ds) == sum(len(spec[2]) for spec in PUBLIC_TUBERS.values()) + 1
    t = ds.tuber("R1-10")
    assert (t.split, t.cultivar, t.volume_ml, t.volume_water_ml) == ("test", "Corolle", 95.25, 97.0)
    assert (t.weight_g, t.length_mm, t.width_mm, t.depth_mm) == (102.0, 72.0, 52.0, 42.0)
    assert t.mesh_path == layout.mesh_path(tiny_public, "R1-10")
    assert t.gt_points_path == layout.gt_points_path(tiny_public, "R1-10")
    excluded = ds.tuber("R2-1")
    assert (excluded.split, excluded.volume_ml, excluded.mesh_path, excluded.volume_water_ml) == ("", None, None, 80.0)
    assert ds.tuber("M-1").frames == ()  # a mesh without frames is still a tuber (decoder training)
    orphan = ds.tuber(NO_ROW)
    assert (orphan.split, orphan.cultivar, orphan.volume_ml, len(orphan.frames)) == ("", "", None, 1)
    assert ds.intrinsics == TINY_INTRINSICS
    assert ds.intrinsics_path == layout.intrinsics_path(tiny_public)
    assert ds.cultivars == ["Corolle", "Kitahime", "Sayaka"]


def test_public_frames_are_sorted_by_vertical_position_and_carry_metadata(tiny_public: Path) -> None:
    ds = open_dataset(tiny_public)
    frames = ds.frames(tuber_id="R1-1")
    assert [f.frame_key for f in frames] == ["045", "120", "300"]
    assert [f.vertical_px for f in frames] == [45, 120, 300]
    for f in frames:
        assert (f.tuber_id, f.split, f.cultivar, f.intrinsics) == ("R1-1", "train", "Sayaka", TINY_INTRINSICS)
        assert f.rgb_path == layout.rgb_path(tiny_public, "R1-1", f.frame_key)
        assert f.depth_path == layout.depth_path(tiny_public, "R1-1", f.frame_key)
        assert f.mask_path is None  # the mask is the RGBA alpha
        assert f.pcd_path == layout.pcd_path(tiny_public, "R1-1", f.frame_key)
    assert ds.frames(tuber_id="R1-10")[0].pcd_path is None  # no partial cloud written for that tuber
    assert [f.name for f in ds] == [f.name for f in ds.frames()]


def test_pose_sidecar_is_exposed_per_frame(tiny_public: Path) -> None:
    ds = open_dataset(tiny_public)
    frames = {f.frame_key: f for f in ds.frames(tuber_id="R1-1")}
    written = json.loads(layout.pose_path(tiny_public, "R1-1").read_text())["frames"]
    for key, pose in written.items():
        got = frames[key].pose_mesh_to_camera
        assert isinstance(got, np.ndarray) and got.shape == (4, 4) and got.dtype == np.float64
        np.testing.assert_array_equal(got, np.asarray(pose))
    assert all(f.pose_mesh_to_camera is None for f in ds.frames(tuber_id="R1-10"))  # real recordings: no poses


def test_selection_by_split_cultivar_and_tuber(tiny_public: Path) -> None:
    ds = open_dataset(tiny_public)
    assert [t.tuber_id for t in ds.tubers(split="train")] == ["M-1", "R1-1"]
    assert [t.tuber_id for t in ds.tubers(split=["val", "test"])] == ["R1-2", "R1-10"]
    assert all(f.split == "test" for f in ds.frames(split="test")) and len(ds.frames(split="test")) == 2
    # Excluded / unassigned tubers are listed but never selected by a split filter.
    by_split = sum(len(ds.tubers(split=s)) for s in ("train", "val", "test"))
    assert by_split == len(ds.tubers()) - 2
    assert [t.tuber_id for t in ds.tubers(cultivar="sayaka")] == ["M-1", "R1-1", "R2-1"]
    assert [t.tuber_id for t in ds.tubers(split="train", cultivar=["Sayaka", "Corolle"])] == ["M-1", "R1-1"]
    assert ds.tubers(split="test", cultivar="Kitahime") == []  # known cultivar, none in that split
    assert [f.tuber_id for f in ds.frames(tuber_id=["R1-2", "R1-10"])] == ["R1-2", "R1-10", "R1-10"]
    with pytest.raises(CoreppError, match="unknown split"):
        ds.tubers(split="validation")
    with pytest.raises(CoreppError, match="unknown cultivar"):
        ds.frames(cultivar="Russet")


def test_unknown_tuber_id_is_a_clear_error(tiny_public: Path) -> None:
    ds = open_dataset(tiny_public)
    with _raises_naming(tiny_public, "no tuber 'R1-3'", "did you mean"):
        ds.tuber("R1-3")
    with pytest.raises(CoreppError, match="no tuber 'nope'"):
        ds.frames(tuber_id="nope")


def test_require_ground_truth_names_the_tuber_and_the_missing_file_and_column(tiny_public: Path) -> None:
    ds = open_dataset(tiny_public)
    assert len(ds.frames(split="train", require_ground_truth=True)) == 3
    assert len(ds.tubers(split=["train", "test"], require_ground_truth=True)) == 3
    with pytest.raises(CoreppError) as err:
        ds.frames(require_ground_truth=True)
    message = str(err.value)
    assert f"R2-1: no ground-truth mesh (expected {layout.mesh_path(tiny_public, 'R2-1')})" in message
    assert "R2-1: no mesh volume" in message and "volume_metashape" in message
    assert f"{NO_ROW}: no mesh volume" in message
    assert "R1-1" not in message
    layout.mesh_path(tiny_public, "R1-10").unlink()
    with _raises_naming(layout.mesh_path(tiny_public, "R1-10"), "R1-10: no ground-truth mesh"):
        open_dataset(tiny_public).frames(split="test", require_ground_truth=True)


def test_missing_intrinsics_fall_back_to_d405_with_a_warning(tiny_public: Path, caplog) -> None:
    layout.intrinsics_path(tiny_public).unlink()
    with caplog.at_level(logging.WARNING, logger="corepp.data"):
        ds = open_dataset(tiny_public)
    assert ds.intrinsics == D405_1280x720 and ds.intrinsics_path is None
    assert any("D405" in r.message and "intrinsics" in r.message for r in caplog.records)
    # ... and the 64x48 frames then fail to load with a message saying why.
    with _raises_naming(ds.frames()[0].rgb_path, "64x48", "1280x720"):
        ds.frames()[0].load()


# --------------------------------------------------------------------------------------------------- laziness


def test_listing_reads_no_image(tiny_public: Path, tiny_reorganised: Path, monkeypatch) -> None:
    # Turn every image into garbage: listing must not notice (it reads names, not pixels)...
    for root in (tiny_public, tiny_reorganised):
        for path in list(root.rglob("*.png")) + list(root.rglob("*.npy")):
            path.write_bytes(b"not an image")
    # ... and must not even try to decode one.
    def forbidden(*_a, **_k):
        raise AssertionError("an image was decoded while listing")

    monkeypatch.setattr(cv2, "imdecode", forbidden)
    monkeypatch.setattr(cv2, "imread", forbidden)
    monkeypatch.setattr(np, "load", forbidden)
    public, reorganised = open_dataset(tiny_public), open_dataset(tiny_reorganised)
    assert len(public) == 8 and len(reorganised) == 3
    monkeypatch.undo()
    with _raises_naming(public.frames()[0].rgb_path, "corrupt"):
        public.frames()[0].load()


def test_listing_ten_thousand_placeholder_files_is_fast(tmp_path: Path) -> None:
    root = tmp_path / "big"
    save_intrinsics(TINY_INTRINSICS, layout.intrinsics_path(root))
    n_tubers, n_frames = 200, 25
    for i in range(n_tubers):
        folder = layout.image_dir(root, f"T-{i}")
        folder.mkdir(parents=True)
        for key in range(n_frames):
            (folder / f"T-{i}_rgb_{key:03d}.png").touch()
            (folder / f"T-{i}_depth_{key:03d}.png").touch()
    start = time.perf_counter()
    ds = open_dataset(root)
    elapsed = time.perf_counter() - start
    assert len(ds) == n_tubers * n_frames  # 10,000 files listed
    assert elapsed < 1.5, f"listing 10k files took {elapsed:.2f} s"


# -------------------------------------------------------------------------------------------- re-organised


def test_reorganised_lists_and_loads(tiny_reorganised: Path) -> None:
    ds = open_dataset(tiny_reorganised)
    assert [t.tuber_id for t in ds.tubers()] == list(REORGANISED_TUBERS)
    assert ds.intrinsics == TINY_INTRINSICS and ds.intrinsics_path == tiny_reorganised / "intrinsic.json"
    for tuber_id, (split, cultivar, keys, vol) in REORGANISED_TUBERS.items():
        t = ds.tuber(tuber_id)
        assert (t.split, t.cultivar, t.volume_ml) == (split, cultivar, float(vol))
        assert t.mesh_path is None and t.gt_points_path == tiny_reorganised / tuber_id / "laser" / "fruit.ply"
        assert t.sdf_samples_path == tiny_reorganised / tuber_id / "laser" / "samples.npz"
        assert [f.frame_key for f in t.frames] == sorted(keys, key=int)
    assert [t.tuber_id for t in ds.tubers(split="test")] == ["R1-2"]
    frame = ds.frames(tuber_id="R1-1")[0]
    assert frame.mask_path is not None and frame.depth_path.suffix == ".npy"
    images = frame.load()
    rgb, depth, mask = frame_pixels(seed=1)  # R1-1's second key on disk ("045") was written with seed 1
    np.testing.assert_array_equal(images.rgb, rgb)
    np.testing.assert_array_equal(images.depth_mm, depth)
    np.testing.assert_array_equal(images.mask, mask)
    assert ds.tuber("R1-1").load_gt_points().shape == (200, 3)
    pos, neg = load_sdf_samples(ds.tuber("R1-2").sdf_samples_path)
    assert pos.shape == neg.shape == (50, 4) and pos.dtype == np.float32
    ds.tubers(require_ground_truth=True)  # points + volumes present: no error
    (tiny_reorganised / "R1-2" / "laser" / "fruit.ply").unlink()
    with _raises_naming(tiny_reorganised / "R1-2" / "laser" / "fruit.ply", "R1-2: no ground-truth points"):
        open_dataset(tiny_reorganised).tubers(require_ground_truth=True)


def test_reorganised_without_intrinsics_uses_per_tuber_json_or_d405(tiny_reorganised: Path, caplog) -> None:
    (tiny_reorganised / "intrinsic.json").unlink()
    with caplog.at_level(logging.WARNING, logger="corepp.data"):
        assert open_dataset(tiny_reorganised).intrinsics == D405_1280x720
    assert any("D405" in r.message for r in caplog.records)
    other = Intrinsics(width=64, height=48, fx=70.0, fy=70.0, cx=32.0, cy=24.0, depth_scale=999.9)
    save_intrinsics(other, tiny_reorganised / "R1-2" / "realsense" / "intrinsic.json")
    ds = open_dataset(tiny_reorganised)
    assert ds.intrinsics == other and all(f.intrinsics == other for f in ds.frames())


def test_split_json_wins_and_csv_split_is_the_fallback(tiny_reorganised: Path) -> None:
    (tiny_reorganised / "split.json").write_text(json.dumps({"train": [], "val": ["R1-1"], "test": []}))
    ds = open_dataset(tiny_reorganised)
    assert (ds.tuber("R1-1").split, ds.tuber("R1-2").split) == ("val", "")
    (tiny_reorganised / "split.json").write_text(json.dumps({"train": ["R1-1"], "test": ["R1-1"]}))
    with _raises_naming(tiny_reorganised / "split.json", "'R1-1' is in both"):
        open_dataset(tiny_reorganised)


# ---------------------------------------------------------------------------------------- frame image checks


def test_public_frame_loads_as_rgb_uint16_and_bool(tiny_public: Path) -> None:
    frame = open_dataset(tiny_public).frames(tuber_id="R1-1")[0]
    images = load_frame_images(frame.rgb_path, frame.depth_path, mask_path=frame.mask_path, intrinsics=frame.intrinsics)
    rgb, depth, mask = frame_pixels(seed=1)  # "045" is R1-1's second key in PUBLIC_TUBERS
    assert images.rgb.dtype == np.uint8 and images.rgb.shape == (48, 64, 3)
    assert tuple(images.rgb[0, 0]) == (255, 0, 0)  # RGB, not OpenCV's BGR
    np.testing.assert_array_equal(images.rgb, rgb)
    assert images.depth_mm.dtype == np.uint16 and images.mask.dtype == bool
    np.testing.assert_array_equal(images.depth_mm, depth)
    np.testing.assert_array_equal(images.mask, tuber_mask())


def _public_frame(root: Path):
    return open_dataset(root).frames(tuber_id="R1-1")[0]


def _reorganised_frame(root: Path):
    return open_dataset(root).frames(tuber_id="R1-1")[0]


@pytest.mark.parametrize("which", ["rgb_path", "depth_path"])
def test_missing_image_file_is_named(tiny_public: Path, which: str) -> None:
    frame = _public_frame(tiny_public)
    getattr(frame, which).unlink()
    with _raises_naming(getattr(frame, which), "missing"):
        frame.load()


def test_missing_mask_file_is_named(tiny_reorganised: Path) -> None:
    frame = _reorganised_frame(tiny_reorganised)
    frame.mask_path.unlink()
    with _raises_naming(frame.mask_path, "missing"):
        frame.load()


@pytest.mark.parametrize(
    "damage, fragment",
    [
        (lambda p: p.write_bytes(b"\x00garbage" * 10), "corrupt or not an image"),
        (lambda p: p.write_bytes(p.read_bytes()[: len(p.read_bytes()) // 2]), "truncated"),
        (lambda p: p.write_bytes(p.read_bytes()[:-12]), "truncated"),
        (lambda p: p.write_bytes(b""), "empty"),
    ],
    ids=["garbage", "half", "no-iend", "empty"],
)
@pytest.mark.parametrize("which", ["rgb_path", "depth_path"])
def test_corrupt_or_truncated_png_is_named(tiny_public: Path, which: str, damage, fragment: str) -> None:
    frame = _public_frame(tiny_public)
    damage(getattr(frame, which))
    with _raises_naming(getattr(frame, which), fragment):
        frame.load()


def test_corrupt_mask_and_npy_are_named(tiny_reorganised: Path) -> None:
    frame = _reorganised_frame(tiny_reorganised)
    frame.mask_path.write_bytes(b"garbage")
    with _raises_naming(frame.mask_path, "corrupt"):
        frame.load()
    frame = _reorganised_frame(tiny_reorganised)
    frame.depth_path.write_bytes(b"\x93NUMPY garbage")
    with _raises_naming(frame.depth_path, "cannot be read"):
        frame.load()


def test_rgb_without_alpha_and_without_mask_file(tiny_public: Path, tiny_reorganised: Path) -> None:
    frame = _public_frame(tiny_public)
    rgb, _, _ = frame_pixels(seed=1)
    write_png(frame.rgb_path, rgb)  # 3 channels: the mask is gone
    with _raises_naming(frame.rgb_path, "no alpha channel"):
        frame.load()
    frame = _reorganised_frame(tiny_reorganised)
    frame.mask_path.unlink()
    frame = _reorganised_frame(tiny_reorganised)  # re-listed: now without a mask file
    assert frame.mask_path is None
    with _raises_naming(frame.rgb_path, "no alpha channel"):
        frame.load()


def test_rgb_must_be_8_bit_colour(tiny_public: Path) -> None:
    frame = _public_frame(tiny_public)
    write_png(frame.rgb_path, np.zeros((48, 64), np.uint8))
    with _raises_naming(frame.rgb_path, "3 or 4 channels"):
        frame.load()
    write_png(frame.rgb_path, np.zeros((48, 64, 4), np.uint16))
    with _raises_naming(frame.rgb_path, "8-bit"):
        frame.load()


@pytest.mark.parametrize(
    "depth",
    [np.full((48, 64), 200, np.uint8), np.full((48, 64, 3), 300, np.uint16)],
    ids=["8-bit", "3-channel"],
)
def test_depth_png_must_be_16_bit_single_channel(tiny_public: Path, depth: np.ndarray) -> None:
    frame = _public_frame(tiny_public)
    write_png(frame.depth_path, depth)
    with _raises_naming(frame.depth_path, "16-bit single-channel"):
        frame.load()


@pytest.mark.parametrize(
    "value, fragment",
    [(np.nan, "NaN"), (-5.0, "negative"), (0.3, "whole millimetres"), (70000.0, "16-bit")],
    ids=["nan", "negative", "metres", "too-far"],
)
def test_bad_depth_npy_values(tiny_reorganised: Path, value: float, fragment: str) -> None:
    frame = _reorganised_frame(tiny_reorganised)
    depth = np.full((48, 64), 300.0)
    depth[10, 10] = value
    np.save(frame.depth_path, depth)
    with _raises_naming(frame.depth_path, fragment):
        frame.load()


def test_whole_millimetre_float_npy_is_accepted(tiny_reorganised: Path) -> None:
    frame = _reorganised_frame(tiny_reorganised)
    np.save(frame.depth_path, np.full((48, 64), 301.0, np.float32))
    depth = frame.load().depth_mm
    assert depth.dtype == np.uint16 and int(depth[0, 0]) == 301
    np.save(frame.depth_path, np.zeros((48, 64, 2), np.uint16))
    with _raises_naming(frame.depth_path, "single-channel"):
        frame.load()


def test_size_mismatches_are_named(tiny_public: Path, tiny_reorganised: Path) -> None:
    frame = _public_frame(tiny_public)
    write_png(frame.depth_path, np.zeros((40, 64), np.uint16))
    with _raises_naming(frame.depth_path, "depth is 64x40", "is 64x48"):
        frame.load()
    frame = _reorganised_frame(tiny_reorganised)
    write_png(frame.mask_path, np.zeros((48, 60), np.uint8))
    with _raises_naming(frame.mask_path, "mask is 60x48"):
        frame.load()


def test_image_size_must_match_intrinsics(tiny_public: Path) -> None:
    save_intrinsics(TINY_INTRINSICS.scaled(2.0), layout.intrinsics_path(tiny_public))
    frame = _public_frame(tiny_public)
    with _raises_naming(frame.rgb_path, "image is 64x48", "intrinsics are for 128x96"):
        frame.load()


def test_zero_one_masks_are_not_read_as_empty(tiny_reorganised: Path) -> None:
    frame = _reorganised_frame(tiny_reorganised)
    write_png(frame.mask_path, tuber_mask().astype(np.uint8))  # 0/1 instead of 0/255
    np.testing.assert_array_equal(frame.load().mask, tuber_mask())


# ------------------------------------------------------------------------------------------ tables and JSONs


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (lambda s: s.replace("R1-2,", "R1-1,", 1), "label 'R1-1' already on line 2"),
        (lambda s: s.replace("141.5", "lots", 1), "column volume_metashape is 'lots'"),
        (lambda s: s.replace(",val,", ",holdout,", 1), "split 'holdout'"),
        (lambda s: s.replace("label,", "name,", 1), "no 'label' column"),
    ],
    ids=["duplicate", "not-a-number", "bad-split", "no-label"],
)
def test_bad_ground_truth_csv_is_named(tiny_public: Path, edit, fragment: str) -> None:
    csv_path = tiny_public / layout.GROUND_TRUTH_CSV
    csv_path.write_text(edit(csv_path.read_text()))
    with _raises_naming(csv_path, fragment):
        open_dataset(tiny_public)


def test_bad_pose_sidecar_is_named(tiny_public: Path) -> None:
    path = layout.pose_path(tiny_public, "R1-1")
    doc = json.loads(path.read_text())
    assert set(load_poses(path, tuber_id="R1-1")) == set(doc["frames"])
    doc["frames"]["045"] = [[1, 0, 0], [0, 1, 0], [0, 0, 1]]
    path.write_text(json.dumps(doc))
    with _raises_naming(path, "frame '045'", "4x4"):
        open_dataset(tiny_public)
    path.write_text(json.dumps({"tuber_id": "R1-2", "frames": {}}))
    with _raises_naming(path, "for tuber 'R1-2'"):
        open_dataset(tiny_public)
    path.write_text("{not json")
    with _raises_naming(path, "not a pose JSON"):
        open_dataset(tiny_public)


def test_bad_intrinsics_json_is_named(tiny_public: Path) -> None:
    path = layout.intrinsics_path(tiny_public)
    path.write_text('{"width": 64}')
    with _raises_naming(path, "not an Open3D intrinsics JSON"):
        open_dataset(tiny_public)


# ------------------------------------------------------------------------------------------------- 3D files


def test_load_mesh_checks(tiny_public: Path, tmp_path: Path) -> None:
    mesh = open_dataset(tiny_public).tuber("R1-1").load_mesh()
    assert mesh.is_watertight and len(mesh.faces) == 320
    assert mesh.volume == pytest.approx(4 / 3 * np.pi * 0.03**3, rel=0.05)  # metres
    with _raises_naming(tmp_path / "none.obj", "missing"):
        load_mesh(tmp_path / "none.obj")
    (tmp_path / "empty.obj").write_text("")
    with _raises_naming(tmp_path / "empty.obj", "no faces"):
        load_mesh(tmp_path / "empty.obj")
    (tmp_path / "junk.obj").write_bytes(b"\x89\x00\xff garbage \x00" * 50)
    with _raises_naming(tmp_path / "junk.obj"):
        load_mesh(tmp_path / "junk.obj")
    (tmp_path / "nan.obj").write_text("v 0 0 0\nv 1 0 0\nv 0 nan 0\nf 1 2 3\n")
    with _raises_naming(tmp_path / "nan.obj"):
        load_mesh(tmp_path / "nan.obj")


def test_textured_obj_split_along_uv_seams_is_merged_watertight(tmp_path: Path) -> None:
    import trimesh

    cube = trimesh.creation.box(extents=(0.05, 0.04, 0.03))
    lines = [f"v {x} {y} {z}" for x, y, z in cube.vertices]
    lines += [f"vt {i / 100:.2f} {i / 50:.2f}" for i in range(3 * len(cube.faces))]  # a UV per corner
    lines += [f"f {a + 1}/{3 * i + 1} {b + 1}/{3 * i + 2} {c + 1}/{3 * i + 3}"
              for i, (a, b, c) in enumerate(cube.faces)]
    (tmp_path / "tex.obj").write_text("\n".join(lines) + "\n")
    mesh = load_mesh(tmp_path / "tex.obj")
    assert mesh.is_watertight and mesh.volume == pytest.approx(0.05 * 0.04 * 0.03)


def test_clean_mesh_with_coincident_vertices_is_not_pinched_by_merging(tmp_path: Path) -> None:
    # Two closed tetrahedra whose edges coincide in space but not in connectivity (what marching cubes makes
    # where two sheets touch): watertight as stored; merging vertices would give an edge with four faces.
    tet = np.array([[0, 0, 0], [0.01, 0, 0], [0, 0.01, 0], [0, 0, 0.01]])
    other = tet * [1, -1, -1]  # rotated 180 degrees about x: shares the edge (0,0,0)-(0.01,0,0) in space
    faces = np.array([[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]])
    lines = [f"v {x} {y} {z}" for x, y, z in np.vstack([tet, other])]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in faces]
    lines += [f"f {a + 5} {b + 5} {c + 5}" for a, b, c in faces]
    (tmp_path / "pinch.obj").write_text("\n".join(lines) + "\n")
    mesh = load_mesh(tmp_path / "pinch.obj")
    assert len(mesh.vertices) == 8 and mesh.is_watertight
    assert mesh.volume == pytest.approx(2 * 0.01**3 / 6)


def test_points_ply_round_trip_is_exact_for_float32_and_deterministic(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    points = rng.normal(0, 0.05, size=(1000, 3)).astype(np.float32)
    colors = rng.integers(0, 256, size=(1000, 3)).astype(np.float64) / 255.0
    a = write_points_ply(tmp_path / "a.ply", points, colors)
    b = write_points_ply(tmp_path / "sub" / "b.ply", points.astype(np.float64), colors)
    assert a.read_bytes() == b.read_bytes()
    got, got_colors = load_partial_cloud(a)
    assert got.dtype == np.float64 and got.shape == (1000, 3)
    np.testing.assert_array_equal(got, points.astype(np.float64))
    np.testing.assert_array_equal(got_colors, colors)
    assert load_partial_cloud(write_points_ply(tmp_path / "c.ply", points))[1] is None
    np.testing.assert_array_equal(load_points(tmp_path / "c.ply"), points)
    d64 = write_points_ply(tmp_path / "d.ply", points.astype(np.float64) / 3, precision="float64")
    np.testing.assert_array_equal(load_points(d64), points.astype(np.float64) / 3)
    with pytest.raises(CoreppError, match="Nx3"):
        write_points_ply(tmp_path / "e.ply", points[:, :2])
    with pytest.raises(CoreppError, match=r"\[0, 1\]"):
        write_points_ply(tmp_path / "e.ply", points, colors * 255)


def test_reads_what_open3d_writes_and_ascii(tmp_path: Path) -> None:
    import open3d as o3d

    rng = np.random.default_rng(1)
    points = rng.normal(0, 0.05, size=(50, 3))
    colors = rng.integers(0, 256, size=(50, 3)) / 255.0
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points))
    cloud.colors = o3d.utility.Vector3dVector(colors)
    for ascii_ in (False, True):
        path = tmp_path / f"o3d_{ascii_}.ply"
        assert o3d.io.write_point_cloud(str(path), cloud, write_ascii=ascii_)
        got, got_colors = load_partial_cloud(path)
        np.testing.assert_allclose(got, points, atol=0 if not ascii_ else 1e-6)
        np.testing.assert_allclose(got_colors, colors, atol=1e-9)


def test_reads_big_endian_and_mesh_plys(tmp_path: Path) -> None:
    import trimesh

    points = np.array([[0.1, -0.2, 0.3], [1.5, 2.5, -3.5]], dtype=">f4")
    header = b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty float x\nproperty float y\n"
    header += b"property float z\nproperty uchar red\nproperty uchar green\nproperty uchar blue\nend_header\n"
    body = b"".join(p.tobytes() + bytes([255, 0, 51]) for p in points)
    (tmp_path / "be.ply").write_bytes(header + body)
    got, colors = load_partial_cloud(tmp_path / "be.ply")
    np.testing.assert_array_equal(got, points.astype(np.float64))
    np.testing.assert_allclose(colors, [[1.0, 0.0, 0.2]] * 2)
    sphere = trimesh.creation.icosphere(subdivisions=1, radius=0.03)
    for encoding in ("binary", "ascii"):
        path = tmp_path / f"mesh_{encoding}.ply"
        path.write_bytes(sphere.export(file_type="ply", encoding=encoding))
        np.testing.assert_allclose(load_points(path), sphere.vertices, atol=1e-7)


def test_bad_point_clouds_are_named(tmp_path: Path) -> None:
    good = write_points_ply(tmp_path / "good.ply", np.ones((10, 3)))
    cases = {
        "missing.ply": None,
        "notply.ply": b"hello world",
        "noend.ply": b"ply\nformat binary_little_endian 1.0\nelement vertex 3\n",
        "short.ply": good.read_bytes()[:-5],
        "empty.ply": b"ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                     b"property float z\nend_header\n",
        "nan.ply": b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float y\n"
                   b"property float z\nend_header\nnan 0 0\n",
    }
    fragments = {"missing.ply": "missing", "notply.ply": "not a PLY", "noend.ply": "end_header",
                 "short.ply": "truncated", "empty.ply": "empty", "nan.ply": "NaN"}
    for name, data in cases.items():
        if data is not None:
            (tmp_path / name).write_bytes(data)
        with _raises_naming(tmp_path / name, fragments[name]):
            load_points(tmp_path / name)
    assert read_ply_vertices(good)["x"].dtype == np.float32


def test_bad_sdf_samples_are_named(tmp_path: Path) -> None:
    np.savez(tmp_path / "s.npz", pos=np.zeros((5, 4)))
    with _raises_naming(tmp_path / "s.npz", "'neg'"):
        load_sdf_samples(tmp_path / "s.npz")
    (tmp_path / "t.npz").write_bytes(b"garbage")
    with _raises_naming(tmp_path / "t.npz", "cannot be read"):
        load_sdf_samples(tmp_path / "t.npz")


def test_partial_cloud_of_fixture_matches_its_frame(tiny_public: Path) -> None:
    from corepp.camera import depth_to_points

    frame = _public_frame(tiny_public)
    images = frame.load()
    points, colors = load_partial_cloud(frame.pcd_path)
    expected, expected_colors = depth_to_points(images.depth_mm, frame.intrinsics, images.mask, images.rgb)
    np.testing.assert_allclose(points, expected, rtol=0, atol=1e-7)
    np.testing.assert_array_equal(colors, expected_colors)

