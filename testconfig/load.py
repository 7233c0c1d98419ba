"""Reading a test's configuration: TOML file, ``--set KEY=VALUE`` overrides, validation, writing it back.

:func:`load_config` merges, in order, an experiment's own base table, the
file and the overrides, then builds the typed :class:`~testconfig.schema.TestConfig`
(every key checked, see :mod:`testconfig.spec`). An unknown key, a wrong type
or an out-of-range value raises :class:`~testconfig.spec.ConfigError` whose
message is one line naming the key, e.g. ``supervisor.p_lim: must be < 0, got 0.5``.
"""
from __future__ import annotations

import copy
import hashlib
import json
import math
import pathlib
import tomllib
from typing import Any

import tomli_w

from testconfig.schema import TestConfig, parse_hil_url
from testconfig.spec import ConfigError, build, to_dict

__all__ = ["hil_overrides", "load_config", "loads_config", "parse_override", "apply_overrides", "dump_toml", "config_hash", "replace", "as_dict"]


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``KEY=VALUE``: the value is read as TOML (``1e-3``, ``true``, ``[1, 2]``), else as a string."""
    if "=" not in text:
        raise ConfigError("", f"--set {text!r}: expected KEY=VALUE")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise ConfigError("", f"--set {text!r}: bad key {key!r}")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw.strip()
    return key.split("."), value


def _nest(parts: list[str], value: Any) -> dict:
    d: dict = {}
    cur = d
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = value
    return d


def _deep_update(base: dict, new: dict) -> None:
    for k, v in new.items():
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            _deep_update(base[k], v)
        else:
            base[k] = v


def apply_overrides(raw: dict, overrides: list[str] | tuple = ()) -> dict:
    """``raw`` (a plain table, changed in place) with ``KEY=VALUE`` strings applied in order."""
    for text in overrides:
        parts, value = parse_override(text)
        _deep_update(raw, _nest(parts, value))
    return raw


def hil_overrides(url: str | None) -> list[str]:
    """``--hil URL`` as the ``--set`` strings it stands for (``[]`` without one).

    Raises :class:`ConfigError` (key ``--hil``) when ``url`` is not ``udp://HOST:PORT[?KEY=VALUE&...]``;
    the link options themselves are checked with the configuration (``rig.url``).
    """
    if url is None:
        return []
    try:
        parse_hil_url(url)
    except ValueError:
        raise ConfigError("--hil", f"expected udp://HOST:PORT, got {url!r}") from None
    return ['rig.kind="udp"', f'rig.url="{url}"']


def load_config(path: str | pathlib.Path | None = None, overrides: list[str] | tuple = (),
                base: dict | None = None) -> TestConfig:
    """Read a TOML file (optional), apply ``base`` then the file then ``--set`` overrides, validate.

    Parameters
    ----------
    path : path of the TOML file, or None for the defaults alone.
    overrides : ``KEY=VALUE`` strings, applied in order.
    base : a partial configuration applied under the file (an experiment's own defaults).

    Raises
    ------
    ConfigError
        naming the first offending key (or the file).
    """
    raw: dict = copy.deepcopy(base) if base else {}
    if path is not None:
        p = pathlib.Path(path)
        if not p.is_file():
            raise ConfigError("", f"--config {path}: no such file")
        try:
            _deep_update(raw, tomllib.loads(p.read_text()))
        except tomllib.TOMLDecodeError as e:
            raise ConfigError("", f"--config {path}: not valid TOML: {e}") from None
    apply_overrides(raw, overrides)
    return build(TestConfig, raw)


def loads_config(text: str | bytes) -> TestConfig:
    """A configuration from TOML text (e.g. the ``config.toml`` a run log carries)."""
    if isinstance(text, bytes):
        text = text.decode()
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError("", f"not valid TOML: {e}") from None
    return build(TestConfig, raw)


def as_dict(cfg: TestConfig) -> dict:
    """The configuration as plain tables (what :func:`dump_toml` writes)."""
    return to_dict(cfg)


def replace(cfg: TestConfig, *overrides: str, **values: Any) -> TestConfig:
    """A copy of ``cfg`` with ``KEY=VALUE`` strings and ``{"section.key": value}`` applied, validated again."""
    raw = to_dict(cfg)
    apply_overrides(raw, overrides)
    for key, value in values.items():
        _deep_update(raw, _nest(key.split("."), value))
    return build(TestConfig, raw)


def _tomlable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _tomlable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_tomlable(v) for v in obj]
    return obj


def dump_toml(cfg: TestConfig) -> str:
    """The configuration as TOML text (for the log and for re-running a run)."""
    return tomli_w.dumps(_tomlable(to_dict(cfg)))


def _canonical(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return repr(obj)
    if isinstance(obj, dict):
        return {k: _canonical(v) for k, v in sorted(obj.items())}
    if isinstance(obj, (list, tuple)):
        return [_canonical(v) for v in obj]
    return obj


def config_hash(cfg: TestConfig, exclude: tuple[str, ...] = ("run.name",)) -> str:
    """A stable SHA-256 (hex) of the configuration's values; keys in ``exclude`` do not count."""
    d = to_dict(cfg)
    for key in exclude:
        *head, last = key.split(".")
        t = d
        for h in head:
            t = t.get(h, {})
        t.pop(last, None)
    text = json.dumps(_canonical(d), sort_keys=True, separators=(",", ":"))
    return hashlib.sha256(text.encode()).hexdigest()
