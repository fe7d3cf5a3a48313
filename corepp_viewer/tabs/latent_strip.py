"""The Latent tab's strip: the paper's 7 stops in a row, drawn at once with the light meshes and refined stop by
stop in the background (the endpoints first) while the slider rests.

The detailed meshes are made on the strip's own worker, so a slider step never waits for one, and the
refinement holds back while the slider moves (a detailed mesh costs ~100 light ones: on two cores it would slow
every step). The panel says "refining…" until every stop is detailed.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Protocol

import numpy as np
import viser

from corepp.records import Tuber
from corepp_viewer.interpolation import N_STOPS, Interpolation, LatentShape, detail_order, stop_positions
from corepp_viewer.nodes import SceneNodes
from corepp_viewer.tabs.comparison import SOLID_COLORS
from corepp_viewer.workers import LatestWorker


class StripState(Protocol):
    """What the strip reads from the shared state: ground truth or not, the latent line, and the endpoints'
    true volumes (the strip's table)."""

    @property
    def ground_truth(self) -> bool: ...

    @property
    def interpolation(self) -> Interpolation: ...

    def tuber(self, tuber_id: str) -> Tuber: ...


class LatentStrip:
    """Args: ``client``, ``state``, ``nodes`` (the ``/latent`` root), ``lock`` (the tab's, shared with the slider's
    shape: one of them draws at a time), the ``show`` checkbox and the ``table_md`` / ``mesh_md`` markdown it
    writes, ``slider_moving`` (the refinement waits while it is true) and ``on_strip`` (called when a strip is
    drawn).

    Attributes:
        pair: The endpoints of the strip shown (None before the first); the workers compare it with the pair
            they work for, and drop their work once it changed.
        stops: The strip's shapes (empty before it is drawn).
        spacing_m: Distance between neighbouring stops.
        detailed_at: ``time.perf_counter()`` when every stop of the strip shown became detailed (None
            while it is refining).
        refiner: The worker that makes the detailed stops.
    """

    def __init__(self, client: viser.ClientHandle, state: StripState, nodes: SceneNodes, lock: threading.RLock, *,
                 show: viser.GuiCheckboxHandle, table_md: viser.GuiMarkdownHandle, mesh_md: viser.GuiMarkdownHandle,
                 slider_moving: Callable[[], bool], on_strip: Callable[[], None]) -> None:
        self.client, self.state, self.nodes, self._lock = client, state, nodes, lock
        self.show, self.table_md, self.mesh_md = show, table_md, mesh_md
        self.slider_moving, self.on_strip = slider_moving, on_strip
        self.pair: tuple[str, str] | None = None
        self.stops: list[LatentShape] = []
        self.spacing_m = 0.1
        self.detailed_at: float | None = None
        self.refiner = LatestWorker(self._refine, name=f"latent-refine-{getattr(client, 'client_id', '?')}")

    def draw(self, a: str, b: str) -> None:
        """The paper's stops side by side, centred, each labelled with t and its volume: the detailed meshes
        made already, the light ones for the rest (refined in the background: :meth:`_refine`)."""
        interp = self.state.interpolation
        stops = [interp.peek(a, b, t, detail=True) or interp.stop(a, b, t, detail=False) for t in stop_positions()]
        extents = [float(np.max(s.mesh.extents)) for s in stops if s.mesh is not None]
        self.spacing_m = max(0.06, 1.3 * max(extents, default=0.08))
        with self._lock, self.client.atomic():
            self.nodes.remove("strip")
            self.detailed_at = None
            for k, s in enumerate(stops):
                pos = self._stop_position(k)
                self._draw_stop(k, s)
                lift = (0.5 if k % 2 == 0 else 0.8) * self.spacing_m  # staggered: neighbours' labels do not overlap
                self.nodes.add_label(f"strip/stop_{k}_label", label(s.t, s, short=True),
                                     position=pos + lift * self.nodes.up, visible=self.show.value)
            self.stops = stops
        self._refine_state(a, b)
        self.refiner.submit((a, b))
        self.table_md.content = self._table(a, b, stops)
        self.on_strip()

    def _table(self, a: str, b: str, stops: list[LatentShape]) -> str:
        truths = [""] * len(stops)
        if self.state.ground_truth:
            for k, tid in ((0, a), (len(stops) - 1, b)):
                vol = self.state.tuber(tid).volume_ml
                truths[k] = f"{vol:.1f}" if vol else ""
        # One row per stop (a row of seven numbers ran together in the panel).
        header = "| t | CoRe++ ml |" + (" ground truth ml |" if any(truths) else "")
        lines = [header, "|---|---|" + ("---|" if any(truths) else "")]
        for s, truth in zip(stops, truths):
            cell = f"{s.volume_ml:.1f}" if s.volume_ml is not None else "failed"
            lines.append(f"| {t_text(s.t)} | {cell} |" + (f" {truth} |" if any(truths) else ""))
        return (f"**{N_STOPS} stops** from {a} to {b}: **CoRe++ predictions**. t = 0 and t = 1 "
                f"decode the CoRe++ latent of each tuber's most central frame (test tubers have no "
                f"optimised ground-truth latent), so their volumes are that one frame's "
                f"predictions, not the ground truths (grey, beside the slider).\n\n" + "\n".join(lines))

    def _stop_position(self, k: int) -> np.ndarray:
        return (k - (N_STOPS - 1) / 2) * self.spacing_m * self.nodes.side

    def _draw_stop(self, k: int, shape: LatentShape) -> None:
        if shape.mesh is not None:
            self.nodes.add_mesh(f"strip/stop_{k}", shape.mesh, color=SOLID_COLORS["latent"],
                                position=self._stop_position(k), visible=self.show.value)

    def _refine(self, pair: tuple[str, str]) -> None:
        """Swap the strip's light stops for detailed ones, one by one as they are made (the endpoints first),
        while ``pair`` is still the strip shown."""
        index = {t: k for k, t in enumerate(stop_positions())}
        for t in detail_order():
            k = index[t]
            if self.pair != pair:
                return
            if self.stops[k].detail or self.stops[k].mesh is None:
                continue
            while self.slider_moving() and self.pair == pair and not self.refiner.has_pending():
                time.sleep(0.05)  # the slider first: refine in its pauses
            if self.refiner.has_pending():
                return  # a newer strip to refine, or the tab closed
            shape = self.state.interpolation.stop(*pair, t, detail=True)
            if not shape.detail:
                continue  # the detailed mesher failed here: the light stop stays (its reason is kept)
            with self._lock, self.client.atomic():
                if self.pair != pair:
                    return
                self._draw_stop(k, shape)
                self.stops[k] = shape
            self.client.flush()
            self._refine_state(*pair)

    def _refine_state(self, a: str, b: str) -> None:
        """Say in the panel how far the strip's refinement is (and note when it is done)."""
        with self._lock:
            if self.pair != (a, b):
                return
            done = sum(s.detail for s in self.stops)
            todo = sum(s.mesh is not None and not s.detail for s in self.stops)
            if todo == 0 and self.detailed_at is None:
                self.detailed_at = time.perf_counter()
        state = (f"*refining… {done} of {done + todo} stops detailed (light meshes meanwhile)*" if todo else
                 "Detailed meshes: the adaptive grid mesher, decimated to 5,120 triangles")
        self.mesh_md.content = (f"{state}. The slider's shape is the light star mesh while it moves and detailed "
                                f"once it rests; every volume is the star mesher's (the CoRe++ prediction); bf16 "
                                f"decoder where this machine computes bf16 natively.")


def t_text(t: float) -> str:
    """A stop's t as the strip writes it: 0, 1/6, ..., 1 (other values with two decimals)."""
    return {0.0: "0", 1.0: "1"}.get(t, next((f"{k}/6" for k in range(1, 6) if abs(t - k / 6) < 1e-9), f"{t:.2f}"))


def label(t: float, shape: LatentShape, *, short: bool = False) -> str:
    """A shape's label: its t and volume, or why it failed (``short``: the strip's, without the reason)."""
    where = t_text(t) if short else f"t = {t:.2f}"
    if shape.volume_ml is not None:
        return f"{where}: {shape.volume_ml:.1f} ml"
    return f"{where}: failed" + ("" if short else f" ({shape.reason})")
