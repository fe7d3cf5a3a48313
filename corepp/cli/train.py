"""Command-line entry points of the training stages (registered in :mod:`corepp.cli`).

The options that set a training config are derived from its dataclass (:mod:`corepp.cli_config`); unset,
they take the ``--preset``'s value, so the numbers live in :mod:`corepp.train.config` only.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from corepp import models, sdf, weights
from corepp.baseline import VolumeRegression, partial_cloud_dims_mm
from corepp.checks import ArgumentParser, positive_int
from corepp.cli_config import add_config_arguments, config_kwargs
from corepp.data import Split, open_dataset
from corepp.errors import CoreppError
from corepp.meshing import QueryCube
from corepp.preprocess import PreprocessConfig, preprocess_frame
from corepp.records import Tuber
from corepp.selection import SPLIT_HELP, add_split_file_option, ground_truth_without_frames
from corepp.train.config import (
    ARCH_DEFAULTS,
    DECODER_PRESETS,
    DEFAULT_PRESET,
    ENCODER_PRESETS,
    DecoderTrainConfig,
    EncoderTrainConfig,
    ReconstructConfig,
    decoder_preset,
    encoder_preset,
)
from corepp.train.decoder import train_decoder
from corepp.train.encoder import check_latent_loss, train_encoder
from corepp.train.reconstruct import reconstruct_from_samples
from corepp.train.shapes import cached_samples, sample_config, training_meshes

PRESET_MEANS = "the preset's"


def _threads(n: int | None) -> None:
    if n:
        torch.set_num_threads(n)


def _threads_option(p: argparse.ArgumentParser) -> None:
    p.add_argument("--threads", type=positive_int, default=None, help="torch CPU threads (default: torch's choice)")


def _device(name: str | None) -> torch.device:
    """The training device: ``--device cpu|cuda|cuda:N``; None = CUDA when present, else the CPU."""
    if name is None:
        return models.default_device()
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise CoreppError(f"--device {name}: this machine has no CUDA device")
    try:
        return torch.device(name)
    except RuntimeError as err:
        raise CoreppError(f"--device {name!r} is not a device (use cpu, cuda or cuda:N)") from err


def _training(p: argparse.ArgumentParser) -> None:
    _threads_option(p)
    p.add_argument("--device", default=None, help="cpu, cuda or cuda:N (default: CUDA when present, else the CPU)")


def _decoder_manifest_path(path: Path | None) -> tuple[Path, Path]:
    """The decoder to load (``--decoder`` or the shipped one) and its manifest file (named in errors)."""
    decoder = path or weights.default_paths()["decoder"]
    return decoder, weights.model_paths(decoder)[1]


def train_decoder_main(argv: list[str]) -> int:
    """``corepp train-decoder --data DIR --out RUN [--preset cpu]``: stage 1 on the train split's meshes."""
    p = ArgumentParser(prog="corepp train-decoder", description=train_decoder_main.__doc__)
    p.add_argument("--data", type=Path, required=True, help="dataset root (public or re-organised layout)")
    p.add_argument("--out", type=Path, required=True,
                   help="run folder (checkpoint, history, exported weights); rerun to resume")
    p.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(DECODER_PRESETS),
                   help=f"schedule (default: {DEFAULT_PRESET}; 'paper' = {DECODER_PRESETS['paper'].epochs} epochs)")
    names = add_config_arguments(p, DecoderTrainConfig, only=("epochs", "latent_size", "augment_copies", "seed"),
                                 unset_means=PRESET_MEANS)
    p.add_argument("--cache", type=Path, default=None, help="SDF sample cache folder (default RUN/sdf_cache)")
    add_split_file_option(p)
    p.add_argument("--init-from", type=Path, default=None, metavar="WEIGHTS",
                   help="fine-tune: start from these decoder weights (path without .safetensors, e.g. the shipped "
                        "corepp/assets/decoder); the training shapes get new latents")
    _training(p)
    a = p.parse_args(argv)
    _threads(a.threads)
    device = _device(a.device)
    config = decoder_preset(a.preset, **config_kwargs(a, names, drop_none=True))
    ds = open_dataset(a.data, split_file=a.split_file)
    result = train_decoder(
        ds.tubers(split="train"), ds.tubers(split="val"), a.out, config=config, cache_dir=a.cache,
        data_note=f"{ds.root.name} ({ds.layout} layout), preset {a.preset}", device=device, init_from=a.init_from,
    )
    print(json.dumps({"decoder": str(result.decoder_path), "latents": str(result.latents_path),
                      "best_epoch": result.best_epoch, "val_chamfer_mm": result.best_val_chamfer_mm,
                      "seconds": round(result.seconds, 1)}, indent=1))
    return 0


