"""``corepp bench``: where the time goes, and how close each path is to this machine's FLOP limit.

One run prints one table: the paper-faithful path (CoRe++, ``hull`` 20³ grid, float32, one frame at a time),
today's grid meshers, the exact fast path (the ``star`` ray mesher) in float32 and bf16, and the throughput
batched over frames (encoder batched; for ``star`` also one decoder call per solver step for the rays of all
frames of the batch). For each path: median / 90th-percentile per-stage times, frames per second, decoder
queries per tuber, the volume RMSE against the ground truth on those frames, and the decoder's achieved
GFLOPS beside this machine's measured GEMM peak (an 8192x512x512 matmul, the decoder's layer shape).

Why queries are the lever: the 8x512 decoder costs a fixed ≈3.7 MFLOP per query (2 x its multiply-adds) and
already runs near the GEMM peak, so its time is queries x 3.7 MFLOP / peak; only fewer queries make it faster.
The bench measures; it asserts nothing.

Other benches of the same command: ``--clouds`` (complete-cloud's fits), ``--engine ray`` (corepp predict's
engines) and ``--robustness`` (each method's volume change under frame perturbations: :mod:`corepp.robustness`).
"""

from __future__ import annotations

import argparse
import copy
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
import torch
from torch.utils.flop_counter import FlopCounterMode
from tqdm import tqdm

from corepp import weights
from corepp.accel import native_bf16
from corepp.checks import ArgumentParser, check_output_dir
from corepp.cli_config import add_config_arguments, config_kwargs
from corepp.cloud_fit import fit_partial_cloud, shipped_latent_prior
from corepp.complete import LOAD_THREADS, STAGES, Completer, CompleterConfig, VolumeSource, load_frame
from corepp.data import load_partial_cloud, open_dataset
from corepp.decode import Decoding
from corepp.engine import ENGINES, check_engine
from corepp.engine import run as run_engine
from corepp.engine.ray_engine import start_local_cluster
from corepp.errors import CoreppError
from corepp.predict import FrameRef, PredictConfig, PredictPipeline, Unit, batches, frame_rows_table, list_frames
from corepp.preprocess import preprocess_frame
from corepp.records import Frame, Tuber
from corepp.robustness import (
    RobustnessConfig,
    markdown_table,
    run_robustness,
    season_table,
    summarise,
    tuber_notes,
    write_outputs,
)
from corepp.selection import SPLIT_HELP, add_split_file_option
from corepp.stream import prefetch_batches

PAPER = ("hull", "float32", 1)
MESH_STAGES = ("decoder", "meshing", "volume")

# Named meshers: the paper's hull and CoRe's marching cubes on the 20^3 grid, our adaptive grid at two effective
# resolutions (16 -> 64, the previous default, and the coarser 8 -> 32), and the star ray mesher.
MESHERS: dict[str, tuple[str, tuple[int, int] | None]] = {
    "hull": ("hull", None),
    "mcubes": ("mcubes", None),
    "adaptive": ("adaptive", None),
    "adaptive-32": ("adaptive", (8, 32)),
    "star": ("star", None),
}


@dataclass(frozen=True)
class BenchPath:
    """One row of the table: a mesher, a precision, how many frames go through together, and where the volume
    comes from (``mesh``, or ``head``: the volume head, no mesh built)."""

    meshing: str
    dtype: Literal["float32", "bfloat16"]
    batch: int
    label: str = ""
    volume: Literal["mesh", "head"] = "mesh"
    stream: bool = False  # frames decoded a batch ahead in threads while the current batch computes


#: The rows of one ``corepp bench`` run, paper-faithful first.
DEFAULT_PATHS: tuple[BenchPath, ...] = (
    BenchPath("hull", "float32", 1, "paper-faithful"),
    BenchPath("hull", "float32", 1, "paper-faithful, streamed", stream=True),
    BenchPath("star", "float32", 1, "exact fast path"),
    BenchPath("star", "bfloat16", 1, "exact fast path"),
    BenchPath("star", "float32", 16, "batched throughput", stream=True),
    BenchPath("star", "bfloat16", 16, "batched throughput", stream=True),
    BenchPath("star", "float32", 1, "volume head", "head"),
    BenchPath("star", "bfloat16", 1, "volume head", "head"),
    BenchPath("star", "float32", 16, "volume head, batched", "head", stream=True),
    BenchPath("star", "bfloat16", 16, "volume head, batched", "head", stream=True),
)

