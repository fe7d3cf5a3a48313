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
  would slow every step). The strip is :mod:`corepp_viewer.tabs.latent_strip`, the slider's shape
  :mod:`corepp_viewer.tabs.latent_slider`; this module holds the panel, Play and the PNG.
- **Save strip as PNG**: the browser renders the row alone (``client.get_render`` with a camera framed on it)
  and the PNG is offered as a download (``client.send_file_download``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
import pandas as pd
import viser

from corepp.records import Tuber
from corepp_viewer import scene as sc
from corepp_viewer.interpolation import N_STOPS, SLIDER_START_T
from corepp_viewer.nodes import SceneNodes
from corepp_viewer.tabs.latent_slider import SliderShape, SliderState
from corepp_viewer.tabs.latent_strip import LatentStrip, StripState

PLAY_STEP = 0.02
PLAY_INTERVAL_S = 0.08
STRIP_PNG_PX = (1600, 480)  # width, height of the strip's PNG (the browser renders it offscreen at this size)
SLIDER_NODES = ("mesh", "label", "gt_")  # the slider row, hidden while the strip is rendered alone


class LatentState(SliderState, StripState, Protocol):
    """What the Latent tab reads from the shared state: the tubers and their summary (the default endpoints),
    ground truth or not, the latent line, and the frame cache (the endpoints' ground-truth meshes)."""

    @property
    def tubers(self) -> Sequence[Tuber]: ...

    def tuber_summary(self) -> pd.DataFrame: ...


class LatentTab:
    """Args: ``client``, ``state`` (``tubers``, ``ground_truth``, ``interpolation``, ``frames``,
    ``tuber_summary()``), ``nodes`` (the ``/latent`` root) and ``on_strip`` (called when a new strip is drawn).

    The tab owns the panel's handles and wires them to its two parts, which share one lock (one of them draws at a
    time): :attr:`strip` (the 7 stops and their background refinement) and :attr:`shape` (the slider's shape).

    Attributes:
        strip: The :class:`~corepp_viewer.tabs.latent_strip.LatentStrip` (``stops``, ``spacing_m``,
            ``detailed_at``, its ``refiner``).
        shape: The :class:`~corepp_viewer.tabs.latent_slider.SliderShape` (``latent_t``, ``latent_detail``,
            ``latencies_ms``, its ``worker`` and ``rest_worker``).
        last_download, last_render: The strip's last PNG sent (name, bytes) and the image it was made from.
    """

    def __init__(self, client: viser.ClientHandle, state: LatentState, nodes: SceneNodes, *,
                 on_strip: Callable[[], None] = lambda: None) -> None:
        self.client, self.state, self.nodes = client, state, nodes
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
        self.last_download: tuple[str, int] | None = None
        self.last_render: np.ndarray | None = None  # the strip as the browser rendered it (tests check it)
        self._lock = threading.RLock()
        self.sweep = Sweep(self.t_slider, self.play_button)
        self.strip = LatentStrip(client, state, nodes, self._lock, show=self.show_strip, table_md=self.strip_md,
                                 mesh_md=self.mesh_md, slider_moving=self.slider_moving, on_strip=on_strip)
        self.shape = SliderShape(client, state, nodes, self._lock, self.strip, end_a=self.end_a, end_b=self.end_b,
                                 t_slider=self.t_slider, show_ends=self.show_ends, readout=self.readout)
        for handle in (self.end_a, self.end_b, self.t_slider):
            handle.on_update(lambda _: self.request())
        self.play_button.on_click(lambda _: self.toggle_play())
        self.show_strip.on_update(lambda _: nodes.set_visible("strip", self.show_strip.value))
        self.show_ends.on_update(lambda _: nodes.set_visible("gt_", self.show_ends.value))
        self.save_png.on_click(lambda _: self.save_strip_png())

    def close(self) -> None:
        self.sweep.stop()
        for worker in (self.shape.worker, self.shape.rest_worker, self.strip.refiner):
            worker.close(join_timeout_s=10.0)

    def wait_detail(self, timeout_s: float = 60.0) -> bool:
        """Wait until the slider's shape and the strip are as detailed as they will get (tests, benchmarks)."""
        deadline = time.monotonic() + timeout_s
        return all(w.wait_idle(max(0.1, deadline - time.monotonic()))
                   for w in (self.shape.worker, self.shape.rest_worker, self.strip.refiner))

    def request(self, t: float | None = None) -> None:
        """Ask for the slider's shape at ``t``, by default the slider's value when the work starts
        (:meth:`SliderShape.request <corepp_viewer.tabs.latent_slider.SliderShape.request>`)."""
        self.shape.request(t)

    def slider_moving(self) -> bool:
        """Whether the slider is being moved (the strip's refinement waits meanwhile)."""
        return self.shape.moving()

    def home_view(self, aspect: float, fov_rad: float) -> sc.CameraView:
        """A camera framing the strip and the slider row (world coordinates: the strip runs along x) in the
        window's left 5-65 % (the control panel floats over the right): a visible half-width of 1.7 strip
        half-widths, looking half a strip half-width right of its centre."""
        spacing = self.strip.spacing_m
        half = (N_STOPS / 2) * spacing
        return sc.row_view(half, aspect=aspect, fov_rad=fov_rad, centre=(0.5 * half, 0.0, 0.8 * spacing), margin=1.7)

    # ------------------------------------------------------------------ play and PNG
    def toggle_play(self) -> None:
        """Sweep t from 0 to 1 (a second click stops)."""
        self.sweep.toggle()

    def wait_play(self, timeout_s: float = 60.0) -> bool:
        return self.sweep.wait(timeout_s)

    def save_strip_png(self) -> None:
        """Render the strip alone in this client's browser and offer it as a PNG download."""
        if not self.strip.stops:
            self.client.add_notification("No strip yet", "The stops are still being meshed.", color="red")
            return
        width, height = STRIP_PNG_PX
        spacing = self.strip.spacing_m
        view = sc.row_view((N_STOPS / 2) * spacing, aspect=width / height, centre=(0.0, 0.0, 0.15 * spacing))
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
        a, b = self.strip.pair or ("a", "b")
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
