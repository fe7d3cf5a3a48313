"""Pure array helpers behind the viewer's images and 3D scene (no viser here, so each is testable alone).

Images: the mask outline on the RGB frame, the colourised depth, the network input's RGB and depth parts and
a colourbar; all ``HxWx3 uint8`` because that is what ``gui.add_image`` takes, downscaled before they go on
the wire (a 1280x720 PNG per slider step would stall the page).

Geometry: per-vertex distance of a completion to the ground truth (mm) and its colours, the partial cloud
moved into the mesh frame (by the recording's true pose, or by centroid + ICP registration when there is
none) and PLY bytes for the download button.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from typing import Literal, overload

import cv2
import numpy as np
import open3d as o3d
import trimesh
from scipy.spatial import cKDTree

# Triangles of a mesh as drawn. A browser without a GPU (software GL, e.g. SwiftShader) draws a scene at a cost
# proportional to its triangles, whatever the window size; a scanned ground truth has 30-150k. 5,120 is the
# star mesher's own display mesh, so a decimated ground truth looks as detailed as a completion beside it.
DISPLAY_MAX_FACES = 5_120

# Distances at or above this many millimetres get the colormap's last colour (the legend says so).
DISTANCE_CMAP_MAX_MM = 10.0
DISTANCE_TICKS_MM = (0.0, 2.0, 4.0, 6.0, 8.0, 10.0)  # the legend's ticks
_CMAP = cv2.COLORMAP_TURBO
# Distance colours use turbo from this index up: turbo's first tenth is a near-black violet, which on a shaded
# mesh reads as a shadow rather than as "0 mm". From here 0 mm is blue, as the legend says.
_DISTANCE_CMAP_START = 28


def downscale(image: np.ndarray, *, max_width_px: int = 480) -> np.ndarray:
    """``image`` shrunk (area interpolation) so that it is at most ``max_width_px`` wide."""
    h, w = image.shape[:2]
    if w <= max_width_px:
        return image
    scale = max_width_px / w
    return cv2.resize(image, (max_width_px, max(1, round(h * scale))), interpolation=cv2.INTER_AREA)


def rgb_with_mask_outline(rgb: np.ndarray, mask: np.ndarray, *, color: tuple[int, int, int] = (0, 255, 0),
                          thickness_px: int = 3) -> np.ndarray:
    """The RGB frame with the tuber mask's outline drawn on it (HxWx3 uint8)."""
    out = np.ascontiguousarray(rgb[..., :3], dtype=np.uint8).copy()
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
    cv2.drawContours(out, contours, -1, color, thickness_px)
    return out


def colorize(values: np.ndarray, *, valid: np.ndarray | None = None, lo: float | None = None,
             hi: float | None = None) -> np.ndarray:
    """A scalar image through the turbo colormap (HxWx3 uint8 RGB); invalid pixels black.

    ``lo``/``hi`` default to the 1st/99th percentile of the valid values, so one hot pixel does not wash
    the picture out.
    """
    v = np.asarray(values, dtype=np.float64)
    ok = np.isfinite(v) if valid is None else (valid & np.isfinite(v))
    if not ok.any():
        return np.zeros((*v.shape, 3), np.uint8)
    lo = float(np.percentile(v[ok], 1)) if lo is None else lo
    hi = float(np.percentile(v[ok], 99)) if hi is None else hi
    scaled = np.clip((v - lo) / max(hi - lo, 1e-9), 0, 1)
    img = cv2.applyColorMap((scaled * 255).astype(np.uint8), _CMAP)[..., ::-1]
    img = np.ascontiguousarray(img)
    img[~ok] = 0
    return img


def colorize_depth(depth_mm: np.ndarray) -> np.ndarray:
    """Depth in mm (0 = none) as a colour image; near is blue, far is red."""
    d = np.asarray(depth_mm)
    return colorize(d.astype(np.float64), valid=d > 0)


