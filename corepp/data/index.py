"""Building the index of a dataset folder: which tubers and frames exist, with their metadata and paths.

Indexing is lazy by design: it lists folders with :func:`os.scandir`, parses file names, and reads only the
small text files (``ground_truth.csv``, ``split.json``, intrinsics and pose JSONs); it never opens an image,
so that listing the ~10k frames of the full 150 GB dataset takes a fraction of a second.

Which tubers are listed (both layouts): every tuber with something on disk — frames, a ground-truth mesh or
ground-truth points. A ``ground_truth.csv`` row annotates the tuber of the same id (``label``, or
``unique_id`` when the folders are named by it); rows with nothing on disk are not listed (a partial download
is normal for a gated dataset) and are counted in a log message. Frames or tubers without a row get split ""
and cultivar "" and no ground truth numbers.
"""

from __future__ import annotations

import functools
import logging
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from corepp import layout
from corepp.arrays import Float64Array
from corepp.camera import D405_1280x720, Intrinsics, load_intrinsics
from corepp.data.geometry import load_poses
from corepp.data.tables import (
    MESH_TRAITS_CSV,
    SPLIT_JSON,
    SPLITS,
    labelled_rows,
    parse_number,
    read_mesh_traits,
    read_split_json,
    resolve_split_file,
    season_of,
)
from corepp.errors import CoreppError
from corepp.records import Frame, MeshTraits, Tuber

__all__ = [
    "GroundTruthRow", "Index", "SPLITS", "SPLIT_JSON", "natural_key", "read_ground_truth", "read_split_json",
    "reorganised_ids", "scan_public", "scan_reorganised",
]

log = logging.getLogger("corepp.data")

LayoutName = Literal["public", "reorganised"]

# Re-organised layout (reference implementation): <root>/<id>/realsense/{color,depth,masks}/, <root>/<id>/laser/.
REORG_CAMERA_DIR = "realsense"
REORG_COLOR_DIR = "color"
REORG_DEPTH_DIR = "depth"
REORG_MASK_DIR = "masks"
REORG_LASER_DIR = "laser"
REORG_GT_POINTS = "fruit.ply"
REORG_SDF_SAMPLES = "samples.npz"
REORG_TUBER_INTRINSICS = "intrinsic.json"  # <id>/realsense/intrinsic.json, as the reference's converter wrote
# Where an intrinsics JSON is looked for at the root of a re-organised dataset, in this order.
REORG_ROOT_INTRINSICS = ("intrinsic.json", "intrinsics.json", "camera_intrinsic.json", layout.INTRINSICS_JSON.name)

_COLOR_SUFFIXES = (".png", ".jpg", ".jpeg")
_REORG_STEM = re.compile(r"^(?:.*_)?(?P<key>\d+)$")


def natural_key(text: str) -> tuple[tuple[str | int, ...], str]:
    """Sort key that orders ``R9-9`` before ``R9-10`` (ties such as ``R9-09`` / ``R9-9`` broken by the text)."""
    return tuple(int(part) if part.isdigit() else part for part in re.split(r"(\d+)", text)), text


# ----------------------------------------------------------------------------------------------- ground truth


@dataclass(frozen=True)
class GroundTruthRow:
    """The columns of one ``ground_truth.csv`` row that the library uses (None = empty cell)."""

    label: str
    unique_id: str
    split: str
    cultivar: str
    volume_ml: float | None  # volume_metashape: the SfM mesh volume, the paper's reference
    volume_water_ml: float | None  # volume_ml: water displacement
    length_mm: float | None
    width_mm: float | None
    depth_mm: float | None
    weight_g: float | None
    season: str  # the year of growing_season, else of measurement_day ("" when neither says)
    has_split: bool  # the table has a split column (one public copy has none)
    line: int


def _split_value(text: str, *, path: Path, line: int) -> str:
    value = text.strip().lower()
    if value in ("", "exclude", "excluded"):
        return ""
    if value not in SPLITS:
        raise CoreppError(f"line {line}: split {text!r} is not one of train, val, test, exclude or empty", path=path)
    return value


def _number(row: dict[str, str], column: str, *, path: Path, line: int) -> float | None:
    return parse_number(row.get(column) or "", column, path=path, line=line)


