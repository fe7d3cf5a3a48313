"""Tests of corepp.preprocess: the CoRe++ depth filter, crop/mask/normalise/pad, and every defined outcome."""

from __future__ import annotations

import time

import numpy as np
import pytest

from corepp.errors import CoreppError
from corepp.preprocess import (
    BORDER_WARNING,
    PreprocessConfig,
    estimate_belt_depth_mm,
    filter_depth,
    preprocess_batch,
    preprocess_frame,
)

BELT_MM = 345.0


def _scene(
    h: int = 240,
    w: int = 320,
    centre: tuple[int, int] = (120, 160),
    axes: tuple[int, int] = (40, 60),
    belt_mm: float = BELT_MM,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A top view of one ellipsoidal tuber (45 mm high) on a flat belt; rgb, uint16 depth, bool mask."""
    rng = np.random.default_rng(seed)
    yy, xx = np.mgrid[0:h, 0:w]
    r2 = ((yy - centre[0]) / axes[0]) ** 2 + ((xx - centre[1]) / axes[1]) ** 2
    inside = r2 < 1
    depth = np.full((h, w), belt_mm)
    depth[inside] = belt_mm - 45.0 * np.sqrt(1 - r2[inside])
    depth = np.rint(depth).astype(np.uint16)
    rgb = rng.integers(0, 256, size=(h, w, 3), dtype=np.uint8)
    return rgb, depth, inside


# The paper's pixel geometry (no metric resampling of the crop): the layout tests check exact pixels.
PIXELS = PreprocessConfig(reference_depth_mm=None)


def test_filter_drops_outliers_and_keeps_the_tuber() -> None:
    rgb, depth, mask = _scene()
    # the mask leaks onto the belt on one side, and some pixels are far flying pixels
    leak = np.zeros_like(mask)
    leak[118:123, 221:226] = True  # 25 belt pixels right of the tuber
    depth = depth.copy()
    fly = np.argwhere(mask)[::150]
    depth[fly[:, 0], fly[:, 1]] = 600
    out = filter_depth(depth, mask | leak)
    assert out.dtype == np.float32 and out.shape == depth.shape
    assert np.all(out[fly[:, 0], fly[:, 1]] == 0)  # flying pixels gone
    assert np.all(out[~(mask | leak)] == 0)  # nothing outside the mask
    kept = out[out > 0]
    assert kept.max() < 400 and kept.min() >= 300
    assert np.count_nonzero(out) >= 0.9 * mask.sum()  # the tuber itself survives


def test_filter_keeps_a_compact_range_unchanged_and_handles_empty_masks() -> None:
    depth = np.full((10, 10), 300, np.uint16)
    depth[:5] = 320  # range 20 mm <= 50 mm: no window step; both bins hold 50 %
    mask = np.ones((10, 10), bool)
    np.testing.assert_array_equal(filter_depth(depth, mask), depth.astype(np.float32))
    assert not filter_depth(depth, np.zeros_like(mask)).any()
    assert not filter_depth(np.zeros_like(depth), mask).any()
    with pytest.raises(CoreppError, match="mask"):
        filter_depth(depth, mask[:5])


def test_tensor_layout_values_and_crop() -> None:
    rgb, depth, mask = _scene()
    res = preprocess_frame(rgb, depth, mask, config=PIXELS)
    t = res.tensor
    assert t.shape == (4, 304, 304) and t.dtype == np.float32
    assert res.crop_box == (81 - 20, 159 + 1 + 20, 101 - 20, 219 + 1 + 20)
    assert res.scale == 1.0 and res.warnings == []
    r0, r1, c0, c1 = res.crop_box
    ch, cw = r1 - r0, c1 - c0
    oy, ox = (304 - ch) // 2, (304 - cw) // 2
    # the centre pixel of the tuber: rgb/255 and (d - 230) / 120
    cy, cx = 120 - r0 + oy, 160 - c0 + ox
    np.testing.assert_allclose(t[:3, cy, cx], rgb[120, 160] / 255.0, rtol=1e-6)
    assert t[3, cy, cx] == pytest.approx((depth[120, 160] - 230.0) / 120.0, rel=1e-6)
    # outside the tuber everything is zero, also in the padding
    assert not t[:, :oy].any() and not t[:, :, :ox].any()
    outside = ~res.valid_mask[r0:r1, c0:c1]
    assert not t[:, oy : oy + ch, ox : ox + cw][:, outside].any()
    # the filter may trim the steep rim (rare depths) but keeps the tuber, and never adds pixels
    v = res.valid_mask
    assert not (v & ~mask).any() and v.sum() >= 0.9 * mask.sum()
    np.testing.assert_array_equal(res.filtered_depth_mm[v], depth[v])
    assert res.filtered_depth_mm.dtype == np.uint16 and not res.filtered_depth_mm[~v].any()


def test_same_input_same_bytes_and_batch() -> None:
    frames = [_scene(seed=1), _scene(centre=(100, 120), seed=2)]
    a = preprocess_batch(frames)
    b = preprocess_batch(frames)
    assert a.shape == (2, 4, 304, 304) and a.tobytes() == b.tobytes()
    np.testing.assert_array_equal(a[1], preprocess_frame(*frames[1]).tensor)
    rgb, depth, mask = frames[0]
    with pytest.raises(CoreppError, match="frame 1: mask is empty"):
        preprocess_batch([frames[0], (rgb, depth, np.zeros_like(mask))])


def test_empty_mask_and_no_depth_under_the_mask() -> None:
    rgb, depth, mask = _scene()
    with pytest.raises(CoreppError, match="mask is empty"):
        preprocess_frame(rgb, depth, np.zeros_like(mask))
    d = depth.copy()
    d[mask] = 0
    with pytest.raises(CoreppError, match="no valid depth under the mask"):
        preprocess_frame(rgb, d, mask)
    nan = depth.astype(np.float32)
    nan[mask] = np.nan
    with pytest.raises(CoreppError, match="no valid depth"):
        preprocess_frame(rgb, nan, mask)


def test_nan_and_inf_depth_are_holes() -> None:
    rgb, depth, mask = _scene()
    d = depth.astype(np.float64)
    holes = np.zeros_like(mask)
    holes[110:115, 150:170] = True
    d[holes] = np.nan
    d[120, 100:110] = np.inf
    res = preprocess_frame(rgb, d, mask)
    assert np.all(np.isfinite(res.tensor))
    assert not res.valid_mask[holes].any() and not res.filtered_depth_mm[holes].any()
    holes[120, 100:110] = True
    ref = preprocess_frame(rgb, np.where(holes, 0, depth).astype(np.uint16), mask)
    assert res.tensor.tobytes() == ref.tensor.tobytes()


def test_tuber_touching_the_border_is_processed_with_a_warning() -> None:
    rgb, depth, mask = _scene(centre=(10, 300), axes=(30, 40))
    res = preprocess_frame(rgb, depth, mask)
    assert BORDER_WARNING in res.warnings
    r0, r1, c0, c1 = res.crop_box
    assert r0 == 0 and c1 == 320  # clamped
    assert not (res.valid_mask & ~mask).any() and res.valid_mask.sum() >= 0.9 * mask.sum()


def test_large_crop_is_downscaled_not_cut() -> None:
    rgb, depth, mask = _scene(h=480, w=640, centre=(240, 320), axes=(150, 200))
    res = preprocess_frame(rgb, depth, mask, config=PIXELS)
    r0, r1, c0, c1 = res.crop_box
    width = np.flatnonzero(mask.any(axis=0)).size
    assert c1 - c0 == width + 40 and res.scale == pytest.approx(304 / (width + 40))
    assert any("downscaled" in w for w in res.warnings)
    t = res.tensor
    cols = np.flatnonzero(t[3].any(axis=0))
    rows = np.flatnonzero(t[3].any(axis=1))
    # the whole tuber is in the tensor: its width is the scaled width (with 20 px margins scaled too)
    kept_width = np.flatnonzero(res.valid_mask.any(axis=0)).size
    assert cols[-1] - cols[0] + 1 == pytest.approx(kept_width * res.scale, abs=2)
    assert rows[0] > 0 and rows[-1] < 303 and cols[0] > 0 and cols[-1] < 303
    # nearest-neighbour depth: every depth value in the tensor is an original normalised depth
    orig = np.unique(((depth[mask].astype(np.float32) - 230.0) / 120.0).astype(np.float32))
    vals = np.unique(t[3][t[3] != 0])
    assert np.all(np.isin(vals, orig))
    assert np.all(t[:3][:, t[3] == 0] == 0)  # rgb masked consistently with depth


def test_shape_mismatch() -> None:
    rgb, depth, mask = _scene()
    with pytest.raises(CoreppError, match="differ"):
        preprocess_frame(rgb[:-1], depth, mask)
    with pytest.raises(CoreppError, match="differ"):
        preprocess_frame(rgb, depth[:, :-1], mask)
    with pytest.raises(CoreppError, match="rgb"):
        preprocess_frame(rgb[..., 0], depth, mask)


def test_belt_normalisation_follows_camera_height() -> None:
    rgb, depth, mask = _scene()
    rgb2, depth_high, mask2 = _scene(belt_mm=460.0)
    assert estimate_belt_depth_mm(depth_high, mask2) == pytest.approx(460.0, abs=1)
    paper = PreprocessConfig(normalisation="fixed", reference_depth_mm=None)
    fixed = preprocess_frame(rgb, depth, mask, config=paper)
    high_fixed = preprocess_frame(rgb2, depth_high, mask2, config=paper)
    assert any("outside the normalisation window" in w for w in high_fixed.warnings)
    assert PreprocessConfig().normalisation == "belt"  # the default: 2025 frames work without configuration
    belt = preprocess_frame(rgb2, depth_high, mask2, config=PIXELS)
    assert belt.belt_mm == pytest.approx(460.0, abs=1)
    assert belt.depth_window_mm == pytest.approx((345.0, 465.0), abs=1)
    np.testing.assert_allclose(belt.tensor[3], fixed.tensor[3], atol=0.01)
    assert belt.warnings == []
    # no belt in view (mask covers every valid pixel): fixed window with a warning
    only = np.where(mask, depth, 0).astype(np.uint16)
    res = preprocess_frame(rgb, only, mask, config=PIXELS)
    assert res.depth_window_mm == (230.0, 350.0) and any("belt" in w for w in res.warnings)
    # ...unless the belt depth is given (the CLIs' --belt-depth-mm): then the window follows it
    given = preprocess_frame(rgb2, np.where(mask2, depth_high, 0).astype(np.uint16), mask2, belt_depth_mm=460.0,
                             config=PIXELS)
    assert given.depth_window_mm == pytest.approx((345.0, 465.0)) and given.warnings == []
    np.testing.assert_allclose(given.tensor[3], fixed.tensor[3], atol=0.01)
    with pytest.raises(CoreppError, match="belt depth"):
        preprocess_frame(rgb, depth, mask, belt_depth_mm=-3.0)


def test_core_variant_uses_metres_without_filter_or_depth_mask() -> None:
    rgb, depth, mask = _scene()
    d = depth.copy()
    fly = np.argwhere(mask)[::150]
    d[fly[:, 0], fly[:, 1]] = 600
    res = preprocess_frame(rgb, d, mask, config=PreprocessConfig(variant="core", reference_depth_mm=None))
    assert np.all(res.filtered_depth_mm[fly[:, 0], fly[:, 1]] == 600)  # no filter
    r0, r1, c0, c1 = res.crop_box
    ch, cw = r1 - r0, c1 - c0
    oy, ox = (304 - ch) // 2, (304 - cw) // 2
    np.testing.assert_allclose(res.tensor[3, oy : oy + ch, ox : ox + cw], d[r0:r1, c0:c1] / 1000.0, rtol=1e-6)
    assert res.tensor[3, oy, ox] == pytest.approx(BELT_MM / 1000.0)  # belt visible in the depth channel
    assert not res.tensor[:3, oy, ox].any()  # but rgb is masked to the tuber


def test_config_round_trip_and_validation() -> None:
    cfg = PreprocessConfig(variant="core", normalisation="belt", crop_margin_px=10)
    assert PreprocessConfig.from_dict(cfg.to_dict()) == cfg
    with pytest.raises(CoreppError, match="unknown preprocessing"):
        PreprocessConfig.from_dict({**cfg.to_dict(), "gamma": 1})
    with pytest.raises(CoreppError):
        PreprocessConfig(variant="nope")  # type: ignore[arg-type]
    with pytest.raises(CoreppError):
        PreprocessConfig(depth_min_mm=400.0)


def test_full_hd_frame_is_fast() -> None:
    rgb, depth, mask = _scene(h=720, w=1280, centre=(360, 640), axes=(45, 70))
    preprocess_frame(rgb, depth, mask)
    t0 = time.perf_counter()
    for _ in range(5):
        preprocess_frame(rgb, depth, mask, config=PreprocessConfig(normalisation="belt"))
    per_frame_s = (time.perf_counter() - t0) / 5
    assert per_frame_s < 0.05  # a few ms here; loose bound for a shared 2-core machine


def test_depth_filter_ablation_keeps_the_mask_bleed() -> None:
    # A mask that bleeds onto the belt: the filter drops those pixels, the ablation keeps them.
    rgb, depth, mask = _scene()
    depth = np.where(mask, depth.astype(np.int32) - 20, depth).astype(np.uint16)  # flanks lost, as on a D405
    bleed = mask.copy()
    rows, cols = np.nonzero(mask)
    bleed[rows.min() : rows.max(), cols.max() : cols.max() + 6] = True
    with_filter = preprocess_frame(rgb, depth, bleed)
    without = preprocess_frame(rgb, depth, bleed, config=PreprocessConfig(depth_filter=False))
    assert without.valid_mask.sum() > with_filter.valid_mask.sum()
    assert without.filtered_depth_mm.max() > with_filter.filtered_depth_mm.max()  # the belt's depth reached it


def test_metric_resampling_gives_the_same_pixels_per_mm_at_both_camera_heights() -> None:
    # The same 80 x 120 mm tuber seen from 345 mm (belt) and from 460 mm: 0.75x as many pixels across there.
    rgb, depth, mask = _scene(axes=(40, 60))
    rgb2, depth2, mask2 = _scene(axes=(30, 45), belt_mm=460.0)
    low, high = preprocess_frame(rgb, depth, mask), preprocess_frame(rgb2, depth2, mask2)
    assert high.scale / low.scale == pytest.approx(np.median(depth2[mask2]) / np.median(depth[mask]), rel=0.01)
    n_low, n_high = (np.count_nonzero(p.tensor[3]) for p in (low, high))
    assert n_high == pytest.approx(n_low, rel=0.06)  # without resampling it would be 0.56x
    assert np.count_nonzero(preprocess_frame(rgb2, depth2, mask2, config=PIXELS).tensor[3]) < 0.7 * n_low
    # the full-size outputs (partial cloud, viewer) are not resampled
    assert high.valid_mask.shape == mask2.shape and high.valid_mask.sum() <= mask2.sum()
    # manifests written before the setting existed keep the paper's pixels
    assert PreprocessConfig.from_dict({k: v for k, v in PreprocessConfig().to_dict().items()
                                       if k != "reference_depth_mm"}).reference_depth_mm is None


def _with_holes(depth: np.ndarray, mask: np.ndarray, seed: int = 3) -> np.ndarray:
    """The depth with 6x6 px holes punched at random on the tuber, away from its outline."""
    rng = np.random.default_rng(seed)
    out = depth.copy()
    rows, cols = np.nonzero(mask)
    for k in rng.choice(rows.size, 12, replace=False):
        r, c = rows[k], cols[k]
        if mask[r - 9 : r + 10, c - 9 : c + 10].all():
            out[r - 3 : r + 3, c - 3 : c + 3] = 0
    return out


def test_hole_filling_hides_holes_from_the_tensor_and_keeps_them_in_the_measured_cloud() -> None:
    rgb, depth, mask = _scene()
    holed = _with_holes(depth, mask)
    assert (holed == 0).sum() > 100
    plain = PreprocessConfig(fill_holes_px=0, reference_depth_mm=None)  # the paper's masking
    filled = PreprocessConfig(fill_holes_px=4, reference_depth_mm=None)
    full = preprocess_frame(rgb, depth, mask, config=filled)
    with_holes = preprocess_frame(rgb, holed, mask, config=filled)
    # The paper's masking shows every hole as a black patch (depth 0, RGB 0) ...
    unfilled = preprocess_frame(rgb, holed, mask, config=plain).tensor
    assert np.abs(unfilled - preprocess_frame(rgb, depth, mask, config=plain).tensor).max() > 0.5
    # ... filled, the holes take their nearest neighbour's depth (3 px away at most: within 5 mm on this
    # tuber's flanks, 1 mm on average) and their own RGB.
    window_mm = with_holes.depth_window_mm[1] - with_holes.depth_window_mm[0]
    error_mm = np.abs(with_holes.tensor[3] - full.tensor[3]) * window_mm
    assert error_mm.max() < 5.0 and error_mm[full.tensor[3] > 0].mean() < 0.1
    np.testing.assert_array_equal(with_holes.tensor[:3], full.tensor[:3])
    # The measured cloud (the baseline's and the viewer's) keeps the holes.
    assert not with_holes.valid_mask[holed == 0].any()
    assert (with_holes.filtered_depth_mm[holed == 0] == 0).all()


def test_hole_filling_stays_inside_the_mask_and_old_manifests_read_without_it() -> None:
    rgb, depth, mask = _scene()
    cut = depth.copy()
    cut[:, 160:] = 0  # half the tuber has no depth at all: an open side, not a hole
    out = preprocess_frame(rgb, cut, mask, config=PreprocessConfig(fill_holes_px=4, reference_depth_mm=None))
    r0, r1, c0, c1 = out.crop_box
    covered = out.tensor[3] > 0
    assert covered.sum() < 0.6 * mask.sum()  # the open half is not filled in
    assert covered.sum() <= mask[r0:r1, c0:c1].sum()
    old = {k: v for k, v in PreprocessConfig().to_dict().items() if k != "fill_holes_px"}
    assert PreprocessConfig.from_dict(old).fill_holes_px == 0  # encoders trained before it keep their input
    with pytest.raises(CoreppError, match="fill_holes_px"):
        PreprocessConfig(fill_holes_px=-1)
