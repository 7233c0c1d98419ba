"""Sweeps of hybrid tests: a base configuration, axes over any of its keys, many runs, one table.

A sweep file (TOML)::

    [sweep]
    name = "mu_init"
    base = "validation.toml"          # the base configuration, relative to the sweep file
    set = ["run.duration_s=4"]         # overrides on the base (optional)
    samples = 0                        # Monte Carlo draws (for the axes with a distribution)
    seed = 1                           # seed of those draws
    sync_gap_rel = 0.05                # synchronized: final gap <= this many y_amp
    map = ["adaptation.mu_init", "supervisor.enabled"]    # the pass/fail map's two axes

    [[axis]]                           # a grid axis: values, linspace = [a, b, n] or logspace = [a, b, n]
    key = "adaptation.mu_init"
    logspace = [1, 4, 7]               # 10^1 .. 10^4, 7 values

    [[axis]]                           # linked keys move together
    keys = ["excitation.frequency_hz", "excitation.amplitude_n"]
    values = [[10.0, [10.0]], [20.0, [40.0]]]

    [[axis]]                           # a Monte Carlo axis, drawn ``samples`` times (seeded)
    key = "rig.drive_params.kp_pos"
    distribution = "normal"            # normal (mean, std), uniform (low, high), lognormal (mean, sigma of log)
    mean = 190.0
    std = 19.0

    [[axis]]                           # a scenario event is an axis too (indexes into arrays of tables)
    key = "rig.events[0].value"
    values = [900.0, 1200.0]

The runs are every combination of the grid axes, times ``samples`` draws of
the Monte Carlo axes when there are any. Each run's configuration is checked
before any run starts (the typed configuration, then :func:`runner.build.preflight`
once per distinct rig and identification). A run is identified by the hash
of its configuration (:func:`testconfig.config_hash`): its result, one JSON
line in ``results.jsonl``, is written as soon as it comes back, so a sweep
that was stopped continues where it stopped and never runs a configuration
twice. Runs go to any ``concurrent.futures`` executor: a local process pool,
or a dask.distributed cluster through ``Client.get_executor()``.

Every run ends in one of four outcomes (:func:`runner.metrics.outcome`):
``synchronized`` (completed, final gap <= ``sync_gap_rel`` y_amp),
``stable`` (completed, not synchronized), ``stopped safely`` (the host's
divergence detection or interlocks stopped it before the rig reached its
limits) and ``unsafe`` (the rig's own interlock tripped, the demand reached
the rig's limit, or an error left the safe state unconfirmed).
"""
from __future__ import annotations

import concurrent.futures as cf
import copy
import difflib
import itertools
import json
import math
import os
import pathlib
import shutil
import tempfile
import time
import tomllib
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from runner.metrics import OUTCOMES, SYNC_GAP_REL, outcome
from testconfig import ConfigError, TestConfig, config_hash
from testconfig.load import _deep_update, apply_overrides
from testconfig.spec import build

__all__ = ["Sweep", "Axis", "load_sweep", "points", "run_sweep", "run_point", "outcome", "OUTCOMES",
           "SweepError"]



class SweepError(ValueError):
    """A sweep file that cannot be run: one line naming the key."""


@dataclass
class Axis:
    """One axis: its keys and either its values or a distribution."""

    keys: list[str]
    values: list | None = None
    distribution: str | None = None
    params: dict = field(default_factory=dict)

    @property
    def label(self) -> str:
        return "+".join(self.keys)


@dataclass
class Sweep:
    """A parsed sweep file."""

    name: str
    base: dict                          # the base configuration as plain tables
    axes: list[Axis]
    samples: int = 0
    seed: int = 0
    sync_gap_rel: float = SYNC_GAP_REL
    map: list[str] = field(default_factory=list)
    path: pathlib.Path | None = None

    @property
    def grid(self) -> list[Axis]:
        return [a for a in self.axes if a.distribution is None]

    @property
    def montecarlo(self) -> list[Axis]:
        return [a for a in self.axes if a.distribution is not None]


