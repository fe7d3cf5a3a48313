"""One browser client: its tab bar, its tab components, its two 3D scenes and its selection.

A :class:`ClientSession` is made in ``server.on_client_connect``; everything it adds goes through
``client.gui`` and ``client.scene``, so two people looking at different tubers never see each other's
choices. The tab in front decides what the 3D view shows: the Latent tab shows the latent line (and moves
the camera to it), every other tab the comparison of the selected frame (see :mod:`corepp_viewer.tabs` for
why the tab bar is a row of buttons).

Heavy work runs on per-client :class:`~corepp_viewer.workers.LatestWorker` threads (completing a frame here,
meshing a latent in the Latent tab): GUI callbacks only submit the newest request and return. The
Comparison tab's completions are drawn with the star mesher's meshes as soon as they are made and the readout
follows at once; a third worker then swaps in their detailed meshes (:mod:`corepp_viewer.comparison_detail`), so a
readout never waits for one.
"""

from __future__ import annotations

import threading
import time
from typing import Any

import viser

from corepp.records import Frame
from corepp_viewer import scene as sc
from corepp_viewer.comparison_detail import DetailedComparison
from corepp_viewer.events import Event
from corepp_viewer.frames import FrameResult
from corepp_viewer.nodes import SceneNodes, light_scene
from corepp_viewer.state import SharedState
from corepp_viewer.tabs import LATENT_TABS, TAB_NAMES, TabBar
from corepp_viewer.tabs.comparison import ComparisonTab
from corepp_viewer.tabs.frame import FrameTab
from corepp_viewer.tabs.latent import LatentTab
from corepp_viewer.tabs.regions import RegionsTab
from corepp_viewer.tabs.tubers import TubersTab
from corepp_viewer.workers import LatestWorker, Throttle

TABLE_REFRESH_S = 2.0  # the Regions tab and the tuber order redraw at most this often while rows arrive
# Looking slightly right of the middle keeps the side-by-side row clear of the control panel.
COMPARE_VIEW = sc.CameraView(position=(0.06, -0.30, 0.17), look_at=(0.06, 0.0, 0.0))


