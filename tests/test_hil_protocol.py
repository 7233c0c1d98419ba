"""The HIL wire codec: round trips, the documented layout, and every rejection class; the target's
session state machine and its command shaping, driven without any socket or clock."""
from __future__ import annotations

import pathlib
import re
import struct
import time
import zlib

import numpy as np
import pytest

from rig.driver import SafetyStop, Status
from rig.hil import protocol as P
from rig.hil.protocol import MsgType, ProtocolError, Result, TargetState, Trip
from rig.hil.target.session import ANNOUNCE_EVERY, Session, SessionParams, TargetLimits
from rig.hil.target.shaping import DemandFault, Ramp, Shaper, ramp_samples

SID = 0x1234ABCD
DOC = pathlib.Path(__file__).resolve().parents[1] / "docs" / "hil-protocol.md"


def all_packets(n=1):
    a = np.arange(1, n + 1, dtype=float)
    return {
        MsgType.HELLO: P.pack_hello(SID, 1, 11, dt_ns=1_000_000, watchdog_ns=5_000_000, n_iface=n),
        MsgType.HELLO_ACK: P.pack_hello_ack(SID, 0, 12, dt_ns=1_000_000, watchdog_ns=20_000_000, ramp_ns=100_000_000,
                                            session_timeout_ns=5_000_000_000, n_iface=n, state=1, name="SimRig:x",
                                            position_min=-a, position_max=a, velocity_max=2 * a, force_max=100 * a,
                                            demand_rate_max=5 * a),
        MsgType.ENABLE: P.pack_enable(SID, 2, 13),
        MsgType.DISABLE: P.pack_disable(SID, 3, 14, ramp_ns=50_000_000),
        MsgType.ESTOP: P.pack_estop(SID, 4, 15),
        MsgType.RESET: P.pack_reset(SID, 5, 16),
        MsgType.BYE: P.pack_bye(SID, 6, 17),
        MsgType.COMMAND: P.pack_command(SID, 7, 18, 41, 1e-3 * a, enable=True),
        MsgType.MEASUREMENT: P.pack_measurement(SID, 8, 19, sample=42, t_sample_ns=42_000_000, echo_t_ns=18,
                                                echo_dwell_ns=300, echo_seq=7,
                                                status=int(Status.ENABLED | Status.DEMAND_SATURATED),
                                                state=2, commands_late=3, position=a * 1e-4, force=-a,
                                                demand=a * 2e-4),
        MsgType.STATUS: P.pack_status(SID, 9, 20, ack_type=MsgType.ENABLE, result=0, state=2, trip=0, ack_seq=2,
                                      status=1, sample=43, counters=range(1, 9), reason="enabled"),
    }


@pytest.mark.parametrize("n", [1, 3])
def test_round_trip_every_type(n):
    for t, pkt in all_packets(n).items():
        assert len(pkt) == P.packet_size(t, n)
        msg = P.unpack(pkt, SID)
        assert msg.msg_type == t and msg.session == SID
    a = np.arange(1, n + 1, dtype=float)
    pk = all_packets(n)
    m = P.unpack(pk[MsgType.MEASUREMENT])
    assert (m.sample, m.t_sample_ns, m.echo_t_ns, m.echo_dwell_ns, m.echo_seq, m.state, m.commands_late) == \
        (42, 42_000_000, 18, 300, 7, 2, 3)
    assert m.status == Status.ENABLED | Status.DEMAND_SATURATED
    np.testing.assert_array_equal(m.position, a * 1e-4)
    np.testing.assert_array_equal(m.force, -a)
    np.testing.assert_array_equal(m.demand, a * 2e-4)
    c = P.unpack(pk[MsgType.COMMAND])
    assert c.sample == 41 and c.enable and c.seq == 7 and c.t_send_ns == 18
    np.testing.assert_array_equal(c.demand, 1e-3 * a)
    h = P.unpack(pk[MsgType.HELLO_ACK])
    assert (h.dt_ns, h.watchdog_ns, h.ramp_ns, h.n_iface, h.state, h.name) == \
        (1_000_000, 20_000_000, 100_000_000, n, 1, "SimRig:x")
    np.testing.assert_array_equal(h.force_max, 100 * a)
    hello = P.unpack(pk[MsgType.HELLO])
    assert (hello.dt_ns, hello.watchdog_ns, hello.n_iface) == (1_000_000, 5_000_000, n)
    st = P.unpack(pk[MsgType.STATUS])
    assert st.counters == tuple(range(1, 9)) and st.reason == "enabled" and st.sample == 43
    assert st.counter_dict()["commands_received"] == 1
    assert P.unpack(pk[MsgType.DISABLE]).ramp_ns == 50_000_000


def test_command_disable_flag_and_extremes():
    pkt = P.pack_command(P.U32, P.U32, 2**64 - 1, 2**64 - 1, [np.inf], enable=False)
    c = P.unpack(pkt)
    assert not c.enable and c.seq == P.U32 and c.session == P.U32 and c.sample == 2**64 - 1
    assert c.demand[0] == np.inf
    # seq wraps when packed
    assert P.unpack(P.pack_command(SID, 2**32 + 5, 0, 0, [0.0])).seq == 5


def test_layout_matches_the_documented_offsets():
    """Byte offsets stated in docs/hil-protocol.md, checked on real packets."""
    m = all_packets(1)[MsgType.MEASUREMENT]
    assert m[0:4] == b"RHIL" and m[4] == 1 and m[5] == 0x82
    assert struct.unpack_from("<H", m, 6)[0] == len(m) == 100
    assert struct.unpack_from("<I", m, 8)[0] == SID
    assert struct.unpack_from("<I", m, 12)[0] == 8
    assert struct.unpack_from("<Q", m, 16)[0] == 19
    assert struct.unpack_from("<Q", m, 24)[0] == 42           # sample
    assert struct.unpack_from("<I", m, 60)[0] == 0x21         # status
    assert struct.unpack_from("<H", m, 64)[0] == 1            # n
    assert struct.unpack_from("<d", m, 72)[0] == 1e-4         # position[0]
    assert struct.unpack_from("<d", m, 80)[0] == -1.0         # force[0]
    assert struct.unpack_from("<d", m, 88)[0] == 2e-4         # demand[0]
    assert struct.unpack_from("<I", m, 96)[0] == zlib.crc32(m[:96])
    c = all_packets(1)[MsgType.COMMAND]
    assert len(c) == 52 and struct.unpack_from("<Q", c, 24)[0] == 41
    assert struct.unpack_from("<H", c, 32)[0] == 1 and struct.unpack_from("<H", c, 34)[0] == 1
    assert struct.unpack_from("<d", c, 40)[0] == 1e-3
    s = all_packets(1)[MsgType.STATUS]
    assert len(s) == 148 and s[24] == MsgType.ENABLE and struct.unpack_from("<Q", s, 40)[0] == 43
    assert struct.unpack_from("<8I", s, 48) == tuple(range(1, 9)) and s[80:87] == b"enabled"
    h = all_packets(1)[MsgType.HELLO_ACK]
    assert len(h) == 140 and struct.unpack_from("<H", h, 56)[0] == 1 and h[64:72] == b"SimRig:x"
    assert struct.unpack_from("<5d", h, 96) == (-1.0, 1.0, 2.0, 100.0, 5.0)
    assert h[59] == P.TIMING_REALTIME == 0 and P.unpack(h).timing == 0        # timing (R35): real time
    a = np.ones(1)
    hs = P.pack_hello_ack(SID, 0, 12, dt_ns=1_000_000, watchdog_ns=2_000_000, ramp_ns=1, session_timeout_ns=1,
                          n_iface=1, state=1, name="x", position_min=-a, position_max=a, velocity_max=a,
                          force_max=a, demand_rate_max=a, timing=P.TIMING_STEPPED)
    assert hs[59] == 1 and hs[60:64] == b"\0" * 4 and P.unpack(hs).timing == P.TIMING_STEPPED


