"""Tare: soil clods and stones that come up the belt with field-harvested tubers.

They are lumpy, flattened blobs (a displaced icosphere), cheap to make, and only need to look right from
above and occlude or touch the tubers; they never carry ground truth.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import trimesh

__all__ = ["generate_tare_mesh"]


def generate_tare_mesh(kind: Literal["clod", "stone"], rng: np.random.Generator) -> trimesh.Trimesh:
    """A clod (crumbly, flat) or stone (smooth, rounder) mesh in metres, centred, resting side at -z."""
    sphere = trimesh.creation.icosphere(subdivisions=3)
    d = sphere.vertices
    if kind == "clod":
        size_mm = np.exp(rng.normal(np.log(22.0), 0.35))
        axes = size_mm / 2 * np.array([1.0, rng.uniform(0.6, 0.95), rng.uniform(0.35, 0.6)])
        n_bumps, amp = 30, 0.18
    else:
        size_mm = np.exp(rng.normal(np.log(28.0), 0.35))
        axes = size_mm / 2 * np.array([1.0, rng.uniform(0.6, 0.9), rng.uniform(0.45, 0.7)])
        n_bumps, amp = 8, 0.08
    centres = rng.standard_normal((n_bumps, 3))
    centres /= np.linalg.norm(centres, axis=1, keepdims=True)
    radius = np.ones(len(d))
    for centre, a, w in zip(centres, rng.normal(0, amp, n_bumps), rng.uniform(0.25, 0.6, n_bumps)):
        radius += a * np.exp(-(1.0 - d @ centre) / (w * w))
    verts = d * radius[:, None] * axes
    verts[:, 2] = np.maximum(verts[:, 2], -axes[2] * 0.7)  # flat underside
    mesh = trimesh.Trimesh(vertices=verts / 1000.0, faces=sphere.faces, process=False)
    mesh.vertices = mesh.vertices - mesh.vertices.mean(axis=0)
    mesh.metadata["kind"] = kind
    return mesh
