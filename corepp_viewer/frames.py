"""Everything the viewer reads or computes for one frame, cached and shared by all clients.

Pixels, the preprocessed network input, ground-truth meshes and points, the partial cloud and each method's
completion (:class:`FrameResult`). Each cache computes a key once even when two clients ask at the same time
(:class:`~corepp_viewer.workers.LruCache`), so two people on the same frame cost one completion.

A neural completion comes twice: first with the star mesher's mesh (:meth:`FrameCache.result`, which every
number comes from), then, made in the background, with the detailed mesh of the same latent
(:meth:`FrameCache.detailed_result`, :mod:`corepp_viewer.detail`): only the mesh and its distance-to-GT colours
differ, its volume and metrics are the star mesher's.
"""

from __future__ import annotations

import math
import traceback
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import trimesh

from corepp.camera import depth_to_points
from corepp.data import load_partial_cloud
from corepp.errors import CoreppError
from corepp.metrics import surface_metrics
from corepp.preprocess import PreprocessConfig, preprocess_frame
from corepp.records import Frame, FrameImages, Tuber
from corepp_viewer.detail import detailed_mesh
from corepp_viewer.registry import ModelRegistry
from corepp_viewer.scene import display_mesh, vertex_distances_to_surface_mm
from corepp_viewer.workers import LruCache

SURFACE_METRICS = ("chamfer_mm", "precision", "recall", "fscore")


