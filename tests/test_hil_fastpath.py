"""The per-sample short ways of the HIL path are the codec and the session, not copies of them.

MEASUREMENT and COMMAND are packed into reused buffers and checked in place
(rig.hil.protocol MeasurementPacker, CommandPacker, MeasurementReader,
CommandReader); the target's session takes a COMMAND checked in place, the
host's driver a MEASUREMENT. Each is held here to the generic path it
replaces: the same bytes, the same fields, the same refusals, and the same
decisions of the session and of the host, packet for packet.
"""
from __future__ import annotations

import random
import struct
import zlib

import numpy as np
import pytest

from rig.driver import Lifecycle, Measurement, Status
from rig.hil import protocol as P
from rig.hil.protocol import MsgType, ProtocolError, TargetState
from rig.hil.target.session import Session, SessionParams, TargetLimits
from rig.hil.udp import UdpRigDriver

SID = 0x1234ABCD
HOST = ("127.0.0.1", 5000)
MS = 1_000_000


def _reseal(b: bytearray) -> bytes:
    struct.pack_into("<I", b, len(b) - 4, zlib.crc32(bytes(b[:-4])))
    return bytes(b)


@pytest.mark.parametrize("n", [1, 3, 16])
def test_packers_give_the_bytes_of_the_codec(n):
    rng = random.Random(n)
    mp, cp = P.MeasurementPacker(SID, n), P.CommandPacker(SID, n)
    for _ in range(50):
        seq, t, k = rng.getrandbits(34), rng.getrandbits(66), rng.getrandbits(64)   # wider than the fields
        dwell = rng.choice([-5, 0, rng.getrandbits(40)])                             # negative: sent as 0
        pos, force, dem = ([rng.uniform(-1, 1) for _ in range(n)] for _ in range(3))
        st, state, late, es = rng.getrandbits(11), rng.randrange(5), rng.getrandbits(33), rng.getrandbits(32)
        assert mp.pack(seq, t, k, t // 3, t // 5, dwell, es, st, state, late, pos, force, dem) == P.pack_measurement(
            SID, seq, t, sample=k, t_sample_ns=t // 3, echo_t_ns=t // 5, echo_dwell_ns=dwell, echo_seq=es,
            status=st, state=state, commands_late=late, position=pos, force=force, demand=dem)
        enable = rng.random() < 0.5
        assert cp.pack(seq, t, k, dem, enable) == P.pack_command(SID, seq, t, k, dem, enable)
    with pytest.raises(ValueError):
        P.MeasurementPacker(0, n)                  # session 0 is reserved
    with pytest.raises(struct.error):
        mp.pack(0, 0, 0, 0, 0, 0, 0, 0, 0, 0, [0.0] * (n + 1), [0.0] * n, [0.0] * n)


def _variants(good: bytes, n_at: int):
    """(name, datagram) of every way a packet of this size can be refused."""
    def edit(off, fmt, value):
        b = bytearray(good)
        struct.pack_into(fmt, b, off, value)
        return _reseal(b)
    flipped = bytearray(good)
    flipped[30] ^= 0x08
    return [("magic", edit(0, "<4s", b"RHIX")), ("version", edit(4, "<B", 2)), ("type", edit(5, "<B", 0x42)),
            ("length field", edit(6, "<H", len(good) + 8)), ("session 0", edit(8, "<I", 0)),
            ("n", edit(n_at, "<H", 2)), ("crc", bytes(flipped)), ("short", good[:-8]), ("long", good + b"\0" * 8)]


def test_readers_take_what_unpack_takes_and_nothing_else():
    m = P.pack_measurement(SID, 8, 19, sample=42, t_sample_ns=42_000_000, echo_t_ns=18, echo_dwell_ns=300, echo_seq=7,
                           status=0x21, state=2, commands_late=3, position=[1e-4], force=[-1.0], demand=[2e-4])
    v = P.MeasurementReader(1).read(m)
    u = P.unpack(m)
    assert (v[P.M_SESSION], v[P.M_SEQ], v[P.M_T_SEND], v[P.M_SAMPLE], v[P.M_T_SAMPLE], v[P.M_ECHO_T],
            v[P.M_ECHO_DWELL], v[P.M_ECHO_SEQ], v[P.M_STATUS], v[P.M_STATE], v[P.M_COMMANDS_LATE]) == \
        (u.session, u.seq, u.t_send_ns, u.sample, u.t_sample_ns, u.echo_t_ns, u.echo_dwell_ns, u.echo_seq, u.status,
         u.state, u.commands_late)
    assert v[P.M_ARRAYS:] == (1e-4, -1.0, 2e-4)
    c = P.pack_command(SID, 7, 1000, 41, [1e-3, 2.0], enable=False)
    assert P.CommandReader(2).read(c)[4:] == (SID, 7, 1000, 41, 0, 2, 0, 1e-3, 2.0)
    buf = bytearray(2048)                                       # a receive buffer longer than the datagram
    buf[:len(m)] = m
    assert P.MeasurementReader(1).read(buf, len(m)) == v
    assert P.MeasurementReader(1).read(buf, len(m) + 1) is None
    for reader, good, n_at in ((P.MeasurementReader(1), m, 64), (P.CommandReader(1), P.pack_command(SID, 7, 0, 4, [1.0]), 34)):
        for name, bad in _variants(good, n_at):
            assert reader.read(bad) is None, name
            if name != "n":                                     # (another n is a valid packet of its size)
                with pytest.raises(ProtocolError):
                    P.unpack(bad)