#: Grid meshers for context (``corepp bench --grid-meshers``): CoRe's marching cubes and the adaptive grid.
GRID_PATHS: tuple[BenchPath, ...] = (
    BenchPath("hull", "bfloat16", 16, "paper mesher, batched"),
    BenchPath("mcubes", "float32", 1, "CoRe mesher"),
    BenchPath("adaptive", "float32", 1, "previous default"),
    BenchPath("adaptive-32", "float32", 1, "coarse grid"),
)


# ------------------------------------------------------------------------------------------------ FLOP limit
def decoder_flops_per_query(decoder: torch.nn.Module) -> float:
    """Floating-point operations of one decoder query: 2 x the multiply-adds of its linear layers (≈3.7 M for
    the 8x512 decoder; activations, bias and the skip concatenation are negligible)."""
    return float(sum(2 * m.in_features * m.out_features for m in decoder.modules() if isinstance(m, torch.nn.Linear)))


def gemm_peak_gflops(dtype: Literal["float32", "bfloat16"], *, rows: int = 8192, width: int = 512,
                     repeats: int = 5) -> float:
    """This machine's matmul throughput (GFLOPS, best of ``repeats``) on the decoder's layer shape:
    a ``rows x width`` by ``width x width`` product, the practical ceiling of the decoder's speed."""
    torch_dtype = torch.bfloat16 if dtype == "bfloat16" else torch.float32
    gen = torch.Generator().manual_seed(0)
    a = torch.randn(rows, width, generator=gen).to(torch_dtype)
    b = torch.randn(width, width, generator=gen).to(torch_dtype)
    with torch.inference_mode():
        torch.mm(a, b)  # warm up kernels and caches
        best = float("inf")
        for _ in range(repeats):
            t = time.perf_counter()
            torch.mm(a, b)
            best = min(best, time.perf_counter() - t)
    return 2.0 * rows * width * width / best / 1e9


# ------------------------------------------------------------------------------------------------ timing
def bench_config(frames: list[Frame], truth: dict[str, float], *, meshing: str, dtype: str, batch: int,
                 volume: str = "mesh", warmup: int = 2, paths: dict | None = None, stream: bool = False) -> dict:
    """Per-tuber timings and accuracy of one configuration on ``frames`` (``volumes`` holds each frame's).

    ``stream``: the frames are decoded a batch ahead (:func:`corepp.stream.prefetch_batches`), as
    ``corepp evaluate`` and ``corepp predict`` read them; the wall time then includes the overlap, and the
    ``load`` column is each frame's own decoding time (spent on another core while the networks ran).
    """
    mode, resolution = MESHERS[meshing]
    config = CompleterConfig(method="corepp", meshing=mode, dtype=dtype, mesh_resolution=resolution,  # type: ignore[arg-type]
                             volume=volume)  # type: ignore[arg-type]
    completer = Completer(config, **(paths or {}))
    completer.complete_batch(frames[: max(warmup, 1)])  # warm caches and kernels, untimed
    per_tuber: list[dict] = []
    t = time.perf_counter()
    if stream:
        batches = ((chunk, completer.complete_batch(loaded))
                   for chunk, loaded in prefetch_batches(frames, load_frame, batch=batch, threads=LOAD_THREADS))
    else:
        batches = ((frames[i : i + batch], completer.complete_batch(frames[i : i + batch]))
                   for i in range(0, len(frames), batch))
    for chunk, results in batches:
        for f, r in zip(chunk, results):
            per_tuber.append(
                {
                    **{s: r.timings_ms[s] for s in (*STAGES, "total")},
                    "queries": r.n_queries,
                    "predicted_ml": r.volume_ml if r.ok and r.volume_ml is not None else np.nan,
                    "error": (r.volume_ml - truth[f.tuber_id]) if r.ok and r.volume_ml is not None else np.nan,
                    "ok": r.ok,
                }
            )
    wall = time.perf_counter() - t  # the bookkeeping above is negligible beside a frame's milliseconds
    df = pd.DataFrame(per_tuber)
    out: dict = {f"{s}_median_ms": float(df[s].median()) for s in (*STAGES, "total")}
    out["mesher_median_ms"] = float(df[list(MESH_STAGES)].sum(axis=1).median())
    out["total_p90_ms"] = float(df["total"].quantile(0.9))
    out["tubers_per_s"] = len(frames) / wall if wall else float("nan")
    out["wall_ms_per_tuber"] = 1000 * wall / len(frames)
    out["queries_per_tuber"] = float(df["queries"].median())
    decoder_s = float(df["decoder"].sum()) / 1000
    assert completer.decoding is not None  # every bench path is a neural one
    flops = decoder_flops_per_query(completer.decoding.decoder) * float(df["queries"].sum())
    out["decoder_gflops"] = flops / decoder_s / 1e9 if decoder_s > 0 else float("nan")
    out["decoder_mflop_per_query"] = decoder_flops_per_query(completer.decoding.decoder) / 1e6
    out["n_failed"] = int((~df["ok"]).sum())
    out["volume_rmse_ml"] = float(np.sqrt(np.nanmean(df["error"] ** 2))) if df["error"].notna().any() else float("nan")
    out["volumes"] = df["predicted_ml"].to_numpy()
    return out


