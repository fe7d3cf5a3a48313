"""Frames streamed in batches: order, errors, and the next batch decoded while the caller computes."""

from __future__ import annotations

import threading
import time

import pytest

from corepp.errors import CoreppError
from corepp.stream import prefetch_batches


def test_batches_keep_order_and_cover_every_item() -> None:
    items = list(range(23))
    out = list(prefetch_batches(items, lambda x: x * 10, batch=5, threads=3))
    assert [chunk for chunk, _ in out] == [items[i : i + 5] for i in range(0, 23, 5)]
    assert [v for _, loaded in out for v in loaded] == [x * 10 for x in items]
    assert list(prefetch_batches([], lambda x: x, batch=4)) == []


def test_next_batch_loads_while_the_caller_computes() -> None:
    started: dict[int, float] = {}
    lock = threading.Lock()

    def load(x: int) -> int:
        with lock:
            started[x] = time.perf_counter()
        return x

    yielded_at = []
    for chunk, _ in prefetch_batches(list(range(6)), load, batch=2, threads=2):
        yielded_at.append(time.perf_counter())
        time.sleep(0.2)  # "compute" on this batch
        if chunk[0] == 0:
            # batch 1 (items 2, 3) loaded during the compute on batch 0, not after it; batch 2 waits
            with lock:
                assert {2, 3} <= set(started) and 4 not in started
    assert len(yielded_at) == 3


def test_a_load_that_raises_is_reraised_in_order() -> None:
    def load(x: int) -> int:
        if x == 3:
            raise ValueError("bad item 3")
        return x

    seen = []
    with pytest.raises(ValueError, match="bad item 3"):
        for _, loaded in prefetch_batches(list(range(8)), load, batch=2, threads=2):
            seen.append(loaded)
    assert seen == [[0, 1]]  # the batches before the bad one were delivered


@pytest.mark.parametrize("kwargs", [{"batch": 0}, {"batch": 2, "threads": 0}, {"batch": 2, "ahead": -1}])
def test_bad_options_are_one_clear_error(kwargs: dict) -> None:
    with pytest.raises(CoreppError, match="prefetch_batches needs"):
        list(prefetch_batches([1, 2], lambda x: x, **kwargs))
