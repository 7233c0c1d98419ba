"""The UDP driver against `rig serve` (the SimRig behind the protocol) on loopback, with faults.

Every emulator is its own process, bound to 127.0.0.1 with --once and
--max-seconds, and is terminated by the fixture whatever happens. Timing is
never asserted beyond generous bounds: the machine may be loaded. The
fault-injecting link is also tested on its own, over a fake socket.
"""
from __future__ import annotations

import argparse
import contextlib
import gc
import json
import os
import pathlib
import select
import socket
import subprocess
import sys
import time
import zlib

import numpy as np
import pytest

from rig.driver import Command, DriverError, Lifecycle, SafetyStop, Status
from rig.hil import protocol as P
from rig.hil.target.link import DRAIN_MAX, FaultyLink, UdpLink
from rig.hil.target.serve import target_limits
from rig.hil.udp import UdpRigDriver, parse_url
from rigcli import serve
from testconfig import ConfigError, load_config

ROOT = pathlib.Path(__file__).resolve().parents[1]
DT = 0.001
#: the host's late tolerance of the tests whose target delays measurements by 0.8 ms: half a period, so
#: that such a measurement comes past it (the default, 0.85 of a period, would take it on time)
TOLERANCE_S = 0.5 * DT


def sets(*items: str) -> list[str]:
    """``--set`` arguments of `rig serve`: sets("target.faults.drop=0.05") -> ["--set", "target.faults.drop=0.05"]."""
    return [a for item in items for a in ("--set", item)]


