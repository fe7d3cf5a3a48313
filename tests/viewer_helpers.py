"""Test helpers for the viewer: a browserless client, and the fake rows and evaluator of the live tests.

:class:`HeadlessClient` stands in for ``viser.ClientHandle`` and draws into the server's shared GUI and scene,
so a :class:`corepp_viewer.session.ClientSession` or a single tab component runs in-process without a
browser, with notifications, downloads and camera moves recorded instead of sent to one browser.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


class HeadlessCamera:
    """The camera attributes the viewer sets and reads (no browser: nothing is rendered)."""

    image_width = 1280
    image_height = 720
    fov = 1.0

    def __init__(self) -> None:
        self.position = (0.0, 0.0, 1.0)
        self.look_at = (0.0, 0.0, 0.0)


class HeadlessClient:
    """A stand-in for ``viser.ClientHandle`` drawing into ``server``'s shared GUI and scene.

    ``get_render`` returns a grey image of the asked size with the camera it was given recorded in
    :attr:`renders` (a real browser renders it in the browser tests).
    """

    client_id = -1

    def __init__(self, server: Any) -> None:
        self.server = server
        self.gui = server.gui
        self.scene = server.scene
        self.camera = HeadlessCamera()
        self.notifications: list[tuple[str, str]] = []
        self.downloads: list[tuple[str, bytes]] = []
        self.download_options: list[dict[str, Any]] = []  # the keyword arguments of each download
        self.renders: list[dict[str, Any]] = []

    def atomic(self):
        return self.server.atomic()

    def flush(self) -> None:
        self.server.flush()

    def add_notification(self, title: str, body: str, **_: Any) -> None:
        self.notifications.append((title, body))

    def send_file_download(self, filename: str, content: bytes, **options: Any) -> None:
        self.downloads.append((filename, content))
        self.download_options.append(options)

    def get_render(self, height: int, width: int, **kwargs: Any) -> np.ndarray:
        self.renders.append({"height": height, "width": width, **kwargs})
        image = np.full((height, width, 4), 200, np.uint8)
        image[height // 3: 2 * height // 3, width // 4: 3 * width // 4, :3] = (120, 190, 120)
        return image


def session_for(app) -> Any:
    """A :class:`ClientSession` of ``app`` on a :class:`HeadlessClient`."""
    from corepp_viewer.session import ClientSession

    return ClientSession(app.state, HeadlessClient(app.server))


def wait_for(cond, timeout_s: float = 60.0, step_s: float = 0.1) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(step_s)
    return bool(cond())


def fake_rows(state, *, failed_tuber: str | None = None) -> list[dict]:
    """One row per (frame, method) of ``state``'s frames: plausible volumes; every CoRe++ row of
    ``failed_tuber`` failed (a tuber without any CoRe++ error is what broke the library's worst table)."""
    rows = []
    for t in state.tubers:
        for i, f in enumerate(t.frames):
            for m in ("corepp", "core", "linear"):
                failed = m == "corepp" and t.tuber_id == failed_tuber
                rows.append({"frame": f.name, "method": m, "status": "failed" if failed else "ok",
                             "reason": "no grid point is inside the shape" if failed else "",
                             "volume_ml": None if failed else t.volume_ml * (1.05 + 0.02 * i),
                             "chamfer_mm": 2.0, "precision": 90.0, "recall": 88.0, "fscore": 89.0,
                             "total_ms": 100.0, "n_queries": 1000})
    return rows


FAKE_EVALUATOR = r"""
import json, os, sys, time
src, dest, delay, code = sys.argv[1], sys.argv[2], float(sys.argv[3]), int(sys.argv[4])
gate = sys.argv[5] if len(sys.argv) > 5 else ""
deadline = time.monotonic() + 300
while gate and not os.path.exists(gate) and time.monotonic() < deadline:
    time.sleep(0.1)
rows = [json.loads(l) for l in open(src)]
with open(dest, "a") as out:
    for r in rows:
        out.write(json.dumps(r) + "\n")
        out.flush()
        time.sleep(delay)
if code < 0:
    os.kill(os.getpid(), -code)  # as a kill -9 does
sys.exit(code)
"""


def fake_evaluator(tmp_path: Path, rows: list[dict], dest: Path, *, delay_s: float, exit_code: int = 0,
                   gate: Path | None = None) -> list[str]:
    """A command that appends ``rows`` to ``dest`` one every ``delay_s`` and exits with ``exit_code`` (a negative
    one: killed by that signal); with ``gate``, it starts once that file exists."""
    script, src = tmp_path / "fake_evaluate.py", tmp_path / "fake_rows.jsonl"
    script.write_text(FAKE_EVALUATOR)
    src.write_text("".join(json.dumps(r) + "\n" for r in rows))
    return [sys.executable, str(script), str(src), str(dest), str(delay_s), str(exit_code), str(gate or "")]
