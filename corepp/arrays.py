"""Array type aliases: the dtype in the annotation, the shape in the docstring, the unit in the name.

numpy's annotations can say an array's dtype but not (usefully) its shape, so a function that takes or returns
an array annotates it with one of these aliases, names the unit (``points_m``, ``depth_mm``, ``volume_ml``) and
states the shape in its docstring (``(N, 3)``, ``HxW``). The aliases follow trimesh's ``trimesh.typed``: plain
:data:`numpy.typing.NDArray` of one scalar type, so mypy checks the dtype and nothing is checked at run time.

The pixel and geometry conventions they carry (README "Library layout"):

- colour images are HxWx3 :data:`UInt8Array` (RGB order), masks HxW :data:`BoolArray`, depth images HxW
  :data:`UInt16Array` in whole millimetres (0 = no depth), as the readers in :mod:`corepp.data` return them;
- points are ``(N, 3)`` :data:`Float64Array` in metres, poses ``(4, 4)`` homogeneous :data:`Float64Array`;
- network inputs and latents are :data:`Float32Array`, as torch takes them.

A parameter that accepts either float precision is a :data:`FloatArray`; one that accepts anything numpy can
convert is a :data:`numpy.typing.ArrayLike`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

__all__ = [
    "BoolArray",
    "Float32Array",
    "Float64Array",
    "FloatArray",
    "Int64Array",
    "IntArray",
    "UInt8Array",
    "UInt16Array",
    "UInt32Array",
]

BoolArray = NDArray[np.bool_]
"""Masks (HxW) and per-element flags."""

UInt8Array = NDArray[np.uint8]
"""8-bit images: RGB (HxWx3), alpha (HxW)."""

UInt16Array = NDArray[np.uint16]
"""Depth images (HxW), whole millimetres, 0 = no depth: the on-disk format of the D405 frames."""

UInt32Array = NDArray[np.uint32]
"""Face indices ``(F, 3)`` as Open3D's ray caster takes them."""

Int64Array = NDArray[np.int64]
"""Indices (faces ``(F, 3)``, pixel rows/columns, tuber indices)."""

IntArray = NDArray[np.integer[Any]]
"""Integers of any width (face indices as a mesh library stores them, ``uint32`` or ``int64``)."""

Float32Array = NDArray[np.float32]
"""Network inputs (the ``4x304x304`` frame tensors), latents ``(N, latent_size)`` and decoder outputs."""

Float64Array = NDArray[np.float64]
"""Geometry and measurements: points ``(N, 3)`` in metres, ``(4, 4)`` poses, volumes, distances."""

FloatArray = NDArray[np.floating[Any]]
"""Floats of either precision, for inputs that accept both (a float32 cloud from a PLY, float64 geometry)."""
