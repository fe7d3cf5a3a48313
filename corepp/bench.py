"""``corepp bench``: where the time goes, for every meshing mode, precision and batch size.

For each configuration (mesher x {float32, bfloat16} x batch {1, 16}) the same frames are completed with
CoRe++ and the per-stage wall times are collected per tuber (a batch's encoder time is shared by its frames).
The table reports median and 90th-percentile per-stage times, frames per second, decoder queries per tuber
and the volume RMSE on those frames, and the paper-faithful path (CoRe++, ``hull``, float32, batch 1) is set
beside the fastest one with their speed ratio. It measures; it asserts nothing.
"""

from __future__ import annotations

import argparse
import itertools
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
from tqdm import tqdm

from corepp.accel import native_bf16
from corepp.complete import STAGES, Completer, CompleterConfig
from corepp.records import Frame

PAPER = ("hull", "float32", 1)

# Named meshers: the paper's hull and CoRe's marching cubes on the 20^3 grid, and our adaptive mesher at two
# effective resolutions (16 -> 64, the library default, and the coarser 8 -> 32 the viewer uses interactively).
MESHERS: dict[str, tuple[str, tuple[int, int] | None]] = {
    "hull": ("hull", None),
    "mcubes": ("mcubes", None),
    "adaptive": ("adaptive", None),
    "adaptive-32": ("adaptive", (8, 32)),
}


@dataclass
class BenchRow:
    meshing: str
    dtype: str
    batch: int
    stats: dict


def bench_config(frames: list[Frame], truth: dict[str, float], *, meshing: str, dtype: str, batch: int,
                 warmup: int = 2, paths: dict | None = None) -> dict:
    """Per-tuber timings and accuracy of one configuration on ``frames``."""
    mode, resolution = MESHERS[meshing]
    config = CompleterConfig(method="corepp", meshing=mode, dtype=dtype, mesh_resolution=resolution)  # type: ignore[arg-type]
    completer = Completer(config, **(paths or {}))
    completer.complete_batch(frames[:warmup])  # warm caches and kernels, untimed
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
    out["total_p90_ms"] = float(df["total"].quantile(0.9))
    out["tubers_per_s"] = len(frames) / wall if wall else float("nan")
    out["wall_ms_per_tuber"] = 1000 * wall / len(frames)
    out["queries_per_tuber"] = float(df["queries"].median())
    out["n_failed"] = int((~df["ok"]).sum())
    out["volume_rmse_ml"] = float(np.sqrt(np.nanmean(df["error"] ** 2)))
    return out


def run_bench(frames: list[Frame], truth: dict[str, float], *, meshings=tuple(MESHERS),
              dtypes=("float32", "bfloat16"), batches=(1, 16), paths: dict | None = None) -> pd.DataFrame:
    """All configurations as one table (one row each)."""
    rows = []
    configs = list(itertools.product(meshings, dtypes, batches))
    for meshing, dtype, batch in tqdm(configs, desc="bench", unit="config"):
        stats = bench_config(frames, truth, meshing=meshing, dtype=dtype, batch=batch, paths=paths)
        rows.append({"meshing": meshing, "dtype": dtype, "batch": batch, **stats})
    return pd.DataFrame(rows)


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


def cli_main(argv: list[str]) -> int:
    """``corepp bench [--data DIR] [--frames N]``: per-stage timings; paper-faithful vs fastest path."""
    import torch

    from corepp.data import open_dataset

    p = argparse.ArgumentParser(prog="corepp bench", description=cli_main.__doc__)
    p.add_argument("--data", type=Path, required=True, help="a dataset (e.g. a synthetic test set)")
    p.add_argument("--split", default="test")
    p.add_argument("--frames", type=int, default=48, help="frames to time per configuration")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", type=Path, default=None, help="also write the table as CSV here")
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    tubers = open_dataset(a.data).tubers(split=a.split, require_ground_truth=True)
    frames_all = [f for t in tubers for f in t.frames]
    idx = np.unique(np.linspace(0, len(frames_all) - 1, min(a.frames, len(frames_all))).astype(int))
    frames = [frames_all[i] for i in idx]
    truth = {t.tuber_id: t.volume_ml for t in tubers}
    table = run_bench(frames, truth)
    paper, fastest, ratio = compare(table)
    with pd.option_context("display.width", 250, "display.max_columns", 30, "display.float_format", "{:.1f}".format):
        print(table.to_string(index=False))
    print(f"\npaper-faithful (CoRe++, hull, float32, batch 1): {paper['wall_ms_per_tuber']:.1f} ms/tuber, "
          f"RMSE {paper['volume_rmse_ml']:.1f} ml")
    print(f"fastest no less accurate ({fastest['meshing']}, {fastest['dtype']}, batch {fastest['batch']}): "
          f"{fastest['wall_ms_per_tuber']:.1f} ms/tuber, RMSE {fastest['volume_rmse_ml']:.1f} ml")
    print(f"speed-up: {ratio:.2f}x on {torch.get_num_threads()} threads, {len(frames)} frames")
    native = "native" if native_bf16("cpu") else "emulated (slower than float32 here; dtype=auto picks float32)"
    print(f"bf16 on this CPU: {native}")
    if a.out:
        table.to_csv(a.out, index=False)
    return 0
