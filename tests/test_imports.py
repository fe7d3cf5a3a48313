"""The package's import structure: arrows point one way, imports sit at the top of their module.

Read from the source with ``ast`` (nothing is imported), so a cycle is caught even where the current import
order happens to work. Edges are what Python runs: ``import a.b.c`` (or ``from a.b import c``) runs
``a/__init__``, ``a/b/__init__`` and ``a/b/c`` — except the packages the importing module is itself inside,
which are already being initialised. Imports under ``if TYPE_CHECKING:`` never run and are not edges.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# Imports that may stay inside a function: heavy and needed by few calls (the brief's "optional extras").
LAZY_ALLOWED: dict[str, str] = {
    "open3d": "≈0.9 s to import; only the oriented-box baseline variants and exact signed distances use it",
    "ray": "optional distributed extra",
    "playwright": "browser tests only",
}
# The one import of the package's own modules that waits for its function, as ``(file, module)``.
DEFERRED_ALLOWED: dict[tuple[str, str], str] = {
    ("corepp/cli/__init__.py", "corepp.cli.commands"): "`corepp --help` prints the usage in 0.15 s; the command "
    "modules (torch, the whole library) take 6.5 s and are imported only once there is a command to run",
}


def module_files(package_dir: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every module of the package at ``package_dir``."""
    out = {}
    for path in sorted(package_dir.rglob("*.py")):
        parts = list(path.relative_to(package_dir.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def _is_type_checking(node: ast.If) -> bool:
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING")


def _module_level_imports(tree: ast.Module) -> list[ast.Import | ast.ImportFrom]:
    """Imports that run when the module is imported: module body, its if/try/with blocks, class bodies."""
    found: list[ast.Import | ast.ImportFrom] = []

    def visit(stmts: list[ast.stmt]) -> None:
        for node in stmts:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                found.append(node)
            elif isinstance(node, ast.If):
                if not _is_type_checking(node):
                    visit(node.body)
                visit(node.orelse)
            elif isinstance(node, (ast.Try, ast.With)):
                for block in ("body", "orelse", "finalbody"):
                    visit(getattr(node, block, []))
                for handler in getattr(node, "handlers", []):
                    visit(handler.body)
            elif isinstance(node, ast.ClassDef):
                visit(node.body)

    visit(tree.body)
    return found


def _targets(node: ast.Import | ast.ImportFrom, importer: str, is_package: bool, modules: set[str]) -> set[str]:
    """The modules of ``modules`` an import statement runs (see the module docstring)."""
    if isinstance(node, ast.Import):
        named = {alias.name for alias in node.names}
    else:
        base = node.module or ""
        if node.level:
            anchor = importer.split(".") if is_package else importer.split(".")[:-1]
            anchor = anchor[: len(anchor) - (node.level - 1)]
            base = ".".join(anchor + ([base] if base else []))
        named = {base} | {f"{base}.{alias.name}" for alias in node.names if f"{base}.{alias.name}" in modules}
    own_packages = {".".join(importer.split(".")[:i]) for i in range(1, importer.count(".") + 1)}
    if is_package:
        own_packages.add(importer)
    out = set()
    for name in named:
        parts = name.split(".")
        for i in range(1, len(parts) + 1):
            prefix = ".".join(parts[:i])
            if prefix in modules and prefix not in own_packages:
                out.add(prefix)
    return out


def import_graph(package_dir: Path) -> dict[str, set[str]]:
    """Module -> the package's modules its top-level imports run."""
    files = module_files(package_dir)
    modules = set(files)
    graph = {}
    for name, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        is_package = path.name == "__init__.py"
        graph[name] = set().union(*(_targets(n, name, is_package, modules) for n in _module_level_imports(tree)))
        graph[name].discard(name)
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One import cycle as ``[a, b, ..., a]``, or None when the graph is acyclic."""
    state: dict[str, int] = {}  # 1 = on the stack, 2 = done
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def function_level_imports(package_dir: Path) -> list[str]:
    """``file:line: module`` of every import inside a function whose top package is not in LAZY_ALLOWED."""
    out = []
    for path in sorted(package_dir.rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        for func in ast.walk(tree):
            if not isinstance(func, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(func):
                if isinstance(node, ast.Import):
                    names = [alias.name for alias in node.names]
                elif isinstance(node, ast.ImportFrom):
                    names = ["." * node.level + (node.module or "")]
                else:
                    continue
                for name in names:
                    file = path.relative_to(package_dir.parent).as_posix()
                    if name.split(".")[0] not in LAZY_ALLOWED and (file, name) not in DEFERRED_ALLOWED:
                        out.append(f"{path.relative_to(package_dir.parent)}:{node.lineno}: {name}")
    return sorted(set(out))


def imported_names(package_dir: Path) -> set[tuple[str, str]]:
    """``(file, module)`` of every import anywhere in the package (functions and TYPE_CHECKING included; for
    ``from a import b`` both ``a`` and ``a.b``), plus ``importlib.import_module("...")`` calls with a literal name."""
    out = set()
    for path in sorted(package_dir.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            if isinstance(node, ast.Import):
                out |= {(str(path), alias.name) for alias in node.names}
            elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                out.add((str(path), node.module))
                out |= {(str(path), f"{node.module}.{alias.name}") for alias in node.names}  # may be a module
            elif (
                isinstance(node, ast.Call)
                and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
                and node.args
                and isinstance(node.args[0], ast.Constant)
                and isinstance(node.args[0].value, str)
            ):
                out.add((str(path), node.args[0].value))
    return out


def importers_of(module: str, package_dirs: list[Path], *, allowed: list[Path]) -> list[str]:
    """``file: name`` of every import of ``module`` (or a submodule) in files outside the ``allowed`` folders."""
    return sorted(
        f"{Path(f).as_posix()}: {m}"
        for package_dir in package_dirs
        for f, m in imported_names(package_dir)
        if (m == module or m.startswith(module + ".")) and not any(Path(f).is_relative_to(a) for a in allowed)
    )


# ------------------------------------------------------------------------------------------------ the package
def test_corepp_has_no_import_cycle():
    graph = import_graph(ROOT / "corepp")
    assert {"corepp.records", "corepp.data", "corepp.decode", "corepp.complete"} <= set(graph)
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_records_sit_below_the_data_layer_and_training_below_nothing_it_feeds():
    graph = import_graph(ROOT / "corepp")

    def reaches(a: str, b: str) -> bool:
        seen, todo = set(), [a]
        while todo:
            node = todo.pop()
            if node == b:
                return True
            if node not in seen:
                seen.add(node)
                todo += graph.get(node, ())
        return False

    assert not reaches("corepp.records", "corepp.data")  # records read through the readers corepp.data registers
    assert reaches("corepp.data", "corepp.records")
    assert not reaches("corepp.decode", "corepp.complete")
    for stage in ("corepp.train.decoder", "corepp.train.encoder", "corepp.cloud_fit"):
        assert reaches(stage, "corepp.decode") and not reaches(stage, "corepp.complete"), stage
    # Inference never imports training: the DeepSDF fit and everything that completes frames.
    for inference in ("corepp.cloud_fit", "corepp.complete", "corepp.cli.complete_cloud", "corepp.evaluate"):
        assert not any(reaches(inference, m) for m in graph if m.startswith("corepp.train")), inference


def test_only_training_and_the_command_line_import_training():
    # Inference, evaluation, the bench and the viewer run on weights; only corepp/train and the commands that
    # start a training stage (corepp/cli) may import corepp.train, anywhere in a file (functions included).
    bad = importers_of("corepp.train", [ROOT / "corepp", ROOT / "corepp_viewer"],
                       allowed=[ROOT / "corepp" / "train", ROOT / "corepp" / "cli"])
    assert not bad, bad
    assert importers_of("corepp.train", [ROOT / "corepp"], allowed=[])  # the training commands do import it


def test_corepp_imports_at_module_level_only():
    lazy = function_level_imports(ROOT / "corepp")
    assert not lazy, "imports inside functions (move them to the top, or allow-list an optional extra):\n" + "\n".join(
        lazy
    )


def test_the_library_never_imports_the_viewer():
    bad = sorted(f"{f}: {m}" for f, m in imported_names(ROOT / "corepp") if m.split(".")[0] == "corepp_viewer")
    assert not bad, bad


# ------------------------------------------------------------------------------------------------ the checks can fail
@pytest.fixture()
def toy(tmp_path):
    pkg = tmp_path / "toy"
    (pkg / "sub").mkdir(parents=True)

    def write(rel: str, text: str) -> None:
        (pkg / rel).write_text(text)

    write("__init__.py", "")
    write("sub/__init__.py", "from toy.sub import leaf\n")
    write("sub/leaf.py", "import numpy\n")
    write("low.py", "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from toy import high\n")
    write("high.py", "from toy import low\n\n\ndef f():\n    import open3d\n    return open3d\n")
    return pkg, write


def test_checks_pass_a_clean_toy_package(toy):
    pkg, _ = toy
    graph = import_graph(pkg)
    assert graph["toy.high"] == {"toy.low"} and graph["toy.low"] == set()  # TYPE_CHECKING is no edge
    assert graph["toy.sub"] == {"toy.sub.leaf"}  # a package importing its own submodule
    assert find_cycle(graph) is None
    assert function_level_imports(pkg) == []  # open3d is allow-listed


def test_checks_catch_a_cycle_through_a_package_init(toy):
    pkg, write = toy
    # leaf -> toy.high runs toy.high -> toy.sub (its __init__) -> toy.sub.leaf: a cycle only the package edge shows.
    write("sub/leaf.py", "from toy import high\n")
    write("high.py", "import toy.sub.other\n")
    write("sub/other.py", "")
    cycle = find_cycle(import_graph(pkg))
    assert cycle is not None and "toy.sub" in cycle and "toy.high" in cycle


def test_checks_catch_an_import_of_a_forbidden_package_inside_a_function(toy):
    pkg, write = toy
    (pkg / "train").mkdir()
    write("train/__init__.py", "")
    write("train/fit.py", "from toy.train import other\n")
    assert importers_of("toy.train", [pkg], allowed=[pkg / "train"]) == []  # training may import itself
    write("low.py", "def g():\n    from toy import train\n    return train\n")
    assert importers_of("toy.train", [pkg], allowed=[pkg / "train"]) == [f"{(pkg / 'low.py').as_posix()}: toy.train"]


def test_checks_catch_a_function_level_import(toy):
    pkg, write = toy
    write("low.py", "def g():\n    from toy import high\n    return high\n")
    assert function_level_imports(pkg) == ["toy/low.py:2: toy"]
