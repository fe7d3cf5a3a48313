"""``corepp synth``: write a synthetic dataset, or ``--report`` its shape statistics against the real ones."""

from __future__ import annotations

import argparse
from pathlib import Path

from corepp.checks import ArgumentParser, non_negative_int
from corepp.cli_config import add_config_arguments, config_kwargs
from corepp.synth.config import SynthConfig
from corepp.synth.flank import dataset_flank_stats, format_flank_table
from corepp.synth.pipeline import synthesize
from corepp.synth.report import compare, dataset_stats, format_table, sample_stats

__all__ = ["main", "DEFAULT_REPORT_SAMPLE"]

# Shapes per cultivar of ``--report -``: at 150 the sampling noise of a quartile is a few per cent, well
# inside the +-10 % bounds (at 60 it is about +-8 %, so a calibrated generator would fail by chance).
DEFAULT_REPORT_SAMPLE = 150


def _parser() -> tuple[argparse.ArgumentParser, list[str]]:
    """The parser and the names of the :class:`SynthConfig` fields it sets (defaults and help live there)."""
    p = ArgumentParser(prog="corepp synth", description=__doc__)
    p.add_argument("out", nargs="?", type=Path, help="dataset root to write")
    p.add_argument("--report", type=Path, metavar="DIR", help="compare DIR's meshes with the real statistics")
    p.add_argument("--report-flank-frames", type=non_negative_int, default=2, metavar="N",
                   help="with --report DIR: frames per tuber whose flank depth is measured (default 2; 0 = none)")
    p.add_argument("--report-sample", type=int, metavar="N",
                   help="with --report DIR: also compare N fresh shapes per cultivar; with --report -: only "
                        f"those (default {DEFAULT_REPORT_SAMPLE})")
    names = add_config_arguments(p, SynthConfig)
    return p, names


def main(argv: list[str]) -> int:
    """Entry point (``corepp synth ...``); returns the exit code (1 when a report cell fails)."""
    parser, names = _parser()
    args = parser.parse_args(argv)
    if args.report is not None:
        ok = True
        if str(args.report) != "-":
            stats = dataset_stats(args.report, progress=args.progress)
            cells = compare(stats)
            print(f"dataset {args.report}:")
            print(format_table(cells, {k: len(v) for k, v in stats.items()}))
            ok &= all(c.ok for c in cells)
            if args.report_flank_frames > 0:
                flanks = dataset_flank_stats(args.report, frames_per_tuber=args.report_flank_frames,
                                             progress=args.progress)
                print(f"flank depth of {args.report_flank_frames} frames per tuber, beside the real D405 frames:")
                print(format_flank_table(flanks))
        n_sample = args.report_sample or (DEFAULT_REPORT_SAMPLE if str(args.report) == "-" else 0)
        if n_sample:
            stats = sample_stats(n_sample, seed=args.seed, cultivars=tuple(args.cultivars),
                                 progress=args.progress)
            cells = compare(stats)
            print(f"fresh sample, {n_sample} shapes per cultivar (seed {args.seed}):")
            print(format_table(cells, {k: len(v) for k, v in stats.items()}))
            ok &= all(c.ok for c in cells)
        return 0 if ok else 1
    if args.out is None:
        parser.error("OUT is required (or use --report DIR)")
    summary = synthesize(args.out, SynthConfig(**config_kwargs(args, names)))
    print(f"wrote {len(summary.tuber_ids)} tubers, {summary.n_frames} frames to {summary.out_dir} "
          f"in {summary.seconds:.1f} s")
    return 0
