"""Same rows before and after a refactor: compare ``corepp evaluate`` / ``predict`` / ``complete`` outputs.

Issue #24's "behaviour is unchanged" check, recorded rather than asserted: the refactors (one completion-settings
object, the Decoding object, ``corepp/meshing/``, commands under ``corepp/cli/``, array aliases) must give the
same rows as the code before them on a fixed set. The script compares output folders that the commands below
wrote; it prints, per run and table, every non-timing column as ``equal`` (bit-identical, NaN = NaN),
``float32`` (differs only by float32 rounding: ``|a - b| <= 4 eps32 max(|a|, |b|)``) or ``DIFF`` with the
largest absolute difference. It never asserts anything, least of all a timing (``*_ms`` and ``*_s`` columns
are left out).

How the folders were made (``$RUNS`` = /tmp/same-runs, ``$AFTER`` = a checkout of the code after, e.g. this
repository; each command with ``OMP_NUM_THREADS=1`` and ``nice -n 10``)::

    git -C /work/main archive 86e629f | tar -x -C /tmp/same-before        # the code before
    cp -r /tmp/same-before/corepp/assets /tmp/same-assets                   # the OLD shipped weights
    PYTHONPATH=$AFTER corepp synth /tmp/same-data --tubers 6 --seed 77 --split test --setup mixed \\
        --frames-per-tuber 2 2 --workers 1                                  # written once, by the new code
    # then for (LABEL, CODE, ASSETS) in (before, /tmp/same-before, /tmp/same-assets),
    #                                   (after, $AFTER, /tmp/same-assets),
    #                                   (after-new-weights, $AFTER, $AFTER/corepp/assets; the two evaluates):
    export PYTHONPATH=$CODE COREPP_ASSETS=$ASSETS OMP_NUM_THREADS=1
    python -m corepp.cli evaluate --data /tmp/same-data --split test --methods corepp,core,linear \\
        --workers 1 --out $RUNS/$LABEL/eval_star
    python -m corepp.cli evaluate --data /tmp/same-data --split test --methods corepp,core,linear \\
        --workers 1 --meshing paper --volume head --out $RUNS/$LABEL/eval_paper_head
    python -m corepp.cli predict /tmp/same-data --methods corepp,linear --threads 1 --workers 1 \\
        --out $RUNS/$LABEL/predict
    python -m corepp.cli predict /tmp/same-data --methods corepp,linear --threads 1 --workers 1 \\
        --meshing paper --volume head --out $RUNS/$LABEL/predict_paper_head    # issue #24's finding 1
    python -m corepp.cli complete /tmp/same-data/1_rgbd/1_image/syn77-000/syn77-000_rgb_043.png \\
        --method M --out $RUNS/$LABEL/complete_M > $RUNS/$LABEL/complete_M.stdout     # M = corepp, core, linear

Then::

    python benchmarks/same_rows.py /tmp/same-runs/before /tmp/same-runs/after
    python benchmarks/same_rows.py /tmp/same-runs/before /tmp/same-runs/after-new-weights \\
        --only eval_star eval_paper_head

A run or table missing from either side is reported as missing, not skipped silently.
"""

from __future__ import annotations

import argparse
import re
from pathlib import Path

import numpy as np
import pandas as pd
import trimesh

#: (run folder, table file, key columns that order the rows)
TABLES: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("eval_star", "frames.parquet", ("tuber_id", "frame_key")),
    ("eval_star", "summary_methods.csv", ("method",)),
    ("eval_paper_head", "frames.parquet", ("tuber_id", "frame_key")),
    ("eval_paper_head", "summary_methods.csv", ("method",)),
    ("predict", "frames.parquet", ("source", "tuber_id", "frame_key", "method")),
    ("predict", "tubers.parquet", ("source", "tuber_id", "method")),
    ("predict_paper_head", "frames.parquet", ("source", "tuber_id", "frame_key", "method")),
    ("predict_paper_head", "tubers.parquet", ("source", "tuber_id", "method")),
)
COMPLETE_METHODS = ("corepp", "core", "linear")
EPS32 = float(np.finfo(np.float32).eps)
_TIMING = re.compile(r"(_ms|_s)$")


def is_timing(column: str) -> bool:
    """Wall-clock columns differ run to run (and the machine was shared): never compared."""
    return bool(_TIMING.search(column))


def compare_column(a: pd.Series, b: pd.Series) -> tuple[str, float]:
    """``equal``, ``float32`` or ``DIFF``, and the largest absolute difference (NaN for non-numbers)."""
    if pd.api.types.is_numeric_dtype(a) and pd.api.types.is_numeric_dtype(b) and not (
            pd.api.types.is_bool_dtype(a) or pd.api.types.is_bool_dtype(b)):
        x = a.to_numpy(dtype=np.float64)
        y = b.to_numpy(dtype=np.float64)
        nan_x, nan_y = np.isnan(x), np.isnan(y)
        if not np.array_equal(nan_x, nan_y):
            return "DIFF (NaN pattern)", float("nan")
        ok = ~nan_x
        diff = np.abs(x[ok] - y[ok])
        max_abs = float(diff.max()) if diff.size else 0.0
        if max_abs == 0.0:
            return "equal", 0.0
        scale = np.maximum(np.abs(x[ok]), np.abs(y[ok]))
        return ("float32" if bool(np.all(diff <= 4 * EPS32 * scale)) else "DIFF"), max_abs
    same = [(pd.isna(p) and pd.isna(q)) or p == q for p, q in zip(a.tolist(), b.tolist(), strict=True)]
    return ("equal" if all(same) else f"DIFF ({len(same) - sum(same)} rows)"), float("nan")


