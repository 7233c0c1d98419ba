"""What every experiment script shares: its command line, its runs, its summary.

Every script takes ``--config FILE``, repeated ``--set KEY=VALUE``,
``--out DIR``, ``--quick``, ``--realtime``, ``--hil udp://HOST:PORT`` (the
shorthand of ``--set rig.kind="udp" --set rig.url=...``) and ``--jobs N``.

A script describes its runs as :class:`RunSpec` and hands them to
:func:`run_all`, which checks every configuration before the first tick
(:func:`runner.build.preflight`) and runs them in worker processes. A bad
configuration, found in the script or in a worker, prints one line naming
the key and exits with status 2, before anything runs or any file is
written; a worker that dies ends the script with one line too, never a
hang.
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import json
import math
import multiprocessing as mp
import os
import pathlib
import sys
import time
import tomllib
from dataclasses import dataclass, field
from typing import Any, Callable

import numpy as np

from runner.build import preflight
from runner.loop import RunResult, run_hybrid_test
from testconfig import ConfigError, TestConfig, config_hash, load_config
from testconfig import hil_overrides as _hil_overrides
from tickjit import JitError

__all__ = ["experiment_parser", "experiment_setup", "make_config", "RunSpec", "run_all", "Progress",
           "write_summary", "md_table", "report", "fail", "n_jobs_for", "adaptation_ticks", "block_reduce",
           "period_ticks", "save_figure", "prepare_figures", "render_figures", "rel"]


# --------------------------------------------------------------------------- command line and configuration
def experiment_parser(description: str, default_out: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--config", metavar="FILE", help="TOML file describing the experiment")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one configuration value (TOML syntax), repeatable")
    p.add_argument("--out", metavar="DIR", default=default_out, help=f"output folder (default {default_out})")
    p.add_argument("--quick", action="store_true", help="a short version (for tests)")
    p.add_argument("--realtime", action="store_true", help="pace every tick against the wall clock")
    p.add_argument("--hil", metavar="udp://HOST:PORT", default=None,
                   help="run against a hardware target (or `rig serve`) instead of the embedded rig "
                        "(shorthand of --set rig.kind='udp' --set rig.url=...)")
    p.add_argument("--jobs", type=int, default=None,
                   help="parallel runs (default: CPU count; 1 with --hil/--realtime/--live)")
    p.add_argument("--live", metavar="[HOST:]PORT", nargs="?", const="127.0.0.1:8765", default=None,
                   help="stream every run to Foxglove while it runs (ws://127.0.0.1:8765 without a value; "
                        "docs/foxglove/rtht-rig.json is the layout); runs one at a time")
    return p


def fail(message: str, code: int = 2):
    """Print one line to stderr and exit (no traceback)."""
    print(f"error: {' '.join(str(message).split())}", file=sys.stderr)
    raise SystemExit(code)


def hil_overrides(url: str | None) -> list[str]:
    """``--hil URL`` as the ``--set`` strings it stands for (exits on a malformed URL)."""
    try:
        return _hil_overrides(url)
    except ConfigError as e:
        fail(str(e))


def make_config(args, base: dict, *extra: str, name: str | None = None) -> TestConfig:
    """``base``, then ``--config``, then ``extra`` (the script's own), then the user's ``--set`` and ``--hil``.

    Exits with a one-line error naming the key when the result is not a valid configuration.
    """
    try:
        over = [*extra, *args.overrides, *hil_overrides(args.hil)]
        if name is not None:
            over.append(f'run.name="{name}"')
        return load_config(args.config, over, base=base)
    except ConfigError as e:
        fail(str(e))


def experiment_setup(args, base_config: pathlib.Path, quick: dict) -> tuple[dict, TestConfig, pathlib.Path]:
    """An experiment's start: its base table, the validated configuration, the output folder.

    Reads ``base_config`` (TOML), merges ``quick`` into it section by section
    with ``--quick``, validates ``--config`` / ``--set`` on top and runs
    :func:`runner.build.preflight` on the result (exits with a one-line
    error, before anything runs), then creates ``--out``.
    """
    base = tomllib.loads(pathlib.Path(base_config).read_text())
    if args.quick:
        for sec, vals in quick.items():
            base.setdefault(sec, {}).update(vals)
    cfg = make_config(args, base)
    try:
        preflight(cfg)
    except ConfigError as e:
        fail(str(e))
    except JitError as e:
        fail(str(e), 1)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    start_live(args)
    return base, cfg, out


#: the live view of this script's process (``--live``): :func:`run_all` runs every run in this
#: process and streams it (one server for the whole script, opened by :func:`start_live`)
_LIVE = None


def start_live(args):
    """Open the Foxglove live view ``--live`` asks for (once per process); exits with one line if it cannot."""
    global _LIVE
    if getattr(args, "live", None) is None or _LIVE is not None:
        return _LIVE
    from runlog.live import LiveView, parse_address
    try:
        host, port = parse_address(args.live)
        _LIVE = LiveView(host, port)
    except (ValueError, OSError, RuntimeError) as e:
        fail(f"--live: {e}")
    print(f"live view: {_LIVE.url} (Foxglove: open a WebSocket connection; layout docs/foxglove/rtht-rig.json)",
          file=sys.stderr)
    return _LIVE


def n_jobs_for(args) -> int:
    """Parallel runs: ``--jobs``, else the CPU count; one at a time with ``--hil``, ``--realtime`` or ``--live``."""
    if getattr(args, "live", None) is not None:
        return 1
    return args.jobs or (1 if (args.hil or args.realtime) else (os.cpu_count() or 1))


# --------------------------------------------------------------------------- runs
@dataclass
class RunSpec:
    """One run of an experiment.

    Attributes
    ----------
    name : the run's name (its log is ``<out>/<name>.mcap``).
    cfg : its configuration (``run.name`` is set to ``name``).
    out : the folder of its log (None: no log).
    p_gu : P_gu to use (None: by ``identification.source``).
    identify_only : stop after the identification phase.
    realtime : pace the run against the wall clock.
    meta : extra entries of the log's ``run`` metadata.
    y_amp : normalization of the ``*_rel`` metrics [m] (None: the virtual component's own amplitude).
    tags : whatever the script wants to find the run by later.
    reduce : ``reduce(result) -> value``, called in the worker after the run (a module-level function
        or a ``functools.partial`` of one: it is pickled); the value comes back in :func:`run_all`'s
        ``reduced``. For what a script would read back from the run's log (the series a figure plots):
        read where the run ran, while the other runs run, and only the little it needs comes back.
    keep : tick fields the run keeps in memory (``RunResult.series``, see :func:`runner.run_hybrid_test`),
        for its ``reduce`` to use instead of reading its log back; with a ``reduce`` they stay in the
        worker (only the reduced value comes back).
    attempts : runs at most, for an identification that a stall of a real-time link can spoil: one
        whose record missed too many samples (:class:`controller.identification.IdentificationIncomplete`)
        is run again, as a lab repeats it, each repeat said on stderr and counted in ``RunResult.stats``
        (``attempts``). Anything else ends the script at the first failure.
    """

    name: str
    cfg: TestConfig
    out: pathlib.Path | None = None
    p_gu: np.ndarray | None = None
    identify_only: bool = False
    realtime: bool = False
    meta: dict = field(default_factory=dict)
    y_amp: float | None = None
    tags: dict = field(default_factory=dict)
    reduce: Callable[[RunResult], Any] | None = None
    keep: tuple[str, ...] = ()
    attempts: int = 1

    def __post_init__(self):
        if not (isinstance(self.attempts, int) and self.attempts >= 1):
            raise ValueError(f"RunSpec {self.name!r}: attempts must be an int >= 1, got {self.attempts!r}")
        if self.cfg.run.name != self.name:
            from testconfig import replace
            self.cfg = replace(self.cfg, **{"run.name": self.name})


class RunFailed(Exception):
    """A run raised in its worker: the one line to print and the exit status."""

    def __init__(self, line: str, code: int):
        super().__init__(line, code)          # both in args: the exception crosses the process boundary
        self.line, self.code = line, code


def _run_one(spec: RunSpec) -> tuple[str, RunResult, float, Any]:
    """A worker's job: one run (and its ``reduce``); any exception comes back as a :class:`RunFailed` line."""
    from controller.identification import IdentificationIncomplete
    t0 = time.perf_counter()
    try:
        for attempt in range(1, spec.attempts + 1):
            try:
                res = run_hybrid_test(spec.cfg, spec.out, p_gu=spec.p_gu, realtime=spec.realtime,
                                      identify_only=spec.identify_only, meta=spec.meta, y_amp=spec.y_amp,
                                      live=_LIVE, keep=spec.keep, keep_writer=True)   # more runs follow
                break
            except IdentificationIncomplete as e:
                if attempt == spec.attempts:
                    raise
                print(f"run {spec.name}: {' '.join(str(e).split())}: attempt {attempt + 1} of {spec.attempts}",
                      file=sys.stderr, flush=True)
        res.stats["attempts"] = attempt
        el = time.perf_counter() - t0
        reduced = None
        if spec.reduce is not None:
            reduced = spec.reduce(res)
            res.series = {}           # used: not pickled back to the parent
    except ConfigError as e:
        raise RunFailed(str(e), 2) from None
    except KeyboardInterrupt:
        raise
    except Exception as e:      # noqa: BLE001 - one line back to the parent, not a pool traceback
        raise RunFailed(f"run {spec.name}: {type(e).__name__}: {' '.join(str(e).split())}", 1) from None
    return spec.name, res, el, reduced


def run_all(specs: list[RunSpec], n_jobs: int, progress: "Progress | None" = None,
            reduced: dict | None = None, meanwhile=None) -> dict[str, RunResult]:
    """Run ``specs`` (in worker processes when ``n_jobs > 1``); return ``{name: RunResult}``.

    ``reduced``: a dict that receives ``{name: value}`` of each spec with a ``reduce`` (see :class:`RunSpec`).
    ``meanwhile``: a callable without arguments that this process calls once the worker processes are
    forked and every run is queued (it would otherwise only wait for them), e.g.
    :func:`prepare_figures`; with one worker or one run it is not called.

    Every distinct configuration passes :func:`runner.build.preflight` here, in
    this process, before any run starts; a failure exits with its one line and
    status 2. A run that raises in its worker exits likewise (status 2 for a
    configuration error, 1 otherwise); a worker process that dies (killed,
    out of memory) ends the script with one line, not a hang.
    """
    names = [s.name for s in specs]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"run names must be unique, got {dup} twice")
    seen = set()
    for s in specs:
        h = config_hash(s.cfg)
        if h not in seen:
            seen.add(h)
            try:
                preflight(s.cfg)
            except ConfigError as e:
                fail(str(e))
            except JitError as e:
                fail(str(e), 1)
    results: dict[str, RunResult] = {}
    for s in specs:
        if progress is not None:
            progress.start(s.name)

    def done(name, res, el, red):
        results[name] = res
        if reduced is not None and red is not None:
            reduced[name] = red
        if progress is not None:
            progress.finish(name, f"{res.stop_reason} in {el:.1f} s")

    try:
        if n_jobs > 1 and len(specs) > 1 and _LIVE is None:
            pool = cf.ProcessPoolExecutor(min(n_jobs, len(specs)), mp_context=mp.get_context("fork"))
            try:
                futures = [pool.submit(_run_one, s) for s in specs]   # a fork pool starts its workers here
                if meanwhile is not None:
                    meanwhile()
                for fut in cf.as_completed(futures):
                    done(*fut.result())
            except BaseException:
                # stop now: queued runs are cancelled, running ones killed (their logs close on their own)
                pool.shutdown(wait=False, cancel_futures=True)
                for p in mp.active_children():
                    p.terminate()
                raise
            pool.shutdown()
        else:
            for s in specs:
                done(*_run_one(s))
    except RunFailed as e:
        fail(e.line, e.code)
    except cf.process.BrokenProcessPool:
        fail("a worker process died (killed or out of memory) before its run finished", 1)
    return results


class Progress:
    """A one-line-per-event progress display on stderr: what runs, how far, how long."""

    def __init__(self, total: int, stream=None):
        self.total, self.done, self.t0 = total, 0, time.perf_counter()
        self.stream = stream or sys.stderr

    def start(self, name: str) -> None:
        self._print(f"start  {name}")

    def finish(self, name: str, text: str = "") -> None:
        self.done += 1
        self._print(f"done   {name} {text}")

    def _print(self, text: str) -> None:
        el = time.perf_counter() - self.t0
        print(f"[{self.done:2d}/{self.total}] {el:6.1f} s  {text}", file=self.stream, flush=True)


# --------------------------------------------------------------------------- logs and arrays
def rel(value, y_amp: float):
    """``value / y_amp``, None for None."""
    return None if value is None else value / y_amp


def period_ticks(cfg: TestConfig) -> int:
    """Ticks of one excitation period, ``round(1 / (f dt))`` (at least 1)."""
    return max(1, int(round(1.0 / (cfg.excitation.frequency_hz * cfg.run.dt))))


def block_reduce(t: np.ndarray, x: np.ndarray, n: int, how=np.max) -> tuple[np.ndarray, np.ndarray]:
    """Reduce ``x`` over consecutive blocks of ``n`` samples with ``how``: (block start times, values)."""
    m = (len(x) // n) * n
    if m == 0:
        return t[:1], how(x[:1], keepdims=True) if len(x) else np.zeros(1)
    return t[:m:n], how(x[:m].reshape(-1, n), axis=1)


def first_dof(d: dict, key: str):
    """A logged tick field as a 1-D array (its first element per tick)."""
    x = np.asarray(d[key])
    return x if x.ndim == 1 else x[:, 0]       # (N,) or (N, size); N = 0 for a run that never ticked


def adaptation_ticks(path, keys, rebase: bool = True) -> dict:
    """The adaptation phase (``phase == 1``) of a log: ``keys`` as 1-D arrays.

    With ``rebase`` the time ``t`` starts at 0 at the phase's first tick.
    """
    from runlog import read_ticks
    d = read_ticks(path)
    sel = first_dof(d, "phase") == 1
    out = {k: first_dof(d, k)[sel] for k in ("t", *keys) if k in d}
    if rebase and out["t"].size:
        out["t"] = out["t"] - out["t"][0]
    return out


# --------------------------------------------------------------------------- summaries and figures
def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        if not math.isfinite(v):
            return str(v)
        return f"{v:.4g}"
    return str(v)


def md_table(rows: list[dict], columns: list[tuple[str, str]]) -> list[str]:
    """A Markdown table of ``rows`` (dicts) in ``columns`` = [(key, heading), ...]; ``None`` is a dash."""
    lines = ["| " + " | ".join(h for _, h in columns) + " |", "|" + "---|" * len(columns)]
    for r in rows:
        lines.append("| " + " | ".join(_fmt(r.get(k)) for k, _ in columns) + " |")
    return lines


def write_summary(out: pathlib.Path, rows: list[dict], columns: list[tuple[str, str]], title: str,
                  notes: str = "", extra: dict | None = None,
                  sections: list[str] = ()) -> tuple[pathlib.Path, pathlib.Path]:
    """Write ``summary.md`` (a Markdown table, the notes, then ``sections``) and ``summary.json``.

    ``extra`` entries go into the JSON beside ``title`` and ``rows``.
    """
    out.mkdir(parents=True, exist_ok=True)
    js = out / "summary.json"
    js.write_text(json.dumps({"title": title, "rows": rows, **(extra or {})}, indent=1,
                             default=lambda o: None))
    lines = [f"# {title}", "", *md_table(rows, columns)]
    if notes:
        lines += ["", notes]
    lines += list(sections)
    md = out / "summary.md"
    md.write_text("\n".join(lines) + "\n")
    return md, js


def report(paths, t_start: float | None = None) -> None:
    """Print the summary (the first path, Markdown), every file written, and the wall time."""
    paths = list(paths)
    print(paths[0].read_text())
    for f in paths:
        print(f"wrote {f}")
    if t_start is not None:
        print(f"wall time {time.perf_counter() - t_start:.1f} s")


#: the jobs of :func:`render_figures`, set only in its worker processes (by their initializer)
_figure_jobs: list = []


def _set_figure_jobs(jobs) -> None:
    global _figure_jobs
    _figure_jobs = jobs


def _render_one(i: int) -> list[pathlib.Path]:
    return list(_figure_jobs[i]())


def prepare_figures() -> None:
    """Import matplotlib (Agg) and build its mathtext parser, ~1 s on this project's VM: work for a
    parent that waits for its runs (``run_all(..., meanwhile=prepare_figures)``), so that the figure
    processes :func:`render_figures` forks inherit both and each starts drawing at once (every
    figure of the studies has math in its labels or log axes; the parser is built once per process)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401
    from matplotlib.mathtext import MathTextParser
    MathTextParser("agg").parse(r"$10^{-6}$", dpi=100)


def render_figures(jobs, n_jobs: int) -> list[pathlib.Path]:
    """Draw the figures: each job a callable without arguments that writes its figure(s) and returns their paths.

    With ``n_jobs > 1`` the jobs run in that many forked processes, each drawing a figure on a core
    of its own (matplotlib draws in one thread: the validation's six figures took ~4 s one after the
    other on this project's VM). The jobs are handed over by fork, not pickled: closures over the plotted
    data work, and the data is shared, not copied. Returns the paths in the order of ``jobs``; an
    exception in a job is raised here.
    """
    jobs = list(jobs)
    if n_jobs <= 1 or len(jobs) <= 1 or "fork" not in mp.get_all_start_methods():
        return [p for job in jobs for p in job()]
    with cf.ProcessPoolExecutor(min(n_jobs, len(jobs)), mp_context=mp.get_context("fork"),
                                initializer=_set_figure_jobs, initargs=(jobs,)) as pool:
        return [p for paths in pool.map(_render_one, range(len(jobs))) for p in paths]


def save_figure(fig, path: pathlib.Path, dpi: int = 100) -> pathlib.Path:
    """Lay out, write and close a matplotlib figure; return its path."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