def run_bench(frames: list[Frame], truth: dict[str, float], *, paths_to_run: tuple[BenchPath, ...] = DEFAULT_PATHS,
              peaks: dict[str, float] | None = None, paths: dict | None = None) -> pd.DataFrame:
    """All configurations as one table (one row each); ``peaks`` (GEMM GFLOPS per dtype) adds ``% of peak``."""
    rows = []
    volumes: list[np.ndarray] = []
    for p in tqdm(paths_to_run, desc="bench", unit="path"):
        stats = bench_config(frames, truth, meshing=p.meshing, dtype=p.dtype, batch=p.batch, volume=p.volume,
                             paths=paths, stream=p.stream)
        volumes.append(stats.pop("volumes"))
        row = {"path": p.label, "meshing": p.meshing, "volume": p.volume, "dtype": p.dtype, "batch": p.batch,
               "stream": p.stream, **stats}
        if peaks and p.dtype in peaks and p.volume == "mesh":
            row["gemm_peak_gflops"] = peaks[p.dtype]
            row["pct_of_peak"] = 100.0 * stats["decoder_gflops"] / peaks[p.dtype]
        rows.append(row)
    table = pd.DataFrame(rows)
    # The head's error against the mesher it was fitted to: the same frames through the mesh row of the same
    # mesher, precision and batch size (same latents), frame by frame.
    table["vs_mesher_rmse_ml"] = np.nan
    for i, p in enumerate(paths_to_run):
        if p.volume != "head":
            continue
        twins = [j for j, q in enumerate(paths_to_run)
                 if q.volume == "mesh" and (q.meshing, q.dtype, q.batch) == (p.meshing, p.dtype, p.batch)]
        if twins:
            d = volumes[i] - volumes[twins[0]]
            if np.isfinite(d).any():
                table.loc[i, "vs_mesher_rmse_ml"] = float(np.sqrt(np.nanmean(d**2)))
    paper = _paper_rows(table)
    if len(paper):
        table["speedup"] = float(paper.iloc[0]["wall_ms_per_tuber"]) / table["wall_ms_per_tuber"]
        table["mesher_speedup"] = float(paper.iloc[0]["mesher_median_ms"]) / table["mesher_median_ms"]
    return table


def _paper_rows(table: pd.DataFrame, *, stream: bool = False) -> pd.DataFrame:
    rows = (table.meshing == PAPER[0]) & (table.dtype == PAPER[1]) & (table.batch == PAPER[2])
    if "volume" in table.columns:
        rows &= table["volume"] == "mesh"
    if "stream" in table.columns:
        rows &= table["stream"] == stream
    return table[rows]


def compare(table: pd.DataFrame) -> tuple[pd.Series, pd.Series, float]:
    """The paper-faithful row, the fastest row that is no less accurate, and its speed-up.

    "No less accurate" = volume RMSE at most the paper-faithful path's; when no row qualifies, the most
    accurate row is taken, so the comparison never rewards speed bought with accuracy.
    """
    paper = _paper_rows(table).iloc[0]
    ok = table[table["volume_rmse_ml"] <= paper["volume_rmse_ml"] + 1e-9]
    if ok.empty:
        ok = table[table["volume_rmse_ml"] == table["volume_rmse_ml"].min()]
    fastest = ok.loc[ok["wall_ms_per_tuber"].idxmin()]
    return paper, fastest, float(paper["wall_ms_per_tuber"] / fastest["wall_ms_per_tuber"])


