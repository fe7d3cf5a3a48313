"""Write a whole synthetic dataset in the public 3DPotatoTwin layout.

Every tuber gets its own random stream, ``SeedSequence(seed).spawn(...)[i + 1]`` (stream 0 draws the
dataset-level choices: cultivars, splits, the stratified sizes and, for ``setup="mixed"``, the set-ups),
so tuber ``i`` is the same whatever ``workers`` or the order in which processes finish.

Frames of reference, as in the real files: the shape is generated and rendered in its principal frame,
then written in an SfM-like frame (:mod:`corepp.synth.sfm`); the pose sidecar holds, per frame, the
file-frame -> camera transform, ``pose_principal_to_camera @ inv(principal_to_sfm)``, and the
``principal_to_sfm`` transform itself.
"""

from __future__ import annotations

import csv
import io
import multiprocessing as mp
import re
import shutil
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from corepp import camera, layout
from corepp.arrays import Float64Array
from corepp.errors import CoreppError
from corepp.metrics import mesh_volume_ml, sample_surface_points_m
from corepp.synth.config import SETUPS, SynthConfig, SynthSummary
from corepp.synth.pin import PIN_RGB
from corepp.synth.real_stats import DENSITY_G_PER_ML
from corepp.synth.scene import plan_recording, render_frame
from corepp.synth.sfm import sfm_transform
from corepp.synth.shapes import generate_tuber_mesh, stratified_size_normals
from corepp.synth.writer import write_depth_png, write_obj, write_ply, write_poses, write_rgba_png

__all__ = ["synthesize", "tuber_id_for"]

# Frames where the marked tuber is (nearly) invisible are not written: fewer visible pixels than this, or than
# _MIN_MASK_SHARE of its footprint's area in the image (a 10 ml 2025 tuber covers about 1,000 px in all).
_MIN_MASK_PX = 1500
_MIN_MASK_SHARE = 0.4
_PIN_COLOURS = tuple(sorted(PIN_RGB))


def tuber_id_for(seed: int, index: int) -> str:
    """The id of tuber ``index`` of the dataset with ``seed`` (unique across seeds)."""
    return f"syn{seed}-{index:03d}"


@dataclass(frozen=True)
class _Task:
    index: int
    tuber_id: str
    cultivar: str
    split: str
    seed: np.random.SeedSequence
    size_normal: tuple[float, float, float]
    setup: str
    out_dir: str
    config: SynthConfig


def _allot(n: int, weights: list[float], rng: np.random.Generator) -> list[int]:
    """Largest-remainder counts of ``n`` for ``weights``, as a shuffled list of category indices."""
    raw = np.asarray(weights) * n
    counts = np.floor(raw).astype(int)
    order = np.argsort(-(raw - counts), kind="stable")
    counts[order[: n - counts.sum()]] += 1
    labels = np.repeat(np.arange(len(weights)), counts)
    rng.shuffle(labels)
    return labels.tolist()


def _splits(n: int, config: SynthConfig, rng: np.random.Generator) -> list[str]:
    if config.split != "auto":
        return [config.split] * n
    n_train = int(round(0.70 * n))
    n_val = int(round(0.15 * n))
    labels = ["train"] * n_train + ["val"] * n_val + ["test"] * (n - n_train - n_val)
    perm = rng.permutation(n)
    return [labels[i] for i in np.argsort(perm)]


def _ellipse_perimeter(a: float, b: float) -> float:
    """Ramanujan's approximation for the perimeter of an ellipse with semi-axes a, b."""
    h = ((a - b) / (a + b)) ** 2
    return float(np.pi * (a + b) * (1 + 3 * h / (10 + np.sqrt(4 - 3 * h))))


