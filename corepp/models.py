"""The networks of CoRe++: two image encoders (CoRe++ and CoRe) and the DeepSDF decoder.

Shapes and counts follow the paper (reference-facts §3): the CoRe++ encoder at latent size 32 has exactly
6,423,632 trainable parameters; the decoder about 1.84 M. Two deliberate departures from the reference code:

- The decoder works in metres on both ends (``xyz_m`` in, signed distance in metres out) but scales
  internally by ``coord_scale_m`` (0.1 m): tuber coordinates span only about ±0.08 m, which leaves the first
  layer's inputs tiny compared to the latent (unit-scale) and the tanh output saturating far from where it
  matters. Dividing by 0.1 brings xyz to ±0.8 and lets tanh cover ±0.1 m of signed distance.
- Inference is deterministic: :func:`decoder_sdf` and :func:`encode` run the model in ``eval()`` (dropout
  off) under ``torch.inference_mode`` (the reference left dropout active at test time).

The library never calls ``torch.set_num_threads``; that is the caller's choice.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import torch
from torch import nn
from torch.nn.utils.parametrizations import weight_norm

from corepp.accel import Dtype, resolve_dtype
from corepp.errors import CoreppError

__all__ = [
    "LATENT_SIZE_RANGE",
    "INPUT_SIZE_PX",
    "CoReppEncoder",
    "CoReEncoder",
    "DeepSDFDecoder",
    "build_encoder",
    "check_latent_size",
    "decoder_sdf",
    "encode",
    "default_device",
    "count_parameters",
]

LATENT_SIZE_RANGE = (8, 256)
"""Inclusive range of supported latent sizes."""

INPUT_SIZE_PX = 304
"""Side of the square encoder input (the 4x304x304 tensor of :mod:`corepp.preprocess`)."""

_ENCODER_CHANNELS = (4, 16, 32, 64, 128, 256, 512, 1024)


def check_latent_size(latent_size: int) -> int:
    """Validate a latent size (an int in :data:`LATENT_SIZE_RANGE`) and return it.

    Raises:
        CoreppError: If it is not an integer in 8..256.
    """
    lo, hi = LATENT_SIZE_RANGE
    if isinstance(latent_size, bool) or not isinstance(latent_size, (int, np.integer)):
        raise CoreppError(f"latent size must be an integer in {lo}..{hi}, got {latent_size!r}")
    if not lo <= int(latent_size) <= hi:
        raise CoreppError(f"latent size must be in {lo}..{hi}, got {latent_size}")
    return int(latent_size)


def count_parameters(module: nn.Module) -> int:
    """Number of trainable parameters (weight-norm magnitudes and directions both count)."""
    return sum(p.numel() for p in module.parameters() if p.requires_grad)


class _ConvEncoder(nn.Module):
    """Seven conv blocks 4→16→…→1024 (304→152→…→2 px), flatten (4096), Linear(4096, L).

    ``pool_first`` selects the block order: CoRe++ = Conv → LeakyReLU → MaxPool, CoRe = Conv → MaxPool →
    LeakyReLU.
    """

    architecture: str = ""

    def __init__(self, latent_size: int = 32, *, pool_first: bool) -> None:
        super().__init__()
        self.latent_size = check_latent_size(latent_size)
        blocks: list[nn.Module] = []
        for c_in, c_out in zip(_ENCODER_CHANNELS[:-1], _ENCODER_CHANNELS[1:]):
            conv = nn.Conv2d(c_in, c_out, kernel_size=3, stride=1, padding=1)
            act = nn.LeakyReLU(0.2)
            pool = nn.MaxPool2d(kernel_size=4, stride=2, padding=1)
            blocks.append(nn.Sequential(conv, pool, act) if pool_first else nn.Sequential(conv, act, pool))
        self.features = nn.Sequential(*blocks)
        self.head = nn.Linear(_ENCODER_CHANNELS[-1] * 2 * 2, self.latent_size)
        self._init_weights()

    def _init_weights(self) -> None:
        """He (Kaiming) initialisation for the LeakyReLU(0.2) convolutions, zero biases, a small head.

        Why: with PyTorch's default conv initialisation this seven-block network without normalisation
        loses the signal on the way down: on a realistic input the feature std falls 0.15 → 0.008 over the
        blocks and the head's output varies across images by 2.5e-5 (measured), so early training only
        learns a constant. He initialisation keeps the per-block feature std at 0.2–0.7 and the output
        depends on the image from the first step. The head is scaled so its output spread (about 0.1) is
        below the latents' (about 0.17 per dimension); the training code sets its bias to the mean target.
        """
        for module in self.features.modules():
            if isinstance(module, nn.Conv2d):
                nn.init.kaiming_normal_(module.weight, a=0.2, mode="fan_in", nonlinearity="leaky_relu")
                nn.init.zeros_(module.bias)
        with torch.no_grad():
            self.head.weight.mul_(0.25)
            self.head.bias.zero_()

    @property
    def model_kwargs(self) -> dict[str, int]:
        """The constructor arguments, as stored in the weights manifest."""
        return {"latent_size": self.latent_size}

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """Encode a batch of input tensors.

        Args:
            images: ``[B, 4, 304, 304]`` float (RGB/255 and normalised depth).

        Returns:
            ``[B, L]`` latent codes.
        """
        if images.ndim != 4 or tuple(images.shape[1:]) != (4, INPUT_SIZE_PX, INPUT_SIZE_PX):
            raise CoreppError(
                f"encoder input must be [B, 4, {INPUT_SIZE_PX}, {INPUT_SIZE_PX}], got {list(images.shape)}"
            )
        return self.head(torch.flatten(self.features(images), 1))


class CoReppEncoder(_ConvEncoder):
    """The CoRe++ encoder: blocks of Conv2d(3x3) → LeakyReLU(0.2) → MaxPool2d(4, stride 2, pad 1).

    Args:
        latent_size: Output size L (8..256); 32 gives the paper's 6,423,632 parameters.
    """

    architecture = "corepp-encoder"

    def __init__(self, latent_size: int = 32) -> None:
        super().__init__(latent_size, pool_first=False)


class CoReEncoder(_ConvEncoder):
    """The CoRe encoder (predecessor): same blocks, pooling before activation (Conv → MaxPool → LeakyReLU).

    Note: LeakyReLU is monotone increasing, so it commutes with max pooling (whose padding is −inf). With
    equal weights this encoder computes exactly the same function as :class:`CoReppEncoder` (and is a
    little cheaper: the activation runs on the pooled map). Differences between trained CoRe and CoRe++
    models therefore come from training (loss, preprocessing, data), not from this block order.

    Args:
        latent_size: Output size L (8..256).
    """

    architecture = "core-encoder"

    def __init__(self, latent_size: int = 32) -> None:
        super().__init__(latent_size, pool_first=True)


def build_encoder(arch: Literal["corepp", "core"], latent_size: int) -> nn.Module:
    """Build an untrained encoder of the given flavour.

    Args:
        arch: ``"corepp"`` (CoRe++) or ``"core"`` (CoRe).
        latent_size: Latent size L (8..256).
    """
    if arch == "corepp":
        return CoReppEncoder(latent_size)
    if arch == "core":
        return CoReEncoder(latent_size)
    raise CoreppError(f"unknown encoder architecture {arch!r}; expected 'corepp' or 'core'")


class DeepSDFDecoder(nn.Module):
    """DeepSDF auto-decoder: (latent, xyz) → signed distance, in metres.

    Layout (n_layers=8, hidden=512): eight weight-normalised Linear layers with ReLU and dropout; the input
    ``[z, xyz/coord_scale_m]`` is concatenated again before the 5th hidden layer, so the 4th outputs
    ``hidden − (L+3)``; a final plain Linear(hidden, 1) and tanh, multiplied by ``coord_scale_m``.

    The layers' outputs are the same as DeepSDF's ``Decoder`` with ``latent_in=[4]``, ``norm_layers=0..7``,
    ``dropout=0..7`` and the final tanh; the only addition is the metric scaling on both ends (see the
    module docstring for why).

    Attributes:
        query_count: Number of points the decoder has been queried on since construction or the last
            :meth:`reset_query_count` (training and inference alike); benches report it.

    Args:
        latent_size: L (8..256).
        hidden: Width of the hidden layers.
        n_layers: Number of hidden layers (>= 2); the skip enters before layer ``n_layers // 2 + 1``.
        dropout: Dropout probability of every hidden layer (active in ``train()`` only).
        coord_scale_m: Length that maps to 1.0 inside the network, metres.
        geometric_init: Initialise the weights so the untrained decoder already approximates the SDF of a
            sphere of ``init_radius_m`` (Atzmon & Lipman's geometric initialisation for ReLU MLPs; the latent
            columns start at zero so every latent begins as the same sphere). Training converges much faster
            from a valid SDF than from a constant, which matters on a CPU budget; the architecture is unchanged.
        init_radius_m: Radius of that initial sphere (a typical tuber's mean radius).
    """

    architecture = "deepsdf-decoder"

    def __init__(
        self,
        latent_size: int = 32,
        hidden: int = 512,
        n_layers: int = 8,
        dropout: float = 0.2,
        coord_scale_m: float = 0.1,
        geometric_init: bool = True,
        init_radius_m: float = 0.035,
    ) -> None:
        super().__init__()
        self.latent_size = check_latent_size(latent_size)
        if n_layers < 2:
            raise CoreppError(f"decoder needs at least 2 hidden layers, got {n_layers}")
        in_dim = self.latent_size + 3
        if hidden <= in_dim:
            raise CoreppError(f"decoder width {hidden} must exceed latent size + 3 = {in_dim}")
        if not 0.0 <= dropout < 1.0:
            raise CoreppError(f"dropout must be in [0, 1), got {dropout}")
        if not coord_scale_m > 0:
            raise CoreppError(f"coord_scale_m must be positive, got {coord_scale_m}")
        self.hidden = int(hidden)
        self.n_layers = int(n_layers)
        self.dropout_p = float(dropout)
        self.coord_scale_m = float(coord_scale_m)
        self.skip_layer = self.n_layers // 2  # index of the layer whose input gets the skip (4 for 8 layers)

        layers = []
        for i in range(self.n_layers):
            d_in = in_dim if i == 0 else self.hidden
            d_out = self.hidden - in_dim if i == self.skip_layer - 1 else self.hidden
            linear = nn.Linear(d_in, d_out)
            if geometric_init:
                _geometric_init_hidden(linear, latent_size=self.latent_size, takes_input=i in (0, self.skip_layer))
            layers.append(weight_norm(linear))  # weight norm starts at g = ||v||: the init is kept exactly
        self.layers = nn.ModuleList(layers)
        self.out = nn.Linear(self.hidden, 1)
        if geometric_init:
            # Output ~ |xyz| - r in network units: the untrained decoder is already a sphere's SDF.
            nn.init.normal_(self.out.weight, mean=float(np.sqrt(np.pi) / np.sqrt(self.hidden)), std=1e-5)
            nn.init.constant_(self.out.bias, -init_radius_m / self.coord_scale_m)
        self.relu = nn.ReLU()
        self.drop = nn.Dropout(self.dropout_p)
        self.query_count = 0

    @property
    def model_kwargs(self) -> dict[str, float | int]:
        """The constructor arguments, as stored in the weights manifest."""
        return {
            "latent_size": self.latent_size,
            "hidden": self.hidden,
            "n_layers": self.n_layers,
            "dropout": self.dropout_p,
            "coord_scale_m": self.coord_scale_m,
        }

    def reset_query_count(self) -> None:
        """Set :attr:`query_count` back to 0."""
        self.query_count = 0

    def forward(self, latents: torch.Tensor, xyz_m: torch.Tensor) -> torch.Tensor:
        """Signed distance of each point to the shape of its latent.

        Args:
            latents: ``[N, L]`` latent code per point (expand one code with ``z.expand(N, -1)``).
            xyz_m: ``[N, 3]`` query points in metres, in the shape's centred frame.

        Returns:
            ``[N]`` signed distance in metres (negative inside), bounded by ±``coord_scale_m``.
        """
        if latents.ndim != 2 or latents.shape[1] != self.latent_size:
            raise CoreppError(f"decoder latents must be [N, {self.latent_size}], got {list(latents.shape)}")
        if xyz_m.ndim != 2 or xyz_m.shape[1] != 3 or xyz_m.shape[0] != latents.shape[0]:
            raise CoreppError(
                f"decoder points must be [N, 3] with N = {latents.shape[0]}, got {list(xyz_m.shape)}"
            )
        self.query_count += int(xyz_m.shape[0])
        inp = torch.cat([latents, xyz_m / self.coord_scale_m], dim=1)
        x = inp
        for i, layer in enumerate(self.layers):
            if i == self.skip_layer:
                x = torch.cat([x, inp], dim=1)
            x = self.drop(self.relu(layer(x)))
        return torch.tanh(self.out(x)).squeeze(1) * self.coord_scale_m


def _geometric_init_hidden(linear: nn.Linear, *, latent_size: int, takes_input: bool) -> None:
    """Geometric initialisation of a hidden layer: N(0, sqrt(2/out)) weights, zero bias; where the layer reads
    the network input ``[z, xyz]`` (first layer and the skip), the latent columns start at zero."""
    out_dim = linear.weight.shape[0]
    nn.init.normal_(linear.weight, 0.0, float(np.sqrt(2.0) / np.sqrt(out_dim)))
    nn.init.zeros_(linear.bias)
    if takes_input:
        in_dim = linear.weight.shape[1]
        xyz_end = in_dim  # [z, xyz] sits at the end of the layer's input in both cases
        z_start = xyz_end - 3 - latent_size
        with torch.no_grad():
            linear.weight[:, z_start : xyz_end - 3] = 0.0


def default_device() -> torch.device:
    """``cuda`` when a GPU is available, else ``cpu``."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


def _module_device(module: nn.Module) -> torch.device:
    try:
        return next(module.parameters()).device
    except StopIteration:  # pragma: no cover - our modules always have parameters
        return torch.device("cpu")


def decoder_sdf(
    decoder: DeepSDFDecoder,
    latent: torch.Tensor | np.ndarray,
    points_m: np.ndarray,
    *,
    batch: int = 4096,
    dtype: Dtype = "float32",
) -> np.ndarray:
    """Deterministic signed distances of many points for one latent.

    Runs the decoder in ``eval()`` (dropout off) under ``torch.inference_mode`` in chunks of ``batch``
    points (a few thousand points per chunk are faster per point on CPU than huge chunks), then puts the
    decoder back into the mode it was in. Each queried point is counted in ``decoder.query_count``.

    Args:
        decoder: The decoder (any device).
        latent: ``[L]`` latent code.
        points_m: ``[N, 3]`` query points in metres.
        batch: Points per forward pass.
        dtype: ``"bfloat16"`` runs under ``torch.autocast`` with bfloat16 (about 4x faster on CPUs with
            AMX/AVX-512-bf16, but slower than float32 on CPUs without them; sdf error of order 1e-4 m);
            ``"float32"`` is exact; ``"auto"`` is bf16 only where the device computes it natively
            (:func:`corepp.accel.resolve_dtype`).

    Returns:
        ``[N]`` float32 signed distance in metres (negative inside).
    """
    if batch < 1:
        raise CoreppError(f"batch must be positive, got {batch}")
    pts = np.asarray(points_m)
    if pts.ndim != 2 or pts.shape[1] != 3:
        raise CoreppError(f"points must be an [N, 3] array, got shape {pts.shape}")
    device = _module_device(decoder)
    dtype = resolve_dtype(dtype, device)  # raises for an unknown dtype
    z = torch.as_tensor(np.asarray(latent) if isinstance(latent, np.ndarray) else latent)
    z = z.detach().to(device=device, dtype=torch.float32).reshape(-1)
    if z.shape[0] != decoder.latent_size:
        raise CoreppError(f"latent has size {z.shape[0]}, decoder expects {decoder.latent_size}")
    out = np.empty(pts.shape[0], dtype=np.float32)
    was_training = decoder.training
    decoder.eval()
    try:
        with torch.inference_mode(), torch.autocast(
            device_type=device.type, dtype=torch.bfloat16, enabled=dtype == "bfloat16"
        ):
            for start in range(0, pts.shape[0], batch):
                chunk = torch.from_numpy(np.ascontiguousarray(pts[start : start + batch], dtype=np.float32))
                chunk = chunk.to(device)
                sdf = decoder(z.expand(chunk.shape[0], -1), chunk)
                out[start : start + chunk.shape[0]] = sdf.float().cpu().numpy()
    finally:
        decoder.train(was_training)
    return out


def encode(encoder: nn.Module, tensors: np.ndarray, *, batch: int = 16) -> np.ndarray:
    """Deterministic latent codes for a batch of preprocessed frames.

    Runs the encoder in ``eval()`` under ``torch.inference_mode``, ``batch`` images at a time, and restores
    its previous mode.

    Args:
        encoder: A :class:`CoReppEncoder` or :class:`CoReEncoder` (any device).
        tensors: ``[B, 4, 304, 304]`` float array (or a single ``[4, 304, 304]``).
        batch: Images per forward pass.

    Returns:
        ``[B, L]`` float32 latents.
    """
    arr = np.asarray(tensors, dtype=np.float32)
    if arr.ndim == 3:
        arr = arr[None]
    if arr.ndim != 4 or arr.shape[1:] != (4, INPUT_SIZE_PX, INPUT_SIZE_PX):
        raise CoreppError(f"encoder input must be [B, 4, {INPUT_SIZE_PX}, {INPUT_SIZE_PX}], got {arr.shape}")
    device = _module_device(encoder)
    outs: list[np.ndarray] = []
    was_training = encoder.training
    encoder.eval()
    try:
        with torch.inference_mode():
            for start in range(0, arr.shape[0], batch):
                x = torch.from_numpy(np.ascontiguousarray(arr[start : start + batch])).to(device)
                outs.append(encoder(x).float().cpu().numpy())
    finally:
        encoder.train(was_training)
    latent_size = getattr(encoder, "latent_size", 0)
    return np.concatenate(outs, axis=0) if outs else np.zeros((0, latent_size), np.float32)
