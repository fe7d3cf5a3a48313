"""``corepp predict DATA... --out VOLUMES``: tuber volumes from recordings without any ground truth (its command
line: :mod:`corepp.cli.predict`).

The harvester's job (paper, Sec. 1 and 5): every frame of every recording through the completer, and one
volume per tuber. ``DATA`` is one or more dataset roots in the public layout (``ground_truth.csv`` and the
meshes are not needed) or globs / paths of ``<id>_rgb_<NNN>.png`` frames inside such roots.

Outputs in ``--out`` (the layout fixed for the viewer; see the README, "corepp predict"):

- ``predict.json``: ``{"kind": "corepp-predict", "version": 1, "config", "weights", "methods", "data"}`` plus
  ``shards``, ``n_frames``, ``complete``.
- ``frames.parquet``: the long table, one row per (frame, method): ``source, tuber_id, frame, frame_key,
  vertical_px, band, rgb_path, method, status, reason, volume_ml, volume_mesh_ml, volume_head_ml, n_queries``,
  ``<stage>_ms`` per stage and ``total_ms``, ``shard``. A failed frame is a row with ``status="failed"``, its
  reason and ``volume_ml`` NaN; warnings of a success (a tuber cut by the image border) are in ``reason``.
- ``tubers.parquet``: one row per (source, tuber, method): the median volume of the frames used, their IQR,
  how many there were and which (see :func:`tuber_table` for the band policy).
- ``shards/NNNNN-<hash>.parquet``: the frame rows, shard by shard; a rerun with the same settings skips the
  shards already written (each is written to a temporary file and renamed, so an interrupted write leaves
  none half-written), and a rerun with other settings is refused unless ``--restart``.

Completion is :class:`corepp.complete.Completer` and the row is :func:`corepp.evaluate.completion_row`, the
same as ``corepp evaluate``'s, so a predicted frame has the evaluated frame's volume. Where it runs is
:mod:`corepp.engine` (``--engine local|ray``): the same units and batches on either, the same numbers.
"""

from __future__ import annotations

import glob
import hashlib
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field, replace
from functools import partial
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import pandas as pd
from tqdm import tqdm

from corepp import layout, resume, weights
from corepp.accel import resolve_dtype
from corepp.bands import BAND_EDGES_PX, band_label
from corepp.checks import check_output_dir
from corepp.cli_config import check_ranges, cli
from corepp.complete import (
    COMPLETION_MOVED,
    METHODS,
    STAGES,
    Completer,
    CompleterConfig,
    Method,
    Prepared,
    load_batch,
    prepare_inputs,
    preprocess_config_for,
)
from corepp.config_io import Migration, to_dict
from corepp.data import open_dataset
from corepp.data.tables import check_season
from corepp.engine import check_engine
from corepp.engine import run as run_engine
from corepp.errors import CoreppError
from corepp.evaluate import completion_row, weights_identity
from corepp.models import default_device
from corepp.outdir import claim, locked, refuse_foreign, write_atomic
from corepp.preprocess import BORDER_WARNING
from corepp.records import Frame
from corepp.selection import SEASON_HELP, season_type

MANIFEST = "predict.json"
FRAMES_PARQUET = "frames.parquet"
TUBERS_PARQUET = "tubers.parquet"
SHARD_DIR = "shards"
KIND, VERSION = "corepp-predict", 1
# The paper's best image region (Sec. 3.3, Fig. 8): the lowest volume RMSE (18.2 ml against 22.6 ml over all
# frames) was in the central horizontal band 350-400 px of the 720-px-high image.
BEST_BAND = "350-400"
BandPolicy = Literal["central", "all"]
BAND_POLICIES: tuple[str, ...] = ("central", "all")


