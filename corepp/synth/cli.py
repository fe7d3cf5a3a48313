"""``corepp synth``: write a synthetic dataset, or ``--report`` its shape statistics against the real ones."""

from __future__ import annotations

import argparse
from pathlib import Path

__all__ = ["main", "DEFAULT_REPORT_SAMPLE"]

# Shapes per cultivar of ``--report -``: at 150 the sampling noise of a quartile is a few per cent, well
# inside the +-10 % bounds (at 60 it is about +-8 %, so a calibrated generator would fail by chance).
DEFAULT_REPORT_SAMPLE = 150


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="corepp synth", description=__doc__)
    p.add_argument("out", nargs="?", type=Path, help="dataset root to write")
    p.add_argument("--report", type=Path, metavar="DIR", help="compare DIR's meshes with the real statistics")
    p.add_argument("--report-sample", type=int, metavar="N",
                   help="with --report DIR: also compare N fresh shapes per cultivar; with --report -: only "
                        f"those (default {DEFAULT_REPORT_SAMPLE})")
    p.add_argument("--tubers", type=int, default=12)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--cultivars", nargs="+", default=["Sayaka", "Kitahime", "Corolle"])
    p.add_argument("--split", choices=["auto", "train", "val", "test"], default="auto")
    p.add_argument("--camera-height-mm", type=float, default=330.0)
    p.add_argument("--no-tare", action="store_true", help="no soil clods or stones")
    p.add_argument("--frames-per-tuber", type=int, nargs=2, default=[20, 30], metavar=("MIN", "MAX"))
    p.add_argument("--neighbours", type=int, nargs=2, default=[6, 14], metavar=("MIN", "MAX"))
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str]) -> int:
    """Entry point (``corepp synth ...``); returns the exit code (1 when a report cell fails)."""
    args = _parser().parse_args(argv)
    if args.report is not None:
        from corepp.synth.report import compare, dataset_stats, format_table, sample_stats

        ok = True
        if str(args.report) != "-":
            stats = dataset_stats(args.report, progress=not args.quiet)
            cells = compare(stats)
            print(f"dataset {args.report}:")
            print(format_table(cells, {k: len(v) for k, v in stats.items()}))
            ok &= all(c.ok for c in cells)
        n_sample = args.report_sample or (DEFAULT_REPORT_SAMPLE if str(args.report) == "-" else 0)
        if n_sample:
            stats = sample_stats(n_sample, seed=args.seed, cultivars=tuple(args.cultivars),
                                 progress=not args.quiet)
            cells = compare(stats)
            print(f"fresh sample, {n_sample} shapes per cultivar (seed {args.seed}):")
            print(format_table(cells, {k: len(v) for k, v in stats.items()}))
            ok &= all(c.ok for c in cells)
        return 0 if ok else 1
    if args.out is None:
        _parser().error("OUT is required (or use --report DIR)")
    from corepp.synth import SynthConfig, synthesize

    config = SynthConfig(
        tubers=args.tubers, seed=args.seed, cultivars=tuple(args.cultivars), split=args.split,
        frames_per_tuber=tuple(args.frames_per_tuber), camera_height_mm=args.camera_height_mm,
        tare=not args.no_tare, neighbours=tuple(args.neighbours), workers=args.workers, progress=not args.quiet,
    )
    summary = synthesize(args.out, config)
    print(f"wrote {len(summary.tuber_ids)} tubers, {summary.n_frames} frames to {summary.out_dir} "
          f"in {summary.seconds:.1f} s")
    return 0
