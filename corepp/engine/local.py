"""The local engine: every unit through ``prepare`` then the model worker, in this process or a process pool."""

from __future__ import annotations

import signal
from typing import Any, Callable, Iterator, Sequence

import torch

_WORKER: Callable[[Any], Any] | None = None
_PIPELINE: Any = None


def _init_process(pipeline: Any) -> None:
    global _WORKER, _PIPELINE
    # Ctrl-C reaches the whole process group: the parent stops the pool; workers must not print tracebacks.
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    torch.set_num_threads(pipeline.threads)
    _PIPELINE = pipeline
    _WORKER = pipeline.load()


def _run_unit(item: tuple[int, Any]) -> tuple[int, Any]:
    assert _WORKER is not None
    index, unit = item
    return index, _WORKER(_PIPELINE.prepare(unit))


def run_local(units: Sequence[Any], pipeline: Any, *, workers: int = 1) -> Iterator[tuple[int, Any]]:
    """Yield ``(index, result)`` of every unit; ``workers > 1`` runs that many spawned processes (one model
    load each), in order. In this process, torch runs with ``pipeline.threads`` threads (restored after)."""
    if workers > 1 and len(units) > 1:
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        with ctx.Pool(min(workers, len(units)), initializer=_init_process, initargs=(pipeline,)) as pool:
            yield from pool.imap(_run_unit, list(enumerate(units)), chunksize=1)
        return
    if not units:
        return
    before = torch.get_num_threads()
    torch.set_num_threads(pipeline.threads)
    try:
        worker = pipeline.load()
        for index, unit in enumerate(units):
            yield index, worker(pipeline.prepare(unit))
    finally:
        torch.set_num_threads(before)
