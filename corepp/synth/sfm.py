"""The structure-from-motion-like frame the ground-truth files are written in.

Real ground truth is not centred: the SfM meshes and their 20k clouds sit where the tuber stood on the
photographing bolt, about 0.11 m above the origin, with the long axis near vertical and an arbitrary turn about
it (measured on real 2023 and 2025 clouds). Code that assumes centred ground truth (a metric, a cube, an
overlay) must fail on synthetic data exactly as it would on real data, so the generator writes that frame too:
the shape is made in its principal frame (x longest, z shortest, centre of mass at the origin) and moved by
:func:`sfm_transform` before it is written. The pose sidecar stores the transform (key
``principal_to_sfm``) next to the per-frame file -> camera poses.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from corepp.arrays import Float64Array

__all__ = ["SfmFrame", "sfm_transform"]

# Principal x (long axis) -> file z (up), principal y -> file x, principal z -> file y: a proper rotation.
_LONG_AXIS_UP = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])


@dataclass(frozen=True)
class SfmFrame:
    """Distribution of the principal -> file transform (measured on two real clouds: centroids at
    (-1.2, -0.6, 109.6) mm and (5.4, -3.4, 112.7) mm, long axis near vertical).

    Attributes:
        centre_mm: Mean position of the centre of mass in the file frame.
        centre_sd_mm: Per-axis standard deviation of that position.
        tilt_sd_deg: Standard deviation of the long axis' tilt away from vertical.
    """

    centre_mm: tuple[float, float, float] = (0.0, 0.0, 110.0)
    centre_sd_mm: tuple[float, float, float] = (3.0, 3.0, 2.5)
    tilt_sd_deg: float = 6.0


def _axis_angle(axis: Float64Array, angle: float) -> Float64Array:
    x, y, z = axis / np.linalg.norm(axis)
    k = np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])
    return np.eye(3) + np.sin(angle) * k + (1.0 - np.cos(angle)) * (k @ k)


def sfm_transform(rng: np.random.Generator, frame: SfmFrame = SfmFrame()) -> Float64Array:
    """A random 4x4 rigid transform from the principal frame to the SfM-like file frame (metres).

    Which end of the long axis points up is random, then the long axis is tilted by a few degrees and the
    whole body turned about the vertical by a uniform angle.
    """
    flip = np.diag([-1.0, 1.0, -1.0]) if rng.random() < 0.5 else np.eye(3)
    tilt_dir = rng.uniform(0.0, 2 * np.pi)
    tilt = _axis_angle(np.array([np.cos(tilt_dir), np.sin(tilt_dir), 0.0]),
                       float(np.deg2rad(frame.tilt_sd_deg) * rng.standard_normal()))
    turn = _axis_angle(np.array([0.0, 0.0, 1.0]), float(rng.uniform(0.0, 2 * np.pi)))
    transform = np.eye(4)
    transform[:3, :3] = turn @ tilt @ _LONG_AXIS_UP @ flip
    transform[:3, 3] = (np.asarray(frame.centre_mm) + np.asarray(frame.centre_sd_mm) * rng.standard_normal(3)) / 1000.0
    return transform
