"""The networks of CoRe++: two image encoders (CoRe++ and CoRe) and the DeepSDF decoder.

Shapes and counts follow the paper's encoder table (section 2.2.1, "Encoder and decoder architecture"): the
CoRe++ encoder at latent size 32 has exactly
6,423,632 trainable parameters; the decoder about 1.84 M. Two deliberate departures from the reference code:

- The decoder works in metres on both ends (``xyz_m`` in, signed distance in metres out) but scales
  internally by ``coord_scale_m`` (0.1 m): tuber coordinates span only about ±0.08 m, which leaves the first
  layer's inputs tiny compared to the latent (unit-scale) and the tanh output saturating far from where it
  matters. Dividing by 0.1 brings xyz to ±0.8 and lets tanh cover ±0.1 m of signed distance.
- Inference is deterministic: :func:`decoder_sdf` and :func:`encode` run the model in ``eval()`` (dropout
  off) under ``torch.inference_mode`` (the reference left dropout active at test time).
- Inference does not pay for training machinery: :meth:`DeepSDFDecoder.sdf` runs on weights with the weight
  norm folded in (``g * v / ||v||`` computed once, not per call) and, for bf16, on a bf16 copy of them kept
  beside the fp32 one (autocast re-casts all 1.84 M weights on every call). Both copies are rebuilt only when
  a parameter changes (its in-place version counter or storage). Why it matters: the ``star`` mesher makes
  6-8 small calls of ~30-110 points per tuber, where that per-call overhead was 2-7 ms each (more than the
  ~0.4 GFLOP of the queries themselves).

The library never calls ``torch.set_num_threads``; that is the caller's choice.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Literal, cast

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn
from torch.nn.utils.parametrizations import weight_norm

from corepp.accel import Dtype, resolve_dtype
from corepp.arrays import Float32Array, FloatArray, IntArray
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
    "decoder_batch_sdf",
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
                if module.bias is not None:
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
        if torch.is_grad_enabled():
            return self.head(torch.flatten(self.features(images), 1))
        # Inference: every block as Conv → MaxPool → LeakyReLU (in place). LeakyReLU is monotonic, so
        # it commutes with the max of a pool bit for bit; applied after the stride-2 pool it touches a
        # quarter of the values (CoRe++'s activation was 20 % of its encoder time in float32).
        x = images
        for block in self.features:
            conv, second, third = tuple(cast(nn.Sequential, block))
            pool, act = (second, third) if isinstance(second, nn.MaxPool2d) else (third, second)
            x = torch.nn.functional.leaky_relu(pool(conv(x)), cast(nn.LeakyReLU, act).negative_slope, inplace=True)
        return self.head(torch.flatten(x, 1))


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


def build_encoder(arch: Literal["corepp", "core"], latent_size: int) -> _ConvEncoder:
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
        # Folded inference weights per (dtype, device): (key of the parameters they came from, [(W, b), ...]).
        self._folded: dict[tuple[torch.dtype, torch.device], tuple[tuple, list[tuple[torch.Tensor, torch.Tensor]]]] = {}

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

    def _parameter_key(self) -> tuple:
        return tuple((p.data_ptr(), p._version) for p in self.parameters())

    def folded_weights(self, dtype: torch.dtype = torch.float32) -> list[tuple[torch.Tensor, torch.Tensor]]:
        """``[(W, b)]`` of every layer (hidden ones, then the output) with the weight norm folded in, in ``dtype``.

        Cached per dtype and device; rebuilt when any parameter is modified in place (optimizer step,
        ``load_state_dict``) or replaced (``.to()``). The tensors carry no autograd history and are not
        inference tensors, so they also serve a fit that differentiates through the frozen decoder.
        """
        key = self._parameter_key()
        device = self.out.weight.device
        hit = self._folded.get((dtype, device))
        if hit is not None and hit[0] == key:
            return hit[1]
        with torch.inference_mode(False), torch.no_grad():
            pairs = [(layer.weight.detach().to(dtype).contiguous(), layer.bias.detach().to(dtype).contiguous())
                     for layer in (*self.layers, self.out)]
        self._folded[(dtype, device)] = (key, pairs)
        return pairs

    def sdf(self, latents: torch.Tensor, xyz_m: torch.Tensor, *, dtype: Literal["float32", "bfloat16"] = "float32"
            ) -> torch.Tensor:
        """:meth:`forward` for inference and frozen-decoder fits: same function (dropout off), folded weights.

        ``dtype="bfloat16"`` runs every layer's GEMM on bf16 weights and activations (what autocast does,
        without re-casting the weights each call; use it only where bf16 is native, :mod:`corepp.accel`); the
        output is float32. Cost: 2 x (35·512 + 6·512² + 512·477 + 512) ≈ 3.67 MFLOP per
        point, so a call's time is points x 3.7 MFLOP / the GEMM peak plus a fixed ≈0.1 ms of launch overhead
        (measured; it was 2-7 ms per call with the weight norm recomputed and the weights re-cast).

        Args:
            latents: ``[N, L]`` (or ``[1, L]``, broadcast to every point).
            xyz_m: ``[N, 3]`` query points in metres.
            dtype: ``"float32"`` or ``"bfloat16"``.

        Returns:
            ``[N]`` float32 signed distance in metres.
        """
        if dtype not in ("float32", "bfloat16"):
            raise CoreppError(f"decoder sdf dtype must be 'float32' or 'bfloat16', got {dtype!r}")
        if latents.ndim != 2 or latents.shape[1] != self.latent_size:
            raise CoreppError(f"decoder latents must be [N, {self.latent_size}], got {list(latents.shape)}")
        if xyz_m.ndim != 2 or xyz_m.shape[1] != 3 or latents.shape[0] not in (1, xyz_m.shape[0]):
            raise CoreppError(f"decoder points must be [N, 3] with N = {latents.shape[0]}, got {list(xyz_m.shape)}")
        torch_dtype = torch.bfloat16 if dtype == "bfloat16" else torch.float32
        pairs = self.folded_weights(torch_dtype)
        self.query_count += int(xyz_m.shape[0])
        inp = torch.cat([latents.to(torch_dtype).expand(xyz_m.shape[0], -1),
                         (xyz_m / self.coord_scale_m).to(torch_dtype)], dim=1)
        x = inp
        for i, (w, b) in enumerate(pairs[:-1]):
            if i == self.skip_layer:
                x = torch.cat([x, inp], dim=1)
            x = torch.relu(F.linear(x, w, b))
        w, b = pairs[-1]
        return torch.tanh(F.linear(x, w, b).float()).squeeze(1) * self.coord_scale_m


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
    latent: torch.Tensor | FloatArray,
    points_m: FloatArray,
    *,
    batch: int = 4096,
    dtype: Dtype = "float32",
) -> Float32Array:
    """Deterministic signed distances of many points for one latent.

    Runs :meth:`DeepSDFDecoder.sdf` (dropout off, weight norm folded, bf16 weights kept where asked) under
    ``torch.inference_mode`` in chunks of ``batch`` points (a few thousand points per chunk are faster per
    point on CPU than huge chunks). Each queried point is counted in ``decoder.query_count``.

    Args:
        decoder: The decoder (any device).
        latent: ``[L]`` latent code.
        points_m: ``[N, 3]`` query points in metres.
        batch: Points per forward pass.
        dtype: ``"bfloat16"`` runs the GEMMs in bfloat16 (about 4x faster on CPUs with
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
    with torch.inference_mode():
        zz = z[None]
        for start in range(0, pts.shape[0], batch):
            chunk = torch.from_numpy(np.ascontiguousarray(pts[start : start + batch], dtype=np.float32))
            chunk = chunk.to(device)
            out[start : start + chunk.shape[0]] = decoder.sdf(zz, chunk, dtype=dtype).cpu().numpy()
    return out


def decoder_batch_sdf(
    decoder: DeepSDFDecoder,
    latents: FloatArray | torch.Tensor,
    *,
    dtype: Dtype = "float32",
    batch: int = 8192,
    timer: dict[str, float] | None = None,
) -> Callable[[FloatArray, IntArray], Float32Array]:
    """The decoder as a many-shape SDF for :func:`corepp.meshing.mesh_sdf_batch`: ``(points, shape_index)`` ->
    signed distances, each point decoded with its own shape's latent, one forward pass per ``batch`` points
    (``(N, 3)`` points in metres and ``(N,)`` shape indices into ``latents`` -> ``(N,)`` float32 metres).

    Why: the ``star`` mesher of a batch of frames then runs one GEMM per layer and solver step for the rays of
    all frames (thousands of rows, near the GEMM peak) instead of one small call per frame. Each query costs
    ≈3.7 MFLOP like in :func:`decoder_sdf`. ``timer["decoder"]`` accumulates the wall time (ms) when given.

    Args:
        decoder: The decoder (any device).
        latents: ``[K, L]`` latents of the shapes.
        dtype: As in :func:`decoder_sdf`.
        batch: Points per forward pass.
        timer: Optional dict to add the decoder's time to.
    """
    if batch < 1:
        raise CoreppError(f"batch must be positive, got {batch}")
    device = _module_device(decoder)
    resolved = resolve_dtype(dtype, device)
    z_all = torch.as_tensor(np.asarray(latents, dtype=np.float32), device=device)
    if z_all.ndim != 2 or z_all.shape[1] != decoder.latent_size:
        raise CoreppError(f"latents must be [K, {decoder.latent_size}], got {list(z_all.shape)}")

    def fn(points_m: FloatArray, shape_index: IntArray) -> Float32Array:
        t = time.perf_counter()
        out = np.empty(len(points_m), dtype=np.float32)
        idx = torch.as_tensor(np.asarray(shape_index, dtype=np.int64), device=device)
        pts = torch.from_numpy(np.ascontiguousarray(points_m, dtype=np.float32)).to(device)
        with torch.inference_mode():
            for s in range(0, len(pts), batch):
                out[s : s + batch] = (
                    decoder.sdf(z_all[idx[s : s + batch]], pts[s : s + batch], dtype=resolved).cpu().numpy()
                )
        if timer is not None:
            timer["decoder"] = timer.get("decoder", 0.0) + (time.perf_counter() - t) * 1000
        return out

    return fn


def encode(encoder: nn.Module, tensors: FloatArray, *, batch: int = 16) -> Float32Array:
    """Deterministic latent codes for a batch of preprocessed frames.

    Runs the encoder in ``eval()`` under ``torch.inference_mode``, ``batch`` images at a time, and restores
    its previous mode. An encoder converted with ``.to(memory_format=torch.channels_last)`` (what the
    :class:`~corepp.complete.Completer` does) gets channels-last input: oneDNN's NHWC convolutions ran the
    ≈1.2 GFLOP-per-frame CoRe++ encoder 1.65x faster in float32 and 3x faster in bf16 than NCHW on this
    2-core AMX Xeon (``corepp bench --encoder-options``).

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
    first_conv = next((m for m in encoder.modules() if isinstance(m, nn.Conv2d)), None)
    channels_last = first_conv is not None and first_conv.weight.is_contiguous(memory_format=torch.channels_last) \
        and not first_conv.weight.is_contiguous()
    outs: list[Float32Array] = []
    was_training = encoder.training
    encoder.eval()
    try:
        with torch.inference_mode():
            for start in range(0, arr.shape[0], batch):
                x = torch.from_numpy(np.ascontiguousarray(arr[start : start + batch])).to(device)
                if channels_last:
                    x = x.contiguous(memory_format=torch.channels_last)
                outs.append(encoder(x).float().cpu().numpy())
    finally:
        encoder.train(was_training)
    latent_size = getattr(encoder, "latent_size", 0)
    return np.concatenate(outs, axis=0) if outs else np.zeros((0, latent_size), np.float32)
