"""Size limits of the code (issue #24's "small modules with one job"): no module of ``corepp`` or
``corepp_viewer`` over :data:`MAX_MODULE_LINES` lines, no class over :data:`MAX_CLASS_LINES`.

The source is read with :mod:`ast`, nothing is imported. A class counts from its first decorator to its last
line, docstring and comments included (what a reader scrolls through); nested classes count on their own too.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("corepp", "corepp_viewer")
MAX_MODULE_LINES = 600
MAX_CLASS_LINES = 200


def modules(package: str) -> list[Path]:
    return sorted((ROOT / package).rglob("*.py"))


def class_lengths(source: str) -> dict[str, int]:
    """``name -> lines`` of every class in ``source`` (nested ones as ``Outer.Inner``)."""
    out: dict[str, int] = {}

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.ClassDef):
                name = f"{prefix}{child.name}"
                start = min([child.lineno, *(d.lineno for d in child.decorator_list)])
                assert child.end_lineno is not None
                out[name] = child.end_lineno - start + 1
                visit(child, name + ".")
            else:
                visit(child, prefix)

    visit(ast.parse(source), "")
    return out


@pytest.mark.parametrize("package", PACKAGES)
def test_no_module_over_the_line_limit(package):
    files = modules(package)
    assert len(files) > 10  # the package was found
    long = {f.relative_to(ROOT).as_posix(): n for f in files
            if (n := len(f.read_text(encoding="utf-8").splitlines())) > MAX_MODULE_LINES}
    assert not long, f"modules over {MAX_MODULE_LINES} lines (split them by job): {long}"


@pytest.mark.parametrize("package", PACKAGES)
def test_no_class_over_the_line_limit(package):
    long = {f"{f.relative_to(ROOT).as_posix()}::{name}": n for f in modules(package)
            for name, n in class_lengths(f.read_text(encoding="utf-8")).items() if n > MAX_CLASS_LINES}
    assert not long, f"classes over {MAX_CLASS_LINES} lines (split them into components): {long}"


def test_class_lengths_count_decorators_nested_classes_and_the_last_line():
    source = '''
import dataclasses

@dataclasses.dataclass
class A:
    x: int = 1

    class B:
        """Doc."""

        def f(self) -> None:
            pass


class C: pass
'''
    assert class_lengths(source) == {"A": 9, "A.B": 5, "C": 1}
