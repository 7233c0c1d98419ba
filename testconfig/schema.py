"""Experiment configuration: TOML files, ``--set KEY=VALUE`` overrides, validation.

Every experiment is described by a TOML file. :func:`load_config` merges, in
order, the schema defaults, the file and the overrides, then validates the
result against :data:`SCHEMA` before anything runs. An unknown key, a wrong
type or an out-of-range value raises :class:`ConfigError` whose message names
the key, e.g. ``supervisor.p_lim: must be < 0, got 0.5``. The experiment
scripts print that one line and exit with status 2.

All values are SI (m, N, s, kg); keys with a unit suffix (``_hz``, ``_s``,
``_m``, ``_n``) state it.
"""
from __future__ import annotations

import copy
import difflib
import math
import pathlib
import tomllib
from dataclasses import dataclass
from typing import Any, Callable

import numpy as np
import tomli_w

__all__ = ["ConfigError", "SCHEMA", "load_config", "validate", "parse_override", "dump_toml",
           "Key", "defaults"]


class ConfigError(ValueError):
    """A configuration value is missing, unknown, of the wrong type or out of range."""


@dataclass(frozen=True)
class Key:
    """One configuration key: its type, default, check and meaning."""

    kind: str                     # float | int | bool | str | floats | matrix | table | events
    default: Any
    doc: str = ""
    check: Callable[[Any], str | None] | None = None   # returns an error text or None
    choices: tuple = ()


def _ge(lo):
    return lambda v: None if v >= lo else f"must be >= {lo}, got {v!r}"


def _gt(lo):
    return lambda v: None if v > lo else f"must be > {lo}, got {v!r}"


def _lt(hi):
    return lambda v: None if v < hi else f"must be < {hi}, got {v!r}"


def _unit():
    return lambda v: None if 0.0 <= v <= 1.0 else f"must be in [0, 1], got {v!r}"


def _range(lo, hi):
    return lambda v: None if lo < v <= hi else f"must be in ({lo}, {hi}], got {v!r}"


_SENSOR = {
    "noise_std": Key("float", 0.0, "white noise standard deviation (unit of the quantity)", _ge(0)),
    "resolution": Key("float", 0.0, "quantization step (0: continuous)", _ge(0)),
    "offset": Key("float", 0.0, "constant offset"),
    "bandwidth_hz": Key("float", 0.0, "first-order bandwidth [Hz] (0: infinite)", _ge(0)),
    "delay_s": Key("float", 0.0, "transport delay [s], whole samples", _ge(0)),
}

INF = math.inf

