"""What the viewer shares between its browser clients: the dataset and the parts that each do one job.

- :class:`~corepp_viewer.registry.ModelRegistry`: the completers, loaded once;
- :class:`~corepp_viewer.frames.FrameCache`: pixels, ground truth and completions of frames;
- :class:`~corepp_viewer.interpolation.Interpolation`: the latent line between two tubers;
- :class:`~corepp_viewer.results.ResultsTable`: the long result rows (replaced, never mutated, as they grow);
- :class:`~corepp_viewer.evaluation.EvaluationJob`: the background evaluation, which reports on a bus of its
  own (:attr:`SharedState.job_reports`) that the state listens to and applies;
- :class:`~corepp_viewer.events.EventBus`: tells the sessions when any of it changed.

:class:`SharedState` holds them together with the selected tubers and the status line; each browser client
has its own selection on top (:mod:`corepp_viewer.session`).
"""

from __future__ import annotations

import sys
import threading
from pathlib import Path
from typing import Any, cast

import numpy as np
import pandas as pd

from corepp.data import Dataset, Split
from corepp.errors import CoreppError
from corepp.records import Frame, Tuber
from corepp_viewer import results as rs
from corepp_viewer.config import ViewerConfig
from corepp_viewer.evaluation import EvaluationJob
from corepp_viewer.events import Event, EventBus, JobReport, NewRows, Problem, Progress, Stopped
from corepp_viewer.frames import FrameCache
from corepp_viewer.interpolation import Interpolation
from corepp_viewer.reference import Reference, read_comparison
from corepp_viewer.registry import ModelRegistry