# ------------------------------------------------------------------------------------------------ encoder
def encoder_variants(
    encoder: torch.nn.Module, example: torch.Tensor
) -> dict[str, Callable[[torch.Tensor], torch.Tensor]]:
    """The encoder implementations tried, as ``name -> images -> latents`` (each on its own copy).

    The CoRe++ encoder is ≈1.2 GFLOP per 304x304 frame (its 3x3 convolutions; 2 x MACs), so at this CPU's
    float32 GEMM peak it cannot run faster than about 1.2 GFLOP / peak per frame; bf16 halves its bytes and, on
    AMX, more than doubles the convolution throughput. ``torch.compile`` was tried outside the bench (its
    compile time, minutes here, does not fit a short run).
    """
    # (torch's stubs lack Module.to(memory_format=...), which exists)
    encoder = copy.deepcopy(encoder).eval().to(memory_format=torch.contiguous_format)  # type: ignore[call-overload]
    base = copy.deepcopy(encoder)
    cl = copy.deepcopy(encoder).to(memory_format=torch.channels_last)  # type: ignore[call-overload]

    def autocast_bf16(model, to_cl=False):
        def fn(x):
            with torch.autocast("cpu", dtype=torch.bfloat16):
                return model(x.contiguous(memory_format=torch.channels_last) if to_cl else x)
        return fn

    with torch.inference_mode():
        frozen = torch.jit.freeze(torch.jit.trace(copy.deepcopy(encoder).eval(), example[:1], check_trace=False))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the eager quantisation API's deprecation notice
        int8 = torch.ao.quantization.quantize_dynamic(
            copy.deepcopy(encoder).eval(), {torch.nn.Linear}, dtype=torch.qint8
        )
    return {
        "float32 NCHW (as trained)": base,
        "bfloat16 autocast (dtype=bfloat16)": autocast_bf16(base),
        "channels-last float32 (Completer default)": lambda x: cl(x.contiguous(memory_format=torch.channels_last)),
        "channels-last bfloat16": autocast_bf16(cl, to_cl=True),
        "oneDNN fusion (jit trace + freeze)": frozen,
        "int8 dynamic quantisation (Linear)": int8,
    }


def bench_encoder_options(encoder: torch.nn.Module, images: np.ndarray, *, repeats: int = 3,
                          win_pct: float = 10.0) -> pd.DataFrame:
    """ms per frame (best of ``repeats`` over the whole batch) and max |latent difference| to float32 of each
    :func:`encoder_variants`; ``wins`` = at least ``win_pct`` % faster than float32."""
    x = torch.from_numpy(np.ascontiguousarray(images, dtype=np.float32))
    rows = []
    with torch.inference_mode():
        ref = encoder.eval()(x).float()
        for name, fn in encoder_variants(encoder, x).items():
            fn(x)  # warm up (oneDNN primitive caches, quantised packs)
            best = float("inf")
            for _ in range(repeats):
                t = time.perf_counter()
                z = fn(x)
                best = min(best, time.perf_counter() - t)
            rows.append({"encoder": name, "ms_per_frame": 1000 * best / len(x),
                         "max_abs_dz": float((z.float() - ref).abs().max())})
    table = pd.DataFrame(rows)
    base = float(table.loc[0, "ms_per_frame"])
    table["speedup"] = base / table["ms_per_frame"]
    table["wins"] = table["ms_per_frame"] <= base * (1 - win_pct / 100)
    return table