@dataclass(frozen=True)
class PredictConfig:
    """What to predict and how (defaults: the fast exact path, CoRe++ with the star mesher).

    Each field is also a ``corepp predict`` option (:mod:`corepp.cli_config`; its help is in the metadata),
    so each default is written once, here or in :class:`corepp.complete.CompleterConfig`.

    Attributes:
        methods: Methods to run (:data:`corepp.complete.METHODS`).
        completion: How each method completes a frame (:class:`corepp.complete.CompleterConfig`; flat options
            ``--meshing``, ``--dtype``, ``--volume``, ``--belt-depth-mm``, ``--fit-iterations``,
            ``--fit-seed``); each method runs ``completion.for_method(m)``. ``dtype="auto"`` is resolved once
            and recorded; with ``volume="head"`` no mesh is built.
        batch_size: Frames completed together (one encoder call; one decoder call per star solver step). The
            batches are cut the same way on every engine, so the numbers do not depend on the engine.
        shard_frames: Frames per shard, the unit of resuming.
        band_policy: Which frames make a tuber's volume: ``central`` (the bands nearest the paper's best band,
            see :func:`tuber_table`) or ``all``.
        min_frames: ``central``: widen from the best band until this many successful frames are used.
        threads: torch threads per model worker.
        workers: Model workers: local processes or Ray actors (one model load each).
        engine: ``local`` or ``ray`` (:mod:`corepp.engine`).
        address: ``ray``: an existing cluster (None = a local one).
        season: Only the frames of tubers of this growing season (``ground_truth.csv``'s ``growing_season`` or
            ``measurement_day``, or ``mesh_traits.csv``'s ``year``); None = every frame.
    """

    #: Settings a resumed run may change (:mod:`corepp.resume`): how the run is scheduled (a batch changes a row
    #: only in float32 rounding; another shard size re-plans the shards), and the per-tuber policy
    #: (tubers.parquet is recomputed from the frame rows on every run).
    RESUME_MAY_DIFFER: ClassVar[frozenset[str]] = frozenset({"batch_size", "shard_frames", "threads", "workers",
                                                             "engine", "address", "band_policy", "min_frames"})
    #: predict.json files from before the completion settings were nested in ``completion``.
    MIGRATIONS: ClassVar[tuple[Migration, ...]] = COMPLETION_MOVED

    methods: tuple[Method, ...] = field(default=("corepp",), metadata=cli(
        f"comma-separated, from {','.join(METHODS)}", sep=","))
    completion: CompleterConfig = field(default=CompleterConfig(), metadata=cli(exclude=("method",)))
    batch_size: int = field(default=16, metadata=cli("frames completed together", min=1))
    shard_frames: int = field(default=256, metadata=cli("frames per resumable shard", min=1))
    band_policy: BandPolicy = field(default="central", metadata=cli(
        "frames of a tuber's volume: central (the bands nearest 350-400 px, paper Fig. 8) or all"))
    min_frames: int = field(default=3, metadata=cli(
        "central: widen from the best band until this many successful frames are used", min=1))
    threads: int = field(default=1, metadata=cli("torch threads per model worker", min=1))
    workers: int = field(default=1, metadata=cli("model workers (processes or actors)", min=1))
    engine: Literal["local", "ray"] = field(default="local", metadata=cli(
        "local: this process (--workers processes); ray: --workers Ray actors (pip install 'corepp[ray]')"))
    address: str | None = field(default=None, metadata=cli(
        "with --engine ray: an existing cluster (default: a local one)"))
    season: str | None = field(default=None, metadata=cli(SEASON_HELP, type=season_type, metavar="YEAR"))

    def __post_init__(self) -> None:
        # The CLI's parser checks these too; here for library callers (a config built in code).
        check_season(self.season)
        if not self.methods:
            raise CoreppError(f"--methods: give at least one of {', '.join(METHODS)}")
        for m in self.methods:
            if m not in METHODS:
                raise CoreppError(f"--methods: unknown method {m!r}; choose from {', '.join(METHODS)}")
        if len(set(self.methods)) != len(self.methods):
            raise CoreppError(f"--methods: {','.join(self.methods)} names a method twice")
        if self.band_policy not in BAND_POLICIES:
            raise CoreppError(f"--band-policy {self.band_policy!r}: choose one of {', '.join(BAND_POLICIES)}")
        check_ranges(self)
        check_engine(self.engine)


