"""``corepp-viewer``: the viser web app to inspect completions, errors and the latent space.

Start-up order is what makes the page usable at once: the server binds and prints its URL first; a loader
thread then opens the dataset (or generates the built-in demo set once), and the evaluation runs in the
background. Whatever is ready is usable: a frame picked before the results table exists is completed on
demand, and the table, the worst-first order and the region chart fill in as rows arrive.

Usage::

    corepp-viewer                           # built-in synthetic demo (generated once into the cache)
    corepp-viewer --data DIR [--split test] [--results DIR] [--host 127.0.0.1] [--port 8080]
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import NoReturn

from corepp.errors import CoreppError
from corepp_viewer.demo import DemoConfig, ensure_demo_dataset, results_dir_for
from corepp_viewer.panels import ClientSession
from corepp_viewer.state import SharedState, unexpected


@dataclass(frozen=True)
class ViewerConfig:
    """How to run the viewer.

    Attributes:
        data: Dataset root; None = the built-in demo.
        split: Split to browse.
        results: Evaluation folder (written/resumed); None = a cache folder keyed by data and weights.
        host: Interface to bind (loopback unless told otherwise: the page runs models on request).
        port: Port, 0-65535 (0 = any free one; a busy one moves to the next free one, and says so).
        evaluate: Compute the results table in the background.
        chamfer_points: Points per predicted mesh for Chamfer/F-score in the background evaluation.
        fast_meshing: Complete frames on demand with bf16 where native (the table keeps float32).
        demo: Size and seed of the built-in demo set.
    """

    data: Path | None = None
    split: str = "test"
    results: Path | None = None
    host: str = "127.0.0.1"
    port: int = 8080
    evaluate: bool = True
    chamfer_points: int = 100_000
    fast_meshing: bool = False
    demo: DemoConfig = DemoConfig()


class ViewerApp:
    """The server, the shared state and one :class:`ClientSession` per connected browser.

    Args:
        config: See :class:`ViewerConfig`.
    """

    def __init__(self, config: ViewerConfig = ViewerConfig()) -> None:
        self.config = config
        self.sessions: dict[int, ClientSession] = {}
        self._sessions_lock = threading.Lock()
        self.server = None
        self.state: SharedState | None = None
        self.loader: threading.Thread | None = None
        self.started_at = 0.0
        self.data_ready_at: float | None = None
        self.port_note: str | None = None

    @property
    def url(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else "localhost"
        return f"http://{host}:{self.server.get_port()}"

    def start(self) -> "ViewerApp":
        """Bind and serve now; load the data and evaluate in the background.

        Raises:
            CoreppError: The host or port cannot be served (checked before anything else starts).
        """
        from corepp_viewer.serve import check_bind, port_problem, start_viser

        self.started_at = time.perf_counter()
        results = self.config.results
        # The results folder needs the data path; for the demo it is known before generation.
        data_path = self.config.data if self.config.data is not None else _demo_path(self.config.demo)
        if results is None:
            results = results_dir_for(data_path, self.config.split)
        check_bind(self.config.host, self.config.port)
        self.port_note = port_problem(self.config.host, self.config.port)
        self.state = SharedState(split=self.config.split, results_dir=results,
                                 chamfer_points=self.config.chamfer_points, evaluate=self.config.evaluate,
                                 fast_meshing=self.config.fast_meshing)
        self.server = start_viser(self.config.host, self.config.port, label="corepp viewer", verbose=False)
        if self.config.port and self.server.get_port() != self.config.port:
            self.port_note = (f"port {self.config.port} is {self.port_note or 'not available'}; serving on "
                              f"{self.server.get_port()} instead")
        else:
            self.port_note = None
        self.server.gui.configure_theme(titlebar_content=None, dark_mode=False)
        # Looking slightly right of the middle keeps the side-by-side row clear of the control panel.
        self.server.initial_camera.position = (0.06, -0.30, 0.17)
        self.server.initial_camera.look_at = (0.06, 0.0, 0.0)
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self.loader = threading.Thread(target=self._load, name="corepp-loader", daemon=True)
        self.loader.start()
        return self

    def _on_connect(self, client) -> None:
        session = ClientSession(self.state, client)
        with self._sessions_lock:
            self.sessions[client.client_id] = session

    def _on_disconnect(self, client) -> None:
        with self._sessions_lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.close()

    def _load(self) -> None:
        from corepp.data import open_dataset

        st = self.state
        try:
            if self.config.data is None:
                st.set_progress(0, "preparing the built-in demo dataset")
                root = ensure_demo_dataset(self.config.demo, progress=lambda p, text: st.set_progress(p, text))
            else:
                root = self.config.data
            st.set_progress(0, f"opening {root}")
            st.set_dataset(open_dataset(root))
            self.data_ready_at = time.perf_counter()
        except CoreppError as err:
            st.error = str(err)
            st.set_progress(0, f"cannot open the data: {err}", done=True)
            return
        except Exception as err:  # noqa: BLE001 - the page must show the problem, not hang
            st.error = unexpected(err, f"opening {self.config.data or 'the demo dataset'}")
            st.set_progress(0, st.error, done=True)
            return
        if self.config.evaluate:
            st.evaluate_in_background()
        elif not st.table_complete:
            n = st.frames_evaluated()
            st.set_progress(100 * n / max(1, len(st.frames_by_name)),
                            f"Evaluation off. {st.have_text()}" + (f" (rows from {st.results_dir})" if n else ""),
                            done=True)
        if st.table is not None:
            st._emit("table")

    def wait_ready(self, timeout_s: float = 120.0) -> bool:
        """Block until the dataset is open (True) or the timeout / a load error (False)."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.state.ready:
                return True
            if self.state.error:
                return False
            time.sleep(0.05)
        return False

    def stop(self) -> None:
        with self._sessions_lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for s in sessions:
            s.close()
        if self.state is not None:
            self.state.close()
        if self.server is not None:
            self.server.stop()


