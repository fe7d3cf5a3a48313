"""Whether bfloat16 autocast is worth it on this machine, and the one autocast context every path uses.

bf16 autocast is several times faster for the decoder on CPUs that compute it natively (Intel AMX or
AVX512-BF16) and on bf16 GPUs, but on a CPU without those instructions PyTorch emulates it and it is SLOWER
than float32 — measured on a 2-core AVX-512 Xeon without bf16 (``corepp`` decoder, 2 threads): 64k
``decoder_sdf`` queries 3.5 s in float32 against 9.1 s in bf16, and a 16k-sample training step 4.7 s against
7.6 s. So nothing here assumes bf16 is fast:

- ``dtype="auto"`` (inference: :func:`corepp.models.decoder_sdf`, the completer, the CLIs, the viewer's
  interactive meshes) resolves to ``"bfloat16"`` only where :func:`native_bf16` says so, else ``"float32"``;
  an explicit ``"bfloat16"`` or ``"float32"`` is honoured as given (the bench measures both).
- Training and latent reconstruction configs carry ``bf16: bool`` meaning "bf16 where it is native";
  :func:`autocast` applies that rule, and the training manifests record the precision that actually ran.

``COREPP_BF16=1`` (or ``0``) overrides the detection, e.g. on CPUs whose flags we cannot read.
"""

from __future__ import annotations

import functools
import os
import sys
from contextlib import AbstractContextManager
from pathlib import Path
from typing import Literal

import torch

from corepp.errors import CoreppError

__all__ = ["Dtype", "native_bf16", "resolve_dtype", "autocast", "precision"]

Dtype = Literal["float32", "bfloat16", "auto"]
_DTYPES = ("float32", "bfloat16", "auto")
# CPU flags (Linux /proc/cpuinfo names) of the instructions that compute bf16 matrix products natively.
NATIVE_BF16_CPU_FLAGS = frozenset({"amx_bf16", "avx512_bf16"})
ENV_OVERRIDE = "COREPP_BF16"


def _cpu_flags() -> frozenset[str]:
    """The CPU's feature flags (Linux); empty where they cannot be read (other systems)."""
    if not sys.platform.startswith("linux"):
        return frozenset()
    try:
        text = Path("/proc/cpuinfo").read_text(errors="replace")
    except OSError:
        return frozenset()
    for line in text.splitlines():
        if line.startswith("flags"):
            return frozenset(line.split(":", 1)[1].split())
    return frozenset()


@functools.cache
def _detected(device_type: str) -> bool:
    if device_type == "cuda":
        return bool(torch.cuda.is_available() and torch.cuda.is_bf16_supported())
    if device_type == "cpu":
        return bool(NATIVE_BF16_CPU_FLAGS & _cpu_flags())
    return False


def native_bf16(device: torch.device | str = "cpu") -> bool:
    """True when ``device`` computes bf16 natively, so bf16 autocast is faster than float32 there.

    ``COREPP_BF16=1``/``0`` in the environment overrides the detection (read on every call).
    """
    env = os.environ.get(ENV_OVERRIDE, "").strip()
    if env in ("1", "0"):
        return env == "1"
    if env:
        raise CoreppError(f"{ENV_OVERRIDE} must be 1 or 0, got {env!r}")
    return _detected(torch.device(device).type)


def resolve_dtype(dtype: str, device: torch.device | str = "cpu") -> Literal["float32", "bfloat16"]:
    """``"auto"`` → ``"bfloat16"`` where :func:`native_bf16`, else ``"float32"``; explicit values pass through."""
    if dtype not in _DTYPES:
        raise CoreppError(f"dtype must be one of {', '.join(_DTYPES)}, got {dtype!r}")
    if dtype == "auto":
        return "bfloat16" if native_bf16(device) else "float32"
    return dtype  # type: ignore[return-value]


def autocast(device: torch.device | str, *, bf16: bool) -> AbstractContextManager:
    """bf16 autocast on ``device`` when ``bf16`` is asked for AND the device computes it natively."""
    device = torch.device(device)
    return torch.autocast(device.type, dtype=torch.bfloat16, enabled=precision(device, bf16=bf16) == "bfloat16")


def precision(device: torch.device | str, *, bf16: bool) -> Literal["float32", "bfloat16"]:
    """The precision :func:`autocast` runs with (what training manifests record)."""
    return "bfloat16" if bool(bf16) and native_bf16(device) else "float32"
