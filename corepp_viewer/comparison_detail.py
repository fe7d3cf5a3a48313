"""One page's Comparison drawing: the completions' star meshes at once, their detailed meshes swapped in.

The star meshes come with the completion (the readout never waits for more); a worker of its own then makes
the detailed mesh of each refined completion (:meth:`corepp_viewer.frames.FrameCache.detailed_result`, CoRe++
first) and redraws, unless another frame was selected meanwhile. Both the page's frame worker and this one
draw, so drawing is under one lock.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from corepp.records import Frame
from corepp_viewer.frames import FrameResult, refinable
from corepp_viewer.state import SharedState
from corepp_viewer.tabs.comparison import ComparisonTab
from corepp_viewer.workers import LatestWorker

REFINED_METHODS = ("corepp", "core")  # the completions drawn with a detailed mesh once it is made, in this order


class DetailedComparison:
    """Args: ``state``; ``selected``, the name of the frame the page shows now; ``name``, the worker's name.
    ``comparison`` (the page's Comparison tab) is set once the page's tabs are built."""

    def __init__(self, state: SharedState, selected: Callable[[], str], *, name: str) -> None:
        self.state, self.selected = state, selected
        self.comparison: ComparisonTab | None = None
        self._lock = threading.Lock()
        self.worker = LatestWorker(self._refine, name=name)

    def draw(self, frame: Frame, results: dict[str, FrameResult]) -> None:
        """Draw the comparison with ``results`` (the star meshes' results), each completion's detailed mesh in
        place of its star one where it is made already, and say which meshes are still being refined."""
        if self.comparison is None:
            return
        frames = self.state.frames
        with self._lock:  # looked up under the lock: a detailed mesh made meanwhile is drawn after this
            shown = {m: frames.peek_detailed(frame, m) or r for m, r in results.items()}
            refining = [m for m in REFINED_METHODS
                        if m in results and refinable(results[m]) and frames.peek_detailed(frame, m) is None]
            self.comparison.draw(frame, shown)
            self.comparison.show_refinement(shown, refining)

    def refine(self, name: str) -> None:
        """Make frame ``name``'s detailed meshes in the background (the newest request wins)."""
        self.worker.submit(name)

    def _refine(self, name: str) -> None:
        st = self.state
        frame = st.frames_by_name.get(name)
        if frame is None:
            return
        tuber = st.tuber(frame.tuber_id)
        methods = st.shown_methods()
        for m in [m for m in REFINED_METHODS if m in methods]:
            if self.selected() != name:
                return
            if st.frames.peek_detailed(frame, m) is not None:
                continue
            st.frames.detailed_result(frame, tuber, m)
            if self.selected() != name:
                return
            self.draw(frame, {k: st.frames.result(frame, tuber, k) for k in methods})