@contextlib.contextmanager
def emulator(tmp_path, *extra, watchdog_ms=500, max_seconds=40, once=True):
    """Start `rig serve` at 1 kHz; yield (url, process, log path).

    ``extra``: more arguments of `rig serve` (``--config FILE``, ``--set target.KEY=VALUE``, see :func:`sets`).
    ``once``: the emulator exits after its first session.
    ``watchdog_ms``: 500 unless a test is about the watchdog, as the drivers' ``max_outage_s`` of
    :func:`driver`: a stall of this shared machine of a few hundred ms (one left 398 of 1200 samples
    unanswered on a CI runner) is then ridden through on either side, not a trip the test is not about.
    """
    log = tmp_path / f"serve-{time.monotonic_ns()}.log"
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    cmd = [sys.executable, "-m", "rigcli.serve", "--set", f"run.dt={DT}", *(["--once"] if once else []),
           "--max-seconds", str(max_seconds), "--set", f"target.watchdog_s={watchdog_ms / 1000!r}", *extra]
    with open(log, "w") as err:
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True, cwd=ROOT, env=env)
    try:
        r, _, _ = select.select([p.stdout], [], [], 30.0)
        line = p.stdout.readline().strip() if r else ""
        if not line.startswith("listening udp://127.0.0.1:"):
            p.kill()
            p.wait(10)
            pytest.fail(f"rig serve did not start: {line!r}\n{log.read_text()}")
        yield line.split()[-1], p, log
    finally:
        if p.poll() is None:
            p.terminate()
            try:
                p.wait(10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(10)
        p.stdout.close()


def session_summary(log: pathlib.Path) -> dict:
    for line in log.read_text().splitlines():
        if "session over: " in line:
            return json.loads(line.split("session over: ", 1)[1])
    raise AssertionError(f"no session summary in the emulator log:\n{log.read_text()}")


def tick(d: UdpRigDriver, n: int, amp: float = 1e-3, f_hz: float = 5.0, k0: int = 0, on_tick=None):
    cmd = Command(position_demand=np.zeros(d.n_iface))
    m = None
    for i in range(n):
        m = d.read()
        cmd.position_demand[0] = amp * np.sin(2 * np.pi * f_hz * (k0 + i) * d.dt)
        d.write(cmd)
        if on_tick is not None:
            on_tick(i, m)
    return m


_DRIVERS: list = []      # the drivers a test made with driver(): closed after it, whatever it did


def driver(url, **kw):
    kw.setdefault("max_outage_s", 0.5)
    kw.setdefault("max_lost", 500)
    d = UdpRigDriver(url, **kw)
    _DRIVERS.append(d)
    return d


@pytest.fixture(autouse=True)
def _realtime_host():
    """Each test here is a real-time host, and runs as the project's own hosts do (run_hybrid_test,
    run_excitation): without the garbage collector, whose full collection of a test session's process
    took 70-90 ms here, most of a 100 ms outage limit.

    A test that fails before its own ``close()`` leaves no socket open behind it (a ResourceWarning
    in every test after it): its drivers are closed here, best effort (the test's failure is the news)."""
    gc.disable()
    try:
        yield
    finally:
        gc.enable()
    while _DRIVERS:
        d = _DRIVERS.pop()
        try:
            d.close()
        except Exception:                                   # noqa: BLE001 - the target may be gone
            pass


def kinds(events):
    return {k for _, k, _ in events}


#: a round trip this long [us] is this machine stalling the host, not the link under test
STALL_US = 50_000


def repeat_if_stalled(run, attempts: int = 3):
    """``run()`` (a session and its assertions); again, up to ``attempts`` in all, when it failed and
    its driver (the last one :func:`driver` made) saw a round trip of :data:`STALL_US` or more.

    A test whose premise is a fault of the link (a 10 ms outage the host must see as lost ticks) fails
    when the machine stalls the host across it: the host finds the newer samples queued and never sees
    the outage. A failure without such a stall is the test's verdict, at once.
    """
    for attempt in range(attempts):
        try:
            return run()
        except (AssertionError, SafetyStop) as e:
            rtt = (_DRIVERS[-1].stats().get("rtt") or {}) if _DRIVERS else {}
            worst = rtt.get("max_us") or 0.0
            if worst < STALL_US or attempt == attempts - 1:
                raise
            print(f"attempt {attempt}: the host stalled (round trip {worst / 1e3:.0f} ms) and the run failed "
                  f"({type(e).__name__}: {str(e)[:200]}); once more")


# -- a clean session -------------------------------------------------------------------
def test_clean_session(tmp_path):
    with emulator(tmp_path) as (url, proc, log):
        host, port = parse_url(url)[:2]
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as raw:     # a HELLO of version 2
            b = bytearray(P.pack_hello(77, 0, 0))
            b[4] = 2
            b[-4:] = zlib.crc32(bytes(b[:-4])).to_bytes(4, "little")
            raw.settimeout(5.0)
            raw.sendto(bytes(b), (host, port))
            reply = P.unpack(raw.recv(2048))
        assert reply.msg_type == P.MsgType.STATUS and reply.result == P.Result.VERSION and reply.session == 77
        with pytest.raises(DriverError, match="period mismatch"):
            UdpRigDriver(url, dt=0.002).configure()       # the target runs 1 ms
        d = driver(url)
        d.configure()
        assert d.state is Lifecycle.INACTIVE
        assert d.dt == pytest.approx(DT) and d.n_iface == 1
        info = d.describe()
        assert info["target"].startswith("SimRig") and info["watchdog_s"] == pytest.approx(0.5)
        other = UdpRigDriver(url, handshake_timeout_s=0.05, handshake_attempts=3, busy_wait_s=0)
        with pytest.raises(DriverError, match="BUSY"):
            other.configure()                               # one session at a time
        other.close()
        m0 = d.read()
        assert not m0.status & Status.ENABLED
        d.activate()
        peak = []
        m = tick(d, 600, on_tick=lambda i, m: peak.append(abs(m.position[0])))
        assert m.status & Status.ENABLED
        assert max(peak) > 2e-5                             # the simulated rod follows the demand
        assert np.isfinite(m.force[0]) and m.t > 0.5
        d.deactivate()
        assert not d.read().status & Status.ENABLED
        d.close()
        s = d.stats()
        ev = d.events()
        assert proc.wait(15) == 0                           # --once: gone after BYE
    for key in ("malformed", "foreign", "duplicate", "reordered"):
        assert s[key] == 0, (key, s)
    assert s["tx_commands"] == 600 and s["rx_measurements"] >= 600 - s["lost"]
    assert s["rtt"]["n"] > 0 and s["rtt"]["p50_us"] > 0
    assert s["target"]["commands_received"] == 600
    assert {"hil.session", "hil.enable", "hil.disable"} <= kinds(ev) and "hil.bye" not in kinds(ev)
    summary = session_summary(log)
    assert summary["end"] == "bye" and summary["counters"]["malformed"] == 0
    # close() waited for the session's last STATUS (R24): the host has the target's final counters
    assert s["session_over"] and {k: v for k, v in s["target"].items() if k != "commands_late_last"} == \
        summary["counters"]


def test_a_busy_target_is_asked_again_until_its_other_session_ends(tmp_path):
    """A HELLO answered BUSY (the target still in another session: one whose host gave the target up
    and whose BYE was lost ends only at the target's session timeout) is asked again for busy_wait_s;
    the session opens once the other one has ended, and the wait is logged. A target still busy at
    the end of the wait is the BUSY error, saying how long it was asked."""
    import threading
    with emulator(tmp_path, once=False) as (url, proc, log):
        first = driver(url)
        first.configure()
        closer = threading.Timer(0.5, first.close)
        closer.start()
        second = driver(url, handshake_timeout_s=0.05, busy_wait_s=10.0)
        t0 = time.monotonic()
        second.configure()
        waited = time.monotonic() - t0
        closer.join()
        assert second.state is Lifecycle.INACTIVE
        assert 0.3 < waited < 10.0
        busy = [m for _, k, m in second.events() if k == "hil.busy"]
        assert len(busy) == 2 and "asking again for up to 10 s" in busy[0] and "session opened after" in busy[1]
        third = driver(url, handshake_timeout_s=0.05, busy_wait_s=0.3)
        t0 = time.monotonic()
        with pytest.raises(DriverError, match=r"BUSY.*after asking for 0.3 s"):
            third.configure()
        assert time.monotonic() - t0 >= 0.3
        third.close()
        second.close()
    with pytest.raises(ValueError, match="busy_wait"):
        UdpRigDriver("udp://127.0.0.1:5555?busy_wait_ms=-1")


def test_no_target_is_a_clear_error():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    d = UdpRigDriver(f"udp://127.0.0.1:{port}", handshake_timeout_s=0.05, handshake_attempts=3)
    with pytest.raises(DriverError, match="no answer to HELLO.*connection refused"):
        d.configure()
    d.close()
    assert d.state is Lifecycle.FINALIZED


# -- loss, outages, a dead target -------------------------------------------------------
def test_five_percent_packet_loss(tmp_path):
    faults = sets("target.faults.drop=0.05", "target.faults.drop_in=0.05", "target.faults.seed=1")
    with emulator(tmp_path, *faults) as (url, proc, log):
        d = driver(url)
        stopped = None
        try:
            d.configure()
            d.activate()
            tick(d, 1000)
            d.deactivate()
        except SafetyStop as e:                             # allowed: a safe end, with counts
            stopped = e
        finally:
            d.close()
        s = d.stats()
        proc.wait(15)
    assert s["lost"] > 0 and s["tx_commands"] > 0, s
    assert "hil.lost" in kinds(d.events())
    target = session_summary(log)["counters"]
    assert target["samples_without_command"] > 0           # incoming commands were dropped too
    if stopped is not None:
        assert "HIL target" in str(stopped)


def test_short_outage_is_held_through(tmp_path):
    """An outage shorter than the watchdog: STALE on the host, hold on the target, the run goes on."""
    repeat_if_stalled(lambda: _short_outage(tmp_path))


def _short_outage(tmp_path):
    with emulator(tmp_path, *sets("target.faults.outages=[[0.2, 0.01]]")) as (url, proc, log):
        d = driver(url, max_outage_s=0.3)       # 30 times the outage: a stall of the machine on top is held too
        d.configure()
        d.activate()
        stale = []
        tick(d, 600, on_tick=lambda i, m: stale.append(bool(m.status & Status.STALE)))
        d.deactivate()
        d.close()
        proc.wait(15)
    s = d.stats()
    assert sum(stale) >= 3 and s["lost"] >= 3, s
    assert session_summary(log)["counters"]["samples_without_command"] >= 3, session_summary(log)
    # an episode of lost ticks is two events (its first tick, then its sum), not one per tick
    lost = [msg for _, k, msg in d.events() if k == "hil.lost"]
    assert any("in a row" in msg for msg in lost) and len(lost) < s["lost"], (lost, s)


def test_after_a_gap_the_demand_rejoins_within_the_demand_rate_limit(tmp_path):
    """A 10 ms outage; after it the host's demand is 5 mm from the target's, five times the target's
    1 mm step per sample (demand_rate 1 m/s at 1 kHz). The driver slews it in at 0.4 of that step
    (REJOIN_RATE_SHARE) instead of sending a step the target must trip on; the rejoin is logged."""
    repeat_if_stalled(lambda: _rejoin_after_a_gap(tmp_path))


def _rejoin_after_a_gap(tmp_path):
    from rig.hil.udp import REJOIN_RATE_SHARE
    with emulator(tmp_path, *sets("target.faults.outages=[[0.2, 0.01]]", "target.demand_rate_m_s=1")) \
            as (url, proc, log):
        d = driver(url, max_outage_s=0.3)
        d.configure()
        d.activate()
        cmd = Command(position_demand=np.zeros(1))
        applied = []
        stale = 0
        for _ in range(700):
            m = d.read()
            applied.append(float(d.applied_demand[0]))
            stale = stale + 1 if m.status & Status.STALE else 0
            if stale >= 3:                              # in the outage: the host's trajectory moves on
                cmd.position_demand[0] = 5e-3
            d.write(cmd)
        assert m.status & Status.ENABLED and not m.status & P.TRIP_FLAGS
        d.deactivate()
        d.close()
        proc.wait(15)
    s = d.stats()
    steps = np.abs(np.diff(applied))
    assert applied[-1] == pytest.approx(5e-3) and steps.max() <= 2 * REJOIN_RATE_SHARE * 1e-3 * (1 + 1e-9), s
    assert s["rejoin_slewed"] >= 5, s                   # 5 mm at 0.4 mm per command (fewer where the target projected)
    assert "hil.rejoin" in kinds(d.events())
    assert session_summary(log)["counters"]["commands_received"] > 600


def test_outage_longer_than_the_watchdog_brings_the_target_to_its_safe_state(tmp_path):
    """A 20 ms outage, 15 ms watchdog: the target ramps down and trips WATCHDOG; the host holds
    (STALE) during the outage (max_outage 0.5 s) and raises SafetyStop when the link is back."""
    with emulator(tmp_path, *sets("target.faults.outages=[[0.3, 0.02]]"), watchdog_ms=15) as (url, proc, log):
        d = driver(url, max_outage_s=0.5)
        d.configure()
        d.activate()
        with pytest.raises(SafetyStop) as ei:
            tick(d, 3000)
        e = ei.value
        assert e.status & Status.WATCHDOG and "WATCHDOG" in str(e)
        assert "watchdog" in str(e).lower() and "no valid command" in str(e)
        assert d.stats()["lost"] >= 5
        # the explicit re-enable path: DISABLE (acknowledged while tripped), RESET, ENABLE
        d.deactivate()
        assert d.read().status & Status.WATCHDOG            # INACTIVE reads report, never raise
        d.reset_faults()
        d.activate()
        m = tick(d, 50, amp=1e-4)
        assert m.status & Status.ENABLED and not m.status & Status.WATCHDOG
        d.deactivate()
        d.close()
        proc.wait(15)
    ev = d.events()
    assert "hil.trip" in kinds(ev) and "hil.reset" in kinds(ev)


def test_killed_emulator_raises_safety_stop_within_the_timeout(tmp_path):
    with emulator(tmp_path) as (url, proc, log):
        d = driver(url, max_outage_s=0.1, max_lost=1000)
        d.configure()
        d.activate()
        tick(d, 200)
        proc.kill()
        proc.wait(10)
        t_kill = time.monotonic()
        with pytest.raises(SafetyStop) as ei:
            tick(d, 5000)
        elapsed = time.monotonic() - t_kill
        d.close()                                           # does not hang or raise on a dead target
    msg = str(ei.value)
    assert "lost the HIL target" in msg and "connection refused" in msg, msg
    assert elapsed < 0.1 + 2.0                              # the configured 0.1 s, generous margin
    assert d.state is Lifecycle.FINALIZED


def test_an_episode_sums_up_scattered_occurrences_until_it_has_been_quiet():
    """Episode: the first occurrence starts an episode; it is over after `quiet` samples without
    one or at `span` samples; its sum counts every occurrence, its runs and the longest run."""
    from rig.driver import Episode

    e = Episode()
    starts = [e.hit(k, size=k) for k in (10, 11, 14, 15, 18)]   # every third pair, as a poor link does
    assert starts == [True, False, False, False, False]
    assert not any(e.over(k, quiet=5, span=1000) for k in range(19, 23))
    assert e.over(23, quiet=5, span=1000)
    assert e.take() == (5, 10, 18, 18, 68, 3, 2)           # n, first, last, worst, total, runs, longest
    assert e.take() == (0, 0, 0, 0, 0, 0, 0) and not e.over(100, 5, 1000)    # ended: nothing open
    for k in range(50):                                                       # sustained: cut at span
        e.hit(k)
    assert e.over(20, quiet=5, span=20) and e.take()[:3] == (50, 0, 49)


def test_scattered_late_measurements_are_few_events_that_count_every_one(tmp_path):
    """A link that delays some 20-30 % of the measurements past the host's tolerance: the driver
    counts each late one, and logs an episode as two events (its first at once, then its sum once
    10 ms passed without one, or after 1 s), not two per run of late ones (~22 us of the loop each):
    episodes start at least 10 ms after the last one ended, and their sums account for every late
    measurement."""
    import re

    from rig.driver import EPISODE_QUIET_S

    faults = sets("target.faults.late=0.3", "target.faults.late_s=0.0008", "target.faults.seed=4")
    with emulator(tmp_path, *faults) as (url, proc, log):
        d = driver(url, late_tolerance_s=TOLERANCE_S)
        d.configure()
        d.activate()
        tick(d, 2000)                                       # 2 s at 1 kHz
        d.deactivate()                                      # an open episode is summed up here
        d.close()
        s = d.stats()
        proc.wait(15)
    quiet = round(EPISODE_QUIET_S / DT)
    late = [msg for _, k, msg in d.events() if k == "hil.late"]
    assert s["late"] > 200, s
    episodes, open_ = [], None                              # [first, last, n] per episode, from the events
    for msg in late:
        m = re.match(r"measurement of sample (\d+) arrived", msg)
        if m:
            assert open_ is None or open_[2] == 1, (open_, msg)
            if open_ is not None:
                episodes.append(open_)
            open_ = [int(m.group(1)), int(m.group(1)), 1]
            continue
        m = re.match(r"(\d+) measurements arrived late between samples (\d+) and (\d+) ", msg)
        assert m and open_ is not None and int(m.group(2)) == open_[0], (open_, msg)
        open_[1:] = [int(m.group(3)), int(m.group(1))]
        episodes.append(open_)
        open_ = None
    if open_ is not None:
        episodes.append(open_)
    assert sum(n for _, _, n in episodes) == s["late"], (episodes, s)       # every late one, once
    for (_, last, _), (first, _, _) in zip(episodes, episodes[1:]):
        assert first - last >= quiet, (last, first)
    assert len(late) <= 2 * len(episodes) < s["late"], (len(late), len(episodes), s["late"])


# -- hostile traffic -----------------------------------------------------------------------
def test_garbage_duplicates_reordering_and_foreign_packets_are_dropped(tmp_path):
    # late_s 0.8 ms: past the host's tolerance (TOLERANCE_S), before the next sample, so a delayed
    # measurement is counted late (delayed by 3 ms it came after newer ones: reordered, and the late
    # count rested on the machine's jitter; 0 in 3 of 12 runs on a noisy VM)
    faults = sets("target.faults.garbage=0.05", "target.faults.foreign=0.05", "target.faults.dup=0.05",
                  "target.faults.reorder=0.05", "target.faults.late=0.02", "target.faults.late_s=0.0008",
                  "target.faults.seed=3")
    with emulator(tmp_path, *faults) as (url, proc, log):
        d = driver(url, late_tolerance_s=TOLERANCE_S)
        d.configure()
        d.activate()
        host, port = parse_url(url)[:2]
        intruder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            def hostile(i, m):
                if i % 50 == 10:                            # garbage and foreign packets to the target
                    intruder.sendto(os.urandom(40), (host, port))
                    intruder.sendto(P.pack_command(d.sid, 1, 0, 0, [0.02]), (host, port))      # wrong address
                    intruder.sendto(P.pack_enable(d.sid ^ 1 or 1, 1, 0), (host, port))       # wrong session
            tick(d, 1000, on_tick=hostile)
        finally:
            intruder.close()
        assert d.read().status & Status.ENABLED             # the session went on
        d.deactivate()
        d.close()
        s = d.stats()
        proc.wait(15)
    for key in ("malformed", "foreign", "duplicate", "reordered", "late"):
        assert s[key] > 0, (key, s)
    assert {"hil.malformed", "hil.foreign", "hil.duplicate", "hil.reordered"} <= kinds(d.events())
    target = session_summary(log)["counters"]
    assert target["malformed"] >= 20 and target["foreign"] >= 40
    assert target["commands_received"] >= 900


# -- target-side limits and e-stop ------------------------------------------------------------
def test_demand_rate_trip_reset_and_estop(tmp_path):
    with emulator(tmp_path, *sets("target.demand_rate_m_s=1")) as (url, proc, log):   # 1 m/s: 1 mm per sample
        d = driver(url)
        d.configure()
        assert d.describe()["limits"]["demand_rate_m_s"] == [1.0]
        d.activate()
        tick(d, 20, amp=0.0)
        cmd = Command(position_demand=np.array([5e-3]))     # a 5 mm step in one sample
        with pytest.raises(SafetyStop) as ei:
            for _ in range(200):
                d.read()
                d.write(cmd)
        assert ei.value.status & Status.VELOCITY_LIMIT and "demand rate" in str(ei.value)
        d.deactivate()
        d.reset_faults()
        d.activate()
        tick(d, 20, amp=0.0)
        d.estop()
        with pytest.raises(SafetyStop) as ei:
            tick(d, 100, amp=0.0)
        assert ei.value.status & Status.ESTOP and "ESTOP" in str(ei.value)
        d.deactivate()
        with pytest.raises(DriverError, match="ENABLE.*BAD_STATE"):
            d.activate()                                     # latched: RESET first
        d.close()
        proc.wait(15)


def test_force_limit_trips_on_the_target(tmp_path):
    with emulator(tmp_path, *sets("target.force_n=0.01")) as (url, proc, log):   # the spring gives ~0.09 N/mm
        d = driver(url)
        d.configure()
        d.activate()
        with pytest.raises(SafetyStop) as ei:
            tick(d, 1000, amp=1e-3)
        assert ei.value.status & Status.FORCE_LIMIT and "force" in str(ei.value)
        d.close()
        proc.wait(15)
    assert "trip" in log.read_text()


# -- command line and configuration ---------------------------------------------------------------
def test_register_adds_serve_to_a_cli():
    ap = argparse.ArgumentParser(prog="rig")
    sub = ap.add_subparsers(dest="command")
    serve.register(sub)
    args = ap.parse_args(["serve", "--port", "0", "--once", "--set", "target.faults.drop=0.1",
                          "--set", "run.dt=0.001"])
    assert args.func is serve.run and args.once and args.overrides == ["target.faults.drop=0.1", "run.dt=0.001"]
    assert args.host == "127.0.0.1" and load_config(overrides=args.overrides).target.watchdog_s == 0.020
    for gone in (["--watchdog-ms", "5"], ["--faults", "drop=0.1"], ["--limits", "rate=1"], ["--rig", "m:f"],
                 ["--extrapolate-ms", "1"], ["--ramp-ms", "50"], ["--session-timeout", "1"], ["--spin-us", "0"]):
        with pytest.raises(SystemExit):          # every target setting is a --set target.* key now
            ap.parse_args(["serve", *gone])


def test_a_bad_configuration_is_one_line_and_exit_2(capsys):
    for argv, key in ((["--set", "target.watchdog_s=-1"], "target.watchdog_s: "),
                      (["--set", "target.faults.speed=1"], "target.faults.speed: "),
                      (["--set", "rig.kind=udp", "--set", "rig.url=udp://127.0.0.1:5"], "rig.kind: ")):
        assert serve.main(argv) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"rig serve: error: {key}") and err.count("\n") == 1, err


