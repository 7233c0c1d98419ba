#!/usr/bin/env python3
"""Cost of the full hybrid-test loop against the bare physics step of the same model, in one run.

Prints JSON: the median microseconds per tick of the whole loop (rig,
controller, the loop, metrics and the MCAP log on) over several repeats, of
a plain Python loop of bare ``mujoco.mj_step`` on the same model, and of
``mujoco.mj_step(m, d, nstep=N)`` (the step inside C), with the ratios.

Each bare step is measured twice: as ``mujoco`` ships (its Python package
installs MuJoCo's profiler, ``mjcb_time``, which reads the clock ~26 times a
step) and with the profiler off, as the simulated rig runs it while active
(:mod:`rig.sim.profiler`). The ratios to the profiler-off steps are the
like-for-like ones: the same physics, the same C, and all that is left is
the loop's own cost; the ratios to the as-shipped steps are what a user's
plain Python loop would cost against ours.

* default: the numerical case (Table 1/2), adaptation phase, supervisor on;
  P_gu from the analytic plant, so the time goes to the loop.
* ``--rig``: the rig of section 5 (cascaded drive with friction compensation,
  LuGre friction, noisy and delayed sensors, two physics substeps per tick);
  its bare physics is ``n_sub`` steps per tick.

Goals (issue "the tick in compiled code"): numerical case <= 1.0x the Python
bare-step loop (never more than 2x), <= 1.2x the C-level step; the rig
<= 1.5x its bare physics steps per tick.

    python benchmarks/loop.py [--rig] [--seconds 5] [--repeats 5] [--no-log] [--live]

``--live`` measures, in the same run, the loop streaming to a Foxglove live view
(no client connected; the publisher thread serializes and sends what is due).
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
from runner.loop import run_hybrid_test  # noqa: E402
from rig.sim import profiler  # noqa: E402
from testconfig import load_config  # noqa: E402


def bare_python_us(model: mujoco.MjModel, n: int, steps_per_tick: int) -> float:
    """A plain Python loop of bare mj_step, per tick of ``steps_per_tick`` steps [us]."""
    d = mujoco.MjData(model)
    step = mujoco.mj_step
    t0 = time.perf_counter()
    for _ in range(n * steps_per_tick):
        step(model, d)
    return 1e6 * (time.perf_counter() - t0) / n


def bare_c_us(model: mujoco.MjModel, n: int, steps_per_tick: int) -> float:
    """``mj_step(m, d, nstep)`` inside C, per tick of ``steps_per_tick`` steps [us]."""
    d = mujoco.MjData(model)
    t0 = time.perf_counter()
    mujoco.mj_step(model, d, nstep=n * steps_per_tick)
    return 1e6 * (time.perf_counter() - t0) / n


def numerical_case(seconds: float):
    base = tomllib.loads((ROOT / "configs" / "numerical_study.toml").read_text())
    cfg = load_config(base=base, overrides=[f"run.duration_s={seconds}", "run.name=bench"])
    plant = {"m_act": 0.1, "d_act": 1.0, "k_act": 100.0, "m_exp": 0.02, "d_exp": 0.05, "k_exp": 1000.0}
    H = lumped_mass_gap_response([[0.1]], [[0.05]], [[1000.0]], [[1.0]], plant, 2 * math.pi * 50)
    return cfg, p_gu_from_response(H.reshape(1, 1, 1))


def the_rig(seconds: float):
    sys.path.insert(0, str(ROOT / "experiments"))
    from experiments import validation as val
    base = tomllib.loads(val.BASE_CONFIG.read_text())
    cfg = load_config(base=base, overrides=[*val.case_overrides(val.CASES[0]), f"run.duration_s={seconds}",
                                            "identification.settle_s=1", "identification.record_s=1",
                                            "run.name=bench"])
    ident = run_hybrid_test(cfg, None, identify_only=True)
    return cfg, np.array(ident.p_gu)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument("--rig", action="store_true", help="the rig of section 5 instead of the numerical case")
    ap.add_argument("--seconds", type=float, default=5.0, help="simulated seconds per repeat")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-log", action="store_true", help="measure without the MCAP log")
    ap.add_argument("--live", action="store_true",
                    help="also measure the loop streaming to a Foxglove live view (runlog.live), same run")
    args = ap.parse_args()
    cfg, p_gu = the_rig(args.seconds) if args.rig else numerical_case(args.seconds)
    from rig.make import make_driver
    rig = make_driver(cfg)
    model, n_sub = rig.model, rig.n_sub
    n = int(round(args.seconds / cfg.run.dt))
    run_hybrid_test(cfg, None, p_gu=p_gu)                        # compile (or load the cache) first
    loop, wall, py, c, py_off, c_off, live_loop = [], [], [], [], [], [], []
    shipped = profiler.installed()
    live = None
    if args.live:
        from runlog.live import LiveView
        live = LiveView(port=0)
    with tempfile.TemporaryDirectory() as tmp:
        for _ in range(args.repeats):
            py.append(bare_python_us(model, n, n_sub))
            c.append(bare_c_us(model, n, n_sub))
            profiler.hold_off()
            try:
                py_off.append(bare_python_us(model, n, n_sub))
                c_off.append(bare_c_us(model, n, n_sub))
            finally:
                profiler.release()
            t0 = time.perf_counter()
            res = run_hybrid_test(cfg, None if args.no_log else tmp, p_gu=p_gu)
            wall.append(1e6 * (time.perf_counter() - t0) / n)
            loop.append(res.stats["loop_us_per_tick"])
            assert res.stop_reason == "completed", res.message
            if live is not None:
                res = run_hybrid_test(cfg, None if args.no_log else tmp, p_gu=p_gu, live=live)
                live_loop.append(res.stats["loop_us_per_tick"])
    if live is not None:
        live.close()
    med = statistics.median
    out = {
        "case": "rig of section 5 (linear_rig, cascaded drive, noisy sensors)" if args.rig else "numerical case",
        "model": cfg.rig.model, "physics_steps_per_tick": n_sub, "ticks_per_repeat": n, "repeats": args.repeats,
        "logging": not args.no_log,
        "loop_us_per_tick_median": med(loop),
        "loop_us_per_tick_all": [round(x, 3) for x in loop],
        "run_incl_setup_and_log_close_us_per_tick_median": med(wall),
        "bare_python_mj_step_loop_us_per_tick_median": med(py),
        "bare_python_mj_step_loop_us_all": [round(x, 3) for x in py],
        "c_level_mj_step_nstep_us_per_tick_median": med(c),
        "mujoco_profiler_installed_as_shipped": shipped,
        "profiler_off_bare_python_mj_step_loop_us_per_tick_median": med(py_off),
        "profiler_off_bare_python_mj_step_loop_us_all": [round(x, 3) for x in py_off],
        "profiler_off_c_level_mj_step_nstep_us_per_tick_median": med(c_off),
        "profiler_us_per_tick_median": med(c) - med(c_off),
        "ratio_loop_over_python_bare": med(loop) / med(py),
        "ratio_loop_over_c_level": med(loop) / med(c),
        "ratio_loop_over_profiler_off_python_bare": med(loop) / med(py_off),
        "ratio_loop_over_profiler_off_c_level": med(loop) / med(c_off),
        # each repeat's loop against the bare steps measured just before it: a bare step on this VM ran
        # 1.3-1.4x slower while a process spun on the other vCPU, and as slow for seconds at a time with
        # the other vCPU idle (the host's load), so a ratio of medians can pair a slow spell with a fast one
        "ratio_loop_over_profiler_off_python_bare_median_of_repeats": med(x / y for x, y in zip(loop, py_off)),
        "ratio_loop_over_profiler_off_c_level_median_of_repeats": med(x / y for x, y in zip(loop, c_off)),
        **({"live_loop_us_per_tick_median": med(live_loop), "live_loop_us_per_tick_all": [round(x, 3) for x in live_loop],
            "ratio_live_over_loop": med(live_loop) / med(loop), "live_published": live.published,
            "live_dropped": live.dropped} if live is not None else {}),
        "goal": ("<= 1.5x its bare physics steps per tick" if args.rig else
                 "<= 1.0x the Python bare-step loop (never above 2x); moonshot <= 1.2x the C-level step"),
        "goal_note": "the loop runs with MuJoCo's profiler off; the profiler_off ratios compare like with like",
    }
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