# ------------------------------------------------------------------------------------------------ inputs
@dataclass(frozen=True)
class FrameRef:
    """A frame and the dataset root it came from (two recordings may reuse tuber ids)."""

    source: str
    frame: Frame

    @property
    def key(self) -> str:
        return f"{self.source}\n{self.frame.name}"


def _root_of_rgb(path: Path) -> tuple[Path, str, str]:
    """``(dataset root, tuber id, frame key)`` of an ``<id>_rgb_<NNN>.png`` in the public layout."""
    m = layout.RGB_PATTERN.match(path.name)
    if m is None:
        raise CoreppError("expected a frame named <id>_rgb_<NNN>.png", path=path)
    path = path.absolute()
    parents = path.parents
    if len(parents) >= 4 and layout.rgb_path(parents[3], m["id"], m["key"]) == path:
        return parents[3], m["id"], m["key"]
    raise CoreppError(f"not inside a dataset: expected it at <dataset>/{layout.IMAGE_DIR}/<id>/<id>_rgb_<NNN>.png",
                      path=path)


def list_frames(data: Sequence[str | Path]) -> list[FrameRef]:
    """The frames of ``data`` (dataset roots, or globs / paths of rgb frames inside roots), in the order given:
    a root's frames tuber by tuber (natural id order), each tuber's by vertical position. Nothing is read but
    folder listings and the small JSON/CSV files (:mod:`corepp.data.index`). A frame named twice counts once.

    Raises:
        CoreppError: A root that does not exist or is in no known layout, a glob that matches no frame, a
            frame outside a dataset, or no frames at all (one line naming the argument).
    """
    if not data:
        raise CoreppError("give at least one dataset root or frame glob")
    out: dict[str, FrameRef] = {}
    datasets: dict[Path, dict[tuple[str, str], Frame]] = {}

    def frames_of(root: Path) -> dict[tuple[str, str], Frame]:
        if root not in datasets:
            datasets[root] = {(f.tuber_id, f.frame_key): f for f in open_dataset(root)}
        return datasets[root]

    for arg in data:
        text = str(arg)
        path = Path(text)
        if path.is_dir():
            root = path.absolute()
            try:
                frames = list(frames_of(root).values())
            except CoreppError as err:  # the layout message lists every expected path: its first line is enough
                raise CoreppError(str(err).splitlines()[0]) from err
            if not frames:
                raise CoreppError(f"no frames found (expected {layout.IMAGE_DIR}/<id>/<id>_rgb_<NNN>.png)", path=text)
            picked = [FrameRef(str(root), f) for f in frames]
        else:
            if glob.has_magic(text):
                matches = sorted(glob.glob(text, recursive=True))
            else:
                matches = [text] if path.is_file() else []
            if not matches:
                what = "matches no file" if glob.has_magic(text) else "does not exist"
                raise CoreppError(what, path=text)
            rgb = [Path(m) for m in matches if layout.RGB_PATTERN.match(Path(m).name)]
            if not rgb:
                raise CoreppError(f"matches {len(matches)} file(s) but no frame named <id>_rgb_<NNN>.png", path=text)
            picked = []
            for p in rgb:
                root, tuber_id, key = _root_of_rgb(p)
                frame = frames_of(root).get((tuber_id, key))
                if frame is None:
                    raise CoreppError(f"frame {key} of tuber {tuber_id} is not in the dataset at {root}", path=p)
                picked.append(FrameRef(str(root), frame))
        for ref in picked:
            out.setdefault(ref.key, ref)
    return list(out.values())


def select_season(frames: Sequence[FrameRef], season: str | None) -> list[FrameRef]:
    """The frames of ``season`` (all of them for None).

    Raises:
        CoreppError: No frame is of that season (naming the seasons there are, or why there are none).
    """
    if season is None:
        return list(frames)
    kept = [ref for ref in frames if ref.frame.season == season]
    if not kept:
        have = sorted({ref.frame.season for ref in frames if ref.frame.season})
        why = (f"seasons here: {', '.join(have)}" if have else
               "no tuber has a season: it comes from ground_truth.csv's growing_season or measurement_day, or "
               "mesh_traits.csv's year")
        raise CoreppError(f"--season {season}: none of the {len(frames)} frames is of that season ({why})")
    return kept


