"""``rig log summary|plot|export LOG.mcap``: look into a run log without Foxglove.

* ``summary LOG [--json]``: topics (schema, encodings, message counts), duration,
  the ``run`` metadata, key metrics of the hybrid test when the fields exist
  (|gap|, mu, nu, power_in, energy outflow, violations), ``/events`` by kind,
  and ``lateness`` / ``compute_time`` percentiles in microseconds.
* ``plot LOG -f gap -f mu [-o out.png] [--t0 T] [--t1 T]``: one subplot per
  field against time, one line per array element (``-f theta[3]`` picks one).
* ``export LOG [-o out.csv|-] [-f field ...] [--t0 T] [--t1 T]``: CSV with a
  header row ``t, field or field[i] ...``.

Errors (missing file, not an MCAP file, unknown field) are one line on stderr
and a non-zero exit code.
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["register", "add_arguments", "run", "main", "summarize", "LogViewError"]

PROG = "rig log"


class LogViewError(Exception):
    """A user-facing error: printed as one line, exit code 1."""


# --------------------------------------------------------------------------- loading
def _load(path: str):
    from runlog import NotMcapError, read_log

    p = Path(path)
    if not p.exists():
        raise LogViewError(f"no such file: {path}")
    if p.is_dir():
        raise LogViewError(f"{path} is a directory, not an MCAP file")
    try:
        return read_log(p)
    except NotMcapError as e:
        raise LogViewError(str(e)) from None
    except OSError as e:
        raise LogViewError(f"cannot read {path}: {e.strerror or e}") from None
    except Exception as e:  # a damaged file: struct errors, bad compression, ...
        raise LogViewError(f"cannot read {path}: damaged MCAP file ({type(e).__name__}: {e})") from None


_SPEC = re.compile(r"^\s*([A-Za-z][A-Za-z0-9_]*)\s*(?:\[\s*(\d+)\s*\])?\s*$")


def _columns(log, specs: list[str] | None, *, default_all: bool) -> list[tuple[str, np.ndarray, str]]:
    """Resolve ``name`` / ``name[i]`` into ``(label, (N,) or (N,k) array, unit)``."""
    if not log.ticks:
        raise LogViewError(f"{log.path}: no tick channel (/hybrid/tick) in this file")
    if not len(log.ticks["t"]):
        raise LogViewError(f"{log.path}: the tick channel has no messages")
    units = {f.name: f.unit for f in log.fields}
    names = [f.name for f in log.fields]
    if not specs:
        if not default_all:
            raise LogViewError("choose fields with -f NAME (available: " + ", ".join(names) + ")")
        specs = [n for n in names if n != "t"]
    out = []
    for spec in specs:
        for part in spec.split(","):
            if not part.strip():
                continue
            m = _SPEC.match(part)
            if not m or m.group(1) not in log.ticks:
                raise LogViewError(f"unknown field '{part.strip()}'; available: " + ", ".join(names))
            name, idx = m.group(1), m.group(2)
            a = log.ticks[name]
            if idx is not None:
                i = int(idx)
                size = 1 if a.ndim == 1 else a.shape[1]
                if i >= size:
                    raise LogViewError(f"field '{name}' has {size} element(s); index {i} is out of range")
                a = a if a.ndim == 1 else a[:, i]
                label = f"{name}[{i}]" if size > 1 else name
            else:
                label = name
            out.append((label, a, units.get(name, "")))
    return out


def _window(t: np.ndarray, t0: float | None, t1: float | None) -> np.ndarray:
    sel = np.ones(len(t), bool)
    if t0 is not None:
        sel &= t >= t0
    if t1 is not None:
        sel &= t <= t1
    if len(t) and not sel.any():
        raise LogViewError(f"no ticks in the window t0={t0} t1={t1} (log spans {t[0]:g} .. {t[-1]:g} s)")
    return sel


# --------------------------------------------------------------------------- summary
def _pct_us(x: np.ndarray) -> dict[str, float]:
    x = x[np.isfinite(x)]
    if not len(x):
        return {}
    p50, p99, p999 = np.percentile(x, [50, 99, 99.9])
    return {"p50_us": 1e6 * p50, "p99_us": 1e6 * p99, "p99.9_us": 1e6 * p999, "max_us": 1e6 * float(x.max())}


def _f(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def summarize(log) -> dict[str, Any]:
    """The numbers ``rig log summary`` prints (JSON-ready; NaN becomes None)."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN slices give None
        return _summarize(log)


