#!/usr/bin/env python3
"""The HIL link on loopback against this machine's floor, measured in the same run. Prints one JSON object.

    python benchmarks/hil.py [--seconds 60] [--rates 5000,10000] [--slices 6] [--watchdog-ms 20] [--no-floor]
                             [--nice N] [--floor-work HOST_US:TARGET_US]

For each rate, two pairs of processes run for the same time, alternating in
``--slices`` slices (default 6, of 10 s each): this VM's stalls come and go
over tens of seconds, so a floor measured for a minute before the link would
compare the link with another minute (``benchmarks/realtime_loop.py`` does the
same). Counts are summed over the slices and the shares taken of the sums;
percentiles are the medians of the slices' percentiles; ``per_slice`` gives
each slice's late shares, and ``link_vs_floor.late_share_median_of_slices``
the median of the slices' ratios. The pairs:

1. **The floor**: the least a pair of Python processes can do over UDP on
   this machine. A target paced as ``rig serve`` is (one
   :class:`rig.pacing.Pacer`: absolute deadlines, sleep on the socket, spin
   the last ``target.spin_s`` reading it, skip ahead after a stall, no
   catch-up burst) that drains its socket at each deadline, then sends a
   16-byte datagram carrying the sample number and its send time; a host
   that answers at once with the same bytes, the newest datagram it has (as
   UdpRigDriver answers the newest measurement: after a stall the others
   are superseded, not answered). Nothing else happens on either side. The host
   spins on its socket (as UdpRigDriver does within ``spin_s`` of a sample's
   due time, i.e. all the time at 5 and 10 kHz): a wake-up from a blocking
   read costs tens of microseconds here, a good part of a 100 us period.
2. **The link**: ``rig serve`` (the compiled simulated rig behind the
   protocol, ``--once``) and a host running :class:`rig.hil.udp.UdpRigDriver`
   as the loop does (``read``, a sine demand, ``write``; the garbage collector
   off, as the loop has it in real time).

Both count the **late command** the same way, as the target's ``commands_late``
(docs/hil-protocol.md section 1) counts it: the answer to sample k is late when the
target reads it after it has sent sample k + 1. The share is late answers per
sample sent. The link's host also sends repeats, which the floor's never does:
on a tick whose measurement has not come within ``late_tolerance_s`` (0.85
of a period, ``rig.hil.udp.LATE_TOLERANCE_SHARE``; half a period before
2026-12-25) UdpRigDriver repeats its last command (R3), and when the target's
sample was merely late (a stall of the target over that) the repeat arrives
after the next sample and ``commands_late`` counts it. The target
tells those apart (its summary's ``late_repeats``: a command answering a
sample no newer than one read before it); the link's ``late`` is
``commands_late - late_repeats``, the late answers, and ``commands_late``
is printed beside it, with its own ratio to the floor. Also reported, for both: samples at which no new answer had come
since the sample before (the target's ``samples_without_command``), answers
that never came, the round trip (floor: the target's send of k to its read
of the answer; link: the host's, ``t_rx - echo_t - echo_dwell``) p50/p99,
the target's own lateness, and the CPU each process burnt per second of wall
time: spinning to the deadline costs a core on each side at 10 kHz. Ratios of
the link's figures to the floor's are the ones that mean something on a
shared VM. ``--nice N`` runs every process of the benchmark (both pairs
inherit it) at that niceness, and so its session's scheduler autogroup
(Linux shares the CPU fairly between sessions first, so a process's nice
alone does not weigh against other sessions): on a VM that other work keeps
busy, a negative value (root) gives the pairs the cores a real target would
have to itself. Floor and link get the same, and the output says so.

``--floor-work HOST_US:TARGET_US`` gives the floor pair fixed work per
sample: a Python loop calibrated to HOST_US microseconds on the host before
it answers, and to TARGET_US on the target after it sends (a loop of
bytecodes, not a wait on the clock, so that a preemption stretches it as it
stretches real work). It says how much work per sample this machine takes
before answers come late, beside the link's own medians (the host's
reaction, the target's tick). Measured on 2026-12-22 at 10 kHz: 25:40 left
the floor at 0.08 % late (0.26 % in another run, not at nice -20), 40:40
took it to 2 %, while the link, with about the first medians (host 24-25
µs, target 43-49 µs), was at 4.0-5.8 %: its tails, not its medians, make it
late. ``link_vs_floor`` is then a ratio to that floor, not to the bare one.
"""
from __future__ import annotations