def test_fault_and_limit_keys():
    f = load_config(overrides=["target.faults.drop=0.05", "target.faults.seed=7",
                               "target.faults.outages=[[0.5, 0.02], [1, 0.01]]", "target.faults.late=0.1",
                               "target.faults.late_s=0.004"]).target.faults
    assert f.drop == 0.05 and f.seed == 7 and f.outages == ((0.5, 0.02), (1.0, 0.01))
    assert f.late == 0.1 and f.late_s == 0.004 and f.active
    assert not load_config().target.faults.active
    for bad in ("drop=2", "nonsense=1", "outages=[[1]]", "drop"):
        with pytest.raises(ConfigError):
            load_config(overrides=[f"target.faults.{bad}"])
    lim = target_limits(load_config(overrides=["target.position_m=0.02", "target.force_n=100",
                                               "rig.limits.velocity_m_s=1.5", "rig.limits.force_n=inf",
                                               "rig.limits.position_m=inf"]))
    assert (lim.position_min, lim.position_max, lim.velocity_max, lim.force_max) == (-0.02, 0.02, 1.5, 100.0)
    with pytest.raises(ConfigError):
        load_config(overrides=["target.speed=1"])
    # the tighter of [target] and the rig's own [rig.limits] wins, either way round
    lim = target_limits(load_config(overrides=["rig.limits.position_m=0.03", "rig.limits.force_n=150",
                                               "target.velocity_m_s=2"]))
    assert (lim.position_max, lim.force_max, lim.velocity_max, lim.demand_rate_max) == (0.03, 150.0, 2.0, 10.0)
    default = target_limits(load_config())
    assert (default.position_max, default.velocity_max, default.force_max, default.demand_rate_max) == \
        (0.05, 5.0, 5000.0, 10.0)


