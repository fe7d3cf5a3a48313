"""The paper's groups of frames and tubers, by name: the 13 horizontal image bands and the 4 size classes.

A frame's band is where the tuber's centre is in the image (its vertical pixel position; paper Sec. 3.3 and
its table of pixel regions): the per-band RMSE says where on the belt a completion is most accurate, and
``corepp predict``'s default policy takes frames from the best band first. A tuber's size class is its true
volume's class of the paper's Table 4 (0-100, 100-150, 150-200, 200-500 ml). ``corepp evaluate``'s tables,
``corepp predict``'s rows and the viewer's charts all name the groups with these labels.
"""

from __future__ import annotations

import math

__all__ = ["BAND_EDGES_PX", "BAND_LABELS", "SIZE_EDGES_ML", "SIZE_LABELS", "band_label", "size_class"]

BAND_EDGES_PX: tuple[int, ...] = (0, 100, 150, 200, 250, 300, 350, 400, 450, 500, 550, 600, 650, 720)
SIZE_EDGES_ML: tuple[float, ...] = (0.0, 100.0, 150.0, 200.0, 500.0)


def band_label(vertical_px: float) -> str:
    """The paper's band of a vertical position: ``"0-100"``, ``"100-150"``, ..., ``"650-720"``."""
    for lo, hi in zip(BAND_EDGES_PX[:-1], BAND_EDGES_PX[1:]):
        if vertical_px < hi or hi == BAND_EDGES_PX[-1]:
            return f"{lo}-{hi}"
    return f"{BAND_EDGES_PX[-2]}-{BAND_EDGES_PX[-1]}"  # pragma: no cover


BAND_LABELS: tuple[str, ...] = tuple(f"{lo}-{hi}" for lo, hi in zip(BAND_EDGES_PX[:-1], BAND_EDGES_PX[1:]))


def size_class(volume_ml: float | None) -> str:
    """The paper's size class of a true volume: ``"0-100"``, ``"100-150"``, ``"150-200"``, ``"200-500"``."""
    if volume_ml is None or not math.isfinite(volume_ml):
        return ""
    for lo, hi in zip(SIZE_EDGES_ML[:-1], SIZE_EDGES_ML[1:]):
        if volume_ml < hi:
            return f"{lo:g}-{hi:g}"
    return f">{SIZE_EDGES_ML[-1]:g}"


SIZE_LABELS: tuple[str, ...] = tuple(f"{lo:g}-{hi:g}" for lo, hi in zip(SIZE_EDGES_ML[:-1], SIZE_EDGES_ML[1:]))
