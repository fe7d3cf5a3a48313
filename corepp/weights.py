"""Model weights on disk: safetensors plus a small JSON manifest beside them.

A model ``<name>`` is two files: ``<name>.safetensors`` (the tensors, float16 by default to keep the bundled
assets small; loaded back as float32) and ``<name>.json`` (the manifest). The manifest says what the tensors
are (``architecture``, ``latent_size``, ``model_kwargs``), how they were made (whatever the trainer passes:
preprocessing config, training data and schedule, validation metrics) and how to check them (``dtype`` on
disk, ``sha256`` of the tensor file, ``tensors`` = name → shape). Loading builds the right class from the
manifest and refuses anything that does not match: a different architecture or latent size than asked for,
a changed tensor file (sha256), missing/unexpected tensors or wrong shapes. Never pickle, never
``torch.load``.

Example::

    save_model(decoder, "runs/decoder", manifest={"training": {...}, "validation": {...}})
    decoder, manifest = load_model("runs/decoder", expect_architecture="deepsdf-decoder")
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, overload

import numpy as np
import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

from corepp import models
from corepp.errors import CoreppError

if TYPE_CHECKING:  # for the return types of load_model only; corepp.models is imported when a model is built
    from corepp.models import CoReEncoder, CoReppEncoder, DeepSDFDecoder

__all__ = [
    "ARCHITECTURES",
    "MANIFEST_VERSION",
    "assets_dir",
    "default_paths",
    "model_paths",
    "save_model",
    "load_latents",
    "load_model",
    "save_tensors",
    "load_tensors",
    "read_manifest",
    "decoder_clamp_m",
]

MANIFEST_VERSION = 1
ARCHITECTURES = ("deepsdf-decoder", "corepp-encoder", "core-encoder")
_TENSORS_KIND = "tensors"


def assets_dir() -> Path:
    """Folder of the bundled model weights: ``$COREPP_ASSETS`` if set, else ``corepp/assets/`` in the package.

    The weights are package data (not a folder beside the repository), so a ``pip install .`` or a wheel
    carries them and ``corepp complete`` works from any directory.
    """
    env = os.environ.get("COREPP_ASSETS")
    if env:
        return Path(env).expanduser()
    return Path(str(resources.files("corepp").joinpath("assets")))


def default_paths() -> dict[str, Path]:
    """The shipped models (without suffix): ``decoder``, ``encoder_corepp`` and ``encoder_core``."""
    root = assets_dir()
    return {
        "decoder": root / "decoder",
        "encoder_corepp": root / "encoder_corepp",
        "encoder_core": root / "encoder_core",
    }


def model_paths(path: str | Path) -> tuple[Path, Path]:
    """``(<name>.safetensors, <name>.json)`` for ``<name>``, ``<name>.safetensors`` or ``<name>.json``."""
    p = Path(path)
    if p.suffix in (".safetensors", ".json"):
        p = p.with_suffix("")
    return p.with_name(p.name + ".safetensors"), p.with_name(p.name + ".json")


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with path.open("rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def _jsonable(value: Any) -> Any:
    """Make numpy scalars/arrays, paths, tuples and dataclass-like dicts JSON-serialisable."""
    if isinstance(value, Mapping):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "to_dict"):
        return _jsonable(value.to_dict())
    return value


def _write(
    tensors: dict[str, torch.Tensor], path: str | Path, manifest: Mapping[str, Any], *, half: bool
) -> Path:
    st_path, json_path = model_paths(path)
    st_path.parent.mkdir(parents=True, exist_ok=True)
    out: dict[str, torch.Tensor] = {}
    for name, t in tensors.items():
        t = t.detach().cpu()
        if half and t.is_floating_point():
            t = t.to(torch.float16)
        out[name] = t.contiguous()
    tmp = st_path.with_name(st_path.name + ".tmp")
    save_file(out, str(tmp))
    os.replace(tmp, st_path)
    full = dict(_jsonable(dict(manifest)))
    full.update(
        {
            "manifest_version": MANIFEST_VERSION,
            "dtype": "float16" if half else "float32",
            "file": st_path.name,
            "sha256": _sha256(st_path),
            "tensors": {k: list(v.shape) for k, v in out.items()},
        }
    )
    tmp_json = json_path.with_name(json_path.name + ".tmp")
    tmp_json.write_text(json.dumps(full, indent=2, sort_keys=True) + "\n")
    os.replace(tmp_json, json_path)
    return st_path


def save_model(module: nn.Module, path: str | Path, *, manifest: Mapping[str, Any], half: bool = True) -> Path:
    """Write a model's weights and manifest.

    ``architecture``, ``latent_size`` and ``model_kwargs`` are taken from the module (they override keys of
    the same name in ``manifest``); everything else in ``manifest`` (preprocessing config, training data and
    schedule, validation metrics, ...) is stored as given (numpy values and dataclasses with ``to_dict`` are
    converted).

    Args:
        module: A :class:`~corepp.models.DeepSDFDecoder`, :class:`~corepp.models.CoReppEncoder` or
            :class:`~corepp.models.CoReEncoder`.
        path: ``<name>`` (a suffix ``.safetensors``/``.json`` is ignored).
        manifest: Provenance to store.
        half: Store floating tensors as float16 (they load back as float32).

    Returns:
        The path of the ``.safetensors`` file.
    """
    arch = getattr(module, "architecture", None)
    if arch not in ARCHITECTURES:
        raise CoreppError(f"cannot save a {type(module).__name__}: not one of {', '.join(ARCHITECTURES)}", path=path)
    meta = dict(manifest)
    meta.update(
        {
            "architecture": arch,
            "latent_size": int(module.latent_size),  # type: ignore[arg-type]
            "model_kwargs": dict(module.model_kwargs),  # type: ignore[arg-type]
        }
    )
    return _write(dict(module.state_dict()), path, meta, half=half)


def read_manifest(path: str | Path) -> dict[str, Any]:
    """Read and minimally check ``<name>.json``.

    Raises:
        CoreppError: If it is missing, not JSON, or lacks ``sha256``/``tensors``.
    """
    _, json_path = model_paths(path)
    if not json_path.is_file():
        raise CoreppError("model manifest not found", path=json_path)
    try:
        manifest = json.loads(json_path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise CoreppError(f"model manifest is not valid JSON ({err})", path=json_path) from err
    if not isinstance(manifest, dict) or "sha256" not in manifest or "tensors" not in manifest:
        raise CoreppError("model manifest lacks 'sha256'/'tensors'", path=json_path)
    return manifest


def _read_checked(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    st_path, json_path = model_paths(path)
    manifest = read_manifest(path)
    if not st_path.is_file():
        raise CoreppError("model weights not found", path=st_path)
    digest = _sha256(st_path)
    if digest != manifest["sha256"]:
        raise CoreppError(
            f"sha256 mismatch: file has {digest[:12]}…, manifest {json_path.name} says "
            f"{str(manifest['sha256'])[:12]}… (weights changed or files from different runs)",
            path=st_path,
        )
    try:
        tensors = load_file(str(st_path))
    except (SafetensorError, OSError, ValueError) as err:
        raise CoreppError(f"cannot read safetensors file ({err})", path=st_path) from err
    expected = {k: list(v) for k, v in manifest["tensors"].items()}
    got = {k: list(v.shape) for k, v in tensors.items()}
    if expected != got:
        raise CoreppError(f"tensors do not match the manifest: {_shape_diff(expected, got)}", path=st_path)
    # A sha256 only proves the file is the one the manifest describes; weights saved from a diverged run
    # carry NaNs that would otherwise surface only after a full fit, as "sdf_fn returned NaN".
    bad = {k: int((~torch.isfinite(v)).sum()) for k, v in tensors.items() if v.is_floating_point()}
    bad = {k: n for k, n in bad.items() if n}
    if bad:
        listed = ", ".join(f"{k} ({n} of {tensors[k].numel()})" for k, n in sorted(bad.items())[:3])
        raise CoreppError(f"weights hold NaN or infinite values: {listed}", path=st_path)
    tensors = {k: v.float() if v.is_floating_point() else v for k, v in tensors.items()}
    return tensors, manifest


def decoder_clamp_m(manifest: Mapping[str, Any]) -> float | None:
    """The loss clamp (metres) a decoder was trained with, from its manifest; None when not recorded.

    A decoder trained with its loss clamped at ``±clamp_m`` reports "at least that far" beyond the clamp, so
    the meshers need it (:meth:`corepp.meshing.MeshingConfig.for_learned_sdf`). ``corepp train-decoder`` writes
    it with the rest of its schedule (``training.schedule.clamp_m``); the manifest is its one home.
    """
    value = manifest.get("training", {}).get("schedule", {}).get("clamp_m")
    return float(value) if value is not None else None


def _shape_diff(expected: Mapping[str, list[int]], got: Mapping[str, list[int]]) -> str:
    missing = sorted(set(expected) - set(got))
    extra = sorted(set(got) - set(expected))
    wrong = sorted(k for k in set(expected) & set(got) if list(expected[k]) != list(got[k]))
    parts = []
    if missing:
        parts.append(f"missing {missing[:5]}")
    if extra:
        parts.append(f"unexpected {extra[:5]}")
    for k in wrong[:5]:
        parts.append(f"{k} is {list(got[k])}, expected {list(expected[k])}")
    return "; ".join(parts) or "no difference"


def _build(manifest: Mapping[str, Any], path: Path) -> nn.Module:
    arch = manifest.get("architecture")
    kwargs = dict(manifest.get("model_kwargs") or {"latent_size": manifest.get("latent_size")})
    classes: dict[str, type[nn.Module]] = {
        "deepsdf-decoder": models.DeepSDFDecoder,
        "corepp-encoder": models.CoReppEncoder,
        "core-encoder": models.CoReEncoder,
    }
    if arch not in classes:
        raise CoreppError(f"unknown architecture {arch!r} in manifest", path=path)
    try:
        return classes[arch](**kwargs)
    except TypeError as err:
        raise CoreppError(f"model_kwargs {kwargs} do not fit {arch} ({err})", path=path) from err


@overload
def load_model(path: str | Path, *, expect_architecture: Literal["deepsdf-decoder"],
               expect_latent_size: int | None = None, device: str | torch.device = "cpu",
               ) -> tuple[DeepSDFDecoder, dict[str, Any]]: ...
@overload
def load_model(path: str | Path, *, expect_architecture: Literal["corepp-encoder"],
               expect_latent_size: int | None = None, device: str | torch.device = "cpu",
               ) -> tuple[CoReppEncoder, dict[str, Any]]: ...
@overload
def load_model(path: str | Path, *, expect_architecture: Literal["core-encoder"],
               expect_latent_size: int | None = None, device: str | torch.device = "cpu",
               ) -> tuple[CoReEncoder, dict[str, Any]]: ...
@overload
def load_model(path: str | Path, *, expect_architecture: str | None = None,
               expect_latent_size: int | None = None, device: str | torch.device = "cpu",
               ) -> tuple[nn.Module, dict[str, Any]]: ...
def load_model(
    path: str | Path,
    *,
    expect_architecture: str | None = None,
    expect_latent_size: int | None = None,
    device: str | torch.device = "cpu",
) -> tuple[nn.Module, dict[str, Any]]:
    """Load a model saved by :func:`save_model`, checked against its manifest; returned in ``eval()``.

    Args:
        path: ``<name>`` (or either file).
        expect_architecture: If given, the manifest's architecture must equal it.
        expect_latent_size: If given, the manifest's latent size must equal it.
        device: Where to put the model.

    Returns:
        ``(module, manifest)``; the module is float32.

    Raises:
        CoreppError: Naming the file, for a missing/corrupt file, a sha256 mismatch, a different
            architecture or latent size than expected, or tensors that do not fit the architecture.
    """
    st_path, json_path = model_paths(path)
    manifest = read_manifest(path)
    arch = manifest.get("architecture")
    if expect_architecture is not None and arch != expect_architecture:
        raise CoreppError(f"architecture is {arch!r}, expected {expect_architecture!r}", path=json_path)
    if expect_latent_size is not None and manifest.get("latent_size") != expect_latent_size:
        raise CoreppError(
            f"latent size is {manifest.get('latent_size')}, expected {expect_latent_size}", path=json_path
        )
    module = _build(manifest, json_path)
    tensors, manifest = _read_checked(path)
    expected = {k: list(v.shape) for k, v in module.state_dict().items()}
    got = {k: list(v.shape) for k, v in tensors.items()}
    if expected != got:
        raise CoreppError(f"weights do not fit {arch}: {_shape_diff(expected, got)}", path=st_path)
    module.load_state_dict(tensors, strict=True)
    module.to(device=device, dtype=torch.float32)
    module.eval()
    return module, manifest


def save_tensors(
    path: str | Path,
    tensors: Mapping[str, torch.Tensor | np.ndarray],
    manifest: Mapping[str, Any],
    *,
    half: bool = False,
) -> Path:
    """Save named tensors (e.g. the trained latents) with a manifest, like :func:`save_model`.

    Args:
        path: ``<name>``.
        tensors: Name → tensor or numpy array.
        manifest: Provenance to store (``kind`` defaults to ``"tensors"``).
        half: Store floats as float16 (default off: latents are small and worth full precision).
    """
    as_torch = {k: torch.as_tensor(np.asarray(v)) if isinstance(v, np.ndarray) else v for k, v in tensors.items()}
    meta = dict(manifest)
    meta.setdefault("kind", _TENSORS_KIND)
    return _write(as_torch, path, meta, half=half)


def load_tensors(path: str | Path) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Load tensors saved by :func:`save_tensors` (or a model's raw tensors), checked against the manifest.

    Returns:
        ``(name → float32/int tensor, manifest)``.
    """
    return _read_checked(path)


def load_latents(path: str | Path) -> tuple[dict[str, np.ndarray], dict[str, Any]]:
    """Per-tuber latents saved by ``train-decoder`` (``train_latents``) or ``corepp reconstruct``: one float32
    row per id of the manifest's ``tuber_ids``.

    Returns:
        ``(tuber id -> latent, manifest)``.

    Raises:
        CoreppError: No ``latents`` tensor, no ``tuber_ids``, or a different number of ids and rows (a zip
            would pair them silently wrong).
    """
    tensors, manifest = load_tensors(path)
    ids = manifest.get("tuber_ids")
    if "latents" not in tensors or not isinstance(ids, list):
        raise CoreppError("not a latents file: it needs a 'latents' tensor and the manifest's 'tuber_ids'",
                          path=model_paths(path)[1])
    rows = tensors["latents"].float().numpy()
    if len(ids) != len(rows):
        raise CoreppError(f"{len(ids)} tuber_ids for {len(rows)} latents", path=model_paths(path)[1])
    return dict(zip(ids, rows)), manifest
