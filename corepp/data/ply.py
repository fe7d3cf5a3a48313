"""A small, strict PLY reader and writer for point clouds (vertex elements only).

Why not Open3D: ``open3d.io.read_point_cloud`` returns the points it managed to read from a truncated file with
only a console warning, and an empty cloud for a missing or corrupt one. Here a short file, a bad header or an
unsupported layout is one :class:`~corepp.errors.CoreppError` naming the file. Both encodings Open3D and the
3DPotatoTwin files use (binary little-endian with ``double`` or ``float`` xyz and ``uchar`` rgb, and ASCII) are
read; faces and other elements after the vertices are ignored.

The writer emits binary little-endian, ``float`` (or ``double``) xyz and ``uchar`` rgb, the same bytes for the
same input, and reading it back gives exactly the float32 values that were written.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from corepp.arrays import FloatArray, UInt8Array
from corepp.errors import CoreppError

__all__ = ["read_ply_vertices", "write_points_ply"]

_PLY_TYPES = {
    "char": "i1", "int8": "i1", "uchar": "u1", "uint8": "u1",
    "short": "i2", "int16": "i2", "ushort": "u2", "uint16": "u2",
    "int": "i4", "int32": "i4", "uint": "u4", "uint32": "u4",
    "float": "f4", "float32": "f4", "double": "f8", "float64": "f8",
}
_MAX_HEADER_BYTES = 1 << 16


class _Element:
    def __init__(self, name: str, count: int) -> None:
        self.name = name
        self.count = count
        self.properties: list[tuple[str, str]] = []  # (name, numpy type code)
        self.has_list = False


def _parse_header(path: Path, data: bytes) -> tuple[str, list[_Element], int]:
    """Return ``(format, elements, offset of the body)``."""
    if not data.startswith(b"ply"):
        raise CoreppError("not a PLY file (it does not start with 'ply')", path=path)
    end = data.find(b"end_header", 0, _MAX_HEADER_BYTES)
    if end < 0:
        raise CoreppError("PLY header has no 'end_header' line (corrupt or truncated file)", path=path)
    newline = data.find(b"\n", end)
    body_start = len(data) if newline < 0 else newline + 1
    try:
        lines = data[:end].decode("ascii").splitlines()
    except UnicodeDecodeError as err:
        raise CoreppError("PLY header is not ASCII text (corrupt file)", path=path) from err
    fmt = ""
    elements: list[_Element] = []
    for raw in lines[1:]:
        words = raw.split()
        if not words or words[0] in ("comment", "obj_info"):
            continue
        try:
            if words[0] == "format":
                fmt = words[1]
            elif words[0] == "element":
                elements.append(_Element(words[1], int(words[2])))
            elif words[0] == "property":
                if not elements:
                    raise ValueError("property before any element")
                if words[1] == "list":
                    elements[-1].has_list = True
                    elements[-1].properties.append((words[4], "list"))
                else:
                    elements[-1].properties.append((words[2], _PLY_TYPES[words[1]]))
            else:
                raise ValueError(f"unknown header keyword {words[0]!r}")
        except (IndexError, KeyError, ValueError) as err:
            raise CoreppError(f"bad PLY header line {raw!r} ({err})", path=path) from err
    if fmt not in ("ascii", "binary_little_endian", "binary_big_endian"):
        raise CoreppError(f"unsupported PLY format {fmt!r}", path=path)
    return fmt, elements, body_start


def read_ply_vertices(path: str | Path) -> dict[str, NDArray[Any]]:
    """Read the ``vertex`` element of a PLY file as columns (property name -> ``(N,)`` array of the property's
    stored type, e.g. float32 ``x``, uint8 ``red``).

    Raises:
        CoreppError: The file is missing, is not a PLY, is truncated, has no vertex element, or stores the
            vertices in a way this reader does not handle (a list property in or before the vertex element
            of a binary file).
    """
    path = Path(path)
    if not path.is_file():
        raise CoreppError("point cloud file is missing", path=path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise CoreppError(f"point cloud file cannot be read ({err.strerror})", path=path) from err
    fmt, elements, offset = _parse_header(path, data)
    names = [e.name for e in elements]
    if "vertex" not in names:
        raise CoreppError("PLY file has no 'vertex' element", path=path)
    index = names.index("vertex")
    vertex = elements[index]
    if vertex.has_list:
        raise CoreppError("PLY vertex element has a list property; not a point cloud", path=path)
    dtype = np.dtype([(name, code) for name, code in vertex.properties])
    fields: tuple[str, ...] = tuple(name for name, _ in vertex.properties)  # dtype.names, typed as not None

    if fmt == "ascii":
        lines = data[offset:].decode("ascii", errors="replace").splitlines()
        skip = sum(e.count for e in elements[:index])
        rows = [ln.split() for ln in lines[skip : skip + vertex.count]]
        if len(rows) < vertex.count or any(len(r) < len(fields) for r in rows):
            raise CoreppError(f"PLY file is truncated: expected {vertex.count} vertices", path=path)
        try:
            table = np.array([r[: len(fields)] for r in rows], dtype=np.float64).reshape(-1, len(fields))
        except ValueError as err:
            raise CoreppError(f"PLY vertex data is not numeric ({err})", path=path) from err
        return {name: table[:, i].astype(dtype[name]) for i, name in enumerate(fields)}

    if any(e.has_list for e in elements[:index]):
        raise CoreppError("PLY file has list properties before its vertices; not supported", path=path)
    endian: Literal["<", ">"] = "<" if fmt == "binary_little_endian" else ">"
    dtype = dtype.newbyteorder(endian)
    for e in elements[:index]:
        offset += e.count * np.dtype([(n, c) for n, c in e.properties]).itemsize
    needed = vertex.count * dtype.itemsize
    if len(data) - offset < needed:
        raise CoreppError(
            f"PLY file is truncated: {vertex.count} vertices need {needed} bytes, {max(len(data) - offset, 0)} present",
            path=path,
        )
    records = np.frombuffer(data, dtype=dtype, count=vertex.count, offset=offset)
    return {name: records[name].astype(records[name].dtype.newbyteorder("=")) for name in fields}


def write_points_ply(
    path: str | Path,
    points_m: FloatArray,
    colors: UInt8Array | FloatArray | None = None,
    *,
    precision: Literal["float32", "float64"] = "float32",
) -> Path:
    """Write a point cloud as binary little-endian PLY (``float`` xyz, optional ``uchar`` rgb).

    The file is written to a temporary name and renamed, so a crash never leaves a half-written cloud.

    Args:
        path: Output file; parent folders are created.
        points_m: Nx3 points in metres.
        colors: Optional Nx3 colours, uint8 (0..255) or float in [0, 1] (rounded to the nearest uint8, so the
            float colours of :func:`corepp.camera.depth_to_points` come back exactly).
        precision: ``float32`` (compact; what the synthetic recordings use) or ``float64``.

    Returns:
        The path written.
    """
    path = Path(path)
    points = np.asarray(points_m)
    if points.ndim != 2 or points.shape[1] != 3:
        raise CoreppError(f"points must be Nx3, got shape {points.shape}", path=path)
    if not np.all(np.isfinite(points)):
        raise CoreppError("points contain NaN or infinite values", path=path)
    code = "f4" if precision == "float32" else "f8"
    ply_type = "float" if precision == "float32" else "double"
    fields = [("x", "<" + code), ("y", "<" + code), ("z", "<" + code)]
    rgb = None
    if colors is not None:
        c = np.asarray(colors)
        if c.shape != points.shape:
            raise CoreppError(f"colors must be Nx3 like the points {points.shape}, got {c.shape}", path=path)
        if c.dtype == np.uint8:
            rgb = c
        else:
            c = c.astype(np.float64)
            if not np.all(np.isfinite(c)) or c.min(initial=0.0) < 0.0 or c.max(initial=0.0) > 1.0:
                raise CoreppError("float colors must lie in [0, 1]", path=path)
            rgb = np.round(c * 255.0).astype(np.uint8)
        fields += [("red", "u1"), ("green", "u1"), ("blue", "u1")]
    table = np.empty(len(points), dtype=np.dtype(fields))
    table["x"], table["y"], table["z"] = points[:, 0], points[:, 1], points[:, 2]
    header = ["ply", "format binary_little_endian 1.0", "comment written by corepp", f"element vertex {len(points)}"]
    header += [f"property {ply_type} {axis}" for axis in "xyz"]
    if rgb is not None:
        table["red"], table["green"], table["blue"] = rgb[:, 0], rgb[:, 1], rgb[:, 2]
        header += ["property uchar red", "property uchar green", "property uchar blue"]
    header.append("end_header")
    blob = ("\n".join(header) + "\n").encode("ascii") + table.tobytes()
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "wb") as fh:
            fh.write(blob)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
