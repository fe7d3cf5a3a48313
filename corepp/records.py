"""Typed records the data layer yields: one :class:`Frame` per RGB-D image, one :class:`Tuber` per tuber.

Records are cheap handles: they hold paths and metadata, and read pixels or meshes only when asked
(``frame.load()``, ``tuber.load_mesh()``), so that listing the frames of a 150 GB dataset reads no image.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Literal

import numpy as np

from corepp.camera import Intrinsics

if TYPE_CHECKING:  # pragma: no cover
    import trimesh

    from corepp.data.canonical import CanonicalFrame

#: Which frame GT geometry is returned in: the canonical frame (:mod:`corepp.data.canonical`) or the file's.
GtFrame = Literal["canonical", "file"]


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
        pose_mesh_to_camera: 4x4 transform from the ground-truth *file* frame to the camera frame, when known
            (synthetic recordings); None for real recordings. For the canonical frame that every consumer
            works in, use :meth:`Tuber.pose_canonical_to_camera`.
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

    def load_mesh(self, *, frame: GtFrame = "canonical") -> "trimesh.Trimesh":
        """Read the ground-truth mesh (metres), checked to be non-empty (see :func:`corepp.data.load_mesh`).

        Args:
            frame: ``"canonical"`` (default): in the one canonical frame of ground truth
                (:mod:`corepp.data.canonical`), where the decoder, the metrics and the viewer work.
                ``"file"``: as stored (real files: the structure-from-motion frame).
        """
        from corepp.data import load_mesh

        if self.mesh_path is None:
            from corepp.errors import CoreppError

            raise CoreppError(f"tuber {self.tuber_id} has no ground-truth mesh")
        mesh = load_mesh(self.mesh_path)
        return mesh if frame == "file" else self.canonical_frame().mesh_to_canonical(mesh)

    def load_gt_points(self, *, frame: GtFrame = "canonical") -> np.ndarray:
        """Read the ground-truth surface points (Nx3 metres) (see :func:`corepp.data.load_points`).

        Without a GT cloud on disk, a fixed-seed sample of the mesh stands in for it. ``frame`` as in
        :meth:`load_mesh`.
        """
        points = self._file_gt_points()
        return points if frame == "file" else self.canonical_frame().to_canonical(points)

    def canonical_frame(self) -> "CanonicalFrame":
        """The transform from this tuber's GT file frame into the canonical frame (cached per file version)."""
        source = self.gt_points_path if self.gt_points_path is not None else self.mesh_path
        if source is None:
            from corepp.errors import CoreppError

            raise CoreppError(f"tuber {self.tuber_id} has no ground-truth mesh or points")
        try:
            st = Path(source).stat()
            version = (st.st_mtime_ns, st.st_size)
        except OSError:
            version = (0, 0)  # the reader below names the missing file
        return _canonical_frame_cached(self.gt_points_path, self.mesh_path, version)

    def pose_canonical_to_camera(self, frame: Frame) -> np.ndarray | None:
        """``frame``'s 4x4 pose of the canonical GT frame in the camera frame, or None when it has no pose."""
        if frame.pose_mesh_to_camera is None:
            return None
        return self.canonical_frame().pose_canonical_to(frame.pose_mesh_to_camera)

    def _file_gt_points(self) -> np.ndarray:
        if self.gt_points_path is None and self.mesh_path is None:
            from corepp.errors import CoreppError

            raise CoreppError(f"tuber {self.tuber_id} has no ground-truth mesh or points")
        return _read_file_gt_points(self.gt_points_path, self.mesh_path)


def _read_file_gt_points(points_path: Path | None, mesh_path: Path | None) -> np.ndarray:
    """The GT surface points in the file's frame: the GT cloud, or a fixed-seed sample of the mesh."""
    from corepp.data.geometry import load_mesh, load_points

    return load_points(points_path) if points_path is not None else _sample(load_mesh(mesh_path))


@functools.lru_cache(maxsize=4096)
def _canonical_frame_cached(points_path: Path | None, mesh_path: Path | None, version: tuple[int, int]) -> "CanonicalFrame":
    from corepp.data.canonical import canonical_frame

    return canonical_frame(_read_file_gt_points(points_path, mesh_path))


def _sample(mesh: "trimesh.Trimesh") -> np.ndarray:
    """Deterministic surface sample used when a layout ships no GT points file."""
    import trimesh

    from corepp.data.canonical import GT_SAMPLE_POINTS

    points, _ = trimesh.sample.sample_surface(mesh, GT_SAMPLE_POINTS, seed=0)
    return np.asarray(points)

