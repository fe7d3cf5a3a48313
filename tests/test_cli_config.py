"""corepp.cli_config: options derived from a config dataclass (each default written once, in the dataclass)."""

from __future__ import annotations

from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Literal

import pytest

from corepp.checks import ArgumentParser
from corepp.cli_config import add_config_arguments, check_ranges, cli, config_kwargs, to_argv
from corepp.cloud_fit import CloudFitConfig
from corepp.complete import CompleterConfig
from corepp.errors import CoreppError
from corepp.evaluate import EvaluateConfig
from corepp.predict import PredictConfig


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
    class Table:
        table: dict = field(default_factory=dict)

    with pytest.raises(TypeError, match="cli\\(skip=True\\)"):
        add_config_arguments(ArgumentParser(prog="d"), Table)


@dataclass(frozen=True)
class Outer:
    inner: Demo = field(default=Demo(count=5), metadata=cli("inner:", prefix="in-", only=("count", "tare", "names")))
    level: int = 1


def _parse_outer(argv: list[str]) -> Outer:
    p = ArgumentParser(prog="outer")
    names = add_config_arguments(p, Outer)
    return Outer(**config_kwargs(p.parse_args(argv), names, cls=Outer))


def test_a_nested_config_gives_flat_options_with_the_parents_defaults(capsys):
    assert _parse_outer([]) == Outer()
    assert _parse_outer(["--in-count", "7", "--no-in-tare", "--level", "2"]) == Outer(
        inner=Demo(count=7, tare=False), level=2)
    with pytest.raises(SystemExit):
        _parse_outer(["--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "--in-count IN_COUNT inner: how many (default: 5)" in out  # the parent's default, not Demo's 3
    assert "--in-tare, --no-in-tare" in out and "--in-ratio" not in out and "--count" not in out
    with pytest.raises(SystemExit):
        _parse_outer(["--in-count", "0"])
    assert "argument --in-count: must be >= 1, got 0" in capsys.readouterr().err
    p = ArgumentParser(prog="outer")
    names = add_config_arguments(p, Outer)
    with pytest.raises(TypeError, match="needs cls"):
        config_kwargs(p.parse_args([]), names)


def test_to_argv_is_the_inverse_of_the_options():
    demo = Demo(count=7, ratio=0.1 + 0.2, mode="fast", names=("x", "y"), span=(1, 9), tare=False, progress=False,
                fast_path=True, where=Path("/tmp/w"))
    for full in (False, True):
        assert _parse(to_argv(demo, full=full)) == demo
        assert _parse(to_argv(Demo(), full=full)) == Demo()
    assert to_argv(Demo()) == [] and to_argv(Demo(count=4)) == ["--count", "4"]
    assert to_argv(Demo(tare=False, progress=False)) == ["--no-tare", "--quiet"]
    outer = Outer(inner=Demo(count=2, tare=False, names=("z",)), level=3)
    assert _parse_outer(to_argv(outer)) == outer
    # A setting no option can say is an error naming it, never dropped from the child's command line.
    with pytest.raises(CoreppError, match="inner.ratio"):
        to_argv(Outer(inner=Demo(ratio=9.0)))


def test_to_argv_round_trips_evaluate_config():
    p = ArgumentParser(prog="corepp evaluate")
    names = add_config_arguments(p, EvaluateConfig)

    def parse(argv: list[str]) -> EvaluateConfig:
        return EvaluateConfig(**config_kwargs(p.parse_args(argv), names, cls=EvaluateConfig))

    fit = replace(CloudFitConfig(), max_iterations=40, seed=3)
    configs = [EvaluateConfig(), EvaluateConfig(methods=("linear", "deepsdf"), chamfer_points=2_000, batch=3),
               EvaluateConfig(completion=CompleterConfig(meshing="paper", dtype="auto", volume="head",
                                                         belt_depth_mm=431.5, cloud_fit=fit),
                              threshold_mm=2.5, workers=2, engine="ray", address="10.0.0.1:6379")]
    for config in configs:
        for full in (False, True):
            assert parse(to_argv(config, full=full)) == config
    assert to_argv(configs[1]) == ["--methods", "linear,deepsdf", "--chamfer-points", "2000", "--batch", "3"]
    with pytest.raises(CoreppError, match="completion.mesh_resolution"):
        to_argv(EvaluateConfig(completion=CompleterConfig(mesh_resolution=(8, 32))))


def test_the_completion_settings_are_declared_once():
    """``meshing``, ``dtype``, ``volume``, ... are fields of CompleterConfig only: evaluate and predict nest it."""
    completion = {f.name for f in fields(CompleterConfig)}
    for config in (EvaluateConfig, PredictConfig):
        own = {f.name for f in fields(config)}
        assert "completion" in own and not own & completion, own & completion
    helps = set()
    for cls in (EvaluateConfig, PredictConfig, CompleterConfig):
        p = ArgumentParser(prog="x")
        add_config_arguments(p, cls)
        helps.add(next(a.help for a in p._actions if "--volume" in a.option_strings))
    assert len(helps) == 1  # one help text wherever the option appears
