"""Latent optimisation with the decoder frozen: DeepSDF's inference.

(a) :func:`reconstruct_from_samples` fits a latent to SDF samples of a complete ground-truth shape (the
    encoder's targets for val/test tubers; the decoder's validation).
(b) :func:`reconstruct_from_partial` fits a latent *and the tuber's pose* (translation and rotation about the
    camera's optical axis, i.e. the vertical) to a partial point cloud in camera coordinates (the public
    ``_pcd_NNN.ply`` files): observed points must lie on the zero level set, and points on the camera rays in
    front of them must be outside (free space). This is the paper's "DeepSDF" row.

Both follow the paper's schedule (800 Adam iterations, lr 0.1 decayed x0.1 at 400) with an L1 loss on signed
distances clamped to ``clamp_m`` (the decoder's training loss, as DeepSDF's own reconstruction does). Several
shapes are optimised at once as one batch of independent latents.
"""

from __future__ import annotations

import math
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from corepp import accel
from corepp.errors import CoreppError
from corepp.models import DeepSDFDecoder
from corepp.train.config import ReconstructConfig

# Mesh frame -> camera frame for a tuber lying on the belt: the mesh's z (its shortest principal axis,
# pointing up, away from the belt) looks back at the camera, i.e. camera -z; x stays x. A yaw about the
# camera's z axis and a translation complete the pose.
FLIP_MESH_TO_CAMERA = np.diag([1.0, -1.0, -1.0])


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


# A tuber's partial cloud spans a few centimetres (largest tubers ~0.15 m); a whole belt frame at 0.5 m about
# 0.6 m. A cloud wider than this is not in metres (millimetres give ~50 "m") or not one tuber.
MAX_CLOUD_EXTENT_M = 1.0
MIN_CLOUD_POINTS = 10


def _check_iterations(config: ReconstructConfig) -> None:
    """A fit of 0 iterations returns the initial (prior) latent as if it were a result: refuse it."""
    if config.iterations < 1 or config.samples_per_iter < 1:
        raise CoreppError(f"reconstruction needs iterations >= 1 and samples_per_iter >= 1, got "
                          f"{config.iterations} and {config.samples_per_iter}")


