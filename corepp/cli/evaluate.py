"""``corepp evaluate --data DIR --split test --out RESULTS``: the command line of :func:`corepp.evaluate.evaluate`."""

from __future__ import annotations

import argparse
import sys
import time
from collections import Counter
from collections.abc import Sequence
from pathlib import Path

from corepp import layout
from corepp.checks import ArgumentParser, check_output_dir, non_negative_int
from corepp.cli_config import add_config_arguments, config_kwargs
from corepp.data import Dataset, open_dataset
from corepp.errors import CoreppError
from corepp.evaluate import EvaluateConfig, evaluate
from corepp.records import Tuber
from corepp.selection import SPLIT_HELP, add_season_option, add_split_file_option, ground_truth_without_frames

__all__ = ["cli_main", "parse_args"]


def parse_args(argv: list[str]) -> tuple[argparse.Namespace, EvaluateConfig]:
    """The options of ``argv`` and the :class:`EvaluateConfig` they give (the viewer's background evaluation
    writes its command line from such a config with :func:`corepp.cli_config.to_argv`)."""
    p = ArgumentParser(prog="corepp evaluate", description=cli_main.__doc__)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="test", help=f"{SPLIT_HELP} (default: test)")
    add_split_file_option(p)
    add_season_option(p)
    p.add_argument("--out", type=Path, required=True)
    names = add_config_arguments(p, EvaluateConfig)
    p.add_argument("--tubers", type=non_negative_int, default=0, help="evaluate only the first N tubers (0 = all)")
    p.add_argument("--restart", action="store_true",
                   help="discard results in --out made with other settings and start a new table")
    a = p.parse_args(argv)
    return a, EvaluateConfig(**config_kwargs(a, names, cls=EvaluateConfig))


def cli_main(argv: list[str]) -> int:
    """``corepp evaluate --data DIR --split test --out RESULTS``."""
    a, config = parse_args(argv)
    check_output_dir(a.out)  # before the dataset is listed or any model loads
    ds = open_dataset(a.data, split_file=a.split_file)
    selected = ds.tubers(split=a.split, season=a.season)
    tubers = [t for t in selected if t.frames]
    if not tubers:
        raise CoreppError(f"no frames to evaluate: {_why_no_frames(ds, a.split, selected)}", path=a.data)
    unseen = ground_truth_without_frames(ds, a.split, selected, consequence="are not evaluated")
    if unseen:
        print(f"corepp evaluate: warning: {unseen}", file=sys.stderr)
    if a.tubers:
        tubers = tubers[: a.tubers]
    # Every evaluated tuber needs its mesh, GT points and mesh volume: one error lists all that lack them.
    ds.check_ground_truth(tubers)
    t0 = time.perf_counter()
    evaluate(tubers, a.out, config=config, restart=a.restart)
    print((a.out / "summary.md").read_text())
    print(f"evaluated in {time.perf_counter() - t0:.0f} s; tables in {a.out}")
    return 0


def _why_no_frames(ds: Dataset, split: str, selected: Sequence[Tuber]) -> str:
    """Why split ``split`` of ``ds`` gives no frame, in words: no table, no split column, an empty split, or
    tubers without images."""
    if selected:
        return (f"the {len(selected)} tuber(s) of split {split!r} have no frames (expected "
                f"{layout.IMAGE_DIR}/<id>/<id>_rgb_<NNN>.png)")
    counts = Counter(t.split for t in ds.tubers() if t.split)
    if counts:
        have = ", ".join(f"{k} {counts[k]}" for k in sorted(counts))
        return f"split {split!r} has no tubers (this dataset's splits: {have} tubers)"
    csv = ds.root / layout.GROUND_TRUTH_CSV
    if ds.layout == "public" and not csv.is_file():
        return f"split {split!r} has no tubers: there is no {csv}, which gives each tuber its split"
    return (f"split {split!r} has no tubers: no tuber of the {len(ds.tubers())} has a split ({csv} has no split "
            "column, or every row is excluded)")