def _run_metrics(log, run: dict) -> tuple[dict[str, Any], str]:
    """The run metrics of :mod:`runner.metrics`, from the ticks and the configuration attached to the log."""
    if not log.ticks or not len(log.ticks.get("t", ())):
        return {}, "no tick channel"
    text = log.attachments.get("config.toml")
    if text is None:
        return {}, "no config.toml attached: the run metrics need the run's configuration"
    from runner.metrics import metrics_of_ticks
    from testconfig import ConfigError, loads_config
    try:
        cfg = loads_config(text)
    except ConfigError as e:
        return {}, f"the attached config.toml is not a valid configuration ({e})"
    try:
        y_amp = float(run["y_amp_m"]) if "y_amp_m" in run else None
    except ValueError:
        y_amp = None
    if y_amp is None:
        from runner.metrics import y_amp_vir
        y_amp = y_amp_vir(cfg)
    return metrics_of_ticks(log.ticks, cfg, y_amp=y_amp), ""


def _summarize(log) -> dict[str, Any]:
    ticks = log.ticks
    t = ticks.get("t")
    s: dict[str, Any] = {"file": str(log.path), "complete": log.complete, "size_bytes": log.path.stat().st_size}
    if t is not None and len(t):
        s["ticks"] = int(len(t))
        s["t_start"] = _f(t[0])
        s["t_end"] = _f(t[-1])
        s["duration_s"] = _f(t[-1] - t[0])
    elif log.start_ns is not None:
        s["duration_s"] = (log.end_ns - log.start_ns) * 1e-9
    s["topics"] = [
        {
            "topic": c.topic,
            "schema": c.schema_name,
            "schema_encoding": c.schema_encoding,
            "message_encoding": c.message_encoding,
            "messages": c.count,
        }
        for c in sorted(log.channels.values(), key=lambda c: c.id)
    ]
    run = dict(log.metadata.get("run", {}))
    s["run"] = run
    if "end" in log.metadata:
        s["end"] = log.metadata["end"]
    if "software" in log.metadata:
        s["software"] = log.metadata["software"]
    s["attachments"] = sorted(log.attachments)

    s["metrics"], s["metrics_note"] = _run_metrics(log, run)
    ends = [obj for _, obj in log.json.get("/summary", []) if isinstance(obj, dict)]
    if ends:
        from runner.metrics import outcome
        s["stop_reason"] = str(ends[-1].get("stop_reason", "?"))
        s["stop_message"] = str(ends[-1].get("message", ""))
        if s["metrics"]:
            s["outcome"] = outcome(s["stop_reason"], s["metrics"])

    ev: dict[str, int] = {}
    for _, obj in log.json.get("/events", []):
        k = str(obj.get("kind", "?")) if isinstance(obj, dict) else "?"
        ev[k] = ev.get(k, 0) + 1
    s["events"] = dict(sorted(ev.items()))

    timing = {}
    for name in ("lateness", "compute_time"):
        if name in ticks:
            a = ticks[name]
            d = _pct_us(a if a.ndim == 1 else a.max(axis=1))
            if d:
                timing[name] = d
    s["timing"] = timing
    return s


def _fmt(x: Any) -> str:
    if isinstance(x, float):
        return f"{x:.6g}"
    if isinstance(x, (list, tuple)):
        return "[" + ", ".join("–" if v is None else _fmt(v) for v in x) + "]"
    return str(x)


