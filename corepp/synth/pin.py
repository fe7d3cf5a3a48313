"""The coloured thumbtack pinned into every tuber of the real recordings.

Each real tuber carries a plastic pin (``pin_color`` in ground_truth.csv: green, purple, ...), clearly
visible in the RGB; the paper's Discussion warns that the encoder may key on it. The pin is render-only
geometry attached to its tuber (it moves with it and counts as the tuber's pixels in the mask, as an
annotator would draw it); the ground-truth mesh stays the tuber alone.
"""

from __future__ import annotations

import numpy as np
import trimesh

from corepp.arrays import Float64Array

__all__ = ["PIN_RGB", "generate_pin_mesh"]

# Linear-ish albedo of the pin plastics; the keys are the ``pin_color`` values written to ground_truth.csv.
PIN_RGB: dict[str, tuple[float, float, float]] = {
    "green": (0.08, 0.55, 0.18),
    "purple": (0.42, 0.12, 0.58),
    "red": (0.80, 0.08, 0.08),
    "blue": (0.08, 0.22, 0.75),
    "yellow": (0.92, 0.80, 0.08),
    "white": (0.90, 0.90, 0.88),
}


def _frame_from_normal(normal: Float64Array) -> Float64Array:
    """A 3x3 rotation whose third column is ``normal``."""
    n = normal / np.linalg.norm(normal)
    helper = np.array([1.0, 0.0, 0.0]) if abs(n[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    a = np.cross(helper, n)
    a /= np.linalg.norm(a)
    return np.stack([a, np.cross(n, a), n], axis=1)


def generate_pin_mesh(tuber: trimesh.Trimesh, rng: np.random.Generator) -> trimesh.Trimesh:
    """A pin head (short cylinder, 8-10 mm across, 2.5-4 mm tall) pushed into the upper side of ``tuber``.

    ``tuber`` is in its principal frame, resting side at -z, so the upper side (vertex normals with a
    z component above 0.6) faces the camera on the belt: the pin is visible unless something covers it.
    """
    normals = np.asarray(tuber.vertex_normals)
    candidates = np.flatnonzero(normals[:, 2] > 0.6)
    if not len(candidates):
        candidates = np.array([int(np.argmax(tuber.vertices[:, 2]))])
    vi = int(candidates[rng.integers(len(candidates))])
    radius_m = rng.uniform(0.004, 0.005)
    height_m = rng.uniform(0.0025, 0.004)
    head = trimesh.creation.cylinder(radius=radius_m, height=height_m, sections=20)
    normal = normals[vi] + rng.normal(0.0, 0.08, 3)  # pushed in a little askew
    rot = _frame_from_normal(normal)
    sink_m = 0.0006
    centre = tuber.vertices[vi] + rot[:, 2] * (height_m / 2 - sink_m)
    transform = np.eye(4)
    transform[:3, :3] = rot
    transform[:3, 3] = centre
    head.apply_transform(transform)
    return head
