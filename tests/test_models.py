"""Tests of corepp.models: architecture facts from the paper, metric scaling, deterministic inference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from corepp.errors import CoreppError
from corepp.models import (
    CoReEncoder,
    CoReppEncoder,
    DeepSDFDecoder,
    build_encoder,
    count_parameters,
    decoder_sdf,
    default_device,
    encode,
)


def test_corepp_encoder_has_paper_parameter_count() -> None:
    assert count_parameters(CoReppEncoder(32)) == 6_423_632
    assert count_parameters(CoReEncoder(32)) == 6_423_632  # same layers, other order


def test_decoder_parameter_count_and_skip_layout() -> None:
    dec = DeepSDFDecoder(32)
    n = count_parameters(dec)
    assert 1_830_000 < n < 1_850_000
    # the 4th hidden layer makes room for the re-injected input (latent + xyz)
    assert dec.layers[3].out_features == 512 - 35
    assert dec.layers[4].in_features == 512
    assert len(dec.layers) == 8 and dec.out.in_features == 512 and dec.out.out_features == 1
    assert hasattr(dec.layers[0], "parametrizations")  # weight norm


def test_encoders_differ_only_in_block_order_which_commutes() -> None:
    torch.manual_seed(0)
    a = build_encoder("corepp", 16)
    torch.manual_seed(0)
    b = build_encoder("core", 16)
    x = torch.randn(2, 4, 304, 304)
    with torch.no_grad():
        za, zb = a(x), b(x)
    assert za.shape == (2, 16) and zb.shape == (2, 16)
    # LeakyReLU is monotone increasing, so it commutes with max pooling (padding is -inf): with the same
    # weights both orders compute the same function; the block order is a structural difference only.
    torch.testing.assert_close(za, zb, rtol=1e-4, atol=1e-6)
    assert isinstance(a.features[0][1], torch.nn.LeakyReLU)
    assert isinstance(b.features[0][1], torch.nn.MaxPool2d)


@pytest.mark.parametrize("bad", [0, 7, 257, 32.0, "32"])
def test_latent_size_is_validated(bad: object) -> None:
    with pytest.raises(CoreppError, match="latent size"):
        DeepSDFDecoder(bad)  # type: ignore[arg-type]
    with pytest.raises(CoreppError, match="latent size"):
        CoReppEncoder(bad)  # type: ignore[arg-type]


def test_unknown_encoder_architecture() -> None:
    with pytest.raises(CoreppError, match="unknown encoder"):
        build_encoder("resnet", 32)  # type: ignore[arg-type]


def test_decoder_output_is_bounded_metres_and_scales_coordinates() -> None:
    torch.manual_seed(0)
    dec = DeepSDFDecoder(8, hidden=64, coord_scale_m=0.1).eval()
    z = torch.zeros(5, 8)
    xyz = torch.rand(5, 3) * 0.16 - 0.08
    with torch.no_grad():
        out = dec(z, xyz)
        # the network sees xyz / coord_scale: the same net with another scale, fed scaled points,
        # gives the same tanh value, rescaled
        dec2 = DeepSDFDecoder(8, hidden=64, coord_scale_m=0.2).eval()
        dec2.load_state_dict(dec.state_dict())
        out2 = dec2(z, xyz * 2)
    assert out.shape == (5,)
    assert torch.all(out.abs() <= 0.1)
    torch.testing.assert_close(out2, out * 2)


def test_decoder_rejects_bad_shapes() -> None:
    dec = DeepSDFDecoder(8, hidden=64)
    with pytest.raises(CoreppError):
        dec(torch.zeros(4, 9), torch.zeros(4, 3))
    with pytest.raises(CoreppError):
        dec(torch.zeros(4, 8), torch.zeros(5, 3))


def test_decoder_sdf_is_deterministic_chunked_and_restores_mode() -> None:
    torch.manual_seed(1)
    dec = DeepSDFDecoder(8, hidden=64, dropout=0.5)
    dec.train()
    z = torch.randn(8) * 0.1
    pts = np.random.default_rng(0).uniform(-0.08, 0.08, (1000, 3)).astype(np.float32)
    a = decoder_sdf(dec, z, pts, batch=128)
    b = decoder_sdf(dec, z.numpy(), pts, batch=1000)
    assert a.dtype == np.float32 and a.shape == (1000,)
    np.testing.assert_allclose(a, b, atol=1e-6)  # dropout off, chunking irrelevant
    assert dec.training  # mode restored
    assert dec.query_count == 2000
    # in train mode, dropout makes the raw forward pass noisy: the helper is what removes it
    with torch.no_grad():
        raw = dec(z.expand(1000, -1), torch.from_numpy(pts)).numpy()
    assert not np.allclose(raw, a)


def test_decoder_sdf_bfloat16_close_to_float32() -> None:
    torch.manual_seed(2)
    dec = DeepSDFDecoder(8, hidden=64)
    z = torch.randn(8) * 0.1
    pts = np.random.default_rng(1).uniform(-0.08, 0.08, (500, 3))
    a = decoder_sdf(dec, z, pts)
    b = decoder_sdf(dec, z, pts, dtype="bfloat16")
    assert b.dtype == np.float32
    diff = np.abs(a - b)
    assert diff.max() > 0  # really ran in bf16
    # bf16 rounds the inputs too (8 mantissa bits: xyz/0.1 m of ~0.8 is quantised to ~0.3 mm), so the
    # error is a fraction of a millimetre: below 1 mm anywhere and 0.3 mm within 5 mm of the surface.
    assert diff.max() < 1e-3
    assert diff[np.abs(a) < 0.005].max() < 3e-4
    with pytest.raises(CoreppError):
        decoder_sdf(dec, z, pts, dtype="float16")  # type: ignore[arg-type]
    with pytest.raises(CoreppError):
        decoder_sdf(dec, torch.zeros(9), pts)
    with pytest.raises(CoreppError):
        decoder_sdf(dec, z, pts[:, :2])


def test_encode_is_deterministic_eval_mode() -> None:
    torch.manual_seed(3)
    enc = CoReppEncoder(8)
    enc.train()
    x = np.random.default_rng(0).random((3, 4, 304, 304), dtype=np.float32)
    a = encode(enc, x, batch=2)
    b = encode(enc, x[1])
    assert a.shape == (3, 8) and a.dtype == np.float32
    np.testing.assert_allclose(a[1:2], b, rtol=1e-4, atol=1e-5)
    assert enc.training
    with pytest.raises(CoreppError):
        encode(enc, np.zeros((1, 3, 304, 304), np.float32))


def test_default_device() -> None:
    assert default_device().type == ("cuda" if torch.cuda.is_available() else "cpu")


# --- the inference path: folded weight norm, cached bf16 weights ---------------------------------------------


def _decoder_with_latent_columns(seed: int = 0) -> DeepSDFDecoder:
    torch.manual_seed(seed)
    dec = DeepSDFDecoder(latent_size=8, hidden=64, n_layers=4, dropout=0.2)
    with torch.no_grad():  # let the latent matter (geometric init zeroes its columns)
        dec.layers[0].parametrizations.weight.original1[:, :8].normal_(0, 0.3)
    return dec


def test_folded_sdf_is_the_eval_forward_and_counts_queries() -> None:
    dec = _decoder_with_latent_columns().eval()
    z = torch.randn(1, 8) * 0.3
    pts = torch.rand(300, 3) * 0.1 - 0.05
    with torch.no_grad():
        ref = dec(z.expand(300, -1), pts)
    dec.reset_query_count()
    fast = dec.sdf(z, pts)  # one latent broadcast to every point
    assert dec.query_count == 300
    torch.testing.assert_close(fast, ref, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(dec.sdf(z.expand(300, -1), pts), ref, atol=1e-6, rtol=1e-5)
    bf16 = dec.sdf(z, pts, dtype="bfloat16")
    assert bf16.dtype == torch.float32 and float((bf16 - ref).abs().max()) < 3e-3


def test_folded_weights_are_cached_and_follow_parameter_updates() -> None:
    dec = _decoder_with_latent_columns()
    first = dec.folded_weights(torch.float32)
    assert dec.folded_weights(torch.float32) is first  # no recomputation between calls
    assert dec.folded_weights(torch.bfloat16)[0][0].dtype == torch.bfloat16  # a separate bf16 copy
    z, pts = torch.randn(1, 8) * 0.3, torch.rand(50, 3) * 0.1 - 0.05
    before = dec.sdf(z, pts)
    opt = torch.optim.SGD(dec.parameters(), lr=0.1)  # an optimizer step changes the weights in place
    dec.train()
    dec(z.expand(50, -1), pts).sum().backward()
    opt.step()
    dec.eval()
    with torch.no_grad():
        expected = dec(z.expand(50, -1), pts)
    after = dec.sdf(z, pts)
    assert not torch.allclose(after, before)
    torch.testing.assert_close(after, expected, atol=1e-6, rtol=1e-5)
    other = _decoder_with_latent_columns(seed=3)
    dec.load_state_dict(other.state_dict())  # and so does loading other weights
    torch.testing.assert_close(dec.sdf(z, pts), other.eval().sdf(z, pts), atol=1e-6, rtol=1e-5)


def test_folded_sdf_differentiates_through_the_latent_only() -> None:
    """A frozen-decoder fit (complete-cloud) takes gradients of the latent through the folded weights."""
    dec = _decoder_with_latent_columns().eval()
    z = torch.zeros(1, 8, requires_grad=True)
    dec.sdf(z, torch.rand(20, 3) * 0.05).sum().backward()
    assert z.grad is not None and float(z.grad.abs().sum()) > 0
    assert all(p.grad is None for p in dec.parameters())


def test_sdf_checks_its_inputs() -> None:
    dec = _decoder_with_latent_columns()
    with pytest.raises(CoreppError):
        dec.sdf(torch.zeros(1, 9), torch.zeros(4, 3))
    with pytest.raises(CoreppError):
        dec.sdf(torch.zeros(2, 8), torch.zeros(4, 3))
    with pytest.raises(CoreppError):
        dec.sdf(torch.zeros(1, 8), torch.zeros(4, 3), dtype="float16")  # type: ignore[arg-type]


@pytest.mark.parametrize("arch", ["corepp", "core"])
def test_inference_block_order_gives_the_trained_networks_output(arch):
    """Inference runs each block as Conv → MaxPool → LeakyReLU (the activation on a quarter of the values);
    it must give exactly what the trained block order gives."""
    from corepp.models import CoReEncoder, CoReppEncoder

    torch.manual_seed(0)
    enc = (CoReppEncoder if arch == "corepp" else CoReEncoder)(32).eval()
    x = torch.rand(2, 4, 304, 304) - 0.3  # negative inputs too, so the activation's slope matters
    with torch.enable_grad():
        trained_order = enc(x).detach()
    with torch.inference_mode():
        fast = enc(x)
    assert torch.equal(fast, trained_order)
