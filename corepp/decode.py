"""Latent -> decoder -> watertight mesh -> volume: the one implementation, for everything that decodes.

:class:`corepp.complete.Completer`, the validation of both training stages (:mod:`corepp.train.decoder`,
:mod:`corepp.train.encoder`), ``corepp complete-cloud``, the volume head's targets and the benchmark all call
:func:`decode_latents`, so a volume in a training log, a table and the viewer come from the same code with
the same failure rules: a mesher failure gives no mesh and no volume; a mesh whose volume cannot be measured
(open, or inconsistently wound) keeps its mesh for looking at but has no volume. Neither is ever a number.

The query cube and the mesher come from the decoder's manifest (:func:`manifest_cube`,
:func:`manifest_meshing`): the cube the decoder was trained in and its loss clamp
(:func:`corepp.weights.decoder_clamp_m`), which the meshers need for a clamp-trained SDF.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import trimesh

from corepp.accel import Dtype
from corepp.errors import CoreppError
from corepp.meshing import MeshingConfig, MeshMode, MeshResult, QueryCube, mesh_sdf, mesh_sdf_batch
from corepp.metrics import mesh_volume_ml
from corepp.models import DeepSDFDecoder, decoder_batch_sdf, decoder_sdf
from corepp.weights import decoder_clamp_m

__all__ = ["Decoded", "decode_latents", "manifest_cube", "manifest_meshing"]


@dataclass(frozen=True)
class Decoded:
    """One latent, decoded.

    Attributes:
        mesh: The watertight mesh in metres (the decoder's canonical frame); None when meshing failed. Kept
            when only its volume failed (e.g. inconsistent winding), for looking at.
        volume_ml: Its volume by signed tetrahedra, or None (never a silent 0).
        status: ``"ok"`` exactly when ``volume_ml`` is a number.
        reason: Why it failed, or the mesher's notes on a success (e.g. ``star``: doubtful rays, grid fallback).
        n_queries: Decoder queries made by the mesher for this latent.
        decoder_ms, meshing_ms, volume_ms: Wall time of the decoder calls, of the mesher's own work and of
            the volume; when several latents are meshed together the first two are the batch's share.
    """

    mesh: trimesh.Trimesh | None
    volume_ml: float | None
    status: Literal["ok", "failed"]
    reason: str
    n_queries: int
    decoder_ms: float
    meshing_ms: float
    volume_ms: float

    @property
    def ok(self) -> bool:
        return self.status == "ok"

    @property
    def timings_ms(self) -> dict[str, float]:
        """``{"decoder", "meshing", "volume"}`` in ms (the stage names of :data:`corepp.complete.STAGES`)."""
        return {"decoder": self.decoder_ms, "meshing": self.meshing_ms, "volume": self.volume_ms}


def manifest_cube(manifest: Mapping[str, Any], *, path: str | Path | None = None) -> QueryCube:
    """The query cube a decoder was trained in (its manifest's ``query_cube``; the published cube if absent).

    ``path`` (the manifest file) is named in the error of a malformed cube.
    """
    return QueryCube.from_dict(manifest["query_cube"], path=path) if "query_cube" in manifest else QueryCube()


def manifest_meshing(manifest: Mapping[str, Any], mode: MeshMode, **overrides: Any) -> MeshingConfig:
    """Mesher ``mode`` set up for this decoder's loss clamp (``overrides``: other :class:`MeshingConfig` fields)."""
    return MeshingConfig.for_learned_sdf(mode, clamp_m=decoder_clamp_m(manifest), **overrides)


def _measure(res: MeshResult, decoder_ms: float, meshing_ms: float) -> Decoded:
    t = time.perf_counter()
    if not res.ok or res.mesh is None:
        return Decoded(None, None, "failed", res.reason or "meshing failed", res.n_queries, decoder_ms, meshing_ms,
                       (time.perf_counter() - t) * 1000)
    try:
        volume = mesh_volume_ml(res.mesh)
    except CoreppError as err:  # e.g. inconsistent winding: the mesh is still worth showing
        return Decoded(res.mesh, None, "failed", str(err), res.n_queries, decoder_ms, meshing_ms,
                       (time.perf_counter() - t) * 1000)
    return Decoded(res.mesh, volume, "ok", res.reason, res.n_queries, decoder_ms, meshing_ms,
                   (time.perf_counter() - t) * 1000)


def decode_latents(
    decoder: DeepSDFDecoder,
    latents: np.ndarray,
    *,
    cube: QueryCube,
    meshing: MeshingConfig,
    dtype: Dtype = "float32",
    together: bool | None = None,
) -> list[Decoded]:
    """Mesh each latent's zero level set inside ``cube`` and measure its volume.

    Args:
        decoder: The decoder (any device; dropout is off in :func:`corepp.models.decoder_sdf`).
        latents: ``[K, L]`` (or one ``[L]``) latents.
        cube: Where the mesher queries (:func:`manifest_cube`).
        meshing: The mesher (:func:`manifest_meshing`).
        dtype: Decoder precision (``float32``, ``bfloat16``, or ``auto``: bf16 where native).
        together: Solve all latents' rays in one decoder call per solver step
            (:func:`corepp.meshing.mesh_sdf_batch`), or mesh them one after another (:func:`corepp.meshing.mesh_sdf`).
            None: together for the ``star`` mesher with several latents (what :meth:`corepp.complete.Completer.
            complete_batch` does), else one after another. The two agree to float rounding (GEMM shapes differ).

    Returns:
        One :class:`Decoded` per latent, in order; failures are results, never exceptions.
    """
    z = np.asarray(latents, dtype=np.float32)
    z = z[None] if z.ndim == 1 else z
    if z.ndim != 2 or z.shape[1] != decoder.latent_size:
        raise CoreppError(f"latents must be [K, {decoder.latent_size}], got {list(z.shape)}")
    if len(z) == 0:
        return []
    if together is None:
        together = meshing.mode == "star" and len(z) > 1
    if together:
        timer: dict[str, float] = {"decoder": 0.0}
        t = time.perf_counter()
        results = mesh_sdf_batch(decoder_batch_sdf(decoder, z, dtype=dtype, timer=timer), len(z), cube=cube,
                                 config=meshing)
        decoder_ms = timer["decoder"] / len(z)
        meshing_ms = ((time.perf_counter() - t) * 1000 - timer["decoder"]) / len(z)
        return [_measure(res, decoder_ms, meshing_ms) for res in results]
    return [_decode_one(decoder, latent, cube=cube, meshing=meshing, dtype=dtype) for latent in z]


def _decode_one(decoder: DeepSDFDecoder, latent: np.ndarray, *, cube: QueryCube, meshing: MeshingConfig,
                dtype: Dtype) -> Decoded:
    lat = torch.from_numpy(np.ascontiguousarray(latent))
    decoder_ms = 0.0

    def sdf(points_m: np.ndarray) -> np.ndarray:
        nonlocal decoder_ms
        t_call = time.perf_counter()
        out = decoder_sdf(decoder, lat, points_m, dtype=dtype)
        decoder_ms += (time.perf_counter() - t_call) * 1000
        return out

    t = time.perf_counter()
    res = mesh_sdf(sdf, cube=cube, config=meshing)
    return _measure(res, decoder_ms, (time.perf_counter() - t) * 1000 - decoder_ms)
