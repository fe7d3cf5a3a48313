"""What the shared state tells the browser sessions: events on a small bus, and the background job's progress.

Events are plain strings: ``"dataset"`` (the data is open), ``"table"`` (the results table changed),
``"progress"`` (the status line changed). A listener that raises is reported on the console and the others
still run: one broken browser tab must not stop the rest.
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

Event = Literal["dataset", "table", "progress"]


@dataclass(frozen=True)
class Progress:
    """What the background job is doing: ``percent`` 0-100, a status line, and whether it has stopped."""

    percent: float = 0.0
    text: str = "starting"
    done: bool = False


class EventBus:
    """Listeners called with each :data:`Event`, in the thread that emits it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._listeners: list[Callable[[str], None]] = []

    def subscribe(self, fn: Callable[[str], None]) -> None:
        with self._lock:
            self._listeners.append(fn)

    def unsubscribe(self, fn: Callable[[str], None]) -> None:
        with self._lock:
            if fn in self._listeners:
                self._listeners.remove(fn)

    def emit(self, event: Event) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for fn in listeners:
            try:
                fn(event)
            except Exception:  # noqa: BLE001 - one broken client must not stop the others
                traceback.print_exc()