def _render_tuber(task: _Task) -> dict[str, Any]:
    """Generate, render and write one tuber; return its ground-truth row and frame count."""
    cfg = task.config
    root = Path(task.out_dir)
    rng = np.random.default_rng(task.seed)
    intr = camera.D405_1280x720
    mesh = generate_tuber_mesh(task.cultivar, rng, size_normal=np.asarray(task.size_normal), season=task.setup)
    n_frames = int(rng.integers(cfg.frames_per_tuber[0], cfg.frames_per_tuber[1] + 1))
    n_neigh = int(rng.integers(cfg.neighbours[0], cfg.neighbours[1] + 1))
    setup = SETUPS[task.setup]
    height_mm = float(rng.uniform(*setup.camera_height_mm))
    if cfg.camera_height_mm is not None:
        height_mm = cfg.camera_height_mm
    measurement_day = setup.measurement_days[int(rng.integers(len(setup.measurement_days)))]
    pin_color = _PIN_COLOURS[int(rng.integers(len(_PIN_COLOURS)))]
    to_sfm = sfm_transform(rng)
    from_sfm = np.linalg.inv(to_sfm)
    rec = plan_recording(
        cultivar=task.cultivar, rng=rng, intrinsics=intr, n_frames=n_frames,
        camera_height_mm=height_mm, n_neighbours=n_neigh, tare=cfg.tare, marked_mesh=mesh, pin_color=pin_color,
        season=task.setup,
    )
    tid = task.tuber_id
    poses: dict[str, Float64Array] = {}
    ext_mm = np.asarray(mesh.extents) * 1000.0  # principal frame: x longest, z = height on the belt
    range_mm = rec.belt_depth_m * 1000.0 - ext_mm[2] / 2.0
    footprint_px = np.pi / 4.0 * ext_mm[0] * ext_mm[1] * (intr.fx / range_mm) * (intr.fy / range_mm)
    min_px = min(_MIN_MASK_PX, _MIN_MASK_SHARE * footprint_px)
    for k in range(n_frames):
        frame = render_frame(rec, k, intr, mask_mode=cfg.mask)
        key = layout.frame_key_for(frame.centre_row)
        if key in poses or int(frame.mask_exact.sum()) < min_px:
            continue
        poses[key] = frame.pose @ from_sfm
        write_rgba_png(layout.rgb_path(root, tid, key), frame.rgb, frame.mask)
        write_depth_png(layout.depth_path(root, tid, key), frame.depth_mm)
        points, colours = camera.depth_to_points(frame.depth_mm, intr, frame.mask, frame.rgb)
        write_ply(layout.pcd_path(root, tid, key), points, colours)
    if not poses:
        raise CoreppError(f"tuber {tid}: no frame showed the marked tuber (internal error)")
    write_poses(layout.pose_path(root, tid), tid, poses, principal_to_sfm=to_sfm)
    mesh_sfm = mesh.copy()
    mesh_sfm.apply_transform(to_sfm)
    write_obj(layout.mesh_path(root, tid), mesh_sfm)
    write_ply(layout.gt_points_path(root, tid),
              sample_surface_points_m(mesh_sfm, 20000, seed=int(rng.integers(2**31))))

    volume = mesh_volume_ml(mesh)
    caliper = ext_mm + rng.normal(0.0, 1.0, 3)
    row = {
        "label": tid,
        "unique_id": tid,
        "ros_bag_name": f"synthetic_seed{cfg.seed}.bag",
        "measurement_day": measurement_day,
        "split": task.split,
        "field_center_latitude": "",
        "field_center_longitude": "",
        "cultivar": task.cultivar,
        "pin_color": pin_color,
        "weight_g_inctack": f"{DENSITY_G_PER_ML * volume * rng.normal(1.0, 0.01) + rng.uniform(0.8, 1.6):.1f}",
        "x1_length_mm": f"{caliper[0]:.1f}",
        "x2_width_mm": f"{caliper[1]:.1f}",
        "x3_depth_mm": f"{caliper[2]:.1f}",
        "x1_circ_cm": f"{_ellipse_perimeter(ext_mm[0] / 2, ext_mm[1] / 2) / 10 * rng.normal(1.0, 0.01):.1f}",
        "x2_circ_cm": f"{_ellipse_perimeter(ext_mm[1] / 2, ext_mm[2] / 2) / 10 * rng.normal(1.0, 0.01):.1f}",
        "volume_ml": f"{max(1.0, volume + rng.normal(0.0, max(1.5, 0.015 * volume))):.0f}",
        "volume_metashape": f"{volume:.3f}",
        "note": "synthetic",
    }
    return {"row": row, "frames": len(poses)}


_GENERATED_ID = re.compile(r"^syn\d+-\d{3,}$")  # what :func:`tuber_id_for` writes


def _tuber_dirs(root: Path, tuber_id: str) -> list[Path]:
    """The per-tuber folders of the public layout."""
    return [layout.image_dir(root, tuber_id), layout.pcd_path(root, tuber_id, "000").parent,
            layout.pose_path(root, tuber_id).parent, layout.mesh_path(root, tuber_id).parent,
            layout.gt_points_path(root, tuber_id).parent]


def _owned_tuber_ids(root: Path) -> set[str]:
    """Ids of the dataset under ``root``: the labels of its ground_truth.csv and every per-tuber folder with
    a generator id (a recording whose row is gone is still the old dataset's)."""
    ids: set[str] = set()
    gt = root / layout.GROUND_TRUTH_CSV
    if gt.is_file():
        try:
            with gt.open(newline="") as fh:
                ids |= {row.get("label") or "" for row in csv.DictReader(fh)}
        except (OSError, UnicodeDecodeError, csv.Error) as err:
            raise CoreppError(f"cannot read the old ground truth to overwrite it ({err})", path=gt) from err
    for folder in (layout.IMAGE_DIR, layout.PCD_DIR, layout.POSE_DIR, layout.MESH_DIR, layout.GT_PCD_DIR):
        if (root / folder).is_dir():
            ids |= {p.name for p in (root / folder).iterdir() if p.is_dir() and _GENERATED_ID.match(p.name)}
    # A label is a folder name; never follow one out of the layout.
    return {i for i in ids if i and i not in (".", "..") and "/" not in i and "\\" not in i}


