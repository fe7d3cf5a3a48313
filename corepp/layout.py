"""Where every file of the public 3DPotatoTwin layout lives (the dataset of the paper's section 2.1; the README's
"Synthetic harvester recordings" section lists the files corepp writes in it).

The reader (:mod:`corepp.data`) and the writer (:mod:`corepp.synth`) both build paths here, so what we write
is what we read. ``NNN`` in a frame's file names is the tuber's vertical pixel position (row of its centre);
it is kept as the string found on disk (``frame_key``) because real names may be zero-padded or not.

Public layout::

    <root>/ground_truth.csv
    <root>/1_rgbd/0_camera_intrinsics/realsense_d405_camera_intrinsic.json
    <root>/1_rgbd/1_image/<id>/<id>_rgb_<NNN>.png     RGBA, alpha = mask of the marked tuber
    <root>/1_rgbd/1_image/<id>/<id>_depth_<NNN>.png   uint16 depth in mm, 0 = none
    <root>/1_rgbd/2_pcd/<id>/<id>_pcd_<NNN>.ply       partial cloud (camera frame, metres, RGB)
    <root>/1_rgbd/3_pose/<id>/<id>_poses.json         ours, synthetic only: true mesh->camera poses
    <root>/2_sfm/1_mesh/<id>/<id>.obj                 ground-truth mesh, metres
    <root>/2_sfm/2_pcd/<id>/<id>_20000.ply            20,000 points sampled on that mesh
"""

from __future__ import annotations

import re
from pathlib import Path

GROUND_TRUTH_CSV = "ground_truth.csv"
INTRINSICS_JSON = Path("1_rgbd/0_camera_intrinsics/realsense_d405_camera_intrinsic.json")
IMAGE_DIR = Path("1_rgbd/1_image")
PCD_DIR = Path("1_rgbd/2_pcd")
POSE_DIR = Path("1_rgbd/3_pose")
MESH_DIR = Path("2_sfm/1_mesh")
GT_PCD_DIR = Path("2_sfm/2_pcd")

# Columns of ground_truth.csv in the public dataset, in order.
GROUND_TRUTH_COLUMNS = [
    "label", "unique_id", "ros_bag_name", "measurement_day", "split", "field_center_latitude",
    "field_center_longitude", "cultivar", "pin_color", "weight_g_inctack", "x1_length_mm", "x2_width_mm",
    "x3_depth_mm", "x1_circ_cm", "x2_circ_cm", "volume_ml", "volume_metashape", "note",
]

RGB_PATTERN = re.compile(r"^(?P<id>.+)_rgb_(?P<key>\d+)\.png$")


def intrinsics_path(root: Path) -> Path:
    return root / INTRINSICS_JSON


def image_dir(root: Path, tuber_id: str) -> Path:
    return root / IMAGE_DIR / tuber_id


def rgb_path(root: Path, tuber_id: str, frame_key: str) -> Path:
    return image_dir(root, tuber_id) / f"{tuber_id}_rgb_{frame_key}.png"


def depth_path(root: Path, tuber_id: str, frame_key: str) -> Path:
    return image_dir(root, tuber_id) / f"{tuber_id}_depth_{frame_key}.png"


def pcd_path(root: Path, tuber_id: str, frame_key: str) -> Path:
    return root / PCD_DIR / tuber_id / f"{tuber_id}_pcd_{frame_key}.ply"


def pose_path(root: Path, tuber_id: str) -> Path:
    return root / POSE_DIR / tuber_id / f"{tuber_id}_poses.json"


def mesh_path(root: Path, tuber_id: str) -> Path:
    return root / MESH_DIR / tuber_id / f"{tuber_id}.obj"


def gt_points_path(root: Path, tuber_id: str) -> Path:
    return root / GT_PCD_DIR / tuber_id / f"{tuber_id}_20000.ply"


def frame_key_for(vertical_px: float) -> str:
    """The ``NNN`` used in file names for a tuber centred at image row ``vertical_px`` (zero-padded to 3)."""
    return f"{int(round(vertical_px)):03d}"
