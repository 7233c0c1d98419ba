"""The HIL wire codec: round trips, the documented layout, and every rejection class."""
from __future__ import annotations

import pathlib
import re
import struct
import zlib

import numpy as np
import pytest

from rig.driver import Status
from rig.hil import protocol as P
from rig.hil.protocol import MsgType, ProtocolError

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
