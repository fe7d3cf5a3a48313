"""Writers for the files of the public layout: PNGs, PLY clouds, OBJ meshes, pose sidecars.

All writers are byte-deterministic (fixed float formatting, no timestamps), so the same seed gives the
same files.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import trimesh

from corepp.arrays import BoolArray, Float64Array, FloatArray, UInt8Array, UInt16Array
from corepp.errors import CoreppError

__all__ = ["write_rgba_png", "write_depth_png", "write_ply", "write_obj", "write_poses", "POSE_CONVENTION",
           "PRINCIPAL_TO_SFM_CONVENTION"]

POSE_CONVENTION = "4x4 row-major, p_camera = T @ [p_mesh, 1]: mesh (metres) -> camera (metres)"
PRINCIPAL_TO_SFM_CONVENTION = (
    "4x4 row-major, p_mesh = T @ [p_principal, 1]: the shape's principal frame (centre of mass at the origin, "
    "x longest, z shortest = height on the belt) -> the mesh file's SfM-like frame (metres)"
)

# PNG encoding: the "sub" row filter with Huffman-only deflate. Measured on a 1280x720 RGBA frame with
# sensor noise: 31 ms and 1.65 MB, against 108 ms and 1.86 MB for OpenCV's default adaptive filters at
# level 1 (noise defeats LZ77 matching, so the string search is wasted time). Lossless either way.
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, 1, cv2.IMWRITE_PNG_STRATEGY, cv2.IMWRITE_PNG_STRATEGY_HUFFMAN_ONLY,
               cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_SUB]


def _ensure_parent(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)


def write_rgba_png(path: Path, rgb: UInt8Array, mask: BoolArray) -> None:
    """RGBA 8-bit PNG of an HxWx3 image with the HxW mask (0/255) in alpha."""
    _ensure_parent(path)
    bgra = np.dstack([rgb[..., 2], rgb[..., 1], rgb[..., 0], np.where(mask, 255, 0).astype(np.uint8)])
    if not cv2.imwrite(str(path), bgra, _PNG_PARAMS):
        raise CoreppError("could not write PNG", path=path)


def write_depth_png(path: Path, depth_mm: UInt16Array) -> None:
    """HxW uint16 single-channel PNG, millimetres, 0 = no depth."""
    _ensure_parent(path)
    if depth_mm.dtype != np.uint16:
        raise CoreppError(f"depth must be uint16, got {depth_mm.dtype}", path=path)
    if not cv2.imwrite(str(path), depth_mm, _PNG_PARAMS):
        raise CoreppError("could not write depth PNG", path=path)


def write_ply(path: Path, points_m: FloatArray, colors: FloatArray | None = None) -> None:
    """Binary little-endian PLY of ``(N, 3)`` points: double x, y, z (+ uchar red, green, blue from ``(N, 3)``
    colours in [0, 1])."""
    _ensure_parent(path)
    pts = np.ascontiguousarray(points_m, dtype="<f8")
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(pts)}",
              "property double x", "property double y", "property double z"]
    if colors is not None:
        header += ["property uchar red", "property uchar green", "property uchar blue"]
        dtype = np.dtype([("p", "<f8", 3), ("c", "u1", 3)])
        rec = np.empty(len(pts), dtype=dtype)
        rec["p"] = pts
        rec["c"] = np.clip(np.round(np.asarray(colors) * 255.0), 0, 255).astype(np.uint8)
        body = rec.tobytes()
    else:
        body = pts.tobytes()
    header.append("end_header")
    path.write_bytes(("\n".join(header) + "\n").encode("ascii") + body)


def write_obj(path: Path, mesh: trimesh.Trimesh) -> None:
    """Plain OBJ (vertices in metres with 7 decimals = 0.1 µm, 1-based triangle faces)."""
    _ensure_parent(path)
    v = np.asarray(mesh.vertices)
    f = np.asarray(mesh.faces) + 1
    lines = ["# corepp.synth ground-truth tuber mesh, metres, SfM-like frame (see the pose sidecar)"]
    lines += [f"v {a:.7f} {b:.7f} {c:.7f}" for a, b, c in v]
    lines += [f"f {a} {b} {c}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def _rows(matrix: Float64Array) -> list[list[float]]:
    return [[round(float(x), 9) for x in row] for row in matrix]


def write_poses(
    path: Path, tuber_id: str, poses: dict[str, Float64Array], *, principal_to_sfm: Float64Array | None = None
) -> None:
    """The pose sidecar: per frame key, the 4x4 row-major mesh (file frame) -> camera transform.

    ``principal_to_sfm`` (written under that key with its convention) is the transform from the shape's
    principal frame to the mesh file's frame, so an overlay or a test can put the ground truth back in the
    frame it was generated in; readers that only need the poses ignore it.
    """
    _ensure_parent(path)
    doc: dict[str, object] = {"tuber_id": tuber_id, "convention": POSE_CONVENTION}
    if principal_to_sfm is not None:
        doc["principal_to_sfm_convention"] = PRINCIPAL_TO_SFM_CONVENTION
        doc["principal_to_sfm"] = _rows(principal_to_sfm)
    doc["frames"] = {key: _rows(pose) for key, pose in poses.items()}
    path.write_text(json.dumps(doc, indent=1) + "\n")
