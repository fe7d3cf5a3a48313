"""The Latent tab and its 3D scene: the latent line between two tubers, for stakeholders.

- **The 7 stops** (the paper's latent-space interpolation figure, section "The effect of the latent size on
  the 3D shape completion result"): the shapes at t = 0, 1/6, ..., 1 side by side in a row,
  each labelled with its volume, between the smallest and the largest tuber by default.
- **The slider**: any t, one shape above the row between the two endpoints' ground truths; it is updated
  while dragging (latest value wins) and **Play** sweeps it from 0 to 1.
- **Detail where nothing moves**: the strip is drawn at once with the light meshes and refined stop by stop in
  the background (the endpoints first; "refining…" in the panel until every stop is detailed); the slider's
  shape is the light mesh while it moves and the detailed one once it rests (:mod:`corepp_viewer.interpolation`).
  The detailed meshes are made on their own workers, so a slider step never waits for one, and the strip's
  refinement holds back while the slider moves (a detailed mesh costs ~100 light ones: on two cores it
  would slow every step).
- **Save strip as PNG**: the browser renders the row alone (``client.get_render`` with a camera framed on it)
  and the PNG is offered as a download (``client.send_file_download``).
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
import pandas as pd
import viser

from corepp.errors import CoreppError
from corepp.records import Tuber
from corepp_viewer import scene as sc
from corepp_viewer.frames import FrameCache
from corepp_viewer.interpolation import (
    N_STOPS,
    SLIDER_START_T,
    Interpolation,
    LatentShape,
    detail_order,
    stop_positions,
)
from corepp_viewer.nodes import SceneNodes
from corepp_viewer.tabs.comparison import SOLID_COLORS
from corepp_viewer.workers import LatestWorker

REST_S = 0.3  # the slider counts as resting (its shape is redrawn finer) after this long without a new value
PLAY_STEP = 0.02
PLAY_INTERVAL_S = 0.08
STRIP_PNG_PX = (1600, 480)  # width, height of the strip's PNG (the browser renders it offscreen at this size)
SLIDER_NODES = ("mesh", "label", "gt_")  # the slider row, hidden while the strip is rendered alone


class LatentState(Protocol):
    """What the Latent tab reads from the shared state: the tubers and their summary (the default endpoints),
    ground truth or not, the latent line, and the frame cache (the endpoints' ground-truth meshes)."""

    @property
    def tubers(self) -> Sequence[Tuber]: ...

    @property
    def ground_truth(self) -> bool: ...

    @property
    def interpolation(self) -> Interpolation: ...

    @property
    def frames(self) -> FrameCache: ...

    def tuber(self, tuber_id: str) -> Tuber: ...

    def tuber_summary(self) -> pd.DataFrame: ...


class LatentTab:
    """Args: ``client``, ``state`` (``tubers``, ``ground_truth``, ``interpolation``, ``frames``,
    ``tuber_summary()``), ``nodes`` (the ``/latent`` root) and ``on_strip`` (called when a new strip is drawn).

    Attributes:
        latent_t, latent_volume_ml, latent_reason, latent_mesh_vertices: What the slider shape shows now.
        stops: The strip's shapes (empty before it is drawn).
        spacing_m: Distance between neighbouring stops.
        latencies_ms: Request-to-mesh times of the newest slider requests (bounded).
        latent_detail: Whether the slider's shape shown is the detailed mesh (it is the light one while moving).
        strip_detailed_at: ``time.perf_counter()`` when every stop of the strip shown became detailed (None
            while it is refining).
    """

    def __init__(self, client: viser.ClientHandle, state: LatentState, nodes: SceneNodes, *,
                 on_strip: Callable[[], None] = lambda: None) -> None:
        self.client, self.state, self.nodes, self.on_strip = client, state, nodes, on_strip
        gui, gt = client.gui, state.ground_truth
        ids = [t.tuber_id for t in state.tubers]
        small, large = default_endpoints(state)
        self.end_a = gui.add_dropdown("From tuber", ids, initial_value=small)
        self.end_b = gui.add_dropdown("To tuber", ids, initial_value=large)
        self.t_slider = gui.add_slider("t", min=0.0, max=1.0, step=0.01, initial_value=SLIDER_START_T)
        self.play_button = gui.add_button("Play")
        self.show_strip = gui.add_checkbox(f"Show the {N_STOPS} stops", initial_value=True)
        self.show_ends = gui.add_checkbox("Show endpoint ground truths", initial_value=True, visible=gt)
        self.save_png = gui.add_button("Save strip as PNG")
        self.readout = gui.add_markdown("")
        self.strip_md = gui.add_markdown("")
        self.mesh_md = gui.add_markdown("")
        self.latent_t: float | None = None
        self.latent_volume_ml: float | None = None
        self.latent_reason = ""
        self.latent_mesh_vertices = 0
        self.latent_detail = False
        self.strip_detailed_at: float | None = None
        self.stops: list[LatentShape] = []
        self.spacing_m = 0.1
        self.latencies_ms: deque[float] = deque(maxlen=1000)  # the newest only: a long session stays bounded
        self.last_download: tuple[str, int] | None = None
        self.last_render: np.ndarray | None = None  # the strip as the browser rendered it (tests check it)
        self._endpoints: tuple[str, str] | None = None
        self._lock = threading.RLock()
        self._drawn = 0  # counts the slider's light draws: a detailed shape is drawn only over the one it refines
        self._requested_at = -math.inf  # time.monotonic() of the newest slider request
        self.sweep = Sweep(self.t_slider, self.play_button)
        name = getattr(client, "client_id", "?")
        self.worker = LatestWorker(self._show, name=f"latent-{name}")
        self.rest_worker = LatestWorker(self._rest, name=f"latent-rest-{name}")
        self.refiner = LatestWorker(self._refine, name=f"latent-refine-{name}")
        for handle in (self.end_a, self.end_b, self.t_slider):
            handle.on_update(lambda _: self.request())
        self.play_button.on_click(lambda _: self.toggle_play())
        self.show_strip.on_update(lambda _: nodes.set_visible("strip", self.show_strip.value))
        self.show_ends.on_update(lambda _: nodes.set_visible("gt_", self.show_ends.value))
        self.save_png.on_click(lambda _: self.save_strip_png())

    def close(self) -> None:
        self.sweep.stop()
        for worker in (self.worker, self.rest_worker, self.refiner):
            worker.close(join_timeout_s=10.0)

    def wait_detail(self, timeout_s: float = 60.0) -> bool:
        """Wait until the slider's shape and the strip are as detailed as they will get (tests, benchmarks)."""
        deadline = time.monotonic() + timeout_s
        return all(w.wait_idle(max(0.1, deadline - time.monotonic()))
                   for w in (self.worker, self.rest_worker, self.refiner))

    def request(self, t: float | None = None) -> None:
        """Ask for the shape at ``t``, by default the slider's value *when the worker starts on it*.

        viser runs update callbacks in a thread pool, so two callbacks of one fast drag can finish out of
        order; reading the slider when the work starts makes the latest value win whatever the order (the
        submit time is kept for the latency).
        """
        self._requested_at = time.monotonic()
        self.worker.submit((None if t is None else float(t), time.perf_counter()))

    def slider_moving(self) -> bool:
        """Whether the slider is being moved: a request waits or runs, or came less than :data:`REST_S` ago."""
        return self.worker.busy() or time.monotonic() - self._requested_at < REST_S

    # ------------------------------------------------------------------ drawing
    def _show(self, request: tuple[float | None, float]) -> None:
        """The slider's light shape at the requested t (then the rest worker's detailed one, once it rests)."""
        t_req, t_submit = request
        t = float(self.t_slider.value) if t_req is None else t_req
        if self._endpoints != (self.end_a.value, self.end_b.value):  # the strip is (re)made first: say so
            self.readout.content = (f"*computing the {N_STOPS} stops between {self.end_a.value} and "
                                    f"{self.end_b.value}…*")
        try:
            a, b = self._ensure_endpoints()
            shape = self.state.interpolation.shape_at(a, b, t)
        except CoreppError as err:
            shape = LatentShape(t, None, None, str(err))
        row = self._slider_row()
        with self._lock, self.client.atomic():
            self._drawn += 1
            drawn = self._drawn
            self._draw_slider_mesh(shape)
            text = _label(t, shape)
            self.nodes.add_label("label", text, position=row + 0.6 * self.spacing_m * self.nodes.up)
            self.latent_t, self.latent_volume_ml, self.latent_reason = t, shape.volume_ml, shape.reason
        self.client.flush()
        latency = (time.perf_counter() - t_submit) * 1000
        self.latencies_ms.append(latency)
        self.readout.content = f"**{text}** · {latency:.0f} ms from the request to the mesh"
        if shape.mesh is not None:  # the detailed mesh once the slider rests; never in place of a newer value
            self.rest_worker.submit((t, drawn))

    def _draw_slider_mesh(self, shape: LatentShape) -> None:
        if shape.mesh is not None:
            self.nodes.add_mesh("mesh", shape.mesh, color=SOLID_COLORS["latent"], position=self._slider_row())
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
        pair = self._endpoints
        if pair is None or moved():
            return
        try:
            shape = self.state.interpolation.shape_at(*pair, t, detail=True)
        except CoreppError:
            return  # the light shape stays (its reason is in the label already)
        if not shape.detail:
            return
        with self._lock, self.client.atomic():
            if moved() or self._endpoints != pair:
                return
            self._draw_slider_mesh(shape)
        self.client.flush()

    def _slider_row(self) -> np.ndarray:
        return 1.4 * self.spacing_m * self.nodes.up

    def _ensure_endpoints(self) -> tuple[str, str]:
        a, b = self.end_a.value, self.end_b.value
        if self._endpoints != (a, b):
            self._endpoints = (a, b)
            self.state.interpolation.prefill(a, b)
            self._draw_strip(a, b)
            self._draw_endpoints(a, b)
        return a, b

    def _draw_strip(self, a: str, b: str) -> None:
        """The paper's stops side by side, centred, each labelled with t and its volume: the detailed meshes
        made already, the light ones for the rest (refined in the background: :meth:`_refine`)."""
        interp = self.state.interpolation
        stops = [interp.peek(a, b, t, detail=True) or interp.stop(a, b, t, detail=False) for t in stop_positions()]
        extents = [float(np.max(s.mesh.extents)) for s in stops if s.mesh is not None]
        self.spacing_m = max(0.06, 1.3 * max(extents, default=0.08))
        with self._lock, self.client.atomic():
            self.nodes.remove("strip")
            self.strip_detailed_at = None
            for k, s in enumerate(stops):
                pos = self._stop_position(k)
                self._draw_stop(k, s)
                lift = (0.5 if k % 2 == 0 else 0.8) * self.spacing_m  # staggered: neighbours' labels do not overlap
                self.nodes.add_label(f"strip/stop_{k}_label", _label(s.t, s, short=True),
                                     position=pos + lift * self.nodes.up, visible=self.show_strip.value)
            self.stops = stops
        self._refine_state(a, b)
        self.refiner.submit((a, b))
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
            lines.append(f"| {_t_text(s.t)} | {cell} |" + (f" {truth} |" if any(truths) else ""))
        self.strip_md.content = (f"**{N_STOPS} stops** from {a} to {b}: **CoRe++ predictions**. t = 0 and t = 1 "
                                 f"decode the CoRe++ latent of each tuber's most central frame (test tubers have no "
                                 f"optimised ground-truth latent), so their volumes are that one frame's "
                                 f"predictions, not the ground truths (grey, beside the slider).\n\n" +
                                 "\n".join(lines))
        self.on_strip()

    def _stop_position(self, k: int) -> np.ndarray:
        return (k - (N_STOPS - 1) / 2) * self.spacing_m * self.nodes.side

    def _draw_stop(self, k: int, shape: LatentShape) -> None:
        if shape.mesh is not None:
            self.nodes.add_mesh(f"strip/stop_{k}", shape.mesh, color=SOLID_COLORS["latent"],
                                position=self._stop_position(k), visible=self.show_strip.value)

    def _refine(self, pair: tuple[str, str]) -> None:
        """Swap the strip's light stops for detailed ones, one by one as they are made (the endpoints first),
        while ``pair`` is still the strip shown."""
        index = {t: k for k, t in enumerate(stop_positions())}
        for t in detail_order():
            k = index[t]
            if self._endpoints != pair:
                return
            if self.stops[k].detail or self.stops[k].mesh is None:
                continue
            while self.slider_moving() and self._endpoints == pair and not self.refiner.has_pending():
                time.sleep(0.05)  # the slider first: refine in its pauses
            if self.refiner.has_pending():
                return  # a newer strip to refine, or the tab closed
            shape = self.state.interpolation.stop(*pair, t, detail=True)
            if not shape.detail:
                continue  # the detailed mesher failed here: the light stop stays (its reason is kept)
            with self._lock, self.client.atomic():
                if self._endpoints != pair:
                    return
                self._draw_stop(k, shape)
                self.stops[k] = shape
            self.client.flush()
            self._refine_state(*pair)

    def _refine_state(self, a: str, b: str) -> None:
        """Say in the panel how far the strip's refinement is (and note when it is done)."""
        with self._lock:
            if self._endpoints != (a, b):
                return
            done = sum(s.detail for s in self.stops)
            todo = sum(s.mesh is not None and not s.detail for s in self.stops)
            if todo == 0 and self.strip_detailed_at is None:
                self.strip_detailed_at = time.perf_counter()
        state = (f"*refining… {done} of {done + todo} stops detailed (light meshes meanwhile)*" if todo else
                 "Detailed meshes: the adaptive grid mesher, decimated to 5,120 triangles")
        self.mesh_md.content = (f"{state}. The slider's shape is the light star mesh while it moves and detailed "
                                f"once it rests; every volume is the star mesher's (the CoRe++ prediction); bf16 "
                                f"decoder where this machine computes bf16 natively.")

    def _draw_endpoints(self, a: str, b: str) -> None:
        if not self.state.ground_truth:
            return
        row, visible = self._slider_row(), self.show_ends.value
        for key, tid, sign in (("a", a, -1), ("b", b, 1)):
            tuber = self.state.tuber(tid)
            try:
                mesh = self.state.frames.gt_display_mesh(tuber)
            except CoreppError:
                continue
            pos = row + sign * 2.0 * self.spacing_m * self.nodes.side
            vol = f": {tuber.volume_ml:.1f} ml" if tuber.volume_ml else ""
            self.nodes.add_mesh(f"gt_{key}", mesh, color=SOLID_COLORS["gt"], position=pos, visible=visible)
            self.nodes.add_label(f"gt_{key}_label", f"{tid} ground truth{vol}",
                                 position=pos + 0.6 * self.spacing_m * self.nodes.up, visible=visible)

    def home_view(self, aspect: float, fov_rad: float) -> sc.CameraView:
        """A camera framing the strip and the slider row (world coordinates: the strip runs along x) in the
        window's left 5-65 % (the control panel floats over the right): a visible half-width of 1.7 strip
        half-widths, looking half a strip half-width right of its centre."""
        half = (N_STOPS / 2) * self.spacing_m
        return sc.row_view(half, aspect=aspect, fov_rad=fov_rad, centre=(0.5 * half, 0.0, 0.8 * self.spacing_m),
                           margin=1.7)

    # ------------------------------------------------------------------ play and PNG
    def toggle_play(self) -> None:
        """Sweep t from 0 to 1 (a second click stops)."""
        self.sweep.toggle()

    def wait_play(self, timeout_s: float = 60.0) -> bool:
        return self.sweep.wait(timeout_s)

    def save_strip_png(self) -> None:
        """Render the strip alone in this client's browser and offer it as a PNG download."""
        if not self.stops:
            self.client.add_notification("No strip yet", "The stops are still being meshed.", color="red")
            return
        width, height = STRIP_PNG_PX
        view = sc.row_view((N_STOPS / 2) * self.spacing_m, aspect=width / height,
                           centre=(0.0, 0.0, 0.15 * self.spacing_m))
        with self._lock:
            for prefix in SLIDER_NODES:
                self.nodes.set_visible(prefix, False)
            try:
                image = self.client.get_render(height, width, wxyz=view.wxyz, position=view.position,
                                               fov=view.fov_rad, transport_format="png", timeout=60.0)
            except (RuntimeError, TimeoutError) as err:
                self.client.add_notification("Cannot render the strip", str(err), color="red")
                return
            finally:
                self.nodes.set_visible("mesh", True)
                self.nodes.set_visible("label", True)
                self.nodes.set_visible("gt_", self.show_ends.value)
        a, b = self._endpoints or ("a", "b")
        self.last_render = image
        data = sc.png_bytes(image)
        name = f"latent_strip_{a}_to_{b}.png"
        self.client.send_file_download(name, data, save_immediately=True)  # not a toast with a link
        self.last_download = (name, len(data))


class Sweep:
    """Moves a slider from 0 to 1 in steps of :data:`PLAY_STEP` on a thread (the slider's own callback does the
    drawing); the button reads "Stop" while it runs."""

    def __init__(self, slider: viser.GuiSliderHandle[float], button: viser.GuiButtonHandle) -> None:
        self.slider, self.button = slider, button
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None

    def toggle(self) -> None:
        with self._lock:
            if self._thread is not None and self._thread.is_alive():
                self._stop.set()
                return
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="latent-play", daemon=True)
            self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def wait(self, timeout_s: float) -> bool:
        thread = self._thread
        if thread is not None:
            thread.join(timeout_s)
        return thread is None or not thread.is_alive()

    def _run(self) -> None:
        self.button.label = "Stop"
        try:
            for t in np.linspace(0.0, 1.0, round(1 / PLAY_STEP) + 1):
                if self._stop.is_set():
                    break
                self.slider.value = round(float(t), 2)  # type: ignore[misc]
                time.sleep(PLAY_INTERVAL_S)
        finally:
            self.button.label = "Play"


def default_endpoints(state: LatentState) -> tuple[str, str]:
    """The smallest and largest tuber: by true volume, else by predicted volume, else the first and last id
    (the Latent tab's endpoints at first; the app prefetches their line as soon as the dataset is open)."""
    summary = state.tuber_summary()
    col = "true_volume_ml" if state.ground_truth else "predicted_volume_ml"
    known = summary[summary[col].notna()].sort_values([col, "tuber_id"])
    if len(known) >= 2:
        return str(known["tuber_id"].iloc[0]), str(known["tuber_id"].iloc[-1])
    ids = [t.tuber_id for t in state.tubers]
    return ids[0], ids[-1]


def _t_text(t: float) -> str:
    return {0.0: "0", 1.0: "1"}.get(t, next((f"{k}/6" for k in range(1, 6) if abs(t - k / 6) < 1e-9), f"{t:.2f}"))


def _label(t: float, shape: LatentShape, *, short: bool = False) -> str:
    where = _t_text(t) if short else f"t = {t:.2f}"
    if shape.volume_ml is not None:
        return f"{where}: {shape.volume_ml:.1f} ml"
    return f"{where}: failed" + ("" if short else f" ({shape.reason})")