def read_ground_truth(path: str | Path) -> dict[str, GroundTruthRow]:
    """Read ``ground_truth.csv`` into ``label -> row``.

    Only ``label`` is required; the other columns of the public table are optional (empty cells and missing
    columns become None / ""). ``split`` empty or ``exclude`` becomes "". Both public copies read: the one
    with ``split`` and ``note``, and the 2023-only one without ``split`` but with ``growing_season`` and
    ``weight_class``; the season is ``growing_season``'s year, else ``measurement_day``'s.

    Raises:
        CoreppError: Unreadable file, no ``label`` column, a duplicate label, a non-numeric number cell, or
            an unknown split value — naming the file and the line.
    """
    path = Path(path)
    rows: dict[str, GroundTruthRow] = {}
    for line, label, r, columns in labelled_rows(path, "ground truth table"):
        num = functools.partial(_number, r, path=path, line=line)  # num(column): this row's number
        rows[label] = GroundTruthRow(
            label=label,
            unique_id=r.get("unique_id", "").strip(),
            split=_split_value(r.get("split", ""), path=path, line=line),
            cultivar=r.get("cultivar", "").strip(),
            volume_ml=num("volume_metashape"),
            volume_water_ml=num("volume_ml"),
            length_mm=num("x1_length_mm"),
            width_mm=num("x2_width_mm"),
            depth_mm=num("x3_depth_mm"),
            weight_g=num("weight_g_inctack"),
            season=season_of(r.get("growing_season", ""), r.get("measurement_day", ""), ""),
            has_split="split" in columns,
            line=line,
        )
    return rows


class _RowLookup:
    """Finds the csv row of a tuber by ``label`` (or ``unique_id``) and remembers which rows were used."""

    def __init__(self, rows: dict[str, GroundTruthRow]) -> None:
        self.rows = rows
        self.by_unique_id = {r.unique_id: r for r in rows.values() if r.unique_id and r.unique_id not in rows}
        self.used: set[str] = set()

    def get(self, tuber_id: str) -> GroundTruthRow | None:
        row = self.rows.get(tuber_id) or self.by_unique_id.get(tuber_id)
        if row is not None:
            self.used.add(row.label)
        return row

    def log_unused(self, csv_path: Path) -> None:
        unused = sorted(set(self.rows) - self.used, key=natural_key)
        if unused:
            log.info(
                "%s: %d of %d rows have no files on disk and are not listed (e.g. %s)",
                csv_path, len(unused), len(self.rows), ", ".join(unused[:5]),
            )


@dataclass(frozen=True)
class _Annotation:
    """What the tables say about one tuber (its split, season, true volume and where that came from)."""

    row: GroundTruthRow | None
    traits: MeshTraits | None
    split: str
    season: str
    volume_ml: float | None
    volume_source: str


