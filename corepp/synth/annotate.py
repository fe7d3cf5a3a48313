"""Annotator-like polygon masks, as the real masks were drawn.

The real masks were drawn by hand with LabelMe (paper, "3D shape completion network"): polygons with
straight edges whose vertices were clicked along the visible silhouette. A chord between two clicks cuts a
few pixels into the tuber where the outline is convex, and a click a little outside puts belt or neighbour
pixels into the mask. Those bleed pixels carry the belt's or the neighbour's depth, which is what the
histogram depth filter of the preprocessing exists to remove; a generator with exact masks never exercises
it.

:func:`polygon_mask` turns the exact visible mask into such a polygon: 12-40 vertices in all (split over
the visible pieces by perimeter), spaced unevenly along the contour, each pushed along the outline's normal
by a per-frame bias plus a few pixels of jitter.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from corepp.arrays import BoolArray, Float64Array

__all__ = ["PolygonStyle", "polygon_mask"]


@dataclass(frozen=True)
class PolygonStyle:
    """How an annotator draws (pixels at 1280x720).

    Attributes:
        vertices: Inclusive range of the total number of polygon vertices per frame.
        min_piece_vertices: Fewest vertices of the polygon around one visible piece.
        min_piece_share: Visible pieces smaller than this share of the largest are not annotated.
        bias_px: Range of the per-frame mean offset of the clicks along the outward normal (negative = inside).
        jitter_px: Range of the per-frame standard deviation of a click's offset along the normal.
        tangent_jitter_px: Standard deviation of a click's offset along the outline.
        spacing_jitter: Relative unevenness of the spacing of the clicks along the outline.
    """

    vertices: tuple[int, int] = (12, 40)
    min_piece_vertices: int = 5
    min_piece_share: float = 0.05
    bias_px: tuple[float, float] = (-0.5, 1.5)
    jitter_px: tuple[float, float] = (1.0, 2.5)
    tangent_jitter_px: float = 1.0
    spacing_jitter: float = 0.35

    @classmethod
    def random(cls, rng: np.random.Generator) -> PolygonStyle:
        """One annotator's habits, drawn per recording: a careful one clicks on or just inside the outline, a
        hasty one a few pixels out (the mask's bleed varies between recordings, not only between frames)."""
        centre = float(rng.uniform(-0.5, 1.5))
        spread = float(rng.uniform(0.8, 2.5))
        return cls(bias_px=(centre - 1.0, centre + 1.0), jitter_px=(0.7 * spread, 1.3 * spread))


_PAD_PX = 12
_SUBPIXEL_SHIFT = 4  # cv2.fillPoly fixed point: vertex coordinates in 1/16 px


def _outward_normals(contour: Float64Array, inside: BoolArray, origin: Float64Array) -> Float64Array:
    """Unit normals of a closed pixel contour (Nx2, x/y), pointing out of ``inside`` (the cropped mask)."""
    n = len(contour)
    step = min(3, max(1, n // 4))
    tangent = np.roll(contour, -step, axis=0) - np.roll(contour, step, axis=0)
    normal = np.stack([tangent[:, 1], -tangent[:, 0]], axis=1).astype(np.float64)
    normal /= np.maximum(np.linalg.norm(normal, axis=1, keepdims=True), 1e-9)
    # Orientation of OpenCV's traversal is not worth deriving: probe 2 px along the normals and flip if the
    # probes land inside more often than outside.
    probe = np.rint(contour + 2.0 * normal - origin).astype(int)
    h, w = inside.shape
    ok = (probe[:, 0] >= 0) & (probe[:, 0] < w) & (probe[:, 1] >= 0) & (probe[:, 1] < h)
    hits = inside[probe[ok, 1], probe[ok, 0]]
    if hits.size and hits.mean() > 0.5:
        normal = -normal
    return normal


def polygon_mask(exact: BoolArray, rng: np.random.Generator, style: PolygonStyle = PolygonStyle()) -> BoolArray:
    """An annotator's polygon around the visible pixels ``exact`` (HxW bool); same shape, bool.

    Returns ``exact`` unchanged (a copy) when it is empty.
    """
    h, w = exact.shape
    if not exact.any():
        return exact.copy()
    rows, cols = np.nonzero(exact)
    r0, r1 = max(int(rows.min()) - _PAD_PX, 0), min(int(rows.max()) + _PAD_PX + 1, h)
    c0, c1 = max(int(cols.min()) - _PAD_PX, 0), min(int(cols.max()) + _PAD_PX + 1, w)
    crop = exact[r0:r1, c0:c1]
    contours, _ = cv2.findContours(crop.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
    pieces = [c[:, 0, :].astype(np.float64) for c in contours if len(c) >= 8]
    if not pieces:
        return exact.copy()
    areas = np.array([cv2.contourArea(p.astype(np.float32)) for p in pieces])
    keep = areas >= style.min_piece_share * areas.max()
    pieces = [p for p, k in zip(pieces, keep) if k]
    perims = np.array([len(p) for p in pieces], dtype=np.float64)
    n_total = int(rng.integers(style.vertices[0], style.vertices[1] + 1))
    n_per = np.maximum(np.round(n_total * perims / perims.sum()).astype(int), style.min_piece_vertices)
    bias = rng.uniform(*style.bias_px)
    sd = rng.uniform(*style.jitter_px)
    origin = np.zeros(2)
    polys = []
    for contour, n_v in zip(pieces, n_per):
        n_pts = len(contour)
        n_v = int(min(n_v, n_pts // 2))
        gaps = np.maximum(1.0 + style.spacing_jitter * rng.uniform(-1.0, 1.0, n_v), 0.2)
        pos = np.cumsum(gaps) / gaps.sum() * n_pts + rng.uniform(0.0, n_pts)
        idx = np.unique(np.floor(pos).astype(int) % n_pts)
        base = contour[idx]
        normals = _outward_normals(contour, crop, origin)[idx]
        tangents = np.stack([-normals[:, 1], normals[:, 0]], axis=1)
        offset = (bias + sd * rng.standard_normal(len(idx)))[:, None] * normals
        offset += style.tangent_jitter_px * rng.standard_normal(len(idx))[:, None] * tangents
        # Contour points are pixel centres; a click on the boundary is half a pixel further out.
        verts = base + 0.5 * normals + offset
        polys.append(np.rint(verts * (1 << _SUBPIXEL_SHIFT)).astype(np.int32))
    canvas = np.zeros(crop.shape, dtype=np.uint8)
    cv2.fillPoly(canvas, polys, 1, lineType=cv2.LINE_8, shift=_SUBPIXEL_SHIFT)
    out = np.zeros((h, w), dtype=bool)
    out[r0:r1, c0:c1] = canvas.astype(bool)
    return out
