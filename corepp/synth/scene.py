"""One harvester recording: a marked tuber and its neighbours carried up the image by the belt, rendered.

Geometry (camera frame, metres: x right, y down, z along the optical axis): the belt is the plane
``z = belt_depth``; every object rests on it on its flattest side (its lowest point touches the plane). The
belt moves towards -y, so objects travel from the bottom of the image (row ~720) to the top (row ~0).

Each frame is ray cast with Open3D's RaycastingScene (one ray per pixel, the first hit wins, so only the
visible top surfaces are seen); the hit geometry ids give the marked tuber's visible-pixel mask, the hit
points give colour (albedo in the object's own frame x Lambertian shading from the box's LEDs) and the hit
depths give clean depth, to which :mod:`corepp.synth.noise` adds the D405-like noise.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import cv2
import numpy as np
import open3d as o3d
import trimesh

from corepp.arrays import BoolArray, Float32Array, Float64Array, FloatArray, UInt8Array, UInt16Array, UInt32Array
from corepp.camera import Intrinsics
from corepp.synth.annotate import PolygonStyle, polygon_mask
from corepp.synth.appearance import FIELD_CULTIVARS, BeltModel, SkinModel, TareModel
from corepp.synth.noise import DepthNoise, apply_depth_noise
from corepp.synth.pin import PIN_RGB, generate_pin_mesh
from corepp.synth.shapes import generate_tuber_mesh
from corepp.synth.tare import generate_tare_mesh

__all__ = ["SceneObject", "Recording", "RenderedFrame", "plan_recording", "render_frame", "rest_rotation"]

# The camera looks down through a window: the belt is this much further than the nominal camera height
# (2023 recordings: camera ~330 mm above the belt, belt at ~345 mm depth).
BELT_DEPTH_OFFSET_MM = 15.0
# Share of neighbouring tubers that carry a pin too (they are dataset tubers as well, recorded together).
NEIGHBOUR_PIN_PROB = 0.5


@dataclass
class SceneObject:
    """A rigid object on the belt: its mesh (own frame), colour model and pose at frame 0 (camera frame).

    ``pin`` (own frame, moves with the object) is a thumbtack of colour ``pin_rgb``; its pixels belong to
    the object in the mask.
    """

    mesh: trimesh.Trimesh
    albedo: SkinModel | TareModel
    pose0: Float64Array  # 4x4 object -> camera at frame 0
    pin: trimesh.Trimesh | None = None
    pin_rgb: Float64Array | None = None  # (3,) RGB in [0, 1]
    vertices_m: Float64Array = field(init=False)  # (V, 3)
    faces_u32: UInt32Array = field(init=False)  # (F, 3)

    def __post_init__(self) -> None:
        self.vertices_m = np.asarray(self.mesh.vertices, dtype=np.float64)
        self.faces_u32 = np.asarray(self.mesh.faces, dtype=np.uint32)


@dataclass
class Recording:
    """Everything needed to render the frames of one marked tuber.

    Attributes:
        marked: The marked tuber (index 0 of the scene objects).
        others: Neighbouring tubers and tare.
        marked_poses: Per frame 4x4 mesh -> camera of the marked tuber.
        belt_shift_m: Per frame displacement of the belt along y (metres, negative = up the image).
        belt_depth_m: Depth of the belt plane.
        belt: Belt texture; light: lighting of this recording.
        depth_noise: This recording's depth camera (:meth:`corepp.synth.noise.DepthNoise.random`: noise, flying
            pixels, flank holes and skirt drawn per recording).
        mask_style: This recording's annotator (:meth:`corepp.synth.annotate.PolygonStyle.random`: how far the
            polygons bleed out or cut in).
    """

    marked: SceneObject
    others: list[SceneObject]
    marked_poses: list[Float64Array]
    belt_shift_m: Float64Array
    belt_depth_m: float
    belt: BeltModel
    light: Lighting
    frame_seeds: list[np.random.SeedSequence]
    depth_noise: DepthNoise = DepthNoise()
    mask_style: PolygonStyle = PolygonStyle()
    belt_cache: tuple[Float32Array, Float32Array, float] | None = None
    noise_field: Float32Array | None = None


@dataclass(frozen=True)
class Lighting:
    """Per-recording lighting: LED positions (camera frame), brightness and colour gains (colour temperature)."""

    leds_m: Float64Array  # (4, 3)
    brightness: float
    gains: Float64Array  # (3,) RGB
    ambient: float


@dataclass(frozen=True)
class RenderedFrame:
    rgb: UInt8Array  # HxWx3
    depth_mm: UInt16Array  # HxW
    mask: BoolArray  # HxW, the mask written (polygon or exact)
    pose: Float64Array  # 4x4 marked mesh (principal frame) -> camera
    centre_row: float
    mask_exact: BoolArray  # HxW, the marked tuber's (and its pin's) visible pixels


def rest_rotation() -> Float64Array:
    """The 3x3 rotation taking the canonical tuber frame (flat side at -z) to lying on the belt seen from above.

    Mesh -z (the flattened side) must point down, i.e. along camera +z: a half turn about x.
    """
    return np.diag([1.0, -1.0, -1.0])


def _yaw(theta: float) -> Float64Array:
    c, s = np.cos(theta), np.sin(theta)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _resting_pose(mesh: trimesh.Trimesh, yaw: float, xy_m: Float64Array, belt_depth_m: float) -> Float64Array:
    rot = _yaw(yaw) @ rest_rotation()
    z_low = float((mesh.vertices @ rot.T)[:, 2].max())  # lowest point = largest depth
    pose = np.eye(4)
    pose[:3, :3] = rot
    pose[:3, 3] = [xy_m[0], xy_m[1], belt_depth_m - z_low]
    return pose


def _footprint_support(mesh: trimesh.Trimesh, pose: Float64Array, direction: Float64Array) -> float:
    """Support function of the object's footprint on the belt (xy) in ``direction`` (unit 2-vector)."""
    pts = mesh.vertices @ pose[:3, :3].T
    return float((pts[:, :2] @ direction).max())