import argparse
import gc
import json
import math
import os
import pathlib
import platform
import select
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

_FLOOR = struct.Struct("<qq")        # sample, the target's send time [ns]
_END = -1                            # sample number of the last datagram: the host exits
_SPIN_NS = 200_000                   # spin before each deadline (as rig serve's target.spin_s)


def _pcts(values_ns, scale=1e-3) -> dict:
    v = np.asarray(values_ns, dtype=np.float64) * scale
    if v.size == 0:
        return {"n": 0, "p50_us": None, "p99_us": None, "p99_9_us": None, "max_us": None}
    p50, p99, p999 = np.percentile(v, [50, 99, 99.9])
    return {"n": int(v.size), "p50_us": round(float(p50), 1), "p99_us": round(float(p99), 1),
            "p99_9_us": round(float(p999), 1), "max_us": round(float(v.max()), 1)}


def _cpu_s(pid: int) -> float:
    """CPU time (user + system) a process has used so far [s], from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _set_autogroup_nice(nice: int):
    """Set the nice of this session's scheduler autogroup; (the old value, the new one), or None."""
    try:
        with open("/proc/self/autogroup") as f:
            old = int(f.read().split("nice")[1])
        with open("/proc/self/autogroup", "w") as f:
            f.write(str(nice))
        return old, nice
    except (OSError, ValueError, IndexError):
        return None


# --------------------------------------------------------------------------- the floor pair
def _loop_iterations(us: float) -> int:
    """Iterations of an empty Python loop that take ``us`` microseconds here (calibrated now)."""
    if us <= 0:
        return 0
    n = 200_000
    t = time.perf_counter()
    for _ in range(n):
        pass
    return max(1, int(round(us * 1e-6 * n / (time.perf_counter() - t))))


def floor_target(rate: float, seconds: float, work_us: float = 0.0) -> int:
    """The floor's target: paced as rig serve, drain, send, then ``work_us`` of work; print its figures as JSON."""
    from rig.pacing import Pacer

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    print(sock.getsockname()[1], flush=True)
    _, peer = sock.recvfrom(64)                      # the host says hello
    sock.setblocking(False)
    n = int(round(seconds * rate))
    sent_t = np.zeros(n, np.int64)
    got = np.zeros(n, np.bool_)
    rtt = np.zeros(n, np.int64)
    late_at = np.zeros(n, np.bool_)
    lateness = np.zeros(n, np.int64)
    buf = bytearray(64)
    view = memoryview(buf)
    clock, recv_into, sendto, unpack, pack = (time.perf_counter_ns, sock.recv_into, sock.sendto,
                                              _FLOOR.unpack_from, _FLOOR.pack)
    sel = select.select
    state = {"k_sent": -1, "new": False}
    work = _loop_iterations(work_us)

    def drain():
        while True:
            try:
                m = recv_into(buf)
            except BlockingIOError:
                return
            if m != _FLOOR.size:
                continue
            j = unpack(view)[0]
            if 0 <= j < n and not got[j]:
                got[j] = True
                rtt[j] = clock() - sent_t[j]
                late_at[j] = j < state["k_sent"]       # read after sample j + 1 was sent: late
                state["new"] = True

    def sleep(seconds):
        if sel([sock], [], [], seconds)[0]:
            drain()

    pacer = Pacer(rate, spin_s=_SPIN_NS * 1e-9, max_consecutive_overruns=n + 1, clock=clock, sleep=sleep,
                  poll=drain, dodge=False)                 # as rig serve's target
    without = 0
    gc.disable()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    pacer.start()
    for k in range(n):                               # k: the sample, +1 per sample taken (skipped deadlines none)
        lateness[k] = int(pacer.wait().lateness_s * 1e9)
        drain()
        now = clock()
        if k > 0 and not state["new"]:
            without += 1
        state["new"] = False
        sent_t[k] = now
        sendto(pack(k, now), peer)
        state["k_sent"] = k
        for _ in range(work):                        # --floor-work: the target's sample after its send
            pass
    end = clock() + 20_000_000                            # the last answers
    while clock() < end:
        drain()
    cpu, wall = time.process_time() - cpu0, time.perf_counter() - wall0
    for _ in range(3):
        sendto(pack(_END, 0), peer)
    gc.enable()
    print(json.dumps({
        "samples": n, "late": int(late_at.sum()), "without_answer": without, "never_answered": int(n - got.sum()),
        "rtt_us": _pcts(rtt[got]), "lateness_us": _pcts(lateness),
        "overruns": pacer.overruns, "skipped_deadlines": pacer.skipped_total,
        "cpu_per_wall_s": round(cpu / wall, 3)}), flush=True)
    return 0