class _Tables:
    """The tables of a dataset root read once: ``ground_truth.csv``, the split file and ``mesh_traits.csv``.

    Split: the split file's (given, or ``split.json`` at the root) when there is one, else the csv column.
    True volume: ``mesh_traits.csv``'s ``volume (cm3)``, else ``volume_metashape`` (README, "Using the real
    3DPotatoTwin data").
    """

    def __init__(self, root: Path, split_file: str | Path | None) -> None:
        self.csv_path = root / layout.GROUND_TRUTH_CSV
        self.lookup = _RowLookup(read_ground_truth(self.csv_path) if self.csv_path.is_file() else {})
        self.split_path = resolve_split_file(split_file, root)
        self.splits = read_split_json(self.split_path) if self.split_path is not None else None
        self.traits_path = root / MESH_TRAITS_CSV
        self.traits = read_mesh_traits(self.traits_path) if self.traits_path.is_file() else {}
        self.disagree: list[tuple[str, str, str]] = []  # (tuber id, csv column, split file)
        self.listed: list[str] = []

    def annotate(self, tuber_id: str) -> _Annotation:
        row = self.lookup.get(tuber_id)
        traits = self.traits.get(tuber_id) or (self.traits.get(row.label) if row is not None else None)
        column = row.split if row is not None else ""
        split = column
        if self.splits is not None:
            split = self.splits.get(tuber_id) or (self.splits.get(row.label, "") if row is not None else "")
            if row is not None and row.has_split and column != split:
                self.disagree.append((tuber_id, column or "none", split or "none"))
        self.listed.append(tuber_id)
        season = season_of(row.season if row else "", "", traits.year if traits else "")
        if traits is not None and traits.volume_ml is not None:
            volume, source = traits.volume_ml, "mesh_traits"
        elif row is not None and row.volume_ml is not None:
            volume, source = row.volume_ml, "volume_metashape"
        else:
            volume, source = None, ""
        return _Annotation(row, traits, split, season, volume, source)

    def report(self) -> None:
        """Log what the tables and the disk disagree on: one warning for the split disagreements."""
        if self.disagree:
            shown = ", ".join(f"{i} ({c} -> {f})" for i, c, f in self.disagree[:3])
            log.warning(
                "%s: %d of %d tubers have another split in the split column of %s; the split file's is used "
                "(e.g. %s)", self.split_path, len(self.disagree), len(self.listed), self.csv_path, shown,
            )
        if self.splits is not None:
            listed = set(self.listed)
            if self.listed and not listed & set(self.splits):
                raise CoreppError(
                    f"the split file lists none of the {len(listed)} tubers here (e.g. {sorted(listed)[0]}); "
                    "is it this dataset's split?", path=self.split_path,
                )
            missing = sorted(set(self.splits) - listed, key=natural_key)
            if missing:
                log.info("%s: %d ids have no files here and are not listed (e.g. %s)",
                         self.split_path, len(missing), ", ".join(missing[:5]))
        self.lookup.log_unused(self.csv_path)


# ------------------------------------------------------------------------------------------------ file system


def _entries(folder: Path) -> list[os.DirEntry]:
    """The non-hidden entries of ``folder`` ([] when it does not exist)."""
    try:
        with os.scandir(folder) as it:
            return [e for e in it if not e.name.startswith(".")]
    except FileNotFoundError:
        return []
    except NotADirectoryError:
        return []
    except OSError as err:
        raise CoreppError(f"folder cannot be listed ({err.strerror})", path=folder) from err


def _subdirs(folder: Path) -> set[str]:
    return {e.name for e in _entries(folder) if e.is_dir()}


def _files(folder: Path) -> set[str]:
    return {e.name for e in _entries(folder) if e.is_file()}


def _tuber(tuber_id: str, note: _Annotation, frames: list[Frame], **paths: Path | None) -> Tuber:
    frames.sort(key=lambda f: (f.vertical_px, f.frame_key))
    row = note.row
    return Tuber(
        tuber_id=tuber_id,
        cultivar=row.cultivar if row else "",
        split=note.split,
        volume_ml=note.volume_ml,
        volume_water_ml=row.volume_water_ml if row else None,
        length_mm=row.length_mm if row else None,
        width_mm=row.width_mm if row else None,
        depth_mm=row.depth_mm if row else None,
        weight_g=row.weight_g if row else None,
        frames=tuple(frames),
        season=note.season,
        volume_source=note.volume_source,
        traits=note.traits,
        **paths,
    )


def _default_intrinsics(root: Path, looked_for: list[Path]) -> Intrinsics:
    k = D405_1280x720
    log.warning(
        "%s: no camera intrinsics JSON found (looked for %s); using the RealSense D405 1280x720 default "
        "fx=%.3f fy=%.3f cx=%.3f cy=%.3f depth_scale=%g",
        root, ", ".join(str(p) for p in looked_for), k.fx, k.fy, k.cx, k.cy, k.depth_scale,
    )
    return k


def _poses_by_key(root: Path, tuber_id: str) -> dict[str, Float64Array]:
    path = layout.pose_path(root, tuber_id)
    if not path.is_file():
        return {}
    poses = load_poses(path, tuber_id=tuber_id)
    # Also match "45" to "045": real names may be padded differently from what the sidecar's writer used.
    by_number = {str(int(k)): v for k, v in poses.items() if k.isdigit()}
    return {**by_number, **poses}


def _name_template(path_of: Callable[[Path, str, str], Path], root: Path, tuber_id: str) -> tuple[Path, str]:
    """``(folder, "name{key}.ext")`` of a per-frame path function of :mod:`corepp.layout`.

    Listing 10k frames with one pathlib join per file instead of a full ``layout`` call per file is 3x faster,
    and the names still come from :mod:`corepp.layout` alone.
    """
    sentinel = "\x00"
    path = path_of(root, tuber_id, sentinel)
    name = path.name.replace("{", "{{").replace("}", "}}")
    return path.parent, name.replace(sentinel, "{key}")