def _lighting(rng: np.random.Generator) -> Lighting:
    leds = np.array([[-0.12, -0.08, 0.0], [0.12, -0.08, 0.0], [-0.12, 0.08, 0.0], [0.12, 0.08, 0.0]])
    leds = leds + rng.normal(0.0, 0.01, leds.shape)
    # Colour temperature around 6000 K: blue/red balance drifts a little between recordings.
    t = rng.normal(0.0, 0.04)
    gains = np.array([1.0 + t, 1.0, 1.0 - t]) * np.exp(rng.normal(0.0, 0.015, 3))
    return Lighting(leds_m=leds, brightness=float(rng.uniform(0.85, 1.15)), gains=gains,
                    ambient=float(rng.uniform(0.18, 0.3)))


def plan_recording(
    *,
    cultivar: str,
    rng: np.random.Generator,
    intrinsics: Intrinsics,
    n_frames: int,
    camera_height_mm: float,
    n_neighbours: int,
    tare: bool,
    marked_mesh: trimesh.Trimesh | None = None,
    pin_color: str | None = None,
    season: str = "2023",
) -> Recording:
    """Lay out one recording: the marked tuber's path and poses, neighbours touching it, tare, lighting.

    ``season`` (``2023``/``2025``) sizes the neighbouring tubers as that season's
    (:func:`corepp.synth.shapes.generate_tuber_mesh`).

    ``pin_color`` (a :data:`corepp.synth.pin.PIN_RGB` key) pins a thumbtack of that colour into the marked
    tuber; None = no pin.
    """
    belt_depth = (camera_height_mm + BELT_DEPTH_OFFSET_MM) / 1000.0
    mesh = marked_mesh if marked_mesh is not None else generate_tuber_mesh(cultivar, rng)
    skin = SkinModel.for_tuber(mesh, cultivar, rng)
    pin = generate_pin_mesh(mesh, rng) if pin_color is not None else None
    pin_rgb = _pin_albedo(pin_color, rng) if pin_color is not None else None
    yaw0 = float(rng.uniform(0.0, 2 * np.pi))
    pose_centre = _resting_pose(mesh, yaw0, np.zeros(2), belt_depth)
    z_centre = float(pose_centre[2, 3])

    # Path: centre row from near the bottom to near the top; the tuber may stick out of the image partly.
    pts = mesh.vertices @ pose_centre[:3, :3].T
    half_len_px = 0.5 * (pts[:, 1].max() - pts[:, 1].min()) * intrinsics.fy / z_centre
    margin = 0.6 * half_len_px
    v_start = intrinsics.height - 1 - margin + rng.uniform(-0.1, 0.1) * half_len_px
    v_end = margin + rng.uniform(-0.1, 0.1) * half_len_px
    rows = np.linspace(v_start, v_end, n_frames) + rng.normal(0.0, 1.5, n_frames)
    u0 = float(rng.uniform(0.3, 0.7) * intrinsics.width)
    cols = u0 + np.cumsum(rng.normal(0.0, 1.0, n_frames))
    yaws = yaw0 + np.cumsum(rng.normal(0.0, np.deg2rad(1.2), n_frames))
    poses = []
    for row, col, yaw in zip(rows, cols, yaws):
        x = (col - intrinsics.cx) * z_centre / intrinsics.fx
        y = (row - intrinsics.cy) * z_centre / intrinsics.fy
        poses.append(_resting_pose(mesh, float(yaw), np.array([x, y]), belt_depth))
    y0 = poses[0][1, 3]
    shift = np.array([p[1, 3] - y0 for p in poses])
    marked = SceneObject(mesh=mesh, albedo=skin, pose0=poses[0], pin=pin, pin_rgb=pin_rgb)

    # Neighbours and tare, in belt coordinates at frame 0, placed without overlap (footprint support test).
    placed: list[tuple[trimesh.Trimesh, Float64Array]] = [(mesh, poses[0])]
    others: list[SceneObject] = []
    z_mid = belt_depth - 0.03
    x_half = (intrinsics.width / 2) * z_mid / intrinsics.fx
    y_top = (0 - intrinsics.cy) * z_mid / intrinsics.fy
    y_bottom = (intrinsics.height - intrinsics.cy) * z_mid / intrinsics.fy - shift[-1]
    is_field = cultivar in FIELD_CULTIVARS
    kinds: list[Literal["tuber", "clod", "stone"]] = ["tuber"] * n_neighbours
    if tare and is_field:
        kinds += ["clod"] * int(rng.integers(3, 10))
        kinds += ["stone"] * int(rng.integers(0, 4))
    n_touch = min(int(rng.integers(1, 4)), n_neighbours)
    for i, kind in enumerate(kinds):
        if kind == "tuber":
            obj_mesh = generate_tuber_mesh(cultivar, rng, voxel_mm=2.0, check=False, season=season)  # ray cast only
            albedo: SkinModel | TareModel = SkinModel.for_tuber(obj_mesh, cultivar, rng)
            if rng.random() < NEIGHBOUR_PIN_PROB:
                obj_pin = generate_pin_mesh(obj_mesh, rng)
                obj_pin_rgb = _pin_albedo(sorted(PIN_RGB)[int(rng.integers(len(PIN_RGB)))], rng)
            else:
                obj_pin, obj_pin_rgb = None, None
        else:
            obj_mesh = generate_tare_mesh(kind, rng)
            albedo = TareModel.for_object(obj_mesh, rng)
            obj_pin, obj_pin_rgb = None, None
        yaw = float(rng.uniform(0, 2 * np.pi))
        for _attempt in range(30):
            if i < n_touch:  # touching the marked tuber
                ang = rng.uniform(0, 2 * np.pi)
                d = np.array([np.cos(ang), np.sin(ang)])
                probe = _resting_pose(obj_mesh, yaw, np.zeros(2), belt_depth)
                dist = _footprint_support(mesh, poses[0], d) + _footprint_support(obj_mesh, probe, -d)
                xy = poses[0][:2, 3] + d * dist * rng.uniform(0.9, 1.0)
            else:
                xy = np.array([rng.uniform(-x_half, x_half), rng.uniform(y_top, y_bottom)])
                xy[0] = 0.6 * xy[0] + 0.4 * poses[0][0, 3]  # crowd around the marked tuber's lane
            pose = _resting_pose(obj_mesh, yaw, xy, belt_depth)
            if all(_separated(obj_mesh, pose, m2, p2, allow=0.1 if (i < n_touch and j == 0) else 0.0)
                   for j, (m2, p2) in enumerate(placed)):
                placed.append((obj_mesh, pose))
                others.append(SceneObject(mesh=obj_mesh, albedo=albedo, pose0=pose, pin=obj_pin, pin_rgb=obj_pin_rgb))
                break
    seeds = np.random.SeedSequence(int(rng.integers(0, 2**63))).spawn(n_frames)
    belt = BeltModel.random(rng, field=is_field)
    light = _lighting(rng)
    return Recording(
        marked=marked, others=others, marked_poses=poses, belt_shift_m=shift, belt_depth_m=belt_depth,
        belt=belt, light=light, frame_seeds=seeds, depth_noise=DepthNoise.random(rng),
        mask_style=PolygonStyle.random(rng),
    )