def test_document_states_the_same_sizes_and_values():
    text = DOC.read_text()
    for t in MsgType:
        assert re.search(rf"\b{t.name}\b.*0x{t.value:02x}", text, re.I), f"{t.name} missing from the doc"
    for name, value in (("ENABLED", 1), ("WATCHDOG", 64), ("STALE", 256), ("ESTOP", 128)):
        assert re.search(rf"{name}\W.*\b{value}\b|{name}.*1 << {int(np.log2(value))}", text), name
    assert "RHIL" in text and "zlib.crc32" in text
    for size in ("52", "100", "148", "140", "28", "36"):
        assert size in text


def test_seq_arithmetic_wraps():
    assert P.seq_newer(1, 0) and not P.seq_newer(0, 1)
    assert P.seq_newer(0, P.U32) and P.seq_newer(5, 2**32 - 3)
    assert not P.seq_newer(7, 7)
    assert P.seq_diff(2, 2**32 - 2) == 4 and P.seq_diff(2**32 - 2, 2) == -4


def test_seq_window_tells_new_duplicate_and_old_across_the_wrap():
    w = P.SeqWindow()
    start = 2**32 - 3
    assert w.check(start) == "new"
    assert w.check(start) == "dup"
    assert [w.check((start + i) & P.U32) for i in (1, 2, 4, 5)] == ["new"] * 4   # across the wrap
    assert w.hi == (start + 5) & P.U32
    assert w.check((start + 3) & P.U32) == "old"     # reordered, inside the window: remembered
    assert w.check((start + 3) & P.U32) == "dup"
    assert w.check((start + 4) & P.U32) == "dup"
    assert w.check((start + 5 - 64) & P.U32) == "old"  # beyond the window: old, never dup
    assert w.check((start + 5 - 64) & P.U32) == "old"
    assert w.check((start + 5 + 100) & P.U32) == "new"  # a jump wider than the window
    assert w.mask == 1
    assert w.check((start + 5) & P.U32) == "old"


# -- rejection of every malformed class --------------------------------------------
def reseal(b: bytearray) -> bytes:
    struct.pack_into("<I", b, len(b) - 4, zlib.crc32(bytes(b[:-4])))
    return bytes(b)


def reason_of(data, session=None):
    with pytest.raises(ProtocolError) as ei:
        P.unpack(data, session)
    assert ei.value.reason in P.REASONS
    return ei.value


def test_rejects_short_and_empty():
    assert reason_of(b"").reason == "length"
    assert reason_of(all_packets()[MsgType.COMMAND][:20]).reason == "length"


def test_rejects_bad_magic():
    b = bytearray(all_packets()[MsgType.COMMAND])
    b[0:4] = b"XXXX"
    e = reason_of(reseal(b))
    assert e.reason == "magic" and "XXXX" in str(e)


def test_rejects_other_version():
    b = bytearray(all_packets()[MsgType.HELLO])
    b[4] = 2
    e = reason_of(reseal(b))
    assert e.reason == "version" and e.version == 2 and e.msg_type == MsgType.HELLO and e.session == SID


def test_rejects_length_field_mismatch():
    b = bytearray(all_packets()[MsgType.COMMAND])
    struct.pack_into("<H", b, 6, 60)
    assert reason_of(reseal(b)).reason == "length"
    # a truncated datagram whose length field still says the full size
    assert reason_of(all_packets()[MsgType.MEASUREMENT][:-8]).reason == "length"


def test_rejects_bad_crc_and_every_single_bit_flip():
    pkt = all_packets()[MsgType.MEASUREMENT]
    b = bytearray(pkt)
    b[-1] ^= 0xFF
    assert reason_of(bytes(b)).reason == "crc"
    for i in range(8, len(pkt) - 4):          # past magic/version/type/length: the CRC must catch it
        b = bytearray(pkt)
        b[i] ^= 0x10
        assert reason_of(bytes(b)).reason == "crc", i


def test_rejects_unknown_type():
    b = bytearray(all_packets()[MsgType.ENABLE])
    b[5] = 0x42
    e = reason_of(reseal(b))
    assert e.reason == "type" and "0x42" in str(e)


def test_rejects_foreign_session_and_session_zero():
    pkt = all_packets()[MsgType.MEASUREMENT]
    e = reason_of(pkt, session=SID + 1)
    assert e.reason == "session" and e.session == SID
    b = bytearray(pkt)
    struct.pack_into("<I", b, 8, 0)
    assert reason_of(reseal(b)).reason == "session"
    assert P.unpack(pkt, SID).sample == 42


def test_rejects_inconsistent_counts_and_sizes():
    # n field says 2 but the packet carries 1 DOF
    b = bytearray(all_packets()[MsgType.COMMAND])
    struct.pack_into("<H", b, 34, 2)
    assert reason_of(reseal(b)).reason == "length"
    # n outside 1..MAX_IFACE
    b = bytearray(all_packets()[MsgType.MEASUREMENT])
    struct.pack_into("<H", b, 64, 0)
    assert reason_of(reseal(b)).reason == "count"
    # fixed-size message with extra bytes
    b = bytearray(all_packets()[MsgType.ENABLE][:-4] + b"\0" * 8 + b"\0" * 4)
    struct.pack_into("<H", b, 6, len(b))
    assert reason_of(reseal(b)).reason == "length"


def test_packers_refuse_bad_input():
    with pytest.raises(ValueError):
        P.pack_enable(0, 0, 0)                        # session 0 is reserved
    with pytest.raises(ValueError):
        P.pack_command(SID, 0, 0, 0, [0.0] * (P.MAX_IFACE + 1))
    with pytest.raises(ValueError):
        P.pack_measurement(SID, 0, 0, sample=0, t_sample_ns=0, echo_t_ns=0, echo_dwell_ns=0, echo_seq=0,
                           status=0, state=0, commands_late=0, position=[0.0], force=[0.0, 1.0], demand=[0.0])


# -- the target's session: a pure state machine, fed messages and samples with their time --------
HOST = ("127.0.0.1", 5000)
MS = 1_000_000                  # ns


def new_session(**kw):
    limits = TargetLimits(position_min=-0.05, position_max=0.05, force_max=100.0, velocity_max=5.0,
                          demand_rate_max=10.0)
    p = dict(dt=1e-3, n_iface=1, name="Test:rig", limits=limits, watchdog_ns=20 * MS, ramp_ns=5 * MS,
             session_timeout_ns=1000 * MS, extrapolate_s=0.005)
    p.update(kw)
    return Session(SessionParams(**p))


def take(s):
    """The packets the session queued, decoded: [(message, address, reply)]; the outbox is emptied."""
    out = [(P.unpack(d), a, r) for d, a, r in s.outbox]
    s.outbox.clear()
    return out


class Host:
    """Packets of one host session, with increasing sequence numbers."""

    def __init__(self, sid=SID):
        self.sid, self.seq = sid, 0

    def __getattr__(self, name):        # host.enable(t) -> P.pack_enable(sid, seq, t)
        pack = getattr(P, f"pack_{name}")

        def make(*args, **kw):
            self.seq += 1
            return pack(self.sid, self.seq, *args, **kw)
        return make


def tick(s, now, pos=0.0, force=0.0, status=0):
    """One sample at ``now``: (drive enable, its MEASUREMENT, the other packets)."""
    enable = s.sample([pos], [force], status, now, now)
    s.end_sample(now)
    out = take(s)
    meas = [m for m, _, _ in out if m.msg_type == MsgType.MEASUREMENT]
    assert len(meas) == 1
    return enable, meas[0], [m for m, _, _ in out if m.msg_type != MsgType.MEASUREMENT]


def opened(**kw):
    s, h = new_session(**kw), Host()
    s.datagram(h.hello(0, dt_ns=MS, n_iface=1), HOST, 0)
    take(s)
    return s, h


