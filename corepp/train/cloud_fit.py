"""Fast latent + pose fit to a partial cloud (``corepp complete-cloud``): seconds instead of twenty minutes.

The paper's DeepSDF inference (:func:`corepp.train.reconstruct.reconstruct_from_partial`, the ``deepsdf``
method's reference) runs 800 Adam iterations on 8,192 fresh surface + 2,048 free-space points, twice (two
yaw initialisations). Each iteration is a forward and an input-gradient pass through the 8x512 decoder, ≈3 x
3.67 MFLOP per point, so ≈110 GFLOP per iteration and ≈180 TFLOP per cloud: ~1,200 s at this CPU's ~150
GFLOPS. What this fit changes, and why each is safe:

- **A fixed subsample** (1,024 surface points, 256 free-space points, drawn once): 32 latent and 4 pose
  parameters are pinned down by far fewer points than 8,192, and a fixed set makes the loss deterministic,
  so it can decide when to stop. ≈8x fewer FLOPs per iteration.
- **Both yaw initialisations in one batch** for ``trial_iterations``, then only the better one goes on
  (the paper runs both to the end and keeps the better).
- **Early stopping on the loss**: when the loss has not improved by ``rel_tol`` for ``patience``
  iterations, the learning rates drop 10x (the paper's schedule decays once at half-time); at the second
  plateau, or at ``max_iterations``, the fit stops.
- **A better starting latent**: the mean of the decoder's latents (from its volume head's statistics, when
  one is shipped for this decoder) instead of 0, and a weak Gaussian prior towards it (``prior_weight``):
  the cloud shows only the top of the tuber, and without a prior the unseen underside drifts (measured:
  volumes 2-3x too large on synthetic clouds with known truth).
- **The folded, bf16-where-native decoder** (:meth:`corepp.models.DeepSDFDecoder.sdf`): no weight-norm
  recomputation or weight casting per iteration.

About 150-300 iterations of 1,280 points: ≈5-10 TFLOP per cloud, i.e. 20-40x less than the paper's fit.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from corepp import weights
from corepp.accel import Dtype, resolve_dtype
from corepp.cli_config import cli
from corepp.config_io import DictConfig
from corepp.decode import Decoded, decode_latents, manifest_cube, manifest_meshing
from corepp.errors import CoreppError
from corepp.meshing import MeshMode
from corepp.models import DeepSDFDecoder
from corepp.train.reconstruct import FLIP_MESH_TO_CAMERA, PartialFit, _yaw_matrix, check_partial_cloud, initial_pose
from corepp.volume_head import load_volume_head

__all__ = ["CloudFitConfig", "CloudFit", "fit_partial_cloud", "shipped_latent_prior", "decode_fit"]


@dataclass(frozen=True)
class CloudFitConfig(DictConfig):
    """The fast partial-cloud fit (defaults are ``corepp complete-cloud``'s).

    Attributes:
        max_iterations: Upper bound on Adam iterations (the trial phase included).
        trial_iterations: Iterations both yaw initialisations run before the worse one is dropped.
        surface_points: Observed points in the fixed subsample (sdf = 0 there).
        free_space_points: Points on the camera rays in front of observed points (sdf > 0 there).
        lr: Latent learning rate (Adam), before the plateau decays.
        pose_lr: Translation (m) and yaw (rad) learning rate.
        patience: Iterations without a ``rel_tol`` improvement of the best loss that count as a plateau.
        rel_tol: Relative improvement that resets the patience.
        decays: Learning-rate decays (x0.1 each) at plateaus before the fit stops at the next one.
        clamp_m: Loss clamp of the signed distances (the decoder's training clamp).
        code_reg_lambda: Weight of the latent's squared norm.
        free_space_weight: Weight of the free-space term.
        prior_weight: Weight of the Gaussian latent prior ``mean(((z - mean) / std)²)`` when a prior is given.
        dtype: Decoder precision; ``auto`` = bf16 where native (:mod:`corepp.accel`).
        seed: Seed of the subsample.
    """

    max_iterations: int = 400
    trial_iterations: int = 30
    surface_points: int = 1024
    free_space_points: int = 256
    lr: float = 0.05
    pose_lr: float = 0.01
    patience: int = 40
    rel_tol: float = 1e-3
    decays: int = 1
    clamp_m: float = 0.01
    code_reg_lambda: float = 1e-4
    free_space_weight: float = 0.5
    prior_weight: float = 0.003
    dtype: Dtype = "auto"
    seed: int = field(default=0, metadata=cli("seed of the point subsample"))


@dataclass
class CloudFit(PartialFit):
    """:class:`~corepp.train.reconstruct.PartialFit` plus how long the fit ran."""

    iterations: int = 0
    seconds: float = 0.0


def _losses(decoder, z, t, theta, cam: torch.Tensor, n_surf: int, config: CloudFitConfig, dtype: str,
            prior: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
    """Per-candidate objective (K,) for latents ``z`` (K, L), translations ``t`` (K, 3), yaws ``theta`` (K,)."""
    flip = torch.as_tensor(FLIP_MESH_TO_CAMERA, dtype=torch.float32, device=cam.device)
    rot = torch.stack([_yaw_matrix(th) @ flip for th in theta])  # (K, 3, 3) mesh -> camera
    mesh_pts = torch.bmm(cam[None].expand(len(z), -1, -1) - t[:, None], rot)  # rot^T (p - t), row-vector form
    k, n = len(z), cam.shape[0]
    scale = float(decoder.coord_scale_m)
    sdf = decoder.sdf(z.repeat_interleave(n, dim=0), mesh_pts.reshape(-1, 3), dtype=dtype).reshape(k, n) / scale
    clamp = config.clamp_m / scale
    surf = sdf[:, :n_surf].clamp(-clamp, clamp).abs().mean(dim=1)
    free = torch.relu(-sdf[:, n_surf:]).clamp(max=clamp).mean(dim=1) if n > n_surf else torch.zeros_like(surf)
    loss = surf + config.free_space_weight * free + config.code_reg_lambda * (z**2).sum(dim=1)
    if prior is not None and config.prior_weight > 0:
        loss = loss + config.prior_weight * (((z - prior[0]) / prior[1]) ** 2).mean(dim=1)
    return loss


def fit_partial_cloud(decoder, points_m: np.ndarray, *, config: CloudFitConfig = CloudFitConfig(),
                      latent_prior: tuple[np.ndarray, np.ndarray] | None = None) -> CloudFit:
    """Fit a latent and a pose (translation, yaw) to a partial cloud in camera coordinates (metres), fast.

    Same objective and pose model as :func:`corepp.train.reconstruct.reconstruct_from_partial`; see the
    module docstring for the schedule. Deterministic for a given ``seed``.

    Args:
        decoder: The frozen decoder.
        points_m: (N, 3) partial cloud, camera frame, metres.
        config: The schedule.
        latent_prior: ``(mean, std)`` of the decoder's latents (e.g. a volume head's ``z_mean``/``z_std``):
            the fit starts at the mean (instead of 0) and, with ``prior_weight``, is pulled towards it.
    """
    if config.max_iterations < 1 or config.surface_points < 1 or config.trial_iterations < 0:
        raise CoreppError("cloud fit needs max_iterations >= 1, surface_points >= 1 and trial_iterations >= 0")
    start = time.perf_counter()
    pts = check_partial_cloud(points_m)
    device = next(decoder.parameters()).device
    dtype = resolve_dtype(config.dtype, device)
    gen = torch.Generator().manual_seed(config.seed)
    cloud = torch.from_numpy(pts.astype(np.float32))
    n_surf = min(config.surface_points, len(cloud))
    surf = cloud[torch.randperm(len(cloud), generator=gen)[:n_surf]]
    rays = cloud[torch.randint(0, len(cloud), (config.free_space_points,), generator=gen)]
    free = rays * (0.6 + 0.37 * torch.rand(config.free_space_points, 1, generator=gen))
    cam = torch.cat([surf, free]).to(device)

    t0, theta0 = initial_pose(pts)
    yaws = [theta0, theta0 + math.pi] if config.trial_iterations > 0 else [theta0]

    def leaves(z0, t_0, th0):
        return (z0.detach().clone().requires_grad_(True), t_0.detach().clone().requires_grad_(True),
                th0.detach().clone().requires_grad_(True))

    prior = None
    z_start = torch.zeros(len(yaws), decoder.latent_size, device=device)
    if latent_prior is not None:
        prior = (torch.as_tensor(np.asarray(latent_prior[0]), dtype=torch.float32, device=device),
                 torch.as_tensor(np.asarray(latent_prior[1]), dtype=torch.float32, device=device).clamp_min(1e-4))
        z_start = prior[0].expand(len(yaws), -1)
    z, t, theta = leaves(z_start,
                         torch.tensor(np.tile(t0, (len(yaws), 1)), dtype=torch.float32, device=device),
                         torch.tensor(yaws, dtype=torch.float32, device=device))

    def optimizer(lr_scale: float) -> torch.optim.Optimizer:
        return torch.optim.Adam([{"params": [z], "lr": config.lr * lr_scale},
                                 {"params": [t, theta], "lr": config.pose_lr * lr_scale}])

    opt = optimizer(1.0)
    best, since, decays_done, lr_scale = math.inf, 0, 0, 1.0
    it = 0
    loss_value = math.inf
    for it in range(1, config.max_iterations + 1):
        losses = _losses(decoder, z, t, theta, cam, n_surf, config, dtype, prior)
        opt.zero_grad(set_to_none=True)
        losses.sum().backward()
        opt.step()
        if len(z) > 1 and it >= config.trial_iterations:  # keep the better yaw, continue with it alone
            k = int(torch.argmin(losses.detach()))
            z, t, theta = leaves(z[k : k + 1], t[k : k + 1], theta[k : k + 1])
            opt = optimizer(lr_scale)
            best, since = math.inf, 0
            continue
        loss_value = float(losses.detach().min())
        if not math.isfinite(loss_value):
            raise CoreppError(f"latent fit diverged: loss {loss_value} (decoder or cloud not finite?)")
        if len(z) > 1:
            continue
        if loss_value < best * (1 - config.rel_tol):
            best, since = loss_value, 0
            continue
        since += 1
        if since >= config.patience:
            if decays_done >= config.decays:
                break
            decays_done, since, lr_scale = decays_done + 1, 0, lr_scale * 0.1
            for g in opt.param_groups:
                g["lr"] *= 0.1
    with torch.no_grad():
        final = float(_losses(decoder, z, t, theta, cam, n_surf, config, dtype, prior).min())
        pose = np.eye(4)
        flip = torch.as_tensor(FLIP_MESH_TO_CAMERA, dtype=torch.float32, device=device)
        pose[:3, :3] = (_yaw_matrix(theta[0]) @ flip).cpu().numpy()
        pose[:3, 3] = t[0].cpu().numpy()
    return CloudFit(latent=z.detach()[0].cpu().numpy().astype(np.float32), pose_mesh_to_camera=pose, loss=final,
                    iterations=it, seconds=time.perf_counter() - start)


def shipped_latent_prior(decoder_manifest: dict, head_path=None) -> tuple[np.ndarray, np.ndarray] | None:
    """``(mean, std)`` of the latents the decoder's volume head was fitted on (the training latents and their
    perturbations), when a head for this decoder exists (default: the shipped one); else None (start at 0)."""
    path = head_path or weights.assets_dir() / "volume_head"
    if not weights.model_paths(path)[1].is_file():
        return None
    try:
        head, _ = load_volume_head(path, decoder_manifest=decoder_manifest)
    except CoreppError:
        return None
    return head.z_mean.numpy().copy(), head.z_std.numpy().copy()


def decode_fit(decoder: DeepSDFDecoder, decoder_manifest: dict, fit: PartialFit, *,
               meshing: MeshMode = "adaptive") -> Decoded:
    """The completed shape of a cloud fit (mesh in the decoder's frame, volume): :func:`corepp.decode.decode_latents`
    on the fitted latent with the decoder's cube and clamp (``meshing``: ``corepp complete-cloud``'s default)."""
    return decode_latents(decoder, fit.latent, cube=manifest_cube(decoder_manifest),
                          meshing=manifest_meshing(decoder_manifest, meshing))[0]
