"""The mesher's settings: the query cube, :class:`MeshingConfig` and the ``star`` mesher's own :class:`StarConfig`.

Both are stored (``to_dict`` / ``from_dict``, :mod:`corepp.config_io`): the volume head's manifest records the
mesher its targets were made with. Files written before ``StarConfig`` existed hold its twelve settings flat, as
``star_order``, ``star_fallback``, ...; :func:`nest_star_fields` reads them.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import numpy as np

from corepp.config_io import DictConfig, Migration
from corepp.errors import CoreppError
from corepp.metrics import MeshLike, as_vertices_faces

__all__ = ["QueryCube", "StarConfig", "MeshingConfig", "MESH_MODES", "MeshMode", "LEBEDEV_DIRECTIONS",
           "nest_star_fields"]

MESH_MODES: tuple[str, ...] = ("hull", "mcubes", "adaptive", "star")
MeshMode = Literal["hull", "mcubes", "adaptive", "star"]

#: Lebedev orders scipy provides (``scipy.integrate.lebedev_rule``) -> number of directions.
LEBEDEV_DIRECTIONS: dict[int, int] = {
    3: 6, 5: 14, 7: 26, 9: 38, 11: 50, 13: 74, 15: 86, 17: 110, 19: 146, 21: 170, 23: 194, 25: 230,
    27: 266, 29: 302, 31: 350, 35: 434, 41: 590, 47: 770, 53: 974, 59: 1202,
}


@dataclass(frozen=True)
class QueryCube(DictConfig):
    """The axis-aligned cube in which an SDF is queried (metres); stored in the decoder's manifest
    (``to_dict``/``from_dict``: :mod:`corepp.config_io`).

    The default (centred at the origin, ±77 mm) is the published one. The cube must be derived from the
    *training* shapes (:meth:`from_meshes`) and stored with the model — deriving it from the test ground
    truth, as the reference implementation does, leaks the answer into the prediction.
    """

    centre_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    half_extent_m: float = 0.077

    def __post_init__(self) -> None:
        if len(self.centre_m) != 3 or not all(math.isfinite(c) for c in self.centre_m):
            raise CoreppError(f"query cube centre must be 3 finite numbers, got {self.centre_m!r}")
        if not (math.isfinite(self.half_extent_m) and self.half_extent_m > 0):
            raise CoreppError(f"query cube half extent must be > 0 m, got {self.half_extent_m!r}")
        object.__setattr__(self, "centre_m", tuple(float(c) for c in self.centre_m))
        object.__setattr__(self, "half_extent_m", float(self.half_extent_m))

    @property
    def lower_m(self) -> np.ndarray:
        """The cube's minimum corner (metres)."""
        return np.asarray(self.centre_m) - self.half_extent_m

    @classmethod
    def from_meshes(
        cls,
        train_meshes: Sequence[MeshLike],
        *,
        margin: float = 0.05,
        centre_m: tuple[float, float, float] = (0.0, 0.0, 0.0),
    ) -> QueryCube:
        """The smallest cube around ``centre_m`` that holds every training mesh, enlarged by ``margin``.

        Args:
            train_meshes: The (centred) training shapes, in metres. Never the test shapes.
            margin: Relative enlargement (0.05 = 5 % larger half extent), so shapes slightly larger than any
                training shape are not cut by the cube.
            centre_m: The cube's centre; the shapes are expected centred at it.
        """
        if not len(train_meshes):
            raise CoreppError("cannot derive a query cube from zero training meshes")
        if not margin >= 0:
            raise CoreppError(f"margin must be >= 0, got {margin}")
        centre = np.asarray(centre_m, dtype=np.float64)
        half = 0.0
        for mesh in train_meshes:
            v, _ = as_vertices_faces(mesh)
            half = max(half, float(np.abs(v - centre).max()))
        return cls(centre_m=tuple(centre.tolist()), half_extent_m=half * (1.0 + margin))