def test_session_handshake_refusals_and_foreign_traffic():
    s, h = new_session(), Host()
    s.datagram(h.hello(0, dt_ns=2 * MS), HOST, 10)                 # the wrong period
    (st, addr, reply), = take(s)
    assert st.result == Result.REFUSED and "period mismatch" in st.reason and reply and addr == HOST
    assert s.state == TargetState.IDLE and not s.open
    s.datagram(h.enable(0), HOST, 20)                             # no session: foreign, not answered
    assert take(s) == [] and s.idle_counters["foreign"] == 1
    s.datagram(h.hello(0, dt_ns=MS, watchdog_ns=5 * MS, n_iface=1), HOST, 30)
    (ack, addr, reply), = take(s)
    assert ack.msg_type == MsgType.HELLO_ACK and not reply and addr == HOST and ack.session == SID
    assert (ack.dt_ns, ack.watchdog_ns, ack.ramp_ns, ack.n_iface, ack.state, ack.name) == \
        (MS, 5 * MS, 5 * MS, 1, TargetState.DISABLED, "Test:rig")   # a host may ask for a shorter watchdog
    assert ack.position_max[0] == 0.05 and ack.force_max[0] == 100.0 and ack.demand_rate_max[0] == 10.0
    assert s.open and s.last_rx_ns == 30
    s.datagram(h.hello(0, dt_ns=MS), HOST, 40)                    # our HELLO_ACK was lost: again
    assert [m.msg_type for m, _, _ in take(s)] == [MsgType.HELLO_ACK]
    s.datagram(P.pack_hello(SID, h.seq, 0), HOST, 50)             # the same seq: a duplicate
    assert take(s) == [] and s.counters["duplicate_or_old"] == 1
    other = ("127.0.0.1", 6000)
    s.datagram(Host(77).hello(0), other, 60)                      # another host: BUSY, to it
    (busy, addr, reply), = take(s)
    assert busy.result == Result.BUSY and busy.session == 77 and addr == other and reply
    s.datagram(Host().enable(0), other, 70)                       # our session id from elsewhere
    assert take(s) == [] and s.counters["foreign"] == 2
    b = bytearray(Host(78).hello(0))
    b[4] = 2                                                       # protocol version 2
    s.datagram(reseal(b), other, 80)
    (v, addr, reply), = take(s)
    assert v.result == Result.VERSION and v.session == 78 and reply and s.counters["malformed"] == 1


def test_session_streams_while_disabled_and_applies_a_command_at_the_next_sample():
    s, h = opened()
    for k in range(3):
        enable, m, _ = tick(s, k * MS, pos=1e-4)
        assert not enable and m.sample == k and m.state == TargetState.DISABLED and not m.status & Status.ENABLED
    s.datagram(h.enable(0), HOST, 3 * MS - 10)
    (ack, _, _), = take(s)
    assert ack.ack_type == MsgType.ENABLE and ack.result == Result.OK and ack.state == TargetState.ENABLED
    assert ack.sample == 3                                        # the first sample that shows it
    enable, m, _ = tick(s, 3 * MS, pos=2e-4)                      # demand := the measured position
    assert enable and m.status & Status.ENABLED and m.demand[0] == 2e-4 and s.demand == [2e-4]
    assert not m.status & Status.DEMAND_HELD                      # (the sample of the ENABLE itself)
    s.datagram(h.command(3 * MS + 200_000, 3, [1e-3]), HOST, 3 * MS + 300_000)   # answers 3, before sample 4
    enable, m, _ = tick(s, 4 * MS, pos=3e-4)
    assert m.demand[0] == 2e-4 and not m.status & Status.DEMAND_HELD
    assert s.demand == [1e-3]                                     # applied over [t_4, t_5)
    assert (m.echo_seq, m.echo_t_ns, m.echo_dwell_ns) == (h.seq, 3 * MS + 200_000, MS - 300_000)
    enable, m, _ = tick(s, 5 * MS)                                # no command for sample 4
    assert m.demand[0] == 1e-3 and m.status & Status.DEMAND_HELD
    assert s.counters["samples_without_command"] == 1 and s.counters["commands_received"] == 1
    assert s.demand == [1e-3]                                     # (no slope yet: held)


def test_session_projects_a_missing_command_along_the_last_two():
    s, h = opened()
    tick(s, 0)
    s.datagram(h.enable(0), HOST, 10)
    take(s)
    for k in range(1, 4):                  # commands answering 1, 2 on time: a ramp of 0.1 mm per sample
        tick(s, k * MS)
        if k < 3:
            s.datagram(h.command(0, k, [1e-4 * k]), HOST, k * MS + 10)
    assert s.demand == [2e-4]              # sample 3 had the answer to 2
    tick(s, 4 * MS)                        # none for 3: projected, 1 sample ahead
    assert s.demand == pytest.approx([3e-4], abs=1e-15)
    s.datagram(h.command(0, 2, [5e-3]), HOST, 4 * MS + 10)       # late, and not newer than the newest taken
    enable, m, _ = tick(s, 5 * MS)                                # (a host's repeat): no new demand, the
    assert s.demand == pytest.approx([4e-4], abs=1e-15)           # projection goes on, the sample flagged
    assert m.status & Status.DEMAND_HELD and s.counters["commands_late"] == 1
    assert s.counters["samples_without_command"] == 2
    assert s.last_cmd_k == 5                                      # it fed the watchdog


def test_a_late_repeat_is_counted_late_and_told_apart_from_a_late_answer():
    """``commands_late`` counts every valid command older than the newest sample sent, a host's
    repeat (R3) too; ``late_repeats`` counts those that answered a sample no newer than a command read
    before them, so that ``commands_late - late_repeats`` is the late answers (benchmarks/hil.py)."""
    s, h = opened()
    tick(s, 0)
    s.datagram(h.enable(0), HOST, 10)
    take(s)
    tick(s, 1 * MS)
    s.datagram(h.command(0, 1, [1e-4]), HOST, 1 * MS + 10)         # answers 1 on time
    tick(s, 2 * MS)
    tick(s, 3 * MS)
    s.datagram(h.command(0, 1, [1e-4]), HOST, 3 * MS + 10)         # its repeat, after sample 3: late
    assert (s.counters["commands_late"], s.late_repeats) == (1, 1)
    s.datagram(h.command(0, 2, [2e-4]), HOST, 3 * MS + 20)         # the first answer to 2, late
    assert (s.counters["commands_late"], s.late_repeats) == (2, 1)
    s.datagram(h.command(0, 3, [3e-4]), HOST, 3 * MS + 30)         # the answer to 3, on time
    s.datagram(h.command(0, 3, [3e-4]), HOST, 3 * MS + 40)         # a repeat before sample 4: not late
    assert (s.counters["commands_late"], s.late_repeats, s.counters["commands_received"]) == (2, 1, 5)
    summary = s.close("bye", 4 * MS)
    assert summary["late_repeats"] == 1 and summary["counters"]["commands_late"] == 2


def test_an_answer_read_in_measure_s_last_drain_is_on_time_and_used_for_its_sample():
    """``Session.measure``'s ``last_drain`` runs after the sample's checks and before the MEASUREMENT is
    decided: an answer to the last sample read there is not late, the MEASUREMENT does not say the
    demand is held, it echoes the answer, and its send time and the answer's dwell are the drain's
    clock. The same answer read after the MEASUREMENT went out is late."""
    for in_drain in (True, False):
        s, h = opened()
        tick(s, 0)
        s.datagram(h.enable(0), HOST, 10)
        take(s)
        tick(s, 1 * MS)                                         # sample 1 sent
        answer = h.command(2 * MS + 100, 1, [1e-4])            # sent 0.1 us after sample 2

        def drain():
            s.datagram(answer, HOST, 2 * MS + 300)               # read 0.3 us after the checks' clock
            return 2 * MS + 500
        s.measure([0.0], [0.0], 0, 2 * MS, 2 * MS, drain if in_drain else None)
        if not in_drain:
            s.datagram(answer, HOST, 2 * MS + 300)
        s.shape(2 * MS)
        m, = [m for m, _, _ in take(s) if m.msg_type == MsgType.MEASUREMENT]
        assert m.sample == 2
        if in_drain:
            assert s.counters["commands_late"] == 0 and s.counters["samples_without_command"] == 0
            assert not m.status & Status.DEMAND_HELD
            assert (m.t_send_ns, m.echo_seq, m.echo_dwell_ns) == (2 * MS + 500, h.seq, 200)
            assert s.demand == pytest.approx([1e-4])               # the answer to 1 is applied over 2 -> 3
        else:
            assert s.counters["commands_late"] == 1 and s.counters["samples_without_command"] == 1
            assert m.status & Status.DEMAND_HELD and m.t_send_ns == 2 * MS