SCHEMA: dict[str, Any] = {
    "run": {
        "name": Key("str", "run", "name of the run (file names)"),
        "dt": Key("float", 1e-4, "control period [s]", _range(0, 0.01)),
        "duration_s": Key("float", 30.0, "length of the adaptation phase [s]", _gt(0)),
        "seed": Key("int", 0, "seed of every random source of the run", _ge(0)),
        "divergence_gap_m": Key("float", 0.05, "|gap| above which the run is stopped as diverged [m]", _gt(0)),
    },
    "rig": {
        "model": Key("str", "numerical_case", "models_mjcf assembly name or path of an MJCF file"),
        "drive": Key("str", "direct", "drive model", choices=("direct", "cascaded")),
        "drive_params": Key("table", {}, "keyword parameters of the drive (see rig_sim/drive.py)"),
        "sensors": {"force": dict(_SENSOR), "position": dict(_SENSOR)},
        "limits": {
            "position_m": Key("float", INF, "|y_exp| the rig never exceeds: demand clipped, interlock beyond [m]", _gt(0)),
            "force_n": Key("float", INF, "|lambda| interlock [N]", _gt(0)),
            "velocity_m_s": Key("float", INF, "|rod velocity| interlock [m/s]", _gt(0)),
        },
        "events": Key("events", [], "scenario events: [[rig.events]] t_s, target, value"),
    },
    "virtual": {
        "M": Key("matrix", [[0.1]], "mass matrix [kg]"),
        "D": Key("matrix", [[0.05]], "damping matrix [N s/m]"),
        "K": Key("matrix", [[1000.0]], "stiffness matrix [N/m]"),
        "G": Key("matrix", [[1.0]], "interface map (n_iface x n_dof) [-]"),
    },
    "excitation": {
        "amplitude_n": Key("floats", [10.0], "harmonic force amplitude per virtual DOF [N]"),
        "frequency_hz": Key("float", 50.0, "excitation frequency Omega_0 / 2 pi [Hz]", _gt(0)),
        "ramp_s": Key("float", 0.0, "linear ramp-up of the excitation [s]", _ge(0)),
    },
    "identification": {
        "source": Key("str", "identify", "where P_gu comes from", choices=("identify", "file", "config")),
        "file": Key("str", "", "P_gu JSON or an earlier run's MCAP (source = 'file')"),
        "p_gu": Key("matrix", [], "P_gu given directly (source = 'config')"),
        "amplitude_m": Key("float", 1e-3, "probe amplitude of the actuator demand [m]", _gt(0)),
        "settle_s": Key("float", 30.0, "settling time before recording, per input [s]", _ge(0)),
        "record_s": Key("float", 20.0, "recording time, per input [s]", _gt(0)),
    },
    "adaptation": {
        "n_harmonics": Key("int", 1, "harmonics in the basis, Omega_k = k Omega_0", _ge(1)),
        "mu_init": Key("float", 10.0, "initial normalized adaptation gain [1/s]", _gt(0)),
        "hold_after_glitch_s": Key("float", 0.0, "after a glitch of the link (rig samples without a measurement, "
                                   "a target that held its demand) hold theta, a_mu and a_gamma this long [s] "
                                   "(0: never, the paper's algorithm)", _ge(0)),
        "hold_share_max": Key("float", 0.5, "largest long-run share of held ticks, in [0, 1)",
                              lambda v: None if 0.0 <= v < 1.0 else f"must be in [0, 1), got {v!r}"),
    },
    "supervisor": {
        "enabled": Key("bool", True, "power-flow supervision (Algorithm 1) on/off"),
        "da_mu_down": Key("float", 0.001, "step size of a_mu on a violation", _unit()),
        "b_mu": Key("float", 10.0, "exponent b_mu (Eq. 14)", _gt(0)),
        "da_gamma_up": Key("float", 0.01, "step size of a_gamma up on a violation", _unit()),
        "da_gamma_down": Key("float", 0.001, "step size of a_gamma down when passive", _unit()),
        "gamma_max": Key("float", 1.0, "maximum regularization factor", _ge(0)),
        "b_gamma": Key("float", 2.0, "exponent b_gamma >= 1 (Eq. 15)", _ge(1)),
        "p_lim": Key("float", -1.0, "power-generation limit P_lim < 0 [W]", _lt(0)),
    },
    "peak_filter": {
        "enabled": Key("bool", True, "peak filter at the actuator input (section 4)"),
        "q": Key("float", 10.0, "quality factor of each band", _gt(0)),
    },
    "gap_rate": {
        "cutoff_hz": Key("float", 0.0, "low-pass on the differentiated gap [Hz] (0: none)", _ge(0)),
    },
    "safety": {
        "position_m": Key("float", INF, "host interlock on |y_exp| [m]", _gt(0)),
        "force_n": Key("float", INF, "host interlock on |lambda| [N]", _gt(0)),
        "velocity_m_s": Key("float", INF, "host interlock on |gap_rate| and rod speed estimate [m/s]", _gt(0)),
        "energy_out_j": Key("float", INF, "host interlock on the energy the transfer system puts out, -E_in [J]", _gt(0)),
    },
    "realtime": {
        "spin_s": Key("float", 200e-6, "spin this long before each deadline [s]", _ge(0)),
        "max_consecutive_overruns": Key("int", 50, "stop safely after this many late ticks in a row", _ge(1)),
    },
    "log": {
        "enabled": Key("bool", True, "write the MCAP log"),
    },
}


def defaults(schema: dict | None = None) -> dict:
    """The configuration made of the schema's defaults."""
    schema = SCHEMA if schema is None else schema
    out = {}
    for k, v in schema.items():
        out[k] = defaults(v) if isinstance(v, dict) else copy.deepcopy(v.default)
    return out


def _merge(base: dict, new: dict, schema: dict, prefix: str) -> None:
    for k, v in new.items():
        path = f"{prefix}{k}"
        if k not in schema:
            hint = difflib.get_close_matches(k, list(schema), n=1)
            more = f" (did you mean '{prefix}{hint[0]}'?)" if hint else f" (known: {', '.join(schema)})"
            raise ConfigError(f"{path}: unknown key{more}")
        spec = schema[k]
        if isinstance(spec, dict):
            if not isinstance(v, dict):
                raise ConfigError(f"{path}: must be a table, got {v!r}")
            _merge(base.setdefault(k, {}), v, spec, path + ".")
        else:
            base[k] = v