def _print_summary(s: dict[str, Any], out) -> None:
    w = out.write
    w(f"file        {s['file']}  ({s['size_bytes'] / 1e6:.2f} MB"
      + ("" if s["complete"] else ", INCOMPLETE: no footer, read up to the last complete record") + ")\n")
    if "ticks" in s:
        w(f"duration    {_fmt(s['duration_s'])} s  ({s['ticks']} ticks, t = {_fmt(s['t_start'])} .. {_fmt(s['t_end'])} s)\n")
    elif "duration_s" in s:
        w(f"duration    {s['duration_s']:.6g} s\n")
    if "end" in s:
        w(f"ended       {s['end'].get('status', '?')}"
          + (f" ({s['end']['reason']})" if s["end"].get("reason") else "") + "\n")
    w("topics\n")
    tw = max([len(c["topic"]) for c in s["topics"]] + [5])
    for c in s["topics"]:
        w(f"  {c['topic']:<{tw}}  {c['messages']:>9}  {c['schema']} ({c['schema_encoding']}/{c['message_encoding']})\n")
    if s["attachments"]:
        w("attachments " + ", ".join(s["attachments"]) + "\n")
    if s["run"]:
        w("run\n")
        for k, v in s["run"].items():
            w(f"  {k} = {v}\n")
    if "stop_reason" in s:
        w(f"stopped     {s['stop_reason']}" + (f": {s['stop_message']}" if s["stop_message"] else "")
          + (f"; outcome: {s['outcome']}" if "outcome" in s else "") + "\n")
    if s["metrics"]:
        w("metrics (adaptation phase; runner.metrics)\n")
        for k, v in s["metrics"].items():
            w(f"  {k:<28} {_fmt(v)}\n")
    elif s.get("metrics_note"):
        w(f"metrics     none: {s['metrics_note']}\n")
    if s["events"]:
        w("events      " + ", ".join(f"{k} {v}" for k, v in s["events"].items()) + "\n")
    if s["timing"]:
        w(f"timing [us] {'p50':>10} {'p99':>10} {'p99.9':>10} {'max':>10}\n")
        for k, d in s["timing"].items():
            if d:
                w(f"  {k:<10}{d['p50_us']:>10.1f} {d['p99_us']:>10.1f} {d['p99.9_us']:>10.1f} {d['max_us']:>10.1f}\n")


def _cmd_summary(args) -> int:
    log = _load(args.log)
    s = summarize(log)
    if args.json:
        json.dump(s, sys.stdout, indent=2, allow_nan=False, default=str)
        sys.stdout.write("\n")
    else:
        _print_summary(s, sys.stdout)
    return 0


