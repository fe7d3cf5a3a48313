"""Stage 2: train an image encoder (CoRe++ or CoRe) onto the frozen decoder's latents.

Targets are the auto-decoder latents of the training tubers (copy 0 of each shape), so every frame of a tuber
has the same target. Loss (CoRe++) = ``w_mse * MSE + w_contrastive * contrastive`` (+ ``w_volume`` times the
volume term of :func:`volume_loss`, not in the paper, off by default) where the contrastive term, over the
pairs of a batch, pulls latents of the same tuber together (their distance) and pushes different tubers apart
(``max(0, margin - distance)``), summed over all ordered pairs of the batch as the paper and the reference's
hinge-embedding loss do (``contrastive_reduction="sum"``), or each term averaged over its pairs (``"mean"``,
the cpu presets); CoRe used L1 alone. Batches are drawn as pairs of frames of the same tuber so the "same
tuber" term is never empty.

Each epoch ends with validation on the val split — decode each val frame's latent, mesh it, volume RMSE
against the ground-truth mesh volume (CoRe: marching cubes + Chamfer distance), decoded by
:meth:`corepp.decode.Decoding.decode` like every completion — and a checkpoint; the best epoch is exported as
``encoder_<arch>.safetensors`` (resume, cadence and best epoch: :mod:`corepp.train.loop`). With
``ema_decay`` what is validated and exported is a moving average of the weights, not the last step's.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn
from tqdm import tqdm

from corepp import accel, models, weights
from corepp.decode import Decoded, Decoding
from corepp.errors import CoreppError
from corepp.metrics import surface_metrics
from corepp.models import encode
from corepp.preprocess import PreprocessConfig, preprocess_frame
from corepp.records import Frame, Tuber
from corepp.train.augment import augment_batch
from corepp.train.config import EncoderTrainConfig
from corepp.train.init_from import init_encoder_features_from
from corepp.train.loop import Stage, run_epochs
from corepp.train.nuisance import random_nuisance
from corepp.volume_head import VolumeHead, load_volume_head


@dataclass
class EncoderTrainResult:
    """Where the trained encoder went and how its exported epoch validated (stage 2's twin of
    :class:`corepp.train.decoder.DecoderTrainResult`).

    Attributes:
        out_dir: The run folder (checkpoint, ``history.json``, ``preprocess_failures.json``).
        encoder_path: The exported weights, without ``.safetensors`` (as :func:`corepp.weights.load_model`
            takes them): ``out_dir / f"encoder_{arch}"``.
        best_epoch: The exported epoch: the best on the validation metric, the last one without a val split.
        validation: That epoch's ``val_*`` metrics (``val_volume_rmse_ml``, ``val_failures``,
            ``val_frames_without_volume``; ``val_chamfer_mm`` for CoRe-style validation), as in the manifest.
        history: One record per epoch (``epoch``, ``loss``, ``lr`` and the ``val_*`` metrics).
        seconds: Wall time of the call, preprocessing included.
        preprocess_failures: Train and val frames that failed preprocessing (named in ``preprocess_failures.json``).
    """

    out_dir: Path
    encoder_path: Path
    best_epoch: int
    validation: dict[str, float]
    history: list[dict[str, Any]]
    seconds: float
    preprocess_failures: int


@dataclass
class PreparedFrames:
    """Preprocessed network inputs of many frames (float16 to halve memory) and what could not be used.

    ``copies`` holds each frame's perturbed copies (``perturb_copies`` of :class:`EncoderTrainConfig`;
    :mod:`corepp.train.nuisance`), ``(N, K, 4, 304, 304)``, K = 0 without them; ``nuisances`` counts the
    nuisance combinations applied (``""``: a copy no nuisance could apply to, the recorded frame again).
    """

    frames: list[Frame]
    tensors: np.ndarray  # (N, 4, 304, 304) float16
    failures: list[tuple[str, str]]  # (frame name, reason)
    copies: np.ndarray | None = None
    nuisances: dict[str, int] = field(default_factory=dict)


def select_frames(frames: list[Frame], per_tuber: int) -> list[Frame]:
    """``per_tuber`` frames of each tuber, evenly spread over its vertical positions (0 = all)."""
    if per_tuber <= 0:
        return list(frames)
    by_tuber: dict[str, list[Frame]] = {}
    for f in frames:
        by_tuber.setdefault(f.tuber_id, []).append(f)
    out = []
    for fs in by_tuber.values():
        fs = sorted(fs, key=lambda f: f.vertical_px)
        idx = np.unique(np.round(np.linspace(0, len(fs) - 1, min(per_tuber, len(fs)))).astype(int))
        out += [fs[i] for i in idx]
    return out


def prepare_frames(frames: list[Frame], preprocess_config: PreprocessConfig, *,
                   desc: str = "preprocessing", copies: int = 0, seed: int = 0) -> PreparedFrames:
    """Read and preprocess frames with the one preprocessing function; failures are kept with their reason.

    ``copies``: perturbed copies of each frame, each under random nuisances (:func:`random_nuisance`) drawn
    from ``default_rng([seed, frame index, copy])``, preprocessed the same way. A copy that fails
    preprocessing is the recorded frame again (counted in ``nuisances`` as ``"failed"``).
    """
    # Filled in place, not stacked from lists: a list and its stacked copy would hold every tensor twice at
    # the end (12 GB for 2,016 frames with 3 copies each, where the arrays alone are 6 GB). Rows of frames
    # that fail stay untouched, so their pages are never committed.
    size = preprocess_config.size_px
    stacked = np.empty((len(frames), 4, size, size), np.float16)
    extra = np.empty((len(frames), copies, 4, size, size), np.float16)
    kept: list[Frame] = []
    failures: list[tuple[str, str]] = []
    applied: dict[str, int] = {}
    for i, frame in enumerate(tqdm(frames, desc=desc, unit="frame", leave=False)):
        try:
            images = frame.load()
            pre = preprocess_frame(images.rgb, images.depth_mm, images.mask, config=preprocess_config)
        except CoreppError as err:
            failures.append((frame.name, str(err)))
            continue
        row = len(kept)
        kept.append(frame)
        stacked[row] = pre.tensor
        for k in range(copies):
            changed, names = random_nuisance(images, frame.intrinsics, np.random.default_rng([seed, i, k]))
            try:
                t = preprocess_frame(changed.rgb, changed.depth_mm, changed.mask, config=preprocess_config).tensor
            except CoreppError:
                t, names = pre.tensor, "failed"
            applied[names] = applied.get(names, 0) + 1
            extra[row, k] = t
    return PreparedFrames(kept, stacked[: len(kept)], failures, copies=extra[: len(kept)] if copies and kept else None,
                          nuisances=dict(sorted(applied.items())))


def check_latent_loss(config: EncoderTrainConfig) -> None:
    """Refuse a latent loss that would leave a requested term out: ``loss="l1"`` trains on the L1 distance
    alone (CoRe's recipe), so a positive ``w_contrastive`` with it would be ignored without a word.

    Raises:
        CoreppError: ``loss="l1"`` with ``w_contrastive > 0``, naming both options.
    """
    if config.loss == "l1" and config.w_contrastive > 0:
        raise CoreppError(f"--loss l1 trains on the L1 latent loss alone, without the contrastive term, so "
                          f"--w-contrastive {config.w_contrastive:g} would be ignored: give --w-contrastive 0 "
                          "(CoRe's recipe) or --loss mse")


def contrastive_loss(
    z: torch.Tensor, ids: torch.Tensor, *, margin: float, reduction: Literal["sum", "mean"] = "sum"
) -> torch.Tensor:
    """Magistri et al.'s attraction/repulsion loss over the ordered pairs of a batch (the module docstring).

    ``reduction="sum"``: the paper's form, a sum over all ordered pairs (the diagonal contributes nothing).
    ``"mean"``: each of the two terms averaged over its own pairs.
    """
    d2 = ((z[:, None, :] - z[None, :, :]) ** 2).sum(-1)
    dist = torch.sqrt(d2 + 1e-12)
    same = ids[:, None] == ids[None, :]
    off_diag = ~torch.eye(len(z), dtype=torch.bool)
    pos = same & off_diag
    neg = ~same
    loss = z.new_zeros(())
    reduce = torch.sum if reduction == "sum" else torch.mean
    if pos.any():
        loss = loss + reduce(dist[pos])
    if neg.any():
        loss = loss + reduce(torch.relu(margin - dist[neg]))
    return loss


def volume_loss(head: VolumeHead, z: torch.Tensor, true_ml: torch.Tensor, *, scale_ml: float) -> torch.Tensor:
    """Mean of ``(V * (log head(z) - log V) / scale_ml)^2`` over the frames whose tuber has a true volume ``V``
    (finite ``true_ml``); zero when none has.

    Why (:class:`~corepp.train.config.EncoderTrainConfig`'s ``w_volume``): the latent loss lets predictions
    shrink toward the mean shape; this term asks for the volume itself, through a head that is the decoder's
    mesher in closed form. ``V * Δlog V`` is the error in millilitres to first order (the unit the RMSE is
    reported in, so a large tuber weighs more), but it grows only quadratically where the head's exponential
    would explode: an encoder early in training, far off the latents the head was fitted on, got losses of
    1e12 from the plain squared error in millilitres.
    """
    known = torch.isfinite(true_ml)
    if not bool(known.any()):
        return z.new_zeros(())
    true = true_ml[known]
    return ((true * (head.log_volume(z[known]) - torch.log(true)) / scale_ml) ** 2).mean()


def _pair_batches(tuber_index: np.ndarray, batch_size: int, rng: np.random.Generator) -> list[np.ndarray]:
    """An epoch of batches, each made of pairs of frames of the same tuber (every frame used once)."""
    by_tuber: dict[int, list[int]] = {}
    for i, t in enumerate(tuber_index):
        by_tuber.setdefault(int(t), []).append(i)
    pairs: list[list[int]] = []
    for idx in by_tuber.values():
        idx = list(rng.permutation(idx))
        if len(idx) % 2:
            idx.append(int(rng.choice(idx)))
        pairs += [idx[i : i + 2] for i in range(0, len(idx), 2)]
    order = rng.permutation(len(pairs))
    per_batch = max(1, batch_size // 2)
    return [np.array([j for p in order[i : i + per_batch] for j in pairs[p]]) for i in range(0, len(order), per_batch)]


def _batch_inputs(prepared: PreparedFrames, idx: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The batch's float32 inputs: each frame as recorded or, with perturbed copies, one of its K + 1 versions
    (the recorded one included) drawn uniformly from ``rng``."""
    if prepared.copies is None:
        return prepared.tensors[idx].astype(np.float32)
    pick = rng.integers(0, prepared.copies.shape[1] + 1, size=len(idx))
    out = prepared.tensors[idx].astype(np.float32)
    for j, (i, p) in enumerate(zip(idx, pick)):
        if p:
            out[j] = prepared.copies[i, p - 1]
    return out


def train_encoder(
    train_frames: list[Frame],
    val_tubers: list[Tuber],
    decoder_path: Path,
    latents_path: Path,
    out_dir: Path,
    *,
    config: EncoderTrainConfig = EncoderTrainConfig(),
    preprocess_config: PreprocessConfig | None = None,
    data_note: str = "",
    device: torch.device | None = None,
    init_from: Path | None = None,
    train_volumes_ml: Mapping[str, float | None] | None = None,
    volume_head_path: Path | None = None,
) -> EncoderTrainResult:
    """Train (or resume) an encoder; returns where it went, its exported epoch and that epoch's validation.

    ``init_from``: a saved encoder of the same architecture whose convolutional features start this one
    (fine-tuning, :mod:`corepp.train.init_from`; the head carries over only from an encoder of the same
    decoder); None = He initialisation.
    ``train_volumes_ml`` (tuber id -> true mesh volume) and ``volume_head_path`` (a head fitted to this
    decoder): what the volume term needs, required when ``config.w_volume > 0``; frames of tubers without a
    volume train on the latent loss alone (counted in the manifest).
    """
    check_latent_loss(config)
    t_start = time.perf_counter()
    device = device or models.default_device()
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    preprocess_config = preprocess_config or PreprocessConfig(variant="corepp" if config.arch == "corepp" else "core")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)

    decoder, dec_manifest = weights.load_model(decoder_path, expect_architecture="deepsdf-decoder")
    decoder.to(device).eval()
    targets_by_id, lat_manifest = weights.load_latents(latents_path)
    latent_size = int(dec_manifest["latent_size"])

    frames = [f for f in select_frames(train_frames, config.frames_per_tuber) if f.tuber_id in targets_by_id]
    missing = sorted({f.tuber_id for f in train_frames} - set(targets_by_id))
    if missing:
        tqdm.write(f"note: {len(missing)} training tubers have no decoder latent and are skipped: {missing[:5]}...")
    if not frames:
        raise CoreppError("no training frames with a decoder latent: train the decoder on these tubers first",
                          path=latents_path)
    train = prepare_frames(frames, preprocess_config, desc="preprocessing train frames",
                           copies=config.perturb_copies, seed=config.seed)
    val_frames = select_frames([f for t in val_tubers for f in t.frames], config.val_frames_per_tuber)
    val = prepare_frames(val_frames, preprocess_config, desc="preprocessing val frames")
    volumes = {t.tuber_id: t.volume_ml for t in val_tubers}
    gt_points = {t.tuber_id: t.load_gt_points() for t in val_tubers} if config.val_metric == "chamfer" else {}
    tuber_names = sorted({f.tuber_id for f in train.frames})
    tuber_index = np.array([tuber_names.index(f.tuber_id) for f in train.frames])
    targets = torch.from_numpy(np.stack([targets_by_id[f.tuber_id] for f in train.frames]))
    volume_head, head_manifest, true_ml = _volume_term(config, train.frames, train_volumes_ml, volume_head_path,
                                                       dec_manifest)

    encoder = models.build_encoder(config.arch, latent_size)
    initial = (init_encoder_features_from(encoder, Path(init_from), config.arch,
                                          decoder_sha256=dec_manifest.get("sha256"))
               if init_from is not None else None)
    encoder = encoder.to(device)
    if initial is None or initial["head"] == "fresh":
        with torch.no_grad():  # start from the mean latent (a resumed run overwrites this from its checkpoint)
            encoder.head.bias.copy_(targets.mean(dim=0))
    opt = torch.optim.Adam(encoder.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=config.lr_gamma)
    # With ema_decay the moving average is what is validated and exported (EncoderTrainConfig.ema_decay);
    # its first update copies the weights, so a fine-tune's average starts at the weights it starts from.
    ema = (AveragedModel(encoder, multi_avg_fn=get_ema_multi_avg_fn(config.ema_decay))
           if config.ema_decay else None)
    exported: nn.Module = ema.module if ema is not None else encoder
    gen = torch.Generator().manual_seed(config.seed)

    def train_epoch(epoch: int) -> dict[str, Any]:
        gen.manual_seed(config.seed * 1000 + epoch)
        encoder.train()
        losses = []
        pick = np.random.default_rng([config.seed, 1, epoch])  # which version of each frame (resumable)
        for idx in _pair_batches(tuber_index, config.batch_size, rng):
            x = torch.from_numpy(_batch_inputs(train, idx, pick))
            x = augment_batch(x, gen, config).to(device)
            y = targets[idx].to(device)
            with accel.autocast(device, bf16=config.bf16):
                z = encoder(x)
            z = z.float()
            if config.loss == "l1":
                loss = (z - y).abs().mean()
            else:
                loss = config.w_mse * ((z - y) ** 2).mean()
                if config.w_contrastive:
                    ids = torch.from_numpy(tuber_index[idx])
                    loss = loss + config.w_contrastive * contrastive_loss(
                        z, ids, margin=config.contrastive_margin, reduction=config.contrastive_reduction)
                if volume_head is not None:
                    loss = loss + config.w_volume * volume_loss(volume_head, z, true_ml[idx].to(device),
                                                                scale_ml=config.volume_scale_ml)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if ema is not None:
                ema.update_parameters(encoder)
            losses.append(float(loss.detach()))
        sched.step()
        return {"loss": float(np.mean(losses)), "lr": opt.param_groups[0]["lr"]}

    def save_best(epoch: int) -> None:
        (out_dir / "best").mkdir(exist_ok=True)
        weights.save_model(exported, out_dir / "best" / f"encoder_{config.arch}",
                           manifest={"training": {"epoch": epoch}}, half=False)

    def restore(state: dict[str, Any], start: int) -> None:
        encoder.load_state_dict(state["encoder"])
        opt.load_state_dict(state["optimiser"])
        sched.load_state_dict(state["scheduler"])
        if ema is not None:
            ema.load_state_dict(state["ema"])
        for _ in range(start):  # keep the random streams identical to an uninterrupted run
            _pair_batches(tuber_index, config.batch_size, rng)

    identity: dict[str, Any] = {"config": config.to_dict(), "frames": [f.name for f in train.frames]}
    if initial is not None:  # a run from other initial weights is another run (no key: runs from scratch resume)
        identity["init_from"] = initial
    if head_manifest is not None:  # another head is another loss
        identity["volume_head"] = head_manifest.get("sha256")
    run = run_epochs(Stage(
        name=f"encoder {config.arch}",
        identity=identity,
        train_epoch=train_epoch,
        validate=lambda: _validate(exported, decoder, dec_manifest, val, volumes, gt_points, config=config),
        score_key="val_chamfer_mm" if config.val_metric == "chamfer" else "val_volume_rmse_ml",
        save_best=save_best,
        state=lambda: {"encoder": encoder.state_dict(), "optimiser": opt.state_dict(), "scheduler": sched.state_dict(),
                       **({"ema": ema.state_dict()} if ema is not None else {})},
        restore=restore,
    ), out_dir=out_dir, epochs=config.epochs)
    history, best = run.history, run.best

    best_encoder, _ = weights.load_model(out_dir / "best" / f"encoder_{config.arch}")
    manifest = {
        "preprocess": preprocess_config.to_dict(),
        "decoder": {"file": Path(decoder_path).name, "sha256": dec_manifest.get("sha256")},
        "training": {
            "stage": "encoder", "arch": config.arch, "data": data_note, "n_train_frames": len(train.frames),
            "n_train_tubers": len(tuber_names), "preprocess_failures": len(train.failures),
            "perturbed_copies": train.nuisances,
            "n_val_frames": len(val.frames), "schedule": config.to_dict(), "best_epoch": best["epoch"],
            "targets": {"file": Path(latents_path).name, "kind": lat_manifest.get("kind", "train-latents"),
                        "sha256": lat_manifest.get("sha256")},
            "precision": accel.precision(device, bf16=config.bf16),
            "seconds": time.perf_counter() - t_start,
            "init_from": initial,
            "volume_term": None if head_manifest is None else {
                "volume_head_sha256": head_manifest.get("sha256"),
                "frames_without_volume": int((~torch.isfinite(true_ml)).sum())},
            "history": history,
        },
        "validation": {k: v for k, v in best.items() if k.startswith("val_")},
    }
    path = out_dir / f"encoder_{config.arch}"
    weights.save_model(best_encoder, path, manifest=manifest)
    (out_dir / "preprocess_failures.json").write_text(json.dumps(train.failures + val.failures, indent=1))
    return EncoderTrainResult(
        out_dir=out_dir,
        encoder_path=path,
        best_epoch=int(best["epoch"]),
        validation={k: v for k, v in best.items() if k.startswith("val_")},
        history=history,
        seconds=time.perf_counter() - t_start,
        preprocess_failures=len(train.failures) + len(val.failures),
    )


def _volume_term(config: EncoderTrainConfig, frames: list[Frame], volumes_ml: Mapping[str, float | None] | None,
                 head_path: Path | None, dec_manifest: dict
                 ) -> tuple[VolumeHead | None, dict[str, Any] | None, torch.Tensor]:
    """The frozen head, its manifest and each frame's true volume (NaN: none) for ``w_volume > 0``; else
    ``(None, None, NaNs)``.

    Raises:
        CoreppError: ``w_volume > 0`` without a head or volumes, a head fitted to another decoder (named by
            :func:`load_volume_head`), or no training tuber with a volume.
    """
    none = torch.full((len(frames),), math.nan)
    if config.w_volume <= 0:
        return None, None, none
    if head_path is None or volumes_ml is None:
        raise CoreppError(f"--w-volume {config.w_volume:g} needs a volume head fitted to the decoder and the training "
                          "tubers' volumes")
    head, manifest = load_volume_head(head_path, decoder_manifest=dec_manifest)
    head.eval().requires_grad_(False)
    known = {k: float(v) for k, v in volumes_ml.items() if v is not None}
    true = torch.tensor([known.get(f.tuber_id, math.nan) for f in frames], dtype=torch.float32)
    if not bool(torch.isfinite(true).any()):
        raise CoreppError(f"--w-volume {config.w_volume:g}: no training tuber has a true volume to score against")
    return head, manifest, true


def _validate(encoder, decoder, dec_manifest: dict, val: PreparedFrames, volumes: dict, gt_points: dict, *,
              config: EncoderTrainConfig) -> dict:
    """Volume RMSE (and Chamfer for CoRe-style validation) of the val frames' decoded latents."""
    if not val.frames:
        return {"val_volume_rmse_ml": math.nan}
    scored = [i for i, f in enumerate(val.frames) if volumes.get(f.tuber_id) is not None]
    # Frames of tubers without a volume have nothing to score against: counted, never scored as a 0 ml error.
    no_truth = len(val.frames) - len(scored)
    latents = encode(encoder, val.tensors.astype(np.float32))[scored]
    errors, chamfers, failures = [], [], 0
    for i, decoded in zip(scored, decode_val_latents(decoder, dec_manifest, latents, config)):
        frame = val.frames[i]
        true = volumes[frame.tuber_id]
        if not decoded.ok:  # no mesh, or an open one (no volume): a failure, never a number
            failures += 1
            errors.append(true)  # a failed completion counts as predicting 0 ml: never dropped
            continue
        errors.append(decoded.volume_ml - true)
        if frame.tuber_id in gt_points:
            assert decoded.mesh is not None  # ok: its volume was measured on this mesh
            chamfers.append(surface_metrics(decoded.mesh, gt_points[frame.tuber_id], n_pred_points=50_000).chamfer_mm)
    rmse = float(np.sqrt(np.mean(np.square(errors)))) if errors else math.nan
    out = {"val_volume_rmse_ml": rmse, "val_failures": failures, "val_frames_without_volume": no_truth}
    if gt_points:
        out["val_chamfer_mm"] = float(np.mean(chamfers)) if chamfers else math.inf
    encoder.train()
    return out


def decode_val_latents(decoder, dec_manifest: dict, latents: np.ndarray, config: EncoderTrainConfig) -> list[Decoded]:
    """The validation's decode of the val frames' latents: :meth:`corepp.decode.Decoding.decode` with the decoder's
    cube and clamp and the mesher ``val_meshing``, one latent after another (what a
    :class:`corepp.complete.Completer` with this decoder and mesher gives for one latent)."""
    dtype: accel.Dtype = "auto" if config.bf16 else "float32"  # decoder_sdf resolves "auto" on the decoder's device
    decoding = Decoding.from_manifest(decoder, dec_manifest, meshing=config.val_meshing, dtype=dtype)
    return decoding.decode(latents, together=False)
