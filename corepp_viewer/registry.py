"""The models the viewer runs: one shared :class:`corepp.complete.Completer` per method, loaded on first use.

A model that cannot load (missing or broken weights) is tried once; its message is remembered and repeated to
every later caller, so a page without weights says why on each frame instead of retrying a slow load.
"""

from __future__ import annotations

import threading

from corepp.complete import Completer, CompleterConfig
from corepp.errors import CoreppError

NEURAL_METHODS: tuple[str, ...] = ("core", "corepp")
# The latent slider's shapes: icosphere level 3 (1,280 triangles instead of 5,120; the same quadrature volume).
# A browser without a GPU draws the Latent tab's eight shapes (seven stops and the slider's) at a cost
# proportional to their triangles, and that drawing, not the decoder, is what the slider waits for there
# (benchmarks/slider_latency.py). The shapes that stay are meshed finer from the same completer
# (corepp_viewer.interpolation).
INTERACTIVE_STAR_SUBDIVISIONS = 3


class ModelRegistry:
    """Completers by method, shared by all clients.

    Args:
        fast_meshing: Complete frames on demand with bf16 where native (``dtype="auto"``); the background
            evaluation keeps float32 either way.
    """

    def __init__(self, *, fast_meshing: bool) -> None:
        self.fast_meshing = fast_meshing
        self._completers: dict[str, Completer] = {}
        self._errors: dict[str, str] = {}
        self._lock = threading.Lock()

    def completer(self, method: str, *, interactive: bool = False) -> Completer:
        """The completer of ``method``; ``interactive=True`` gives the CoRe++ decoder under bf16 where
        native, for the latent line, with light star meshes (:data:`INTERACTIVE_STAR_SUBDIVISIONS`).

        Raises:
            CoreppError: The weights are missing or broken (the message is remembered and repeated).
        """
        key = f"{method}:interactive" if interactive else method
        with self._lock:
            if key in self._completers:
                return self._completers[key]
            if key in self._errors:
                raise CoreppError(self._errors[key])
            # bf16 only where this machine computes it natively: emulated bf16 is slower than float32.
            dtype = "auto" if (interactive or self.fast_meshing) else "float32"
            config = CompleterConfig(method="corepp" if interactive else method, dtype=dtype,  # type: ignore[arg-type]
                                     star_mesh_subdivisions=INTERACTIVE_STAR_SUBDIVISIONS if interactive else None)
            try:
                completer = Completer(config)
            except CoreppError as err:
                self._errors[key] = f"cannot load the {method} model: {err}"
                raise CoreppError(self._errors[key]) from err
            self._completers[key] = completer
            return completer
