"""``corepp compare RESULTS FILE.csv``: the command line of :mod:`corepp.compare` (the join and its tables)."""

from __future__ import annotations

import argparse
from pathlib import Path

from corepp.checks import ArgumentParser, positive_int
from corepp.compare import compare, read_reference

__all__ = ["cli_main"]


def cli_main(argv: list[str]) -> int:
    """``corepp compare RESULTS FILE.csv [FILE.csv ...] [--name NAME ...]``: published per-frame results beside
    a ``corepp evaluate`` folder's, on the frames both have."""
    p = ArgumentParser(prog="corepp compare", description=cli_main.__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("results", type=Path, help="a corepp evaluate output folder (frames.parquet)")
    p.add_argument("references", type=Path, nargs="+", help="per-frame results CSVs (file_name, pred_volume_ml, ...)")
    p.add_argument("--name", action="append", default=None,
                   help="the reference's name in the tables, once per file in order (default: the file's stem)")
    p.add_argument("--out", type=Path, default=None, help="where the comparison tables go (default: RESULTS)")
    p.add_argument("--top", type=positive_int, default=10, help="frames listed where the volumes differ most")
    a = p.parse_args(argv)
    names = a.name or []
    if len(names) > len(a.references):
        p.error(f"argument --name: {len(names)} names for {len(a.references)} files")
    refs = [read_reference(path, names[i] if i < len(names) else None) for i, path in enumerate(a.references)]
    if len({r.name for r in refs}) != len(refs):
        p.error("two references have the same name; give each a --name")
    out = a.out or a.results
    compare(a.results, refs, out, top=a.top)
    print((out / "comparison.md").read_text())
    return 0
