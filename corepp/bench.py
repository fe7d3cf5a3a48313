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
"""

from __future__ import annotations

import argparse
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
import torch
from tqdm import tqdm

from corepp.accel import native_bf16
from corepp.complete import STAGES, Completer, CompleterConfig
from corepp.errors import CoreppError
from corepp.records import Frame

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
    """One row of the table: a mesher, a precision and how many frames go through together."""

    meshing: str
    dtype: Literal["float32", "bfloat16"]
    batch: int
    label: str = ""


#: The rows of one ``corepp bench`` run, paper-faithful first.
DEFAULT_PATHS: tuple[BenchPath, ...] = (
    BenchPath("hull", "float32", 1, "paper-faithful"),
    BenchPath("hull", "bfloat16", 16, "paper mesher, batched"),
    BenchPath("mcubes", "float32", 1, "CoRe mesher"),
    BenchPath("adaptive", "float32", 1, "previous default"),
    BenchPath("adaptive-32", "float32", 1, "coarse grid"),
    BenchPath("star", "float32", 1, "exact fast mesher"),
    BenchPath("star", "bfloat16", 1, "exact fast mesher"),
    BenchPath("star", "float32", 16, "batched throughput"),
    BenchPath("star", "bfloat16", 16, "batched throughput"),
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


# ------------------------------------------------------------------------------------------------ batching
def decoder_batch_sdf(decoder: torch.nn.Module, latents: np.ndarray, *, dtype: str, batch: int = 8192,
                      timer: dict[str, float] | None = None):
    """The decoder as a many-shape SDF for :func:`corepp.meshing.mesh_sdf_batch`: ``(points, shape_index)``
    -> signed distances, each point decoded with its own shape's latent, all in one forward pass per chunk."""
    device = next(decoder.parameters()).device
    z_all = torch.as_tensor(np.asarray(latents, dtype=np.float32), device=device)

    def fn(points_m: np.ndarray, shape_index: np.ndarray) -> np.ndarray:
        t = time.perf_counter()
        out = np.empty(len(points_m), dtype=np.float32)
        idx = torch.as_tensor(np.asarray(shape_index, dtype=np.int64), device=device)
        pts = torch.from_numpy(np.ascontiguousarray(points_m, dtype=np.float32)).to(device)
        was_training = decoder.training
        decoder.eval()
        try:
            with torch.inference_mode(), torch.autocast(device.type, dtype=torch.bfloat16,
                                                        enabled=dtype == "bfloat16"):
                for s in range(0, len(pts), batch):
                    out[s : s + batch] = decoder(z_all[idx[s : s + batch]], pts[s : s + batch]).float().cpu().numpy()
        finally:
            decoder.train(was_training)
        if timer is not None:
            timer["decoder"] = timer.get("decoder", 0.0) + (time.perf_counter() - t) * 1000
        return out

    return fn


class _BatchMeshingCompleter(Completer):
    """A :class:`Completer` whose ``star`` meshes of a batch are solved together (one decoder call per solver
    step for the rays of all frames), the throughput path this bench measures.

    It hooks the completer's encoder step (all latents of a batch are known right after it) and answers the
    per-frame :meth:`decode` calls from that batch solution, so everything else (loading, checks,
    preprocessing, the volume and status) is the library's own code. The per-frame decoder and meshing times
    are the batch's divided by its frames.
    """

    def __init__(self, config: CompleterConfig, **paths) -> None:
        super().__init__(config, **paths)
        self._batch: dict[bytes, tuple] = {}

    def _encode(self, results, pres, idx) -> None:  # noqa: ANN001 - the parent's signature
        from corepp.meshing import mesh_sdf_batch
        from corepp.metrics import mesh_volume_ml

        super()._encode(results, pres, idx)
        latents = [results[i].latent for i in idx if results[i].latent is not None]
        self._batch = {}
        if not latents:
            return
        timer: dict[str, float] = {"decoder": 0.0}
        t = time.perf_counter()
        fn = decoder_batch_sdf(self.decoder, np.stack(latents), dtype=self.dtype, timer=timer)
        meshes = mesh_sdf_batch(fn, len(latents), cube=self.cube, config=self.meshing)
        per = len(latents)
        share = {"decoder": timer["decoder"] / per,
                 "meshing": ((time.perf_counter() - t) * 1000 - timer["decoder"]) / per}
        for z, res in zip(latents, meshes):
            volume, reason = None, res.reason if not res.ok else ""
            t_v = time.perf_counter()
            if res.ok and res.mesh is not None:
                try:
                    volume = mesh_volume_ml(res.mesh)
                except CoreppError as err:
                    reason = str(err)
            timings = {**share, "volume": (time.perf_counter() - t_v) * 1000}
            self._batch[z.tobytes()] = (res.mesh if res.ok else None, volume, timings,
                                        reason or ("" if volume is not None else "meshing failed"), res.n_queries)

    def decode(self, latent, *, meshing=None):  # noqa: ANN001 - the parent's signature
        key = np.asarray(latent, dtype=np.float32).tobytes()
        if meshing is None and key in self._batch:
            mesh, volume, timings, reason, n = self._batch.pop(key)
            return mesh, volume, dict(timings), reason, n
        return super().decode(latent, meshing=meshing)


