"""State the viewer shares between its browser clients: the dataset, the models, caches and the results table.

Every browser client has its own selection (:mod:`corepp_viewer.panels`), but the expensive things are made
once and shared here: the completers (one per method, loaded lazily), completed frames, loaded frames and
ground-truth meshes. Each cache sits behind a lock, and each (frame, method) completion is computed once even
when two clients ask for it at the same time (a per-key lock; the second caller waits for the first).

The evaluation table is computed by :func:`corepp.evaluate.evaluate` in a background thread (resumable
through its ``rows.jsonl``); while it runs, a monitor thread rebuilds a partial table from the rows written so
far, so sorting by error and the region chart improve as results come in.
"""

from __future__ import annotations

import json
import math
import threading
import time
import traceback
from collections import OrderedDict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Generic, Hashable, TypeVar

import numpy as np
import pandas as pd

from corepp.errors import CoreppError
from corepp.records import Frame, FrameImages, Tuber

K = TypeVar("K", bound=Hashable)
V = TypeVar("V")

NEURAL_METHODS: tuple[str, ...] = ("core", "corepp")
TABLE_METHODS: tuple[str, ...] = ("corepp", "core", "linear")
METHOD_TITLES: dict[str, str] = {"corepp": "CoRe++", "core": "CoRe", "linear": "Linear regression"}


def unexpected(err: BaseException, doing: str) -> str:
    """Words for the page about an error that is not one of ours (a bug): the details go to the console,
    never a raw library message to the page."""
    if isinstance(err, OSError) and err.strerror:
        where = f"{err.filename}: " if err.filename else ""
        return f"{doing} failed: {where}{err.strerror}"
    traceback.print_exception(type(err), err, err.__traceback__)
    return f"{doing} failed unexpectedly ({type(err).__name__}; details on the console)"


