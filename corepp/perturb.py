"""Frame-level perturbations: what a real belt camera does differently from the generator, applied to a frame.

Each function is pure (a new :class:`corepp.records.FrameImages`, the input untouched), typed, and takes its
randomness from the generator it is given, so the perturbation benchmark (:mod:`corepp.robustness`,
``corepp bench --robustness``) and, later, training augmentation get the same pixels from the same seed.
A perturbation that cannot apply to a frame (no belt in view, a mask eroded away, no pin found) raises
:class:`corepp.errors.CoreppError` saying why; it never returns the frame unchanged as if it had applied.

- :func:`flank_skirt`: masked pixels near the mask's edge get a depth sloping down toward the belt, as the
  stereo camera's smoothing and flying pixels give a real tuber's flanks (the generator loses them instead).
- :func:`more_holes`: extra patches without depth on the tuber.
- :func:`erode_mask`, :func:`dilate_mask`: the annotator's outline a few pixels inside or outside.
- :func:`depth_noise`: the axial depth noise multiplied (noise growing with distance squared, as the D405's).
- :func:`camera_height`: the camera higher or lower above the belt; tuber and belt move together, so every
  depth shifts by the same amount and the image scales about the principal point.
- :func:`find_pin`, :func:`hide_pin`: the coloured thumbtack of every dataset tuber (the paper's Discussion
  warns the encoder may key on it) found by its known colour and in-painted with the skin around it.
- :func:`brightness`: the RGB scaled (lighting).
"""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
from scipy import ndimage

from corepp.arrays import BoolArray, FloatArray, UInt8Array, UInt16Array
from corepp.camera import Intrinsics
from corepp.errors import CoreppError
from corepp.preprocess import estimate_belt_depth_mm
from corepp.records import FrameImages

__all__ = [
    "flank_skirt",
    "more_holes",
    "erode_mask",
    "dilate_mask",
    "depth_noise",
    "camera_height",
    "find_pin",
    "hide_pin",
    "brightness",
]

# The tone curve the pin's albedo is compared through (an sRGB-like camera response).
TONE_GAMMA = 2.2


def _depth_u16(depth_mm: FloatArray) -> UInt16Array:
    """Depth in mm rounded to the uint16 a depth PNG holds (valid depth stays >= 1 mm: no new holes)."""
    return np.clip(np.rint(depth_mm), 1, 65535).astype(np.uint16)


def _box(mask: BoolArray, pad: int) -> tuple[slice, slice]:
    """The mask's bounding box grown by ``pad`` pixels, clamped to the image."""
    rows = np.flatnonzero(mask.any(axis=1))
    cols = np.flatnonzero(mask.any(axis=0))
    if rows.size == 0:
        raise CoreppError("mask is empty")
    h, w = mask.shape
    return (slice(max(0, rows[0] - pad), min(h, rows[-1] + 1 + pad)),
            slice(max(0, cols[0] - pad), min(w, cols[-1] + 1 + pad)))


def flank_skirt(images: FrameImages, *, band_px: float = 10.0, floor_above_belt_mm: float = 5.0,
                belt_depth_mm: float | None = None) -> FrameImages:
    """Give every masked pixel within ``band_px`` of the mask's edge a depth sloping down toward the belt.

    A pixel at distance ``d`` (pixels, 1 at the outermost masked pixel) from the edge takes the depth of the
    nearest masked pixel deeper inside than the band, moved linearly toward ``belt - floor_above_belt_mm``:
    the outermost pixels end that far above the belt, pixels ``band_px`` in keep the tuber's depth. Holes in
    the band get depth too: where a real D405 smooths the flank down to the belt, the generator writes holes.

    Args:
        images: The frame.
        band_px: Width of the skirt, in pixels.
        floor_above_belt_mm: How far above the belt the skirt's outer edge ends (a real 2025 frame: 7 mm).
        belt_depth_mm: The belt's depth; None = estimated from the frame
            (:func:`corepp.preprocess.estimate_belt_depth_mm`).

    Raises:
        CoreppError: No belt in view, or no masked pixel with depth inside the band.
    """
    if band_px <= 0:
        raise CoreppError(f"flank skirt: band_px must be positive, got {band_px}")
    mask = np.asarray(images.mask, dtype=bool)
    belt = belt_depth_mm if belt_depth_mm is not None else estimate_belt_depth_mm(images.depth_mm, mask)
    if belt is None:
        raise CoreppError("flank skirt: no belt depth visible")
    floor = belt - floor_above_belt_mm
    win = _box(mask, 2)
    m = mask[win]
    d = images.depth_mm[win].astype(np.float64)
    dist = ndimage.distance_transform_edt(m)  # masked pixels: distance to the nearest unmasked one (>= 1)
    inner = m & (dist > band_px) & (d > 0)
    if not inner.any():
        raise CoreppError(f"flank skirt: no masked pixel with depth more than {band_px:g} px inside the edge")
    _, idx = ndimage.distance_transform_edt(~inner, return_indices=True)
    z_ref = d[idx[0], idx[1]]
    band = m & (dist <= band_px)
    t = (dist - 1.0) / band_px  # 0 at the outermost pixel
    sloped = np.maximum(z_ref, floor + (z_ref - floor) * t)  # never nearer the camera than the flank's top
    out = images.depth_mm.copy()
    out[win] = np.where(band, _depth_u16(sloped), images.depth_mm[win])
    return replace(images, depth_mm=out)


