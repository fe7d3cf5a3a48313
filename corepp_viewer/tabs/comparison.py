"""The Comparison tab and its 3D scene: partial cloud, ground truth, CoRe and CoRe++ side by side (or overlaid).

Completions are coloured by each vertex's distance to the ground-truth surface (mm, with a legend) unless
opacity, wireframe or "solid" asks for plain colours. The partial cloud is placed by the recording's true
pose when it has one, else registered to the CoRe++ completion (so it comes with that completion). For a
``corepp predict`` output there is no ground truth: no GT layer, no distance colours.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from corepp.errors import CoreppError
from corepp.records import Frame
from corepp_viewer import scene as sc
from corepp_viewer.frames import FrameResult
from corepp_viewer.nodes import SceneNodes
from corepp_viewer.results import METHOD_TITLES

LAYOUTS = ("side by side", "overlaid")
COLOR_MODES = ("distance to GT", "solid")
SOLID_COLORS = {"gt": (170, 170, 170), "core": (255, 150, 60), "corepp": (70, 140, 230), "latent": (120, 190, 120)}
LAYERS = ("partial", "gt", "core", "corepp")
LAYER_TITLES = {"partial": "Partial cloud", "gt": "Ground truth", "core": "CoRe", "corepp": "CoRe++"}
MAX_CLOUD_POINTS = 40_000


class ComparisonTab:
    """Args: ``client``, ``state``, ``nodes`` (the ``/compare`` root) and ``on_change`` (a control changed:
    the session redraws the selected frame).

    Attributes:
        placement_method: How the partial cloud was placed last (``pose``, ``icp``, ``centroid``, or why not).
    """

    def __init__(self, client: Any, state: Any, nodes: SceneNodes, *, on_change: Callable[[], None]) -> None:
        self.client, self.state, self.nodes = client, state, nodes
        gui, gt = client.gui, state.ground_truth
        self.layer = {k: gui.add_checkbox(LAYER_TITLES[k], initial_value=True, visible=gt or k != "gt")
                      for k in LAYERS}
        self.layout = gui.add_dropdown("Layout", LAYOUTS, initial_value=LAYOUTS[0])
        modes = COLOR_MODES if gt else COLOR_MODES[1:]
        self.color_mode = gui.add_dropdown("Colour", modes, initial_value=modes[0], visible=gt)
        self.opacity = gui.add_slider("Opacity", min=0.1, max=1.0, step=0.05, initial_value=1.0)
        self.wireframe = gui.add_checkbox("Wireframe", initial_value=False)
        if gt:
            gui.add_image(sc.colorbar_image(), label="distance to GT", format="png")
            gui.add_markdown(f"Completion colour = distance of each vertex to the ground-truth surface: 0 mm "
                             f"(blue) to ≥ {sc.DISTANCE_CMAP_MAX_MM:g} mm (red). Opacity < 1 or wireframe draws "
                             "solid colours.")
        self.placement_method = ""
        for handle in (*self.layer.values(), self.layout, self.color_mode, self.opacity, self.wireframe):
            handle.on_update(lambda _: on_change())

    def _slots(self, extent_m: float) -> dict[str, np.ndarray]:
        if self.layout.value == "overlaid":
            return {k: np.zeros(3) for k in LAYERS}
        step = max(0.08, 1.4 * extent_m) * self.nodes.side
        return {"gt": -step, "core": np.zeros(3), "corepp": step, "partial": step}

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
            slots = self._slots(extent)
            top = nodes.up * extent * 0.6
            solid = self.opacity.value < 0.999 or self.wireframe.value or self.color_mode.value == "solid"
            style: dict[str, Any] = {"opacity": self.opacity.value if self.opacity.value < 0.999 else None,
                     "wireframe": bool(self.wireframe.value)}
            if gt is not None:
                nodes.add_mesh("gt", gt, color=SOLID_COLORS["gt"], position=slots["gt"],
                               visible=self.layer["gt"].value, **style)
                nodes.add_label("gt_label", f"ground truth {tuber.volume_ml:.1f} ml" if tuber.volume_ml else
                                "ground truth", position=slots["gt"] + top, visible=self.layer["gt"].value)
            for m in ("core", "corepp"):
                self._draw_completion(m, results.get(m), slots[m], top, solid, style)
            if frame.pose_mesh_to_camera is None and "corepp" not in results:
                return  # registration needs the CoRe++ completion: the cloud comes with it
            self._draw_cloud(frame, results.get("corepp"), slots["partial"])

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

    def _draw_cloud(self, frame: Frame, corepp: FrameResult | None, slot: np.ndarray) -> None:
        st = self.state
        try:
            points, colors = st.frames.partial_cloud(frame)
            target = np.asarray(corepp.mesh.vertices) if corepp is not None and corepp.mesh is not None else None
            pose = st.tuber(frame.tuber_id).pose_canonical_to_camera(frame)  # canonical GT frame -> camera
            placed = sc.place_partial_cloud(points, pose_mesh_to_camera=pose, target_points_m=target)
            pts, cols = sc.subsample(placed.points_m, colors, max_points=MAX_CLOUD_POINTS)
            self.placement_method = placed.method
            self.nodes.add_points("partial", pts, cols, position=slot, visible=self.layer["partial"].value)
        except CoreppError as err:
            self.placement_method = f"none ({err})"
