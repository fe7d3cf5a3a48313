"""The DeepSDF fit's levers, one at a time, on a synthetic test set (README: "The DeepSDF row").

Every frame is preprocessed and encoded once (CoRe++: the start latent, its volume for comparison); then each
variant fits every frame's filtered partial cloud with :func:`corepp.cloud_fit.fit_partial_cloud` and measures
the ``star`` volume (float32, :meth:`corepp.decode.Decoding.decode_one`), as the ``deepsdf`` row of
``corepp evaluate`` does. It prints, never asserts.

    python benchmarks/cloud_fit_levers.py DATA [--every 2] [--variant '{"prior_weight": 0.03}' ...]

A variant is a JSON object of :class:`corepp.cloud_fit.CloudFitConfig` fields, plus ``"belt": false`` (no belt
plane), ``"encoder_start": false`` (start from the mean latent) and ``"noise_mm": s`` (each point moved along its
camera ray by N(0, s mm): the fit's sensitivity to depth noise).
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from corepp.camera import depth_to_points
from corepp.cloud_fit import CloudFitConfig, fit_partial_cloud, shipped_latent_prior
from corepp.complete import Completer, CompleterConfig
from corepp.data import open_dataset


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("data", type=Path)
    p.add_argument("--split", default="test")
    p.add_argument("--every", type=int, default=1, help="every k-th frame")
    p.add_argument("--variant", action="append", default=None, help="JSON; default: the defaults, no belt, no start")
    a = p.parse_args()
    torch.manual_seed(0)
    variants = a.variant or ["{}", '{"belt": false}', '{"encoder_start": false}']
    comp = Completer(CompleterConfig(method="corepp", dtype="auto"))
    assert comp.decoding is not None
    decoding = replace(comp.decoding, dtype="float32")  # the fitted latents' volumes in float32, as complete-cloud
    tubers = open_dataset(a.data).tubers(split=a.split, require_ground_truth=True)
    truth = {t.tuber_id: t.volume_ml for t in tubers}
    items = []
    for f in tqdm([f for t in tubers for f in t.frames][:: a.every], desc="CoRe++", unit="frame"):
        prepared = comp.prepare([f])
        r = comp.complete_prepared(prepared)[0]
        pre = prepared[0].preprocessed
        if not r.ok or pre is None:
            print(f"{f.name}: CoRe++ failed ({r.reason}); left out of every variant")
            continue
        pts, _ = depth_to_points(pre.filtered_depth_mm, prepared[0].intrinsics)
        belt_m = None if pre.belt_mm is None else pre.belt_mm / 1e3
        items.append((truth[f.tuber_id], r.volume_ml, r.latent, pts, belt_m))
    e = np.array([c - t for t, c, *_ in items])
    print(f"CoRe++: RMSE {np.sqrt(np.mean(e**2)):.1f} ml, bias {e.mean():+.1f} ml, {len(e)} frames")
    prior = shipped_latent_prior(decoding.manifest)
    for v in variants:
        kw = json.loads(v)
        belt, start, noise_mm = kw.pop("belt", True), kw.pop("encoder_start", True), kw.pop("noise_mm", 0.0)
        config = CloudFitConfig(**kw)
        rng = np.random.default_rng(5)
        errs, secs = [], []
        for true_ml, _, latent, pts, belt_m in tqdm(items, desc=v, unit="frame", leave=False):
            if noise_mm:
                shift_m = rng.normal(0, noise_mm / 1e3, (len(pts), 1))
                pts = pts * (1 + shift_m / np.linalg.norm(pts, axis=1, keepdims=True))
            fit = fit_partial_cloud(decoding.decoder, pts, config=config, latent_prior=prior,
                                    start_latent=latent if start else None, belt_depth_m=belt_m if belt else None)
            d = decoding.decode_one(fit.latent)
            errs.append((d.volume_ml if d.ok and d.volume_ml is not None else 0.0) - true_ml)
            secs.append(fit.seconds)
        err = np.array(errs)
        print(f"{v}: RMSE {np.sqrt(np.mean(err**2)):.1f} ml, bias {err.mean():+.1f} ml, "
              f"fit median {np.median(secs):.1f} s (max {max(secs):.1f} s)")


if __name__ == "__main__":
    main()