def _by_arch(name: str) -> str:
    """``"the preset's; 0 for core"``: what an unset encoder option means, from :data:`ARCH_DEFAULTS`."""
    parts = [f"{value} for {arch}" for arch, changes in ARCH_DEFAULTS.items() for key, value in changes.items()
             if key == name]
    return PRESET_MEANS + (f"; {', '.join(parts)}" if parts else "")


def train_encoder_main(argv: list[str]) -> int:
    """``corepp train-encoder --data DIR --arch corepp|core --decoder D --latents L --out RUN``: stage 2."""
    p = ArgumentParser(prog="corepp train-encoder", description=train_encoder_main.__doc__)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--decoder", type=Path, required=True, help="decoder weights (path without .safetensors)")
    p.add_argument("--latents", type=Path, required=True, help="training latents: train-decoder's train_latents, or "
                   "corepp reconstruct's latents of the training tubers (the paper's targets)")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--preset", default=DEFAULT_PRESET, choices=sorted(ENCODER_PRESETS),
                   help=f"schedule (default: {DEFAULT_PRESET})")
    fields = ("arch", "epochs", "lr", "frames_per_tuber", "loss", "w_contrastive", "contrastive_reduction",
              "perturb_copies", "ema_decay", "val_frames_per_tuber", "w_volume", "seed")
    names = add_config_arguments(p, EncoderTrainConfig, only=fields, unset_means={f: _by_arch(f) for f in fields})
    p.add_argument("--init-from", type=Path, default=None, metavar="WEIGHTS",
                   help="fine-tune: start from the convolutional features of this encoder of the same --arch (path "
                        "without .safetensors, e.g. corepp/assets/encoder_corepp); its latent head too when it "
                        "was trained against --decoder, else the head starts fresh")
    p.add_argument("--volume-head", type=Path, default=None, metavar="HEAD",
                   help="the volume head of --w-volume, fitted to --decoder (path without .safetensors; default: the "
                        "shipped corepp/assets/volume_head)")
    p.add_argument("--no-depth-filter", action="store_true",
                   help="ablation: CoRe++ preprocessing without the histogram depth filter")
    add_split_file_option(p)
    _training(p)
    a = p.parse_args(argv)
    _threads(a.threads)
    device = _device(a.device)
    config = encoder_preset(a.preset, **config_kwargs(a, names, drop_none=True))
    check_latent_loss(config)  # before the dataset is read: a refused option costs nothing
    ds = open_dataset(a.data, split_file=a.split_file)
    unused: tuple[tuple[Split, str], ...] = (("train", "are not trained on"), ("val", "are not validated on"))
    tubers = {split: ds.tubers(split=split) for split, _ in unused}
    for split, consequence in unused:
        unseen = ground_truth_without_frames(ds, split, tubers[split], consequence=consequence)
        if unseen:
            print(f"corepp train-encoder: warning: {unseen}", file=sys.stderr)
    preprocess = None
    if a.no_depth_filter:
        if config.arch == "core":
            raise CoreppError("--no-depth-filter is a CoRe++ ablation; CoRe has no depth filter")
        preprocess = PreprocessConfig(variant="corepp", depth_filter=False)
    use_volume = config.w_volume > 0  # the volume term's head and truths (EncoderTrainConfig.w_volume)
    result = train_encoder(
        ds.frames(split="train"), tubers["val"], a.decoder, a.latents, a.out, config=config,
        data_note=f"{ds.root.name} ({ds.layout} layout), preset {a.preset}", device=device,
        preprocess_config=preprocess, init_from=a.init_from,
        train_volumes_ml={t.tuber_id: t.volume_ml for t in tubers["train"]} if use_volume else None,
        volume_head_path=(a.volume_head or weights.assets_dir() / "volume_head") if use_volume else None,
    )
    print(json.dumps({"encoder": str(result.encoder_path), "best_epoch": result.best_epoch, **result.validation,
                      "seconds": round(result.seconds, 1), "preprocess_failures": result.preprocess_failures},
                     indent=1, default=str))
    return 0


