"""The Comparison tab and its 3D scene: partial cloud, ground truth, CoRe and CoRe++ side by side (or overlaid).

Completions are coloured by each vertex's distance to the ground-truth surface (mm, with a legend) unless
opacity, wireframe or "solid" asks for plain colours. The partial cloud is placed by the recording's true
pose when it has one, else registered to the CoRe++ completion (so it comes with that completion). For a
``corepp predict`` output there is no ground truth: no GT layer, no distance colours.

Each completion is drawn first with the star mesher's mesh and then, once the session's detail worker has made
it, with its detailed mesh (:mod:`corepp_viewer.detail`; its distance colours recomputed); the panel says
"refining…" meanwhile. The labels' volumes are the star mesher's throughout.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
import viser

from corepp.errors import CoreppError
from corepp.records import Frame, Tuber
from corepp_viewer import scene as sc
from corepp_viewer.frames import FrameCache, FrameResult
from corepp_viewer.nodes import SceneNodes
from corepp_viewer.results import METHOD_TITLES

LAYOUTS = ("side by side", "overlaid")
COLOR_MODES = ("distance to GT", "solid")
SOLID_COLORS = {"gt": (170, 170, 170), "core": (255, 150, 60), "corepp": (70, 140, 230), "latent": (120, 190, 120)}
LAYERS = ("partial", "gt", "core", "corepp")
LAYER_TITLES = {"partial": "Partial cloud", "gt": "Ground truth", "core": "CoRe", "corepp": "CoRe++"}
MAX_CLOUD_POINTS = 40_000


class ComparisonState(Protocol):
    """What the Comparison tab reads from the shared state: ground truth or not, the tubers, the frame cache
    (ground-truth meshes, partial clouds) and the methods shown."""

    @property
    def ground_truth(self) -> bool: ...

    @property
    def frames(self) -> FrameCache: ...

    def tuber(self, tuber_id: str) -> Tuber: ...

    def shown_methods(self) -> tuple[str, ...]: ...


class ComparisonTab:
    """Args: ``client``, ``state``, ``nodes`` (the ``/compare`` root) and ``on_change`` (a control changed:
    the session redraws the selected frame).

    Attributes:
        placement_method: How the partial cloud was placed last (``pose``, ``icp``, ``centroid``, or why not).
    """

    def __init__(self, client: viser.ClientHandle, state: ComparisonState, nodes: SceneNodes, *,
                 on_change: Callable[[], None]) -> None:
        self.client, self.state, self.nodes = client, state, nodes
        gui, gt = client.gui, state.ground_truth
        self.layer = {k: gui.add_checkbox(LAYER_TITLES[k], initial_value=True, visible=gt or k != "gt")
                      for k in LAYERS}
        self.layout = gui.add_dropdown("Layout", LAYOUTS, initial_value=LAYOUTS[0])
        modes = COLOR_MODES if gt else COLOR_MODES[1:]
        self.color_mode = gui.add_dropdown("Colour", modes, initial_value=modes[0], visible=gt)
        self.opacity = gui.add_slider("Opacity", min=0.1, max=1.0, step=0.05, initial_value=1.0)
        self.wireframe = gui.add_checkbox("Wireframe", initial_value=False)
        # The legend, shown only while the completions are drawn in distance colours (see :meth:`distance_colored`).
        self.legend = gui.add_image(sc.colorbar_image(), label="distance to GT (mm)", format="png", visible=gt)
        self.legend_text = gui.add_markdown(
            f"Completion colour = distance of each vertex to the ground-truth surface, in mm: blue = 0 to dark red "
            f"= {sc.DISTANCE_CMAP_MAX_MM:g} or more.", visible=gt)
        self.solid_note = gui.add_markdown("Solid colours: opacity < 1, wireframe or \"solid\" draws the "
                                           "completions in one colour each.", visible=False)
        self.detail_md = gui.add_markdown("")  # which completions are still being refined (:meth:`show_refinement`)
        self.placement_method = ""
        self.extent_m = 0.1
        controls: tuple[viser.GuiInputHandle[Any], ...] = (*self.layer.values(), self.layout, self.color_mode,
                                                            self.opacity, self.wireframe)
        for handle in controls:
            handle.on_update(lambda _: on_change())
        for handle in (self.color_mode, self.opacity, self.wireframe):
            handle.on_update(lambda _: self._show_legend())

    def distance_colored(self) -> bool:
        """Whether completions are drawn in distance-to-GT colours now (else solid colours, and no legend)."""
        return bool(self.state.ground_truth and self.opacity.value >= 0.999 and not self.wireframe.value
                    and self.color_mode.value != "solid")

    def _show_legend(self) -> None:
        shown = self.distance_colored()
        self.legend.visible = self.legend_text.visible = shown
        self.solid_note.visible = bool(self.state.ground_truth) and not shown

    def show_refinement(self, results: dict[str, FrameResult], refining: list[str]) -> None:
        """Say which completion meshes in ``results`` (as drawn) are still being refined (``refining``), which
        are detailed and which stay the star mesher's (and why)."""
        title = METHOD_TITLES
        if refining:
            names = ", ".join(title[m] for m in refining)
            self.detail_md.content = f"*refining… {names}: star meshes meanwhile (the volumes stay)*"
            return
        detailed = [title[m] for m in ("core", "corepp") if m in results and results[m].detail]
        kept = [f"{title[m]}: {results[m].reason}" for m in ("core", "corepp")
                if m in results and not results[m].detail and "detailed mesh failed" in results[m].reason]
        lines = []
        if detailed:
            lines.append(f"Detailed meshes ({', '.join(detailed)}): the adaptive grid mesher, at most "
                         f"{sc.DISPLAY_MAX_FACES:,} triangles; volumes and metrics from the star mesher.")
        lines += kept
        self.detail_md.content = "\n\n".join(lines)

    def slot_order(self) -> tuple[str, ...]:
        """The layers left to right side by side: each has its own slot, so the partial cloud hides nothing."""
        return ("partial", "gt", "core", "corepp") if self.state.ground_truth else ("partial", "core", "corepp")

    def _slots(self, extent_m: float) -> dict[str, np.ndarray]:
        if self.layout.value == "overlaid":
            return {k: np.zeros(3) for k in LAYERS}
        order = self.slot_order()
        step = self.step_m(extent_m)
        slots = {k: (i - (len(order) - 1) / 2) * step * self.nodes.side for i, k in enumerate(order)}
        return {k: slots.get(k, np.zeros(3)) for k in LAYERS}

    @staticmethod
    def step_m(extent_m: float) -> float:
        """Distance between neighbouring slots side by side: the largest extent and a gap."""
        return max(0.06, 1.25 * extent_m)

    def home_view(self, aspect: float, fov_rad: float) -> sc.CameraView:
        """A camera framing the row of the last drawn frame (world coordinates: the row runs along x) so that
        it fills the window's left part (the control panel floats over the right ~30 %)."""
        n = len(self.slot_order()) if self.layout.value != "overlaid" else 1
        half = 0.5 * n * self.step_m(self.extent_m)
        return sc.row_view(half, aspect=aspect, fov_rad=fov_rad, centre=(0.4 * half, 0.0, 0.0), margin=1.75,
                           elevation=0.5)

    def draw(self, frame: Frame, results: dict[str, FrameResult]) -> None:
        """Draw ``frame``: ground truth and partial cloud at once, each completion in ``results`` so far."""
        st, nodes = self.state, self.nodes
        tuber = st.tuber(frame.tuber_id)
        with self.client.atomic():
            nodes.remove()
            try:
                gt = st.frames.gt_display_mesh(tuber)
                extent = float(np.max(gt.extents))
            except CoreppError:
                gt, extent = None, 0.1
            self.extent_m = extent
            slots = self._slots(extent)
            top = nodes.up * extent * 0.6
            solid = not self.distance_colored()
            style: dict[str, Any] = {"opacity": self.opacity.value if self.opacity.value < 0.999 else None,
                     "wireframe": bool(self.wireframe.value)}
            if gt is not None:
                nodes.add_mesh("gt", gt, color=SOLID_COLORS["gt"], position=slots["gt"],
                               visible=self.layer["gt"].value, **style)
                nodes.add_label("gt_label", f"ground truth {tuber.volume_ml:.1f} ml" if tuber.volume_ml else
                                "ground truth", position=slots["gt"] + top, visible=self.layer["gt"].value)
            shown = self.state.shown_methods()
            for m in ("core", "corepp"):
                if m in shown:
                    self._draw_completion(m, results.get(m), slots[m], top, solid, style)
                else:  # a prediction without this method: said, not "completing…" for ever
                    nodes.add_label(f"{m}_label", f"{METHOD_TITLES[m]}: not in this prediction",
                                    position=slots[m] + top, visible=self.layer[m].value)
            if frame.pose_mesh_to_camera is None and "corepp" not in results:
                return  # registration needs the CoRe++ completion: the cloud comes with it
            self._draw_cloud(frame, results.get("corepp"), slots["partial"], top)

    def _draw_completion(self, m: str, r: FrameResult | None, slot: np.ndarray, top: np.ndarray, solid: bool,
                         style: dict[str, Any]) -> None:
        visible = self.layer[m].value
        if r is None:
            self.nodes.add_label(f"{m}_label", f"{METHOD_TITLES[m]}: completing…", position=slot + top, visible=visible)
            return
        if r.mesh is not None:
            colors = None if solid or r.vertex_distance_mm is None else sc.distance_colors(r.vertex_distance_mm)
            if colors is None:
                self.nodes.add_mesh(m, r.mesh, color=SOLID_COLORS[m], position=slot, visible=visible, **style)
            else:
                self.nodes.add_mesh(m, r.mesh, color=SOLID_COLORS[m], position=slot, visible=visible,
                                    vertex_colors=colors)
        text = (f"{METHOD_TITLES[m]} {r.volume_ml:.1f} ml" if r.volume_ml is not None
                else f"{METHOD_TITLES[m]} failed: {r.reason[:80]}")
        self.nodes.add_label(f"{m}_label", text, position=slot + top, visible=visible)

    def _draw_cloud(self, frame: Frame, corepp: FrameResult | None, slot: np.ndarray, top: np.ndarray) -> None:
        st = self.state
        try:
            points, colors = st.frames.partial_cloud(frame)
            target = np.asarray(corepp.mesh.vertices) if corepp is not None and corepp.mesh is not None else None
            pose = st.tuber(frame.tuber_id).pose_canonical_to_camera(frame)  # canonical GT frame -> camera
            placed = sc.place_partial_cloud(points, pose_mesh_to_camera=pose, target_points_m=target)
            pts, cols = sc.subsample(placed.points_m, colors, max_points=MAX_CLOUD_POINTS)
            self.placement_method = placed.method
            self.nodes.add_points("partial", pts, cols, position=slot, visible=self.layer["partial"].value)
            if self.layout.value != "overlaid":
                self.nodes.add_label("partial_label", f"partial cloud ({len(points):,} points)", position=slot + top,
                                     visible=self.layer["partial"].value)
        except CoreppError as err:
            self.placement_method = f"none ({err})"
