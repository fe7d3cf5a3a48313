"""The Tubers tab's trait filter: narrow the list to a range of one mesh trait (axes, aspect ratio, sphericity,
convexity) where the data has ``mesh_traits.csv`` (the real 3DPotatoTwin tables; the synthetic sets have none).

The tubers without the chosen trait are counted under the slider, not dropped silently.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable, Sequence
from typing import Protocol

import viser

from corepp.records import TRAIT_COLUMNS, Tuber

NO_TRAIT = "none"
TRAIT_TITLES = {"major_axis_cm": "major axis (cm)", "middle_axis_cm": "middle axis (cm)",
                "minor_axis_cm": "minor axis (cm)", "aspect_ratio": "aspect ratio", "sphericity": "sphericity",
                "convexity": "convexity"}
TRAIT_STEPS = 100  # the trait range slider's steps from the smallest to the largest value


class TraitState(Protocol):
    """What the trait filter reads from the shared state: the tubers (their mesh traits)."""

    @property
    def tubers(self) -> Sequence[Tuber]: ...


class TraitFilter:
    """A dropdown of the traits some tuber has, a range slider over the chosen one's values and a line counting
    what it lists (hidden without traits: ``enabled`` False, as for a prediction, whose traits are ground truth).

    Args:
        gui: Where the three handles go (in this order).
        state: The tubers.
        lock: The tab's lock (held while the slider is reset to the chosen trait's values).
        on_change: Called when the filter changed (the tab re-filters its list).
        enabled: Whether to offer the filter at all.
    """

    def __init__(self, gui: viser.GuiApi, state: TraitState, lock: threading.RLock, *,
                 on_change: Callable[[], None], enabled: bool) -> None:
        self.state, self._lock, self.on_change = state, lock, on_change
        traits = known_traits(state) if enabled else ()
        self.dropdown = gui.add_dropdown("Trait", (NO_TRAIT, *(TRAIT_TITLES[c] for c in traits)),
                                         initial_value=NO_TRAIT, visible=bool(traits))
        self.range = gui.add_multi_slider("Trait range", min=0.0, max=1.0, step=0.01, initial_value=(0.0, 1.0),
                                          visible=False)
        self.md = gui.add_markdown("", visible=False)
        self._suspend = False
        self.dropdown.on_update(lambda _: self._on_trait())
        self.range.on_update(lambda _: None if self._suspend else self.on_change())

    def column(self) -> str | None:
        """The trait the list is narrowed by (a :data:`~corepp.records.TRAIT_COLUMNS` name), or None."""
        return next((c for c, title in TRAIT_TITLES.items() if title == self.dropdown.value), None)

    def bounds(self) -> tuple[str, float, float] | None:
        """``(column, low, high)`` of the range chosen, or None without a trait."""
        column = self.column()
        lo, hi = (float(v) for v in self.range.value)
        return None if column is None else (column, lo, hi)

    def describe(self, bounds: tuple[str, float, float] | None, n_listed: int) -> None:
        """Say under the slider how many tubers the range ``bounds`` (:meth:`bounds`) lists, and how many lack
        the trait."""
        if bounds is None:
            return
        column, lo, hi = bounds
        missing = len(self.state.tubers) - len(trait_values(self.state, column))
        self.md.content = (f"{n_listed} tuber(s) listed with {TRAIT_TITLES[column]} "
                           f"{lo:g}-{hi:g}" + (f"; {missing} without it hidden" if missing else ""))

    def _on_trait(self) -> None:
        """Show the range slider over the chosen trait's values (all of them at first) and re-filter."""
        column = self.column()
        with self._lock:
            self._suspend = True
            try:
                if column is not None:
                    values = trait_values(self.state, column).values()
                    lo, hi, step = _slider_range(min(values), max(values))
                    self.range.min, self.range.max, self.range.step = lo, hi, step
                    self.range.precision = max(0, -math.floor(math.log10(step)))
                    self.range.value = (lo, hi)  # type: ignore[misc]
                self.range.visible = self.md.visible = column is not None
            finally:
                self._suspend = False
        self.on_change()


def trait_values(state: TraitState, column: str) -> dict[str, float]:
    """Tuber id -> its mesh trait ``column`` (``mesh_traits.csv``), for the tubers that have one."""
    out = {}
    for t in state.tubers:
        value = t.traits.columns()[column] if t.traits is not None else math.nan
        if math.isfinite(value):
            out[t.tuber_id] = value
    return out


def known_traits(state: TraitState) -> tuple[str, ...]:
    """The trait columns at least one tuber has (none on the synthetic sets: they write no ``mesh_traits.csv``)."""
    return tuple(c for c in TRAIT_COLUMNS if trait_values(state, c))


def _slider_range(lo: float, hi: float) -> tuple[float, float, float]:
    """Ends and step of a range slider that holds ``lo``..``hi`` in about :data:`TRAIT_STEPS` round steps."""
    span = hi - lo if hi > lo else max(abs(hi), 1.0)
    step = 10.0 ** math.floor(math.log10(span / TRAIT_STEPS))
    return math.floor(lo / step) * step, math.ceil(hi / step) * step, step
