"""The one decode path: latent -> mesh -> volume, and that training validation and the Completer share it."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from corepp import weights
from corepp.complete import Completer, CompleterConfig
from corepp.data import open_dataset
from corepp.decode import Decoding, manifest_cube
from corepp.errors import CoreppError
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
    decoding = Decoding.build(sphere_decoder, cube=QueryCube(), clamp_m=0.01, meshing="adaptive", coarse_resolution=8,
                              target_resolution=32)
    assert decoding.meshing == "adaptive" and decoding.mesher.max_band_m == pytest.approx(0.005)
    out = decoding.decode(z)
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
    decoding = Decoding.build(sphere_decoder, cube=QueryCube(), clamp_m=0.01)  # star, the default
    together = decoding.decode(z)  # star + several: together
    alone = decoding.decode(z, together=False)
    for a, b in zip(together, alone):
        assert a.ok and b.ok and a.n_queries == b.n_queries
        assert a.volume_ml == pytest.approx(b.volume_ml, rel=1e-5)


def test_a_shape_with_no_surface_fails_with_a_reason_and_no_number(sphere_decoder):
    empty = DeepSDFDecoder(latent_size=8, hidden=64, n_layers=4, dropout=0.0, init_radius_m=-0.01).eval()  # sdf > 0
    d = Decoding(empty, QueryCube(), None, MeshingConfig(mode="mcubes")).decode_one(np.zeros(8, np.float32))
    assert d.status == "failed" and not d.ok
    assert d.mesh is None and d.volume_ml is None and "inside" in d.reason


def test_manifest_sets_cube_and_clamp():
    manifest = {"query_cube": QueryCube(half_extent_m=0.09).to_dict(), "training": {"schedule": {"clamp_m": 0.02}}}
    assert manifest_cube(manifest).half_extent_m == 0.09
    assert manifest_cube({}) == QueryCube()
    assert weights.decoder_clamp_m(manifest) == 0.02 and weights.decoder_clamp_m({}) is None
    decoding = Decoding.from_manifest(torch.nn.Module(), manifest, meshing="adaptive")  # type: ignore[arg-type]
    assert decoding.cube.half_extent_m == 0.09 and decoding.clamp_m == 0.02
    assert decoding.mesher.max_band_m == pytest.approx(0.01) and decoding.mesher.sdf_clamp_m == 0.02
    assert decoding.with_meshing("star").mesher == MeshingConfig.for_learned_sdf("star", clamp_m=0.02)
    assert decoding.with_meshing("hull").mesher == MeshingConfig(mode="hull")  # the grid meshers take no clamp
    no_clamp = Decoding.from_manifest(torch.nn.Module(), {}, meshing="adaptive")  # type: ignore[arg-type]
    assert no_clamp.mesher.max_band_m is None and no_clamp.cube == QueryCube()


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


def _fixed_decoder() -> DeepSDFDecoder:
    """An untrained decoder whose latent matters a little: blobs of 0.4-80 ml, seeded."""
    torch.manual_seed(0)
    dec = DeepSDFDecoder(latent_size=8, hidden=64, n_layers=4, dropout=0.0).eval()
    with torch.no_grad():
        dec.layers[0].parametrizations.weight.original1[:, :8].normal_(0, 0.05)
    return dec


# (status, volume_ml, queries) of the three latents below, recorded on main before the meshers became the
# corepp/meshing/ package and the decode path the Decoding object (corepp.decode_latents with
# MeshingConfig.for_learned_sdf(mode, clamp_m=0.01)); together and one by one gave the same within 1e-7 ml.
RECORDED = {
    "star": [("ok", 77.43585892035314, 586), ("ok", 0.38462843683212805, 8764), ("ok", 79.88579068839918, 557)],
    "mcubes": [("ok", 72.20506919602103, 8000), ("failed", None, 8000), ("ok", 74.72034696931897, 8000)],
    "hull": [("ok", 46.426359320992056, 8000), ("failed", None, 8000), ("ok", 48.02273775265105, 8000)],
    "adaptive": [("ok", 76.8215102284863, 23540), ("ok", 0.38462843683212805, 7893),
                 ("ok", 79.46365975465145, 23688)],
}


@pytest.mark.parametrize("mode", sorted(RECORDED))
def test_volumes_on_fixed_latents_are_those_recorded_before_the_refactoring(mode):
    """Every mesher gives the volumes and query counts it gave before (the second latent's shape misses the
    cube centre: star falls back to adaptive, the 20³ grid sees no inside point)."""
    z = np.random.default_rng(0).normal(0, 0.5, size=(3, 8)).astype(np.float32)
    decoding = Decoding.build(_fixed_decoder(), cube=QueryCube(), clamp_m=0.01, meshing=mode)
    for together in (False, True):
        got = [(d.status, d.volume_ml, d.n_queries) for d in decoding.decode(z, together=together)]
        for (status, volume, queries), (want_status, want_volume, want_queries) in zip(got, RECORDED[mode]):
            assert (status, queries) == (want_status, want_queries)
            assert volume == (None if want_volume is None else pytest.approx(want_volume, rel=1e-6))
    assert "fell back to adaptive" in decoding.decode(z[1:2])[0].reason or mode != "star"


def test_the_shipped_volume_heads_mesher_reads_as_the_decoders_star_mesher():
    """The shipped volume head was fitted to the mesher the Completer builds today; a manifest written before
    StarConfig, with the twelve star settings flat (``star_order``, ...), reads (by migration) as the same."""
    assets = weights.assets_dir()
    head = json.loads((assets / "volume_head.json").read_text())
    stored = head["targets"]["mesher"]
    mesher = MeshingConfig.from_dict(stored, path=assets / "volume_head.json")
    decoder_manifest = json.loads((assets / "decoder.json").read_text())
    assert mesher == Decoding.from_manifest(torch.nn.Module(), decoder_manifest).mesher  # type: ignore[arg-type]
    nested = mesher.to_dict()
    flat = {k: v for k, v in nested.items() if k != "star"} | {f"star_{k}": v for k, v in nested["star"].items()}
    assert len(flat) == len(nested) - 1 + 12
    assert MeshingConfig.from_dict(flat) == mesher and MeshingConfig.from_dict(nested) == mesher
    with pytest.raises(CoreppError, match="both 'star' and the older flat keys"):
        MeshingConfig.from_dict({**flat, "star": {}})
