"""The one partial-cloud fit (corepp.cloud_fit): objective, belt plane, determinism, and the same volume from
``corepp complete-cloud`` and the ``deepsdf`` row of ``corepp evaluate``."""

from __future__ import annotations

import re

import numpy as np
import pytest
import torch

from corepp.cli import main
from corepp.cloud_fit import CloudFitConfig, fit_partial_cloud
from corepp.complete import CompleterConfig
from corepp.data import open_dataset
from corepp.errors import CoreppError
from corepp.evaluate import EvaluateConfig, evaluate
from corepp.models import DeepSDFDecoder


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


class _AnalyticDecoder(torch.nn.Module):
    """An analytic 'decoder' in the mesh frame (z up): latent[0] sets a size the test can read back."""

    latent_size = 8
    coord_scale_m = 0.1

    def __init__(self, kind: str):
        super().__init__()
        self.kind = kind
        self.dummy = torch.nn.Parameter(torch.zeros(1))  # so the decoder has a device and parameters

    def size_m(self, z0: float | torch.Tensor):
        # sphere: the radius; box: the half height (a top view sees only the flat top, never the height)
        return 0.03 + 0.01 * z0 if self.kind == "sphere" else 0.02 + 0.01 * z0

    def sdf(self, latents, xyz_m, *, dtype="float32"):
        size = self.size_m(latents[:, 0].expand(len(xyz_m)))
        if self.kind == "sphere":
            return xyz_m.norm(dim=1) - size + 0 * self.dummy
        half = torch.stack([torch.full_like(size, 0.03), torch.full_like(size, 0.02), size], dim=1)
        d = xyz_m.abs() - half
        return d.clamp(min=0).norm(dim=1) + d.max(dim=1).values.clamp(max=0) + 0 * self.dummy


def test_recovers_size_and_position_of_a_sphere_from_its_top_view():
    rng = np.random.default_rng(0)
    d = rng.normal(size=(4000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] < -0.2]  # the side facing the camera (camera looks along +z)
    centre = np.array([0.01, -0.02, 0.30])
    dec = _AnalyticDecoder("sphere")
    fit = fit_partial_cloud(dec, centre + 0.035 * d, config=CloudFitConfig(dtype="float32", max_iterations=400))
    assert float(dec.size_m(fit.latent[0])) == pytest.approx(0.035, abs=0.002)
    assert np.allclose(fit.pose_mesh_to_camera[:3, 3], centre, atol=0.003)


def test_the_belt_plane_gives_the_height_a_top_view_cannot_see():
    # A box 27 mm in half height resting on a belt at 325 mm: the camera sees only its flat top at 271 mm.
    belt_m, half_true = 0.325, 0.027
    gx, gy = np.meshgrid(np.linspace(-0.028, 0.028, 30), np.linspace(-0.018, 0.018, 20))
    top = np.stack([gx.ravel() + 0.01, gy.ravel() - 0.02, np.full(gx.size, belt_m - 2 * half_true)], axis=1)
    dec = _AnalyticDecoder("box")
    config = CloudFitConfig(dtype="float32", max_iterations=400)
    with_belt = fit_partial_cloud(dec, top, config=config, belt_depth_m=belt_m)
    without = fit_partial_cloud(dec, top, config=config)
    assert float(dec.size_m(with_belt.latent[0])) == pytest.approx(half_true, abs=0.002)
    assert abs(float(dec.size_m(without.latent[0])) - half_true) > 0.004  # unseen: stays near its start
    assert with_belt.pose_mesh_to_camera[2, 3] == pytest.approx(belt_m - half_true, abs=0.002)


