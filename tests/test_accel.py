"""bf16 only where it is native: emulated bf16 is slower than float32, so "auto" and the training configs
must fall back to float32 on CPUs without AMX/AVX512-BF16 (and say so in the manifests)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from corepp import accel
from corepp.errors import CoreppError
from corepp.models import DeepSDFDecoder, decoder_sdf
from corepp.train.decoder import decoder_loss


@pytest.fixture
def cpu_flags(monkeypatch):
    """Pretend the CPU has the given flags (and no env override)."""
    monkeypatch.delenv(accel.ENV_OVERRIDE, raising=False)

    def set_flags(*flags: str) -> None:
        monkeypatch.setattr(accel, "_cpu_flags", lambda: frozenset(flags))
        accel._detected.cache_clear()

    yield set_flags
    accel._detected.cache_clear()


def test_native_bf16_follows_the_cpu_flags(cpu_flags):
    cpu_flags("avx2", "avx512f", "fma")  # the AVX-512 Xeon we measured emulated bf16 on
    assert not accel.native_bf16("cpu")
    assert accel.resolve_dtype("auto", "cpu") == "float32"
    cpu_flags("avx512f", "amx_tile", "amx_bf16")
    assert accel.native_bf16("cpu")
    assert accel.resolve_dtype("auto", "cpu") == "bfloat16"
    cpu_flags("avx512_bf16")
    assert accel.native_bf16(torch.device("cpu"))


def test_environment_overrides_detection(cpu_flags, monkeypatch):
    cpu_flags()
    monkeypatch.setenv(accel.ENV_OVERRIDE, "1")
    assert accel.resolve_dtype("auto") == "bfloat16"
    monkeypatch.setenv(accel.ENV_OVERRIDE, "0")
    cpu_flags("amx_bf16")
    monkeypatch.setenv(accel.ENV_OVERRIDE, "0")
    assert accel.resolve_dtype("auto") == "float32"
    monkeypatch.setenv(accel.ENV_OVERRIDE, "yes")
    with pytest.raises(CoreppError, match="COREPP_BF16"):
        accel.native_bf16()


def test_explicit_dtypes_pass_through_and_unknown_ones_are_refused(cpu_flags):
    cpu_flags()
    assert accel.resolve_dtype("bfloat16") == "bfloat16"  # asked for explicitly (the bench measures it)
    assert accel.resolve_dtype("float32") == "float32"
    with pytest.raises(CoreppError, match="dtype must be one of"):
        accel.resolve_dtype("float16")
    dec = DeepSDFDecoder(latent_size=8)
    with pytest.raises(CoreppError, match="dtype must be one of"):
        decoder_sdf(dec, torch.zeros(8), np.zeros((4, 3)), dtype="half")  # type: ignore[arg-type]


def test_auto_decodes_exactly_like_float32_without_native_bf16(cpu_flags):
    torch.manual_seed(0)
    dec = DeepSDFDecoder(latent_size=8)
    z = torch.randn(8) * 0.1
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (500, 3))
    f32 = decoder_sdf(dec, z, pts, dtype="float32")
    b16 = decoder_sdf(dec, z, pts, dtype="bfloat16")
    assert np.abs(f32 - b16).max() > 0  # the two precisions really differ on these points
    cpu_flags("avx512f")
    np.testing.assert_array_equal(decoder_sdf(dec, z, pts, dtype="auto"), f32)
    cpu_flags("amx_bf16")
    np.testing.assert_array_equal(decoder_sdf(dec, z, pts, dtype="auto"), b16)


def test_training_loss_uses_bf16_only_where_native(cpu_flags):
    torch.manual_seed(0)
    dec = DeepSDFDecoder(latent_size=8, dropout=0.0)  # no dropout noise between the compared passes
    batch = torch.cat([torch.rand(256, 3) * 0.1 - 0.05, torch.rand(256, 1) * 0.02 - 0.01], dim=1)
    z = torch.randn(256, 8) * 0.1
    ref = decoder_loss(dec, z, batch, clamp_m=0.01, bf16=False)
    cpu_flags("avx2")
    assert decoder_loss(dec, z, batch, clamp_m=0.01, bf16=True).item() == ref.item()
    assert accel.precision("cpu", bf16=True) == "float32"
    cpu_flags("amx_bf16")
    assert decoder_loss(dec, z, batch, clamp_m=0.01, bf16=True).item() != ref.item()
    assert accel.precision("cpu", bf16=True) == "bfloat16"
    assert accel.precision("cpu", bf16=False) == "float32"


def test_completer_resolves_auto_once(cpu_flags):
    from corepp.complete import Completer, CompleterConfig

    cpu_flags("avx2")
    assert Completer(CompleterConfig(method="corepp", dtype="auto", device="cpu")).dtype == "float32"
    cpu_flags("amx_bf16")
    assert Completer(CompleterConfig(method="corepp", dtype="auto", device="cpu")).dtype == "bfloat16"
    assert Completer(CompleterConfig(method="corepp", dtype="float32", device="cpu")).dtype == "float32"
