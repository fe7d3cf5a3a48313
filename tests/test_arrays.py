"""A module typed with :mod:`corepp.arrays` says every array's dtype: no bare ``np.ndarray`` annotation is left.

Bare ``np.ndarray`` is still right at run time (``isinstance(x, np.ndarray)``); only annotations are checked.
"""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np

from corepp import arrays

PACKAGE = Path(__file__).resolve().parents[1] / "corepp"

#: The modules typed when the aliases came in (README "Library layout"): the check must cover at least these.
TYPED_AT_INTRODUCTION = {
    "baseline", "camera", "metrics", "models", "perturb", "plausibility", "records", "sdf",
    "data/geometry", "data/images", "data/index", "data/ply",
    "synth/annotate", "synth/appearance", "synth/flank", "synth/noise", "synth/pin", "synth/pipeline",
    "synth/report", "synth/scene", "synth/sfm", "synth/shapes", "synth/writer",
}


def _imports_arrays(tree: ast.Module) -> bool:
    return any(isinstance(node, ast.ImportFrom) and node.module == "corepp.arrays" for node in ast.walk(tree))


def _annotations(tree: ast.Module) -> list[tuple[int, str]]:
    """(line, text) of every parameter, return and variable annotation in ``tree``."""
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            args = node.args
            for arg in [*args.posonlyargs, *args.args, *args.kwonlyargs, args.vararg, args.kwarg]:
                if arg is not None and arg.annotation is not None:
                    out.append((arg.lineno, ast.unparse(arg.annotation)))
            if node.returns is not None:
                out.append((node.lineno, ast.unparse(node.returns)))
        elif isinstance(node, ast.AnnAssign):
            out.append((node.lineno, ast.unparse(node.annotation)))
    return out


def _bare(text: str) -> bool:
    return "np.ndarray" in text or "numpy.ndarray" in text


def typed_modules() -> dict[str, ast.Module]:
    """Module name (relative to ``corepp/``, without ``.py``) -> AST, for the modules that use the aliases."""
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        if _imports_arrays(tree):
            out[path.relative_to(PACKAGE).with_suffix("").as_posix()] = tree
    return out


def test_modules_using_the_aliases_annotate_no_bare_ndarray():
    typed = typed_modules()
    assert TYPED_AT_INTRODUCTION <= typed.keys(), sorted(TYPED_AT_INTRODUCTION - typed.keys())
    bare = [f"corepp/{name}.py:{line}: {text}" for name, tree in typed.items() for line, text in _annotations(tree)
            if _bare(text)]
    assert not bare, "annotate with corepp.arrays (dtype) and say the shape in the docstring:\n" + "\n".join(bare)


def test_the_check_sees_a_bare_annotation():
    tree = ast.parse("import numpy as np\nfrom corepp.arrays import BoolArray\n"
                     "def f(mask: BoolArray, depth: np.ndarray | None) -> BoolArray: ...\n"
                     "x: dict[str, np.ndarray] = {}\n"
                     "ok = isinstance(x, np.ndarray)\n")
    assert _imports_arrays(tree)
    assert [(line, text) for line, text in _annotations(tree) if _bare(text)] == [
        (3, "np.ndarray | None"), (4, "dict[str, np.ndarray]")]


def test_each_alias_names_one_scalar_type():
    # The dtype each alias promises is the one numpy builds for it (a reader trusts the name).
    expected = {
        "BoolArray": np.bool_, "UInt8Array": np.uint8, "UInt16Array": np.uint16, "UInt32Array": np.uint32,
        "Int64Array": np.int64, "Float32Array": np.float32, "Float64Array": np.float64,
    }
    for name, scalar in expected.items():
        _shape, dtype = getattr(arrays, name).__args__  # ndarray[shape, dtype[scalar]]
        assert dtype == np.dtype[scalar], name
    assert set(arrays.__all__) == set(expected) | {"FloatArray", "IntArray"}