def test_stops_early_on_a_plateau_and_is_deterministic(decoder):
    cloud = _top_of_a_sphere()
    config = CloudFitConfig(max_iterations=400, trial_iterations=10, patience=10, surface_points=256,
                            free_space_points=64, dtype="float32")
    a = fit_partial_cloud(decoder, cloud, config=config, belt_depth_m=0.33)
    b = fit_partial_cloud(decoder, cloud, config=config, belt_depth_m=0.33)
    assert a.iterations < config.max_iterations  # the loss stopped improving long before the cap
    assert np.array_equal(a.latent, b.latent) and a.loss == b.loss
    assert np.isfinite(a.loss) and a.pose_mesh_to_camera.shape == (4, 4)
    # The fitted mesh centre sits behind the visible surface, roughly where the sphere's centre is.
    assert abs(a.pose_mesh_to_camera[2, 3] - 0.3) < 0.03


def test_the_prior_pulls_towards_the_start_latent(decoder):
    cloud = _top_of_a_sphere()
    mean, std = np.full(8, 0.2, np.float32), np.full(8, 0.1, np.float32)
    start = np.full(8, -0.3, np.float32)
    config = CloudFitConfig(max_iterations=40, trial_iterations=5, surface_points=128, free_space_points=32,
                            dtype="float32")

    def fit(weight: float, **kw) -> np.ndarray:
        cfg = CloudFitConfig(**{**config.to_dict(), "prior_weight": weight})
        return fit_partial_cloud(decoder, cloud, config=cfg, latent_prior=(mean, std), **kw).latent

    assert np.abs(fit(10.0) - mean).max() <= np.abs(fit(0.0) - mean).max() + 1e-6
    # With a start latent (CoRe++'s, in the Completer) the fit starts there and is pulled towards it.
    assert np.abs(fit(10.0, start_latent=start) - start).max() <= np.abs(fit(0.0, start_latent=start) - start).max()
    assert np.abs(fit(10.0, start_latent=start) - start).max() < np.abs(fit(10.0) - start).max()


def test_bad_clouds_and_schedules_are_refused(decoder):
    with pytest.raises(CoreppError, match="millimetres"):
        fit_partial_cloud(decoder, _top_of_a_sphere() * 1000)
    with pytest.raises(CoreppError, match="at least 10 points"):
        fit_partial_cloud(decoder, np.zeros((3, 3)))
    bad = _top_of_a_sphere()
    bad[4, 1] = np.nan
    with pytest.raises(CoreppError, match="NaN"):
        fit_partial_cloud(decoder, bad)
    with pytest.raises(CoreppError, match="iterations >= 1"):
        CloudFitConfig(max_iterations=0)


def test_complete_cloud_and_the_deepsdf_row_give_the_same_volume(tiny_assets, tmp_path, monkeypatch, capsys):
    """One fit: ``corepp complete-cloud FRAME_rgb.png`` prints the volume of the frame's ``deepsdf`` row."""
    monkeypatch.setenv("COREPP_ASSETS", str(tiny_assets.assets))
    tubers = open_dataset(tiny_assets.root).tubers(split="test")[:1]
    fit = CloudFitConfig(max_iterations=40, seed=3)
    config = EvaluateConfig(methods=("deepsdf",), completion=CompleterConfig(dtype="auto", cloud_fit=fit),
                            chamfer_points=2_000, deepsdf_frames_per_tuber=1)
    table = evaluate(tubers, tmp_path / "results", config=config, progress=False)
    row = table[table["deepsdf_status"] == "ok"].iloc[0]
    frame = next(f for f in tubers[0].frames if f.name == row["frame"])
    capsys.readouterr()
    assert main(["complete-cloud", str(frame.rgb_path), "--iterations", "40", "--seed", "3",
                 "--out", str(tmp_path / "m.ply")]) == 0
    volume = float(re.search(r"volume_ml ([0-9.]+)", capsys.readouterr().out).group(1))
    assert volume == pytest.approx(row["deepsdf_volume_ml"], abs=0.051)  # printed to 0.1 ml
    assert (tmp_path / "m.ply").is_file()
    # Another seed draws other points: a different fit (so the equality above is not a constant).
    assert main(["complete-cloud", str(frame.rgb_path), "--iterations", "40", "--seed", "4",
                 "--out", str(tmp_path / "m4.ply")]) == 0
    other = float(re.search(r"volume_ml ([0-9.]+)", capsys.readouterr().out).group(1))
    assert other != volume
