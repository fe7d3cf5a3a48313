"""Reading and checking the pixels of one frame.

A frame is an RGB image (8-bit; RGBA in the public layout, where the alpha channel is the mask of the marked
tuber), a depth image (16-bit single-channel millimetres as PNG, or an ``.npy`` array in the re-organised
layout) and optionally a separate mask image (0/255, re-organised layout). Every way these files can be wrong
that we have met or can foresee — missing, truncated, not an image, wrong bit depth, wrong channel count,
NaN or negative depth, sizes that disagree with each other or with the camera — is one
:class:`~corepp.errors.CoreppError` naming the offending file.

Images are decoded from bytes (``cv2.imdecode``) rather than with ``cv2.imread``, which also reads paths with
non-ASCII characters; PNGs must end with their ``IEND`` chunk, which catches truncated downloads even where a
decoder would return a partial image. OpenCV decodes to BGR(A); the result here is RGB.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from corepp.arrays import BoolArray, UInt8Array, UInt16Array
from corepp.camera import Intrinsics
from corepp.errors import CoreppError
from corepp.records import FrameImages

__all__ = ["load_frame_images", "read_rgb", "read_depth_mm", "read_mask"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
_PNG_IEND = b"IEND\xaeB`\x82"


def _read_bytes(path: Path, what: str) -> bytes:
    if not path.is_file():
        raise CoreppError(f"{what} file is missing", path=path)
    try:
        data = path.read_bytes()
    except OSError as err:
        raise CoreppError(f"{what} file cannot be read ({err.strerror})", path=path) from err
    if not data:
        raise CoreppError(f"{what} file is empty (0 bytes)", path=path)
    return data


def _decode(path: Path, what: str) -> NDArray[Any]:
    """Decode an image file unchanged (bit depth and channels as stored), or raise naming the file."""
    data = _read_bytes(path, what)
    if data.startswith(_PNG_SIGNATURE) and not data.rstrip(b"\x00").endswith(_PNG_IEND):
        raise CoreppError(f"{what} PNG is truncated (no IEND chunk at the end; incomplete copy?)", path=path)
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    except cv2.error as err:
        raise CoreppError(f"{what} file cannot be decoded as an image ({err})", path=path) from err
    if image is None:
        raise CoreppError(f"{what} file is corrupt or not an image (OpenCV cannot decode it)", path=path)
    return image


def read_rgb(path: str | Path) -> tuple[UInt8Array, UInt8Array | None]:
    """Read an 8-bit colour image: ``(rgb HxWx3 uint8, alpha HxW uint8 or None)``."""
    path = Path(path)
    image = _decode(path, "rgb")
    if image.dtype != np.uint8:
        raise CoreppError(f"rgb image must be 8-bit, got {image.dtype}", path=path)
    if image.ndim != 3 or image.shape[2] not in (3, 4):
        channels = 1 if image.ndim == 2 else image.shape[2]
        raise CoreppError(f"rgb image must have 3 or 4 channels, got {channels}", path=path)
    if image.shape[2] == 4:
        rgb = np.asarray(cv2.cvtColor(image, cv2.COLOR_BGRA2RGB), dtype=np.uint8)  # uint8 in, uint8 out
        return rgb, np.ascontiguousarray(image[:, :, 3], dtype=np.uint8)
    return np.asarray(cv2.cvtColor(image, cv2.COLOR_BGR2RGB), dtype=np.uint8), None


def _depth_from_array(path: Path, depth: NDArray[Any]) -> UInt16Array:
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[:, :, 0]
    if depth.ndim != 2:
        raise CoreppError(f"depth must be a single-channel HxW array, got shape {depth.shape}", path=path)
    if depth.dtype == np.uint16:
        return depth
    if depth.dtype.kind not in "uif":
        raise CoreppError(f"depth must be numeric millimetres, got dtype {depth.dtype}", path=path)
    if depth.dtype.kind == "f":
        bad = ~np.isfinite(depth)
        if bad.any():
            raise CoreppError(f"depth has {int(bad.sum())} NaN or infinite values", path=path)
    if depth.size and depth.min() < 0:
        raise CoreppError(f"depth has {int((depth < 0).sum())} negative values (min {depth.min()})", path=path)
    if depth.size and depth.max() > np.iinfo(np.uint16).max:
        raise CoreppError(f"depth values up to {depth.max()} do not fit 16-bit millimetres", path=path)
    if depth.dtype.kind == "f" and not np.all(depth == np.round(depth)):
        raise CoreppError(
            f"depth must hold whole millimetres (uint16); got fractional values up to {float(depth.max()):.4g} "
            "(is it in metres?)",
            path=path,
        )
    return depth.astype(np.uint16)


def read_depth_mm(path: str | Path) -> UInt16Array:
    """Read a depth image as HxW uint16 millimetres (0 = no depth), from a 16-bit PNG or an ``.npy`` array.

    An ``.npy`` of another integer or float type is accepted when its values are whole, non-negative
    millimetres that fit 16 bits; NaN, negative or fractional (metres?) values are errors.
    """
    path = Path(path)
    if path.suffix.lower() == ".npy":
        _read_bytes(path, "depth")
        try:
            depth = np.load(path, allow_pickle=False)
        except Exception as err:  # ValueError/OSError/EOFError/UnpicklingError for corrupt files
            raise CoreppError(f"depth .npy cannot be read ({type(err).__name__}: {err})", path=path) from err
        if not isinstance(depth, np.ndarray):
            raise CoreppError("depth .npy does not hold one array", path=path)
        return _depth_from_array(path, depth)
    image = _decode(path, "depth")
    if image.dtype != np.uint16 or image.ndim != 2:
        channels = 1 if image.ndim == 2 else image.shape[2]
        raise CoreppError(
            f"depth image must be 16-bit single-channel (millimetres), got {image.dtype} with {channels} channel(s)",
            path=path,
        )
    return image


def _binary(values: UInt8Array | UInt16Array) -> BoolArray:
    """Mask from 0/255 (or 0/65535) images; 0/1 masks are recognised so they do not come out empty."""
    if values.size and values.max() <= 1:
        return values > 0
    return values > np.iinfo(values.dtype).max // 2


def read_mask(path: str | Path) -> BoolArray:
    """Read a mask image (0/255, or 0/1) as HxW bool; a colour mask counts a pixel set when any channel is."""
    path = Path(path)
    image = _decode(path, "mask")
    if image.dtype not in (np.uint8, np.uint16):
        raise CoreppError(f"mask image must be 8- or 16-bit, got {image.dtype}", path=path)
    if image.ndim == 3:
        image = image[:, :, :3].max(axis=2)
    return _binary(image)


def _size(a: NDArray[Any]) -> str:
    return f"{a.shape[1]}x{a.shape[0]}"


def load_frame_images(rgb_path: str | Path, depth_path: str | Path, *, mask_path: str | Path | None = None,
                      intrinsics: Intrinsics | None = None) -> FrameImages:
    """Read a frame's RGB, depth and mask, and check them against each other and the camera.

    The mask is the separate mask file when there is one (``mask_path``), else the RGBA alpha.
    (:meth:`corepp.records.Frame.load` calls this with the frame's paths and camera.)

    Args:
        rgb_path, depth_path, mask_path: The frame's files.
        intrinsics: The camera; when given, the images must be its width x height.

    Raises:
        CoreppError: Naming the file, for any of: missing file, corrupt or truncated image, RGB without alpha
            and no mask file, depth not 16-bit single-channel, depth ``.npy`` with NaN or negative values,
            rgb/depth/mask size mismatch, or image size different from the intrinsics' width x height.
    """
    rgb_path, depth_path = Path(rgb_path), Path(depth_path)
    rgb, alpha = read_rgb(rgb_path)
    depth_mm = read_depth_mm(depth_path)
    if mask_path is not None:
        mask_source = Path(mask_path)
        mask = read_mask(mask_source)
    elif alpha is not None:
        mask = _binary(alpha)
        mask_source = rgb_path
    else:
        raise CoreppError("rgb image has no alpha channel (the tuber mask) and the frame has no mask file",
                          path=rgb_path)
    if depth_mm.shape != rgb.shape[:2]:
        raise CoreppError(f"depth is {_size(depth_mm)} but rgb {rgb_path.name} is {_size(rgb)}", path=depth_path)
    if mask.shape != rgb.shape[:2]:
        raise CoreppError(f"mask is {_size(mask)} but rgb {rgb_path.name} is {_size(rgb)}", path=mask_source)
    k = intrinsics
    if k is not None and rgb.shape[:2] != (k.height, k.width):
        raise CoreppError(f"image is {_size(rgb)} but the camera intrinsics are for {k.width}x{k.height}",
                          path=rgb_path)
    return FrameImages(rgb=rgb, depth_mm=depth_mm, mask=mask)
