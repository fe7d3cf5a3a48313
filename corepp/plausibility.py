"""Is this frame one tuber seen by a belt camera? One check over every input of a frame, for every method.

Preprocessing (:mod:`corepp.preprocess`) accepts any non-empty mask with some depth under it, and the networks
then return a confident volume whatever they were given: a one-pixel mask got 113.5 ml from CoRe++, a mask of
two separate blobs 57.9 ml (and 671 ml from the linear regression), an all-255 alpha 545 ml for a 51 ml tuber.
So before any method runs, :func:`check_frame` goes through what a real recording can get wrong in each input:

- **intrinsics**: a ``depth_scale`` other than millimetres (the depth would be read 10x off), a principal
  point outside the image;
- **mask**: empty, most of the frame, a handful of pixels, several separate regions (two tubers, or a tuber
  and a neighbour's part), specks apart from the tuber, holes inside it;
- **size**: the mask's length and width in millimetres at the frame's depth against the real range;
- **depth**: none, too little, or too far / too near under the mask (a saturated sensor, not millimetres);
- **rgb**: a uniform image under the mask (a blank or saturated exposure).

Where nothing sensible can be said the frame is refused (:attr:`FrameCheck.problem`, one line; the batch
commands record it as the failed row's reason); otherwise the check's warnings go into the row and the
console, and the mask the methods get has its holes filled and its specks removed (:attr:`FrameCheck.mask`).
The bounds and where they come from are in the README, "Bad input: what a frame is checked for".
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from corepp.arrays import BoolArray, FloatArray, UInt8Array, UInt16Array
from corepp.camera import Intrinsics

__all__ = [
    "FrameCheck",
    "check_frame",
    "MAX_MASK_SHARE",
    "MIN_MASK_PIXELS",
    "REGION_SHARE",
    "TUBER_LENGTH_MM",
    "TUBER_WIDTH_MM",
    "REFUSED_LENGTH_MM",
    "TUBER_DEPTH_MM",
    "MIN_DEPTH_SHARE",
    "MM_DEPTH_SCALE",
]

log = logging.getLogger(__name__)

# A tuber covers a few per cent of a belt camera's frame (a 150 mm tuber at 310 mm: ~7 % of a D405 frame).
# A mask over half the frame is an alpha channel left at 255 or a mask of the wrong object.
MAX_MASK_SHARE = 0.5
# Fewer pixels than this carry no shape: a speck of a segmentation, or a tuber leaving the view.
MIN_MASK_PIXELS = 30
# A connected part of the mask with at least this share of the largest part's pixels is a separate region
# (two regions = two tubers, or one and part of another); smaller parts are specks, removed with a warning.
REGION_SHARE = 0.1
# The real tubers of both seasons (README, "Bad input: what a frame is checked for"): 20 ml (2025, 5 %
# quantile) to 588 ml (2025, largest), major axes 5.7-11.5 cm (2023, 5-95 %), aspect 1.1-2.0. A 20 ml tuber
# of aspect 1.1 is about 35 mm long and 30 mm wide; a 588 ml one of aspect 2 about 165 mm long and 85 mm wide
# (from above, the middle axis is the width). Outside these ranges, with a margin for the mask's outline,
# the frame is warned about (millimetres at the median depth under the mask, from the intrinsics' fx, fy).
TUBER_LENGTH_MM = (25.0, 200.0)
TUBER_WIDTH_MM = (15.0, 130.0)
# Outside these lengths nothing sensible can be said (a speck, or the whole belt): the frame is refused.
REFUSED_LENGTH_MM = (10.0, 400.0)
# The belt is 0.3-0.5 m below the camera (2023: 345 mm, 2025: 460 mm; README, "Synthetic harvester
# recordings"). A median depth under the mask outside this range is a saturated sensor (65535), depth not in
# millimetres, or a camera no harvester has: refused.
TUBER_DEPTH_MM = (100.0, 2000.0)
# Below this share of the mask's pixels with depth, the partial cloud and the depth channel rest on few pixels.
MIN_DEPTH_SHARE = 0.25
# Depth units per metre of a depth image in millimetres (the only unit corepp reads; Open3D's default).
MM_DEPTH_SCALE = 1000.0


@dataclass
class FrameCheck:
    """The verdict of :func:`check_frame`.

    Attributes:
        mask: The HxW mask the methods should use: holes filled, specks removed (the input mask when neither).
        problem: Why the frame cannot be one tuber seen by a belt camera (one line), or "" when it can.
        warnings: What is odd but still allows a volume (each goes into the row's reason).
    """

    mask: BoolArray
    problem: str = ""
    warnings: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problem


def _refuse(problem: str, mask: BoolArray, warnings: list[str]) -> FrameCheck:
    return FrameCheck(mask, problem, warnings)


def _check_intrinsics(intrinsics: Intrinsics, warnings: list[str]) -> str:
    scale = float(intrinsics.depth_scale)
    if not math.isclose(scale, MM_DEPTH_SCALE, rel_tol=1e-3):
        return (f"the camera intrinsics declare depth_scale {scale:g} (depth units per metre), but corepp reads "
                f"depth in millimetres (depth_scale {MM_DEPTH_SCALE:g}): convert the depth images to millimetres")
    if not (0 <= intrinsics.cx <= intrinsics.width and 0 <= intrinsics.cy <= intrinsics.height):
        warnings.append(f"the intrinsics' principal point ({intrinsics.cx:.0f}, {intrinsics.cy:.0f}) lies outside "
                        f"the {intrinsics.width}x{intrinsics.height} image: intrinsics of another camera?")
    return ""


def _clean_mask(mask: BoolArray, warnings: list[str]) -> tuple[BoolArray, str]:
    """The mask with specks removed and holes filled, or the problem when it is not one region."""
    n, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    areas = stats[1:, cv2.CC_STAT_AREA]
    order = np.argsort(areas)[::-1]
    largest = int(areas[order[0]])
    regions = [int(areas[i]) for i in order if areas[i] >= max(MIN_MASK_PIXELS, REGION_SHARE * largest)]
    if len(regions) > 1:
        sizes = ", ".join(f"{a:,}" for a in regions[:4]) + (", ..." if len(regions) > 4 else "")
        return mask, (f"mask has {len(regions)} separate regions ({sizes} px): not one tuber (two tubers under "
                      "one mask, or a neighbour's part?)")
    keep = labels == int(order[0]) + 1
    specks = int(mask.sum()) - largest
    if specks:
        warnings.append(f"mask has {n - 2} speck(s) apart from the tuber ({specks} px): removed")
    # Holes: background not connected to the image border (through 4-connectivity, as the 8-connected mask
    # can enclose it).
    _, blabels = cv2.connectedComponents((~keep).astype(np.uint8), connectivity=4)
    border = np.unique(np.concatenate([blabels[0], blabels[-1], blabels[:, 0], blabels[:, -1]]))
    holes = (blabels > 0) & ~np.isin(blabels, border)
    if holes.any():
        n_holes = len(np.unique(blabels[holes]))
        warnings.append(f"mask has {n_holes} hole(s) inside the tuber ({int(holes.sum())} px): filled")
        keep = keep | holes
    return keep, ""


def _touches_border_of(crop: BoolArray, r0: int, r1: int, c0: int, c1: int, shape: tuple[int, ...]) -> bool:
    """Whether the mask ``crop`` (at rows r0:r1, columns c0:c1 of an image of ``shape``) touches the image border."""
    return bool((r0 == 0 and crop[0].any()) or (r1 == shape[0] and crop[-1].any())
                or (c0 == 0 and crop[:, 0].any()) or (c1 == shape[1] and crop[:, -1].any()))


def check_frame(rgb: UInt8Array, depth_mm: UInt16Array | FloatArray, mask: BoolArray | UInt8Array,
                intrinsics: Intrinsics) -> FrameCheck:
    """Check one frame's RGB, depth, mask and camera for being one tuber seen by a belt camera (module docstring).

    Args:
        rgb: HxWx3 uint8.
        depth_mm: HxW depth in millimetres (0, or for a float image NaN, = none).
        mask: HxW mask of the tuber (bool or 0/255).
        intrinsics: The camera that took the frame.

    Returns:
        The verdict: a refusal (``problem``), warnings, and the mask to use.
    """
    m = np.ascontiguousarray(mask if mask.dtype == bool else np.greater(mask, 0), dtype=np.bool_)
    warnings: list[str] = []
    problem = _check_intrinsics(intrinsics, warnings)
    if problem:
        return _refuse(problem, m, warnings)
    # Everything below works on the mask's bounding box (+1 px, so the background around the tuber is one
    # region): on a 1280x720 frame the whole-frame version cost 5x the preprocessing.
    x, y, w, h = cv2.boundingRect(m.view(np.uint8))
    if w == 0 or h == 0:
        return _refuse("mask is empty", m, warnings)
    r0, r1 = max(0, y - 1), min(m.shape[0], y + h + 1)
    c0, c1 = max(0, x - 1), min(m.shape[1], x + w + 1)
    n_px = int(np.count_nonzero(m[r0:r1, c0:c1]))
    share = n_px / m.size
    if share > MAX_MASK_SHARE:
        return _refuse(f"mask covers {100 * share:.0f} % of the frame (more than {100 * MAX_MASK_SHARE:.0f} %): "
                       "not one tuber's mask (an alpha channel left at 255?)", m, warnings)
    if n_px < MIN_MASK_PIXELS:
        return _refuse(f"mask has {n_px} pixel(s): too few to be a tuber (at least {MIN_MASK_PIXELS})", m, warnings)
    crop, problem = _clean_mask(m[r0:r1, c0:c1], warnings)
    if problem:
        return _refuse(problem, m, warnings)
    if not np.array_equal(crop, m[r0:r1, c0:c1]):
        m = m.copy()
        m[r0:r1, c0:c1] = crop
    at_border = r0 == 0 or c0 == 0 or r1 == m.shape[0] or c1 == m.shape[1]

    depth = np.asarray(depth_mm)[r0:r1, c0:c1][crop].astype(np.float64)
    valid = depth[np.isfinite(depth) & (depth > 0)]
    if valid.size == 0:
        return _refuse("no valid depth under the mask (all zero / NaN)", m, warnings)
    median_mm = float(np.median(valid))
    lo_mm, hi_mm = TUBER_DEPTH_MM
    if median_mm > hi_mm:
        return _refuse(f"depth under the mask is {median_mm:.0f} mm (median), beyond the {hi_mm:.0f} mm a belt "
                       "camera sees: saturated depth, or depth not in millimetres", m, warnings)
    if median_mm < lo_mm:
        return _refuse(f"depth under the mask is {median_mm:.0f} mm (median), nearer than the {lo_mm:.0f} mm a "
                       "belt camera sees: depth not in millimetres?", m, warnings)
    depth_share = valid.size / depth.size
    if depth_share < MIN_DEPTH_SHARE:
        warnings.append(f"only {100 * depth_share:.0f} % of the mask has depth: the volume rests on few pixels")

    # Size at the frame's depth: the mask's minimum-area rectangle, in pixels, scaled by depth / focal length.
    contours, _ = cv2.findContours(crop.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    (_, _), (w_px, h_px), _ = cv2.minAreaRect(np.vstack(contours))
    mm_per_px = median_mm / (0.5 * (intrinsics.fx + intrinsics.fy))
    length_mm, width_mm = (max(w_px, h_px) + 1) * mm_per_px, (min(w_px, h_px) + 1) * mm_per_px
    size = f"mask is {length_mm:.0f} x {width_mm:.0f} mm at {median_mm:.0f} mm depth"
    if not REFUSED_LENGTH_MM[0] <= length_mm <= REFUSED_LENGTH_MM[1]:
        return _refuse(f"{size}: no tuber is {'that small' if length_mm < REFUSED_LENGTH_MM[0] else 'that large'} "
                       f"(real tubers are {TUBER_LENGTH_MM[0]:.0f}-{TUBER_LENGTH_MM[1]:.0f} mm long)", m, warnings)
    # A tuber partly out of view is shorter (preprocessing warns of that). The crop's +1 px margin is cut only
    # at the image border, so a mask touching the border gives a crop reaching it.
    in_view = not (at_border and _touches_border_of(crop, r0, r1, c0, c1, m.shape))
    if length_mm > TUBER_LENGTH_MM[1] or width_mm > TUBER_WIDTH_MM[1] or (
            in_view and (length_mm < TUBER_LENGTH_MM[0] or width_mm < TUBER_WIDTH_MM[0])):
        warnings.append(f"{size}, outside the real tubers' {TUBER_LENGTH_MM[0]:.0f}-{TUBER_LENGTH_MM[1]:.0f} x "
                        f"{TUBER_WIDTH_MM[0]:.0f}-{TUBER_WIDTH_MM[1]:.0f} mm: not one whole tuber, or wrong "
                        "intrinsics?")

    colours = np.asarray(rgb)[r0:r1, c0:c1, :3][crop].astype(np.float64)
    if colours.size and float(colours.std(axis=0).max()) < 2.0:
        warnings.append(f"rgb under the mask is uniform ({', '.join(f'{v:.0f}' for v in colours.mean(axis=0))}): "
                        "a blank or saturated exposure?")
    return FrameCheck(m, warnings=warnings)