# ------------------------------------------------------------------------------------------------ plan
@dataclass(frozen=True)
class Unit:
    """One batch of frames, the unit an engine runs (its composition fixes the numbers)."""

    shard: int
    frames: tuple[FrameRef, ...]


@dataclass(frozen=True)
class Shard:
    index: int
    name: str  # NNNNN-<hash of its frames>.parquet: a changed listing makes a new shard, never a stale one
    frames: tuple[FrameRef, ...]


def plan_shards(frames: Sequence[FrameRef], shard_frames: int) -> list[Shard]:
    shards = []
    for k, start in enumerate(range(0, len(frames), shard_frames)):
        part = tuple(frames[start : start + shard_frames])
        digest = hashlib.sha1("\n\n".join(r.key for r in part).encode()).hexdigest()[:12]
        shards.append(Shard(k, f"{k:05d}-{digest}.parquet", part))
    return shards


def batches(frames: Sequence[FrameRef], batch_size: int, *, shard: int = 0) -> list[Unit]:
    """``frames`` cut into units of ``batch_size`` (the last may be smaller)."""
    return [Unit(shard, tuple(frames[i : i + batch_size])) for i in range(0, len(frames), batch_size)]


def units_of(shard: Shard, batch_size: int) -> list[Unit]:
    return batches(shard.frames, batch_size, shard=shard.index)


# ------------------------------------------------------------------------------------------------ the job
def _slim(prepared: Prepared, method: str) -> Prepared:
    """Drop the full-size arrays an encoder method does not read (a 1280x720 frame's filtered depth and mask,
    2.7 MB) before the prepared frame travels to a model worker; the linear and DeepSDF rows need them."""
    pre = prepared.preprocessed
    if method not in ("corepp", "core") or pre is None:
        return prepared
    empty = np.zeros((0, 0))
    return replace(prepared, preprocessed=replace(pre, filtered_depth_mm=empty.astype(np.uint16),
                                                  valid_mask=empty.astype(bool)))


@dataclass(frozen=True)
class PredictPipeline:
    """:mod:`corepp.engine`'s two halves for prediction: ``prepare`` reads, checks and preprocesses a batch for
    every method (CPU only), ``load`` makes the model worker (one :class:`Completer` per method)."""

    config: PredictConfig
    model_paths: dict
    preprocess: dict  # method -> PreprocessConfig (read from the encoders' manifests on the driver)

    @classmethod
    def build(cls, config: PredictConfig, model_paths: dict | None = None) -> PredictPipeline:
        """The pipeline of ``config`` with ``dtype="auto"`` resolved (recorded as what ran) and each method's
        preprocessing read from its encoder's manifest; no model is loaded here."""
        paths = model_paths or {}
        completion = replace(config.completion, dtype=resolve_dtype(config.completion.dtype, default_device()))
        config = replace(config, completion=completion)
        return cls(config, paths, {m: preprocess_config_for(CompleterConfig(method=m),
                                                            encoder_path=paths.get(m, {}).get("encoder_path"))
                                   for m in config.methods})

    @property
    def threads(self) -> int:
        return self.config.threads

    def prepare(self, unit: Unit) -> tuple[Unit, dict[str, list[Prepared]]]:
        inputs, load_ms = load_batch([r.frame for r in unit.frames])
        prepared: dict[str, list[Prepared]] = {m: [_slim(p, m) for p in prepare_inputs(inputs, load_ms, method=m,
                                                               preprocess_config=self.preprocess[m],
                                                               belt_depth_mm=self.config.completion.belt_depth_mm)]
                    for m in self.config.methods}
        return unit, prepared

    def load(self) -> PredictWorker:
        return PredictWorker(self.config, self.model_paths)


