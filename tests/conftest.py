"""Shared test fixtures: tiny hand-made datasets in both layouts (64x48 images, matching intrinsics).

Every fixture builds fresh files under pytest's ``tmp_path``, so tests may break or delete them freely.
The builders are plain functions (``build_public``, ``build_reorganised``) so a test can also build a variant.

What the tiny datasets contain is listed in ``PUBLIC_TUBERS`` / ``REORGANISED_TUBERS`` below; tests compare
against these tables rather than repeating magic numbers.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from corepp import layout
from corepp.camera import Intrinsics, depth_to_points, save_intrinsics

WIDTH, HEIGHT = 64, 48
TINY_INTRINSICS = Intrinsics(width=WIDTH, height=HEIGHT, fx=60.0, fy=61.0, cx=31.5, cy=23.25)

# id -> (split column, cultivar, frame keys as on disk, has mesh, volume_metashape, volume_ml, has pose sidecar)
PUBLIC_TUBERS: dict[str, tuple[str, str, tuple[str, ...], bool, str, str, bool]] = {
    "R1-1": ("train", "Sayaka", ("300", "045", "120"), True, "141.5", "139", True),
    "R1-2": ("val", "Kitahime", ("200",), True, "120.0", "118", False),
    "R1-10": ("test", "Corolle", ("350", "100"), True, "95.25", "97", False),
    "R2-1": ("exclude", "Sayaka", ("050",), False, "", "80", False),  # excluded, no mesh, no mesh volume
    "M-1": ("train", "Sayaka", (), True, "150", "151", False),  # a mesh but no frames: decoder training only
}
CSV_ONLY = "R9-9"  # a ground_truth.csv row with no files on disk: not listed
NO_ROW = "X-1"  # an image folder without a csv row: split "" and cultivar ""

# id -> (split, cultivar, frame keys, volume_metashape)
REORGANISED_TUBERS: dict[str, tuple[str, str, tuple[str, ...], str]] = {
    "R1-1": ("train", "Sayaka", ("300", "045"), "141.5"),
    "R1-2": ("test", "Corolle", ("200",), "95.25"),
}


def tuber_mask(shape: tuple[int, int] = (HEIGHT, WIDTH)) -> np.ndarray:
    """The (bool) mask every fixture frame uses: an ellipse in the middle of the image."""
    rows, cols = np.mgrid[: shape[0], : shape[1]]
    return ((cols - shape[1] / 2) / 12.0) ** 2 + ((rows - shape[0] / 2) / 8.0) ** 2 <= 1.0


def frame_pixels(seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Deterministic ``(rgb HxWx3 uint8, depth_mm HxW uint16, mask HxW bool)`` of one fixture frame.

    Pixel (0, 0) is pure red (255, 0, 0) in RGB, to catch a BGR/RGB swap; the last row has no depth (0).
    """
    rng = np.random.default_rng(seed)
    rgb = rng.integers(0, 256, size=(HEIGHT, WIDTH, 3), dtype=np.uint8)
    rgb[0, 0] = (255, 0, 0)
    mask = tuber_mask()
    depth = np.full((HEIGHT, WIDTH), 345, dtype=np.uint16)
    depth[mask] = 300 + rng.integers(0, 20, size=int(mask.sum()), dtype=np.uint16)
    depth[-1, :] = 0
    return rgb, depth, mask


def write_png(path: Path, image: np.ndarray) -> None:
    """Write an image given in RGB(A) order (converted to OpenCV's BGR(A)) or a single-channel image."""
    path.parent.mkdir(parents=True, exist_ok=True)
    if image.ndim == 3 and image.shape[2] == 4:
        image = cv2.cvtColor(image, cv2.COLOR_RGBA2BGRA)
    elif image.ndim == 3:
        image = cv2.cvtColor(image, cv2.COLOR_RGB2BGR)
    assert cv2.imwrite(str(path), image)


def _write_mesh_and_points(mesh_path: Path, points_path: Path) -> None:
    import trimesh

    from corepp.data import write_points_ply

    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.03)
    mesh_path.parent.mkdir(parents=True, exist_ok=True)
    sphere.export(mesh_path)
    write_points_ply(points_path, np.asarray(sphere.vertices))


