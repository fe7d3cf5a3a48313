"""The background evaluation: ``corepp evaluate`` in a child process, followed through its ``rows.jsonl``.

A child at ``nice 10`` with one torch thread keeps the page responsive: a frame a user asks for is completed
in the viewer's process at normal priority while the table fills in behind it. A monitor re-reads the rows
every second and publishes a new results table when they grew, so sorting by error and the region chart
improve as results come in. The run is resumable: a restart (of the viewer, after a kill) continues from the
rows on disk. Whatever goes wrong (a read-only folder, a child that dies) is said on the page in words and
the page keeps serving what it has; raw library messages go to the console only.

The job knows only what it is given (the viewer's settings, the results folder, the dataset's root and frames,
the rows already shown) and tells what it finds on an :class:`~corepp_viewer.events.EventBus` of
:data:`~corepp_viewer.events.JobReport` messages; :class:`~corepp_viewer.state.SharedState` listens and
applies them, so the state depends on the job and never the other way round.
"""

from __future__ import annotations

import ctypes
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time
import traceback
from pathlib import Path
from typing import cast

import pandas as pd

from corepp.cli_config import to_argv
from corepp.complete import Method
from corepp.evaluate import EvaluateConfig
from corepp.outdir import owner_problem
from corepp_viewer.config import ViewerConfig
from corepp_viewer.events import EventBus, JobReport, NewRows, Problem, Progress, Stopped
from corepp_viewer.results import ROWS_FILE, TABLE_METHODS, ResultsTable, read_evaluation_rows

POLL_S = 1.0


def last_error_line(log_path: Path) -> str:
    """The log's last line when it is one of corepp's one-line errors ("error: ..."), else "" (a traceback's
    last line is a raw library message: the page points to the log instead)."""
    try:
        lines = [ln.strip() for ln in log_path.read_text(errors="replace").splitlines() if ln.strip()]
    except OSError:
        return ""
    m = re.match(r"(?:corepp [\w-]+: )?error: (.+)", lines[-1]) if lines else None
    return m.group(1)[:300] if m else ""


