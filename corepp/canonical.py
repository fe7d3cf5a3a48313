"""The one canonical frame of ground truth: where every GT mesh and cloud is put before anything uses it.

Real 3DPotatoTwin ground truth lies in the structure-from-motion frame of the photographing bolt: its
centroid about 0.11 m above the origin, the long axis near vertical, an arbitrary turn about it. Our
decoder, its query cube, the SDF samples, the decoder's validation, the evaluation's Chamfer distance and
F-score, the viewer's overlays and the latent interpolation all work in one frame instead, defined here
from the ground truth alone:

- **Origin**: the mean of the GT surface points (the tuber's ``<id>_20000.ply``; when a layout ships only a
  mesh, a fixed-seed 20k sample of it). This is the centre the reference implementation uses (it centres
  the 20k cloud on its mean) and it is the area-weighted surface centroid in expectation.
- **Axes**: the principal axes of those points, longest first: x along the tuber's length, z along its
  shortest extent (on a belt, the height above the belt). The sign of x and of z makes the third central
  moment along it non-negative (z therefore points from a flat resting side towards the dome), and y =
  z × x, so the frame is right-handed and the transform a proper rotation.

The frame is a rigid transform of the file's frame: volumes, distances and shape factors are unchanged, and
two copies of the same GT placed anywhere, in any orientation, land on the same canonical shape. Only this
module computes a centroid or principal frame of ground truth (the decoder's augmented training copies are
re-centred with :func:`surface_centroid_m`, the same definition); every reader goes through
:meth:`corepp.records.Tuber.load_mesh` / :meth:`~corepp.records.Tuber.load_gt_points`, which return
canonical geometry by default.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from corepp.errors import CoreppError

__all__ = ["CanonicalFrame", "canonical_frame", "surface_centroid_m", "GT_SAMPLE_POINTS"]

#: Points sampled from a GT mesh when a layout has no GT cloud (the public layout's cloud has 20,000).
GT_SAMPLE_POINTS = 20_000


@dataclass(frozen=True)
class CanonicalFrame:
    """A rigid transform from a GT file's frame into the canonical frame (module docstring).

    Attributes:
        centroid_m: ``[3]`` origin of the canonical frame, in the file frame (metres).
        rotation: ``[3, 3]`` proper rotation whose rows are the canonical x, y, z axes in the file frame.
    """

    centroid_m: np.ndarray
    rotation: np.ndarray

    @property
    def matrix(self) -> np.ndarray:
        """4x4 homogeneous transform file frame -> canonical frame."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = -self.rotation @ self.centroid_m
        return m

    def to_canonical(self, points_m: np.ndarray) -> np.ndarray:
        """File-frame points (Nx3 metres) in the canonical frame."""
        return (np.asarray(points_m, dtype=np.float64) - self.centroid_m) @ self.rotation.T

    def from_canonical(self, points_m: np.ndarray) -> np.ndarray:
        """Canonical-frame points (Nx3 metres) back in the file frame."""
        return np.asarray(points_m, dtype=np.float64) @ self.rotation + self.centroid_m

    def mesh_to_canonical(self, mesh: trimesh.Trimesh) -> trimesh.Trimesh:
        """A copy of ``mesh`` (file frame) in the canonical frame; faces and their orientation unchanged."""
        return trimesh.Trimesh(vertices=self.to_canonical(mesh.vertices), faces=np.asarray(mesh.faces), process=False)

    def pose_canonical_to(self, pose_file_to_target: np.ndarray) -> np.ndarray:
        """Turn a pose of the file frame (e.g. file -> camera) into the same pose of the canonical frame."""
        return np.asarray(pose_file_to_target, dtype=np.float64) @ np.linalg.inv(self.matrix)


def canonical_frame(gt_points_m: np.ndarray) -> CanonicalFrame:
    """The canonical frame of one tuber from its GT surface points (file frame, metres).

    Args:
        gt_points_m: Nx3 points on the GT surface (the 20k cloud), N >= 4, not all on a plane.

    Raises:
        CoreppError: Too few, non-finite or degenerate (collinear / coplanar) points.
    """
    pts = np.asarray(gt_points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 4:
        raise CoreppError(f"ground-truth points must be Nx3 with N >= 4, got shape {pts.shape}")
    if not np.all(np.isfinite(pts)):
        raise CoreppError("ground-truth points contain NaN or infinite coordinates")
    centroid = pts.mean(axis=0)
    centred = pts - centroid
    evals, evecs = np.linalg.eigh(centred.T @ centred / len(pts))  # ascending
    if not evals[0] > 1e-12 * max(evals[-1], 1e-30):
        raise CoreppError("ground-truth points are degenerate (they lie on a line or a plane)")
    x, z = evecs[:, 2], evecs[:, 0]
    if np.mean((centred @ x) ** 3) < 0:
        x = -x
    if np.mean((centred @ z) ** 3) < 0:
        z = -z
    y = np.cross(z, x)
    return CanonicalFrame(centroid_m=centroid, rotation=np.stack([x, y, z]))


def surface_centroid_m(mesh: trimesh.Trimesh) -> np.ndarray:
    """The area-weighted surface centroid of ``mesh``: the expectation of :func:`canonical_frame`'s origin.

    Used where no GT cloud exists, for the decoder's augmented training shapes.
    """
    area = np.asarray(mesh.area_faces, dtype=np.float64)
    if not area.sum() > 0:
        raise CoreppError("mesh has zero surface area")
    centres = np.asarray(mesh.triangles_center, dtype=np.float64)
    return (centres * area[:, None]).sum(axis=0) / area.sum()
