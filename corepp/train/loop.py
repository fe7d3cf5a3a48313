"""The epoch loop both training stages share: resume, train, validate on a cadence, keep the best, checkpoint.

A stage (:mod:`corepp.train.decoder`, :mod:`corepp.train.encoder`) supplies a :class:`Stage`: how to train
one epoch, how to validate, what its checkpoint holds and how to export its best epoch. The loop owns the
rest, the same way for both:

- **Resume**: ``out_dir/checkpoint.pt`` (written atomically after every epoch, :mod:`corepp.train.checkpoint`)
  is picked up by rerunning the same command. It records what it was trained on (``identity``: the config
  and the shapes or frames); another identity is refused rather than silently mixed.
- **Validation cadence**: every ``validate_every`` epochs and at the last one. Without validation (no val
  split) only the last epoch is a candidate.
- **Best epoch**: the lowest finite ``score``; while no finite score has been seen (every validation failed,
  or there is none) the latest candidate wins, so something is always exported.
- **History**: one record per epoch (loss, learning rate, validation metrics) in ``history.json``.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from tqdm import tqdm

from corepp.errors import CoreppError
from corepp.train.checkpoint import load_checkpoint, save_checkpoint

__all__ = ["Stage", "LoopResult", "run_epochs"]


@dataclass(frozen=True)
class Stage:
    """What a training stage plugs into :func:`run_epochs`.

    Attributes:
        name: Shown in the progress bar and the resume note (``decoder``, ``encoder corepp``).
        identity: What a checkpoint must have been written for to be resumed (config, shape or frame names).
        train_epoch: Trains epoch ``e`` and returns its record (at least ``loss``).
        validate: Validates the current weights (its dict holds ``score_key``); None = no validation set.
        score_key: The validation metric to minimise.
        save_best: Exports the current weights as the best so far (called right after their validation).
        state: The stage's resumable state (models, optimisers, random streams) for the checkpoint.
        restore: Loads that state back; gets the first epoch still to run (to replay random streams).
        validate_every: Validation cadence in epochs (the last epoch is always validated).
    """

    name: str
    identity: dict[str, Any]
    train_epoch: Callable[[int], dict[str, Any]]
    validate: Callable[[], dict[str, Any]] | None
    score_key: str
    save_best: Callable[[int], None]
    state: Callable[[], dict[str, Any]]
    restore: Callable[[dict[str, Any], int], None]
    validate_every: int = 1


@dataclass
class LoopResult:
    """The epochs' records and the best epoch (``{"epoch", "score", **validation metrics}``)."""

    history: list[dict[str, Any]]
    best: dict[str, Any]


def _better(score: float, best: dict[str, Any]) -> bool:
    best_finite = math.isfinite(best["score"])
    return (not best_finite or score < best["score"]) if math.isfinite(score) else not best_finite


def run_epochs(stage: Stage, *, out_dir: Path, epochs: int) -> LoopResult:
    """Run (or resume) ``epochs`` epochs of ``stage`` in ``out_dir`` (see the module docstring)."""
    ckpt_path = out_dir / "checkpoint.pt"
    history: list[dict[str, Any]] = []
    best: dict[str, Any] = {"epoch": -1, "score": math.inf}
    start = 0
    saved = load_checkpoint(ckpt_path)
    if saved is not None:
        if saved.get("identity") != stage.identity:
            raise CoreppError("checkpoint was written for other data or another config; use a new --out folder "
                              "or delete it", path=ckpt_path)
        start, history, best = int(saved["epoch"]) + 1, list(saved["history"]), dict(saved["best"])
        stage.restore(saved["state"], start)
        tqdm.write(f"resuming {stage.name} training at epoch {start}")
    bar = tqdm(range(start, epochs), desc=stage.name, unit="epoch", initial=start, total=epochs)
    for epoch in bar:
        record = {"epoch": epoch, **stage.train_epoch(epoch)}
        last = epoch == epochs - 1
        if stage.validate is not None and ((epoch + 1) % stage.validate_every == 0 or last):
            record.update(stage.validate())
            candidate: float | None = float(record[stage.score_key])
        else:
            candidate = math.nan if stage.validate is None and last else None
        if candidate is not None and _better(candidate, best):
            best = {"epoch": epoch, "score": candidate, **{k: v for k, v in record.items() if k.startswith("val_")}}
            stage.save_best(epoch)
        history.append(record)
        bar.set_postfix(loss=f"{record['loss']:.4f}",
                        **({"val": f"{record[stage.score_key]:.2f}"} if stage.score_key in record else {}))
        save_checkpoint(ckpt_path, {"epoch": epoch, "identity": stage.identity, "history": history, "best": best,
                                    "state": stage.state()})
        (out_dir / "history.json").write_text(json.dumps(history, indent=1))
    bar.close()
    return LoopResult(history=history, best=best)