# --------------------------------------------------------------------------- plot
def _envelope(t: np.ndarray, y: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """Min/max decimation keeping the envelope of long signals."""
    n = len(t)
    if n <= max_points:
        return t, y
    k = int(math.ceil(n / (max_points // 2)))
    m = (n // k) * k
    tb = t[:m].reshape(-1, k)
    yb = y[:m].reshape(-1, k)
    lo = np.argmin(np.where(np.isnan(yb), np.inf, yb), axis=1)
    hi = np.argmax(np.where(np.isnan(yb), -np.inf, yb), axis=1)
    first = np.minimum(lo, hi)
    second = np.maximum(lo, hi)
    r = np.arange(len(tb))
    tt = np.column_stack([tb[r, first], tb[r, second]]).ravel()
    yy = np.column_stack([yb[r, first], yb[r, second]]).ravel()
    if m < n:
        tt, yy = np.concatenate([tt, t[m:]]), np.concatenate([yy, y[m:]])
    return tt, yy


def _cmd_plot(args) -> int:
    log = _load(args.log)
    cols = _columns(log, args.field, default_all=False)
    t = log.ticks["t"]
    sel = _window(t, args.t0, args.t1)
    out = Path(args.output) if args.output else Path(args.log).with_suffix(".png")

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(10, 1.2 + 2.0 * len(cols)), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(len(cols), 1, sharex=True, squeeze=False)[:, 0]
    ts = t[sel]
    for ax, (label, a, unit) in zip(axes, cols):
        a = a[sel]
        a2 = a[:, None] if a.ndim == 1 else a
        for j in range(a2.shape[1]):
            tt, yy = _envelope(ts, a2[:, j], 20000)
            ax.plot(tt, yy, lw=0.8, label=f"{label}[{j}]" if a2.shape[1] > 1 else label)
        ax.set_ylabel(f"{label} [{unit}]" if unit else label)
        ax.grid(True, alpha=0.3)
        if 1 < a2.shape[1] <= 12:
            ax.legend(loc="upper right", fontsize="small", ncol=min(6, a2.shape[1]))
    axes[-1].set_xlabel("t [s]")
    title = Path(args.log).name
    run = log.metadata.get("run", {})
    if run.get("name") or run.get("experiment"):
        title += f"  ({run.get('name') or run.get('experiment')})"
    fig.suptitle(title, fontsize="medium")
    try:
        fig.savefig(out, dpi=args.dpi)
    except OSError as e:
        raise LogViewError(f"cannot write {out}: {e.strerror or e}") from None
    print(out)
    return 0


# --------------------------------------------------------------------------- export
def _cmd_export(args) -> int:
    log = _load(args.log)
    cols = _columns(log, args.field, default_all=True)
    t = log.ticks["t"]
    sel = _window(t, args.t0, args.t1)
    header = ["t"]
    blocks = [t[sel][:, None]]
    for label, a, _ in cols:
        if label == "t":
            continue
        a = a[sel]
        if a.ndim == 1:
            header.append(label)
            blocks.append(a[:, None])
        else:
            header += [f"{label}[{i}]" for i in range(a.shape[1])]
            blocks.append(a)
    table = np.hstack(blocks)
    if args.output == "-":
        _write_csv(sys.stdout, header, table)
        return 0
    out = Path(args.output) if args.output else Path(args.log).with_suffix(".csv")
    try:
        with open(out, "w", newline="") as fh:
            _write_csv(fh, header, table)
    except OSError as e:
        raise LogViewError(f"cannot write {out}: {e.strerror or e}") from None
    print(f"{out}  ({table.shape[0]} rows x {table.shape[1]} columns)", file=sys.stderr)
    return 0


def _write_csv(fh, header: list[str], table: np.ndarray) -> None:
    fh.write(",".join(header) + "\n")
    # %.17g round-trips float64 exactly
    np.savetxt(fh, table, fmt="%.17g", delimiter=",")


# --------------------------------------------------------------------------- CLI glue
def add_arguments(subparsers) -> None:
    """Add ``summary``, ``plot`` and ``export`` to an argparse subparsers action."""
    p = subparsers.add_parser("summary", help="topics, duration, run metadata and key metrics",
                              description="Topics, duration, run metadata and key metrics of a run log.")
    p.add_argument("log", metavar="LOG", help="MCAP file")
    p.add_argument("--json", action="store_true", help="print JSON")
    p.set_defaults(log_func=_cmd_summary)

    p = subparsers.add_parser("plot", help="PNG of chosen fields against time",
                              description="PNG of chosen tick fields against time, one subplot per field.")
    p.add_argument("log", metavar="LOG", help="MCAP file")
    p.add_argument("-f", "--field", action="append", metavar="NAME",
                   help="field to plot (repeat; NAME[i] picks one element; a,b also works)")
    p.add_argument("-o", "--output", metavar="PNG", help="output file (default: LOG with .png)")
    p.add_argument("--t0", type=float, help="start time [s]")
    p.add_argument("--t1", type=float, help="end time [s]")
    p.add_argument("--dpi", type=int, default=120)
    p.set_defaults(log_func=_cmd_plot)

    p = subparsers.add_parser("export", help="CSV of the tick channel",
                              description="CSV of tick fields with a header row (t, then field or field[i]).")
    p.add_argument("log", metavar="LOG", help="MCAP file")
    p.add_argument("-f", "--field", action="append", metavar="NAME",
                   help="field to export (repeat; default: all)")
    p.add_argument("-o", "--output", metavar="CSV", help="output file, '-' for stdout (default: LOG with .csv)")
    p.add_argument("--t0", type=float, help="start time [s]")
    p.add_argument("--t1", type=float, help="end time [s]")
    p.set_defaults(log_func=_cmd_export)


def register(subparsers) -> None:
    """Register ``rig log ...`` on the ``rig`` CLI."""
    p = subparsers.add_parser("log", help="inspect MCAP run logs (summary, plot, export)",
                              description="Inspect MCAP run logs written by the runner (runlog).")
    sub = p.add_subparsers(dest="log_cmd", metavar="{summary,plot,export}")
    add_arguments(sub)
    p.set_defaults(func=run, log_parser=p)


def run(args) -> int:
    func = getattr(args, "log_func", None)
    if func is None:
        parser = getattr(args, "log_parser", None)
        if parser is not None:
            parser.print_help(sys.stderr)
        else:
            print(f"{PROG}: error: choose summary, plot or export", file=sys.stderr)
        return 2
    try:
        return func(args)
    except LogViewError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 1


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog=PROG, description="Inspect MCAP run logs written by the runner (runlog).")
    sub = ap.add_subparsers(dest="log_cmd", metavar="{summary,plot,export}")
    add_arguments(sub)
    ap.set_defaults(log_parser=ap)
    return run(ap.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