def test_an_answer_that_comes_while_the_measurement_is_packed_is_read_and_the_packet_packed_again():
    """``Session.measure``'s ``pending`` is asked once the MEASUREMENT is packed: a datagram that came
    meanwhile is read (``last_drain`` again) and the packet packed again, so that an answer that came
    while it was packed is on time and the MEASUREMENT says so. Its seq is taken when it is sent:
    a STATUS that a datagram read there causes goes out first, and the seqs stay contiguous. A socket
    that never empties is polled at most ``RECHECKS`` times; without ``pending`` the answer is late."""
    from rig.hil.target.session import RECHECKS

    for poll in (True, False):
        s, h = opened()
        tick(s, 0)
        s.datagram(h.enable(0), HOST, 10)
        take(s)
        _, m1, _ = tick(s, 1 * MS)                                # sample 1 sent
        answer = h.command(2 * MS + 100, 1, [1e-4])
        drains = []

        def drain():
            drains.append(len(drains))
            if len(drains) == 2:                                 # it came while the packet was packed
                s.datagram(answer, HOST, 2 * MS + 700)
            return 2 * MS + 500 + 1000 * (len(drains) - 1)
        s.measure([0.0], [0.0], 0, 2 * MS, 2 * MS, drain, (lambda: len(drains) < 2) if poll else None)
        if not poll:
            s.datagram(answer, HOST, 2 * MS + 700)
        s.shape(2 * MS)
        m, = [m for m, _, _ in take(s) if m.msg_type == MsgType.MEASUREMENT]
        assert m.sample == 2 and P.seq_diff(m.seq, m1.seq) == 1
        if poll:
            assert len(drains) == 2
            assert s.counters["commands_late"] == 0 and s.counters["samples_without_command"] == 0
            assert not m.status & Status.DEMAND_HELD
            assert (m.t_send_ns, m.echo_seq, m.echo_dwell_ns) == (2 * MS + 1500, h.seq, 800)
            assert s.demand == pytest.approx([1e-4])
        else:
            assert len(drains) == 1 and s.counters["commands_late"] == 1
            assert m.status & Status.DEMAND_HELD and m.t_send_ns == 2 * MS + 500

    # a DISABLE read in the second drain: its STATUS first, then the MEASUREMENT of the new state
    s, h = opened()
    tick(s, 0)
    s.datagram(h.enable(0), HOST, 10)
    take(s)
    _, m1, _ = tick(s, 1 * MS)
    n = [0]

    def drain_disable():
        n[0] += 1
        if n[0] == 2:
            s.datagram(h.disable(2 * MS + 200, ramp_ns=0), HOST, 2 * MS + 300)
        return 2 * MS + 400
    s.measure([0.0], [0.0], 0, 2 * MS, 2 * MS, drain_disable, lambda: n[0] < 2)
    s.shape(2 * MS)
    out = [m for m, _, _ in take(s)]
    assert [m.msg_type for m in out] == [MsgType.STATUS, MsgType.MEASUREMENT]
    assert [P.seq_diff(m.seq, m1.seq) for m in out] == [1, 2]
    assert out[1].state == s.state != TargetState.ENABLED

    # a flood: polled RECHECKS times, then sent as it stands
    s, h = opened()
    tick(s, 0)
    calls = []
    s.measure([0.0], [0.0], 0, MS, MS, lambda: calls.append(1) or MS + 100, lambda: True)
    assert len(calls) == RECHECKS + 1
    assert [m.msg_type for m, _, _ in take(s)] == [MsgType.MEASUREMENT]


def test_the_link_tells_a_queued_datagram_without_reading_it():
    """``UdpLink.pending``: False on an empty socket, True once a datagram is queued (and still True:
    nothing is read), False again once drained; a socket that cannot be polled says False."""
    import socket

    from rig.hil.target.link import UdpLink

    link = UdpLink.bind("127.0.0.1", 0)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert not link.pending()
        tx.sendto(b"x", link.address)
        deadline = time.monotonic() + 2.0
        while not link.pending() and time.monotonic() < deadline:
            time.sleep(0.001)
        assert link.pending() and link.pending()
        got = []
        link.drain(lambda data, addr, now: got.append(bytes(data)))
        assert got == [b"x"] and not link.pending()
    finally:
        tx.close()
        link.close()

    class NoFileno:
        def setblocking(self, flag):
            pass
    assert UdpLink(NoFileno()).pending() is False


class _TickLink:
    """A link for :meth:`Emulator._tick`: what was queued is handed over when drained; what is sent is kept."""

    def __init__(self, clock):
        self.clock, self.queued, self.sent = clock, [], []

    def drain(self, handle):
        queued, self.queued = self.queued, []
        for data in queued:
            handle(data, HOST, self.clock())

    def flush(self, now_ns):
        pass

    def pending(self):
        return bool(self.queued)

    def send(self, data, addr):
        self.sent.append(bytes(data))

    reply = send


def test_rig_serve_reads_an_answer_that_comes_while_the_rig_is_read_before_it_sends_the_next_sample():
    """``rig serve``'s sample drains the link after the rig is read (``Session.measure``'s ``last_drain``):
    a host whose answer to sample k arrives while the target reads the rig for k + 1 is on time every
    sample. Drained before the rig is read, as before, every one of those answers was late."""
    from types import SimpleNamespace

    from rig.driver import Command
    from rig.hil.target.serve import Emulator

    now = [0]

    def clock():
        now[0] += 1_000                                      # 1 us a call
        return now[0]
    s, h = opened()
    s.datagram(h.enable(0), HOST, 10)
    take(s)
    e = Emulator(lambda: None, clock=clock, quiet=True)
    link = e.link = _TickLink(clock)
    e.session, e.cmd = s, Command(position_demand=np.zeros(1), enable=False)
    written = []

    class Rig:
        def read(self):                                      # the host answers the last sample meanwhile
            if s.k_sent >= 0:
                link.queued.append(h.command(now[0], s.k_sent, [1e-5 * s.k_sent]))
            return SimpleNamespace(position=np.zeros(1), force=np.zeros(1), status=0, t=now[0] * 1e-9)

        def write(self, cmd):
            written.append(cmd.position_demand[0])

        def events(self):
            return []
    e.rig = Rig()
    pacer = SimpleNamespace(wait=lambda: None, mark_done=lambda: None)
    for _ in range(50):
        e._tick(pacer)
    c = s.counters
    assert s.k_sent == 49 and c["commands_received"] == 49                   # samples 0-49, answers to 0-48
    assert c["commands_late"] == 0 and c["samples_without_command"] == 0
    meas = [P.unpack(d) for d in link.sent if P.peek_header(d).msg_type == MsgType.MEASUREMENT]
    assert [m.sample for m in meas] == list(range(50))
    assert all(not m.status & Status.DEMAND_HELD for m in meas[1:])
    assert all(m.echo_dwell_ns >= 0 for m in meas)
    # each sample's answer, read while the next one was taken, is applied from that one on
    assert written[2:] == pytest.approx([1e-5 * (k - 1) for k in range(2, 50)], abs=1e-15)


