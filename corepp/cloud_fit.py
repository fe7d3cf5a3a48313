"""The DeepSDF row: one latent-and-pose fit to a partial cloud, for ``corepp complete-cloud`` and ``evaluate``.

The paper's fourth method optimises a latent against observed points with the decoder frozen. Ours fits the
latent *and the tuber's pose* (translation, yaw about the optical axis) to the partial cloud of one frame in
camera coordinates (README, "Differences from the paper": DeepSDF row). :meth:`corepp.complete.Completer`
(``--method deepsdf``, the ``deepsdf`` row of ``corepp evaluate``) and ``corepp complete-cloud`` call
:func:`fit_partial_cloud` with the same :class:`CloudFitConfig`; nothing else fits a cloud.

A single top view leaves the underside unseen, so the objective adds what is known about a tuber on a belt:

- **surface**: the observed points lie on the zero level set (L1 on SDFs clamped to the decoder's training
  clamp, the decoder's own loss);
- **free space in front**: points on the camera rays in front of the observed points are outside (sdf > 0);
- **the belt plane** (where its depth is known: the frame's estimate, or ``--belt-depth-mm``): nothing is
  below it (points a little beyond the belt, under the cloud's footprint, are outside) and the tuber rests on
  it (the deepest point of the shape reaches the plane). This fixes the height the top view cannot see;
- **a latent prior**: a Gaussian pull towards the start latent, scaled by the decoder's latent spread (the
  volume head's statistics, :func:`shipped_latent_prior`). The start is CoRe++'s latent for the frame when
  the fit has the frame (the encoder's prediction, paper Sec. III), else the mean latent;
- **the pose start** from the cloud's principal axes in the image plane (:func:`initial_pose`), both yaw
  directions tried in one batch for ``trial_iterations``, the better one kept.

The schedule is short: a fixed subsample of points (deterministic loss for a seed), Adam with early stopping
at a loss plateau and one learning-rate decay. The volume is then the library's decode path: the fitted
latent goes to the decoder's :class:`corepp.decode.Decoding` (``decoding.decode_one(fit.latent)``, ``star``
mesher by default, like every other method).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from corepp import weights
from corepp.accel import Dtype, resolve_dtype
from corepp.cli_config import cli
from corepp.config_io import DictConfig
from corepp.errors import CoreppError
from corepp.models import DeepSDFDecoder
from corepp.volume_head import load_volume_head

__all__ = [
    "FLIP_MESH_TO_CAMERA",
    "CloudFitConfig",
    "CloudFit",
    "check_partial_cloud",
    "initial_pose",
    "fit_partial_cloud",
    "shipped_latent_prior",
]

# Mesh frame -> camera frame for a tuber lying on the belt: the mesh's z (its shortest principal axis,
# pointing up, away from the belt) looks back at the camera, i.e. camera -z; x stays x. A yaw about the
# camera's z axis and a translation complete the pose.
FLIP_MESH_TO_CAMERA = np.diag([1.0, -1.0, -1.0])

# A tuber's partial cloud spans a few centimetres (largest tubers ~0.15 m); a whole belt frame at 0.5 m about
# 0.6 m. A cloud wider than this is not in metres (millimetres give ~50 "m") or not one tuber.
MAX_CLOUD_EXTENT_M = 1.0
MIN_CLOUD_POINTS = 10


@dataclass(frozen=True)
class CloudFitConfig(DictConfig):
    """The partial-cloud fit (the defaults are both ``corepp complete-cloud``'s and the ``deepsdf`` row's).

    Attributes:
        max_iterations: Upper bound on Adam iterations (the trial phase included).
        trial_iterations: Iterations both yaw initialisations run before the worse one is dropped.
        surface_points: Observed points in the fixed subsample (sdf = 0 there).
        free_space_points: Points on the camera rays in front of observed points (sdf > 0 there).
        belt_points: Points on the belt plane under the cloud's footprint (for the contact and below-belt terms).
        lr: Latent learning rate (Adam), before the plateau decays.
        pose_lr: Translation learning rate (m per Adam step, well inside the 1 cm clamp: a larger step jumps the
            shape out of the range where the clamp-trained SDF has a gradient).
        yaw_lr: Yaw learning rate (rad).
        patience: Iterations without a ``rel_tol`` improvement of the best loss that count as a plateau.
        rel_tol: Relative improvement that resets the patience.
        decays: Learning-rate decays (x0.1 each) at plateaus before the fit stops at the next one.
        clamp_m: Loss clamp of the signed distances (the decoder's training clamp).
        free_space_weight: Weight of the free-space term.
        belt_weight: Weight of the belt terms (nothing below the plane, the shape reaches it); 0 = off.
        prior_weight: Weight of the Gaussian pull ``mean(((z - start) / std)²)`` towards the start latent.
        encoder_start: Start from CoRe++'s latent for the frame where the fit has the frame (else the mean).
        dtype: Decoder precision; ``auto`` = bf16 where native (:mod:`corepp.accel`).
        seed: Seed of the point subsample.
    """

    max_iterations: int = field(default=300, metadata=cli(
        "upper bound on the fit's Adam iterations (it stops earlier at a loss plateau)", flag="--iterations", min=1))
    trial_iterations: int = 30
    surface_points: int = 1024
    free_space_points: int = 256
    belt_points: int = 256
    lr: float = 0.05
    pose_lr: float = 0.002
    yaw_lr: float = 0.01
    patience: int = 40
    rel_tol: float = 1e-3
    decays: int = 1
    clamp_m: float = 0.01
    free_space_weight: float = 0.5
    belt_weight: float = 1.0
    prior_weight: float = 0.003
    encoder_start: bool = True
    dtype: Dtype = "auto"
    seed: int = field(default=0, metadata=cli("seed of the fit's point subsample"))

    def __post_init__(self) -> None:
        if self.max_iterations < 1 or self.surface_points < 1 or self.trial_iterations < 0:
            raise CoreppError("cloud fit needs max_iterations >= 1, surface_points >= 1 and trial_iterations >= 0")


@dataclass
class CloudFit:
    """Result of fitting the decoder to a partial cloud.

    Attributes:
        latent: (L,) float32.
        pose_mesh_to_camera: 4x4 transform of the completed shape (mesh frame) into the camera frame.
        loss: The final objective value.
        iterations: Adam iterations run.
        seconds: Wall time of the fit.
    """

    latent: np.ndarray
    pose_mesh_to_camera: np.ndarray
    loss: float
    iterations: int = 0
    seconds: float = 0.0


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


def yaw_matrix(theta: torch.Tensor) -> torch.Tensor:
    """3x3 rotation by ``theta`` (rad) about the camera's optical axis (z)."""
    c, s = torch.cos(theta), torch.sin(theta)
    zero, one = torch.zeros_like(theta), torch.ones_like(theta)
    return torch.stack([torch.stack([c, -s, zero]), torch.stack([s, c, zero]), torch.stack([zero, zero, one])])


def initial_pose(points_m: np.ndarray, belt_depth_m: float | None = None) -> tuple[np.ndarray, float]:
    """A first guess of the mesh->camera translation and yaw from the visible top surface.

    The yaw aligns the mesh's long axis with the cloud's principal direction in the image plane. The mesh
    centre goes halfway between the nearest observed point and the belt when the belt's depth is known (the
    tuber rests on it); otherwise below the visible surface by a quarter of the cloud's short side (a tuber's
    height is roughly its width and we see only its upper half).
    """
    centre = points_m.mean(axis=0)
    xy = points_m[:, :2] - centre[:2]
    cov = np.cov(xy.T) if len(xy) > 2 else np.eye(2)
    evals, evecs = np.linalg.eigh(cov)
    major = evecs[:, np.argmax(evals)]
    theta = float(math.atan2(major[1], major[0]))
    minor = evecs[:, np.argmin(evals)]
    width = float(np.ptp(xy @ minor)) if len(xy) > 1 else 0.04
    z = float(np.median(points_m[:, 2])) + 0.25 * width
    if belt_depth_m is not None:
        top = float(np.percentile(points_m[:, 2], 1))
        if belt_depth_m > top:
            z = 0.5 * (top + belt_depth_m)
    return np.array([centre[0], centre[1], z]), theta


@dataclass(frozen=True)
class _Points:
    """The fixed point sets of one fit (camera frame, metres)."""

    surface: torch.Tensor  # observed points: sdf = 0
    free: torch.Tensor  # in front of observed points: sdf > 0
    contact: torch.Tensor  # on the belt plane under the footprint: min sdf <= 0 (the tuber reaches the belt)
    below: torch.Tensor  # just beyond the belt under the footprint: sdf >= 0 (nothing below the belt)


def _point_sets(pts: np.ndarray, config: CloudFitConfig, belt_depth_m: float | None) -> _Points:
    gen = torch.Generator().manual_seed(config.seed)
    cloud = torch.from_numpy(pts.astype(np.float32))
    n_surf = min(config.surface_points, len(cloud))
    surface = cloud[torch.randperm(len(cloud), generator=gen)[:n_surf]]
    rays = cloud[torch.randint(0, len(cloud), (config.free_space_points,), generator=gen)]
    free = rays * (0.6 + 0.37 * torch.rand(config.free_space_points, 1, generator=gen))
    empty = torch.zeros(0, 3)
    if belt_depth_m is None or config.belt_weight <= 0 or config.belt_points < 1:
        return _Points(surface, free, empty, empty)
    # The footprint: the cloud's image-plane box, widened by 20 % (flanks the camera loses at grazing angles),
    # at the belt's depth (contact) and 1-8 mm beyond it (below the belt).
    lo, hi = cloud[:, :2].min(dim=0).values, cloud[:, :2].max(dim=0).values
    mid, half = (lo + hi) / 2, (hi - lo) / 2 * 1.2
    n = config.belt_points

    def footprint(depth: torch.Tensor) -> torch.Tensor:
        xy = mid + half * (2 * torch.rand(n, 2, generator=gen) - 1)
        # A point at depth d on the ray through (x, y, z_cloud) scales x, y with it (a pinhole camera).
        return torch.cat([xy, torch.full((n, 1), float(np.median(pts[:, 2])))], dim=1) * (
            depth / float(np.median(pts[:, 2])))[:, None]

    contact = footprint(torch.full((n,), float(belt_depth_m)))
    below = footprint(float(belt_depth_m) + 0.001 + 0.007 * torch.rand(n, generator=gen))
    return _Points(surface, free, contact, below)


def _top_height_m(decoder: DeepSDFDecoder, latent: torch.Tensor, dtype: Literal["float32", "bfloat16"],
                  n: int = 128) -> float | None:
    """Height (m, mesh z up) of the shape's top above its centre along the mesh's z axis; None if the axis
    misses the shape. The SDF is clamp-trained (flat beyond ``clamp_m``), so a start whose surface is further
    than that from the observed points gets no gradient: the fit places the start shape's top there."""
    h = torch.linspace(0.0, 0.12, n, device=latent.device)
    pts = torch.stack([torch.zeros_like(h), torch.zeros_like(h), h], dim=1)
    with torch.no_grad():
        inside = (decoder.sdf(latent.reshape(1, -1), pts, dtype=dtype) <= 0).cpu().numpy()
    if not inside[0]:
        return None
    return float(h[int(np.argmin(inside)) - 1 if not inside.all() else n - 1])


def _losses(decoder: DeepSDFDecoder, z: torch.Tensor, t: torch.Tensor, theta: torch.Tensor, cam: torch.Tensor,
            sizes: tuple[int, int, int, int], config: CloudFitConfig, dtype: Literal["float32", "bfloat16"],
            prior: tuple[torch.Tensor, torch.Tensor] | None) -> torch.Tensor:
    """Per-candidate objective (K,) for latents ``z`` (K, L), translations ``t`` (K, 3), yaws ``theta`` (K,)."""
    flip = torch.as_tensor(FLIP_MESH_TO_CAMERA, dtype=torch.float32, device=cam.device)
    rot = torch.stack([yaw_matrix(th) @ flip for th in theta])  # (K, 3, 3) mesh -> camera
    mesh_pts = torch.bmm(cam[None].expand(len(z), -1, -1) - t[:, None], rot)  # rot^T (p - t), row-vector form
    k, n = len(z), cam.shape[0]
    scale = float(decoder.coord_scale_m)
    sdf = decoder.sdf(z.repeat_interleave(n, dim=0), mesh_pts.reshape(-1, 3), dtype=dtype).reshape(k, n) / scale
    clamp = config.clamp_m / scale
    n_surf, n_free, n_contact, _ = sizes
    surf, rest = sdf[:, :n_surf], sdf[:, n_surf:]
    free, rest = rest[:, :n_free], rest[:, n_free:]
    contact, below = rest[:, :n_contact], rest[:, n_contact:]
    loss = surf.clamp(-clamp, clamp).abs().mean(dim=1)
    if n_free:
        loss = loss + config.free_space_weight * torch.relu(-free).clamp(max=clamp).mean(dim=1)
    if n_contact:
        reach = torch.relu(contact.min(dim=1).values)  # the deepest point reaches the belt
        under = torch.relu(-below).clamp(max=clamp).mean(dim=1)  # nothing below it
        loss = loss + config.belt_weight * (reach + under)
    if prior is not None and config.prior_weight > 0:
        loss = loss + config.prior_weight * (((z - prior[0]) / prior[1]) ** 2).mean(dim=1)
    return loss


def fit_partial_cloud(
    decoder: DeepSDFDecoder,
    points_m: np.ndarray,
    *,
    config: CloudFitConfig = CloudFitConfig(),
    latent_prior: tuple[np.ndarray, np.ndarray] | None = None,
    start_latent: np.ndarray | None = None,
    belt_depth_m: float | None = None,
) -> CloudFit:
    """Fit a latent and a pose (translation, yaw) to a partial cloud in camera coordinates (metres).

    Deterministic for a given ``config.seed``. See the module docstring for the objective.

    Args:
        decoder: The frozen decoder.
        points_m: (N, 3) partial cloud, camera frame, metres.
        config: Objective and schedule.
        latent_prior: ``(mean, std)`` of the decoder's latents (:func:`shipped_latent_prior`): the start when
            no ``start_latent`` is given, and the spread that scales the pull towards the start.
        start_latent: Where the latent starts and is pulled towards (CoRe++'s latent for the frame); None =
            the prior's mean (or 0 without a prior).
        belt_depth_m: Depth of the belt plane (camera z, metres) for the belt terms; None = no belt terms.
    """
    start = time.perf_counter()
    pts = check_partial_cloud(points_m)
    device = next(decoder.parameters()).device
    dtype = resolve_dtype(config.dtype, device)
    belt = belt_depth_m if belt_depth_m is not None and belt_depth_m > float(pts[:, 2].min()) else None
    sets = _point_sets(pts, config, belt)
    cam = torch.cat([sets.surface, sets.free, sets.contact, sets.below]).to(device)
    sizes = (len(sets.surface), len(sets.free), len(sets.contact), len(sets.below))

    t0, theta0 = initial_pose(pts, belt)
    yaws = [theta0, theta0 + math.pi] if config.trial_iterations > 0 else [theta0]
    latent_size = decoder.latent_size
    std = torch.ones(latent_size, device=device)
    centre = torch.zeros(latent_size, device=device)
    if latent_prior is not None:
        centre = torch.as_tensor(np.asarray(latent_prior[0]), dtype=torch.float32, device=device)
        std = torch.as_tensor(np.asarray(latent_prior[1]), dtype=torch.float32, device=device).clamp_min(1e-4)
    if start_latent is not None:
        centre = torch.as_tensor(np.asarray(start_latent, dtype=np.float32), device=device).reshape(latent_size)
    prior = (centre, std) if (latent_prior is not None or start_latent is not None) else None
    top_m = _top_height_m(decoder, centre, dtype)
    if top_m is not None:  # the start shape's top on the cloud's top: the surface term starts inside its clamp
        t0[2] = float(np.percentile(pts[:, 2], 1)) + top_m

    def leaves(z0: torch.Tensor, t_0: torch.Tensor, th0: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return (z0.detach().clone().requires_grad_(True), t_0.detach().clone().requires_grad_(True),
                th0.detach().clone().requires_grad_(True))

    z, t, theta = leaves(centre.expand(len(yaws), -1),
                         torch.tensor(np.tile(t0, (len(yaws), 1)), dtype=torch.float32, device=device),
                         torch.tensor(yaws, dtype=torch.float32, device=device))

    def optimizer(lr_scale: float) -> torch.optim.Optimizer:
        return torch.optim.Adam([{"params": [z], "lr": config.lr * lr_scale},
                                 {"params": [t], "lr": config.pose_lr * lr_scale},
                                 {"params": [theta], "lr": config.yaw_lr * lr_scale}])

    for p in decoder.parameters():
        p.requires_grad_(False)
    try:
        opt = optimizer(1.0)
        best, since, decays_done, lr_scale = math.inf, 0, 0, 1.0
        it = 0
        for it in range(1, config.max_iterations + 1):
            losses = _losses(decoder, z, t, theta, cam, sizes, config, dtype, prior)
            opt.zero_grad(set_to_none=True)
            losses.sum().backward()
            opt.step()
            loss_value = float(losses.detach().min())
            if not math.isfinite(loss_value):
                raise CoreppError(f"latent fit diverged: loss {loss_value} (decoder or cloud not finite?)")
            if len(z) > 1:
                if it >= config.trial_iterations:  # keep the better yaw, continue with it alone
                    k = int(torch.argmin(losses.detach()))
                    z, t, theta = leaves(z[k : k + 1], t[k : k + 1], theta[k : k + 1])
                    opt = optimizer(lr_scale)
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
            final = float(_losses(decoder, z, t, theta, cam, sizes, config, dtype, prior).min())
            pose = np.eye(4)
            flip = torch.as_tensor(FLIP_MESH_TO_CAMERA, dtype=torch.float32, device=device)
            pose[:3, :3] = (yaw_matrix(theta[0]) @ flip).cpu().numpy()
            pose[:3, 3] = t[0].cpu().numpy()
    finally:
        for p in decoder.parameters():
            p.requires_grad_(True)
    return CloudFit(latent=z.detach()[0].cpu().numpy().astype(np.float32), pose_mesh_to_camera=pose, loss=final,
                    iterations=it, seconds=time.perf_counter() - start)


def shipped_latent_prior(decoder_manifest: Mapping[str, Any], head_path: str | Path | None = None
                         ) -> tuple[np.ndarray, np.ndarray] | None:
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