def network_input_images(tensor: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The 4xSxS network input as two SxSx3 uint8 images: its RGB part and its (colourised) depth part."""
    t = np.asarray(tensor, dtype=np.float32)
    rgb = (np.clip(np.transpose(t[:3], (1, 2, 0)), 0, 1) * 255).astype(np.uint8)
    depth = t[3]
    valid = depth != 0
    return np.ascontiguousarray(rgb), colorize(depth, valid=valid if valid.any() else None)


def _distance_index(distances_mm: np.ndarray, max_mm: float) -> np.ndarray:
    scaled = np.clip(np.asarray(distances_mm, dtype=np.float64) / max_mm, 0, 1)
    return np.round(_DISTANCE_CMAP_START + scaled * (255 - _DISTANCE_CMAP_START)).astype(np.uint8)


def colorbar_image(*, max_mm: float = DISTANCE_CMAP_MAX_MM, ticks_mm: tuple[float, ...] = DISTANCE_TICKS_MM,
                   width_px: int = 320, bar_px: int = 18) -> np.ndarray:
    """The distance legend: a horizontal strip of the distance colours, 0 mm (left) to ``max_mm`` (right),
    with a tick and its label in mm under each of ``ticks_mm`` (the last one reads "≥ max")."""
    pad = 14  # room for the first and last labels
    inner = width_px - 2 * pad
    ramp = np.tile(_distance_index(np.linspace(0, max_mm, inner), max_mm), (bar_px, 1))
    out = np.full((bar_px + 22, width_px, 3), 255, np.uint8)
    out[:bar_px, pad:pad + inner] = cv2.applyColorMap(ramp, _CMAP)[..., ::-1]
    for tick in ticks_mm:
        x = pad + round(tick / max_mm * (inner - 1))
        out[bar_px:bar_px + 4, max(0, x - 1):x + 1] = 0
        text = f"{tick:g}" + ("+" if tick >= max_mm else "")
        (w, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        cv2.putText(out, text, (int(np.clip(x - w // 2, 0, width_px - w)), bar_px + 17), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.ascontiguousarray(out)


def distance_colors(distances_mm: np.ndarray, *, max_mm: float = DISTANCE_CMAP_MAX_MM) -> np.ndarray:
    """Nx3 uint8 colours of distances (0 = blue ... ``max_mm`` and above = dark red)."""
    idx = _distance_index(np.asarray(distances_mm).reshape(-1), max_mm)
    return cv2.applyColorMap(idx[:, None], _CMAP)[:, 0, ::-1].copy()


def depth_colorbar(lo_mm: float, hi_mm: float, *, width_px: int = 320, bar_px: int = 14) -> np.ndarray:
    """The depth images' legend: the turbo ramp of :func:`colorize_depth` from ``lo_mm`` (near, left) to
    ``hi_mm`` (far, right), its ends and middle labelled in mm."""
    pad = 24
    inner = width_px - 2 * pad
    ramp = np.tile(np.linspace(0, 255, inner).astype(np.uint8), (bar_px, 1))
    out = np.full((bar_px + 22, width_px, 3), 255, np.uint8)
    out[:bar_px, pad:pad + inner] = cv2.applyColorMap(ramp, _CMAP)[..., ::-1]
    for frac in (0.0, 0.5, 1.0):
        x = pad + round(frac * (inner - 1))
        out[bar_px:bar_px + 4, max(0, x - 1):x + 1] = 0
        text = f"{lo_mm + frac * (hi_mm - lo_mm):.0f}" + (" mm" if frac == 1.0 else "")
        (w, _), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.4, 1)
        cv2.putText(out, text, (int(np.clip(x - w // 2, 0, width_px - w)), bar_px + 17), cv2.FONT_HERSHEY_SIMPLEX,
                    0.4, (0, 0, 0), 1, cv2.LINE_AA)
    return np.ascontiguousarray(out)


def depth_range_mm(depth_mm: np.ndarray) -> tuple[float, float]:
    """The depths :func:`colorize_depth` spans: the 1st and 99th percentile of the valid (> 0) pixels."""
    d = np.asarray(depth_mm, np.float64)
    valid = d[d > 0]
    if not len(valid):
        return 0.0, 0.0
    return float(np.percentile(valid, 1)), float(np.percentile(valid, 99))


def display_mesh(mesh: trimesh.Trimesh, *, max_faces: int | None = None) -> trimesh.Trimesh:
    """``mesh`` as drawn: itself when it has at most ``max_faces`` (default :data:`DISPLAY_MAX_FACES`)
    triangles, else a quadric-error decimation to about that many (open3d). For the eye only: volumes and
    distances are computed on the full mesh."""
    max_faces = DISPLAY_MAX_FACES if max_faces is None else max_faces
    if len(mesh.faces) <= max_faces:
        return mesh
    full = o3d.geometry.TriangleMesh(o3d.utility.Vector3dVector(np.asarray(mesh.vertices, np.float64)),
                                     o3d.utility.Vector3iVector(np.asarray(mesh.faces, np.int32)))
    small = full.simplify_quadric_decimation(target_number_of_triangles=max_faces)
    out = trimesh.Trimesh(np.asarray(small.vertices), np.asarray(small.triangles), process=False)
    out.remove_unreferenced_vertices()
    return out


def vertex_distances_mm(vertices_m: np.ndarray, gt_points_m: np.ndarray) -> np.ndarray:
    """Distance of each vertex to the nearest ground-truth surface point, in millimetres."""
    dist, _ = cKDTree(np.asarray(gt_points_m, dtype=np.float64)).query(np.asarray(vertices_m, dtype=np.float64))
    return dist * 1000.0


def vertex_distances_to_surface_mm(vertices_m: np.ndarray, surface: trimesh.Trimesh) -> np.ndarray:
    """Distance of each vertex to the nearest point of the ``surface`` mesh (its triangles, not its vertices),
    in millimetres: the distance colours. Against a sampled cloud instead, each vertex measured to the nearest
    sample, and the spacing of the samples (~1 mm) drew rings of false distance over a good completion."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(np.asarray(surface.vertices, np.float32)),
                        o3d.core.Tensor(np.asarray(surface.faces, np.uint32)))
    query = o3d.core.Tensor(np.asarray(vertices_m, np.float32))
    return scene.compute_distance(query).numpy().astype(np.float64) * 1000.0


