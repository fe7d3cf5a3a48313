"""One client's 3D nodes under one root frame: what was added, what is shown, and the label texts.

Each scene (the comparison, the latent line) is a root frame of the client's scene; the tab in front shows
its root and hides the others. The root turns the mesh frame's "up" (towards the camera) onto the scene's +z,
so positions here are given in the mesh frame, with :attr:`SceneNodes.side` (the mesh-frame direction that is
the screen's left-to-right) for side-by-side rows and :attr:`SceneNodes.up` for labels above shapes.
"""

from __future__ import annotations

import threading
from typing import Any

import numpy as np
import trimesh
import viser

from corepp_viewer import scene as sc

# A hemisphere light from the scene's +z (the mesh frame's up) fills the undersides that the environment map
# lit before (see :func:`light_scene`).
FILL_SKY_RGB = (255, 255, 255)
FILL_GROUND_RGB = (110, 110, 120)
FILL_INTENSITY = 1.6
LABEL_SCALE = 1.5  # labels in the 3D view, times viser's screen-space default (readable at 1400x860)
# The material of a mesh with per-vertex colours, as viser's own solid meshes have it (three.js
# MeshStandardMaterial: metalness 0, roughness 1). A glTF mesh without a material gets glTF's default, which is
# fully metallic: with no environment map a metal gets no diffuse or fill light, so distance colours rendered
# almost black, and the near-zero distances on the undersides read as "0 mm".
VERTEX_COLOR_METALNESS = 0.0
VERTEX_COLOR_ROUGHNESS = 1.0


def light_scene(client: viser.ClientHandle) -> None:
    """Light ``client``'s scene so that a browser without a GPU can draw it at interactive rates.

    With viser's defaults, a browser drawing with software GL (headless Chromium's SwiftShader) took about
    twice as long per frame of the Latent tab (``benchmarks/slider_latency.py``): the main light casts shadows
    through three 1024² cascades, redrawn every frame, and the image-based environment map is sampled per
    pixel. Here the directional lights
    stay, without shadows (meshes neither cast nor receive any, see :meth:`SceneNodes.add_mesh`), and a
    hemisphere light replaces the environment map's fill, so undersides are grey rather than black.
    """
    client.scene.configure_default_lights(True, cast_shadow=False)
    client.scene.configure_environment_map(None)
    client.scene.add_light_hemisphere("/lights/fill", sky_color=FILL_SKY_RGB, ground_color=FILL_GROUND_RGB,
                                      intensity=FILL_INTENSITY, position=(0.0, 0.0, 1.0))


def vertex_colored_mesh(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray) -> trimesh.Trimesh:
    """A mesh carrying ``colors`` (Nx3 uint8) per vertex with a non-metallic material (see
    :data:`VERTEX_COLOR_METALNESS`) and smooth vertex normals, as ``add_mesh_trimesh`` sends it (GLB)."""
    rgba = np.column_stack([colors, np.full(len(colors), 255, np.uint8)]).astype(np.uint8)
    material = trimesh.visual.material.PBRMaterial(baseColorFactor=[255, 255, 255, 255],
                                                   metallicFactor=VERTEX_COLOR_METALNESS,
                                                   roughnessFactor=VERTEX_COLOR_ROUGHNESS)
    visual = trimesh.visual.TextureVisuals(material=material)
    visual.vertex_attributes["color"] = rgba
    mesh = trimesh.Trimesh(vertices, faces, visual=visual, process=False)
    _ = mesh.vertex_normals  # cached normals are exported: smooth shading, as the solid meshes get
    return mesh


class SceneNodes:
    """Nodes under the root ``name`` of ``client``'s scene.

    Args:
        client: The browser's client (tests use a stand-in with its ``scene``).
        name: The root's name, e.g. ``/compare``.
        up: The mesh frame's up (towards the camera).
        visible: Whether the root is shown at first.
    """

    def __init__(self, client: viser.ClientHandle, name: str, *, up: np.ndarray, visible: bool) -> None:
        self.client = client
        self.name = name
        self.up = np.asarray(up, np.float64)
        wxyz = sc.quat_to_z(self.up)
        self.side = sc.rotation_matrix(wxyz).T @ np.array([1.0, 0.0, 0.0])  # mesh-frame direction of screen x
        self.root = client.scene.add_frame(name, show_axes=False, wxyz=wxyz, visible=visible)
        self.nodes: dict[str, Any] = {}
        self.labels: dict[str, str] = {}
        self._lock = threading.RLock()

    @property
    def visible(self) -> bool:
        return bool(self.root.visible)

    @visible.setter
    def visible(self, value: bool) -> None:
        self.root.visible = value

    def add_mesh(self, name: str, mesh: trimesh.Trimesh, *, color: tuple[int, int, int], position: np.ndarray,
                 visible: bool = True, vertex_colors: np.ndarray | None = None, opacity: float | None = None,
                 wireframe: bool = False) -> None:
        """A mesh in one colour, or with per-vertex colours (``vertex_colors``, Nx3 uint8), without shadows
        (:func:`light_scene`)."""
        v = np.asarray(mesh.vertices, np.float32)
        f = np.asarray(mesh.faces, np.uint32)
        scene = self.client.scene
        full = f"{self.name}/{name}"
        h: viser.SceneNodeHandle
        if vertex_colors is None:
            h = scene.add_mesh_simple(full, v, f, color=color, opacity=opacity, wireframe=wireframe,
                                      position=position, visible=visible, cast_shadow=False, receive_shadow=False)
        else:
            h = scene.add_mesh_trimesh(full, vertex_colored_mesh(v, f, vertex_colors),
                                       position=position, visible=visible, cast_shadow=False, receive_shadow=False)
        with self._lock:
            self.nodes[full] = h

    def add_points(self, name: str, points_m: np.ndarray, colors: np.ndarray, *, position: np.ndarray,
                   visible: bool = True, point_size_m: float = 0.001) -> None:
        full = f"{self.name}/{name}"
        h = self.client.scene.add_point_cloud(full, np.asarray(points_m, np.float32), colors, point_size=point_size_m,
                                              precision="float32", position=position, visible=visible)
        with self._lock:
            self.nodes[full] = h

    def add_label(self, name: str, text: str, *, position: np.ndarray, visible: bool = True) -> None:
        full = f"{self.name}/{name}"
        h = self.client.scene.add_label(full, text, position=position, visible=visible, anchor="bottom-center",
                                        font_screen_scale=LABEL_SCALE)
        with self._lock:
            self.nodes[full] = h
            self.labels[full] = text

    def remove(self, prefix: str = "") -> None:
        """Remove the nodes whose name (below the root) starts with ``prefix`` (all by default)."""
        start = f"{self.name}/{prefix}"
        with self._lock:
            names = [n for n in self.nodes if n.startswith(start)]
            handles = [self.nodes.pop(n) for n in names]
            for n in names:
                self.labels.pop(n, None)
        for h in handles:
            h.remove()

    def set_visible(self, prefix: str, visible: bool) -> None:
        start = f"{self.name}/{prefix}"
        with self._lock:
            handles = [h for n, h in self.nodes.items() if n.startswith(start)]
        for h in handles:
            h.visible = visible

    def visible_names(self) -> set[str]:
        """Names of the nodes shown (their own flag and the root's)."""
        if not self.visible:
            return set()
        with self._lock:
            return {n for n, h in self.nodes.items() if h.visible}
