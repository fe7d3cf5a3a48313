"""Tests of corepp.weights: safetensors + manifest round trips and the checks that guard loading."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from corepp import weights
from corepp.errors import CoreppError
from corepp.models import CoReEncoder, DeepSDFDecoder, decoder_sdf
from corepp.preprocess import PreprocessConfig
from corepp.weights import (
    assets_dir,
    default_paths,
    load_model,
    load_tensors,
    model_paths,
    read_manifest,
    save_model,
    save_tensors,
)


def _small_decoder(seed: int = 0) -> DeepSDFDecoder:
    torch.manual_seed(seed)
    return DeepSDFDecoder(16, hidden=64, n_layers=4)


def test_decoder_round_trip_half_precision(tmp_path: Path) -> None:
    dec = _small_decoder()
    cfg = PreprocessConfig(normalisation="belt")
    st = save_model(dec, tmp_path / "dec", manifest={"preprocess": cfg, "validation": {"cd_mm": np.float32(2.5)}})
    assert st == tmp_path / "dec.safetensors" and (tmp_path / "dec.json").is_file()
    loaded, manifest = load_model(tmp_path / "dec.json", expect_architecture="deepsdf-decoder", expect_latent_size=16)
    assert isinstance(loaded, DeepSDFDecoder) and not loaded.training
    assert manifest["dtype"] == "float16" and manifest["model_kwargs"]["n_layers"] == 4
    assert PreprocessConfig.from_dict(manifest["preprocess"]) == cfg
    assert manifest["validation"]["cd_mm"] == pytest.approx(2.5)
    for p in loaded.parameters():
        assert p.dtype == torch.float32
    pts = np.random.default_rng(0).uniform(-0.08, 0.08, (200, 3))
    z = torch.randn(16) * 0.1
    a, b = decoder_sdf(dec, z, pts), decoder_sdf(loaded, z, pts)
    np.testing.assert_allclose(a, b, atol=2e-4)  # float16 storage error only


def test_full_precision_is_exact_and_bytes_are_reproducible(tmp_path: Path) -> None:
    enc = CoReEncoder(8)
    save_model(enc, tmp_path / "a", manifest={"k": 1}, half=False)
    save_model(enc, tmp_path / "b", manifest={"k": 1}, half=False)
    assert (tmp_path / "a.safetensors").read_bytes() == (tmp_path / "b.safetensors").read_bytes()
    loaded, manifest = load_model(tmp_path / "a")
    assert isinstance(loaded, CoReEncoder) and manifest["architecture"] == "core-encoder"
    for k, v in enc.state_dict().items():
        assert torch.equal(v, loaded.state_dict()[k])


def test_wrong_architecture_or_latent_size_names_the_file(tmp_path: Path) -> None:
    save_model(_small_decoder(), tmp_path / "dec", manifest={})
    with pytest.raises(CoreppError, match="dec.json.*architecture"):
        load_model(tmp_path / "dec", expect_architecture="corepp-encoder")
    with pytest.raises(CoreppError, match="latent size is 16, expected 32"):
        load_model(tmp_path / "dec", expect_latent_size=32)


def test_tampered_tensor_file_fails_sha256(tmp_path: Path) -> None:
    save_model(_small_decoder(), tmp_path / "dec", manifest={})
    st = tmp_path / "dec.safetensors"
    data = bytearray(st.read_bytes())
    data[-1] ^= 0xFF
    st.write_bytes(bytes(data))
    with pytest.raises(CoreppError, match="sha256 mismatch") as info:
        load_model(tmp_path / "dec")
    assert info.value.path == st


def test_manifest_kwargs_that_do_not_fit_the_tensors(tmp_path: Path) -> None:
    save_model(_small_decoder(), tmp_path / "dec", manifest={})
    jp = tmp_path / "dec.json"
    m = json.loads(jp.read_text())
    m["model_kwargs"]["hidden"] = 128
    jp.write_text(json.dumps(m))
    with pytest.raises(CoreppError, match="do not fit deepsdf-decoder"):
        load_model(tmp_path / "dec")


def test_missing_and_corrupt_manifest(tmp_path: Path) -> None:
    with pytest.raises(CoreppError, match="manifest not found"):
        load_model(tmp_path / "nothing")
    (tmp_path / "bad.json").write_text("{not json")
    with pytest.raises(CoreppError, match="not valid JSON"):
        read_manifest(tmp_path / "bad")
    save_model(_small_decoder(), tmp_path / "dec", manifest={})
    (tmp_path / "dec.safetensors").unlink()
    with pytest.raises(CoreppError, match="weights not found"):
        load_model(tmp_path / "dec")


def test_extra_tensors_round_trip(tmp_path: Path) -> None:
    lat = np.random.default_rng(0).normal(size=(5, 16)).astype(np.float32)
    save_tensors(tmp_path / "latents", {"latents": lat, "index": np.arange(5)}, {"names": list("abcde")})
    tensors, manifest = load_tensors(tmp_path / "latents.safetensors")
    np.testing.assert_array_equal(tensors["latents"].numpy(), lat)
    assert tensors["index"].dtype == torch.int64
    assert manifest["names"] == list("abcde") and manifest["kind"] == "tensors"
    save_tensors(tmp_path / "snap", {"x": torch.ones(2)}, {"kind": "decoder-snapshot"})
    assert load_tensors(tmp_path / "snap")[1]["kind"] == "decoder-snapshot"


def test_assets_dir_and_default_paths(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("COREPP_ASSETS", raising=False)
    assert assets_dir() == Path(__file__).resolve().parents[1] / "corepp" / "assets"
    monkeypatch.setenv("COREPP_ASSETS", str(tmp_path))
    paths = default_paths()
    assert paths["decoder"] == tmp_path / "decoder"
    assert set(paths) == {"decoder", "encoder_corepp", "encoder_core"}
    assert model_paths(paths["decoder"]) == (tmp_path / "decoder.safetensors", tmp_path / "decoder.json")


def test_load_latents_pairs_ids_with_rows_and_refuses_a_mismatch(tmp_path):
    """Per-tuber latents come back keyed by id; a file whose ids and rows differ in number, or that lacks
    either, is an error naming the manifest, not a silently truncated pairing."""
    rows = torch.arange(3 * 4, dtype=torch.float32).reshape(3, 4)
    weights.save_tensors(tmp_path / "ok", {"latents": rows}, manifest={"tuber_ids": ["a", "b", "c"]})
    by_id, manifest = weights.load_latents(tmp_path / "ok")
    assert list(by_id) == ["a", "b", "c"] and manifest["tuber_ids"] == ["a", "b", "c"]
    np.testing.assert_array_equal(by_id["b"], rows[1].numpy())
    weights.save_tensors(tmp_path / "short", {"latents": rows}, manifest={"tuber_ids": ["a", "b"]})
    with pytest.raises(CoreppError, match="2 tuber_ids for 3 latents") as err:
        weights.load_latents(tmp_path / "short")
    assert "short.json" in str(err.value)
    weights.save_tensors(tmp_path / "noids", {"latents": rows}, manifest={})
    with pytest.raises(CoreppError, match="not a latents file"):
        weights.load_latents(tmp_path / "noids")