# ------------------------------------------------------------------------------------------------ timing
def bench_config(frames: list[Frame], truth: dict[str, float], *, meshing: str, dtype: str, batch: int,
                 warmup: int = 2, paths: dict | None = None) -> dict:
    """Per-tuber timings and accuracy of one configuration on ``frames``."""
    mode, resolution = MESHERS[meshing]
    config = CompleterConfig(method="corepp", meshing=mode, dtype=dtype, mesh_resolution=resolution)  # type: ignore[arg-type]
    cls = _BatchMeshingCompleter if (mode == "star" and batch > 1) else Completer
    completer = cls(config, **(paths or {}))
    completer.complete_batch(frames[: max(warmup, 1)])  # warm caches and kernels, untimed
    per_tuber: list[dict] = []
    wall = 0.0
    for i in range(0, len(frames), batch):
        chunk = frames[i : i + batch]
        t = time.perf_counter()
        results = completer.complete_batch(chunk)
        wall += time.perf_counter() - t
        for f, r in zip(chunk, results):
            per_tuber.append({**{s: r.timings_ms[s] for s in (*STAGES, "total")}, "queries": r.n_queries,
                              "error": (r.volume_ml - truth[f.tuber_id]) if r.ok and r.volume_ml is not None else np.nan,
                              "ok": r.ok})
    df = pd.DataFrame(per_tuber)
    out = {f"{s}_median_ms": float(df[s].median()) for s in (*STAGES, "total")}
    out["mesher_median_ms"] = float(df[list(MESH_STAGES)].sum(axis=1).median())
    out["total_p90_ms"] = float(df["total"].quantile(0.9))
    out["tubers_per_s"] = len(frames) / wall if wall else float("nan")
    out["wall_ms_per_tuber"] = 1000 * wall / len(frames)
    out["queries_per_tuber"] = float(df["queries"].median())
    decoder_s = float(df["decoder"].sum()) / 1000
    flops = decoder_flops_per_query(completer.decoder) * float(df["queries"].sum())
    out["decoder_gflops"] = flops / decoder_s / 1e9 if decoder_s > 0 else float("nan")
    out["decoder_mflop_per_query"] = decoder_flops_per_query(completer.decoder) / 1e6
    out["n_failed"] = int((~df["ok"]).sum())
    out["volume_rmse_ml"] = float(np.sqrt(np.nanmean(df["error"] ** 2))) if df["error"].notna().any() else float("nan")
    return out


def run_bench(frames: list[Frame], truth: dict[str, float], *, paths_to_run: tuple[BenchPath, ...] = DEFAULT_PATHS,
              peaks: dict[str, float] | None = None, paths: dict | None = None) -> pd.DataFrame:
    """All configurations as one table (one row each); ``peaks`` (GEMM GFLOPS per dtype) adds ``% of peak``."""
    rows = []
    for p in tqdm(paths_to_run, desc="bench", unit="path"):
        stats = bench_config(frames, truth, meshing=p.meshing, dtype=p.dtype, batch=p.batch, paths=paths)
        row = {"path": p.label, "meshing": p.meshing, "dtype": p.dtype, "batch": p.batch, **stats}
        if peaks and p.dtype in peaks:
            row["gemm_peak_gflops"] = peaks[p.dtype]
            row["pct_of_peak"] = 100.0 * stats["decoder_gflops"] / peaks[p.dtype]
        rows.append(row)
    table = pd.DataFrame(rows)
    paper = table[(table.meshing == PAPER[0]) & (table.dtype == PAPER[1]) & (table.batch == PAPER[2])]
    if len(paper):
        table["speedup"] = float(paper.iloc[0]["wall_ms_per_tuber"]) / table["wall_ms_per_tuber"]
        table["mesher_speedup"] = float(paper.iloc[0]["mesher_median_ms"]) / table["mesher_median_ms"]
    return table


