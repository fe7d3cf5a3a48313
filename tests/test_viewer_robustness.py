"""The viewer under bad input and faults: host and port checked before anything starts, oversized HTTP requests
answered with a 4xx, a broken results folder said on the page while the page keeps serving, partial results
shown on every tab, and the Regions tab filling in live as rows arrive.

The rows of the live tests come from a stand-in for ``corepp evaluate`` (:func:`fake_evaluator`) that appends
prepared rows to ``rows.jsonl`` one at a time, so the monitor, the tables and the messages are tested without
the minutes a real evaluation takes (the real one runs in the slow tests of ``test_viewer_load``).
"""

from __future__ import annotations

import contextlib
import json
import socket
from pathlib import Path

import pytest
from test_viewer import viewer_assets, viewer_data  # noqa: F401  (session fixtures)
from viewer_helpers import fake_evaluator, fake_rows, session_for, wait_for

RAW_MARKERS = ("idxmax", "Traceback", "Errno", "NaN values", "skipna")


def dataset_state(data: Path, tmp: Path):
    """The viewer's shared state on ``data`` without a server (to know its frames)."""
    from corepp.data import open_dataset
    from corepp_viewer.config import ViewerConfig
    from corepp_viewer.state import SharedState

    st = SharedState(ViewerConfig(evaluate=False), results_dir=tmp / "unused")
    st.set_dataset(open_dataset(data))
    return st


def _page_text(session) -> str:
    return "\n".join([session.status.content, session.regions.size_md.content, session.regions.cultivar_md.content,
                      session.tubers.readout.metrics.content, *session.labels.values()])


# ---------------------------------------------------------------------------------------------- host and port
def test_port_and_host_are_checked_with_one_line_naming_the_option(capsys):
    from corepp.errors import CoreppError
    from corepp_viewer.app import main
    from corepp_viewer.serve import check_host, check_port

    for port in (99999, -5, 65536):
        with pytest.raises(CoreppError, match=r"--port"):
            check_port(port)
    check_port(0)
    check_port(65535)
    for host in ("999.1.1.1", "1.2.3", "8.8.8.8", "no-such-host.invalid", ""):
        with pytest.raises(CoreppError, match=r"--host"):
            check_host(host)
    check_host("127.0.0.1")
    check_host("localhost")

    for argv, code in ((["--port", "99999"], 2), (["--port", "-5"], 2), (["--port", "abc"], 2),
                       (["--host", "999.1.1.1", "--port", "0"], 1), (["--chamfer-points", "0"], 2)):
        with pytest.raises(SystemExit) if code == 2 else contextlib.nullcontext():
            assert main(argv) == code
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith("corepp-viewer: error:"), err
        option = next(a for a in argv if a.startswith("--"))
        assert option in err[0], err


def test_data_that_is_a_file_is_named_as_such(tmp_path, capsys):
    from corepp_viewer.app import main

    f = tmp_path / "ground_truth.csv"
    f.write_text("label\n")
    assert main(["--data", str(f), "--port", "0"]) == 1
    err = capsys.readouterr().err.strip()
    assert "is a file, not a dataset folder" in err and "\n" not in err


def test_busy_port_is_said_on_the_console(viewer_data, tmp_path):  # noqa: F811
    from corepp_viewer.app import ViewerApp, ViewerConfig

    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        app = ViewerApp(ViewerConfig(data=viewer_data, results=tmp_path, port=port, evaluate=False)).start()
        try:
            assert app.server.get_port() != port
            assert app.port_note == f"port {port} is in use; serving on {app.server.get_port()} instead"
        finally:
            app.stop()


# ---------------------------------------------------------------------------------------------- HTTP limits
def _raw_status(port: int, request: bytes) -> str:
    with socket.create_connection(("127.0.0.1", port), timeout=20) as c:
        c.sendall(request)
        data = b""
        while b"\r\n" not in data:
            chunk = c.recv(4096)
            if not chunk:
                break
            data += chunk
    return data.split(b"\r\n")[0].decode()


