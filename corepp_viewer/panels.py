"""One browser client's GUI and 3D scene: its own selection, its own nodes, shared caches underneath.

A :class:`ClientSession` is made in ``server.on_client_connect``; everything it adds goes through
``client.gui`` and ``client.scene``, so two people looking at different tubers never see each other's
choices. Heavy work (completing a frame, meshing a latent) runs on per-client :class:`LatestWorker` threads:
GUI callbacks only submit the newest request and return, so dragging a slider never builds a backlog and the
last value dragged to is the one shown.

For tests the session exposes what it shows: :meth:`visible_nodes`, :attr:`labels`, :attr:`latent_volume_ml`,
:attr:`frame_name`, :attr:`latencies_ms` and :meth:`wait_idle`.
"""

from __future__ import annotations

import math
import threading
import time
from collections import deque
from typing import TYPE_CHECKING, Any

import numpy as np

from corepp.errors import CoreppError
from corepp_viewer import charts
from corepp_viewer import scene as sc
from corepp_viewer.state import METHOD_TITLES, TABLE_METHODS, FrameResult, LatestWorker, SharedState

if TYPE_CHECKING:  # pragma: no cover
    import viser

SORT_OPTIONS = ("error", "volume", "cultivar", "id")
LAYOUTS = ("side by side", "overlaid")
COLOR_MODES = ("distance to GT", "solid")
SCENE_MODES = ("comparison", "interpolation")
N_STOPS = 7  # the paper's latent-interpolation figure
TABLE_REFRESH_S = 2.0  # the Regions tab and tables redraw at most this often while rows arrive
SOLID_COLORS = {"gt": (170, 170, 170), "core": (255, 150, 60), "corepp": (70, 140, 230), "latent": (120, 190, 120)}
LAYERS = ("partial", "gt", "core", "corepp")
LAYER_TITLES = {"partial": "Partial cloud", "gt": "Ground truth", "core": "CoRe", "corepp": "CoRe++"}