# ------------------------------------------------------------------------------------------------ clouds
def bench_cloud_fits(tubers, *, n_clouds: int, paths: dict | None = None,
                     on_update: Callable[[pd.DataFrame], None] | None = None) -> pd.DataFrame:
    """``corepp complete-cloud`` on the partial cloud PLYs of ``n_clouds`` tubers with known volume (one frame
    each): the fit of :mod:`corepp.cloud_fit` from the mean latent without a belt (a PLY carries neither; the
    ``deepsdf`` row of ``corepp evaluate`` has both), ``star`` mesher; one row per cloud.

    ``on_update`` gets the table after each fit, so a long run that is stopped keeps what it measured (the CLI
    rewrites ``--out``).
    """
    paths = paths or {}
    decoding = Decoding.load(paths.get("decoder_path"))
    prior = shipped_latent_prior(decoding.manifest, paths.get("volume_head_path"))
    with_clouds = [t for t in tubers if any(f.pcd_path is not None and f.pcd_path.is_file() for f in t.frames)]
    if not with_clouds:
        raise CoreppError("no tuber of this split has partial clouds (<id>_pcd_NNN.ply)")
    chosen = [
        with_clouds[i]
        for i in np.unique(np.linspace(0, len(with_clouds) - 1, min(n_clouds, len(with_clouds))).astype(int))
    ]

    def volume(fit) -> float:  # complete-cloud's decode of the fit (star mesher); NaN where it fails
        decoded = decoding.decode_one(fit.latent)
        return decoded.volume_ml if decoded.ok and decoded.volume_ml is not None else float("nan")

    def table_of(rows: list[dict]) -> pd.DataFrame:
        table = pd.DataFrame(rows)
        if "fast_ml" in table:
            table["fast_err_ml"] = table["fast_ml"] - table["true_ml"]
        return table

    rows = []
    for k, t in enumerate(tqdm(chosen, desc="clouds (fit)", unit="cloud")):
        frames = [f for f in t.frames if f.pcd_path is not None and f.pcd_path.is_file()]
        f = frames[k % len(frames)]
        pts, _ = load_partial_cloud(f.pcd_path)
        row = {"cloud": f.pcd_path.name, "points": len(pts), "true_ml": t.volume_ml}
        start = time.perf_counter()
        fast = fit_partial_cloud(decoding.decoder, pts, latent_prior=prior)
        row.update(fast_s=time.perf_counter() - start, fast_iterations=fast.iterations, fast_ml=volume(fast))
        rows.append(row)
        if on_update:
            on_update(table_of(rows))
    return table_of(rows)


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
    """``corepp bench --robustness``: :func:`corepp.robustness.run_robustness` on ``--frames`` frames."""
    per_frame = run_robustness(frames, tubers, config=config, completer_config=completer_config,
                               notes=tuber_notes(a.data))
    summary = summarise(per_frame)
    print(markdown_table(summary, config.methods))
    print("\nmedian signed dV/V by season:\n" + season_table(summarise(per_frame, by_season=True), config.methods))
    threads = torch.get_num_threads()
    print(f"\n{len(frames)} frames of {a.data} (split {a.split}); mesher {completer_config.meshing}, "
          f"{completer_config.dtype}, {threads} torch thread(s); seed {config.seed}")
    if a.out:
        write_outputs(a.out, per_frame, summary, config=config, completer_config=completer_config, data=a.data,
                      extra={"frames": len(frames), "split": a.split, "threads": threads})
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
    robust_names = add_config_arguments(robust, RobustnessConfig)
    completer_names = add_config_arguments(robust, CompleterConfig, only=("meshing", "dtype"))
    a = p.parse_args(argv)
    # Options first: a bad value costs no computation and gives one line (corepp's CLI prints CoreppError).
    _positive_int(a.frames, "--frames")
    _positive_int(a.threads, "--threads")
    _positive_int(a.clouds, "--clouds")
    if a.threads:
        torch.set_num_threads(a.threads)
    stray = [n for n in (*robust_names, *completer_names) if getattr(a, n) != p.get_default(n)]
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
    streamed = _paper_rows(table, stream=True)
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


# ------------------------------------------------------------------------------------------------ engines
# `corepp bench --engine ray`: corepp predict's pipeline on each engine, and what one frame costs.
def encoder_flops_per_frame(encoder: torch.nn.Module) -> float:
    """Floating-point operations of one frame through an encoder (torch's FLOP counter on a 4x304x304 input)."""
    x = torch.zeros(1, 4, 304, 304)
    counter = FlopCounterMode(display=False)
    with torch.inference_mode(), counter:
        encoder(x.contiguous(memory_format=torch.channels_last))
    return float(counter.get_total_flops())


