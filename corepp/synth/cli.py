"""``corepp synth``: write a synthetic dataset, or ``--report`` its shape statistics against the real ones."""

from __future__ import annotations

import argparse
from pathlib import Path

from corepp.synth.config import SETUPS, SynthConfig
from corepp.synth.pipeline import synthesize
from corepp.synth.report import compare, dataset_stats, format_table, sample_stats

__all__ = ["main", "DEFAULT_REPORT_SAMPLE"]

# Shapes per cultivar of ``--report -``: at 150 the sampling noise of a quartile is a few per cent, well
# inside the +-10 % bounds (at 60 it is about +-8 %, so a calibrated generator would fail by chance).
DEFAULT_REPORT_SAMPLE = 150


def _parser() -> argparse.ArgumentParser:
    d = SynthConfig()  # defaults are written once, in the config
    p = argparse.ArgumentParser(prog="corepp synth", description=__doc__)
    p.add_argument("out", nargs="?", type=Path, help="dataset root to write")
    p.add_argument("--report", type=Path, metavar="DIR", help="compare DIR's meshes with the real statistics")
    p.add_argument("--report-sample", type=int, metavar="N",
                   help="with --report DIR: also compare N fresh shapes per cultivar; with --report -: only "
                        f"those (default {DEFAULT_REPORT_SAMPLE})")
    p.add_argument("--tubers", type=int, default=d.tubers)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--cultivars", nargs="+", default=list(d.cultivars))
    p.add_argument("--split", choices=["auto", "train", "val", "test"], default=d.split)
    p.add_argument("--setup", choices=[*sorted(SETUPS), "mixed"], default=d.setup,
                   help="recording set-up: 2023 (camera ~330 mm above the belt), 2025 (belt at ~460-470 mm), "
                        "or mixed (each recording one of the two, half each, fixed by the seed); written to "
                        f"ground_truth.csv as the measurement_day's year (default {d.setup})")
    p.add_argument("--camera-height-mm", type=float, default=d.camera_height_mm,
                   help="camera height above the belt for every recording, overriding the set-up's")
    p.add_argument("--mask", choices=["polygon", "exact"], default=d.mask,
                   help="polygon: annotator-like polygons that cut in and bleed out like the real LabelMe "
                        f"masks; exact: the visible pixels (default {d.mask})")
    p.add_argument("--no-tare", action="store_true", help="no soil clods or stones")
    p.add_argument("--frames-per-tuber", type=int, nargs=2, default=list(d.frames_per_tuber), metavar=("MIN", "MAX"))
    p.add_argument("--neighbours", type=int, nargs=2, default=list(d.neighbours), metavar=("MIN", "MAX"))
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--overwrite", action="store_true",
                   help="write into a non-empty OUT, first removing the dataset there (its ground_truth.csv "
                        "and the files of every tuber it lists)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


def main(argv: list[str]) -> int:
    """Entry point (``corepp synth ...``); returns the exit code (1 when a report cell fails)."""
    args = _parser().parse_args(argv)
    if args.report is not None:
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
    config = SynthConfig(
        tubers=args.tubers, seed=args.seed, cultivars=tuple(args.cultivars), split=args.split,
        frames_per_tuber=tuple(args.frames_per_tuber), setup=args.setup, camera_height_mm=args.camera_height_mm,
        mask=args.mask, tare=not args.no_tare, neighbours=tuple(args.neighbours), workers=args.workers,
        overwrite=args.overwrite, progress=not args.quiet,
    )
    summary = synthesize(args.out, config)
    print(f"wrote {len(summary.tuber_ids)} tubers, {summary.n_frames} frames to {summary.out_dir} "
          f"in {summary.seconds:.1f} s")
    return 0
