"""Stepped timing (docs/hil-protocol.md R35): `rig serve --stepped` and the UDP driver on loopback.

A stepped target takes each sample, while enabled, once the host has answered the last one, so a
host that stalls loses nothing: no lost tick, no late command, no projected demand. Timing is never
asserted beyond generous bounds (the machine may be loaded); what is asserted is the sample stream.
"""
from __future__ import annotations

import socket
import threading
import time

import numpy as np
import pytest

from rig.driver import Command, DriverError, SafetyStop, Status
from rig.hil import protocol as P
from rig.hil.udp import UdpRigDriver
from tests.test_hil_faults import DT, driver, emulator, session_summary


def test_a_stepped_target_waits_for_a_host_that_stalls(tmp_path):
    """The host sleeps 30 ms every 50 ticks (30 samples at 1 kHz): every tick still reads the next
    sample, none is lost or late, and the target applied every command on time."""
    with emulator(tmp_path, "--stepped") as (url, proc, log):
        d = driver(url)
        d.configure()
        assert d.stepped and d.describe()["timing"] == "stepped"
        d.activate()
        cmd = Command(position_demand=np.zeros(1))
        t = []
        for i in range(400):
            m = d.read()
            t.append(m.t)
            assert not m.status & Status.STALE, i
            if i % 50 == 25:
                time.sleep(0.030)                         # a host stall of 30 periods
            cmd.position_demand[0] = 1e-3 * np.sin(2 * np.pi * 5.0 * i * DT)
            d.write(cmd)
        d.deactivate()
        d.close()
        s = d.stats()
        assert proc.wait(15) == 0
    steps = np.diff(np.array(t[5:])) / DT
    np.testing.assert_allclose(steps, 1.0, atol=1e-6)    # one sample per tick, through every stall
    assert s["lost"] == 0 and s["late"] == 0, s
    summary = session_summary(log)
    assert summary["timing"] == "stepped" and summary["stepped_samples"] >= 390
    assert summary["counters"]["commands_received"] == 400


def test_a_stepped_target_trips_its_watchdog_when_the_host_falls_silent(tmp_path):
    """No answer for the watchdog time (60 ms) in stepped timing: the target trips WATCHDOG and says
    which sample went unanswered; the host reads the trip."""
    with emulator(tmp_path, "--stepped", watchdog_ms=60) as (url, proc, log):
        d = driver(url)
        d.configure()
        d.activate()
        cmd = Command(position_demand=np.zeros(1))
        for _ in range(50):
            d.read()
            d.write(cmd)
        m = d.read()                                      # answered by nobody
        k, on = d._used_sample, bool(m.status & Status.ENABLED)     # (read() reuses its measurement)
        time.sleep(0.2)
        with pytest.raises(SafetyStop) as ei:
            d.write(cmd)
            for _ in range(200):
                d.read()
                d.write(cmd)
        assert ei.value.status & Status.WATCHDOG and "no answer to sample" in str(ei.value)
        assert on
        d.deactivate()
        d.close()
        proc.wait(15)
    text = log.read_text()
    assert f"watchdog: no answer to sample {k} for " in text and "stepped timing" in text


def test_a_host_refuses_a_target_of_unknown_timing():
    """A HELLO_ACK with a timing this host does not know (byte 59 = 7) ends the handshake with an error
    that names it; nothing else is sent."""
    srv = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    srv.bind(("127.0.0.1", 0))
    srv.settimeout(5.0)
    got = []

    def target():
        data, addr = srv.recvfrom(2048)
        h = P.unpack(data)
        got.append(h.msg_type)
        a = np.ones(1)
        srv.sendto(P.pack_hello_ack(h.session, 0, 0, dt_ns=1_000_000, watchdog_ns=20_000_000, ramp_ns=1,
                                    session_timeout_ns=1_000_000_000, n_iface=1, state=P.TargetState.DISABLED,
                                    name="odd", position_min=-a, position_max=a, velocity_max=a, force_max=a,
                                    demand_rate_max=a, timing=7), addr)

    th = threading.Thread(target=target, daemon=True)
    th.start()
    d = UdpRigDriver(f"udp://127.0.0.1:{srv.getsockname()[1]}", handshake_timeout_s=0.5, handshake_attempts=2)
    try:
        with pytest.raises(DriverError, match=r"announces timing 7 in HELLO_ACK; this host knows 0 \(realtime\), "
                                              r"1 \(stepped\)"):
            d.configure()
    finally:
        d.close()
        th.join(5)
        srv.close()
    assert got == [P.MsgType.HELLO]
