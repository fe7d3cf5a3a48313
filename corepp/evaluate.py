"""``corepp evaluate``: every method on every frame of a split, and the paper's analysis tables (its command
line: :mod:`corepp.cli.evaluate`).

Outputs in ``--out`` (all reproducible from the per-frame table):

- ``frames.parquet`` / ``frames.csv``: one row per frame (wide): ``tuber_id, frame_key, frame, vertical_px,
  band, cultivar, split, season, true_volume_ml, volume_source`` (``mesh_traits``, ``volume_metashape`` or
  ``weight only``: such a tuber's frames are listed, not scored), ``size_class``, the ``mesh_traits.csv`` traits
  (``major_axis_cm, middle_axis_cm, minor_axis_cm, aspect_ratio, sphericity, convexity``; NaN without it),
  ``elongation, concavity_mm`` and per method ``m``
  ``{m}_volume_ml, {m}_error_ml, {m}_rel_error_pct, {m}_chamfer_mm, {m}_precision, {m}_recall, {m}_fscore,
  {m}_preprocess_ms, {m}_encoder_ms, {m}_decoder_ms, {m}_meshing_ms, {m}_volume_ms, {m}_total_ms,
  {m}_n_queries, {m}_status, {m}_reason``.
- ``summary.md`` and ``summary_<table>.csv``: the paper's analysis tables and ours (:mod:`corepp.summaries`).
- ``rows.jsonl``: the raw (frame, method) rows, appended as they finish; a rerun reuses them (resumable).

Failures are never dropped silently: each summary table counts them (:mod:`corepp.summaries`).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import pandas as pd
import torch
import trimesh
from tqdm import tqdm

from corepp import resume, weights
from corepp.accel import resolve_dtype
from corepp.bands import band_label, size_class
from corepp.checks import check_output_dir
from corepp.cli_config import check_ranges, cli
from corepp.complete import (
    COMPLETION_MOVED,
    METHODS,
    STAGES,
    Completer,
    CompleterConfig,
    Completion,
    LoadedFrame,
    Method,
    load_frame,
)
from corepp.config_io import DictConfig, Migration
from corepp.engine import check_engine
from corepp.engine import run as run_engine
from corepp.errors import CoreppError
from corepp.metrics import concavity_factor_mm, elongation_factor, surface_metrics
from corepp.models import default_device
from corepp.outdir import claim, locked, refuse_foreign, write_atomic, write_text_atomic
from corepp.records import TRAIT_COLUMNS, Frame, Tuber
from corepp.summaries import WEIGHT_ONLY, write_summaries

METRIC_FIELDS = ("volume_ml", "error_ml", "rel_error_pct", "chamfer_mm", "precision", "recall", "fscore")


@dataclass(frozen=True)
class EvaluateConfig(DictConfig):
    """What to evaluate (each field is also a ``corepp evaluate`` option; its help is in the metadata).

    Attributes:
        methods: Methods to run (see :mod:`corepp.complete`).
        completion: How each method completes a frame (:class:`corepp.complete.CompleterConfig`: mesher,
            precision, volume source, belt depth, the DeepSDF fit; its options are flat: ``--meshing``,
            ``--volume``, ``--fit-iterations``); each method runs ``completion.for_method(m)``, with meshes built
            for Chamfer/F-score (so ``--volume head`` rows keep both ``volume_head_ml`` and ``volume_mesh_ml``).
        chamfer_points: Points sampled on each predicted mesh for Chamfer/F-score (the paper's evaluation
            code samples 1,000,000).
        threshold_mm: F-score threshold (paper: 5 mm).
        deepsdf_frames_per_tuber: The DeepSDF row (a fit of seconds per frame, :mod:`corepp.cloud_fit`) runs
            on this many frames per tuber (the ones nearest the image centre; 0 = all frames, the same frames
            as every other method).
        deepsdf_max_tubers: ...and on at most this many tubers (0 = all), spread evenly over the list.
        workers: Parallel worker processes (each with one torch thread).
        batch: Frames completed together (encoder batched, the ``star`` rays of all of them solved in one
            decoder call per step); the next batch is decoded while one runs. Rows depend on it only in float
            rounding (batched GEMMs; ~1e-4 ml).
        engine: ``local`` (this process, or ``workers`` processes) or ``ray`` (``workers`` Ray actors; see
            :mod:`corepp.engine`); the rows are the same, only the time differs.
        address: ``ray`` only: an existing cluster's address (None = a local cluster).
    """

    #: Settings a resumed run may change (:mod:`corepp.resume`): rows are per method, and the others say
    #: how the run is scheduled (a batch changes a row only in float32 rounding).
    RESUME_MAY_DIFFER: ClassVar[frozenset[str]] = frozenset({"methods", "workers", "batch", "engine", "address"})
    #: config.json files from before the completion settings were nested in ``completion``.
    MIGRATIONS: ClassVar[tuple[Migration, ...]] = COMPLETION_MOVED

    methods: tuple[Method, ...] = field(default=("corepp", "core", "linear"),
                                        metadata=cli("comma-separated methods", sep=","))
    completion: CompleterConfig = field(default=CompleterConfig(), metadata=cli(exclude=("method",)))
    chamfer_points: int = field(default=1_000_000, metadata=cli("points sampled per predicted mesh for "
                                                                "Chamfer/F-score", min=1))
    threshold_mm: float = field(default=5.0, metadata=cli("F-score distance threshold (> 0)"))
    deepsdf_frames_per_tuber: int = field(default=0, metadata=cli(
        "DeepSDF frames per tuber, those nearest the image centre (0 = all)", min=0))
    deepsdf_max_tubers: int = field(default=0, metadata=cli("run DeepSDF on at most N tubers (0 = all)", min=0))
    workers: int = field(default=1, metadata=cli("parallel worker processes (one torch thread each)", min=1))
    batch: int = field(default=8, metadata=cli("frames completed together (the next batch is decoded meanwhile)",
                                               min=1))
    engine: Literal["local", "ray"] = field(default="local", metadata=cli(
        "local: this process (--workers processes); ray: --workers Ray actors (pip install 'corepp[ray]')"))
    address: str | None = field(default=None, metadata=cli(
        "with --engine ray: an existing cluster (default: start a local one)"))

    def __post_init__(self) -> None:
        check_engine(self.engine)
        # Checked here, not only by the CLI: chamfer_points=0 used to fail every row's metrics one by one.
        check_ranges(self)
        if not (math.isfinite(self.threshold_mm) and self.threshold_mm > 0):
            raise CoreppError(f"threshold_mm must be > 0, got {self.threshold_mm}")


@dataclass
class _Job:
    frame: Frame
    methods: list[Method]


def completer_config(config: EvaluateConfig, method: Method) -> CompleterConfig:
    """The completion of ``method`` under ``config``: ``config.completion`` for that method, with meshes built
    (Chamfer and F-score are measured on them, also where the volume comes from the head)."""
    return replace(config.completion.for_method(method), build_mesh=True)


def completion_row(r: Completion) -> dict:
    """The per-(frame, method) columns of one completion: ``frame, method, status, reason, volume_ml,
    volume_mesh_ml, volume_head_ml, n_queries`` and ``<stage>_ms`` for every stage and ``total``. One function
    for ``corepp evaluate``'s rows.jsonl and ``corepp predict``'s frames.parquet, so their numbers agree."""
    row = {"frame": r.name, "method": r.method, "status": r.status, "reason": r.reason,
           "volume_ml": r.volume_ml, "volume_mesh_ml": r.volume_mesh_ml, "volume_head_ml": r.volume_head_ml,
           "n_queries": r.n_queries}
    row.update({f"{s}_ms": r.timings_ms.get(s, 0.0) for s in (*STAGES, "total")})
    return row


class _Evaluator:
    """Holds one Completer per method and the ground truth cache of a worker."""

    def __init__(self, config: EvaluateConfig, paths: dict) -> None:
        self.config = config
        self.completers = {m: Completer(completer_config(config, m), **paths.get(m, {})) for m in config.methods}
        self._gt_points: dict[str, np.ndarray] = {}

    def gt_points(self, tuber: Tuber) -> np.ndarray:
        if tuber.tuber_id not in self._gt_points:
            self._gt_points[tuber.tuber_id] = tuber.load_gt_points()
        return self._gt_points[tuber.tuber_id]

    def rows(self, jobs: Sequence[_Job], loaded: Sequence[LoadedFrame], tubers: dict[str, Tuber]) -> list[dict]:
        """The rows of a batch of frames (each read once, :func:`corepp.complete.load_frame`), frame by frame
        and in each frame its methods' order. Each method completes the whole batch in one
        :meth:`Completer.complete_batch` (encoder batched, ``star`` rays of all frames solved together)."""
        done: dict[tuple[int, str], Completion] = {}
        for method in self.config.methods:
            idx = [i for i, job in enumerate(jobs) if method in job.methods]
            if idx:
                for i, r in zip(idx, self.completers[method].complete_batch([loaded[i] for i in idx])):
                    done[i, method] = r
        out = []
        for i, job in enumerate(jobs):
            frame = job.frame
            for method in job.methods:
                r = done[i, method]
                row = completion_row(r)
                if r.ok and isinstance(r.mesh, trimesh.Trimesh):
                    try:
                        sm = surface_metrics(r.mesh, self.gt_points(tubers[frame.tuber_id]),
                                             n_pred_points=self.config.chamfer_points,
                                             threshold_mm=self.config.threshold_mm, seed=0)
                        row.update(chamfer_mm=sm.chamfer_mm, precision=sm.precision, recall=sm.recall,
                                   fscore=sm.fscore)
                    except CoreppError as err:
                        row["reason"] = (row["reason"] + "; " if row["reason"] else "") + f"metrics: {err}"
                out.append(row)
        return out


@dataclass
class _EvaluatePipeline:
    """:func:`evaluate` on a :mod:`corepp.engine`: a unit is a batch of frames' jobs, read (once for all
    methods) by a CPU worker; each model worker holds one :class:`_Evaluator` (its completers and the
    ground-truth cache) with one torch thread, as a pool worker."""

    config: EvaluateConfig
    paths: dict
    tubers: dict[str, Tuber]
    threads: int = 1

    def prepare(self, jobs: list[_Job]) -> tuple[list[_Job], list[LoadedFrame]]:
        return jobs, [load_frame(job.frame) for job in jobs]

    def load(self) -> Callable[[tuple[list[_Job], list[LoadedFrame]]], list[dict]]:
        ev = _Evaluator(self.config, self.paths)
        return lambda item: ev.rows(item[0], item[1], self.tubers)


def _deepsdf_frames(frames: Sequence[Frame], per_tuber: int, image_height: int, max_tubers: int = 0) -> set[str]:
    """Names of the frames the DeepSDF row runs on: ``per_tuber`` nearest the image centre per tuber, on at
    most ``max_tubers`` tubers evenly spread over the list (0 = no limit)."""
    by_tuber: dict[str, list[Frame]] = {}
    for f in frames:
        by_tuber.setdefault(f.tuber_id, []).append(f)
    groups = list(by_tuber.values())
    if max_tubers and len(groups) > max_tubers:
        groups = [groups[i] for i in np.unique(np.linspace(0, len(groups) - 1, max_tubers).round().astype(int))]
    if per_tuber <= 0:
        return {f.name for fs in groups for f in fs}
    centre = image_height / 2
    return {f.name for fs in groups for f in sorted(fs, key=lambda f: abs(f.vertical_px - centre))[:per_tuber]}


def tuber_shape_factors(tuber: Tuber) -> dict[str, float]:
    """Elongation (longest / shortest side of the GT's bounding box) and concavity (GT vs its hull, mm)."""
    try:
        mesh = tuber.load_mesh()
        return {"elongation": float(elongation_factor(mesh)), "concavity_mm": float(concavity_factor_mm(mesh))}
    except CoreppError:
        return {"elongation": math.nan, "concavity_mm": math.nan}


def evaluate(
    tubers: Sequence[Tuber],
    out_dir: Path,
    *,
    config: EvaluateConfig = EvaluateConfig(),
    model_paths: dict | None = None,
    progress: bool = True,
    restart: bool = False,
) -> pd.DataFrame:
    """Evaluate ``config.methods`` on every frame of ``tubers`` and write the tables to ``out_dir``.

    Resumable: rows already in ``out_dir/rows.jsonl`` (same frame and method) are reused, but only when
    ``out_dir/config.json`` says they were made with the same settings and weights (methods may differ:
    rows are per method); otherwise this raises, and ``restart=True`` discards the old results instead.
    A line cut by an interrupted run is removed from the file (and recomputed).

    Returns:
        The wide per-frame table.

    Raises:
        CoreppError: Unknown method, no frames, ``out_dir`` not writable, or results from other settings.
    """
    out_dir = Path(out_dir)
    for m in config.methods:
        if m not in METHODS:
            raise CoreppError(f"unknown method {m!r}; choose from {', '.join(METHODS)}")
    tuber_by_id = {t.tuber_id: t for t in tubers}
    frames = [f for t in tubers for f in t.frames]
    if not frames:
        raise CoreppError("no frames to evaluate", path=out_dir)
    # "Weight only" tubers (a weight, no volume in any table) cannot be scored: their frames stay in the table,
    # marked, and are counted in summary.md, but no method runs on them.
    unscored = {t.tuber_id for t in tubers if t.weight_only and t.frames}
    if unscored:
        n_frames = sum(len(tuber_by_id[i].frames) for i in unscored)
        tqdm.write(f"note: {len(unscored)} weight-only tubers ({n_frames} frames) have a weight and no volume in "
                   f"ground_truth.csv or mesh_traits.csv: not scored (e.g. {', '.join(sorted(unscored)[:3])})")
        if unscored == {t.tuber_id for t in tubers if t.frames}:
            raise CoreppError(f"all {len(unscored)} selected tubers are weight only (no volume in ground_truth.csv or "
                              "mesh_traits.csv): nothing to score", path=out_dir)
    check_output_dir(out_dir)
    refuse_foreign(out_dir, "evaluate")  # a predict output's tables are not ours to replace
    # "auto" is resolved here, once, so config.json says which precision ran and every worker uses it.
    config = replace(config, completion=replace(config.completion, dtype=resolve_dtype(config.completion.dtype,
                                                                                        default_device())))
    paths = model_paths or {}
    stored = {**config.to_dict(), "weights": weights_identity(config.methods, paths)}
    out_dir.mkdir(parents=True, exist_ok=True)
    # One writer at a time: two runs on one folder mixed their rows (corepp.outdir).
    with locked(out_dir, "evaluate"):
        claim(out_dir, "evaluate")
        return _evaluate_locked(tubers, frames, tuber_by_id, out_dir, config, paths, stored, progress=progress,
                                restart=restart)


def _evaluate_locked(tubers: Sequence[Tuber], frames: list[Frame], tuber_by_id: dict[str, Tuber], out_dir: Path,
                     config: EvaluateConfig, paths: dict, stored: dict, *, progress: bool,
                     restart: bool) -> pd.DataFrame:
    """:func:`evaluate`'s work, with the folder locked and claimed."""
    rows_path = out_dir / "rows.jsonl"
    if restart:
        resume.discard(_own_results(out_dir))
    else:
        _check_resumable(out_dir, config, stored["weights"])
    write_text_atomic(out_dir / CONFIG_JSON, json.dumps(stored, indent=1))
    done = _read_rows(rows_path)
    done_keys = {(r["frame"], r["method"]) for r in done}
    height = frames[0].intrinsics.height
    deepsdf_names = (_deepsdf_frames(frames, config.deepsdf_frames_per_tuber, height, config.deepsdf_max_tubers)
                     if "deepsdf" in config.methods else set())
    jobs = []
    for f in frames:
        if tuber_by_id[f.tuber_id].weight_only:  # counted by evaluate(); no method can score it
            continue
        todo = [
            m for m in config.methods if (f.name, m) not in done_keys and (m != "deepsdf" or f.name in deepsdf_names)
        ]
        if todo:
            jobs.append(_Job(f, todo))
    bar = tqdm(total=len(jobs), desc="evaluating", unit="frame", disable=not progress)
    try:
        with rows_path.open("a") as sink:
            def emit(rows: list[dict], n_frames: int) -> None:
                # One write per batch of whole frames: an interrupt lands between frames, never inside a row.
                try:
                    sink.write("".join(json.dumps(row) + "\n" for row in rows))
                    sink.flush()
                except OSError as err:  # a full disk: the rows before this batch are whole (resumable)
                    raise CoreppError(f"cannot append rows ({err.strerror or err}); the rows before are kept and "
                                      "a rerun resumes from them", path=rows_path) from err
                done.extend(rows)
                bar.update(n_frames)

            # One way for every engine (corepp.engine): a unit is a batch of whole frames, each read once for
            # all methods; in one local process the next batch is read while this one runs. Batches are small
            # enough that each of several workers gets a few.
            size = config.batch if config.workers == 1 else max(1, min(config.batch, len(jobs) // (2 * config.workers)))
            chunks = [jobs[i : i + size] for i in range(0, len(jobs), size)]
            # One model worker in this process keeps torch's threads; pool workers and actors get one each.
            threads = torch.get_num_threads() if config.engine == "local" and config.workers == 1 else 1
            pipeline = _EvaluatePipeline(config, paths, tuber_by_id, threads=threads)
            for k, rows in run_engine(config.engine, chunks, pipeline, workers=config.workers, address=config.address):
                emit(rows, len(chunks[k]))
    finally:
        bar.close()
    shape = {t.tuber_id: tuber_shape_factors(t) for t in tubers}
    table = frame_table(frames, tuber_by_id, done, config.methods, shape)
    # Written to a temporary name and renamed: a full disk leaves the last good table (corepp.outdir).
    write_atomic(out_dir / "frames.parquet", lambda p: table.to_parquet(p, index=False))
    write_atomic(out_dir / "frames.csv", lambda p: table.to_csv(p, index=False))
    write_summaries(table, config.methods, out_dir)
    return table


CONFIG_JSON = "config.json"


def weights_identity(methods: Sequence[str], model_paths: dict) -> dict[str, dict[str, str]]:
    """method -> {role: sha256} of the weights it would load (from the manifests; the baseline's file hash).

    Stored in config.json so a rerun with other weights (``COREPP_ASSETS``, retrained assets) does not
    silently reuse rows of the old ones. An unreadable file is recorded as such; loading it reports why.
    """
    defaults = weights.default_paths()
    out: dict[str, dict[str, str]] = {}
    for m in methods:
        given = model_paths.get(m, {})
        roles: dict[str, Path] = {}
        if m == "linear":
            roles["baseline"] = Path(given.get("baseline_path") or weights.assets_dir() / "baseline.json")
        else:
            roles["decoder"] = Path(given.get("decoder_path") or defaults["decoder"])
            if m in ("corepp", "core"):
                roles["encoder"] = Path(given.get("encoder_path") or defaults[f"encoder_{m}"])
            if m == "deepsdf" and CompleterConfig.cloud_fit.encoder_start:  # its start latent
                roles["encoder"] = Path(given.get("encoder_path") or defaults["encoder_corepp"])
        ids: dict[str, str] = {}
        for role, path in roles.items():
            try:
                ids[role] = (hashlib.sha256(path.read_bytes()).hexdigest() if role == "baseline"
                             else str(weights.read_manifest(path)["sha256"]))
            except (CoreppError, OSError):
                ids[role] = "unreadable"
        out[m] = ids
    return out


def _check_resumable(out_dir: Path, config: EvaluateConfig, weights_ids: dict) -> None:
    """Refuse to mix rows made with other settings or weights into this run's tables (:mod:`corepp.resume`)."""
    rows_path, config_path = out_dir / "rows.jsonl", out_dir / CONFIG_JSON
    if not rows_path.is_file() or rows_path.stat().st_size == 0:
        return
    stored = resume.read_settings(config_path, results=rows_path.name)
    stored_weights = stored.pop("weights", None)
    resume.refuse(config_path, [*resume.config_differences(stored, config, path=config_path),
                                *resume.weights_differences(stored_weights, weights_ids, per_method=True)])


def _own_results(out_dir: Path) -> list[Path]:
    """What :func:`evaluate` writes in ``out_dir`` (``--restart`` removes these, and nothing else)."""
    return [out_dir / "rows.jsonl", out_dir / CONFIG_JSON, out_dir / "frames.parquet", out_dir / "frames.csv",
            out_dir / "summary.md", *out_dir.glob("summary_*.csv")]


def _read_rows(path: Path) -> list[dict]:
    """The rows of ``rows.jsonl``. A line cut by an interrupted run is removed from the file (so the next
    row does not get glued onto it) and its frame recomputed."""
    if not path.exists():
        return []
    text = path.read_text()
    rows, kept, cut = [], [], 0
    for line in text.splitlines():
        if not line.strip():
            continue
        try:
            row = json.loads(line)
        except json.JSONDecodeError:
            cut += 1
            continue
        if not isinstance(row, dict) or "frame" not in row or "method" not in row:
            cut += 1
            continue
        rows.append(row)
        kept.append(line)
    if cut or (text and not text.endswith("\n")):
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text("".join(line + "\n" for line in kept))
        os.replace(tmp, path)
        if cut:
            tqdm.write(f"note: {path}: removed {cut} incomplete line(s); their frames will be recomputed")
    return rows


def frame_table(frames: Sequence[Frame], tubers: dict[str, Tuber], rows: list[dict], methods: Sequence[str],
                shape: dict[str, dict] | None = None) -> pd.DataFrame:
    """The wide per-frame table from the raw (frame, method) rows (the last row of a pair wins)."""
    by_key = {(r["frame"], r["method"]): r for r in rows}
    records = []
    for f in frames:
        t = tubers[f.tuber_id]
        true = t.volume_ml
        rec = {"tuber_id": f.tuber_id, "frame_key": f.frame_key, "frame": f.name, "vertical_px": f.vertical_px,
               "band": band_label(f.vertical_px), "cultivar": f.cultivar, "split": f.split, "season": t.season,
               "true_volume_ml": true if true is not None else math.nan,
               "volume_source": WEIGHT_ONLY if t.weight_only else t.volume_source, "size_class": size_class(true)}
        rec.update(t.traits.columns() if t.traits is not None else dict.fromkeys(TRAIT_COLUMNS, math.nan))
        rec.update((shape or {}).get(f.tuber_id, {}))
        for m in methods:
            r = by_key.get((f.name, m))
            if r is None:
                rec[f"{m}_status"] = "skipped"
                if t.weight_only:
                    rec[f"{m}_reason"] = "weight only: no volume to score against"
                continue
            vol = r.get("volume_ml")
            err = (vol - true) if (vol is not None and true is not None) else math.nan
            rec[f"{m}_volume_ml"] = vol if vol is not None else math.nan
            rec[f"{m}_error_ml"] = err
            rec[f"{m}_rel_error_pct"] = 100.0 * err / true if true else math.nan
            for k in ("chamfer_mm", "precision", "recall", "fscore"):
                rec[f"{m}_{k}"] = r.get(k, math.nan)
            for s in (*STAGES, "total"):
                rec[f"{m}_{s}_ms"] = r.get(f"{s}_ms", math.nan)
            rec[f"{m}_n_queries"] = r.get("n_queries", 0)
            rec[f"{m}_status"] = r["status"]
            rec[f"{m}_reason"] = r.get("reason", "")
        records.append(rec)
    return pd.DataFrame.from_records(records)