def _die_with_parent() -> None:
    """In the evaluation child (Linux): get SIGTERM when the viewer dies, even by SIGKILL (no orphans)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass


def repair_rows_file(rows_path: Path) -> None:
    """Cut a last line left incomplete by a killed run, so the resumed run appends on a fresh line (the cut
    row is recomputed; the complete rows stay as they are)."""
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


class EvaluationJob:
    """Runs, follows and stops the background evaluation of one dataset, reporting on ``reports``.

    Args:
        config: The viewer's settings (split, split file, season, Chamfer points of the child).
        results_dir: The evaluation folder the child writes (``rows.jsonl``) and the job follows.
        reports: Where :class:`~corepp_viewer.events.Progress`, :class:`~corepp_viewer.events.NewRows`,
            :class:`~corepp_viewer.events.Stopped` and :class:`~corepp_viewer.events.Problem` go.

    Attributes:
        proc: The child process (None before it starts).
    """

    def __init__(self, config: ViewerConfig, results_dir: Path, reports: EventBus[JobReport]) -> None:
        self.config = config
        self.results_dir = Path(results_dir)
        self.reports = reports
        self.proc: subprocess.Popen | None = None
        self._closing = False

    def command(self, data_root: Path) -> list[str]:
        """The child process that fills ``rows.jsonl`` (``corepp evaluate``, resumable; tests swap it). Its
        settings are an :class:`corepp.evaluate.EvaluateConfig`, said by :func:`corepp.cli_config.to_argv`, so
        the child runs exactly the config built here."""
        cfg = self.config
        selection = [*(["--split-file", str(cfg.split_file)] if cfg.split_file else []),
                     *(["--season", cfg.season] if cfg.season else [])]
        config = EvaluateConfig(methods=cast("tuple[Method, ...]", TABLE_METHODS), chamfer_points=cfg.chamfer_points)
        return [sys.executable, "-m", "corepp.cli", "evaluate", "--data", str(data_root), "--split",
                cfg.split, *selection, "--out", str(self.results_dir), *to_argv(config)]

    def writable_problem(self) -> str | None:
        """Why the evaluation cannot write into the results folder (None when it can)."""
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

    def start(self, data_root: Path, frames: pd.DataFrame, table: ResultsTable | None) -> threading.Thread:
        """Evaluate the dataset at ``data_root`` and follow it on a background thread.

        Args:
            data_root: The dataset folder the child evaluates.
            frames: Its frame index (:func:`~corepp_viewer.results.frame_index`): the frames to evaluate, and
                what the rows are joined with.
            table: The rows already shown (read from the folder), or None.
        """
        thread = threading.Thread(target=self._run_guarded, args=(data_root, frames, table), name="corepp-evaluate",
                                  daemon=True)
        thread.start()
        return thread

    def close(self) -> None:
        """Stop the child (its rows stay on disk: a restart resumes them)."""
        self._closing = True
        proc = self.proc
        if proc is not None and proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(10)
            except subprocess.TimeoutExpired:
                proc.kill()

    def finished(self) -> bool:
        return self.proc is not None and self.proc.poll() is not None

    def _run_guarded(self, data_root: Path, frames: pd.DataFrame, table: ResultsTable | None) -> None:
        try:
            self._run(data_root, frames, table)
        except Exception as err:  # noqa: BLE001 - the page must show the problem and keep serving
            traceback.print_exc()
            self.reports.emit(Stopped(f"the background evaluation stopped unexpectedly ({type(err).__name__}); "
                                      "see the console"))

    def _run(self, data_root: Path, frames: pd.DataFrame, table: ResultsTable | None) -> None:
        say = self.reports.emit
        if table is not None and table.covers(TABLE_METHODS):
            say(Progress(100, "results ready", done=True))
            return
        n_frames = len(frames)
        total = n_frames * len(TABLE_METHODS)
        owner = owner_problem(self.results_dir, "evaluate")  # a predict output is not ours to evaluate into
        if owner:
            say(Stopped(f"Not evaluating in the background: {owner}"))
            return
        problem = self.writable_problem()
        if problem is not None:
            say(Stopped(f"Not evaluating in the background: {problem}"))
            return
        repair_rows_file(self.results_dir / ROWS_FILE)
        log_path = self.results_dir / "evaluate.log"
        env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1"}
        rows_read, done = (0, 0) if table is None else (table.n_rows, table.frames_evaluated())
        say(Progress(100 * min(rows_read, total) / total, resume_text(done, n_frames)))
        try:
            log = log_path.open("a")
        except OSError as err:
            say(Stopped(f"Not evaluating in the background: cannot write {log_path} ({err.strerror or err})"))
            return
        with log:
            try:
                self.proc = subprocess.Popen(self.command(data_root), stdout=log, stderr=subprocess.STDOUT, env=env,
                                             preexec_fn=_die_with_parent)
            except OSError as err:
                say(Stopped(f"the background evaluation could not start ({err.strerror or err})"))
                return
            try:
                os.setpriority(os.PRIO_PROCESS, self.proc.pid, 10)
            except (OSError, AttributeError):
                pass
            table = self._follow(frames, table)
        code = self.proc.returncode
        if code != 0:
            if self._closing:
                return
            how = f"was killed (signal {-code})" if code < 0 else f"failed (exit {code})"
            last = last_error_line(log_path)
            say(Stopped(f"The background evaluation {how}" + (f": {last}" if last else "") +
                        f"; the rows so far are kept in {self.results_dir} and a restart resumes them "
                        f"(log: {log_path})"))
            return
        if table is None or not table.covers(TABLE_METHODS):
            say(Stopped(f"the evaluation finished but {self.results_dir / ROWS_FILE} lacks rows (see {log_path})"))
            return
        say(Progress(100, f"results ready: {n_frames} frames ({self.results_dir})", done=True))

    def _follow(self, frames: pd.DataFrame, table: ResultsTable | None) -> ResultsTable | None:
        """Report the rows every :data:`POLL_S` while they grow, until the child exits (then once more); returns
        the last table read."""
        n_frames = len(frames)
        total = n_frames * len(TABLE_METHODS)
        seen = 0 if table is None else table.n_rows
        proc = self.proc
        assert proc is not None  # followed only after the child started
        while True:
            finished = proc.poll() is not None
            try:
                new = read_evaluation_rows(self.results_dir, frames)
            except OSError as err:
                self.reports.emit(Problem(f"cannot read {self.results_dir / ROWS_FILE} "
                                          f"({err.strerror or 'unreadable'})"))
                new = None
            if new is not None and new.n_rows != seen:
                table, seen = new, new.n_rows
                self.reports.emit(NewRows(table))
                self.reports.emit(Progress(100 * min(seen, total) / total, f"evaluating in the background: "
                                           f"{table.frames_evaluated()} of {n_frames} frames (results table: "
                                           f"{self.results_dir})"))
            if finished:
                return table
            time.sleep(POLL_S)


def resume_text(done: int, n_frames: int) -> str:
    """The status line as the background evaluation starts: a resumed one says how many frames it already has
    (its rows are shown at once) and how many are left."""
    if done:
        return (f"resuming the evaluation in the background: {done} of {n_frames} frames already done, "
                f"{n_frames - done} to go (pick any frame meanwhile: it is completed on demand)")
    return f"evaluating {n_frames} frames in the background (pick any frame meanwhile: it is completed on demand)"
