"""Typed records the data layer yields: one :class:`Frame` per RGB-D image, one :class:`Tuber` per tuber.

Records are cheap handles: they hold paths and metadata, and read pixels or meshes only when asked
(``frame.load()``, ``tuber.load_mesh()``), so that listing the frames of a 150 GB dataset reads no image.

Records sit below the data layer: :mod:`corepp.data` lists folders into records and reads files given their
paths, so this module imports none of it. Reading is delegated to the :class:`Readers` that
:mod:`corepp.data` registers when it is imported (every record a dataset yields comes from there; a record
built by hand needs ``import corepp.data`` before it can read).
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import trimesh

from corepp.arrays import BoolArray, Float64Array, UInt8Array, UInt16Array
from corepp.camera import Intrinsics
from corepp.canonical import GT_SAMPLE_POINTS, CanonicalFrame, canonical_frame
from corepp.errors import CoreppError
from corepp.metrics import sample_surface_points_m

#: Which frame GT geometry is returned in: the canonical frame (:mod:`corepp.canonical`) or the file's.
GtFrame = Literal["canonical", "file"]


@dataclass(frozen=True)
class FrameImages:
    """The pixels of one frame, as read from disk and checked.

    Attributes:
        rgb: HxWx3 uint8.
        depth_mm: HxW uint16 depth in millimetres, 0 = no depth.
        mask: HxW bool, the marked tuber's pixels.
    """

    rgb: UInt8Array
    depth_mm: UInt16Array
    mask: BoolArray


#: The mesh traits the per-frame evaluation table carries (:class:`MeshTraits` attribute names).
TRAIT_COLUMNS = ("major_axis_cm", "middle_axis_cm", "minor_axis_cm", "aspect_ratio", "sphericity", "convexity")


@dataclass(frozen=True)
class MeshTraits:
    """One row of ``mesh_traits.csv``: the SfM mesh's traits (None = empty cell).

    Attributes:
        volume_ml: ``volume (cm3)``, the volume the published results score against.
        year: The season the row belongs to (``year``), as text ("" when empty).
        minor_axis_cm, middle_axis_cm, major_axis_cm, area_cm2, aspect_ratio, volume_surface_ratio,
        sphericity, convexity: The other columns, in the file's units.
    """

    label: str
    year: str
    volume_ml: float | None
    minor_axis_cm: float | None
    middle_axis_cm: float | None
    major_axis_cm: float | None
    area_cm2: float | None
    aspect_ratio: float | None
    volume_surface_ratio: float | None
    sphericity: float | None
    convexity: float | None
    line: int

    def columns(self) -> dict[str, float]:
        """The traits as table columns (:data:`TRAIT_COLUMNS`; NaN for an empty cell)."""
        values = {c: getattr(self, c) for c in TRAIT_COLUMNS}
        return {c: math.nan if v is None else float(v) for c, v in values.items()}


@dataclass(frozen=True)
class Frame:
    """One RGB-D frame of one marked tuber.

    Attributes:
        tuber_id: The tuber's id (``label`` in ground_truth.csv, e.g. ``2R3-10``).
        frame_key: ``NNN`` exactly as in the file names.
        vertical_px: The tuber's vertical pixel position (row of its centre), parsed from ``frame_key``.
        cultivar: Cultivar name, or "" when unknown.
        split: ``train``, ``val``, ``test`` or "".
        season: The tuber's growing season (``"2023"``, ``"2025"``) or "" when no table says.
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
    pose_mesh_to_camera: Float64Array | None = field(default=None, compare=False, repr=False)
    season: str = ""

    @property
    def name(self) -> str:
        """A unique, readable name: ``<tuber>_<NNN>``."""
        return f"{self.tuber_id}_{self.frame_key}"

    def load(self) -> FrameImages:
        """Read and check the frame's images (:func:`corepp.data.load_frame_images`)."""
        return _readers().frame_images(self.rgb_path, self.depth_path, mask_path=self.mask_path,
                                       intrinsics=self.intrinsics)


