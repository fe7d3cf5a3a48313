"""What the app computes as soon as the dataset is open, before any page asks.

A fresh server otherwise loads every model on the first page's first frame (the readout of a frame without a
results row took seconds there: README "The viewer") and the Latent tab's first visit waits for its stops. So,
in the background and in this order:

1. the Latent tab's default strip and starting shape, light (about a second: the tab's first visit then draws
   at once);
2. the frame a new page shows first (:func:`corepp_viewer.tabs.tubers.first_frame`), completed with every
   shown method, which loads (and warms) their models, and its tuber's ground truth decimated for display:
   the first readout and comparison then come from the caches;
3. the rest of the Latent tab's prefill (:meth:`corepp_viewer.interpolation.Interpolation.prefill`: the
   endpoints' ground truths, then the detailed stops, the slowest part).

One after the other, not at once: on a small machine two of them would each take as long as both.
"""

from __future__ import annotations

import threading
import traceback

from corepp.errors import CoreppError
from corepp_viewer.interpolation import SLIDER_START_T
from corepp_viewer.state import SharedState
from corepp_viewer.tabs.latent import default_endpoints
from corepp_viewer.tabs.tubers import first_frame


def start_prefetch(state: SharedState) -> threading.Thread:
    """Run :func:`prefetch` on a daemon thread (returned, for tests to join)."""
    thread = threading.Thread(target=prefetch, args=(state,), name="corepp-prefetch", daemon=True)
    thread.start()
    return thread


def prefetch(state: SharedState) -> None:
    """The light latent strip, the first frame with every shown method, then the rest of the Latent tab's
    prefill (module docstring). A failure here is the page's to report when it asks: never raised."""
    if not state.tubers:
        return  # nothing to show, nothing to prefetch (the page says why)
    a, b = default_endpoints(state)
    interp = state.interpolation
    try:
        interp.stops(a, b, detail=False)  # a stop that cannot be made is a failed one, not an error
        interp.shape_at(a, b, SLIDER_START_T)
        frame = first_frame(state)
        if frame is not None:
            tuber = state.tuber(frame.tuber_id)
            for method in state.shown_methods():
                state.frames.result(frame, tuber, method)  # a failed completion is a result with its reason
            if state.ground_truth:
                state.frames.gt_display_mesh(tuber)  # the Comparison tab draws it beside them
    except CoreppError:
        pass  # no model or no ground truth: the page says why when it asks
    except Exception:  # noqa: BLE001 - a prefetch must not take the viewer down; the page computes it again
        traceback.print_exc()
    interp.prefill(a, b, line=False)