def floor_host(port: int, work_us: float = 0.0) -> int:
    """The floor's host: spin on the socket, answer each datagram after ``work_us`` of work (0: at once);
    print its CPU per wall second."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.connect(("127.0.0.1", port))
    sock.send(b"hello")
    sock.setblocking(False)
    buf = bytearray(64)
    view = memoryview(buf)
    recv_into, send = sock.recv_into, sock.send
    work = _loop_iterations(work_us)
    gc.disable()
    cpu0, wall0 = time.process_time(), time.perf_counter()
    newest = bytearray(64)
    m_new = 0
    while True:
        try:
            m = recv_into(buf)
        except BlockingIOError:
            if m_new:                                # the socket is drained: answer the newest
                for _ in range(work):                # --floor-work: the host's tick
                    pass
                send(memoryview(newest)[:m_new])
                m_new = 0
            continue
        if m == _FLOOR.size and _FLOOR.unpack_from(buf)[0] == _END:
            break
        newest[:m] = view[:m]
        m_new = m
    print(json.dumps({"cpu_per_wall_s": round((time.process_time() - cpu0) / (time.perf_counter() - wall0), 3)}),
          flush=True)
    return 0


def run_floor(rate: float, seconds: float, host_us: float = 0.0, target_us: float = 0.0) -> dict:
    me = [sys.executable, str(pathlib.Path(__file__).resolve())]
    t = subprocess.Popen([*me, "--floor-target", f"{rate}:{seconds}:{target_us}"], stdout=subprocess.PIPE, text=True)
    try:
        port = int(t.stdout.readline())
        h = subprocess.Popen([*me, "--floor-host", f"{port}:{host_us}"], stdout=subprocess.PIPE, text=True)
        try:
            out_t = json.loads(t.stdout.readline())
            out_h = json.loads(h.communicate(timeout=30)[0])
        finally:
            if h.poll() is None:
                h.kill()
    finally:
        t.wait(30)
    return _floor_shares({
            "samples": out_t["samples"], "late": out_t["late"], "without_answer": out_t["without_answer"],
            "never_answered": out_t["never_answered"],
            "rtt_us": out_t["rtt_us"], "target_lateness_us": out_t["lateness_us"],
            "target_overruns": out_t["overruns"], "target_skipped_deadlines": out_t["skipped_deadlines"],
            "work_per_sample_us": {"host": host_us, "target": target_us},
            "cpu_per_wall_s": {"target": out_t["cpu_per_wall_s"], "host": out_h["cpu_per_wall_s"]}})


def _floor_shares(d: dict) -> dict:
    """``d``, a floor run's counts (one slice's or the slices' summed), with its shares of the samples sent."""
    n = max(1, d["samples"])
    d["late_share"] = round(d["late"] / n, 5)
    d["without_answer_share"] = round(d["without_answer"] / n, 5)
    return d