def test_measure_queues_the_measurement_and_shape_then_sets_the_demand_as_sample_does():
    """``rig serve`` sends a sample's MEASUREMENT between :meth:`Session.measure` and
    :meth:`Session.shape`: the packet is complete before the demand is shaped, and the pair decides
    what :meth:`Session.sample` decides, packet for packet, projections, late commands and a trip."""
    runs = []
    for split in (False, True):
        s, h = opened()
        tick(s, 0)
        s.datagram(h.enable(0), HOST, 10)
        take(s)
        log = []
        for k in range(1, 40):
            now = k * MS
            if split:
                before = list(s.demand)
                s.measure([1e-5 * k], [0.5], 0, now, now)
                types = [P.peek_header(d).msg_type for d, _, _ in s.outbox]
                assert types.count(MsgType.MEASUREMENT) == 1 and types[-1] == MsgType.MEASUREMENT
                assert k == 1 or s.demand == before     # (ENABLE's bumpless start: the first sample's position)
                enable = s.shape(now)
            else:
                enable = s.sample([1e-5 * k], [0.5], 0, now, now)
            s.end_sample(now)
            log.append((enable, list(s.demand), s.state, [bytes(d) for d, _, _ in s.outbox]))
            s.outbox.clear()
            if k % 5 != 3:                          # every fifth answer missing: projected
                late = 1 if k % 7 == 0 else 0       # now and then one late
                s.datagram(h.command(0, k - late, [1e-4 * k if k < 30 else 0.04]), HOST, now + 10)  # a step at 30
        assert log[-1][2] == TargetState.TRIPPED    # the step to 40 mm tripped the rate limit (ramped)
        runs.append(log)
    assert runs[0] == runs[1]


def test_a_repeated_command_never_sets_the_demand_back_along_the_trajectory():
    """R3: a host that repeats its last command while it has no new measurement (the command answers
    the sample its last one answered) leaves the projection running: before, the repeat cleared the
    history and its old demand was applied as it is, a step back by every sample projected (at
    10 kHz after a 4 ms host stall, 1.1 mm in one sample: a demand-rate trip)."""
    s, h = opened()
    tick(s, 0)
    s.datagram(h.enable(0), HOST, 10)
    take(s)
    for k in range(1, 4):                  # commands answering 1, 2 on time: 0.1 mm per sample
        tick(s, k * MS)
        if k < 3:
            s.datagram(h.command(0, k, [1e-4 * k]), HOST, k * MS + 10)
    for k in range(4, 9):                  # no new measurement at the host: it repeats the answer to 2
        tick(s, k * MS)
        s.datagram(h.command(0, 2, [2e-4]), HOST, k * MS + 10)
        assert s.demand == pytest.approx([1e-4 * (k - 1)], abs=1e-15), k
    enable, m, _ = tick(s, 9 * MS)
    assert enable and m.state == TargetState.ENABLED       # the repeats fed the watchdog
    assert s.counters["commands_received"] == 2 + 5 and s.counters["samples_without_command"] == 6


def test_a_projection_never_steps_more_than_half_the_demand_rate_limit():
    """R4: the projection of a step moves the demand by at most half the rate limit's step per sample
    (10 m/s at 1 kHz: 5 mm). Here the host held 0, fell silent, and its late answer to sample 2 jumped
    3 mm: projected 4 samples ahead along that slope it is 15 mm from the demand applied (a trip on
    a demand the host never sent); cut, the demand moves 5 mm per sample until the host is back."""
    sh = Shaper(dt=1e-3, position_min=-0.05, position_max=0.05, demand_rate_max=10.0, extrapolate_s=0.01)
    cur = [0.0]
    for k in (0, 1):
        sh.offer(k, [0.0], True)
        cur, _ = sh.limit(sh.select(k), cur)
    for k in (2, 3, 4, 5):                                 # silent: the flat slope, held at 0
        cur, _ = sh.limit(sh.select(k), cur)
        assert sh.projected and cur == [0.0]
    sh.offer(2, [3e-3], True)                              # late by 4 samples
    d = sh.select(6)
    assert sh.projected and d == pytest.approx([15e-3])
    cur, _ = sh.limit(d, cur)
    assert cur == pytest.approx([5e-3], abs=1e-15)
    cur, _ = sh.limit(sh.select(7), cur)                   # silent: 18 mm projected, 5 mm further
    assert cur == pytest.approx([10e-3], abs=1e-15)
    sh.offer(7, [4e-3], True)                              # the host is back, on time: as it is
    cur, _ = sh.limit(sh.select(7), cur)
    assert not sh.projected and cur == [4e-3]


def test_session_watchdog_counts_samples_and_repeats_the_trip_until_answered():
    """R29: W = 20 samples at 1 kHz; the last valid command (here the ENABLE) arrived before sample 1,
    so sample 21 trips; a stall of the target itself (sample 5 taken 300 ms late) trips nothing."""
    s, h = opened()
    tick(s, 0)
    s.datagram(h.enable(0), HOST, 1 * MS - 10)
    take(s)
    assert s.wd_samples == 20 and s.watchdog_ns == 20 * MS
    for k in range(1, 21):                                        # samples 1..20: not yet
        enable, m, other = tick(s, (300 + k) * MS if k >= 5 else k * MS)
        assert enable and m.state == TargetState.ENABLED and other == [], k
    enable, m, other = tick(s, 321 * MS)
    (st,) = other
    assert st.trip == Trip.WATCHDOG and "no valid command for 20 samples" in st.reason
    assert st.state == TargetState.RAMPING and st.sample == 21
    assert m.sample == 21 and m.status & Status.WATCHDOG and m.state == TargetState.RAMPING and enable
    k_trip = m.sample
    seen = []
    for k in range(1, 2 * ANNOUNCE_EVERY + 1):
        enable, m, other = tick(s, 321 * MS + k)
        seen += [(m.sample, o.state) for o in other if o.reason.startswith("watchdog")]
    # the ramp (5 samples) ends in TRIPPED (a STATUS), then the trip STATUS is repeated every ANNOUNCE_EVERY
    assert seen[0] == (k_trip + ramp_samples(5 * MS, MS), TargetState.TRIPPED)
    assert seen[1:] == [(k_trip + i * ANNOUNCE_EVERY, TargetState.TRIPPED) for i in (1, 2)]
    assert not enable and m.state == TargetState.TRIPPED and m.status & Status.WATCHDOG   # latched
    s.datagram(h.disable(0), HOST, 350 * MS)                      # any request: stop repeating
    (ack, _, _), = take(s)
    assert ack.ack_type == MsgType.DISABLE and ack.result == Result.OK and ack.state == TargetState.TRIPPED
    for k in range(3 * ANNOUNCE_EVERY):
        assert tick(s, 351 * MS + k)[2] == []
    s.datagram(h.enable(0), HOST, 360 * MS)                       # latched: RESET first
    (ack, _, _), = take(s)
    assert ack.result == Result.BAD_STATE and ack.reason.startswith("tripped: watchdog")
    s.datagram(h.reset(0), HOST, 361 * MS)
    (ack, _, _), = take(s)
    assert ack.result == Result.OK and ack.state == TargetState.DISABLED and ack.trip == Trip.NONE


def test_session_watchdog_is_fed_by_commands_without_the_enable_flag_and_negotiated_in_samples():
    s, h = opened()
    tick(s, 0)
    s.datagram(h.enable(0), HOST, 10)
    take(s)
    for k in range(1, 60):                                       # every 10th sample a command, ENABLE flag clear
        if k % 10 == 0:
            s.datagram(h.command(0, k - 1, [0.0], enable=False), HOST, k * MS - 10)
        enable, m, other = tick(s, k * MS)
        assert m.state == TargetState.ENABLED and other == [], k
    for req, want in ((0, 20), (1, 2), (2_500_000, 3), (15 * MS, 15), (10**12, 20)):
        t = new_session()
        t.datagram(Host().hello(0, watchdog_ns=req), HOST, 0)
        (ack, _, _), = take(t)
        assert (t.wd_samples, ack.watchdog_ns) == (want, want * MS), req


