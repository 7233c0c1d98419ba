#!/usr/bin/env python3
"""Benchmark: the run logger's cost to the loop and the writer's throughput. Prints one JSON object.

    python benchmarks/log.py [--ticks 600000] [--width 25] [--batch 256]
                             [--compression lz4|zstd|none] [--poll-ms 5] [--rate HZ] [--out FILE]

Phases, each of ``--ticks`` ticks of ``t`` + ``width - 1`` random-walk doubles:

1. throughput: ``record(t, *row)`` in a bare loop, then ``close()``:
   ``record()`` cost on a warm buffer (median of 40 windows of ``batch - 1``
   calls, no pipe write inside), the mean cost with the pipe writes, and the
   end-to-end throughput (first record to complete file); the file size per
   tick; the writer process's own rate (ticks it wrote per second spent
   writing them, from its ``end`` record); ``read_log`` of the file.
2. ``record_rows``: the same ticks handed over ``batch`` rows per call.
3. the writer alone, in this process: rows through ``runlog.child.McapFile``
   (built, compressed, written), no pipe, normal priority: messages per
   second, the writer's limit.
4. worst block: every ``record()`` call timed (and the final ``flush()``),
   optionally paced at ``--rate`` Hz, split into calls that only pack and
   calls that also write a batch to the pipe, with a histogram by decade.

Times are wall-clock ``time.perf_counter``. The machine is shared: figures
move with other jobs, so compare runs made side by side.
"""
from __future__ import annotations

import argparse
import datetime as dt
import json
import math
import os
import pathlib
import platform
import shutil
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from runlog import Field, McapLogger, read_log, read_metadata  # noqa: E402
from runlog.child import McapFile  # noqa: E402

_DECADES = ["<1us", "<10us", "<100us", "<1ms", "<10ms", "<100ms", "<1s", ">=1s"]


def _walk(width: int, n: int = 4096) -> np.ndarray:
    """``(n, width - 1)`` random-walk values: signals that compress like the real ones, roughly."""
    rng = np.random.default_rng(0)
    return np.cumsum(rng.normal(size=(n, width - 1)) * 1e-3, axis=0)


def _logger(a, fields, out: str) -> McapLogger:
    """The logger every phase that goes through the writer process opens (``--batch``, ``--compression``,
    ``--poll-ms``)."""
    return McapLogger(out, fields, batch=a.batch, compression=a.compression, poll_s=a.poll_ms * 1e-3)


def throughput(a, fields, walk, out: str) -> dict:
    """Phase 1: record() cost, end-to-end throughput, file size, the child's rate, read time."""
    pc = time.perf_counter
    t_open = pc()
    lg = _logger(a, fields, out)
    t_start = pc()
    rec = lg.record
    rows = [tuple(r) for r in walk.tolist()]
    row = rows[7]
    k = a.batch - 1
    windows = []
    for _ in range(40):  # windows of batch - 1 calls: no pipe write inside
        lg.flush()
        c0 = pc()
        for i in range(k):
            rec(i * 1e-4, *row)
        windows.append((pc() - c0) / k)
    warm = k * 40
    t0 = pc()
    for i in range(a.ticks):
        rec(i * 1e-4, *rows[i & 4095])
    t_rec = pc() - t0
    lg.close()
    t_total = pc() - t0
    size = os.path.getsize(out)
    end = read_metadata(out)["end"]
    c0 = pc()
    log = read_log(out)
    t_read = pc() - c0
    n = a.ticks + warm
    assert len(log.ticks["t"]) == n
    written = int(end["ticks_written"])
    return {
        "logger_startup_ms": 1e3 * (t_start - t_open),
        "record_warm_us_per_call": 1e6 * float(np.median(windows)),
        "record_burst_us_per_call": 1e6 * t_rec / a.ticks,
        "throughput_ticks_per_s": n / t_total,
        "file_bytes_per_tick": size / n,
        "file_mb": size / 1e6,
        "child_msgs_per_s": written / max(float(end["write_seconds"]), 1e-9),
        "child_write_seconds": float(end["write_seconds"]),
        "child_lifetime_seconds": float(end["writer_seconds"]),
        "read_log_s": t_read,
        "read_log_ticks": len(log.ticks["t"]),
    }


def rows_handover(a, fields, walk, out: str) -> dict:
    """Phase 2: record_rows() with ``batch`` rows per call."""
    pc = time.perf_counter
    n = a.ticks - a.ticks % a.batch
    block = np.empty((a.batch, a.width))
    lg = _logger(a, fields, out)
    spent = 0.0
    for j in range(0, n, a.batch):
        block[:, 0] = np.arange(j, j + a.batch) * 1e-4
        block[:, 1:] = walk[(np.arange(j, j + a.batch) & 4095)]
        c0 = pc()
        lg.record_rows(block)
        spent += pc() - c0
    lg.close()
    return {"record_rows_us_per_row": 1e6 * spent / n, "record_rows_rows_per_call": a.batch}