@dataclass(frozen=True)
class StarConfig(DictConfig):
    """The ``star`` mesher's settings (:mod:`corepp.meshing.star`; nested in :attr:`MeshingConfig.star`).

    Attributes:
        order: Lebedev order of the fine rays (17 → 110 directions; the volume is the quadrature ⅓ Σ wᵢ rᵢ³,
            exact for radius functions whose cube has degree ≤ 17).
        coarse_order: Lebedev order of the coarse rays that are scanned end to end (7 → 26).
        scan_samples: Samples per coarse ray from the centre to the cube (brackets the outermost exit and
            counts the crossings).
        coarse_evals: Bracketed secant steps per coarse ray.
        min_evals, max_evals: Decoder evaluations per fine ray before the convergence test, and at most (a ray
            stops when its next secant step is below ``tol_m``).
        tol_m: Convergence tolerance of a ray's radius: the last step is below it (50 µm, under the ≈70 µm
            output staircase of a bf16 decoder; the unevaluated final step makes float32 far better).
        min_separation_m: The slope ∂sdf/∂r is estimated only from evaluations at least this far apart.
        min_slope: A fine ray whose radial SDF derivative (∇sdf·d, the cosine of the angle between ray and
            normal) is below this grazes the surface and is counted as doubtful.
        mesh_subdivisions: Icosphere subdivisions of the display mesh (4 → 2,562 vertices).
        max_suspect_fraction: Above this fraction of doubtful rays (multi-crossing, grazing, unconverged) the
            shape is taken as not star-shaped and ``fallback`` meshes it.
        fallback: Grid mesher used when the star mesh is not trusted (``"none"``: keep it with a note).
    """

    WHAT: ClassVar[str] = "star mesher"

    order: int = 17
    coarse_order: int = 7
    scan_samples: int = 8
    coarse_evals: int = 2
    min_evals: int = 2
    max_evals: int = 6
    tol_m: float = 5e-5
    min_separation_m: float = 2e-4
    min_slope: float = 0.2
    mesh_subdivisions: int = 4
    max_suspect_fraction: float = 0.05
    fallback: Literal["adaptive", "mcubes", "none"] = "adaptive"

    def __post_init__(self) -> None:
        for name in ("order", "coarse_order"):
            if getattr(self, name) not in LEBEDEV_DIRECTIONS:
                raise CoreppError(f"star.{name} must be a Lebedev order ({', '.join(map(str, LEBEDEV_DIRECTIONS))}), "
                                  f"got {getattr(self, name)}")
        if self.scan_samples < 2:
            raise CoreppError(f"star.scan_samples must be >= 2, got {self.scan_samples}")
        if self.coarse_evals < 0:
            raise CoreppError(f"star.coarse_evals must be >= 0, got {self.coarse_evals}")
        if not 1 <= self.min_evals <= self.max_evals:
            raise CoreppError(f"need 1 <= star.min_evals <= star.max_evals, got {self.min_evals}, {self.max_evals}")
        if not self.tol_m > 0:
            raise CoreppError(f"star.tol_m must be > 0, got {self.tol_m}")
        if not self.min_separation_m > 0:
            raise CoreppError(f"star.min_separation_m must be > 0, got {self.min_separation_m}")
        if not 0 < self.min_slope < 1:
            raise CoreppError(f"star.min_slope must be in (0, 1), got {self.min_slope}")
        if not 0 <= self.mesh_subdivisions <= 6:
            raise CoreppError(f"star.mesh_subdivisions must be in 0..6, got {self.mesh_subdivisions}")
        if not 0 <= self.max_suspect_fraction <= 1:
            raise CoreppError(f"star.max_suspect_fraction must be in [0, 1], got {self.max_suspect_fraction}")
        if self.fallback not in ("adaptive", "mcubes", "none"):
            raise CoreppError(f"star.fallback must be 'adaptive', 'mcubes' or 'none', got {self.fallback!r}")


def nest_star_fields(doc: dict[str, Any]) -> dict[str, Any]:
    """Migration of a stored :class:`MeshingConfig`: the flat ``star_<name>`` keys of files written before
    :class:`StarConfig` existed (the shipped volume head's manifest among them) become ``star.<name>``."""
    flat = {k: v for k, v in doc.items() if k.startswith("star_")}
    if not flat:
        return doc
    if "star" in doc:
        raise CoreppError(f"meshing settings hold both 'star' and the older flat keys {', '.join(sorted(flat))}")
    rest = {k: v for k, v in doc.items() if k not in flat}
    return {**rest, "star": {k.removeprefix("star_"): v for k, v in flat.items()}}


