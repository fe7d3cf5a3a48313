"""Streams of frames in batches, with the next batch decoded while the current one is computed.

Why: on a CPU the fast path (``star`` mesher or volume head) spends about as long decoding a frame's PNGs
(≈36 ms of one core for 1280x720 RGBA + 16-bit depth) as running the encoder on it. Decoding frees the GIL
(OpenCV), so reading batch k+1 in threads while batch k is encoded and meshed overlaps the two; without it
the reads are a serial floor under every frame's time. ``corepp evaluate``, ``corepp bench``'s batched rows
and ``corepp predict`` read their frames through :func:`prefetch_batches`.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import TypeVar

from corepp.errors import CoreppError

__all__ = ["LOAD_THREADS", "prefetch_batches"]

# Threads that read the frames of a batch (PNG decoding, 25-45 ms of CPU per 1280x720 RGBA + 16-bit depth
# frame, releases the GIL in OpenCV): the completer's own batch reads and every prefetching stream.
LOAD_THREADS = max(1, min(4, os.cpu_count() or 1))

T = TypeVar("T")
U = TypeVar("U")


def prefetch_batches(items: Sequence[T], load: Callable[[T], U], *, batch: int, threads: int = 2,
                     ahead: int = 1) -> Iterator[tuple[list[T], list[U]]]:
    """Yield ``(items[i:i+batch], [load(x) for x in them])`` in order, loading up to ``ahead`` batches ahead.

    ``load`` runs in ``threads`` threads and must not raise for a bad item (return the error in its result,
    e.g. :func:`corepp.complete.load_frame`); an exception it raises anyway is re-raised here, in order.
    Stopping the iteration early (break, error) cancels the loads not yet started.
    """
    if batch < 1 or threads < 1 or ahead < 0:
        raise CoreppError(
            f"prefetch_batches needs batch >= 1, threads >= 1, ahead >= 0 (got {batch}, {threads}, {ahead})"
        )
    chunks = [list(items[i : i + batch]) for i in range(0, len(items), batch)]
    if not chunks:
        return
    with ThreadPoolExecutor(max_workers=threads, thread_name_prefix="corepp-load") as pool:
        pending: list[list[Future[U]]] = []
        try:
            for k in range(min(ahead + 1, len(chunks))):
                pending.append([pool.submit(load, x) for x in chunks[k]])
            for k, chunk in enumerate(chunks):
                loaded = [f.result() for f in pending.pop(0)]
                yield chunk, loaded  # batches k+1 .. k+ahead decode while the caller computes on this one
                nxt = k + ahead + 1
                if nxt < len(chunks):
                    pending.append([pool.submit(load, x) for x in chunks[nxt]])
        finally:
            for futures in pending:
                for f in futures:
                    f.cancel()
