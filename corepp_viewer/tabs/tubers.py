"""The Tubers tab: the tuber list, the frame slider, the selected frame's numbers and the downloads.

With ground truth the list is worst-first by CoRe++ volume error (or by volume, cultivar, id) and the
"Worst frame" button jumps to the tuber's frame with the largest error. Where the data has ``mesh_traits.csv``
(the real 3DPotatoTwin tables; the synthetic sets have none) the list can also be narrowed to a range of one
mesh trait (axes, aspect ratio, sphericity, convexity); the tubers without that trait are counted, not dropped
silently. For a ``corepp predict`` output (no
ground truth) it is sorted by predicted volume and the ground-truth columns, filters and buttons are hidden.

The trait filter is :mod:`corepp_viewer.tabs.tubers_traits` and the frame's numbers
:mod:`corepp_viewer.tabs.tubers_readout`; this module holds the list, the frame selection and the downloads.
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import viser

from corepp.bands import SIZE_LABELS
from corepp.records import Frame
from corepp_viewer import scene as sc
from corepp_viewer.frames import FrameCache
from corepp_viewer.tabs.tubers_readout import FrameReadout, ReadoutState
from corepp_viewer.tabs.tubers_traits import TraitFilter, TraitState, trait_values

SORT_GT = ("error", "volume", "cultivar", "id")
SORT_PREDICTED = ("predicted volume", "cultivar", "id")
# With published results beside ours (corepp compare): by how much CoRe++ beats the reference per tuber.
SORT_REFERENCE = ("beats reference most", "beats reference least")
_SORT_KEYS = {"error": (["abs_error_ml", "tuber_id"], [False, True]),
              "volume": (["true_volume_ml", "tuber_id"], [False, True]),
              "predicted volume": (["predicted_volume_ml", "tuber_id"], [False, True]),
              "cultivar": (["cultivar", "tuber_id"], [True, True]), "id": (["tuber_id"], [True]),
              "beats reference most": (["advantage_ml", "tuber_id"], [False, True]),
              "beats reference least": (["advantage_ml", "tuber_id"], [True, True])}


class TubersState(ReadoutState, TraitState, Protocol):
    """What the Tubers tab reads from the shared state: the tubers and their summary, the results table (and a
    published reference beside it), the methods shown, and the frame cache (for the mesh download)."""

    @property
    def frames(self) -> FrameCache: ...

    def cultivars(self) -> list[str]: ...


class TubersTab:
    """Args: ``client``, ``state`` and ``on_frame`` (called with the frame the user selects).

    Attributes:
        tuber_id, frame_name: The selection.
        last_download: ``(file name, bytes)`` of the last download sent.
    """

    def __init__(self, client: viser.ClientHandle, state: TubersState, *, on_frame: Callable[[Frame], None]) -> None:
        self.client, self.state, self.on_frame = client, state, on_frame
        gui, gt = client.gui, state.ground_truth
        sorts = (SORT_GT + (SORT_REFERENCE if state.reference is not None else ())) if gt else SORT_PREDICTED
        self.sort_by = gui.add_dropdown("Sort by", sorts, initial_value=sorts[0])
        self.cultivar = gui.add_dropdown("Cultivar", ("all", *state.cultivars()), initial_value="all")
        self.size = gui.add_dropdown("Size class", ("all", *SIZE_LABELS), initial_value="all", visible=gt)
        self._lock = threading.RLock()
        # mesh traits are ground truth: none for a prediction
        self.traits = TraitFilter(gui, state, self._lock, on_change=self.refresh, enabled=gt)
        self.tuber = gui.add_dropdown("Tuber", ("(none)",), initial_value="(none)")
        # Counts 1..n, as the text under it does ("frame 544 (10 of 12)").
        self.frame_slider = gui.add_slider("Frame", min=1, max=2, step=1, initial_value=1)
        self.frame_info = gui.add_markdown("")
        self.worst_button = gui.add_button("Worst frame", visible=gt)
        self.readout = FrameReadout(state, gui.add_markdown(""))
        with gui.add_folder("Export"):
            self.export_mesh = gui.add_button("Download CoRe++ mesh (PLY)")
            self.export_csv = gui.add_button("Download results (CSV)")
        self.tuber_id = ""
        self.frame_name = ""
        self.last_download: tuple[str, int] | None = None
        self._options: dict[str, str] = {}
        self._suspend = False
        for handle in (self.sort_by, self.cultivar, self.size):
            handle.on_update(lambda _: self.refresh())
        self.tuber.on_update(lambda _: self._on_tuber())
        self.frame_slider.on_update(
            lambda _: None if self._suspend else self.select_frame(int(self.frame_slider.value) - 1))
        self.worst_button.on_click(lambda _: self.select_worst_frame())
        self.export_mesh.on_click(lambda _: self.download_mesh())
        self.export_csv.on_click(lambda _: self.download_csv())

    # ------------------------------------------------------------------ the list
    def _labels(self) -> dict[str, str]:
        bounds = self.traits.bounds()
        summary = listed(self.state, self.sort_by.value, cultivar=self.cultivar.value, size=self.size.value,
                         trait=bounds)
        self.traits.describe(bounds, len(summary))
        labels = {}
        for r in summary.itertuples(index=False):
            if self.state.ground_truth:
                vol = f"{r.true_volume_ml:.0f} ml" if math.isfinite(r.true_volume_ml) else "? ml"
                err = f" · |err| {r.abs_error_ml:.1f} ml" if math.isfinite(r.abs_error_ml) else ""
            else:
                predicted = math.isfinite(r.predicted_volume_ml)
                vol = f"{r.predicted_volume_ml:.0f} ml predicted" if predicted else "not predicted"
                err = ""
            labels[f"{r.tuber_id} · {r.cultivar or '-'} · {vol}{err}"] = r.tuber_id
        return labels

    def refresh(self) -> None:
        """Re-sort and re-filter the list, keeping the selected tuber when it is still listed."""
        with self._lock:  # GUI callbacks and the table monitor both re-sort
            self._options = self._labels()
            options = tuple(self._options) or ("(none)",)
            keep = next((lab for lab, tid in self._options.items() if tid == self.tuber_id), None)
            self._suspend = True
            try:
                self.tuber.options = options
                self.tuber.value = keep or options[0]  # type: ignore[misc]
            finally:
                self._suspend = False
            if keep is None:
                self._on_tuber()

    def tuber_order(self) -> list[str]:
        """The tuber ids in the dropdown, in order."""
        return list(self._options.values())

    def select_tuber(self, tuber_id: str) -> None:
        """Select a tuber by id (as picking it in the dropdown does)."""
        self.tuber.value = next(lab for lab, tid in self._options.items() if tid == tuber_id)  # type: ignore[misc]

    def _on_tuber(self) -> None:
        with self._lock:
            tid = None if self._suspend else self._options.get(self.tuber.value)
            if tid is None:
                return
            tuber = self.state.tuber(tid)
            self.tuber_id = tid
            idx = self._worst_index()
            self._suspend = True
            try:
                self.frame_slider.max = max(2, len(tuber.frames))
                self.frame_slider.disabled = len(tuber.frames) < 2
                self.frame_slider.value = idx + 1  # type: ignore[misc]
            finally:
                self._suspend = False
        self.select_frame(idx)

    def _worst_index(self) -> int:
        return worst_index(self.state, self.tuber_id)

    def has_errors(self) -> bool:
        """Whether the selected tuber has a CoRe++ volume error in the results table (a worst frame to jump to)."""
        table = self.state.results
        if table is None or not table.ground_truth:
            return False
        rows = table.rows
        mine = rows[(rows["tuber_id"] == self.tuber_id) & (rows["method"] == "corepp")]
        return bool(mine["abs_error_ml"].notna().any())

    def select_frame(self, idx: int) -> None:
        """Select the selected tuber's frame number ``idx`` (0 = lowest in the image)."""
        frames = self.state.tuber(self.tuber_id).frames
        idx = int(np.clip(idx, 0, len(frames) - 1))
        frame = frames[idx]
        self.frame_info.content = (f"frame **{frame.frame_key}** ({idx + 1} of {len(frames)}, by vertical position), "
                                   f"tuber centre at row {frame.vertical_px} px")
        self.frame_name = frame.name
        self.on_frame(frame)

    def select_worst_frame(self) -> None:
        """Jump to the selected tuber's frame with the largest CoRe++ volume error; without one (no CoRe++ row
        with an error yet, or every one failed) say so instead of doing nothing."""
        if not self.has_errors():
            self.client.add_notification(
                "No worst frame yet", f"Tuber {self.tuber_id} has no CoRe++ volume error in the results yet (not "
                "evaluated, or every CoRe++ completion failed); showing its most central frame.", color="yellow")
        idx = self._worst_index()
        if int(self.frame_slider.value) == idx + 1:
            self.select_frame(idx)  # the slider does not call back when its value stays
        else:
            self.frame_slider.value = idx + 1  # type: ignore[misc]

    # ------------------------------------------------------------------ downloads
    def download_mesh(self) -> None:
        """Send the selected frame's CoRe++ completion as PLY."""
        r = self.state.frames.results.peek((self.frame_name, "corepp")) if self.frame_name else None
        if r is None or r.mesh is None:
            self.client.add_notification("No completion", "This frame has no CoRe++ mesh (yet).", color="red")
            return
        self._send(f"{self.frame_name}_corepp.ply", sc.mesh_ply_bytes(r.mesh))

    def download_csv(self) -> None:
        """Send the results rows (as far as they are computed) as CSV, one row per frame and method."""
        table = self.state.results
        if table is None:
            self.client.add_notification("No results yet", "The evaluation has not written any rows yet.", color="red")
            return
        self._send("corepp_results.csv", table.to_csv())

    def _send(self, name: str, data: bytes) -> None:
        # Saved at once: without it viser only shows a toast with a link, and the file comes when that is clicked.
        self.client.send_file_download(name, data, save_immediately=True)
        self.last_download = (name, len(data))


