"""How to run the viewer: :class:`ViewerConfig`, whose defaults are written once and from which the
``corepp-viewer`` command line is generated (each field's ``metadata`` holds its flag and help text).
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from dataclasses import MISSING, dataclass, field, fields
from pathlib import Path
from typing import Any, NoReturn

from corepp.errors import CoreppError
from corepp_viewer.demo import DemoConfig
from corepp_viewer.serve import check_port


def _whole_number(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a whole number") from None


def port_number(text: str) -> int:
    """A ``--port`` value: 0-65535 (argparse's one-line error otherwise)."""
    port = _whole_number(text)
    try:
        check_port(port)
    except CoreppError as err:
        raise argparse.ArgumentTypeError(str(err).removeprefix(f"--port {port}: ")) from None
    return port


def positive_int(text: str) -> int:
    value = _whole_number(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"must be >= 1, got {value}")
    return value


def _cli(help: str, *, flag: str | None = None, type: Callable[[str], Any] | None = None) -> dict[str, Any]:
    """A field's command-line metadata: its flag (default ``--field-name``), help and parser."""
    return {"help": help, "flag": flag, "type": type}


@dataclass(frozen=True)
class ViewerConfig:
    """How to run the viewer. Every field with a flag is a ``corepp-viewer`` option with this default.

    Attributes:
        data: Dataset root; None = the built-in demo (or the data a ``corepp predict`` output names).
        split: Split to browse (an evaluation; a predict output shows the tubers it predicted).
        results: An evaluation folder (written/resumed) or a ``corepp predict`` output (read only);
            None = a cache folder keyed by data and weights.
        host: Interface to bind (loopback unless told otherwise: the page runs models on request).
        port: Port, 0-65535 (0 = any free one; a busy one moves to the next free one, and says so).
        evaluate: Compute the results table in the background.
        chamfer_points: Points per predicted mesh for Chamfer/F-score (100k, not the paper's 1M, keeps the
            background evaluation short).
        fast_meshing: Complete frames on demand with bf16 where native (the table keeps float32).
        demo: Size and seed of the built-in demo set.
    """

    data: Path | None = field(default=None, metadata=_cli(
        "dataset root (default: the built-in synthetic demo, or the data a predict output names)", type=Path))
    split: str = field(default="test", metadata=_cli("split to browse"))
    results: Path | None = field(default=None, metadata=_cli(
        "evaluation folder to load or compute into, or a `corepp predict` output (default: a cache folder)",
        type=Path))
    host: str = field(default="127.0.0.1", metadata=_cli("interface to bind (loopback only by default)"))
    port: int = field(default=8080, metadata=_cli("0-65535; 0 = any free port", type=port_number))
    evaluate: bool = field(default=True, metadata=_cli("compute the results table in the background"))
    chamfer_points: int = field(default=100_000, metadata=_cli(
        "points sampled per predicted mesh for Chamfer/F-score", type=positive_int))
    fast_meshing: bool = field(default=False, metadata=_cli(
        "complete frames on demand with bf16 where this machine computes it natively", flag="--fast"))
    demo: DemoConfig = DemoConfig()


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (``corepp-viewer: error: ...``), as every other bad input gets."""

    def error(self, message: str) -> NoReturn:  # type: ignore[override]
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    """The ``corepp-viewer`` parser, one option per :class:`ViewerConfig` field that has a flag."""
    p = _Parser(prog="corepp-viewer", description="Inspect CoRe++ completions in the browser.")
    for f in fields(ViewerConfig):
        meta = f.metadata
        if "help" not in meta:
            continue
        assert f.default is not MISSING
        flag = meta["flag"] or "--" + f.name.replace("_", "-")
        if isinstance(f.default, bool):
            p.add_argument(flag, dest=f.name, action=argparse.BooleanOptionalAction, default=f.default,
                           help=meta["help"])
        else:
            shown = "" if f.default is None else f" (default: {f.default})"
            p.add_argument(flag, dest=f.name, type=meta["type"] or type(f.default), default=f.default,
                           help=meta["help"] + shown)
    return p


def parse_args(argv: list[str] | None = None) -> ViewerConfig:
    a = build_parser().parse_args(argv)
    return ViewerConfig(**{f.name: getattr(a, f.name) for f in fields(ViewerConfig) if hasattr(a, f.name)})
