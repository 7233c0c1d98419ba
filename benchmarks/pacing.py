"""Benchmark: the Pacer alone, no work per tick. Prints one JSON object.

    python benchmarks/pacing.py [--seconds 60] [--rate 10000] [--spin-us 200]

Lateness is the tick's start minus its absolute deadline; overruns are ticks
later than the tolerance (half a period); VM preemption shows up as
multi-millisecond outliers in max and in skipped deadlines: they are counted,
never hidden.
"""
from __future__ import annotations

import argparse
import json
import os
import pathlib
import platform
import sys
import time

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from rig.pacing import OverrunStop, Pacer  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--rate", type=float, default=10_000.0, help="tick rate [Hz] (default 10 kHz)")
    ap.add_argument("--spin-us", type=float, default=200.0, help="spin before each deadline [us]")
    args = ap.parse_args(argv)
    n = max(1, int(round(args.seconds * args.rate)))
    p = Pacer(args.rate, spin_s=args.spin_us * 1e-6, max_consecutive_overruns=n + 1)
    t0 = time.perf_counter()
    p.start()
    stop = ""
    try:
        for _ in range(n):                  # bounded in count; skipped deadlines end it early in time
            tm = p.wait()
            p.mark_done()
            if tm.k >= n - 1:
                break
    except OverrunStop as e:                # cannot happen with the limit above; reported if it does
        stop = str(e)
    wall = time.perf_counter() - t0
    s = p.stats()
    out = {"benchmark": "pacing", "rate_hz": args.rate, "seconds": round(wall, 3), "spin_us": args.spin_us,
           "ticks": s["ticks"], "overruns": s["overruns"], "skipped_deadlines": s["skipped_total"],
           "max_consecutive_overruns": s["max_consecutive_overruns"], "tolerance_us": s["tolerance_us"],
           "lateness_us": {k: v for k, v in s["lateness"].items()},
           "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                       "loadavg_1min": round(os.getloadavg()[0], 2)}}
    if stop:
        out["stopped"] = stop
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
