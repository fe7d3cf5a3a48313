"""Bad inputs to the CLIs (complete, complete-cloud, evaluate, training): one clear line naming the file or
option, a non-zero exit, nothing computed or half-written (the cases of shared/spec/bad-inputs.md).

Case numbers in the test names refer to that table.
"""

from __future__ import annotations

import json
import shutil
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from corepp import layout, weights
from corepp.camera import Intrinsics
from corepp.cli import main
from corepp.complete import Completer, CompleterConfig
from corepp.data import open_dataset, write_points_ply
from corepp.errors import CoreppError
from corepp.evaluate import EvaluateConfig, evaluate
from corepp.plausibility import check_frame
from corepp.records import FrameImages
from corepp.summaries import group_stats


def _err_line(capsys) -> str:
    """stderr of the last command, which must be exactly one line (no traceback, no usage block)."""
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err
    assert len(err.splitlines()) == 1, err
    return err


def _paths(tiny, method: str = "linear") -> dict:
    a = tiny.assets
    return {
        "decoder_path": a / "decoder",
        "encoder_path": a / f"encoder_{method}",
        "baseline_path": a / "baseline.json",
    }


@pytest.fixture()
def tiny_copy(tiny_assets, tmp_path, monkeypatch) -> Path:
    """A writable copy of the tiny synthetic dataset, with its weights as the defaults (COREPP_ASSETS)."""
    monkeypatch.setenv("COREPP_ASSETS", str(tiny_assets.assets))
    root = tmp_path / "data"
    shutil.copytree(tiny_assets.root, root)
    return root


def _test_frame(root: Path):
    return open_dataset(root).frames(split="test")[0]


def _rewrite_frame(frame, *, rgba: np.ndarray | None = None, depth: np.ndarray | None = None) -> None:
    if rgba is not None:
        assert cv2.imwrite(str(frame.rgb_path), rgba)
    if depth is not None:
        assert cv2.imwrite(str(frame.depth_path), depth)


def _read_frame(frame) -> tuple[np.ndarray, np.ndarray]:
    return cv2.imread(str(frame.rgb_path), cv2.IMREAD_UNCHANGED), cv2.imread(
        str(frame.depth_path), cv2.IMREAD_UNCHANGED
    )


@contextmanager
def _unwritable(folder: Path) -> Iterator[Path]:
    """``folder`` made unwritable (``chattr +i`` when running as root, else mode 0555); skips if impossible."""
    folder.mkdir(parents=True, exist_ok=True)
    undo = None
    if subprocess.run(["chattr", "+i", str(folder)], capture_output=True).returncode == 0:
        undo = ["chattr", "-i", str(folder)]
    else:
        folder.chmod(0o555)
    try:
        try:
            (folder / ".probe").touch()
        except OSError:
            yield folder
        else:
            (folder / ".probe").unlink()
            pytest.skip("cannot make a folder unwritable here")
    finally:
        if undo:
            subprocess.run(undo, check=True)
        folder.chmod(0o755)


# ----------------------------------------------------------------------------------------- complete


def test_case2_frame_outside_a_dataset_names_the_file(tmp_path, capsys):
    assert main(["complete", str(tmp_path / "nowhere" / "x_rgb_001.png")]) == 1
    err = _err_line(capsys)
    assert "x_rgb_001.png" in err and "does not exist" in err
    lone = tmp_path / "x_rgb_001.png"
    lone.write_bytes(b"")
    assert main(["complete", str(lone)]) == 1
    err = _err_line(capsys)
    assert "x_rgb_001.png" in err and "not inside a dataset" in err


@pytest.mark.parametrize("method", ["linear", "corepp"])
def test_case9_14_implausible_mask_or_depth_fails_for_every_method(tiny_assets, method):
    frame = open_dataset(tiny_assets.root).frames(split="test")[0]
    img = frame.load()
    full = FrameImages(rgb=img.rgb, depth_mm=img.depth_mm, mask=np.ones_like(img.mask))
    saturated = FrameImages(rgb=img.rgb, depth_mm=np.full_like(img.depth_mm, 65535), mask=img.mask)
    completer = Completer(CompleterConfig(method=method), **_paths(tiny_assets, method))
    r_full, r_sat, r_ok = completer.complete_batch([(full, frame.intrinsics), (saturated, frame.intrinsics), frame])
    assert r_full.status == "failed" and r_full.volume_ml is None and "mask covers 100 %" in r_full.reason
    assert r_sat.status == "failed" and r_sat.volume_ml is None and "65535 mm" in r_sat.reason
    assert "mask covers" not in r_ok.reason and "depth under" not in r_ok.reason  # the real frame is not refused


