"""The fast partial-cloud fit: same objective as the paper's, early stopping, deterministic."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from corepp.errors import CoreppError
from corepp.models import DeepSDFDecoder
from corepp.train.cloud_fit import CloudFitConfig, fit_partial_cloud


def _top_of_a_sphere(radius_m: float = 0.03, depth_m: float = 0.3, n: int = 600) -> np.ndarray:
    """The camera-facing half of a sphere ``depth_m`` in front of the camera (camera frame, metres)."""
    rng = np.random.default_rng(0)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d[:, 2] = -np.abs(d[:, 2])  # the half facing the camera (-z)
    return d * radius_m + np.array([0.0, 0.0, depth_m])


@pytest.fixture(scope="module")
def decoder():
    torch.manual_seed(0)
    return DeepSDFDecoder(latent_size=8, hidden=64, n_layers=4, dropout=0.0).eval()


def test_stops_early_on_a_plateau_and_is_deterministic(decoder):
    cloud = _top_of_a_sphere()
    config = CloudFitConfig(max_iterations=400, trial_iterations=10, patience=10, surface_points=256,
                            free_space_points=64, dtype="float32")
    a = fit_partial_cloud(decoder, cloud, config=config)
    b = fit_partial_cloud(decoder, cloud, config=config)
    assert a.iterations < config.max_iterations  # the loss stopped improving long before the cap
    assert np.array_equal(a.latent, b.latent) and a.loss == b.loss
    assert np.isfinite(a.loss) and a.pose_mesh_to_camera.shape == (4, 4)
    # The fitted mesh centre sits behind the visible surface, roughly where the sphere's centre is.
    assert abs(a.pose_mesh_to_camera[2, 3] - 0.3) < 0.03


def test_a_latent_prior_is_the_start_and_pulls_towards_the_mean(decoder):
    cloud = _top_of_a_sphere()
    mean, std = np.full(8, 0.2, np.float32), np.full(8, 0.1, np.float32)
    config = CloudFitConfig(max_iterations=40, trial_iterations=5, surface_points=128, free_space_points=32,
                            dtype="float32")
    free = fit_partial_cloud(decoder, cloud, config=CloudFitConfig(**{**config.to_dict(), "prior_weight": 0.0}),
                             latent_prior=(mean, std))
    pulled = fit_partial_cloud(decoder, cloud, config=CloudFitConfig(**{**config.to_dict(), "prior_weight": 10.0}),
                               latent_prior=(mean, std))
    assert np.abs(pulled.latent - mean).max() <= np.abs(free.latent - mean).max() + 1e-6


def test_bad_clouds_and_schedules_are_refused(decoder):
    with pytest.raises(CoreppError):
        fit_partial_cloud(decoder, _top_of_a_sphere() * 1000)  # millimetres
    with pytest.raises(CoreppError):
        fit_partial_cloud(decoder, _top_of_a_sphere(), config=CloudFitConfig(max_iterations=0))