_DISTRIBUTIONS = {"normal": ("mean", "std"), "uniform": ("low", "high"), "lognormal": ("mean", "sigma")}


def _axis(i: int, t: dict) -> Axis:
    where = f"axis[{i}]"
    if not isinstance(t, dict):
        raise SweepError(f"{where}: must be a table")
    every = {"key", "keys", "values", "linspace", "logspace", "distribution"} | {
        p for ps in _DISTRIBUTIONS.values() for p in ps}
    for k in t:
        if k not in every:
            near = difflib.get_close_matches(k, sorted(every), n=1)
            raise SweepError(f"{where}.{k}: unknown key" + (f" (did you mean '{near[0]}'?)" if near else
                                                             f" (known: {', '.join(sorted(every))})"))
    if ("key" in t) == ("keys" in t):
        raise SweepError(f"{where}: give key = \"...\" or keys = [...] (one of them)")
    keys = [t["key"]] if "key" in t else t["keys"]
    if not isinstance(keys, list) or not keys or not all(isinstance(k, str) and k for k in keys):
        raise SweepError(f"{where}.keys: must be a non-empty list of configuration keys")
    kinds = [k for k in ("values", "linspace", "logspace", "distribution") if k in t]
    if len(kinds) != 1:
        raise SweepError(f"{where}: give one of values, linspace, logspace, distribution (got {kinds or 'none'})")
    kind = kinds[0]
    known = {"key", "keys", kind} | (set(_DISTRIBUTIONS.get(t.get("distribution"), ())) if kind == "distribution" else set())
    extra = sorted(set(t) - known)
    if extra:
        raise SweepError(f"{where}.{extra[0]}: unknown key (known here: {', '.join(sorted(known))})")
    if kind == "values":
        vals = t["values"]
        if not isinstance(vals, list) or not vals:
            raise SweepError(f"{where}.values: must be a non-empty list")
        if len(keys) > 1 and any(not isinstance(v, list) or len(v) != len(keys) for v in vals):
            raise SweepError(f"{where}.values: every value must be a list of {len(keys)} (one per key)")
        return Axis(keys, values=vals)
    if kind in ("linspace", "logspace"):
        s = t[kind]
        if not (isinstance(s, list) and len(s) == 3 and all(isinstance(x, (int, float)) for x in s)
                and int(s[2]) == s[2] and s[2] >= 1):
            raise SweepError(f"{where}.{kind}: must be [start, stop, count]")
        if len(keys) != 1:
            raise SweepError(f"{where}.{kind}: takes one key")
        f = np.linspace if kind == "linspace" else np.logspace
        return Axis(keys, values=[float(x) for x in f(s[0], s[1], int(s[2]))])
    dist = t["distribution"]
    if dist not in _DISTRIBUTIONS:
        raise SweepError(f"{where}.distribution: must be one of {list(_DISTRIBUTIONS)}, got {dist!r}")
    if len(keys) != 1:
        raise SweepError(f"{where}: a distribution takes one key")
    params = {}
    for p in _DISTRIBUTIONS[dist]:
        if not isinstance(t.get(p), (int, float)) or isinstance(t.get(p), bool):
            raise SweepError(f"{where}.{p}: a number is required for distribution = {dist!r}")
        params[p] = float(t[p])
    if dist == "uniform" and not params["low"] < params["high"]:
        raise SweepError(f"{where}: uniform needs low < high")
    if dist in ("normal",) and params["std"] < 0 or dist == "lognormal" and params["sigma"] < 0:
        raise SweepError(f"{where}: the spread must be >= 0")
    return Axis(keys, distribution=dist, params=params)


