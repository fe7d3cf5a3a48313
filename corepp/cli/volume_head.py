"""``corepp fit-volume-head``: the command line of :mod:`corepp.volume_head` (fit a head to a decoder's mesher)."""

from __future__ import annotations

from pathlib import Path

import torch

from corepp import weights
from corepp.checks import ArgumentParser, check_output_file, positive_int
from corepp.decode import Decoding
from corepp.errors import CoreppError
from corepp.volume_head import VolumeHeadConfig, fit_volume_head, save_volume_head

__all__ = ["cli_main"]


def cli_main(argv: list[str]) -> int:
    """``corepp fit-volume-head --decoder D --latents L --out HEAD``: fit latent -> volume to D's exact mesher."""
    p = ArgumentParser(prog="corepp fit-volume-head", description=cli_main.__doc__)
    p.add_argument("--decoder", type=Path, required=True, help="decoder weights (path without .safetensors)")
    p.add_argument("--latents", type=Path, required=True, help="its training latents (train-decoder's train_latents)")
    p.add_argument("--out", type=Path, required=True, help="head to write (HEAD.safetensors + HEAD.json)")
    p.add_argument("--dtype", choices=["float32", "bfloat16", "auto"], default="auto",
                   help="decoder precision for the target meshes (auto: bf16 where native)")
    p.add_argument("--steps", type=positive_int, default=VolumeHeadConfig.steps)
    p.add_argument("--threads", type=positive_int, default=None)
    p.add_argument("--seed", type=int, default=VolumeHeadConfig.seed)
    a = p.parse_args(argv)
    if a.threads:
        torch.set_num_threads(a.threads)
    st_out, json_out = weights.model_paths(a.out)
    check_output_file(st_out)
    check_output_file(json_out)
    tensors, lat_manifest = weights.load_tensors(a.latents)
    if "latents" not in tensors:
        raise CoreppError("latents file has no 'latents' tensor", path=weights.model_paths(a.latents)[0])
    config = VolumeHeadConfig(steps=a.steps, seed=a.seed)
    head, manifest = fit_volume_head(Decoding.load(a.decoder, dtype=a.dtype), tensors["latents"].numpy(),
                                     config=config, progress=True)
    manifest["latents_sha256"] = lat_manifest.get("sha256")
    save_volume_head(head, a.out, manifest)
    h = manifest["error_vs_mesher"]["holdout"]
    lo, hi = manifest["volume_range_ml"]
    print(f"volume head {st_out}: fitted on {manifest['targets']['n_meshed']} meshed latents ({lo:.0f}-{hi:.0f} ml); "
          f"error vs the mesher on {h['n']} held-out latents: RMSE {h['rmse_ml']:.2f} ml, "
          f"mean abs {h['mean_abs_rel_pct']:.2f} %, max {h['max_abs_ml']:.1f} ml")
    return 0

