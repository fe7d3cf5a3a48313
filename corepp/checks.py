"""Checks the command-line jobs run before any computation: option ranges, output paths, implausible inputs.

Why here and not where the work happens: a job that fails after minutes of fitting because ``--out`` is
read-only, or that silently returns the unfitted prior because ``--iterations 0``, wastes the user's time or
lies to them. Every check raises (or, for argparse, reports) one line naming the option or file and the
problem. The checks of a frame's images are :mod:`corepp.plausibility`'s.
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
]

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
