"""Where a batch job runs: in this process (``local``) or on a Ray cluster (``ray``), with the same results.

A job is a list of *units* (picklable; e.g. one batch of frames) and a :class:`Pipeline` with two halves:

- ``prepare(unit)``: the CPU half (read and decode images, preprocess). It loads no model, so the Ray engine
  runs it as plain tasks on any CPU worker.
- ``load()``: the model half, called once per model worker (one model load); it returns the function that
  turns a prepared unit into its result. The Ray engine keeps these in an actor pool.

Both engines feed every unit through exactly the same two calls, so a unit's numbers do not depend on the
engine; only the time does. Results come back as ``(unit index, result)`` in completion order.

:mod:`corepp.engine.ray_engine` imports Ray (an optional extra, ``pip install 'corepp[ray]'``) only when used.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Sequence
from typing import Any, Protocol

from corepp.engine import ray_engine
from corepp.engine.local import run_local
from corepp.errors import CoreppError

ENGINES: tuple[str, ...] = ("local", "ray")


class Pipeline(Protocol):
    """The two halves of a job (see the module docstring); must be picklable (workers receive a copy).

    Attributes:
        threads: torch threads of each model worker (results are bitwise the same across engines only at the
            same thread count: matrix products split their sums by thread).
    """

    @property
    def threads(self) -> int: ...  # read-only here: a plain attribute or a property both satisfy it

    def prepare(self, unit: Any) -> Any: ...

    def load(self) -> Callable[[Any], Any]: ...


def check_engine(engine: str) -> None:
    """Raise one clear line for an unknown engine, or for ``ray`` when Ray is not installed."""
    if engine not in ENGINES:
        raise CoreppError(f"--engine {engine!r}: choose one of {', '.join(ENGINES)}")
    if engine == "ray":
        ray_engine.require_ray()


def run(
    engine: str,
    units: Sequence[Any],
    pipeline: Pipeline,
    *,
    workers: int = 1,
    address: str | None = None,
) -> Iterator[tuple[int, Any]]:
    """Run ``pipeline`` on every unit with ``engine``; yields ``(index into units, result)`` as they finish.

    Args:
        engine: ``local`` (this process; ``workers > 1``: that many spawned processes) or ``ray``.
        workers: Model workers (local processes or Ray actors), each with ``pipeline.threads`` threads.
        address: Ray only: the address of an existing cluster (``ray://host:10001`` or ``host:6379``);
            None starts a local one (or uses the one this process already initialised).
    """
    check_engine(engine)
    if engine == "local":
        return run_local(units, pipeline, workers=workers)
    return ray_engine.run_ray(units, pipeline, workers=workers, address=address)


__all__ = ["ENGINES", "Pipeline", "check_engine", "run", "run_local"]
