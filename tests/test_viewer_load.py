"""The viewer under load and faults, with the real evaluation and real viser clients (slow).

- Eight viser clients (the viewer's own websocket protocol, on 127.0.0.1) each send 1,000 latent-slider
  updates; no error may be logged, memory must stay bounded, and every client must end on the mesh and label
  of *its* last value (the latest value wins, whatever order viser's thread pool runs the callbacks in).
- The background evaluation is killed mid-way and the viewer restarted on the same results folder: it
  resumes, and every (frame, method) row is there exactly once, the rows written before the kill unchanged.

Bounded: 8 clients x 1,000 events, one tiny dataset, deadlines on every wait. The figures (RSS, event rate)
are printed for the report, not asserted on wall-clock time.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from test_viewer import FRAMES, N_TEST, viewer_assets, viewer_data  # noqa: F401  (session fixtures)
from viewer_helpers import wait_for

pytestmark = pytest.mark.slow

N_CLIENTS = 8
N_EVENTS = 1000


def rss_mb() -> float:
    """This process's resident memory (Linux ``/proc``)."""
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


class ViserWireClient:
    """A minimal viser client: the browser's websocket protocol, decoded enough to follow two scene nodes.

    It connects with viser's versioned subprotocol, sends a first camera (viser counts a client as connected
    from then on, as the browser's first frame does), sends ``GuiUpdateMessage`` as the browser does when a
    slider moves, and decodes what the server sends (16-byte header, zstd msgpack, 8-byte-aligned binary
    buffers) to keep the last ``/latent/label`` text and ``/latent/mesh`` vertices this client received.
    """

    def __init__(self, url: str) -> None:
        import viser
        from websockets.sync.client import connect

        self.ws = connect(url.replace("http://", "ws://"), subprotocols=[f"viser-v{viser.__version__}"],
                          max_size=None, open_timeout=30)
        self.label: str | None = None
        self.vertices: np.ndarray | None = None
        self.n_received = 0
        self.errors: list[str] = []
        self._lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()
        self._send({"type": "ViewerCameraMessage", "wxyz": (1.0, 0.0, 0.0, 0.0), "position": (0.0, -0.3, 0.2),
                    "fov": 1.0, "near": 0.01, "far": 100.0, "image_height": 720, "image_width": 1280,
                    "look_at": (0.0, 0.0, 0.0), "up_direction": (0.0, 0.0, 1.0)})  # viser's "connected"

    def _send(self, message: dict) -> None:
        import msgspec

        self.ws.send(msgspec.msgpack.encode(message))

    def send_value(self, uuid: str, value: object) -> None:
        self._send({"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"value": value}})

    def _read(self) -> None:
        import msgspec
        import zstandard
        from websockets.exceptions import ConnectionClosed

        dctx = zstandard.ZstdDecompressor()
        while True:
            try:
                raw = self.ws.recv()
            except ConnectionClosed:
                return
            try:
                size, clen = int.from_bytes(raw[:8], "little"), int.from_bytes(raw[8:16], "little")
                payload = msgspec.msgpack.decode(dctx.decompress(raw[16:16 + clen], max_output_size=size))
                buffers, offset = [], 16 + clen
                for n in payload.get("binaryBufferLengths", ()):
                    offset += (8 - offset % 8) % 8
                    buffers.append(raw[offset:offset + n])
                    offset += n
                for msg in payload["messages"]:
                    self._follow(msg, buffers)
                self.n_received += 1
            except Exception as err:  # noqa: BLE001 - recorded; the test asserts there are none
                self.errors.append(repr(err))

    def _follow(self, msg: dict, buffers: list[bytes]) -> None:
        name = msg.get("name")
        props = msg.get("props") or {}
        with self._lock:
            if name == "/latent/label" and "text" in props:
                self.label = props["text"]
            elif name == "/latent/mesh" and isinstance(props.get("vertices"), dict):
                ph = props["vertices"]
                self.vertices = np.frombuffer(buffers[ph["__binary_index"]], dtype=np.dtype(ph["dtype"])).reshape(-1, 3)

    def close(self) -> None:
        self.ws.close()
        self._reader.join(10)


def test_eight_clients_drag_the_latent_slider(viewer_data, viewer_assets, tmp_path, caplog, capfd):  # noqa: F811
    from corepp_viewer.app import ViewerApp, ViewerConfig

    caplog.set_level(logging.WARNING)
    app = ViewerApp(ViewerConfig(data=viewer_data, results=tmp_path, port=0, evaluate=False, fast_meshing=True,
                                 chamfer_points=2000)).start()
    clients: list[ViserWireClient] = []
    try:
        assert app.wait_ready(60), app.state.error
        rss_start = rss_mb()
        sessions = []
        for _ in range(N_CLIENTS):  # one at a time, to pair each client with its session
            n = len(app.sessions)
            clients.append(ViserWireClient(app.url))
            assert wait_for(lambda n=n: len(app.sessions) == n + 1, 30)
            sessions.append(max(app.sessions.items())[1])
        for s in sessions:
            assert s.wait_idle(300), s.frame_worker.errors
        rss_warm = rss_mb()  # models loaded, first frame completed, 8 scenes built
        finals = [round(0.05 + 0.12 * i, 2) for i in range(N_CLIENTS)]

        def drive(i: int, n_events: int, last: float | None) -> None:
            uuid = sessions[i].latent.t_slider._impl.uuid
            rng = np.random.default_rng(1000 * i + n_events)
            t = int(rng.integers(0, 101))
            for k in range(n_events):
                t = int(np.clip(t + rng.choice([-3, -1, 1, 3]), 0, 100))
                clients[i].send_value(uuid, last if (last is not None and k == n_events - 1) else t / 100)
                if k % 50 == 49:
                    time.sleep(0.005)  # like a drag: bursts, not one write

        def round_(half: int, with_finals: bool) -> float:
            threads = [threading.Thread(target=drive, args=(i, half, finals[i] if with_finals else None))
                       for i in range(N_CLIENTS)]
            t0 = time.perf_counter()
            for th in threads:
                th.start()
            for th in threads:
                th.join(600)
            return time.perf_counter() - t0

        clients[0].send_value(sessions[0].tabs.buttons._impl.uuid, "Latent")  # a click on the Latent tab
        first_s = round_(N_EVENTS // 2, False)
        for s in sessions:  # quiet: the slider's shapes and (once at rest) their detailed meshes are drawn
            assert s.wait_idle(600) and s.latent.wait_detail(600)
        rss_mid = rss_mb()
        second_s = round_(N_EVENTS - N_EVENTS // 2, True)
        for s in sessions:
            assert s.wait_idle(600)
        for i, s in enumerate(sessions):
            shape = s.latent.shape
            assert wait_for(lambda shape=shape, i=i: shape.latent_t == finals[i], 120), (i, shape.latent_t, finals[i])
        st = app.state
        a, b = sessions[0].latent.end_a.value, sessions[0].latent.end_b.value
        for i, (s, c) in enumerate(zip(sessions, clients)):
            assert s.latent.wait_detail(600)  # at rest: the detailed mesh, drawn by the tab's rest worker
            shape = st.interpolation.shape_at(a, b, finals[i], detail=True)
            assert shape.detail or shape.mesh is None
            mesh, volume = shape.mesh, shape.volume_ml
            expected_label = f"t = {finals[i]:.2f}: {volume:.1f} ml" if volume is not None else f"t = {finals[i]:.2f}:"
            assert s.labels["/latent/label"].startswith(expected_label)
            assert wait_for(lambda c=c, want=expected_label: c.label is not None and c.label.startswith(want), 60), \
                (i, c.label)
            if mesh is not None:
                assert np.allclose(np.asarray(s.nodes["/latent/mesh"].vertices), np.asarray(mesh.vertices, np.float32))
                assert wait_for(lambda c=c, mesh=mesh: c.vertices is not None
                             and c.vertices.shape == np.shape(mesh.vertices), 60)
                assert np.allclose(c.vertices, np.asarray(mesh.vertices, np.float32))
            assert not s.latent.shape.worker.errors and not s.latent.shape.rest_worker.errors
            assert not s.frame_worker.errors
            assert not c.errors
        rss_end = rss_mb()
        report = (f"load: {N_CLIENTS} clients x {N_EVENTS} slider events; RSS {rss_start:.0f} MB at start, "
              f"{rss_warm:.0f} MB with the clients connected, {rss_mid:.0f} MB after {N_EVENTS // 2} events each, "
              f"{rss_end:.0f} MB at the end; "
              f"{N_CLIENTS * N_EVENTS / (first_s + second_s):.0f} events/s sent; "
              f"{len(st.interpolation.meshes)} meshes cached; latencies kept per session: "
              f"{len(sessions[0].latent.shape.latencies_ms)}; "
                  f"{sum(c.n_received for c in clients)} server batches decoded by the clients")
        with capfd.disabled():
            print("\n" + report)
        # bounded: the second half (same caches, all meshes of the line already made) adds next to nothing
        assert rss_end - rss_mid < 200, (rss_start, rss_mid, rss_end)
        assert all(len(s.latent.shape.latencies_ms) <= 1000 for s in sessions)
    finally:
        for c in clients:
            c.close()
        app.stop()
    errors = [r for r in caplog.records if r.levelno >= logging.ERROR]
    assert not errors, [r.getMessage() for r in errors]
    err = capfd.readouterr().err
    assert "Traceback" not in err, err[-2000:]


def _rows(path: Path) -> list[str]:
    return [ln for ln in path.read_text().splitlines() if ln.strip()]


def test_killed_evaluation_resumes_without_losing_or_duplicating_rows(viewer_data, viewer_assets, tmp_path):  # noqa: F811
    from corepp_viewer.app import ViewerApp, ViewerConfig
    from corepp_viewer.results import TABLE_METHODS

    total = N_TEST * FRAMES * len(TABLE_METHODS)
    rows_path = tmp_path / "rows.jsonl"
    config = ViewerConfig(data=viewer_data, results=tmp_path, port=0, chamfer_points=2000)
    app = ViewerApp(config).start()
    try:
        assert app.wait_ready(60)
        st = app.state
        assert wait_for(lambda: rows_path.is_file() and len(_rows(rows_path)) >= len(TABLE_METHODS), 600)
        os.kill(st.job.proc.pid, signal.SIGKILL)  # mid-way, as the OOM killer or `kill -9` would
        assert wait_for(lambda: st.progress.done, 60)
        before = _rows(rows_path)
        assert 0 < len(before) < total, len(before)
        assert "was killed (signal 9)" in st.results_problem and "a restart resumes" in st.results_problem
        assert st.frames_evaluated() >= 1
        print(f"\nkill: {len(before)} of {total} rows written before the kill")
    finally:
        app.stop()
    app = ViewerApp(config).start()
    try:
        assert app.wait_ready(60)
        st = app.state
        assert wait_for(lambda: st.progress.done, 900)
        assert st.progress.percent == 100 and not st.results_problem, st.progress.text
        after = _rows(rows_path)
        keys = [(json.loads(ln)["frame"], json.loads(ln)["method"]) for ln in after]
        assert len(keys) == len(set(keys)) == total  # none lost, none duplicated
        complete_before = [ln for ln in before if ln.endswith("}")]
        assert after[:len(complete_before)] == complete_before  # the rows before the kill, unchanged
        assert st.results.frames_evaluated() == N_TEST * FRAMES and st.results_complete()
    finally:
        app.stop()
