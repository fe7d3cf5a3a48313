"""Latent interpolation between two tubers: the paper's latent-space figure.

The endpoints are latents (from the encoder on a frame, or from latent optimisation on the complete ground
truth); the stops are evenly spaced on the straight line between them (``n`` stops including both ends,
paper: 7). Each stop is decoded and meshed with the same :class:`corepp.complete.Completer` as everything else.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from corepp.complete import Completer
from corepp.errors import CoreppError


def interpolate_latents(z_start: np.ndarray, z_end: np.ndarray, n: int = 7) -> np.ndarray:
    """(n, L) latents evenly spaced from ``z_start`` to ``z_end`` (both included)."""
    a, b = np.asarray(z_start, np.float32).reshape(-1), np.asarray(z_end, np.float32).reshape(-1)
    if a.shape != b.shape:
        raise CoreppError(f"endpoint latents differ in size: {a.shape[0]} vs {b.shape[0]}")
    if n < 2:
        raise CoreppError(f"need at least 2 interpolation stops, got {n}")
    t = np.linspace(0.0, 1.0, n, dtype=np.float32)[:, None]
    return (1 - t) * a + t * b


def latent_at(z_start: np.ndarray, z_end: np.ndarray, t: float) -> np.ndarray:
    """The latent a fraction ``t`` (0..1, clipped) of the way from ``z_start`` to ``z_end``."""
    t = float(np.clip(t, 0.0, 1.0))
    return ((1 - t) * np.asarray(z_start, np.float32) + t * np.asarray(z_end, np.float32)).astype(np.float32)


@dataclass
class InterpolationStop:
    """One decoded stop: where on the line (0..1), its latent, mesh and volume (None when meshing failed)."""

    t: float
    latent: np.ndarray
    mesh: object | None
    volume_ml: float | None
    reason: str = ""


def interpolate(completer: Completer, z_start: np.ndarray, z_end: np.ndarray, n: int = 7) -> list[InterpolationStop]:
    """Decode ``n`` evenly spaced latents between two tubers into meshes with volumes."""
    stops = []
    for t, z in zip(np.linspace(0.0, 1.0, n), interpolate_latents(z_start, z_end, n)):
        d = completer.decode(z)
        stops.append(InterpolationStop(t=float(t), latent=z, mesh=d.mesh, volume_ml=d.volume_ml, reason=d.reason))
    return stops
