"""Typed configuration sections: a dataclass field declares its default, unit, meaning and range once.

A section is a frozen dataclass deriving from :class:`Section`; each field is
declared with :func:`param`::

    @dataclass(frozen=True, kw_only=True)
    class Run(Section):
        dt: float = param(1e-4, "control period", unit="s", gt=0, le=0.01)

The annotation gives the type, :func:`param` the range. Constructing a
section (directly, or by :func:`build` from a TOML table) coerces the values
to their type and checks them; the first failure raises :class:`ConfigError`
naming the field and the value, e.g. ``dt: must be <= 0.01, got 0.1``.
:func:`build` prefixes the path of the table, so a user reads
``run.dt: must be <= 0.01, got 0.1``; an unknown key gets a did-you-mean.

Supported field types: ``float`` (finite unless ``inf_ok``), ``int``,
``bool``, ``str``, ``typing.Literal[...]`` (choices), ``tuple[float, ...]``
(a non-empty vector), ``Matrix`` (rows of floats), a :class:`Section`
subclass (a sub-table), ``tuple[SomeSection, ...]`` (an array of tables) and
a *variant*: a sub-table whose section class is chosen by a sibling field
(``param(..., variants={"a": A, "b": B}, by="kind")``).

This module imports nothing of the project: every other package may use it.
"""
from __future__ import annotations

import dataclasses
import difflib
import math
import typing
from collections.abc import Mapping
from typing import Any, Literal, get_args, get_origin

import numpy as np

__all__ = ["ConfigError", "Section", "param", "section", "build", "to_dict", "Matrix", "field_docs"]

