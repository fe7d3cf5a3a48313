"""Frame nuisances as encoder augmentation (corepp.train.nuisance) and their perturbed copies in training."""

from __future__ import annotations

import numpy as np

from corepp.camera import Intrinsics
from corepp.preprocess import PreprocessConfig, preprocess_frame
from corepp.records import FrameImages
from corepp.train.encoder import PreparedFrames, _batch_inputs
from corepp.train.nuisance import NUISANCES, random_nuisance

H, W = 160, 200
K = Intrinsics(width=W, height=H, fx=200.0, fy=200.0, cx=99.5, cy=79.5)


def _frame() -> FrameImages:
    """An ellipsoidal tuber (40 mm high) on a belt at 345 mm, its lower flanks lost as holes."""
    yy, xx = np.mgrid[:H, :W]
    r2 = ((yy - 80) / 35) ** 2 + ((xx - 100) / 50) ** 2
    mask = r2 < 1
    depth = np.full((H, W), 345.0)
    depth[mask] = 345.0 - 40.0 * np.sqrt(1 - r2[mask])
    depth[mask & (r2 > 0.8)] = 0
    rng = np.random.default_rng(0)
    rgb = np.where(mask[..., None], (180, 150, 110), 40).astype(np.uint8) + rng.integers(0, 20, (H, W, 3), np.uint8)
    return FrameImages(rgb=rgb, depth_mm=np.rint(depth).astype(np.uint16), mask=mask)


def test_each_nuisance_changes_the_frame_and_a_draw_is_seeded():
    im = _frame()
    for name, fn in NUISANCES.items():
        out = fn(im, K, np.random.default_rng(1))
        changed = [not np.array_equal(a, b) for a, b in
                   ((out.rgb, im.rgb), (out.depth_mm, im.depth_mm), (out.mask, im.mask))]
        assert any(changed), name
    a, names_a = random_nuisance(im, K, np.random.default_rng([0, 5, 1]))
    b, names_b = random_nuisance(im, K, np.random.default_rng([0, 5, 1]))
    assert names_a == names_b and names_a
    np.testing.assert_array_equal(a.depth_mm, b.depth_mm)
    np.testing.assert_array_equal(a.rgb, b.rgb)
    assert 1 <= len(names_a.split("+")) <= 2


def test_nuisance_strengths_are_drawn_not_the_benchmarks_fixed_ones():
    im = _frame()
    skirts = {int((NUISANCES["skirt"](im, K, np.random.default_rng(s)).depth_mm != im.depth_mm).sum())
              for s in range(6)}
    assert len(skirts) > 3  # band width and floor vary from draw to draw


def test_batches_mix_recorded_frames_and_their_perturbed_copies():
    t = preprocess_frame(*(lambda f: (f.rgb, f.depth_mm, f.mask))(_frame()), config=PreprocessConfig()).tensor
    tensors = np.stack([t, t]).astype(np.float16)
    copies = np.stack([np.stack([t + 1, t + 2]), np.stack([t + 1, t + 2])]).astype(np.float16)
    prepared = PreparedFrames(frames=[], tensors=tensors, failures=[], copies=copies)
    picked = {float(np.round(_batch_inputs(prepared, np.array([0, 1]), np.random.default_rng(s))[0].max() - t.max()))
              for s in range(20)}
    assert picked == {0.0, 1.0, 2.0}  # the recorded frame or either copy
    plain = PreparedFrames(frames=[], tensors=tensors, failures=[])
    np.testing.assert_array_equal(_batch_inputs(plain, np.array([1]), np.random.default_rng(0))[0],
                                  tensors[1].astype(np.float32))