def writer_alone(a, fields, walk, out: str) -> dict:
    """Phase 3: the writer process's file writer (``runlog.child.McapFile``) in this process."""
    from runlog.fields import schema_text

    n = a.ticks - a.ticks % a.batch
    fd = os.open(out, os.O_WRONLY | os.O_CREAT | os.O_TRUNC)
    try:
        f = McapFile(fd, a.compression, chunk_size=1 << 20)
        cid = f.add_channel("/hybrid/tick", "cdr", f.add_schema("bench", "ros2msg", schema_text(fields).encode()))
        block = np.empty((a.batch, a.width))
        for j in range(0, n, a.batch):
            block[:, 0] = np.arange(j, j + a.batch) * 1e-4
            block[:, 1:] = walk[(np.arange(j, j + a.batch) & 4095)]
            f.add_ticks(cid, block)
        f.finish()
    finally:
        os.close(fd)
    return {"writer_alone_msgs_per_s": n / f.seconds, "writer_alone_us_per_msg": 1e6 * f.seconds / n}


def worst_block(a, fields, walk, out: str) -> dict:
    """Phase 4: every record() timed, paced or burst."""
    pc = time.perf_counter
    lg = _logger(a, fields, out)
    rec = lg.record
    rows = [tuple(r) for r in walk.tolist()]
    worst = [0.0, 0.0]  # calls that only pack / calls that also write a batch to the pipe
    hist = [[0] * 8, [0] * 8]
    period = 1.0 / a.rate if a.rate else 0.0
    floor, log10 = math.floor, math.log10
    b = a.batch
    t_begin = pc()
    for i in range(a.ticks):
        if period:
            while pc() - t_begin < i * period:
                pass
        c0 = pc()
        rec(i * 1e-4, *rows[i & 4095])
        d = pc() - c0
        w = 1 if i % b == b - 1 else 0
        if d > worst[w]:
            worst[w] = d
        hist[w][min(7, max(0, floor(log10(max(d, 1e-12))) + 7))] += 1
    c0 = pc()
    lg.flush()
    worst[1] = max(worst[1], pc() - c0)
    lg.close()
    return {
        "mode": f"paced at {a.rate:g} Hz" if a.rate else "burst",
        "worst_block_ms": 1e3 * max(worst),
        "pack_only": {"worst_ms": 1e3 * worst[0], "histogram": dict(zip(_DECADES, hist[0]))},
        "pipe_write": {"worst_ms": 1e3 * worst[1], "histogram": dict(zip(_DECADES, hist[1]))},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--ticks", type=int, default=600_000, help="ticks per phase (600k = 60 s at 10 kHz)")
    ap.add_argument("--width", type=int, default=25, help="float64 values per tick, t included")
    ap.add_argument("--batch", type=int, default=256, help="ticks per pipe write")
    ap.add_argument("--compression", default="lz4", choices=["lz4", "zstd", "none"])
    ap.add_argument("--poll-ms", type=float, default=5.0,
                    help="the writer's sleep on an empty pipe [ms] (5: the default and real time; a headless "
                         "run of the runner uses 0.5)")
    ap.add_argument("--rate", type=float, default=0.0,
                    help="pace the worst-block phase at this tick rate [Hz] (0: as fast as possible)")
    ap.add_argument("--out", default="", help="keep the phase-1 log here")
    a = ap.parse_args(argv)
    if a.width < 2 or a.ticks < a.batch:
        ap.error("need --width >= 2 and --ticks >= --batch")
    from importlib.metadata import version

    fields = [Field("t", unit="s")] + [Field(f"x{i}") for i in range(a.width - 1)]
    walk = _walk(a.width)
    tmp = tempfile.mkdtemp()
    try:
        res: dict = {
            "date": dt.date.today().isoformat(),
            "python": platform.python_version(),
            "mcap": version("mcap"),
            "numpy": np.__version__,
            "cpus": os.cpu_count(),
            "ticks": a.ticks,
            "width": a.width,
            "batch": a.batch,
            "compression": a.compression,
            "writer_poll_ms": a.poll_ms,
        }
        res.update(throughput(a, fields, walk, a.out or os.path.join(tmp, "throughput.mcap")))
        res.update(rows_handover(a, fields, walk, os.path.join(tmp, "rows.mcap")))
        res.update(writer_alone(a, fields, walk, os.path.join(tmp, "alone.mcap")))
        res["timed"] = worst_block(a, fields, walk, os.path.join(tmp, "timed.mcap"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)  # the logs themselves (not --out)
    print(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