class ClientSession:
    """The GUI, scene and selection of one connected browser.

    Args:
        state: The shared dataset, models and caches.
        client: The viser client.
    """

    def __init__(self, state: SharedState, client: "viser.ClientHandle") -> None:
        self.state = state
        self.client = client
        self._lock = threading.RLock()
        self._suspend = False
        self.built = False
        self.tuber_id: str = ""
        self.frame_name: str = ""
        self.labels: dict[str, str] = {}
        self.nodes: dict[str, Any] = {}
        self.latent_t: float | None = None
        self.latent_volume_ml: float | None = None
        self.latent_mesh_vertices: int = 0
        self.latent_reason: str = ""
        self.latencies_ms: deque[float] = deque(maxlen=1000)  # the newest only: a long session stays bounded
        self.last_download: tuple[str, int] | None = None
        self.placement_method: str = ""
        self._endpoints: tuple[str, str] | None = None
        self._last_chart_update = 0.0
        self.tables_shown_rows = -1  # rows of the table the Regions tab shows (tests wait on it)
        self._tables_timer: threading.Timer | None = None
        self._closed = False
        gui = client.gui
        gui.configure_theme(control_width="large")
        self.progress = gui.add_progress_bar(state.progress.percent, animated=not state.progress.done)
        self.status = gui.add_markdown(self._status_text())
        self.frame_worker = LatestWorker(self._show_frame, name=f"frame-{client.client_id}")
        self.latent_worker = LatestWorker(self._show_latent, name=f"latent-{client.client_id}")
        state.subscribe(self._on_state)
        if state.ready:
            self.build()

    # ------------------------------------------------------------------ lifecycle
    def close(self) -> None:
        self.state.unsubscribe(self._on_state)
        with self._lock:
            self._closed = True
            timer, self._tables_timer = self._tables_timer, None
        if timer is not None:
            timer.cancel()
        self.frame_worker.close(join_timeout_s=10.0)
        self.latent_worker.close(join_timeout_s=10.0)

    def wait_idle(self, timeout_s: float = 60.0) -> bool:
        """Wait until both workers are idle (tests call this after setting a handle's value)."""
        t0 = time.monotonic()
        ok = self.frame_worker.wait_idle(timeout_s)
        return ok and self.latent_worker.wait_idle(max(0.1, timeout_s - (time.monotonic() - t0)))

    def _status_text(self) -> str:
        p, st = self.state.progress, self.state
        notes = [n for n in (st.error, st.results_problem) if n and n not in p.text]
        return f"**Status:** {p.text}" + "".join(f"\n\n**{n}**" for n in notes)

    def _on_state(self, event: str) -> None:
        if event == "progress":
            self.progress.value = self.state.progress.percent
            self.progress.animated = not self.state.progress.done
            self.status.content = self._status_text()
        elif event == "dataset" and not self.built:
            self.build()
        elif event == "table" and self.built:
            self._schedule_tables()
            if self.state.progress.done and self.frame_name:
                self.frame_worker.submit(("redraw", self.frame_name))  # the readout now comes from the table

    # ------------------------------------------------------------------ GUI
    def build(self) -> None:
        """Add the panels (once the dataset is open) and show the worst tuber's worst frame."""
        with self._lock:
            if self.built:
                return
            self.built = True
        from corepp.evaluate import SIZE_LABELS

        gui, st = self.client.gui, self.state
        self.scene_mode = gui.add_dropdown("Scene", SCENE_MODES, initial_value=SCENE_MODES[0])
        self.scene_mode.on_update(lambda _: self._apply_scene_mode())
        tabs = gui.add_tab_group()
        with tabs.add_tab("Tubers"):
            self.sort_by = gui.add_dropdown("Sort by", SORT_OPTIONS, initial_value="error")
            self.cultivar = gui.add_dropdown("Cultivar", ("all", *st.cultivars()), initial_value="all")
            self.size = gui.add_dropdown("Size class", ("all", *SIZE_LABELS), initial_value="all")
            self._tuber_options: dict[str, str] = {}
            labels = self._tuber_labels()
            self.tuber = gui.add_dropdown("Tuber", tuple(labels) or ("(none)",), initial_value=(list(labels) or ["(none)"])[0])
            self.frame_slider = gui.add_slider("Frame", min=0, max=1, step=1, initial_value=0)
            self.frame_info = gui.add_markdown("")
            self.worst_button = gui.add_button("Worst frame")
            with gui.add_folder("Layers"):
                self.layer = {k: gui.add_checkbox(LAYER_TITLES[k], initial_value=True) for k in LAYERS}
                self.layout = gui.add_dropdown("Layout", LAYOUTS, initial_value=LAYOUTS[0])
                self.color_mode = gui.add_dropdown("Colour", COLOR_MODES, initial_value=COLOR_MODES[0])
                self.opacity = gui.add_slider("Opacity", min=0.1, max=1.0, step=0.05, initial_value=1.0)
                self.wireframe = gui.add_checkbox("Wireframe", initial_value=False)
                gui.add_image(sc.colorbar_image(), label="distance to GT", format="png")
                self.legend = gui.add_markdown(
                    f"Completion colour = distance of each vertex to the ground-truth surface: 0 mm (blue) to "
                    f"≥ {sc.DISTANCE_CMAP_MAX_MM:g} mm (red). Opacity < 1 or wireframe draws solid colours.")
            self.metrics = gui.add_markdown("")
            with gui.add_folder("Export"):
                self.export_mesh = gui.add_button("Download CoRe++ mesh (PLY)")
                self.export_csv = gui.add_button("Download results (CSV)")
        with tabs.add_tab("Frame"):
            blank = np.zeros((10, 10, 3), np.uint8)
            self.img_rgb = gui.add_image(blank, label="RGB + mask outline", format="jpeg")
            self.img_depth = gui.add_image(blank, label="depth (colourised)", format="jpeg")
            self.img_net_rgb = gui.add_image(blank, label="network input: RGB", format="jpeg")
            self.img_net_depth = gui.add_image(blank, label="network input: depth", format="jpeg")
            self.frame_notes = gui.add_markdown("")
        with tabs.add_tab("Latent"):
            ids = [t.tuber_id for t in st.tubers]
            by_vol = sorted(st.tubers, key=lambda t: (t.volume_ml if t.volume_ml is not None else math.inf))
            self.end_a = gui.add_dropdown("From tuber", ids, initial_value=by_vol[0].tuber_id)
            self.end_b = gui.add_dropdown("To tuber", ids, initial_value=by_vol[-1].tuber_id)
            self.t_slider = gui.add_slider("t", min=0.0, max=1.0, step=0.01, initial_value=0.5)
            self.stop_slider = gui.add_slider(f"Stop (1-{N_STOPS})", min=1, max=N_STOPS, step=1, initial_value=4)
            self.show_ends = gui.add_checkbox("Show endpoint ground truths", initial_value=True)
            self.latent_info = gui.add_markdown(
                "Endpoints: the CoRe++ latent of each tuber's most central frame (test tubers have no "
                "optimised ground-truth latent). Meshes: the star mesher (about 550 decoder queries), bf16 decoder where this machine "
                "computes bf16 natively.")
            self.latent_readout = gui.add_markdown("")
        with tabs.add_tab("Regions"):
            self.band_plot = gui.add_plotly(charts.band_figure(_empty_bands(), TABLE_METHODS), aspect=1.2)
            self.size_md = gui.add_markdown("")
            self.cultivar_md = gui.add_markdown("")
        # The scene's up is +z; the roots turn the mesh frame's "up" (towards the camera) onto it.
        self.up = st.up_vector()
        wxyz = _quat_to_z(self.up)
        self._compare_root = self.client.scene.add_frame("/compare", show_axes=False, wxyz=wxyz)
        self._latent_root = self.client.scene.add_frame("/latent", show_axes=False, visible=False, wxyz=wxyz)
        self.sort_by.on_update(lambda _: self._refresh_tuber_list())
        self.cultivar.on_update(lambda _: self._refresh_tuber_list())
        self.size.on_update(lambda _: self._refresh_tuber_list())
        self.tuber.on_update(lambda _: self._on_tuber())
        self.frame_slider.on_update(lambda _: self._on_frame_slider())
        self.worst_button.on_click(lambda _: self.select_worst_frame())
        for handle in (*self.layer.values(), self.layout, self.color_mode, self.opacity, self.wireframe):
            handle.on_update(lambda _: self.frame_worker.submit(("redraw", self.frame_name)))
        self.export_mesh.on_click(lambda _: self.download_mesh())
        self.export_csv.on_click(lambda _: self.download_csv())
        self.end_a.on_update(lambda _: self._on_endpoints())
        self.end_b.on_update(lambda _: self._on_endpoints())
        self.t_slider.on_update(lambda _: self.request_latent())
        self.stop_slider.on_update(lambda _: self._on_stop())
        self.show_ends.on_update(lambda _: self._update_endpoint_visibility())
        self._refresh_tables()
        self._on_tuber()

    # ------------------------------------------------------------------ tuber list
    def _tuber_labels(self) -> dict[str, str]:
        summary = self.state.tuber_summary()
        sort = getattr(self, "sort_by", None)
        key = sort.value if sort is not None else "error"
        cult = getattr(self, "cultivar", None)
        size = getattr(self, "size", None)
        if cult is not None and cult.value != "all":
            summary = summary[summary["cultivar"] == cult.value]
        if size is not None and size.value != "all":
            summary = summary[summary["size_class"] == size.value]
        if key == "error":
            summary = summary.sort_values(["abs_error_ml", "tuber_id"], ascending=[False, True], na_position="last")
        elif key == "volume":
            summary = summary.sort_values(["true_volume_ml", "tuber_id"], ascending=[False, True])
        elif key == "cultivar":
            summary = summary.sort_values(["cultivar", "tuber_id"])
        else:
            summary = summary.sort_values("tuber_id")
        labels = {}
        for r in summary.itertuples(index=False):
            err = f" · |err| {r.abs_error_ml:.1f} ml" if math.isfinite(r.abs_error_ml) else ""
            vol = f"{r.true_volume_ml:.0f} ml" if math.isfinite(r.true_volume_ml) else "? ml"
            labels[f"{r.tuber_id} · {r.cultivar or '-'} · {vol}{err}"] = r.tuber_id
        self._tuber_options = labels
        return labels

    def _refresh_tuber_list(self) -> None:
        with self._lock:  # GUI callbacks and the table monitor both re-sort
            self._refresh_tuber_list_locked()

    def _refresh_tuber_list_locked(self) -> None:
        labels = self._tuber_labels()
        options = tuple(labels) or ("(none)",)
        current = self.tuber_id
        keep = next((lab for lab, tid in labels.items() if tid == current), None)
        self._suspend = True
        try:
            self.tuber.options = options
            self.tuber.value = keep or options[0]
        finally:
            self._suspend = False
        if keep is None:
            self._on_tuber()

    def tuber_order(self) -> list[str]:
        """The tuber ids in the dropdown, in order (tests check the worst-first sort)."""
        return list(self._tuber_options.values())

    def select_tuber(self, tuber_id: str) -> None:
        """Select a tuber by id (as picking it in the dropdown does)."""
        label = next(lab for lab, tid in self._tuber_options.items() if tid == tuber_id)
        self.tuber.value = label

    def _on_tuber(self) -> None:
        with self._lock:
            self._on_tuber_locked()

    def _on_tuber_locked(self) -> None:
        if self._suspend:
            return
        tid = self._tuber_options.get(self.tuber.value)
        if tid is None:
            return
        tuber = self.state.tuber(tid)
        self.tuber_id = tid
        names = [f.name for f in tuber.frames]
        worst = self.state.tuber_summary().set_index("tuber_id").loc[tid, "worst_frame"]
        idx = names.index(worst) if worst in names else 0
        self._suspend = True
        try:
            self.frame_slider.max = max(1, len(names) - 1)
            self.frame_slider.disabled = len(names) < 2
            self.frame_slider.value = idx
        finally:
            self._suspend = False
        self._select_frame_index(idx)

    def _on_frame_slider(self) -> None:
        if not self._suspend:
            self._select_frame_index(int(self.frame_slider.value))

    def _select_frame_index(self, idx: int) -> None:
        tuber = self.state.tuber(self.tuber_id)
        idx = int(np.clip(idx, 0, len(tuber.frames) - 1))
        frame = tuber.frames[idx]
        self.frame_info.content = (f"frame **{frame.frame_key}** ({idx + 1} of {len(tuber.frames)}), tuber centre at "
                                   f"row {frame.vertical_px} px")
        self.frame_name = frame.name
        self.frame_worker.submit(("frame", frame.name))

    def select_worst_frame(self) -> None:
        """Jump to the selected tuber's frame with the largest CoRe++ volume error."""
        worst = self.state.tuber_summary().set_index("tuber_id").loc[self.tuber_id, "worst_frame"]
        names = [f.name for f in self.state.tuber(self.tuber_id).frames]
        if worst in names:
            self.frame_slider.value = names.index(worst)

    # ------------------------------------------------------------------ frame view + 3D comparison
    def _show_frame(self, request: tuple[str, str]) -> None:
        kind, name = request
        frame = self.state.frames_by_name.get(name)
        if frame is None:
            return
        if kind == "frame":
            self._show_images(frame)
        results: dict[str, FrameResult] = {}
        self._draw_comparison(frame, results)  # ground truth and partial cloud at once, completions as they come
        for m in TABLE_METHODS:
            if self.frame_name != name:  # a newer frame was asked for: drop this one
                return
            results[m] = self.state.result(frame, m)
            if m in ("corepp", "core") and self.frame_name == name:
                self._draw_comparison(frame, results)
        if self.frame_name != name:
            return
        self._show_metrics(frame, results)

    def _show_images(self, frame) -> None:
        try:
            im = self.state.frame_images(frame)
        except CoreppError as err:
            self.frame_notes.content = f"**cannot read this frame:** {err}"
            return
        self.img_rgb.image = sc.downscale(sc.rgb_with_mask_outline(im.rgb, im.mask))
        self.img_depth.image = sc.downscale(sc.colorize_depth(im.depth_mm))
        try:
            pre = self.state.preprocess(frame, "corepp")
            net_rgb, net_depth = sc.network_input_images(pre.tensor)
            self.img_net_rgb.image, self.img_net_depth.image = net_rgb, net_depth
            notes = "; ".join(pre.warnings)
            self.frame_notes.content = f"preprocess notes: {notes}" if notes else ""
        except CoreppError as err:
            self.frame_notes.content = f"**preprocessing failed:** {err}"

    def _slots(self, extent_m: float) -> dict[str, np.ndarray]:
        step = max(0.08, 1.4 * extent_m)
        if self.layout.value == "overlaid":
            return {k: np.zeros(3) for k in LAYERS}
        return {"gt": np.array([-step, 0, 0]), "core": np.zeros(3), "corepp": np.array([step, 0, 0]),
                "partial": np.array([step, 0, 0])}

    def _draw_comparison(self, frame, results: dict[str, FrameResult]) -> None:
        st, scene = self.state, self.client.scene
        tuber = st.tuber(frame.tuber_id)
        with self._lock, self.client.atomic():
            for name in list(self.nodes):
                if name.startswith("/compare/"):
                    self.nodes.pop(name).remove()
            for key in [k for k in self.labels if k.startswith("/compare/")]:
                self.labels.pop(key)
            try:
                gt = st.gt_mesh(tuber)
                extent = float(np.max(gt.extents))
            except CoreppError:
                gt, extent = None, 0.1
            slots = self._slots(extent)
            top = self.up * extent * 0.6
            solid = self.opacity.value < 0.999 or self.wireframe.value or self.color_mode.value == "solid"
            if gt is not None:
                self._add_mesh("/compare/gt", gt, None, SOLID_COLORS["gt"], slots["gt"], self.layer["gt"].value, True)
                self._add_label("/compare/gt_label", f"ground truth {tuber.volume_ml:.1f} ml" if tuber.volume_ml else
                                "ground truth", slots["gt"] + top, self.layer["gt"].value)
            for m in ("core", "corepp"):
                r = results.get(m)
                visible = self.layer[m].value
                if r is None:
                    self._add_label(f"/compare/{m}_label", f"{METHOD_TITLES[m]}: completing…", slots[m] + top, visible)
                    continue
                if r.mesh is not None:
                    colors = None if solid or r.vertex_distance_mm is None else sc.distance_colors(r.vertex_distance_mm)
                    self._add_mesh(f"/compare/{m}", r.mesh, colors, SOLID_COLORS[m], slots[m], visible, solid)
                text = (f"{METHOD_TITLES[m]} {r.volume_ml:.1f} ml" if r.volume_ml is not None
                        else f"{METHOD_TITLES[m]} failed: {r.reason[:80]}")
                self._add_label(f"/compare/{m}_label", text, slots[m] + top, visible)
            if frame.pose_mesh_to_camera is None and "corepp" not in results:
                return  # registration needs the CoRe++ completion: the cloud comes with it
            try:
                points, colors = st.partial_cloud(frame)
                corepp = results.get("corepp")
                target = np.asarray(corepp.mesh.vertices) if corepp is not None and corepp.mesh is not None else None
                pose = st.tuber(frame.tuber_id).pose_canonical_to_camera(frame)  # canonical GT frame -> camera
                placed = sc.place_partial_cloud(points, pose_mesh_to_camera=pose, target_points_m=target)
                pts, cols = sc.subsample(placed.points_m, colors, max_points=40_000)
                self.placement_method = placed.method
                h = scene.add_point_cloud("/compare/partial", pts.astype(np.float32), cols, point_size=0.001,
                                          precision="float32", position=slots["partial"],
                                          visible=self.layer["partial"].value)
                self.nodes["/compare/partial"] = h
            except CoreppError as err:
                self.placement_method = f"none ({err})"

    def _add_mesh(self, name: str, mesh, colors, solid_rgb, position, visible: bool, solid: bool) -> None:
        import trimesh

        scene = self.client.scene
        v = np.asarray(mesh.vertices, np.float32)
        f = np.asarray(mesh.faces, np.uint32)
        if colors is None or solid:
            h = scene.add_mesh_simple(name, v, f, color=solid_rgb, opacity=self.opacity.value if self.opacity.value < 0.999 else None,
                                      wireframe=bool(self.wireframe.value), position=position, visible=visible)
        else:
            tm = trimesh.Trimesh(v, f, vertex_colors=np.column_stack([colors, np.full(len(colors), 255, np.uint8)]),
                                 process=False)
            h = scene.add_mesh_trimesh(name, tm, position=position, visible=visible)
        self.nodes[name] = h

    def _add_label(self, name: str, text: str, position, visible: bool) -> None:
        self.nodes[name] = self.client.scene.add_label(name, text, position=position, visible=visible,
                                                       anchor="bottom-center")
        self.labels[name] = text

    def _show_metrics(self, frame, results: dict[str, FrameResult]) -> None:
        tuber = self.state.tuber(frame.tuber_id)
        rows: dict[str, dict[str, Any]] = {}
        for m in TABLE_METHODS:
            r = results[m]
            row = self.state.table_row(frame, m)
            if row is not None:
                row = {**row, "source": "results table"}
            else:
                true = tuber.volume_ml
                row = {"status": r.status, "reason": r.reason, "volume_ml": r.volume_ml,
                       "error_ml": (r.volume_ml - true) if (r.volume_ml is not None and true is not None) else math.nan,
                       **r.metrics, **{f"{k}_ms": v for k, v in r.timings_ms.items()}, "source": "computed now"}
            rows[m] = row
        place = {"pose": "by the recording's true pose", "icp": "registered to the CoRe++ completion (ICP)",
                 "centroid": "by centroid only"}.get(self.placement_method, self.placement_method)
        self.metrics.content = (f"**{frame.name}**, true volume "
                                f"{tuber.volume_ml:.1f} ml\n\n" if tuber.volume_ml else f"**{frame.name}**\n\n") + \
            charts.metrics_markdown(rows, tuber.volume_ml) + f"\n\nPartial cloud placed {place}."

    # ------------------------------------------------------------------ latent interpolation
    def _on_endpoints(self) -> None:
        self.request_latent()

    def _on_stop(self) -> None:
        t = (int(self.stop_slider.value) - 1) / (N_STOPS - 1)
        self.t_slider.value = round(t, 4)

    def request_latent(self, t: float | None = None) -> None:
        """Ask for the mesh at ``t``, by default the slider's value *when the worker starts on it*.

        viser runs update callbacks in a thread pool, so two callbacks of one fast drag can finish out of
        order; a value read in the callback could then replace a newer one. Reading the slider when the work
        starts makes the latest value win whatever the order (the submit time is kept for the latency).
        """
        self.latent_worker.submit((None if t is None else float(t), time.perf_counter()))

    def _ensure_endpoints(self) -> tuple[str, str]:
        a, b = self.end_a.value, self.end_b.value
        if self._endpoints != (a, b):
            self._endpoints = (a, b)
            self._draw_endpoints(self.state.tuber(a), self.state.tuber(b))
            self.state.prefill_interpolation(a, b)
        return a, b

    def _draw_endpoints(self, ta, tb) -> None:
        with self._lock:
            for key, tuber, x in (("a", ta, -0.12), ("b", tb, 0.12)):
                try:
                    mesh = self.state.gt_mesh(tuber)
                except CoreppError:
                    continue
                self._add_mesh(f"/latent/gt_{key}", mesh, None, SOLID_COLORS["gt"], np.array([x, 0, 0]),
                               self.show_ends.value, True)
                vol = f" {tuber.volume_ml:.1f} ml" if tuber.volume_ml else ""
                self._add_label(f"/latent/gt_{key}_label", f"{tuber.tuber_id}{vol}", np.array([x, 0, 0]) + 0.05 * self.up,
                                self.show_ends.value)

    def _update_endpoint_visibility(self) -> None:
        with self._lock:
            nodes = list(self.nodes.items())
        for name, h in nodes:
            if name.startswith("/latent/gt_"):
                h.visible = self.show_ends.value

    def _show_latent(self, request: tuple[float | None, float]) -> None:
        t, t_submit = request
        if t is None:
            t = float(self.t_slider.value)
        try:
            a, b = self._ensure_endpoints()
            mesh, volume, reason = self.state.interpolation_mesh(a, b, t)
        except CoreppError as err:
            mesh, volume, reason = None, None, str(err)
        with self._lock, self.client.atomic():
            if mesh is not None:
                self._add_mesh("/latent/mesh", mesh, None, SOLID_COLORS["latent"], np.zeros(3), True, True)
            elif "/latent/mesh" in self.nodes:
                self.nodes.pop("/latent/mesh").remove()
            text = f"t = {t:.2f}: {volume:.1f} ml" if volume is not None else f"t = {t:.2f}: failed ({reason})"
            self._add_label("/latent/label", text, 0.05 * self.up, True)
        self.client.flush()
        latency = (time.perf_counter() - t_submit) * 1000
        self.latencies_ms.append(latency)
        self.latent_t, self.latent_volume_ml, self.latent_reason = t, volume, reason
        self.latent_mesh_vertices = 0 if mesh is None else len(mesh.vertices)
        self.latent_readout.content = f"**{text}** · {latency:.0f} ms from the request to the mesh"

    # ------------------------------------------------------------------ scene mode, tables, export
    def _apply_scene_mode(self) -> None:
        interp = self.scene_mode.value == "interpolation"
        self._compare_root.visible = not interp
        self._latent_root.visible = interp
        if interp and self.latent_t is None:
            self.request_latent()

    def visible_nodes(self) -> set[str]:
        """Names of the scene nodes that are shown (their own flag and their root's)."""
        roots = {"/compare": self._compare_root.visible, "/latent": self._latent_root.visible}
        with self._lock:
            return {n for n, h in self.nodes.items() if h.visible and roots.get("/" + n.split("/")[1], True)}

    def _schedule_tables(self) -> None:
        """Refresh the Regions tab and the tables soon: at most every ``TABLE_REFRESH_S`` while rows arrive,
        and always once after the last row (a trailing refresh), so the page ends on the newest table."""
        with self._lock:
            if self._closed or self._tables_timer is not None:
                return  # the pending refresh will read the newest table
            delay = max(0.0, self._last_chart_update + TABLE_REFRESH_S - time.monotonic())
            self._tables_timer = threading.Timer(delay, self._run_scheduled_tables)
            self._tables_timer.daemon = True
            self._tables_timer.start()

    def _run_scheduled_tables(self) -> None:
        with self._lock:
            self._tables_timer = None
            self._last_chart_update = time.monotonic()
            if self._closed:
                return
        try:
            self._refresh_tables()
        except Exception:  # noqa: BLE001 - a client that went away; the console gets the details
            import traceback

            traceback.print_exc()

    def _refresh_tables(self) -> None:
        """The band chart, size classes and cultivars from the table so far (the tuber order too)."""
        st = self.state
        table = st.table
        if table is None:
            self.size_md.content = "*Size classes and cultivars appear as the evaluation finishes frames.*"
            return
        tables = st.region_tables()
        n, total = st.frames_evaluated(), len(st.frames_by_name)
        live = "" if st.table_complete else f"*{n} of {total} frames evaluated so far; this tab fills in as rows arrive.*\n\n"
        if tables is None:
            self.size_md.content = live + "*The region tables cannot be made from these rows yet.*"
            return
        self.band_plot.figure = charts.band_figure(tables["bands"], TABLE_METHODS)
        best = charts.best_band(tables["bands"])
        self.size_md.content = (f"{live}**Best CoRe++ band:** {best or '–'} ({n} frames evaluated)\n\n"
                                "**Size classes**\n\n"
                                + charts.group_markdown(tables["size_classes"], "size_classes", TABLE_METHODS))
        self.cultivar_md.content = "**Cultivars**\n\n" + charts.group_markdown(tables["cultivars"], "cultivars",
                                                                               TABLE_METHODS)
        self.tables_shown_rows = st.rows_read
        if self.sort_by.value == "error":
            self._refresh_tuber_list()

    def download_mesh(self) -> None:
        """Send the selected frame's CoRe++ completion as PLY."""
        frame = self.state.frames_by_name.get(self.frame_name)
        r = self.state.results.peek((self.frame_name, "corepp")) if frame else None
        if r is None or r.mesh is None:
            self.client.add_notification("No completion", "This frame has no CoRe++ mesh (yet).", color="red")
            return
        data = sc.mesh_ply_bytes(r.mesh)
        name = f"{self.frame_name}_corepp.ply"
        self.client.send_file_download(name, data)
        self.last_download = (name, len(data))

    def download_csv(self) -> None:
        """Send the results table (as far as it is computed) as CSV."""
        table = self.state.table
        if table is None:
            self.client.add_notification("No results yet", "The evaluation has not written any rows yet.", color="red")
            return
        data = table.to_csv(index=False).encode()
        self.client.send_file_download("corepp_results.csv", data)
        self.last_download = ("corepp_results.csv", len(data))


