"""A RealSense D405-like depth noise model applied to clean ray-cast depth.

- Axial noise with standard deviation growing with the square of the distance (stereo: sd ~ z^2 / (f b)),
  sub-millimetre at 0.3 m, plus a faint spatially correlated wobble.
- Flying pixels: at depth discontinuities some pixels take a depth between foreground and background.
- Stereo occlusion shadows: background next to the left edge of a nearer object is seen by one imager
  only and gets no depth (width = f b (1/z_near - 1/z_far) pixels, about 5-8 px for a tuber on the belt).
- Holes: random dropouts, dark spots (little texture to match) and specular spots on tuber tops.
- Lost flanks: stereo matching fails where the surface is seen at grazing incidence (the two imagers see
  it foreshortened differently) and in a band along depth edges (the matching window straddles the
  edge), so the D405 loses a tuber's steep flanks and its silhouette. On a real 2023 frame the partial
  cloud's depth extent (0.5-99.5 percentiles) is about half the tuber's height; a ray caster without this
  dropout sees two thirds. The dropout is thresholded with spatially correlated noise, so it comes in
  ragged patches, not salt and pepper.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from corepp.arrays import BoolArray, Float32Array, FloatArray, UInt16Array

__all__ = ["DepthNoise", "DepthNoiseRanges", "apply_depth_noise"]


@dataclass(frozen=True)
class DepthNoise:
    """Parameters of the depth noise model (defaults: D405 at 1280x720, about 0.3 m).

    ``grazing_cos``: depth is lost where the cosine between the surface normal and the viewing ray falls
    below about this value (``grazing_width`` = softness, in cosine units). ``silhouette_band_px``: depth
    is lost within about this many pixels of a depth edge, on both sides (``silhouette_width_px`` =
    softness). ``dropout_patchiness``: weight of the correlated noise added to both scores before
    thresholding. The defaults were calibrated toward the real frame's extent ratio (about 0.5, see the
    module docstring; one real sample, so a direction rather than a target). ``skirt_prob``,
    ``skirt_sigma_px``, ``skirt_reach``: the flank skirt (module docstring); the default 0 = none.
    ``skirt_outer_reach``: how far (in smoothing widths) the skirt reaches on the far side of an edge (the
    belt's): there the smoothed depth runs down to the belt, so this sets how low the lowest flank depth gets.
    """

    sd_mm_at_300: float = 0.45
    wobble_mm: float = 0.25
    edge_jump_mm: float = 6.0
    flying_prob: float = 0.35
    baseline_m: float = 0.018
    fx: float = 653.763
    dropout_prob: float = 0.002
    dark_luma: float = 0.10
    dark_dropout_prob: float = 0.5
    specular_cos: float = 0.997
    specular_dropout_prob: float = 0.4
    grazing_cos: float = 0.40
    grazing_width: float = 0.08
    silhouette_band_px: float = 3.0
    silhouette_width_px: float = 1.0
    dropout_patchiness: float = 0.6
    skirt_prob: float = 0.0
    skirt_sigma_px: float = 2.0
    skirt_reach: float = 1.5
    skirt_outer_reach: float = 0.5

    @classmethod
    def random(cls, rng: np.random.Generator, ranges: DepthNoiseRanges | None = None) -> DepthNoise:
        """One recording's depth camera: every nuisance of :class:`DepthNoiseRanges` drawn uniformly."""
        r = ranges or DepthNoiseRanges()
        draw = {name: float(rng.uniform(*getattr(r, name))) for name in DepthNoiseRanges.__dataclass_fields__}
        return cls(**draw)


@dataclass(frozen=True)
class DepthNoiseRanges:
    """Inclusive ranges that :meth:`DepthNoise.random` draws each recording's depth nuisances from.

    Chosen so that the flank statistics of the frames (``corepp synth --report DIR``, README "Synthetic
    harvester recordings") span the two real frames' (extent over height 0.49 and 0.86, lowest point 29 and
    7 mm above the belt) and a little beyond, at either camera height; not fitted to either frame.
    """

    sd_mm_at_300: tuple[float, float] = (0.3, 0.9)
    wobble_mm: tuple[float, float] = (0.1, 0.45)
    flying_prob: tuple[float, float] = (0.1, 0.6)
    grazing_cos: tuple[float, float] = (0.15, 0.5)
    silhouette_band_px: tuple[float, float] = (2.0, 4.0)
    skirt_prob: tuple[float, float] = (0.0, 0.8)
    skirt_sigma_px: tuple[float, float] = (1.2, 4.5)
    skirt_outer_reach: tuple[float, float] = (0.0, 1.2)


def _low_res_noise(shape: tuple[int, int], factor: int, rng: np.random.Generator) -> Float32Array:
    """Spatially correlated unit noise: white noise on a grid ``factor`` times coarser, bilinearly upsampled.

    ``cv2.resize`` does the upsampling (about 20x faster than ``scipy.ndimage.zoom`` on a 1280x720 frame).
    """
    small = rng.standard_normal((shape[0] // factor + 2, shape[1] // factor + 2), dtype=np.float32)
    big = cv2.resize(small, (small.shape[1] * factor, small.shape[0] * factor), interpolation=cv2.INTER_LINEAR)
    return np.asarray(big[: shape[0], : shape[1]], dtype=np.float32)  # float32 in, float32 out


def _skirt(
    z_mm: Float32Array, valid: BoolArray, edge: BoolArray, dist_px: Float32Array, model: DepthNoise,
    rng: np.random.Generator,
) -> tuple[BoolArray, Float32Array] | None:
    """The flank skirt (module docstring): which pixels near a depth edge keep a smoothed depth, and that
    depth (mm); None when the model has none or the window has no depth edge.

    The smoothing width grows with the range of the edge (``skirt_sigma_px`` at 300 mm, times the square root
    of range / 300 mm): the stereo matcher's window is fixed in pixels and its disparity search coarser in
    depth further away. Which pixels keep it is
    thresholded on spatially correlated noise, so the skirt comes in patches along the outline.
    """
    if model.skirt_prob <= 0.0 or not edge.any():
        return None
    edge_m = float(np.median(z_mm[edge])) / 1000.0
    sigma = float(model.skirt_sigma_px) * float(np.sqrt(max(edge_m, 0.05) / 0.3))
    smooth = np.asarray(cv2.GaussianBlur(z_mm, (0, 0), sigma), dtype=np.float32)  # float32 in, float32 out
    reach = np.where(z_mm > smooth, np.float32(model.skirt_outer_reach * sigma), np.float32(model.skirt_reach * sigma))
    near = valid & (dist_px <= reach) & (np.abs(smooth - z_mm) > np.float32(0.5))
    score = _low_res_noise(z_mm.shape, 4, rng)
    cut = float(np.quantile(score, min(model.skirt_prob, 1.0)))
    return near & (score <= cut), smooth


def apply_depth_noise(
    depth_m: FloatArray,
    *,
    luma: FloatArray,
    facing_cos: FloatArray,
    rng: np.random.Generator,
    model: DepthNoise = DepthNoise(),
    active: BoolArray | None = None,
    unit_noise: Float32Array | None = None,
) -> UInt16Array:
    """Noisy HxW uint16 depth in mm from clean depth in metres (inf / 0 = no hit).

    Args:
        depth_m: HxW clean depth (z) in metres.
        luma: HxW rendered brightness in [0, 1] (dark spots lose depth).
        facing_cos: HxW cosine between surface normal and viewing ray (specular spots lose depth).
        rng: Random generator of this frame.
        model: Noise parameters.
        active: Optional HxW mask of pixels near which depth can jump (e.g. objects over a flat belt);
            edge effects are computed only in its dilated bounding box, which is much faster.
        unit_noise: Optional HxW standard normal field for the axial noise (drawn from ``rng`` if absent);
            the renderer passes a window of a per-recording field, which is cheaper than fresh draws.
    """
    full_h, full_w = depth_m.shape
    if active is not None and active.any():
        rr, cc = np.nonzero(active)
        pad = 12
        r0, r1 = max(rr.min() - pad, 0), min(rr.max() + pad + 1, full_h)
        c0, c1 = max(cc.min() - pad, 0), min(cc.max() + pad + 1, full_w)
    else:
        r0, r1, c0, c1 = 0, full_h, 0, full_w
    h, w = depth_m.shape
    valid = np.isfinite(depth_m) & (depth_m > 0)
    z = np.where(valid, depth_m, 0.0).astype(np.float32)
    z_mm = z * np.float32(1000.0)
    sd = np.float32(model.sd_mm_at_300) * (z / np.float32(0.3)) ** 2
    if unit_noise is None:
        unit_noise = rng.standard_normal((h, w), dtype=np.float32)
    noisy = (z_mm + sd * unit_noise
             + np.float32(model.wobble_mm) * _low_res_noise((h, w), 16, rng))

    # Flying pixels at depth edges (4-neighbourhood jumps), inside the active window.
    win = (slice(r0, r1), slice(c0, c1))
    zw, vw = z_mm[win], valid[win]
    edge = np.zeros(zw.shape, dtype=bool)
    far = np.zeros(zw.shape, dtype=np.float32)
    for axis in (0, 1):
        for shift in (1, -1):
            nb = np.roll(zw, shift, axis=axis)
            jump = vw & (nb > 0) & (np.abs(nb - zw) > model.edge_jump_mm)
            edge |= jump
            far = np.where(jump, np.maximum(far, nb), far)
    mixing = rng.random(zw.shape, dtype=np.float32)
    fly = edge & (rng.random(zw.shape, dtype=np.float32) < model.flying_prob)
    noisy[win] = np.where(fly, zw + mixing * (np.where(far > 0, far, zw) - zw) * 0.8, noisy[win])

    # Stereo occlusion shadow left of nearer surfaces.
    shadow = np.zeros((h, w), dtype=bool)
    fb = np.float32(model.fx * model.baseline_m)
    zs = z[win]
    vs = valid[win]
    inv = np.where(vs, 1.0 / np.where(vs, zs, 1.0), 0.0).astype(np.float32)
    jump = np.float32(model.edge_jump_mm / 1000.0)
    sh = np.zeros(zs.shape, dtype=bool)
    for s in range(1, 10):
        right_inv = np.zeros_like(inv)
        right_inv[:, :-s] = inv[:, s:]
        right = np.zeros_like(zs)
        right[:, :-s] = zs[:, s:]
        sh |= vs & (right > 0) & (right < zs - jump) & (fb * (right_inv - inv) >= s)
    shadow[win] = sh

    holes = rng.random((h, w), dtype=np.float32) < model.dropout_prob
    holes |= (luma < model.dark_luma) & (rng.random((h, w), dtype=np.float32) < model.dark_dropout_prob)
    spec_blob = _low_res_noise((h, w), 4, rng) > 0.0
    holes |= (
        (facing_cos > model.specular_cos)
        & spec_blob
        & (rng.random((h, w), dtype=np.float32) < model.specular_dropout_prob)
    )
    # Lost flanks and silhouette band (see the module docstring), inside the active window.
    dist = np.asarray(cv2.distanceTransform(np.where(edge, 0, 255).astype(np.uint8), cv2.DIST_L2, 3), dtype=np.float32)
    graze = (np.float32(model.grazing_cos) - facing_cos[win]) / np.float32(model.grazing_width)
    band = (np.float32(model.silhouette_band_px) - dist) / np.float32(model.silhouette_width_px)
    patch = _low_res_noise(zw.shape, 4, rng) * np.float32(model.dropout_patchiness)
    lost = np.maximum(graze, band) + patch > 0
    skirt = _skirt(zw, vw, edge, dist, model, rng)
    if skirt is not None:
        sel, smooth = skirt
        noisy[win] = np.where(sel, smooth + sd[win] * unit_noise[win], noisy[win])
        lost &= ~sel
    holes[win] |= lost
    keep = valid & ~shadow & ~holes
    out = np.where(keep, np.round(noisy), 0.0)
    return np.clip(out, 0, 65535).astype(np.uint16)