D405 = Intrinsics(width=1280, height=720, fx=653.8, fy=652.1, cx=643.5, cy=366.1)


def _blob(mask: np.ndarray, row: int, col: int, half_rows: int, half_cols: int) -> None:
    rows, cols = np.mgrid[: mask.shape[0], : mask.shape[1]]
    mask |= ((rows - row) / half_rows) ** 2 + ((cols - col) / half_cols) ** 2 <= 1.0


def _check(mask: np.ndarray, depth_mm: float = 310.0, intrinsics: Intrinsics = D405, rgb=None):
    depth = np.full(mask.shape, depth_mm, np.uint16)
    if rgb is None:
        rgb = np.random.default_rng(0).integers(0, 256, (*mask.shape, 3), dtype=np.uint8)
    return check_frame(rgb, depth, mask, intrinsics)


def test_check_frame_accepts_one_tuber_sized_mask():
    mask = np.zeros((720, 1280), bool)
    _blob(mask, 360, 600, 70, 110)  # 220 x 140 px at 310 mm: 105 x 67 mm
    verdict = _check(mask)
    assert verdict.ok and verdict.warnings == [] and np.array_equal(verdict.mask, mask)


@pytest.mark.parametrize("case, problem", [
    ("N16 one pixel", "mask has 1 pixel(s): too few to be a tuber"),
    ("N23 two blobs", "mask has 2 separate regions"),
    ("14 all 255", "mask covers 100 % of the frame"),
    ("9 saturated depth", "beyond the 2000 mm a belt camera sees"),
    ("speck-sized tuber", "no tuber is that small"),
    ("N19 depth in 0.1 mm", "declare depth_scale 10000"),
])
def test_check_frame_refuses_what_cannot_be_one_tuber(case, problem):
    mask = np.zeros((720, 1280), bool)
    depth, k = 310.0, D405
    if case.startswith("N16"):
        mask[400, 600] = True
    elif case.startswith("N23"):
        _blob(mask, 300, 400, 60, 90)
        _blob(mask, 420, 900, 50, 80)
    elif case.startswith("14"):
        mask[:] = True
    else:
        _blob(mask, 360, 600, 70, 110)
    if case.startswith("9"):
        depth = 65535
    elif case.startswith("speck"):
        mask[:] = False
        _blob(mask, 360, 600, 4, 6)  # 13 x 9 px: 6 mm long
    elif case.startswith("N19"):
        k = Intrinsics(width=1280, height=720, fx=653.8, fy=652.1, cx=643.5, cy=366.1, depth_scale=10000.0)
    verdict = _check(mask, depth, k)
    assert not verdict.ok and problem in verdict.problem, verdict.problem


def test_check_frame_warns_of_specks_holes_size_and_blank_rgb():
    mask = np.zeros((720, 1280), bool)
    _blob(mask, 360, 600, 70, 110)
    mask[360:366, 600:606] = False  # a hole (a specular highlight the segmentation missed)
    mask[100:103, 100:103] = True  # a speck far away
    verdict = _check(mask)
    assert verdict.ok
    assert any("1 speck(s) apart from the tuber (9 px): removed" in w for w in verdict.warnings)
    assert any("1 hole(s) inside the tuber (36 px): filled" in w for w in verdict.warnings)
    assert not verdict.mask[101, 101] and verdict.mask[362, 602]  # the speck removed, the hole filled
    small = np.zeros((720, 1280), bool)
    _blob(small, 360, 600, 20, 25)  # 51 x 41 px at 310 mm: 24 x 20 mm, a small marble
    assert any("outside the real tubers'" in w for w in _check(small).warnings)
    grey = np.full((720, 1280, 3), 128, np.uint8)
    assert any("rgb under the mask is uniform" in w for w in _check(small, rgb=grey).warnings)


