"""Each frame perturbation of corepp.perturb does what it says, on a small hand-made frame."""

from __future__ import annotations

import numpy as np
import pytest

from corepp import perturb
from corepp.camera import Intrinsics
from corepp.errors import CoreppError
from corepp.records import FrameImages

H, W = 120, 160
BELT_MM, TUBER_MM = 345, 300
SKIN = (180, 150, 110)
INTRINSICS = Intrinsics(width=W, height=H, fx=150.0, fy=150.0, cx=79.5, cy=59.5)


def disc(radius: float, centre: tuple[float, float] = (60.0, 80.0)) -> np.ndarray:
    rows, cols = np.mgrid[:H, :W]
    return (rows - centre[0]) ** 2 + (cols - centre[1]) ** 2 <= radius**2


def frame(radius: float = 30.0, centre: tuple[float, float] = (60.0, 80.0)) -> FrameImages:
    """A flat-topped tuber (a disc at 300 mm) on a belt at 345 mm, skin-coloured on a dark belt."""
    mask = disc(radius, centre)
    depth = np.full((H, W), BELT_MM, dtype=np.uint16)
    depth[mask] = TUBER_MM
    rgb = np.full((H, W, 3), 40, dtype=np.uint8)
    rgb[mask] = SKIN
    return FrameImages(rgb=rgb, depth_mm=depth, mask=mask)


def copies(images: FrameImages) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    return images.rgb.copy(), images.depth_mm.copy(), images.mask.copy()


def assert_untouched(images: FrameImages, before: tuple[np.ndarray, np.ndarray, np.ndarray]) -> None:
    for a, b in zip((images.rgb, images.depth_mm, images.mask), before):
        np.testing.assert_array_equal(a, b)


# --- flank skirt -----------------------------------------------------------------------------------------------


def test_flank_skirt_slopes_the_edge_band_down_to_just_above_the_belt():
    im = frame()
    im.depth_mm[im.mask & ~disc(26.0)] = 0  # the flank lost, as the generator writes it
    before = copies(im)
    out = perturb.flank_skirt(im, band_px=10.0, floor_above_belt_mm=5.0)
    assert_untouched(im, before)  # pure
    np.testing.assert_array_equal(out.mask, im.mask)
    np.testing.assert_array_equal(out.depth_mm[~im.mask], im.depth_mm[~im.mask])  # belt untouched
    assert (out.depth_mm[im.mask] > 0).all()  # the lost flank has depth again
    # Along a radius: the tuber's depth deeper than the band, then monotonically down toward the belt,
    # the outermost masked pixel at belt - 5 mm.
    row = out.depth_mm[60, 80:].astype(int)
    inside = np.flatnonzero(im.mask[60, 80:])
    profile = row[inside]
    assert (profile[:15] == TUBER_MM).all()
    assert (np.diff(profile) >= 0).all()
    assert profile[-1] == BELT_MM - 5
    assert TUBER_MM < profile[-5] < BELT_MM - 5


def test_flank_skirt_without_a_belt_or_a_core_is_not_applied():
    im = frame()
    no_belt = FrameImages(im.rgb, np.where(im.mask, im.depth_mm, 0).astype(np.uint16), im.mask)
    with pytest.raises(CoreppError, match="no belt"):
        perturb.flank_skirt(no_belt)
    with pytest.raises(CoreppError, match="inside the edge"):
        perturb.flank_skirt(frame(radius=6.0), band_px=10.0)


# --- holes, mask, noise -----------------------------------------------------------------------------------------


def test_more_holes_removes_the_share_asked_for_only_under_the_mask_and_is_seeded():
    im = frame()
    before = copies(im)
    out = perturb.more_holes(im, np.random.default_rng(1), share=0.2, blob_px=4)
    assert_untouched(im, before)
    lost = (im.depth_mm > 0) & (out.depth_mm == 0)
    assert not lost[~im.mask].any()
    assert lost[im.mask].mean() == pytest.approx(0.2, abs=0.01)
    again = perturb.more_holes(im, np.random.default_rng(1), share=0.2, blob_px=4)
    other = perturb.more_holes(im, np.random.default_rng(2), share=0.2, blob_px=4)
    np.testing.assert_array_equal(again.depth_mm, out.depth_mm)
    assert (other.depth_mm != out.depth_mm).any()
    # In patches, not salt and pepper: most lost pixels have a lost 4-neighbour.
    neighbours = np.zeros_like(lost)
    neighbours[1:] |= lost[:-1]
    neighbours[:-1] |= lost[1:]
    assert (neighbours[lost]).mean() > 0.8