class ClientSession:
    """The GUI, scenes and selection of one connected browser.

    Args:
        state: The shared dataset, models and caches.
        client: The browser's client (tests use a stand-in with the same ``gui``/``scene``/``camera`` API).
    """

    def __init__(self, state: SharedState, client: viser.ClientHandle) -> None:
        self.state = state
        self.client = client
        self._lock = threading.Lock()
        self.built = False
        self.front = TAB_NAMES[0]
        self._framed: tuple[str, str] = ("", "")  # (tuber, layout) the comparison camera was last framed on
        client.gui.configure_theme(control_width="large")
        light_scene(client)
        self.progress = client.gui.add_progress_bar(state.progress.percent, animated=not state.progress.done)
        self.status = client.gui.add_markdown(self._status_text())
        self.frame_worker = LatestWorker(self._show_frame, name=f"frame-{client.client_id}")
        self.detail = DetailedComparison(state, lambda: self.frame_name, name=f"detail-{client.client_id}")
        self.detail_worker = self.detail.worker
        self._tables = Throttle(self._refresh_tables, lambda: TABLE_REFRESH_S)
        state.bus.subscribe(self._on_state)
        if state.ready:
            self.build()

    def build(self) -> None:
        """Add the tabs (once the dataset is open) and show the first tuber's worst frame."""
        with self._lock:
            if self.built:
                return
            self.built = True
        st, gui = self.state, self.client.gui
        up = st.up_vector()
        self.compare_nodes = SceneNodes(self.client, "/compare", up=up, visible=True)
        self.latent_nodes = SceneNodes(self.client, "/latent", up=up, visible=False)
        self.tabs = TabBar(gui, TAB_NAMES, self._on_front)
        with self.tabs.folders["Tubers"]:
            self.tubers = TubersTab(self.client, st, on_frame=lambda f: self.frame_worker.submit(("frame", f.name)))
        with self.tabs.folders["Frame"]:
            self.frame = FrameTab(self.client, st)
        with self.tabs.folders["Comparison"]:
            self.comparison = ComparisonTab(self.client, st, self.compare_nodes, on_change=self.redraw)
        self.detail.comparison = self.comparison
        with self.tabs.folders["Latent"]:
            self.latent = LatentTab(self.client, st, self.latent_nodes, on_strip=self._on_strip)
        with self.tabs.folders["Regions"]:
            self.regions = RegionsTab(self.client, st)
        self.regions.refresh()
        self.tubers.refresh()

    def close(self) -> None:
        self.state.bus.unsubscribe(self._on_state)
        self._tables.close()
        self.frame_worker.close(join_timeout_s=10.0)
        self.detail_worker.close(join_timeout_s=10.0)
        if self.built:
            self.latent.close()

    def wait_idle(self, timeout_s: float = 60.0) -> bool:
        """Wait until the frame, detail and latent workers are idle (tests call this after setting a value): the
        comparison's detailed meshes are drawn then too."""
        t0 = time.monotonic()

        def left() -> float:
            return max(0.1, timeout_s - (time.monotonic() - t0))

        ok = self.frame_worker.wait_idle(timeout_s) and self.detail_worker.wait_idle(left())
        return ok and (not self.built or self.latent.shape.worker.wait_idle(left()))

    # ------------------------------------------------------------------ the front tab
    def show_tab(self, name: str) -> None:
        """Bring tab ``name`` to the front (as clicking it does)."""
        self.tabs.show(name)

    def _on_front(self, name: str) -> None:
        latent_before = self.front in LATENT_TABS
        self.front = name
        latent = name in LATENT_TABS
        self.compare_nodes.visible = not latent
        self.latent_nodes.visible = latent
        if latent and self.latent.shape.latent_t is None:
            self.latent.request()
        if latent != latent_before:
            self._move_camera(self.latent.home_view(*self._lens()) if latent else
                              self.comparison.home_view(*self._lens()))

    def _on_strip(self) -> None:
        if self.front in LATENT_TABS:  # a new strip: frame it
            self._move_camera(self.latent.home_view(*self._lens()))

    def _lens(self) -> tuple[float, float]:
        """The browser's image aspect (w/h) and vertical field of view (radians), as far as it has said."""
        cam = self.client.camera
        try:
            w, h, fov = cam.image_width, cam.image_height, cam.fov
        except AssertionError:  # viser: no camera message from the browser yet
            w, h, fov = 0, 0, 0.0
        return (w / h if w and h else 16 / 9), (fov or 1.0)

    def _move_camera(self, view: sc.CameraView) -> None:
        try:
            self.client.camera.position = view.position
            self.client.camera.look_at = view.look_at  # after the position: keeps looking at it
        except AssertionError:
            pass  # viser: the browser has not sent its first camera yet; it starts from the initial one

    # ------------------------------------------------------------------ shared state
    def _status_text(self) -> str:
        p, st = self.state.progress, self.state
        notes = [n for n in (st.error, st.results_problem) if n and n not in p.text]
        return f"**Status:** {p.text}" + "".join(f"\n\n**{n}**" for n in notes)

    def _on_state(self, event: Event) -> None:
        if event == "progress":
            self.progress.value = self.state.progress.percent  # type: ignore[misc]
            self.progress.animated = not self.state.progress.done
            self.status.content = self._status_text()
        elif event == "dataset" and not self.built:
            self.build()
        elif event == "table" and self.built:
            self._tables.poke()

    def _refresh_tables(self) -> None:
        """The Regions tab and, when sorted by error, the tuber order and the readout, from the newest table."""
        self.regions.refresh()
        if self.tubers.sort_by.value in ("error", "predicted volume"):
            self.tubers.refresh()
        if self.tubers.readout.stale(self.tubers.frame_name):
            self.redraw()  # the readout now comes from the table

    # ------------------------------------------------------------------ the selected frame
    @property
    def frame_name(self) -> str:
        return self.tubers.frame_name if self.built else ""

    @property
    def tuber_id(self) -> str:
        return self.tubers.tuber_id if self.built else ""

    def redraw(self) -> None:
        """Draw the selected frame again (a control changed, or the table has its row now)."""
        self.frame_worker.submit(("redraw", self.frame_name))

    def _show_frame(self, request: tuple[str, str]) -> None:
        kind, name = request
        st = self.state
        frame: Frame | None = st.frames_by_name.get(name)
        if frame is None:
            return
        if kind == "frame":
            self.tubers.readout.show_computing(frame)
            self.frame.show(frame)
        tuber = st.tuber(frame.tuber_id)
        results: dict[str, FrameResult] = {}
        self.detail.draw(frame, results)  # ground truth and partial cloud at once, completions as they come
        framing = (frame.tuber_id, str(self.comparison.layout.value))
        if self.front not in LATENT_TABS and framing != self._framed:  # another tuber's size, or layout: refit
            self._framed = framing
            self._move_camera(self.comparison.home_view(*self._lens()))
        for m in st.shown_methods():
            if self.frame_name != name:  # a newer frame was asked for: drop this one
                return
            results[m] = st.frames.result(frame, tuber, m)
            if m in ("corepp", "core") and self.frame_name == name:
                self.detail.draw(frame, results)
            if self.frame_name == name:  # method by method: CoRe++'s numbers do not wait for the others
                self.tubers.readout.show(frame, results, self.comparison.placement_method)
        if self.frame_name == name:  # the readout is out: now the detailed meshes
            self.detail.refine(name)

    # ------------------------------------------------------------------ what the tests read
    def visible_nodes(self) -> set[str]:
        """Names of the scene nodes shown (their own flag and their root's)."""
        return self.compare_nodes.visible_names() | self.latent_nodes.visible_names()

    @property
    def labels(self) -> dict[str, str]:
        return {**self.compare_nodes.labels, **self.latent_nodes.labels}

    @property
    def nodes(self) -> dict[str, Any]:
        return {**self.compare_nodes.nodes, **self.latent_nodes.nodes}