def test_case14_cli_all_255_alpha_is_a_failure(tiny_copy, tmp_path, capsys):
    frame = _test_frame(tiny_copy)
    rgba, _ = _read_frame(frame)
    rgba[..., 3] = 255
    _rewrite_frame(frame, rgba=rgba)
    assert main(["complete", str(frame.rgb_path), "--method", "linear", "--out", str(tmp_path / "o")]) == 1
    out = capsys.readouterr().out
    assert "FAILED" in out and "mask covers" in out and "volume_ml" not in out


def test_case13_tuber_cut_by_the_border_is_warned_in_the_output(tiny_copy, tmp_path, capsys):
    frame = _test_frame(tiny_copy)
    rgba, depth = _read_frame(frame)
    cols = np.nonzero((rgba[..., 3] > 0).any(axis=0))[0]
    shift = int(cols.min() + 0.65 * (cols.max() - cols.min()))  # 35 % of the tuber left in view
    rgba, depth = np.roll(rgba, -shift, axis=1), np.roll(depth, -shift, axis=1)
    rgba[:, -shift:, 3] = 0  # what rolled round is out of view, not a second blob on the other side
    _rewrite_frame(frame, rgba=rgba, depth=depth)
    assert main(["complete", str(frame.rgb_path), "--method", "linear", "--out", str(tmp_path / "o")]) == 0
    out = capsys.readouterr().out
    assert "volume_ml" in out and "WARNING: tuber touches the image border" in out


def test_case47_48_complete_out_unwritable_or_a_file_before_any_work(tiny_copy, tmp_path, capsys, monkeypatch):
    frame = _test_frame(tiny_copy)

    def no_models(*args, **kwargs):
        raise AssertionError("the models were loaded before --out was checked")

    monkeypatch.setattr(Completer, "__init__", no_models)
    a_file = tmp_path / "a_file"
    a_file.write_text("x")
    assert main(["complete", str(frame.rgb_path), "--out", str(a_file)]) == 1
    assert "a_file: is a file" in _err_line(capsys)
    with _unwritable(tmp_path / "ro") as ro:
        assert main(["complete", str(frame.rgb_path), "--out", str(ro / "sub")]) == 1
        assert "cannot write there" in _err_line(capsys)


# ----------------------------------------------------------------------------------------- complete-cloud


@pytest.fixture()
def clouds(tiny_assets, tmp_path) -> dict[str, Path]:
    """A real partial cloud of the tiny set in metres, the same in millimetres, and a 3-point one."""
    from corepp.data import load_partial_cloud

    pcd = next(f.pcd_path for f in open_dataset(tiny_assets.root).frames() if f.pcd_path is not None)
    pts, _ = load_partial_cloud(pcd)
    out = {
        "ok": tmp_path / "ok_pcd_001.ply",
        "mm": tmp_path / "mm_pcd_001.ply",
        "three": tmp_path / "three_pcd_001.ply",
    }
    write_points_ply(out["ok"], pts)
    write_points_ply(out["mm"], pts * 1000.0)
    write_points_ply(out["three"], pts[:3])
    return out


@pytest.mark.parametrize("name, problem", [("three", "at least 10 points"), ("mm", "must be in metres")])
def test_case24_25_bad_cloud_is_refused_naming_the_file_before_the_decoder_loads(clouds, name, problem, tmp_path,
                                                                                 capsys, monkeypatch):
    monkeypatch.setenv("COREPP_ASSETS", str(tmp_path / "no_weights_here"))  # loading them would fail differently
    assert main(["complete-cloud", str(clouds[name]), "--iterations", "5", "--out", str(tmp_path / "m.ply")]) == 1
    err = _err_line(capsys)
    assert clouds[name].name in err and problem in err
    assert not (tmp_path / "m.ply").exists()


@pytest.mark.parametrize("value", ["0", "-5"])
def test_case27_iterations_must_be_positive(clouds, value, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["complete-cloud", str(clouds["ok"]), "--iterations", value])
    assert exc.value.code == 2
    err = _err_line(capsys)
    assert "--iterations" in err and ">= 1" in err