# --------------------------------------------------------------------------- the real link
def run_link(rate: float, seconds: float, watchdog_ms: float) -> dict:
    from rig.driver import Command, SafetyStop, Status
    from rig.hil.udp import UdpRigDriver

    STALE = int(Status.STALE)

    dt = 1.0 / rate
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    with tempfile.TemporaryDirectory() as tmp:
        log = pathlib.Path(tmp) / "serve.log"
        with open(log, "w") as err:
            p = subprocess.Popen([sys.executable, "-m", "rigcli.serve", "--set", f"run.dt={dt!r}", "--once",
                                  "--max-seconds", str(seconds + 60),
                                  "--set", f"target.watchdog_s={watchdog_ms / 1000!r}"],
                                 stdout=subprocess.PIPE, stderr=err, text=True, cwd=ROOT, env=env)
        out: dict = {}
        try:
            r, _, _ = select.select([p.stdout], [], [], 60)
            line = p.stdout.readline().strip() if r else ""
            if not line.startswith("listening "):
                raise RuntimeError(f"rig serve did not start: {line!r} {log.read_text()}")
            d = UdpRigDriver(line.split()[-1], max_outage_s=0.2, max_lost=10**9)
            n = int(round(seconds * rate))
            cmd = Command(position_demand=np.zeros(1))
            ticks = 0
            w = 2 * math.pi * 5.0                    # a 5 Hz sine in the rig's time, as the loop keeps it,
            t0 = None                                # from 0 at the first tick (the demand starts at rest)
            reaction = np.zeros(n, np.int64)         # arrival of the measurement used -> its command sent [ns]
            clock = time.perf_counter_ns
            d.configure()
            gc.collect()                             # before the drive is on: a collection here took over
            gc.disable()                             # the 20 ms watchdog (as the loop does in real time)
            d.activate()                             # the target's watchdog runs from here: the loop next
            cpu_t0, cpu0, wall0 = _cpu_s(p.pid), time.process_time(), time.perf_counter()
            try:
                for i in range(n):
                    m = d.read()
                    if not m.status & STALE:             # a repeated (lost) sample: hold the demand
                        t0 = m.t if t0 is None else t0
                        cmd.position_demand[0] = 1e-3 * math.sin(w * (m.t - t0))
                    d.write(cmd)
                    reaction[i] = clock() - d._rx_t if not m.status & STALE else -1
                    ticks += 1
                    if i & 1023 == 0:
                        d.events()                   # as the loop does: keep the event list drained
            except SafetyStop as e:
                out["stopped"] = str(e)
            finally:
                gc.enable()
            wall = time.perf_counter() - wall0
            cpu_host, cpu_target = time.process_time() - cpu0, _cpu_s(p.pid) - cpu_t0
            try:
                d.deactivate()
            except Exception as e:                   # noqa: BLE001 - reported, the figures stand
                out["deactivate"] = str(e)
            d.close()
            p.wait(30)
            s = d.stats()
            summary = next(json.loads(t.split("session over: ", 1)[1]) for t in log.read_text().splitlines()
                           if "session over: " in t)
        finally:
            if p.poll() is None:
                p.terminate()
                p.wait(10)
            p.stdout.close()
    c, pace = summary["counters"], summary["pacing"]
    samples = summary["samples"]
    repeats = summary["late_repeats"]              # the host's repeats on its lost ticks (R3), not answers
    late = c["commands_late"] - repeats
    out.update({
        "ticks": ticks, "seconds": round(wall, 3), "target_samples": samples,
        "late": late, "commands_late": c["commands_late"], "late_repeats": repeats,
        "rtt_us": s["rtt"], "host_reaction_us": _pcts(reaction[:ticks][reaction[:ticks] >= 0]),
        "target_lateness_us": pace["lateness"], "target_compute_us": pace["compute"],
        "target_overruns": pace["overruns"], "target_skipped_deadlines": pace["skipped_total"],
        "host": {k: s[k] for k in ("rx_measurements", "lost", "late", "superseded", "gaps", "duplicate",
                                   "reordered", "malformed", "foreign")},
        "target_counters": c,
        "cpu_per_wall_s": {"target": round(cpu_target / wall, 3), "host": round(cpu_host / wall, 3)}})
    return _link_shares(out)


def _link_shares(d: dict) -> dict:
    """``d``, a link run's counts (one slice's or the slices' summed), with its shares of the target's samples."""
    n = max(1, d["target_samples"])
    d["late_share"] = round(d["late"] / n, 5)
    d["commands_late_share"] = round(d["commands_late"] / n, 5)
    d["without_answer_share"] = round(d["target_counters"]["samples_without_command"] / n, 5)
    return d


def _merge(parts: list[dict]) -> dict:
    """The slices' figures as one: counts summed, percentiles (and other floats) the medians of the
    slices' (the slices' raw samples stay in their processes), texts kept when they differ."""
    out: dict = {}
    keys = list(dict.fromkeys(k for p in parts for k in p))
    for k in keys:
        vals = [p[k] for p in parts if k in p]
        v = vals[0]
        if isinstance(v, bool) or isinstance(v, str) or v is None:
            out[k] = v if all(x == v for x in vals) else vals
        elif isinstance(v, int):
            out[k] = sum(vals)
        elif isinstance(v, float):
            out[k] = round(sum(vals) if k == "seconds" else statistics.median(vals), 5)
        elif isinstance(v, dict) and any(key.endswith("_us") for key in v):
            out[k] = {key: (sum(x[key] for x in vals) if key == "n" else
                            (round(statistics.median(y), 3) if (y := [x[key] for x in vals if x[key] is not None])
                             else None)) for key in v}
        elif isinstance(v, dict):
            out[k] = _merge(vals)
        else:
            out[k] = vals
    return out


def _ratio(a, b):
    return round(a / b, 2) if a is not None and b else None


