"""What every experiment script shares: its command line, its configuration, its output folder.

Every script takes ``--config FILE``, repeated ``--set KEY=VALUE``,
``--out DIR``, ``--quick``, ``--realtime`` and ``--hil udp://HOST:PORT``.
A bad configuration prints one line naming the key and exits with status 2,
before anything runs or any file is written.
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import re
import sys
import time
import tomllib

from testconfig.schema import ConfigError, load_config

__all__ = ["experiment_parser", "experiment_config", "experiment_setup", "Progress", "write_summary", "md_table", "report", "fail",
           "check_hil_url", "n_jobs_for", "run_parallel", "first_dof", "adaptation_ticks"]


def experiment_parser(description: str, default_out: str) -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--config", metavar="FILE", help="TOML file describing the experiment")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one configuration value (TOML syntax), repeatable")
    p.add_argument("--out", metavar="DIR", default=default_out, help=f"output folder (default {default_out})")
    p.add_argument("--quick", action="store_true", help="a short version (for tests)")
    p.add_argument("--realtime", action="store_true", help="pace every tick against the wall clock")
    p.add_argument("--hil", metavar="udp://HOST:PORT", default=None,
                   help="run against a hardware target (or `rig serve`) instead of the embedded rig")
    p.add_argument("--jobs", type=int, default=None, help="parallel runs (default: CPU count; 1 with --hil/--realtime)")
    return p


def fail(message: str, code: int = 2):
    """Print one line to stderr and exit (no traceback)."""
    print(f"error: {message}", file=sys.stderr)
    raise SystemExit(code)


def check_hil_url(url: str | None) -> None:
    if url is not None and not re.fullmatch(r"udp://[^:/\s]+:\d{1,5}", url):
        fail(f"--hil {url!r}: expected udp://HOST:PORT")


def experiment_config(args, base: dict) -> dict:
    """Load and validate the configuration, or exit with a one-line error."""
    check_hil_url(args.hil)
    try:
        return load_config(args.config, args.overrides, base=base)
    except ConfigError as e:
        fail(str(e))


def experiment_setup(args, base_config: pathlib.Path, quick: dict) -> tuple[dict, dict, pathlib.Path]:
    """An experiment's start: its base configuration, the validated configuration, the output folder.

    Reads ``base_config`` (TOML), merges ``quick`` into it section by section
    with ``--quick``, validates ``--config`` / ``--set`` on top (exits with a
    one-line error, before anything runs) and creates ``--out``.
    """
    base = tomllib.loads(pathlib.Path(base_config).read_text())
    if args.quick:
        for sec, vals in quick.items():
            base.setdefault(sec, {}).update(vals)
    cfg = experiment_config(args, base)
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    return base, cfg, out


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


def n_jobs_for(args) -> int:
    """Parallel runs: ``--jobs``, else the CPU count; one at a time with ``--hil`` or ``--realtime``."""
    import os
    return args.jobs or (1 if (args.hil or args.realtime) else (os.cpu_count() or 1))


def run_parallel(worker, jobs: list, n_jobs: int, progress: Progress) -> dict:
    """Run ``worker(job) -> (key, result, seconds)`` over ``jobs``; a fork pool when ``n_jobs > 1``.

    Returns ``{key: result}``; each finished job is reported on ``progress``.
    """
    results = {}
    if n_jobs > 1 and len(jobs) > 1:
        import multiprocessing as mp
        with mp.get_context("fork").Pool(min(n_jobs, len(jobs))) as pool:
            done = pool.imap_unordered(worker, jobs)
            for key, res, el in done:
                results[key] = res
                progress.finish(str(key), f"{res.stop_reason} in {el:.1f} s")
    else:
        for job in jobs:
            key, res, el = worker(job)
            results[key] = res
            progress.finish(str(key), f"{res.stop_reason} in {el:.1f} s")
    return results


def first_dof(d: dict, key: str):
    """A logged tick field as a 1-D array (its first element per tick)."""
    import numpy as np
    x = np.asarray(d[key])
    return x.reshape(len(x), -1)[:, 0]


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


def save_figure(fig, path: pathlib.Path, dpi: int = 100) -> pathlib.Path:
    """Lay out, write and close a matplotlib figure; return its path."""
    import matplotlib.pyplot as plt
    fig.tight_layout()
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path