class PredictWorker:
    """A model worker: the completers of every method, loaded once; turns a prepared unit into its rows."""

    def __init__(self, config: PredictConfig, model_paths: dict) -> None:
        self.config = config
        self.completers = {m: Completer(config.completion.for_method(m), **model_paths.get(m, {}))
                           for m in config.methods}

    def __call__(self, item: tuple[Unit, dict[str, list[Prepared]]]) -> list[dict]:
        unit, prepared = item
        done = {m: self.completers[m].complete_prepared(prepared[m]) for m in self.config.methods}
        rows = []
        for i, ref in enumerate(unit.frames):
            f = ref.frame
            for m in self.config.methods:
                row = {"source": ref.source, "tuber_id": f.tuber_id, "frame_key": f.frame_key,
                       "vertical_px": float(f.vertical_px), "band": band_label(f.vertical_px),
                       "rgb_path": str(f.rgb_path), **completion_row(done[m][i]), "shard": unit.shard}
                rows.append(row)
        return rows


FRAME_COLUMNS = ("source", "tuber_id", "frame", "frame_key", "vertical_px", "band", "rgb_path", "method", "status",
                 "reason", "volume_ml", "volume_mesh_ml", "volume_head_ml", "n_queries",
                 *(f"{s}_ms" for s in (*STAGES, "total")), "shard")


def frame_rows_table(rows: list[dict]) -> pd.DataFrame:
    """The long per-(frame, method) table with fixed columns and types (None volumes become NaN)."""
    df = pd.DataFrame.from_records(rows, columns=list(FRAME_COLUMNS))
    for col in ("volume_ml", "volume_mesh_ml", "volume_head_ml", "vertical_px",
                *(f"{s}_ms" for s in (*STAGES, "total"))):
        df[col] = pd.to_numeric(df[col], errors="coerce").astype("float64")
    df["n_queries"] = df["n_queries"].fillna(0).astype("int64")
    df["shard"] = df["shard"].astype("int64")
    for col in ("source", "tuber_id", "frame", "frame_key", "band", "rgb_path", "method", "status", "reason"):
        df[col] = df[col].fillna("").astype(str)
    return df


# ------------------------------------------------------------------------------------------------ per tuber
def _band_distance() -> dict[str, int]:
    """band -> its rank by the distance of its centre from the best band's: 0 for 350-400, 1 for both
    neighbours (300-350 and 400-450, 50 px away), 2 for the next two, ..."""
    centre = {f"{lo}-{hi}": (lo + hi) / 2 for lo, hi in zip(BAND_EDGES_PX[:-1], BAND_EDGES_PX[1:])}
    away = {b: abs(c - centre[BEST_BAND]) for b, c in centre.items()}
    ranks = {d: i for i, d in enumerate(sorted(set(away.values())))}
    return {b: ranks[d] for b, d in away.items()}


def tuber_table(frames: pd.DataFrame, *, band_policy: str = "central", min_frames: int = 3) -> pd.DataFrame:
    """One row per (source, tuber, method) from the long frame table.

    ``central`` (the default): a tuber is seen in 20-30 frames as it crosses the image, and the paper's error is
    lowest in the central band 350-400 px (Sec. 3.3, Fig. 8). The successful frames of that band are used; when
    they are fewer than ``min_frames``, whole bands are added in order of their distance from it (both
    neighbours at the same distance together) until there are that many or none is left; frames whose tuber
    touches the image border (partly out of view, so too small) are used only when a tuber has no other.
    ``all``: every successful frame. The volume is the median of the frames used, the spread their interquartile range.
    A tuber with no successful frame is a row with ``status="failed"``, NaN volume and the first reason.

    Columns: ``source, tuber_id, method, volume_ml, volume_spread_ml, n_frames, n_ok, n_used, frames_used``
    (";"-joined frame names), ``bands_used``, ``band_policy``, ``status``, ``reason``.
    """
    distance = _band_distance()
    records = []
    for (source, tuber_id, method), part in frames.groupby(["source", "tuber_id", "method"], sort=False):
        ok = part[(part["status"] == "ok") & part["volume_ml"].notna()]
        if band_policy == "all" or ok.empty:
            used = ok
        else:
            clean = ok[~ok["reason"].str.contains(BORDER_WARNING, regex=False)]
            pool = clean if len(clean) else ok  # a tuber cut by the image border under-reports its volume
            need = min(min_frames, len(pool))
            dist = pool["band"].map(distance)
            reach = 0
            while (dist <= reach).sum() < need:
                reach += 1
            used = pool[dist <= reach]
        vols = used["volume_ml"].to_numpy(dtype=float)
        rec = {"source": source, "tuber_id": tuber_id, "method": method,
               "volume_ml": float(np.median(vols)) if len(vols) else math.nan,
               "volume_spread_ml": float(np.subtract(*np.percentile(vols, [75, 25]))) if len(vols) else math.nan,
               "n_frames": int(len(part)), "n_ok": int(len(ok)), "n_used": int(len(used)),
               "frames_used": ";".join(used["frame"]),
               "bands_used": ";".join(sorted(set(used["band"]), key=lambda b: int(b.split("-")[0]))),
               "band_policy": band_policy if band_policy == "all" else f"central>={min_frames}",
               "status": "ok" if len(vols) else "failed",
               "reason": "" if len(vols) else next((r for r in part["reason"] if r), "no successful frame")}
        records.append(rec)
    return pd.DataFrame.from_records(records, columns=["source", "tuber_id", "method", "volume_ml", "volume_spread_ml",
                                                       "n_frames", "n_ok", "n_used", "frames_used", "bands_used",
                                                       "band_policy", "status", "reason"])


