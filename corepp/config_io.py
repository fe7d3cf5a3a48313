"""Config dataclasses to and from plain dicts (weights manifests, checkpoints, result folders): one strict reader.

Every config that is written to disk is read back by :func:`from_dict`, so a manifest from another version
of corepp, a typo in a hand-edited file or a truncated document fails with one line naming the key and the
file, instead of silently running with a default the file never asked for.

API:
    :class:`DictConfig`
        Mixin for a config dataclass: ``config.to_dict()`` and ``Cls.from_dict(data, path=...)``, which
        call the two functions below. Its ``MIGRATIONS`` class variable lists how older files are read.
    :func:`to_dict` ``(config) -> dict``
        JSON-shaped: nested dataclasses become dicts, tuples become lists, paths become strings.
    :func:`from_dict` ``(cls, data, *, path=None, migrations=None) -> cls``
        The inverse, strict:

        - an unknown key is an error (naming it, dotted for nested configs: ``demo.tubers``, and ``path``);
        - a missing key takes the field's default where the field has one, and is an error where it has none;
        - nested dataclass fields are read recursively; tuple fields accept JSON lists; ``X | None`` accepts
          null; ``Literal`` fields must hold one of their values; ``int``/``float``/``bool``/``str``/``Path``
          fields must hold that kind of value (an ``int`` where a ``float`` is expected is fine);
        - range checks stay in the dataclass's ``__post_init__``; its CoreppError is re-raised naming ``path``.
    :class:`Added` ``(key, value, why)``
        A migration: ``key`` was added to the config after files were written without it; such files are
        read with ``value`` (what they were made with), not the field's default.
    :class:`Moved` ``(key, to, why)``
        A migration: the setting ``key`` moved to the dotted place ``to`` (into a nested config).

Backward compatibility is only ever an explicit migration, applied to the raw dict before the strict read
(a migration is any ``dict -> dict`` callable; the ``why`` of each is its documentation), never a reader
that tolerates whatever it finds. Example (:class:`corepp.preprocess.PreprocessConfig`)::

    @dataclass(frozen=True)
    class PreprocessConfig(DictConfig):
        MIGRATIONS: ClassVar[tuple[Migration, ...]] = (
            Added("reference_depth_mm", None, why="encoders trained before metric resampling saw the camera's pixels"),
        )
        ...
"""

from __future__ import annotations

import dataclasses
import types
import typing
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar, TypeVar, Union

from corepp.errors import CoreppError

__all__ = ["DictConfig", "Added", "Moved", "Migration", "to_dict", "from_dict"]

T = TypeVar("T")
#: A migration turns a stored dict of an older version into the current form (see the module docstring).
Migration = Callable[[dict[str, Any]], dict[str, Any]]


@dataclasses.dataclass(frozen=True)
class Added:
    """A key added to a config after files were written without it: they are read with ``value``.

    Attributes:
        key: The field's name.
        value: What files without the key were made with (often not the field's current default).
        why: Why the old value differs: the migration's documentation, shown nowhere else.
    """

    key: str
    value: Any
    why: str

    def __call__(self, doc: dict[str, Any]) -> dict[str, Any]:
        return doc if self.key in doc else {**doc, self.key: self.value}


@dataclasses.dataclass(frozen=True)
class Moved:
    """A setting that moved into a nested config after files were written with it at the top: files with
    ``key`` are read with its value at ``to`` (dotted, ``"completion.cloud_fit.seed"``).

    Attributes:
        key: The old top-level key.
        to: Its dotted place now.
        why: Why it moved: the migration's documentation.
    """

    key: str
    to: str
    why: str

    def __call__(self, doc: dict[str, Any]) -> dict[str, Any]:
        if self.key not in doc:
            return doc
        out = dict(doc)
        value = out.pop(self.key)
        *parents, leaf = self.to.split(".")
        node = out
        for name in parents:
            child = node.get(name)
            node[name] = dict(child) if isinstance(child, Mapping) else {}
            node = node[name]
        node.setdefault(leaf, value)
        return out


def to_dict(config: Any) -> dict[str, Any]:
    """The JSON-shaped dict of a config dataclass (nested dataclasses and tuples included)."""
    if not dataclasses.is_dataclass(config) or isinstance(config, type):
        raise TypeError(f"to_dict expects a dataclass instance, got {type(config).__name__}")
    out = _plain(config)
    assert isinstance(out, dict)
    return out


def _plain(value: Any) -> Any:
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, Path):
        return str(value)
    return value