def _pin_albedo(color: str, rng: np.random.Generator) -> Float64Array:
    """The pin's plastic colour, varying a little from pin to pin."""
    return np.clip(np.asarray(PIN_RGB[color]) * np.exp(rng.normal(0.0, 0.04, 3)), 0.0, 1.0)


def _separated(m1: trimesh.Trimesh, p1: Float64Array, m2: trimesh.Trimesh, p2: Float64Array, *,
               allow: float) -> bool:
    """Whether two footprints overlap by at most ``allow`` of their support sum along the centre line."""
    delta = p2[:2, 3] - p1[:2, 3]
    dist = float(np.linalg.norm(delta))
    if dist < 1e-9:
        return False
    d = delta / dist
    reach = _footprint_support(m1, p1, d) + _footprint_support(m2, p2, -d)
    return dist >= reach * (1.0 - allow) * 0.98


_RAY_CACHE: dict[Intrinsics, Float32Array] = {}


def _ray_directions(intrinsics: Intrinsics) -> Float32Array:
    if intrinsics not in _RAY_CACHE:
        v, u = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width]
        d = np.stack(
            [(u - intrinsics.cx) / intrinsics.fx, (v - intrinsics.cy) / intrinsics.fy, np.ones(u.shape)], axis=-1
        )
        _RAY_CACHE[intrinsics] = d.astype(np.float32)
    return _RAY_CACHE[intrinsics]


