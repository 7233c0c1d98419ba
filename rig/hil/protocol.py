"""The HIL wire protocol (version 1): packet layouts and codec.

The normative description, written for whoever implements the target side,
is ``docs/hil-protocol.md``; this module is its reference implementation and
the two must agree (tests/test_hil_protocol.py checks the offsets and the
document's tables; ``rig conformance`` checks a live target against its rules).

Every packet is one UDP datagram: a 24-byte header, a type-specific payload
and a CRC-32 trailer, all little-endian::

    header  <4sBBHIIQ   magic b"RHIL", version, type, length, session, seq, t_send_ns
    payload             per type (below)
    trailer <I          zlib.crc32 of every byte before it

:func:`unpack` checks size, magic, length, CRC, version, type, session and
the DOF count, in that order (docs/hil-protocol.md section 3.2: the header
and the CRC are the same in every version, so a datagram of another version
is recognised only when it is intact), and raises :class:`ProtocolError`
(``.reason`` is one of :data:`REASONS`) on the first failure.
"""
from __future__ import annotations

import enum
import struct
import zlib
from dataclasses import dataclass, field

import numpy as np

from rig.driver import Status

__all__ = [
    "MAGIC", "VERSION", "MAX_IFACE", "HEADER", "HEADER_SIZE", "CRC_SIZE", "MIN_SIZE", "REASONS",
    "MsgType", "TargetState", "Result", "Trip", "TRIP_FLAGS", "TRIP_STATUS", "N_COUNTERS", "COUNTER_NAMES",
    "ProtocolError", "Header", "HelloMsg", "HelloAckMsg", "EnableMsg", "DisableMsg", "EstopMsg",
    "ResetMsg", "ByeMsg", "CommandMsg", "MeasurementMsg", "StatusMsg",
    "pack_hello", "pack_hello_ack", "pack_enable", "pack_disable", "pack_estop", "pack_reset",
    "pack_bye", "pack_command", "pack_measurement", "pack_status", "unpack", "peek_header",
    "pack_reply", "seq_newer", "seq_diff", "packet_size", "SeqWindow", "MAX_SIZE", "MAX_SEQ_JUMP",
    "TIMING_REALTIME", "TIMING_STEPPED", "TIMINGS", "TIMING_NAMES", "projection_spacing",
]

MAGIC = b"RHIL"
VERSION = 1
MAX_IFACE = 16                       # n_iface limit: the largest packet (HELLO_ACK, n = 16) is 740 bytes
HEADER = struct.Struct("<4sBBHIIQ")  # magic, version, type, length, session, seq, t_send_ns
HEADER_SIZE = HEADER.size            # 24
CRC = struct.Struct("<I")
CRC_SIZE = CRC.size                  # 4
MIN_SIZE = HEADER_SIZE + CRC_SIZE    # 28
U32 = 0xFFFFFFFF
U64 = 0xFFFFFFFFFFFFFFFF
#: a packet newer than the highest sequence number seen by more than this is dropped (section 5.1)
MAX_SEQ_JUMP = 1 << 16

#: the values of :attr:`ProtocolError.reason`
REASONS = ("magic", "version", "length", "crc", "type", "session", "count")


class MsgType(enum.IntEnum):
    """Message types. Host -> target below 0x80, target -> host from 0x80."""

    HELLO = 0x01        # open a session (host proposes the session id)
    ENABLE = 0x02       # power the drive, demand := measured position
    DISABLE = 0x03      # ramp the demand to the hold position, then power off
    ESTOP = 0x04        # emergency stop: drive off at once, latched
    RESET = 0x05        # clear a latched trip (explicit re-enable path)
    COMMAND = 0x06      # position demand answering one measurement
    BYE = 0x07          # end the session (safe state first)
    HELLO_ACK = 0x81    # session accepted: the target's period, limits, watchdog
    MEASUREMENT = 0x82  # one sample of the target, every period
    STATUS = 0x83       # acknowledgement of a request, or an unsolicited state change


HOST_TYPES = frozenset({MsgType.HELLO, MsgType.ENABLE, MsgType.DISABLE, MsgType.ESTOP,
                        MsgType.RESET, MsgType.COMMAND, MsgType.BYE})
TARGET_TYPES = frozenset({MsgType.HELLO_ACK, MsgType.MEASUREMENT, MsgType.STATUS})


class TargetState(enum.IntEnum):
    IDLE = 0        # no session
    DISABLED = 1    # session open, drive off, measurements streamed, commands ignored
    ENABLED = 2     # drive on, commands honoured, watchdog armed
    RAMPING = 3     # drive on, demand ramping to the hold position (then DISABLED or TRIPPED)
    TRIPPED = 4     # a latched trip: drive off until RESET


