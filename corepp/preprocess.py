"""One frame → the encoder's 4x304x304 input tensor. The ONE preprocessing used by training, evaluation,
the CLI and the viewer.

CoRe++ (``variant="corepp"``; paper, section 2.2.2 "Data input, preprocessing, augmentation, and
postprocessing"), in this order:

1. **Depth filter** (:func:`filter_depth`) on the depth under the mask: drop background and flying pixels
   that the mask lets through (histogram window, then histogram bins holding >= 5 % of the pixels).
2. **Crop** to the mask's bounding box ± ``crop_margin_px`` (clamped to the image). Everything heavy runs
   on the crop only, so a 1280x720 frame takes a few milliseconds.
3. **Mask** RGB and depth to the tuber pixels that keep a valid depth after the filter (``valid_mask``).
4. **Normalise depth**: ``d' = (d − lo) / (hi − lo)`` on valid pixels, 0 elsewhere. ``normalisation="fixed"``
   is the paper's: ``[depth_min_mm, depth_max_mm]`` = [230, 350] mm, made for the 2023 camera height (belt ≈
   345 mm); on the 2025 recordings (belt ≈ 460 mm) it puts every tuber below the window's far end and the
   published method's volumes come out at about half. ``normalisation="belt"`` (the default) places the
   same window relative to the belt depth: ``[belt − (belt_ref_mm − depth_min_mm), belt + (depth_max_mm −
   belt_ref_mm)]`` = [belt − 115, belt + 5] mm, so every camera height gives the network the same
   height-above-belt signal. The belt depth is estimated from the frame (:func:`estimate_belt_depth_mm`), or
   given (``belt_depth_mm``, the CLIs' ``--belt-depth-mm``) where no belt is in view; with neither, the fixed
   window is used and a warning says so. Values are not clipped; a warning is recorded when valid depth
   falls outside the window.
   **Holes** (``fill_holes_px``; our addition, not the paper's): a hole on the tuber is a camera's
   failure, not the tuber's shape, and the paper's masking shows it to the network as a black patch (RGB
   masked to the pixels with depth, depth 0) whose extent changes with texture and lighting. With
   ``fill_holes_px`` > 0 the tensor covers the kept pixels closed with a disc of that radius and every hole
   they enclose, within the mask; each filled pixel takes the depth of the nearest kept one and its own RGB.
   ``valid_mask`` and ``filtered_depth_mm`` (the measured cloud of the baseline and the viewer) keep the holes.
5. **Pad** centred with zeros to 304x304. A crop larger than 304 px is downscaled to fit (RGB with
   ``cv2.INTER_AREA``, depth and mask with nearest neighbour so no depth is invented at the edges), the
   factor is returned in ``scale`` and a warning is recorded; nothing is silently cut.
6. **Tensor**: RGB/255 (3 channels) + normalised depth (1), float32.

CoRe (``variant="core"``, the predecessor), as we implement it: no depth filter; RGB masked to the tuber
(the network must know which tuber is meant); the depth channel is NOT masked within the crop: every
pixel of the crop with valid depth carries ``depth_mm / 1000`` (metres), holes are 0; ``valid_mask`` and
``filtered_depth_mm`` are the mask ∩ valid depth (unfiltered). ``normalisation`` is ignored.

Holes: depth 0, negative, NaN or ±inf (float arrays) are all "no depth".
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import ClassVar, Literal

import cv2
import numpy as np
from scipy import ndimage

from corepp.config_io import Added, DictConfig, Migration
from corepp.errors import CoreppError

__all__ = [
    "PreprocessConfig",
    "Preprocessed",
    "filter_depth",
    "check_belt_depth_mm",
    "estimate_belt_depth_mm",
    "crop_box",
    "preprocess_frame",
    "preprocess_batch",
]

BORDER_WARNING = "tuber touches the image border: partly out of view"


@dataclass(frozen=True)
class PreprocessConfig(DictConfig):
    """Preprocessing settings; stored in every encoder's weights manifest (``to_dict``/``from_dict``, strict:
    :mod:`corepp.config_io`).

    Attributes:
        variant: ``"corepp"`` (CoRe++) or ``"core"`` (CoRe); see the module docstring.
        depth_min_mm, depth_max_mm: The fixed normalisation window (2023 camera height).
        normalisation: ``"belt"``: the window shifted with the belt depth (default), or the paper's ``"fixed"``.
        belt_ref_mm: Belt depth the fixed window was made for (2023: ≈ 345 mm).
        crop_margin_px: Margin around the mask's bounding box.
        size_px: Side of the square output.
        filter_window_mm: Width of the densest-depth window of the filter.
        filter_step_mm: Step of the sliding window.
        filter_bins: Histogram bins of both filter stages.
        filter_min_share: Share of pixels a bin needs to be kept.
        depth_filter: Apply the histogram depth filter (CoRe++); False keeps every masked pixel with depth (the
            filter ablation: mask bleed onto the belt or a neighbour then reaches the network).
        reference_depth_mm: Resample the crop so that a pixel spans what it would at this depth (the tuber's
            median depth over this), giving the network the same pixels per millimetre whatever the camera
            height; None = no resampling (the paper). Why: with a belt-relative depth window, the tuber's size
            in pixels is the only size cue left, and it shrinks by a quarter when the camera is 0.12 m higher
            (2025); measured, an encoder trained on both heights without it over-predicted 2023 tubers by
            +38 ml and under-predicted 2025 ones by -56 ml. Manifests written before this setting existed
            read as None (the migration in ``MIGRATIONS``).
        fill_holes_px: Fill the tensor's holes (module docstring, "Holes"): closing radius in pixels, enclosed
            holes always; 0 = off (the paper). Measured with the previous shipped encoder (README, "Robustness
            to frame perturbations"): 15 % more holes moved its volumes by a median 9.4 % unfilled. Manifests
            written before this setting read as 0.
    """

    WHAT: ClassVar[str] = "preprocessing"
    MIGRATIONS: ClassVar[tuple[Migration, ...]] = (
        Added("reference_depth_mm", None, why="encoders trained before metric resampling existed saw the crop at "
              "the camera's own pixels (the paper's preprocessing)"),
        Added("fill_holes_px", 0, why="encoders trained before hole filling saw every hole as a black patch"),
    )

    variant: Literal["corepp", "core"] = "corepp"
    depth_min_mm: float = 230.0
    depth_max_mm: float = 350.0
    normalisation: Literal["fixed", "belt"] = "belt"
    belt_ref_mm: float = 345.0
    crop_margin_px: int = 20
    size_px: int = 304
    filter_window_mm: float = 50.0
    filter_step_mm: float = 10.0
    filter_bins: int = 10
    filter_min_share: float = 0.05
    depth_filter: bool = True
    reference_depth_mm: float | None = 300.0
    fill_holes_px: int = 8

    def __post_init__(self) -> None:
        if self.variant not in ("corepp", "core"):
            raise CoreppError(f"preprocess variant must be 'corepp' or 'core', got {self.variant!r}")
        if self.normalisation not in ("fixed", "belt"):
            raise CoreppError(f"normalisation must be 'fixed' or 'belt', got {self.normalisation!r}")
        if not self.depth_max_mm > self.depth_min_mm:
            raise CoreppError(f"depth_max_mm ({self.depth_max_mm}) must exceed depth_min_mm ({self.depth_min_mm})")
        if self.crop_margin_px < 0 or self.size_px < 8:
            raise CoreppError(f"bad crop settings: margin {self.crop_margin_px}, size {self.size_px}")
        if self.filter_window_mm <= 0 or self.filter_step_mm <= 0 or self.filter_bins < 1:
            raise CoreppError("filter window, step and bins must be positive")
        if not 0.0 <= self.filter_min_share < 1.0:
            raise CoreppError(f"filter_min_share must be in [0, 1), got {self.filter_min_share}")
        if self.reference_depth_mm is not None and not 50.0 <= self.reference_depth_mm <= 5000.0:
            raise CoreppError(f"reference_depth_mm must be in 50..5000 mm (or None), got {self.reference_depth_mm}")
        if not 0 <= self.fill_holes_px <= 50:
            raise CoreppError(f"fill_holes_px must be in 0..50 px, got {self.fill_holes_px}")


@dataclass
class Preprocessed:
    """The result of :func:`preprocess_frame`.

    Attributes:
        tensor: ``[4, size_px, size_px]`` float32: RGB/255 and the depth channel.
        crop_box: ``(row0, row1, col0, col1)`` of the crop in the full image (end exclusive).
        scale: Resampling factor applied to the crop: the metric one (``reference_depth_mm``) times the
            downscale of a crop that would exceed ``size_px``.
        filtered_depth_mm: Full-size HxW uint16 depth after filter and mask (0 elsewhere); the partial
            cloud of the linear-regression baseline and the viewer.
        valid_mask: Full-size HxW bool: tuber pixels with a kept depth.
        depth_window_mm: ``(lo, hi)`` of the depth normalisation (CoRe: ``(0, 1000)``).
        belt_mm: Estimated belt depth (``normalisation="belt"`` only), else None.
        warnings: Human-readable notes (border contact, downscaling, depth outside the window, ...).
    """

    tensor: np.ndarray
    crop_box: tuple[int, int, int, int]
    scale: float
    filtered_depth_mm: np.ndarray
    valid_mask: np.ndarray
    depth_window_mm: tuple[float, float]
    belt_mm: float | None = None
    warnings: list[str] = field(default_factory=list)


def _clean_depth(depth_mm: np.ndarray) -> np.ndarray:
    """Depth as float32 mm with every hole (0, negative, NaN, inf) set to 0."""
    d = np.asarray(depth_mm)
    if d.dtype.kind == "f":
        d = np.where(np.isfinite(d) & (d > 0), d, 0).astype(np.float32)
    else:
        d = np.clip(d, 0, None).astype(np.float32)
    return d


def _filter_values(z: np.ndarray, config: PreprocessConfig) -> tuple[float, float] | None:
    """Depth range ``[lo, hi]`` (mm) to keep, given the valid depths ``z`` under the mask."""
    if z.size == 0:
        return None
    zmin, zmax = float(z.min()), float(z.max())
    kept = z
    if zmax - zmin > config.filter_window_mm:
        hist, edges = np.histogram(z, bins=config.filter_bins)
        peak = int(np.argmax(hist))
        w, step = config.filter_window_mm, config.filter_step_mm
        # Every window of width w, in steps of `step`, that overlaps the peak bin; keep the fullest
        # (the first on ties: the nearest to the camera).
        starts = np.arange(edges[peak] - w, edges[peak + 1] + 1e-9, step)
        zs = np.sort(z)
        counts = np.searchsorted(zs, starts + w, side="right") - np.searchsorted(zs, starts, side="left")
        best = float(starts[int(np.argmax(counts))])
        kept = z[(z >= best) & (z <= best + w)]
    if kept.size == 0:  # pragma: no cover - the peak bin always lies in some window
        return None
    hist, edges = np.histogram(kept, bins=config.filter_bins)
    ok = np.flatnonzero(hist >= config.filter_min_share * kept.size)
    if ok.size == 0:  # pragma: no cover - at least one bin holds >= 1/bins of the pixels
        return float(kept.min()), float(kept.max())
    return float(edges[ok[0]]), float(edges[ok[-1] + 1])


def filter_depth(
    depth_mm: np.ndarray, mask: np.ndarray, *, config: PreprocessConfig = PreprocessConfig()
) -> np.ndarray:
    """The CoRe++ histogram depth filter (step 1 of the module docstring; paper, section 2.2.2), on the whole frame.

    Of the valid depths z under the mask: if ``max − min > filter_window_mm``, take the 10-bin histogram's
    peak bin and slide a ``filter_window_mm`` window in ``filter_step_mm`` steps over every position that
    overlaps it, keeping the window with most pixels; then take a 10-bin histogram of the kept values and
    keep the range from the lowest to the highest bin holding >= ``filter_min_share`` of them. Depth outside
    that range, outside the mask, or missing becomes 0.

    Args:
        depth_mm: HxW depth in mm (uint16, or float with NaN/inf holes).
        mask: HxW mask (bool or 0/255).

    Returns:
        HxW float32 filtered depth, mm (all zeros for an empty mask or no valid depth).
    """
    d = _clean_depth(depth_mm)
    m = np.asarray(mask) > 0
    if d.shape != m.shape:
        raise CoreppError(f"depth is {d.shape[1]}x{d.shape[0]} but mask is {m.shape[1]}x{m.shape[0]}")
    out = np.where(m, d, 0).astype(np.float32)
    rng = _filter_values(out[out > 0], config)
    if rng is not None:
        lo, hi = rng
        out[(out < lo) | (out > hi)] = 0
    return out


def check_belt_depth_mm(belt_depth_mm: float | None, *, name: str = "belt depth") -> None:
    """Raise for a given belt depth outside 50..5000 mm (None = estimate it from the frame; always fine)."""
    if belt_depth_mm is not None and not (math.isfinite(belt_depth_mm) and 50.0 <= belt_depth_mm <= 5000.0):
        raise CoreppError(f"{name} {belt_depth_mm} mm is implausible (expected 50..5000 mm)")


def estimate_belt_depth_mm(depth_mm: np.ndarray, mask: np.ndarray | None = None, *, stride: int = 4) -> float | None:
    """Belt depth of a top-view frame: the mode (5 mm bins) of the farther half of the unmasked valid depth.

    The belt is the farthest large surface in view; other tubers, soil and the marked tuber are closer, and
    flying pixels are too few to form a mode. Every ``stride``-th pixel in each direction is enough.

    Returns:
        Depth in mm, or None when the frame has no unmasked valid depth.
    """
    d = _clean_depth(np.asarray(depth_mm)[::stride, ::stride])
    keep = d > 0
    if mask is not None:
        keep &= ~(np.asarray(mask)[::stride, ::stride] > 0)
    z = d[keep]
    if z.size == 0:
        return None
    far = z[z >= np.median(z)]
    edges = np.arange(np.floor(far.min()), far.max() + 5.0, 5.0)
    if edges.size < 2:
        return float(far.mean())
    hist, edges = np.histogram(far, bins=edges)
    i = int(np.argmax(hist))
    inbin = far[(far >= edges[i]) & (far <= edges[i + 1])]
    return float(np.median(inbin))


def _fill_holes(filt: np.ndarray, m_c: np.ndarray, close_px: int) -> tuple[np.ndarray, np.ndarray]:
    """The kept depth with its holes filled (module docstring, "Holes"): the cover is the kept pixels closed
    with a ``close_px`` disc, every enclosed hole filled, within the mask; each new pixel takes the depth of
    the nearest kept one. Returns the cover and its depth (mm) on the crop."""
    kept = filt > 0
    if not kept.any():
        return kept, filt
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * close_px + 1, 2 * close_px + 1))
    pad = close_px + 1  # closing near the crop's edge must not see the image border as a hole's rim
    closed = cv2.morphologyEx(np.pad(kept, pad).astype(np.uint8), cv2.MORPH_CLOSE, disc)[pad:-pad, pad:-pad] > 0
    cover = (ndimage.binary_fill_holes(closed) & m_c) | kept
    _, (ri, ci) = ndimage.distance_transform_edt(~kept, return_indices=True)
    return cover, np.where(cover, filt[ri, ci], 0).astype(np.float32)


def crop_box(mask: np.ndarray, margin_px: int) -> tuple[int, int, int, int]:
    """``(row0, row1, col0, col1)``: the mask's bounding box ± ``margin_px``, clamped (end exclusive)."""
    m = np.asarray(mask) > 0
    rows = np.flatnonzero(m.any(axis=1))
    cols = np.flatnonzero(m.any(axis=0))
    if rows.size == 0:
        raise CoreppError("mask is empty")
    h, w = m.shape
    return (
        max(0, int(rows[0]) - margin_px),
        min(h, int(rows[-1]) + 1 + margin_px),
        max(0, int(cols[0]) - margin_px),
        min(w, int(cols[-1]) + 1 + margin_px),
    )


def _check_inputs(rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    rgb = np.asarray(rgb)
    depth = np.asarray(depth_mm)
    m = np.asarray(mask)
    if rgb.ndim != 3 or rgb.shape[2] not in (3, 4):
        raise CoreppError(f"rgb must be HxWx3 (or RGBA), got shape {rgb.shape}")
    if depth.ndim == 3 and depth.shape[2] == 1:
        depth = depth[..., 0]
    if m.ndim == 3 and m.shape[2] == 1:
        m = m[..., 0]
    if depth.ndim != 2 or m.ndim != 2:
        raise CoreppError(f"depth and mask must be HxW, got {depth.shape} and {m.shape}")
    if not (rgb.shape[:2] == depth.shape == m.shape):
        raise CoreppError(
            f"image sizes differ: rgb {rgb.shape[1]}x{rgb.shape[0]}, depth {depth.shape[1]}x{depth.shape[0]}, "
            f"mask {m.shape[1]}x{m.shape[0]}"
        )
    if rgb.dtype != np.uint8:
        if rgb.dtype.kind == "f" and np.nanmax(rgb[..., :3], initial=0) <= 1.0:
            rgb = np.clip(np.nan_to_num(rgb[..., :3]) * 255.0 + 0.5, 0, 255).astype(np.uint8)
        else:
            rgb = np.clip(np.nan_to_num(rgb[..., :3].astype(np.float64)), 0, 255).astype(np.uint8)
    return rgb[..., :3], depth, m > 0


def preprocess_frame(
    rgb: np.ndarray,
    depth_mm: np.ndarray,
    mask: np.ndarray,
    *,
    config: PreprocessConfig = PreprocessConfig(),
    belt_depth_mm: float | None = None,
) -> Preprocessed:
    """Turn one RGB-D frame and the marked tuber's mask into the encoder input (see the module docstring).

    Args:
        rgb: HxWx3 uint8 (an RGBA array's alpha is ignored; floats in [0, 1] are accepted).
        depth_mm: HxW depth in mm (uint16, or float with NaN/inf as holes).
        mask: HxW mask of the tuber (bool or 0/255).
        config: Settings.
        belt_depth_mm: The belt's depth in this recording, for ``normalisation="belt"`` where the frame shows
            no belt; None = estimate it from the frame.

    Returns:
        The tensor and what the later stages need (crop box, scale, filtered depth, warnings).

    Raises:
        CoreppError: For mismatched shapes, an empty mask, or no valid depth under the mask.
    """
    rgb, depth_raw, m = _check_inputs(rgb, depth_mm, mask)
    h, w = m.shape
    warnings: list[str] = []
    r0, r1, c0, c1 = crop_box(m, config.crop_margin_px)  # raises "mask is empty"
    mr = np.flatnonzero(m.any(axis=1))
    mc = np.flatnonzero(m.any(axis=0))
    if mr[0] == 0 or mc[0] == 0 or mr[-1] == h - 1 or mc[-1] == w - 1:
        warnings.append(BORDER_WARNING)

    # Everything below works on the crop.
    m_c = m[r0:r1, c0:c1]
    d_c = _clean_depth(depth_raw[r0:r1, c0:c1])
    if not np.any(d_c[m_c] > 0):
        raise CoreppError("no valid depth under the mask (all zero / NaN)")
    belt: float | None = None
    check_belt_depth_mm(belt_depth_mm)
    if config.variant == "corepp":
        filt = (
            filter_depth(d_c, m_c, config=config) if config.depth_filter else np.where(m_c, d_c, 0).astype(np.float32)
        )
        valid = filt > 0
        if config.normalisation == "belt":
            belt = belt_depth_mm if belt_depth_mm is not None else estimate_belt_depth_mm(depth_raw, m)
            if belt is None:
                warnings.append("no belt depth visible: fixed depth window used")
                lo, hi = config.depth_min_mm, config.depth_max_mm
            else:
                lo = belt - (config.belt_ref_mm - config.depth_min_mm)
                hi = belt + (config.depth_max_mm - config.belt_ref_mm)
        else:
            lo, hi = config.depth_min_mm, config.depth_max_mm
        cover, cover_mm = valid, filt  # what the tensor covers, and its depth
        if config.fill_holes_px:
            cover, cover_mm = _fill_holes(filt, m_c, config.fill_holes_px)
        depth_ch: np.ndarray = np.where(cover, (cover_mm - lo) / (hi - lo), 0).astype(np.float32)
        zv = filt[valid]
        if zv.size and (zv.min() < lo or zv.max() > hi):
            warnings.append(
                f"tuber depth {zv.min():.0f}–{zv.max():.0f} mm is outside the normalisation window "
                f"{lo:.0f}–{hi:.0f} mm"
            )
        kept_mm = filt
        scale_mm = cover_mm[cover]
    else:  # CoRe: no filter; depth in metres on the whole crop
        valid = m_c & (d_c > 0)
        cover = valid
        depth_ch = (d_c / 1000.0).astype(np.float32)
        lo, hi = 0.0, 1000.0
        kept_mm = np.where(valid, d_c, 0)
        scale_mm = kept_mm[valid]

    rgb_c: np.ndarray = np.where(cover[..., None], rgb[r0:r1, c0:c1], 0).astype(np.uint8)
    ch, cw = valid.shape
    scale = 1.0
    size = config.size_px
    valid_t = cover  # the crop's covered pixels as resampled for the tensor
    if config.reference_depth_mm is not None and np.any(valid):
        metric = float(np.median(scale_mm)) / config.reference_depth_mm
        nw, nh = max(1, round(cw * metric)), max(1, round(ch * metric))
        if (nw, nh) != (cw, ch):
            rgb_c = cv2.resize(rgb_c, (nw, nh), interpolation=cv2.INTER_LINEAR if metric > 1 else cv2.INTER_AREA)
            depth_ch = cv2.resize(depth_ch, (nw, nh), interpolation=cv2.INTER_NEAREST)
            valid_t = cv2.resize(cover.astype(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST) > 0
            rgb_c[~valid_t] = 0
            if config.variant == "corepp":
                depth_ch[~valid_t] = 0
            scale, ch, cw = metric, nh, nw
    if ch > size or cw > size:
        down = size / max(ch, cw)
        nw, nh = min(size, max(1, round(cw * down))), min(size, max(1, round(ch * down)))
        rgb_c = cv2.resize(rgb_c, (nw, nh), interpolation=cv2.INTER_AREA)
        depth_ch = cv2.resize(depth_ch, (nw, nh), interpolation=cv2.INTER_NEAREST)
        valid_s = cv2.resize(valid_t.astype(np.uint8), (nw, nh), interpolation=cv2.INTER_NEAREST) > 0
        rgb_c[~valid_s] = 0
        if config.variant == "corepp":
            depth_ch[~valid_s] = 0
        warnings.append(f"crop {cw}x{ch} px exceeds {size} px: downscaled by {down:.3f}")
        scale *= down
        ch, cw = nh, nw

    tensor = np.zeros((4, size, size), dtype=np.float32)
    oy, ox = (size - ch) // 2, (size - cw) // 2
    tensor[:3, oy : oy + ch, ox : ox + cw] = np.moveaxis(rgb_c, 2, 0) * np.float32(1.0 / 255.0)
    tensor[3, oy : oy + ch, ox : ox + cw] = depth_ch

    filtered = np.zeros((h, w), dtype=np.uint16)
    filtered[r0:r1, c0:c1] = np.clip(np.rint(kept_mm), 0, 65535).astype(np.uint16)
    valid_full = np.zeros((h, w), dtype=bool)
    valid_full[r0:r1, c0:c1] = valid
    return Preprocessed(
        tensor=tensor,
        crop_box=(r0, r1, c0, c1),
        scale=scale,
        filtered_depth_mm=filtered,
        valid_mask=valid_full,
        depth_window_mm=(float(lo), float(hi)),
        belt_mm=belt,
        warnings=warnings,
    )


def preprocess_batch(
    frames: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]],
    *,
    config: PreprocessConfig = PreprocessConfig(),
) -> np.ndarray:
    """Stack :func:`preprocess_frame` tensors of ``(rgb, depth_mm, mask)`` triples into ``[B, 4, S, S]``.

    Raises:
        CoreppError: From the first bad frame, prefixed with its index.
    """
    out = np.zeros((len(frames), 4, config.size_px, config.size_px), dtype=np.float32)
    for i, (rgb, depth, mask) in enumerate(frames):
        try:
            out[i] = preprocess_frame(rgb, depth, mask, config=config).tensor
        except CoreppError as err:
            raise CoreppError(f"frame {i}: {err.problem}", path=err.path) from err
    return out
