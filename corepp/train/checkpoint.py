"""Resumable training checkpoints.

Our own checkpoints (``runs/.../checkpoint.pt``) hold model, latent and optimiser state dicts. They are read
with ``torch.load(weights_only=True)``, which refuses anything but tensors and plain containers, so even a
tampered checkpoint cannot run code. Shipped weights use safetensors (:mod:`corepp.weights`) instead.
Writes go to a temporary file first and are renamed, so an interrupted save never corrupts the last good one.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from corepp.errors import CoreppError


def save_checkpoint(path: Path, state: dict[str, Any]) -> None:
    """Atomically write ``state`` (tensors, numbers, strings, lists and dicts only) to ``path``."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)


def load_checkpoint(path: Path) -> dict[str, Any] | None:
    """Read a checkpoint written by :func:`save_checkpoint`; None when there is none yet."""
    if not path.exists():
        return None
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # corrupt or foreign file: say so, do not guess
        raise CoreppError(f"cannot read training checkpoint ({err})", path=path) from err
