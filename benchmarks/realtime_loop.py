#!/usr/bin/env python3
"""The paced hybrid-test loop on the embedded rig, logging on: lateness, overruns, logging stalls.

Runs the numerical case (Table 1/2, supervised, analytic P_gu) with
``realtime=True`` at ``1/run.dt`` (10 kHz by default) for ``--seconds`` of
wall time and prints JSON: the pacer's lateness and compute-time
percentiles, overruns and skipped deadlines (every late tick is counted, a
skipped deadline is a recorded gap, no tick is lost without a record), the
same figures read back from the MCAP log, and the worst tick-to-tick stall.

    python benchmarks/realtime_loop.py [--seconds 60] [--dt 1e-4]
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import tempfile
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from controller.identification import p_gu_from_response  # noqa: E402
from controller.plants import lumped_mass_gap_response  # noqa: E402
from testconfig import load_config  # noqa: E402
from runner.loop import run_hybrid_test  # noqa: E402
from runlog import read_json_channel, read_ticks  # noqa: E402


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
    with tempfile.TemporaryDirectory() as tmp:
        res = run_hybrid_test(cfg, tmp, p_gu=p_gu_from_response(H.reshape(1, 1, 1)), realtime=True)
        d = read_ticks(res.log_path)
        skips = [m for _, m in read_json_channel(res.log_path, "/events") if m["kind"] == "overrun"]
    pacing = res.stats["pacing"]
    lat = d["lateness"] * 1e6
    t = d["t"]
    expected = int(round(args.seconds / args.dt))
    out = {
        "rate_hz": 1 / args.dt, "seconds": args.seconds, "stop_reason": res.stop_reason,
        "ticks_logged": int(len(t)), "ticks_expected": expected,
        "deadlines_skipped": pacing["skipped_total"], "overruns": pacing["overruns"],
        "lateness_us": pacing["lateness"], "compute_us": pacing["compute"],
        "logged_lateness_us": {"p50": float(np.percentile(lat, 50)), "p99": float(np.percentile(lat, 99)),
                               "p99.9": float(np.percentile(lat, 99.9)), "max": float(lat.max())},
        "ticks_with_lateness_record": int(np.isfinite(lat).sum()),
        "skip_ahead_events_logged": len(skips),
        "deadlines_skipped_in_log": int(sum(m["data"]["skipped"] for m in skips)) if skips else 0,
        "goal": "p99 lateness <= 50 us, no tick lost without a record",
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