def load_sweep(path: str | pathlib.Path, overrides: list[str] = ()) -> Sweep:
    """Read and check a sweep file (and its base configuration); raise :class:`SweepError` on a bad key."""
    path = pathlib.Path(path)
    if not path.is_file():
        raise SweepError(f"{path}: no such file")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"{path}: not valid TOML: {e}") from None
    unknown = sorted(set(raw) - {"sweep", "axis"})
    if unknown:
        raise SweepError(f"{unknown[0]}: unknown table (a sweep file has [sweep] and [[axis]])")
    s = raw.get("sweep", {})
    known = {"name", "base", "set", "samples", "seed", "sync_gap_rel", "map"}
    extra = sorted(set(s) - known)
    if extra:
        near = difflib.get_close_matches(extra[0], sorted(known), n=1)
        raise SweepError(f"sweep.{extra[0]}: unknown key" + (f" (did you mean '{near[0]}'?)" if near else
                                                              f" (known: {', '.join(sorted(known))})"))
    if "base" not in s:
        raise SweepError("sweep.base: required (the base configuration file)")
    base_path = (path.parent / s["base"]).resolve()
    if not base_path.is_file():
        raise SweepError(f"sweep.base: no such file '{base_path}'")
    try:
        base = tomllib.loads(base_path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise SweepError(f"sweep.base: '{base_path}' is not valid TOML: {e}") from None
    try:
        apply_overrides(base, list(s.get("set", [])) + list(overrides))
        build(TestConfig, copy.deepcopy(base))
    except ConfigError as e:
        raise SweepError(f"sweep.base: {e}") from None
    axes = [_axis(i, t) for i, t in enumerate(raw.get("axis", []))]
    labels = [k for a in axes for k in a.keys]
    dup = sorted({k for k in labels if labels.count(k) > 1})
    if dup:
        raise SweepError(f"axis: key '{dup[0]}' is on two axes")
    samples = s.get("samples", 0)
    if not isinstance(samples, int) or samples < 0:
        raise SweepError(f"sweep.samples: must be an integer >= 0, got {samples!r}")
    if any(a.distribution for a in axes) and samples < 1:
        raise SweepError("sweep.samples: the Monte Carlo axes need samples >= 1")
    sweep = Sweep(name=str(s.get("name", path.stem)), base=base, axes=axes, samples=samples,
                  seed=int(s.get("seed", 0)), sync_gap_rel=float(s.get("sync_gap_rel", SYNC_GAP_REL)),
                  map=list(s.get("map", [a.keys[0] for a in axes if a.distribution is None][:2])), path=path)
    for k in sweep.map:
        if k not in labels and k not in [a.label for a in axes]:
            raise SweepError(f"sweep.map: '{k}' is not a key of an axis (or 'a+b', the keys of a linked axis)")
    return sweep


# --------------------------------------------------------------------------- the points
def _set(tables: dict, key: str, value: Any) -> None:
    """Set ``key`` (``a.b.c``, with ``[i]`` into arrays of tables) in plain tables, creating tables on the way."""
    parts = []
    for p in key.split("."):
        name, _, rest = p.partition("[")
        parts.append(name)
        while rest:
            idx, _, rest = rest.partition("]")
            parts.append(int(idx))
            rest = rest.lstrip("[")
    cur = tables
    for p, nxt in zip(parts[:-1], parts[1:]):
        if isinstance(p, int):
            if not isinstance(cur, list) or p >= len(cur):
                raise SweepError(f"{key}: index {p} is beyond the base configuration's array")
            cur = cur[p]
        else:
            if p not in cur:
                cur[p] = [] if isinstance(nxt, int) else {}
            cur = cur[p]
    last = parts[-1]
    if isinstance(last, int):
        if not isinstance(cur, list) or last >= len(cur):
            raise SweepError(f"{key}: index {last} is beyond the base configuration's array")
    cur[last] = value


def _plain(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return v


def points(sweep: Sweep) -> list[dict]:
    """Every run of the sweep: ``{"index", "values": {key: value}}``, grid first, then the draws."""
    grid = [[list(zip(a.keys, v if len(a.keys) > 1 else [v])) for v in a.values] for a in sweep.grid]
    combos = list(itertools.product(*grid)) if grid else [()]
    draws: list[list] = [[]]
    if sweep.montecarlo:
        rng = np.random.default_rng(sweep.seed)
        cols = []
        for a in sweep.montecarlo:
            p = a.params
            if a.distribution == "normal":
                x = rng.normal(p["mean"], p["std"], sweep.samples)
            elif a.distribution == "uniform":
                x = rng.uniform(p["low"], p["high"], sweep.samples)
            else:
                x = rng.lognormal(p["mean"], p["sigma"], sweep.samples)
            cols.append([(a.keys[0], float(v)) for v in x])
        draws = [list(r) for r in zip(*cols)]
    out = []
    for combo in combos:
        for d in draws:
            values = {k: _plain(v) for pairs in combo for k, v in pairs}
            values.update({k: v for k, v in d})
            out.append({"index": len(out), "values": values})
    return out


def point_config(sweep: Sweep, values: dict, name: str) -> TestConfig:
    """The configuration of one point (ConfigError names the key of a bad value)."""
    tables = copy.deepcopy(sweep.base)
    for k, v in values.items():
        _set(tables, k, v)
    _deep_update(tables, {"run": {"name": name}})
    return build(TestConfig, tables)


# --------------------------------------------------------------------------- one run
def run_point(job: dict) -> dict:
    """A worker's job: one run from its configuration (as TOML text); returns its result row.

    ``job``: ``toml`` (the configuration), ``hash``, ``values``, ``index``, ``logs``
    (``none``/``failed``/``all``), ``out`` (the shared folder of the logs), ``sync_gap_rel``.
    """
    from runner.loop import run_hybrid_test
    from testconfig import loads_config
    cfg = loads_config(job["toml"])
    t0 = time.perf_counter()
    logs = job["logs"]
    tmp = tempfile.mkdtemp(prefix="sweep-") if logs != "none" else None
    try:
        res = run_hybrid_test(cfg, tmp, keep_writer=True)   # a worker runs point after point
        seconds = time.perf_counter() - t0
        kind = outcome(res.stop_reason, res.metrics, job["sync_gap_rel"])
        log = None
        if res.log_path and (logs == "all" or (logs == "failed" and kind not in ("synchronized", "stable"))):
            dest = pathlib.Path(job["out"]) / "logs"
            dest.mkdir(parents=True, exist_ok=True)
            log = str(dest / f"{cfg.run.name}.mcap")
            shutil.move(res.log_path, log)
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
    return {"index": job["index"], "hash": job["hash"], "name": cfg.run.name, "values": job["values"],
            "stop_reason": res.stop_reason, "message": res.message, "outcome": kind, "metrics": res.metrics,
            "seconds": seconds, "run_seconds": res.stats.get("loop_s", 0.0), "log": log}


# --------------------------------------------------------------------------- the sweep
def _results(path: pathlib.Path) -> dict[str, dict]:
    """The results already on disk, by configuration hash (a line cut by a kill is ignored)."""
    out = {}
    if path.is_file():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            out[r["hash"]] = r
    return out


def _jsonable(o):
    if isinstance(o, dict):
        return {k: _jsonable(v) for k, v in o.items()}
    if isinstance(o, (list, tuple)):
        return [_jsonable(v) for v in o]
    if isinstance(o, float) and not math.isfinite(o):
        return None
    return _plain(o)


def run_sweep(sweep: Sweep, out: str | pathlib.Path, executor: cf.Executor | None = None, *, logs: str = "failed",
              progress: Callable[[int, int, int, float], None] | None = None,
              preflight: Callable[[TestConfig], Any] | None = None) -> list[dict]:
    """Run every point not run yet; return all the results (old and new), by point index.

    Parameters
    ----------
    sweep : the sweep.
    out : its folder (``results.jsonl``, ``logs/``).
    executor : where the runs go (None: one after the other, here).
    logs : which runs keep their MCAP log in ``out/logs``: ``none``, ``failed`` or ``all``.
    progress : ``progress(done, failed, total, eta_s)`` after each result.
    preflight : the check before any run (default :func:`runner.build.preflight`, once per distinct
        rig and identification).

    Raises
    ------
    SweepError
        A point whose configuration is bad (one line naming the point and the key), before any run.
    """
    from runner.build import preflight as _preflight
    from testconfig import dump_toml
    if logs not in ("none", "failed", "all"):
        raise SweepError(f"--logs {logs!r}: must be none, failed or all")
    check = preflight or (lambda c: _preflight(c, warm=False))
    out = pathlib.Path(out)
    out.mkdir(parents=True, exist_ok=True)
    pts = points(sweep)
    jobs, seen_struct = [], set()
    for p in pts:
        name = f"{sweep.name}_{p['index']:05d}"
        try:
            cfg = point_config(sweep, p["values"], name)
        except (ConfigError, SweepError) as e:
            raise SweepError(f"point {p['index']} {p['values']}: {e}") from None
        struct = json.dumps({k: _jsonable(v) for k, v in _tables_of(cfg).items()}, sort_keys=True)
        if struct not in seen_struct:
            seen_struct.add(struct)
            try:
                check(cfg)
            except ConfigError as e:
                raise SweepError(f"point {p['index']} {p['values']}: {e}") from None
        jobs.append({"toml": dump_toml(cfg), "hash": config_hash(cfg), "values": _jsonable(p["values"]),
                     "index": p["index"], "logs": logs, "out": str(out.resolve()), "sync_gap_rel": sweep.sync_gap_rel})
    (out / "points.json").write_text(json.dumps({"name": sweep.name, "n": len(jobs), "axes": [
        {"keys": a.keys, "values": _jsonable(a.values), "distribution": a.distribution, "params": a.params}
        for a in sweep.axes], "samples": sweep.samples, "seed": sweep.seed}, indent=1))
    res_path = out / "results.jsonl"
    done = _results(res_path)
    todo = [j for j in jobs if j["hash"] not in done]
    by_hash = {j["hash"]: j for j in jobs}
    failed = sum(1 for h in by_hash if h in done and done[h]["outcome"] in ("stopped safely", "unsafe"))
    n_done0 = sum(1 for h in by_hash if h in done)
    t0 = time.perf_counter()
    if res_path.is_file() and res_path.stat().st_size:
        with open(res_path, "rb") as fh:          # a line cut by a kill: the next result starts a new line
            fh.seek(-1, os.SEEK_END)
            cut = fh.read(1) != b"\n"
        if cut:
            with open(res_path, "a") as fh:
                fh.write("\n")
    with open(res_path, "a") as fh:
        def keep(r):
            nonlocal failed
            fh.write(json.dumps(_jsonable(r)) + "\n")
            fh.flush()
            done[r["hash"]] = r
            failed += r["outcome"] in ("stopped safely", "unsafe")
            if progress is not None:
                n = len([h for h in by_hash if h in done])
                el = time.perf_counter() - t0
                rate = (n - n_done0) / el if el > 0 else 0.0
                progress(n, failed, len(jobs), (len(jobs) - n) / rate if rate > 0 else math.inf)
        if progress is not None:
            progress(n_done0, failed, len(jobs), math.inf)
        if executor is None:
            for j in todo:
                keep(run_point(j))
        else:
            futures = [executor.submit(run_point, j) for j in todo]
            try:
                for fut in cf.as_completed(futures):
                    keep(fut.result())
            except BaseException:
                for f in futures:
                    f.cancel()
                raise
    return sorted((done[j["hash"]] | {"index": j["index"], "values": j["values"]} for j in jobs),
                  key=lambda r: r["index"])


def _tables_of(cfg: TestConfig) -> dict:
    """What preflight depends on: the rig, the identification, the timing (not the algorithm's gains)."""
    from testconfig import as_dict
    d = as_dict(cfg)
    return {"rig": d["rig"], "identification": d["identification"], "run_dt": d["run"]["dt"],
            "adaptation_n": d["adaptation"]["n_harmonics"], "excitation_f": d["excitation"]["frequency_hz"],
            "virtual": d["virtual"]}
