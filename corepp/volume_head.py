"""A volume head: latent -> volume without building a mesh, fitted to one decoder's exact mesher.

Why: for a fixed decoder the volume a completion reports is a deterministic, smooth function of the 32-d
latent (decoder -> ``star`` mesher -> signed-tetrahedra volume). The mesher costs ≈520 decoder queries per
tuber at ≈3.67 MFLOP each (≈1.9 GFLOP, 6-8 decoder calls); the head is a 32 -> 128 -> 128 -> 1 MLP, ≈0.04
MFLOP, one call for a whole batch, i.e. about 50,000 x fewer FLOPs. Where a person looks at the shape (the
viewer, ``corepp complete --out``) the mesh is still built.

How it is fitted (:func:`fit_volume_head`): the training latents of the decoder, plus latents perturbed
around them (Gaussian, a fraction of the latents' per-dimension spread: an encoder's predictions are off
the training latents by about that much) and interpolated between random pairs (slightly beyond both ends),
are meshed with the completer's exact decode path (the decoder's :class:`corepp.decode.Decoding`, ``star``) in
batches (:func:`corepp.meshing.mesh_sdf_batch`); the head
regresses log volume on standardised latents (a relative error, the same for a 50 ml and a 400 ml tuber).
A held-out tenth of the fitted latents gives the head's error against the mesher, stored in its manifest.

The head is saved as safetensors + a JSON manifest (:mod:`corepp.weights`) that records the decoder's
sha256: loading it for another decoder is a :class:`~corepp.errors.CoreppError` (refit it).
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn
from tqdm import tqdm

from corepp import weights
from corepp.config_io import DictConfig
from corepp.decode import Decoding
from corepp.errors import CoreppError

__all__ = ["VolumeHeadConfig", "VolumeHead", "fit_volume_head", "save_volume_head", "load_volume_head",
           "mesher_volumes_ml", "KIND"]

KIND = "volume-head"


@dataclass(frozen=True)
class VolumeHeadConfig(DictConfig):
    """How to fit a head (defaults are the shipped ones).

    Attributes:
        hidden: Width of the two hidden layers.
        perturbed_per_latent: Perturbed copies of each training latent.
        perturb_scales: Their Gaussian std, as fractions of the latents' per-dimension std (cycled).
        interpolated: Latents on segments between random pairs of training latents.
        interpolate_range: The segment parameter is uniform in this range (beyond [0, 1] = a little outside).
        holdout_fraction: Share of the meshed latents kept out of the fit to measure the head's error.
        steps: Full-batch Adam steps.
        lr: Peak learning rate (cosine decay to 1 % of it).
        weight_decay: AdamW weight decay.
        mesh_batch: Shapes meshed per :func:`corepp.meshing.mesh_sdf_batch` call.
        seed: Seed of the sampling and of the head's initialisation.
    """

    hidden: int = 128
    perturbed_per_latent: int = 8
    perturb_scales: tuple[float, ...] = (0.25, 0.5, 0.75, 1.0)
    interpolated: int = 1000
    interpolate_range: tuple[float, float] = (-0.15, 1.15)
    holdout_fraction: float = 0.1
    steps: int = 3000
    lr: float = 3e-3
    weight_decay: float = 1e-4
    mesh_batch: int = 64
    seed: int = 0


class VolumeHead(nn.Module):
    """Latent -> volume (ml): standardise, MLP (SiLU), log volume out.

    Args:
        latent_size: L of the decoder's latents.
        hidden: Hidden width.
    """

    # Buffers (saved with the weights), declared so that they type as tensors.
    z_mean: torch.Tensor
    z_std: torch.Tensor
    log_v_mean: torch.Tensor
    log_v_std: torch.Tensor

    def __init__(self, latent_size: int, hidden: int = 128) -> None:
        super().__init__()
        self.latent_size = int(latent_size)
        self.hidden = int(hidden)
        self.register_buffer("z_mean", torch.zeros(self.latent_size))
        self.register_buffer("z_std", torch.ones(self.latent_size))
        self.register_buffer("log_v_mean", torch.zeros(()))
        self.register_buffer("log_v_std", torch.ones(()))
        self.net = nn.Sequential(nn.Linear(self.latent_size, self.hidden), nn.SiLU(),
                                 nn.Linear(self.hidden, self.hidden), nn.SiLU(), nn.Linear(self.hidden, 1))

    def standardised_log_volume(self, latents: torch.Tensor) -> torch.Tensor:
        return self.net((latents - self.z_mean) / self.z_std).squeeze(1)

    def log_volume(self, latents: torch.Tensor) -> torch.Tensor:
        """``[B, L]`` latents -> ``[B]`` natural logs of the volumes in ml (what the network regresses)."""
        return self.standardised_log_volume(latents) * self.log_v_std + self.log_v_mean

    def forward(self, latents: torch.Tensor) -> torch.Tensor:
        """``[B, L]`` latents -> ``[B]`` volumes in ml."""
        return torch.exp(self.log_volume(latents))

    def predict_ml(self, latents: np.ndarray) -> np.ndarray:
        """Volumes (ml, float64) of ``[B, L]`` (or ``[L]``) latents; deterministic, no autograd."""
        z = np.asarray(latents, dtype=np.float32)
        z = z[None] if z.ndim == 1 else z
        if z.ndim != 2 or z.shape[1] != self.latent_size:
            raise CoreppError(f"volume head expects [B, {self.latent_size}] latents, got {list(z.shape)}")
        with torch.inference_mode():
            return self(torch.from_numpy(np.ascontiguousarray(z))).double().numpy()


# ------------------------------------------------------------------------------------------------ targets
def mesher_volumes_ml(decoding: Decoding, latents: np.ndarray, *, batch: int = 64,
                      progress: bool = False) -> np.ndarray:
    """The completer's mesh volume (ml) of each latent; NaN where the mesher fails.

    Meshes ``batch`` latents per :func:`corepp.meshing.mesh_sdf_batch` call (one decoder GEMM per solver step
    for all their rays) with :meth:`corepp.decode.Decoding.decode`, the completer's decode path.
    """
    z = np.asarray(latents, dtype=np.float32)
    out = np.full(len(z), np.nan)
    starts = range(0, len(z), batch)
    for s in tqdm(starts, desc="mesh latents", unit="batch", disable=not progress):
        decoded = decoding.decode(z[s : s + batch], together=True)
        for i, d in enumerate(decoded):
            if d.ok:
                out[s + i] = d.volume_ml
    return out


def _augmented_latents(train: np.ndarray, config: VolumeHeadConfig, rng: np.random.Generator) -> np.ndarray:
    std = train.std(axis=0) if len(train) > 1 else np.full(train.shape[1], 0.05)
    std = np.maximum(std, 1e-3)
    parts = [train]
    for k in range(config.perturbed_per_latent):
        scale = config.perturb_scales[k % len(config.perturb_scales)]
        parts.append(train + rng.normal(size=train.shape) * std * scale)
    if config.interpolated and len(train) > 1:
        a = rng.integers(0, len(train), config.interpolated)
        b = (a + rng.integers(1, len(train), config.interpolated)) % len(train)
        t = rng.uniform(*config.interpolate_range, size=(config.interpolated, 1))
        parts.append(train[a] * (1 - t) + train[b] * t)
    return np.concatenate(parts).astype(np.float32)


# ------------------------------------------------------------------------------------------------ fitting
def _train_head(z: np.ndarray, v: np.ndarray, config: VolumeHeadConfig) -> VolumeHead:
    torch.manual_seed(config.seed)
    head = VolumeHead(z.shape[1], config.hidden)
    zt = torch.from_numpy(z.astype(np.float32))
    log_v = torch.from_numpy(np.log(v).astype(np.float32))
    head.z_mean.copy_(zt.mean(0))
    head.z_std.copy_(zt.std(0).clamp_min(1e-4) if len(zt) > 1 else torch.ones(z.shape[1]))
    head.log_v_mean.copy_(log_v.mean())
    head.log_v_std.copy_(log_v.std().clamp_min(1e-3) if len(log_v) > 1 else torch.ones(()))
    target = (log_v - head.log_v_mean) / head.log_v_std
    opt = torch.optim.AdamW(head.net.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, config.steps, eta_min=config.lr * 0.01)
    for _ in range(config.steps):
        loss = torch.nn.functional.mse_loss(head.standardised_log_volume(zt), target)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
    head.eval()
    return head


def _errors(pred: np.ndarray, truth: np.ndarray) -> dict[str, float]:
    d = pred - truth
    return {"n": int(len(d)), "rmse_ml": float(np.sqrt(np.mean(d**2))), "max_abs_ml": float(np.abs(d).max()),
            "mean_abs_rel_pct": float(100 * np.mean(np.abs(d) / truth))}


def fit_volume_head(decoding: Decoding, train_latents: np.ndarray, *, config: VolumeHeadConfig = VolumeHeadConfig(),
                    progress: bool = False) -> tuple[VolumeHead, dict[str, Any]]:
    """Mesh the training latents (plus perturbed and interpolated ones) with ``decoding`` (a saved decoder's,
    ``star`` mesher: what the completer measures) and fit a head to their volumes.

    Returns:
        ``(head, manifest)``: the manifest holds the decoder's sha256, the mesher that made the targets, the
        config, the volume range seen and the head's error against the mesher on the held-out latents.
    """
    if decoding.meshing != "star" or not decoding.manifest:
        raise CoreppError(f"a volume head is fitted to a saved decoder's star mesher, got {decoding.meshing!r}"
                          f"{'' if decoding.manifest else ' without a decoder manifest'}")
    decoder, decoder_manifest = decoding.decoder, decoding.manifest
    train = np.asarray(train_latents, dtype=np.float32)
    if train.ndim != 2 or train.shape[1] != decoder.latent_size or len(train) < 2:
        raise CoreppError(f"need at least 2 training latents of size {decoder.latent_size}, got {list(train.shape)}")
    if not np.isfinite(train).all():
        raise CoreppError("training latents hold NaN or infinite values")
    rng = np.random.default_rng(config.seed)
    z = _augmented_latents(train, config, rng)
    t0 = time.perf_counter()
    v = mesher_volumes_ml(decoding, z, batch=config.mesh_batch, progress=progress)
    mesh_s = time.perf_counter() - t0
    keep = np.isfinite(v) & (v > 0)
    if keep.sum() < 10:
        raise CoreppError(f"only {int(keep.sum())} of {len(v)} latents could be meshed: is this decoder trained?")
    z, v = z[keep], v[keep]
    order = rng.permutation(len(z))
    n_hold = max(1, int(round(config.holdout_fraction * len(z))))
    hold, fit = order[:n_hold], order[n_hold:]
    t0 = time.perf_counter()
    head = _train_head(z[fit], v[fit], config)
    fit_s = time.perf_counter() - t0
    holdout = _errors(head.predict_ml(z[hold]), v[hold])
    in_fit = _errors(head.predict_ml(z[fit]), v[fit])
    manifest = {
        "kind": KIND,
        "latent_size": int(decoder.latent_size),
        "hidden": head.hidden,
        "decoder_sha256": str(decoder_manifest["sha256"]),
        "decoder_file": str(decoder_manifest.get("file", "")),
        "targets": {"mesher": decoding.mesher.to_dict(), "volume": "signed tetrahedra of the star mesh",
                    "dtype": decoding.dtype, "n_train_latents": int(len(train)), "n_meshed": int(len(keep)),
                    "n_failed": int((~keep).sum()), "mesh_seconds": round(mesh_s, 1)},
        "volume_range_ml": [float(v.min()), float(v.max())],
        "config": config.to_dict(),
        "fit_seconds": round(fit_s, 1),
        "error_vs_mesher": {"holdout": holdout, "fit": in_fit},
    }
    return head, manifest


# ------------------------------------------------------------------------------------------------ files
def save_volume_head(head: VolumeHead, path: str | Path, manifest: Mapping[str, Any]) -> Path:
    """``<path>.safetensors`` + ``<path>.json`` (float32: the head is 21k parameters)."""

    return weights.save_tensors(path, dict(head.state_dict()), {**dict(manifest), "kind": KIND})


def load_volume_head(path: str | Path, *, decoder_manifest: Mapping[str, Any] | None = None
                     ) -> tuple[VolumeHead, dict[str, Any]]:
    """Load a head; with ``decoder_manifest``, refuse one fitted to a different decoder (sha256 differs).

    Raises:
        CoreppError: Naming the file, for a missing/corrupt head, a file that is not a volume head, or a
            decoder mismatch.
    """
    tensors, manifest = weights.load_tensors(path)
    _, json_path = weights.model_paths(path)
    if manifest.get("kind") != KIND:
        raise CoreppError(f"not a volume head (kind {manifest.get('kind')!r})", path=json_path)
    if decoder_manifest is not None and manifest.get("decoder_sha256") != decoder_manifest.get("sha256"):
        raise CoreppError(
            f"volume head was fitted to decoder {str(manifest.get('decoder_sha256'))[:12]}…, but the decoder in use is "
            f"{str(decoder_manifest.get('sha256'))[:12]}…: refit it with `corepp fit-volume-head --decoder D "
            f"--latents L --out {weights.model_paths(path)[0].with_suffix('')}`", path=json_path)
    head = VolumeHead(int(manifest["latent_size"]), int(manifest.get("hidden", 128)))
    try:
        head.load_state_dict(tensors, strict=True)
    except RuntimeError as err:
        raise CoreppError(
            f"volume head tensors do not fit its manifest ({str(err).splitlines()[0]})", path=json_path
        ) from err
    head.eval()
    return head, manifest