def reconstruct_main(argv: list[str]) -> int:
    """``corepp reconstruct --data DIR --split val --decoder D --out LATENTS``: latents of complete GT shapes."""
    p = ArgumentParser(prog="corepp reconstruct", description=reconstruct_main.__doc__)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--split", default="val", help=f"{SPLIT_HELP} (default: val)")
    add_split_file_option(p)
    p.add_argument("--decoder", type=Path, default=None, help="default: the shipped decoder")
    p.add_argument("--out", type=Path, required=True, help="latents file to write (safetensors + manifest)")
    names = add_config_arguments(p, ReconstructConfig, only=("iterations", "seed", "samples_per_iter",
                                                             "shapes_per_batch"))
    p.add_argument("--init-latents", type=Path, default=None, metavar="LATENTS",
                   help="start each tuber's fit from its latent in this file (e.g. train-decoder's train_latents, "
                        "so the fit corrects them for the decoder's final weights); default: DeepSDF's zero start")
    p.add_argument("--cache", type=Path, default=None)
    _threads_option(p)
    a = p.parse_args(argv)
    _threads(a.threads)
    decoder_path, manifest_path = _decoder_manifest_path(a.decoder)
    decoder, manifest = weights.load_model(decoder_path, expect_architecture="deepsdf-decoder")
    tubers = open_dataset(a.data, split_file=a.split_file).tubers(split=a.split)
    if not tubers:
        raise CoreppError(f"split {a.split!r} has no tubers", path=a.data)
    init = None if a.init_latents is None else _starting_latents(a.init_latents, tubers)  # before the sampling
    cache = a.cache or a.out.parent / "sdf_cache"
    sample = sample_config(samples_per_shape=sdf.SdfSampleConfig().n_samples,
                           cube_half_m=QueryCube.from_dict(manifest["query_cube"], path=manifest_path).half_extent_m)
    samples = [s for _, _, s in cached_samples(training_meshes(tubers), cache, augment_copies=0, seed=a.seed,
                                               sample=sample)]
    given = config_kwargs(a, names)
    config = ReconstructConfig().with_iterations(given.pop("iterations"), **given)
    latents, losses = reconstruct_from_samples(decoder, samples, config=config, init=init)
    weights.save_tensors(a.out, {"latents": torch.from_numpy(latents)},
                         manifest={"tuber_ids": [t.tuber_id for t in tubers], "latent_size": int(latents.shape[1]),
                                   "kind": "reconstructed-latents", "iterations": config.iterations,
                                   "config": config.to_dict(), "decoder": str(decoder_path),
                                   "init_latents": None if a.init_latents is None else str(a.init_latents),
                                   "final_loss_mean": float(np.mean(losses))})
    print(f"wrote {len(tubers)} latents to {a.out} (mean final loss {np.mean(losses):.4f})")
    return 0


def _starting_latents(path: Path, tubers: list[Tuber]) -> np.ndarray:
    """``--init-latents``: one starting latent per tuber, in the tubers' order; every tuber must have one."""
    by_id, _ = weights.load_latents(path)
    missing = [t.tuber_id for t in tubers if t.tuber_id not in by_id]
    if missing:
        raise CoreppError(f"{len(missing)} of {len(tubers)} tubers have no latent to start from (e.g. "
                          f"{', '.join(missing[:3])})", path=path)
    return np.stack([by_id[t.tuber_id] for t in tubers])


def fit_baseline_main(argv: list[str]) -> int:
    """``corepp fit-baseline --data DIR --out corepp/assets/baseline.json``: the oriented-box linear regression.

    Fitted on the train + val frames (as in the paper), on the partial cloud after the same preprocessing
    (histogram depth filter + mask) the networks see. Frames that fail preprocessing are listed, not dropped
    silently.
    """

    p = ArgumentParser(prog="corepp fit-baseline", description=fit_baseline_main.__doc__)
    p.add_argument("--data", type=Path, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--splits", default="train,val")
    add_split_file_option(p)
    a = p.parse_args(argv)
    ds = open_dataset(a.data, split_file=a.split_file)
    tubers = [t for s in a.splits.split(",") for t in ds.tubers(split=s.strip())]
    dims, volumes, failures = [], [], []
    config = PreprocessConfig()
    for frame, tuber in tqdm([(f, t) for t in tubers for f in t.frames], desc="partial-cloud boxes", unit="frame"):
        if tuber.volume_ml is None:
            failures.append((frame.name, "tuber has no mesh volume"))
            continue
        try:
            img = frame.load()
            pre = preprocess_frame(img.rgb, img.depth_mm, img.mask, config=config)
            dims.append(partial_cloud_dims_mm(pre.filtered_depth_mm, frame.intrinsics))
            volumes.append(tuber.volume_ml)
        except CoreppError as err:
            failures.append((frame.name, str(err)))
    if len(dims) < 4:
        raise CoreppError(f"only {len(dims)} usable frames to fit the regression", path=a.data)
    model = VolumeRegression()
    model.fit(np.asarray(dims, dtype=np.float64), np.asarray(volumes, dtype=np.float64))
    pred = model.predict(np.asarray(dims, dtype=np.float64))
    rmse = float(np.sqrt(np.mean((pred - np.asarray(volumes)) ** 2)))
    model.save(a.out)
    print(f"fitted on {len(dims)} frames of {len(tubers)} tubers (train RMSE {rmse:.1f} ml); "
          f"{len(failures)} frames failed preprocessing: {failures[:3]}")
    return 0
