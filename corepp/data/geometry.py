"""Readers for the 3D files of a dataset: ground-truth meshes and points, partial clouds, poses, SDF samples.

Each reader checks what it read (exists, parses, non-empty, finite, right shape) and raises one
:class:`~corepp.errors.CoreppError` naming the file otherwise, so that a bad file is reported where it is met
and not as a NumPy error three modules later. Units: metres throughout.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from numpy.typing import NDArray

from corepp.arrays import Float32Array, Float64Array
from corepp.data.ply import read_ply_vertices
from corepp.errors import CoreppError

__all__ = ["load_mesh", "load_points", "load_partial_cloud", "load_poses", "load_sdf_samples"]

log = logging.getLogger(__name__)

# A potato is < 0.3 m long; a mesh larger than this was almost surely saved in millimetres.
_MAX_PLAUSIBLE_EXTENT_M = 1.0


def load_mesh(path: str | Path) -> trimesh.Trimesh:
    """Read a ground-truth mesh (OBJ, PLY, STL, ... in metres) as one :class:`trimesh.Trimesh`.

    Geometry only: materials and texture coordinates are dropped. The connectivity is kept as stored, since
    merging coincident vertices can pinch a clean marching-cubes mesh into a non-manifold one; only when the
    stored mesh is not watertight are coincident vertices merged, which closes a textured structure-from-motion
    OBJ whose vertices are split along UV seams. A mesh larger than 1 m is logged as a warning: the files are
    expected in metres.

    Raises:
        CoreppError: Missing or unreadable file, no faces, or non-finite vertices.
    """
    path = Path(path)
    if not path.is_file():
        raise CoreppError("ground-truth mesh file is missing", path=path)
    try:
        loaded = trimesh.load(path, force="mesh", process=False, skip_materials=True)
    except Exception as err:  # trimesh raises many types for corrupt files
        raise CoreppError(f"mesh cannot be read ({type(err).__name__}: {err})", path=path) from err
    if not isinstance(loaded, trimesh.Trimesh) or len(loaded.faces) == 0 or len(loaded.vertices) == 0:
        raise CoreppError("mesh has no faces (empty or corrupt file)", path=path)
    vertices, faces = np.asarray(loaded.vertices, dtype=np.float64), np.asarray(loaded.faces)
    if not np.all(np.isfinite(vertices)):
        raise CoreppError("mesh has NaN or infinite vertex coordinates", path=path)
    mesh = trimesh.Trimesh(vertices=vertices, faces=faces, process=False)
    if not mesh.is_watertight:
        merged = trimesh.Trimesh(vertices=vertices, faces=faces, process=True)
        if merged.is_watertight:
            mesh = merged
    extent = float(np.max(mesh.extents))
    if extent > _MAX_PLAUSIBLE_EXTENT_M:
        log.warning("%s: mesh is %.3g units across; meshes are expected in metres (millimetres?)", path, extent)
    return mesh


def _xyz(path: Path, columns: dict[str, NDArray[Any]]) -> Float64Array:
    if not all(axis in columns for axis in "xyz"):
        raise CoreppError(f"PLY vertices have no x/y/z properties (found {sorted(columns)})", path=path)
    points = np.stack([columns["x"], columns["y"], columns["z"]], axis=1).astype(np.float64)
    if len(points) == 0:
        raise CoreppError("point cloud is empty (0 points)", path=path)
    if not np.all(np.isfinite(points)):
        raise CoreppError("point cloud has NaN or infinite coordinates", path=path)
    return points


def load_points(path: str | Path) -> Float64Array:
    """Read the points of a PLY point cloud (or of a PLY mesh's vertices) as an Nx3 float64 array, metres.

    Raises:
        CoreppError: Missing, corrupt or truncated file, no points, or non-finite coordinates.
    """
    path = Path(path)
    return _xyz(path, read_ply_vertices(path))


def load_partial_cloud(path: str | Path) -> tuple[Float64Array, Float64Array | None]:
    """Read a partial cloud PLY: ``(points_m Nx3 float64, colors Nx3 float64 in [0, 1] or None)``.

    The colours are scaled exactly as :func:`corepp.camera.depth_to_points` scales them (uint8 / 255), so a
    cloud written from a depth image compares equal to a fresh back-projection.
    """
    path = Path(path)
    columns = read_ply_vertices(path)
    points = _xyz(path, columns)
    if not all(c in columns for c in ("red", "green", "blue")):
        return points, None
    rgb = np.stack([columns["red"], columns["green"], columns["blue"]], axis=1)
    if rgb.dtype.kind == "f":
        colors = rgb.astype(np.float64)
    else:
        colors = rgb.astype(np.float64) / float(np.iinfo(rgb.dtype).max)
    return points, colors


def load_poses(path: str | Path, *, tuber_id: str | None = None) -> dict[str, Float64Array]:
    """Read a pose sidecar ``{"tuber_id": ..., "convention": ..., "frames": {"NNN": 4x4 row-major}}``.

    Args:
        path: The JSON file (:func:`corepp.layout.pose_path`; written by the synthetic generator only).
        tuber_id: When given, the file's ``tuber_id`` must match it (guards against a misfiled sidecar).

    Returns:
        Frame key (``NNN`` as in the file names) -> 4x4 float64 transform from the mesh frame to the camera.
    """
    path = Path(path)
    if not path.is_file():
        raise CoreppError("pose file is missing", path=path)
    try:
        doc = json.loads(path.read_text())
        frames = doc["frames"]
        if not isinstance(frames, dict):
            raise TypeError("'frames' is not an object")
    except (OSError, ValueError, KeyError, TypeError) as err:
        raise CoreppError(f"not a pose JSON with a 'frames' object ({err!r})", path=path) from err
    if tuber_id is not None and "tuber_id" in doc and str(doc["tuber_id"]) != tuber_id:
        raise CoreppError(f"pose file is for tuber {doc['tuber_id']!r}, expected {tuber_id!r}", path=path)
    poses: dict[str, Float64Array] = {}
    for key, value in frames.items():
        try:
            pose = np.asarray(value, dtype=np.float64)
        except (ValueError, TypeError) as err:
            raise CoreppError(f"pose of frame {key!r} is not numeric", path=path) from err
        if pose.shape != (4, 4) or not np.all(np.isfinite(pose)):
            raise CoreppError(f"pose of frame {key!r} is not a finite 4x4 matrix (shape {pose.shape})", path=path)
        if not np.allclose(pose[3], [0.0, 0.0, 0.0, 1.0], atol=1e-9):
            raise CoreppError(f"pose of frame {key!r} has last row {pose[3].tolist()}, not [0, 0, 0, 1]", path=path)
        poses[str(key)] = pose
    return poses


def load_sdf_samples(path: str | Path) -> tuple[Float32Array, Float32Array]:
    """Read DeepSDF samples (``samples.npz`` with ``pos`` and ``neg`` arrays of rows x, y, z, sdf; metres).

    Returns:
        ``(pos, neg)``: Nx4 and Mx4 float32 arrays.
    """
    path = Path(path)
    if not path.is_file():
        raise CoreppError("SDF samples file is missing", path=path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {name: np.asarray(npz[name]) for name in ("pos", "neg") if name in npz.files}
    except Exception as err:  # zipfile/pickle/value errors of a corrupt npz
        raise CoreppError(f"SDF samples cannot be read ({type(err).__name__}: {err})", path=path) from err
    out = []
    for name in ("pos", "neg"):
        if name not in arrays:
            raise CoreppError(f"SDF samples have no {name!r} array", path=path)
        a = arrays[name]
        if a.ndim != 2 or a.shape[1] != 4 or len(a) == 0:
            raise CoreppError(f"SDF samples {name!r} must be a non-empty Nx4 array, got shape {a.shape}", path=path)
        if not np.all(np.isfinite(a)):
            raise CoreppError(f"SDF samples {name!r} contain NaN or infinite values", path=path)
        out.append(a.astype(np.float32))
    return out[0], out[1]
