"""The options that pick a command's tubers, written once: ``--split``, ``--split-file`` and ``--season``.

Every command that takes ``--split`` also takes ``--split-file`` (where the splits come from: a split JSON, or
``paper``, the paper's split shipped with the package; by default a ``split.json`` at the dataset's root, else
``ground_truth.csv``'s ``split`` column; see :func:`corepp.data.open_dataset`). ``--season`` keeps one growing
season (README, "Using the real 3DPotatoTwin data").
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from corepp import layout
from corepp.data import Dataset, read_ground_truth, read_split_json
from corepp.data.index import GroundTruthRow
from corepp.data.tables import check_season
from corepp.errors import CoreppError
from corepp.records import Tuber

__all__ = ["SPLIT_HELP", "SPLIT_FILE_HELP", "SEASON_HELP", "add_split_file_option", "add_season_option",
           "season_type", "ground_truth_without_frames"]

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


def ground_truth_without_frames(ds: Dataset, split: str, selected: Sequence[Tuber], *, consequence: str) -> str:
    """A warning naming the tubers of ``split`` with ground truth but no frame, or "" when there are none.

    ``selected`` are the split's tubers as the command took them; tubers listed in ``ground_truth.csv`` but
    absent from the dataset (no image folder, or a broken link to one) are found from the table itself, so a
    command never runs on fewer tubers than the table names without saying so. ``consequence`` ends the
    sentence: ``"are not evaluated"``.
    """
    listed = [t.tuber_id for t in selected if not t.frames]
    csv = ds.root / layout.GROUND_TRUTH_CSV
    known = {t.tuber_id for t in ds.tubers()}
    try:
        rows = read_ground_truth(csv) if csv.is_file() else {}
    except CoreppError:  # opening the dataset read it already; a problem there was raised then
        rows = {}
    # A split file wins over the table's split column (corepp.data.open_dataset), here as well.
    splits = read_split_json(ds.split_path) if ds.split_path is not None else None

    def split_of(row: GroundTruthRow) -> str:
        return row.split if splits is None else splits.get(row.unique_id) or splits.get(row.label, "")

    unlisted = [r.label for r in rows.values() if split_of(r) == split and r.label not in known
                and r.unique_id not in known]
    ids = listed + unlisted
    if not ids:
        return ""
    shown = ", ".join(ids[:5]) + (", ..." if len(ids) > 5 else "")
    return (f"{len(ids)} tuber(s) of split {split!r} in {csv} have no frames and {consequence}: {shown}")
