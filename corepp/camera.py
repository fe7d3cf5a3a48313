"""Pinhole camera intrinsics and the conversion between depth images and point clouds.

Convention (the one the public 3DPotatoTwin partial clouds use, i.e. Open3D's
``PointCloud.create_from_rgbd_image``): camera frame with x to the right, y down and z forward along the
optical axis, in metres; pixel (u, v) = (column, row) with depth z maps to
``x = (u - cx) * z / fx``, ``y = (v - cy) * z / fy``. Points are emitted in row-major pixel order, so a cloud
written by :func:`depth_to_points` lines up index for index with ``np.nonzero(valid)``.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from corepp.arrays import BoolArray, Float64Array, FloatArray, UInt8Array, UInt16Array
from corepp.errors import CoreppError

__all__ = [
    "Intrinsics",
    "D405_1280x720",
    "load_intrinsics",
    "save_intrinsics",
    "depth_to_points",
    "points_to_pixels",
    "render_points_to_depth",
]


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a depth camera (pixels), with the depth image's scale (units per metre)."""

    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    depth_scale: float = 1000.0  # depth PNG units per metre: 1000 = millimetres

    @property
    def matrix(self) -> Float64Array:
        """The 3x3 camera matrix K (row-major numpy array)."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, factor: float) -> Intrinsics:
        """Intrinsics of the same camera after resizing its images by ``factor``."""
        return Intrinsics(
            width=int(round(self.width * factor)),
            height=int(round(self.height * factor)),
            fx=self.fx * factor,
            fy=self.fy * factor,
            cx=(self.cx + 0.5) * factor - 0.5,
            cy=(self.cy + 0.5) * factor - 0.5,
            depth_scale=self.depth_scale,
        )


# The Intel RealSense D405 of the 2023 3DPotatoTwin recordings (paper, section 2.1.1 "Imaging system"), as its
# intrinsics file in the public layout (1_rgbd/0_camera_intrinsics/) gives it.
D405_1280x720 = Intrinsics(width=1280, height=720, fx=653.763, fy=652.116, cx=643.484, cy=366.065)


def load_intrinsics(path: str | Path) -> Intrinsics:
    """Read an Open3D-style intrinsics JSON (``intrinsic_matrix`` is the 3x3 K in column-major order).

    A missing ``depth_scale`` defaults to 1000 (millimetres), as some public copies lack it. A matrix written
    row-major by mistake (cx, cy in the last column instead of the last row) is rejected rather than read as
    cx = cy = 0.
    """
    path = Path(path)
    if not path.is_file():
        raise CoreppError("camera intrinsics file is missing", path=path)
    try:
        doc = json.loads(path.read_text())
        k = [float(v) for v in doc["intrinsic_matrix"]]
        width, height = int(doc["width"]), int(doc["height"])
        depth_scale = float(doc.get("depth_scale", 1000.0))
    except (OSError, ValueError, KeyError, TypeError, AttributeError) as err:
        raise CoreppError(f"not an Open3D intrinsics JSON ({err!r})", path=path) from err
    if len(k) != 9:
        raise CoreppError(f"intrinsic_matrix has {len(k)} values, expected 9", path=path)
    if not all(math.isfinite(v) for v in k):
        raise CoreppError(f"intrinsic_matrix has non-finite values {k}", path=path)
    # Column-major: K[0][0]=k[0], K[1][1]=k[4], K[0][2]=k[6], K[1][2]=k[7]; k[2] and k[5] are K's last row.
    if abs(k[2]) > 1e-9 or abs(k[5]) > 1e-9 or abs(k[8] - 1.0) > 1e-9:
        raise CoreppError(
            f"intrinsic_matrix {k} is not a column-major K (expected [fx,0,0, 0,fy,0, cx,cy,1]; row-major?)",
            path=path,
        )
    fx, fy, cx, cy = k[0], k[4], k[6], k[7]
    if not (fx > 0 and fy > 0 and width > 0 and height > 0 and depth_scale > 0 and math.isfinite(depth_scale)):
        raise CoreppError(
            f"implausible intrinsics fx={fx} fy={fy} {width}x{height} depth_scale={depth_scale}", path=path
        )
    return Intrinsics(width=width, height=height, fx=fx, fy=fy, cx=cx, cy=cy, depth_scale=depth_scale)


def save_intrinsics(intrinsics: Intrinsics, path: str | Path) -> None:
    """Write intrinsics as Open3D-style JSON (column-major ``intrinsic_matrix``), as the public dataset does."""
    k = intrinsics.matrix.T.reshape(-1).tolist()  # column-major
    doc = {
        "width": intrinsics.width,
        "height": intrinsics.height,
        "intrinsic_matrix": k,
        "depth_scale": intrinsics.depth_scale,
    }
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(doc, indent=2))


def depth_to_points(
    depth_mm: UInt16Array | FloatArray,
    intrinsics: Intrinsics,
    mask: BoolArray | None = None,
    rgb: UInt8Array | None = None,
) -> tuple[Float64Array, Float64Array | None]:
    """Back-project a depth image to a point cloud in the camera frame.

    Args:
        depth_mm: HxW depth in depth-image units (millimetres for ``depth_scale`` 1000); 0 = no depth (and,
            for a float image, NaN or infinite).
        intrinsics: The camera; its ``depth_scale`` converts units to metres.
        mask: Optional HxW boolean mask; only masked pixels with valid depth are kept.
        rgb: Optional HxWx3 uint8 image; when given, the colours (float64 in [0, 1]) are returned too.

    Returns:
        ``(points_m, colors)``: Nx3 float64 points in metres in row-major pixel order, and Nx3 colours or None.
    """
    depth = np.asarray(depth_mm)
    if depth.ndim != 2:
        raise CoreppError(f"depth image must be HxW, got shape {depth.shape}")
    valid = np.isfinite(depth) & (depth > 0)
    if mask is not None:
        if mask.shape != depth.shape:
            raise CoreppError(f"mask shape {mask.shape} does not match depth shape {depth.shape}")
        valid &= mask.astype(bool)
    rows, cols = np.nonzero(valid)
    z = depth[rows, cols].astype(np.float64) / intrinsics.depth_scale
    x = (cols - intrinsics.cx) * z / intrinsics.fx
    y = (rows - intrinsics.cy) * z / intrinsics.fy
    points_m = np.stack([x, y, z], axis=1)
    colors = None
    if rgb is not None:
        rgb = np.asarray(rgb)
        if rgb.ndim != 3 or rgb.shape[:2] != depth.shape or rgb.shape[2] < 3:
            raise CoreppError(f"rgb shape {rgb.shape} does not match depth shape {depth.shape} (expected HxWx3)")
        colors = rgb[rows, cols, :3].astype(np.float64) / 255.0
    return points_m, colors


def points_to_pixels(points_m: FloatArray, intrinsics: Intrinsics) -> tuple[Float64Array, Float64Array]:
    """Project ``(N, 3)`` camera-frame points (metres) to pixel coordinates ``(u, v)`` (two ``(N,)`` arrays,
    column and row, fractional; non-finite for points at z = 0)."""
    p = np.asarray(points_m, dtype=np.float64)
    z = p[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        u = p[:, 0] * intrinsics.fx / z + intrinsics.cx
        v = p[:, 1] * intrinsics.fy / z + intrinsics.cy
    return u, v


def render_points_to_depth(points_m: FloatArray, intrinsics: Intrinsics) -> UInt16Array:
    """Z-buffer ``(N, 3)`` camera-frame points (metres) into an HxW uint16 depth image (nearest point wins), the
    inverse of :func:`depth_to_points` for clouds that came from a depth image.

    Points behind the camera, outside the image, non-finite, or farther than a uint16 depth can hold
    (65.535 m at depth scale 1000) are left out rather than wrapped around.
    """
    p = np.asarray(points_m, dtype=np.float64).reshape(-1, 3)
    u, v = points_to_pixels(p, intrinsics)
    z = p[:, 2] * intrinsics.depth_scale
    with np.errstate(invalid="ignore"):
        ok = np.isfinite(u) & np.isfinite(v) & (z > 0) & (np.round(z) <= np.iinfo(np.uint16).max)
    col = np.round(u[ok]).astype(np.int64)
    row = np.round(v[ok]).astype(np.int64)
    inside = (col >= 0) & (col < intrinsics.width) & (row >= 0) & (row < intrinsics.height)
    depth = np.full((intrinsics.height, intrinsics.width), np.inf)
    np.minimum.at(depth, (row[inside], col[inside]), z[ok][inside])
    depth[~np.isfinite(depth)] = 0
    return np.round(depth).astype(np.uint16)
