"""The latent line between two tubers, meshed and cached for all clients.

The paper (sections "Experiments" and "The effect of the latent size on the 3D shape completion result",
with its figure of the seven interpolated shapes per latent size) interpolates between the latents of the
smallest and the largest test tuber: a smooth build-up in size and shape means a well-structured latent space.

The endpoints are the CoRe++ encoder's latents of each tuber's most central frame: the ground-truth latents
of test tubers are not on disk (only training shapes have optimised latents). Meshes are cached by position
on the line in 1/600 steps, a unit in which both the slider's 0.01 steps and the paper's seven stops
(t = k/6) are whole numbers, so the strip shows the exact stops and every slider position is a cache hit once
the line is prefilled.

Two meshes per point of the line (README "The viewer", Latent): a **light** one (the star mesher, icosphere
level 3) while the slider moves, and a **detailed** one for the shapes that stay (the strip's stops and the
slider's shape at rest): :func:`corepp_viewer.detail.detailed_mesh`, the adaptive grid mesher decimated to the
display budget (with the shipped weights it agrees with the star surface to under a millimetre: README "The
viewer", so the gain is the finer surface, not new shapes). Both carry the star mesher's quadrature
volume, the CoRe++ prediction everywhere else in the viewer, so a number never changes when the mesh does.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import trimesh

from corepp.complete import Completer
from corepp.errors import CoreppError
from corepp.interpolate import latent_at
from corepp.models import encode
from corepp.records import Tuber
from corepp_viewer.detail import detailed_mesh
from corepp_viewer.frames import FrameCache
from corepp_viewer.registry import ModelRegistry
from corepp_viewer.workers import LatestWorker, LruCache

N_STOPS = 7  # the paper's latent-interpolation figure
T_UNITS = 600  # cache key unit: 1/600 holds both 0.01 and 1/6 exactly
SLIDER_START_T = 0.5  # where the Latent tab's slider starts


@dataclass(frozen=True)
class LatentShape:
    """One decoded point of the line: where (``t`` 0..1), its mesh and volume (None when meshing failed), and
    whether the mesh is the detailed one (False: the light star mesh, also where the detailed mesher failed)."""

    t: float
    mesh: trimesh.Trimesh | None
    volume_ml: float | None
    reason: str = ""
    detail: bool = False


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
        for the moving slider, or (``detail``) the detailed one of a shape that stays (module docstring); the
        volume is the same. A detailed mesh that fails keeps the light one, with the reason."""
        units = _units(t)
        if detail:
            return self.meshes.get((a, b, units, True), lambda: self._detailed(a, b, units))

        def compute() -> LatentShape:
            decoded = self._completer().decode(self._latent(a, b, units))
            return LatentShape(units / T_UNITS, decoded.mesh, decoded.volume_ml, decoded.reason)

        return self.meshes.get((a, b, units, False), compute)

    def peek(self, a: str, b: str, t: float, *, detail: bool = False) -> LatentShape | None:
        """The shape :meth:`shape_at` would give, if it is made already (None: not yet)."""
        return self.meshes.peek((a, b, _units(t), detail))

    def _completer(self) -> Completer:
        return self.models.completer("corepp", interactive=True)

    def _latent(self, a: str, b: str, units: int) -> np.ndarray:
        return latent_at(self.latent_of(self.tuber(a)), self.latent_of(self.tuber(b)), units / T_UNITS)

    def _detailed(self, a: str, b: str, units: int) -> LatentShape:
        light = self.shape_at(a, b, units / T_UNITS)
        if light.volume_ml is None:  # the decoder gives no shape here: nothing to refine
            return light
        mesh, reason = detailed_mesh(self._completer(), self._latent(a, b, units))
        if mesh is None:
            return replace(light, reason=f"detailed mesh failed ({reason}); showing the light one")
        return replace(light, mesh=mesh, detail=True)

    def stops(self, a: str, b: str, n: int = N_STOPS, *, detail: bool = True) -> list[LatentShape]:
        """The paper's ``n`` stops between ``a`` and ``b``, both ends included, detailed or light (a stop that
        cannot be made is a failed shape with the reason, e.g. missing weights)."""
        return [self.stop(a, b, t, detail=detail) for t in stop_positions(n)]

    def stop(self, a: str, b: str, t: float, *, detail: bool) -> LatentShape:
        """:meth:`shape_at`, with a shape that cannot be made returned as a failed one with the reason."""
        try:
            return self.shape_at(a, b, t, detail=detail)
        except CoreppError as err:
            return LatentShape(t, None, None, str(err))

    def prefill(self, a: str, b: str, *, line: bool = True) -> None:
        """Mesh the line between ``a`` and ``b`` in the background: the light stops and the slider's starting
        shape first, then (``line``, a tab's visit) the light shape every 0.01 (a newer pair interrupts an older
        one). ``line=False`` (the app, as soon as the dataset is open, before any page asks) instead loads the
        models, decimates the endpoints' ground truths for display and makes the detailed stops
        (:func:`detail_order`: the endpoints first) and starting shape; on a tab's visit the tab refines its
        strip itself, in the slider's pauses."""
        self._prefill_pair = (a, b)
        self._prefill.submit((a, b, line))

    def _prefill_line(self, request: tuple[str, str, bool]) -> None:
        a, b, line = request
        pair = (a, b)
        light = [(t, False) for t in [*stop_positions(), SLIDER_START_T]]
        detailed = [(t, True) for t in [*detail_order(), SLIDER_START_T]]
        if not self._mesh_all(pair, light):
            return
        if line:
            self._mesh_all(pair, [(s / 100, False) for s in range(101)])
            return
        for tid in pair:  # the first visit also draws the endpoints' ground truths (decimating a scan takes seconds)
            try:
                self.frames.gt_display_mesh(self.tuber(tid))
            except CoreppError:
                pass  # no ground truth shown (a predict output): the tab draws none either
        self._mesh_all(pair, detailed)

    def _mesh_all(self, pair: tuple[str, str], jobs: list[tuple[float, bool]]) -> bool:
        """Mesh ``jobs`` (t, detail) of ``pair`` in order; False once a newer pair came or a shape cannot be made."""
        for t, detail in jobs:
            if self._prefill_pair != pair:
                return False
            try:
                self.shape_at(pair[0], pair[1], t, detail=detail)
            except CoreppError:
                return False
        return True


def detail_order(n: int = N_STOPS) -> list[float]:
    """The stops in the order their detailed meshes are made: both endpoints, then the inner stops."""
    stops = stop_positions(n)
    return [stops[0], stops[-1], *stops[1:-1]]


def _units(t: float) -> int:
    return round(float(np.clip(t, 0, 1)) * T_UNITS)