@dataclass
class Index:
    """What a scan found: the layout, the camera, and the tubers (frames inside, sorted)."""

    layout: LayoutName
    intrinsics: Intrinsics
    intrinsics_path: Path | None
    tubers: list[Tuber]
    split_path: Path | None = None  # the split file used (None: the csv column)


# ------------------------------------------------------------------------------------------------ public layout


def scan_public(root: Path, *, split_file: str | Path | None = None) -> Index:
    """Index a folder in the public 3DPotatoTwin layout (:mod:`corepp.layout`); ``split_file`` as in
    :func:`corepp.data.tables.resolve_split_file` (a ``split.json`` at the root is the split)."""
    tables = _Tables(root, split_file)
    if not tables.csv_path.is_file():
        # Normal for harvester recordings (``corepp predict``); what needs ground truth (evaluate, training)
        # says so itself, naming the missing file (Dataset.check_ground_truth).
        log.info("%s: no %s; tubers get no split, cultivar or volume", root, layout.GROUND_TRUTH_CSV)
    expected_intrinsics = layout.intrinsics_path(root)
    intrinsics_path: Path | None = None
    if expected_intrinsics.is_file():
        intrinsics = load_intrinsics(expected_intrinsics)
        intrinsics_path = expected_intrinsics
    else:
        intrinsics = _default_intrinsics(root, [expected_intrinsics])

    image_ids = _subdirs(root / layout.IMAGE_DIR)
    ids = image_ids | _subdirs(root / layout.MESH_DIR) | _subdirs(root / layout.GT_PCD_DIR)
    tubers: list[Tuber] = []
    skipped: list[str] = []
    no_depth: list[str] = []
    for tuber_id in sorted(ids, key=natural_key):
        note = tables.annotate(tuber_id)
        split, season = note.split, note.season
        cultivar = note.row.cultivar if note.row else ""
        frames: list[Frame] = []
        if tuber_id in image_ids:
            poses = _poses_by_key(root, tuber_id)
            image_dir = layout.image_dir(root, tuber_id)
            names = _files(image_dir)
            depth_dir, depth_name = _name_template(layout.depth_path, root, tuber_id)
            pcd_dir, pcd_name = _name_template(layout.pcd_path, root, tuber_id)
            pcd_names = _files(pcd_dir)
            for name in names:
                m = layout.RGB_PATTERN.match(name)
                if m is None:
                    continue  # depth images and anything else
                if m["id"] != tuber_id:
                    skipped.append(str(image_dir / name))
                    continue
                key = m["key"]
                depth = depth_name.format(key=key)
                if depth not in names:
                    no_depth.append(str(depth_dir / depth))
                pcd = pcd_name.format(key=key)
                frames.append(Frame(
                    tuber_id=tuber_id,
                    frame_key=key,
                    vertical_px=int(key),
                    cultivar=cultivar,
                    split=split,
                    season=season,
                    intrinsics=intrinsics,
                    rgb_path=image_dir / name,
                    depth_path=depth_dir / depth,
                    pcd_path=pcd_dir / pcd if pcd in pcd_names else None,
                    pose_mesh_to_camera=poses.get(key, poses.get(str(int(key)))),
                ))
        mesh = layout.mesh_path(root, tuber_id)
        gt_points = layout.gt_points_path(root, tuber_id)
        tubers.append(_tuber(
            tuber_id, note, frames,
            mesh_path=mesh if mesh.is_file() else None,
            gt_points_path=gt_points if gt_points.is_file() else None,
        ))
    if no_depth:
        log.warning("%d frames have no depth image; loading them will fail (e.g. %s)", len(no_depth), no_depth[0])
    if skipped:
        log.warning("%d rgb images are in another tuber's folder and were skipped (e.g. %s)", len(skipped), skipped[0])
    tables.report()
    return Index("public", intrinsics, intrinsics_path, tubers, tables.split_path)


# ------------------------------------------------------------------------------------------- re-organised layout


