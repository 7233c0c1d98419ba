#!/usr/bin/env python3
"""The paced loop at 10 kHz against this machine's own floor, measured in the same run. Prints JSON.

1. The floor: a bare :class:`rig.pacing.Pacer` spinning alone at the rate for
   the same time (no work per tick): the lateness this VM's stalls cause
   whatever the code does.
2. The loop: the numerical case (Table 1/2), embedded compiled rig, logging
   on, ``--realtime`` (one compiled tick per deadline).

The two alternate in ``--slices`` slices (default 6 of 10 s each): this VM's
stalls come and go over tens of seconds (a bare pacer's p99 went from 0.24
to 21 us from one 10 s stretch to the next), so a floor measured for a minute
before the loop would compare the loop with another minute. Both report
lateness p50/p99/p99.9/max over all their slices, overruns, skipped deadlines
and the CPU the process burnt per second of wall time (the pacer spins the
whole period at 10 kHz: that is one core), and each slice's p99 and p99.9.
Ratios of the loop's percentiles to the floor's are the figures that mean
something on a shared VM (pooled, and the medians over the slices); every
skip of the loop must be an ``overrun`` event in its log.

    python benchmarks/realtime_loop.py [--seconds 60] [--dt 1e-4] [--slices 6]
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
from rig.pacing import Pacer, summary_us  # noqa: E402
from runlog import read_json_channel, read_ticks  # noqa: E402
from runner.loop import run_hybrid_test  # noqa: E402
from testconfig import load_config  # noqa: E402


def floor(rate: float, seconds: float, spin_s: float) -> tuple[dict, np.ndarray]:
    """The bare pacer alone: the counts of a loop that does nothing, and its lateness per tick [ns]."""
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
    return ({"ticks": p.ticks, "overruns": p.overruns, "skipped_deadlines": p.skipped_total,
             "cpu_s": time.process_time() - cpu0, "wall_s": wall}, p.lateness_ns())


def loop(cfg, p_gu, tmp: str) -> tuple[dict, np.ndarray, np.ndarray]:
    """One paced run: its counts, and the lateness and compute time [ns] of its logged ticks."""
    cpu0, t0 = time.process_time(), time.perf_counter()
    res = run_hybrid_test(cfg, tmp, p_gu=p_gu, realtime=True)
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - t0
    d = read_ticks(res.log_path)
    skips = [m for _, m in read_json_channel(res.log_path, "/events") if m["kind"] == "overrun"]
    pacing = res.stats["pacing"]
    ph = d["phase"] == 1
    counts = {"stop_reason": res.stop_reason, "ticks_logged": int(len(d["t"])),
              "deadlines_skipped": pacing["skipped_total"], "overruns": pacing["overruns"],
              "skip_ahead_events_logged": len(skips),
              "deadlines_skipped_in_log": int(sum(m["data"]["skipped"] for m in skips)),
              "cpu_s": cpu, "wall_s": wall}
    return counts, d["lateness"][ph] * 1e9, d["compute_time"][ph] * 1e9


def _ratio(a: float, b: float):
    return round(a / b, 3) if b else None


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--seconds", type=float, default=60.0, help="of the floor and of the loop each [s]")
    ap.add_argument("--dt", type=float, default=1e-4, help="control period [s]")
    ap.add_argument("--slices", type=int, default=6,
                    help="the floor and the loop alternate in this many slices of seconds/slices each")
    args = ap.parse_args()
    if args.slices < 1:
        ap.error(f"--slices must be >= 1, got {args.slices}")
    base = tomllib.loads((ROOT / "configs" / "numerical_study.toml").read_text())
    slice_s = args.seconds / args.slices
    cfg = load_config(base=base, overrides=[f"run.duration_s={slice_s}", f"run.dt={args.dt}",
                                            "run.name=realtime", "realtime.max_consecutive_overruns=1000000"])
    plant = {"m_act": 0.1, "d_act": 1.0, "k_act": 100.0, "m_exp": 0.02, "d_exp": 0.05, "k_exp": 1000.0}
    H = lumped_mass_gap_response([[0.1]], [[0.05]], [[1000.0]], [[1.0]], plant, 2 * math.pi * 50)
    p_gu = p_gu_from_response(H.reshape(1, 1, 1))
    run_hybrid_test(load_config(base=base, overrides=["run.duration_s=0.01"]), None, p_gu=p_gu)   # compile first
    floors, loops, f_lat, l_lat, l_comp, per_slice = [], [], [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.slices):
            fc, fl = floor(1 / args.dt, slice_s, cfg.realtime.spin_s)
            lc, ll, lcomp = loop(cfg, p_gu, tmp)
            floors.append(fc)
            loops.append(lc)
            f_lat.append(fl)
            l_lat.append(ll)
            l_comp.append(lcomp)
            fp, lp = summary_us(fl), summary_us(ll)
            per_slice.append({"floor_p99_us": fp["p99_us"], "loop_p99_us": lp["p99_us"],
                              "floor_p99_9_us": fp["p99_9_us"], "loop_p99_9_us": lp["p99_9_us"],
                              "stop_reason": lc["stop_reason"]})
    fl, lo = summary_us(np.concatenate(f_lat)), summary_us(np.concatenate(l_lat))

    def total(rows, key):
        return sum(r[key] for r in rows)
    expected = args.slices * int(round(slice_s / args.dt))
    out = {
        "rate_hz": 1 / args.dt, "seconds": args.seconds, "slices": args.slices,
        "floor_bare_pacer": {"ticks": total(floors, "ticks"), "overruns": total(floors, "overruns"),
                             "skipped_deadlines": total(floors, "skipped_deadlines"), "lateness_us": fl,
                             "cpu_per_wall_s": round(total(floors, "cpu_s") / total(floors, "wall_s"), 3)},
        "loop": {"stop_reasons": sorted({r["stop_reason"] for r in loops}),
                 "ticks_logged": total(loops, "ticks_logged"), "ticks_expected": expected,
                 "deadlines_skipped": total(loops, "deadlines_skipped"), "overruns": total(loops, "overruns"),
                 "lateness_us": lo, "compute_us": summary_us(np.concatenate(l_comp)),
                 "cpu_per_wall_s": round(total(loops, "cpu_s") / total(loops, "wall_s"), 3),
                 "skip_ahead_events_logged": total(loops, "skip_ahead_events_logged"),
                 "deadlines_skipped_in_log": total(loops, "deadlines_skipped_in_log")},
        "ratio_to_floor": {"p99": _ratio(lo["p99_us"], fl["p99_us"]), "p99_9": _ratio(lo["p99_9_us"], fl["p99_9_us"]),
                           "max": _ratio(lo["max_us"], fl["max_us"])},
        "ratio_to_floor_median_of_slices": {
            "p99": _ratio(*np.median([[r["loop_p99_us"], r["floor_p99_us"]] for r in per_slice], axis=0)),
            "p99_9": _ratio(*np.median([[r["loop_p99_9_us"], r["floor_p99_9_us"]] for r in per_slice], axis=0))},
        "per_slice": per_slice,
        "goal": "lateness p99 and p99.9 <= 1.2x the floor's; every skipped deadline an overrun event in the log",
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "loadavg_1min": round(os.getloadavg()[0], 2)},
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
