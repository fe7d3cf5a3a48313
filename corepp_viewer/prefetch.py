"""What the app computes as soon as the dataset is open, before any page asks.

A fresh server otherwise loads every model on the first page's first frame (the readout of a frame without a
results row took seconds there: README "The viewer") and the Latent tab's first visit waits for its stops. So,
in the background and in this order:

1. the frame a new page shows first (:func:`corepp_viewer.tabs.tubers.first_frame`) is completed with every
   shown method, which loads (and warms) their models, and its tuber's ground truth is decimated for display:
   the first readout and comparison then come from the caches;
2. the Latent tab's default line is prefilled (:meth:`corepp_viewer.interpolation.Interpolation.prefill`: the
   light stops, the endpoints' ground truths, then the detailed stops).

One after the other, not at once: on a small machine two of them would each take as long as both.
"""

from __future__ import annotations

import threading
import traceback

from corepp.errors import CoreppError
from corepp_viewer.state import SharedState
from corepp_viewer.tabs.latent import default_endpoints
from corepp_viewer.tabs.tubers import first_frame


def start_prefetch(state: SharedState) -> threading.Thread:
    """Run :func:`prefetch` on a daemon thread (returned, for tests to join)."""
    thread = threading.Thread(target=prefetch, args=(state,), name="corepp-prefetch", daemon=True)
    thread.start()
    return thread


def prefetch(state: SharedState) -> None:
    """Complete the first frame with every shown method, then start the Latent tab's prefill (module docstring).
    A failure here is the page's to report when it asks (the caches remember nothing of it): never raised."""
    try:
        frame = first_frame(state)
        if frame is not None:
            tuber = state.tuber(frame.tuber_id)
            for method in state.shown_methods():
                state.frames.result(frame, tuber, method)  # a failed completion is a result with its reason
            if state.ground_truth:
                state.frames.gt_display_mesh(tuber)  # the Comparison tab draws it beside them
    except CoreppError:
        pass  # no ground truth to draw: the page says so itself
    except Exception:  # noqa: BLE001 - a prefetch must not take the viewer down; the page computes it again
        traceback.print_exc()
    state.interpolation.prefill(*default_endpoints(state), line=False)
