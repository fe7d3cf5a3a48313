"""Results folders (corepp.outdir): a folder belongs to one command, one writer at a time, tables written
atomically. Case numbers (N12-N14, N32-N34) refer to the bad-input table of the project's review.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest

from corepp.cli import main
from corepp.data import open_dataset
from corepp.errors import CoreppError
from corepp.outdir import LOCK, MARKER, claim, locked, owner_problem, write_atomic


def _err_line(capsys) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


@pytest.fixture()
def data(tiny_assets, monkeypatch) -> Path:
    """The tiny synthetic dataset, with its weights as the defaults (COREPP_ASSETS)."""
    monkeypatch.setenv("COREPP_ASSETS", str(tiny_assets.assets))
    return tiny_assets.root


def _evaluate(data: Path, out: Path, *extra: str) -> list[str]:
    return ["evaluate", "--data", str(data), "--split", "test", "--methods", "linear", "--chamfer-points", "200",
            "--out", str(out), *extra]


def _predict(data: Path, out: Path) -> list[str]:
    return ["predict", str(data), "--out", str(out), "--methods", "linear"]


def test_n33_n34_evaluate_and_predict_refuse_each_others_folder(data, tmp_path, capsys):
    pred, ev = tmp_path / "pred", tmp_path / "ev"
    assert main(_predict(data, pred)) == 0
    assert main(_evaluate(data, ev)) == 0
    capsys.readouterr()
    before = {p: (p / "frames.parquet").read_bytes() for p in (pred, ev)}
    assert main(_evaluate(data, pred)) == 1
    assert "holds the results of corepp predict; corepp evaluate will not replace them" in _err_line(capsys)
    assert main(_predict(data, ev)) == 1
    assert "holds the results of corepp evaluate; corepp predict will not replace them" in _err_line(capsys)
    assert main(_evaluate(data, pred, "--restart")) == 1  # --restart discards only evaluate's own results
    _err_line(capsys)
    assert {p: (p / "frames.parquet").read_bytes() for p in (pred, ev)} == before
    # A folder written before the marker existed is recognised by the files only one command writes.
    (pred / MARKER).unlink()
    assert main(_evaluate(data, pred)) == 1
    assert "corepp predict" in _err_line(capsys)
    # Each command still resumes its own folder.
    assert main(_evaluate(data, ev)) == 0 and main(_predict(data, pred)) == 0


def test_a_damaged_marker_is_refused_never_overwritten(data, tmp_path, capsys):
    out = tmp_path / "ev"
    assert main(_evaluate(data, out)) == 0
    capsys.readouterr()
    (out / MARKER).write_text('{"kind": "corepp-out')
    for argv in (_evaluate(data, out), _predict(data, out), _evaluate(data, out, "--restart")):
        assert main(argv) == 1
        err = _err_line(capsys)
        assert f"{MARKER} is damaged" in err and "cannot tell whose results" in err
    assert (out / MARKER).read_text() == '{"kind": "corepp-out'


def test_n32_the_viewer_does_not_evaluate_into_a_predict_output_with_a_damaged_manifest(data, tmp_path, capsys,
                                                                                         monkeypatch):
    from corepp_viewer.config import ViewerConfig
    from corepp_viewer.evaluation import EvaluationJob
    from corepp_viewer.state import SharedState

    pred = tmp_path / "pred"
    assert main(_predict(data, pred)) == 0
    (pred / "predict.json").write_text("{ damaged")
    before = (pred / "frames.parquet").read_bytes()

    def no_child(self, data_root):
        raise AssertionError("the background evaluation was started in a predict output")

    monkeypatch.setattr(EvaluationJob, "command", no_child)
    for marker in ("intact", "damaged", "gone"):
        if marker == "damaged":
            (pred / MARKER).write_text("garbage")
        elif marker == "gone":
            (pred / MARKER).unlink()
        st = SharedState(ViewerConfig(evaluate=True), results_dir=pred)
        st.set_dataset(open_dataset(data))
        st.job._run(st.dataset.root, st.frame_index, st.results)
        assert "Not evaluating in the background" in st.results_problem, marker
        assert ("damaged" if marker == "damaged" else "corepp predict") in st.results_problem
        assert "Not evaluating in the background" in capsys.readouterr().err  # the terminal says it too
    assert (pred / "frames.parquet").read_bytes() == before and not (pred / "rows.jsonl").exists()


_HOLDER = textwrap.dedent("""
    import sys, time
    from corepp.outdir import locked
    with locked(sys.argv[1], "evaluate"):
        print("locked", flush=True)
        time.sleep(60)
