"""The Ray engine: Ray Data streams the units through CPU tasks (``prepare``) into an actor pool (the models).

The dataset is built lazily from the unit list (``ray.data.from_items``: a unit is a small picklable record,
e.g. one batch of frame paths; no pixel is read on the driver). ``map`` runs ``prepare`` as Ray tasks on any
CPU worker: image decoding and preprocessing. ``map_batches`` with a callable class and
``compute=ActorPoolStrategy(size=workers)`` (Ray 2.61's form of ``concurrency``) keeps one model load per
actor; each actor call gets one row, i.e. one prepared unit. A row is a whole unit, not a frame, on purpose:
the encoder and the batched mesher see exactly the batches the local engine sees, so the numbers are the
same (a float32 matrix product's last bits depend on the batch it is part of).

Payloads travel as pickled bytes, so any picklable unit and result works on every Ray version's block format.
Ray is imported only here (``pip install 'corepp[ray]'``).
"""

from __future__ import annotations

import logging
import math
import os
import pickle
import warnings
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch

from corepp.errors import CoreppError

INSTALL_HINT = "pip install 'corepp[ray]'"
# What a preparing task holds at most: a batch of 16 decoded 1280x720 RGBA + depth frames (5.5 MB each) and
# their preprocessed tensors for a few methods (1.5 MB each), with room to spare.
PREPARE_MEMORY_BYTES = 512 * 2**20


def require_ray():
    """The ``ray`` module, or one clear line saying how to install it."""
    try:
        import ray
        import ray.data  # noqa: F401  (the Data library ships in the ray[data] extra)
    except ImportError as err:
        raise CoreppError(f"--engine ray needs Ray with Ray Data, which is not installed ({err}): "
                          f"{INSTALL_HINT}") from None
    return ray


def _prepare_row(row: dict, *, pipeline: Any) -> dict:
    """The CPU stage (a plain Ray task, no model): unpickle a unit, ``pipeline.prepare`` it, pickle the result."""
    unit = pickle.loads(row["unit"])
    return {"index": row["index"], "prepared": pickle.dumps(pipeline.prepare(unit), protocol=5)}


class _ModelActor:
    """One model worker of the actor pool: ``pipeline.load()`` once, then one prepared unit per row."""

    def __init__(self, pipeline: Any) -> None:
        torch.set_num_threads(pipeline.threads)
        self.work: Callable[[Any], Any] = pipeline.load()

    def __call__(self, batch: dict) -> dict:
        out = [pickle.dumps(self.work(pickle.loads(p)), protocol=5) for p in batch["prepared"]]
        return {"index": list(batch["index"]), "result": out}


def start_local_cluster(num_cpus: int) -> None:
    """Start a local Ray cluster of ``num_cpus`` logical CPUs in this process (no dashboard, quiet)."""
    ray = require_ray()
    if not ray.is_initialized():
        ray.init(num_cpus=num_cpus, include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING)


def _connect(ray, address: str | None, need_cpus: float) -> None:
    logging.getLogger("ray.data").setLevel(logging.ERROR)  # its notes (plans, disabled bars) are not ours
    # A job of fewer units than actors is fine (the others idle); Ray's advice to repartition is not for it.
    warnings.filterwarnings("ignore", message="The minimum number of concurrent actors")
    if not ray.is_initialized():
        if address is not None:
            ray.init(address=address, log_to_driver=False, logging_level=logging.WARNING)
        else:
            # A local cluster sized for the job: the model actors plus one preprocessing task at a time.
            start_local_cluster(max(math.ceil(need_cpus), os.cpu_count() or 1))
    have = float(ray.cluster_resources().get("CPU", 0.0))
    if have < need_cpus:
        raise CoreppError(f"the Ray cluster has {have:g} CPUs; {need_cpus:g} are needed (the model workers' "
                          "--workers x --threads, plus one for preprocessing): lower --workers or --threads")


def run_ray(units: Sequence[Any], pipeline: Any, *, workers: int = 1, address: str | None = None,
            prepare_cpus: float = 1.0, prepare_memory_bytes: int = PREPARE_MEMORY_BYTES) -> Iterator[tuple[int, Any]]:
    """Yield ``(index, result)`` of every unit, in completion order (see the module docstring).

    Args:
        workers: Actors in the pool, each reserving ``pipeline.threads`` CPUs (one model load each).
        address: An existing cluster; None = the one this process initialised, else a new local one.
        prepare_cpus: CPUs reserved by each preprocessing task.
        prepare_memory_bytes: Memory reserved by each preprocessing task.
    """
    ray = require_ray()
    if not units:
        return
    _connect(ray, address, workers * pipeline.threads + prepare_cpus)
    ctx = ray.data.DataContext.get_current()
    ctx.enable_progress_bars = False  # the caller shows one bar in frames
    rows = [{"index": i, "unit": pickle.dumps(u, protocol=5)} for i, u in enumerate(units)]
    ds = ray.data.from_items(rows, override_num_blocks=len(rows))
    # The memory a preparing task reserves also makes the two stages' resource requests differ, which keeps
    # Ray from fusing the CPU stage into the actors (it fuses a task map into a following actor map with equal
    # requests, and the actors would then decode and preprocess too).
    ds = ds.map(_prepare_row, fn_kwargs={"pipeline": pipeline}, num_cpus=prepare_cpus, memory=prepare_memory_bytes)
    ds = ds.map_batches(_ModelActor, fn_constructor_args=(pipeline,), batch_size=1, num_cpus=pipeline.threads,
                        compute=ray.data.ActorPoolStrategy(size=workers))
    for row in ds.iter_rows():
        yield int(row["index"]), pickle.loads(row["result"])
