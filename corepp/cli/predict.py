"""``corepp predict DATA... --out VOLUMES``: the command line of :func:`corepp.predict.predict`."""

from __future__ import annotations

from pathlib import Path

from corepp.checks import ArgumentParser
from corepp.cli_config import add_config_arguments, config_kwargs
from corepp.predict import FRAMES_PARQUET, TUBERS_PARQUET, PredictConfig, predict

__all__ = ["cli_main"]


def cli_main(argv: list[str]) -> int:
    """``corepp predict DATA... --out VOLUMES``: per-frame and per-tuber volumes of recordings without ground truth."""
    p = ArgumentParser(prog="corepp predict", description=cli_main.__doc__)
    p.add_argument("data", nargs="+",
                   help="dataset roots (public layout), or globs of <id>_rgb_<NNN>.png frames in them")
    p.add_argument("--out", type=Path, required=True,
                   help="output folder (predict.json, frames.parquet, tubers.parquet)")
    names = add_config_arguments(p, PredictConfig)
    p.add_argument("--restart", action="store_true", help="discard results in --out made with other settings")
    a = p.parse_args(argv)
    config = PredictConfig(**config_kwargs(a, names, cls=PredictConfig))
    res = predict(a.data, a.out, config=config, restart=a.restart)
    n_failed = int((res.frames["status"] != "ok").sum())
    skipped = f", {res.n_shards_skipped} already done" if res.n_shards_skipped else ""
    print(f"{res.frames['frame'].nunique()} frames of {len(res.tubers.groupby(['source', 'tuber_id']))} tubers, "
          f"{len(res.frames)} rows ({n_failed} failed) in {res.n_shards} shards{skipped}; "
          f"{res.n_frames_run} frames in {res.wall_s:.1f} s")
    print(f"tables in {a.out}: {FRAMES_PARQUET}, {TUBERS_PARQUET}")
    return 0