def test_bad_url_and_options():
    with pytest.raises(ValueError):
        UdpRigDriver("tcp://127.0.0.1:5")
    with pytest.raises(ValueError):
        UdpRigDriver("udp://127.0.0.1")
    with pytest.raises(ValueError, match="unknown option"):
        UdpRigDriver("udp://127.0.0.1:5?speed=3")
    d = UdpRigDriver("udp://127.0.0.1:5?max_outage_ms=120&max_lost=7")
    assert d.max_outage_s == pytest.approx(0.12) and d.max_lost == 7
    with pytest.raises(Exception):
        d.write(Command())                                   # not active


# -- samples without a command: extrapolate, then hold ---------------------------------
def _ramp_through_dropped_commands(tmp_path, *extra, drop=0.1, n=800, v=0.01):
    """Answer sample j with the ramp v (j - j0) dt while the target drops a share of the commands.

    Returns {j: (status, demand the target applied over the period before sample j)}, j0 and dt.
    """
    faults = sets(f"target.faults.drop_in={drop}", "target.faults.seed=3")
    with emulator(tmp_path, *faults, *extra) as (url, proc, log):
        d = driver(url)
        d.configure()
        d.activate()
        cmd = Command(position_demand=np.zeros(1))
        rows, j0 = {}, None
        for _ in range(n):
            m = d.read()
            if not m.status & Status.STALE:
                j = int(round(m.t / d.dt))
                j0 = j if j0 is None else j0
                rows[j] = (int(m.status), float(d.applied_demand[0]))
                cmd.position_demand[0] = v * (j - j0) * d.dt
            d.write(cmd)
        d.deactivate()
        d.close()
        proc.wait(15)
    return rows, j0, d.dt, session_summary(log)["counters"]