# -- the target: a COMMAND checked in place decides as a decoded one -------------------------------
def _session():
    limits = TargetLimits(position_min=-0.05, position_max=0.05, force_max=100.0, velocity_max=5.0,
                          demand_rate_max=10.0)
    return Session(SessionParams(dt=1e-3, n_iface=1, name="Test:rig", limits=limits, watchdog_ns=5 * MS,
                                 ramp_ns=3 * MS, session_timeout_ns=1000 * MS, extrapolate_s=0.002))


def _script():
    """A session's worth of host datagrams, with (sample at which to feed it) ordering: commands on
    time, late, missing, duplicated, from elsewhere, of another session, of another n, from the future."""
    seq = iter(range(100, 10_000))
    out = [(0, P.pack_hello(SID, next(seq), 0, dt_ns=MS, n_iface=1), HOST), (1, P.pack_enable(SID, next(seq), 0), HOST)]
    for k in range(2, 60):
        if k % 7 != 3:                                          # else missing: projected, then held
            d = P.pack_command(SID, next(seq), k * 10, k - 1 if k % 11 else k - 3, [1e-4 * k], enable=k % 13 != 5)
            out.append((k, d, HOST))
            if k % 9 == 0:
                out.append((k, d, HOST))                        # a duplicate
        if k % 10 == 4:                                         # k = 4, 14, ..., 54: six times five
            out.append((k, P.pack_command(SID, next(seq), 0, k - 1, [0.01]), ("127.0.0.1", 6000)))   # elsewhere
            out.append((k, P.pack_command(SID ^ 1, next(seq), 0, k - 1, [0.01]), HOST))           # another session
            out.append((k, P.pack_command(SID, next(seq), 0, k - 1, [0.01, 0.0]), HOST))          # another n
            out.append((k, P.pack_command(SID, next(seq), 0, 2**63, [0.01]), HOST))                # the future
            b = bytearray(P.pack_command(SID, next(seq), 0, k - 1, [0.01]))
            b[-1] ^= 1
            out.append((k, bytes(b), HOST))                                                        # a bad CRC
    out.append((60, P.pack_bye(SID, next(seq), 0), HOST))
    return out


def _run(feed):
    """Run the script through a session; ``feed(session, data, addr, now)``. Everything it sent."""
    s, script, sent = _session(), _script(), []
    i = 0
    for k in range(70):
        while i < len(script) and script[i][0] == k:
            feed(s, script[i][1], script[i][2], k * MS + 500)
            i += 1
        s.sample([1e-5 * k], [0.1], 0, k * MS, k * MS)
        s.end_sample(k * MS)
        sent += [(d, a, r) for d, a, r in s.outbox]
        s.outbox.clear()
    return sent, s


def test_the_session_decides_alike_on_either_way_in():
    def generic(s, data, addr, now):                           # decoded by the codec, then receive()
        try:
            msg = P.unpack(data)
        except ProtocolError as e:
            s.reject(e, addr, now)
            return
        s.receive(msg, addr, now)

    def in_place(s, data, addr, now):                          # as the link hands it: a view of its buffer
        buf = bytearray(2048)
        buf[:len(data)] = data
        s.datagram(memoryview(buf)[:len(data)], addr, now)

    a, sa = _run(generic)
    b, sb = _run(in_place)
    c, sc = _run(lambda s, data, addr, now: s.datagram(data, addr, now))
    assert a == b == c                                         # every packet out, byte for byte
    assert sa.counters == sb.counters == sc.counters
    assert sa.counters["commands_received"] > 30 and sa.counters["foreign"] == 12 and sa.counters["malformed"] == 18
    assert sa.counters["duplicate_or_old"] >= 5 and sa.counters["commands_late"] > 0
    assert sa.finished and sb.finished