""")


def test_n12_n13_a_second_writer_refuses_naming_the_running_one(data, tmp_path, capsys, caplog):
    out = tmp_path / "ev"
    out.mkdir()
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path)}
    first = subprocess.Popen([sys.executable, "-c", _HOLDER, str(out)], stdout=subprocess.PIPE, text=True, env=env)
    try:
        assert first.stdout is not None and first.stdout.readline().strip() == "locked"
        for argv in (_evaluate(data, out), _evaluate(data, out, "--meshing", "hull")):  # same settings, or others
            assert main(argv) == 1
            err = _err_line(capsys)
            assert f"is being written by another run (pid {first.pid}" in err and "-c" in err
        assert not (out / "rows.jsonl").exists() and not (out / "config.json").exists()
    finally:
        first.kill()
        first.wait()
    # The lock went with the process (however it died): the next run takes the folder over, with a warning.
    with caplog.at_level(logging.WARNING):
        assert main(_evaluate(data, out)) == 0
    assert f"taking over a lock left by pid {first.pid}" in caplog.text
    assert (out / LOCK).read_text() == ""  # released: emptied, not deleted


# A real `corepp evaluate`, slowed down before its first batch so that a second one surely starts meanwhile.
_SLOW_EVALUATE = textwrap.dedent("""
    import sys, time
    from pathlib import Path
    from corepp import evaluate as ev
    real = ev._Evaluator.rows
    def slow(self, *args, **kwargs):
        print("writing", flush=True)
        go, t = Path(sys.argv[1]), time.monotonic()
        while not go.exists() and time.monotonic() - t < 300:  # until the test has run the second writers
            time.sleep(0.1)
        return real(self, *args, **kwargs)
    ev._Evaluator.rows = slow
    from corepp.cli import main
    sys.exit(main(sys.argv[2:]))
""")


def test_n12_n13_two_evaluates_at_once_the_second_refuses(data, tmp_path):
    out = tmp_path / "ev"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(sys.path), "OMP_NUM_THREADS": "1"}
    go = tmp_path / "go"
    first = subprocess.Popen([sys.executable, "-c", _SLOW_EVALUATE, str(go), *_evaluate(data, out)],
                             stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    try:
        assert first.stdout is not None and first.stdout.readline().strip() == "writing"
        for extra in ((), ("--meshing", "hull")):  # N12: the same settings; N13: others
            second = subprocess.run([sys.executable, "-m", "corepp.cli", *_evaluate(data, out, *extra)],
                                    capture_output=True, text=True, env=env, timeout=300)
            assert second.returncode == 1, second.stderr
            assert f"is being written by another run (pid {first.pid}" in second.stderr
            assert len(second.stderr.strip().splitlines()) == 1 and "Traceback" not in second.stderr
    finally:
        go.touch()  # let the first writer go on (also when an assertion failed)
    assert first.wait(300) == 0, first.stderr.read() if first.stderr else ""
    rows = [json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines()]
    n_frames = len(open_dataset(data).frames(split="test"))
    assert len(rows) == n_frames == len({(r["frame"], r["method"]) for r in rows})  # no duplicate, no mixed rows
    assert json.loads((out / "config.json").read_text())["completion"]["meshing"] == "star"  # the first run's settings


def test_claim_and_lock_in_the_library(tmp_path, caplog):
    out = tmp_path / "o"
    out.mkdir()
    (out / LOCK).write_text(json.dumps({"pid": 2**22 + 12345, "host": "h", "command": "corepp evaluate x",
                                        "since": "then"}))
    with caplog.at_level(logging.WARNING), locked(out, "predict"):
        claim(out, "predict")
        with pytest.raises(CoreppError, match=f"pid {os.getpid()}"):
            with locked(out, "predict"):  # a second lock, even in the same process, is refused
                pass
    assert "no longer running" in caplog.text
    assert owner_problem(out, "predict") == "" and "corepp predict" in owner_problem(out, "evaluate")


def test_n14_a_full_disk_keeps_the_last_good_table_and_names_the_file(data, tmp_path, capsys, monkeypatch):
    out = tmp_path / "ev"
    assert main(_evaluate(data, out)) == 0
    capsys.readouterr()
    good = pd.read_parquet(out / "frames.parquet")

    def full(self, path, *args, **kwargs):
        Path(path).write_bytes(b"PAR1 half a table")
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(pd.DataFrame, "to_parquet", full)
    assert main(_evaluate(data, out)) == 1  # the rerun resumes every row and rewrites the tables
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
    assert f"{out / 'frames.parquet'}: cannot write (No space left on device); the previous one is kept" in err
    pd.testing.assert_frame_equal(pd.read_parquet(out / "frames.parquet"), good)
    assert not [p for p in out.iterdir() if ".tmp-" in p.name]  # no temporary left behind


def test_write_atomic_names_the_file_and_keeps_the_old_one(tmp_path):
    path = tmp_path / "t.txt"
    path.write_text("old")

    def fail(tmp: Path) -> None:
        tmp.write_text("ne")
        raise OSError(errno.ENOSPC, "No space left on device")

    with pytest.raises(CoreppError, match="t.txt: cannot write .No space left on device.; the previous one is kept"):
        write_atomic(path, fail)
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["t.txt"]