def build_public(root: Path, *, intrinsics: Intrinsics = TINY_INTRINSICS) -> Path:
    """Write the tiny public-layout dataset described by ``PUBLIC_TUBERS`` (+ ``CSV_ONLY``, ``NO_ROW``)."""
    from corepp.data import write_points_ply

    save_intrinsics(intrinsics, layout.intrinsics_path(root))
    rows = []
    for i, (tuber_id, (split, cultivar, keys, has_mesh, vol, water, pose)) in enumerate(PUBLIC_TUBERS.items()):
        rows.append({"label": tuber_id, "unique_id": f"2023-{i:03d}", "split": split, "cultivar": cultivar,
                     "weight_g_inctack": str(100 + i), "x1_length_mm": str(70 + i), "x2_width_mm": str(50 + i),
                     "x3_depth_mm": str(40 + i), "volume_ml": water, "volume_metashape": vol})
        poses = {}
        for j, key in enumerate(keys):
            rgb, depth, mask = frame_pixels(seed=100 * i + j)
            alpha = np.where(mask, 255, 0).astype(np.uint8)
            write_png(layout.rgb_path(root, tuber_id, key), np.dstack([rgb, alpha]))
            write_png(layout.depth_path(root, tuber_id, key), depth)
            if tuber_id == "R1-1":
                points, colors = depth_to_points(depth, intrinsics, mask, rgb)
                write_points_ply(layout.pcd_path(root, tuber_id, key), points, colors)
            poses[key] = np.eye(4).tolist()
            poses[key][2][3] = 0.3 + 0.01 * j
        if pose:
            path = layout.pose_path(root, tuber_id)
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(json.dumps({"tuber_id": tuber_id, "convention": "opencv", "frames": poses}))
        if has_mesh:
            _write_mesh_and_points(layout.mesh_path(root, tuber_id), layout.gt_points_path(root, tuber_id))
    rows.append({"label": CSV_ONLY, "split": "test", "cultivar": "Corolle", "volume_metashape": "99"})
    rgb, depth, mask = frame_pixels(seed=999)
    write_png(layout.rgb_path(root, NO_ROW, "360"), np.dstack([rgb, np.where(mask, 255, 0).astype(np.uint8)]))
    write_png(layout.depth_path(root, NO_ROW, "360"), depth)
    with (root / layout.GROUND_TRUTH_CSV).open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=layout.GROUND_TRUTH_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    return root


