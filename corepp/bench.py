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

import copy
import math
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
import pandas as pd
import torch
from torch.utils.flop_counter import FlopCounterMode
from tqdm import tqdm

from corepp.cloud_fit import fit_partial_cloud, shipped_latent_prior
from corepp.complete import STAGES, Completer, CompleterConfig, load_frame
from corepp.data import load_partial_cloud
from corepp.decode import Decoding
from corepp.engine import run as run_engine
from corepp.engine.ray_engine import start_local_cluster
from corepp.errors import CoreppError
from corepp.predict import FrameRef, PredictConfig, PredictPipeline, Unit, batches, frame_rows_table
from corepp.records import Frame
from corepp.stream import LOAD_THREADS, prefetch_batches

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
    paper = paper_rows(table)
    if len(paper):
        table["speedup"] = float(paper.iloc[0]["wall_ms_per_tuber"]) / table["wall_ms_per_tuber"]
        table["mesher_speedup"] = float(paper.iloc[0]["mesher_median_ms"]) / table["mesher_median_ms"]
    return table


def paper_rows(table: pd.DataFrame, *, stream: bool = False) -> pd.DataFrame:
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
    paper = paper_rows(table).iloc[0]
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
