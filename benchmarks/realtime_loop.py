#!/usr/bin/env python3
"""The paced loop at 10 kHz against this machine's own floor, measured in the same run. Prints JSON.

1. The floor: a bare :class:`rig.pacing.Pacer` spinning alone at the rate for
   the same time (no work per tick): the lateness this VM's stalls cause
   whatever the code does.
2. The loop: the numerical case (Table 1/2), embedded compiled rig, logging
   on, ``--realtime`` (one compiled tick per deadline).

Both report lateness p50/p99/p99.9/max, overruns, skipped deadlines and the
CPU the process burnt per second of wall time (the pacer spins the whole
period at 10 kHz: that is one core). Ratios of the loop's percentiles to the
floor's are the figures that mean something on a shared VM; every skip of the
loop must be an ``overrun`` event in its log.

    python benchmarks/realtime_loop.py [--seconds 60] [--dt 1e-4]
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import sys
import tempfile
import time
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from controller.identification import p_gu_from_response  # noqa: E402
from controller.plants import lumped_mass_gap_response  # noqa: E402
from rig.pacing import Pacer  # noqa: E402
from runlog import read_json_channel, read_ticks  # noqa: E402
from runner.loop import run_hybrid_test  # noqa: E402
from testconfig import load_config  # noqa: E402


def floor(rate: float, seconds: float, spin_s: float) -> dict:
    """The bare pacer alone: lateness of a loop that does nothing."""
    n = max(1, int(round(seconds * rate)))
    p = Pacer(rate, spin_s=spin_s, max_consecutive_overruns=n + 1)
    cpu0, t0 = time.process_time(), time.perf_counter()
    p.start()
    for _ in range(n):
        tm = p.wait()
        p.mark_done()
        if tm.k >= n - 1:
            break
    wall = time.perf_counter() - t0
    s = p.stats()
    return {"ticks": s["ticks"], "overruns": s["overruns"], "skipped_deadlines": s["skipped_total"],
            "lateness_us": s["lateness"], "cpu_per_wall_s": round((time.process_time() - cpu0) / wall, 3)}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--dt", type=float, default=1e-4, help="control period [s]")
    args = ap.parse_args()
    base = tomllib.loads((ROOT / "configs" / "numerical_study.toml").read_text())
    cfg = load_config(base=base, overrides=[f"run.duration_s={args.seconds}", f"run.dt={args.dt}",
                                            "run.name=realtime", "realtime.max_consecutive_overruns=1000000"])
    plant = {"m_act": 0.1, "d_act": 1.0, "k_act": 100.0, "m_exp": 0.02, "d_exp": 0.05, "k_exp": 1000.0}
    H = lumped_mass_gap_response([[0.1]], [[0.05]], [[1000.0]], [[1.0]], plant, 2 * math.pi * 50)
    p_gu = p_gu_from_response(H.reshape(1, 1, 1))
    run_hybrid_test(load_config(base=base, overrides=["run.duration_s=0.01"]), None, p_gu=p_gu)   # compile first
    bare = floor(1 / args.dt, args.seconds, cfg.realtime.spin_s)
    with tempfile.TemporaryDirectory() as tmp:
        cpu0, t0 = time.process_time(), time.perf_counter()
        res = run_hybrid_test(cfg, tmp, p_gu=p_gu, realtime=True)
        cpu = (time.process_time() - cpu0) / (time.perf_counter() - t0)
        d = read_ticks(res.log_path)
        skips = [m for _, m in read_json_channel(res.log_path, "/events") if m["kind"] == "overrun"]
    pacing = res.stats["pacing"]
    lat = d["lateness"][d["phase"] == 1] * 1e6
    t = d["t"]
    expected = int(round(args.seconds / args.dt))
    fl, lo = bare["lateness_us"], pacing["lateness"]

    def ratio(key):
        return round(lo[key] / fl[key], 3) if fl[key] else None
    out = {
        "rate_hz": 1 / args.dt, "seconds": args.seconds, "stop_reason": res.stop_reason,
        "floor_bare_pacer": bare,
        "loop": {"ticks_logged": int(len(t)), "ticks_expected": expected,
                 "deadlines_skipped": pacing["skipped_total"], "overruns": pacing["overruns"],
                 "lateness_us": lo, "compute_us": pacing["compute"], "cpu_per_wall_s": round(cpu, 3),
                 "logged_lateness_us": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                                        "p99.9": float(np.percentile(lat, 99.9)), "max": float(lat.max())},
                 "skip_ahead_events_logged": len(skips),
                 "deadlines_skipped_in_log": int(sum(m["data"]["skipped"] for m in skips)) if skips else 0},
        "ratio_to_floor": {"p99": ratio("p99_us"), "p99_9": ratio("p99_9_us"), "max": ratio("max_us")},
        "goal": "lateness p99 and p99.9 <= 1.2x the floor's; every skipped deadline an overrun event in the log",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "loadavg_1min": round(os.getloadavg()[0], 2)},
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