def build_reorganised(root: Path, *, intrinsics: Intrinsics = TINY_INTRINSICS) -> Path:
    """Write the tiny re-organised dataset described by ``REORGANISED_TUBERS`` (split.json, csv, intrinsics)."""
    from corepp.data import write_points_ply

    root.mkdir(parents=True, exist_ok=True)
    save_intrinsics(intrinsics, root / "intrinsic.json")
    splits: dict[str, list[str]] = {"train": [], "val": [], "test": []}
    rows = []
    for i, (tuber_id, (split, cultivar, keys, vol)) in enumerate(REORGANISED_TUBERS.items()):
        splits[split].append(tuber_id)
        rows.append({"label": tuber_id, "cultivar": cultivar, "volume_metashape": vol})
        cam = root / tuber_id / "realsense"
        for j, key in enumerate(keys):
            rgb, depth, mask = frame_pixels(seed=100 * i + j)
            write_png(cam / "color" / f"{tuber_id}_{key}.png", rgb)
            write_png(cam / "masks" / f"{tuber_id}_{key}.png", np.where(mask, 255, 0).astype(np.uint8))
            (cam / "depth").mkdir(parents=True, exist_ok=True)
            np.save(cam / "depth" / f"{tuber_id}_{key}.npy", depth)
        laser = root / tuber_id / "laser"
        write_points_ply(laser / "fruit.ply", np.random.default_rng(i).normal(0, 0.03, size=(200, 3)))
        pos = np.random.default_rng(i).normal(0, 0.03, size=(50, 4))
        np.savez(laser / "samples.npz", pos=pos, neg=-pos)
    (root / "split.json").write_text(json.dumps(splits))
    with (root / layout.GROUND_TRUTH_CSV).open("w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=["label", "cultivar", "volume_metashape"])
        writer.writeheader()
        writer.writerows(rows)
    return root


@pytest.fixture
def tiny_public(tmp_path: Path) -> Path:
    """Root of a fresh tiny public-layout dataset (see ``PUBLIC_TUBERS``); 64x48 frames, ``TINY_INTRINSICS``."""
    return build_public(tmp_path / "public")


@pytest.fixture
def tiny_reorganised(tmp_path: Path) -> Path:
    """Root of a fresh tiny re-organised dataset (see ``REORGANISED_TUBERS``); 64x48 frames."""
    return build_reorganised(tmp_path / "reorganised")


@pytest.fixture(scope="session")
def tiny_assets(tmp_path_factory):
    """A 7-tuber synthetic dataset (5 train / 1 val / 1 test, 3 frames each) with weights trained on it by
    the real training code on the ``smoke`` schedules (see ``tests/tiny_assets.py``); built once per session."""
    from tiny_assets import build_tiny_assets

    return build_tiny_assets(tmp_path_factory.mktemp("tiny_assets"))


# ------------------------------------------------------------------------------------- the real dataset's tables
def real_tables_dir() -> Path:
    """``shared/data/real-tables/``: extracts of the real 3DPotatoTwin tables, as published (CI keeps a copy of
    ``shared/`` beside the clone; a worktree may sit deeper, so every ancestor of the repository is tried)."""
    for parent in Path(__file__).resolve().parents:
        candidate = parent / "shared" / "data" / "real-tables"
        if candidate.is_dir():
            return candidate
    raise FileNotFoundError("shared/data/real-tables/ not found beside the repository (CI keeps a copy there)")


def reference_frame_keys(tables: Path | None = None) -> dict[str, list[str]]:
    """tuber id -> the frame numbers (as written, zero-padded) of the published per-frame results extract."""
    keys: dict[str, list[str]] = {}
    with ((tables or real_tables_dir()) / "reference_results_corepp.csv").open(newline="") as fh:
        for row in csv.DictReader(fh):
            stem = Path(row["file_name"]).stem
            keys.setdefault(row["unique_id"], []).append(stem.rsplit("_", 1)[1])
    return keys


def build_real_tables(root: Path, *, ground_truth: str = "ground_truth.csv", split_json: bool = True,
                      mesh_traits: bool = True, frame_keys: dict[str, list[str]] | None = None,
                      default_keys: tuple[str, ...] = ("200", "360")) -> Path:
    """A public-layout dataset carrying the real tables as published (``ground_truth`` names the copy), with
    tiny frames and a sphere mesh of our own making for every labelled tuber (the extracts have no images).

    ``frame_keys`` gives some tubers their frame names (e.g. the reference's frame numbers, padded or not);
    the others get ``default_keys``. ``split_json`` / ``mesh_traits`` copy those tables to the root.
    """
    tables = real_tables_dir()
    root.mkdir(parents=True, exist_ok=True)
    (root / layout.GROUND_TRUTH_CSV).write_bytes((tables / ground_truth).read_bytes())
    if split_json:
        (root / "split.json").write_bytes((tables / "split.json").read_bytes())
    if mesh_traits:
        (root / "mesh_traits.csv").write_bytes((tables / "mesh_traits.csv").read_bytes())
    save_intrinsics(TINY_INTRINSICS, layout.intrinsics_path(root))
    with (tables / ground_truth).open(newline="") as fh:
        labels = [row["label"] for row in csv.DictReader(fh)]
    for i, label in enumerate(labels):
        for j, key in enumerate((frame_keys or {}).get(label, default_keys)):
            rgb, depth, mask = frame_pixels(seed=1000 + 100 * i + j)
            write_png(layout.rgb_path(root, label, key), np.dstack([rgb, np.where(mask, 255, 0).astype(np.uint8)]))
            write_png(layout.depth_path(root, label, key), depth)
        _write_mesh_and_points(layout.mesh_path(root, label), layout.gt_points_path(root, label))
    return root
