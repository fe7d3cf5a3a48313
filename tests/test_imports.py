"""The import structure of both packages (``corepp`` and ``corepp_viewer``): arrows point one way, imports sit
at the top of their module.

Read from the source with ``ast`` (nothing is imported), so a cycle is caught even where the current import
order happens to work. Edges are what Python runs: ``import a.b.c`` (or ``from a.b import c``) runs
``a/__init__``, ``a/b/__init__`` and ``a/b/c`` — except the packages the importing module is itself inside,
which are already being initialised. Imports under ``if TYPE_CHECKING:`` never run but are edges too: they are
what the type checker and the reader follow, and a cycle through one is a cycle of the design that only the
run-time import order hides (``import_graph(..., type_checking=False)`` is the run-time graph alone).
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


def _module_level_imports(tree: ast.Module, *, type_checking: bool) -> list[ast.Import | ast.ImportFrom]:
    """Imports that run when the module is imported: module body, its if/try/with blocks, class bodies; with
    ``type_checking`` also those under ``if TYPE_CHECKING:``."""
    found: list[ast.Import | ast.ImportFrom] = []

    def visit(stmts: list[ast.stmt]) -> None:
        for node in stmts:
            if isinstance(node, (ast.Import, ast.ImportFrom)):
                found.append(node)
            elif isinstance(node, ast.If):
                if type_checking or not _is_type_checking(node):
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


def import_graph(package_dir: Path, *, type_checking: bool = True) -> dict[str, set[str]]:
    """Module -> the package's modules its top-level imports run (and, with ``type_checking``, those it imports
    under ``if TYPE_CHECKING:``)."""
    files = module_files(package_dir)
    modules = set(files)
    graph = {}
    for name, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        is_package = path.name == "__init__.py"
        imports = _module_level_imports(tree, type_checking=type_checking)
        graph[name] = set().union(*(_targets(n, name, is_package, modules) for n in imports))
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


def reaches_in(graph: dict[str, set[str]], a: str, b: str) -> bool:
    """Whether module ``a`` imports ``b``, directly or through others."""
    seen, todo = set(), [a]
    while todo:
        node = todo.pop()
        if node == b:
            return True
        if node not in seen:
            seen.add(node)
            todo += graph.get(node, ())
    return False


def importers_of(module: str, package_dirs: list[Path], *, allowed: list[Path]) -> list[str]:
    """``file: name`` of every import of ``module`` (or a submodule) in files outside the ``allowed`` folders."""
    return sorted(
        f"{Path(f).as_posix()}: {m}"
        for package_dir in package_dirs
        for f, m in imported_names(package_dir)
        if (m == module or m.startswith(module + ".")) and not any(Path(f).is_relative_to(a) for a in allowed)
    )


# ------------------------------------------------------------------------------------------------ the packages
PACKAGES = {"corepp": {"corepp.records", "corepp.data", "corepp.decode", "corepp.complete"},
            "corepp_viewer": {"corepp_viewer.app", "corepp_viewer.state", "corepp_viewer.evaluation",
                              "corepp_viewer.tabs.tubers"}}


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_no_import_cycle_type_checking_imports_included(package):
    graph = import_graph(ROOT / package)
    assert PACKAGES[package] <= set(graph)
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_type_checking_import_of_weights_is_an_edge_and_no_cycle():
    """corepp.weights imports the model classes under TYPE_CHECKING (for load_model's return types): the edge is
    counted, and corepp.models does not lead back to corepp.weights."""
    graph = import_graph(ROOT / "corepp")
    assert "corepp.models" in graph["corepp.weights"]
    assert not reaches_in(graph, "corepp.models", "corepp.weights")


def test_the_viewer_layers_point_one_way():
    """app -> session -> tabs, and the state -> its parts: a tab knows the state only through its Protocol, and
    the background evaluation reports on a bus rather than importing the state it feeds."""
    graph = import_graph(ROOT / "corepp_viewer")
    tabs = [m for m in graph if m.startswith("corepp_viewer.tabs")]
    assert len(tabs) >= 6
    for low in (*tabs, "corepp_viewer.evaluation", "corepp_viewer.events", "corepp_viewer.results"):
        for high in ("corepp_viewer.state", "corepp_viewer.session", "corepp_viewer.app"):
            assert not reaches_in(graph, low, high), f"{low} imports {high}"
    assert reaches_in(graph, "corepp_viewer.state", "corepp_viewer.evaluation")


def test_records_sit_below_the_data_layer_and_training_below_nothing_it_feeds():
    graph = import_graph(ROOT / "corepp")

    def reaches(a: str, b: str) -> bool:
        return reaches_in(graph, a, b)

    assert not reaches("corepp.records", "corepp.data")  # records read through the readers corepp.data registers
    assert reaches("corepp.data", "corepp.records")
    assert not reaches("corepp.decode", "corepp.complete")
    for stage in ("corepp.train.decoder", "corepp.train.encoder", "corepp.cloud_fit", "corepp.volume_head"):
        assert reaches(stage, "corepp.decode") and not reaches(stage, "corepp.complete"), stage
    # The meshers know nothing of decoders; inside the package the grid meshers know nothing of star (star falls
    # back to them) and the settings nothing of any mesher.
    meshing = [m for m in graph if m == "corepp.meshing" or m.startswith("corepp.meshing.")]
    assert {f"corepp.meshing.{part}" for part in ("config", "result", "grid", "star", "mesh")} <= set(meshing)
    assert not any(reaches(m, "corepp.decode") or reaches(m, "corepp.models") for m in meshing)
    assert not reaches("corepp.meshing.grid", "corepp.meshing.star")
    assert not any(reaches("corepp.meshing.config", m) for m in meshing if m != "corepp.meshing.config")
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


@pytest.mark.parametrize("package", sorted(PACKAGES))
def test_imports_at_module_level_only(package):
    lazy = function_level_imports(ROOT / package)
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
    write("high.py", "from toy.sub import leaf\n\n\ndef f():\n    import open3d\n    return open3d\n")
    return pkg, write


def test_checks_pass_a_clean_toy_package(toy):
    pkg, _ = toy
    graph = import_graph(pkg)
    assert graph["toy.low"] == {"toy.high"}  # a TYPE_CHECKING import is an edge
    assert import_graph(pkg, type_checking=False)["toy.low"] == set()  # ... that never runs
    assert graph["toy.sub"] == {"toy.sub.leaf"}  # a package importing its own submodule
    assert find_cycle(graph) is None
    assert function_level_imports(pkg) == []  # open3d is allow-listed


def test_checks_catch_a_cycle_through_a_type_checking_import(toy):
    pkg, write = toy
    write("high.py", "from toy import low\n")  # low -> high only under TYPE_CHECKING
    assert find_cycle(import_graph(pkg, type_checking=False)) is None  # the run-time order works ...
    cycle = find_cycle(import_graph(pkg))
    assert cycle is not None and {"toy.low", "toy.high"} <= set(cycle)  # ... and the cycle is still one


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