def test_session_reset_is_refused_while_the_cause_is_present():
    s, h = opened()
    tick(s, 0)
    s.datagram(h.enable(0), HOST, 10)
    take(s)
    enable, m, (st,) = tick(s, MS, force=150.0)                   # beyond force_max
    assert st.trip == Trip.FORCE and m.status & Status.FORCE_LIMIT
    s.datagram(h.estop(0), HOST, MS + 10)                         # ESTOP: drive off at once, latched
    out = take(s)
    assert [o.ack_type for o, _, _ in out] == [0, MsgType.ESTOP] and out[-1][0].state == TargetState.TRIPPED
    assert not tick(s, 2 * MS, force=150.0)[0]
    s.datagram(h.reset(0), HOST, 2 * MS + 10)
    (ack, _, _), = take(s)
    assert ack.result == Result.REFUSED and "force" in ack.reason
    tick(s, 3 * MS, force=1.0)
    s.datagram(h.reset(0), HOST, 3 * MS + 10)
    (ack, _, _), = take(s)
    assert ack.result == Result.OK and ack.state == TargetState.DISABLED


def test_session_bye_ramps_down_then_ends_with_a_last_status():
    s, h = opened()
    tick(s, 0)
    s.datagram(h.enable(0), HOST, 10)
    take(s)
    s.datagram(h.command(0, 0, [1e-3]), HOST, 20)
    tick(s, MS)
    assert s.demand == [1e-3]
    s.datagram(h.bye(0), HOST, MS + 10)
    (ack, _, _), = take(s)
    assert ack.ack_type == MsgType.BYE and ack.reason == "bye" and ack.state == TargetState.RAMPING
    assert not s.finished
    states, demands = [], []
    for k in range(2, 12):
        enable, m, other = tick(s, k * MS)
        states.append(m.state)
        demands.append(s.demand[0])
        if s.finished:
            break
    # R26: BYE came before sample 2 (k0 = 2): the default 5-sample ramp from 1 mm, MEASUREMENTs 2..6
    # show RAMPING, the hold position is applied over the period before sample 7, which shows DISABLED
    assert states == [TargetState.RAMPING] * 5 + [TargetState.DISABLED] and k == 7
    assert demands[:5] == pytest.approx([1e-3 * (1 - i / 5) for i in range(1, 6)], abs=1e-15)
    assert m.demand[0] == 0.0 and not m.status & Status.ENABLED
    assert other[0].reason == "disabled" and other[0].state == TargetState.DISABLED and other[0].sample == 7
    assert s.finished and s.check(k * MS) is None
    summary = s.close("bye", 99 * MS)
    (last, _, _), = take(s)
    # R24: the session's last STATUS says IDLE, with the final counters
    assert (last.ack_type, last.ack_seq, last.result, last.state, last.reason) == \
        (MsgType.BYE, ack.ack_seq, Result.OK, TargetState.IDLE, "session over")
    assert last.counter_dict()["commands_received"] == 1
    assert summary["end"] == "bye" and summary["samples"] == k + 1 and summary["session"] == f"0x{SID:08x}"
    assert s.state == TargetState.IDLE


def test_session_timeout_shutdown_and_rig_failures():
    s, h = opened(session_timeout_ns=100 * MS)
    tick(s, 0)
    assert s.check(100 * MS) is None and s.check(100 * MS + 1).startswith("no packet from the host")
    s.datagram(h.enable(0), HOST, 10)
    take(s)
    assert s.check(200 * MS) is None                              # never while the drive is on
    assert s.check(1 * MS, stopping=True) is None                 # ENABLED: trip and ramp first
    (st, _, _), = take(s)
    assert st.trip == Trip.FAULT and st.reason == "target shutting down"
    s.rig_failed(SafetyStop("interlock", int(Status.POSITION_LIMIT)), 2 * MS)
    (st, _, _), = take(s)
    assert st.state == TargetState.TRIPPED and st.status & Status.POSITION_LIMIT and s.rig_stopped
    assert s.check(3 * MS, stopping=True) == "shutdown"
    s.datagram(h.reset(0), HOST, 4 * MS)
    (ack, _, _), = take(s)
    assert ack.result == Result.REFUSED and "not resettable" in ack.reason


def test_a_command_late_beyond_the_horizon_comes_within_the_reach_once_the_target_projected():
    """R4: a host that stalls between a measurement and its answer sends a command for a sample the
    projection has long passed (at 10 kHz, 5 ms of projection at 0.4 m/s is 2 mm); applied as it is, that
    step back tripped the target (demand_rate). Taken within the reach it does not; without a projection
    before it (one command in the history, or no horizon) the command is applied as it is."""
    dt, rate = 1e-4, 10.0                                      # 1 mm per sample, reach 0.5 mm
    sh = Shaper(dt, -0.05, 0.05, rate, extrapolate_s=0.005)     # H = 50
    assert sh.horizon == 50
    cur = [0.0]
    for k in range(10):                                        # 0.04 mm per sample, on time
        sh.offer(k, [4e-5 * k], True)
        cur, _ = sh.limit(sh.select(k), cur)
    for k in range(10, 70):                                    # the host is silent: projected, then held
        d = sh.select(k)
        if d is not None:
            cur, _ = sh.limit(d, cur)
    assert cur == pytest.approx([4e-5 * 59])                   # 50 samples projected: 2.36 mm
    sh.offer(10, [4e-5 * 10], True)                            # the answer to sample 10, 59 samples late
    d = sh.select(70)
    assert sh.stale and not sh.projected
    out, _ = sh.limit(d, cur)                                  # 1.96 mm back as it is: 19.6 m/s, a trip
    assert out == pytest.approx([4e-5 * 59 - 5e-4])            # within the reach: 0.5 mm back
    assert sh.select(71) is None                               # then held (the host rejoins from it)

    for extrapolate_s, before in ((0.005, 1), (0.0, 2)):       # no projection could come before it
        sh = Shaper(dt, -0.05, 0.05, rate, extrapolate_s=extrapolate_s)
        for k in range(before):
            sh.offer(k, [0.0], True)
            sh.select(k)
        sh.offer(before, [9e-4], True)
        d = sh.select(before + 80)                             # late beyond any horizon
        assert not sh.stale and sh.limit(d, [0.0]) == ([9e-4], False)


def test_a_projection_goes_through_a_parabola_when_the_history_holds_one():
    """R4: with 2 S + 1 commands answering consecutive samples, a missing command is projected on the
    parabola through the newest and those S and 2 S samples before it (S = projection_spacing(H), 10
    at 10 kHz), so a demand with curvature (a harmonic one) is followed through a host stall; with a
    gap in that history, along the slope of the last two."""
    dt = 1e-4
    sh = Shaper(dt, -0.05, 0.05, 1e3, extrapolate_s=0.005)      # H = 50, S = 10
    assert (sh.horizon, sh.spacing) == (50, P.projection_spacing(50)) == (50, 10)

    def parab(k):
        return [1e-3 + 2e-5 * k - 3e-7 * k * k, -4e-4 + 1e-7 * k * k]
    for k in range(30):
        sh.offer(k, parab(k), True)
        assert sh.select(k) == parab(k)
    for k in range(30, 80):                                      # the host is silent: 50 samples
        assert sh.select(k) == pytest.approx(parab(k), rel=1e-12, abs=1e-15) and sh.projected
    assert sh.select(80) is None                                 # beyond the horizon: held

    sh = Shaper(dt, -0.05, 0.05, 1e3, extrapolate_s=0.005)
    for k in range(30):
        if k != 25:                                              # one command lost: no parabola
            sh.offer(k, parab(k), True)
        sh.select(k)
    d28, d29 = parab(28), parab(29)
    for k in range(30, 35):
        want = [b + (b - a) * (k - 29) for a, b in zip(d28, d29)]
        assert sh.select(k) == pytest.approx(want, rel=1e-12, abs=1e-15)


