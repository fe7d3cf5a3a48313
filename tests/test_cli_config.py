"""corepp.cli_config: options derived from a config dataclass (each default written once, in the dataclass)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from corepp.checks import ArgumentParser
from corepp.cli_config import add_config_arguments, check_ranges, cli, config_kwargs
from corepp.errors import CoreppError


@dataclass(frozen=True)
class Demo:
    count: int = field(default=3, metadata=cli("how many", min=1))
    ratio: float = field(default=0.5, metadata=cli(min=0.0))
    mode: Literal["fast", "exact"] = "exact"
    names: tuple[str, ...] = field(default=("a", "b"), metadata=cli(sep=","))
    span: tuple[int, int] = field(default=(2, 4), metadata=cli(metavar=("MIN", "MAX")))
    tare: bool = True
    progress: bool = field(default=True, metadata=cli(negative_flag="--quiet"))
    fast_path: bool = field(default=False, metadata=cli(flag="--fast"))
    where: Path | None = None
    hidden: dict = field(default_factory=dict, metadata=cli(skip=True))

    def __post_init__(self) -> None:
        check_ranges(self)


def _parse(argv: list[str], **kwargs) -> Demo:
    p = ArgumentParser(prog="demo")
    names = add_config_arguments(p, Demo, **kwargs)
    return Demo(**config_kwargs(p.parse_args(argv), names))


def test_no_options_give_the_dataclass_defaults():
    assert _parse([]) == Demo()


def test_every_kind_of_field_becomes_an_option():
    got = _parse(["--count", "7", "--ratio", "2", "--mode", "fast", "--names", "x, y,z", "--span", "1", "9",
                  "--no-tare", "--quiet", "--fast", "--where", "/tmp/w"])
    assert got == Demo(count=7, ratio=2.0, mode="fast", names=("x", "y", "z"), span=(1, 9), tare=False,
                       progress=False, fast_path=True, where=Path("/tmp/w"))
    assert _parse(["--no-tare", "--tare", "--quiet", "--progress"]) == Demo()  # the last flag wins


@pytest.mark.parametrize(("argv", "problem"), [
    (["--count", "0"], "argument --count: must be >= 1, got 0"),
    (["--ratio", "-1"], "argument --ratio: must be a finite number >= 0, got -1"),
    (["--mode", "slow"], "argument --mode: invalid choice: 'slow'"),
    (["--span", "1"], "argument --span: expected 2 arguments"),
])
def test_bad_values_are_one_line_and_exit_2(argv, problem, capsys):
    with pytest.raises(SystemExit) as exc:
        _parse(argv)
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and problem in err, err


def test_help_shows_the_defaults_from_the_dataclass(capsys):
    with pytest.raises(SystemExit):
        _parse(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    for text in ("how many (default: 3)", "(default: a,b)", "--span MIN MAX", "--tare, --no-tare",
                 "--progress, --quiet", "(default: --progress)", "--fast, --no-fast"):
        assert text in out, text
    assert "--hidden" not in out


def test_only_exclude_and_unset_means():
    p = ArgumentParser(prog="demo")
    names = add_config_arguments(p, Demo, only=("count", "tare"), unset_means="the preset's")
    assert names == ["count", "tare"]
    assert config_kwargs(p.parse_args([]), names, drop_none=True) == {}
    assert config_kwargs(p.parse_args(["--no-tare"]), names, drop_none=True) == {"tare": False}
    assert "the preset's" in p.format_help()
    assert "count" not in add_config_arguments(ArgumentParser(prog="d"), Demo, exclude=("count",))


def test_the_library_refuses_what_the_parser_refuses():
    with pytest.raises(CoreppError, match="count must be an integer >= 1, got 0"):
        Demo(count=0)
    with pytest.raises(CoreppError, match="ratio must be a finite number >= 0"):
        Demo(ratio=float("nan"))


def test_a_field_without_an_option_kind_must_opt_out():
    @dataclass
    class Nested:
        inner: Demo = field(default_factory=Demo)

    with pytest.raises(TypeError, match="cli\\(skip=True\\)"):
        add_config_arguments(ArgumentParser(prog="d"), Nested)