def more_holes(images: FrameImages, rng: np.random.Generator, *, share: float = 0.15,
               blob_px: int = 6) -> FrameImages:
    """Remove the depth of ``share`` of the tuber's masked pixels with depth, in patches about ``blob_px`` wide
    (thresholded smooth noise, as the generator's own dropout), so holes come as a stereo camera's do."""
    if not 0.0 <= share < 1.0:
        raise CoreppError(f"more holes: share must be in [0, 1), got {share}")
    mask = np.asarray(images.mask, dtype=bool)
    win = _box(mask, 0)
    h, w = mask[win].shape
    factor = max(1, int(blob_px))
    small = rng.standard_normal((h // factor + 2, w // factor + 2)).astype(np.float32)
    noise = cv2.resize(small, (small.shape[1] * factor, small.shape[0] * factor),
                       interpolation=cv2.INTER_LINEAR)[:h, :w]
    candidates = mask[win] & (images.depth_mm[win] > 0)
    if not candidates.any() or share == 0.0:
        return replace(images, depth_mm=images.depth_mm.copy())
    threshold = np.quantile(noise[candidates], 1.0 - share)
    out = images.depth_mm.copy()
    out[win] = np.where(candidates & (noise > threshold), 0, images.depth_mm[win])
    return replace(images, depth_mm=out)


def _disc(px: int) -> UInt8Array:
    return np.asarray(cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * px + 1, 2 * px + 1)), dtype=np.uint8)


def erode_mask(images: FrameImages, *, px: int) -> FrameImages:
    """The mask shrunk by ``px`` pixels (a disc): an outline drawn inside the tuber.

    Raises:
        CoreppError: Nothing of the mask is left.
    """
    if px < 1:
        raise CoreppError(f"mask erosion: px must be >= 1, got {px}")
    mask = cv2.erode(np.asarray(images.mask, dtype=np.uint8), _disc(px)) > 0
    if not mask.any():
        raise CoreppError(f"mask erosion: nothing is left of the mask after {px} px")
    return replace(images, mask=mask)


def dilate_mask(images: FrameImages, *, px: int) -> FrameImages:
    """The mask grown by ``px`` pixels (a disc): an outline that bleeds onto the belt or a neighbour."""
    if px < 1:
        raise CoreppError(f"mask dilation: px must be >= 1, got {px}")
    return replace(images, mask=cv2.dilate(np.asarray(images.mask, dtype=np.uint8), _disc(px)) > 0)


def depth_noise(images: FrameImages, rng: np.random.Generator, *, sd_mm_at_300: float,
                factor: float = 2.0) -> FrameImages:
    """The axial depth noise multiplied by ``factor``: every pixel with depth ``z`` gets Gaussian noise of
    ``sqrt(factor² − 1) · sd_mm_at_300 · (z / 300 mm)²``, so that with the sensor's own noise of
    ``sd_mm_at_300 · (z / 300)²`` (a stereo camera's, growing with distance squared) the standard deviation
    is ``factor`` times the original. Holes stay holes."""
    if factor < 1.0 or sd_mm_at_300 < 0:
        raise CoreppError(f"depth noise: factor must be >= 1 and sd >= 0, got {factor} and {sd_mm_at_300}")
    d = images.depth_mm.astype(np.float64)
    valid = d > 0
    sd = math.sqrt(factor**2 - 1.0) * sd_mm_at_300 * (d / 300.0) ** 2
    noisy = d + sd * rng.standard_normal(d.shape)
    return replace(images, depth_mm=np.where(valid, _depth_u16(noisy), 0).astype(np.uint16))