def _demo_path(demo: DemoConfig) -> Path:
    """The demo folder (not generated here: generation runs on the loader thread, after serving starts)."""
    from corepp_viewer.demo import demo_dir

    return demo_dir(demo)


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``corepp-viewer: error: ...``), as every other bad input gets."""

    def error(self, message: str) -> NoReturn:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def _port(text: str) -> int:
    from corepp_viewer.serve import check_port

    try:
        port = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    try:
        check_port(port)
    except CoreppError as err:
        raise argparse.ArgumentTypeError(str(err).removeprefix("--port ")) from None
    return port


def _positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def parse_args(argv: list[str] | None = None) -> ViewerConfig:
    p = _Parser(prog="corepp-viewer", description="Inspect CoRe++ completions in the browser.")
    p.add_argument("--data", type=Path, default=None, help="dataset root (default: the built-in synthetic demo)")
    p.add_argument("--split", default="test")
    p.add_argument("--results", type=Path, default=None,
                   help="evaluation folder to load or compute into (default: a cache folder)")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default: loopback only)")
    p.add_argument("--port", type=_port, default=8080, help="0-65535; 0 = any free port (default: 8080)")
    p.add_argument("--no-evaluate", action="store_true", help="do not compute the results table in the background")
    p.add_argument("--chamfer-points", type=_positive_int, default=100_000)
    p.add_argument("--fast", action="store_true", help="complete frames on demand with bf16 where this machine computes it natively")
    a = p.parse_args(argv)
    return ViewerConfig(data=a.data, split=a.split, results=a.results, host=a.host, port=a.port,
                        evaluate=not a.no_evaluate, chamfer_points=a.chamfer_points, fast_meshing=a.fast)


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _check_paths(config: ViewerConfig) -> str | None:
    """The one-line problem with ``--data`` / ``--results``, or None (checked before anything starts)."""
    if config.data is not None:
        data = Path(config.data)
        if data.is_file():
            return f"--data {data}: is a file, not a dataset folder (give the folder that holds it)"
        if not data.is_dir():
            return f"--data {data}: dataset folder does not exist"
    if config.results is not None and Path(config.results).is_file():
        return f"--results {config.results}: is a file, not a folder"
    return None


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``corepp-viewer`` console script.

    Everything that can be checked is checked before the server starts (exit 1, one line naming the
    option); a results folder that cannot be written is not fatal: the page says so and shows what it has.
    """
    from corepp_viewer.serve import check_bind

    config = parse_args(sys.argv[1:] if argv is None else argv)
    problem = _check_paths(config)
    if problem is None:
        try:
            check_bind(config.host, config.port)
        except CoreppError as err:
            problem = str(err)
    if problem is not None:
        print(f"corepp-viewer: error: {problem}", file=sys.stderr)
        return 1
    # SIGTERM (service managers, `kill`) shuts down like Ctrl-C: the evaluation child stops, rows stay resumable.
    signal.signal(signal.SIGTERM, _interrupt)
    try:
        app = ViewerApp(config).start()
    except CoreppError as err:
        print(f"corepp-viewer: error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130
    try:
        if app.port_note:
            print(f"corepp-viewer: note: {app.port_note}", file=sys.stderr, flush=True)
        print(f"corepp viewer at {app.url}  (data: {config.data or 'built-in demo'}; results: "
              f"{app.state.results_dir})", flush=True)
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        pass
    finally:
        # A second signal while shutting down (``timeout`` signals the whole process group) must not turn a
        # clean stop into a traceback.
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        app.stop()
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