def test_case27_a_fit_that_never_ran_is_an_error(tiny_assets, clouds):
    from corepp.cloud_fit import CloudFitConfig
    from corepp.train.config import ReconstructConfig
    from corepp.train.reconstruct import reconstruct_from_samples
    from corepp.weights import load_model

    decoder, _ = load_model(tiny_assets.assets / "decoder")
    with pytest.raises(CoreppError, match="iterations >= 1"):
        CloudFitConfig(max_iterations=0)
    with pytest.raises(CoreppError, match="iterations >= 1"):
        reconstruct_from_samples(decoder, [], config=ReconstructConfig(iterations=-5))


@pytest.mark.parametrize("argv", [
    ["complete-cloud", "CLOUD", "--threads", "-1"],
    ["train-decoder", "--data", "D", "--out", "o", "--threads", "-1"],
    ["train-encoder", "--data", "D", "--decoder", "d", "--latents", "l", "--out", "o", "--threads", "0"],
    ["train-encoder", "--data", "D", "--decoder", "d", "--latents", "l", "--out", "o", "--epochs", "0"],
    ["reconstruct", "--data", "D", "--out", "o", "--iterations", "0"],
    ["evaluate", "--data", "D", "--out", "o", "--workers", "-1"],
    ["evaluate", "--data", "D", "--out", "o", "--tubers", "-1"],  # case 52
    ["evaluate", "--data", "D", "--out", "o", "--chamfer-points", "0"],  # case 53
    ["evaluate", "--data", "D", "--out", "o", "--fit-iterations", "0"],
    ["evaluate", "--data", "D", "--out", "o", "--batch", "0"],
])
def test_case28_52_53_numeric_options_are_checked_by_the_parser(argv, clouds, capsys):
    argv = [str(clouds["ok"]) if a == "CLOUD" else a for a in argv]
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    err = _err_line(capsys)
    option = next(a for a in reversed(argv) if a.startswith("--"))
    assert f"argument {option}: must be >=" in err


def test_case33_nan_weights_are_refused_at_load_naming_the_file(tmp_path, clouds, capsys):
    from corepp.models import DeepSDFDecoder
    from corepp.weights import load_model, save_model

    torch.manual_seed(0)
    dec = DeepSDFDecoder(16, hidden=64, n_layers=4)
    with torch.no_grad():
        next(dec.parameters())[0] = float("nan")
    save_model(dec, tmp_path / "nan", manifest={})  # sha256 matches: only the values are bad
    with pytest.raises(CoreppError, match="NaN or infinite") as exc:
        load_model(tmp_path / "nan")
    assert exc.value.path == tmp_path / "nan.safetensors"
    assert main(["complete-cloud", str(clouds["ok"]), "--decoder", str(tmp_path / "nan"), "--iterations", "5",
                 "--out", str(tmp_path / "m.ply")]) == 1
    assert "nan.safetensors: weights hold NaN" in _err_line(capsys)


