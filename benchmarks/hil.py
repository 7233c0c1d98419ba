"""Benchmark: host (UdpRigDriver) <-> `rig serve` (SimRig) over loopback. Prints one JSON object.

    python benchmarks/hil.py [--seconds 10] [--rates 1000,2000]

For each rate an emulator process is started (127.0.0.1, --once), the host
runs a sine demand for the given time, then disables and says BYE. Reported:
the round trip (host send of a command -> host receipt of the measurement
echoing it, minus the time the command waited at the target), the host's
lost / late / superseded counts, the target's counters and its own pacing.
"""
from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import platform
import select
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from rig.driver import Command, SafetyStop  # noqa: E402
from rig.hil.udp import UdpRigDriver  # noqa: E402


def one_rate(rate: float, seconds: float, watchdog_ms: float) -> dict:
    dt = 1.0 / rate
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryDirectory() as tmp:
        log = pathlib.Path(tmp) / "serve.log"
        with open(log, "w") as err:
            p = subprocess.Popen([sys.executable, "-m", "rigcli.serve", "--set", f"run.dt={dt!r}", "--once",
                                  "--max-seconds", str(seconds + 30),
                                  "--set", f"target.watchdog_s={watchdog_ms / 1000!r}"],
                                 stdout=subprocess.PIPE, stderr=err, text=True, cwd=ROOT, env=env)
        result: dict = {"rate_hz": rate}
        try:
            r, _, _ = select.select([p.stdout], [], [], 30)
            line = p.stdout.readline().strip() if r else ""
            if not line.startswith("listening "):
                raise RuntimeError(f"rig serve did not start: {line!r} {log.read_text()}")
            d = UdpRigDriver(line.split()[-1], max_outage_s=0.2, max_lost=10**9)
            n = int(round(seconds * rate))
            cmd = Command(position_demand=np.zeros(1))
            t0 = time.perf_counter()
            ticks = 0
            try:
                d.configure()
                d.activate()
                for i in range(n):
                    d.read()
                    cmd.position_demand[0] = 1e-3 * math.sin(2 * math.pi * 5.0 * i * dt)
                    d.write(cmd)
                    ticks += 1
                    if i & 1023 == 0:
                        d.events()                 # as the loop does: keep the event list drained
                d.deactivate()
            except SafetyStop as e:
                result["stopped"] = str(e)
            finally:
                wall = time.perf_counter() - t0
                d.close()
            s = d.stats()
            result.update({"ticks": ticks, "seconds": round(wall, 3), "rtt_us": s["rtt"],
                           "host": {k: s[k] for k in ("rx_measurements", "lost", "late", "superseded", "gaps",
                                                      "duplicate", "reordered", "malformed", "foreign")},
                           "target": s.get("target", {})})
            p.wait(30)
            for text in log.read_text().splitlines():
                if "session over: " in text:
                    summary = json.loads(text.split("session over: ", 1)[1])
                    pace = summary["pacing"]
                    result["target_pacing"] = {"ticks": pace["ticks"], "overruns": pace["overruns"],
                                               "skipped_deadlines": pace["skipped_total"],
                                               "lateness_us": pace["lateness"], "compute_us": pace["compute"]}
        finally:
            if p.poll() is None:
                p.terminate()
                p.wait(10)
            p.stdout.close()
    return result


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="per rate (default 10)")
    ap.add_argument("--rates", default="1000,2000", help="comma-separated rates [Hz] (default 1000,2000)")
    ap.add_argument("--watchdog-ms", type=float, default=20.0, help="the target's watchdog (default 20)")
    args = ap.parse_args(argv)
    runs = [one_rate(float(r), args.seconds, args.watchdog_ms) for r in args.rates.split(",") if r.strip()]
    print(json.dumps({"benchmark": "hil", "transport": "udp loopback", "rig": "SimRig (rig serve)",
                      "runs": runs, "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                                "loadavg_1min": round(os.getloadavg()[0], 2)}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
