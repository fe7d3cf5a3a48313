"""The real dataset's side tables: the split file, ``mesh_traits.csv``, and each tuber's season.

The copies of 3DPotatoTwin differ in their tables (README, "Using the real 3DPotatoTwin data"):

- ``ground_truth.csv`` has a ``split`` column in one copy and none in another; that column is not the split the
  paper's results use. The paper's split is a ``split.json`` (``{"train": [ids], "val": [ids], "test": [ids]}``),
  shipped here as package data (:data:`PAPER_SPLIT`, ``--split-file paper``). Where a split file is given or lies
  at the dataset's root, it wins over the column, and one warning counts the tubers where the two disagree.
- The volume published results score against is ``mesh_traits.csv``'s ``volume (cm3)`` (the SfM mesh volume of
  every tuber of both seasons); ``ground_truth.csv``'s ``volume_metashape`` is that value rounded, and empty for
  the 2025 season. :func:`read_mesh_traits` reads the former; the index prefers it and records the source.
- A tuber's season is ``growing_season``, else the year of ``measurement_day``, else ``mesh_traits.csv``'s
  ``year`` (:func:`season_of`).
"""

from __future__ import annotations

import csv
import json
import logging
import math
import re
from pathlib import Path

from corepp.errors import CoreppError
from corepp.records import TRAIT_COLUMNS, MeshTraits

__all__ = [
    "MESH_TRAITS_CSV", "PAPER", "PAPER_SPLIT", "SPLITS", "SPLIT_JSON", "MeshTraits", "TRAIT_COLUMNS",
    "VOLUME_SOURCES", "read_mesh_traits", "read_split_json", "resolve_split_file", "season_of", "year_of",
    "check_season",
]

log = logging.getLogger("corepp.data")

SPLITS = ("train", "val", "test")
SPLIT_JSON = "split.json"
MESH_TRAITS_CSV = "mesh_traits.csv"
#: ``--split-file paper``: the paper's split (237 train / 51 val / 51 test tubers of 2023), package data.
PAPER = "paper"
PAPER_SPLIT = Path(__file__).with_name("paper_split.json")
#: Where a tuber's true volume came from: ``mesh_traits.csv``'s ``volume (cm3)``, ``ground_truth.csv``'s
#: ``volume_metashape``, or nowhere ("").
VOLUME_SOURCES = ("mesh_traits", "volume_metashape", "")

_NA = {"", "nan", "na", "n/a", "none", "null", "-"}
_YEAR = re.compile(r"(?<!\d)((?:19|20)\d\d)(?!\d)")


def read_split_json(path: str | Path) -> dict[str, str]:
    """Read a split file (``{"train": [ids], "val": [ids], "test": [ids]}``) into ``tuber id -> split``.

    Raises:
        CoreppError: Not JSON, not that shape, or a tuber in two splits (naming the file).
    """
    path = Path(path)
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError) as err:
        raise CoreppError(f"split file is not valid JSON ({err})", path=path) from err
    if not isinstance(doc, dict):
        raise CoreppError('split file must be an object {"train": [ids], "val": [ids], "test": [ids]}', path=path)
    out: dict[str, str] = {}
    for split, ids in doc.items():
        if split not in SPLITS:
            log.warning("%s: ignoring unknown split %r (expected train, val, test)", path, split)
            continue
        if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
            raise CoreppError(f"split {split!r} must be a list of tuber ids", path=path)
        for tuber_id in ids:
            if out.get(tuber_id, split) != split:
                raise CoreppError(f"tuber {tuber_id!r} is in both {out[tuber_id]!r} and {split!r}", path=path)
            out[tuber_id] = split
    return out


def resolve_split_file(split_file: str | Path | None, root: Path) -> Path | None:
    """The split file to use for the dataset at ``root``: ``"paper"`` is :data:`PAPER_SPLIT`, a path is itself
    (it must exist), None is ``root/split.json`` when there is one (either layout), else no file.

    Raises:
        CoreppError: A given path that is not a file (naming the option).
    """
    if split_file is None:
        own = root / SPLIT_JSON
        return own if own.is_file() else None
    if str(split_file) == PAPER:
        return PAPER_SPLIT
    path = Path(split_file)
    if not path.is_file():
        raise CoreppError("--split-file: no such file (give a split.json path, or 'paper')", path=path)
    return path


# mesh_traits.csv column -> MeshTraits attribute
_TRAIT_FILE_COLUMNS = {
    "volume (cm3)": "volume_ml", "minor axis length (cm)": "minor_axis_cm",
    "middle axis length (cm)": "middle_axis_cm", "major axis length (cm)": "major_axis_cm",
    "area (cm2)": "area_cm2", "aspect ratio": "aspect_ratio", "volume/surface ratio": "volume_surface_ratio",
    "sphericity": "sphericity", "convexity": "convexity",
}


