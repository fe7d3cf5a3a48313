"""The options that pick a command's tubers, written once: ``--split``, ``--split-file`` and ``--season``.

Every command that takes ``--split`` also takes ``--split-file`` (where the splits come from: a split JSON, or
``paper``, the paper's split shipped with the package; by default a ``split.json`` at the dataset's root, else
``ground_truth.csv``'s ``split`` column; see :func:`corepp.data.open_dataset`). ``--season`` keeps one growing
season (README, "Using the real 3DPotatoTwin data").
"""

from __future__ import annotations

import argparse

from corepp.data.tables import check_season
from corepp.errors import CoreppError

__all__ = ["SPLIT_HELP", "SPLIT_FILE_HELP", "SEASON_HELP", "add_split_file_option", "add_season_option",
           "season_type"]

SPLIT_HELP = "train, val, test, or all (every tuber, whatever its split)"
SPLIT_FILE_HELP = ("split JSON ({\"train\": [ids], \"val\": [ids], \"test\": [ids]}) that wins over "
                   "ground_truth.csv's split column, or 'paper' (the paper's split, shipped with corepp); "
                   "default: DATA/split.json when there is one, else the column")
SEASON_HELP = "keep one growing season, e.g. 2023 or 2025 (default: every season)"


def season_type(text: str) -> str:
    """An argparse ``type`` for ``--season`` (a year such as 2023)."""
    try:
        season = check_season(text)
    except CoreppError as err:
        raise argparse.ArgumentTypeError(str(err).removeprefix(f"--season {text!r}: ")) from None
    assert season is not None
    return season


def add_split_file_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--split-file", default=None, metavar="PATH|paper", help=SPLIT_FILE_HELP)


def add_season_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--season", type=season_type, default=None, metavar="YEAR", help=SEASON_HELP)
