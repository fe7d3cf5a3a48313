"""What changes in the viewer, told on a small bus: the state's events for the browser sessions, and the
background evaluation's reports for the state.

Two buses, one class: :class:`~corepp_viewer.state.SharedState` tells the sessions what changed with plain
:data:`Event` strings — ``"dataset"`` (the data is open), ``"table"`` (the results table changed),
``"progress"`` (the status line changed) — and the :class:`~corepp_viewer.evaluation.EvaluationJob` tells the
state what it found with :data:`JobReport` messages (the job never touches the state: it reports, the state
applies). A listener that raises is reported on the console and the others still run: one broken browser tab
must not stop the rest.
"""

from __future__ import annotations

import threading
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from typing import Generic, Literal, TypeVar

from corepp_viewer.results import ResultsTable

Event = Literal["dataset", "table", "progress"]


@dataclass(frozen=True)
class Progress:
    """What the background job is doing: ``percent`` 0-100, a status line, and whether it has stopped."""

    percent: float = 0.0
    text: str = "starting"
    done: bool = False


@dataclass(frozen=True)
class NewRows:
    """The evaluation's rows grew: ``table`` is the new snapshot (replaced, never mutated)."""

    table: ResultsTable


@dataclass(frozen=True)
class Stopped:
    """The background work ended early: ``text`` says why, in words (the rows so far stay shown)."""

    text: str


@dataclass(frozen=True)
class Problem:
    """Something the page should say while the work goes on (e.g. the rows file cannot be read just now)."""

    text: str


JobReport = Progress | NewRows | Stopped | Problem
"""What the background evaluation reports (see :class:`~corepp_viewer.evaluation.EvaluationJob`)."""

T = TypeVar("T")


class EventBus(Generic[T]):
    """Listeners called with each message of type ``T``, in the thread that emits it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._listeners: list[Callable[[T], None]] = []

    def subscribe(self, fn: Callable[[T], None]) -> None:
        with self._lock:
            self._listeners.append(fn)

    def unsubscribe(self, fn: Callable[[T], None]) -> None:
        with self._lock:
            if fn in self._listeners:
                self._listeners.remove(fn)

    def emit(self, event: T) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for fn in listeners:
            try:
                fn(event)
            except Exception:  # noqa: BLE001 - one broken client must not stop the others
                traceback.print_exc()