# -- the host: a MEASUREMENT read in place updates the driver as a decoded one ---------------------------
def _host():
    d = UdpRigDriver("udp://127.0.0.1:9")
    d.sid, d.n_iface, d.dt, d._dt_ns, d._tol_ns = SID, 1, 1e-3, MS, MS // 2
    d.target = P.unpack(P.pack_hello_ack(SID, 0, 0, dt_ns=MS, watchdog_ns=20 * MS, ramp_ns=100 * MS,
                                         session_timeout_ns=5000 * MS, n_iface=1, state=1, name="t",
                                         position_min=[-1], position_max=[1], velocity_max=[1], force_max=[1],
                                         demand_rate_max=[1]))
    d._meas = Measurement(position=np.zeros(1), force=np.zeros(1))
    d._read_meas = P.MeasurementReader(1).read
    d._rxm = P.MeasurementMsg(SID, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, np.zeros(1), np.zeros(1), np.zeros(1))
    d.state, d._enabled_from, d._anchor_t, d._anchor_s = Lifecycle.ACTIVE, 0, 0, 0
    return d


def _measurements():
    rng = random.Random(5)
    out = []
    for k in range(300):
        seq = k + 1 if k % 17 else k - 3                       # reordered now and then
        data = P.pack_measurement(SID if k % 23 else SID ^ 7, seq, k, sample=k - (k % 29 == 0), t_sample_ns=k * MS,
                                  echo_t_ns=k, echo_dwell_ns=k % 5, echo_seq=k // 2, state=TargetState.ENABLED,
                                  status=int(Status.ENABLED) | (int(Status.DEMAND_HELD) if k % 3 == 0 else 0),
                                  commands_late=k // 10, position=[rng.uniform(-1e-3, 1e-3)], force=[rng.random()],
                                  demand=[rng.random() * 1e-3])
        out.append(data if k % 31 else data[:-1] + bytes([data[-1] ^ 1]))      # a bad CRC now and then
        if k % 41 == 0:
            out.append(data)                                   # a duplicate
    return out


def test_the_host_takes_a_measurement_alike_on_either_way_in():
    fast, slow = _host(), _host()
    for i, data in enumerate(_measurements()):
        t_rx = 1_000_000 + i * MS + (i % 7) * 200_000           # some late
        buf = bytearray(2048)
        buf[:len(data)] = data
        if not fast._fast_measurement(buf, len(data), t_rx):
            fast._datagram(data, t_rx)
        slow._datagram(data, t_rx)
        for d in (fast, slow):
            if d._rx is not None:
                d._use(d._rx, stale=False)
        a, b = fast._rx, slow._rx
        if a is None or b is None:
            assert a is b                                      # (the first ones are foreign or broken)
            continue
        assert (a.sample, a.t_sample_ns, a.echo_t_ns, a.echo_dwell_ns, a.echo_seq, a.status, a.state, a.commands_late) \
            == (b.sample, b.t_sample_ns, b.echo_t_ns, b.echo_dwell_ns, b.echo_seq, b.status, b.state, b.commands_late)
        assert fast._meas.position[0] == slow._meas.position[0] and fast.applied_demand[0] == slow.applied_demand[0]
    assert fast.counters == slow.counters
    c = fast.counters
    assert c["rx_measurements"] > 250 and c["foreign"] > 5 and c["malformed"] > 5 and c["duplicate"] > 3
    assert c["reordered"] > 5 and c["late"] > 10
    np.testing.assert_array_equal(fast.rtt_ns(), slow.rtt_ns())


def test_the_host_accepts_the_target_s_own_stream_after_a_long_silence():
    """A host that read nothing for longer than 2**16 of the target's packets (6.5 s at 10 kHz) takes
    the stream up again; a jump that the time passed cannot explain is still dropped."""
    d = _host()
    d._dt_ns = 100_000                                         # 10 kHz
    first = P.pack_measurement(SID, 10, 0, sample=0, t_sample_ns=0, echo_t_ns=0, echo_dwell_ns=0, echo_seq=0,
                               status=1, state=2, commands_late=0, position=[0.0], force=[0.0], demand=[0.0])
    d._datagram(first, 1_000)
    later = P.pack_measurement(SID, 10 + 80_000, 0, sample=80_000, t_sample_ns=0, echo_t_ns=0, echo_dwell_ns=0,
                               echo_seq=0, status=1, state=2, commands_late=0, position=[0.0], force=[0.0], demand=[0.0])
    d._datagram(later, 1_000 + 8 * 10**9)                      # 8 s later: 80 000 samples
    assert d._rx_sample == 80_000 and d.counters["seq_jump"] == 0
    forged = P.pack_measurement(SID, 10 + 80_000 + 2**30, 0, sample=90_000, t_sample_ns=0, echo_t_ns=0,
                                echo_dwell_ns=0, echo_seq=0, status=1, state=2, commands_late=0, position=[0.0],
                                force=[0.0], demand=[0.0])
    d._datagram(forged, 1_000 + 8 * 10**9 + 100_000)
    assert d._rx_sample == 80_000 and d.counters["seq_jump"] == 1


