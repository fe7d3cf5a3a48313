"""The Tubers tab's readout: the selected frame's numbers per method, from the results table when it has the row,
else computed now (filled in method by method as each completion comes)."""

from __future__ import annotations

import math
from typing import Any, Protocol

import pandas as pd
import viser

from corepp.records import Frame, Tuber
from corepp_viewer import charts
from corepp_viewer.frames import FrameResult
from corepp_viewer.reference import Reference
from corepp_viewer.results import METHOD_TITLES, ResultsTable

PLACEMENTS = {"pose": "by the recording's true pose", "icp": "registered to the CoRe++ completion (ICP)",
              "centroid": "by centroid only"}


class ReadoutState(Protocol):
    """What the readout reads from the shared state: ground truth or prediction, the results table and a
    published reference beside it, the methods shown, and the tubers (true volumes, per-tuber predictions)."""

    @property
    def ground_truth(self) -> bool: ...

    @property
    def predict(self) -> bool: ...

    @property
    def results(self) -> ResultsTable | None: ...

    @property
    def reference(self) -> Reference | None: ...

    def tuber(self, tuber_id: str) -> Tuber: ...

    def tuber_summary(self) -> pd.DataFrame: ...

    def shown_methods(self) -> tuple[str, ...]: ...


class FrameReadout:
    """Args: ``state`` and ``metrics`` (the markdown it writes)."""

    def __init__(self, state: ReadoutState, metrics: viser.GuiMarkdownHandle) -> None:
        self.state, self.metrics = state, metrics
        self._live_methods: set[str] = set()  # methods whose readout was computed now (no table row then)

    def show(self, frame: Frame, results: dict[str, FrameResult], placement: str) -> None:
        """The frame's numbers per method: from the results table when it has the row, else computed now
        (``results``; a method not in it yet reads "computing…", so the readout can be drawn after each one).

        A ``corepp predict`` output shows only the methods it predicted (nothing else is computed for it).
        """
        st = self.state
        tuber = st.tuber(frame.tuber_id)
        true = tuber.volume_ml if st.ground_truth else None
        rows: dict[str, dict[str, Any]] = {}
        self._live_methods = set()
        for m in st.shown_methods():
            row = st.results.row(frame.name, m) if st.results is not None else None
            if row is not None:
                rows[m] = {**row, "source": "results table"}
                continue
            r = results.get(m)
            if r is None:  # still being completed: the readout fills in method by method
                rows[m] = {"status": "computing…", "source": "computing now"}
                continue
            self._live_methods.add(m)
            err = (r.volume_ml - true) if (r.volume_ml is not None and true is not None) else math.nan
            rows[m] = {"status": r.status, "reason": r.reason, "volume_ml": r.volume_ml, "error_ml": err,
                       **r.metrics, **{f"{k}_ms": v for k, v in r.timings_ms.items()}, "source": "computed now"}
        reference = st.reference.frames.get(frame.name) if st.reference is not None else None
        if reference is not None and st.reference is not None:
            rows[st.reference.name] = reference  # the published volume beside ours (corepp compare)
        head = f"**{frame.name}**, true volume {true:.1f} ml\n\n" if true else f"**{frame.name}**\n\n"
        if st.predict:
            per_tuber = st.tuber_summary().set_index("tuber_id").loc[frame.tuber_id, "predicted_volume_ml"]
            if math.isfinite(per_tuber):
                head += (f"Tuber {frame.tuber_id}: **{per_tuber:.1f} ml predicted** (per tuber: the median over its "
                         "frames, as in the list); below, this frame's own prediction.\n\n")
        self.metrics.content = (head + charts.metrics_markdown(rows, true, ground_truth=st.ground_truth) +
                                f"\n\nPartial cloud placed {PLACEMENTS.get(placement, placement)}.")

    def show_computing(self, frame: Frame) -> bool:
        """Say that ``frame``'s numbers are being computed when the results table lacks a row of a shown method
        (completing a frame takes seconds here; the readout then fills in). Returns whether it said so."""
        table = self.state.results
        missing = [m for m in self.state.shown_methods() if table is None or table.row(frame.name, m) is None]
        if not missing:
            return False
        names = ", ".join(METHOD_TITLES.get(m, m) for m in missing)
        self.metrics.content = (f"**{frame.name}**\n\n*computing {names} for this frame now (no results row "
                                "yet)…*")
        return True

    def stale(self, frame_name: str) -> bool:
        """Whether the results table now has a row of ``frame_name`` (the frame selected) that the readout
        computed itself (then it is drawn again)."""
        table = self.state.results
        return table is not None and any(table.row(frame_name, m) is not None for m in self._live_methods)
