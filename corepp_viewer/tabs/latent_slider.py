"""The Latent tab's slider row: the shape at the slider's t above the strip, between the endpoints' ground truths.

It is updated while the slider is dragged (latest value wins, on its own worker) with the light mesh, and drawn
detailed once the slider rests (:data:`REST_S` without a new value), on a second worker, so a slider step never
waits for a detailed mesh (:mod:`corepp_viewer.interpolation`).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import Protocol

import numpy as np
import viser

from corepp.errors import CoreppError
from corepp.records import Tuber
from corepp_viewer.frames import FrameCache
from corepp_viewer.interpolation import N_STOPS, Interpolation, LatentShape
from corepp_viewer.nodes import SceneNodes
from corepp_viewer.tabs.comparison import SOLID_COLORS
from corepp_viewer.tabs.latent_strip import LatentStrip, label
from corepp_viewer.workers import LatestWorker

REST_S = 0.3  # the slider counts as resting (its shape is redrawn finer) after this long without a new value


class SliderState(Protocol):
    """What the slider row reads from the shared state: ground truth or not, the latent line, and the frame
    cache (the endpoints' ground-truth meshes)."""

    @property
    def ground_truth(self) -> bool: ...

    @property
    def interpolation(self) -> Interpolation: ...

    @property
    def frames(self) -> FrameCache: ...

    def tuber(self, tuber_id: str) -> Tuber: ...


class SliderShape:
    """Args: ``client``, ``state``, ``nodes`` (the ``/latent`` root), ``lock`` (the tab's, shared with the strip),
    the ``strip`` (drawn first for a new pair of endpoints), the handles it reads (``end_a``, ``end_b``,
    ``t_slider``, ``show_ends``) and the ``readout`` markdown it writes.

    Attributes:
        latent_t, latent_volume_ml, latent_reason, latent_mesh_vertices: What the slider shape shows now.
        latent_detail: Whether the slider's shape shown is the detailed mesh (it is the light one while moving).
        latencies_ms: Request-to-mesh times of the newest slider requests (bounded).
        worker, rest_worker: The light shape's worker and the detailed one's.
    """

    def __init__(self, client: viser.ClientHandle, state: SliderState, nodes: SceneNodes, lock: threading.RLock,
                 strip: LatentStrip, *, end_a: viser.GuiDropdownHandle[str], end_b: viser.GuiDropdownHandle[str],
                 t_slider: viser.GuiSliderHandle[float], show_ends: viser.GuiCheckboxHandle,
                 readout: viser.GuiMarkdownHandle) -> None:
        self.client, self.state, self.nodes, self._lock, self.strip = client, state, nodes, lock, strip
        self.end_a, self.end_b, self.t_slider, self.show_ends, self.readout = end_a, end_b, t_slider, show_ends, readout
        self.latent_t: float | None = None
        self.latent_volume_ml: float | None = None
        self.latent_reason = ""
        self.latent_mesh_vertices = 0
        self.latent_detail = False
        self.latencies_ms: deque[float] = deque(maxlen=1000)  # the newest only: a long session stays bounded
        self._drawn = 0  # counts the slider's light draws: a detailed shape is drawn only over the one it refines
        self._requested_at = -math.inf  # time.monotonic() of the newest slider request
        name = getattr(client, "client_id", "?")
        self.worker = LatestWorker(self._show, name=f"latent-{name}")
        self.rest_worker = LatestWorker(self._rest, name=f"latent-rest-{name}")

    def request(self, t: float | None = None) -> None:
        """Ask for the shape at ``t``, by default the slider's value *when the worker starts on it*.

        viser runs update callbacks in a thread pool, so two callbacks of one fast drag can finish out of
        order; reading the slider when the work starts makes the latest value win whatever the order (the
        submit time is kept for the latency).
        """
        self._requested_at = time.monotonic()
        self.worker.submit((None if t is None else float(t), time.perf_counter()))

    def moving(self) -> bool:
        """Whether the slider is being moved: a request waits or runs, or came less than :data:`REST_S` ago."""
        return self.worker.busy() or time.monotonic() - self._requested_at < REST_S

    def _show(self, request: tuple[float | None, float]) -> None:
        """The slider's light shape at the requested t (then the rest worker's detailed one, once it rests)."""
        t_req, t_submit = request
        t = float(self.t_slider.value) if t_req is None else t_req
        if self.strip.pair != (self.end_a.value, self.end_b.value):  # the strip is (re)made first: say so
            self.readout.content = (f"*computing the {N_STOPS} stops between {self.end_a.value} and "
                                    f"{self.end_b.value}…*")
        try:
            a, b = self._ensure_endpoints()
            shape = self.state.interpolation.shape_at(a, b, t)
        except CoreppError as err:
            shape = LatentShape(t, None, None, str(err))
        row = self.row()
        with self._lock, self.client.atomic():
            self._drawn += 1
            drawn = self._drawn
            self._draw_mesh(shape)
            text = label(t, shape)
            self.nodes.add_label("label", text, position=row + 0.6 * self.strip.spacing_m * self.nodes.up)
            self.latent_t, self.latent_volume_ml, self.latent_reason = t, shape.volume_ml, shape.reason
        self.client.flush()
        latency = (time.perf_counter() - t_submit) * 1000
        self.latencies_ms.append(latency)
        self.readout.content = f"**{text}** · {latency:.0f} ms from the request to the mesh"
        if shape.mesh is not None:  # the detailed mesh once the slider rests; never in place of a newer value
            self.rest_worker.submit((t, drawn))

    def _draw_mesh(self, shape: LatentShape) -> None:
        if shape.mesh is not None:
            self.nodes.add_mesh("mesh", shape.mesh, color=SOLID_COLORS["latent"], position=self.row())
        else:
            self.nodes.remove("mesh")
        self.latent_mesh_vertices = 0 if shape.mesh is None else len(shape.mesh.vertices)
        self.latent_detail = shape.detail

    def _rest(self, request: tuple[float, int]) -> None:
        """Once the slider rests (no new value for :data:`REST_S`), draw its shape detailed, unless a newer value
        came meanwhile (the detailed mesh is made here, not on the slider's worker, which stays free)."""
        t, drawn = request

        def moved() -> bool:
            return self._drawn != drawn or self.worker.has_pending()

        deadline = time.monotonic() + REST_S
        while time.monotonic() < deadline:
            if moved():
                return
            time.sleep(0.02)
        pair = self.strip.pair
        if pair is None or moved():
            return
        try:
            shape = self.state.interpolation.shape_at(*pair, t, detail=True)
        except CoreppError:
            return  # the light shape stays (its reason is in the label already)
        if not shape.detail:
            return
        with self._lock, self.client.atomic():
            if moved() or self.strip.pair != pair:
                return
            self._draw_mesh(shape)
        self.client.flush()

    def row(self) -> np.ndarray:
        """Where the slider's shape sits: above the middle of the strip."""
        return 1.4 * self.strip.spacing_m * self.nodes.up

    def _ensure_endpoints(self) -> tuple[str, str]:
        """The endpoints chosen now; a new pair is prefilled, and its strip and ground truths drawn first."""
        a, b = self.end_a.value, self.end_b.value
        if self.strip.pair != (a, b):
            self.strip.pair = (a, b)
            self.state.interpolation.prefill(a, b)
            self.strip.draw(a, b)
            self._draw_endpoints(a, b)
        return a, b

    def _draw_endpoints(self, a: str, b: str) -> None:
        if not self.state.ground_truth:
            return
        row, visible, spacing = self.row(), self.show_ends.value, self.strip.spacing_m
        for key, tid, sign in (("a", a, -1), ("b", b, 1)):
            tuber = self.state.tuber(tid)
            try:
                mesh = self.state.frames.gt_display_mesh(tuber)
            except CoreppError:
                continue
            pos = row + sign * 2.0 * spacing * self.nodes.side
            vol = f": {tuber.volume_ml:.1f} ml" if tuber.volume_ml else ""
            self.nodes.add_mesh(f"gt_{key}", mesh, color=SOLID_COLORS["gt"], position=pos, visible=visible)
            self.nodes.add_label(f"gt_{key}_label", f"{tid} ground truth{vol}",
                                 position=pos + 0.6 * spacing * self.nodes.up, visible=visible)