def check_partial_cloud(points_m: np.ndarray, *, path: str | Path | None = None) -> np.ndarray:
    """The cloud as (N, 3) float64 metres, or a CoreppError naming ``path``: too few points, NaN/inf, or an
    extent no tuber has in metres (a cloud in millimetres otherwise fits silently to the prior's volume)."""
    pts = np.asarray(points_m, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < MIN_CLOUD_POINTS:
        raise CoreppError(f"partial cloud needs at least {MIN_CLOUD_POINTS} points (Nx3), got shape {pts.shape}",
                          path=path)
    if not np.isfinite(pts).all():
        raise CoreppError("partial cloud contains NaN or infinite coordinates", path=path)
    extent_m = float(np.ptp(pts, axis=0).max())
    if extent_m > MAX_CLOUD_EXTENT_M:
        raise CoreppError(f"partial cloud spans {extent_m:.3g} m, more than the {MAX_CLOUD_EXTENT_M:g} m any tuber "
                          "view does: coordinates must be in metres (millimetres?)", path=path)
    return pts


def _lr_at(config: ReconstructConfig, it: int) -> float:
    return config.lr * (0.1 if it >= config.lr_decay_at else 1.0)


def reconstruct_from_samples(
    decoder: DeepSDFDecoder,
    samples: list,
    *,
    config: ReconstructConfig = ReconstructConfig(),
    show_progress: bool = True,
) -> tuple[np.ndarray, np.ndarray]:
    """Fit one latent per :class:`corepp.sdf.SdfSamples` with the decoder frozen.

    Returns:
        ``(latents, losses)``: (K, L) float32 latents and the final per-shape loss.
    """
    _check_iterations(config)
    if not samples:
        return np.zeros((0, decoder.latent_size), np.float32), np.zeros(0)
    gen = torch.Generator().manual_seed(config.seed)
    k, n = len(samples), config.samples_per_iter
    pools = [
        torch.from_numpy(np.concatenate([s.points_m, s.sdf_m[:, None]], axis=1).astype(np.float32)) for s in samples
    ]
    scale = float(decoder.coord_scale_m)
    per_shape = torch.zeros(k)
    with frozen(decoder) as device:
        z = (torch.randn(k, decoder.latent_size, generator=gen) * 1e-4).to(device).requires_grad_(True)
        opt = torch.optim.Adam([z], lr=config.lr)
        for it in tqdm(range(config.iterations), desc="reconstruct", unit="it", leave=False, disable=not show_progress):
            for g in opt.param_groups:
                g["lr"] = _lr_at(config, it)
            batch = torch.stack([pool[torch.randint(0, len(pool), (n,), generator=gen)] for pool in pools]).to(device)
            xyz = batch[..., :3].reshape(-1, 3)
            target = batch[..., 3].clamp(-config.clamp_m, config.clamp_m)
            with accel.autocast(device, bf16=config.bf16):
                pred = decoder(z.repeat_interleave(n, dim=0), xyz)
            pred = pred.float().reshape(k, n).clamp(-config.clamp_m, config.clamp_m)
            err = ((pred - target) / scale).abs().mean(dim=1)
            loss = err.sum() + config.code_reg_lambda * (z**2).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            per_shape = err.detach().cpu()
    return z.detach().cpu().numpy().astype(np.float32), per_shape.numpy()


@dataclass
class PartialFit:
    """Result of fitting the decoder to a partial cloud.

    Attributes:
        latent: (L,) float32.
        pose_mesh_to_camera: 4x4 transform of the completed shape (mesh frame) into the camera frame.
        loss: The final objective value.
    """

    latent: np.ndarray
    pose_mesh_to_camera: np.ndarray
    loss: float


def _yaw_matrix(theta: torch.Tensor) -> torch.Tensor:
    c, s = torch.cos(theta), torch.sin(theta)
    zero, one = torch.zeros_like(theta), torch.ones_like(theta)
    return torch.stack([torch.stack([c, -s, zero]), torch.stack([s, c, zero]), torch.stack([zero, zero, one])])


def initial_pose(points_m: np.ndarray) -> tuple[np.ndarray, float]:
    """A first guess of the mesh->camera translation and yaw from the visible top surface.

    The yaw aligns the mesh's long axis with the cloud's principal direction in the image plane; the
    translation puts the mesh centre below the visible surface by a quarter of the cloud's short side
    (a tuber's height is roughly its width and we see only its upper half).
    """
    centre = points_m.mean(axis=0)
    xy = points_m[:, :2] - centre[:2]
    cov = np.cov(xy.T) if len(xy) > 2 else np.eye(2)
    evals, evecs = np.linalg.eigh(cov)
    major = evecs[:, np.argmax(evals)]
    theta = float(math.atan2(major[1], major[0]))
    # Short side of the cloud in the image plane, from the spread along the minor direction.
    minor = evecs[:, np.argmin(evals)]
    width = float(np.ptp(xy @ minor)) if len(xy) > 1 else 0.04
    t = np.array([centre[0], centre[1], float(np.median(points_m[:, 2])) + 0.25 * width])
    return t, theta


def reconstruct_from_partial(
    decoder: torch.nn.Module,
    points_m: np.ndarray,
    *,
    config: ReconstructConfig = ReconstructConfig(),
    show_progress: bool = False,
) -> PartialFit:
    """Fit a latent and a pose (translation, yaw) to a partial cloud in camera coordinates (metres).

    The camera sits at the origin looking along +z, so every observed point ``p`` defines a ray; points
    ``s * p`` with ``s`` in [0.6, 0.97] lie in front of the surface and must have sdf > 0. Two yaw
    initialisations (the cloud's principal direction and its opposite) are tried; the better fit wins.
    """
    _check_iterations(config)
    pts = check_partial_cloud(points_m)
    t0, theta0 = initial_pose(pts)
    fits = [
        _fit_partial(decoder, pts, t0, theta0 + offset, config=config, show_progress=show_progress)
        for offset in (0.0, math.pi)
    ]
    best = min(fits, key=lambda f: f.loss if math.isfinite(f.loss) else math.inf)
    if not math.isfinite(best.loss):
        raise CoreppError(f"latent fit diverged: final loss {best.loss} (decoder or cloud not finite?)")
    return best


def _fit_partial(decoder, pts: np.ndarray, t0: np.ndarray, theta0: float, *, config: ReconstructConfig,
                 show_progress: bool) -> PartialFit:
    gen = torch.Generator().manual_seed(config.seed)
    cloud = torch.from_numpy(pts.astype(np.float32))
    flip = torch.from_numpy(FLIP_MESH_TO_CAMERA.astype(np.float32))
    scale = float(decoder.coord_scale_m)
    n_surf = min(config.samples_per_iter, len(cloud))
    loss_value = math.inf
    with frozen(decoder) as device:
        flip = flip.to(device)
        z = torch.zeros(1, decoder.latent_size, device=device, requires_grad=True)
        t = torch.tensor(t0, dtype=torch.float32, device=device, requires_grad=True)
        theta = torch.tensor(float(theta0), device=device, requires_grad=True)
        opt = torch.optim.Adam([{"params": [z], "lr": config.lr}, {"params": [t, theta], "lr": config.pose_lr}])
        for it in tqdm(range(config.iterations), desc="fit partial", leave=False, disable=not show_progress):
            decay = 0.1 if it >= config.lr_decay_at else 1.0
            opt.param_groups[0]["lr"] = config.lr * decay
            opt.param_groups[1]["lr"] = config.pose_lr * decay
            surf = cloud[torch.randint(0, len(cloud), (n_surf,), generator=gen)]
            rays = cloud[torch.randint(0, len(cloud), (config.free_space_samples,), generator=gen)]
            s = 0.6 + 0.37 * torch.rand(config.free_space_samples, 1, generator=gen)
            free = rays * s
            cam = torch.cat([surf, free]).to(device)
            rot = _yaw_matrix(theta) @ flip  # mesh -> camera rotation
            mesh_pts = (cam - t) @ rot  # = rot^T (p - t), row-vector form
            with accel.autocast(device, bf16=config.bf16):
                sdf = decoder(z.expand(len(mesh_pts), -1), mesh_pts)
            sdf = sdf.float() / scale
            clamp = config.clamp_m / scale
            surf_loss = sdf[:n_surf].clamp(-clamp, clamp).abs().mean()
            free_loss = torch.relu(-sdf[n_surf:]).clamp(max=clamp).mean()
            loss = surf_loss + config.free_space_weight * free_loss + config.code_reg_lambda * (z**2).sum()
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            loss_value = float(loss.detach())
    pose = np.eye(4)
    with torch.no_grad():
        pose[:3, :3] = (_yaw_matrix(theta) @ flip).cpu().numpy()
        pose[:3, 3] = t.cpu().numpy()
    return PartialFit(latent=z.detach()[0].cpu().numpy().astype(np.float32), pose_mesh_to_camera=pose, loss=loss_value)
