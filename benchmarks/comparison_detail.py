"""The Comparison tab's detailed meshes, in process (a browserless session on the viewer's own server).

    python benchmarks/comparison_detail.py [--data DIR] [--frames 4]

Starts the viewer without the background evaluation (so every readout is computed live), waits for its
start-up prefetch, then selects ``--frames`` frames of different tubers one after another and reports, per
frame: the time from the selection to the readout (every method's numbers, with the star meshes drawn), to
the CoRe++ and CoRe detailed meshes drawn, the star and detailed vertex/triangle counts, and the median
distance to the ground truth of the star and the detailed vertices (README "The viewer", Comparison).

A benchmark: it prints numbers, it asserts nothing.
"""

from __future__ import annotations

import argparse
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from corepp_viewer.app import ViewerApp
from corepp_viewer.config import ViewerConfig
from corepp_viewer.session import REFINED_METHODS, ClientSession
from corepp_viewer.tabs.tubers import first_frame


class _Camera:
    image_width, image_height, fov = 1280, 720, 1.0
    position, look_at = (0.0, 0.0, 1.0), (0.0, 0.0, 0.0)


class _Client:
    """The smallest stand-in for a browser: the server's GUI and scene, a camera of a 1280x720 window."""

    client_id = -1

    def __init__(self, server: Any) -> None:
        self.server, self.gui, self.scene, self.camera = server, server.gui, server.scene, _Camera()

    def atomic(self):
        return self.server.atomic()

    def add_notification(self, *args: Any, **kwargs: Any) -> None:
        pass


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", type=Path, default=None, help="dataset (default: the built-in demo)")
    p.add_argument("--frames", type=int, default=4, help="frames (of different tubers) to select")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as results:
        app = ViewerApp(ViewerConfig(data=args.data, results=Path(results), port=0, evaluate=False)).start()
        try:
            assert app.wait_ready(600), "the dataset did not open"
            st = app.state
            for thread in threading.enumerate():  # the start-up prefetch first: it would share the cores
                if thread.name == "corepp-prefetch":
                    thread.join(600)
            session = ClientSession(st, _Client(app.server))  # type: ignore[arg-type]
            session.wait_idle(600)
            start = first_frame(st).tuber_id
            tubers = [t.tuber_id for t in st.tubers if t.tuber_id != start][: args.frames]
            for tid in tubers:
                seen: dict[str, float] = {}
                draw = session.comparison.draw
                t0 = time.perf_counter()

                def spy(frame, res, draw=draw, seen=seen, t0=t0):
                    for m, r in res.items():
                        if r.detail and m not in seen:
                            seen[m] = time.perf_counter() - t0
                    draw(frame, res)

                session.comparison.draw = spy  # type: ignore[method-assign]
                session.tubers.select_tuber(tid)
                session.frame_worker.wait_idle(600)
                readout_s = time.perf_counter() - t0
                session.wait_idle(600)
                session.comparison.draw = draw  # type: ignore[method-assign]
                frame = st.frames_by_name[session.frame_name]
                parts = [f"tuber {tid}: readout {readout_s:.2f} s"]
                for m in REFINED_METHODS:
                    star, fine = st.frames.result(frame, st.tuber(tid), m), st.frames.peek_detailed(frame, m)
                    if fine is None or not fine.detail or star.mesh is None:
                        parts.append(f"{m}: no detailed mesh ({(fine or star).reason})")
                        continue
                    d0, d1 = (float(np.median(r.vertex_distance_mm)) if r.vertex_distance_mm is not None
                              else float("nan") for r in (star, fine))
                    parts.append(f"{m}: detailed drawn {seen.get(m, float('nan')):.2f} s, "
                                 f"{len(star.mesh.vertices)}/{len(star.mesh.faces)} -> "
                                 f"{len(fine.mesh.vertices)}/{len(fine.mesh.faces)} vertices/triangles, "
                                 f"median distance to GT {d0:.2f} -> {d1:.2f} mm, volume {star.volume_ml:.1f} ml "
                                 f"both")
                print("; ".join(parts), flush=True)
            session.close()
        finally:
            app.stop()


if __name__ == "__main__":
    main()
