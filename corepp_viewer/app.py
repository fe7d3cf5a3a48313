"""``corepp-viewer``: the viser web app to inspect completions, errors and the latent space.

Start-up order is what makes the page usable at once: the server binds and prints its URL first; a loader
thread then opens the dataset (or generates the built-in demo set once), and the evaluation runs in the
background. Whatever is ready is usable: a frame picked before the results table exists is completed on
demand, and the table, the worst-first order and the region chart fill in as rows arrive.

Usage::

    corepp-viewer                           # built-in synthetic demo (generated once into the cache)
    corepp-viewer --data DIR [--split test] [--split-file PATH|paper] [--season YEAR] [--results DIR]
                  [--host 127.0.0.1] [--port 8080]
    corepp-viewer --results PREDICT_OUT [--data DIR]   # a `corepp predict` output (no ground truth)
"""

from __future__ import annotations

import signal
import sys
import threading
import time
from pathlib import Path

import viser

from corepp.data import open_dataset
from corepp.errors import CoreppError
from corepp_viewer.config import ViewerConfig, parse_args
from corepp_viewer.demo import demo_dir, ensure_demo_dataset, results_dir_for
from corepp_viewer.frames import unexpected
from corepp_viewer.prefetch import start_prefetch
from corepp_viewer.results import is_predict_output, predict_data_roots, predict_n_frames
from corepp_viewer.serve import check_bind, port_problem, start_viser
from corepp_viewer.session import COMPARE_VIEW, ClientSession
from corepp_viewer.state import SharedState