def transform_points(points_m: np.ndarray, matrix: np.ndarray) -> np.ndarray:
    """Apply a 4x4 rigid transform to Nx3 points."""
    p = np.asarray(points_m, dtype=np.float64)
    return p @ matrix[:3, :3].T + matrix[:3, 3]


@dataclass(frozen=True)
class Placement:
    """How the partial cloud was put into the mesh frame.

    Attributes:
        points_m: Nx3 cloud in the mesh frame.
        method: ``"pose"`` (the recording's true mesh->camera pose, inverted) or ``"icp"`` (registered to the
            completion: centroid alignment then point-to-point ICP) or ``"centroid"`` (ICP unavailable/failed).
        rmse_mm: Mean distance of the placed cloud to the target surface after placement (NaN if unknown).
    """

    points_m: np.ndarray
    method: Literal["pose", "icp", "centroid"]
    rmse_mm: float = float("nan")


def place_partial_cloud(points_cam_m: np.ndarray, *, pose_mesh_to_camera: np.ndarray | None,
                        target_points_m: np.ndarray | None, max_iterations: int = 40) -> Placement:
    """Move a camera-frame partial cloud into the (canonical) mesh frame.

    With the recording's pose (synthetic data) the inverse pose is exact. Without it (real recordings) the
    cloud is registered to ``target_points_m`` (points on the completion): centroids are aligned, shifted by
    the half-depth the camera cannot see (the visible cap's centroid sits above the body's), then refined
    by point-to-point ICP.
    """
    pts = np.asarray(points_cam_m, dtype=np.float64)
    if pose_mesh_to_camera is not None:
        return Placement(transform_points(pts, np.linalg.inv(np.asarray(pose_mesh_to_camera, np.float64))), "pose")
    if target_points_m is None or len(target_points_m) == 0 or len(pts) == 0:
        return Placement(pts - pts.mean(axis=0) if len(pts) else pts, "centroid")
    target = np.asarray(target_points_m, dtype=np.float64)
    init = np.eye(4)
    init[:3, 3] = target.mean(axis=0) - pts.mean(axis=0)
    try:
        src = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(pts))
        dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target))
        reg = o3d.pipelines.registration.registration_icp(
            src, dst, 0.01, init, o3d.pipelines.registration.TransformationEstimationPointToPoint(),
            o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=max_iterations))
        return Placement(transform_points(pts, np.asarray(reg.transformation)), "icp", float(reg.inlier_rmse) * 1000)
    except Exception:  # noqa: BLE001 - registration is a display nicety; fall back to the centroid
        return Placement(transform_points(pts, init), "centroid")


def mesh_ply_bytes(mesh: object) -> bytes:
    """A trimesh mesh as binary PLY bytes (for ``send_file_download``)."""
    buf = io.BytesIO()
    mesh.export(buf, file_type="ply")  # type: ignore[attr-defined]
    return buf.getvalue()


@overload
def subsample(points: np.ndarray, colors: np.ndarray, *, max_points: int, seed: int = 0
              ) -> tuple[np.ndarray, np.ndarray]: ...