def _prepare_out_dir(out_dir: Path, overwrite: bool) -> None:
    """Create ``out_dir``; refuse a non-empty one unless ``overwrite``, which first removes the old dataset
    (its ground truth and every tuber it owns), so no unlabelled recording of it is left behind."""
    if out_dir.exists() and not out_dir.is_dir():
        raise CoreppError("output path exists and is not a directory", path=out_dir)
    if out_dir.is_dir() and any(out_dir.iterdir()):
        if not overwrite:
            raise CoreppError("output directory is not empty; pass --overwrite (SynthConfig.overwrite) to "
                              "replace the dataset in it", path=out_dir)
        try:
            for tuber_id in sorted(_owned_tuber_ids(out_dir)):
                for folder in _tuber_dirs(out_dir, tuber_id):
                    if folder.is_dir():
                        shutil.rmtree(folder)
            (out_dir / layout.GROUND_TRUTH_CSV).unlink(missing_ok=True)
        except OSError as err:
            raise CoreppError(f"cannot remove the old dataset ({err})", path=out_dir) from err
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise CoreppError(f"cannot create output directory ({err})", path=out_dir) from err


def _plan_tasks(out_dir: Path, config: SynthConfig) -> list[_Task]:
    """The dataset-level draws (stream 0: cultivars, splits, sizes, set-ups) and one task per tuber."""
    streams = np.random.SeedSequence(config.seed).spawn(config.tubers + 1)
    top = np.random.default_rng(streams[0])
    cultivar_idx = _allot(config.tubers, config.weights(), top)
    splits = _splits(config.tubers, config, top)
    # Sizes are stratified per cultivar over the dataset (Latin hypercube), so even a 10-tuber cultivar
    # spans its real size distribution.
    sizes = np.zeros((config.tubers, 3))
    for c in range(len(config.cultivars)):
        members = [i for i in range(config.tubers) if cultivar_idx[i] == c]
        if members:
            sizes[members] = stratified_size_normals(len(members), top, config.size_quantiles)
    if config.setup == "mixed":
        names = sorted(SETUPS)
        setups = [names[j] for j in _allot(config.tubers, [1.0 / len(names)] * len(names), top)]
    else:
        setups = [config.setup] * config.tubers
    return [
        _Task(i, tuber_id_for(config.seed, i), config.cultivars[cultivar_idx[i]], splits[i], streams[i + 1],
              (float(sizes[i][0]), float(sizes[i][1]), float(sizes[i][2])), setups[i], str(out_dir), config)
        for i in range(config.tubers)
    ]


def synthesize(out_dir: Path, config: SynthConfig = SynthConfig()) -> SynthSummary:
    """Write ``config.tubers`` synthetic recordings under ``out_dir`` in the public layout.

    Args:
        out_dir: Dataset root (created). A non-empty one is refused unless ``config.overwrite``, which first
            removes the dataset there (its ground_truth.csv and the files of every tuber it owns).
        config: What to synthesise.

    Returns:
        The ids written, the number of frames and the wall time.
    """
    t0 = time.perf_counter()
    out_dir = Path(out_dir)
    _prepare_out_dir(out_dir, config.overwrite)
    tasks = _plan_tasks(out_dir, config)
    camera.save_intrinsics(camera.D405_1280x720, layout.intrinsics_path(out_dir))
    bar = tqdm(total=len(tasks), desc="synth tubers", unit="tuber", disable=not config.progress)
    results: list[dict[str, Any]] = []
    if config.workers == 1:
        for task in tasks:
            results.append(_render_tuber(task))
            bar.update()
    else:
        with mp.get_context("spawn").Pool(config.workers) as pool:
            for done in pool.imap(_render_tuber, tasks):
                results.append(done)
                bar.update()
    bar.close()

    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=layout.GROUND_TRUTH_COLUMNS, lineterminator="\n")
    writer.writeheader()
    for res in results:
        writer.writerow(res["row"])
    (out_dir / layout.GROUND_TRUTH_CSV).write_text(buf.getvalue())
    frames = {str(res["row"]["label"]): int(res["frames"]) for res in results}
    return SynthSummary(
        out_dir=str(out_dir), tuber_ids=tuple(t.tuber_id for t in tasks), n_frames=sum(frames.values()),
        seconds=time.perf_counter() - t0, frames_per_tuber=frames,
    )