def parse_number(text: str, column: str, *, path: Path, line: int) -> float | None:
    """A number cell of a table: None where empty, ``NA``-like or not finite.

    Raises:
        CoreppError: Not a number (naming the file, line and column).
    """
    text = text.strip()
    if text.lower() in _NA:
        return None
    try:
        value = float(text)
    except ValueError:
        raise CoreppError(f"line {line}: column {column} is {text!r}, not a number", path=path) from None
    return value if math.isfinite(value) else None


def labelled_rows(path: Path, what: str) -> list[tuple[int, str, dict[str, str], list[str]]]:
    """The non-blank rows of a CSV table keyed by ``label`` (``ground_truth.csv``, ``mesh_traits.csv``):
    ``(line, label, cells, columns)`` with stripped column names, in file order. One reader for both tables,
    so they refuse the same defects with the same words.

    Raises:
        CoreppError: Unreadable (``what`` names the table), no ``label`` column, an empty label on a row
            with cells, or a label already on an earlier line (file and line).
    """
    try:
        with path.open(newline="", encoding="utf-8-sig") as fh:
            reader = csv.DictReader(fh)
            columns = [c.strip() for c in (reader.fieldnames or [])]
            if "label" not in columns:
                raise CoreppError(f"has no 'label' column (columns: {columns})", path=path)
            raw = [{(k or "").strip(): (v or "") for k, v in r.items()} for r in reader]
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise CoreppError(f"{what} cannot be read ({err})", path=path) from err
    seen: dict[str, int] = {}
    rows = []
    for line, r in enumerate(raw, start=2):
        label = r.get("label", "").strip()
        if not label:
            if any(v.strip() for v in r.values()):
                raise CoreppError(f"line {line}: empty label", path=path)
            continue  # blank line
        if label in seen:
            raise CoreppError(f"line {line}: label {label!r} already on line {seen[label]}", path=path)
        seen[label] = line
        rows.append((line, label, r, columns))
    return rows


def read_mesh_traits(path: str | Path) -> dict[str, MeshTraits]:
    """Read ``mesh_traits.csv`` into ``label -> traits``. Only ``label`` is required; missing columns and
    empty cells become None.

    Raises:
        CoreppError: Unreadable, no ``label`` column, a duplicate label or a non-numeric cell (file and line).
    """
    path = Path(path)
    out: dict[str, MeshTraits] = {}
    for line, label, r, _ in labelled_rows(path, "mesh traits table"):
        values = {attr: parse_number(r.get(col, ""), col, path=path, line=line)
                  for col, attr in _TRAIT_FILE_COLUMNS.items()}
        values.update(_sorted_axes(values))
        year = year_of(r.get("year", ""))
        out[label] = MeshTraits(label=label, year=year, line=line, **values)
    return out


def _sorted_axes(values: dict[str, float | None]) -> dict[str, float]:
    """The three axis lengths of a ``mesh_traits.csv`` row, longest first.

    Why: the published columns are the mesh's three principal extents in the mesh's own axis order, not
    sorted by length. In the published table a 2025 row's ``middle axis length`` can be the longest (2025-002:
    13.6 cm against 8.7 cm under ``major``) and many 2023 rows have ``minor`` above ``middle``, while its
    ``aspect ratio`` is the longest over the shortest on every row. Read as named, the major axis of a 2025
    tuber would often be its middle one. A row missing any of the three keeps its cells as they are (nothing
    to update)."""
    names = ("major_axis_cm", "middle_axis_cm", "minor_axis_cm")
    lengths = [v for v in (values[n] for n in names) if v is not None]
    return dict(zip(names, sorted(lengths, reverse=True))) if len(lengths) == len(names) else {}


def year_of(text: str) -> str:
    """The four-digit year in ``text`` (``"14-09-2023"``, ``"2023-09-14"``, ``"2023"``, ``"2023.0"``), or ""."""
    m = _YEAR.search(text or "")
    return m.group(1) if m else ""


def season_of(growing_season: str, measurement_day: str, traits_year: str) -> str:
    """A tuber's season: the year in ``growing_season``, else that of ``measurement_day``, else the
    ``mesh_traits.csv`` row's ``year`` ("" when none says)."""
    return year_of(growing_season) or year_of(measurement_day) or year_of(traits_year)


def check_season(season: str | None) -> str | None:
    """``--season``: None, or a four-digit year such as ``2023`` or ``2025``.

    Raises:
        CoreppError: Anything else (naming the option).
    """
    if season is None:
        return None
    text = str(season).strip()
    if not re.fullmatch(r"(?:19|20)\d\d", text):
        raise CoreppError(f"--season {season!r}: expected a year such as 2023 or 2025")
    return text
