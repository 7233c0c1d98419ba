#!/usr/bin/env python3
"""Cost of the full hybrid-test loop against the bare physics step, same model, same run.

Prints JSON: median microseconds per tick of the whole loop (read, controller,
write, MCAP logging on) over several repeats, and of a bare ``mj_step`` of the
same model, and their ratio. The plant is the numerical case (Table 1/2) in
the adaptation phase with the supervisor on; P_gu comes from the analytic
plant so the benchmark spends its time in the loop, not in identification.

    python benchmarks/loop.py [--seconds 5] [--repeats 5] [--no-log]
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import statistics
import sys
import tempfile
import time
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from controller.identification import p_gu_from_response  # noqa: E402
from controller.plants import lumped_mass_gap_response  # noqa: E402
from models_mjcf import model_path  # noqa: E402
from testconfig import load_config  # noqa: E402
from runner.loop import run_hybrid_test  # noqa: E402


def bare_step_us(n: int) -> float:
    m = mujoco.MjModel.from_xml_path(str(model_path("numerical_case")))
    d = mujoco.MjData(m)
    d.ctrl[0] = 1e-3
    step = mujoco.mj_step
    t0 = time.perf_counter()
    for _ in range(n):
        step(m, d)
    return 1e6 * (time.perf_counter() - t0) / n


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per repeat")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-log", action="store_true", help="measure without the MCAP log")
    args = ap.parse_args()
    base = tomllib.loads((ROOT / "configs" / "numerical_study.toml").read_text())
    cfg = load_config(base=base, overrides=[f"run.duration_s={args.seconds}"])
    plant = {"m_act": 0.1, "d_act": 1.0, "k_act": 100.0, "m_exp": 0.02, "d_exp": 0.05, "k_exp": 1000.0}
    H = lumped_mass_gap_response([[0.1]], [[0.05]], [[1000.0]], [[1.0]], plant, 2 * math.pi * 50)
    p_gu = p_gu_from_response(H.reshape(1, 1, 1))
    n = int(round(args.seconds / cfg["run"]["dt"]))
    loop, bare, wall = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.repeats):
            bare.append(bare_step_us(n))
            t0 = time.perf_counter()
            res = run_hybrid_test(cfg, None if args.no_log else tmp, p_gu=p_gu)
            wall.append(1e6 * (time.perf_counter() - t0) / n)
            loop.append(res.stats["loop_us_per_tick"])
            assert res.stop_reason == "completed", res.message
    out = {
        "model": "numerical_case", "ticks_per_repeat": n, "repeats": args.repeats,
        "logging": not args.no_log,
        "loop_us_per_tick_median": statistics.median(loop),
        "loop_us_per_tick_all": [round(x, 3) for x in loop],
        "loop_incl_setup_and_log_close_us_per_tick_median": statistics.median(wall),
        "bare_mj_step_us_median": statistics.median(bare),
        "bare_mj_step_us_all": [round(x, 3) for x in bare],
        "ratio_loop_over_bare": statistics.median(loop) / statistics.median(bare),
        "goal_ratio": 3.0,
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
