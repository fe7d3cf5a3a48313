"""The one decode path: latent -> mesh -> volume, and that training validation and the Completer share it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from corepp import weights
from corepp.complete import Completer, CompleterConfig
from corepp.data import open_dataset
from corepp.decode import decode_latents, manifest_cube, manifest_meshing
from corepp.meshing import MeshingConfig, QueryCube
from corepp.metrics import mesh_volume_ml
from corepp.models import DeepSDFDecoder
from corepp.preprocess import PreprocessConfig
from corepp.train import encoder as enc
from corepp.train.config import encoder_preset

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def sphere_decoder():
    """An untrained decoder: its geometric init is a closed blob about the origin (roughly a 35 mm sphere)."""
    torch.manual_seed(0)
    return DeepSDFDecoder(latent_size=8, hidden=64, n_layers=4, dropout=0.0).eval()


def test_decode_gives_mesh_volume_queries_and_timings(sphere_decoder):
    z = np.zeros((2, 8), np.float32)
    meshing = MeshingConfig.for_learned_sdf("adaptive", clamp_m=0.01, coarse_resolution=8, target_resolution=32)
    out = decode_latents(sphere_decoder, z, cube=QueryCube(), meshing=meshing)
    assert len(out) == 2
    for d in out:
        assert d.ok and d.status == "ok" and d.mesh is not None
        assert d.volume_ml == pytest.approx(mesh_volume_ml(d.mesh))
        assert 20 < d.volume_ml < 500  # a blob of a few centimetres
        assert d.n_queries > 0
        assert set(d.timings_ms) == {"decoder", "meshing", "volume"} and d.decoder_ms > 0
    assert out[0].volume_ml == out[1].volume_ml  # deterministic: the same latent, the same volume


def test_star_together_agrees_with_one_by_one(sphere_decoder):
    z = np.random.default_rng(0).normal(0, 0.05, size=(3, 8)).astype(np.float32)
    meshing = MeshingConfig.for_learned_sdf("star", clamp_m=0.01)
    together = decode_latents(sphere_decoder, z, cube=QueryCube(), meshing=meshing)  # star + several: together
    alone = decode_latents(sphere_decoder, z, cube=QueryCube(), meshing=meshing, together=False)
    for a, b in zip(together, alone):
        assert a.ok and b.ok and a.n_queries == b.n_queries
        assert a.volume_ml == pytest.approx(b.volume_ml, rel=1e-5)


def test_a_shape_with_no_surface_fails_with_a_reason_and_no_number(sphere_decoder):
    empty = DeepSDFDecoder(latent_size=8, hidden=64, n_layers=4, dropout=0.0, init_radius_m=-0.01).eval()  # sdf > 0
    d, = decode_latents(empty, np.zeros(8, np.float32), cube=QueryCube(), meshing=MeshingConfig(mode="mcubes"))
    assert d.status == "failed" and not d.ok
    assert d.mesh is None and d.volume_ml is None and "inside" in d.reason


def test_manifest_sets_cube_and_clamp():
    manifest = {"query_cube": QueryCube(half_extent_m=0.09).to_dict(), "training": {"schedule": {"clamp_m": 0.02}}}
    assert manifest_cube(manifest).half_extent_m == 0.09
    assert manifest_cube({}) == QueryCube()
    assert weights.decoder_clamp_m(manifest) == 0.02 and weights.decoder_clamp_m({}) is None
    assert manifest_meshing(manifest, "adaptive").max_band_m == pytest.approx(0.01)
    assert manifest_meshing({}, "adaptive").max_band_m is None


def test_encoder_validation_and_the_completer_give_identical_volumes(tiny_assets, monkeypatch):
    """The encoder's validation decodes its latents exactly as the Completer decodes the same latent, and its
    RMSE is made of those volumes (a failed decode counts as 0 ml)."""
    a = tiny_assets.assets
    decoder, manifest = weights.load_model(a / "decoder", expect_architecture="deepsdf-decoder")
    encoder, enc_manifest = weights.load_model(a / "encoder_corepp")
    val_tubers = open_dataset(tiny_assets.root).tubers(split="val")
    val = enc.prepare_frames([f for t in val_tubers for f in t.frames],
                             PreprocessConfig.from_dict(enc_manifest["preprocess"]))
    assert val.frames
    volumes = {t.tuber_id: t.volume_ml for t in val_tubers}
    seen = []
    real = enc.decode_val_latents

    def spy(decoder_, manifest_, latents, config_):
        out = real(decoder_, manifest_, latents, config_)
        seen.append((latents, out))
        return out

    monkeypatch.setattr(enc, "decode_val_latents", spy)
    for mesher in ("star", "hull"):
        seen.clear()
        config = encoder_preset("smoke", val_meshing=mesher, bf16=False)
        metrics = enc._validate(encoder, decoder, manifest, val, volumes, {}, config=config)
        (latents, decoded), = seen
        completer = Completer(CompleterConfig(method="corepp", meshing=mesher, dtype="float32"),
                              decoder_path=a / "decoder", encoder_path=a / "encoder_corepp")
        errors = []
        for z, d, frame in zip(latents, decoded, val.frames):
            c = completer.decode(z)
            assert (c.status, c.volume_ml, c.n_queries) == (d.status, d.volume_ml, d.n_queries)
            errors.append(d.volume_ml - volumes[frame.tuber_id] if d.ok else volumes[frame.tuber_id])
        assert metrics["val_volume_rmse_ml"] == pytest.approx(float(np.sqrt(np.mean(np.square(errors)))), rel=1e-12)
        assert metrics["val_failures"] == sum(not d.ok for d in decoded)