def from_dict(cls: type[T], data: object, *, path: str | Path | None = None,
              migrations: Sequence[Migration] | None = None) -> T:
    """Read a ``cls`` from the dict ``to_dict`` wrote (rules in the module docstring).

    Args:
        cls: The config dataclass.
        data: The stored dict (parsed JSON).
        path: The file it came from, named in every error.
        migrations: Applied in order before reading; None = ``cls.MIGRATIONS`` (empty when not defined).

    Raises:
        CoreppError: Not a dict, an unknown or missing key, a value of the wrong kind, or a value the config
            itself refuses.
    """
    return _read(cls, data, path=path, prefix="", migrations=migrations)


def _read(cls: type[T], data: object, *, path: str | Path | None, prefix: str,
          migrations: Sequence[Migration] | None) -> T:
    name = prefix.rstrip(".") or cls.__name__
    if not isinstance(data, Mapping):
        raise CoreppError(f"{name}: expected a JSON object of {cls.__name__} settings, got "
                          f"{type(data).__name__}", path=path)
    doc = dict(data)
    for migrate in (getattr(cls, "MIGRATIONS", ()) if migrations is None else migrations):
        doc = migrate(doc)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = [k for k in doc if k not in fields]
    if unknown:
        keys = ", ".join(repr(prefix + str(k)) for k in unknown)
        raise CoreppError(f"unknown {_what(cls)} setting{'s' if len(unknown) > 1 else ''} {keys} (written by "
                          f"another version of corepp? known: {', '.join(fields)})", path=path)
    kwargs: dict[str, Any] = {}
    for key, f in fields.items():
        if key not in doc:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise CoreppError(f"{_what(cls)} setting {prefix + key!r} is missing (it has no default)",
                                  path=path)
            continue
        kwargs[key] = _value(hints[key], doc[key], path=path, key=prefix + key)
    try:
        return cls(**kwargs)
    except CoreppError as err:
        if path is None or err.path is not None:
            raise
        raise CoreppError(err.problem, path=path) from err


def _what(cls: type) -> str:
    """How errors name a config: its ``WHAT`` (``"preprocessing"``) or its class name."""
    return str(getattr(cls, "WHAT", "") or cls.__name__)


def _value(tp: Any, value: Any, *, path: str | Path | None, key: str) -> Any:
    """``value`` read as type ``tp`` (see the module docstring for what is converted and what is checked)."""
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is Union or (hasattr(types, "UnionType") and isinstance(tp, types.UnionType)):
        if value is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        errors = []
        for option in options:
            try:
                return _value(option, value, path=path, key=key)
            except CoreppError as err:
                errors.append(err)
        raise errors[0]
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _read(tp, value, path=path, prefix=key + ".", migrations=None)
    if origin is typing.Literal:
        if value not in args:
            raise CoreppError(f"{key}: {value!r} is not one of {', '.join(map(repr, args))}", path=path)
        return value
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise CoreppError(f"{key}: expected a list, got {value!r}", path=path)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise CoreppError(f"{key}: expected {len(args)} values, got {len(value)}", path=path)
            items = [_value(a, v, path=path, key=key) for a, v in zip(args, value)]
        else:
            item = args[0] if args else Any
            items = [_value(item, v, path=path, key=key) for v in value]
        return tuple(items) if origin is tuple else items
    if tp is bool:
        if not isinstance(value, bool):
            raise CoreppError(f"{key}: expected true or false, got {value!r}", path=path)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise CoreppError(f"{key}: expected an integer, got {value!r}", path=path)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise CoreppError(f"{key}: expected a number, got {value!r}", path=path)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise CoreppError(f"{key}: expected a string, got {value!r}", path=path)
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            raise CoreppError(f"{key}: expected a path, got {value!r}", path=path)
        return Path(value)
    return value  # Any, dicts, numpy values: as stored; __post_init__ checks what matters


class DictConfig:
    """Mixin of the config dataclasses that are stored: ``to_dict`` / ``from_dict`` (see the module docstring).

    ``MIGRATIONS`` lists, oldest first, how files written by older versions are read (:class:`Added`).
    """

    MIGRATIONS: ClassVar[tuple[Migration, ...]] = ()
    #: How errors name this config ("unknown preprocessing setting 'gamma'"); empty = the class name.
    WHAT: ClassVar[str] = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-shaped dict of every field (:func:`to_dict`)."""
        return to_dict(self)

    @classmethod
    def from_dict(cls: type[T], data: object, *, path: str | Path | None = None) -> T:
        """The strict inverse of :meth:`to_dict` (:func:`from_dict`); errors name ``path``."""
        return from_dict(cls, data, path=path)
