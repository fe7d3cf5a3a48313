"""The latent line between two tubers, meshed and cached for all clients.

The paper (sections "Experiments" and "The effect of the latent size on the 3D shape completion result",
with its figure of the seven interpolated shapes per latent size) interpolates between the latents of the
smallest and the largest test tuber: a smooth build-up in size and shape means a well-structured latent space.

The endpoints are the CoRe++ encoder's latents of each tuber's most central frame: the ground-truth latents
of test tubers are not on disk (only training shapes have optimised latents). Meshes are cached by position
on the line in 1/600 steps, a unit in which both the slider's 0.01 steps and the paper's seven stops
(t = k/6) are whole numbers, so the strip shows the exact stops and every slider position is a cache hit once
the line is prefilled.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import trimesh

from corepp.errors import CoreppError
from corepp.interpolate import latent_at
from corepp.models import encode
from corepp.records import Tuber
from corepp_viewer.frames import FrameCache
from corepp_viewer.registry import ModelRegistry
from corepp_viewer.workers import LatestWorker, LruCache

N_STOPS = 7  # the paper's latent-interpolation figure
T_UNITS = 600  # cache key unit: 1/600 holds both 0.01 and 1/6 exactly
SLIDER_START_T = 0.5  # where the Latent tab's slider starts


@dataclass(frozen=True)
class LatentShape:
    """One decoded point of the line: where (``t`` 0..1), its mesh and volume (None when meshing failed)."""

    t: float
    mesh: trimesh.Trimesh | None
    volume_ml: float | None
    reason: str = ""


def stop_positions(n: int = N_STOPS) -> list[float]:
    """The ``n`` evenly spaced stops 0, 1/(n-1), ..., 1 (the paper: 7)."""
    return [k / (n - 1) for k in range(n)]


class Interpolation:
    """Endpoint latents and interpolation meshes, with a background prefill of the line.

    Args:
        models: The shared completers (CoRe++ encoder; the interactive decoder).
        frames: The frame cache (the endpoints' preprocessed inputs).
        tuber: Looks a tuber up by id.
    """

    def __init__(self, models: ModelRegistry, frames: FrameCache, tuber: Callable[[str], Tuber]) -> None:
        self.models = models
        self.frames = frames
        self.tuber = tuber
        self.latents: LruCache[str, np.ndarray] = LruCache(256)
        self.meshes: LruCache[tuple[str, str, int, bool], LatentShape] = LruCache(1024)  # (a, b, t units, detail)
        self._prefill_pair: tuple[str, str] | None = None
        self._prefill = LatestWorker(self._prefill_line, name="latent-prefill")

    def close(self) -> None:
        self._prefill_pair = None
        self._prefill.close(join_timeout_s=10.0)

    def latent_of(self, tuber: Tuber) -> np.ndarray:
        """The CoRe++ encoder's latent of the tuber's frame nearest the image centre."""

        def compute() -> np.ndarray:
            completer = self.models.completer("corepp")
            assert completer.encoder is not None  # a CoRe++ completer loads its encoder
            centre = tuber.frames[0].intrinsics.height / 2
            frame = min(tuber.frames, key=lambda f: abs(f.vertical_px - centre))
            pre = self.frames.preprocess(frame, "corepp")
            return np.asarray(encode(completer.encoder, pre.tensor[None].astype(np.float32), batch=1)[0], np.float32)

        return self.latents.get(tuber.tuber_id, compute)

    def shape_at(self, a: str, b: str, t: float, *, detail: bool = False) -> LatentShape:
        """The shape at ``t`` (clipped to 0..1, rounded to 1/600) between tubers ``a`` and ``b``: a light mesh
        for the moving slider, or (``detail``) the finer one of a shape that stays; the volume is the same."""
        units = round(float(np.clip(t, 0, 1)) * T_UNITS)

        def compute() -> LatentShape:
            za, zb = self.latent_of(self.tuber(a)), self.latent_of(self.tuber(b))
            completer = self.models.completer("corepp", interactive=True, detail=detail)
            decoded = completer.decode(latent_at(za, zb, units / T_UNITS))
            return LatentShape(units / T_UNITS, decoded.mesh, decoded.volume_ml, decoded.reason)

        return self.meshes.get((a, b, units, detail), compute)

    def stops(self, a: str, b: str, n: int = N_STOPS) -> list[LatentShape]:
        """The paper's ``n`` stops between ``a`` and ``b``, both ends included (a stop that cannot be made is a
        failed shape with the reason, e.g. missing weights)."""
        out = []
        for t in stop_positions(n):
            try:
                out.append(self.shape_at(a, b, t, detail=True))
            except CoreppError as err:
                out.append(LatentShape(t, None, None, str(err)))
        return out

    def prefill(self, a: str, b: str, *, line: bool = True) -> None:
        """Mesh the line between ``a`` and ``b`` in the background: the stops first, then (``line``) every 0.01
        (a newer pair interrupts an older one). ``line=False`` (the app, as soon as the dataset is open) loads
        the models, decimates the endpoints' ground truths for display and meshes the stops and the slider's
        starting shape only."""
        self._prefill_pair = (a, b)
        self._prefill.submit((a, b, line))

    def _prefill_line(self, request: tuple[str, str, bool]) -> None:
        a, b, line = request
        pair = (a, b)
        jobs = [(t, True) for t in stop_positions()] + [(SLIDER_START_T, False)]
        if not line:  # the first visit also draws the endpoints' ground truths (decimating a scan takes seconds)
            for tid in pair:
                try:
                    self.frames.gt_display_mesh(self.tuber(tid))
                except CoreppError:
                    pass  # no ground truth shown (a predict output): the tab draws none either
        for t, detail in jobs + ([(s / 100, False) for s in range(101)] if line else []):
            if self._prefill_pair != pair:
                return
            try:
                self.shape_at(pair[0], pair[1], t, detail=detail)
            except CoreppError:
                return