def test_shaper_selects_projects_clips_and_checks_the_rate():
    sh = Shaper(1e-3, -0.05, 0.05, 10.0, extrapolate_s=0.002)
    assert sh.horizon == 2 and sh.select(0) is None               # nothing yet: hold
    sh.offer(0, [0.0], True)
    sh.offer(1, [1e-3], True)                                     # two in one period: the last read wins
    assert sh.select(1) == [1e-3] and not sh.pending
    sh.offer(2, [2e-3], True)
    assert sh.select(2) == [2e-3]
    assert sh.select(3) == pytest.approx([3e-3])                  # missing: projected along the slope
    assert sh.select(4) == pytest.approx([4e-3])
    assert sh.select(5) is None                                   # beyond the horizon: hold
    sh.offer(4, [4e-3], True)                                     # late (answers 4, due 5): projected too
    assert sh.select(6) == pytest.approx([6e-3])
    sh.offer(6, [6e-3], True)                                     # late beyond the horizon: as it is,
    assert sh.select(10) == [6e-3] and sh.stale and not sh.projected
    assert sh.limit([6e-3], [20e-3]) == (pytest.approx([15e-3]), False)   # but within the reach (5 mm),
    # not the step of 14 mm back (> 10 mm, a trip) to a sample the projection had passed
    assert sh.select(11) is None and not sh.stale                 # then held
    sh.offer(11, [0.0], False)                                    # no ENABLE flag: history cleared, hold
    assert sh.select(11) is None and sh.select(12) is None
    assert sh.limit([0.06], [0.045]) == ([0.05], True)            # clipped, within the rate
    assert sh.limit([0.01], [0.005]) == ([0.01], False)
    with pytest.raises(DemandFault) as ei:
        sh.limit([0.02], [0.0])                                   # 20 m/s > 10 m/s
    assert ei.value.trip == Trip.DEMAND_RATE and ei.value.flags == Status.VELOCITY_LIMIT
    with pytest.raises(DemandFault) as ei:
        sh.limit([float("nan")], [0.0])
    assert ei.value.trip == Trip.FAULT and "non-finite" in ei.value.reason
    r = Ramp([1.0], [0.0], k0=10, n_min=4)
    assert [r.at(k) for k in range(9, 15)] == [[1.0], [0.75], [0.5], [0.25], [0.0], [0.0]] and r.end == 14
    r = Ramp([0.02], [0.0], k0=10, n_min=1, max_step=0.005)      # rate-limited: 4 steps of 5 mm, not 1
    assert r.n == 4 and [r.at(k)[0] for k in range(10, 14)] == pytest.approx([0.015, 0.01, 0.005, 0.0])
    r = Ramp(None, [0.0], k0=3, n_min=2, max_step=0.01)          # the start is known one sample later
    r.begin([0.035])
    assert r.n == 4 and r.end == 7
    assert ramp_samples(100 * MS, MS) == 100 and ramp_samples(1, MS) == 1


# -- weakness 5: a bounded forward jump of the sequence number (R13) ---------------------------------
def test_seq_window_bounds_the_forward_jump():
    w = P.SeqWindow()
    assert w.check(10) == "new"
    assert w.check(10 + P.MAX_SEQ_JUMP + 1) == "far" and w.hi == 10      # dropped, the window stays
    assert w.check(11) == "new"
    assert w.check((11 + P.MAX_SEQ_JUMP) & P.U32) == "new"               # exactly the bound: accepted
    assert w.check(12) == "old"
    w = P.SeqWindow()
    w.check(P.U32 - 5)
    assert w.check(3) == "new"                                            # 9 ahead across the wrap
    with pytest.raises(ValueError):
        P.SeqWindow(max_jump=0)


def test_session_drops_a_far_jump_and_keeps_answering_the_host():
    """One packet of the session with seq + 2**30 (a corrupted or stale packet that passed the CRC) no
    longer turns every later packet of the host, BYE and ESTOP included, into an old one."""
    s, h = opened()
    tick(s, 0)
    s.datagram(h.enable(0), HOST, 10)
    (ack, _, _), = take(s)
    assert ack.state == TargetState.ENABLED
    s.datagram(P.pack_command(SID, h.seq + 2**30, 0, 0, [0.0]), HOST, 20)
    assert take(s) == [] and s.counters["duplicate_or_old"] == 1 and s.counters["commands_received"] == 0
    s.datagram(h.command(0, 0, [1e-4]), HOST, 30)                  # the host's next packet: processed
    assert s.counters["commands_received"] == 1
    hi = h.seq
    h.seq = hi + P.MAX_SEQ_JUMP                                     # the host's own jump, one beyond the bound
    s.datagram(h.estop(0), HOST, 40)
    assert take(s) == [] and s.counters["duplicate_or_old"] == 2 and s.state == TargetState.ENABLED
    h.seq = hi + P.MAX_SEQ_JUMP - 1                                 # a jump of exactly 2**16: accepted
    s.datagram(h.estop(0), HOST, 50)
    out = take(s)
    assert out[-1][0].ack_type == MsgType.ESTOP and s.state == TargetState.TRIPPED
    s.datagram(h.bye(0), HOST, 60)
    (bye, _, _), = take(s)
    assert bye.ack_type == MsgType.BYE and s.finished


# -- weakness 10: DISABLE's ramp clamped, rate-limited, watched until the drive is off (R26, R27, R30) --
def enabled_at(s, h, demand, rate_step=1e-3):
    """Enable, then walk the demand to ``demand`` [m] in steps of ``rate_step``, answering every sample."""
    tick(s, 0)
    s.datagram(h.enable(0), HOST, 10)
    take(s)
    k, d = 1, 0.0
    while True:
        s.datagram(h.command(0, k - 1, [d]), HOST, k * MS - 10)
        tick(s, k * MS)
        if s.demand == [demand]:
            return k
        d = min(demand, d + rate_step)
        k += 1


def ramp_after_disable(s, h, ramp_ns, k, keep_alive):
    """DISABLE before sample k + 1; then tick until the drive is off. [(sample, state, demand)], other packets."""
    s.datagram(h.disable(0, ramp_ns=ramp_ns), HOST, k * MS + 10)
    (ack, _, _), = take(s)
    assert ack.ack_type == MsgType.DISABLE and ack.state == TargetState.RAMPING and ack.sample == k + 1
    rows, others = [], []
    for j in range(k + 1, k + 5000):
        if keep_alive:                                           # a live host: a command per sample
            s.datagram(h.command(0, j - 1, [0.0], enable=False), HOST, j * MS - 10)
        enable, m, other = tick(s, j * MS)
        rows.append((m.sample, m.state, m.demand[0], s.demand[0], enable))
        others += other
        if m.state != TargetState.RAMPING:
            return rows, others
    raise AssertionError("the drive never went off")


def test_disable_ramp_is_never_faster_than_the_demand_rate_limit():
    s, h = opened()                                # demand_rate_max 10 m/s: 10 mm per sample at 1 kHz
    k = enabled_at(s, h, 0.04)
    rows, others = ramp_after_disable(s, h, 1, k, keep_alive=False)    # ramp_ns = 1: one step asked for
    chosen = [r[3] for r in rows if r[1] == TargetState.RAMPING]
    assert chosen == pytest.approx([0.03, 0.02, 0.01, 0.0], abs=1e-15)     # 4 steps of 10 mm, not one of 40
    steps = np.abs(np.diff([0.04] + chosen))
    assert steps.max() <= 0.01 + 1e-12
    assert rows[-1][1] == TargetState.DISABLED and rows[-1][0] == k + 1 + 4 and not rows[-1][4]
    assert [o.reason for o in others] == ["disabled"] and others[0].sample == k + 5


def test_disable_ramp_time_is_clamped_for_a_live_host_and_cut_for_a_silent_one():
    # ramp_max 50 ms, default ramp 5 ms, watchdog 20 samples
    s, h = opened(ramp_max_ns=50 * MS)
    k = enabled_at(s, h, 0.005)
    rows, others = ramp_after_disable(s, h, 2**64 - 1, k, keep_alive=True)     # "ramp forever"
    assert rows[-1][0] == k + 1 + 50 and rows[-1][1] == TargetState.DISABLED  # clamped to 50 samples
    assert sum(r[1] == TargetState.RAMPING for r in rows) == 50
    s, h = opened(ramp_max_ns=50 * MS)
    k = enabled_at(s, h, 0.005)
    rows, others = ramp_after_disable(s, h, 2**64 - 1, k, keep_alive=False)
    # the host is silent: after W = 20 samples the rest of the ramp is the default one, 5 samples
    assert rows[-1][0] == k + 1 + 20 + 5 and rows[-1][1] == TargetState.DISABLED
    cut = [o for o in others if o.reason.startswith("watchdog")]
    assert len(cut) == 1 and cut[0].trip == Trip.NONE and cut[0].sample == k + 1 + 20
    assert rows[-1][2] == 0.0 and s.trip_code == Trip.NONE