def reorganised_ids(root: Path) -> set[str]:
    """Sub-folders of ``root`` that look like re-organised tubers (they hold ``realsense/`` or ``laser/``)."""
    out = set()
    for name in _subdirs(root):
        if (root / name / REORG_CAMERA_DIR).is_dir() or (root / name / REORG_LASER_DIR).is_dir():
            out.add(name)
    return out


def _root_intrinsics(root: Path) -> Path | None:
    for name in REORG_ROOT_INTRINSICS:
        if (root / name).is_file():
            return root / name
    return None


def scan_reorganised(root: Path, *, split_file: str | Path | None = None) -> Index:
    """Index a folder in the re-organised per-tuber layout of the reference implementation (``split_file`` as
    in :func:`scan_public`)."""
    tables = _Tables(root, split_file)
    if tables.splits is None and not tables.lookup.rows:
        log.warning("%s: no %s and no %s; tubers get no split", root, SPLIT_JSON, layout.GROUND_TRUTH_CSV)

    ids = sorted(reorganised_ids(root), key=natural_key)
    own_intrinsics = {i: root / i / REORG_CAMERA_DIR / REORG_TUBER_INTRINSICS for i in ids}
    own_intrinsics = {i: p for i, p in own_intrinsics.items() if p.is_file()}
    intrinsics_path = _root_intrinsics(root)
    if intrinsics_path is None and own_intrinsics:
        intrinsics_path = own_intrinsics[next(i for i in ids if i in own_intrinsics)]
    if intrinsics_path is not None:
        intrinsics = load_intrinsics(intrinsics_path)
    else:
        looked = [root / n for n in REORG_ROOT_INTRINSICS] + [root / "<id>" / REORG_CAMERA_DIR / REORG_TUBER_INTRINSICS]
        intrinsics = _default_intrinsics(root, looked) if ids else D405_1280x720

    tubers: list[Tuber] = []
    unnamed: list[str] = []
    for tuber_id in ids:
        note = tables.annotate(tuber_id)
        split, season = note.split, note.season
        cultivar = note.row.cultivar if note.row else ""
        camera = load_intrinsics(own_intrinsics[tuber_id]) if tuber_id in own_intrinsics else intrinsics
        cam_dir = root / tuber_id / REORG_CAMERA_DIR
        depth_names = _files(cam_dir / REORG_DEPTH_DIR)
        mask_names = _files(cam_dir / REORG_MASK_DIR)
        frames: list[Frame] = []
        for name in _files(cam_dir / REORG_COLOR_DIR):
            stem, suffix = os.path.splitext(name)
            if suffix.lower() not in _COLOR_SUFFIXES:
                continue
            m = _REORG_STEM.match(stem)
            if m is None:
                unnamed.append(str(cam_dir / REORG_COLOR_DIR / name))
                continue
            # .npy as the reference wrote it; a 16-bit .png is accepted when there is no .npy.
            png_only = f"{stem}.png" in depth_names and f"{stem}.npy" not in depth_names
            depth_name = f"{stem}.png" if png_only else f"{stem}.npy"
            frames.append(Frame(
                tuber_id=tuber_id,
                frame_key=m["key"],
                vertical_px=int(m["key"]),
                cultivar=cultivar,
                split=split,
                season=season,
                intrinsics=camera,
                rgb_path=cam_dir / REORG_COLOR_DIR / name,
                depth_path=cam_dir / REORG_DEPTH_DIR / depth_name,
                mask_path=cam_dir / REORG_MASK_DIR / f"{stem}.png" if f"{stem}.png" in mask_names else None,
            ))
        laser = root / tuber_id / REORG_LASER_DIR
        tubers.append(_tuber(
            tuber_id, note, frames,
            mesh_path=None,
            gt_points_path=laser / REORG_GT_POINTS if (laser / REORG_GT_POINTS).is_file() else None,
            sdf_samples_path=laser / REORG_SDF_SAMPLES if (laser / REORG_SDF_SAMPLES).is_file() else None,
        ))
    if unnamed:
        log.warning(
            "%d colour images have no frame number at the end of their name (<id>_<NNN>.png) and were skipped "
            "(e.g. %s)", len(unnamed), unnamed[0],
        )
    tables.report()
    return Index("reorganised", intrinsics, intrinsics_path, tubers, tables.split_path)