# ------------------------------------------------------------------------------------------------ resume
def _manifest_settings(config: PredictConfig, weights: dict, data: list[str]) -> dict:
    return {"kind": KIND, "version": VERSION, "config": to_dict(config), "weights": weights,
            "methods": list(config.methods), "data": data}


def _check_resumable(out_dir: Path, config: PredictConfig, new: dict) -> None:
    """Refuse to mix shards made with other settings, weights or data into this run (:mod:`corepp.resume`)."""
    path = out_dir / MANIFEST
    if not any((out_dir / SHARD_DIR).glob("*.parquet")):
        return
    old = resume.read_settings(path, results=f"{SHARD_DIR}/")
    if old.get("kind") != KIND:
        raise CoreppError(f"is not a corepp predict manifest: {resume.HINT}", path=path)
    diffs = [*resume.config_differences(old.get("config"), config, path=path),
             *resume.weights_differences(old.get("weights"), new["weights"])]
    if old.get("data") != new["data"]:
        diffs.append(f"data={old.get('data')!r}, now {new['data']!r}")
    resume.refuse(path, diffs)


def _own_results(out_dir: Path) -> list[Path]:
    """What :func:`predict` writes in ``out_dir`` (``--restart`` removes these, and nothing else)."""
    return [*(out_dir / SHARD_DIR).glob("*.parquet"), *(out_dir / name for name in (MANIFEST, FRAMES_PARQUET,
                                                                                      TUBERS_PARQUET))]


def _weights(config: PredictConfig, model_paths: dict) -> dict:
    """:func:`corepp.evaluate.weights_identity`, plus the volume head's sha256 when the volume comes from it."""
    ids = weights_identity(config.methods, model_paths)
    if config.completion.volume == "head":
        for m in config.methods:
            if m == "linear":
                continue
            head = Path(model_paths.get(m, {}).get("volume_head_path") or weights.assets_dir() / "volume_head")
            try:
                ids[m]["volume_head"] = str(weights.read_manifest(head)["sha256"])
            except (CoreppError, OSError):
                ids[m]["volume_head"] = "unreadable"
    return ids


# ------------------------------------------------------------------------------------------------ main
@dataclass
class PredictResult:
    """What :func:`predict` wrote (the two tables) and how long the frames it ran took."""

    frames: pd.DataFrame
    tubers: pd.DataFrame
    n_shards: int
    n_shards_skipped: int
    wall_s: float = 0.0
    n_frames_run: int = 0