class Result(enum.IntEnum):
    OK = 0
    REFUSED = 1     # the request is understood but not granted (reason text says why)
    BUSY = 2        # HELLO while another session is open
    BAD_STATE = 3   # not allowed in the current state (e.g. ENABLE while TRIPPED)
    VERSION = 4     # HELLO with an unsupported protocol version


class Trip(enum.IntEnum):
    """Why the target went to its safe state on its own."""

    NONE = 0
    POSITION = 1      # measured position outside [position_min, position_max]
    VELOCITY = 2      # measured velocity beyond velocity_max
    FORCE = 3         # |force| beyond force_max
    DEMAND_RATE = 4   # |demand step| / dt beyond demand_rate_max
    WATCHDOG = 5      # no valid command within the watchdog time
    ESTOP = 6         # ESTOP request (or a hardware e-stop)
    RIG = 7           # the rig's own interlock (flags from the rig)
    OVERRUN = 8       # the target could not keep its period
    FAULT = 9         # anything else (non-finite demand, rig error, ...)


#: Status flags a trip sets (latched until RESET). RIG carries the rig's own flags.
TRIP_STATUS = {
    Trip.NONE: 0,
    Trip.POSITION: int(Status.POSITION_LIMIT),
    Trip.VELOCITY: int(Status.VELOCITY_LIMIT),
    Trip.FORCE: int(Status.FORCE_LIMIT),
    Trip.DEMAND_RATE: int(Status.VELOCITY_LIMIT),
    Trip.WATCHDOG: int(Status.WATCHDOG),
    Trip.ESTOP: int(Status.ESTOP),
    Trip.RIG: int(Status.FAULT),
    Trip.OVERRUN: int(Status.FAULT),
    Trip.FAULT: int(Status.FAULT),
}

#: any of these flags in a measurement means the target is (going) to its safe state
TRIP_FLAGS = int(Status.POSITION_LIMIT | Status.FORCE_LIMIT | Status.VELOCITY_LIMIT
                 | Status.ENERGY_LIMIT | Status.WATCHDOG | Status.ESTOP | Status.FAULT)

#: the target's counters carried by STATUS, in wire order
COUNTER_NAMES = ("commands_received", "commands_late", "samples_without_command", "malformed",
                 "foreign", "duplicate_or_old", "overruns", "skipped_deadlines")
N_COUNTERS = len(COUNTER_NAMES)


class ProtocolError(ValueError):
    """A datagram that is not a valid packet of this session.

    ``reason`` is one of :data:`REASONS`; the message says what was found.
    """

    def __init__(self, reason: str, message: str, *, version: int | None = None,
                 msg_type: int | None = None, session: int | None = None, seq: int | None = None):
        super().__init__(f"{reason}: {message}")
        self.reason = reason
        self.version = version
        self.msg_type = msg_type
        self.session = session
        self.seq = seq


# -- payload layouts (offsets are from the start of the packet) --------------
HELLO_P = struct.Struct("<QQHHI")          # dt_ns, watchdog_ns, n_iface, flags, reserved
HELLO_ACK_P = struct.Struct("<QQQQHBBI32s")  # dt_ns, watchdog_ns, ramp_ns, session_timeout_ns, n, state, timing,
#                                              reserved, name
DISABLE_P = struct.Struct("<Q")            # ramp_ns
COMMAND_P = struct.Struct("<QHHI")         # sample, flags, n, reserved ; then demand[n] f64
MEAS_P = struct.Struct("<QQQQIIHBBI")      # sample, t_sample_ns, echo_t_ns, echo_dwell_ns, echo_seq,
#                                            status, n, state, reserved, commands_late ; then pos, force, demand
STATUS_P = struct.Struct(f"<BBBBIIIQ{N_COUNTERS}I64s")  # ack_type, result, state, trip, ack_seq, status,
#                                            reserved, sample, counters[8], reason

COMMAND_FLAG_ENABLE = 0x0001

#: HELLO_ACK ``timing`` (docs/hil-protocol.md R35): the target samples at ``dt`` on its own clock (the
#: clock master), or, STEPPED, takes each sample while ENABLED once the host has answered the last one
TIMING_REALTIME, TIMING_STEPPED = 0, 1
#: the names of the timings (``[target] timing``), and the timing of each value
TIMINGS = {"realtime": TIMING_REALTIME, "stepped": TIMING_STEPPED}
TIMING_NAMES = {v: k for k, v in TIMINGS.items()}
NAME_SIZE = 32
REASON_SIZE = 64


