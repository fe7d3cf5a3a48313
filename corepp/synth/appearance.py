"""Surface colours (albedo) of tubers, tare and the conveyor belt, as functions of position on the object.

Colours are evaluated in each object's own frame, so texture sticks to the surface as the object moves and
turns. Skin = cultivar base colour x smooth 3D value noise (blotches), plus dark lenticels (sub-mm dots),
darker eyes and, for field-harvested cultivars, soil. The field cultivar (Sayaka) is darker than the barn
ones and mottled with soil at two scales, as the real field tubers are, so colour alone does not separate
it from the soil clods it travels with. The belt is dark rubber with transverse ribs and, on field rows,
soil dust.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.ndimage import map_coordinates
from scipy.spatial import cKDTree

from corepp.arrays import Float32Array, Float64Array, FloatArray

__all__ = ["SKIN_RGB", "FIELD_CULTIVARS", "SkinModel", "TareModel", "BeltModel"]

# Linear-ish base skin colours (0..1) per cultivar: Sayaka darker buff (field-grown, before washing),
# Kitahime pale yellow, Corolle yellow.
SKIN_RGB: dict[str, tuple[float, float, float]] = {
    "Sayaka": (0.52, 0.40, 0.27),
    "Kitahime": (0.80, 0.68, 0.48),
    "Corolle": (0.84, 0.71, 0.42),
}
# Field-harvested cultivars (soil on skin and belt, tare); the others come from the barn (clean).
FIELD_CULTIVARS = frozenset({"Sayaka"})
_SOIL_RGB = np.array([0.34, 0.24, 0.15])


class _ValueNoise3D:
    """Smooth random field on a lattice with ``cell_m`` spacing (trilinear), values in about [-1, 1]."""

    def __init__(self, lo_m: Float64Array, hi_m: Float64Array, cell_m: float, rng: np.random.Generator) -> None:
        self.lo = lo_m - 2 * cell_m
        self.cell = cell_m
        shape = np.ceil((hi_m - self.lo) / cell_m).astype(int) + 3
        self.grid = rng.uniform(-1.0, 1.0, tuple(shape))

    def __call__(self, points_m: FloatArray) -> Float64Array:
        coords = ((points_m - self.lo) / self.cell).T
        return map_coordinates(self.grid, coords, order=1, mode="nearest")


@dataclass
class SkinModel:
    """Skin colour of one tuber (object frame); ``base`` and ``soil_rgb`` are RGB in [0, 1]."""

    base: Float64Array
    blotch: _ValueNoise3D
    fine: _ValueNoise3D
    soil: _ValueNoise3D | None
    soil_fine: _ValueNoise3D | None
    soil_level: float
    soil_rgb: Float64Array
    lenticels: cKDTree
    lenticel_radius_m: float
    eyes: cKDTree | None

    @classmethod
    def for_tuber(cls, mesh: trimesh.Trimesh, cultivar: str, rng: np.random.Generator) -> SkinModel:
        lo, hi = mesh.bounds
        base = np.array(SKIN_RGB.get(cultivar, SKIN_RGB["Sayaka"])) * rng.uniform(0.92, 1.06)
        base = base * np.exp(rng.normal(0.0, 0.03, 3))
        n_lent = int(mesh.area * 1e4 * rng.uniform(1.0, 2.0))  # ~1-2 per cm2
        face = rng.choice(len(mesh.faces), size=n_lent, p=mesh.area_faces / mesh.area)
        bary = rng.dirichlet(np.ones(3), size=n_lent)
        lent = np.einsum("ni,nij->nj", bary, mesh.triangles[face])
        eyes = mesh.metadata.get("eye_points_m")
        field = cultivar in FIELD_CULTIVARS
        return cls(
            base=base,
            blotch=_ValueNoise3D(lo, hi, 0.012, rng),
            fine=_ValueNoise3D(lo, hi, 0.002, rng),
            soil=_ValueNoise3D(lo, hi, 0.015, rng) if field else None,
            soil_fine=_ValueNoise3D(lo, hi, 0.004, rng) if field else None,
            soil_level=rng.uniform(0.35, 0.7),
            soil_rgb=_SOIL_RGB * rng.uniform(0.8, 1.1) * np.exp(rng.normal(0.0, 0.04, 3)),
            lenticels=cKDTree(lent),
            lenticel_radius_m=rng.uniform(0.0004, 0.0007),
            eyes=cKDTree(np.asarray(eyes)) if eyes is not None and len(eyes) else None,
        )

    def albedo(self, points_m: FloatArray) -> Float64Array:
        """Nx3 colours in [0, 1] at ``(N, 3)`` object-frame surface points (metres)."""
        shade = 1.0 + 0.07 * self.blotch(points_m) + 0.05 * self.fine(points_m)
        rgb = self.base[None, :] * shade[:, None]
        dist, _ = self.lenticels.query(points_m, k=1, distance_upper_bound=0.002)
        dark = np.exp(-((np.minimum(dist, 0.01) / self.lenticel_radius_m) ** 2))
        rgb = rgb * (1.0 - 0.35 * dark[:, None]) + 0.35 * dark[:, None] * np.array([0.45, 0.33, 0.22])
        if self.eyes is not None:
            dist, _ = self.eyes.query(points_m, k=1, distance_upper_bound=0.01)
            eye = np.exp(-((np.minimum(dist, 0.02) / 0.0022) ** 2))
            rgb = rgb * (1.0 - 0.45 * eye[:, None])
        if self.soil is not None and self.soil_fine is not None:
            # Coarse patches of caked soil plus a fine mottle of specks everywhere.
            mottle = 0.7 * self.soil(points_m) + 0.45 * self.soil_fine(points_m)
            amount = np.clip((mottle - (1.0 - 2 * self.soil_level)) * 1.5, 0.0, 0.9)
            rgb = rgb * (1 - amount[:, None]) + amount[:, None] * self.soil_rgb
        return rgb


@dataclass
class TareModel:
    """Colour of a clod (soil brown) or a stone (grey), with mottling."""

    base: Float64Array
    noise: _ValueNoise3D

    @classmethod
    def for_object(cls, mesh: trimesh.Trimesh, rng: np.random.Generator) -> TareModel:
        kind = mesh.metadata.get("kind", "clod")
        if kind == "stone":
            base = rng.uniform(0.35, 0.6) * np.array([1.0, 0.96, 0.88]) * np.exp(rng.normal(0, 0.03, 3))
        else:
            base = _SOIL_RGB * rng.uniform(0.7, 1.2)
        lo, hi = mesh.bounds
        return cls(base=base, noise=_ValueNoise3D(lo, hi, 0.002, rng))

    def albedo(self, points_m: FloatArray) -> Float64Array:
        """Nx3 colours in [0, 1] at ``(N, 3)`` object-frame surface points (metres)."""
        return self.base[None, :] * (1.0 + 0.15 * self.noise(points_m))[:, None]


@dataclass
class BeltModel:
    """Conveyor belt texture as a function of belt coordinates (x across, y along the belt, metres)."""

    base: float
    rib_pitch_m: float
    noise_coarse: Float64Array
    noise_fine: Float32Array
    dust: float
    cell_coarse_m: float = 0.02
    cell_fine_m: float = 0.0015
    rib_darkness: float = 0.55
    rib_share: float = 0.12
    coarse_amp: float = 0.12
    fine_amp: float = 0.10
    tint: tuple[float, float, float] = (1.0, 1.0, 1.03)

    @classmethod
    def random(cls, rng: np.random.Generator, *, field: bool, extent_m: float = 1.6) -> BeltModel:
        n_c = int(extent_m / 0.02) + 4
        n_f = int(extent_m / 0.0015) + 4
        return cls(
            base=rng.uniform(0.10, 0.16),
            rib_pitch_m=rng.uniform(0.035, 0.05),
            noise_coarse=rng.uniform(-1, 1, (n_c, n_c)),
            noise_fine=rng.uniform(-1, 1, (n_f, n_f)).astype(np.float32),
            dust=rng.uniform(0.25, 0.5) if field else 0.0,
            # Belts differ between runs and wear: groove darkness and width, blotchiness, grain and tint.
            rib_darkness=float(rng.uniform(0.4, 0.85)),
            rib_share=float(rng.uniform(0.06, 0.22)),
            coarse_amp=float(rng.uniform(0.05, 0.25)),
            fine_amp=float(rng.uniform(0.04, 0.18)),
            tint=(float(rng.uniform(0.96, 1.04)), 1.0, float(rng.uniform(0.98, 1.08))),
        )

    def albedo_grid(self, x_m: FloatArray, y_m: FloatArray) -> Float32Array:
        """HxWx3 float32 colours in [0, 1] of the belt on the grid ``y_m[i] x x_m[j]`` (belt coordinates, metres).

        The belt is seen head-on, so an image of it samples an axis-aligned grid of belt coordinates; the
        texture lookups are then separable (row and column indices computed once), which is much faster
        than interpolating every pixel's coordinates independently.
        """
        half = 0.8
        x_m = np.asarray(x_m, dtype=np.float64)
        y_m = np.asarray(y_m, dtype=np.float64)
        # Coarse noise: bilinear, wrapping.
        n_cy, n_cx = self.noise_coarse.shape
        cy, cx = (y_m + half) / self.cell_coarse_m, (x_m + half) / self.cell_coarse_m
        iy, ix = np.floor(cy).astype(np.int64), np.floor(cx).astype(np.int64)
        fy, fx = (cy - iy).astype(np.float32)[:, None], (cx - ix).astype(np.float32)[None, :]
        g = self.noise_coarse.astype(np.float32)
        y0, y1 = (iy % n_cy)[:, None], ((iy + 1) % n_cy)[:, None]
        x0, x1 = (ix % n_cx)[None, :], ((ix + 1) % n_cx)[None, :]
        coarse = ((1 - fy) * ((1 - fx) * g[y0, x0] + fx * g[y0, x1])
                  + fy * ((1 - fx) * g[y1, x0] + fx * g[y1, x1]))
        # Fine noise: nearest cell, wrapping.
        n_fy, n_fx = self.noise_fine.shape
        jy = np.rint((y_m + half) / self.cell_fine_m).astype(np.int64) % n_fy
        jx = np.rint((x_m + half) / self.cell_fine_m).astype(np.int64) % n_fx
        fine = self.noise_fine[jy[:, None], jx[None, :]]
        phase = np.mod(y_m / self.rib_pitch_m, 1.0)
        # Dark grooves between ribs.
        rib = np.where(phase < self.rib_share, self.rib_darkness, 1.0).astype(np.float32)[:, None]
        grey = np.float32(self.base) * (1.0 + np.float32(self.coarse_amp) * coarse
                                        + np.float32(self.fine_amp) * fine) * rib
        rgb = np.stack([grey * np.float32(t) for t in self.tint], axis=-1)
        if self.dust > 0:
            amount = np.clip(np.float32(self.dust) * (0.6 + 0.5 * coarse) + 0.1 * fine, 0.0, 0.8)[..., None]
            rgb = rgb * (1 - amount) + amount * (_SOIL_RGB * 0.8).astype(np.float32)
        return rgb.astype(np.float32)
