"""Signed-distance training samples from ground-truth meshes, shape augmentation and the sample cache.

The reference implementation labels samples with the offset along the surface normal, which is not the
signed distance once the offset exceeds the local radius of curvature. We compute the TRUE signed
distance to the (watertight) mesh with Open3D's ``RaycastingScene.compute_signed_distance`` (negative
inside, positive outside, the DeepSDF convention; the sign is decided by ray parity with 3 voting rays so a
ray grazing an edge cannot flip it).

Sampling follows DeepSDF: most samples are surface points perturbed by isotropic Gaussian noise at two
scales (σ = 2.5 mm and 10 mm by default; most of the decoder's capacity goes where the surface is), plus
a uniform share (10 %) in the fixed query cube (±80 mm, the cube the inference grid spans) so the decoder
also learns "far outside" everywhere it will be queried.

Frames: samples are drawn in the frame the mesh is given in, which for ground truth is the canonical frame
(:mod:`corepp.canonical`: ``Tuber.load_mesh()``); this module centres nothing itself. Augmented
copies are re-centred on their surface centroid, the canonical frame's definition of the origin.
"""

from __future__ import annotations

import hashlib
import json
import os
import zipfile
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import trimesh
from tqdm import tqdm

from corepp.arrays import Float32Array, Float64Array, FloatArray, Int64Array
from corepp.canonical import surface_centroid_m
from corepp.config_io import DictConfig
from corepp.errors import CoreppError

__all__ = [
    "SdfSampleConfig",
    "AugmentConfig",
    "SdfSamples",
    "signed_distance",
    "sample_sdf",
    "augment_mesh",
    "build_sample_cache",
    "cache_key",
    "load_samples",
]

CACHE_FORMAT = 2  # 2: samples in the given (canonical) frame, no centroid offset


@dataclass(frozen=True)
class SdfSampleConfig(DictConfig):
    """How many SDF samples to draw per shape, and where.

    Attributes:
        n_samples: Total samples per shape. 50k float32 (x, y, z, sdf) = 0.8 MB per file; the decoder draws
            16,384 per step, so 50k gives variety across epochs without a huge cache.
        sigmas_m: Standard deviations of the near-surface Gaussian perturbations (DeepSDF-like, scaled to
            tubers: 2.5 mm ~ the mesh detail that matters, 10 mm ~ the shell around it).
        uniform_share: Fraction of samples drawn uniformly in the query cube.
        cube_half_m: Half side of the cube (centred at the origin) the uniform samples fill and every shape must
            fit in; training passes the decoder's query cube when it is larger than this default.
        n_rays: Odd number of rays voting on inside/outside.
    """

    n_samples: int = 50_000
    sigmas_m: tuple[float, ...] = (0.0025, 0.010)
    uniform_share: float = 0.1
    cube_half_m: float = 0.08
    n_rays: int = 3

    def __post_init__(self) -> None:
        if self.n_samples < 2:
            raise CoreppError(f"n_samples must be >= 2, got {self.n_samples}")
        if not self.sigmas_m or any(s <= 0 for s in self.sigmas_m):
            raise CoreppError(f"sigmas_m must be positive, got {self.sigmas_m}")
        if not 0.0 <= self.uniform_share <= 1.0:
            raise CoreppError(f"uniform_share must be in [0, 1], got {self.uniform_share}")
        if self.cube_half_m <= 0:
            raise CoreppError(f"cube_half_m must be positive, got {self.cube_half_m}")
        if self.n_rays < 1 or self.n_rays % 2 == 0:
            raise CoreppError(f"n_rays must be a positive odd number, got {self.n_rays}")



@dataclass(frozen=True)
class AugmentConfig(DictConfig):
    """Shape augmentation of the decoder's training shapes (paper: 10 copies per tuber).

    The paper's ranges (per-axis scale U(0.5, 2), rotation about z U(±30°), shear of x by y and z
    U(±0.5)) compound to shapes no harvester ever sees (a 2x-scaled large tuber is 0.25 m long, and 2x
    by 0.5x gives a 4:1 cigar on top of the tuber's own elongation). We keep those ranges but (1) redraw
    up to ``max_tries`` times while the result is more elongated than ``max_elongation`` (longest/shortest
    side of its principal-axis box), (2) then shrink it uniformly, if needed, so every vertex lies within
    ``max_half_extent_m`` of the centroid (inside the query cube with a margin for the near-surface
    samples). If no draw passes (1), the last draw is used anyway (after (2)).

    Attributes:
        scale_range: Per-axis scale factor range.
        rot_z_deg: Rotation about z is U(−rot_z_deg, rot_z_deg).
        shear: Shear coefficients of x by y and by z are U(−shear, shear).
        max_elongation: Longest/shortest principal extent allowed.
        max_half_extent_m: Largest distance of a vertex from the centroid.
        max_tries: Redraws before giving up on ``max_elongation``.
    """

    scale_range: tuple[float, float] = (0.5, 2.0)
    rot_z_deg: float = 30.0
    shear: float = 0.5
    max_elongation: float = 3.0
    max_half_extent_m: float = 0.07
    max_tries: int = 20