def _shade(points: FloatArray, normals: FloatArray, light: Lighting) -> tuple[Float32Array, Float32Array, Float32Array]:
    """Lambertian shading (ambient + LEDs with inverse-square falloff), Blinn sheen and facing cosine.

    Written per coordinate in float32 (three N-vectors instead of Nx3 reductions): this runs on every
    object pixel of every frame, and the component form is about three times faster.
    """
    px, py, pz = (np.ascontiguousarray(points[:, i], dtype=np.float32) for i in range(3))
    nx, ny, nz = (np.ascontiguousarray(normals[:, i], dtype=np.float32) for i in range(3))
    inv_r = np.float32(1.0) / np.maximum(np.sqrt(px * px + py * py + pz * pz), np.float32(1e-9))
    vx, vy, vz = -px * inv_r, -py * inv_r, -pz * inv_r
    facing = nx * vx + ny * vy + nz * vz
    sign = np.where(facing < 0, np.float32(-1.0), np.float32(1.0))  # normals towards the camera
    nx, ny, nz, facing = nx * sign, ny * sign, nz * sign, facing * sign
    diffuse = np.zeros(len(px), dtype=np.float32)
    spec = np.zeros(len(px), dtype=np.float32)
    for lx, ly, lz in light.leds_m.astype(np.float32):
        dx, dy, dz = lx - px, ly - py, lz - pz
        dist = np.sqrt(dx * dx + dy * dy + dz * dz)
        inv_d = np.float32(1.0) / np.maximum(dist, np.float32(1e-6))
        dx, dy, dz = dx * inv_d, dy * inv_d, dz * inv_d
        falloff = np.float32(0.33) / np.maximum(dist, np.float32(0.1))
        diffuse += np.maximum(nx * dx + ny * dy + nz * dz, np.float32(0.0)) * falloff * falloff
        hx, hy, hz = dx + vx, dy + vy, dz + vz
        inv_h = np.float32(1.0) / np.maximum(np.sqrt(hx * hx + hy * hy + hz * hz), np.float32(1e-9))
        c = np.maximum((nx * hx + ny * hy + nz * hz) * inv_h, np.float32(0.0))
        c4 = (c * c) ** 2
        c8 = c4 * c4
        c16 = c8 * c8
        spec += c16 * c16 * c16 * c8 * c4  # c ** 60
    n = np.float32(len(light.leds_m))
    shade = np.float32(light.ambient) + np.float32(1.0 - light.ambient) * diffuse / n
    return shade, spec / n, facing


