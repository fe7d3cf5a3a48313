"""``corepp bench``: the command line of :mod:`corepp.bench` (timings), :mod:`corepp.robustness`
(``--robustness``) and the engines' throughput (``--engine ray``); what each bench measures is said there."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from dataclasses import replace
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from corepp import resume, weights
from corepp.accel import native_bf16
from corepp.bench import (
    DEFAULT_PATHS,
    GRID_PATHS,
    bench_cloud_fits,
    bench_encoder_options,
    bench_engines,
    compare,
    frame_cost,
    gemm_peak_gflops,
    paper_rows,
    run_bench,
)
from corepp.checks import ArgumentParser, check_output_dir
from corepp.cli_config import add_config_arguments, config_kwargs
from corepp.complete import Completer, CompleterConfig, VolumeSource
from corepp.data import open_dataset
from corepp.engine import ENGINES, check_engine
from corepp.errors import CoreppError
from corepp.predict import PredictConfig, list_frames
from corepp.preprocess import preprocess_frame
from corepp.records import Frame, Tuber
from corepp.robustness import (
    OUTPUT_FILES,
    RobustnessConfig,
    check_rerun,
    markdown_table,
    run_robustness,
    run_settings,
    season_table,
    summarise,
    tuber_notes,
    write_outputs,
)
from corepp.selection import SPLIT_HELP, add_split_file_option

__all__ = ["cli_main"]


def _positive_int(value: int | None, option: str) -> None:
    if value is not None and value < 1:
        raise CoreppError(f"{option} must be a positive integer, got {value}")


_COLUMNS = [
    "path",
    "meshing",
    "volume",
    "dtype",
    "batch",
    "stream",
    "load_median_ms",
    "preprocess_median_ms",
    "encoder_median_ms",
    "decoder_median_ms",
    "meshing_median_ms",
    "mesher_median_ms",
    "total_median_ms",
    "total_p90_ms",
    "wall_ms_per_tuber",
    "tubers_per_s",
    "queries_per_tuber",
    "decoder_gflops",
    "pct_of_peak",
    "n_failed",
    "volume_rmse_ml",
    "vs_mesher_rmse_ml",
    "mesher_speedup",
    "speedup",
]


def _print_encoder_options(frames: list[Frame], paths: dict) -> None:
    completer = Completer(CompleterConfig(method="corepp", volume="mesh", build_mesh=False))
    images = []
    for f in frames:
        img = f.load()
        images.append(preprocess_frame(img.rgb, img.depth_mm, img.mask, config=completer.preprocess_config).tensor)
    assert completer.encoder is not None  # a CoRe++ completer always has one
    table = bench_encoder_options(completer.encoder, np.stack(images))
    print(
        f"\nencoder options (CoRe++ encoder, batch {len(images)}, {torch.get_num_threads()} threads; "
        "kept = >= 10 % faster):"
    )
    with pd.option_context("display.width", 200, "display.float_format", "{:.3g}".format):
        print(table.to_string(index=False))


def _chosen_frames(tubers: Sequence[Tuber], n: int, *, split: str, data: Path) -> list[Frame]:
    """``n`` frames spread evenly over the split's frames (all of them when it has fewer)."""
    frames_all = [f for t in tubers for f in t.frames]
    if not frames_all:
        raise CoreppError(f"no frames with ground truth in split {split!r}", path=data)
    idx = np.unique(np.linspace(0, len(frames_all) - 1, min(n, len(frames_all))).astype(int))
    return [frames_all[i] for i in idx]