def packet_size(msg_type: int, n: int = 1) -> int:
    """Total length in bytes of a packet of ``msg_type`` with ``n`` interface DOF."""
    t = MsgType(msg_type)
    if t in (MsgType.ENABLE, MsgType.ESTOP, MsgType.RESET, MsgType.BYE):
        payload = 0
    elif t is MsgType.HELLO:
        payload = HELLO_P.size
    elif t is MsgType.DISABLE:
        payload = DISABLE_P.size
    elif t is MsgType.HELLO_ACK:
        payload = HELLO_ACK_P.size + 5 * 8 * n
    elif t is MsgType.COMMAND:
        payload = COMMAND_P.size + 8 * n
    elif t is MsgType.MEASUREMENT:
        payload = MEAS_P.size + 3 * 8 * n
    else:  # STATUS
        payload = STATUS_P.size
    return HEADER_SIZE + payload + CRC_SIZE


#: the largest packet of the protocol: HELLO_ACK with n = 16 [bytes]
MAX_SIZE = packet_size(MsgType.HELLO_ACK, MAX_IFACE)


# -- message dataclasses -----------------------------------------------------
@dataclass(slots=True)
class Header:
    msg_type: int
    session: int
    seq: int
    t_send_ns: int


@dataclass(slots=True)
class HelloMsg:
    session: int
    seq: int
    t_send_ns: int
    dt_ns: int = 0            # the period the host expects (0: any)
    watchdog_ns: int = 0      # requested watchdog (0: the target's default)
    n_iface: int = 0          # the DOF count the host expects (0: any)
    flags: int = 0
    msg_type = MsgType.HELLO


@dataclass(slots=True)
class HelloAckMsg:
    session: int
    seq: int
    t_send_ns: int
    dt_ns: int
    watchdog_ns: int
    ramp_ns: int
    session_timeout_ns: int
    n_iface: int
    state: int
    name: str
    position_min: np.ndarray
    position_max: np.ndarray
    velocity_max: np.ndarray
    force_max: np.ndarray
    demand_rate_max: np.ndarray
    timing: int = TIMING_REALTIME     # TIMING_REALTIME or TIMING_STEPPED (R35)
    msg_type = MsgType.HELLO_ACK


@dataclass(slots=True)
class EnableMsg:
    session: int
    seq: int
    t_send_ns: int
    msg_type = MsgType.ENABLE


@dataclass(slots=True)
class DisableMsg:
    session: int
    seq: int
    t_send_ns: int
    ramp_ns: int = 0          # 0: the target's default ramp time
    msg_type = MsgType.DISABLE


@dataclass(slots=True)
class EstopMsg:
    session: int
    seq: int
    t_send_ns: int
    msg_type = MsgType.ESTOP


@dataclass(slots=True)
class ResetMsg:
    session: int
    seq: int
    t_send_ns: int
    msg_type = MsgType.RESET


@dataclass(slots=True)
class ByeMsg:
    session: int
    seq: int
    t_send_ns: int
    msg_type = MsgType.BYE


@dataclass(slots=True)
class CommandMsg:
    session: int
    seq: int
    t_send_ns: int
    sample: int               # the measurement sample this command answers; applied at sample + 1
    enable: bool
    demand: np.ndarray        # position demand [m], n_iface entries
    msg_type = MsgType.COMMAND


@dataclass(slots=True)
class MeasurementMsg:
    session: int
    seq: int
    t_send_ns: int
    sample: int               # target sample index k (0 at the session's first sample)
    t_sample_ns: int          # rig time of the sample [ns]
    echo_t_ns: int            # t_send_ns of the newest command received (0: none yet)
    echo_dwell_ns: int        # time that command waited at the target before this packet left
    echo_seq: int             # seq of that command
    status: int               # rig.driver.Status flags
    state: int                # TargetState
    commands_late: int        # target counter
    position: np.ndarray      # y_exp [m]  (read-only views into the datagram)
    force: np.ndarray         # lambda [N]
    demand: np.ndarray        # the demand the target applied over the previous period [m]
    msg_type = MsgType.MEASUREMENT


@dataclass(slots=True)
class StatusMsg:
    session: int
    seq: int
    t_send_ns: int
    ack_type: int             # MsgType acknowledged, 0: unsolicited
    result: int               # Result
    state: int                # TargetState after the request
    trip: int                 # Trip latched (NONE if none)
    ack_seq: int              # seq of the acknowledged request
    status: int               # Status flags now
    sample: int               # first sample that reflects ``state``
    counters: tuple = field(default_factory=lambda: (0,) * N_COUNTERS)
    reason: str = ""
    msg_type = MsgType.STATUS

    def counter_dict(self) -> dict:
        return dict(zip(COUNTER_NAMES, self.counters))