def _last_error_line(log_path: Path) -> str:
    """The evaluation log's last line when it is one of corepp's one-line errors ("error: ..."), else ""
    (a traceback's last line is a raw library message: the page points to the log instead)."""
    try:
        lines = [ln.strip() for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    import re

    m = re.match(r"(?:corepp [\w-]+: )?error: (.+)", lines[-1]) if lines else None
    return m.group(1)[:300] if m else ""


def _die_with_parent() -> None:
    """In the evaluation child (Linux): get SIGTERM when the viewer dies, even by SIGKILL (no orphans)."""
    try:
        import ctypes
        import signal

        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


class LruCache(Generic[K, V]):
    """A small thread-safe LRU cache whose values are computed once per key (concurrent callers wait).

    Args:
        max_items: Entries kept; the least recently used is dropped beyond that.
    """

    def __init__(self, max_items: int) -> None:
        self.max_items = max_items
        self._items: OrderedDict[K, V] = OrderedDict()
        self._lock = threading.Lock()
        self._key_locks: dict[K, threading.Lock] = {}

    def get(self, key: K, compute: Callable[[], V]) -> V:
        with self._lock:
            if key in self._items:
                self._items.move_to_end(key)
                return self._items[key]
            key_lock = self._key_locks.setdefault(key, threading.Lock())
        with key_lock:
            with self._lock:
                if key in self._items:
                    return self._items[key]
            value = compute()
            with self._lock:
                self._items[key] = value
                while len(self._items) > self.max_items:
                    self._items.popitem(last=False)
                self._key_locks.pop(key, None)
            return value

    def peek(self, key: K) -> V | None:
        with self._lock:
            return self._items.get(key)

    def __len__(self) -> int:
        with self._lock:
            return len(self._items)


class LatestWorker:
    """Runs ``fn(value)`` on a background thread for the newest submitted value only (no backlog).

    A slider sends many values while it is dragged; each one replaces the pending one, so the worker
    always works on what the user asks for now, and finishes with the last value.
    """

    def __init__(self, fn: Callable[[Any], None], *, name: str = "latest-worker") -> None:
        self._fn = fn
        self._cond = threading.Condition()
        self._pending: list[Any] = []
        self._busy = False
        self._closed = False
        self.errors: list[str] = []
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, value: Any) -> None:
        with self._cond:
            self._pending = [value]
            self._cond.notify_all()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._pending and not self._closed:
                    self._cond.wait()
                if self._closed:
                    return
                value = self._pending.pop()
                self._busy = True
            try:
                self._fn(value)
            except Exception:  # noqa: BLE001 - a worker must survive one bad request
                self.errors.append(traceback.format_exc())
            finally:
                with self._cond:
                    self._busy = False
                    self._cond.notify_all()

    def wait_idle(self, timeout_s: float = 60.0) -> bool:
        """Block until nothing is pending or running (True), or the timeout passed (False)."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._pending or self._busy:
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(left)
        return True

    def close(self, *, join_timeout_s: float = 0.0) -> None:
        """Stop after the current request (waiting up to ``join_timeout_s`` for it to finish)."""
        with self._cond:
            self._closed = True
            self._pending = []
            self._cond.notify_all()
        if join_timeout_s > 0 and self._thread is not threading.current_thread():
            self._thread.join(join_timeout_s)


@dataclass
class FrameResult:
    """One method's result on one frame, as the viewer shows it.

    Attributes:
        method: ``corepp``, ``core`` or ``linear``.
        status: ``ok`` / ``failed``.
        reason: Failure reason or warnings.
        volume_ml: Predicted volume or None.
        mesh: The completion (trimesh, metres, canonical frame) or None.
        latent: The latent or None.
        timings_ms: Stage timings.
        metrics: chamfer_mm, precision, recall, fscore (NaN when unknown).
        source: ``table`` (from the evaluation results) or ``live`` (computed in the viewer).
    """

    method: str
    status: str = "failed"
    reason: str = ""
    volume_ml: float | None = None
    mesh: object | None = None
    latent: np.ndarray | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=dict)
    vertex_distance_mm: np.ndarray | None = None
    source: str = "live"


@dataclass
class Progress:
    """What the background job is doing: ``percent`` 0-100 and a status line."""

    percent: float = 0.0
    text: str = "starting"
    done: bool = False


class SharedState:
    """Dataset, models, caches and the evaluation table shared by all clients.

    Args:
        split: The split shown (``test``).
        results_dir: Where the evaluation is written / resumed.
        chamfer_points: Points sampled on a predicted mesh for Chamfer/F-score (viewer: 100k, not the
            reference's 1M, to keep the background evaluation short).
        evaluate: Run the evaluation in the background (tests switch it off).
        fast_meshing: Complete frames on demand with bf16 where native (quicker pages; the results table keeps
            the evaluation's float32 numbers). Every mesh uses the library's default mesher (``star``: about
            550 decoder queries per shape, exact to a fraction of a per cent), as the evaluation does.
    """

    def __init__(self, *, split: str = "test", results_dir: Path, chamfer_points: int = 100_000,
                 evaluate: bool = True, fast_meshing: bool = False) -> None:
        self.split = split
        self.results_dir = Path(results_dir)
        self.chamfer_points = chamfer_points
        self.run_evaluation = evaluate
        self.fast_meshing = fast_meshing
        self.dataset = None
        self.tubers: list[Tuber] = []
        self.frames_by_name: dict[str, Frame] = {}
        self.table: pd.DataFrame | None = None
        self.progress = Progress()
        self.error: str = ""
        self.results_problem: str = ""  # a results-folder or evaluation problem, in words (not fatal)
        self.rows_read = 0  # distinct (frame, method) rows in the table so far
        self.table_complete = False  # the finished table of every frame (nothing left to evaluate)
        self._closing = False
        self._region_cache: tuple[pd.DataFrame, dict[str, pd.DataFrame] | None] | None = None
        self._lock = threading.RLock()
        self._listeners: list[Callable[[str], None]] = []
        self._eval_proc = None
        self._completers: dict[str, object] = {}
        self._completer_errors: dict[str, str] = {}
        self._completer_lock = threading.Lock()
        self.images: LruCache[str, FrameImages] = LruCache(64)
        self.preprocessed: LruCache[tuple[str, str], object] = LruCache(64)
        self.results: LruCache[tuple[str, str], FrameResult] = LruCache(256)
        self.meshes: LruCache[str, object] = LruCache(64)
        self.gt_points_cache: LruCache[str, np.ndarray] = LruCache(64)
        self.latents: LruCache[str, np.ndarray] = LruCache(256)
        # Interpolation meshes by (tuber a, tuber b, t in hundredths): the slider's step is 0.01, so once a
        # pair is prefilled every slider position is a cache hit.
        self.latent_meshes: LruCache[tuple[str, str, int], tuple[object | None, float | None, str]] = LruCache(1024)
        self._prefill_pair: tuple[str, str] | None = None
        self._prefill = LatestWorker(self._prefill_line, name="latent-prefill")

    def close(self) -> None:
        """Stop the background evaluation (resumable from its rows) and the interpolation prefill."""
        self._closing = True
        proc = self._eval_proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except Exception:  # noqa: BLE001
                proc.kill()
        self._prefill_pair = None
        self._prefill.close(join_timeout_s=10.0)

    # ------------------------------------------------------------------ listeners
    def subscribe(self, fn: Callable[[str], None]) -> None:
        """Call ``fn(event)`` on ``"dataset"`` (data ready), ``"table"`` (results grew), ``"progress"``."""
        with self._lock:
            self._listeners.append(fn)

    def unsubscribe(self, fn: Callable[[str], None]) -> None:
        with self._lock:
            if fn in self._listeners:
                self._listeners.remove(fn)

    def _emit(self, event: str) -> None:
        with self._lock:
            listeners = list(self._listeners)
        for fn in listeners:
            try:
                fn(event)
            except Exception:  # noqa: BLE001 - one broken client must not stop the others
                traceback.print_exc()

    def set_progress(self, percent: float, text: str, *, done: bool = False) -> None:
        self.progress = Progress(float(np.clip(percent, 0, 100)), text, done)
        self._emit("progress")

    # ------------------------------------------------------------------ dataset
    def set_dataset(self, dataset) -> None:
        """Use ``dataset``'s ``split`` tubers (those with a ground-truth volume)."""
        tubers = [t for t in dataset.tubers(split=self.split) if t.frames]
        if not tubers:
            raise CoreppError(f"no {self.split!r} tubers with frames", path=dataset.root)
        with self._lock:
            self.dataset = dataset
            self.tubers = tubers
            self.frames_by_name = {f.name: f for t in tubers for f in t.frames}
        self._load_table_from_disk()
        self._emit("dataset")

    @property
    def ready(self) -> bool:
        return self.dataset is not None

    def tuber(self, tuber_id: str) -> Tuber:
        for t in self.tubers:
            if t.tuber_id == tuber_id:
                return t
        raise CoreppError(f"unknown tuber {tuber_id!r}")

    def up_vector(self) -> np.ndarray:
        """The mesh frame's "up" for display: towards the camera of the first frame with a known pose.

        A top-view camera sees the tuber's upper side; showing that side on top makes the partial cloud sit
        where one expects it. Without poses (real recordings) the canonical frame's +z is used.
        """
        for t in self.tubers:
            for f in t.frames:
                if f.pose_mesh_to_camera is not None:
                    pose = t.pose_canonical_to_camera(f)  # the meshes shown are in the canonical GT frame
                    towards_camera = -pose[:3, :3].T @ [0.0, 0.0, 1.0]
                    axis = int(np.argmax(np.abs(towards_camera)))
                    up = np.zeros(3)
                    up[axis] = np.sign(towards_camera[axis])
                    return up
        return np.array([0.0, 0.0, 1.0])

    def cultivars(self) -> list[str]:
        return sorted({t.cultivar for t in self.tubers if t.cultivar})

    # ------------------------------------------------------------------ models
    def completer(self, method: str, *, interactive: bool = False):
        """The shared :class:`corepp.complete.Completer` of ``method`` (loaded on first use).

        ``interactive=True`` gives the CoRe++ decoder under bf16 for the latent slider.

        Raises:
            CoreppError: The weights are missing or broken (the message is remembered and repeated).
        """
        from corepp.complete import Completer, CompleterConfig

        key = f"{method}:interactive" if interactive else method
        with self._completer_lock:
            if key in self._completers:
                return self._completers[key]
            if key in self._completer_errors:
                raise CoreppError(self._completer_errors[key])
            # bf16 only where this machine computes it natively: emulated bf16 is slower than float32.
            dtype = "auto" if (interactive or self.fast_meshing) else "float32"
            config = CompleterConfig(method="corepp" if interactive else method, dtype=dtype)  # type: ignore[arg-type]
            try:
                completer = Completer(config)
            except CoreppError as err:
                self._completer_errors[key] = f"cannot load the {method} model: {err}"
                raise CoreppError(self._completer_errors[key]) from err
            self._completers[key] = completer
            return completer

    # ------------------------------------------------------------------ per-frame data
    def frame_images(self, frame: Frame) -> FrameImages:
        return self.images.get(frame.name, frame.load)

    def preprocess(self, frame: Frame, variant: str = "corepp"):
        """The frame's preprocessed network input (with the CoRe++ model's config when it loads)."""
        from corepp.preprocess import PreprocessConfig, preprocess_frame

        def compute():
            try:
                config = self.completer(variant).preprocess_config
            except CoreppError:
                config = PreprocessConfig(variant=variant)  # type: ignore[arg-type]
            im = self.frame_images(frame)
            return preprocess_frame(im.rgb, im.depth_mm, im.mask, config=config)

        return self.preprocessed.get((frame.name, variant), compute)

    def gt_mesh(self, tuber: Tuber):
        return self.meshes.get(tuber.tuber_id, tuber.load_mesh)

    def gt_points(self, tuber: Tuber) -> np.ndarray:
        return self.gt_points_cache.get(tuber.tuber_id, tuber.load_gt_points)

    def partial_cloud(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        """The frame's partial cloud in the camera frame (metres) with its RGB colours (uint8)."""
        from corepp.camera import depth_to_points
        from corepp.data import load_partial_cloud

        if frame.pcd_path is not None and Path(frame.pcd_path).is_file():
            points, colors = load_partial_cloud(frame.pcd_path)
        else:
            im = self.frame_images(frame)
            points, colors = depth_to_points(im.depth_mm, frame.intrinsics, im.mask, im.rgb)
        if colors is None:
            colors = np.full((len(points), 3), 0.6)
        colors = np.asarray(colors)
        if colors.dtype != np.uint8:
            colors = (np.clip(colors, 0, 1) * 255).astype(np.uint8)
        return np.asarray(points), colors

    def result(self, frame: Frame, method: str) -> FrameResult:
        """``method`` on ``frame``: completed live (cached), with metrics from the table when it has them."""
        return self.results.get((frame.name, method), lambda: self._compute_result(frame, method))

    def _compute_result(self, frame: Frame, method: str) -> FrameResult:
        from corepp.metrics import surface_metrics

        from corepp_viewer.scene import vertex_distances_mm

        res = FrameResult(method=method)
        try:
            c = self.completer(method).complete(frame)
        except CoreppError as err:
            res.reason = str(err)
            return res
        except Exception as err:  # noqa: BLE001 - the page shows the reason instead of crashing
            res.reason = unexpected(err, f"completing {frame.name} with {method}")
            return res
        res.status, res.reason, res.volume_ml = c.status, c.reason, c.volume_ml
        res.mesh, res.latent, res.timings_ms = c.mesh, c.latent, dict(c.timings_ms)
        res.metrics = {k: math.nan for k in ("chamfer_mm", "precision", "recall", "fscore")}
        if c.ok and c.mesh is not None:
            tuber = self.tuber(frame.tuber_id)
            try:
                gt = self.gt_points(tuber)
                res.vertex_distance_mm = vertex_distances_mm(np.asarray(c.mesh.vertices), gt)
                row = self.table_row(frame, method)
                if row is not None and math.isfinite(row.get("chamfer_mm", math.nan)):
                    res.metrics = {k: row[k] for k in res.metrics}
                    res.source = "table"
                else:
                    sm = surface_metrics(c.mesh, gt, n_pred_points=self.chamfer_points, threshold_mm=5.0, seed=0)
                    res.metrics = {"chamfer_mm": sm.chamfer_mm, "precision": sm.precision, "recall": sm.recall,
                                   "fscore": sm.fscore}
            except CoreppError as err:
                res.reason = (res.reason + "; " if res.reason else "") + f"metrics: {err}"
        return res

    def latent_of_tuber(self, tuber: Tuber) -> np.ndarray:
        """The interpolation endpoint of a tuber: the CoRe++ encoder's latent of its most central frame.

        The ground-truth latents of test tubers are not on disk (only training shapes have optimised
        latents), so the encoder's latent of the frame nearest the image centre stands in for them.
        """
        from corepp.models import encode

        def compute() -> np.ndarray:
            completer = self.completer("corepp")
            centre = tuber.frames[0].intrinsics.height / 2
            frame = min(tuber.frames, key=lambda f: abs(f.vertical_px - centre))
            pre = self.preprocess(frame, "corepp")
            return np.asarray(encode(completer.encoder, pre.tensor[None].astype(np.float32), batch=1)[0], np.float32)

        return self.latents.get(tuber.tuber_id, compute)

    def decode_interactive(self, latent: np.ndarray) -> tuple[object | None, float | None, str]:
        """Mesh a latent fast (the default star mesher; bf16 where native) for the interpolation slider."""
        decoded = self.completer("corepp", interactive=True).decode(latent)
        return decoded.mesh, decoded.volume_ml, decoded.reason

    def interpolation_mesh(self, a: str, b: str, t: float) -> tuple[object | None, float | None, str]:
        """The mesh, volume and failure reason at ``t`` (rounded to 0.01) between tubers ``a`` and ``b``."""
        from corepp.interpolate import latent_at

        step = int(round(float(np.clip(t, 0, 1)) * 100))

        def compute():
            za, zb = self.latent_of_tuber(self.tuber(a)), self.latent_of_tuber(self.tuber(b))
            return self.decode_interactive(latent_at(za, zb, step / 100))

        return self.latent_meshes.get((a, b, step), compute)

    def prefill_interpolation(self, a: str, b: str) -> None:
        """Mesh the line between ``a`` and ``b`` in the background: the paper's 7 stops first, then every
        0.01 (a newer pair interrupts an older one)."""
        self._prefill_pair = (a, b)
        self._prefill.submit((a, b))

    def _prefill_line(self, pair: tuple[str, str]) -> None:
        stops = [round(100 * k / 6) for k in range(7)]
        order = stops + [s for s in range(101) if s not in stops]
        for step in order:
            if self._prefill_pair != pair:
                return
            try:
                self.interpolation_mesh(pair[0], pair[1], step / 100)
            except CoreppError:
                return

    # ------------------------------------------------------------------ results table
    def table_row(self, frame: Frame, method: str) -> dict[str, Any] | None:
        """The results-table metrics of ``method`` on ``frame`` (None when not evaluated yet)."""
        table = self.table
        if table is None or f"{method}_status" not in table:
            return None
        rows = table[table["frame"] == frame.name]
        if rows.empty or rows.iloc[0][f"{method}_status"] == "skipped":
            return None
        r = rows.iloc[0]
        out = {"status": r[f"{method}_status"], "reason": r.get(f"{method}_reason", ""),
               "volume_ml": r.get(f"{method}_volume_ml", math.nan), "true_volume_ml": r["true_volume_ml"],
               "error_ml": r.get(f"{method}_error_ml", math.nan)}
        for k in ("chamfer_mm", "precision", "recall", "fscore", "preprocess_ms", "encoder_ms", "decoder_ms",
                  "meshing_ms", "volume_ms", "total_ms"):
            out[k] = float(r.get(f"{method}_{k}", math.nan))
        return out

    # The results folder. Whatever goes wrong with it (read-only, a file, unreadable rows, a child that dies)
    # is said on the page in words (``results_problem``); the page keeps serving what it has and completes
    # frames on demand. Raw library messages go to the console only.
    def _load_table_from_disk(self) -> None:
        """Use the finished table when it covers every frame, else the rows written so far (a partial or
        interrupted run: every tab shows them, with or without the background evaluation)."""
        path = self.results_dir / "frames.parquet"
        if path.is_file():
            try:
                table = pd.read_parquet(path)
            except Exception as err:  # noqa: BLE001 - a broken table is recomputed (or the rows are used)
                print(f"corepp-viewer: {path}: cannot read ({type(err).__name__}: {err}); using rows.jsonl")
            else:
                if "frame" in table and set(table["frame"]) >= set(self.frames_by_name):
                    self.table, self.table_complete = table, True
                    self.rows_read = len(table) * len(TABLE_METHODS)
                    self.progress = Progress(100.0, f"results loaded from {path}", True)
                    return
        got = self._read_partial_table()
        if got is not None:
            self.table, self.rows_read = got

    def _rows_text(self) -> str | None:
        """rows.jsonl's text (None when there is none); a problem reading it is said on the page."""
        rows_path = self.results_dir / "rows.jsonl"
        try:
            if not rows_path.is_file():
                return None
            return rows_path.read_text(encoding="utf-8", errors="replace")
        except OSError as err:
            self._say_results_problem(f"cannot read {rows_path} ({err.strerror or 'unreadable'})")
            return None

    def _read_partial_table(self) -> tuple[pd.DataFrame, int] | None:
        """The wide table from rows.jsonl's complete lines (a line cut by a kill is skipped), with the number
        of distinct (frame, method) rows; None when there are none."""
        from corepp.evaluate import frame_table

        text = self._rows_text()
        if not text:
            return None
        rows = []
        for line in text.splitlines():
            try:
                row = json.loads(line)
            except json.JSONDecodeError:
                continue
            if isinstance(row, dict) and row.get("frame") in self.frames_by_name and "method" in row \
                    and "status" in row:
                rows.append(row)
        if not rows:
            return None
        frames = [f for t in self.tubers for f in t.frames]
        table = frame_table(frames, {t.tuber_id: t for t in self.tubers}, rows, TABLE_METHODS)
        return table, len({(r["frame"], r["method"]) for r in rows})

    def _say_results_problem(self, text: str) -> None:
        if text != self.results_problem:
            self.results_problem = text
            self._emit("progress")

    def results_writable(self) -> str | None:
        """Why the evaluation cannot write into the results folder (None when it can)."""
        import os
        import tempfile

        d = self.results_dir
        try:
            d.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            return f"the results folder {d} cannot be created ({err.strerror or err})"
        if not d.is_dir():
            return f"the results folder {d} is not a folder"
        try:
            fd, probe = tempfile.mkstemp(prefix=".corepp-write-test-", dir=d)
            os.close(fd)
            os.unlink(probe)
        except OSError as err:
            return f"the results folder {d} is not writable ({err.strerror or err})"
        return None

    def _repair_rows_file(self) -> None:
        """Cut a last line left incomplete by a killed run, so the resumed run appends on a fresh line (the
        cut row is recomputed; the complete rows stay as they are)."""
        rows_path = self.results_dir / "rows.jsonl"
        try:
            with rows_path.open("rb+") as fh:
                fh.seek(0, 2)
                size = fh.tell()
                if size == 0:
                    return
                fh.seek(max(0, size - 1))
                if fh.read(1) == b"\n":
                    return
                fh.seek(0)
                data = fh.read()
                fh.truncate(data.rfind(b"\n") + 1)
        except FileNotFoundError:
            return

    def evaluate_in_background(self) -> threading.Thread:
        """Run ``corepp evaluate`` (resumable) in a low-priority child process and follow its rows.

        A child process at ``nice 10`` with one torch thread keeps the page responsive: a frame a user asks
        for is completed in this process at normal priority while the table fills in behind it. A monitor
        rebuilds a partial table from ``rows.jsonl`` every second, so sorting and charts improve as it runs.
        """
        thread = threading.Thread(target=self._evaluate_guarded, name="corepp-evaluate", daemon=True)
        thread.start()
        return thread

    def _evaluate_guarded(self) -> None:
        """:meth:`_evaluate`, with any unexpected failure said on the page instead of killing the thread
        silently (the page's progress would freeze)."""
        try:
            self._evaluate()
        except Exception as err:  # noqa: BLE001 - the page must show the problem and keep serving
            traceback.print_exc()
            self._stop_evaluation_with(f"the background evaluation stopped unexpectedly ({type(err).__name__}); "
                                       "see the console")

    def _stop_evaluation_with(self, text: str) -> None:
        import sys

        print(f"corepp-viewer: note: {text}", file=sys.stderr, flush=True)
        have = self.have_text()
        self.results_problem = text
        self.set_progress(self.progress.percent, f"{text}. {have}", done=True)

    def have_text(self) -> str:
        """What the page can show now, in words (after a problem, or with the evaluation off)."""
        n_frames = len(self.frames_by_name)
        done = self.frames_evaluated()
        if done:
            return (f"Showing the results of {done} of {n_frames} frames; other frames are completed on demand "
                    "when picked.")
        return "Frames are completed on demand when picked."

    def frames_evaluated(self) -> int:
        """Frames with a CoRe++ row in the table so far."""
        table = self.table
        if table is None or "corepp_status" not in table:
            return 0
        return int((table["corepp_status"] != "skipped").sum())

    def evaluation_command(self) -> list[str]:
        """The child process that fills ``rows.jsonl`` (``corepp evaluate``, resumable; tests swap it)."""
        import sys

        return [sys.executable, "-m", "corepp.cli", "evaluate", "--data", str(self.dataset.root), "--split",
                self.split, "--out", str(self.results_dir), "--methods", ",".join(TABLE_METHODS),
                "--chamfer-points", str(self.chamfer_points)]

    def _evaluate(self) -> None:
        import os
        import subprocess

        if self.table_complete:
            self.set_progress(100, "results ready", done=True)
            return
        n_frames = sum(len(t.frames) for t in self.tubers)
        total = n_frames * len(TABLE_METHODS)
        problem = self.results_writable()
        if problem is not None:
            self._stop_evaluation_with(f"Not evaluating in the background: {problem}")
            return
        self._repair_rows_file()
        log_path = self.results_dir / "evaluate.log"
        cmd = self.evaluation_command()
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        self.set_progress(100 * min(self.rows_read, total) / total,
                          f"evaluating {n_frames} frames in the background (pick any frame meanwhile: it is "
                          "completed on demand)")
        try:
            log = log_path.open("a")
        except OSError as err:
            self._stop_evaluation_with(f"Not evaluating in the background: cannot write {log_path} "
                                       f"({err.strerror or err})")
            return
        with log:
            try:
                self._eval_proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env,
                                                   preexec_fn=_die_with_parent)
            except OSError as err:
                self._stop_evaluation_with(f"the background evaluation could not start ({err.strerror or err})")
                return
            try:
                os.setpriority(os.PRIO_PROCESS, self._eval_proc.pid, 10)
            except (OSError, AttributeError):
                pass
            seen = -1
            while True:
                finished = self._eval_proc.poll() is not None
                try:
                    got = self._read_partial_table()
                except Exception:  # noqa: BLE001 - a half-written line; read again next second
                    got = None
                if got is not None and got[1] != seen:
                    with self._lock:
                        self.table, seen = got
                        self.rows_read = seen
                    done = self.frames_evaluated()  # the count the Regions tab shows
                    self.set_progress(100 * min(seen, total) / total, f"evaluating in the background: {done} of "
                                      f"{n_frames} frames (results table: {self.results_dir})")
                    self._emit("table")
                if finished:
                    break
                time.sleep(1.0)
        code = self._eval_proc.returncode
        if code != 0:
            if self._closing:
                return
            how = f"was killed (signal {-code})" if code < 0 else f"failed (exit {code})"
            last = _last_error_line(log_path)
            self._stop_evaluation_with(f"The background evaluation {how}" + (f": {last}" if last else "") +
                                       f"; the rows so far are kept in {self.results_dir} and a restart resumes "
                                       f"them (log: {log_path})")
            return
        try:
            table = pd.read_parquet(self.results_dir / "frames.parquet")
        except Exception as err:  # noqa: BLE001
            print(f"corepp-viewer: {self.results_dir / 'frames.parquet'}: {type(err).__name__}: {err}")
            if self.table is None or self.rows_read < total:
                self._stop_evaluation_with("the evaluation finished but its table cannot be read (see the console)")
                return
            table = self.table  # every row is in rows.jsonl: its table is the whole table
        with self._lock:
            self.table, self.table_complete = table, True
        self.set_progress(100, f"results ready: {len(table)} frames ({self.results_dir})", done=True)
        self._emit("table")

    def region_tables(self) -> dict[str, pd.DataFrame] | None:
        """Bands, size classes and cultivars of the table so far (computed once per table, for all clients).

        A partial table has tubers with no CoRe++ error yet, on which the library's worst-tuber table
        (``summary_tables``' ``idxmax``) fails; the viewer does not show that table, so non-ok rows get a
        neutral error in a copy (those rows' errors are not used by the other tables).

        Returns None when there is no table yet or the tables cannot be made (said on the console).
        """
        from corepp.evaluate import summary_tables

        table = self.table
        if table is None:
            return None
        with self._lock:
            cached = self._region_cache
            if cached is not None and cached[0] is table:
                return cached[1]
        safe = table.copy()
        for m in TABLE_METHODS:
            col, status = f"{m}_error_ml", f"{m}_status"
            if col in safe and status in safe:
                safe.loc[(safe[status] != "ok") & safe[col].isna(), col] = 0.0
        try:
            tables = summary_tables(safe, TABLE_METHODS)
        except Exception as err:  # noqa: BLE001 - never a raw message on the page; the console says it
            print(f"corepp-viewer: region tables: {type(err).__name__}: {err}")
            tables = None
        with self._lock:
            self._region_cache = (table, tables)
        return tables

    # ------------------------------------------------------------------ tuber ordering
    def tuber_summary(self) -> pd.DataFrame:
        """One row per tuber: id, cultivar, true volume, size class, CoRe++ mean |error| (NaN if unknown),
        worst frame (largest |error|, or the most central frame before results exist)."""
        from corepp.evaluate import size_class

        table = self.table
        rows = []
        for t in self.tubers:
            err = math.nan
            worst = ""
            if table is not None and "corepp_error_ml" in table:
                part = table[(table["tuber_id"] == t.tuber_id)]
                errs = part["corepp_error_ml"].abs()
                if errs.notna().any():
                    err = float(errs.mean())
                    worst = str(part.loc[errs.idxmax(), "frame"])
            if not worst:
                centre = t.frames[0].intrinsics.height / 2
                worst = min(t.frames, key=lambda f: abs(f.vertical_px - centre)).name
            rows.append({"tuber_id": t.tuber_id, "cultivar": t.cultivar,
                         "true_volume_ml": t.volume_ml if t.volume_ml is not None else math.nan,
                         "size_class": size_class(t.volume_ml), "abs_error_ml": err, "worst_frame": worst,
                         "n_frames": len(t.frames)})
        return pd.DataFrame(rows)
