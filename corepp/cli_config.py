"""Command-line options derived from a config dataclass, so that each default is written once: in the dataclass.

A CLI adds the options of the fields it exposes with :func:`add_config_arguments` and builds its config from
the parsed values with :func:`config_kwargs`; help text, flag names, choices and lower bounds sit in the
fields' metadata (:func:`cli`), next to the defaults. The viewer (``corepp_viewer``) uses it the same way.

API:
    :func:`cli` ``(help="", *, flag=None, negative_flag=None, choices=None, type=None, metavar=None,
    sep=None, min=None, skip=False) -> dict``
        Field metadata: ``chamfer_points: int = field(default=1_000_000, metadata=cli("points per mesh", min=1))``.
    :func:`add_config_arguments` ``(parser, cls, *, only=None, exclude=(), unset_means=None) -> list[str]``
        Adds one option per field of ``cls`` (those in ``only``, in its order, or every field not in
        ``exclude`` and not ``skip``); returns the field names added.
        With ``unset_means`` (e.g. ``"the preset's"``; a str, or a dict field -> str) every option defaults
        to None and the help says what an unset option means: for configs built from presets, whose values
        are not the dataclass defaults.
    :func:`config_kwargs` ``(args, names, *, drop_none=False, cls=None) -> dict``
        The parsed values of those fields, keyed by field name (None values dropped with ``unset_means``:
        pass ``drop_none=True``); with nested fields pass ``cls``: their values are built from its defaults.
    :func:`to_argv` ``(config, *, full=False) -> list[str]``
        The inverse: the options that give ``config`` (those that differ from the defaults, or all with
        ``full``), so that parsing them gives ``config`` back; a child process's command line is built with it.
    :func:`check_ranges` ``(config) -> None``
        For ``__post_init__``: raises CoreppError for a field below its ``min`` (the same bound the option
        checks at parse time, so the library and the CLI cannot disagree).

How a field's type becomes an option (``--field-name``, underscores as dashes; ``flag`` renames it):
    ``bool``                     ``--name`` / ``--no-name`` (``negative_flag`` renames the second, e.g.
                                 ``progress``: ``--progress`` / ``--quiet``)
    ``int``, ``float``, ``str``, ``Path``
                                 one value (``min`` checked by the parser: ``argument --n: must be >= 1, got 0``)
    ``Literal[...]``             ``choices`` (``choices=`` in the metadata for plain ``str`` fields)
    ``X | None``                 as ``X``, default None (the help must say what None means)
    ``tuple[X, ...]``            ``nargs="+"``; with ``sep=","`` one comma-separated value instead
    ``tuple[X, Y]``              ``nargs=2`` (``metavar=("MIN", "MAX")``)
    a nested dataclass           its fields' options, flat (``--meshing``, not ``--completion.meshing``): one
                                 declaration of a config nested in several (``CompleterConfig`` in
                                 ``EvaluateConfig`` and ``PredictConfig``). The nested field's metadata picks
                                 them (``only``, ``exclude``), renames them (``prefix="fit-"``: ``--iterations``
                                 becomes ``--fit-iterations``) and may lead their help (``help``).
                                 The names returned are dotted (``completion.meshing``).
    anything else                (a dict) must be skipped: ``cli(skip=True)`` or ``exclude``

The default is appended to the help (``(default: 5.0)``; for a bool, the flag in effect); a None default is
not, the help text says what it means.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import types
import typing
from collections.abc import Callable, Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Union

from corepp.checks import float_at_least, int_at_least
from corepp.errors import CoreppError

__all__ = ["cli", "add_config_arguments", "config_kwargs", "check_ranges", "option_name", "to_argv"]

_KEY = "corepp.cli"


def cli(
    help: str = "",
    *,
    flag: str | None = None,
    negative_flag: str | None = None,
    choices: Sequence[Any] | None = None,
    type: Callable[[str], Any] | None = None,
    metavar: str | tuple[str, ...] | None = None,
    sep: str | None = None,
    min: float | None = None,
    skip: bool = False,
    prefix: str = "",
    only: Sequence[str] | None = None,
    exclude: Sequence[str] = (),
) -> dict[str, Any]:
    """Field metadata describing the field's command-line option (see the module docstring).

    Args:
        help: The option's help (the default is appended).
        flag: The option's name, e.g. ``"--fast"`` (default ``--field-name``).
        negative_flag: For a bool, the option that sets it False (default ``--no-<flag>``).
        choices: Allowed values where the type does not say them (a plain ``str`` field).
        type: The argparse ``type`` (str -> value) where the field's type is not enough (a port range).
        metavar: argparse's metavar.
        sep: For a tuple field: one value split at ``sep`` instead of several values.
        min: Lower bound, checked by the parser and by :func:`check_ranges`.
        skip: Never an option (values only code sets).
        prefix: A nested config's field: put before each of its options' names (``"fit-"``).
        only, exclude: A nested config's field: which of its fields become options (default: those not skipped).
    """
    spec = {"help": help, "flag": flag, "negative_flag": negative_flag, "choices": choices, "type": type,
            "metavar": metavar, "sep": sep, "min": min, "skip": skip, "prefix": prefix, "only": only,
            "exclude": tuple(exclude)}
    return {_KEY: spec}


def _spec(f: dataclasses.Field[Any]) -> dict[str, Any]:
    return dict(f.metadata.get(_KEY, cli()[_KEY]))


def option_name(f: dataclasses.Field[Any]) -> str:
    """The option of a field: its ``flag``, or ``--`` and its name with dashes."""
    return _spec(f)["flag"] or "--" + f.name.replace("_", "-")


class _BoolAction(argparse.Action):
    """``--x`` sets True, its negative flag sets False (argparse's BooleanOptionalAction with a free name)."""

    def __init__(self, option_strings: Sequence[str], dest: str, negative: str, default: Any = None,
                 help: str | None = None) -> None:
        super().__init__(option_strings, dest, nargs=0, default=default, help=help)
        self.negative = negative

    def __call__(self, parser: argparse.ArgumentParser, namespace: argparse.Namespace, values: Any,
                 option_string: str | None = None) -> None:
        setattr(namespace, self.dest, option_string != self.negative)

    def format_usage(self) -> str:
        return " | ".join(self.option_strings)


def _unwrap_optional(tp: Any) -> tuple[Any, bool]:
    origin = typing.get_origin(tp)
    if origin is Union or (hasattr(types, "UnionType") and isinstance(tp, types.UnionType)):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if len(args) == 1:
            return args[0], len(args) < len(typing.get_args(tp))
        raise TypeError(f"cannot make an option of the union {tp!r}")
    return tp, False


def _scalar(tp: Any, name: str, minimum: float | None) -> tuple[Callable[[str], Any], tuple[Any, ...] | None]:
    """The argparse type of one value of type ``tp``, and its choices (for ``Literal``)."""
    if typing.get_origin(tp) is typing.Literal:
        values = typing.get_args(tp)
        kinds = {_kind(v) for v in values}
        return (kinds.pop() if len(kinds) == 1 else str), values
    if tp is int:
        return (int_at_least(int(minimum)) if minimum is not None else int), None
    if tp is float:
        return (float_at_least(minimum) if minimum is not None else float), None
    if tp is str:
        return str, None
    if tp is Path:
        return Path, None
    raise TypeError(f"cannot make an option of field {name!r} of type {tp!r}: give it cli(skip=True)")


def _kind(value: Any) -> Callable[[str], Any]:
    return type(value)


def _split(sep: str, item: Callable[[str], Any], choices: tuple[Any, ...] | None) -> Callable[[str], tuple[Any, ...]]:
    def parse(text: str) -> tuple[Any, ...]:
        values = tuple(item(part.strip()) for part in text.split(sep) if part.strip())
        if not values:
            raise argparse.ArgumentTypeError("needs at least one value")
        bad = [v for v in values if v not in choices] if choices is not None else []
        if bad and choices is not None:
            raise argparse.ArgumentTypeError(f"invalid choice {bad[0]!r} (choose from {', '.join(map(str, choices))})")
        return values

    parse.__name__ = f"{sep}-separated list"
    return parse


def _shown(value: Any, sep: str | None) -> str:
    if isinstance(value, (tuple, list)):
        return (sep or " ").join(str(v) for v in value)
    return f"{value:g}" if isinstance(value, float) else str(value)


def _fields(cls: type, only: Iterable[str] | None, exclude: Iterable[str]) -> list[dataclasses.Field[Any]]:
    by_name = {f.name: f for f in dataclasses.fields(cls)}
    if only is not None:
        missing = [n for n in only if n not in by_name]
        if missing:
            raise TypeError(f"{cls.__name__} has no field(s) {missing}")
        return [by_name[n] for n in only]
    skip = set(exclude)
    return [f for f in by_name.values() if f.name not in skip and not _spec(f)["skip"] and f.init]


def _default(f: dataclasses.Field[Any], parent: Any = None) -> Any:
    """A field's default: the parent instance's value (a nested config's default), else the field's own."""
    if parent is not None:
        return getattr(parent, f.name)
    if f.default is not dataclasses.MISSING:
        return f.default
    return f.default_factory() if f.default_factory is not dataclasses.MISSING else None


def _nested(tp: Any) -> bool:
    return dataclasses.is_dataclass(tp) and isinstance(tp, type)


def _options(cls: type, only: Iterable[str] | None, exclude: Iterable[str], *, parent: Any = None, path: str = "",
             prefix: str = "", lead: str = "") -> list[tuple[str, str, dataclasses.Field[Any], Any, Any, str]]:
    """``(dotted name, option, field, type, default, help lead)`` of every option of ``cls``, nested configs
    flattened (module docstring)."""
    hints = typing.get_type_hints(cls)
    out = []
    for f in _fields(cls, only, exclude):
        spec = _spec(f)
        tp, _ = _unwrap_optional(hints[f.name])
        default = _default(f, parent)
        if _nested(tp):
            sub_lead = " ".join(t for t in (lead, spec["help"]) if t)
            out += _options(tp, spec["only"], spec["exclude"], parent=default, path=f"{path}{f.name}.",
                            prefix=prefix + spec["prefix"], lead=sub_lead)
            continue
        out.append((path + f.name, "--" + prefix + option_name(f)[2:], f, tp, default, lead))
    return out


def add_config_arguments(
    parser: argparse.ArgumentParser | argparse._ArgumentGroup,
    cls: type,
    *,
    only: Iterable[str] | None = None,
    exclude: Iterable[str] = (),
    unset_means: str | Mapping[str, str] | None = None,
) -> list[str]:
    """Add an option per field of the dataclass ``cls`` to ``parser`` (see the module docstring).

    Returns:
        The names of the fields added, dotted for nested configs (pass them to :func:`config_kwargs`).
    """
    names = []
    for name, flag, f, tp, default, lead in _options(cls, only, exclude):
        spec = _spec(f)
        if unset_means is not None:
            means = unset_means if isinstance(unset_means, str) else unset_means.get(name, "")
            default, suffix = None, f" (default: {means})" if means else ""
        elif default is None:
            suffix = ""
        elif tp is bool:
            suffix = f" (default: {flag if default else _negative(spec, flag)})"
        else:
            suffix = f" (default: {_shown(default, spec['sep'])})"
        text = " ".join(t for t in (lead, spec["help"] + suffix) if t.strip()).strip() or None
        kwargs: dict[str, Any] = {"dest": name, "default": default, "help": text}
        if spec["metavar"] is not None:
            kwargs["metavar"] = spec["metavar"]
        if tp is bool:
            negative = _negative(spec, flag)
            parser.add_argument(flag, negative, action=_BoolAction, negative=negative, **kwargs)
            names.append(name)
            continue
        origin, args = typing.get_origin(tp), typing.get_args(tp)
        if origin in (tuple, list):
            item_type, choices = _scalar(args[0] if args else str, f.name, spec["min"])
            if spec["type"] is not None:
                item_type = spec["type"]
            choices = tuple(spec["choices"]) if spec["choices"] is not None else choices
            if spec["sep"] is not None:
                kwargs["type"] = _split(spec["sep"], item_type, choices)
            else:
                kwargs["type"] = item_type
                kwargs["nargs"] = len(args) if (origin is tuple and args and args[-1] is not Ellipsis) else "+"
                if choices is not None:
                    kwargs["choices"] = choices
        else:
            value_type, choices = _scalar(tp, f.name, spec["min"])
            kwargs["type"] = spec["type"] or value_type
            choices = tuple(spec["choices"]) if spec["choices"] is not None else choices
            if choices is not None:
                kwargs["choices"] = choices
        if "." in name and "metavar" not in kwargs and "choices" not in kwargs:
            kwargs["metavar"] = flag[2:].replace("-", "_").upper()  # argparse would show the dotted dest
        # An ``X | None`` field defaults to None; argparse never produces it from a value.
        parser.add_argument(flag, **kwargs)
        names.append(name)
    return names


def _negative(spec: dict[str, Any], flag: str) -> str:
    return str(spec["negative_flag"] or "--no-" + flag[2:])


def config_kwargs(args: argparse.Namespace, names: Iterable[str], *, drop_none: bool = False,
                  cls: type | None = None) -> dict[str, Any]:
    """The parsed values of the fields ``names`` (tuple fields as tuples), keyed by field name.

    A dotted name (an option of a nested config) needs ``cls``: the nested config is its default in ``cls``
    with the parsed values replaced (``{"completion": CompleterConfig(meshing="hull", ...)}``).
    """
    out: dict[str, Any] = {}
    nested: dict[str, dict[str, Any]] = {}
    for name in names:
        value = getattr(args, name)
        if isinstance(value, list):
            value = tuple(value)
        if value is None and drop_none:
            continue
        if "." in name:
            head, rest = name.split(".", 1)
            nested.setdefault(head, {})[rest] = value
        else:
            out[name] = value
    if nested and cls is None:
        raise TypeError(f"config_kwargs needs cls for the nested options {sorted(nested)}")
    for head, values in nested.items():
        assert cls is not None
        by_name = {f.name: f for f in dataclasses.fields(cls)}
        out[head] = _replaced(_default(by_name[head]), values)
    return out


def _replaced(config: Any, values: Mapping[str, Any]) -> Any:
    """``config`` with the dotted ``values`` replaced, nested configs rebuilt (their checks run again)."""
    direct: dict[str, Any] = {}
    deeper: dict[str, dict[str, Any]] = {}
    for name, value in values.items():
        if "." in name:
            head, rest = name.split(".", 1)
            deeper.setdefault(head, {})[rest] = value
        else:
            direct[name] = value
    for head, sub in deeper.items():
        direct[head] = _replaced(getattr(config, head), sub)
    return dataclasses.replace(config, **direct)


def to_argv(config: Any, *, full: bool = False) -> list[str]:
    """The command-line options that give ``config``: parsing them with :func:`add_config_arguments` and
    :func:`config_kwargs` gives ``config`` back (a child process gets the settings it was meant to get).

    Only the options whose value differs from the default are written, unless ``full``.

    Raises:
        CoreppError: ``config`` differs from the defaults in a setting no option says (a skipped field, a
            None where the default is not None), named; it is never dropped from the command line silently.
    """
    cls = type(config)
    out: list[str] = []
    for name, flag, f, tp, default, _ in _options(cls, None, ()):
        value = config
        for part in name.split("."):
            value = getattr(value, part)
        if (value == default and not full) or value is None:
            continue
        spec = _spec(f)
        if tp is bool:
            out.append(flag if value else _negative(spec, flag))
        elif isinstance(value, (tuple, list)):
            items = [_text(v) for v in value]
            out += [flag, spec["sep"].join(items)] if spec["sep"] is not None else [flag, *items]
        else:
            out += [flag, _text(value)]
    parser = argparse.ArgumentParser(add_help=False)
    names = add_config_arguments(parser, cls)
    back = cls(**config_kwargs(parser.parse_args(out), names, cls=cls))
    unsaid = _differences(config, back)
    if unsaid:
        raise CoreppError(f"{', '.join(unsaid)}: no command-line option gives "
                          f"{'this setting' if len(unsaid) == 1 else 'these settings'} of {cls.__name__}")
    return out


def _differences(a: Any, b: Any, path: str = "") -> list[str]:
    """The dotted names of the fields where the configs ``a`` and ``b`` differ."""
    if not (dataclasses.is_dataclass(a) and dataclasses.is_dataclass(b)):
        return [] if a == b else [path.rstrip(".")]
    return [d for f in dataclasses.fields(a) for d in _differences(getattr(a, f.name), getattr(b, f.name),
                                                                   f"{path}{f.name}.")]


def _text(value: Any) -> str:
    """A value as an option's text that parses back to it (``repr`` keeps every bit of a float)."""
    return repr(value) if isinstance(value, float) else str(value)


def check_ranges(config: Any) -> None:
    """Raise CoreppError for the first field of ``config`` below its ``min`` (ints must be ints).

    Meant for ``__post_init__``: the message names the field (``chamfer_points must be an integer >= 1,
    got 0``), the way the parser names the option.
    """
    hints = typing.get_type_hints(type(config))
    for f in dataclasses.fields(config):
        minimum = _spec(f)["min"]
        if minimum is None:
            continue
        value = getattr(config, f.name)
        tp, optional = _unwrap_optional(hints[f.name])
        if value is None and optional:
            continue
        if typing.get_origin(tp) in (tuple, list):
            args = [a for a in typing.get_args(tp) if a is not Ellipsis]
            kinds, values = args or [float], list(value)
            kinds = kinds * len(values) if len(kinds) == 1 else kinds
        else:
            kinds, values = [tp], [value]
        for kind, v in zip(kinds, values):
            if kind is int:
                if isinstance(v, bool) or not isinstance(v, int) or v < minimum:
                    raise CoreppError(f"{f.name} must be an integer >= {minimum:g}, got {value!r}")
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not (math.isfinite(v) and v >= minimum):
                raise CoreppError(f"{f.name} must be a finite number >= {minimum:g}, got {value!r}")
