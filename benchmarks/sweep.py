#!/usr/bin/env python3
"""Throughput of ``rig sweep``: a fixed 64-run sweep on a dask ``LocalCluster`` with 1 and 2 workers, in one run.

Prints JSON: for each worker count the wall time, runs per minute, the sum
of the runs' own times (measured inside each run, from its configuration to
its result) and the sweep machinery's overhead per run (wall time x workers
minus the runs' own time, over the runs' own time), and the speed-up from
1 to 2 workers. Also the same sweep in this process (no executor), the
floor of the machinery.

Goals (issue "your own tests at scale"): >= 1.8x from 1 to 2 workers on this
2-core machine; overhead < 5 % of a run's own time.

The sweep: the rig of section 5 at 10 Hz (configs/validation.toml) with
P_gu given (no identification), 2 s of adaptation, over 8 values of mu_init
x 8 of Delta_down a_mu; logs off (``--logs none``), as a large study runs.

    python benchmarks/sweep.py [--runs 64] [--seconds 2]
"""
from __future__ import annotations

import argparse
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

from runner.sweep import load_sweep, run_sweep  # noqa: E402


def _sweep_file(tmp: pathlib.Path, runs: int, seconds: float) -> pathlib.Path:
    from runner.loop import run_hybrid_test
    from testconfig import load_config
    base = ROOT / "configs" / "validation.toml"
    cfg = load_config(base, ["identification.settle_s=1", "identification.record_s=1"])
    p_gu = run_hybrid_test(cfg, None, identify_only=True).p_gu
    n = int(round(math.sqrt(runs)))
    m = runs // n
    text = base.read_text().replace('source = "identify"', f'source = "config"\np_gu = {json.dumps(p_gu)}')
    (tmp / "base.toml").write_text(text)
    f = tmp / "bench.toml"
    f.write_text(f'''[sweep]
name = "bench"
base = "base.toml"
set = ["run.duration_s={seconds}"]
map = ["adaptation.mu_init", "supervisor.da_mu_down"]
[[axis]]
key = "adaptation.mu_init"
logspace = [2, 4, {n}]
[[axis]]
key = "supervisor.da_mu_down"
logspace = [-4, -2, {m}]
''')
    return f


def _one(sweep, out: pathlib.Path, workers: int | None) -> dict:
    shutil.rmtree(out, ignore_errors=True)
    if workers is None:
        t0 = time.perf_counter()
        res = run_sweep(sweep, out, None, logs="none")
        wall = time.perf_counter() - t0
        used = 1
    else:
        from distributed import Client, LocalCluster
        with LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
                          silence_logs=40) as cluster, Client(cluster) as client:
            # warm the workers (imports, numba's cache) as a long sweep has them warm
            client.run(lambda: __import__("runner.sweep") and None)
            t0 = time.perf_counter()
            res = run_sweep(sweep, out, client.get_executor(), logs="none")
            wall = time.perf_counter() - t0
        used = workers
    own = sum(r["seconds"] for r in res)
    return {"workers": workers or "this process", "runs": len(res), "wall_s": wall,
            "runs_per_minute": 60.0 * len(res) / wall, "run_own_s_sum": own, "run_own_s_median":
            sorted(r["seconds"] for r in res)[len(res) // 2],
            "overhead_per_run_rel": (wall * used - own) / own,
            "outcomes": {o: sum(r["outcome"] == o for r in res) for o in {r["outcome"] for r in res}}}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--runs", type=int, default=64)
    ap.add_argument("--seconds", type=float, default=2.0, help="adaptation phase of each run [s]")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        sweep = load_sweep(_sweep_file(tmp, args.runs, args.seconds))
        here = _one(sweep, tmp / "here", None)
        w1 = _one(sweep, tmp / "w1", 1)
        w2 = _one(sweep, tmp / "w2", 2)
    out = {"benchmark": "sweep", "machine": {"cpus": os.cpu_count(), "python": platform.python_version()},
           "runs": args.runs, "adaptation_s": args.seconds, "this_process": here, "local_cluster_1": w1,
           "local_cluster_2": w2, "speedup_1_to_2": w2["runs_per_minute"] / w1["runs_per_minute"],
           "goals": {"speedup_1_to_2 >= 1.8": w2["runs_per_minute"] / w1["runs_per_minute"] >= 1.8,
                     "overhead_per_run < 5 % (1 worker)": w1["overhead_per_run_rel"] < 0.05}}
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