@dataclass(frozen=True)
class MeshingConfig(DictConfig):
    """How to turn an SDF into a mesh (``to_dict`` for manifests and result tables: :mod:`corepp.config_io`).

    Measured on 40 random ellipsoids (±77 mm cube; volume error mean / worst, median queries): ``hull`` 20³
    −28 % / −50 %, 8,000; ``mcubes`` 20³ −3.5 % / −8 %, 8,000; ``adaptive`` 16→64 −0.3 % / 0.5 %, ≈29k
    (a dense 65³ grid: 274,625); 8→32 −1.1 % / 2 %, ≈7k (cheaper than the published grid); 16→128 −0.07 %,
    ≈106k (dense: 2.1 M). ``star`` (the default, as everywhere in corepp) needs ≈520-650 queries per tuber
    on the shipped decoder (:func:`corepp.meshing.mesh_sdf_batch`).

    Attributes:
        mode: ``"star"`` (ours, the default: rays from the cube centre, for star-shaped bodies, with a grid
            fallback; see :func:`corepp.meshing.mesh_sdf_batch`), ``"hull"`` (published CoRe++),
            ``"mcubes"`` (CoRe) or ``"adaptive"`` (ours: the narrow-band grid, keeps concavities).
        grid_resolution: Grid points per axis for ``hull`` and ``mcubes`` (20 → 8,000 queries, as published).
        coarse_resolution: Cells per axis of the first ``adaptive`` level (16 → 17³ = 4,913 queries).
        target_resolution: Cells per axis of the finest ``adaptive`` level; ``coarse_resolution`` times a
            power of two (64 → the spacing of a 64³ voxel grid, 65³ nodes when dense).
        band_factor: A cell is refined when its corners change sign or the smallest corner |sdf| is below
            ``band_factor`` × the cell diagonal (1.0 is the Lipschitz-safe band of a true SDF).
        max_band_m: Cap of that band, for SDFs that saturate away from the surface (decoders trained with a
            clamped loss; see :mod:`corepp.meshing`). None = no cap (exact for true SDFs).
        dilate_cells: Rings of neighbouring cells added to the refined set at every level (use 1 with
            ``max_band_m``).
        largest_component_only: Keep only the connected component enclosing the largest volume (a tuber is
            one body; a learned SDF may add floating blobs). ``mcubes`` and ``adaptive`` only.
        hull_voxel_sizes_m: Voxel sizes of the ``hull`` retries when the hull is not watertight.
        query_batch_size: The SDF is called with at most this many points at a time.
        sdf_clamp_m: The clamp of the decoder's training loss (None: a true SDF). ``star`` caps its
            sphere-tracing steps at it, since beyond it the decoder only says "at least that far".
        star: The ``star`` mesher's own settings (:class:`StarConfig`).
    """

    MIGRATIONS: ClassVar[tuple[Migration, ...]] = (nest_star_fields,)
    WHAT: ClassVar[str] = "meshing"

    mode: MeshMode = "star"
    grid_resolution: int = 20
    coarse_resolution: int = 16
    target_resolution: int = 64
    band_factor: float = 1.0
    max_band_m: float | None = None
    dilate_cells: int = 0
    largest_component_only: bool = True
    hull_voxel_sizes_m: tuple[float, ...] = (0.01, 0.02, 0.03, 0.04, 0.05)
    query_batch_size: int = 65_536
    sdf_clamp_m: float | None = None
    star: StarConfig = field(default_factory=StarConfig)

    def __post_init__(self) -> None:
        if self.mode not in MESH_MODES:
            raise CoreppError(f"unknown meshing mode {self.mode!r}: use {', '.join(map(repr, MESH_MODES))}")
        if self.grid_resolution < 2:
            raise CoreppError(f"grid_resolution must be >= 2, got {self.grid_resolution}")
        if self.coarse_resolution < 1 or self.target_resolution < self.coarse_resolution:
            raise CoreppError(
                f"need 1 <= coarse_resolution <= target_resolution, got {self.coarse_resolution}, "
                f"{self.target_resolution}"
            )
        ratio = self.target_resolution // self.coarse_resolution
        if ratio * self.coarse_resolution != self.target_resolution or ratio & (ratio - 1):
            raise CoreppError(
                f"target_resolution ({self.target_resolution}) must be coarse_resolution "
                f"({self.coarse_resolution}) times a power of two"
            )
        if not self.band_factor > 0:
            raise CoreppError(f"band_factor must be > 0, got {self.band_factor}")
        if self.max_band_m is not None and not self.max_band_m > 0:
            raise CoreppError(f"max_band_m must be > 0 or None, got {self.max_band_m}")
        if self.dilate_cells < 0:
            raise CoreppError(f"dilate_cells must be >= 0, got {self.dilate_cells}")
        if self.query_batch_size < 1:
            raise CoreppError(f"query_batch_size must be >= 1, got {self.query_batch_size}")
        if self.sdf_clamp_m is not None and not self.sdf_clamp_m > 0:
            raise CoreppError(f"sdf_clamp_m must be > 0 or None, got {self.sdf_clamp_m}")
        if not isinstance(self.star, StarConfig):
            raise CoreppError(f"star must be a StarConfig, got {type(self.star).__name__}")

    @classmethod
    def for_learned_sdf(
        cls, mode: MeshMode, *, clamp_m: float | None, **overrides: Any
    ) -> MeshingConfig:
        """The mesher for a decoder trained with its loss clamped at ``±clamp_m`` (None: treat as a true SDF).

        ``adaptive`` (and ``star``, for its grid fallback) cap the band at half the clamp, with one ring of
        dilation; ``star`` also caps its sphere-tracing steps at the clamp. ``overrides`` set other fields
        (e.g. ``coarse_resolution=8, target_resolution=32``, or ``star=StarConfig(mesh_subdivisions=3)``).
        """
        if mode not in ("adaptive", "star") or clamp_m is None:
            return cls(mode=mode, **overrides)
        return cls(mode=mode, max_band_m=0.5 * float(clamp_m), dilate_cells=1, sdf_clamp_m=float(clamp_m), **overrides)

    @property
    def levels(self) -> int:
        """Number of refinement levels of ``adaptive`` after the coarse one."""
        return int(round(math.log2(self.target_resolution // self.coarse_resolution)))