def compare_table(before: pd.DataFrame, after: pd.DataFrame, keys: tuple[str, ...]) -> list[tuple[str, str, float]]:
    """One (column, verdict, max abs diff) per column of either table, rows matched on ``keys``."""
    out: list[tuple[str, str, float]] = []
    if len(before) != len(after):
        out.append(("<rows>", f"DIFF ({len(before)} vs {len(after)} rows)", float("nan")))
        return out
    a = before.sort_values(list(keys)).reset_index(drop=True)
    b = after.sort_values(list(keys)).reset_index(drop=True)
    for key in keys:
        if not a[key].equals(b[key]):
            out.append(("<keys>", f"DIFF (rows differ in {key})", float("nan")))
            return out
    out.append(("<rows>", f"equal ({len(a)} rows)", 0.0))
    for column in sorted(set(a.columns) | set(b.columns), key=lambda c: (c not in a.columns, list(a.columns).index(c)
                                                                         if c in a.columns else 0)):
        if is_timing(column):
            continue
        if column not in b.columns or column not in a.columns:
            out.append((column, "only before" if column in a.columns else "only after", float("nan")))
            continue
        verdict, max_abs = compare_column(a[column], b[column])
        out.append((column, verdict, max_abs))
    return out


def complete_numbers(path: Path) -> list[str]:
    """``corepp complete``'s printed lines without their timings (tokens followed by ``ms``/``s`` dropped)."""
    lines = []
    for line in path.read_text().splitlines():
        line = re.sub(r"\b\d+(?:\.\d+)?\s*(?:ms|s)\b", "<t>", line)
        lines.append(line.replace(str(path.parent), "<run>"))
    return lines


def read_table(path: Path) -> pd.DataFrame:
    """A parquet or CSV output table."""
    return pd.read_csv(path) if path.suffix == ".csv" else pd.read_parquet(path)


def load_ply(path: Path) -> trimesh.Trimesh:
    """One mesh file as written, vertices in file order (no merging)."""
    mesh = trimesh.load(path, force="mesh", process=False)
    if not isinstance(mesh, trimesh.Trimesh):
        raise SystemExit(f"{path}: not a triangle mesh")
    return mesh


def compare_meshes(before: Path, after: Path) -> list[tuple[str, str, float]]:
    """The PLY meshes ``corepp complete --out`` wrote, file by file: vertices and faces."""
    names = sorted({p.name for p in before.glob("*.ply")} | {p.name for p in after.glob("*.ply")})
    out: list[tuple[str, str, float]] = []
    for name in names:
        if not (before / name).is_file() or not (after / name).is_file():
            out.append((name, "only " + ("before" if (before / name).is_file() else "after"), float("nan")))
            continue
        a, b = load_ply(before / name), load_ply(after / name)
        if a.faces.shape != b.faces.shape or not np.array_equal(a.faces, b.faces):
            out.append((f"{name} faces", f"DIFF ({len(a.faces)} vs {len(b.faces)})", float("nan")))
            continue
        out.append((f"{name} faces", f"equal ({len(a.faces)})", 0.0))
        out.append((f"{name} vertices", *compare_column(pd.Series(a.vertices.ravel()), pd.Series(b.vertices.ravel()))))
    return out


def report(name: str, rows: list[tuple[str, str, float]]) -> int:
    """Print one table's verdicts; returns how many columns differ beyond float32 rounding."""
    print(f"\n## {name}")
    print(f"{'column':34s} {'verdict':28s} max_abs_diff")
    n_diff = 0
    for column, verdict, max_abs in rows:
        n_diff += verdict.startswith(("DIFF", "only", "missing"))
        shown = "" if np.isnan(max_abs) else f"{max_abs:.3g}"
        print(f"{column:34s} {verdict:28s} {shown}")
    return n_diff


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("before", type=Path, help="folder of the runs with the old code")
    parser.add_argument("after", type=Path, help="folder of the runs with the new code")
    parser.add_argument("--only", nargs="*", default=None, help="run folders to compare (default: all)")
    parser.add_argument("--brief", action="store_true", help="print only columns that are not bit-equal")
    args = parser.parse_args()
    total = 0
    for run, table, keys in TABLES:
        if args.only is not None and run not in args.only:
            continue
        name = f"{run}/{table}"
        paths = (args.before / run / table, args.after / run / table)
        missing = [str(p) for p in paths if not p.is_file()]
        if missing:
            total += report(name, [("<table>", "missing: " + ", ".join(missing), float("nan"))])
            continue
        rows = compare_table(read_table(paths[0]), read_table(paths[1]), keys)
        if args.brief:
            n_equal = sum(r[1].startswith("equal") for r in rows[1:])
            rows = [r for r in rows if not r[1].startswith("equal")] + [
                ("<columns>", f"{n_equal} of {len(rows) - 1} bit-equal", float("nan"))]
        total += report(name, rows)
    for method in COMPLETE_METHODS:
        run = f"complete_{method}"
        if args.only is not None and run not in args.only:
            continue
        paths = (args.before / f"{run}.stdout", args.after / f"{run}.stdout")
        if not all(p.is_file() for p in paths):
            total += report(run, [("<stdout>", "missing", float("nan"))])
            continue
        a, b = complete_numbers(paths[0]), complete_numbers(paths[1])
        verdict = "equal" if a == b else "DIFF"
        meshes = compare_meshes(args.before / run, args.after / run)
        total += report(f"{run} (printed lines, timings masked; its meshes)", [("<stdout>", verdict, float("nan")),
                                                                               *meshes])
        if a != b:
            for x, y in zip(a, b, strict=False):
                if x != y:
                    print(f"  before: {x}\n  after:  {y}")
    print(f"\n{total} column(s) differ beyond float32 rounding")


if __name__ == "__main__":
    main()