def test_case47_complete_cloud_out_unwritable_before_any_work(clouds, tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("COREPP_ASSETS", str(tmp_path / "no_weights_here"))
    with _unwritable(tmp_path / "ro") as ro:
        assert main(["complete-cloud", str(clouds["ok"]), "--out", str(ro / "m.ply")]) == 1
        err = _err_line(capsys)
        assert "m.ply" in err and "cannot write there" in err
    assert main(["complete-cloud", str(clouds["ok"]), "--out", str(tmp_path)]) == 1
    assert "is a folder" in _err_line(capsys)


# ----------------------------------------------------------------------------------------- evaluate


def _eval_argv(root: Path, out: Path, *extra: str) -> list[str]:
    return ["evaluate", "--data", str(root), "--split", "test", "--methods", "linear", "--chamfer-points", "500",
            "--out", str(out), *extra]


def _rows(out: Path) -> list[dict]:
    return [json.loads(line) for line in (out / "rows.jsonl").read_text().splitlines()]


def test_case20_tuber_folder_linking_to_itself_is_one_line(tiny_public, tmp_path, capsys):
    loop = layout.rgb_path(tiny_public, "R1-1", "300").parent.parent / "loop"
    loop.symlink_to("loop")
    assert main(["evaluate", "--data", str(tiny_public), "--out", str(tmp_path / "o")]) == 1
    err = _err_line(capsys)
    assert "loop" in err and "symbolic links" in err


def test_case35_no_frames_leaves_nothing_behind(tiny_public, tmp_path):
    out = tmp_path / "o"
    no_frames = [t for t in open_dataset(tiny_public).tubers(split="train") if not t.frames]
    assert no_frames
    with pytest.raises(CoreppError, match="no frames to evaluate"):
        evaluate(no_frames, out, config=EvaluateConfig(methods=("linear",)), progress=False)
    assert not out.exists()


def test_case53_config_checks_its_ranges():
    with pytest.raises(CoreppError, match="chamfer_points"):
        EvaluateConfig(chamfer_points=0)
    with pytest.raises(CoreppError, match="workers"):
        EvaluateConfig(workers=-1)


def test_case46_48_evaluate_out_unwritable_or_a_file(tiny_public, tmp_path, capsys):
    csv = tiny_public / "ground_truth.csv"
    before = csv.read_bytes()
    assert main(_eval_argv(tiny_public, csv)) == 1
    assert "ground_truth.csv: is a file" in _err_line(capsys)
    assert csv.read_bytes() == before
    with _unwritable(tmp_path / "ro") as ro:
        for out in (ro, ro / "sub"):
            assert main(_eval_argv(tiny_public, out)) == 1
            assert "cannot write there" in _err_line(capsys)


def test_case49_interrupt_keeps_rows_and_a_rerun_resumes(tiny_copy, tmp_path, capsys, monkeypatch):
    from corepp import evaluate as ev

    out = tmp_path / "res"
    n_frames = len(open_dataset(tiny_copy).frames(split="test"))
    assert n_frames >= 2
    real = ev._Evaluator.rows
    calls = {"n": 0}

    def interrupted_after_one(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise KeyboardInterrupt
        return real(self, *args, **kwargs)

    monkeypatch.setattr(ev._Evaluator, "rows", interrupted_after_one)
    # One frame per batch, so the interrupt lands after exactly one frame's rows were written.
    assert main(_eval_argv(tiny_copy, out) + ["--batch", "1"]) == 130
    err = capsys.readouterr().err
    assert "Traceback" not in err
    assert err.strip().splitlines()[-1] == "corepp evaluate: interrupted; rerun to resume"
    assert len(_rows(out)) == 1
    monkeypatch.setattr(ev._Evaluator, "rows", real)
    assert main(_eval_argv(tiny_copy, out)) == 0
    keys = [(r["frame"], r["method"]) for r in _rows(out)]
    assert len(keys) == len(set(keys)) == n_frames


def test_case50_a_cut_last_line_is_removed_not_appended_to(tiny_copy, tmp_path, capsys):
    out = tmp_path / "res"
    assert main(_eval_argv(tiny_copy, out)) == 0
    rows_path = out / "rows.jsonl"
    full = rows_path.read_text()
    rows_path.write_text(full[:-25])  # the last row cut mid-line, without its newline
    assert main(_eval_argv(tiny_copy, out)) == 0
    rows = _rows(out)  # every line parses
    assert len(rows) == len(full.splitlines())
    assert "removed 1 incomplete line" in capsys.readouterr().out


def test_case51_resume_only_with_the_same_settings(tiny_copy, tmp_path, capsys):
    out = tmp_path / "res"
    assert main(_eval_argv(tiny_copy, out)) == 0
    capsys.readouterr()
    stored = (out / "config.json").read_text()
    assert main(_eval_argv(tiny_copy, out, "--meshing", "hull")) == 1
    err = _err_line(capsys)
    assert "config.json" in err and "meshing='star', now 'hull'" in err and "--restart" in err
    assert (out / "config.json").read_text() == stored  # nothing rewritten
    assert main(_eval_argv(tiny_copy, out, "--meshing", "hull", "--restart")) == 0
    assert json.loads((out / "config.json").read_text())["completion"]["meshing"] == "hull"


def test_case51_other_weights_are_not_resumed(tiny_assets, tmp_path):
    tubers = open_dataset(tiny_assets.root).tubers(split="test")
    out, config = tmp_path / "res", EvaluateConfig(methods=("linear",), chamfer_points=500)
    evaluate(tubers, out, config=config, model_paths={"linear": _paths(tiny_assets)}, progress=False)
    other = tmp_path / "baseline.json"
    other.write_text(json.dumps({**json.loads((tiny_assets.assets / "baseline.json").read_text()), "note": "refit"}))
    with pytest.raises(CoreppError, match="linear weights differ"):
        evaluate(tubers, out, config=config, model_paths={"linear": {"baseline_path": other}}, progress=False)
    # another number of workers, same settings and weights: resumed
    evaluate(tubers, out, config=EvaluateConfig(methods=("linear",), chamfer_points=500, workers=2),
             model_paths={"linear": _paths(tiny_assets)}, progress=False)


def test_frames_without_gt_volume_are_not_scored():
    df = pd.DataFrame({
        "true_volume_ml": [100.0, 200.0, np.nan],
        "linear_status": ["ok", "ok", "ok"],
        "linear_error_ml": [10.0, -10.0, np.nan],
        "linear_rel_error_pct": [10.0, -5.0, np.nan],
        "linear_total_ms": [1.0, 1.0, 1.0],
    })
    s = group_stats(df, "linear")
    assert s["n"] == 3 and s["n_no_gt"] == 1 and s["n_failed"] == 0
    assert s["rmse_ml"] == pytest.approx(10.0) and s["mae_ml"] == pytest.approx(10.0)
    assert s["rmse_failed_as_zero_ml"] == pytest.approx(10.0)
    failed = df.assign(linear_status=["ok", "ok", "failed"])
    assert group_stats(failed, "linear")["rmse_failed_as_zero_ml"] == pytest.approx(10.0)  # no -0 ml error


# ----------------------------------------------------------------------------------------- packaging


@pytest.mark.slow
def test_wheel_ships_the_weights_and_completes_a_frame_from_elsewhere(tmp_path):
    """A wheel installed in a fresh venv (system site-packages for torch & co.) finds its weights."""
    import os
    import sys

    repo = Path(__file__).resolve().parents[1]
    src = tmp_path / "src"  # build from a copy: an in-tree build would leave build/ in the working tree
    for name in ("corepp", "corepp_viewer"):
        shutil.copytree(repo / name, src / name, ignore=shutil.ignore_patterns("__pycache__"))
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(repo / name, src / name)
    env = {k: v for k, v in os.environ.items() if k not in ("COREPP_ASSETS", "PYTHONPATH")}
    run = dict(check=True, capture_output=True, text=True, env=env)
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q",
                    "-w", str(tmp_path / "dist"), str(src)], **run)
    wheel = next((tmp_path / "dist").glob("corepp-*.whl"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], **run)
    py, corepp = venv / "bin" / "python", venv / "bin" / "corepp"
    subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)], **run)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    where = subprocess.run([str(py), "-c", "import corepp.weights as w; print(w.__file__); print(w.assets_dir())"],
                           cwd=elsewhere, **run).stdout.split()
    assert all(str(venv) in line for line in where), where
    subprocess.run([str(corepp), "synth", "demo", "--tubers", "1", "--seed", "5", "--split", "test",
                    "--frames-per-tuber", "2", "2", "--neighbours", "0", "0", "--quiet"], cwd=elsewhere, **run)
    rgb = sorted((elsewhere / "demo").rglob("*_rgb_*.png"))[0]
    done = subprocess.run([str(corepp), "complete", str(rgb), "--out", "meshes"], cwd=elsewhere, env=env,
                          capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert "volume_ml" in done.stdout
    assert list((elsewhere / "meshes").glob("*_corepp.ply"))


# ----------------------------------------------------------------------------------------- round 2 (N cases)


def _rewrite_csv(root: Path, **columns) -> None:
    """Rewrite ground_truth.csv with ``columns`` set (a value) or dropped (None)."""
    csv = root / layout.GROUND_TRUTH_CSV
    table = pd.read_csv(csv, dtype=str, keep_default_na=False)
    for name, value in columns.items():
        table = table.drop(columns=[name]) if value is None else table.assign(**{name: value})
    table.to_csv(csv, index=False)


@pytest.mark.parametrize("case, why", [
    ("35 no table", "split 'test' has no tubers: there is no "),
    ("N4 no split column", "no tuber of the 6 has a split"),
    ("N29 empty split", "split 'val' has no tubers (this dataset's splits: test 5 tubers)"),
])
def test_case35_n4_n29_no_frames_to_evaluate_says_why(tiny_public, tmp_path, capsys, case, why):
    split = "test"
    if case.startswith("35"):
        (tiny_public / layout.GROUND_TRUTH_CSV).unlink()
    elif case.startswith("N4"):
        _rewrite_csv(tiny_public, split=None)
    else:
        _rewrite_csv(tiny_public, split="test")
        split = "val"
    argv = ["evaluate", "--data", str(tiny_public), "--split", split, "--methods", "linear",
            "--out", str(tmp_path / "o")]
    assert main(argv) == 1
    err = _err_line(capsys)
    assert "no frames to evaluate: " in err and why in err and str(tiny_public) in err
    assert not (tmp_path / "o").exists()


def test_n7_ground_truth_rows_without_frames_are_counted_in_a_warning(tiny_copy, tmp_path, capsys):
    test = open_dataset(tiny_copy).tubers(split="test")
    (tiny_copy / layout.GROUND_TRUTH_CSV).open("a").write(f"syn-ghost,ghost,,,test,,,{test[0].cultivar},,,,,,,,,90,\n")
    assert main(_eval_argv(tiny_copy, tmp_path / "o")) == 0
    err = capsys.readouterr().err
    assert f"1 tuber(s) of split 'test' in {tiny_copy / layout.GROUND_TRUTH_CSV} have no frames" in err
    assert "syn-ghost" in err


@pytest.mark.parametrize("case, problem", [
    ("16 intrinsics cut short", "not an Open3D intrinsics JSON"),
    ("17 fx = 0", "implausible intrinsics fx=0.0"),
    ("N35 bad ground_truth.csv", "not a number"),
])
def test_case16_17_n35_complete_says_a_dataset_table_problem_as_evaluate_does(tiny_public, capsys, case, problem):
    rgb = layout.rgb_path(tiny_public, "R1-10", "350")
    if case.startswith("N35"):
        _rewrite_csv(tiny_public, volume_metashape="lots")
        named = tiny_public / layout.GROUND_TRUTH_CSV
    else:
        named = layout.intrinsics_path(tiny_public)
        doc = json.loads(named.read_text())
        if case.startswith("17"):
            doc["intrinsic_matrix"][0] = 0.0
        named.write_text(json.dumps(doc)[: None if case.startswith("17") else 40])
    assert main(["complete", str(rgb), "--method", "linear"]) == 1
    err = _err_line(capsys)
    assert "not inside a dataset" not in err and problem in err and str(named) in err
    assert main(["evaluate", "--data", str(tiny_public), "--methods", "linear", "--out", str(tiny_public / "o")]) == 1
    assert _err_line(capsys).split("error: ", 1)[1] == err.split("error: ", 1)[1]  # the same line


@pytest.mark.parametrize("method", ["linear", "corepp"])
@pytest.mark.parametrize("case, problem", [
    ("N16 one-pixel mask", "mask has 1 pixel(s): too few to be a tuber"),
    ("N23 two blobs", "mask has 2 separate regions"),
    ("N19 depth in 0.1 mm", "declare depth_scale 10000"),
])
def test_n16_n19_n23_frames_that_cannot_be_one_tuber_fail_for_every_method(tiny_copy, tmp_path, capsys, method,
                                                                          case, problem):
    frame = _test_frame(tiny_copy)
    rgba, depth = _read_frame(frame)
    if case.startswith("N16"):
        rows, cols = np.nonzero(rgba[..., 3])
        rgba[..., 3] = 0
        rgba[rows[len(rows) // 2], cols[len(cols) // 2], 3] = 255
    elif case.startswith("N23"):
        rows, cols = np.nonzero(rgba[..., 3])
        width = cols.max() - cols.min() + 1
        assert cols.max() + width + 4 < rgba.shape[1], "no room for a second blob"
        rgba[rows, cols + width + 4, 3] = 255  # the same tuber's mask again beside it
        depth[rows, cols + width + 4] = depth[rows, cols]
    else:
        intrinsics = layout.intrinsics_path(tiny_copy)
        doc = json.loads(intrinsics.read_text())
        intrinsics.write_text(json.dumps({**doc, "depth_scale": 10000}))
        depth = (depth.astype(np.uint32) * 10).clip(0, 65535).astype(np.uint16)
    _rewrite_frame(frame, rgba=rgba, depth=depth)
    assert main(["complete", str(frame.rgb_path), "--method", method, "--out", str(tmp_path / "o")]) == 1
    out = capsys.readouterr().out
    assert "FAILED" in out and problem in out and "volume_ml" not in out


def test_viewer_terminal_says_what_the_page_says_when_the_data_cannot_be_opened(tiny_public, tmp_path, capsys):
    from corepp_viewer.app import ViewerApp
    from corepp_viewer.config import ViewerConfig
    from corepp_viewer.state import SharedState

    loop = layout.rgb_path(tiny_public, "R1-1", "300").parent.parent / "loop"
    loop.symlink_to("loop")  # case 20: a tuber folder that links to itself
    config = ViewerConfig(data=tiny_public, evaluate=False)
    app = ViewerApp(config)
    app.state = SharedState(config, results_dir=tmp_path / "res")
    app._load(tiny_public)
    err = capsys.readouterr().err
    page = app.state.progress.text
    assert app.state.progress.done and "symbolic links" in page
    assert err.strip().splitlines()[-1] == f"corepp-viewer: error: {page}"  # the terminal's line is the page's


def test_n11_viewer_on_a_predict_output_says_which_data_and_how_many_frames_are_gone(tiny_copy, tmp_path, capsys):
    from corepp_viewer.app import ViewerApp
    from corepp_viewer.config import ViewerConfig
    from corepp_viewer.state import SharedState

    pred = tmp_path / "pred"
    assert main(["predict", str(tiny_copy), "--out", str(pred), "--methods", "linear"]) == 0
    frame = _test_frame(tiny_copy)
    frame.rgb_path.unlink()
    frame.depth_path.unlink()
    config = ViewerConfig(results=pred, evaluate=False)
    app = ViewerApp(config)
    assert app.data_root() == tiny_copy.absolute()  # the terminal's "data:" is the predict output's dataset
    app.state = SharedState(config, results_dir=pred)
    app._load(tiny_copy)
    n = len(open_dataset(tiny_copy))
    assert f"{n} of {n} frames predicted; 1 predicted frame(s) are no longer on disk" in app.state.progress.text


def test_reconstruct_refuses_bad_starting_latents_before_sampling(tiny_assets, tmp_path, capsys, monkeypatch):
    """``--init-latents`` that is not a latents file, or lacks a tuber, is one line naming the file, exit 1,
    before any SDF sample is drawn (the sampling is the minutes-long part)."""
    import corepp.cli.train as cli_train

    def no_sampling(*args, **kwargs):
        raise AssertionError("SDF samples drawn before --init-latents was checked")

    monkeypatch.setattr(cli_train, "cached_samples", no_sampling)
    base = ["reconstruct", "--data", str(tiny_assets.root), "--split", "train", "--decoder",
            str(tiny_assets.assets / "decoder"), "--out", str(tmp_path / "lat"), "--init-latents"]
    assert main([*base, str(tiny_assets.assets / "decoder")]) == 1
    assert "decoder.json: not a latents file" in _err_line(capsys)
    weights.save_tensors(tmp_path / "one", {"latents": torch.zeros(1, 8)}, manifest={"tuber_ids": ["nobody"]})
    assert main([*base, str(tmp_path / "one")]) == 1
    assert "tubers have no latent to start from" in _err_line(capsys)