@pytest.mark.parametrize("px", [2, 3])
def test_mask_erosion_and_dilation_move_the_outline_by_px(px):
    im = frame(radius=30.0)
    eroded = perturb.erode_mask(im, px=px).mask
    dilated = perturb.dilate_mask(im, px=px).mask
    assert eroded.sum() == pytest.approx(disc(30.0 - px).sum(), rel=0.03)
    assert dilated.sum() == pytest.approx(disc(30.0 + px).sum(), rel=0.03)
    assert (eroded <= im.mask).all() and (im.mask <= dilated).all()
    np.testing.assert_array_equal(perturb.erode_mask(im, px=px).depth_mm, im.depth_mm)
    with pytest.raises(CoreppError, match="nothing is left"):
        perturb.erode_mask(frame(radius=2.0), px=3)


def test_depth_noise_multiplies_the_standard_deviation_and_keeps_holes():
    im = frame()
    im.depth_mm[:5] = 0
    sd_at_300 = 4.0  # well above the 1 mm rounding
    out = perturb.depth_noise(im, np.random.default_rng(0), sd_mm_at_300=sd_at_300, factor=2.0)
    diff = out.depth_mm.astype(float) - im.depth_mm
    tuber = im.mask
    # The added noise is sqrt(2² - 1) x the sensor's, so that both together are 2x it.
    assert diff[tuber].std() == pytest.approx(np.sqrt(3.0) * sd_at_300, rel=0.05)
    belt = ~im.mask & (im.depth_mm > 0)
    assert diff[belt].std() == pytest.approx(np.sqrt(3.0) * sd_at_300 * (BELT_MM / 300) ** 2, rel=0.05)
    assert (out.depth_mm[:5] == 0).all()


# --- camera height -------------------------------------------------------------------------------------------------


@pytest.mark.parametrize("shift_mm", [10.0, -10.0])
def test_camera_height_shifts_depth_and_scales_about_the_principal_point(shift_mm):
    radius, centre = 24.0, (40.0, 50.0)  # off the principal point (59.5, 79.5)
    im = frame(radius, centre)
    out = perturb.camera_height(im, INTRINSICS, shift_mm=shift_mm)
    s = TUBER_MM / (TUBER_MM + shift_mm)
    assert np.median(out.depth_mm[out.mask]) == TUBER_MM + shift_mm
    assert (out.depth_mm[~out.mask & (out.depth_mm > 0)] == BELT_MM + shift_mm).all()
    assert out.mask.sum() == pytest.approx(im.mask.sum() * s**2, rel=0.03)
    rows, cols = np.nonzero(out.mask)
    assert rows.mean() == pytest.approx(INTRINSICS.cy + s * (centre[0] - INTRINSICS.cy), abs=0.3)
    assert cols.mean() == pytest.approx(INTRINSICS.cx + s * (centre[1] - INTRINSICS.cx), abs=0.3)
    # The mask still covers the tuber's pixels (its outline's RGB is interpolated with the belt's).
    inner = perturb.erode_mask(out, px=2).mask
    assert np.abs(out.rgb[inner].astype(int) - SKIN).max() <= 8


# --- pin ------------------------------------------------------------------------------------------------------------


def test_the_pin_is_found_by_its_colour_and_in_painted_with_the_skin():
    im = frame()
    pin = disc(5.0, (55.0, 85.0))
    albedo = (0.08, 0.55, 0.18)  # green (corepp.synth.pin.PIN_RGB)
    shade = 0.8
    im.rgb[pin] = np.clip(255 * (shade * np.asarray(albedo)) ** (1 / 2.2), 0, 255).astype(np.uint8)
    found = perturb.find_pin(im, albedo)
    assert (found & pin).sum() / (found | pin).sum() > 0.8
    out = perturb.hide_pin(im, found)
    np.testing.assert_array_equal(out.depth_mm, im.depth_mm)
    np.testing.assert_array_equal(out.mask, im.mask)
    assert np.abs(out.rgb[pin].astype(int) - SKIN).max() <= 3  # the skin around it, nothing green left
    # Another colour is not this pin; a frame without a pin has none to hide.
    assert not perturb.find_pin(im, (0.42, 0.12, 0.58)).any()  # purple
    assert not perturb.find_pin(frame(), albedo).any()
    with pytest.raises(CoreppError, match="no pin"):
        perturb.hide_pin(frame(), perturb.find_pin(frame(), albedo))


def test_dark_belt_bleed_is_not_a_white_pin():
    im = frame()
    im.mask[:, :] = disc(34.0)  # the mask bleeds 4 px onto the dark grey belt
    assert not perturb.find_pin(im, (0.90, 0.90, 0.88)).any()


# --- brightness ---------------------------------------------------------------------------------------------------


def test_brightness_scales_rgb_and_clips():
    im = frame()
    im.rgb[0, 0] = (100, 250, 0)
    out = perturb.brightness(im, factor=1.2)
    assert tuple(out.rgb[0, 0]) == (120, 255, 0)
    assert tuple(perturb.brightness(im, factor=0.8).rgb[0, 0]) == (80, 200, 0)
    np.testing.assert_array_equal(out.depth_mm, im.depth_mm)