def _number(path: str, v: Any, integer: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        raise ConfigError(f"{path}: must be {'an integer' if integer else 'a number'}, got {v!r}")
    if integer and not isinstance(v, int):
        raise ConfigError(f"{path}: must be an integer, got {v!r}")
    if not math.isfinite(v) and not (v == INF):
        raise ConfigError(f"{path}: must be a finite number, got {v!r}")
    if v == -INF:
        raise ConfigError(f"{path}: must be a finite number, got {v!r}")
    return v


def _check_value(path: str, spec: Key, v: Any) -> Any:
    kind = spec.kind
    if kind == "float":
        v = float(_number(path, v))
    elif kind == "int":
        v = _number(path, v, integer=True)
    elif kind == "bool":
        if not isinstance(v, bool):
            raise ConfigError(f"{path}: must be true or false, got {v!r}")
    elif kind == "str":
        if not isinstance(v, str):
            raise ConfigError(f"{path}: must be a string, got {v!r}")
        if spec.choices and v not in spec.choices:
            raise ConfigError(f"{path}: must be one of {list(spec.choices)}, got {v!r}")
    elif kind == "floats":
        if not isinstance(v, list) or not v:
            raise ConfigError(f"{path}: must be a non-empty list of numbers, got {v!r}")
        v = [float(_number(f"{path}[{i}]", x)) for i, x in enumerate(v)]
        bad = [x for x in v if not math.isfinite(x)]
        if bad:
            raise ConfigError(f"{path}: must be finite, got {bad[0]!r}")
    elif kind == "matrix":
        if not isinstance(v, list) or any(not isinstance(r, list) for r in v):
            raise ConfigError(f"{path}: must be a list of rows (list of lists of numbers), got {v!r}")
        rows = [[float(_number(f"{path}[{i}][{j}]", x)) for j, x in enumerate(r)] for i, r in enumerate(v)]
        if rows and len({len(r) for r in rows}) != 1:
            raise ConfigError(f"{path}: rows must have equal length, got lengths {[len(r) for r in rows]}")
        if any(not math.isfinite(x) for r in rows for x in r):
            raise ConfigError(f"{path}: must be finite")
        v = rows
    elif kind == "table":
        if not isinstance(v, dict):
            raise ConfigError(f"{path}: must be a table, got {v!r}")
    elif kind == "events":
        if not isinstance(v, list):
            raise ConfigError(f"{path}: must be an array of tables [[{path}]], got {v!r}")
        out = []
        for i, e in enumerate(v):
            p = f"{path}[{i}]"
            if not isinstance(e, dict):
                raise ConfigError(f"{p}: must be a table with t_s, target, value")
            unknown = set(e) - {"t_s", "target", "value"}
            if unknown:
                raise ConfigError(f"{p}.{sorted(unknown)[0]}: unknown key (known: t_s, target, value)")
            for req in ("t_s", "target", "value"):
                if req not in e:
                    raise ConfigError(f"{p}.{req}: missing")
            t = float(_number(f"{p}.t_s", e["t_s"]))
            if not (t >= 0 and math.isfinite(t)):
                raise ConfigError(f"{p}.t_s: must be a finite time >= 0, got {t!r}")
            if not isinstance(e["target"], str) or e["target"].count(".") < 1:
                raise ConfigError(f"{p}.target: must be 'kind.name.param' or 'drive.param', got {e['target']!r}")
            val = float(_number(f"{p}.value", e["value"]))
            if not math.isfinite(val):
                raise ConfigError(f"{p}.value: must be finite, got {val!r}")
            out.append({"t_s": t, "target": e["target"], "value": val})
        v = sorted(out, key=lambda e: e["t_s"])
    if spec.check is not None and kind in ("float", "int"):
        msg = spec.check(v)
        if msg:
            raise ConfigError(f"{path}: {msg}")
    return v


def _validate_tree(cfg: dict, schema: dict, prefix: str) -> None:
    for k, spec in schema.items():
        path = f"{prefix}{k}"
        if isinstance(spec, dict):
            _validate_tree(cfg[k], spec, path + ".")
        else:
            cfg[k] = _check_value(path, spec, cfg[k])


def _validate_cross(cfg: dict) -> None:
    v = cfg["virtual"]
    M, D, K, G = (np.asarray(v[n], dtype=float) for n in "MDKG")
    n = M.shape[0] if M.ndim == 2 else 0
    for name, A in (("M", M), ("D", D), ("K", K)):
        if A.ndim != 2 or A.shape != (n, n) or n == 0:
            raise ConfigError(f"virtual.{name}: must be a square {n}x{n} matrix, got shape {A.shape}")
    if not np.allclose(M, M.T) or np.any(np.linalg.eigvalsh(0.5 * (M + M.T)) <= 0):
        raise ConfigError(f"virtual.M: must be symmetric positive definite (masses > 0), got {v['M']!r}")
    if np.any(np.linalg.eigvalsh(0.5 * (D + D.T)) < -1e-12):
        raise ConfigError(f"virtual.D: must be positive semi-definite (damping >= 0), got {v['D']!r}")
    if np.any(np.linalg.eigvalsh(0.5 * (K + K.T)) < -1e-12):
        raise ConfigError(f"virtual.K: must be positive semi-definite (stiffness >= 0), got {v['K']!r}")
    if G.ndim != 2 or G.shape[1] != n:
        raise ConfigError(f"virtual.G: must be n_iface x {n}, got shape {G.shape}")
    if len(cfg["excitation"]["amplitude_n"]) != n:
        raise ConfigError(f"excitation.amplitude_n: needs {n} entries (one per virtual DOF), "
                          f"got {len(cfg['excitation']['amplitude_n'])}")
    ident = cfg["identification"]
    if ident["source"] == "file" and not ident["file"]:
        raise ConfigError("identification.file: required when identification.source = 'file'")
    if ident["source"] == "file" and not pathlib.Path(ident["file"]).is_file():
        raise ConfigError(f"identification.file: no such file '{ident['file']}'")
    if ident["source"] == "config":
        n_theta = 2 * cfg["adaptation"]["n_harmonics"] * G.shape[0]
        P = np.asarray(ident["p_gu"], dtype=float)
        if P.shape != (n_theta, n_theta):
            raise ConfigError(f"identification.p_gu: must be {n_theta}x{n_theta} for "
                              f"{cfg['adaptation']['n_harmonics']} harmonic(s), got shape {P.shape}")
    dt = cfg["run"]["dt"]
    f_max = cfg["excitation"]["frequency_hz"] * cfg["adaptation"]["n_harmonics"]
    if f_max >= 0.5 / dt:
        raise ConfigError(f"excitation.frequency_hz: highest harmonic {f_max} Hz is above the "
                          f"Nyquist frequency {0.5 / dt} Hz of run.dt = {dt}")


def validate(cfg: dict, schema: dict | None = None) -> dict:
    """Return a validated, completed copy of ``cfg`` (defaults filled in).

    Raises
    ------
    ConfigError
        naming the first offending key.
    """
    schema = SCHEMA if schema is None else schema
    out = defaults(schema)
    _merge(out, cfg, schema, "")
    _validate_tree(out, schema, "")
    if schema is SCHEMA or "virtual" in schema:
        _validate_cross(out)
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """Parse ``KEY=VALUE``: the value is read as TOML (``1e-3``, ``true``, ``[1, 2]``), else as a string."""
    if "=" not in text:
        raise ConfigError(f"--set {text!r}: expected KEY=VALUE")
    key, raw = text.split("=", 1)
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(f"--set {text!r}: bad key {key!r}")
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
        if isinstance(v, dict) and isinstance(base.get(k), dict) and k != "drive_params":
            _deep_update(base[k], v)
        elif isinstance(v, dict) and isinstance(base.get(k), dict):
            base[k].update(v)
        else:
            base[k] = v


def load_config(path: str | pathlib.Path | None = None, overrides: list[str] | tuple = (),
                base: dict | None = None, schema: dict | None = None) -> dict:
    """Read a TOML file (optional), apply ``base`` then the file then ``--set`` overrides, validate.

    Parameters
    ----------
    path : path of the TOML file, or None for the defaults alone.
    overrides : ``KEY=VALUE`` strings, applied in order.
    base : a partial configuration applied under the file (an experiment's own defaults).
    """
    raw: dict = copy.deepcopy(base) if base else {}
    if path is not None:
        p = pathlib.Path(path)
        if not p.is_file():
            raise ConfigError(f"--config {path}: no such file")
        try:
            _deep_update(raw, tomllib.loads(p.read_text()))
        except tomllib.TOMLDecodeError as e:
            raise ConfigError(f"--config {path}: not valid TOML: {e}") from None
    for text in overrides:
        parts, value = parse_override(text)
        _deep_update(raw, _nest(parts, value))
    return validate(raw, schema)


def _tomlable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {k: _tomlable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_tomlable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _tomlable(obj.tolist())
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj


def dump_toml(cfg: dict) -> str:
    """The configuration as TOML text (for the log and for re-running a run)."""
    return tomli_w.dumps(_tomlable(cfg))