class ViewerApp:
    """The server, the shared state and one :class:`ClientSession` per connected browser.

    Args:
        config: See :class:`~corepp_viewer.config.ViewerConfig`.
    """

    def __init__(self, config: ViewerConfig = ViewerConfig()) -> None:
        self.config = config
        self.sessions: dict[int, ClientSession] = {}
        self._sessions_lock = threading.Lock()
        self.server: viser.ViserServer | None = None
        self.state: SharedState | None = None
        self.loader: threading.Thread | None = None
        self.data_ready_at: float | None = None
        self.port_note: str | None = None
        self.loaded = threading.Event()  # the loader is through: dataset open (or failed) and the status says so
        self.data: Path | None = None  # the dataset opened (None: the built-in demo)

    @property
    def url(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else "localhost"
        assert self.server is not None, "start() the viewer first"
        return f"http://{host}:{self.server.get_port()}"

    def data_root(self) -> Path | None:
        """The dataset to open: ``--data``, else the data a predict output names, else None (the demo)."""
        if self.config.data is not None:
            return self.config.data
        if self.config.results is not None and is_predict_output(self.config.results):
            roots = predict_data_roots(self.config.results)
            if not roots:
                raise CoreppError(f"--results {self.config.results}: a corepp predict output whose predict.json "
                                  "names no dataset folder; give --data DIR")
            return roots[0]
        return None

    def start(self) -> ViewerApp:
        """Bind and serve now; load the data and evaluate in the background.

        Raises:
            CoreppError: The host or port cannot be served (checked before anything else starts), or a
                predict output names no dataset.
        """
        self.data = data = self.data_root()
        results = self.config.results
        if results is None:  # for the demo the folder is known before generation
            results = results_dir_for(data if data is not None else demo_dir(self.config.demo), self.config.split,
                                      split_file=self.config.split_file, season=self.config.season)
        check_bind(self.config.host, self.config.port)
        self.port_note = port_problem(self.config.host, self.config.port)
        self.state = SharedState(self.config, results_dir=results)
        self.server = server = start_viser(self.config.host, self.config.port, label="corepp viewer", verbose=False)
        if self.config.port and server.get_port() != self.config.port:
            self.port_note = (f"port {self.config.port} is {self.port_note or 'not available'}; serving on "
                              f"{server.get_port()} instead")
        else:
            self.port_note = None
        server.gui.configure_theme(titlebar_content=None, dark_mode=False)
        server.initial_camera.position = COMPARE_VIEW.position
        server.initial_camera.look_at = COMPARE_VIEW.look_at
        server.on_client_connect(self._on_connect)
        server.on_client_disconnect(self._on_disconnect)
        self.loader = threading.Thread(target=self._load, args=(data,), name="corepp-loader", daemon=True)
        self.loader.start()
        return self

    def _on_connect(self, client: viser.ClientHandle) -> None:
        assert self.state is not None  # clients connect only after start() made it
        session = ClientSession(self.state, client)
        with self._sessions_lock:
            self.sessions[client.client_id] = session

    def _on_disconnect(self, client: viser.ClientHandle) -> None:
        with self._sessions_lock:
            session = self.sessions.pop(client.client_id, None)
        if session is not None:
            session.close()

    def _load(self, data: Path | None) -> None:
        try:
            self._open(data)
        finally:
            self.loaded.set()

    def _open(self, data: Path | None) -> None:
        st = self.state
        assert st is not None  # start() makes it before this thread
        # Read before the dataset is published, so the page's first words after it are the final ones.
        written = predict_n_frames(st.results_dir) if st.predict else None
        try:
            if data is None:
                st.set_progress(0, "preparing the built-in demo dataset")
                data = ensure_demo_dataset(self.config.demo, progress=lambda p, text: st.set_progress(p, text))
            st.set_progress(0, f"opening {data}")
            st.set_dataset(open_dataset(data, split_file=self.config.split_file))
            self.data_ready_at = time.perf_counter()
        except CoreppError as err:
            st.error = str(err)
            st.set_progress(0, f"cannot open the data: {err}", done=True)
            # As the page says it; one write, so the line does not interleave with the URL line of the main thread.
            print(f"corepp-viewer: error: cannot open the data: {err}\n", end="", file=sys.stderr, flush=True)
            return
        except Exception as err:  # noqa: BLE001 - the page must show the problem, not hang
            st.error = unexpected(err, f"opening {data or 'the demo dataset'}")
            st.set_progress(0, st.error, done=True)
            print(f"corepp-viewer: error: {st.error}\n", end="", file=sys.stderr, flush=True)
            return
        n = st.frames_evaluated()
        if st.predict:
            # Frames with a row of any method (a prediction may hold no CoRe++ row), of those on disk now.
            n = int(st.results.rows["frame"].nunique()) if st.results is not None else 0
            gone = f"; {written - n} predicted frame(s) are no longer on disk" if written and written > n else ""
            st.set_progress(100, f"corepp predict output {st.results_dir}: {n} of {len(st.frames_by_name)} frames "
                            f"predicted{gone} (no ground truth: nothing to evaluate)", done=True)
        elif self.config.evaluate:
            st.start_evaluation()
        elif not st.results_complete():
            st.set_progress(100 * n / max(1, len(st.frames_by_name)),
                            f"Evaluation off. {st.have_text()}" + (f" (rows from {st.results_dir})" if n else ""),
                            done=True)
        else:  # complete rows on disk and nothing to evaluate: say so (the status said "opening ..." for ever)
            st.set_progress(100, f"results ready: {len(st.frames_by_name)} frames ({st.results_dir})", done=True)
        if st.results is not None:
            st.bus.emit("table")
        # Load the models, complete the first frame and mesh the Latent tab's default stops in the background
        # now, so that a page's first readout and the tab's first visit do not wait for them.
        start_prefetch(st)

    def wait_ready(self, timeout_s: float = 120.0) -> bool:
        """Block until the dataset is open and the status says what comes next (True), or the timeout / a load
        error (False)."""
        st = self.state
        assert st is not None, "start() the viewer first"
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if st.ready and self.loaded.is_set():
                return True
            if st.error:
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


def startup_text(data: Path | None, results: Path, predict: bool) -> str:
    """What the console says it serves: the dataset actually opened (a predict output's own data, not "the
    built-in demo") and the results folder, named as a prediction or an evaluation."""
    what = f"data: {data}" if data is not None else "data: built-in demo"
    return f"{what}; {'corepp predict output' if predict else 'results'}: {results}"


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``corepp-viewer`` console script.

    Everything that can be checked is checked before the server starts (exit 1, one line naming the
    option); a results folder that cannot be written is not fatal: the page says so and shows what it has.
    """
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
        assert app.state is not None  # start() made it
        served = startup_text(app.data, app.state.results_dir, app.state.predict)
        print(f"corepp viewer at {app.url}  ({served})", flush=True)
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