def _robustness_bench(a: argparse.Namespace, frames: list[Frame], tubers: list[Tuber], config: RobustnessConfig,
                      completer_config: CompleterConfig) -> int:
    """``corepp bench --robustness``: :func:`corepp.robustness.run_robustness` on ``--frames`` frames.

    With ``--out``, tables there that other settings or weights made are refused before anything runs, unless
    ``--restart`` discards them (the bench's own files only)."""
    threads = torch.get_num_threads()
    settings = run_settings(config, completer_config, data=a.data,
                            extra={"frames": len(frames), "split": a.split, "threads": threads})
    if a.out:
        if a.restart:
            resume.discard(a.out / name for name in OUTPUT_FILES)
        else:
            check_rerun(a.out, settings)
    per_frame = run_robustness(frames, tubers, config=config, completer_config=completer_config,
                               notes=tuber_notes(a.data))
    summary = summarise(per_frame)
    print(markdown_table(summary, config.methods))
    print("\nmedian signed dV/V by season:\n" + season_table(summarise(per_frame, by_season=True), config.methods))
    print(f"\n{len(frames)} frames of {a.data} (split {a.split}); mesher {completer_config.mesh_mode}, "
          f"{completer_config.dtype}, {threads} torch thread(s); seed {config.seed}")
    if a.out:
        write_outputs(a.out, per_frame, summary, config=config, data=a.data, settings=settings)
        print(f"tables in {a.out}")
    return 0