def _flagged(rows):
    """(k, run): samples flagged DEMAND_HELD whose next sample arrived; run = flagged in a row up to k."""
    out, run = [], 0
    for k in sorted(rows):
        run = run + 1 if rows[k][0] & Status.DEMAND_HELD and rows.get(k - 1, (0,))[0] & Status.DEMAND_HELD \
            else (1 if rows[k][0] & Status.DEMAND_HELD else 0)
        if run and k + 1 in rows and k > min(rows) + 5:
            out.append((k, run))
    return out


def test_a_missing_command_continues_the_demand_slope(tmp_path):
    """The target flags each sample without a new command (DEMAND_HELD) and projects the newest
    command along the slope of the last two to the sample now due: on a ramp, exactly the ramp."""
    v = 0.01
    rows, j0, dt, counters = _ramp_through_dropped_commands(tmp_path, v=v)
    flagged = _flagged(rows)
    assert len(flagged) >= 20 and counters["samples_without_command"] >= len(flagged), (len(flagged), counters)
    # the command due at sample k answers k - 1: the demand applied from k on, seen in sample k + 1
    ok = [abs(rows[k + 1][1] - v * (k - 1 - j0) * dt) < 1e-9 for k, run in flagged if run <= 5]
    assert sum(ok) >= 0.95 * len(ok), f"{sum(ok)} of {len(ok)} extrapolated demands on the ramp"
    # late commands are projected the same way: the rig's demand is the ramp at every sample
    every = [abs(rows[k + 1][1] - v * (k - 1 - j0) * dt) < 1e-9 for k in rows if k + 1 in rows and k > min(rows) + 5]
    assert sum(every) >= 0.99 * len(every), f"{len(every) - sum(every)} of {len(every)} demands off the ramp"