class SharedState:
    """The dataset, its parts and the status line, shared by all clients.

    Args:
        config: The viewer's configuration (split, Chamfer points, bf16 on demand).
        results_dir: The evaluation folder (written / resumed) or ``corepp predict`` output (read only).
    """

    def __init__(self, config: ViewerConfig, *, results_dir: Path) -> None:
        self.config = config
        self.results_dir = Path(results_dir)
        self.predict = rs.is_predict_output(self.results_dir)
        self.bus: EventBus[Event] = EventBus()
        self.models = ModelRegistry(fast_meshing=config.fast_meshing)
        self.frames = FrameCache(self.models, chamfer_points=config.chamfer_points,
                                 ground_truth=lambda: self.ground_truth, table_metrics=self._table_row)
        self.interpolation = Interpolation(self.models, self.frames, self.tuber)
        self.job_reports: EventBus[JobReport] = EventBus()
        self.job_reports.subscribe(self._on_job_report)
        self.job = EvaluationJob(config, self.results_dir, self.job_reports)
        self.dataset: Dataset | None = None
        self.tubers: list[Tuber] = []
        self.frames_by_name: dict[str, Frame] = {}
        self.frame_index = rs.frame_index([], ground_truth=False)
        self.results: rs.ResultsTable | None = None
        self.reference: Reference | None = None  # published results beside ours (corepp compare's files)
        self.progress = Progress()
        self.error = ""  # the data cannot be opened (fatal for the page)
        self.results_problem = ""  # a results-folder or evaluation problem, in words (not fatal)
        self._lock = threading.Lock()

    def close(self) -> None:
        """Stop the background evaluation (resumable from its rows) and the interpolation prefill."""
        self.job.close()
        self.interpolation.close()

    def start_evaluation(self) -> None:
        """Evaluate the open dataset in the background (:class:`~corepp_viewer.evaluation.EvaluationJob`), from
        the rows already read."""
        assert self.dataset is not None  # the job starts once the dataset is open
        self.job.start(self.dataset.root, self.frame_index, self.results)

    def _on_job_report(self, report: JobReport) -> None:
        """Apply what the background evaluation found: new rows, its status line, a problem, its end."""
        if isinstance(report, NewRows):
            self.set_results(report.table)
        elif isinstance(report, Progress):
            self.set_progress(report.percent, report.text, done=report.done)
        elif isinstance(report, Problem):
            self.say_problem(report.text)
        elif isinstance(report, Stopped):
            self.stop_with(report.text)

    # ------------------------------------------------------------------ status
    def set_progress(self, percent: float, text: str, *, done: bool = False) -> None:
        self.progress = Progress(float(np.clip(percent, 0, 100)), text, done)
        self.bus.emit("progress")

    def say_problem(self, text: str) -> None:
        if text != self.results_problem:
            self.results_problem = text
            self.bus.emit("progress")

    def stop_with(self, text: str) -> None:
        """End the background work with ``text`` on the page and the console (the rows so far stay shown)."""
        print(f"corepp-viewer: note: {text}", file=sys.stderr, flush=True)
        self.results_problem = text
        self.set_progress(self.progress.percent, f"{text}. {self.have_text()}", done=True)

    def have_text(self) -> str:
        """What the page can show now, in words (after a problem, or with the evaluation off)."""
        done = self.frames_evaluated()
        if done:
            return (f"Showing the results of {done} of {len(self.frames_by_name)} frames; other frames are "
                    "completed on demand when picked.")
        return "Frames are completed on demand when picked."

    # ------------------------------------------------------------------ dataset
    def set_dataset(self, dataset: Dataset) -> None:
        """Show ``dataset``'s tubers: the configured split's, or those a predict output has rows for."""
        if self.predict:
            ids = self._predicted_ids()
            tubers = [t for t in dataset.tubers() if t.frames and t.tuber_id in ids]
            what = f"tubers of {self.results_dir / rs.PREDICT_FRAMES}"
        else:
            # tubers() checks the split and names a typo (the option is free text, not a choice).
            tubers = [t for t in dataset.tubers(split=cast(Split, self.config.split), season=self.config.season)
                      if t.frames]
            what = f"{self.config.split!r} tubers with frames" + (f" of {self.config.season}" if self.config.season
                                                                  else "")
        if not tubers:
            raise CoreppError(f"no {what}", path=dataset.root)
        with self._lock:
            self.tubers = tubers
            self.frames_by_name = {f.name: f for t in tubers for f in t.frames}
            self.frame_index = rs.frame_index(tubers, ground_truth=not self.predict)
        self.results = self.read_predict_rows() if self.predict else self.read_evaluation_rows()
        if not self.predict:
            try:
                self.reference = read_comparison(self.results_dir)
            except (OSError, ValueError, KeyError) as err:
                self.say_problem(f"cannot read the comparison in {self.results_dir} ({type(err).__name__}: {err})")
        self.dataset = dataset  # last: ``ready`` means the rows on disk are read too
        self.bus.emit("dataset")

    @property
    def ready(self) -> bool:
        return self.dataset is not None

    @property
    def ground_truth(self) -> bool:
        """Whether ground truth is shown: not for a predict output, nor for tubers without a true volume."""
        return not self.predict and any(t.volume_ml is not None for t in self.tubers)

    def tuber(self, tuber_id: str) -> Tuber:
        for t in self.tubers:
            if t.tuber_id == tuber_id:
                return t
        raise CoreppError(f"unknown tuber {tuber_id!r}")

    def cultivars(self) -> list[str]:
        return sorted({t.cultivar for t in self.tubers if t.cultivar})

    def up_vector(self) -> np.ndarray:
        """The mesh frame's "up" for display: towards the camera of the first frame with a known pose.

        A top-view camera sees the tuber's upper side; showing that side on top makes the partial cloud sit
        where one expects it. Without poses (real recordings) the canonical frame's +z is used.
        """
        for t in self.tubers:
            for f in t.frames:
                if f.pose_mesh_to_camera is not None:
                    pose = t.pose_canonical_to_camera(f)  # the meshes shown are in the canonical GT frame
                    assert pose is not None  # the frame has a pose (checked above)
                    towards_camera = -pose[:3, :3].T @ [0.0, 0.0, 1.0]
                    axis = int(np.argmax(np.abs(towards_camera)))
                    up = np.zeros(3)
                    up[axis] = np.sign(towards_camera[axis])
                    return up
        return np.array([0.0, 0.0, 1.0])

    # ------------------------------------------------------------------ results
    def set_results(self, table: rs.ResultsTable | None) -> None:
        """Show ``table`` (a new snapshot) on every page."""
        self.results = table
        self.bus.emit("table")

    @property
    def rows_read(self) -> int:
        return 0 if self.results is None else self.results.n_rows

    def frames_evaluated(self) -> int:
        """Frames with a CoRe++ row so far."""
        return 0 if self.results is None else self.results.frames_evaluated()

    def results_complete(self) -> bool:
        return self.results is not None and (self.predict or self.results.covers(rs.TABLE_METHODS))

    def shown_methods(self) -> tuple[str, ...]:
        """The methods the pages show: every table method for an evaluation (completed on demand where there
        is no row yet), only a prediction's own methods for a ``corepp predict`` output (nothing else is
        computed for it, so its readout does not mix predicted and computed-now numbers)."""
        table = self.results
        if self.predict and table is not None:
            return tuple(m for m in rs.TABLE_METHODS if m in table.methods) or rs.TABLE_METHODS
        return rs.TABLE_METHODS

    def tuber_summary(self) -> pd.DataFrame:
        return rs.tuber_summary(self.tubers, self.results)

    def _table_row(self, frame: str, method: str) -> dict[str, Any] | None:
        table = self.results
        return None if table is None else table.row(frame, method)

    def read_evaluation_rows(self) -> rs.ResultsTable | None:
        """The table of ``rows.jsonl``'s complete rows (None when there are none; a problem reading it is
        said on the page)."""
        try:
            return rs.read_evaluation_rows(self.results_dir, self.frame_index)
        except OSError as err:
            self.say_problem(f"cannot read {self.results_dir / rs.ROWS_FILE} ({err.strerror or 'unreadable'})")
            return None

    def read_predict_rows(self) -> rs.ResultsTable | None:
        try:
            return rs.read_predict_output(self.results_dir, self.frame_index)
        except (OSError, ValueError) as err:
            self.say_problem(f"cannot read the predict output {self.results_dir} ({type(err).__name__}: {err})")
            return None

    def _predicted_ids(self) -> set[str]:
        try:
            return rs.predicted_tuber_ids(self.results_dir)
        except (OSError, ValueError, KeyError) as err:
            raise CoreppError(f"{self.results_dir / rs.PREDICT_FRAMES}: cannot read its tuber_id column "
                              f"({type(err).__name__}: {err})") from err
