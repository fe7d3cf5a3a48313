"""Typed records the data layer yields: one :class:`Frame` per RGB-D image, one :class:`Tuber` per tuber.

Records are cheap handles: they hold paths and metadata, and read pixels or meshes only when asked
(``frame.load()``, ``tuber.load_mesh()``), so that listing the frames of a 150 GB dataset reads no image.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from corepp.camera import Intrinsics

if TYPE_CHECKING:  # pragma: no cover
    import trimesh


@dataclass(frozen=True)
class FrameImages:
    """The pixels of one frame, as read from disk and checked.

    Attributes:
        rgb: HxWx3 uint8.
        depth_mm: HxW uint16 depth in millimetres, 0 = no depth.
        mask: HxW bool, the marked tuber's pixels.
    """

    rgb: np.ndarray
    depth_mm: np.ndarray
    mask: np.ndarray


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame of one marked tuber.

    Attributes:
        tuber_id: The tuber's id (``label`` in ground_truth.csv, e.g. ``2R3-10``).
        frame_key: ``NNN`` exactly as in the file names.
        vertical_px: The tuber's vertical pixel position (row of its centre), parsed from ``frame_key``.
        cultivar: Cultivar name, or "" when unknown.
        split: ``train``, ``val``, ``test`` or "".
        intrinsics: The camera that took the frame.
        rgb_path, depth_path: The image files (RGBA PNG with the mask in alpha; uint16 depth PNG, or .npy).
        mask_path: A separate mask image (re-organised layout); None when the mask is the RGBA alpha.
        pcd_path: The public partial cloud of this frame, when present.
        pose_mesh_to_camera: 4x4 transform from the ground-truth mesh frame to the camera frame, when known
            (synthetic recordings); None for real recordings.
    """

    tuber_id: str
    frame_key: str
    vertical_px: int
    cultivar: str
    split: str
    intrinsics: Intrinsics
    rgb_path: Path
    depth_path: Path
    mask_path: Path | None = None
    pcd_path: Path | None = None
    pose_mesh_to_camera: np.ndarray | None = field(default=None, compare=False, repr=False)

    @property
    def name(self) -> str:
        """A unique, readable name: ``<tuber>_<NNN>``."""
        return f"{self.tuber_id}_{self.frame_key}"

    def load(self) -> FrameImages:
        """Read and check the frame's images (see :func:`corepp.data.load_frame_images`)."""
        from corepp.data import load_frame_images

        return load_frame_images(self)


@dataclass(frozen=True)
class Tuber:
    """One tuber: its ground truth and its frames.

    Attributes:
        tuber_id: The tuber's id.
        cultivar: Cultivar name, or "".
        split: ``train``, ``val``, ``test`` or "".
        volume_ml: Ground-truth mesh volume (``volume_metashape``; the paper's RMSE is against it), or None.
        volume_water_ml: Water-displacement volume (``volume_ml`` column), or None.
        length_mm, width_mm, depth_mm: Calipered dimensions (``x1_length_mm``...), or None.
        weight_g: Weight including the tack, or None.
        mesh_path: Ground-truth OBJ (public layout), or None when the layout has only points.
        gt_points_path: 20k points on the ground-truth surface, or None.
        frames: The tuber's frames, sorted by vertical position.
        sdf_samples_path: Precomputed DeepSDF samples (re-organised layout's ``laser/samples.npz``), or None.
    """

    tuber_id: str
    cultivar: str
    split: str
    volume_ml: float | None
    volume_water_ml: float | None
    length_mm: float | None
    width_mm: float | None
    depth_mm: float | None
    weight_g: float | None
    mesh_path: Path | None
    gt_points_path: Path | None
    frames: tuple[Frame, ...] = ()
    sdf_samples_path: Path | None = None

    def load_mesh(self) -> "trimesh.Trimesh":
        """Read the ground-truth mesh (metres), checked to be non-empty (see :func:`corepp.data.load_mesh`)."""
        from corepp.data import load_mesh

        if self.mesh_path is None:
            from corepp.errors import CoreppError

            raise CoreppError(f"tuber {self.tuber_id} has no ground-truth mesh")
        return load_mesh(self.mesh_path)

    def load_gt_points(self) -> np.ndarray:
        """Read the ground-truth surface points (Nx3 metres) (see :func:`corepp.data.load_points`)."""
        from corepp.data import load_points

        if self.gt_points_path is None:
            return _sample(self.load_mesh())
        return load_points(self.gt_points_path)


def _sample(mesh: "trimesh.Trimesh", n: int = 20000) -> np.ndarray:
    """Deterministic surface sample used when a layout ships no GT points file."""
    import trimesh

    points, _ = trimesh.sample.sample_surface(mesh, n, seed=0)
    return np.asarray(points)