# -- the demand's projection (R4) ------------------------------------------------
def projection_spacing(horizon: int) -> int:
    """The spacing S [samples] of R4's quadratic projection for the horizon ``horizon`` [samples].

    ``max(1, horizon // 5)``: the three commands the projection goes through answer samples ``S``
    apart, so a projection ``H`` samples ahead of the newest reaches at most 2.5 times the span they
    cover (1 ms apart at 10 kHz with the 5 ms horizon of ``rig serve``; consecutive at 1 kHz).
    """
    return max(1, int(horizon) // 5)


# -- sequence arithmetic -----------------------------------------------------
def seq_diff(a: int, b: int) -> int:
    """``a - b`` in serial-number arithmetic: in [-2**31, 2**31)."""
    d = (a - b) & U32
    return d - (1 << 32) if d >= (1 << 31) else d


def seq_newer(a: int, b: int) -> bool:
    """True if sequence number ``a`` is newer than ``b`` (mod 2**32, RFC 1982)."""
    return 0 < ((a - b) & U32) < (1 << 31)


class SeqWindow:
    """A receiver's view of the sender's sequence numbers: the highest seen and a 64-wide window.

    :meth:`check` says whether a packet is ``"new"`` (newer than any seen, by at
    most ``max_jump``; it becomes the highest), ``"far"`` (newer by more than
    ``max_jump``: dropped, the window does not move), ``"dup"`` (seen before,
    within the window) or ``"old"`` (older than the highest; remembered if within
    the window). Only ``"new"`` packets are processed (docs/hil-protocol.md 5.1).

    Parameters
    ----------
    max_jump : largest accepted forward step of the sequence number (default
        :data:`MAX_SEQ_JUMP`); the first packet seen is always ``"new"``.
    """

    __slots__ = ("hi", "mask", "max_jump")
    WIDTH = 64

    def __init__(self, max_jump: int = MAX_SEQ_JUMP):
        if not 1 <= max_jump < (1 << 31):
            raise ValueError(f"max_jump must be in 1..2**31-1, got {max_jump}")
        self.hi: int | None = None   # highest seq received
        self.mask = 0                # bit i: seq hi - i seen
        self.max_jump = max_jump

    def check(self, seq: int, max_jump: int | None = None) -> str:
        """``'new'``, ``'far'``, ``'dup'`` or ``'old'`` for sequence number ``seq`` (RFC 1982 arithmetic).

        ``max_jump`` replaces :attr:`max_jump` for this packet (the host widens it by the periods
        that passed since its last packet).
        """
        w = self.WIDTH
        if self.hi is None:
            self.hi, self.mask = seq, 1
            return "new"
        d = (seq - self.hi) & U32
        if d == 0:
            return "dup"
        if d < (1 << 31):
            if d > (self.max_jump if max_jump is None else max_jump):
                return "far"
            self.mask = ((self.mask << d) | 1) & ((1 << w) - 1) if d < w else 1
            self.hi = seq
            return "new"
        back = (self.hi - seq) & U32
        if back < w:
            if self.mask >> back & 1:
                return "dup"
            self.mask |= 1 << back
        return "old"


# -- packing -----------------------------------------------------------------
def _finish(body: bytes) -> bytes:
    return body + CRC.pack(zlib.crc32(body))


def _check_session(session: int) -> None:
    if not 0 < session <= U32:
        raise ValueError(f"session id must be in 1..2**32-1, got {session}")


_HDR_PACK = HEADER.pack


def _header(msg_type: int, length: int, session: int, seq: int, t_send_ns: int) -> bytes:
    return _HDR_PACK(MAGIC, VERSION, msg_type, length, session, seq & U32, t_send_ns & U64)


def pack_hello(session: int, seq: int, t_send_ns: int, *, dt_ns: int = 0, watchdog_ns: int = 0,
               n_iface: int = 0, flags: int = 0) -> bytes:
    _check_session(session)
    n = packet_size(MsgType.HELLO)
    return _finish(_header(MsgType.HELLO, n, session, seq, t_send_ns)
                   + HELLO_P.pack(dt_ns, watchdog_ns, n_iface, flags, 0))


def _f64(a, n: int, what: str) -> np.ndarray:
    a = np.ascontiguousarray(a, dtype="<f8").reshape(-1)
    if a.size != n:
        raise ValueError(f"{what}: expected {n} values, got {a.size}")
    return a


def pack_hello_ack(session: int, seq: int, t_send_ns: int, *, dt_ns: int, watchdog_ns: int, ramp_ns: int,
                   session_timeout_ns: int, n_iface: int, state: int, name: str,
                   position_min, position_max, velocity_max, force_max, demand_rate_max,
                   timing: int = TIMING_REALTIME) -> bytes:
    _check_session(session)
    if not 1 <= n_iface <= MAX_IFACE:
        raise ValueError(f"n_iface must be in 1..{MAX_IFACE}, got {n_iface}")
    size = packet_size(MsgType.HELLO_ACK, n_iface)
    raw_name = name.encode("utf-8")[:NAME_SIZE]
    arrays = b"".join(_f64(a, n_iface, w).tobytes() for a, w in (
        (position_min, "position_min"), (position_max, "position_max"), (velocity_max, "velocity_max"),
        (force_max, "force_max"), (demand_rate_max, "demand_rate_max")))
    return _finish(_header(MsgType.HELLO_ACK, size, session, seq, t_send_ns)
                   + HELLO_ACK_P.pack(dt_ns, watchdog_ns, ramp_ns, session_timeout_ns, n_iface, state, timing, 0,
                                      raw_name) + arrays)


def _empty(msg_type: int, session: int, seq: int, t_send_ns: int) -> bytes:
    _check_session(session)
    return _finish(_header(msg_type, MIN_SIZE, session, seq, t_send_ns))


def pack_enable(session: int, seq: int, t_send_ns: int) -> bytes:
    return _empty(MsgType.ENABLE, session, seq, t_send_ns)


def pack_estop(session: int, seq: int, t_send_ns: int) -> bytes:
    return _empty(MsgType.ESTOP, session, seq, t_send_ns)


def pack_reset(session: int, seq: int, t_send_ns: int) -> bytes:
    return _empty(MsgType.RESET, session, seq, t_send_ns)


def pack_bye(session: int, seq: int, t_send_ns: int) -> bytes:
    return _empty(MsgType.BYE, session, seq, t_send_ns)


def pack_disable(session: int, seq: int, t_send_ns: int, ramp_ns: int = 0) -> bytes:
    _check_session(session)
    size = packet_size(MsgType.DISABLE)
    return _finish(_header(MsgType.DISABLE, size, session, seq, t_send_ns) + DISABLE_P.pack(ramp_ns))


_CMD_STRUCTS: dict[int, struct.Struct] = {}
_MEAS_STRUCTS: dict[int, struct.Struct] = {}


def _cmd_struct(n: int) -> struct.Struct:
    s = _CMD_STRUCTS.get(n)
    if s is None:
        if not 1 <= n <= MAX_IFACE:
            raise ValueError(f"n_iface must be in 1..{MAX_IFACE}, got {n}")
        s = _CMD_STRUCTS[n] = struct.Struct(f"<4sBBHIIQQHHI{n}d")
    return s


def _meas_struct(n: int) -> struct.Struct:
    s = _MEAS_STRUCTS.get(n)
    if s is None:
        if not 1 <= n <= MAX_IFACE:
            raise ValueError(f"n_iface must be in 1..{MAX_IFACE}, got {n}")
        s = _MEAS_STRUCTS[n] = struct.Struct(f"<4sBBHIIQQQQQIIHBBI{3 * n}d")
    return s


def pack_command(session: int, seq: int, t_send_ns: int, sample: int, demand, enable: bool = True) -> bytes:
    """A COMMAND packet. ``demand`` is a sequence of n_iface floats [m]."""
    n = len(demand)
    s = _cmd_struct(n)
    body = s.pack(MAGIC, VERSION, MsgType.COMMAND, s.size + CRC_SIZE, session, seq & U32, t_send_ns & U64,
                  sample & U64, COMMAND_FLAG_ENABLE if enable else 0, n, 0, *demand)
    return body + CRC.pack(zlib.crc32(body))


def pack_measurement(session: int, seq: int, t_send_ns: int, *, sample: int, t_sample_ns: int,
                     echo_t_ns: int, echo_dwell_ns: int, echo_seq: int, status: int, state: int,
                     commands_late: int, position, force, demand) -> bytes:
    """A MEASUREMENT packet. ``position``, ``force``, ``demand``: n_iface floats each."""
    n = len(position)
    if len(force) != n or len(demand) != n:
        raise ValueError(f"position, force and demand need the same length, got "
                         f"{len(position)}, {len(force)}, {len(demand)}")
    s = _meas_struct(n)
    body = s.pack(MAGIC, VERSION, MsgType.MEASUREMENT, s.size + CRC_SIZE, session, seq & U32, t_send_ns & U64,
                  sample & U64, t_sample_ns & U64, echo_t_ns & U64, max(0, echo_dwell_ns) & U64,
                  echo_seq & U32, status & U32, n, state, 0, commands_late & U32, *position, *force, *demand)
    return body + CRC.pack(zlib.crc32(body))


def pack_status(session: int, seq: int, t_send_ns: int, *, ack_type: int, result: int, state: int,
                trip: int, ack_seq: int, status: int, sample: int, counters=(0,) * N_COUNTERS,
                reason: str = "") -> bytes:
    _check_session(session)
    counters = tuple(int(c) & U32 for c in counters)
    if len(counters) != N_COUNTERS:
        raise ValueError(f"counters: expected {N_COUNTERS} values, got {len(counters)}")
    raw = reason.encode("utf-8")[:REASON_SIZE]
    size = packet_size(MsgType.STATUS)
    return _finish(_header(MsgType.STATUS, size, session, seq, t_send_ns)
                   + STATUS_P.pack(ack_type, result, state, trip, ack_seq & U32, status & U32, 0,
                                   sample & U64, *counters, raw))


def pack_reply(session: int, ack_seq: int, t_send_ns: int, *, result: int, reason: str) -> bytes:
    """A reply outside a session: the STATUS answering a HELLO that opens no session (REFUSED, BUSY, VERSION).

    Its header and fields are those of the table in docs/hil-protocol.md section 4.8: ``session``
    the HELLO's, ``seq`` 0 (it is no packet of any session), ``ack_type`` HELLO, ``ack_seq`` the
    HELLO's ``seq``, ``state`` IDLE (the requester has no session), ``trip``, ``status``,
    ``sample`` and every counter 0.
    """
    return pack_status(session, 0, t_send_ns, ack_type=MsgType.HELLO, result=result, state=TargetState.IDLE,
                       trip=Trip.NONE, ack_seq=ack_seq, status=0, sample=0, reason=reason)


# -- unpacking ---------------------------------------------------------------
_KNOWN_TYPES = {int(t) for t in MsgType}
_FIXED_SIZES = {int(t): packet_size(t) for t in (MsgType.HELLO, MsgType.ENABLE, MsgType.DISABLE,
                                                 MsgType.ESTOP, MsgType.RESET, MsgType.BYE, MsgType.STATUS)}


def peek_header(data) -> Header:
    """The header fields of a datagram after the size, magic, length, CRC, version, type and session checks.

    The header and the CRC trailer are the same in every protocol version, so the length and the
    CRC are checked before the version: a ``version`` error is raised only for an intact datagram
    (with its ``msg_type``, ``session`` and ``seq``), never for a corrupted one.
    """
    n = len(data)
    if n < MIN_SIZE:
        raise ProtocolError("length", f"datagram of {n} bytes is shorter than the {MIN_SIZE}-byte minimum")
    magic, version, msg_type, length, session, seq, t_send = HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise ProtocolError("magic", f"bad magic {bytes(magic)!r}, expected {MAGIC!r}")
    if length != n:
        raise ProtocolError("length", f"length field says {length} bytes, the datagram has {n}")
    (crc,) = CRC.unpack_from(data, n - CRC_SIZE)
    got = zlib.crc32(memoryview(data)[: n - CRC_SIZE])
    if crc != got:
        raise ProtocolError("crc", f"CRC-32 0x{crc:08x} in the packet, 0x{got:08x} computed")
    if version != VERSION:
        raise ProtocolError("version", f"protocol version {version}, this side speaks {VERSION}",
                            version=version, msg_type=msg_type, session=session, seq=seq)
    if msg_type not in _KNOWN_TYPES:
        raise ProtocolError("type", f"unknown message type 0x{msg_type:02x}", msg_type=msg_type)
    if session == 0:
        raise ProtocolError("session", "session id 0 is reserved", msg_type=msg_type, session=0)
    return Header(msg_type, session, seq, t_send)


def _count(n: int, what: str, t: int) -> None:
    if not 1 <= n <= MAX_IFACE:
        raise ProtocolError("count", f"{what}: n_iface = {n} outside 1..{MAX_IFACE}", msg_type=t)


def _str(raw: bytes) -> str:
    return raw.split(b"\0", 1)[0].decode("utf-8", "replace")


def unpack(data, session: int | None = None):
    """Decode one datagram into its message dataclass.

    With ``session`` given, a packet of another session raises
    ``ProtocolError('session', ...)`` (after the integrity checks, so a
    corrupted packet is reported as such, not as foreign).
    """
    h = peek_header(data)
    t = h.msg_type
    if session is not None and h.session != session:
        raise ProtocolError("session", f"session 0x{h.session:08x}, expected 0x{session:08x}",
                            msg_type=t, session=h.session)
    n_bytes = len(data)
    fixed = _FIXED_SIZES.get(t)
    if fixed is not None and n_bytes != fixed:
        raise ProtocolError("length", f"{MsgType(t).name} must be {fixed} bytes, got {n_bytes}", msg_type=t)
    off = HEADER_SIZE
    if t == MsgType.MEASUREMENT:
        if n_bytes < off + MEAS_P.size + CRC_SIZE:
            raise ProtocolError("length", f"MEASUREMENT of {n_bytes} bytes is too short", msg_type=t)
        (sample, t_sample, echo_t, dwell, echo_seq, status, n, state, _r, late) = MEAS_P.unpack_from(data, off)
        _count(n, "MEASUREMENT", t)
        want = packet_size(t, n)
        if n_bytes != want:
            raise ProtocolError("length", f"MEASUREMENT with n_iface = {n} must be {want} bytes, got {n_bytes}",
                                msg_type=t)
        arr = np.frombuffer(data, "<f8", count=3 * n, offset=off + MEAS_P.size)
        return MeasurementMsg(h.session, h.seq, h.t_send_ns, sample, t_sample, echo_t, dwell, echo_seq,
                              status, state, late, arr[:n], arr[n:2 * n], arr[2 * n:])
    if t == MsgType.COMMAND:
        if n_bytes < off + COMMAND_P.size + CRC_SIZE:
            raise ProtocolError("length", f"COMMAND of {n_bytes} bytes is too short", msg_type=t)
        sample, flags, n, _r = COMMAND_P.unpack_from(data, off)
        _count(n, "COMMAND", t)
        want = packet_size(t, n)
        if n_bytes != want:
            raise ProtocolError("length", f"COMMAND with n_iface = {n} must be {want} bytes, got {n_bytes}",
                                msg_type=t)
        demand = np.frombuffer(data, "<f8", count=n, offset=off + COMMAND_P.size).copy()
        return CommandMsg(h.session, h.seq, h.t_send_ns, sample, bool(flags & COMMAND_FLAG_ENABLE), demand)
    if t == MsgType.HELLO:
        dt_ns, wd_ns, n, flags, _r = HELLO_P.unpack_from(data, off)
        if n > MAX_IFACE:
            raise ProtocolError("count", f"HELLO: n_iface = {n} above {MAX_IFACE}", msg_type=t)
        return HelloMsg(h.session, h.seq, h.t_send_ns, dt_ns, wd_ns, n, flags)
    if t == MsgType.HELLO_ACK:
        if n_bytes < off + HELLO_ACK_P.size + CRC_SIZE:
            raise ProtocolError("length", f"HELLO_ACK of {n_bytes} bytes is too short", msg_type=t)
        dt_ns, wd_ns, ramp_ns, st_ns, n, state, timing, _r, name = HELLO_ACK_P.unpack_from(data, off)
        _count(n, "HELLO_ACK", t)
        want = packet_size(t, n)
        if n_bytes != want:
            raise ProtocolError("length", f"HELLO_ACK with n_iface = {n} must be {want} bytes, got {n_bytes}",
                                msg_type=t)
        arr = np.frombuffer(data, "<f8", count=5 * n, offset=off + HELLO_ACK_P.size).copy()
        return HelloAckMsg(h.session, h.seq, h.t_send_ns, dt_ns, wd_ns, ramp_ns, st_ns, n, state, _str(name),
                           arr[:n], arr[n:2 * n], arr[2 * n:3 * n], arr[3 * n:4 * n], arr[4 * n:], timing)
    if t == MsgType.STATUS:
        vals = STATUS_P.unpack_from(data, off)
        ack_type, result, state, trip, ack_seq, status, _r, sample = vals[:8]
        counters = tuple(vals[8:8 + N_COUNTERS])
        return StatusMsg(h.session, h.seq, h.t_send_ns, ack_type, result, state, trip, ack_seq, status,
                         sample, counters, _str(vals[8 + N_COUNTERS]))
    if t == MsgType.DISABLE:
        (ramp_ns,) = DISABLE_P.unpack_from(data, off)
        return DisableMsg(h.session, h.seq, h.t_send_ns, ramp_ns)
    cls = {MsgType.ENABLE: EnableMsg, MsgType.ESTOP: EstopMsg, MsgType.RESET: ResetMsg, MsgType.BYE: ByeMsg}[t]
    return cls(h.session, h.seq, h.t_send_ns)



# -- the two per-sample packets without allocation (the 10 kHz path) ---------
# MEASUREMENT and COMMAND go out and come in once per sample. Their layouts are the structs above
# (_meas_struct, _cmd_struct): these helpers pack into one reused buffer and check a datagram in
# place, with the checks of unpack() for that one type. A datagram they do not take (any other
# type, size, session or a failed check) is for unpack(), which says why it is refused.
#: field indices of the tuples returned by MeasurementReader.read
M_SESSION, M_SEQ, M_T_SEND, M_SAMPLE, M_T_SAMPLE, M_ECHO_T, M_ECHO_DWELL, M_ECHO_SEQ, M_STATUS, M_STATE, \
    M_COMMANDS_LATE = 4, 5, 6, 7, 8, 9, 10, 11, 12, 14, 16
#: index of position[0] in a MeasurementReader tuple (force[0] follows n later, demand[0] 2n later)
M_ARRAYS = 17
_CRC_PACK_INTO = CRC.pack_into
_CRC_UNPACK_FROM = CRC.unpack_from
_crc32 = zlib.crc32


class _Packer:
    """Packets of one type, session and ``n`` (layout ``s``) packed into one reused buffer."""

    __slots__ = ("session", "n", "size", "_buf", "_body", "_pack_into", "_crc_at")

    def __init__(self, session: int, n: int, s: struct.Struct):
        _check_session(session)
        self.session, self.n = session, n
        self.size = s.size + CRC_SIZE
        self._buf = bytearray(self.size)
        self._body = memoryview(self._buf)[: s.size]
        self._pack_into = s.pack_into
        self._crc_at = s.size


class MeasurementPacker(_Packer):
    """MEASUREMENT packets of one session with ``n`` DOF, packed into one reused buffer.

    :meth:`pack` gives byte for byte what :func:`pack_measurement` gives (a test holds them equal),
    as new ``bytes`` (a copy of about 0.1 us, so that a caller may keep the packet).
    """

    __slots__ = ()

    def __init__(self, session: int, n: int):
        super().__init__(session, n, _meas_struct(n))

    def pack(self, seq: int, t_send_ns: int, sample: int, t_sample_ns: int, echo_t_ns: int, echo_dwell_ns: int,
             echo_seq: int, status: int, state: int, commands_late: int, position, force, demand) -> bytes:
        """The packet; ``position``, ``force``, ``demand``: ``n`` floats each [m, N, m]."""
        b = self._buf
        self._pack_into(b, 0, MAGIC, VERSION, 0x82, self.size, self.session, seq & U32, t_send_ns & U64,
                        sample & U64, t_sample_ns & U64, echo_t_ns & U64, echo_dwell_ns & U64 if echo_dwell_ns > 0 else 0,
                        echo_seq & U32, status & U32, self.n, state, 0, commands_late & U32, *position, *force, *demand)
        _CRC_PACK_INTO(b, self._crc_at, _crc32(self._body))
        return bytes(b)


class CommandPacker(_Packer):
    """COMMAND packets of one session with ``n`` DOF, packed into one reused buffer (as :class:`MeasurementPacker`)."""

    __slots__ = ()

    def __init__(self, session: int, n: int):
        super().__init__(session, n, _cmd_struct(n))

    def pack(self, seq: int, t_send_ns: int, sample: int, demand, enable: bool = True) -> bytes:
        """The packet: answers ``sample``; ``demand``: ``n`` floats [m]."""
        b = self._buf
        self._pack_into(b, 0, MAGIC, VERSION, 0x06, self.size, self.session, seq & U32, t_send_ns & U64,
                        sample & U64, COMMAND_FLAG_ENABLE if enable else 0, self.n, 0, *demand)
        _CRC_PACK_INTO(b, self._crc_at, _crc32(self._body))
        return bytes(b)


class _Reader:
    __slots__ = ("n", "size", "_unpack_from", "_crc_at", "_type")

    def __init__(self, s: struct.Struct, n: int, msg_type: int):
        self.n, self.size, self._unpack_from, self._crc_at, self._type = n, s.size + CRC_SIZE, s.unpack_from, s.size, msg_type

    def read(self, data, nbytes: int | None = None):
        """The packet's fields as one tuple (struct order, the CRC left out), or None: not for this reader.

        ``data`` may be a longer buffer holding the datagram in its first ``nbytes`` bytes.
        """
        if (len(data) if nbytes is None else nbytes) != self.size:
            return None
        v = self._unpack_from(data, 0)
        if (v[0] != MAGIC or v[1] != VERSION or v[2] != self._type or v[3] != self.size or not v[4]
                or v[self._n_at] != self.n
                or _CRC_UNPACK_FROM(data, self._crc_at)[0] != _crc32(memoryview(data)[: self._crc_at])):
            return None
        return v


class MeasurementReader(_Reader):
    """Checks a datagram in place as a MEASUREMENT with ``n`` DOF (magic, version, type, length, session
    not 0, n, CRC: those of :func:`unpack`); :meth:`read` gives its fields (indices ``M_*``) or None."""

    __slots__ = ()
    _n_at = 13

    def __init__(self, n: int):
        super().__init__(_meas_struct(n), n, 0x82)


class CommandReader(_Reader):
    """Checks a datagram in place as a COMMAND with ``n`` DOF (as :class:`MeasurementReader`); :meth:`read`
    gives ``(magic, version, type, length, session, seq, t_send_ns, sample, flags, n, reserved, demand...)``
    or None."""

    __slots__ = ()
    _n_at = 9

    def __init__(self, n: int):
        super().__init__(_cmd_struct(n), n, 0x06)
