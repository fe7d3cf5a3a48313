"""Latent -> decoder -> watertight mesh -> volume: the one implementation, for everything that decodes.

A :class:`Decoding` is built once per decoder and owns what a decode needs: the decoder, the query cube it was
trained in, its loss clamp (:func:`corepp.weights.decoder_clamp_m`, which the meshers need for a clamp-trained
SDF), the mesher set up for that clamp (:class:`corepp.meshing.MeshingConfig`) and the precision. The settings
name the mesher by its mode (``meshing="star"``); the :class:`~corepp.meshing.MeshingConfig` made from it is
:attr:`Decoding.mesher`.

:class:`corepp.complete.Completer`, the validation of both training stages (:mod:`corepp.train.decoder`,
:mod:`corepp.train.encoder`), ``corepp complete-cloud``, the volume head's targets and the benchmark all decode
with :meth:`Decoding.decode`, so a volume in a training log, a table and the viewer come from the same code with
the same failure rules: a mesher failure gives no mesh and no volume; a mesh whose volume cannot be measured
(open, or inconsistently wound) keeps its mesh for looking at but has no volume. Neither is ever a number.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import trimesh

from corepp import weights
from corepp.accel import Dtype
from corepp.errors import CoreppError
from corepp.meshing import MeshingConfig, MeshMode, MeshResult, QueryCube, mesh_sdf, mesh_sdf_batch
from corepp.metrics import mesh_volume_ml
from corepp.models import DeepSDFDecoder, decoder_batch_sdf, decoder_sdf
from corepp.weights import decoder_clamp_m

__all__ = ["Decoded", "Decoding", "manifest_cube"]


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


@dataclass(frozen=True, eq=False)
class Decoding:
    """One decoder's decode path, built once (:meth:`load`, :meth:`from_manifest` or :meth:`build`).

    Attributes:
        decoder: The decoder (any device; dropout is off in :func:`corepp.models.decoder_sdf`).
        cube: Where the mesher queries: the cube the decoder was trained in (:func:`manifest_cube`).
        clamp_m: The decoder's training loss clamp (None: unknown, the SDF is taken as a true one).
        mesher: The mesher, set up for ``clamp_m`` (:meth:`corepp.meshing.MeshingConfig.for_learned_sdf`).
        dtype: Decoder precision (``float32``, ``bfloat16``, or ``auto``: bf16 where native).
        manifest: The decoder's weights manifest (empty for a decoder in training); the volume head and the
            cloud fit's latent prior are tied to it by its sha256.
    """

    decoder: DeepSDFDecoder
    cube: QueryCube
    clamp_m: float | None
    mesher: MeshingConfig
    dtype: Dtype = "float32"
    manifest: Mapping[str, Any] = field(default_factory=dict)

    @classmethod
    def build(cls, decoder: DeepSDFDecoder, *, cube: QueryCube, clamp_m: float | None, meshing: MeshMode = "star",
              dtype: Dtype = "float32", manifest: Mapping[str, Any] | None = None, **mesher_fields: Any) -> Decoding:
        """The decode path of ``decoder`` with the mesher ``meshing`` set up for ``clamp_m``; ``mesher_fields``
        are other :class:`~corepp.meshing.MeshingConfig` fields (``coarse_resolution``, ``star``, ...)."""
        mesher = MeshingConfig.for_learned_sdf(meshing, clamp_m=clamp_m, **mesher_fields)
        return cls(decoder, cube, clamp_m, mesher, dtype, dict(manifest or {}))

    @classmethod
    def from_manifest(cls, decoder: DeepSDFDecoder, manifest: Mapping[str, Any], *, meshing: MeshMode = "star",
                      dtype: Dtype = "float32", path: str | Path | None = None, **mesher_fields: Any) -> Decoding:
        """The decode path of a saved decoder: its cube and clamp from its ``manifest`` (``path``, the manifest
        file, is named in the error of a malformed cube)."""
        return cls.build(decoder, cube=manifest_cube(manifest, path=path), clamp_m=decoder_clamp_m(manifest),
                         meshing=meshing, dtype=dtype, manifest=manifest, **mesher_fields)

    @classmethod
    def load(cls, path: str | Path | None = None, *, device: torch.device | str | None = None,
             meshing: MeshMode = "star", dtype: Dtype = "float32", **mesher_fields: Any) -> Decoding:
        """Load decoder weights (a path stem; default: the shipped decoder) and build their decode path."""
        path = path or weights.default_paths()["decoder"]
        decoder, manifest = weights.load_model(path, expect_architecture="deepsdf-decoder")
        decoder.to(device if device is not None else "cpu").eval()
        return cls.from_manifest(decoder, manifest, meshing=meshing, dtype=dtype, path=weights.model_paths(path)[1],
                                 **mesher_fields)

    @property
    def meshing(self) -> MeshMode:
        """The mesher's mode (what the settings call ``meshing``)."""
        return self.mesher.mode

    def with_meshing(self, meshing: MeshMode, **mesher_fields: Any) -> Decoding:
        """The same decoder, cube, clamp and precision with another mesher (at its defaults but ``mesher_fields``)."""
        return replace(self, mesher=MeshingConfig.for_learned_sdf(meshing, clamp_m=self.clamp_m, **mesher_fields))

    def decode(self, latents: np.ndarray, *, together: bool | None = None) -> list[Decoded]:
        """Mesh each latent's zero level set inside the cube and measure its volume.

        Args:
            latents: ``[K, L]`` (or one ``[L]``) latents.
            together: Solve all latents' rays in one decoder call per solver step
                (:func:`corepp.meshing.mesh_sdf_batch`), or mesh them one after another
                (:func:`corepp.meshing.mesh_sdf`). None: together for the ``star`` mesher with several latents
                (what :meth:`corepp.complete.Completer.complete_batch` does), else one after another. The two
                agree to float rounding (GEMM shapes differ).

        Returns:
            One :class:`Decoded` per latent, in order; failures are results, never exceptions.
        """
        decoder = self.decoder
        z = np.asarray(latents, dtype=np.float32)
        z = z[None] if z.ndim == 1 else z
        if z.ndim != 2 or z.shape[1] != decoder.latent_size:
            raise CoreppError(f"latents must be [K, {decoder.latent_size}], got {list(z.shape)}")
        if len(z) == 0:
            return []
        if together is None:
            together = self.mesher.mode == "star" and len(z) > 1
        if together:
            timer: dict[str, float] = {"decoder": 0.0}
            t = time.perf_counter()
            results = mesh_sdf_batch(decoder_batch_sdf(decoder, z, dtype=self.dtype, timer=timer), len(z),
                                     cube=self.cube, config=self.mesher)
            decoder_ms = timer["decoder"] / len(z)
            meshing_ms = ((time.perf_counter() - t) * 1000 - timer["decoder"]) / len(z)
            return [_measure(res, decoder_ms, meshing_ms) for res in results]
        return [self._decode_alone(latent) for latent in z]

    def decode_one(self, latent: np.ndarray) -> Decoded:
        """:meth:`decode` of one ``[L]`` latent."""
        return self.decode(np.asarray(latent)[None])[0]

    def _decode_alone(self, latent: np.ndarray) -> Decoded:
        lat = torch.from_numpy(np.ascontiguousarray(latent))
        decoder_ms = 0.0

        def sdf(points_m: np.ndarray) -> np.ndarray:
            nonlocal decoder_ms
            t_call = time.perf_counter()
            out = decoder_sdf(self.decoder, lat, points_m, dtype=self.dtype)
            decoder_ms += (time.perf_counter() - t_call) * 1000
            return out

        t = time.perf_counter()
        res = mesh_sdf(sdf, cube=self.cube, config=self.mesher)
        return _measure(res, decoder_ms, (time.perf_counter() - t) * 1000 - decoder_ms)