def predict(
    data: Sequence[str | Path],
    out_dir: str | Path,
    *,
    config: PredictConfig = PredictConfig(),
    model_paths: dict | None = None,
    progress: bool = True,
    restart: bool = False,
) -> PredictResult:
    """Predict the volume of every frame of ``data`` and of every tuber; write ``out_dir`` (module docstring).

    Args:
        data: Dataset roots, or globs / paths of rgb frames (see :func:`list_frames`).
        model_paths: ``method -> {decoder_path, encoder_path, baseline_path, volume_head_path}`` (default:
            the shipped weights, or ``$COREPP_ASSETS``).
        restart: Discard a previous run's shards in ``out_dir`` instead of refusing other settings.

    Raises:
        CoreppError: Bad ``data``, an unwritable ``out_dir``, or results there from other settings.
    """
    out_dir = Path(out_dir)
    check_output_dir(out_dir)
    frames = select_season(list_frames(data), config.season)
    pipeline = PredictPipeline.build(config, model_paths)
    config, paths = pipeline.config, pipeline.model_paths
    data_ids = [text if glob.has_magic(text) else str(Path(text).absolute()) for text in map(str, data)]
    settings = _manifest_settings(config, _weights(config, paths), data_ids)
    refuse_foreign(out_dir, "predict")  # an evaluation's tables are not ours to replace
    out_dir.mkdir(parents=True, exist_ok=True)
    # One writer at a time: two runs on one folder mixed their shards (corepp.outdir).
    with locked(out_dir, "predict"):
        claim(out_dir, "predict")
        return _predict_locked(frames, out_dir, pipeline, settings, progress=progress, restart=restart)


def _predict_locked(frames: list[FrameRef], out_dir: Path, pipeline: PredictPipeline, settings: dict, *,
                    progress: bool, restart: bool) -> PredictResult:
    """:func:`predict`'s work, with the folder locked and claimed."""
    config = pipeline.config
    if restart:
        resume.discard(_own_results(out_dir))
    else:
        _check_resumable(out_dir, config, settings)
    shard_dir = out_dir / SHARD_DIR
    shard_dir.mkdir(parents=True, exist_ok=True)
    shards = plan_shards(frames, config.shard_frames)
    manifest = {**settings, "shards": len(shards), "n_frames": len(frames), "complete": False}
    write_atomic(out_dir / MANIFEST, lambda p: p.write_text(json.dumps(manifest, indent=1)))
    todo = [s for s in shards if not (shard_dir / s.name).is_file()]
    units = [u for s in todo for u in units_of(s, config.batch_size)]
    n_units = {s.index: len(units_of(s, config.batch_size)) for s in todo}
    by_index = {s.index: s for s in todo}
    pending: dict[int, list[tuple[int, list[dict]]]] = {}
    t0 = time.perf_counter()
    if units:
        bar = tqdm(total=sum(len(s.frames) for s in todo), desc="predicting", unit="frame", disable=not progress)
        try:
            for i, rows in run_engine(config.engine, units, pipeline, workers=config.workers, address=config.address):
                unit = units[i]
                pending.setdefault(unit.shard, []).append((i, rows))
                bar.update(len(unit.frames))
                if len(pending[unit.shard]) == n_units[unit.shard]:
                    shard_rows = [r for _, rs in sorted(pending.pop(unit.shard), key=lambda x: x[0]) for r in rs]
                    table = frame_rows_table(shard_rows)
                    # partial binds this shard's table now (a lambda would see the loop's last one).
                    write_atomic(shard_dir / by_index[unit.shard].name, partial(table.to_parquet, index=False))
        finally:
            bar.close()
    wall = time.perf_counter() - t0
    planned = {s.name for s in shards}
    for stale in shard_dir.glob("*.parquet"):  # shards of an older listing of the same data
        if stale.name not in planned:
            stale.unlink()
    table = pd.concat([pd.read_parquet(shard_dir / s.name) for s in shards], ignore_index=True)
    tubers = tuber_table(table, band_policy=config.band_policy, min_frames=config.min_frames)
    write_atomic(out_dir / FRAMES_PARQUET, lambda p: table.to_parquet(p, index=False))
    write_atomic(out_dir / TUBERS_PARQUET, lambda p: tubers.to_parquet(p, index=False))
    manifest["complete"] = True
    write_atomic(out_dir / MANIFEST, lambda p: p.write_text(json.dumps(manifest, indent=1)))
    return PredictResult(table, tubers, len(shards), len(shards) - len(todo), wall, sum(len(s.frames) for s in todo))
