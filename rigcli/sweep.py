"""``rig sweep SWEEP.toml``: many hybrid tests over axes of their configuration, one table.

Usage::

    rig sweep SWEEP.toml [--set KEY=VALUE ...] [--out DIR] [--jobs N]
                         [--dask local | --scheduler tcp://HOST:PORT] [--logs none|failed|all]

The sweep file names a base configuration and its axes (grids, Monte Carlo
draws, scenario events; see :mod:`runner.sweep` and ``configs/sweeps/``).
The runs go to a local process pool (``--jobs``, default one per core), to
a dask.distributed ``LocalCluster`` (``--dask local``) or to a running
cluster (``--scheduler``; its workers must have this package installed and
see ``--out`` when logs are kept). A sweep that was stopped continues where
it stopped: a run whose configuration already has a result in
``DIR/results.jsonl`` is not run again.

Outputs in ``--out`` (default ``out/sweeps/<name>``): ``results.jsonl``
(every run, as it came back), ``table.csv`` and ``table.md`` (one row per
run: the axes' values, the outcome, the metrics of :mod:`runner.metrics`;
``table.parquet`` too when pandas and pyarrow are installed),
``summary.json``, ``map.png`` (the outcome over the two ``map`` axes) and
``heat_<metric>.png`` (metric heat maps over the same axes).

Exit status: 0 every run was safe (synchronized, stable or stopped safely);
1 at least one run was unsafe; 2 nothing ran (a bad sweep file or
configuration, one line naming the key).
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import csv
import json
import math
import multiprocessing as mp
import os
import pathlib
import re
import sys
import time

__all__ = ["register", "run", "main", "write_tables", "table_rows", "TABLE_METRICS", "plot_map"]

_PROG = "rig sweep"
#: the metrics in the table, in order (all from runner.metrics)
TABLE_METRICS = ("final_gap_rel", "peak_gap_rel", "final_gap_offset_rel", "time_to_stability_s", "violations",
                 "energy_outflow_j", "peak_power_outflow_w", "final_mu", "min_nu", "saturated_s", "max_abs_u_m",
                 "max_abs_y_exp_m", "duration_s")
#: the metrics drawn as heat maps
HEAT_METRICS = ("final_gap_rel", "final_mu", "energy_outflow_j", "time_to_stability_s")
_SCHEDULER = re.compile(r"(tcp|tls|inproc|ws|wss)://\S+")


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("sweep", metavar="SWEEP.toml", help="the sweep: base configuration and axes")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one value of the base configuration (TOML syntax), repeatable")
    p.add_argument("--out", metavar="DIR", default=None, help="output folder (default out/sweeps/<name>)")
    p.add_argument("--jobs", type=int, default=None, help="local worker processes (default: one per core)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--dask", choices=["local"], default=None, help="run on a dask.distributed LocalCluster")
    g.add_argument("--scheduler", metavar="tcp://HOST:PORT", default=None,
                   help="run on the dask.distributed cluster of this scheduler")
    p.add_argument("--logs", choices=["none", "failed", "all"], default="failed",
                   help="which runs keep their MCAP log in DIR/logs (default: failed = stopped or unsafe)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``sweep`` to the ``rig`` command line."""
    p = subparsers.add_parser("sweep", help="run many hybrid tests over axes of a configuration",
                              description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    p.set_defaults(func=run)
    return p


# --------------------------------------------------------------------------- progress
class SweepProgress:
    """One progress bar on stderr: runs done, failed, ETA (a line per 10 % when not a terminal)."""

    def __init__(self, name: str, stream=None):
        self.name, self.stream = name, stream or sys.stderr
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self.last = -1

    def __call__(self, done: int, failed: int, total: int, eta_s: float) -> None:
        pct = 100 * done // max(1, total)
        eta = "" if not math.isfinite(eta_s) else f", {eta_s:.0f} s to go"
        text = f"{self.name} {done}/{total} runs, {failed} failed{eta}"
        if self.tty:
            bar = "#" * (pct // 4) + "." * (25 - pct // 4)
            self.stream.write(f"\r[{bar}] {pct:3d} %  {text}   ")
            self.stream.flush()
        elif pct // 10 != self.last // 10 or done == total:
            self.stream.write(f"{pct:3d} %  {text}\n")
            self.stream.flush()
        self.last = pct

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()


# --------------------------------------------------------------------------- tables
def table_rows(sweep, results: list[dict]) -> tuple[list[str], list[list]]:
    """The table's header and rows: index, the axes' keys, outcome, stop reason, :data:`TABLE_METRICS`."""
    keys = [k for a in sweep.axes for k in a.keys]
    header = ["run", *keys, "outcome", "stop_reason", *TABLE_METRICS]
    rows = []
    for r in results:
        m = r.get("metrics", {})
        rows.append([r["index"], *[r["values"].get(k) for k in keys], r["outcome"], r["stop_reason"],
                     *[m.get(k) for k in TABLE_METRICS]])
    return header, rows


def _fmt(v) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return str(v).lower()
    if isinstance(v, float):
        return f"{v:.4g}"
    if isinstance(v, list):
        return "[" + ", ".join(_fmt(x) for x in v) + "]"
    return str(v)


def write_tables(sweep, results: list[dict], out: pathlib.Path) -> list[pathlib.Path]:
    """``table.csv``, ``table.md`` (and ``table.parquet`` when pandas and pyarrow are there)."""
    header, rows = table_rows(sweep, results)
    written = []
    with open(out / "table.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for r in rows:
            w.writerow(["" if v is None else (json.dumps(v) if isinstance(v, list) else v) for v in r])
    written.append(out / "table.csv")
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(_fmt(v) for v in r) + " |" for r in rows]
    (out / "table.md").write_text(f"# Sweep {sweep.name}: {len(rows)} runs\n\n" + "\n".join(lines) + "\n")
    written.append(out / "table.md")
    try:
        import pandas as pd
        import pyarrow  # noqa: F401
    except ImportError:
        return written
    df = pd.DataFrame([[json.dumps(v) if isinstance(v, list) else v for v in r] for r in rows], columns=header)
    df.to_parquet(out / "table.parquet", index=False)
    written.append(out / "table.parquet")
    return written


# --------------------------------------------------------------------------- figures
_OUTCOME_COLOR = {"synchronized": "#2ca02c", "stable": "#bcbd22", "stopped safely": "#ff7f0e", "unsafe": "#d62728"}
_RANK = {"synchronized": 0, "stable": 1, "stopped safely": 2, "unsafe": 3}


def _value(r: dict, key: str):
    """A run's value of an axis key, or of a linked axis by its label (``a+b``: the values together)."""
    if key in r["values"] or "+" not in key:
        v = r["values"].get(key)
    else:
        v = [r["values"].get(k) for k in key.split("+")]
    return json.dumps(v) if isinstance(v, list) else v


def _axis_levels(results, key):
    vals = []
    for r in results:
        v = _value(r, key)
        if v not in vals:
            vals.append(v)
    try:
        return sorted(vals)
    except TypeError:
        return vals


def _cells(results, kx, ky):
    """Runs by (x level, y level) of the two map axes (other axes and draws pooled in a cell)."""
    xs, ys = _axis_levels(results, kx), _axis_levels(results, ky) if ky else [None]
    cells: dict = {}
    for r in results:
        vx = _value(r, kx)
        vy = _value(r, ky) if ky else None
        cells.setdefault((xs.index(vx), ys.index(vy)), []).append(r)
    return xs, ys, cells


def plot_map(sweep, results: list[dict], out: pathlib.Path, title: str | None = None) -> list[pathlib.Path]:
    """``map.png``: each cell's worst outcome (and how many of its runs had each), and metric heat maps."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np
    if not sweep.map or not results:
        return []
    kx = sweep.map[0]
    ky = sweep.map[1] if len(sweep.map) > 1 else None
    xs, ys, cells = _cells(results, kx, ky)
    written = []
    fig, ax = plt.subplots(figsize=(max(5, 0.9 * len(xs) + 2.5), max(3, 0.6 * len(ys) + 1.8)))
    for (ix, iy), rs in cells.items():
        worst = max(rs, key=lambda r: _RANK[r["outcome"]])["outcome"]
        ax.add_patch(plt.Rectangle((ix - 0.5, iy - 0.5), 1, 1, color=_OUTCOME_COLOR[worst]))
        if len(rs) > 1:
            n_ok = sum(r["outcome"] == "synchronized" for r in rs)
            ax.text(ix, iy, f"{n_ok}/{len(rs)}", ha="center", va="center", fontsize=7)
    ax.set_xlim(-0.5, len(xs) - 0.5)
    ax.set_ylim(-0.5, len(ys) - 0.5)
    ax.set_xticks(range(len(xs)), [_fmt(v) for v in xs], rotation=45, ha="right", fontsize=8)
    ax.set_yticks(range(len(ys)), [_fmt(v) for v in ys] if ky else [""], fontsize=8)
    ax.set_xlabel(kx)
    if ky:
        ax.set_ylabel(ky)
    handles = [plt.Rectangle((0, 0), 1, 1, color=c) for c in _OUTCOME_COLOR.values()]
    ax.legend(handles, list(_OUTCOME_COLOR), loc="upper left", bbox_to_anchor=(1.01, 1), fontsize=8,
              title="worst outcome", title_fontsize=8)
    ax.set_title(title or f"{sweep.name}: outcome (cells with several runs: synchronized / all)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out / "map.png", dpi=110)
    plt.close(fig)
    written.append(out / "map.png")
    for metric in HEAT_METRICS:
        grid = np.full((len(ys), len(xs)), np.nan)
        for (ix, iy), rs in cells.items():
            v = [r["metrics"].get(metric) for r in rs]
            v = [x for x in v if x is not None and math.isfinite(x)]
            if v:
                grid[iy, ix] = float(np.median(v))
        if np.all(np.isnan(grid)):
            continue
        fig, ax = plt.subplots(figsize=(max(5, 0.9 * len(xs) + 2.5), max(3, 0.6 * len(ys) + 1.8)))
        im = ax.imshow(grid, origin="lower", aspect="auto", cmap="viridis")
        fig.colorbar(im, ax=ax, label=metric + (" (median of the cell)" if len(results) > len(cells) else ""))
        ax.set_xticks(range(len(xs)), [_fmt(v) for v in xs], rotation=45, ha="right", fontsize=8)
        ax.set_yticks(range(len(ys)), [_fmt(v) for v in ys] if ky else [""], fontsize=8)
        ax.set_xlabel(kx)
        if ky:
            ax.set_ylabel(ky)
        ax.set_title(f"{sweep.name}: {metric}", fontsize=9)
        fig.tight_layout()
        p = out / f"heat_{metric}.png"
        fig.savefig(p, dpi=110)
        plt.close(fig)
        written.append(p)
    return written


# --------------------------------------------------------------------------- executors
class _Executor:
    """The executor a sweep runs on, and how to shut it (a context manager)."""

    def __init__(self, jobs: int | None, dask: str | None, scheduler: str | None):
        self.jobs, self.dask, self.scheduler = jobs, dask, scheduler
        self.client = self.cluster = self.pool = None
        self.kind = ""

    def __enter__(self) -> cf.Executor | None:
        if self.dask or self.scheduler:
            from distributed import Client, LocalCluster
            if self.scheduler:
                self.client = Client(self.scheduler, timeout="10s")
                self.kind = f"dask cluster {self.scheduler}"
            else:
                n = self.jobs or os.cpu_count() or 1
                self.cluster = LocalCluster(n_workers=n, threads_per_worker=1, processes=True,
                                            dashboard_address=None, silence_logs=40)
                self.client = Client(self.cluster)
                self.kind = f"dask LocalCluster, {n} workers"
            return self.client.get_executor()
        n = self.jobs or os.cpu_count() or 1
        if n <= 1:
            self.kind = "this process"
            return None
        self.pool = cf.ProcessPoolExecutor(n, mp_context=mp.get_context("spawn"))
        self.kind = f"local process pool, {n} workers"
        return self.pool

    def __exit__(self, *exc) -> None:
        if self.pool is not None:
            self.pool.shutdown(wait=True, cancel_futures=True)
        if self.client is not None:
            self.client.close()
        if self.cluster is not None:
            self.cluster.close()


def summarize(sweep, results: list[dict], wall_s: float, executor_kind: str) -> dict:
    """The sweep's summary: outcomes counted, throughput, the machinery's share of the time."""
    counts = {o: sum(r["outcome"] == o for r in results) for o in ("synchronized", "stable", "stopped safely",
                                                                   "unsafe")}
    run_s = sum(r.get("seconds", 0.0) for r in results)
    return {"name": sweep.name, "runs": len(results), "outcomes": counts, "executor": executor_kind,
            "wall_s": wall_s, "runs_per_minute": 60.0 * len(results) / wall_s if wall_s > 0 else None,
            "run_seconds_sum": run_s}


# --------------------------------------------------------------------------- the command
def run(args) -> int:
    """``rig sweep``: returns the exit status."""
    from runner.sweep import SweepError, load_sweep, run_sweep
    from testconfig import ConfigError
    from tickjit import JitError

    if args.scheduler is not None and not _SCHEDULER.fullmatch(args.scheduler):
        print(f"{_PROG}: error: --scheduler {args.scheduler!r}: expected tcp://HOST:PORT", file=sys.stderr)
        return 2
    if args.jobs is not None and args.jobs < 1:
        print(f"{_PROG}: error: --jobs {args.jobs}: must be >= 1", file=sys.stderr)
        return 2
    try:
        sweep = load_sweep(args.sweep, args.overrides)
    except (SweepError, ConfigError) as e:
        print(f"{_PROG}: error: {e}", file=sys.stderr)
        return 2
    out = pathlib.Path(args.out) if args.out else pathlib.Path("out") / "sweeps" / sweep.name
    progress = None if args.quiet else SweepProgress(sweep.name)
    t0 = time.perf_counter()
    ex = _Executor(args.jobs, args.dask, args.scheduler)
    try:
        with ex as executor:
            results = run_sweep(sweep, out, executor, logs=args.logs, progress=progress)
    except (SweepError, ConfigError) as e:
        print(f"\n{_PROG}: error: {e}", file=sys.stderr)
        return 2
    except JitError as e:
        print(f"\n{_PROG}: error: {e}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:
        print(f"\n{_PROG}: interrupted; the results so far are in {out / 'results.jsonl'}, "
              f"run the same command again to continue", file=sys.stderr)
        return 130
    except OSError as e:          # e.g. a scheduler that does not answer
        print(f"\n{_PROG}: error: {e}", file=sys.stderr)
        return 3
    wall = time.perf_counter() - t0
    if progress is not None:
        progress.done()
    files = write_tables(sweep, results, out)
    files += plot_map(sweep, results, out)
    summary = summarize(sweep, results, wall, ex.kind)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    c = summary["outcomes"]
    print(f"{sweep.name}: {len(results)} runs on {ex.kind} in {wall:.1f} s: "
          f"{c['synchronized']} synchronized, {c['stable']} stable, {c['stopped safely']} stopped safely, "
          f"{c['unsafe']} unsafe")
    for f in files:
        print(f"  {f}")
    return 1 if c["unsafe"] else 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog=_PROG, description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
