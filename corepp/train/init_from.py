"""Fine-tuning starts: a training stage's network initialised from saved weights (``--init-from WEIGHTS``).

Why: the 2-core CPU budget (README "Training") buys only a few epochs per run, so a retrain on new recordings
goes further from weights that already learnt tubers than from scratch. What carries over is what keeps its
meaning on new data:

- the decoder's weights (stage 1): the shapes are new, so every training shape still gets a new latent,
  drawn as in a run from scratch; the decoder's query cube is derived from the new training meshes as always;
- an encoder's convolutional features (stage 2), and its head only when the saved encoder was trained against
  this run's decoder (the same sha256): the head maps features to that decoder's latent space, and a retrained
  decoder's latent space is a new one, so then the head starts as in a run from scratch (He initialisation,
  bias at the mean target latent). Against the same decoder a fresh head would only cost the first epochs
  relearning what the saved one knows.

A resumed run continues from its checkpoint, which holds the fine-tuned weights; the initial weights are
recorded in the stage's checkpoint identity and in the exported manifest.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import torch

from corepp import weights
from corepp.errors import CoreppError

__all__ = ["init_decoder_from", "init_encoder_features_from", "HEAD_PREFIX"]

#: Parameters of an encoder that are not carried over (the latent head).
HEAD_PREFIX = "head."


def _source(path: Path, manifest: dict[str, Any]) -> dict[str, Any]:
    return {"path": str(path), "sha256": manifest.get("sha256")}


def init_decoder_from(decoder: torch.nn.Module, path: Path) -> dict[str, Any]:
    """Load the saved decoder at ``path`` (without ``.safetensors``) into ``decoder``, which must have the
    same architecture and sizes; returns what was loaded (path, sha256) for the manifest."""
    source, manifest = weights.load_model(path, expect_architecture="deepsdf-decoder")
    def sizes(kwargs: Any) -> dict[str, Any]:  # dropout changes no weight
        return {k: v for k, v in dict(kwargs or {}).items() if k != "dropout"}

    mine, theirs = sizes(getattr(decoder, "model_kwargs", None)), sizes(manifest.get("model_kwargs"))
    if mine != theirs:
        raise CoreppError(f"--init-from decoder has sizes {theirs}, this run's decoder {mine}", path=Path(path))
    decoder.load_state_dict(source.state_dict())
    return _source(Path(path), manifest)


def init_encoder_features_from(encoder: torch.nn.Module, path: Path, arch: str, *,
                               decoder_sha256: str | None = None) -> dict[str, Any]:
    """Copy the convolutional features of the saved ``arch`` encoder at ``path`` into ``encoder``, and its head
    too when that encoder's manifest names ``decoder_sha256`` as its decoder (the module docstring); returns
    what was loaded (path, sha256, tensors copied, ``head``: ``"carried"`` or ``"fresh"``) for the manifest."""
    expected = {"corepp": "corepp-encoder", "core": "core-encoder"}.get(arch)
    if expected is None:
        raise CoreppError(f"unknown encoder architecture {arch!r}; expected 'corepp' or 'core'")
    source, manifest = weights.load_model(path, expect_architecture=expected)
    same_decoder = decoder_sha256 is not None and manifest.get("decoder", {}).get("sha256") == decoder_sha256
    state = {k: v for k, v in source.state_dict().items() if same_decoder or not k.startswith(HEAD_PREFIX)}
    own = encoder.state_dict()
    wrong = [k for k, v in state.items() if k not in own or own[k].shape != v.shape]
    if wrong or not state:
        raise CoreppError(f"--init-from encoder does not match this {arch} encoder ({wrong[:3]})", path=Path(path))
    encoder.load_state_dict(state, strict=False)
    return {**_source(Path(path), manifest), "tensors": len(state), "head": "carried" if same_decoder else "fresh"}