def _belt_strip(rec: Recording, intrinsics: Intrinsics) -> tuple[Float32Array, Float32Array, float]:
    """The belt as an albedo image strip tall enough for the whole recording, its camera-fixed shading, and
    its pixels per metre of travel.

    The belt is a plane at constant depth facing the camera, so its image just slides up by
    ``shift * fy / depth`` pixels per frame: texture it once, crop per frame.
    """
    z_b = rec.belt_depth_m
    px_per_m = intrinsics.fy / z_b
    extra = int(np.ceil(-rec.belt_shift_m.min() * px_per_m)) + 2
    h, w = intrinsics.height + extra, intrinsics.width
    x = (np.arange(w) - intrinsics.cx) / intrinsics.fx * z_b
    y = (np.arange(h) - intrinsics.cy) / intrinsics.fy * z_b
    albedo = rec.belt.albedo_grid(x, y)
    # Shading depends on the pixel in the camera, not on the belt position: use the frame-0 geometry.
    vc, uc = np.mgrid[0 : intrinsics.height, 0 : intrinsics.width].astype(np.float32)
    pts = np.stack([(uc - intrinsics.cx) / intrinsics.fx * z_b, (vc - intrinsics.cy) / intrinsics.fy * z_b,
                    np.full(uc.shape, z_b, np.float32)], axis=-1).reshape(-1, 3)
    normals = np.tile(np.array([[0.0, 0.0, -1.0]], np.float32), (len(pts), 1))
    shade, _, _ = _shade(pts, normals, rec.light)
    return albedo, shade.reshape(intrinsics.height, intrinsics.width), px_per_m


_NOISE_PAD = 48


def _noise_window(rec: Recording, intrinsics: Intrinsics, rng: np.random.Generator, channels: int) -> Float32Array:
    """A random HxW(xC) window of the recording's unit Gaussian noise field (``channels`` 3: RGB read noise,
    1: axial depth noise).

    Drawing 3.7 M Gaussians per frame was a seventh of the render time; one padded field per recording,
    cropped at a random offset per frame, looks the same to any consumer of single frames.
    """
    if rec.noise_field is None:
        # The first child of frame 0's seed, built explicitly: ``spawn`` would bump that seed's child counter.
        first = rec.frame_seeds[0]
        field_rng = np.random.default_rng(
            np.random.SeedSequence(first.entropy, spawn_key=first.spawn_key + (0,), pool_size=first.pool_size))
        shape = (intrinsics.height + _NOISE_PAD, intrinsics.width + _NOISE_PAD, 4)
        rec.noise_field = field_rng.standard_normal(shape, dtype=np.float32)
    dy, dx = (int(v) for v in rng.integers(0, _NOISE_PAD + 1, 2))
    window = rec.noise_field[dy : dy + intrinsics.height, dx : dx + intrinsics.width]
    return window[..., :3] if channels == 3 else window[..., 3]