@overload
def subsample(points: np.ndarray, colors: None, *, max_points: int, seed: int = 0) -> tuple[np.ndarray, None]: ...
def subsample(points: np.ndarray, colors: np.ndarray | None, *, max_points: int, seed: int = 0
              ) -> tuple[np.ndarray, np.ndarray | None]:
    """At most ``max_points`` of a cloud (a fixed random subset, so the same frame looks the same)."""
    if len(points) <= max_points:
        return points, colors
    idx = np.sort(np.random.default_rng(seed).choice(len(points), max_points, replace=False))
    return points[idx], (colors[idx] if colors is not None else None)


def png_bytes(image: np.ndarray) -> bytes:
    """An HxWx3 (RGB) or HxWx4 (RGBA) uint8 image as PNG bytes."""
    img = np.ascontiguousarray(image, dtype=np.uint8)
    code = cv2.COLOR_RGBA2BGRA if img.ndim == 3 and img.shape[2] == 4 else cv2.COLOR_RGB2BGR
    ok, buf = cv2.imencode(".png", cv2.cvtColor(img, code))
    if not ok:  # pragma: no cover - OpenCV encodes any uint8 image
        raise ValueError("PNG encoding failed")
    return buf.tobytes()


# ---------------------------------------------------------------------------------------------- orientation
def quat_to_z(up: np.ndarray) -> tuple[float, float, float, float]:
    """The rotation (wxyz) that turns the unit vector ``up`` onto +z (the scene's up)."""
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
    qx, qy, qz = (float(v) for v in np.sin(half) * axis)
    return (float(np.cos(half)), qx, qy, qz)


def rotation_matrix(wxyz: tuple[float, float, float, float]) -> np.ndarray:
    """The 3x3 matrix of a unit quaternion (w, x, y, z)."""
    w, x, y, z = wxyz
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
                     [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
                     [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)]])


def matrix_to_wxyz(r: np.ndarray) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of a 3x3 rotation matrix (Shepperd's method)."""
    m = np.asarray(r, np.float64)
    tr = float(np.trace(m))
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q: list[float] = [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
    else:
        i = int(np.argmax(np.diag(m)))
        j, k = (i + 1) % 3, (i + 2) % 3
        s = 2.0 * np.sqrt(1.0 + m[i, i] - m[j, j] - m[k, k])
        q = [0.0, 0.0, 0.0, 0.0]
        q[0] = (m[k, j] - m[j, k]) / s
        q[1 + i] = 0.25 * s
        q[1 + j] = (m[j, i] + m[i, j]) / s
        q[1 + k] = (m[k, i] + m[i, k]) / s
    unit = np.asarray(q) / np.linalg.norm(q)
    w, x, y, z = (float(v) for v in (unit if unit[0] >= 0 else -unit))
    return (w, x, y, z)


def look_at_wxyz(position: np.ndarray, target: np.ndarray, up: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 1.0)
                 ) -> tuple[float, float, float, float]:
    """The camera-to-world rotation (wxyz) of a viser camera at ``position`` looking at ``target``.

    viser's cameras follow the OpenCV convention: the camera looks along its +z, +x is right, +y is down.
    """
    forward = np.asarray(target, np.float64) - np.asarray(position, np.float64)
    forward /= np.linalg.norm(forward)
    right = np.cross(forward, np.asarray(up, np.float64))
    right /= np.linalg.norm(right)
    down = np.cross(forward, right)
    return matrix_to_wxyz(np.column_stack([right, down, forward]))


@dataclass(frozen=True)
class CameraView:
    """Where a camera sits (``position``), what it looks at (``look_at``) and its vertical ``fov_rad``."""

    position: tuple[float, float, float]
    look_at: tuple[float, float, float]
    fov_rad: float = 0.6

    @property
    def wxyz(self) -> tuple[float, float, float, float]:
        return look_at_wxyz(np.array(self.position), np.array(self.look_at))


def row_view(half_width_m: float, *, aspect: float, fov_rad: float = 0.6, elevation: float = 0.35,
             centre: tuple[float, float, float] = (0.0, 0.0, 0.0), margin: float = 1.15) -> CameraView:
    """A camera in front of (-y) and a little above a row of objects along x, far enough back that the row's
    ``half_width_m`` (times ``margin``) fits the horizontal field of view of an image of ``aspect`` (w/h)."""
    tan_half_h = aspect * np.tan(fov_rad / 2)
    dist = margin * half_width_m / tan_half_h
    c = np.asarray(centre, np.float64)
    pos = c + dist * np.array([0.0, -1.0, elevation]) / np.linalg.norm([0.0, 1.0, elevation])
    return CameraView(tuple(float(v) for v in pos), tuple(float(v) for v in c), fov_rad)  # type: ignore[arg-type]