def cli_main(argv: list[str]) -> int:
    """``corepp bench --data DIR [--frames N] [--threads N]``: one table, paper-faithful vs the fast paths."""
    p = ArgumentParser(prog="corepp bench", description=cli_main.__doc__)
    p.add_argument("--data", type=Path, required=True, help="a dataset (e.g. a synthetic test set)")
    p.add_argument("--split", default="test", help=f"{SPLIT_HELP} (default: test)")
    add_split_file_option(p)
    p.add_argument("--frames", type=int, default=48, help="frames to time per path (>= 1)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (>= 1; default: torch's choice)")
    p.add_argument("--out", type=Path, default=None,
                   help="also write the table as CSV here (with --robustness: a folder for its tables)")
    p.add_argument("--volume-head", type=Path, default=None,
                   help="volume head for the head rows (default: the shipped one; rows skipped when there is none)")
    p.add_argument("--grid-meshers", action="store_true", help="also time the grid meshers (mcubes, adaptive)")
    p.add_argument(
        "--clouds",
        type=int,
        default=None,
        help="instead of the frame table: complete-cloud's fit on this many partial cloud PLYs with known volume",
    )
    p.add_argument("--encoder-options", action="store_true",
                   help="also time the encoder variants tried (channels-last, oneDNN freeze, int8 dynamic, bf16)")
    p.add_argument("--engine", choices=ENGINES, default="local",
                   help="ray: instead, corepp predict's frames/s on the local engine and on Ray with 1 and 2 workers")
    robust = p.add_argument_group("--robustness (corepp.robustness)")
    robust.add_argument("--robustness", action="store_true",
                        help="instead of the timing table: each method's volume change under frame perturbations")
    robust.add_argument("--restart", action="store_true",
                        help="discard robustness tables in --out that other settings or weights made")
    robust_names = add_config_arguments(robust, RobustnessConfig)
    completer_names = add_config_arguments(robust, CompleterConfig, only=("meshing", "dtype"))
    a = p.parse_args(argv)
    # Options first: a bad value costs no computation and gives one line (corepp's CLI prints CoreppError).
    _positive_int(a.frames, "--frames")
    _positive_int(a.threads, "--threads")
    _positive_int(a.clouds, "--clouds")
    if a.threads:
        torch.set_num_threads(a.threads)
    stray = [n for n in (*robust_names, *completer_names, "restart") if getattr(a, n) != p.get_default(n)]
    if stray and not a.robustness:  # they would be ignored without a word
        raise CoreppError(f"--{stray[0].replace('_', '-')} is an option of --robustness; add --robustness or leave "
                          "it out")
    other_modes = {"--clouds": a.clouds, "--engine ray": a.engine != "local", "--encoder-options": a.encoder_options,
                   "--grid-meshers": a.grid_meshers, "--volume-head": a.volume_head}
    clash = next((name for name, given in other_modes.items() if given), None)
    if a.robustness and clash:
        raise CoreppError(f"--robustness and {clash} are different benches; run them one at a time")
    robustness = RobustnessConfig(**config_kwargs(a, robust_names)) if a.robustness else None
    completer_config = CompleterConfig(**config_kwargs(a, completer_names))
    if a.engine != "local":
        return _engine_bench(a)
    if a.out is not None and robustness is not None:
        check_output_dir(a.out)
    tubers = open_dataset(a.data, split_file=a.split_file).tubers(split=a.split, require_ground_truth=True)
    if a.clouds:
        def save(table: pd.DataFrame) -> None:  # after every fit: a stopped run keeps its rows
            if a.out:
                tmp = Path(f"{a.out}.tmp")
                table.to_csv(tmp, index=False)
                tmp.replace(a.out)

        table = bench_cloud_fits(tubers, n_clouds=a.clouds, on_update=save,
                                 paths={"volume_head_path": a.volume_head} if a.volume_head else None)
        with pd.option_context("display.width", 200, "display.float_format", "{:.1f}".format):
            print(table.to_string(index=False))
        e = table["fast_err_ml"]
        print(f"fit: volume RMSE {np.sqrt(np.nanmean(e**2)):.1f} ml, mean abs {np.nanmean(np.abs(e)):.1f} ml, "
              f"median {table['fast_s'].median():.1f} s per cloud (max {table['fast_s'].max():.1f} s)")
        if a.out:
            table.to_csv(a.out, index=False)
        return 0
    frames = _chosen_frames(tubers, a.frames, split=a.split, data=a.data)
    if robustness is not None:
        return _robustness_bench(a, frames, tubers, robustness, completer_config)
    truth = {t.tuber_id: float(t.volume_ml) for t in tubers if t.volume_ml is not None}
    peaks = {dt: gemm_peak_gflops(dt) for dt in ("float32", "bfloat16")}
    head_path = a.volume_head or weights.assets_dir() / "volume_head"
    to_run = DEFAULT_PATHS + (GRID_PATHS if a.grid_meshers else ())
    paths: dict = {"volume_head_path": head_path}
    if not weights.model_paths(head_path)[1].is_file():
        print(f"no volume head at {head_path} (corepp fit-volume-head): head rows skipped")
        to_run = tuple(q for q in to_run if q.volume != "head")
    table = run_bench(frames, truth, peaks=peaks, paths_to_run=to_run, paths=paths)
    paper, fastest, ratio = compare(table)
    cols = [c for c in _COLUMNS if c in table.columns]
    with pd.option_context("display.width", 320, "display.max_columns", 40, "display.float_format", "{:.1f}".format):
        print(table[cols].to_string(index=False))
    threads = torch.get_num_threads()
    print(
        f"\nGEMM peak (8192x512x512 matmul, {threads} threads): float32 {peaks['float32']:.0f} GFLOPS, "
        f"bfloat16 {peaks['bfloat16']:.0f} GFLOPS; "
        f"decoder {table['decoder_mflop_per_query'].iloc[0]:.2f} MFLOP per query"
    )
    print(f"paper-faithful (CoRe++, hull, float32, batch 1): {paper['wall_ms_per_tuber']:.1f} ms/tuber "
          f"(mesher {paper['mesher_median_ms']:.1f} ms), RMSE {paper['volume_rmse_ml']:.1f} ml")
    star = table[(table.meshing == "star") & (table.batch == 1) & (table.dtype == "float32") & (table.volume == "mesh")]
    if len(star):
        s = star.iloc[0]
        print(f"exact fast mesher (star, float32, batch 1): mesher {s['mesher_median_ms']:.1f} ms "
              f"({s['mesher_speedup']:.1f}x faster), frame -> volume {s['wall_ms_per_tuber']:.1f} ms/tuber "
              f"({s['speedup']:.2f}x), {s['queries_per_tuber']:.0f} queries, RMSE {s['volume_rmse_ml']:.1f} ml")
    heads = table[table.volume == "head"]
    if len(heads):
        h = heads.loc[heads["wall_ms_per_tuber"].idxmin()]
        print(f"volume head ({h['dtype']}, batch {h['batch']}): {h['wall_ms_per_tuber']:.1f} ms/tuber "
              f"({h['speedup']:.2f}x), RMSE {h['volume_rmse_ml']:.1f} ml; against the star mesher on the same frames "
              f"RMSE {h['vs_mesher_rmse_ml']:.2f} ml")
    print(f"fastest no less accurate ({fastest['path']}: {fastest['meshing']}, volume from {fastest['volume']}, "
          f"{fastest['dtype']}, batch {fastest['batch']}): "
          f"{fastest['wall_ms_per_tuber']:.1f} ms/tuber, RMSE {fastest['volume_rmse_ml']:.1f} ml")
    print(f"speed-up: {ratio:.2f}x on {threads} threads, {len(frames)} frames")
    streamed = paper_rows(table, stream=True)
    if len(streamed) and bool(fastest.get("stream", False)):
        ps = streamed.iloc[0]
        print(f"  of which streaming (the next frames decoded while this batch computes) alone gives the paper path "
              f"{paper['wall_ms_per_tuber'] / ps['wall_ms_per_tuber']:.2f}x; against the paper path streamed the "
              f"same way: {ps['wall_ms_per_tuber'] / fastest['wall_ms_per_tuber']:.2f}x")
    if native_bf16("cpu"):  # what a CPU without native bf16 gets: the float32 rows only
        _, fastest32, ratio32 = compare(table[table["dtype"] == "float32"].reset_index(drop=True))
        print(f"float32 only (as on a CPU without native bf16): {fastest32['path']} ({fastest32['meshing']}, volume "
              f"from {fastest32['volume']}, batch {fastest32['batch']}) {fastest32['wall_ms_per_tuber']:.1f} ms/tuber, "
              f"{ratio32:.2f}x")
    native = "native" if native_bf16("cpu") else "emulated (slower than float32 here; dtype=auto picks float32)"
    print(f"bf16 on this CPU: {native}")
    if a.encoder_options:
        _print_encoder_options(frames, paths)
    if a.out:
        table.to_csv(a.out, index=False)
    return 0