#: a matrix field: rows of floats (TOML: ``[[1.0, 0.0], [0.0, 1.0]]``)
Matrix = tuple[tuple[float, ...], ...]


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range.

    ``key`` is the dotted path of the offending key (``supervisor.p_lim``),
    ``problem`` what is wrong with it; ``str(error)`` is ``"key: problem"``.
    """

    def __init__(self, key: str, problem: str):
        super().__init__(f"{key}: {problem}" if key else problem)
        self.key, self.problem = key, problem

    def at(self, prefix: str) -> "ConfigError":
        """The same error one table further out (``prefix`` ends with a dot)."""
        return ConfigError(prefix + self.key if self.key else prefix.rstrip("."), self.problem)


def param(default: Any = dataclasses.MISSING, doc: str = "", *, unit: str = "", gt: float | None = None,
          ge: float | None = None, lt: float | None = None, le: float | None = None,
          inf_ok: bool = False, variants: dict | None = None, by: str | None = None) -> Any:
    """A configuration field: its default, meaning, unit and range (one place for each).

    Parameters
    ----------
    default : the default value (a :class:`Section` class for a sub-table).
    doc : one line saying what the key means.
    unit : SI unit of the value ("" for none).
    gt, ge, lt, le : bounds (strictly greater, greater or equal, ...).
    inf_ok : a float may be infinite (``inf``: e.g. "no limit"; ``-inf`` where the bounds let it:
        e.g. "off" for a lower limit).
    variants, by : for a variant field, the section class of each value of
        the sibling field ``by``.
    """
    meta = {"doc": doc, "unit": unit, "gt": gt, "ge": ge, "lt": lt, "le": le, "inf_ok": inf_ok,
            "variants": variants, "by": by}
    if isinstance(default, type) and issubclass(default, Section):
        return dataclasses.field(default_factory=default, metadata=meta)
    if variants is not None:
        return dataclasses.field(default=None, metadata=meta)
    if isinstance(default, (list, dict, set)):
        raise TypeError("mutable defaults: use a tuple")
    return dataclasses.field(default=default, metadata=meta)


def section(cls: type, doc: str = "") -> Any:
    """A sub-table field whose default is ``cls()``."""
    return param(cls, doc)


def _bounds(meta: Mapping, v: float) -> str | None:
    for key, ok, word in (("gt", lambda b: v > b, ">"), ("ge", lambda b: v >= b, ">="),
                          ("lt", lambda b: v < b, "<"), ("le", lambda b: v <= b, "<=")):
        b = meta.get(key)
        if b is not None and not ok(b):
            lo = meta.get("gt") if meta.get("gt") is not None else meta.get("ge")
            hi = meta.get("lt") if meta.get("lt") is not None else meta.get("le")
            if lo is not None and hi is not None:
                left = "(" if meta.get("gt") is not None else "["
                right = ")" if meta.get("lt") is not None else "]"
                return f"must be in {left}{lo:g}, {hi:g}{right}, got {v!r}"
            return f"must be {word} {b:g}, got {v!r}"
    return None


def _real(v: Any, inf_ok: bool) -> float:
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, float, np.integer, np.floating)):
        raise ConfigError("", f"must be a real number, got {v!r}")
    x = float(v)
    if math.isnan(x) or (math.isinf(x) and not inf_ok):
        raise ConfigError("", f"must be finite, got {v!r}")
    return x


def _coerce(tp: Any, meta: Mapping, v: Any, owner: Any) -> Any:
    """``v`` converted to the field type ``tp``, or ConfigError("", problem)."""
    origin, args = get_origin(tp), get_args(tp)
    if tp is float:
        x = _real(v, meta.get("inf_ok", False))
        problem = _bounds(meta, x)
        if problem:
            raise ConfigError("", problem)
        return x
    if tp is int:
        if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
            raise ConfigError("", f"must be an integer, got {v!r}")
        problem = _bounds(meta, int(v))
        if problem:
            raise ConfigError("", problem)
        return int(v)
    if tp is bool:
        if not isinstance(v, (bool, np.bool_)):
            raise ConfigError("", f"must be true or false, got {v!r}")
        return bool(v)
    if tp is str:
        if not isinstance(v, str):
            raise ConfigError("", f"must be a string, got {v!r}")
        return v
    if origin is Literal:
        if v not in args:
            raise ConfigError("", f"must be one of {list(args)}, got {v!r}")
        return v
    if isinstance(tp, type) and issubclass(tp, Section):
        if isinstance(v, tp):
            return v
        return build(tp, v, "")
    if origin is tuple and len(args) == 2 and args[1] is Ellipsis:
        inner = args[0]
        if not isinstance(v, (list, tuple, np.ndarray)):
            raise ConfigError("", f"must be a list, got {v!r}")
        if isinstance(inner, type) and issubclass(inner, Section):
            out = []
            for i, e in enumerate(v):
                try:
                    out.append(e if isinstance(e, inner) else build(inner, e, ""))
                except ConfigError as err:
                    raise err.at(f"[{i}].") if err.key else ConfigError(f"[{i}]", err.problem) from None
            return tuple(out)
        if inner is float:
            if len(v) == 0:
                raise ConfigError("", f"must be a non-empty list of numbers, got {list(v)!r}")
            out = []
            for i, x in enumerate(v):
                try:
                    out.append(_coerce(float, meta, x, owner))
                except ConfigError as err:
                    raise ConfigError(f"[{i}]", err.problem) from None
            return tuple(out)
        if get_origin(inner) is tuple:                                  # a matrix
            if any(not isinstance(r, (list, tuple, np.ndarray)) for r in v):
                raise ConfigError("", f"must be a list of rows (list of lists of numbers), got {v!r}")
            rows = []
            for i, r in enumerate(v):
                row = []
                for j, x in enumerate(r):
                    try:
                        row.append(_real(x, False))
                    except ConfigError as err:
                        raise ConfigError(f"[{i}][{j}]", err.problem) from None
                rows.append(tuple(row))
            if rows and len({len(r) for r in rows}) != 1:
                raise ConfigError("", f"rows must have equal length, got lengths {[len(r) for r in rows]}")
            return tuple(rows)
    raise TypeError(f"unsupported configuration field type {tp!r}")


_HINTS: dict[type, dict[str, Any]] = {}


def _hints(cls: type) -> dict[str, Any]:
    h = _HINTS.get(cls)
    if h is None:
        h = _HINTS[cls] = typing.get_type_hints(cls)
    return h


class Section:
    """Base of the configuration sections: coerces and range-checks every field on construction.

    Subclasses are ``@dataclass(frozen=True, kw_only=True)`` with fields
    declared by :func:`param`; a subclass may add cross-field checks in
    :meth:`check` (raise :class:`ConfigError` with the field's name as key).
    """

    def __post_init__(self) -> None:
        hints = _hints(type(self))
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            meta = f.metadata
            if meta.get("variants"):
                kind = getattr(self, meta["by"])
                cls = meta["variants"][kind]
                if v is None:
                    v = cls()
                elif not isinstance(v, cls):
                    if isinstance(v, Section):
                        raise ConfigError(f.name, f"{type(v).__name__} does not fit {meta['by']} = {kind!r}")
                    try:
                        v = build(cls, v, "")
                    except ConfigError as err:
                        if err.problem.startswith("unknown key"):
                            err = ConfigError(err.key, f"{err.problem} for {meta['by']} = {kind!r}")
                        raise err.at(f.name + ".") from None
            else:
                try:
                    v = _coerce(hints[f.name], meta, v, self)
                except ConfigError as err:
                    raise (ConfigError(f.name + err.key if err.key.startswith("[") else
                                       f"{f.name}.{err.key}" if err.key else f.name, err.problem)) from None
            object.__setattr__(self, f.name, v)
        self.check()

    def check(self) -> None:
        """Cross-field checks of the section (none by default)."""


def build(cls: type, data: Any, prefix: str = "") -> Any:
    """A section ``cls`` from a TOML table; errors name the key under ``prefix`` (e.g. ``"rig."``).

    Unknown keys raise :class:`ConfigError` with a did-you-mean or the list
    of known keys; missing keys take their defaults.
    """
    if isinstance(data, cls):
        return data
    if not isinstance(data, Mapping):
        raise ConfigError(prefix.rstrip("."), f"must be a table, got {data!r}")
    names = [f.name for f in dataclasses.fields(cls) if f.init]
    for k in data:
        if k not in names:
            hint = difflib.get_close_matches(str(k), names, n=1)
            more = f" (did you mean '{prefix}{hint[0]}'?)" if hint else f" (known: {', '.join(names)})"
            raise ConfigError(f"{prefix}{k}", f"unknown key{more}")
    hints = _hints(cls)
    kwargs = {}
    for f in dataclasses.fields(cls):
        if f.name not in data:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise ConfigError(f"{prefix}{f.name}", "missing")
            continue
        v = data[f.name]
        tp = hints[f.name]
        if isinstance(tp, type) and issubclass(tp, Section):
            v = build(tp, v, f"{prefix}{f.name}.")        # nested tables report their own full path
        kwargs[f.name] = v
    try:
        return cls(**kwargs)
    except ConfigError as err:
        raise err.at(prefix) if prefix else err from None


def to_dict(obj: Any) -> Any:
    """A section as plain TOML-able data (tables, lists, numbers, strings)."""
    if isinstance(obj, Section):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_dict(obj.tolist())
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def field_docs(cls: type, prefix: str = "") -> list[tuple[str, str, str, str]]:
    """``(key, default, unit, doc)`` of every key of ``cls`` and its sub-tables, for documentation."""
    out = []
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        tp = hints[f.name]
        if isinstance(tp, type) and issubclass(tp, Section):
            out += field_docs(tp, f"{prefix}{f.name}.")
            continue
        default = f.default if f.default is not dataclasses.MISSING else ""
        out.append((prefix + f.name, repr(default), f.metadata.get("unit", ""), f.metadata.get("doc", "")))
    return out
