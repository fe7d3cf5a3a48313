"""Two small concurrency helpers the viewer is built on: a compute-once LRU cache and a latest-value worker.

Both exist because viser runs GUI callbacks concurrently in a thread pool: a cache shared by every browser
must compute each key once even when two clients ask at the same time, and a slider that sends many values
while it is dragged must not build a backlog (the last value dragged to is the one shown).
"""

from __future__ import annotations

import threading
import time
import traceback
from collections import OrderedDict
from collections.abc import Callable, Hashable
from typing import Any, Generic, TypeVar

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")


class LruCache(Generic[K, V]):
    """A thread-safe LRU cache whose values are computed once per key (concurrent callers wait).

    Args:
        max_items: Entries kept; the least recently used is dropped beyond that.
    """

    def __init__(self, max_items: int) -> None:
        self.max_items = max_items
        self._items: OrderedDict[K, V] = OrderedDict()
        self._lock = threading.Lock()
        self._key_locks: dict[K, threading.Lock] = {}

    def get(self, key: K, compute: Callable[[], V]) -> V:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            key_lock = self._key_locks.setdefault(key, threading.Lock())
        with key_lock:
            with self._lock:
                if key in self._items:
                    return self._items[key]
            value = compute()
            with self._lock:
                self._items[key] = value
                while len(self._items) > self.max_items:
                    self._items.popitem(last=False)
                self._key_locks.pop(key, None)
            return value

    def peek(self, key: K) -> V | None:
        with self._lock:
            return self._items.get(key)

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


class LatestWorker:
    """Runs ``fn(value)`` on a background thread for the newest submitted value only (no backlog).

    Each submitted value replaces the pending one, so the worker always works on what the user asks for now,
    and finishes with the last value. An exception in ``fn`` is recorded in :attr:`errors` (tests assert it
    stays empty) and the worker goes on.
    """

    def __init__(self, fn: Callable[[Any], None], *, name: str = "latest-worker") -> None:
        self._fn = fn
        self._cond = threading.Condition()
        self._pending: list[Any] = []
        self._busy = False
        self._closed = False
        self.errors: list[str] = []
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, value: Any) -> None:
        with self._cond:
            self._pending = [value]
            self._cond.notify_all()

    def submit_if_idle(self, value: Any) -> bool:
        """Submit ``value`` only when nothing is pending (atomically): a follow-up job that must never replace a
        newer request. Returns whether it was submitted."""
        with self._cond:
            if self._pending or self._closed:
                return False
            self._pending = [value]
            self._cond.notify_all()
            return True

    def has_pending(self) -> bool:
        """Whether a newer value waits (a long job may give up for it)."""
        with self._cond:
            return bool(self._pending) or self._closed

    def busy(self) -> bool:
        """Whether a value waits or is being worked on (another worker may hold back for it)."""
        with self._cond:
            return bool(self._pending) or self._busy

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                value = self._pending.pop()
                self._busy = True
            try:
                self._fn(value)
            except Exception:  # noqa: BLE001 - a worker must survive one bad request
                self.errors.append(traceback.format_exc())
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def wait_idle(self, timeout_s: float = 60.0) -> bool:
        """Block until nothing is pending or running (True), or the timeout passed (False)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._pending or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, *, join_timeout_s: float = 0.0) -> None:
        """Stop after the current request (waiting up to ``join_timeout_s`` for it to finish)."""
        with self._cond:
            self._closed = True
            self._pending = []
            self._cond.notify_all()
        if join_timeout_s > 0 and self._thread is not threading.current_thread():
            self._thread.join(join_timeout_s)


class Throttle:
    """Calls ``fn`` soon after :meth:`poke`, at most once every ``interval_s()`` seconds, and always once after
    the last poke (a trailing call), so a page that redraws while rows arrive ends on the newest data.

    ``interval_s`` is a callable so that tests can shorten the interval of a running viewer.
    """

    def __init__(self, fn: Callable[[], None], interval_s: Callable[[], float]) -> None:
        self._fn = fn
        self._interval_s = interval_s
        self._lock = threading.Lock()
        self._timer: threading.Timer | None = None
        self._last = 0.0
        self._closed = False

    def poke(self) -> None:
        with self._lock:
            if self._closed or self._timer is not None:
                return  # the pending call will see the newest data
            delay = max(0.0, self._last + self._interval_s() - time.monotonic())
            self._timer = threading.Timer(delay, self._run)
            self._timer.daemon = True
            self._timer.start()

    def _run(self) -> None:
        with self._lock:
            self._timer = None
            self._last = time.monotonic()
            if self._closed:
                return
        try:
            self._fn()
        except Exception:  # noqa: BLE001 - a client that went away; the console gets the details
            traceback.print_exc()

    def close(self) -> None:
        with self._lock:
            self._closed = True
            timer, self._timer = self._timer, None
        if timer is not None:
            timer.cancel()