@dataclass(frozen=True)
class Tuber:
    """One tuber: its ground truth and its frames.

    Attributes:
        tuber_id: The tuber's id.
        cultivar: Cultivar name, or "".
        split: ``train``, ``val``, ``test`` or "".
        volume_ml: Ground-truth mesh volume, the one RMSEs are against: ``mesh_traits.csv``'s ``volume (cm3)``,
            else ``ground_truth.csv``'s ``volume_metashape`` (its rounded copy); None when neither has it.
        volume_water_ml: Water-displacement volume (``volume_ml`` column), or None.
        length_mm, width_mm, depth_mm: Calipered dimensions (``x1_length_mm``...), or None.
        weight_g: Weight including the tack, or None.
        mesh_path: Ground-truth OBJ (public layout), or None when the layout has only points.
        gt_points_path: 20k points on the ground-truth surface, or None.
        frames: The tuber's frames, sorted by vertical position.
        sdf_samples_path: Precomputed DeepSDF samples (re-organised layout's ``laser/samples.npz``), or None.
        season: Growing season (``growing_season``, else the year of ``measurement_day``, else
            ``mesh_traits.csv``'s ``year``), or "".
        volume_source: Where ``volume_ml`` came from: ``mesh_traits``, ``volume_metashape`` or "" (none).
        traits: The tuber's ``mesh_traits.csv`` row, or None.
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
    season: str = ""
    volume_source: str = ""
    traits: MeshTraits | None = None

    @property
    def weight_only(self) -> bool:
        """A weight and no volume in any table (neither a mesh volume nor a water-displacement one), as the
        2025 rows of ``ground_truth.csv`` without ``mesh_traits.csv``: such a tuber cannot be scored, so
        evaluation counts and reports it instead."""
        return self.volume_ml is None and self.volume_water_ml is None and self.weight_g is not None

    def load_mesh(self, *, frame: GtFrame = "canonical") -> trimesh.Trimesh:
        """Read the ground-truth mesh (metres), checked to be non-empty (:func:`corepp.data.load_mesh`).

        Args:
            frame: ``"canonical"`` (default): in the one canonical frame of ground truth
                (:mod:`corepp.canonical`), where the decoder, the metrics and the viewer work.
                ``"file"``: as stored (real files: the structure-from-motion frame).
        """
        if self.mesh_path is None:
            raise CoreppError(f"tuber {self.tuber_id} has no ground-truth mesh")
        mesh = _readers().mesh(self.mesh_path)
        return mesh if frame == "file" else self.canonical_frame().mesh_to_canonical(mesh)

    def load_gt_points(self, *, frame: GtFrame = "canonical") -> Float64Array:
        """Read the ground-truth surface points (Nx3 metres) (:func:`corepp.data.load_points`).

        Without a GT cloud on disk, a fixed-seed sample of the mesh stands in for it. ``frame`` as in
        :meth:`load_mesh`.
        """
        points = self._file_gt_points()
        return points if frame == "file" else self.canonical_frame().to_canonical(points)

    def canonical_frame(self) -> CanonicalFrame:
        """The transform from this tuber's GT file frame into the canonical frame (cached per file version)."""
        source = self.gt_points_path if self.gt_points_path is not None else self.mesh_path
        if source is None:
            raise CoreppError(f"tuber {self.tuber_id} has no ground-truth mesh or points")
        try:
            st = Path(source).stat()
            version = (st.st_mtime_ns, st.st_size)
        except OSError:
            version = (0, 0)  # the reader below names the missing file
        return _canonical_frame_cached(self.gt_points_path, self.mesh_path, version)

    def pose_canonical_to_camera(self, frame: Frame) -> Float64Array | None:
        """``frame``'s 4x4 pose of the canonical GT frame in the camera frame, or None when it has no pose."""
        if frame.pose_mesh_to_camera is None:
            return None
        return self.canonical_frame().pose_canonical_to(frame.pose_mesh_to_camera)

    def _file_gt_points(self) -> Float64Array:
        if self.gt_points_path is None and self.mesh_path is None:
            raise CoreppError(f"tuber {self.tuber_id} has no ground-truth mesh or points")
        return _read_file_gt_points(self.gt_points_path, self.mesh_path)


# ------------------------------------------------------------------------------------------------ readers
@dataclass(frozen=True)
class Readers:
    """The file readers records delegate to; they take paths (:mod:`corepp.data` registers its own).

    Attributes:
        frame_images: ``(rgb_path, depth_path, *, mask_path, intrinsics) -> FrameImages``, checked.
        mesh: ``path -> trimesh.Trimesh`` in metres, as stored.
        points: ``path -> (N, 3) float64`` metres, as stored.
    """

    frame_images: Callable[..., FrameImages]
    mesh: Callable[[Path], trimesh.Trimesh]
    points: Callable[[Path], Float64Array]


_registered: Readers | None = None


def register_readers(readers: Readers) -> None:
    """Make ``readers`` the ones records read with (:mod:`corepp.data` calls this once, on import)."""
    global _registered
    _registered = readers
    _canonical_frame_cached.cache_clear()


def _readers() -> Readers:
    if _registered is None:
        raise CoreppError("no file readers registered: import corepp.data (it reads the files records point to)")
    return _registered


def _read_file_gt_points(points_path: Path | None, mesh_path: Path | None) -> Float64Array:
    """The GT surface points in the file's frame: the GT cloud, or a fixed-seed sample of the mesh (the same
    area-uniform sampler as the metrics, :func:`corepp.metrics.sample_surface_points_m`)."""
    if points_path is not None:
        return _readers().points(points_path)
    assert mesh_path is not None  # both callers raise CoreppError for a tuber with neither
    return sample_surface_points_m(_readers().mesh(mesh_path), GT_SAMPLE_POINTS, seed=0)


@functools.lru_cache(maxsize=4096)
def _canonical_frame_cached(points_path: Path | None, mesh_path: Path | None,
                            version: tuple[int, int]) -> CanonicalFrame:
    return canonical_frame(_read_file_gt_points(points_path, mesh_path))