class _QueueSock:
    """A non-blocking socket's receive side over a list of datagrams; counts the reads."""

    def __init__(self):
        self.queue: list[bytes] = []
        self.reads = 0

    def recv_into(self, buf):
        self.reads += 1
        if not self.queue:
            raise BlockingIOError
        data = self.queue.pop(0)
        buf[:len(data)] = data
        return len(data)


def _meas(k: int) -> bytes:
    return P.pack_measurement(SID, k, 0, sample=k, t_sample_ns=k * MS, echo_t_ns=0, echo_dwell_ns=0, echo_seq=0,
                              state=TargetState.ENABLED, status=int(Status.ENABLED), commands_late=0,
                              position=[1e-4 * k], force=[0.1], demand=[1e-4 * k])


def test_the_host_takes_a_punctual_sample_at_once_and_reads_a_backlog_to_its_newest():
    """The wait for the next sample ends when it is read, on time and in order (no read of an empty
    socket after it); a sample that came late may have newer ones queued behind it: they are read
    to the newest (superseded), as before."""
    d = _host()
    d.sock = q = _QueueSock()
    now = [0]
    d.clock = lambda: now[0]
    d._spin_ns = 0
    used = d._used_sample = 0
    d._rx_sample = 0
    q.queue = [_meas(1), _meas(2)]              # (2 is not due yet; it stays queued)
    now[0] = MS + MS // 4                      # sample 1 is due at 1 ms (+ 0.5 ms tolerance): on time
    assert d._pump(10 * MS, lambda: d._rx_sample > used, MS)
    assert d._rx_sample == 1 and q.reads == 1 and len(q.queue) == 1
    used = d._used_sample = 1
    d._anchor_t, d._anchor_s = now[0], 1
    q.queue += [_meas(3), _meas(4)]
    now[0] += 5 * MS                           # 2, 3, 4 came late: all are read, and the empty socket
    assert d._pump(now[0] + 10 * MS, lambda: d._rx_sample > used, now[0])
    assert d._rx_sample == 4 and q.reads == 1 + 4 and not q.queue
    assert d.counters["late"] >= 1 and d.counters["rx_measurements"] == 4


class _TimedSock:
    """A non-blocking socket's receive side whose datagrams arrive at given times of a fake clock that
    moves 1 us at every reading."""

    def __init__(self, arrivals):
        self.arrivals = list(arrivals)       # [(t_ns, data)]
        self.now = 0

    def clock(self) -> int:
        self.now += 1_000
        return self.now

    def recv_into(self, buf):
        if not self.arrivals or self.arrivals[0][0] > self.now:
            raise BlockingIOError
        data = self.arrivals.pop(0)[1]
        buf[:len(data)] = data
        return len(data)


@pytest.mark.parametrize("tolerance_s, taken", [(None, True), (0.5e-3, False)])
def test_a_sample_late_by_most_of_a_period_is_answered_not_repeated_over(tolerance_s, taken):
    """The answer to sample k is due at the target by sample k + 1: the host waits for k for
    LATE_TOLERANCE_SHARE of a period by default, so a sample 0.7 period late is taken and answered,
    not given up for a repeat of the last command (whose tick would hold up the answer). With a
    tolerance of half a period the same sample is too late: the tick repeats sample 0 (STALE)."""
    from rig.hil.udp import LATE_TOLERANCE_SHARE
    assert 0.7 < LATE_TOLERANCE_SHARE < 1.0
    d = _host()
    d.late_tolerance_s = tolerance_s
    d._tol_ns = d._tolerance_ns()
    d.sock = sock = _TimedSock([(MS + 7 * MS // 10, _meas(1))])    # due at 1 ms, comes at 1.7 ms
    d.clock = sock.clock
    d._spin_ns = 10 * MS                                           # spin (the fake socket has no select)
    d._used_sample = d._rx_sample = 0
    d._fresh = True
    m = d.read()
    if taken:
        assert d._used_sample == 1 and not m.status & Status.STALE
        assert d.counters["lost"] == 0 and d.counters["late"] == 0
    else:
        assert d._used_sample == 0 and m.status & Status.STALE
        assert d.counters["lost"] == 1