def one_rate(rate: float, seconds: float, watchdog_ms: float, with_floor: bool,
             floor_work: tuple[float, float] = (0.0, 0.0), slices: int = 1) -> dict:
    """Floor and link alternating in ``slices`` slices of ``seconds / slices`` each, merged (:func:`_merge`)."""
    res: dict = {"rate_hz": rate, "slices": slices}
    floors, links = [], []
    for _ in range(slices):
        if with_floor:
            floors.append(run_floor(rate, seconds / slices, *floor_work))
        links.append(run_link(rate, seconds / slices, watchdog_ms))
    res["link"] = link = _link_shares(_merge(links))
    if with_floor:
        res["floor"] = f = _floor_shares(_merge(floors))
        res["link_vs_floor"] = {
            "late_share": _ratio(link["late_share"], f["late_share"]),
            "commands_late_share": _ratio(link["commands_late_share"], f["late_share"]),
            "without_answer_share": _ratio(link["without_answer_share"], f["without_answer_share"]),
            "rtt_p50": _ratio(link["rtt_us"]["p50_us"], f["rtt_us"]["p50_us"]),
            "rtt_p99": _ratio(link["rtt_us"]["p99_us"], f["rtt_us"]["p99_us"]),
            "goal_late_share_max": 1.5}
        per = [{"floor_late_share": a["late_share"], "link_late_share": b["late_share"],
                "link_commands_late_share": b["commands_late_share"], "ratio": _ratio(b["late_share"], a["late_share"])}
               for a, b in zip(floors, links)]
        res["per_slice"] = per
        ratios = [x["ratio"] for x in per if x["ratio"] is not None]
        res["link_vs_floor"]["late_share_median_of_slices"] = round(statistics.median(ratios), 2) if ratios else None
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="per rate and pair (default 60)")
    ap.add_argument("--rates", default="5000,10000", help="comma-separated rates [Hz] (default 5000,10000)")
    ap.add_argument("--watchdog-ms", type=float, default=20.0, help="the target's watchdog (default 20)")
    ap.add_argument("--slices", type=int, default=6,
                    help="floor and link alternate in this many slices of seconds/slices each (default 6)")
    ap.add_argument("--no-floor", action="store_true", help="measure the link only")
    ap.add_argument("--nice", type=int, default=0, help="niceness of every process of the benchmark (default 0)")
    ap.add_argument("--floor-work", metavar="HOST_US:TARGET_US", default="0:0",
                    help="fixed work per sample in the floor pair [us] (default 0:0: none)")
    ap.add_argument("--floor-target", metavar="RATE:SECONDS:WORK_US", help=argparse.SUPPRESS)
    ap.add_argument("--floor-host", metavar="PORT:WORK_US", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.floor_target:
        rate, seconds, work = (float(x) for x in args.floor_target.split(":"))
        return floor_target(rate, seconds, work)
    if args.floor_host:
        port, work = args.floor_host.split(":")
        return floor_host(int(port), float(work))
    try:
        floor_work = tuple(float(x) for x in args.floor_work.split(":"))
        if len(floor_work) != 2 or not all(0 <= x < 1e6 for x in floor_work):
            raise ValueError
    except ValueError:
        ap.error(f"--floor-work {args.floor_work!r}: expected HOST_US:TARGET_US, two numbers >= 0")
    if args.slices < 1:
        ap.error(f"--slices must be >= 1, got {args.slices}")
    group_nice = None
    if args.nice:
        os.nice(args.nice)                           # inherited by every process started below
        group_nice = _set_autogroup_nice(args.nice)
    load0 = os.getloadavg()[0]
    try:
        runs = [one_rate(float(r), args.seconds, args.watchdog_ms, not args.no_floor, floor_work, args.slices)
                for r in args.rates.split(",") if r.strip()]
    finally:
        if group_nice is not None:
            _set_autogroup_nice(group_nice[0])       # as it was
    print(json.dumps({"benchmark": "hil", "transport": "udp loopback", "rig": "SimRig (rig serve, compiled)",
                      "late": "the target read the answer to sample k after it had sent sample k + 1",
                      "seconds": args.seconds, "nice": os.getpriority(os.PRIO_PROCESS, 0),
                      "autogroup_nice": group_nice[1] if group_nice else None, "runs": runs,
                      "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                                  "loadavg_1min_before": round(load0, 2),
                                  "loadavg_1min_after": round(os.getloadavg()[0], 2)}}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