_TONE_LUT_255 = (np.linspace(0.0, 1.0, 4096, dtype=np.float32) ** np.float32(1 / 1.6) * np.float32(255.0)).astype(
    np.float32
)
_VIGNETTE: dict[tuple[int, int], Float32Array] = {}


def _vignette(h: int, w: int) -> Float32Array:
    if (h, w) not in _VIGNETTE:
        x = (np.arange(w, dtype=np.float32) - w / 2) / w
        y = (np.arange(h, dtype=np.float32)[:, None] - h / 2) / w
        _VIGNETTE[(h, w)] = (1.0 - 0.35 * (x * x + y * y)).astype(np.float32)
    return _VIGNETTE[(h, w)]


def render_frame(
    rec: Recording, k: int, intrinsics: Intrinsics, *, mask_mode: str = "polygon"
) -> RenderedFrame:
    """Ray cast frame ``k`` of the recording and add sensor noise.

    Rays are cast only where some object can project (the union of the objects' image bounding boxes);
    every other pixel sees the belt plane, whose depth is exactly ``belt_depth`` (it faces the camera).
    ``mask_mode`` ``polygon`` draws the written mask as an annotator would (:mod:`corepp.synth.annotate`),
    ``exact`` writes the visible pixels.
    """
    rng = np.random.default_rng(rec.frame_seeds[k])
    if rec.belt_cache is None:
        rec.belt_cache = _belt_strip(rec, intrinsics)
    strip, belt_shade, px_per_m = rec.belt_cache
    h, w = intrinsics.height, intrinsics.width
    scene = o3d.t.geometry.RaycastingScene()
    poses = [rec.marked_poses[k]]
    for obj in rec.others:
        pose = obj.pose0.copy()
        pose[1, 3] += rec.belt_shift_m[k]
        poses.append(pose)
    objects = [rec.marked] + rec.others
    cover = np.zeros((h, w), dtype=bool)
    ids = []
    pin_ids: list[int] = []  # per object, the pin's geometry id (-1 = none or out of view)
    for obj, pose in zip(objects, poses):
        verts = (obj.vertices_m @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
        pin_verts = None
        if obj.pin is not None:
            pin_verts = (np.asarray(obj.pin.vertices) @ pose[:3, :3].T + pose[:3, 3]).astype(np.float32)
        box = verts if pin_verts is None else np.concatenate([verts, pin_verts])
        u = box[:, 0] * intrinsics.fx / box[:, 2] + intrinsics.cx
        v = box[:, 1] * intrinsics.fy / box[:, 2] + intrinsics.cy
        c0, c1 = int(max(np.floor(u.min()) - 1, 0)), int(min(np.ceil(u.max()) + 2, w))
        r0, r1 = int(max(np.floor(v.min()) - 1, 0)), int(min(np.ceil(v.max()) + 2, h))
        if c0 >= c1 or r0 >= r1:
            ids.append(-1)
            pin_ids.append(-1)
            continue
        cover[r0:r1, c0:c1] = True
        ids.append(scene.add_triangles(o3d.core.Tensor(verts), o3d.core.Tensor(obj.faces_u32)))
        if pin_verts is not None and obj.pin is not None:
            pin_ids.append(scene.add_triangles(o3d.core.Tensor(pin_verts),
                                               o3d.core.Tensor(np.asarray(obj.pin.faces, dtype=np.uint32))))
        else:
            pin_ids.append(-1)
    dirs = _ray_directions(intrinsics)
    rows, cols = np.nonzero(cover)
    d_sel = dirs[rows, cols]
    t = np.full((h, w), np.inf, dtype=np.float32)
    gid = np.full((h, w), -1, dtype=np.int64)
    normals_sel = np.zeros((0, 3), np.float32)
    if len(rows):
        rays = np.concatenate([np.zeros_like(d_sel), d_sel], axis=-1)
        hit = scene.cast_rays(o3d.core.Tensor(rays))
        t_sel = hit["t_hit"].numpy()
        g_sel = hit["geometry_ids"].numpy().astype(np.int64)
        g_sel[~np.isfinite(t_sel)] = -1
        t[rows, cols] = t_sel
        gid[rows, cols] = g_sel
        normals_sel = hit["primitive_normals"].numpy()
    on_obj = gid >= 0

    offset = int(round(-rec.belt_shift_m[k] * px_per_m))
    # Belt pixels: albedo x (shading x vignetting x brightness, fixed in the camera) x colour gains.
    cam_gain = belt_shade * _vignette(h, w) * np.float32(rec.light.brightness)
    linear = strip[offset : offset + h] * cam_gain[..., None]
    facing = np.ones((h, w), dtype=np.float32)
    if on_obj.any():
        sel_in_rays = gid[rows, cols] >= 0
        o_rows, o_cols = rows[sel_in_rays], cols[sel_in_rays]
        o_gid = gid[o_rows, o_cols]
        pts = d_sel[sel_in_rays] * t[o_rows, o_cols][:, None]
        albedo = np.zeros((len(pts), 3), dtype=np.float32)
        sheen = np.zeros(len(pts), dtype=np.float32)  # specular weight: moist skin 0.12, plastic 0.35
        for obj, pose, oid, pid in zip(objects, poses, ids, pin_ids):
            if oid < 0:
                continue
            sel = o_gid == oid
            if sel.any():
                local = (pts[sel].astype(np.float64) - pose[:3, 3]) @ pose[:3, :3]
                albedo[sel] = obj.albedo.albedo(local)
                sheen[sel] = 0.12 if isinstance(obj.albedo, SkinModel) else 0.0
            if pid >= 0 and obj.pin_rgb is not None:
                sel = o_gid == pid
                albedo[sel] = obj.pin_rgb
                sheen[sel] = 0.35
        shade, spec, face = _shade(pts, normals_sel[sel_in_rays], rec.light)
        gain = _vignette(h, w)[o_rows, o_cols] * np.float32(rec.light.brightness)
        linear[o_rows, o_cols] = (albedo * shade[:, None] + (sheen * spec)[:, None]) * gain[:, None]
        facing[o_rows, o_cols] = face
    # Colour gains and the tone curve (a lookup table straight to 8-bit units), then read noise (sd 2).
    np.multiply(linear, (rec.light.gains * 4095.0).astype(np.float32), out=linear)
    np.clip(linear, 0.0, 4095.0, out=linear)
    noisy = _TONE_LUT_255[linear.astype(np.int16)]
    noisy += _noise_window(rec, intrinsics, rng, 3) * np.float32(2.0)
    noisy += np.float32(0.5)
    np.clip(noisy, 0.0, 255.0, out=noisy)
    rgb = noisy.astype(np.uint8)
    luma = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY).astype(np.float32) * np.float32(1.0 / 255.0)

    exact = (gid == ids[0]) & (ids[0] >= 0)
    if pin_ids[0] >= 0:
        exact |= gid == pin_ids[0]
    depth_clean = np.where(on_obj, t, np.float32(rec.belt_depth_m))
    depth_mm = apply_depth_noise(depth_clean, luma=luma, facing_cos=facing, rng=rng, active=on_obj,
                                 unit_noise=_noise_window(rec, intrinsics, rng, 1), model=rec.depth_noise)
    mask = polygon_mask(exact, rng, rec.mask_style) if mask_mode == "polygon" else exact
    pose = rec.marked_poses[k]
    centre_row = float(pose[1, 3] * intrinsics.fy / pose[2, 3] + intrinsics.cy)
    return RenderedFrame(rgb=rgb, depth_mm=depth_mm, mask=mask, pose=pose, centre_row=centre_row,
                         mask_exact=exact)