@dataclass
class SdfSamples:
    """Signed-distance samples of one shape, in its centred frame.

    Attributes:
        points_m: ``[N, 3]`` float32 sample positions, metres.
        sdf_m: ``[N]`` float32 signed distance, metres (negative inside).
    """

    points_m: Float32Array
    sdf_m: Float32Array

    def __len__(self) -> int:
        return int(self.sdf_m.shape[0])

    def subsample(self, n: int, rng: np.random.Generator) -> SdfSamples:
        """``n`` samples, half outside (sdf > 0) and half inside or on (sdf <= 0).

        Draws without replacement when a side has enough samples, with replacement otherwise; if one
        side is empty, all ``n`` come from the other.
        """
        pos = np.flatnonzero(self.sdf_m > 0)
        neg = np.flatnonzero(self.sdf_m <= 0)
        if len(pos) == 0 and len(neg) == 0:
            raise CoreppError("cannot subsample an empty sample set")
        n_pos = n // 2 if len(neg) else n
        n_pos = n_pos if len(pos) else 0
        n_neg = n - n_pos

        def pick(idx: Int64Array, k: int) -> Int64Array:
            if k == 0:
                return idx[:0]
            return rng.choice(idx, size=k, replace=len(idx) < k)

        sel = np.concatenate([pick(pos, n_pos), pick(neg, n_neg)])
        return SdfSamples(self.points_m[sel], self.sdf_m[sel])


def _check_mesh(mesh: trimesh.Trimesh, name: str = "mesh") -> None:
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) == 0 or len(mesh.vertices) < 4:
        raise CoreppError(f"{name} has no faces (empty or not a triangle mesh)")
    if not np.all(np.isfinite(mesh.vertices)):
        raise CoreppError(f"{name} has non-finite vertices")


def _outward(mesh: trimesh.Trimesh) -> trimesh.Trimesh:
    """A checked copy of ``mesh`` whose normals point outward (an inside-out watertight mesh is inverted)."""
    _check_mesh(mesh)
    out = mesh.copy()
    if out.is_watertight and out.volume < 0:
        out.invert()
    return out


def signed_distance(mesh: trimesh.Trimesh, points_m: FloatArray, *, n_rays: int = 3) -> Float32Array:
    """True signed distance of ``(N, 3)`` points (metres) to a watertight mesh: ``(N,)`` float32 metres, negative
    inside."""
    import open3d as o3d  # heavy import, only where needed

    _check_mesh(mesh)
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(
        o3d.core.Tensor(np.ascontiguousarray(mesh.vertices, dtype=np.float32)),
        o3d.core.Tensor(np.ascontiguousarray(mesh.faces, dtype=np.uint32)),
    )
    query = o3d.core.Tensor(np.ascontiguousarray(points_m, dtype=np.float32))
    return scene.compute_signed_distance(query, nthreads=0, nsamples=n_rays).numpy().astype(np.float32)


def _surface_points(mesh: trimesh.Trimesh, n: int, rng: np.random.Generator) -> Float64Array:
    """``n`` area-weighted uniform surface samples ``(n, 3)`` (own implementation so the seed fully determines them)."""
    tri = mesh.triangles  # [F, 3, 3]
    area = mesh.area_faces
    total = float(area.sum())
    if not total > 0:
        raise CoreppError("mesh has zero surface area")
    face = rng.choice(len(area), size=n, p=area / total)
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u[flip], v[flip] = 1 - u[flip], 1 - v[flip]
    t = tri[face]
    return t[:, 0] + u[:, None] * (t[:, 1] - t[:, 0]) + v[:, None] * (t[:, 2] - t[:, 0])