def _quat_to_z(up: np.ndarray) -> tuple[float, float, float, float]:
    """The rotation (wxyz) that turns the unit vector ``up`` onto +z."""
    u = np.asarray(up, np.float64) / np.linalg.norm(up)
    z = np.array([0.0, 0.0, 1.0])
    d = float(u @ z)
    if d > 1 - 1e-9:
        return (1.0, 0.0, 0.0, 0.0)
    if d < -1 + 1e-9:
        return (0.0, 1.0, 0.0, 0.0)  # half a turn about x keeps the side-by-side axis (x) in place
    axis = np.cross(u, z)
    axis /= np.linalg.norm(axis)
    half = np.arccos(d) / 2
    return (float(np.cos(half)), *(float(v) for v in np.sin(half) * axis))


def _empty_bands():
    import pandas as pd

    from corepp.evaluate import BAND_LABELS

    return pd.DataFrame({"band": list(BAND_LABELS), "n_frames": [0] * len(BAND_LABELS)})


class HeadlessClient:
    """A stand-in for ``viser.ClientHandle`` that draws into the server's shared GUI and scene.

    Lets a :class:`ClientSession` run without a browser (in-process tests, scripted screenshots): the same
    code path, with notifications and downloads recorded instead of sent to one browser.
    """

    client_id = -1

    def __init__(self, server: "viser.ViserServer") -> None:
        self.server = server
        self.gui = server.gui
        self.scene = server.scene
        self.camera = server.initial_camera
        self.notifications: list[tuple[str, str]] = []
        self.downloads: list[tuple[str, bytes]] = []

    def atomic(self):
        return self.server.atomic()

    def flush(self) -> None:
        self.server.flush()

    def add_notification(self, title: str, body: str, **_: Any) -> None:
        self.notifications.append((title, body))

    def send_file_download(self, filename: str, content: bytes, **_: Any) -> None:
        self.downloads.append((filename, content))
        self.server.send_file_download(filename, content)
