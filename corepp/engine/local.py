"""The local engine: every unit through ``prepare`` then the model worker, in this process (the next unit
prepared in a thread meanwhile, :func:`corepp.stream.prefetch_batches`) or in a process pool."""

from __future__ import annotations

import multiprocessing as mp
import signal
from collections.abc import Callable, Iterator, Sequence
from typing import Any

import torch

from corepp.stream import LOAD_THREADS, prefetch_batches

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
        # The next units are read and preprocessed in threads while this one runs (PNG decoding frees the GIL):
        # one reading thread alone (~40-50 ms of CPU per frame) is slower than the models with the volume head.
        for chunk, prepared in prefetch_batches(list(enumerate(units)), lambda item: pipeline.prepare(item[1]),
                                                batch=1, threads=LOAD_THREADS, ahead=LOAD_THREADS):
            yield chunk[0][0], worker(prepared[0])
    finally:
        torch.set_num_threads(before)