def _engine_bench(a: argparse.Namespace) -> int:
    """``corepp bench --engine ray``: :func:`corepp.bench.bench_engines` on ``--frames`` frames of ``--data``
    (all of its frames, cycled; no ground truth needed), with the harvester's path: CoRe++, volume head where
    shipped, bf16 where native."""
    check_engine(a.engine)
    refs = list_frames([a.data])
    chosen = [refs[i % len(refs)] for i in range(a.frames)]  # cycled: a long run from a small set
    head = a.volume_head or weights.assets_dir() / "volume_head"
    volume: VolumeSource = "head" if weights.model_paths(head)[1].is_file() else "mesh"
    config = PredictConfig(methods=("corepp",), completion=CompleterConfig(volume=volume, dtype="auto"),
                           threads=a.threads or 1)
    paths = {"corepp": {"volume_head_path": head}} if volume == "head" else None
    table = bench_engines(chosen, config=config, model_paths=paths)
    with pd.option_context("display.width", 200, "display.float_format", "{:.3g}".format):
        print(table.to_string(index=False))
    native = "native" if native_bf16("cpu") else "emulated"
    print(f"path: corepp, star, volume from {volume}, dtype auto (bf16 {native} here), batch {config.batch_size}, "
          f"{config.threads} thread(s) per worker; frames_per_s includes worker start and model loads, "
          "marginal_frames_per_s leaves them out (a run of one batch measures them)")
    sample = chosen[: 3 * config.batch_size]
    sources: list[VolumeSource] = [volume] if volume == "mesh" else [volume, "mesh"]
    for v in sources:
        completion = replace(config.completion, volume=v)
        cost = frame_cost(sample, config=replace(config, completion=completion), model_paths=paths)
        print(f"per-frame cost, volume from {v} ({len(sample)} frames): "
              + ", ".join(f"{k} {x:.3g}" for k, x in cost.items()))
    if a.out:
        table.to_csv(a.out, index=False)
    return 0