def bench_engines(frames: Sequence[FrameRef], *, config: PredictConfig, model_paths: dict | None = None,
                  workers: Sequence[int] = (1, 2)) -> pd.DataFrame:
    """frames/s of :func:`predict`'s pipeline on the local engine (one worker) and on a local Ray cluster with
    each of ``workers`` actors, on the same units; the volumes of every run are checked against the local one.

    ``frames_per_s`` is the whole run (worker start and model loads included). ``marginal_frames_per_s`` is what
    a long job runs at: a second run of only the first batch measures the start (plus one batch), and the
    other frames over the rest of the time are the rate (give at least ~8 batches; Ray hands results back in
    bursts, so a rate from result time stamps would be wrong).
    """
    pipeline = PredictPipeline.build(config, model_paths)
    config = pipeline.config
    units = batches(frames, config.batch_size)

    def run_units(engine: str, n_workers: int, todo: list[Unit]) -> tuple[float, list[dict]]:
        rows = []
        t0 = time.perf_counter()
        for _, result in run_engine(engine, todo, pipeline, workers=n_workers):
            rows += result
        return time.perf_counter() - t0, rows

    def timed(engine: str, n_workers: int) -> tuple[dict, pd.DataFrame]:
        wall, rows = run_units(engine, n_workers, units)
        start, _ = run_units(engine, n_workers, units[:1])
        rest = len(frames) - len(units[0].frames)
        table = frame_rows_table(rows).sort_values(["frame", "method"]).reset_index(drop=True)
        return {"engine": engine, "workers": n_workers, "threads": config.threads, "frames": len(frames),
                "wall_s": wall, "start_and_one_batch_s": start, "frames_per_s": len(frames) / wall,
                "marginal_frames_per_s": rest / (wall - start) if wall > start and rest else math.nan}, table

    out, reference = timed("local", 1)
    records = [{**out, "max_abs_diff_ml": 0.0}]
    start_local_cluster(max(workers) * config.threads + 1)
    for n in workers:
        rec, table = timed("ray", n)
        diff = (table["volume_ml"] - reference["volume_ml"]).abs().max()
        records.append({**rec, "max_abs_diff_ml": float(diff) if pd.notna(diff) else 0.0})
    return pd.DataFrame(records)


def frame_cost(frames: Sequence[FrameRef], *, config: PredictConfig, model_paths: dict | None = None) -> dict:
    """What one frame costs on this machine, for sizing a cluster: CPU milliseconds (``time.process_time``,
    every thread of this process, after one warm-up batch) of the CPU half (read, decode, preprocess) and of
    the model half, with ``config.threads`` torch threads; and the FLOPs of the encoder and the decoder
    (queries x FLOPs per query) of the first neural method, the numbers a GPU's throughput divides."""
    pipeline = PredictPipeline.build(config, model_paths)
    config = pipeline.config
    units = batches(frames, config.batch_size)
    before = torch.get_num_threads()
    torch.set_num_threads(config.threads)
    try:
        worker = pipeline.load()
        worker(pipeline.prepare(units[0]))  # warm-up
        t = time.process_time()
        prepared = [pipeline.prepare(u) for u in units]
        prepare_s = time.process_time() - t
        t = time.process_time()
        rows = [r for p in prepared for r in worker(p)]
        model_s = time.process_time() - t
    finally:
        torch.set_num_threads(before)
    table = frame_rows_table(rows)
    ok = table[table["status"] == "ok"]
    cost = {"prepare_cpu_ms": 1000 * prepare_s / len(frames), "model_cpu_ms": 1000 * model_s / len(frames),
            "queries_per_frame": float(ok["n_queries"].median()) if len(ok) else math.nan}
    neural = next((m for m in config.methods if m in ("corepp", "core")), None)
    if neural is not None:
        c = worker.completers[neural]
        assert c.encoder is not None and c.decoding is not None  # the neural methods load both
        cost["encoder_gflop_per_frame"] = encoder_flops_per_frame(c.encoder) / 1e9
        cost["decoder_gflop_per_frame"] = decoder_flops_per_query(c.decoding.decoder) * cost["queries_per_frame"] / 1e9
    return cost


def _engine_bench(a: argparse.Namespace) -> int:
    """``corepp bench --engine ray``: :func:`corepp.predict.bench_engines` on ``--frames`` frames of ``--data``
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