def sample_sdf(mesh: trimesh.Trimesh, *, config: SdfSampleConfig = SdfSampleConfig(), seed: int) -> SdfSamples:
    """Draw SDF samples of one shape (see the module docstring for the scheme).

    Args:
        mesh: The shape (metres); watertight for a meaningful sign.
        config: Sample counts and scales.
        seed: Same seed, same mesh → same bytes.

    Returns:
        Samples in the mesh's frame (ground truth: the canonical frame).

    Raises:
        CoreppError: For an empty mesh or a mesh that does not fit in the cube.
    """
    centred = _outward(mesh)
    reach = float(np.abs(centred.vertices).max())
    if reach >= config.cube_half_m:
        raise CoreppError(
            f"mesh reaches {reach * 1000:.0f} mm from the origin, outside the ±{config.cube_half_m * 1000:.0f} "
            "mm query cube (is it in metres, and in the canonical frame?)"
        )
    rng = np.random.default_rng(seed)
    n_uniform = int(round(config.n_samples * config.uniform_share))
    n_near = config.n_samples - n_uniform
    per_sigma = np.diff(np.linspace(0, n_near, len(config.sigmas_m) + 1).round().astype(int))
    surf = _surface_points(centred, n_near, rng)
    sigma = np.repeat(np.asarray(config.sigmas_m, dtype=np.float64), per_sigma)
    near = surf + rng.normal(size=surf.shape) * sigma[:, None]
    uniform = rng.uniform(-config.cube_half_m, config.cube_half_m, size=(n_uniform, 3))
    pts = np.clip(np.concatenate([near, uniform]), -config.cube_half_m, config.cube_half_m).astype(np.float32)
    sdf = signed_distance(centred, pts, n_rays=config.n_rays)
    return SdfSamples(points_m=pts, sdf_m=sdf)