def test_without_extrapolation_a_missing_command_holds_the_demand(tmp_path):
    rows, j0, dt, _ = _ramp_through_dropped_commands(tmp_path, *sets("target.extrapolate_s=0"))
    flagged = _flagged(rows)
    assert len(flagged) >= 20
    held = [rows[k + 1][1] == rows[k][1] for k, _ in flagged]
    assert all(held), f"{len(held) - sum(held)} of {len(held)} flagged samples changed the demand"


def test_extrapolation_stops_after_its_horizon(tmp_path):
    """target.extrapolate_s = 1 ms at 1 kHz: one sample is extrapolated, the second in a row holds it."""
    v = 0.01
    rows, j0, dt, _ = _ramp_through_dropped_commands(tmp_path, *sets("target.extrapolate_s=0.001"), drop=0.3)
    second = [k for k, run in _flagged(rows) if run == 2]
    assert len(second) >= 5
    held = [abs(rows[k + 1][1] - rows[k][1]) < 1e-12 for k in second]
    assert sum(held) >= 0.9 * len(held), f"{sum(held)} of {len(held)} second misses held"
    first = [k for k, run in _flagged(rows) if run == 1 and k + 1 in rows]
    moved = [abs(rows[k + 1][1] - v * (k - 1 - j0) * dt) < 1e-9 for k in first]
    assert sum(moved) >= 0.9 * len(moved)