def test_long_urls_and_headers_get_a_4xx_and_the_server_stays_up():
    from corepp_viewer.serve import start_viser

    server = start_viser("127.0.0.1", 0, verbose=False)
    port = server.get_port()
    try:
        def get(target: str, headers: str = "") -> str:
            return _raw_status(port, f"GET {target} HTTP/1.1\r\nHost: x\r\n{headers}Connection: close\r\n\r\n".encode())

        assert get("/").endswith("200 OK")
        for n in (8_000, 20_000):
            assert get("/" + "a" * n).startswith("HTTP/1.1 414"), n
            assert get("/" + "ab/" * (n // 3)).startswith("HTTP/1.1 414"), n
        assert get("/" + "a" * 1000).startswith("HTTP/1.1 414")  # one segment longer than a file name
        assert get("/?q=" + "a" * 100_000).startswith("HTTP/1.1 414")
        assert get("/", "X-Big: " + "a" * 100_000 + "\r\n").startswith("HTTP/1.1 431")
        assert get("/../../etc/passwd").startswith("HTTP/1.1 404")
        assert get("/%2e%2e/%2e%2e/etc/passwd").startswith("HTTP/1.1 404")
        assert get("/").endswith("200 OK")
    finally:
        server.stop()


# ---------------------------------------------------------------------------------------------- results folder
def _app(data, results, **kw):
    from corepp_viewer.app import ViewerApp, ViewerConfig

    app = ViewerApp(ViewerConfig(data=data, results=results, port=0, fast_meshing=True, chamfer_points=2000,
                                 **kw)).start()
    assert app.wait_ready(60), app.state.error
    return app


def _session(app):
    return session_for(app)


def test_unwritable_results_folder_is_said_on_the_page_and_the_page_keeps_serving(viewer_data, viewer_assets,  # noqa: F811
                                                                                   tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("not a folder")
    app = _app(viewer_data, blocker / "res")  # cannot be created: its parent is a file
    try:
        st = app.state
        assert wait_for(lambda: st.progress.done, 30)
        assert "cannot be created" in st.results_problem and "Not evaluating" in st.progress.text
        s = _session(app)
        try:
            assert s.wait_idle(180) and not s.frame_worker.errors
            assert "cannot be created" in s.status.content
            assert s.labels["/compare/corepp_label"].startswith(("CoRe++ ", "CoRe++ failed"))
            assert not any(k in _page_text(s) for k in RAW_MARKERS)
        finally:
            s.close()
    finally:
        app.stop()


def test_read_only_results_with_rows_are_shown(viewer_data, viewer_assets, tmp_path, monkeypatch):  # noqa: F811
    from corepp_viewer.evaluation import EvaluationJob

    probe = dataset_state(viewer_data, tmp_path)
    rows = fake_rows(probe)
    res = tmp_path / "res"
    res.mkdir()
    n_frames = len(rows) // 3
    (res / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows[:12]))  # 4 frames
    monkeypatch.setattr(EvaluationJob, "writable_problem",
                        lambda self: f"the results folder {self.results_dir} is not writable (Read-only file system)")
    app = _app(viewer_data, res)
    try:
        st = app.state
        assert wait_for(lambda: st.progress.done, 30)
        assert "not writable" in st.results_problem
        assert st.frames_evaluated() == 4 and f"4 of {n_frames} frames" in st.progress.text
        s = _session(app)
        try:
            assert s.wait_idle(180)
            assert "not writable" in s.status.content
            assert f"4 of {n_frames} frames evaluated so far" in s.regions.size_md.content
            assert "Best CoRe++ band" in s.regions.size_md.content
        finally:
            s.close()
    finally:
        app.stop()


def test_partial_results_folder_shows_its_rows_on_every_tab_with_evaluation_off(viewer_data, viewer_assets,  # noqa: F811
                                                                                tmp_path):
    probe = dataset_state(viewer_data, tmp_path)
    rows = fake_rows(probe, failed_tuber=probe.tubers[0].tuber_id)
    names = [f.name for t in probe.tubers for f in t.frames]
    res = tmp_path / "res"
    res.mkdir()
    done = rows[: 3 * 5]  # 5 frames: tuber 0 (all CoRe++ failed) and 2 frames of tuber 1
    (res / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in done) + '{"frame": "cut by a ki')
    app = _app(viewer_data, res, evaluate=False)
    try:
        st = app.state
        assert st.results is not None and st.frames_evaluated() == 5
        assert "Evaluation off" in st.progress.text and f"5 of {len(names)} frames" in st.progress.text
        s = _session(app)
        try:
            assert s.wait_idle(180) and not s.frame_worker.errors
            text = s.regions.size_md.content
            assert f"5 of {len(names)} frames evaluated so far" in text and "Best CoRe++ band" in text
            assert not any(k in _page_text(s) for k in RAW_MARKERS), _page_text(s)
            counts = [t for t in s.regions.band_plot.figure.data if t.name == "frames"][0].text
            assert sum(int(c.split("/")[0]) for c in counts) == 5
            # Tubers tab: evaluated tubers first (by error), the readout from the table
            order = s.tubers.tuber_order()
            assert order[0] == st.tubers[1].tuber_id
            s.tubers.select_tuber(st.tubers[1].tuber_id)
            assert s.wait_idle(180)
            assert "results table" in s.tubers.readout.metrics.content
            # Frame and Comparison tabs: an evaluated frame's images and its completions with volumes
            assert s.frame.frame_name == s.frame_name and s.frame.img_rgb.image.shape[2] == 3
            assert s.labels["/compare/corepp_label"].startswith("CoRe++ ")
            # Latent tab: the endpoints come from the dataset; the strip is drawn
            s.show_tab("Latent")
            assert s.wait_idle(180) and len(s.latent.strip.stops) == 7
        finally:
            s.close()
    finally:
        app.stop()


def test_regions_fill_in_live_as_rows_arrive(viewer_data, viewer_assets, tmp_path, monkeypatch):  # noqa: F811
    from corepp_viewer import session as session_module
    from corepp_viewer.evaluation import EvaluationJob

    monkeypatch.setattr(session_module, "TABLE_REFRESH_S", 0.2)
    probe = dataset_state(viewer_data, tmp_path)
    rows = fake_rows(probe, failed_tuber=probe.tubers[-1].tuber_id)
    res = tmp_path / "res"
    cmd = fake_evaluator(tmp_path, rows, res / "rows.jsonl", delay_s=0.25, exit_code=0)
    monkeypatch.setattr(EvaluationJob, "command", lambda self, data_root: cmd)
    app = _app(viewer_data, res)
    try:
        st = app.state
        s = _session(app)
        try:
            seen: list[int] = []
            texts: list[str] = []

            def sample() -> bool:
                n = s.regions.shown_rows
                if n > 0 and (not seen or n != seen[-1]):
                    seen.append(n)
                    texts.append(s.regions.size_md.content + s.regions.cultivar_md.content + s.status.content)
                return st.progress.done or st.job.finished()

            wait_for(sample, 120, 0.05)
            assert wait_for(lambda: s.regions.shown_rows == len(rows), 30)
            # several partial tables shown on the way, growing
            partial = [n for n in seen if 0 < n < len(rows)]
            assert len(partial) >= 2 and partial == sorted(partial)
            assert any("evaluated so far" in t and "Best CoRe++ band" in t for t in texts)
            assert not any(k in t for t in texts for k in RAW_MARKERS)
        finally:
            s.close()
    finally:
        app.stop()


def test_a_killed_evaluation_is_said_in_words_and_the_rows_stay(viewer_data, viewer_assets, tmp_path,  # noqa: F811
                                                                monkeypatch):
    from corepp_viewer.evaluation import EvaluationJob

    probe = dataset_state(viewer_data, tmp_path)
    rows = fake_rows(probe)
    res = tmp_path / "res"
    cmd = fake_evaluator(tmp_path, rows[:6], res / "rows.jsonl", delay_s=0.05, exit_code=-9)
    monkeypatch.setattr(EvaluationJob, "command", lambda self, data_root: cmd)
    app = _app(viewer_data, res)
    try:
        st = app.state
        assert wait_for(lambda: st.progress.done, 60)
        assert "was killed (signal 9)" in st.results_problem and "a restart resumes" in st.results_problem
        assert st.frames_evaluated() == 2 and st.results is not None
    finally:
        app.stop()


def test_the_evaluation_job_reports_on_its_bus_and_never_touches_the_state(viewer_data, tmp_path,  # noqa: F811
                                                                           monkeypatch):
    """The job alone (no SharedState): what it finds arrives as reports on its bus, in order — the resume line,
    growing snapshots of the rows, "results ready"; a child that dies ends with one Stopped naming the signal."""
    from corepp.data import open_dataset
    from corepp_viewer import results as rs
    from corepp_viewer.config import ViewerConfig
    from corepp_viewer.evaluation import EvaluationJob
    from corepp_viewer.events import EventBus, JobReport, NewRows, Progress, Stopped

    dataset = open_dataset(viewer_data)
    tubers = [t for t in dataset.tubers(split="test") if t.frames]
    frames = rs.frame_index(tubers, ground_truth=True)
    probe = dataset_state(viewer_data, tmp_path)
    rows = fake_rows(probe)
    res = tmp_path / "res"
    res.mkdir()
    (res / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows[:3]))  # one frame already done
    first = rs.read_evaluation_rows(res, frames)
    assert first is not None and first.frames_evaluated() == 1
    monkeypatch.setattr(EvaluationJob, "command",
                        lambda self, data_root: fake_evaluator(tmp_path, rows[3:], res / "rows.jsonl", delay_s=0.05))
    bus: EventBus[JobReport] = EventBus()
    reports: list[JobReport] = []
    bus.subscribe(reports.append)
    job = EvaluationJob(ViewerConfig(), res, bus)
    job._run(dataset.root, frames, first)
    assert isinstance(reports[0], Progress) and "1 of " in reports[0].text and "already done" in reports[0].text
    snapshots = [r.table.n_rows for r in reports if isinstance(r, NewRows)]
    assert snapshots and snapshots == sorted(snapshots) and snapshots[-1] == len(rows)
    assert isinstance(reports[-1], Progress) and reports[-1].done and "results ready" in reports[-1].text
    assert not any(isinstance(r, Stopped) for r in reports)

    # Every row on disk: nothing to run, said at once.
    reports.clear()
    job._run(dataset.root, frames, rs.read_evaluation_rows(res, frames))
    assert reports == [Progress(100, "results ready", done=True)]

    # A child killed mid-way: the rows it wrote arrive, then one Stopped in words.
    killed = tmp_path / "killed"
    killed.mkdir()
    monkeypatch.setattr(EvaluationJob, "command", lambda self, data_root: fake_evaluator(
        tmp_path, rows[:6], killed / "rows.jsonl", delay_s=0.05, exit_code=-9))
    reports.clear()
    EvaluationJob(ViewerConfig(), killed, bus)._run(dataset.root, frames, None)
    assert isinstance(reports[-1], Stopped) and "was killed (signal 9)" in reports[-1].text
    assert [r.table.n_rows for r in reports if isinstance(r, NewRows)][-1] == 6


def test_complete_results_with_evaluation_off_say_results_ready(viewer_data, viewer_assets, tmp_path):  # noqa: F811
    """Every row on disk and --no-evaluate: the status says the results are ready (it said "opening ..." for
    ever)."""
    probe = dataset_state(viewer_data, tmp_path)
    res = tmp_path / "res"
    res.mkdir()
    (res / "rows.jsonl").write_text("".join(json.dumps(r) + "\n" for r in fake_rows(probe)))
    app = _app(viewer_data, res, evaluate=False)
    try:
        st = app.state
        assert wait_for(lambda: st.progress.done, 30), st.progress
        assert st.progress.text.startswith("results ready") and st.progress.percent == 100
    finally:
        app.stop()