def _principal_extents(vertices: Float64Array) -> Float64Array:
    centred = vertices - vertices.mean(axis=0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    proj = centred @ vt.T
    return proj.max(axis=0) - proj.min(axis=0)


def _draw_transform(rng: np.random.Generator, cfg: AugmentConfig) -> Float64Array:
    s = rng.uniform(*cfg.scale_range, size=3)
    a = np.deg2rad(rng.uniform(-cfg.rot_z_deg, cfg.rot_z_deg))
    shy, shz = rng.uniform(-cfg.shear, cfg.shear, size=2)
    scale = np.diag(s)
    rot = np.array([[np.cos(a), -np.sin(a), 0.0], [np.sin(a), np.cos(a), 0.0], [0.0, 0.0, 1.0]])
    shear = np.array([[1.0, shy, shz], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # x += shy*y + shz*z
    return shear @ rot @ scale


def augment_mesh(
    mesh: trimesh.Trimesh, rng: np.random.Generator, *, config: AugmentConfig = AugmentConfig()
) -> trimesh.Trimesh:
    """A randomly scaled, rotated (about z) and sheared copy of ``mesh``, centred at its surface centroid.

    Applied about the origin (the canonical frame's centre) as ``shear @ rot_z @ scale`` (scale first, in the
    mesh's own axes), then re-centred with :func:`corepp.canonical.surface_centroid_m`, with
    the limits described in :class:`AugmentConfig`. A linear map keeps the mesh watertight; a negative
    determinant cannot occur (all scales positive, shear/rotation have determinant 1).
    """
    centred = _outward(mesh)
    verts = np.asarray(centred.vertices, dtype=np.float64)
    m = np.eye(3)
    for _ in range(max(1, config.max_tries)):
        m = _draw_transform(rng, config)
        ext = _principal_extents(verts @ m.T)
        if ext.max() / max(ext.min(), 1e-12) <= config.max_elongation:
            break
    new = verts @ m.T
    out = trimesh.Trimesh(vertices=new, faces=np.asarray(centred.faces), process=False)
    out.apply_translation(-surface_centroid_m(out))
    reach = float(np.linalg.norm(out.vertices, axis=1).max())
    if reach > config.max_half_extent_m:
        out.apply_scale(config.max_half_extent_m / reach)
    return out


def cache_key(config: SdfSampleConfig, seed: int, augment: AugmentConfig) -> str:
    """Short hash of everything that determines a cache file's contents, except the mesh itself.

    The number of copies is not part of it: copy k does not depend on how many copies are made, so asking
    for more copies later reuses the existing ones.
    """
    blob = json.dumps(
        {
            "format": CACHE_FORMAT,
            "config": config.to_dict(),
            "augment": augment.to_dict(),
            "seed": int(seed),
        },
        sort_keys=True,
    )
    return hashlib.sha256(blob.encode()).hexdigest()[:12]


def _mesh_digest(mesh: trimesh.Trimesh) -> str:
    h = hashlib.sha256()
    h.update(np.ascontiguousarray(mesh.vertices, dtype=np.float64).tobytes())
    h.update(np.ascontiguousarray(mesh.faces, dtype=np.int64).tobytes())
    return h.hexdigest()[:16]


def _safe_name(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)


def _save_npz(path: Path, samples: SdfSamples, **extra: object) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("wb") as fh:
        arrays: dict[str, Any] = {"points_m": samples.points_m, "sdf_m": samples.sdf_m,
                                  **{k: np.asarray(v) for k, v in extra.items()}}
        np.savez(fh, **arrays)
    os.replace(tmp, path)


def _cached_digest(path: Path) -> str | None:
    try:
        with np.load(path) as data:
            return str(data["mesh_digest"]) if "mesh_digest" in data.files and "sdf_m" in data.files else None
    except Exception:  # a corrupt/partial file is simply rebuilt
        return None


def build_sample_cache(
    meshes: Sequence[tuple[str, trimesh.Trimesh]],
    cache_dir: Path,
    *,
    config: SdfSampleConfig = SdfSampleConfig(),
    seed: int,
    augment_copies: int = 10,
    augment: AugmentConfig = AugmentConfig(),
    progress: bool = True,
) -> list[Path]:
    """Write (or reuse) one ``.npz`` of SDF samples per (shape, copy).

    Copy 0 is the shape itself; copies 1..``augment_copies`` are :func:`augment_mesh` variants. Files
    go to ``cache_dir/<cache_key>/<name>__<copy:02d>.npz`` (unsafe characters of the name become ``_``);
    the key hashes ``config``, ``augment`` and ``seed`` (see :func:`cache_key`), and each file records a digest
    of its source mesh, so a file is reused only when everything that made it is unchanged (else it is rebuilt).
    Each (name, copy) has its own random stream derived from (seed, name, copy): the output does not depend on
    the order of ``meshes`` or on which files already existed. Files are written atomically.

    Args:
        meshes: ``(name, mesh)`` pairs; names must be unique.
        cache_dir: Root of the cache.
        config: Sampling configuration.
        seed: Master seed.
        augment_copies: Augmented copies per shape (0 = originals only).
        augment: Augmentation limits.
        progress: Show a tqdm bar.

    Returns:
        The file paths, shape-major: ``[name0/copy0, name0/copy1, ..., name1/copy0, ...]``.
    """
    names = [n for n, _ in meshes]
    if len(set(names)) != len(names):
        raise CoreppError("mesh names passed to build_sample_cache must be unique", path=cache_dir)
    safe = [_safe_name(n) for n in names]
    if len(set(safe)) != len(safe):
        raise CoreppError("mesh names collide once made file-safe (e.g. 'a/b' and 'a_b')", path=cache_dir)
    if augment_copies < 0:
        raise CoreppError(f"augment_copies must be >= 0, got {augment_copies}")
    out_dir = Path(cache_dir) / cache_key(config, seed, augment)
    out_dir.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    jobs = [(name, mesh, copy) for name, mesh in meshes for copy in range(augment_copies + 1)]
    for name, mesh, copy in tqdm(jobs, desc="SDF samples", unit="shape", disable=not progress):
        path = out_dir / f"{_safe_name(name)}__{copy:02d}.npz"
        paths.append(path)
        digest = _mesh_digest(mesh)
        if path.is_file() and _cached_digest(path) == digest:
            continue
        ss = np.random.SeedSequence([int(seed) & 0xFFFFFFFF, zlib.crc32(name.encode()), copy])
        aug_seed, sample_seed = ss.spawn(2)
        try:
            shape = mesh if copy == 0 else augment_mesh(mesh, np.random.default_rng(aug_seed), config=augment)
            samples = sample_sdf(shape, config=config, seed=int(sample_seed.generate_state(1)[0]))
        except CoreppError as err:
            raise CoreppError(f"shape {name!r} copy {copy}: {err.problem}", path=path) from err
        _save_npz(path, samples, mesh_digest=digest, name=name, copy=copy)
    return paths


def load_samples(path: str | Path) -> SdfSamples:
    """Read a cache file written by :func:`build_sample_cache`.

    Raises:
        CoreppError: If it is missing, corrupt or lacks the arrays.
    """
    p = Path(path)
    if not p.is_file():
        raise CoreppError("SDF sample file not found", path=p)
    try:
        with np.load(p) as data:
            pts = np.asarray(data["points_m"], dtype=np.float32)
            sdf = np.asarray(data["sdf_m"], dtype=np.float32)
    except (OSError, ValueError, KeyError, zlib.error, EOFError, zipfile.BadZipFile) as err:
        raise CoreppError(f"cannot read SDF samples ({err})", path=p) from err
    if pts.ndim != 2 or pts.shape[1] != 3 or sdf.shape != (pts.shape[0],):
        raise CoreppError(f"SDF samples have shapes {pts.shape} and {sdf.shape}", path=p)
    return SdfSamples(points_m=pts, sdf_m=sdf)
