"""Checks the command-line jobs run before any computation: option ranges, output paths, implausible inputs.

Why here and not where the work happens: a job that fails after minutes of fitting because ``--out`` is
read-only, or that silently returns the unfitted prior because ``--iterations 0``, wastes the user's time or
lies to them. Every check raises (or, for argparse, reports) one line naming the option or file and the
problem; the batch paths turn the frame checks into a failed row instead.
"""

from __future__ import annotations

import argparse
import os
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

import numpy as np

from corepp.errors import CoreppError

__all__ = [
    "ArgumentParser",
    "int_at_least",
    "positive_int",
    "non_negative_int",
    "float_at_least",
    "non_negative_float",
    "check_output_dir",
    "check_output_file",
    "implausible_frame",
    "MAX_MASK_SHARE",
    "MAX_TUBER_DEPTH_MM",
]

# A tuber covers a few per cent of a belt camera's frame (a 150 mm tuber at 310 mm: ~7 % of a D405 frame).
# A mask over half the frame is an alpha channel left at 255 or a mask of the wrong object.
MAX_MASK_SHARE = 0.5
# The belt is 0.3-0.5 m below the camera (2023: 345 mm, 2025: 460 mm). Depth beyond this under the mask is a
# saturated sensor (65535), or depth not in millimetres.
MAX_TUBER_DEPTH_MM = 2000.0


class ArgumentParser(argparse.ArgumentParser):
    """argparse with a one-line error: ``corepp X: error: argument --n: must be >= 1, got 0 (see --help)``.

    The stock parser prints the whole usage block first, which buries the one line that matters.
    """

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def int_at_least(minimum: int) -> Callable[[str], int]:
    """An argparse ``type`` accepting integers ``>= minimum`` (argparse names the option in its error)."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid int value: {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
        return value

    parse.__name__ = f"int>={minimum}"
    return parse


positive_int = int_at_least(1)
non_negative_int = int_at_least(0)


def float_at_least(minimum: float) -> Callable[[str], float]:
    """An argparse ``type`` accepting finite floats ``>= minimum``."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"invalid float value: {text!r}") from None
        if not np.isfinite(value) or value < minimum:
            raise argparse.ArgumentTypeError(f"must be a finite number >= {minimum:g}, got {text}")
        return value

    parse.__name__ = f"float>={minimum:g}"
    return parse


non_negative_float = float_at_least(0.0)


def _probe_writable(folder: Path, *, what: Path) -> None:
    """Create and delete a file in ``folder``: the only test that also catches read-only mounts, immutable
    folders and root-owned trees (``os.access`` says yes to root on a ``chattr +i`` folder)."""
    try:
        fd, name = tempfile.mkstemp(prefix=".corepp-write-test-", dir=folder)
    except OSError as err:
        raise CoreppError(f"cannot write there ({err.strerror or err})", path=what) from err
    os.close(fd)
    os.unlink(name)


def _nearest_existing(path: Path) -> Path:
    p = path.absolute()
    while not p.exists() and not p.is_symlink() and p != p.parent:
        p = p.parent
    return p


def check_output_dir(path: str | Path, *, what: str | Path | None = None) -> Path:
    """Check that ``path`` is, or can become, a writable folder; creates nothing.

    Args:
        path: The folder.
        what: The path named in the error (default ``path``; a file's path when checking its folder).

    Raises:
        CoreppError: ``path`` (or a folder above it) is a file, or the folder it would live in is not writable.
    """
    path = Path(path)
    named = Path(what) if what is not None else path
    base = _nearest_existing(path)
    if base.exists() and not base.is_dir():
        if base == path.absolute() and what is None:
            raise CoreppError("is a file; --out must be a folder", path=named)
        raise CoreppError(f"cannot create the output folder: {base} is a file", path=named)
    if not base.exists():
        raise CoreppError(f"cannot create the output folder: {base} is a broken link", path=named)
    _probe_writable(base, what=named)
    return path


def check_output_file(path: str | Path) -> Path:
    """Check that the file ``path`` can be written (it may exist: it is replaced); creates nothing.

    Raises:
        CoreppError: ``path`` is a folder, or its folder cannot be created or written.
    """
    path = Path(path)
    if path.is_dir():
        raise CoreppError("is a folder; expected a file to write", path=path)
    check_output_dir(path.parent, what=path)
    return path


def implausible_frame(mask: np.ndarray, depth_mm: np.ndarray) -> str:
    """Why a frame's mask or depth cannot be one tuber seen by a belt camera, or "" when it can.

    Preprocessing accepts both cases below and the networks then return a confident, wildly wrong volume
    (an all-255 alpha gave 545 ml for a 51 ml tuber; the linear baseline 3.6 l), so they are failures.
    """
    mask = np.asarray(mask, dtype=bool)
    share = float(mask.mean()) if mask.size else 0.0
    if share > MAX_MASK_SHARE:
        return (f"mask covers {100 * share:.0f} % of the frame (more than {100 * MAX_MASK_SHARE:.0f} %): "
                "not one tuber's mask (an alpha channel left at 255?)")
    depth = np.asarray(depth_mm, dtype=np.float64)[mask]
    depth = depth[np.isfinite(depth) & (depth > 0)]
    if depth.size and float(np.median(depth)) > MAX_TUBER_DEPTH_MM:
        return (f"depth under the mask is {np.median(depth):.0f} mm (median), beyond the "
                f"{MAX_TUBER_DEPTH_MM:.0f} mm a belt camera sees: saturated depth, or depth not in millimetres")
    return ""