def unexpected(err: BaseException, doing: str) -> str:
    """Words for the page about an error that is not one of ours (a bug): the details go to the console,
    never a raw library message to the page."""
    if isinstance(err, OSError) and err.strerror:
        where = f"{err.filename}: " if err.filename else ""
        return f"{doing} failed: {where}{err.strerror}"
    traceback.print_exception(type(err), err, err.__traceback__)
    return f"{doing} failed unexpectedly ({type(err).__name__}; details on the console)"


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
        metrics: chamfer_mm, precision, recall, fscore (NaN when unknown or without ground truth).
        vertex_distance_mm: Each mesh vertex's distance to the ground-truth surface (None without one).
        source: ``table`` (metrics from the results table) or ``live`` (computed in the viewer).
        detail: Whether ``mesh`` is the detailed mesh (:meth:`FrameCache.detailed_result`); False: the star
            mesher's, also where the detailed mesher failed (the reason says so).
    """

    method: str
    status: str = "failed"
    reason: str = ""
    volume_ml: float | None = None
    mesh: trimesh.Trimesh | None = None
    latent: np.ndarray | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    metrics: dict[str, float] = field(default_factory=lambda: {k: math.nan for k in SURFACE_METRICS})
    vertex_distance_mm: np.ndarray | None = None
    source: str = "live"
    detail: bool = False


def refinable(result: FrameResult) -> bool:
    """Whether :meth:`FrameCache.detailed_result` makes a detailed mesh for ``result``: a decoded latent with a
    volume and a star mesh (not linear regression, not a failure)."""
    return result.latent is not None and result.volume_ml is not None and result.mesh is not None


class FrameCache:
    """Per-frame data and completions.

    Args:
        models: The shared completers.
        chamfer_points: Points sampled per predicted mesh for the live Chamfer/F-score.
        ground_truth: Whether ground truth is shown at all (False for a ``corepp predict`` output).
        table_metrics: ``(frame name, method) -> row or None``: surface metrics already in the results table
            are reused instead of being sampled again.
    """

    def __init__(self, models: ModelRegistry, *, chamfer_points: int, ground_truth: Callable[[], bool],
                 table_metrics: Callable[[str, str], dict[str, Any] | None]) -> None:
        self.models = models
        self.chamfer_points = chamfer_points
        self._ground_truth = ground_truth
        self._table_metrics = table_metrics
        self.images: LruCache[str, FrameImages] = LruCache(64)
        self.preprocessed: LruCache[tuple[str, str], Any] = LruCache(64)
        self.results: LruCache[tuple[str, str], FrameResult] = LruCache(256)
        self.detailed: LruCache[tuple[str, str], FrameResult] = LruCache(64)
        self.meshes: LruCache[str, trimesh.Trimesh] = LruCache(64)
        self.display_meshes: LruCache[str, trimesh.Trimesh] = LruCache(64)
        self.gt_points_cache: LruCache[str, np.ndarray] = LruCache(64)

    def frame_images(self, frame: Frame) -> FrameImages:
        return self.images.get(frame.name, frame.load)

    def preprocess(self, frame: Frame, variant: str = "corepp"):
        """The frame's preprocessed network input (with the CoRe++ model's config when it loads)."""

        def compute():
            try:
                config = self.models.completer(variant).preprocess_config
            except CoreppError:
                config = PreprocessConfig(variant=variant)
            im = self.frame_images(frame)
            return preprocess_frame(im.rgb, im.depth_mm, im.mask, config=config)

        return self.preprocessed.get((frame.name, variant), compute)

    def gt_mesh(self, tuber: Tuber) -> trimesh.Trimesh:
        """The ground-truth mesh in the canonical frame.

        Raises:
            CoreppError: No ground truth (or none shown: a predict output).
        """
        if not self._ground_truth():
            raise CoreppError(f"tuber {tuber.tuber_id}: no ground truth is shown for a corepp predict output")
        return self.meshes.get(tuber.tuber_id, tuber.load_mesh)

    def gt_display_mesh(self, tuber: Tuber) -> trimesh.Trimesh:
        """The ground-truth mesh as drawn: :meth:`gt_mesh` decimated to :data:`~corepp_viewer.scene.DISPLAY_MAX_FACES`
        triangles (metrics use the full mesh).

        Raises:
            CoreppError: As :meth:`gt_mesh`.
        """
        full = self.gt_mesh(tuber)
        return self.display_meshes.get(tuber.tuber_id, lambda: display_mesh(full))

    def gt_points(self, tuber: Tuber) -> np.ndarray:
        if not self._ground_truth():
            raise CoreppError(f"tuber {tuber.tuber_id}: no ground truth is shown for a corepp predict output")
        return self.gt_points_cache.get(tuber.tuber_id, tuber.load_gt_points)

    def partial_cloud(self, frame: Frame) -> tuple[np.ndarray, np.ndarray]:
        """The frame's partial cloud in the camera frame (metres) with its RGB colours (uint8)."""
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

    def result(self, frame: Frame, tuber: Tuber, method: str) -> FrameResult:
        """``method`` on ``frame``: completed live (cached), with metrics from the table when it has them."""
        return self.results.get((frame.name, method), lambda: self._compute(frame, tuber, method))

    def detailed_result(self, frame: Frame, tuber: Tuber, method: str) -> FrameResult:
        """:meth:`result` with the detailed mesh of its latent and that mesh's distance-to-GT colours; the
        volume, metrics and reason stay the star mesher's. A result without a latent or a volume (linear
        regression, a failure) is returned as it is; a detailed mesh that fails keeps the star one, saying so."""
        return self.detailed.get((frame.name, method), lambda: self._refine(frame, tuber, method))

    def peek_detailed(self, frame: Frame, method: str) -> FrameResult | None:
        """The :meth:`detailed_result` if it is made already (None: not yet)."""
        return self.detailed.peek((frame.name, method))

    def _refine(self, frame: Frame, tuber: Tuber, method: str) -> FrameResult:
        star = self.result(frame, tuber, method)
        if star.latent is None or not refinable(star):
            return star
        try:
            mesh, reason = detailed_mesh(self.models.completer(method), star.latent)
        except CoreppError as err:
            mesh, reason = None, str(err)
        except Exception as err:  # noqa: BLE001 - the page keeps the star mesh and says why
            mesh, reason = None, unexpected(err, f"refining {frame.name} with {method}")
        if mesh is None:
            note = f"detailed mesh failed ({reason}); showing the star one"
            return replace(star, reason=f"{star.reason}; {note}" if star.reason else note)
        distance = star.vertex_distance_mm
        if distance is not None:  # the star mesh had colours: the detailed one gets its own
            distance = vertex_distances_to_surface_mm(np.asarray(mesh.vertices), self.gt_mesh(tuber))
        return replace(star, mesh=mesh, vertex_distance_mm=distance, detail=True)

    def _compute(self, frame: Frame, tuber: Tuber, method: str) -> FrameResult:
        res = FrameResult(method=method)
        try:
            c = self.models.completer(method).complete(frame)
        except CoreppError as err:
            res.reason = str(err)
            return res
        except Exception as err:  # noqa: BLE001 - the page shows the reason instead of crashing
            res.reason = unexpected(err, f"completing {frame.name} with {method}")
            return res
        res.status, res.reason, res.volume_ml = c.status, c.reason, c.volume_ml
        res.mesh, res.latent, res.timings_ms = c.mesh, c.latent, dict(c.timings_ms)
        if not (c.ok and c.mesh is not None and self._ground_truth()):
            return res
        try:
            gt = self.gt_points(tuber)
            res.vertex_distance_mm = vertex_distances_to_surface_mm(np.asarray(c.mesh.vertices), self.gt_mesh(tuber))
            row = self._table_metrics(frame.name, method)
            if row is not None and math.isfinite(row.get("chamfer_mm", math.nan)):
                res.metrics = {k: float(row[k]) for k in SURFACE_METRICS}
                res.source = "table"
            else:
                sm = surface_metrics(c.mesh, gt, n_pred_points=self.chamfer_points, threshold_mm=5.0, seed=0)
                res.metrics = {"chamfer_mm": sm.chamfer_mm, "precision": sm.precision, "recall": sm.recall,
                               "fscore": sm.fscore}
        except CoreppError as err:
            res.reason = (res.reason + "; " if res.reason else "") + f"metrics: {err}"
        return res
