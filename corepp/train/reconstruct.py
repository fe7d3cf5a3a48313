"""Latent optimisation with the decoder frozen: DeepSDF's inference.

:func:`reconstruct_from_samples` fits a latent to SDF samples of a complete ground-truth shape (the encoder's
targets for val/test tubers; the decoder's validation). The fit of a latent *and a pose* to a partial cloud
(the paper's "DeepSDF" row) is inference, not training: :mod:`corepp.cloud_fit`.

It follows the paper's schedule (800 Adam iterations, lr 0.1 decayed x0.1 at 400) with an L1 loss on signed
distances clamped to ``clamp_m`` (the decoder's training loss, as DeepSDF's own reconstruction does). Several
shapes are optimised at once as one batch of independent latents.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numpy as np
import torch
from tqdm import tqdm

from corepp import accel
from corepp.errors import CoreppError
from corepp.models import DeepSDFDecoder
from corepp.train.config import ReconstructConfig


@contextmanager
def frozen(decoder: torch.nn.Module) -> Iterator[torch.device]:
    """Decoder in eval mode with gradients off for its weights (only the latent/pose are optimised); restores
    both on exit. Yields the decoder's device."""
    was_training = decoder.training
    decoder.eval()
    for p in decoder.parameters():
        p.requires_grad_(False)
    try:
        yield next(decoder.parameters()).device
    finally:
        for p in decoder.parameters():
            p.requires_grad_(True)
        decoder.train(was_training)


def _check_iterations(config: ReconstructConfig) -> None:
    """A fit of 0 iterations returns the initial (prior) latent as if it were a result: refuse it."""
    if config.iterations < 1 or config.samples_per_iter < 1:
        raise CoreppError(f"reconstruction needs iterations >= 1 and samples_per_iter >= 1, got "
                          f"{config.iterations} and {config.samples_per_iter}")


def _lr_at(config: ReconstructConfig, it: int) -> float:
    return config.lr * (0.1 if it >= config.lr_decay_at else 1.0)


def reconstruct_from_samples(
    decoder: DeepSDFDecoder,
    samples: list,
    *,
    config: ReconstructConfig = ReconstructConfig(),
    init: np.ndarray | None = None,
    show_progress: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Fit one latent per :class:`corepp.sdf.SdfSamples` with the decoder frozen.

    Shapes are optimised ``config.shapes_per_batch`` at a time: the latents are independent, so the grouping
    changes only the memory (the decoder's activations grow with shapes x samples), not what each fit does.

    Args:
        init: (K, L) starting latents (e.g. the decoder's training embeddings, which the fit then corrects for
            the decoder's final weights); default DeepSDF's near-zero start.

    Returns:
        ``(latents, losses)``: (K, L) float32 latents and the final per-shape loss.
    """
    _check_iterations(config)
    if not samples:
        return np.zeros((0, decoder.latent_size), np.float32), np.zeros(0)
    k = len(samples)
    gen = torch.Generator().manual_seed(config.seed)
    start = torch.randn(k, decoder.latent_size, generator=gen) * 1e-4
    if init is not None:
        if init.shape != (k, decoder.latent_size):
            raise CoreppError(f"starting latents have shape {tuple(init.shape)}, the fit needs "
                              f"({k}, {decoder.latent_size})")
        start = torch.from_numpy(np.asarray(init, np.float32)).clone()
    groups = [range(i, min(i + config.shapes_per_batch, k)) for i in range(0, k, config.shapes_per_batch)]
    latents, losses = np.zeros((k, decoder.latent_size), np.float32), np.zeros(k)
    bar = tqdm(total=len(groups) * config.iterations, desc="reconstruct", unit="it", leave=False,
               disable=not show_progress)
    with frozen(decoder) as device:
        for group in groups:
            z, err = _fit_group(decoder, [samples[i] for i in group], start[list(group)], config, gen, device, bar)
            latents[list(group)], losses[list(group)] = z, err
    bar.close()
    return latents, losses


def _fit_group(decoder: DeepSDFDecoder, samples: list, start: torch.Tensor, config: ReconstructConfig,
               gen: torch.Generator, device: torch.device, bar: tqdm) -> tuple[np.ndarray, np.ndarray]:
    """One group's Adam fit (the paper's schedule); the decoder is already frozen."""
    n = config.samples_per_iter
    pools = [
        torch.from_numpy(np.concatenate([s.points_m, s.sdf_m[:, None]], axis=1).astype(np.float32)) for s in samples
    ]
    scale = float(decoder.coord_scale_m)
    per_shape = torch.zeros(len(samples))
    z = start.to(device).requires_grad_(True)
    opt = torch.optim.Adam([z], lr=config.lr)
    for it in range(config.iterations):
        for g in opt.param_groups:
            g["lr"] = _lr_at(config, it)
        batch = torch.stack([pool[torch.randint(0, len(pool), (n,), generator=gen)] for pool in pools]).to(device)
        xyz = batch[..., :3].reshape(-1, 3)
        target = batch[..., 3].clamp(-config.clamp_m, config.clamp_m)
        with accel.autocast(device, bf16=config.bf16):
            pred = decoder(z.repeat_interleave(n, dim=0), xyz)
        pred = pred.float().reshape(len(samples), n).clamp(-config.clamp_m, config.clamp_m)
        err = ((pred - target) / scale).abs().mean(dim=1)
        loss = err.sum() + config.code_reg_lambda * (z**2).sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        per_shape = err.detach().cpu()
        bar.update()
    return z.detach().cpu().numpy().astype(np.float32), per_shape.numpy()