def camera_height(images: FrameImages, intrinsics: Intrinsics, *, shift_mm: float) -> FrameImages:
    """The frame as seen from a camera ``shift_mm`` higher above the belt (negative: lower).

    Tuber and belt move together, so every depth grows by ``shift_mm`` and the image scales about the
    principal point by ``z / (z + shift_mm)``, with ``z`` the tuber's median depth (one scale for the whole
    image: exact for the tuber, within a fraction of a per cent for the belt). RGB is resampled bilinearly,
    depth and mask with the nearest pixel (no depth is invented between tuber and belt); pixels that come
    into view from outside the image are black, without depth and unmasked.

    Raises:
        CoreppError: No depth under the mask (nothing to take the scale from), or a shift that puts the
            tuber at or behind the camera.
    """
    mask = np.asarray(images.mask, dtype=bool)
    z = images.depth_mm[mask & (images.depth_mm > 0)]
    if z.size == 0:
        raise CoreppError("camera height: no depth under the mask")
    z_mm = float(np.median(z))
    if z_mm + shift_mm <= 0:
        raise CoreppError(f"camera height: a shift of {shift_mm} mm puts the tuber behind the camera")
    s = z_mm / (z_mm + shift_mm)
    h, w = mask.shape
    warp = np.array([[s, 0.0, (1.0 - s) * intrinsics.cx], [0.0, s, (1.0 - s) * intrinsics.cy]])
    rgb = np.asarray(cv2.warpAffine(images.rgb, warp, (w, h), flags=cv2.INTER_LINEAR, borderValue=(0, 0, 0)),
                     dtype=np.uint8)
    depth = cv2.warpAffine(images.depth_mm, warp, (w, h), flags=cv2.INTER_NEAREST, borderValue=0)
    moved = cv2.warpAffine(mask.astype(np.uint8), warp, (w, h), flags=cv2.INTER_NEAREST, borderValue=0) > 0
    shifted = np.where(depth > 0, _depth_u16(depth.astype(np.float64) + shift_mm), 0).astype(np.uint16)
    return FrameImages(rgb=rgb, depth_mm=shifted, mask=moved)


def find_pin(images: FrameImages, pin_rgb: tuple[float, float, float], *, min_area_px: int = 15,
             tolerance: float = 0.15) -> BoolArray:
    """The pixels of the pin of albedo ``pin_rgb`` inside the mask (HxW bool; all False when none is found).

    Colours are compared as chromaticities (``rgb / (r + g + b)``, which shading does not change): a masked
    pixel is the pin's when it is nearer the pin's colour (its albedo through the camera's tone curve) than
    the skin's (the mask's median), clearly off the skin's (by more than 0.04), within ``tolerance`` of the
    pin's, and not dark (at least half the skin's median brightness: belt bleeding into the mask is dark, and
    grey like a white pin). The largest such blob of at least ``min_area_px`` pixels, after a 3x3 opening, is
    the pin.
    """
    mask = np.asarray(images.mask, dtype=bool)
    out = np.zeros(mask.shape, dtype=bool)
    if not mask.any():
        return out
    win = _box(mask, 0)
    m = mask[win]
    rgb = images.rgb[win][..., :3].astype(np.float64)
    lum = rgb.sum(axis=-1)
    chroma = rgb / np.maximum(lum, 1.0)[..., None]
    skin = np.median(chroma[m], axis=0)
    pin = np.asarray(pin_rgb, dtype=np.float64) ** (1.0 / TONE_GAMMA)
    pin = pin / max(pin.sum(), 1e-9)
    to_pin = np.linalg.norm(chroma - pin, axis=-1)
    to_skin = np.linalg.norm(chroma - skin, axis=-1)
    cand = m & (to_pin < to_skin) & (to_skin > 0.04) & (to_pin < tolerance) & (lum > 0.5 * np.median(lum[m]))
    cand = cv2.morphologyEx(cand.astype(np.uint8), cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    n, labels, stats, _ = cv2.connectedComponentsWithStats(cand, connectivity=8)
    if n < 2:
        return out
    areas = stats[1:, cv2.CC_STAT_AREA]
    best = int(np.argmax(areas))
    if areas[best] >= min_area_px:
        out[win] = labels == best + 1
    return out


def hide_pin(images: FrameImages, pin_px: BoolArray, *, rim_px: int = 2, radius_px: float = 5.0) -> FrameImages:
    """In-paint the RGB of ``pin_px`` (HxW bool, as :func:`find_pin` gives it; grown by ``rim_px`` to take its
    shaded rim) from the pixels around it (OpenCV's Telea in-painting, ``radius_px``); depth and mask stay (the
    pin head is 2.5-4 mm tall).

    Raises:
        CoreppError: ``pin_px`` is empty (nothing to hide; see :func:`find_pin`).
    """
    pin_px = np.asarray(pin_px, dtype=bool)
    if not pin_px.any():
        raise CoreppError("pin: no pin pixels to hide")
    region = cv2.dilate(pin_px.astype(np.uint8), _disc(rim_px)) if rim_px > 0 else pin_px.astype(np.uint8)
    rgb = cv2.inpaint(np.ascontiguousarray(images.rgb[..., :3]), region, radius_px, cv2.INPAINT_TELEA)
    return replace(images, rgb=np.asarray(rgb, dtype=np.uint8))


def brightness(images: FrameImages, *, factor: float) -> FrameImages:
    """The RGB multiplied by ``factor`` (rounded, clipped to 0..255); depth and mask stay."""
    if factor <= 0:
        raise CoreppError(f"brightness: factor must be positive, got {factor}")
    rgb = np.clip(np.rint(images.rgb.astype(np.float64) * factor), 0, 255).astype(np.uint8)
    return replace(images, rgb=rgb)