def test_limits_stay_live_until_the_drive_is_off_and_after():
    """R26, R30: the sample after the ramp's last step is checked with the drive on; a rig that moves
    on after the drive went off still trips (from DISABLED straight to TRIPPED)."""
    s, h = opened()
    k = enabled_at(s, h, 0.01)
    s.datagram(h.disable(0, ramp_ns=2 * MS), HOST, k * MS + 10)
    take(s)
    tick(s, (k + 1) * MS, pos=0.005)
    enable, m, other = tick(s, (k + 2) * MS, pos=0.0)            # the ramp's last step
    assert m.state == TargetState.RAMPING
    enable, m, other = tick(s, (k + 3) * MS, pos=0.06)           # checked before the drive goes off
    assert m.state == TargetState.TRIPPED and m.status & Status.POSITION_LIMIT
    assert [o.trip for o in other] == [Trip.POSITION, Trip.POSITION] and other[-1].state == TargetState.TRIPPED
    s, h = opened()
    tick(s, 0)
    enable, m, other = tick(s, MS, force=150.0)                   # DISABLED: the drive is off, still watched
    assert not enable and m.state == TargetState.TRIPPED and m.status & Status.FORCE_LIMIT
    assert other[0].trip == Trip.FORCE and other[0].state == TargetState.TRIPPED


# -- the rest of the document's rules that a session alone shows -----------------------------------
def test_replies_outside_a_session_follow_table_4_8():
    s, h = new_session(), Host()
    s.datagram(h.hello(0, n_iface=3), HOST, 10)                   # REFUSED
    s.datagram(Host(0x4242).hello(0), HOST, 11)                   # opens the session
    s.datagram(Host(0x4343).hello(0), ("10.0.0.9", 7000), 12)    # BUSY, another address
    s.datagram(Host(0x4444).hello(0), HOST, 13)                   # BUSY, the same address, another id
    b = bytearray(Host(0x4545).hello(0))
    b[4] = 7
    s.datagram(reseal(b), HOST, 14)                               # VERSION
    b[-1] ^= 1
    s.datagram(bytes(b), HOST, 15)                                # corrupted: no answer (R9)
    out = take(s)
    replies = [(m, a) for m, a, reply in out if reply]
    assert [m.result for m, _ in replies] == [Result.REFUSED, Result.BUSY, Result.BUSY, Result.VERSION]
    for (m, a), sid in zip(replies, (SID, 0x4343, 0x4444, 0x4545)):
        assert (m.session, m.seq, m.ack_type, m.ack_seq, m.state, m.trip, m.status, m.sample, m.counters) == \
            (sid, 0, MsgType.HELLO, 1, 0, 0, 0, 0, (0,) * 8)
        assert m.reason and "127.0.0.1" not in m.reason and "5000" not in m.reason
    assert replies[1][1] == ("10.0.0.9", 7000)
    assert s.counters["foreign"] == 2 and s.counters["malformed"] == 2


def test_commands_from_the_future_and_of_another_n_are_malformed_only():
    s, h = opened()
    tick(s, 0)
    s.datagram(h.enable(0), HOST, 10)
    take(s)
    tick(s, MS)                                                   # sample 1 sent
    s.datagram(h.command(0, 2, [1e-4]), HOST, MS + 10)            # answers sample 2: not sent yet
    s.datagram(h.command(0, 2**63, [1e-4]), HOST, MS + 20)
    s.datagram(h.command(0, 1, [1e-4, 2e-4]), HOST, MS + 30)      # n = 2, the session has 1
    c = s.counters
    assert (c["malformed"], c["commands_received"], c["duplicate_or_old"]) == (3, 0, 0)
    assert s.echo_t == 0
    enable, m, _ = tick(s, 2 * MS)
    assert m.status & Status.DEMAND_HELD and m.echo_seq == 0
    s.datagram(P.pack_command(SID, h.seq - 1, 0, 1, [1e-4]), HOST, 2 * MS + 10)   # a seq the invalid ones skipped
    assert c["commands_received"] == 1


def test_commands_outside_enabled_are_counted_and_echoed_not_applied():
    s, h = opened()
    tick(s, 0)
    s.datagram(h.command(77, 0, [1e-3]), HOST, 10)                # DISABLED
    enable, m, _ = tick(s, MS)
    assert not enable and m.echo_seq == h.seq and m.echo_t_ns == 77 and m.demand[0] == 0.0
    assert s.counters["commands_received"] == 1 and s.counters["samples_without_command"] == 0


def test_demand_saturated_is_on_the_measurement_that_reports_the_clipped_demand():
    s, h = opened()
    k = enabled_at(s, h, 0.045, rate_step=5e-3)
    s.datagram(h.command(0, k, [0.052]), HOST, k * MS + 10)       # beyond 50 mm: clipped
    enable, m, _ = tick(s, (k + 1) * MS)
    assert s.demand == [0.05] and not m.status & Status.DEMAND_SATURATED
    s.datagram(h.command(0, k + 1, [0.04]), HOST, (k + 1) * MS + 10)
    enable, m, _ = tick(s, (k + 2) * MS)
    assert m.demand[0] == 0.05 and m.status & Status.DEMAND_SATURATED
    enable, m, _ = tick(s, (k + 3) * MS)
    assert m.demand[0] == 0.04 and not m.status & Status.DEMAND_SATURATED


def test_a_stepped_session_awaits_the_answer_to_each_sample_once_the_host_commands():
    """Stepped timing (R35): announced in HELLO_ACK; the next sample waits for a new command answering
    the last one, but only while ENABLED and once a command was taken since ENABLE; a host that leaves
    a sample unanswered for the watchdog time trips WATCHDOG and the drive ramps down."""
    s, h = opened(timing=P.TIMING_STEPPED)
    s.datagram(h.hello(0, dt_ns=MS, n_iface=1), HOST, 1)           # the HELLO_ACK says so
    (ack, _, _), = take(s)
    assert ack.msg_type == MsgType.HELLO_ACK and ack.timing == P.TIMING_STEPPED
    for k in range(2):
        tick(s, k * MS)
        assert not s.awaits_answer                                  # drive off: samples go on at dt
    s.datagram(h.enable(0), HOST, 2 * MS - 10)
    take(s)
    tick(s, 2 * MS)                                                 # the ENABLE's sample
    tick(s, 3 * MS)
    assert not s.awaits_answer                                      # no command since ENABLE yet
    s.datagram(h.command(0, 3, [1e-4]), HOST, 3 * MS + 10)
    assert not s.awaits_answer                                      # (its answer is pending)
    tick(s, 4 * MS)
    assert s.awaits_answer and s.demand == [1e-4]                   # sample 4 sent, not answered
    s.datagram(h.command(0, 4, [2e-4]), HOST, 4 * MS + 10)
    assert not s.awaits_answer
    _, m, _ = tick(s, 5 * MS)
    assert s.demand == [2e-4] and not m.status & Status.DEMAND_HELD and s.counters["commands_late"] == 0
    s.stepped_watchdog(20 * MS, 25 * MS)
    assert s.trip_code == Trip.WATCHDOG and s.state == TargetState.RAMPING and not s.awaits_answer
    (st, _, _), = take(s)
    assert st.msg_type == MsgType.STATUS and "no answer to sample 5" in st.reason and "stepped" in st.reason
    r, hr = opened()                                                # real time: never awaits
    r.datagram(hr.enable(0), HOST, 0)
    take(r)
    for k in range(3):
        tick(r, k * MS)
        r.datagram(hr.command(0, k, [0.0]), HOST, k * MS + 10)
    tick(r, 3 * MS)
    assert not r.awaits_answer