def listed(state: Any, sort_by: str, *, cultivar: str = "all", size: str = "all",
           trait: tuple[str, float, float] | None = None) -> Any:
    """The tuber summary as the list shows it: filtered by cultivar, size class and ``trait`` (``(column, low,
    high)``: the tubers whose trait is in the range, both ends included), sorted by ``sort_by``."""
    summary = state.tuber_summary()
    if trait is not None:
        column, lo, hi = trait
        tol = 1e-9 * max(1.0, abs(lo), abs(hi))  # the slider's ends are rounded to its step
        keep = {tid for tid, v in trait_values(state, column).items() if lo - tol <= v <= hi + tol}
        summary = summary[summary["tuber_id"].isin(keep)]
    if cultivar != "all":
        summary = summary[summary["cultivar"] == cultivar]
    if size != "all":
        summary = summary[summary["size_class"] == size]
    by, ascending = _SORT_KEYS[sort_by]
    reference = state.reference
    if reference is not None:
        advantage = [reference.advantage_ml.get(t, math.nan) for t in summary["tuber_id"]]
        summary = summary.assign(advantage_ml=advantage)
    return summary.sort_values(by, ascending=ascending, na_position="last")


def worst_index(state: Any, tuber_id: str) -> int:
    """The index of the tuber's frame with the largest CoRe++ volume error (its first frame without one)."""
    worst = state.tuber_summary().set_index("tuber_id").loc[tuber_id, "worst_frame"]
    names = [f.name for f in state.tuber(tuber_id).frames]
    return names.index(worst) if worst in names else 0


def first_frame(state: Any) -> Frame | None:
    """The frame a new page shows first: the first listed tuber's worst frame, with the default sort and no
    filter (the app completes it as soon as the dataset is open, so the first readout does not wait)."""
    sorts = SORT_GT if state.ground_truth else SORT_PREDICTED
    summary = listed(state, sorts[0])
    if summary.empty:
        return None
    tuber_id = str(summary["tuber_id"].iloc[0])
    return state.tuber(tuber_id).frames[worst_index(state, tuber_id)]