# -- the fault-injecting link on its own: a fake socket, a fake clock ----------------------------
class FakeSocket:
    """What a UdpLink needs of a socket: sendto records, recvfrom serves ``inbox``."""

    def __init__(self):
        self.inbox: list[tuple[bytes, tuple]] = []
        self.sent: list[tuple[bytes, tuple]] = []

    def sendto(self, data, addr):
        self.sent.append((bytes(data), addr))

    def recvfrom(self, n):
        if self.inbox:
            return self.inbox.pop(0)
        raise BlockingIOError

    def getsockname(self):
        return ("127.0.0.1", 4242)

    def close(self):
        pass


class FakeClock:
    def __init__(self):
        self.t = 0

    def __call__(self):
        return self.t


PEER = ("127.0.0.1", 5000)
SID = 0x1234ABCD


def faulty(**faults):
    """A FaultyLink over a FakeSocket with the given [target.faults] keys; (link, socket, clock)."""
    from testconfig.schema import TargetFaults

    sock, clock = FakeSocket(), FakeClock()
    return FaultyLink(UdpLink(sock, clock), TargetFaults(**faults)), sock, clock


def measurement(seq):
    return P.pack_measurement(SID, seq, 0, sample=seq, t_sample_ns=0, echo_t_ns=0, echo_dwell_ns=0, echo_seq=0,
                              status=0, state=P.TargetState.ENABLED, commands_late=0, position=[0.0], force=[0.0],
                              demand=[0.0])


def status(seq, ack_type=0, result=P.Result.OK):
    return P.pack_status(SID, seq, 0, ack_type=ack_type, result=result, state=P.TargetState.ENABLED, trip=0,
                         ack_seq=0, status=0, sample=0)


