"""Opening a dataset folder (either layout) and selecting its tubers and frames.

:func:`open_dataset` detects the layout, indexes the folder without reading any image
(:mod:`corepp.data.index`) and returns a :class:`Dataset`, whose selections (by split, cultivar, tuber) are
plain list comprehensions over the index. Evaluation asks for ``require_ground_truth=True`` so that a tuber
without a mesh or a mesh volume fails up front with one message listing every such tuber, instead of
dropping out of an RMSE silently.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import Literal

from corepp import layout
from corepp.camera import Intrinsics
from corepp.data import index as _index
from corepp.data.tables import MESH_TRAITS_CSV, check_season
from corepp.errors import CoreppError
from corepp.records import Frame, Tuber

__all__ = ["ALL", "Dataset", "open_dataset", "detect_layout", "Split", "LayoutName"]

Split = Literal["train", "val", "test"]
#: ``--split all``: every tuber, whatever its split.
ALL = "all"
LayoutName = _index.LayoutName
_Selector = str | Iterable[str] | None

_PUBLIC_SUBFOLDERS = {"1_rgbd", "2_sfm", "1_image", "2_pcd", "1_mesh", "0_camera_intrinsics", "3_pose"}
_MAX_LISTED_PROBLEMS = 20


def _expected_layouts() -> str:
    return "\n".join([
        "expected either the public 3DPotatoTwin layout:",
        f"  {layout.GROUND_TRUTH_CSV}",
        f"  {layout.INTRINSICS_JSON}",
        f"  {layout.IMAGE_DIR}/<id>/<id>_rgb_<NNN>.png and <id>_depth_<NNN>.png",
        f"  {layout.MESH_DIR}/<id>/<id>.obj",
        f"  {layout.GT_PCD_DIR}/<id>/<id>_20000.ply",
        "or the re-organised per-tuber layout:",
        f"  {_index.SPLIT_JSON}",
        "  <id>/realsense/color/<id>_<NNN>.png, <id>/realsense/depth/<id>_<NNN>.npy,",
        "  <id>/realsense/masks/<id>_<NNN>.png",
        "  <id>/laser/fruit.ply, <id>/laser/samples.npz",
    ])


def detect_layout(root: str | Path) -> LayoutName:
    """Which layout ``root`` is in: ``public`` (has ``1_rgbd/1_image/``, ``1_rgbd/2_pcd/``, ``2_sfm/1_mesh/`` or
    ``2_sfm/2_pcd/``; a ``split.json`` beside them is its split) or ``reorganised`` (has ``split.json`` or tuber
    folders holding ``realsense/`` or ``laser/``).

    Raises:
        CoreppError: ``root`` is missing, not a folder, or in neither layout; the message lists what was expected.
    """
    root = Path(root)
    if not root.exists():
        raise CoreppError("dataset folder does not exist", path=root)
    if not root.is_dir():
        raise CoreppError("is a file, not a dataset folder", path=root)
    # Any folder of the public layout makes it public, so that a split.json beside a partial download (only the
    # ground-truth clouds, say) is that dataset's split, not a sign of the re-organised layout.
    if any((root / d).is_dir() for d in (layout.IMAGE_DIR, layout.MESH_DIR, layout.GT_PCD_DIR, layout.PCD_DIR)):
        return "public"
    if (root / _index.SPLIT_JSON).is_file() or _index.reorganised_ids(root):
        return "reorganised"
    hint = ""
    parents = [p for p in root.resolve().parents if p.name and (p / layout.IMAGE_DIR).is_dir()]
    if root.name in _PUBLIC_SUBFOLDERS and parents:
        hint = f"\n(this is a sub-folder of a public-layout dataset: open {parents[0]} instead)"
    elif not any(root.iterdir()):
        hint = "\n(the folder is empty)"
    raise CoreppError(f"not a dataset folder in a known layout; {_expected_layouts()}{hint}", path=root)


def _as_set(value: _Selector) -> set[str] | None:
    if value is None:
        return None
    if isinstance(value, str):
        return {value}
    return set(value)


class Dataset:
    """An indexed dataset folder: tubers and frames with their metadata, images read only on demand.

    Attributes:
        root: The dataset folder.
        layout: ``"public"`` or ``"reorganised"``.
        intrinsics: The dataset's camera (frames of a re-organised tuber with its own ``intrinsic.json`` carry
            that one instead).
        intrinsics_path: The JSON the intrinsics came from, or None when the D405 default was used.
        split_path: The split file the splits came from (given, or ``split.json`` at the root), or None when
            they came from ``ground_truth.csv``'s ``split`` column.
    """

    def __init__(
        self,
        *,
        root: Path,
        layout: LayoutName,
        intrinsics: Intrinsics,
        intrinsics_path: Path | None,
        tubers: list[Tuber],
        split_path: Path | None = None,
    ) -> None:
        self.root = root
        self.split_path = split_path
        self.layout: LayoutName = layout
        self.intrinsics = intrinsics
        self.intrinsics_path = intrinsics_path
        self._tubers = list(tubers)
        self._by_id = {t.tuber_id: t for t in self._tubers}
        self._n_frames = sum(len(t.frames) for t in self._tubers)

    # -------------------------------------------------------------------------------------------- selection

    @property
    def seasons(self) -> list[str]:
        """The seasons present (sorted; "" excluded)."""
        return sorted({t.season for t in self._tubers if t.season})

    @property
    def cultivars(self) -> list[str]:
        """The cultivar names present (sorted; "" excluded)."""
        return sorted({t.cultivar for t in self._tubers if t.cultivar})

    def tuber(self, tuber_id: str) -> Tuber:
        """The tuber with this id.

        Raises:
            CoreppError: No such tuber (the message suggests close ids).
        """
        try:
            return self._by_id[tuber_id]
        except KeyError:
            close = difflib.get_close_matches(tuber_id, list(self._by_id), n=3)
            hint = f"; did you mean {', '.join(close)}?" if close else f" ({len(self._by_id)} tubers)"
            raise CoreppError(f"no tuber {tuber_id!r} in this dataset{hint}", path=self.root) from None

    def tubers(
        self,
        *,
        split: Split | Iterable[Split] | None = None,
        cultivar: str | Iterable[str] | None = None,
        tuber_id: str | Iterable[str] | None = None,
        require_ground_truth: bool = False,
        season: str | None = None,
    ) -> list[Tuber]:
        """Tubers matching every given filter, in natural id order.

        Args:
            split: ``train``, ``val``, ``test`` or several, or ``all`` (every tuber, whatever its split: the
                2025 season is in no split, the paper trained on 2023 only); tubers with split "" (empty or
                ``exclude`` in the table, or not in the split file) are never selected by a split filter.
            cultivar: One or several cultivar names (case-insensitive).
            tuber_id: One or several ids.
            require_ground_truth: Raise unless every selected tuber has its ground-truth surface file and a
                mesh volume (see :meth:`check_ground_truth`; "weight only" tubers are not checked: evaluation
                counts them).
            season: A season (``"2023"``, ``"2025"``); tubers of no known season are not selected.

        Raises:
            CoreppError: An unknown split, cultivar, season or tuber id (a typo would otherwise select nothing),
                or a selected tuber without ground truth when ``require_ground_truth``.
        """
        splits = None if split == ALL else _as_set(split)
        if splits is not None and not splits <= set(_index.SPLITS):
            raise CoreppError(f"unknown split {sorted(splits - set(_index.SPLITS))}; use train, val, test or all")
        cultivars = _as_set(cultivar)
        if cultivars is not None:
            known = {c.lower() for c in self.cultivars}
            cultivars = {c.lower() for c in cultivars}
            if not cultivars <= known:
                raise CoreppError(
                    f"unknown cultivar {sorted(cultivars - known)}; this dataset has {self.cultivars}", path=self.root
                )
        ids = _as_set(tuber_id)
        if ids is not None:
            for i in ids:
                self.tuber(i)
        season = check_season(season)
        if season is not None and season not in self.seasons:
            have = ", ".join(self.seasons) or "none: no growing_season, measurement_day or mesh_traits.csv year"
            raise CoreppError(f"--season {season}: no tuber of that season here (seasons: {have})", path=self.root)
        selected = [
            t for t in self._tubers
            if (splits is None or t.split in splits)
            and (cultivars is None or t.cultivar.lower() in cultivars)
            and (ids is None or t.tuber_id in ids)
            and (season is None or t.season == season)
        ]
        if require_ground_truth:
            self.check_ground_truth(selected)
        return selected

    def frames(
        self,
        *,
        split: Split | Iterable[Split] | None = None,
        cultivar: str | Iterable[str] | None = None,
        tuber_id: str | Iterable[str] | None = None,
        require_ground_truth: bool = False,
        season: str | None = None,
    ) -> list[Frame]:
        """Frames of the selected tubers (same filters as :meth:`tubers`): tuber by tuber in id order, each
        tuber's frames sorted by vertical position."""
        selected = self.tubers(split=split, cultivar=cultivar, tuber_id=tuber_id, season=season)
        if require_ground_truth:
            self.check_ground_truth([t for t in selected if t.frames])
        return [f for t in selected for f in t.frames]

    def __len__(self) -> int:
        """The number of frames."""
        return self._n_frames

    def __iter__(self) -> Iterator[Frame]:
        """All frames, in :meth:`frames` order."""
        return (f for t in self._tubers for f in t.frames)

    def __repr__(self) -> str:
        return f"Dataset({str(self.root)!r}, layout={self.layout!r}, tubers={len(self._tubers)}, frames={len(self)})"

    # ----------------------------------------------------------------------------------------- ground truth

    def missing_ground_truth(self, tuber: Tuber) -> list[str]:
        """What evaluation needs and this tuber lacks, phrased with the file or column it should come from."""
        problems = []
        if self.layout == "public":
            if tuber.mesh_path is None:
                problems.append(f"no ground-truth mesh (expected {layout.mesh_path(self.root, tuber.tuber_id)})")
        elif tuber.gt_points_path is None:
            expected = self.root / tuber.tuber_id / _index.REORG_LASER_DIR / _index.REORG_GT_POINTS
            problems.append(f"no ground-truth points (expected {expected})")
        csv_path = self.root / layout.GROUND_TRUTH_CSV
        if tuber.volume_ml is None or tuber.volume_ml <= 0:
            traits = self.root / MESH_TRAITS_CSV
            if not csv_path.is_file() and not traits.is_file():
                where = f"no {csv_path} and no {traits}"
            elif tuber.volume_ml is None:
                where = (f"no volume (cm3) in {traits} and column volume_metashape of {csv_path} is empty or the "
                         "tuber has no row")
            else:
                where = f"{tuber.volume_source} = {tuber.volume_ml}"
            problems.append(f"no mesh volume ({where})")
        return problems

    def check_ground_truth(self, items: Iterable[Tuber | Frame]) -> None:
        """Raise one CoreppError listing every tuber (of these tubers or frames) that lacks a ground-truth
        surface file or a positive mesh volume (``mesh_traits.csv``'s, else ``volume_metashape``). "Weight
        only" tubers (:attr:`Tuber.weight_only`) are not problems: evaluation counts and reports them."""
        seen: dict[str, Tuber] = {}
        for item in items:
            tuber = item if isinstance(item, Tuber) else self.tuber(item.tuber_id)
            if not tuber.weight_only:
                seen.setdefault(tuber.tuber_id, tuber)
        lines = []
        for tuber in seen.values():
            lines += [f"{tuber.tuber_id}: {p}" for p in self.missing_ground_truth(tuber)]
        if lines:
            shown = lines[:_MAX_LISTED_PROBLEMS]
            more = f"\n  ... and {len(lines) - len(shown)} more" if len(lines) > len(shown) else ""
            raise CoreppError(
                f"{len(lines)} ground-truth problem(s) among the selected tubers:\n  " + "\n  ".join(shown) + more,
                path=self.root,
            )


def open_dataset(root: str | Path, *, split_file: str | Path | None = None) -> Dataset:
    """Open a dataset folder in the public 3DPotatoTwin layout or the re-organised per-tuber layout.

    Lists the folder (no image is read; see :mod:`corepp.data.index` for which tubers are listed and how
    missing rows, folders and intrinsics are handled) and returns the :class:`Dataset`.

    Args:
        split_file: Where the splits come from: a split JSON, ``"paper"`` (the paper's split, shipped with the
            package), or None: ``root/split.json`` when there is one (either layout), else ``ground_truth.csv``'s
            ``split`` column. A split file wins over the column; one warning counts where they disagree.

    Raises:
        CoreppError: The folder is in neither layout (the message lists the expected paths), or one of its
            tables (``ground_truth.csv``, ``split.json``, intrinsics or pose JSON) is malformed.
    """
    root = Path(root)
    kind = detect_layout(root)
    scan = _index.scan_public if kind == "public" else _index.scan_reorganised
    found = scan(root, split_file=split_file)
    return Dataset(root=root, layout=kind, intrinsics=found.intrinsics, intrinsics_path=found.intrinsics_path,
                   tubers=found.tubers, split_path=found.split_path)
