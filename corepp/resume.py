"""Resuming an interrupted run: the one policy of the commands whose rerun picks up where they stopped.

``corepp evaluate`` (rows per frame and method in ``rows.jsonl``, settings in ``config.json``) and ``corepp
predict`` (shards of frame rows, settings in ``predict.json``) both resume through this module, so they refuse
and allow the same things (README, "Output folders"):

- A rerun reuses the results in its ``--out`` only when they were made with the same settings, weights and data.
  A setting that changes a result (mesher, precision, volume source, belt depth, the DeepSDF fit, Chamfer
  points, season, ...) refuses the rerun with one line naming each difference, unless ``--restart`` discards
  the command's own results first.
- A setting that only says how the run is scheduled may differ: the batch size, the number of workers and
  threads, the engine and the cluster's address (a batch changes a number only in the last bits of float32
  products), and what is recomputed from the stored rows on every run or only selects among them (evaluate's
  ``methods``, whose rows are per method; predict's ``shard_frames``, ``band_policy``, ``min_frames``). Each config
  lists these in its ``RESUME_MAY_DIFFER``.

Stored settings are read back strictly (:mod:`corepp.config_io`), older files through the config's migrations,
and compared as the current config, field by field (nested configs leaf by leaf).
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

from corepp.config_io import from_dict, to_dict
from corepp.errors import CoreppError

__all__ = ["HINT", "read_settings", "config_differences", "settings_differences", "weights_differences", "refuse",
           "discard"]

HINT = "use another --out, or --restart to discard them"
_ABSENT = object()


def read_settings(path: Path, *, results: str) -> dict[str, Any]:
    """The JSON object stored at ``path`` beside results (``results`` names them in the message).

    Raises:
        CoreppError: The file is missing (the results' settings are unknown), unreadable or not an object.
    """
    try:
        doc = json.loads(path.read_text())
    except FileNotFoundError:
        raise CoreppError(f"{results} holds results but {path.name} is missing, so their settings are unknown: "
                          f"{HINT}", path=path.parent) from None
    except (OSError, ValueError) as err:
        raise CoreppError(f"cannot read the stored settings ({err}): {HINT}", path=path) from err
    if not isinstance(doc, dict):
        raise CoreppError(f"cannot read the stored settings (not a JSON object): {HINT}", path=path)
    return doc


def config_differences(stored: object, config: Any, *, path: Path) -> list[str]:
    """``name=stored, now new`` for each setting where ``config`` differs from the stored config of its class,
    except those in its ``RESUME_MAY_DIFFER`` (a top-level field name covers what is nested under it)."""
    cls = type(config)
    try:
        old = from_dict(cls, stored, path=path)
    except CoreppError as err:
        raise CoreppError(f"cannot read the stored settings ({err.problem}): {HINT}", path=path) from err
    may_differ = frozenset(getattr(cls, "RESUME_MAY_DIFFER", ()))
    before, now = _leaves(to_dict(old)), _leaves(to_dict(config))
    return [f"{key}={before.get(key)!r}, now {value!r}" for key, value in now.items()
            if key.split(".")[0] not in may_differ and before.get(key, _ABSENT) != value]


def settings_differences(stored: Mapping[str, Any], now: Mapping[str, Any], *,
                         may_differ: Iterable[str] = ()) -> list[str]:
    """``name=stored, now new`` for each leaf where two plain settings documents (JSON objects, nested) differ,
    either way round, except under the top-level keys ``may_differ``: for a command whose settings are a
    document rather than one config class (``corepp bench --robustness``)."""
    skip = frozenset(may_differ)
    before, after = _leaves(stored), _leaves(now)
    return [f"{key}={before.get(key)!r}, now {after.get(key)!r}" for key in sorted({*before, *after})
            if key.split(".")[0] not in skip and before.get(key, _ABSENT) != after.get(key, _ABSENT)]


def _leaves(doc: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for key, value in doc.items():
        if isinstance(value, Mapping):
            out.update(_leaves(value, f"{prefix}{key}."))
        else:
            out[prefix + str(key)] = value
    return out


def weights_differences(stored: object, weights: Mapping[str, Mapping[str, str]], *,
                        per_method: bool = False) -> list[str]:
    """``<method> weights differ`` for each method whose stored weight hashes differ from ``weights``.

    Args:
        stored: The stored ``method -> {role: sha256}``.
        weights: This run's.
        per_method: Results are per method (evaluate's rows): a method without stored weights has no results
            to differ from. Otherwise (predict's shards hold every method) a method added or left out differs too.
    """
    old = stored if isinstance(stored, Mapping) else {}
    methods = [m for m in weights if m in old] if per_method else sorted({*weights, *old})
    return [f"{m} weights differ" for m in methods if old.get(m) != weights.get(m)]


def refuse(path: Path, differences: Iterable[str]) -> None:
    """Raise the one line that names every difference, unless there is none."""
    diffs = list(differences)
    if diffs:
        raise CoreppError(f"the results here were made with other settings ({'; '.join(diffs)}): {HINT}", path=path)


def discard(paths: Iterable[Path]) -> None:
    """``--restart``: remove these files of the command's own results (and nothing else)."""
    for path in paths:
        path.unlink(missing_ok=True)