def drained(link):
    got = []
    link.drain(lambda data, addr, now: got.append((data, now)))
    return got


def test_faulty_link_drop_dup_and_replies_never_faulted():
    link, sock, _ = faulty(drop=1.0)
    link.send(measurement(0), PEER)
    link.send(status(1), PEER)
    assert sock.sent == []
    link.reply(b"refused", PEER)                    # an answer outside the session gets through
    assert sock.sent == [(b"refused", PEER)]
    link, sock, _ = faulty(dup=1.0)
    link.send(status(0), PEER)
    assert sock.sent == [(status(0), PEER)] * 2


def test_faulty_link_reorders_and_delays_measurements_only():
    link, sock, clock = faulty(reorder=1.0)
    link.send(measurement(0), PEER)                 # held back ...
    link.send(status(1), PEER)                      # (a STATUS is never held)
    link.send(measurement(2), PEER)                 # ... and sent after the next measurement
    assert [P.unpack(d).seq for d, _ in sock.sent] == [1, 2, 0]
    link, sock, clock = faulty(late=1.0, late_s=0.002)
    clock.t = 1_000
    link.send(measurement(0), PEER)
    link.send(status(1), PEER)
    assert [P.unpack(d).seq for d, _ in sock.sent] == [1]
    link.flush(1_000 + 1_999_999)
    assert len(sock.sent) == 1
    link.flush(1_000 + 2_000_000)                   # due: sent at the first flush after late_s
    assert [P.unpack(d).seq for d, _ in sock.sent] == [1, 0]


def test_faulty_link_garbage_and_foreign_packets_follow_a_measurement():
    link, sock, _ = faulty(garbage=1.0, foreign=1.0, seed=4)
    for seq in range(20):
        link.send(measurement(seq), PEER)
    link.send(status(20), PEER)
    assert len(sock.sent) == 3 * 20 + 1
    for i in range(20):
        real, junk, other = (d for d, _ in sock.sent[3 * i: 3 * i + 3])
        assert P.unpack(real).seq == i
        with pytest.raises(P.ProtocolError):
            P.unpack(junk)
        assert P.unpack(other).session == SID ^ 0x5A5A5A5A and P.unpack(other).msg_type == P.MsgType.STATUS
    assert P.unpack(sock.sent[-1][0]).seq == 20


def test_faulty_link_drops_incoming_only_while_a_session_is_open():
    link, sock, _ = faulty(drop_in=1.0)
    sock.inbox.append((b"hello", PEER))
    assert len(drained(link)) == 1                  # no session yet: the HELLO gets through
    link.send(status(0), PEER)                      # the session's first packet (its HELLO_ACK)
    sock.inbox.append((b"command", PEER))
    assert drained(link) == [] and sock.inbox == []
    link.reset()                                    # the session is over
    sock.inbox.append((b"hello", PEER))
    assert len(drained(link)) == 1


def test_faulty_link_outages_start_at_the_first_acknowledged_enable():
    link, sock, clock = faulty(outages=((0.001, 0.002),))
    link.send(status(0), PEER)
    link.send(status(1, P.MsgType.ENABLE, P.Result.BAD_STATE), PEER)   # refused: no time base yet
    clock.t = 10_000_000
    link.send(measurement(2), PEER)
    assert len(sock.sent) == 3

    def enable(data, addr, now):                    # the session acknowledges the ENABLE read at now
        link.send(status(3, P.MsgType.ENABLE), addr)
    t0 = 20_000_000
    sock.inbox.append((b"enable", PEER))
    clock.t = t0
    link.drain(enable)
    assert link.epoch_ns == t0 and len(sock.sent) == 4
    for t, through in ((t0 + 999_999, True), (t0 + 1_000_000, False), (t0 + 2_999_999, False),
                       (t0 + 3_000_000, True)):
        clock.t = t
        n = len(sock.sent)
        link.send(measurement(4), PEER)
        sock.inbox.append((b"command", PEER))
        assert (len(sock.sent) == n + 1) is through and (len(drained(link)) == 1) is through, t - t0
        assert link.in_outage(t) is not through
    link.reset()
    assert link.epoch_ns is None and not link.in_outage(t0 + 2_000_000)


def test_link_drains_with_bounded_reads_and_stamps_each_datagram():
    sock, clock = FakeSocket(), FakeClock()
    link = UdpLink(sock, clock)
    clock.t = 42
    sock.inbox.extend((bytes([i % 256]), PEER) for i in range(DRAIN_MAX + 10))
    got = drained(link)
    assert len(got) == DRAIN_MAX and all(now == 42 for _, now in got)
    assert len(drained(link)) == 10 and drained(link) == []
    link.send(b"x", PEER)
    link.flush(0)                                   # nothing is held back on a plain link
    assert sock.sent == [(b"x", PEER)] and link.address == ("127.0.0.1", 4242)
