"""Frame nuisances as training augmentation: each perturbed copy of a training frame applies one or two of
:mod:`corepp.perturb`'s perturbations at a strength drawn at random (issue #19, "Train with the nuisances ... as
augmentation").

The strengths are drawn over ranges wider than the perturbation benchmark's fixed settings (``corepp bench
--robustness``: skirt 10 px to 5 mm above the belt, 15 % more holes, mask ±3 px, noise x2, camera ±10 mm,
brightness ±20 %), so the encoder is not trained on the benchmark's exact perturbations; the pin is not hidden
(it needs the tuber's pin colour, and the benchmark shows the pin does not move CoRe++). A perturbation that
cannot apply to a frame (no belt in view for the skirt) is replaced by another; when none applies the copy is
the recorded frame, counted by the caller.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from corepp import perturb
from corepp.camera import Intrinsics
from corepp.errors import CoreppError
from corepp.records import FrameImages
from corepp.synth.noise import DepthNoise

__all__ = ["NUISANCES", "random_nuisance"]

Nuisance = Callable[[FrameImages, Intrinsics, np.random.Generator], FrameImages]


def _skirt(im: FrameImages, k: Intrinsics, rng: np.random.Generator) -> FrameImages:
    return perturb.flank_skirt(im, band_px=float(rng.uniform(4.0, 18.0)),
                               floor_above_belt_mm=float(rng.uniform(2.0, 20.0)))


def _holes(im: FrameImages, k: Intrinsics, rng: np.random.Generator) -> FrameImages:
    return perturb.more_holes(im, rng, share=float(rng.uniform(0.05, 0.3)), blob_px=int(rng.integers(3, 11)))


def _erode(im: FrameImages, k: Intrinsics, rng: np.random.Generator) -> FrameImages:
    return perturb.erode_mask(im, px=int(rng.integers(1, 6)))


def _dilate(im: FrameImages, k: Intrinsics, rng: np.random.Generator) -> FrameImages:
    return perturb.dilate_mask(im, px=int(rng.integers(1, 6)))


def _noise(im: FrameImages, k: Intrinsics, rng: np.random.Generator) -> FrameImages:
    # the generator's D405 model (0.45 mm at 300 mm), as the benchmark takes it
    return perturb.depth_noise(im, rng, sd_mm_at_300=DepthNoise().sd_mm_at_300, factor=float(rng.uniform(1.3, 3.0)))


def _camera(im: FrameImages, k: Intrinsics, rng: np.random.Generator) -> FrameImages:
    return perturb.camera_height(im, k, shift_mm=float(rng.choice([-1.0, 1.0]) * rng.uniform(3.0, 20.0)))


def _brightness(im: FrameImages, k: Intrinsics, rng: np.random.Generator) -> FrameImages:
    return perturb.brightness(im, factor=float(rng.uniform(0.7, 1.35)))


#: The nuisances a perturbed copy draws from (name → function of the frame, its camera and a generator).
NUISANCES: dict[str, Nuisance] = {"skirt": _skirt, "holes": _holes, "erode": _erode, "dilate": _dilate,
                                  "noise": _noise, "camera": _camera, "brightness": _brightness}


# How often each is drawn: the flank skirt (the real 2025 failure, issue #19), holes and the camera height most.
_DRAW = {"skirt": 3.0, "holes": 2.0, "erode": 1.0, "dilate": 1.0, "noise": 1.0, "camera": 2.0, "brightness": 1.0}
_WEIGHTS = np.array([_DRAW[n] for n in NUISANCES]) / sum(_DRAW.values())


def random_nuisance(images: FrameImages, intrinsics: Intrinsics, rng: np.random.Generator) -> tuple[FrameImages, str]:
    """The frame under one or two nuisances of :data:`NUISANCES` (drawn from ``rng``, the skirt, holes and
    camera height more often) and their names (``"+"``-joined; ``""`` when none could apply)."""
    names = list(rng.choice(list(NUISANCES), size=len(NUISANCES), replace=False, p=_WEIGHTS))
    wanted = 1 + int(rng.random() < 0.5)
    applied: list[str] = []
    for name in names:
        if len(applied) == wanted:
            break
        try:
            images = NUISANCES[name](images, intrinsics, rng)
        except CoreppError:  # cannot apply to this frame (no belt, mask eroded away): try the next
            continue
        applied.append(name)
    return images, "+".join(applied)
