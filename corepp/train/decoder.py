"""Stage 1: train the DeepSDF decoder together with one latent per training shape (auto-decoder).

Loss = L1 between clamped predicted and clamped true signed distances (in decoder units, i.e. metres divided
by the decoder's ``coord_scale_m``) + ``code_reg_lambda * min(1, epoch / ramp) * mean ||z||`` (DeepSDF's code
regulariser). Latents start at N(0, 1/sqrt(L)) with max-norm 1. Decoder and latents have their own Adam
learning rates, halved every ``lr_halve_every`` epochs.

Every epoch ends with a checkpoint (resume by running the same command again); every ``val_every`` epochs
the validation shapes are reconstructed with the decoder frozen, meshed and compared with their ground-truth
points by Chamfer distance (decoded by :meth:`corepp.decode.Decoding.decode`, like every completion); the
snapshot with the lowest validation Chamfer distance is exported as the decoder weights
(``decoder.safetensors``) with the training latents (``train_latents.safetensors``). Resume, validation cadence
and best-epoch tracking are :mod:`corepp.train.loop`'s, shared with the encoder stage.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from corepp import accel, models, weights
from corepp.decode import Decoded, Decoding
from corepp.errors import CoreppError
from corepp.meshing import QueryCube
from corepp.metrics import surface_metrics
from corepp.records import Tuber
from corepp.sdf import SdfSampleConfig
from corepp.train.config import DecoderTrainConfig, ReconstructConfig
from corepp.train.init_from import init_decoder_from
from corepp.train.loop import Stage, run_epochs
from corepp.train.reconstruct import reconstruct_from_samples
from corepp.train.shapes import ShapeBank, cached_samples, fits_cube, pack_samples, sample_config, training_meshes


@dataclass
class DecoderTrainResult:
    """Where the trained decoder went and how it validated."""

    out_dir: Path
    decoder_path: Path
    latents_path: Path
    best_epoch: int
    best_val_chamfer_mm: float
    history: list[dict[str, Any]]
    seconds: float


def decoder_loss(
    decoder: models.DeepSDFDecoder, latents: torch.Tensor, batch: torch.Tensor, *, clamp_m: float, bf16: bool
) -> torch.Tensor:
    """Clamped L1 in decoder units between predicted and true sdf of ``batch`` rows (x, y, z, sdf)."""
    scale = float(decoder.coord_scale_m)
    with accel.autocast(batch.device, bf16=bf16):
        pred = decoder(latents, batch[:, :3])
    pred = pred.float().clamp(-clamp_m, clamp_m)
    target = batch[:, 3].clamp(-clamp_m, clamp_m)
    return (pred - target).abs().mean() / scale


def train_decoder(
    train_tubers: list[Tuber],
    val_tubers: list[Tuber],
    out_dir: Path,
    *,
    config: DecoderTrainConfig = DecoderTrainConfig(),
    cache_dir: Path | None = None,
    data_note: str = "",
    device: torch.device | None = None,
    init_from: Path | None = None,
) -> DecoderTrainResult:
    """Train (or resume training) the decoder on the ground-truth meshes of ``train_tubers``.

    Args:
        train_tubers: Tubers whose meshes are the training shapes (plus augmented copies).
        val_tubers: Tubers for snapshot selection by Chamfer distance (may be empty: then the last epoch wins).
        out_dir: Run folder: checkpoint, history and the exported weights land here.
        config: The schedule (see :mod:`corepp.train.config` for presets).
        cache_dir: Where SDF samples are cached (default ``out_dir / "sdf_cache"``).
        data_note: A description of the training data for the weights manifest.
        device: Default: CUDA when present, else CPU.
        init_from: Saved decoder weights to start from (fine-tuning, :mod:`corepp.train.init_from`); the
            training shapes' latents start fresh. None = the geometric initialisation.
    """
    t0 = time.perf_counter()
    if not train_tubers:
        raise CoreppError("no training tubers: the decoder needs at least one ground-truth mesh")
    device = device or models.default_device()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    cache_dir = Path(cache_dir) if cache_dir is not None else out_dir / "sdf_cache"
    torch.manual_seed(config.seed)

    meshes = training_meshes(train_tubers)
    # The cube grows to hold every training tuber (canonical frame), so no training tuber can fall outside it.
    cube = QueryCube.from_meshes([m for _, m in meshes])
    sample = sample_config(samples_per_shape=config.samples_kept_per_shape, cube_half_m=cube.half_extent_m)
    bank = pack_samples(
        cached_samples(meshes, cache_dir, augment_copies=config.augment_copies, seed=config.seed, sample=sample),
        kept_per_shape=config.samples_kept_per_shape,
        seed=config.seed,
    )
    val = _ValidationSet.build(val_tubers, cache_dir, config=config, sample=sample)

    decoder = models.DeepSDFDecoder(latent_size=config.latent_size, dropout=config.dropout)
    initial = init_decoder_from(decoder, Path(init_from)) if init_from is not None else None
    decoder = decoder.to(device)
    latents = torch.nn.Embedding(len(bank), config.latent_size, max_norm=1.0).to(device)
    torch.nn.init.normal_(latents.weight, 0.0, config.latent_init_std / math.sqrt(config.latent_size))
    optimiser = torch.optim.Adam(
        [{"params": decoder.parameters(), "lr": config.lr_decoder},
         {"params": latents.parameters(), "lr": config.lr_latent}]
    )
    generator = torch.Generator()
    steps_per_epoch = max(1, math.ceil(len(bank) / config.shapes_per_batch))

    def train_epoch(epoch: int) -> dict[str, Any]:
        # One random stream per epoch: a resumed run draws exactly what an uninterrupted one would have.
        generator.manual_seed(config.seed * 100_003 + epoch)
        factor = 0.5 ** (epoch // config.lr_halve_every)
        optimiser.param_groups[0]["lr"] = config.lr_decoder * factor
        optimiser.param_groups[1]["lr"] = config.lr_latent * factor
        reg_weight = config.code_reg_lambda * min(1.0, (epoch + 1) / max(1, config.code_reg_ramp_epochs))
        decoder.train()
        order = torch.randperm(len(bank), generator=generator)
        losses = []
        for step in range(steps_per_epoch):
            idx = order[step * config.shapes_per_batch : (step + 1) * config.shapes_per_batch]
            if len(idx) == 0:
                continue
            batch = bank.draw(idx, config.samples_per_shape, generator).to(device)
            z = latents(idx.to(device))  # max-norm renormalisation happens here
            z_rows = z.repeat_interleave(config.samples_per_shape, dim=0)
            loss = decoder_loss(decoder, z_rows, batch, clamp_m=config.clamp_m, bf16=config.bf16)
            reg = reg_weight * z.norm(dim=1).mean()
            optimiser.zero_grad(set_to_none=True)
            (loss + reg).backward()
            optimiser.step()
            losses.append(float(loss.detach()))
        if (epoch + 1) % config.snapshot_every == 0:
            _save_snapshot(out_dir / "snapshots" / f"epoch_{epoch:04d}", decoder, latents, bank)
        return {"loss": float(np.mean(losses)), "lr_decoder": optimiser.param_groups[0]["lr"]}

    def restore(state: dict[str, Any], start: int) -> None:
        decoder.load_state_dict(state["decoder"])
        latents.load_state_dict(state["latents"])
        optimiser.load_state_dict(state["optimiser"])
        torch.set_rng_state(state["torch_rng"])

    identity: dict[str, Any] = {"config": config.to_dict(), "names": bank.names}
    if initial is not None:  # a run from other initial weights is another run (no key: runs from scratch resume)
        identity["init_from"] = initial
    run = run_epochs(Stage(
        name="decoder",
        identity=identity,
        train_epoch=train_epoch,
        validate=(lambda: val.evaluate(decoder, cube, config=config)) if val.tubers else None,
        score_key="val_chamfer_mm",
        save_best=lambda epoch: _save_snapshot(out_dir / "best", decoder, latents, bank),
        state=lambda: {"decoder": decoder.state_dict(), "latents": latents.state_dict(),
                       "optimiser": optimiser.state_dict(),
                       "torch_rng": torch.get_rng_state()},  # dropout draws from it: resume must continue the stream
        restore=restore,
        validate_every=config.val_every,
    ), out_dir=out_dir, epochs=config.epochs)
    history, best = run.history, run.best

    # Export the best snapshot as shipped-format weights.
    best_state = weights.load_tensors(out_dir / "best" / "state")[0]
    decoder.load_state_dict({k[len("decoder.") :]: v for k, v in best_state.items() if k.startswith("decoder.")})
    train_latents = best_state["latents"]
    copy0 = [i for i, name in enumerate(bank.names) if "#aug" not in name]
    manifest = {
        "training": {
            "stage": "decoder",
            "data": data_note,
            "n_train_tubers": len(train_tubers),
            "n_shapes": len(bank),
            "n_val_tubers": len(val.tubers),
            "val_tubers_outside_cube": val.outside_cube,
            "schedule": config.to_dict(),
            "precision": accel.precision(device, bf16=config.bf16),
            "best_epoch": best["epoch"],
            "init_from": initial,
            "history": history,
        },
        "validation": {"chamfer_mm": best["score"]},
        "query_cube": cube.to_dict(),
    }
    decoder_path = out_dir / "decoder"
    weights.save_model(decoder, decoder_path, manifest=manifest)
    latents_path = out_dir / "train_latents"
    weights.save_tensors(
        latents_path,
        {"latents": train_latents[copy0].float().contiguous()},
        manifest={"tuber_ids": [bank.names[i] for i in copy0], "latent_size": config.latent_size,
                  "kind": "train-latents"},
    )
    return DecoderTrainResult(
        out_dir=out_dir,
        decoder_path=decoder_path,
        latents_path=latents_path,
        best_epoch=int(best["epoch"]),
        best_val_chamfer_mm=float(best["score"]),
        history=history,
        seconds=time.perf_counter() - t0,
    )


def _save_snapshot(path: Path, decoder: torch.nn.Module, latents: torch.nn.Embedding, bank: ShapeBank) -> None:
    tensors = {f"decoder.{k}": v.detach().float().cpu().contiguous() for k, v in decoder.state_dict().items()}
    tensors["latents"] = latents.weight.detach().float().cpu().contiguous()
    path.mkdir(parents=True, exist_ok=True)
    weights.save_tensors(path / "state", tensors, manifest={"names": bank.names, "kind": "decoder-snapshot"})


@dataclass
class _ValidationSet:
    """Validation shapes: SDF samples for latent reconstruction and GT points for the Chamfer distance."""

    tubers: list[Tuber]
    samples: list
    gt_points: list[np.ndarray]
    outside_cube: list[str]

    @classmethod
    def build(cls, tubers: list[Tuber], cache_dir: Path, *, config: DecoderTrainConfig,
              sample: SdfSampleConfig) -> _ValidationSet:
        """The first ``val_shapes`` val tubers; one larger than the training cube is reported and left out."""
        chosen = tubers[: config.val_shapes] if config.val_shapes else list(tubers)
        meshes = training_meshes(chosen)
        outside = [name for name, mesh in meshes if not fits_cube(mesh, sample)]
        if outside:
            tqdm.write(f"note: {len(outside)} val tubers reach outside the query cube and are not validated on: "
                       f"{outside[:5]}")
        keep = [(t, (name, m)) for t, (name, m) in zip(chosen, meshes) if name not in outside]
        if not keep:
            return cls([], [], [], outside)
        used = [nm for _, nm in keep]
        samples = [s for _, _, s in cached_samples(used, cache_dir, augment_copies=0, seed=config.seed, sample=sample)]
        return cls([t for t, _ in keep], samples, [t.load_gt_points() for t, _ in keep], outside)

    def evaluate(self, decoder: models.DeepSDFDecoder, cube: QueryCube, *, config: DecoderTrainConfig) -> dict:
        """Reconstruct each val shape's latent with the decoder frozen, mesh it, Chamfer against GT points."""
        recon = ReconstructConfig(iterations=config.val_reconstruct_iters,
                                  lr_decay_at=config.val_reconstruct_iters // 2,
                                  samples_per_iter=config.val_samples_per_iter, bf16=config.bf16, seed=config.seed)
        z, _ = reconstruct_from_samples(decoder, self.samples, config=recon, show_progress=False)
        chamfers, failures = [], 0
        for decoded, gt in zip(decode_val_latents(decoder, z, cube, config), self.gt_points):
            if decoded.mesh is None or not decoded.mesh.is_watertight:
                failures += 1  # an open surface's Chamfer would flatter it: scored as a failure instead
                continue
            chamfers.append(surface_metrics(decoded.mesh, gt, n_pred_points=100_000).chamfer_mm)
        decoder.train()
        # A failed reconstruction counts as a bad one (not dropped): it gets the cube size as its distance.
        penalty = [float(cube.half_extent_m * 1000.0)] * failures
        return {"val_chamfer_mm": float(np.mean(chamfers + penalty)), "val_failures": failures}


def decode_val_latents(decoder: models.DeepSDFDecoder, latents: np.ndarray, cube: QueryCube,
                       config: DecoderTrainConfig) -> list[Decoded]:
    """The validation's decode of reconstructed latents: :meth:`corepp.decode.Decoding.decode` with the mesher
    ``val_meshing`` at the training clamp, one latent after another (what a :class:`corepp.complete.Completer`
    with this decoder and mesher gives for one latent)."""
    dtype: accel.Dtype = "auto" if config.bf16 else "float32"  # decoder_sdf resolves "auto" on the decoder's device
    decoding = Decoding.build(decoder, cube=cube, clamp_m=config.clamp_m, meshing=config.val_meshing, dtype=dtype)
    return decoding.decode(latents, together=False)