def compare(table: pd.DataFrame) -> tuple[pd.Series, pd.Series, float]:
    """The paper-faithful row, the fastest row that is no less accurate, and its speed-up.

    "No less accurate" = volume RMSE at most the paper-faithful path's; when no row qualifies, the most
    accurate row is taken, so the comparison never rewards speed bought with accuracy.
    """
    paper = table[(table.meshing == PAPER[0]) & (table.dtype == PAPER[1]) & (table.batch == PAPER[2])].iloc[0]
    ok = table[table["volume_rmse_ml"] <= paper["volume_rmse_ml"] + 1e-9]
    if ok.empty:
        ok = table[table["volume_rmse_ml"] == table["volume_rmse_ml"].min()]
    fastest = ok.loc[ok["wall_ms_per_tuber"].idxmin()]
    return paper, fastest, float(paper["wall_ms_per_tuber"] / fastest["wall_ms_per_tuber"])


def _positive_int(value: int | None, option: str) -> None:
    if value is not None and value < 1:
        raise CoreppError(f"{option} must be a positive integer, got {value}")


_COLUMNS = ["path", "meshing", "dtype", "batch", "preprocess_median_ms", "encoder_median_ms", "decoder_median_ms",
            "meshing_median_ms", "mesher_median_ms", "total_median_ms", "total_p90_ms", "wall_ms_per_tuber",
            "tubers_per_s", "queries_per_tuber", "decoder_gflops", "pct_of_peak", "n_failed", "volume_rmse_ml",
            "mesher_speedup", "speedup"]


def cli_main(argv: list[str]) -> int:
    """``corepp bench --data DIR [--frames N] [--threads N]``: one table, paper-faithful vs the fast paths."""
    from corepp.data import open_dataset

    p = argparse.ArgumentParser(prog="corepp bench", description=cli_main.__doc__)
    p.add_argument("--data", type=Path, required=True, help="a dataset (e.g. a synthetic test set)")
    p.add_argument("--split", default="test")
    p.add_argument("--frames", type=int, default=48, help="frames to time per path (>= 1)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (>= 1; default: torch's choice)")
    p.add_argument("--out", type=Path, default=None, help="also write the table as CSV here")
    a = p.parse_args(argv)
    # Options first: a bad value costs no computation and gives one line (corepp's CLI prints CoreppError).
    _positive_int(a.frames, "--frames")
    _positive_int(a.threads, "--threads")
    if a.threads:
        torch.set_num_threads(a.threads)
    tubers = open_dataset(a.data).tubers(split=a.split, require_ground_truth=True)
    frames_all = [f for t in tubers for f in t.frames]
    if not frames_all:
        raise CoreppError(f"no frames with ground truth in split {a.split!r}", path=a.data)
    idx = np.unique(np.linspace(0, len(frames_all) - 1, min(a.frames, len(frames_all))).astype(int))
    frames = [frames_all[i] for i in idx]
    truth = {t.tuber_id: t.volume_ml for t in tubers}
    peaks = {dt: gemm_peak_gflops(dt) for dt in ("float32", "bfloat16")}
    table = run_bench(frames, truth, peaks=peaks)
    paper, fastest, ratio = compare(table)
    cols = [c for c in _COLUMNS if c in table.columns]
    with pd.option_context("display.width", 320, "display.max_columns", 40, "display.float_format", "{:.1f}".format):
        print(table[cols].to_string(index=False))
    threads = torch.get_num_threads()
    print(f"\nGEMM peak (8192x512x512 matmul, {threads} threads): float32 {peaks['float32']:.0f} GFLOPS, "
          f"bfloat16 {peaks['bfloat16']:.0f} GFLOPS; decoder {table['decoder_mflop_per_query'].iloc[0]:.2f} MFLOP per query")
    print(f"paper-faithful (CoRe++, hull, float32, batch 1): {paper['wall_ms_per_tuber']:.1f} ms/tuber "
          f"(mesher {paper['mesher_median_ms']:.1f} ms), RMSE {paper['volume_rmse_ml']:.1f} ml")
    star = table[(table.meshing == "star") & (table.batch == 1) & (table.dtype == "float32")]
    if len(star):
        s = star.iloc[0]
        print(f"exact fast mesher (star, float32, batch 1): mesher {s['mesher_median_ms']:.1f} ms "
              f"({s['mesher_speedup']:.1f}x faster), frame -> volume {s['wall_ms_per_tuber']:.1f} ms/tuber "
              f"({s['speedup']:.2f}x), {s['queries_per_tuber']:.0f} queries, RMSE {s['volume_rmse_ml']:.1f} ml")
    print(f"fastest no less accurate ({fastest['meshing']}, {fastest['dtype']}, batch {fastest['batch']}): "
          f"{fastest['wall_ms_per_tuber']:.1f} ms/tuber, RMSE {fastest['volume_rmse_ml']:.1f} ml")
    print(f"speed-up: {ratio:.2f}x on {threads} threads, {len(frames)} frames")
    native = "native" if native_bf16("cpu") else "emulated (slower than float32 here; dtype=auto picks float32)"
    print(f"bf16 on this CPU: {native}")
    if a.out:
        table.to_csv(a.out, index=False)
    return 0
