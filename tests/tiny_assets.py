"""A tiny synthetic dataset and quickly trained weights for end-to-end tests.

The weights are trained with the ``smoke`` schedules: they are far from good, but they are real outputs of
the real training code, so the tests exercise the same files and code paths as the shipped weights.
Built once per test session (see the ``tiny_assets`` fixture in conftest.py).
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass
from pathlib import Path


@dataclass(frozen=True)
class TinyAssets:
    root: Path  # 7 synthetic tubers, 3 frames each: 5 train, 1 val, 1 test (70/15/15)
    assets: Path  # decoder, encoder_corepp, encoder_core, baseline.json


def build_tiny_assets(root: Path) -> TinyAssets:
    from corepp.cli.train import fit_baseline_main
    from corepp.data import open_dataset
    from corepp.synth import SynthConfig, synthesize
    from corepp.train.config import decoder_preset, encoder_preset
    from corepp.train.decoder import train_decoder
    from corepp.train.encoder import train_encoder

    data, assets, run = root / "data", root / "assets", root / "run"
    synthesize(data, SynthConfig(tubers=7, seed=101, frames_per_tuber=(3, 3), neighbours=(1, 3), progress=False))
    ds = open_dataset(data)
    dec = train_decoder(ds.tubers(split="train"), ds.tubers(split="val"), run / "decoder",
                        config=decoder_preset("smoke"), cache_dir=run / "cache")
    assets.mkdir(parents=True, exist_ok=True)
    for suffix in (".safetensors", ".json"):
        shutil.copy(str(dec.decoder_path) + suffix, assets / f"decoder{suffix}")
    for arch in ("corepp", "core"):
        core = {"loss": "l1", "w_contrastive": 0.0, "val_meshing": "mcubes", "val_metric": "chamfer"}
        cfg = encoder_preset("smoke", arch=arch, **(core if arch == "core" else {}))
        out = train_encoder(ds.frames(split="train"), ds.tubers(split="val"), dec.decoder_path, dec.latents_path,
                            run / f"enc_{arch}", config=cfg)
        for suffix in (".safetensors", ".json"):
            shutil.copy(str(out.encoder_path) + suffix, assets / f"encoder_{arch}{suffix}")
    fit_baseline_main(["--data", str(data), "--out", str(assets / "baseline.json")])
    return TinyAssets(root=data, assets=assets)
