"""The built-in demo: a small synthetic test set generated once into a cache folder.

``corepp-viewer`` without ``--data`` serves this. The set is deterministic (fixed seed, fixed size) and
small enough to generate in about a minute here; it is written to a temporary sibling folder and renamed
when complete, so an interrupted generation is simply redone next time and never half-read.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
import threading
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

from corepp import __version__, layout, weights
from corepp.data.tables import PAPER
from corepp.errors import CoreppError
from corepp.synth import SynthConfig, synthesize

_DONE = ".complete"


@dataclass(frozen=True)
class DemoConfig:
    """The demo set: ``tubers`` test tubers with ``frames_per_tuber`` frames each, from ``seed``."""

    tubers: int = 12
    frames_per_tuber: int = 12
    seed: int = 2024


def cache_root() -> Path:
    """``$XDG_CACHE_HOME/corepp`` or ``~/.cache/corepp``."""
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base).expanduser() / "corepp"


def demo_dir(config: DemoConfig = DemoConfig()) -> Path:
    """Where the demo set of ``config`` lives: ``<cache>/demo-<version>-<seed>`` (+ size when not default)."""
    name = f"demo-{__version__}-{config.seed}"
    if (config.tubers, config.frames_per_tuber) != (DemoConfig.tubers, DemoConfig.frames_per_tuber):
        name += f"-{config.tubers}x{config.frames_per_tuber}"
    return cache_root() / name


def ensure_demo_dataset(config: DemoConfig = DemoConfig(), *,
                        progress: Callable[[float, str], None] | None = None) -> Path:
    """The demo dataset folder, generated with :func:`corepp.synth.synthesize` on first use.

    Args:
        config: Size and seed.
        progress: Called with (percent 0-100, text) while generating (the page's progress bar).

    Raises:
        CoreppError: The generator is unavailable or failed.
    """
    out = demo_dir(config)
    if (out / _DONE).is_file():
        return out
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    synth_config = SynthConfig(tubers=config.tubers, seed=config.seed, split="test",
                               frames_per_tuber=(config.frames_per_tuber, config.frames_per_tuber),
                               workers=max(1, min(2, os.cpu_count() or 1)))  # same bytes for any worker count
    stop = _watch(tmp, config.tubers, progress) if progress else None
    try:
        synthesize(tmp, synth_config)
    except Exception as err:
        raise CoreppError(f"generating the demo dataset failed: {err}", path=tmp) from err
    finally:
        if stop is not None:
            stop()
    (tmp / _DONE).write_text(json.dumps(asdict(config)))
    shutil.rmtree(out, ignore_errors=True)
    tmp.rename(out)
    return out


def _watch(folder: Path, n_tubers: int, progress: Callable[[float, str], None]) -> Callable[[], None]:
    """Report generation progress by counting the tubers' image folders written so far."""
    event = threading.Event()

    def run() -> None:
        while not event.wait(1.0):
            root = folder / layout.IMAGE_DIR
            started = len([p for p in root.iterdir() if p.is_dir()]) if root.is_dir() else 0
            done = max(0, started - 1)  # a tuber's folder appears when its rendering starts
            progress(100.0 * done / n_tubers, f"generating the demo dataset (once, then cached): {done} of "
                     f"{n_tubers} tubers done")

    threading.Thread(target=run, name="demo-progress", daemon=True).start()
    return event.set


def results_dir_for(data: Path, split: str, *, split_file: str | None = None, season: str | None = None) -> Path:
    """A cache folder for the evaluation of ``data``/``split`` (from ``split_file``, of ``season``) with the
    current weights.

    Keyed by the dataset path, the split, the split file and season when given, and the weights' checksums, so
    new weights never reuse old rows.
    """
    key = f"{Path(data).resolve()}|{split}"
    if split_file is not None:
        key += f"|split_file={Path(split_file).resolve() if split_file != PAPER else PAPER}"
    if season is not None:
        key += f"|season={season}"
    h = hashlib.sha256(key.encode())
    for name, path in sorted(weights.default_paths().items()):
        try:
            h.update(str(weights.read_manifest(path).get("sha256", "")).encode())
        except Exception:  # noqa: BLE001 - missing weights: the completer reports it; key on the path alone
            h.update(name.encode())
    baseline = weights.assets_dir() / "baseline.json"
    if baseline.is_file():
        h.update(hashlib.sha256(baseline.read_bytes()).hexdigest().encode())
    return cache_root() / "results" / h.hexdigest()[:16]
