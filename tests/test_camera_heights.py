"""2025 frames work without configuration: the same tuber reaches the network the same way under both set-ups.

The 2025 recordings had the camera higher (belt at ~460 mm instead of ~345 mm). With the paper's fixed
depth window the published method predicts about a third of the volume there, because every depth value is
shifted by the camera height. The default belt-relative window gives the network the height above the belt,
so the same tuber gives the same depth channel under both set-ups.
"""

from __future__ import annotations

import numpy as np
import pytest

from corepp.data import open_dataset
from corepp.preprocess import PreprocessConfig, preprocess_frame
from corepp.synth import SynthConfig, synthesize


def _depth_channel_median(root, config: PreprocessConfig) -> float:
    tuber = open_dataset(root).tubers()[0]
    frame = min(tuber.frames, key=lambda f: abs(f.vertical_px - 360))  # the most central frame
    images = frame.load()
    pre = preprocess_frame(images.rgb, images.depth_mm, images.mask, config=config)
    return float(np.median(pre.tensor[3][pre.tensor[3] != 0]))


@pytest.mark.slow
def test_one_tuber_gives_the_same_depth_input_at_both_camera_heights(tmp_path):
    roots = {}
    for setup in ("2023", "2025"):
        roots[setup] = tmp_path / setup
        synthesize(roots[setup], SynthConfig(tubers=1, seed=31, split="test", setup=setup, frames_per_tuber=(3, 3),
                                             neighbours=(2, 4), progress=False))
    assert open_dataset(roots["2023"]).tubers()[0].volume_ml == open_dataset(roots["2025"]).tubers()[0].volume_ml
    belt = {s: _depth_channel_median(r, PreprocessConfig()) for s, r in roots.items()}
    fixed = {s: _depth_channel_median(r, PreprocessConfig(normalisation="fixed")) for s, r in roots.items()}
    # Belt-relative: the same height above the belt, so the same normalised depth (a few mm of pose and
    # sensor noise apart: 0.05 of the 120 mm window is 6 mm).
    assert belt["2025"] == pytest.approx(belt["2023"], abs=0.05), belt
    # The paper's fixed window: the 2025 tuber sits ~115 mm further away, about a whole window off.
    assert fixed["2025"] - fixed["2023"] > 0.8, fixed
