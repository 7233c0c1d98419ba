"""Conformance of a HIL target to docs/hil-protocol.md, checked on the wire.

A lab that writes its own target (dSPACE, Speedgoat, a microcontroller) runs
``rig conformance udp://HOST:PORT`` against it: this module plays the host,
with raw packets, through every state and rule of the document (its numbered
rules R1..R34), one session per check, and reports one :class:`Row` per
check: the rule and section it checks, pass or fail, and what it saw.

* :class:`Probe` - one host's side of a session: a UDP socket of its own, its
  own session id and sequence numbers, every packet the target sends decoded
  and kept in arrival order, and the request/answer handshakes.
* :data:`CHECKS` - the checks, each a function of a :class:`Context`; it
  raises :class:`CheckFailed` with what it saw when the target breaks its
  rule, and returns a short note when it passes.
* :func:`run` - every check (or some) against one target, with the target
  freed after each one (BYE; ESTOP then BYE; else its session timeout), so
  that one broken rule fails its own row, not the rows after it.

What the suite assumes is in docs/hil-protocol.md section 14: a quiet link
(counters are checked exactly), a host that answers within half a period,
and a rig free to move within its limits at a fifth of its velocity limit.
Positions are m, times on the wire ns, every wait below in s.
"""
from __future__ import annotations

import math
import secrets
import select
import socket
import struct
import time
import zlib
from dataclasses import dataclass, field
from typing import Callable

from rig.driver import Status
from rig.hil import protocol as P
from rig.hil.protocol import MsgType, ProtocolError, Result, TargetState, Trip

__all__ = ["Options", "Row", "Check", "CheckFailed", "Probe", "Context", "CHECKS", "run", "format_table",
           "check_ids"]

_U32 = P.U32
#: status bits a target may send (bits 0..10 of rig.driver.Status, STALE excepted)
_TARGET_BITS = 0x7FF & ~int(Status.STALE)
_RETRY_S = 0.1                 # a request is sent again after this long without its answer
#: a check that failed while MEASUREMENTs stopped coming for more than half the watchdog (at least 10 ms:
#: a stall of this host or the target, not a broken rule) is run again, at most this many times
STALL_RETRIES = 2


class CheckFailed(AssertionError):
    """The target broke the rule a check tests; the message says what was seen."""


def expect(cond, message: Callable[[], str]) -> None:
    """Raise :class:`CheckFailed` with ``message()`` unless ``cond`` (the message is made only on failure)."""
    if not cond:
        raise CheckFailed(message())


@dataclass(frozen=True)
class Options:
    """The suite's settings.

    Parameters
    ----------
    ramp_max_s : the target's longest ramp (R26; not on the wire) [s]; ``rig serve``: ``target.ramp_max_s``.
    extrapolate_s : the target's projection horizon (R4; not on the wire) [s]; 0: it never projects.
    timeout_s : how long to wait for an answer the rules say must come [s].
    """

    ramp_max_s: float = 1.0
    extrapolate_s: float = 0.005
    timeout_s: float = 2.0

    def __post_init__(self):
        for key in ("ramp_max_s", "timeout_s"):
            v = getattr(self, key)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{key} must be a finite number > 0 s, got {v!r}")
        if not (math.isfinite(self.extrapolate_s) and self.extrapolate_s >= 0):
            raise ValueError(f"extrapolate_s must be a finite number >= 0 s, got {self.extrapolate_s!r}")


@dataclass
class Row:
    """The result of one check: ``id``, ``rules``, ``section``, ``title``, ``passed``, ``detail``, ``seconds``."""

    id: str
    rules: str
    section: str
    title: str
    passed: bool
    detail: str
    seconds: float


@dataclass(frozen=True)
class Check:
    """One check: an ``id``, the ``rules`` and ``section`` of docs/hil-protocol.md it tests, a ``title``
    and ``fn(ctx) -> note``."""

    id: str
    rules: str
    section: str
    title: str
    fn: Callable[["Context"], str]


# -- the host side of one session ------------------------------------------------------
class Probe:
    """A raw host: a UDP socket connected to the target, one session id, its own sequence numbers.

    Everything the target sends to it is decoded and kept, in arrival order: :attr:`packets` (all of
    them, with what failed to decode), :attr:`meas` (the MEASUREMENTs of this session, with their
    arrival time [ns]), :attr:`statuses` (its STATUS packets: acknowledgements, unsolicited ones, the
    replies outside a session), :attr:`hello_acks`.

    Parameters
    ----------
    addr : the target's (host, port).
    seq : the first sequence number (default: random in [2**20, 2**31), far from the wrap).
    sid : the session id (default: random, non-zero).
    timeout_s : default wait for an answer [s].
    """

    def __init__(self, addr: tuple[str, int], *, seq: int | None = None, sid: int | None = None,
                 timeout_s: float = 2.0):
        self.addr = addr
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.connect(addr)
        self.sock.setblocking(False)
        self.port = self.sock.getsockname()[1]
        self.sid = sid if sid is not None else (secrets.randbits(32) or 1)
        self.seq = seq if seq is not None else (1 << 20) + secrets.randbelow((1 << 31) - (1 << 20))
        self.timeout_s = timeout_s
        self.packets: list[tuple[int, bytes, object]] = []
        self.meas: list[tuple[int, P.MeasurementMsg]] = []
        self.statuses: list[tuple[int, P.StatusMsg, int]] = []   # (t_rx, msg, number of measurements before it)
        self.hello_acks: list[P.HelloAckMsg] = []
        self.info: P.HelloAckMsg | None = None
        self.open = False                  # a HELLO_ACK came and no last STATUS yet
        self.final: P.StatusMsg | None = None
        self.sent_commands = 0

    # -- out ---------------------------------------------------------------------------
    def next_seq(self) -> int:
        s = self.seq
        self.seq = (s + 1) & _U32
        return s

    @staticmethod
    def now() -> int:
        return time.perf_counter_ns()

    def send(self, data: bytes) -> None:
        try:
            self.sock.send(data)
        except OSError:
            pass

    def make(self, name: str, *args, seq: int | None = None, sid: int | None = None, **kw) -> tuple[bytes, int]:
        """A packet ``pack_<name>`` of this session with the next ``seq`` (or the one given): (data, seq)."""
        s = self.next_seq() if seq is None else seq
        return getattr(P, f"pack_{name}")(self.sid if sid is None else sid, s, self.now(), *args, **kw), s

    def command(self, sample: int, demand, enable: bool = True, seq: int | None = None) -> int:
        """Send one COMMAND answering ``sample`` with ``demand`` [m]; its ``seq``."""
        data, s = self.make("command", int(sample), [float(x) for x in demand], enable, seq=seq)
        self.send(data)
        self.sent_commands += 1
        return s

    # -- in ----------------------------------------------------------------------------
    def _record(self, data: bytes, t: int) -> P.MeasurementMsg | None:
        try:
            msg = P.unpack(data)
        except ProtocolError as e:
            self.packets.append((t, data, e))
            return None
        self.packets.append((t, data, msg))
        if msg.session != self.sid:
            return None
        mt = msg.msg_type
        if mt == MsgType.MEASUREMENT:
            self.meas.append((t, msg))
            return msg
        if mt == MsgType.STATUS:
            self.statuses.append((t, msg, len(self.meas)))
            if msg.ack_type == MsgType.BYE and (msg.state == TargetState.IDLE or msg.reason == "session over"):
                self.final, self.open = msg, False          # (the check "bye" looks at its fields)
        elif mt == MsgType.HELLO_ACK:
            self.hello_acks.append(msg)
        return None

    def pump(self, seconds: float, until: Callable[[], bool] | None = None,
             on_meas: Callable[[P.MeasurementMsg], None] | None = None) -> bool:
        """Read and record packets for up to ``seconds`` [s], or until ``until()``; call ``on_meas(m)`` for each
        MEASUREMENT of the session as soon as it arrives. Returns whether ``until()`` became true."""
        deadline = time.perf_counter() + seconds
        sock = self.sock
        while True:
            if until is not None and until():
                return True
            while True:
                try:
                    data = sock.recv(4096)
                except BlockingIOError:
                    break
                except OSError:
                    continue
                m = self._record(data, self.now())
                if m is not None and on_meas is not None:
                    on_meas(m)
                if until is not None and until():
                    return True
            rem = deadline - time.perf_counter()
            if rem <= 0:
                return until is not None and until()
            try:
                select.select([sock], [], [], rem)
            except InterruptedError:
                pass

    def max_gap_ns(self) -> int:
        """The longest time between two MEASUREMENTs read in a row [ns]: the target sends one per period, so
        a long gap means that this host or the target stalled (a loaded machine), and what a check saw of
        the timing then says nothing about the target's rules."""
        t = [t for t, _ in self.meas]
        return max((b - a for a, b in zip(t, t[1:])), default=0)

    def last(self) -> P.MeasurementMsg | None:
        """The newest MEASUREMENT of the session."""
        return self.meas[-1][1] if self.meas else None

    def wait_sample(self, k: int, seconds: float | None = None, on_meas=None) -> P.MeasurementMsg:
        """Read until the MEASUREMENT of sample ``k`` (or a later one) is in; the first one at or after ``k``."""
        ok = self.pump(self.timeout_s if seconds is None else seconds,
                       lambda: bool(self.meas) and self.meas[-1][1].sample >= k, on_meas)
        expect(ok, lambda: f"no MEASUREMENT of sample {k} (newest: {self.last().sample if self.meas else 'none'})")
        return self.by_sample(k) or self.meas[-1][1]

    def by_sample(self, k: int) -> P.MeasurementMsg | None:
        for _, m in reversed(self.meas):
            if m.sample == k:
                return m
            if m.sample < k:
                return None
        return None

    def samples(self, n: int, on_meas=None) -> list[P.MeasurementMsg]:
        """The next ``n`` MEASUREMENTs (answering each with ``on_meas``)."""
        i0 = len(self.meas)
        ok = self.pump(self.timeout_s + n * 0.01, lambda: len(self.meas) >= i0 + n, on_meas)
        expect(ok, lambda: f"{len(self.meas) - i0} MEASUREMENTs of {n} expected came")
        return [m for _, m in self.meas[i0:]]

    def status_after(self, i0: int, pred=lambda s: True) -> list[P.StatusMsg]:
        """The STATUS packets of the session received since index ``i0`` of :attr:`statuses` that match."""
        return [s for _, s, _ in self.statuses[i0:] if pred(s)]

    # -- handshakes ----------------------------------------------------------------------
    def hello(self, dt_ns: int = 0, watchdog_ns: int = 0, n_iface: int = 0,
              seconds: float | None = None) -> P.HelloAckMsg:
        """Open the session: HELLO until HELLO_ACK (a BUSY target is asked again until ``seconds``).

        In an open session, a HELLO (a new seq each time) until a new HELLO_ACK answers it; that one is
        returned, :attr:`info` stays the first."""
        seconds = self.timeout_s if seconds is None else seconds
        deadline = time.perf_counter() + seconds
        n0 = len(self.hello_acks)
        seqs: list[int] = []
        while True:
            data, s = self.make("hello", dt_ns=dt_ns, watchdog_ns=watchdog_ns, n_iface=n_iface)
            seqs.append(s)
            i0 = len(self.statuses)
            self.send(data)
            got = self.pump(_RETRY_S, lambda: len(self.hello_acks) > n0 or any(
                st.ack_type == MsgType.HELLO and st.result != Result.OK for st in self.status_after(i0)))
            if len(self.hello_acks) > n0:
                if not self.open:
                    self.info = self.hello_acks[n0]
                    self.open = True
                return self.hello_acks[n0]
            if got:
                st = [st for st in self.status_after(i0) if st.ack_type == MsgType.HELLO][-1]
                if st.result != Result.BUSY:
                    raise CheckFailed(f"HELLO answered {Result(st.result).name}: {st.reason!r}")
            if time.perf_counter() > deadline:
                raise CheckFailed(f"no {'new ' if self.open else ''}HELLO_ACK in {seconds:g} s "
                                  f"({len(seqs)} HELLOs sent)")

    def request(self, name: str, *args, attempts: int | None = None, **kw) -> P.StatusMsg:
        """Send request ``name`` (``enable``, ``disable``, ``reset``, ``estop``, ``bye``) until its STATUS comes."""
        t = MsgType[name.upper()]
        seqs: set[int] = set()
        n = attempts if attempts is not None else max(1, int(self.timeout_s / _RETRY_S))
        for _ in range(n):
            data, s = self.make(name, *args, **kw)
            seqs.add(s)
            i0 = len(self.statuses)
            self.send(data)

            def answered():
                return any(st.ack_type == t and st.ack_seq in seqs for st in self.status_after(i0))
            if self.pump(_RETRY_S, answered):
                return [st for st in self.status_after(i0) if st.ack_type == t and st.ack_seq in seqs][0]
        raise CheckFailed(f"no STATUS acknowledging {name.upper()} after {n} attempts")

    def send_request(self, name: str, *args, seq: int | None = None, **kw) -> int:
        """Send one request without waiting; its ``seq``."""
        data, s = self.make(name, *args, seq=seq, **kw)
        self.send(data)
        return s

    def answers_to(self, seq: int, i0: int = 0) -> list[P.StatusMsg]:
        """Every STATUS acknowledging the request with ``seq`` since index ``i0``."""
        return self.status_after(i0, lambda st: st.ack_type != 0 and st.ack_seq == seq)

    def counters(self) -> dict:
        """The target's counters now: those of the acknowledgement of a harmless request.

        ENABLE while ENABLED and RESET while DISABLED change nothing; in other states DISABLE is
        acknowledged without a change only where it changes nothing either (TRIPPED, DISABLED).
        """
        return self.query().counter_dict()

    def query(self) -> P.StatusMsg:
        """A harmless request and its acknowledgement (see :meth:`counters`). It is also a fence: the
        target handles datagrams in order, so when it is answered, everything sent before it has been
        handled, and any answer to that has come."""
        m = self.last()
        state = m.state if m is not None else TargetState.DISABLED
        name = {TargetState.ENABLED: "enable", TargetState.DISABLED: "reset"}.get(state, "disable")
        return self.request(name)

    def bye(self, seconds: float | None = None) -> tuple[P.StatusMsg, P.StatusMsg | None]:
        """BYE, then wait for the session's last STATUS (state IDLE): (acknowledgement, last STATUS or None)."""
        ack = self.request("bye")
        self.pump(self.timeout_s if seconds is None else seconds, lambda: self.final is not None)
        return ack, self.final

    def close(self) -> None:
        self.sock.close()


def _fields_of_reply(st: P.StatusMsg, sid: int, hello_seq: int, result: Result) -> list[str]:
    """What is wrong with ``st`` as a reply outside a session (table 4.8), [] if nothing."""
    want = {"session": sid, "seq": 0, "ack_type": int(MsgType.HELLO), "result": int(result),
            "state": 0, "trip": 0, "ack_seq": hello_seq, "status": 0, "sample": 0, "counters": (0,) * 8}
    bad = [f"{k} = {getattr(st, k)!r}, table 4.8 says {v!r}" for k, v in want.items() if getattr(st, k) != v]
    if not st.reason:
        bad.append("reason empty")
    return bad


# -- the run's context -----------------------------------------------------------------------
class Context:
    """What a check needs: the target's address and settings, new probes, its HELLO_ACK (:attr:`info`).

    Probes made by :meth:`probe` are freed after the check (:meth:`free`).
    """

    def __init__(self, addr: tuple[str, int], options: Options):
        self.addr = addr
        self.opt = options
        self.probes: list[Probe] = []
        self.info: P.HelloAckMsg | None = None
        self._recording: Probe | None = None
        self._recording_error: Exception | None = None
        self._recording_used = False

    # -- the target's figures ----------------------------------------------------------------
    @property
    def dt_ns(self) -> int:
        return int(self.info.dt_ns)

    @property
    def dt(self) -> float:
        return self.info.dt_ns * 1e-9

    @property
    def n(self) -> int:
        return int(self.info.n_iface)

    @property
    def wd(self) -> int:
        """The default watchdog [samples]."""
        return int(self.info.watchdog_ns // self.info.dt_ns)

    @property
    def horizon(self) -> int:
        """The target's projection horizon H (R4) [samples]: ``floor(extrapolate_s / dt)`` (told, not on the wire)."""
        return int(math.floor(self.opt.extrapolate_s / self.dt + 1e-9))

    @property
    def slope_n(self) -> int:
        """Commands a check's slope has: six, and at least the 2 S + 1 of R4's parabola (S: its spacing),
        so that every projection of the slope is through commands on it."""
        return max(6, 2 * P.projection_spacing(self.horizon) + 1)

    def ramp_samples(self, ramp_ns: int, d0) -> int:
        """R26: the length of a ramp of ``ramp_ns`` [ns] (0: the default) from the demand ``d0`` [m]."""
        t = ramp_ns or self.info.ramp_ns
        t = min(t, int(round(self.opt.ramp_max_s * 1e9)))
        n = max(1, int(round(t / self.info.dt_ns)))
        for x, r in zip(d0, self.info.demand_rate_max):
            if math.isfinite(r):
                n = max(n, int(math.ceil(abs(x) / (r * self.dt) - 1e-9)))
        return n

    def step(self) -> float:
        """A gentle demand step per sample [m]: a fifth of the tighter of the rate and velocity limits."""
        lim = min(min(self.info.demand_rate_max), min(self.info.velocity_max))
        if not math.isfinite(lim):
            lim = 0.1
        return 0.2 * lim * self.dt

    def span(self) -> float:
        """The smaller of |position_min| and |position_max| over the DOF [m] (inf: not checked)."""
        return min(min(abs(x) for x in self.info.position_min), min(abs(x) for x in self.info.position_max))

    # -- probes ---------------------------------------------------------------------------------
    def probe(self, **kw) -> Probe:
        kw.setdefault("timeout_s", self.opt.timeout_s)
        p = Probe(self.addr, **kw)
        self.probes.append(p)
        return p

    def session(self, **hello) -> Probe:
        """A probe with an open session."""
        p = self.probe()
        p.hello(**hello)
        p.wait_sample(0)
        return p

    def enabled(self, **hello) -> tuple[Probe, P.StatusMsg, P.MeasurementMsg]:
        """A session, enabled: (probe, ENABLE's acknowledgement, the MEASUREMENT of its sample)."""
        p = self.session(**hello)
        p.samples(2)
        ack = p.request("enable")
        expect(ack.result == Result.OK and ack.state == TargetState.ENABLED,
               lambda: f"ENABLE in DISABLED answered {Result(ack.result).name}, state {ack.state}: {ack.reason!r}")
        m = p.wait_sample(ack.sample)
        return p, ack, m

    def free(self) -> None:
        """End every probe's session and make sure the target is free again (BYE; ESTOP, BYE; its timeout)."""
        stuck = False
        for p in self.probes:
            try:
                if p.open and p.final is None:
                    try:
                        p.bye(seconds=self.opt.ramp_max_s + 0.3)
                    except CheckFailed:
                        pass
                    if p.final is None:
                        for _ in range(3):
                            p.send_request("estop")
                        p.pump(0.05)
                        try:
                            p.bye(seconds=0.5)
                        except CheckFailed:
                            pass
                    stuck |= p.final is None
            finally:
                p.close()
        self.probes = []
        if stuck:                       # wait for the session timeout: a HELLO is accepted again
            t_end = time.perf_counter() + self.info.session_timeout_ns * 1e-9 + 2.0
            while time.perf_counter() < t_end:
                p = Probe(self.addr, timeout_s=0.3)
                try:
                    p.hello(seconds=0.3)
                    p.bye(seconds=0.5)
                    return
                except CheckFailed:
                    pass
                finally:
                    p.close()

    def stall_ns(self) -> int:
        """The longest gap between MEASUREMENTs seen by the probes of the check now running [ns]."""
        probes = list(self.probes) + ([self._recording] if self._recording_used and self._recording else [])
        return max((p.max_gap_ns() for p in probes), default=0)

    def forget_recording(self) -> None:
        """Record the session of the wire checks again (the last one stalled)."""
        self._recording = self._recording_error = None

    # -- one recorded session, shared by the wire checks ----------------------------------------
    def recording(self) -> Probe:
        """A complete session, recorded: HELLO, 20 samples DISABLED, ENABLE, 60 samples answered on time,
        DISABLE, the ramp, 10 samples, BYE and its last STATUS. Made once, for the W checks."""
        self._recording_used = True
        if self._recording_error is not None:
            raise CheckFailed(f"the recorded session failed: {self._recording_error}")
        if self._recording is None:
            p = self.probe()
            try:
                p.t0 = time.perf_counter_ns()
                p.hello()
                p.samples(20)
                ack = p.request("enable")
                expect(ack.result == Result.OK, lambda: f"ENABLE answered {Result(ack.result).name}")
                p.samples(60, on_meas=lambda m: p.command(m.sample, m.demand))
                ack = p.request("disable")
                p.wait_sample(ack.sample + self.ramp_samples(0, p.last().demand) + 10)
                p.bye()
                p.t1 = time.perf_counter_ns()
            except Exception as e:      # noqa: BLE001 - reported by every check that needs it
                self._recording_error = e
                raise CheckFailed(f"the recorded session failed: {e}") from e
            self._recording = p
        return self._recording


# -- the checks ---------------------------------------------------------------------------------
def _wire_sizes(ctx: Context) -> str:
    p = ctx.recording()
    bad, kinds = [], {}
    for _, data, msg in p.packets:
        if isinstance(msg, ProtocolError):
            bad.append(f"an undecodable datagram of {len(data)} bytes ({msg})")
            continue
        t = MsgType(msg.msg_type)
        kinds[t.name] = kinds.get(t.name, 0) + 1
        n = getattr(msg, "n_iface", None) or (msg.position.size if t == MsgType.MEASUREMENT else 1)
        if len(data) != P.packet_size(t, n) or len(data) > P.MAX_SIZE:
            bad.append(f"{t.name} of {len(data)} bytes, table 2.1 says {P.packet_size(t, n)}")
        if t not in P.TARGET_TYPES:
            bad.append(f"the target sent a {t.name}")
        # R10: reserved bytes and undefined flag bits are 0
        if t == MsgType.HELLO_ACK and (data[60:64] != b"\0" * 4 or data[59] not in P.TIMING_NAMES):
            bad.append(f"HELLO_ACK timing (byte 59) = {data[59]}, reserved bytes 60..63 = {data[60:64].hex()}")
        if t == MsgType.MEASUREMENT and (data[67] or msg.status & ~_TARGET_BITS):
            bad.append(f"MEASUREMENT {msg.sample}: reserved byte 67 = {data[67]}, status 0x{msg.status:x}")
        if t == MsgType.STATUS and (data[36:40] != b"\0" * 4 or msg.status & ~_TARGET_BITS):
            bad.append(f"STATUS: reserved bytes 36..39 = {data[36:40].hex()}, status 0x{msg.status:x}")
    expect(not bad, lambda: "; ".join(bad[:3]) + (f" (and {len(bad) - 3} more)" if len(bad) > 3 else ""))
    return ", ".join(f"{v} {k}" for k, v in sorted(kinds.items())) + ": sizes of table 2.1, reserved 0"


def _wire_seq(ctx: Context) -> str:
    p = ctx.recording()
    seqs = [msg.seq for _, _, msg in p.packets if not isinstance(msg, ProtocolError) and msg.session == p.sid]
    expect(p.hello_acks and p.hello_acks[0].seq == 0,
           lambda: f"the HELLO_ACK has seq {p.hello_acks[0].seq if p.hello_acks else '-'}, R14 says 0")
    gaps = [(a, b) for a, b in zip(seqs, seqs[1:]) if (b - a) & _U32 != 1]
    expect(not gaps, lambda: f"the target's seq goes {gaps[0][0]} -> {gaps[0][1]} ({len(gaps)} such steps in "
                             f"{len(seqs)} packets); R14: +1 per packet of the session")
    return f"{len(seqs)} packets, seq 0..{seqs[-1]}, +1 each"


def _wire_samples(ctx: Context) -> str:
    p = ctx.recording()
    ks = [m.sample for _, m in p.meas]
    expect(ks and ks[0] == 0, lambda: f"the first MEASUREMENT is of sample {ks[0] if ks else '-'}, R15 says 0")
    jumps = [(a, b) for a, b in zip(ks, ks[1:]) if b != a + 1]
    expect(not jumps, lambda: f"samples go {jumps[0][0]} -> {jumps[0][1]} (R15: +1 per sample, never skipping)")
    off = [(m.sample, m.t_sample_ns) for _, m in p.meas if abs(m.t_sample_ns - m.sample * ctx.dt_ns) > 1000]
    expect(not off, lambda: f"sample {off[0][0]} has t_sample_ns = {off[0][1]}, R15: sample x dt_ns = "
                            f"{off[0][0] * ctx.dt_ns} (+-1 us)")
    # one MEASUREMENT per period: the samples plus the deadlines the target says it skipped (its own
    # overruns, counted) make the periods that passed
    skipped = p.final.counter_dict()["skipped_deadlines"] if p.final is not None else 0
    t_first, t_last = p.meas[0][0], p.meas[-1][0]
    periods = max(1e-9, (t_last - t_first) * 1e-9 / ctx.dt)
    rate = (len(ks) - 1 + skipped) / periods
    expect(0.8 < rate < 1.2, lambda: f"{len(ks)} MEASUREMENTs and {skipped} skipped deadlines in "
                                     f"{(t_last - t_first) * 1e-6:.1f} ms: {rate:.2f} per period, R1 says one")
    return f"samples 0..{ks[-1]}, t_sample = k dt, {rate:.3f} MEASUREMENTs per period ({skipped} skipped)"


def _arrival(ctx: Context) -> str:
    p, ack, m0 = ctx.enabled()
    sent: dict[int, int] = {}

    def answer(m):
        sent[p.command(m.sample, m.demand)] = 1
    p.samples(80, on_meas=answer)
    rtts, seen = [], set()
    for t_rx, m in p.meas:
        if m.echo_seq in sent and m.echo_seq not in seen and m.echo_t_ns:
            seen.add(m.echo_seq)
            expect(m.echo_dwell_ns >= 0, lambda: f"MEASUREMENT {m.sample}: echo_dwell_ns = {m.echo_dwell_ns}")
            rtts.append(t_rx - m.echo_t_ns - m.echo_dwell_ns)
    expect(len(rtts) >= 40, lambda: f"only {len(rtts)} of 80 commands were echoed")
    rtts.sort()
    q25, med = rtts[len(rtts) // 4], rtts[len(rtts) // 2]
    # sent as each MEASUREMENT came, a command waits most of a period at the target: a dwell counted
    # from the moment it is read at the next sample leaves nearly the whole period in the round trip
    expect(q25 < 0.5 * ctx.dt_ns, lambda: f"round trip {q25 * 1e-3:.0f} us (25th percentile; median "
                                          f"{med * 1e-3:.0f} us) of a {ctx.dt_ns * 1e-3:.0f} us period for commands "
                                          f"sent as each MEASUREMENT came: the dwell does not count from the "
                                          f"arrival (R2)")
    return f"round trip {q25 * 1e-3:.0f} us (25th percentile), median {med * 1e-3:.0f} us, {len(rtts)} echoes"


def _hello(ctx: Context) -> str:
    p = ctx.probe()
    ack = p.hello()
    bad = []
    if ack.seq != 0:
        bad.append(f"seq {ack.seq}")
    if ack.state != TargetState.DISABLED:
        bad.append(f"state {ack.state}")
    if not (1 <= ack.n_iface <= P.MAX_IFACE) or ack.dt_ns <= 0:
        bad.append(f"n {ack.n_iface}, dt_ns {ack.dt_ns}")
    if ack.watchdog_ns % ack.dt_ns or ack.watchdog_ns < 2 * ack.dt_ns:
        bad.append(f"watchdog_ns {ack.watchdog_ns} is not a whole number >= 2 of periods of {ack.dt_ns} ns")
    if any(not lo < hi for lo, hi in zip(ack.position_min, ack.position_max)):
        bad.append("position_min >= position_max")
    expect(not bad, lambda: "HELLO_ACK: " + ", ".join(bad))
    m = p.wait_sample(0)
    expect(m.sample == 0, lambda: f"the first MEASUREMENT is of sample {m.sample}")
    p.samples(3)
    # a HELLO of the open session is answered again (sent until it is, as a host opens a session: on a
    # loaded machine a datagram may drop out of a full receive buffer)
    again = p.hello()
    same = ("dt_ns", "watchdog_ns", "ramp_ns", "session_timeout_ns", "n_iface")
    diff = [k for k in same if getattr(again, k) != getattr(ack, k)]
    expect(not diff and again.seq > 0, lambda: f"the second HELLO_ACK differs in {diff} or has seq {again.seq}")
    p.bye()
    q = ctx.session(dt_ns=ack.dt_ns, n_iface=ack.n_iface)          # the expectations stated: accepted
    q.bye()
    return f"dt {ack.dt_ns} ns, n {ack.n_iface}, watchdog {ack.watchdog_ns // ack.dt_ns} samples, answered again"


def _hello_refused(ctx: Context) -> str:
    notes = []
    for what, kw in (("dt_ns", {"dt_ns": ctx.dt_ns + 1}), ("n_iface", {"n_iface": ctx.n + 1})):
        p = ctx.probe()
        data, s = p.make("hello", **kw)
        p.send(data)
        ok = p.pump(ctx.opt.timeout_s, lambda: bool(p.statuses) or bool(p.hello_acks))
        expect(ok and not p.hello_acks, lambda: f"a HELLO with another {what} was " +
               ("accepted" if p.hello_acks else "not answered"))
        st = p.statuses[0][1]
        bad = _fields_of_reply(st, p.sid, s, Result.REFUSED)
        expect(not bad, lambda: f"REFUSED ({what}): " + "; ".join(bad))
        p.pump(0.05)
        expect(not p.meas, lambda: f"after REFUSED ({what}) MEASUREMENTs of the refused session came")
        notes.append(f"{what}: {st.reason!r}")
    q = ctx.session()                  # nothing was opened by them
    q.bye()
    return "; ".join(notes)


def _busy(ctx: Context) -> str:
    a = ctx.session()
    a.samples(2)
    c0 = a.counters()
    b = ctx.probe()
    data, s = b.make("hello")
    b.send(data)
    expect(b.pump(ctx.opt.timeout_s, lambda: bool(b.statuses) or bool(b.hello_acks)),
           lambda: "a HELLO from another address got no answer")
    expect(not b.hello_acks, lambda: "a second session was opened while one is open")
    st = b.statuses[0][1]
    bad = _fields_of_reply(st, b.sid, s, Result.BUSY)
    expect(not bad, lambda: "BUSY: " + "; ".join(bad))
    leak = [x for x in (str(a.port), f":{a.port}") if x in st.reason]
    expect(not leak, lambda: f"the BUSY reason {st.reason!r} names the open session's port {a.port}")
    # the same address with another session id (a restarted host): BUSY as well
    other = (a.sid ^ 0x5A5A5A5A) or 1
    data, s2 = a.make("hello", sid=other)
    i0 = len(a.packets)
    a.send(data)
    a.pump(ctx.opt.timeout_s, lambda: any(not isinstance(x, ProtocolError) and x.session == other
                                          for _, _, x in a.packets[i0:]))
    replies = [x for _, _, x in a.packets[i0:] if not isinstance(x, ProtocolError) and x.session == other]
    expect(replies and replies[0].msg_type == MsgType.STATUS and replies[0].result == Result.BUSY,
           lambda: "a HELLO from the session's address with another session id was not answered BUSY: "
           + (MsgType(replies[0].msg_type).name if replies else "no answer"))
    bad = _fields_of_reply(replies[0], other, s2, Result.BUSY)
    expect(not bad, lambda: "BUSY (same address): " + "; ".join(bad))
    c1 = a.counters()
    expect(c1["foreign"] - c0["foreign"] == 2,
           lambda: f"foreign went {c0['foreign']} -> {c1['foreign']}, 2 BUSY HELLOs")
    expect(a.last().state == TargetState.DISABLED, lambda: "the open session changed")
    a.bye()
    return f"BUSY to another port and to another id, reason {st.reason!r}"


def _watchdog_negotiation(ctx: Context) -> str:
    dt, w0 = ctx.dt_ns, ctx.wd
    cases = [(0, w0), (1, 2), (2 * dt + dt // 2, 3), (10**15, w0)]
    if w0 > 3:
        cases.append(((w0 - 1) * dt, w0 - 1))
    got = []
    for req, want in cases:
        p = ctx.probe()
        ack = p.hello(watchdog_ns=req)
        got.append(ack.watchdog_ns)
        expect(ack.watchdog_ns == want * dt,
               lambda: f"HELLO asking for a watchdog of {req} ns got {ack.watchdog_ns} ns; "
                       f"R29: max(2, ceil(min({req}, {w0 * dt}) / {dt})) periods = {want * dt}")
        p.bye()
    return f"requests {[c[0] for c in cases]} ns -> {[g // dt for g in got]} samples"


def _reseal(b: bytearray) -> bytes:
    b[-4:] = zlib.crc32(bytes(b[:-4])).to_bytes(4, "little")
    return bytes(b)


def _malformed_set(p: Probe, ctx: Context) -> list[tuple[str, bytes]]:
    """Datagrams each failing one check of section 3.2 (and 9: a target type)."""
    enable, _ = p.make("enable")
    out = [("10 bytes", b"RHIL\x01\x02" + b"\0" * 4)]
    b = bytearray(enable); b[0:4] = b"RHIX"; out.append(("magic", _reseal(b)))
    b = bytearray(enable); struct.pack_into("<H", b, 6, 30); out.append(("length field", _reseal(b)))
    b = bytearray(enable); b[-1] ^= 0x40; out.append(("CRC", bytes(b)))
    b = bytearray(enable); b[5] = 0x42; out.append(("type 0x42", _reseal(b)))
    b = bytearray(enable); struct.pack_into("<I", b, 8, 0); out.append(("session 0", _reseal(b)))
    b = bytearray(enable[:-4] + b"\0" * 8 + enable[-4:]); struct.pack_into("<H", b, 6, len(b))
    out.append(("ENABLE with a payload", _reseal(b)))
    cmd, _ = p.make("command", 0, [0.0] * ctx.n)
    b = bytearray(cmd); struct.pack_into("<H", b, 34, 0); out.append(("COMMAND n = 0", _reseal(b)))
    big = P.HEADER.pack(P.MAGIC, 1, MsgType.COMMAND, 800, p.sid, p.next_seq(), 0) + P.COMMAND_P.pack(0, 1, 97, 0)
    big += b"\0" * (800 - 4 - len(big))
    out.append(("800 bytes, n = 97", _reseal(bytearray(big + b"\0" * 4))))
    meas = P.pack_measurement(p.sid, p.next_seq(), 0, sample=0, t_sample_ns=0, echo_t_ns=0, echo_dwell_ns=0,
                              echo_seq=0, status=0, state=2, commands_late=0, position=[0.0] * ctx.n,
                              force=[0.0] * ctx.n, demand=[0.0] * ctx.n)
    out.append(("a MEASUREMENT (a target type)", meas))
    bad_estop, _ = p.make("estop")
    b = bytearray(bad_estop); b[-2] ^= 1; out.append(("ESTOP with a bad CRC", bytes(b)))
    return out


def _validation(ctx: Context) -> str:
    p = ctx.session()
    p.samples(3)
    c0 = p.counters()
    bad_set = _malformed_set(p, ctx)
    i0 = len(p.statuses)
    for _, data in bad_set:
        p.send(data)
    p.samples(3)
    fence = p.query()
    c1 = fence.counter_dict()
    answered = [st for st in p.status_after(i0) if st is not fence]
    expect(not answered, lambda: f"a malformed datagram was answered: {answered[0]}")
    expect(p.last().state == TargetState.DISABLED and not p.last().status & P.TRIP_FLAGS,
           lambda: f"the malformed datagrams changed the state: {TargetState(p.last().state).name}, "
                   f"status 0x{p.last().status:x}")
    d = {k: c1[k] - c0[k] for k in c0 if k not in ("overruns", "skipped_deadlines")}
    expect(d["malformed"] == len(bad_set) and not any(v for k, v in d.items() if k != "malformed"),
           lambda: f"{len(bad_set)} malformed datagrams changed the counters by {d}")
    p.bye()
    return f"{len(bad_set)} datagrams ({', '.join(k for k, _ in bad_set)}): dropped, counted malformed"


def _version(ctx: Context) -> str:
    def hello_v2(p, corrupt=None):
        data, s = p.make("hello")
        b = bytearray(data)
        b[4] = 2
        if corrupt == "length":
            b = bytearray(bytes(b[:-4]) + b"\0\0\0\0" + b"\0\0\0\0")        # 4 bytes more than it says
            return _reseal(b), s
        out = _reseal(b)
        if corrupt == "crc":
            out = out[:-1] + bytes([out[-1] ^ 0x01])
        return out, s

    p = ctx.probe()
    data, s = hello_v2(p)
    p.send(data)
    expect(p.pump(ctx.opt.timeout_s, lambda: bool(p.statuses)), lambda: "an intact HELLO of version 2 got no answer")
    st = p.statuses[0][1]
    bad = _fields_of_reply(st, p.sid, s, Result.VERSION)
    expect(not bad, lambda: "VERSION: " + "; ".join(bad))
    raw = [d for _, d, x in p.packets if not isinstance(x, ProtocolError)][0]
    expect(raw[4] == 1, lambda: f"the VERSION reply is of version {raw[4]}, R9 says 1")
    q = ctx.probe()
    silent = {}
    for corrupt in ("crc", "length"):
        data, s2 = hello_v2(q, corrupt)
        silent[s2] = f"a HELLO of version 2 with a bad {corrupt}"
        q.send(data)
    data, s2 = q.make("enable")
    b = bytearray(data)
    b[4] = 2
    q.send(_reseal(b))
    silent[s2] = "an ENABLE of version 2"
    data, fence = hello_v2(q)                       # an intact one: its answer comes after theirs would
    q.send(data)
    expect(q.pump(ctx.opt.timeout_s, lambda: any(st.ack_seq == fence for _, st, _ in q.statuses)),
           lambda: "an intact HELLO of version 2 got no answer")
    wrong = [silent[st.ack_seq] for _, st, _ in q.statuses if st.ack_seq in silent]
    expect(not wrong and len(q.statuses) == 1, lambda: f"{wrong[0] if wrong else 'a corrupted datagram'} was "
                                                       f"answered (R9: only an intact HELLO)")
    # inside a session: answered the same way, counted malformed, the session unchanged
    a = ctx.session()
    c0 = a.counters()
    b2 = ctx.probe()
    data, s = hello_v2(b2)
    b2.send(data)
    expect(b2.pump(ctx.opt.timeout_s, lambda: bool(b2.statuses)), lambda: "a HELLO of version 2 got no answer while a "
                                                                          "session is open")
    expect(b2.statuses[0][1].result == Result.VERSION,
           lambda: f"a HELLO of version 2 during a session got "
                   f"{Result(b2.statuses[0][1].result).name}, R9 says VERSION")
    c1 = a.counters()
    expect(c1["malformed"] - c0["malformed"] == 1 and c1["foreign"] == c0["foreign"],
           lambda: f"malformed {c0['malformed']} -> {c1['malformed']}, foreign {c0['foreign']} -> {c1['foreign']}: "
                   f"R9 counts it malformed")
    a.bye()
    return f"answered {st.reason!r}; silent to a bad CRC, a bad length, a non-HELLO"


def _seq_duplicates(ctx: Context) -> str:
    p = ctx.session()
    p.samples(2)
    c0 = p.counters()
    r = p.request("reset")
    i0 = len(p.statuses)
    data, _ = p.make("reset", seq=r.ack_seq)                       # a duplicate of the RESET just answered
    p.send(data)
    data, _ = p.make("estop", seq=(r.ack_seq - 5) & _U32)          # an old ESTOP: must not stop anything
    p.send(data)
    fence = p.query()
    p.samples(2)
    answered = [st for st in p.status_after(i0) if st is not fence]
    expect(not answered, lambda: f"a duplicate or an old request was answered: {answered[0]}")
    expect(not p.last().status & Status.ESTOP and p.last().state == TargetState.DISABLED,
           lambda: "an old ESTOP was acted upon")
    # an old DISABLE after a newer ENABLE is dropped
    ack = p.request("enable")
    expect(ack.state == TargetState.ENABLED, lambda: f"ENABLE answered state {ack.state}")
    data, _ = p.make("disable", seq=(ack.ack_seq - 1) & _U32)
    i0 = len(p.statuses)
    p.send(data)
    ms = p.samples(4, on_meas=lambda m: p.command(m.sample, m.demand))
    expect(all(m.state == TargetState.ENABLED for m in ms[1:]) and not p.status_after(i0),
           lambda: "an old DISABLE after a newer ENABLE took effect")
    c1 = p.counters()
    expect(c1["duplicate_or_old"] - c0["duplicate_or_old"] == 3,
           lambda: f"duplicate_or_old went {c0['duplicate_or_old']} -> {c1['duplicate_or_old']}, 3 dropped")
    p.request("disable")
    p.bye()
    return "a duplicate RESET, an old ESTOP, an old DISABLE: dropped, counted"


def _seq_wrap(ctx: Context) -> str:
    p = ctx.probe(seq=_U32 - 7)
    p.hello()
    before = (p.seq - 100) & _U32                    # older than the HELLO by more than the window
    for _ in range(12):                              # across 0xFFFFFFFF -> 0
        st = p.request("reset")
        expect(st.result == Result.OK, lambda: f"RESET seq {st.ack_seq} answered {Result(st.result).name}")
    expect(p.seq < 100, lambda: "the probe did not cross the wrap")
    i0 = len(p.statuses)
    data, _ = p.make("reset", seq=before)           # older, from before the wrap
    p.send(data)
    p.query()
    expect(not p.answers_to(before, i0), lambda: f"seq {before} (before the wrap) was taken as newer than {p.seq - 1}")
    p.bye()
    return f"12 requests from seq {_U32 - 7} across the wrap answered; the old one dropped"


def _seq_jump(ctx: Context) -> str:
    p = ctx.session()
    p.samples(2)
    c0 = p.counters()
    # every seq the probe sent was new, and the target handles datagrams in order: its highest is ours
    i0 = len(p.statuses)
    far = (p.seq - 1 + P.MAX_SEQ_JUMP + 1) & _U32
    p.send_request("reset", seq=far)
    st = p.request("reset")                         # the host's next seq: still newer (a fence, too)
    expect(not p.answers_to(far, i0), lambda: f"a request {P.MAX_SEQ_JUMP + 1} ahead was answered (R13: dropped)")
    expect(st.result == Result.OK, lambda: "the request after the far jump was not answered OK")
    edge = (p.seq - 1 + P.MAX_SEQ_JUMP) & _U32
    i1 = len(p.statuses)
    p.send_request("reset", seq=edge)               # a jump of exactly 2**16: accepted (sent once)
    expect(p.pump(ctx.opt.timeout_s, lambda: bool(p.answers_to(edge, i1))),
           lambda: f"a request {P.MAX_SEQ_JUMP} ahead was not answered (R13: accepted)")
    p.seq = (edge + 1) & _U32
    c1 = p.answers_to(edge, i1)[0].counter_dict()
    expect(c1["duplicate_or_old"] - c0["duplicate_or_old"] == 1,
           lambda: f"duplicate_or_old went "
                   f"{c0['duplicate_or_old']} -> {c1['duplicate_or_old']}, one far jump")
    ack, final = p.bye()
    expect(final is not None, lambda: "no last STATUS after BYE")
    return f"+{P.MAX_SEQ_JUMP + 1} dropped and counted, the window kept; +{P.MAX_SEQ_JUMP} accepted"


def _foreign(ctx: Context) -> str:
    for attempt in range(3):
        a, ack, m0 = ctx.enabled()
        b = ctx.probe()
        c0 = a.counters()
        sent = {"n": 0}
        target = [x + 0.5 * ctx.step() for x in m0.demand]

        def answer(m):
            a.command(m.sample, m.demand)
            if sent["n"] < 5:                               # B: commands of A's session from elsewhere
                b.send(b.make("command", m.sample, target, True, sid=a.sid)[0])
                a.send(a.make("command", m.sample, target, True, sid=(a.sid ^ 1) or 2)[0])   # another id
                sent["n"] += 1
        ms = a.samples(12, on_meas=answer)
        for kind in ("estop", "disable"):
            b.send(b.make(kind, sid=a.sid)[0])
            a.send(a.make(kind, sid=(a.sid ^ 1) or 2)[0])
        ms += a.samples(5, on_meas=lambda m: a.command(m.sample, m.demand))
        c1 = a.counters()                                   # (a fence: everything sent before is handled)
        ms += [m for _, m in a.meas if m.sample > ms[-1].sample]
        if any(m.status & Status.WATCHDOG for m in ms):
            a.bye()                                         # the probe itself stalled: again
            continue
        moved = [m.sample for m in ms if any(abs(x - y) > 1e-12 for x, y in zip(m.demand, m0.demand))]
        expect(not moved, lambda: f"a foreign COMMAND was applied (MEASUREMENT {moved[:1]})")
        acted = [m.sample for m in ms if m.status & Status.ESTOP or m.state != TargetState.ENABLED]
        expect(not acted, lambda: f"a foreign ESTOP or DISABLE was acted upon at sample {acted[0]} (R17: no e-stop "
                                  f"from outside the session)")
        expect(not b.packets and not [x for _, _, x in a.packets if getattr(x, "session", a.sid) != a.sid],
               lambda: "a foreign packet was answered")
        expect(c1["foreign"] - c0["foreign"] == 14,
               lambda: f"foreign went {c0['foreign']} -> {c1['foreign']}, 14 sent")
        a.request("disable")
        a.bye()
        return "14 foreign packets (commands, ESTOP, DISABLE): dropped, counted, unanswered"
    raise CheckFailed("the host could not keep its commands going (a watchdog trip in 3 attempts)")


def _session_timeout(ctx: Context) -> str:
    T = ctx.info.session_timeout_ns * 1e-9
    a = ctx.session()
    a.pump(0.4 * T)
    a.request("reset")                               # a valid packet: the timeout starts again
    t_last = time.perf_counter()
    a.pump(0.8 * T)                                  # 1.2 T after the HELLO, 0.8 T after the RESET
    b = ctx.probe()
    b.send(b.make("hello")[0])
    b.pump(ctx.opt.timeout_s, lambda: bool(b.statuses) or bool(b.hello_acks))
    expect(not b.hello_acks, lambda: f"the session ended {0.8 * T:.2f} s after its last valid packet "
                                     f"(session_timeout_ns says {T:g} s): a valid packet must restart the timeout")
    expect(b.statuses and b.statuses[0][1].result == Result.BUSY, lambda: "no BUSY while the session is open")
    a.pump(max(0.0, t_last + T - time.perf_counter()))
    c = ctx.probe()
    try:
        c.hello(seconds=0.1 * T + 1.0)               # asked again while BUSY
    except CheckFailed as e:
        raise CheckFailed(f"the session did not end {T:g} s (+ {0.1 * T + 1:.1f} s) after its last valid "
                          f"packet with the drive off: {e}") from None
    late = (time.perf_counter() - t_last) - T
    a.open = False
    a.pump(0.05)                                     # what was on its way when c's session opened
    n0 = len(a.packets)
    a.pump(0.05)
    expect(len(a.packets) == n0, lambda: "the timed-out session went on sending after a new one was opened")
    c.bye()
    return f"BUSY 0.8 T after the last packet, free {late * 1e3:.0f} ms after T = {T:g} s of silence"


def _enable(ctx: Context) -> str:
    p = ctx.session()
    p.samples(3)
    ack = p.request("enable")
    bad = []
    if (ack.ack_type, ack.result, ack.state) != (MsgType.ENABLE, Result.OK, TargetState.ENABLED):
        bad.append(f"ack {MsgType(ack.ack_type).name}/{Result(ack.result).name}/state {ack.state}")
    e = ack.sample
    m = p.wait_sample(e + 2, on_meas=lambda m: None)
    before, at, after = p.by_sample(e - 1), p.by_sample(e), p.by_sample(e + 1)
    if before is None or before.state != TargetState.DISABLED:
        bad.append(f"sample {e - 1} (before the ack's sample {e}) does not show DISABLED")
    if at is None or at.state != TargetState.ENABLED or not at.status & Status.ENABLED:
        bad.append(f"the ack's sample {e} does not show ENABLED")
    expect(not bad, lambda: "; ".join(bad))
    # R21: demand := the position measured at e, held; to tell it from the hold position (0), the rig is
    # first moved away from 0 and stopped there (ESTOP: the drive off at once), then enabled again
    d = [0.3 * ctx.span() if math.isfinite(ctx.span()) else 0.01] * ctx.n
    _walk(p, ctx, d)
    for _ in range(3):
        p.send_request("estop")
    p.samples(5)
    p.request("disable")
    p.request("reset")
    p.samples(3)
    ack = p.request("enable")
    e = ack.sample
    p.wait_sample(e + 2, on_meas=lambda m: None)
    at, after = p.by_sample(e), p.by_sample(e + 1)
    expect(at is not None and after is not None, lambda: f"MEASUREMENTs {e}, {e + 1} missing")
    expect(list(at.demand) == list(at.position) and list(after.demand) == list(at.position),
           lambda: f"after ENABLE the demand is {list(at.demand)} then {list(after.demand)}, the position measured at "
                   f"sample {e} is {list(at.position)} (R21: demand := measured position, held)")
    again = p.request("enable")
    expect(again.result == Result.OK and again.state == TargetState.ENABLED, lambda: "ENABLE while ENABLED was not OK")
    p.request("disable")
    p.bye()
    return f"ENABLED from the ack's sample; demand := measured position {at.position[0]:.4g} m, held"


def _walk(p: Probe, ctx: Context, target: list, step: float | None = None) -> P.MeasurementMsg:
    """Answer each sample, moving the commanded demand towards ``target`` by ``step`` per sample, until
    a MEASUREMENT reports it; then that MEASUREMENT."""
    step = ctx.step() if step is None else step
    cur = {"d": None}

    def answer(m):
        if cur["d"] is None:
            cur["d"] = list(m.demand)
        cur["d"] = [c + max(-step, min(step, t - c)) for c, t in zip(cur["d"], target)]
        p.command(m.sample, cur["d"])
    n_max = int(max(abs(t - x) for t, x in zip(target, p.last().demand)) / step) + 20 if p.meas else 1000
    ok = p.pump(ctx.opt.timeout_s + n_max * ctx.dt * 2,
                lambda: p.meas and all(abs(a - b) < 1e-12 for a, b in zip(p.last().demand, target)), answer)
    expect(ok, lambda: f"the demand never reached {target} (reported {list(p.last().demand)})")
    return p.last()


def _enable_states(ctx: Context) -> str:
    p, ack, m = ctx.enabled()
    rampy = p.request("disable", ramp_ns=min(50 * ctx.dt_ns, int(ctx.opt.ramp_max_s * 1e9)))
    expect(rampy.state == TargetState.RAMPING, lambda: f"DISABLE in ENABLED answered state {rampy.state}")
    st = p.request("enable")
    expect(st.result == Result.BAD_STATE and st.state == TargetState.RAMPING,
           lambda: f"ENABLE while RAMPING answered {Result(st.result).name}, state {st.state} (R21: BAD_STATE)")
    for _ in range(3):
        p.send_request("estop")
    p.samples(3)
    st = p.request("enable")
    expect(st.result == Result.BAD_STATE and st.state == TargetState.TRIPPED,
           lambda: f"ENABLE while TRIPPED answered {Result(st.result).name}, state {st.state} (R21: BAD_STATE)")
    expect(st.reason, lambda: "BAD_STATE without a reason")
    p.bye()
    return f"BAD_STATE while RAMPING and TRIPPED ({st.reason!r})"


def _ramp_rows(p: Probe, k0: int, n_expect: int, ctx: Context, on_meas=None) -> list[P.MeasurementMsg]:
    """The MEASUREMENTs from ``k0`` until the first one without RAMPING (at most ``n_expect`` + ramp_max later)."""
    limit = n_expect + int(ctx.opt.ramp_max_s / ctx.dt) + 50
    ok = p.pump(ctx.opt.timeout_s + limit * ctx.dt * 1.5,
                lambda: p.meas and p.last().sample >= k0 and p.last().state != TargetState.RAMPING, on_meas)
    rows = [m for _, m in p.meas if m.sample >= k0]
    expect(ok, lambda: f"still RAMPING {len(rows)} samples after the ramp began ({n_expect} expected)")
    return rows


def _disable_ramp(ctx: Context) -> str:
    p, ack, m = ctx.enabled()
    d = [0.3 * ctx.span() if math.isfinite(ctx.span()) else 0.01] * ctx.n
    _walk(p, ctx, d)
    T = 20 * ctx.dt_ns
    st = p.request("disable", ramp_ns=T)
    expect((st.result, st.state) == (Result.OK, TargetState.RAMPING),
           lambda: f"DISABLE in ENABLED answered {Result(st.result).name}, state {st.state}")
    k0 = st.sample
    m0 = p.wait_sample(k0)
    d0 = list(m0.demand)
    n = ctx.ramp_samples(T, d0)
    rows = _ramp_rows(p, k0, n, ctx)
    ramping = [m for m in rows if m.state == TargetState.RAMPING]
    end = rows[-1]
    expect(len(ramping) == n and ramping[0].sample == k0 and end.sample == k0 + n,
           lambda: f"{len(ramping)} MEASUREMENTs RAMPING from sample {ramping[0].sample if ramping else '-'}, "
                   f"DISABLED at {end.sample}; R26: {n} from {k0}, DISABLED at {k0 + n}")
    expect(all(m.status & Status.ENABLED for m in ramping) and not end.status & Status.ENABLED
           and end.state == TargetState.DISABLED, lambda: "the ENABLED flag or the end state is wrong")
    want = [[x * (1 - (i + 1) / n) for x in d0] for i in range(n)]
    got = [list(m.demand) for m in rows[1:n + 1]]
    off = [i for i, (g, w) in enumerate(zip(got, want)) if any(abs(a - b) > 1e-9 for a, b in zip(g, w))]
    expect(not off, lambda: f"ramp step {off[0] + 1} of {n}: demand {got[off[0]]}, R26 says {want[off[0]]}")
    ends = [s for _, s, _ in p.statuses if s.ack_type == 0 and s.state == TargetState.DISABLED]
    expect(ends and ends[-1].sample == k0 + n, lambda: f"no unsolicited STATUS announcing DISABLED at sample {k0 + n}")
    again = p.request("disable")
    expect(again.result == Result.OK and again.state == TargetState.DISABLED,
           lambda: "DISABLE while DISABLED was not OK")
    p.bye()
    return f"{n} samples RAMPING from {d0[0] * 1e3:.3g} mm, linear, DISABLED at k0 + {n}"


def _ramp_rate(ctx: Context) -> str:
    p, ack, m = ctx.enabled()
    rate = min(ctx.info.demand_rate_max)
    if not math.isfinite(rate):
        p.bye()
        return "demand_rate_max is +inf: no rate limit to keep"
    span = ctx.span()
    d = [min(0.45 * span, 4.2 * rate * ctx.dt)] * ctx.n
    _walk(p, ctx, d)
    st = p.request("disable", ramp_ns=1)                 # "in one step"
    k0 = st.sample
    d0 = list(p.wait_sample(k0).demand)
    n = ctx.ramp_samples(1, d0)
    rows = _ramp_rows(p, k0, n, ctx)
    dem = [list(m.demand) for m in rows]
    steps = [max(abs(a - b) for a, b in zip(x, y)) for x, y in zip(dem, dem[1:])]
    expect(max(steps) <= rate * ctx.dt * (1 + 1e-9),
           lambda: f"a ramp step of {max(steps) * 1e3:.4g} mm, "
                   f"above demand_rate_max x dt = {rate * ctx.dt * 1e3:.4g} mm (R26)")
    ramping = [m for m in rows if m.state == TargetState.RAMPING]
    expect(len(ramping) == n, lambda: f"{len(ramping)} samples RAMPING, R26 says {n}")
    p.bye()
    return f"DISABLE with ramp_ns = 1 from {d0[0] * 1e3:.3g} mm: {n} steps within {rate:g} m/s"


def _stall(p: Probe, k_from: int, k_to: int, w: int) -> int | None:
    """The first sample of a run of ``w`` samples in ``[k_from, k_to]`` without a new echo (the host
    itself sent nothing the target read for a watchdog time: a check that needs a live host can say
    nothing then), or None."""
    run, prev = 0, None
    for _, m in p.meas:
        if not k_from <= m.sample <= k_to:
            continue
        key = (m.echo_seq, m.echo_t_ns)
        run = run + 1 if key == prev else 0
        prev = key
        if run >= w:
            return m.sample - w
    return None


def _ramp_clamp(ctx: Context) -> str:
    for attempt in range(3):
        p, ack, m = ctx.enabled()
        keep = lambda m: p.command(m.sample, m.demand, enable=False)      # noqa: E731 - a live host
        p.samples(3, on_meas=keep)
        st = p.request("disable", ramp_ns=P.U64)
        k0 = st.sample
        d0 = list(p.wait_sample(k0, on_meas=keep).demand)
        n = ctx.ramp_samples(P.U64, d0)
        rows = _ramp_rows(p, k0, n, ctx, on_meas=keep)
        ramping = sum(m.state == TargetState.RAMPING for m in rows)
        if ramping < n and _stall(p, k0, rows[-1].sample, ctx.wd) is not None:
            p.bye()                                  # the probe stalled: the cut of R27 was right; again
            continue
        expect(ramping == n, lambda: f"DISABLE with ramp_ns = 2**64 - 1: {ramping} samples RAMPING, R26 says {n} "
                                     f"(clamped to ramp_max = {ctx.opt.ramp_max_s:g} s)")
        p.bye()
        return f"ramp_ns = 2**64 - 1 clamped to {n} samples ({ctx.opt.ramp_max_s:g} s)"
    raise CheckFailed("the host could not keep a command per sample going for the whole ramp (3 attempts)")


def _ramp_watchdog(ctx: Context) -> str:
    p, ack, m = ctx.enabled()
    p.samples(3, on_meas=lambda m: p.command(m.sample, m.demand))
    st = p.request("disable", ramp_ns=P.U64)
    k0 = st.sample
    d0 = list(p.wait_sample(k0).demand)
    w = ctx.wd
    n_def = ctx.ramp_samples(0, d0)
    n_max = ctx.ramp_samples(P.U64, d0)
    if n_max <= w + n_def:
        p.bye()
        return f"ramp_max ({n_max} samples) <= watchdog + default ramp ({w} + {n_def}): nothing to cut"
    rows = _ramp_rows(p, k0, n_max, ctx)
    end = rows[-1].sample
    # the default ramp from the demand at the cut; d0 near 0, so its length is the default time
    expect(end == k0 + w + n_def,
           lambda: f"a silent host: the drive went off at sample k0 + {end - k0}; R27: the long "
                   f"ramp is cut after the watchdog ({w}) to the default ({n_def}): k0 + {w + n_def}")
    cut = [s for _, s, _ in p.statuses if s.ack_type == 0 and s.trip == Trip.NONE and s.sample == k0 + w]
    expect(cut, lambda: f"no unsolicited STATUS (trip 0) announcing the cut at sample {k0 + w}")
    p.bye()
    return f"silent host: cut at k0 + {w}, off at k0 + {w + n_def} ({cut[0].reason!r})"


def _reset(ctx: Context) -> str:
    p = ctx.session()
    p.samples(2)
    st = p.request("reset")
    expect((st.result, st.state) == (Result.OK, TargetState.DISABLED),
           lambda: f"RESET in DISABLED: "
                   f"{Result(st.result).name}, state {st.state}")
    p.request("enable")
    p.samples(2, on_meas=lambda m: p.command(m.sample, m.demand))
    st = p.request("reset")
    expect(st.result == Result.BAD_STATE and st.state == TargetState.ENABLED,
           lambda: f"RESET in ENABLED: {Result(st.result).name}, state {st.state} (R23: BAD_STATE)")
    p.request("disable", ramp_ns=min(50 * ctx.dt_ns, int(ctx.opt.ramp_max_s * 1e9)))
    st = p.request("reset")
    expect(st.result == Result.BAD_STATE and st.state == TargetState.RAMPING,
           lambda: f"RESET in RAMPING: {Result(st.result).name}, state {st.state} (R23: BAD_STATE)")
    for _ in range(3):
        p.send_request("estop")
    p.samples(3)
    st = p.request("reset")
    expect((st.result, st.state, st.trip) == (Result.OK, TargetState.DISABLED, Trip.NONE)
           and not st.status & P.TRIP_FLAGS, lambda: f"RESET in TRIPPED (cause gone): {Result(st.result).name}, "
                                                     f"state {st.state}, trip {st.trip}, status 0x{st.status:x}")
    m = p.wait_sample(st.sample)
    expect(m.state == TargetState.DISABLED and not m.status & P.TRIP_FLAGS,
           lambda: f"MEASUREMENT {st.sample} after RESET: state {m.state}, status 0x{m.status:x}")
    p.bye()
    return "OK in DISABLED and TRIPPED (cleared), BAD_STATE in ENABLED and RAMPING"


def _bye(ctx: Context) -> str:
    p = ctx.session()
    p.samples(3)
    ack, final = p.bye()
    bad = []
    if (ack.ack_type, ack.result) != (MsgType.BYE, Result.OK):
        bad.append(f"the acknowledgement is {MsgType(ack.ack_type).name}/{Result(ack.result).name}")
    if final is None:
        last = [s for _, s, _ in p.statuses if s.ack_type == MsgType.BYE]
        bad.append("no last STATUS (state IDLE, 'session over')" + (
            f"; the last BYE STATUS says state {last[-1].state}, reason {last[-1].reason!r}" if last else ""))
    elif (final.ack_seq, final.result, final.state, final.reason) != (ack.ack_seq, Result.OK, TargetState.IDLE,
                                                                       "session over"):
        bad.append(f"the last STATUS: ack_seq {final.ack_seq} (the BYE's: {ack.ack_seq}), result {final.result}, "
                   f"state {final.state}, reason {final.reason!r}; R24: the BYE's seq, OK, IDLE (0), 'session over'")
    expect(not bad, lambda: "; ".join(bad) + " (R24)")
    n0 = len(p.packets)
    p.send_request("bye")                            # after the end: foreign, no answer
    p.open = False
    q = ctx.session()                                # (a fence: the target has handled that BYE)
    q.bye()
    p.pump(0.02)
    expect(len(p.packets) == n0, lambda: f"{len(p.packets) - n0} packets after the session's last STATUS "
                                         f"(a BYE after the end must get no answer)")
    return "acknowledged, last STATUS (IDLE, 'session over', counters), then silence"


def _bye_enabled(ctx: Context) -> str:
    p, ack, m = ctx.enabled()
    p.samples(3, on_meas=lambda m: p.command(m.sample, m.demand))
    ack, final = p.bye(seconds=ctx.opt.timeout_s + ctx.info.ramp_ns * 1e-9)
    expect(ack.state == TargetState.RAMPING, lambda: f"BYE while ENABLED acknowledged with state {ack.state}, "
                                                     f"R24 says RAMPING")
    expect(final is not None, lambda: "no last STATUS (state IDLE) after the ramp")
    rows = [m for _, m in p.meas if m.sample >= ack.sample]
    ramping = sum(m.state == TargetState.RAMPING for m in rows)
    n = ctx.ramp_samples(0, rows[0].demand)
    expect(ramping == n, lambda: f"{ramping} samples RAMPING after BYE, R26 says {n} (the default ramp)")
    last_meas = max(i for i, (_, _, x) in enumerate(p.packets) if getattr(x, "msg_type", 0) == MsgType.MEASUREMENT)
    last_final = max(i for i, (_, _, x) in enumerate(p.packets) if x is final)
    expect(last_meas < last_final, lambda: "a MEASUREMENT came after the last STATUS")
    p.open = False
    return f"RAMPING {n} samples, then the last STATUS"


def _estop(ctx: Context) -> str:
    p, ack, m = ctx.enabled()
    p.samples(3, on_meas=lambda m: p.command(m.sample, m.demand))
    i0 = len(p.statuses)
    st = p.request("estop")
    expect((st.result, st.state) == (Result.OK, TargetState.TRIPPED) and st.status & Status.ESTOP,
           lambda: f"ESTOP: {Result(st.result).name}, state {st.state}, status 0x{st.status:x}")
    trips = p.status_after(i0, lambda s: s.ack_type == 0 and s.trip == Trip.ESTOP)
    expect(trips, lambda: "no unsolicited STATUS announcing the ESTOP trip")
    ms = [p.wait_sample(st.sample + i) for i in range(3)]
    expect(all(x.state == TargetState.TRIPPED and x.status & Status.ESTOP and not x.status & Status.ENABLED
               for x in ms), lambda: f"after ESTOP (from sample {st.sample}): states {[x.state for x in ms]}: "
                                     f"R33 says TRIPPED at once, no ramp")
    ramp = [x.sample for _, x in p.meas if x.state == TargetState.RAMPING]
    expect(not ramp, lambda: f"RAMPING after an ESTOP (sample {ramp[:1]})")
    i0 = len(p.statuses)
    again = p.request("estop")
    expect(again.result == Result.OK, lambda: "a second ESTOP was not OK")
    p.bye()
    q = ctx.session()
    st = q.request("estop")
    expect(st.state == TargetState.TRIPPED, lambda: f"ESTOP while DISABLED: state {st.state}")
    q.bye()
    return "TRIPPED at once (no ramp), ESTOP latched, idempotent, also from DISABLED"


def _first_echo(p: Probe, seq: int) -> int | None:
    """The first sample whose MEASUREMENT echoes the command with ``seq``: it arrived before that sample
    (and after the one before)."""
    for _, m in p.meas:
        if m.echo_seq == seq:
            return m.sample
    return None


def _clip(ctx: Context) -> str:
    span = min(ctx.info.position_max)
    if not math.isfinite(span):
        return "position_max is +inf: nothing to clip"
    p, ack, m = ctx.enabled()
    step = ctx.step()
    near = [x - 0.5 * step for x in ctx.info.position_max]
    _walk(p, ctx, near)
    box = {}

    def answer(m):
        if "beyond" not in box:                     # beyond the limit, within the rate: clipped
            box["beyond"] = p.command(m.sample, [x + 0.4 * step for x in ctx.info.position_max])
        elif "back" not in box and len(p.meas) and _first_echo(p, box["beyond"]) is not None \
                and m.sample >= _first_echo(p, box["beyond"]) + 2:
            box["back"] = p.command(m.sample, near)
    p.pump(ctx.opt.timeout_s, lambda: "back" in box and (f := _first_echo(p, box["back"])) is not None
           and p.last().sample >= f + 1, answer)
    f, g = _first_echo(p, box.get("beyond", -1)), _first_echo(p, box.get("back", -1))
    expect(f is not None and g is not None, lambda: "the commands were not echoed")
    before, clipped, back = p.by_sample(f), p.by_sample(f + 1), p.by_sample(g + 1)
    expect(list(clipped.demand) == list(ctx.info.position_max),
           lambda: f"MEASUREMENT {f + 1} reports demand {list(clipped.demand)}, the clip to position_max says "
                   f"{list(ctx.info.position_max)} (R31)")
    expect(clipped.status & Status.DEMAND_SATURATED and not before.status & Status.DEMAND_SATURATED
           and not back.status & Status.DEMAND_SATURATED and clipped.state == TargetState.ENABLED,
           lambda: f"DEMAND_SATURATED: {bool(before.status & Status.DEMAND_SATURATED)} on {f} (before), "
                   f"{bool(clipped.status & Status.DEMAND_SATURATED)} on {f + 1} (the clipped demand), "
                   f"{bool(back.status & Status.DEMAND_SATURATED)} on {g + 1} (back within); R31: on the "
                   f"MEASUREMENT reporting the clipped demand only")
    p.request("disable")
    p.bye()
    return f"clipped to {[float(x) for x in ctx.info.position_max]} m, DEMAND_SATURATED on its MEASUREMENT only"


def _bad_command(ctx: Context, demand_of) -> tuple[Probe, int, list, int]:
    """Enable, send one COMMAND with ``demand_of(m)``, then stay silent; (probe, its first echo, the demand
    before, index of :attr:`Probe.statuses` before it)."""
    p, ack, m0 = ctx.enabled()
    box = {}
    i0 = len(p.statuses)

    def answer(m):
        if "seq" not in box:
            box["d"] = list(m.demand)
            box["seq"] = p.command(m.sample, demand_of(m))
    p.pump(ctx.opt.timeout_s, lambda: "seq" in box and (f := _first_echo(p, box["seq"])) is not None
           and p.last().sample >= f + 2, answer)
    f = _first_echo(p, box.get("seq", -1))
    expect(f is not None, lambda: "the COMMAND was not echoed")
    return p, f, box["d"], i0


def _demand_rate(ctx: Context) -> str:
    rate = min(ctx.info.demand_rate_max)
    span = ctx.span()
    if not math.isfinite(rate) or 1.5 * rate * ctx.dt > 0.9 * span:
        return "the rate limit cannot be exceeded within the position limits"
    p, f, d, i0 = _bad_command(ctx, lambda m: [x + 1.5 * rate * ctx.dt for x in m.demand])
    r = p.by_sample(f + 1)
    expect(r.status & Status.VELOCITY_LIMIT and r.state == TargetState.RAMPING,
           lambda: f"a step of 1.5 x demand_rate_max x dt read before sample {f}: MEASUREMENT {f + 1} state "
                   f"{r.state}, status 0x{r.status:x}; R31: DEMAND_RATE trip, RAMPING")
    expect(list(r.demand) == d, lambda: f"the demand that tripped was applied: {list(r.demand)}, before {d}")
    trips = p.status_after(i0, lambda s: s.ack_type == 0 and s.trip == Trip.DEMAND_RATE)
    expect(trips, lambda: "no unsolicited STATUS with trip DEMAND_RATE")
    p.pump(ctx.opt.timeout_s + ctx.opt.ramp_max_s, lambda: p.last().state == TargetState.TRIPPED)
    expect(p.last().state == TargetState.TRIPPED, lambda: "the trip's ramp did not end in TRIPPED")
    p.bye()
    return f"DEMAND_RATE trip, not applied, ramp to TRIPPED ({trips[0].reason!r})"


def _non_finite(ctx: Context) -> str:
    p, f, d, i0 = _bad_command(ctx, lambda m: [math.nan] * ctx.n)
    r = p.by_sample(f + 1)
    expect(r.status & Status.FAULT and r.state in (TargetState.RAMPING, TargetState.TRIPPED),
           lambda: f"a NaN demand: MEASUREMENT {f + 1} state {r.state}, status 0x{r.status:x}; R31: FAULT trip")
    expect(all(math.isfinite(x) for x in r.demand) and list(r.demand) == d,
           lambda: f"the NaN demand was applied: {list(r.demand)}")
    expect(p.status_after(i0, lambda s: s.ack_type == 0 and s.trip == Trip.FAULT),
           lambda: "no STATUS with trip FAULT")
    p.bye()
    return "FAULT trip, the demand held"


def _watchdog_trip(p: Probe, ctx: Context, answer_n: int = 8, enable_flag: bool = True) -> tuple[int, int]:
    """Answer ``answer_n`` samples, then stay silent: (c, k_trip), c the first sample echoing the last command."""
    box = {"n": 0, "seq": None}

    def answer(m):
        if box["n"] < answer_n:
            box["seq"] = p.command(m.sample, m.demand, enable=enable_flag)
            box["n"] += 1
    w = ctx.wd
    p.pump(ctx.opt.timeout_s + (answer_n + w) * ctx.dt * 3,
           lambda: p.meas and p.last().status & Status.WATCHDOG, answer)
    echo = [m.sample for _, m in p.meas if m.echo_seq == box["seq"]]
    trip = [m.sample for _, m in p.meas if m.status & Status.WATCHDOG]
    expect(echo, lambda: "the last command was never echoed")
    expect(trip, lambda: f"no WATCHDOG trip {w} samples after the last command")
    return echo[0], trip[0]


def _watchdog(ctx: Context) -> str:
    p, ack, m0 = ctx.enabled()
    i0 = len(p.statuses)
    c, k = _watchdog_trip(p, ctx)
    w = ctx.wd
    expect(k == c + w, lambda: f"the last command arrived before sample {c}: WATCHDOG at sample {k} = c + {k - c}; "
                               f"R29: c + W = c + {w} (counted in samples)")
    mt = p.by_sample(k)
    expect(mt.state == TargetState.RAMPING, lambda: f"at the trip the state is {mt.state}, R29: RAMPING (then TRIPPED)")
    st = p.status_after(i0, lambda s: s.ack_type == 0 and s.trip == Trip.WATCHDOG)
    expect(st and st[0].sample == k, lambda: f"the unsolicited WATCHDOG STATUS says sample "
                                             f"{st[0].sample if st else '-'}, the trip is at {k}")
    p.pump(ctx.opt.timeout_s, lambda: p.last().state == TargetState.TRIPPED)
    expect(p.last().state == TargetState.TRIPPED and p.last().status & Status.WATCHDOG,
           lambda: "the watchdog's ramp did not end in TRIPPED with WATCHDOG latched")
    p.bye()
    return f"WATCHDOG at c + {w} samples, RAMPING, then TRIPPED"


def _watchdog_feed(ctx: Context) -> str:
    w = ctx.wd
    for attempt in range(3):
        p, ack, m0 = ctx.enabled()
        ms = p.samples(3 * w, on_meas=lambda m: p.command(m.sample, [x + 0.3 * ctx.step() for x in m.demand],
                                                          enable=False))
        tripped = [m.sample for m in ms if m.status & P.TRIP_FLAGS]
        if tripped and _stall(p, ack.sample, tripped[0], w) is not None:
            p.bye()                                  # the probe itself stalled: again
            continue
        expect(not tripped, lambda: f"COMMANDs without the ENABLE flag, one per sample: a trip at sample "
                                    f"{tripped[:1]} (R29: they feed the watchdog)")
        moved = [m.sample for m in ms if any(abs(a - b) > 1e-12 for a, b in zip(m.demand, m0.demand))]
        expect(not moved, lambda: f"a COMMAND without the ENABLE flag moved the demand (sample {moved[:1]}; "
                                  f"R3: held)")
        p.bye()
        return f"{3 * w} samples of commands without the ENABLE flag: no trip, demand held"
    raise CheckFailed("the host could not keep a command per sample going (3 attempts)")


def _trip_announce(ctx: Context) -> str:
    p, ack, m0 = ctx.enabled()
    c, k = _watchdog_trip(p, ctx)
    p.pump(ctx.opt.timeout_s + ctx.opt.ramp_max_s, lambda: p.last().state == TargetState.TRIPPED)
    expect(p.last().state == TargetState.TRIPPED, lambda: "the watchdog's ramp did not end in TRIPPED")
    i0 = len(p.statuses)
    p.samples(45)
    idx = [n for _, s, n in p.statuses[i0:] if s.ack_type == 0 and s.trip == Trip.WATCHDOG]
    expect(len(idx) >= 3, lambda: f"{len(idx)} trip STATUS packets in 45 samples TRIPPED; R32: one every 10")
    gaps = [b - a for a, b in zip(idx, idx[1:])]
    expect(all(9 <= g <= 11 for g in gaps), lambda: f"the trip STATUS repeated after {gaps} MEASUREMENTs, R32: 10")
    p.request("disable")
    j0 = len(p.statuses)
    p.samples(35)
    more = p.status_after(j0, lambda s: s.ack_type == 0)
    expect(not more,
           lambda: f"{len(more)} trip STATUS packets after the host's request (R32: repeated until any request)")
    p.bye()
    return f"repeated every {gaps[0]} samples until the DISABLE"


def _command_timing(ctx: Context) -> str:
    for attempt in range(3):
        p, ack, m0 = ctx.enabled()
        step = 0.2 * ctx.step()
        dem: dict[int, list] = {}
        seqs: dict[int, int] = {}

        def answer(m):
            d = [x + step * ((m.sample % 5) - 2) * 0.25 for x in m0.demand]
            dem[m.sample] = d
            seqs[m.sample] = p.command(m.sample, d)
        ms = p.samples(60, on_meas=answer)
        # on time: read before the next sample, after the previous command (nothing else in its period)
        on_time = [j for j in dem if (r := p.by_sample(j + 1)) is not None and r.echo_seq == seqs[j]
                   and (q := p.by_sample(j)) is not None and q.echo_seq == seqs.get(j - 1)]
        if len(on_time) < 0.6 * len(dem):
            p.bye()                                  # the host was late (load): again
            continue
        wrong = [j for j in on_time if (r := p.by_sample(j + 2)) is not None and list(r.demand) != dem[j]]
        expect(not wrong, lambda: f"the answer to sample {wrong[0]} is not the demand of MEASUREMENT {wrong[0] + 2}: "
                                  f"{list(p.by_sample(wrong[0] + 2).demand)} != {dem[wrong[0]]} (R3: applied from "
                                  f"sample + 1, reported at sample + 2)")
        held = [m.sample for m in ms[2:] if m.status & Status.DEMAND_HELD and m.sample - 1 in on_time]
        expect(not held, lambda: f"DEMAND_HELD on sample {held[0]} although its command was on time")
        p.bye()
        return f"{len(on_time)} commands on time, each reported two samples later"
    raise CheckFailed("fewer than 60 % of the commands arrived before the next sample in 3 attempts "
                      "(is the host fast enough?)")


def _command_newest(ctx: Context) -> str:
    p, ack, m0 = ctx.enabled()
    step = 0.2 * ctx.step()
    plan: dict[int, list] = {}
    newer: dict[int, int] = {}
    single: dict[int, int] = {}

    def answer(m):
        j = m.sample
        if j % 4 == 0:                          # two answers to j: the newer (higher seq) wins
            p.command(j, [x + step for x in m0.demand])
            newer[j] = p.command(j, [x + 2 * step for x in m0.demand])
            plan[j] = [x + 2 * step for x in m0.demand]
        else:
            single[j] = p.command(j, m0.demand)
    p.samples(96, on_meas=answer)
    # only periods whose commands, and the one before, came on time (the host may be late under load)
    plan = {j: d for j, d in plan.items() if (r := p.by_sample(j + 1)) is not None and r.echo_seq == newer[j]
            and (q := p.by_sample(j)) is not None and q.echo_seq == single.get(j - 1)}
    wrong = [j for j in plan if (r := p.by_sample(j + 2)) is not None and list(r.demand) != plan[j]]
    expect(len(plan) >= 3, lambda: f"only {len(plan)} of 24 periods with two commands came on time (host too slow?)")
    expect(not wrong, lambda: f"after two commands in one period MEASUREMENT {wrong[0] + 2} reports "
                              f"{list(p.by_sample(wrong[0] + 2).demand)}, the newer said {plan[wrong[0]]} "
                              f"(R3: the newest by seq wins)")
    p.bye()
    return f"{len(plan)} periods with two commands: the newest by seq applied"


def _command_late(ctx: Context) -> str:
    p, ack, m0 = ctx.enabled()
    e = ack.sample
    box = {}
    d = [x + 0.5 * ctx.step() for x in m0.demand]

    def answer(m):
        if m.sample >= e + 2 and "seq" not in box:    # no answer to e, e + 1; now answer e: late
            box["seq"] = p.command(e, d)
    p.pump(ctx.opt.timeout_s, lambda: "seq" in box and (f := _first_echo(p, box["seq"])) is not None
           and p.last().sample >= f + 2, answer)
    f = _first_echo(p, box.get("seq", -1))
    expect(f is not None, lambda: "the late COMMAND was not echoed")
    before, at, after = p.by_sample(f - 1), p.by_sample(f), p.by_sample(f + 1)
    expect(at.commands_late == before.commands_late + 1,
           lambda: f"commands_late {before.commands_late} -> {at.commands_late} for a command answering sample {e} "
                   f"read before sample {f} (late: R3, table 9.1)")
    expect(list(after.demand) == d, lambda: f"the late command (the only one since ENABLE) was not applied as it is: "
                                            f"MEASUREMENT {f + 1} reports {list(after.demand)}, it said {d} (R3)")
    p.bye()
    return "counted late, applied as it is at the next sample"


def _slope_then(ctx: Context, p: Probe, base: list, step: float, H: int, after) -> tuple[int, list]:
    """``n = ctx.slope_n`` commands on a slope of ``step`` per sample from ``base``, the last on time and
    one before it taken; ``after(i, m, j1, d1)`` answers the samples that follow (i >= n) until
    i = n + H + 8. Five attempts, each from the demand the last left. Returns (j1, d1): the slope's
    last command."""
    n = ctx.slope_n
    for attempt in range(5):
        box = {"i": 0, "seqs": {}}

        def answer(m):
            i = box["i"]
            box["i"] += 1
            if i < n:
                box["j1"], box["d1"] = m.sample, [x + step * i for x in base]
                box["seqs"][m.sample] = p.command(m.sample, box["d1"])
            else:
                after(i, m, box["j1"], box["d1"])
        p.pump(ctx.opt.timeout_s + (n + H + 6) * ctx.dt * 3, lambda: box["i"] >= n + H + 8, answer)
        j1, d1 = box["j1"], box["d1"]
        # the last slope command on time, and one before it taken (the slope is the same per sample
        # between any two of them)
        r1, r0 = p.by_sample(j1 + 1), p.by_sample(j1)
        if (r1 is not None and r1.echo_seq == box["seqs"][j1] and r0 is not None
                and r0.echo_seq in box["seqs"].values()):
            return j1, d1
        base = list(p.last().demand)
    raise CheckFailed("the slope's last command did not come on time in 5 attempts (host too slow?)")


def _off_the_projection(p: Probe, j1: int, d1: list, step: float, n: int, H: int) -> list[str]:
    """The MEASUREMENTs j1 + 2 .. j1 + 1 + n whose demand is not the slope's projection, held after H."""
    bad = []
    for i in range(n):
        r = p.by_sample(j1 + 2 + i)
        want = [x + step * min(i, H) for x in d1]
        if r is None or any(abs(a - b) > 1e-12 for a, b in zip(r.demand, want)):
            bad.append(f"MEASUREMENT j1 + {2 + i}: {list(r.demand) if r else '-'}, want {want}")
    return bad


def _command_repeat(ctx: Context) -> str:
    H = ctx.horizon
    R = min(4, H - 1)
    if R < 1 or H + 3 >= ctx.wd:
        return f"horizon {H} samples: a repeat within it cannot be told from a projection"
    p, ack, m0 = ctx.enabled()
    step = 0.1 * ctx.step()

    n = ctx.slope_n

    def after(i, m, j1, d1):
        if i < n + R:                              # no new measurement at the host: it repeats its last
            p.command(j1, d1)
        elif i >= n + H + 2:
            p.command(m.sample, d1)
    j1, d1 = _slope_then(ctx, p, list(m0.demand), step, H, after)
    bad = _off_the_projection(p, j1, d1, step, R + 2, H)
    expect(not bad, lambda: f"{R} repeats of the command answering j1 = {j1}: " + "; ".join(bad[:2])
           + " (R3: a repeat is no new command, the projection goes on)")
    p.bye()
    return f"{R} repeats of the last command: the projection went on"


def _projection_reach(ctx: Context) -> str:
    rate = min(ctx.info.demand_rate_max)
    H = ctx.horizon
    if not math.isfinite(rate):
        return "no demand-rate limit: a projection has no reach to keep"
    if H < 4 or H + 6 >= ctx.wd:
        return f"horizon {H} samples: a late command 3 samples behind is not projected"
    m_step = rate * ctx.dt                         # the limit's step per sample [m]
    s = 0.3 * m_step                               # a legal step, but projected 3 samples ahead 1.2 x the limit
    if 0.5 * m_step >= 0.4 * ctx.span():
        return "the position limits are too close for a step of half the demand-rate limit"
    for attempt in range(5):
        p, ack, m0 = ctx.enabled()
        base = list(m0.demand)
        box = {"i": 0}

        def answer(m):
            i = box["i"]
            box["i"] += 1
            if i < 3:                              # flat, on time: j0 is the last of these
                box["j0"] = m.sample
                box["flat"] = p.command(m.sample, base)
            elif i == 6:                           # nothing for j0 + 1 .. j0 + 3; now the answer to j0 + 1
                box["late"] = p.command(box["j0"] + 1, [x + s for x in base])
            elif i > 6 and (box.get("seen") or m.echo_seq == box["late"]):
                box["seen"] = True                 # (after the late one is echoed: never in its period)
                p.command(m.sample, [x + s for x in base])
        p.pump(ctx.opt.timeout_s, lambda: "late" in box and (f := _first_echo(p, box["late"])) is not None
               and p.last().sample >= f + 3, answer)
        f = _first_echo(p, box.get("late", -1))
        f_flat = _first_echo(p, box.get("flat", -1))
        if f is None or f_flat is None or f - 1 - (box["j0"] + 1) < 3 or f_flat > box["j0"] + 1:
            p.bye()                                # the flat commands or the late one came off time: again
            continue
        ahead = f - 1 - (box["j0"] + 1)
        cur, got = p.by_sample(f), p.by_sample(f + 1)
        expect(got.state == TargetState.ENABLED,
               lambda: f"the projection of a legal step {ahead} samples ahead (x{1 + ahead} of it: "
                       f"{(1 + ahead) * 0.3:.1f} x the demand-rate limit) was applied and tripped the target "
                       f"(state {TargetState(got.state).name}; R4: at most half the limit's step per sample)")
        want = [c + 0.5 * m_step for c in cur.demand]
        expect(all(abs(a - b) <= 1e-9 * max(1.0, abs(b)) for a, b in zip(got.demand, want)),
               lambda: f"a projection {ahead} samples ahead moved the demand {list(cur.demand)} -> "
                       f"{list(got.demand)}; R4: by half the demand-rate limit's step, to {want}")
        p.request("disable")
        p.bye()
        return f"a late step projected {ahead} samples ahead moved the demand by half the limit's step"
    raise CheckFailed("the commands did not come at the times the check needs in 5 attempts, or the late "
                      "COMMAND was never echoed (host too slow?)")


def _late_beyond_horizon(ctx: Context) -> str:
    rate = min(ctx.info.demand_rate_max)
    H = ctx.horizon
    if not math.isfinite(rate):
        return "no demand-rate limit: a late command has no reach to keep"
    if H < 4 or H + 8 >= ctx.wd:
        return f"horizon {H} samples: too short to project past a sample, or the watchdog trips first"
    m_step = rate * ctx.dt                         # the limit's step per sample [m]
    s = min(0.45, 1.2 / (H - 1)) * m_step          # projected H samples, the late answer is (H - 1) s >= 1.2
    n = ctx.slope_n
    if (n + H) * s >= 0.8 * ctx.span():            # limit's steps behind: as it is, a trip
        return "the position limits are too close for the slope this check projects"
    late_of = {}

    def after(i, m, j1, d1):
        # silent until the target has projected H samples past j1 and held two, then the answer to j1 + 1
        if i == n:
            late_of.clear()                        # (a new attempt of the slope)
        if "late" not in late_of and m.sample >= j1 + H + 3:
            late_of["late"] = p.command(j1 + 1, [x + s for x in d1])
            late_of["want"] = [x + s for x in d1]
    for attempt in range(5):
        p, ack, m0 = ctx.enabled()
        j1, d1 = _slope_then(ctx, p, list(m0.demand), s, H, after)
        f = _first_echo(p, late_of.get("late", -1))
        if f is not None:
            p.pump(ctx.opt.timeout_s, lambda: p.last().sample >= f + 1)
        if f is None or f - 1 - (j1 + 1) <= H or p.by_sample(f + 1) is None:
            p.bye()                                # off time (the late one came early, or never): again
            continue
        cur, got = p.by_sample(f), p.by_sample(f + 1)
        reach = [0.5 * r * ctx.dt for r in ctx.info.demand_rate_max]
        want = [min(max(x, c - r), c + r) for x, c, r in zip(late_of["want"], cur.demand, reach)]
        ahead = f - 1 - (j1 + 1)
        expect(got.state == TargetState.ENABLED,
               lambda: f"a command {ahead} samples late, {H} of them projected past it, was applied as it is "
                       f"and tripped the target (state {TargetState(got.state).name}; R4: after a projection "
                       f"a command late beyond the horizon moves the demand by at most half the limit's step)")
        expect(all(abs(a - b) <= 1e-9 * max(1.0, abs(b)) for a, b in zip(got.demand, want)),
               lambda: f"a command {ahead} samples late after {H} projected moved the demand {list(cur.demand)} "
                       f"-> {list(got.demand)}; R4: within half the demand-rate limit's step, to {want}")
        p.request("disable")
        p.bye()
        return f"a command {ahead} samples late after {H} projected: within half the limit's step, no trip"
    raise CheckFailed("the commands did not come at the times the check needs in 5 attempts (host too slow?)")


def _command_no_enable(ctx: Context) -> str:
    for attempt in range(3):
        p, ack, m0 = ctx.enabled()
        step = 0.2 * ctx.step()
        box = {"i": 0}
        base = list(m0.demand)
        want = [x + step * 9 for x in base]

        def answer(m):
            # the last slope command, the one without the flag and the next each go out only once a
            # MEASUREMENT echoes the one before (the target read it before that sample): each is
            # then read in a period of its own, however late this host is (a loaded CI machine)
            i = box["i"]
            if i < 6:                              # a slope
                box["last"] = p.command(m.sample, [x + step * i for x in base])
            elif i == 6 and m.echo_seq == box["last"]:     # no ENABLE flag: held, the history cleared
                box["off"] = p.command(m.sample, [x - 5 * step for x in base], enable=False)
            elif i == 7 and m.echo_seq == box["off"]:      # one command with the flag: applied as it is
                box["one"] = p.command(m.sample, want)
            else:
                return                             # then none: with one command in the history, held
            box["i"] = i + 1
        p.pump(ctx.opt.timeout_s, lambda: "one" in box and (f := _first_echo(p, box["one"])) is not None
               and p.last().sample >= f + 2, answer)
        f_off, f_one = _first_echo(p, box.get("off", -1)), _first_echo(p, box.get("one", -1))
        f_last = _first_echo(p, box.get("last", -1))
        expect(f_one is not None, lambda: "the commands were not echoed")
        if f_off is None or f_off >= f_one or f_last is None or f_last >= f_off:
            p.bye()                                # two of them read in one period (a late host): again
            continue
        a, b = p.by_sample(f_off), p.by_sample(f_off + 1)
        expect(list(b.demand) == list(a.demand), lambda: f"a COMMAND without the ENABLE flag changed the demand: "
                                                         f"{list(a.demand)} -> {list(b.demand)} (R3: held)")
        one, then = p.by_sample(f_one + 1), p.by_sample(f_one + 2)
        expect(list(one.demand) == want, lambda: f"the command after it was not applied: {list(one.demand)} != {want}")
        expect(list(then.demand) == want, lambda: f"with one command since the history was cleared the demand was "
                                                  f"projected ({list(then.demand)}); R3, R4: held at {want}")
        p.request("disable")
        p.bye()
        return "held, history cleared: the next command applied, then held (no slope)"
    raise CheckFailed("the two commands were read in one period in 3 attempts (is the host fast enough?)")


def _projection(ctx: Context) -> str:
    H = ctx.horizon
    w = ctx.wd
    if H + 3 >= w:
        return f"horizon {H} samples >= watchdog {w}: cannot be seen without a trip"
    p, ack, m0 = ctx.enabled()
    step = 0.1 * ctx.step()
    n = ctx.slope_n

    def after(i, m, j1, d1):
        if i >= n + H + 2:
            p.command(m.sample, d1)
    j1, d1 = _slope_then(ctx, p, list(m0.demand), step, H, after)
    bad = _off_the_projection(p, j1, d1, step, H + 2, H)
    expect(not bad, lambda: f"horizon H = {H} samples: " + "; ".join(bad[:2]) + " (R4)")
    p.bye()
    return f"projected along the slope for H = {H} samples, then held"


def _command_future(ctx: Context) -> str:
    p, ack, m0 = ctx.enabled()
    c0 = p.counters()
    box = {}
    far_d = [x + 0.5 * ctx.step() for x in m0.demand]

    def answer(m):
        if "j" not in box:
            box["j"] = m.sample
            s = p.seq
            box["future"] = [p.command(m.sample + 5, far_d, seq=(s + 20) & _U32),
                             p.command(1 << 63, far_d, seq=(s + 21) & _U32)]
            box["ok"] = [p.command(m.sample, m0.demand)]   # seq s, s + 1, ...: lower than the invalid ones
        else:
            box["ok"].append(p.command(m.sample, m0.demand))
    ms = p.samples(8, on_meas=answer)
    expect(all(m.echo_seq not in box["future"] for m in ms), lambda: "a COMMAND from the future was echoed")
    expect(all(list(m.demand) == list(m0.demand) for m in ms), lambda: "a COMMAND from the future was applied")
    expect(any(m.echo_seq in box["ok"] for m in ms),
           lambda: "the valid COMMAND sent after them (a lower seq) was dropped: "
                   "the future ones took sequence numbers (R5)")
    c1 = p.counters()
    expect(c1["malformed"] - c0["malformed"] == 2 and c1["commands_received"] - c0["commands_received"] == 8,
           lambda: f"malformed {c0['malformed']} -> {c1['malformed']} (2 future commands), commands_received "
                   f"{c0['commands_received']} -> {c1['commands_received']} (8 valid)")
    p.bye()
    return "2 commands from the future: malformed, not applied, not echoed, no seq taken"


def _command_n(ctx: Context) -> str:
    n1 = ctx.n + 1 if ctx.n < P.MAX_IFACE else ctx.n - 1
    p, ack, m0 = ctx.enabled()
    c0 = p.counters()
    box = {}

    def answer(m):
        if "seq" not in box:
            box["seq"] = p.command(m.sample, [0.5 * ctx.step()] * n1)
        p.command(m.sample, m0.demand)
    ms = p.samples(5, on_meas=answer)
    c1 = p.counters()
    d = {k: c1[k] - c0[k] for k in c0}
    expect(d["malformed"] == 1 and d["commands_received"] == 5,
           lambda: f"a correctly sized COMMAND with n = {n1} (the session has {ctx.n}): malformed +{d['malformed']}, "
                   f"commands_received +{d['commands_received']} of the 5 valid (R8, table 9.1: malformed only)")
    expect(all(m.echo_seq != box["seq"] for m in ms), lambda: "the COMMAND with another n was echoed")
    p.bye()
    return f"n = {n1}: malformed only"


def _commands_disabled(ctx: Context) -> str:
    p = ctx.session()
    p.samples(2)
    c0 = p.counters()
    seqs = []
    far = [0.3 * ctx.span() if math.isfinite(ctx.span()) else 0.01] * ctx.n
    p.samples(6, on_meas=lambda m: seqs.append(p.command(m.sample, far)) if len(seqs) < 5 else None)
    p.pump(ctx.opt.timeout_s, lambda: p.last().echo_seq == seqs[-1])
    c1 = p.counters()
    expect(c1["commands_received"] - c0["commands_received"] == 5 and c1["samples_without_command"] ==
           c0["samples_without_command"],
           lambda: f"5 COMMANDs while DISABLED: commands_received "
                   f"{c0['commands_received']} -> {c1['commands_received']} (R25: counted)")
    echoed = {m.echo_seq for _, m in p.meas}
    expect(seqs[-1] in echoed, lambda: "COMMANDs while DISABLED were not echoed (R15, R25)")
    expect(all(m.state == TargetState.DISABLED and not m.status & Status.ENABLED for _, m in p.meas)
           and all(list(m.demand) != far for _, m in p.meas),
           lambda: "a COMMAND while DISABLED changed the state or the demand")
    p.bye()
    return "5 COMMANDs while DISABLED: counted, echoed, not applied"


def _new_command_before(p: Probe, k: int) -> bool | None:
    """Whether a valid COMMAND arrived after sample k - 1 and before sample k: the echo changed (every
    valid command is echoed, R15). None if either MEASUREMENT is missing."""
    a, b = p.by_sample(k - 1), p.by_sample(k)
    if a is None or b is None:
        return None
    return (a.echo_seq, a.echo_t_ns) != (b.echo_seq, b.echo_t_ns)


def _demand_held(ctx: Context) -> str:
    p, ack, m0 = ctx.enabled()
    e = ack.sample
    q0 = p.query()
    skip = set()

    def answer(m):
        j = m.sample
        if j >= e + 3 and (j - e) % 7 == 0:
            skip.add(j)                        # no answer to j: sample j + 1 is flagged
            return
        p.command(j, m0.demand)
    ms = p.samples(36, on_meas=answer)
    first = p.by_sample(e)
    expect(first is None or not first.status & Status.DEMAND_HELD, lambda: "the ENABLE's sample is flagged DEMAND_HELD")
    wrong = [m.sample for m in ms if m.sample > e and m.state == TargetState.ENABLED
             and _new_command_before(p, m.sample) is not None
             and bool(m.status & Status.DEMAND_HELD) != (not _new_command_before(p, m.sample))]
    expect(not wrong,
           lambda: f"sample {wrong[0]}: DEMAND_HELD "
                   f"{'set' if p.by_sample(wrong[0]).status & Status.DEMAND_HELD else 'clear'}, although a new "
                   f"command {'had' if _new_command_before(p, wrong[0]) else 'had not'} arrived (R28)" if wrong else "")
    flagged = {m.sample for m in ms if m.status & Status.DEMAND_HELD}
    expect(flagged, lambda: f"no sample flagged DEMAND_HELD although samples {sorted(skip)} were not answered")
    q1 = p.query()
    d = q1.counter_dict()["samples_without_command"] - q0.counter_dict()["samples_without_command"]
    between = [m.sample for _, m in p.meas if q0.sample <= m.sample < q1.sample and m.status & Status.DEMAND_HELD]
    expect(d == len(between), lambda: f"samples_without_command +{d} between samples {q0.sample} and {q1.sample}, "
                                      f"{len(between)} of them flagged DEMAND_HELD (R28, table 9.1)")
    p.request("disable")
    p.bye()
    return f"flagged exactly the {len(flagged)} samples without a new command"


def _counters(ctx: Context) -> str:
    a = ctx.session()
    b = ctx.probe()
    a.samples(3)
    want = dict.fromkeys(P.COUNTER_NAMES, 0)
    for _, data in _malformed_set(a, ctx)[:3]:
        a.send(data)
    want["malformed"] += 3
    r = a.request("reset")
    for _ in range(2):
        a.send(a.make("reset", seq=r.ack_seq)[0])        # duplicates
    a.send(a.make("reset", seq=(r.ack_seq - 200) & _U32)[0])   # old (the jump bound: seq-jump)
    want["duplicate_or_old"] += 3
    b.send(b.make("reset", sid=a.sid)[0])
    a.send(a.make("reset", sid=(a.sid ^ 1) or 2)[0])
    want["foreign"] += 2
    a.samples(2)
    a.request("enable")
    box = {"i": 0}
    answered: dict[int, int] = {}

    def answer(m):
        i = box["i"]
        box["i"] += 1
        if i in (5, 6):                                   # two samples unanswered
            return
        if i == 7:
            a.command(m.sample - 1, m.demand)             # late
            want["commands_late"] += 1
        answered[a.command(m.sample, m.demand)] = m.sample
    ms = a.samples(20, on_meas=answer)
    first_echo: dict[int, int] = {}
    for _, m in a.meas:
        first_echo.setdefault(m.echo_seq, m.sample)
    unknown = sum(1 for s in answered if s not in first_echo)
    want["commands_late"] += sum(1 for s, j in answered.items() if s in first_echo and first_echo[s] > j + 1)
    want["commands_received"] = a.sent_commands
    st = a.request("disable")
    a.wait_sample(st.sample + ctx.ramp_samples(0, a.last().demand) + 2)
    ack, final = a.bye()
    expect(final is not None, lambda: "no last STATUS")
    want["samples_without_command"] = sum(1 for _, m in a.meas if m.status & Status.DEMAND_HELD)
    got = final.counter_dict()
    diff = {k: (got[k], v) for k, v in want.items() if k not in ("overruns", "skipped_deadlines") and got[k] != v
            and not (k == "commands_late" and v <= got[k] <= v + unknown)}
    expect(not diff, lambda: f"final counters differ (got, expected): {diff} (R34, table 9.1)")
    seq = [s.counters for _, s, _ in a.statuses if s.session == a.sid]
    back = [(x, y) for x, y in zip(seq, seq[1:]) if any(b_ < a_ for a_, b_ in zip(x, y))]
    expect(not back, lambda: f"a counter went down within the session: {back[:1]}")
    return ", ".join(f"{k} {v}" for k, v in want.items() if k not in ("overruns", "skipped_deadlines"))


#: every check, in the order they run
CHECKS: tuple[Check, ...] = (
    Check("hello", "R20, R19", "7.1", "HELLO: HELLO_ACK fields, answered again, expectations accepted", _hello),
    Check("hello-refused", "R20, R11", "7.1, 4.8", "a mismatched HELLO is REFUSED (table 4.8), opens nothing",
          _hello_refused),
    Check("busy", "R16, R11", "6, 4.8", "one session at a time: BUSY to another address and another id", _busy),
    Check("watchdog-negotiation", "R29", "8.2", "HELLO_ACK watchdog: max(2, ceil(min(asked, own)/dt)) periods",
          _watchdog_negotiation),
    Check("wire-sizes", "R6, R10", "2, 3.2", "every packet of a session: the size of table 2.1, reserved 0",
          _wire_sizes),
    Check("wire-seq", "R14", "5.1", "the target's seq: 0 at HELLO_ACK, +1 per packet", _wire_seq),
    Check("wire-samples", "R15, R1", "5.2, 1", "samples 0, +1, t_sample = k dt, one MEASUREMENT per period",
          _wire_samples),
    Check("arrival", "R2", "1", "the dwell counts from the arrival: round trip below half a period", _arrival),
    Check("validation", "R8", "3.2", "malformed datagrams: dropped, counted, unanswered, change nothing",
          _validation),
    Check("version", "R9, R11", "3.2, 4.8", "an intact HELLO of version 2 gets VERSION, a corrupted one nothing",
          _version),
    Check("seq-duplicates", "R12", "5.1", "duplicates and old packets dropped and counted, never undo newer ones",
          _seq_duplicates),
    Check("seq-wrap", "R12", "5.1", "serial-number arithmetic across 0xFFFFFFFF -> 0", _seq_wrap),
    Check("seq-jump", "R13", "5.1", "a jump beyond 2**16 dropped, the window kept; 2**16 accepted", _seq_jump),
    Check("foreign", "R17", "6", "foreign packets dropped and counted; no ESTOP from outside", _foreign),
    Check("enable", "R21, R19", "7.1", "ENABLE: state from the ack's sample, demand := measured position",
          _enable),
    Check("enable-states", "R21", "7.1", "ENABLE while RAMPING or TRIPPED: BAD_STATE", _enable_states),
    Check("command-timing", "R3, R1", "1", "a command answering k is applied from k + 1, reported at k + 2",
          _command_timing),
    Check("command-newest", "R3", "1", "two commands in one period: the newest by seq", _command_newest),
    Check("command-late", "R3", "1", "a late command: counted late, applied (as it is, no history)",
          _command_late),
    Check("command-no-enable", "R3", "1", "a command without the ENABLE flag holds and clears the history",
          _command_no_enable),
    Check("projection", "R4", "1", "missing commands projected for H = floor(extrapolate/dt) samples, then held",
          _projection),
    Check("projection-reach", "R4", "1", "a projection moves the demand by at most half the demand-rate limit "
          "per sample", _projection_reach),
    Check("late-beyond-horizon", "R4", "1", "after a projection, a command late beyond the horizon moves the "
          "demand by at most half the demand-rate limit", _late_beyond_horizon),
    Check("command-repeat", "R3", "1", "a repeat of the last command is no new command: the projection goes on",
          _command_repeat),
    Check("command-future", "R5", "1", "a command from the future: malformed, ignored, takes no seq",
          _command_future),
    Check("command-n", "R8, R34", "3.2, 9", "a COMMAND of another n: malformed only", _command_n),
    Check("commands-disabled", "R25", "7.1", "commands while DISABLED: counted and echoed, not applied",
          _commands_disabled),
    Check("demand-held", "R28", "8.1", "DEMAND_HELD exactly on samples without a new command", _demand_held),
    Check("clip", "R31", "8.3", "a demand beyond position_max: clipped, DEMAND_SATURATED on its MEASUREMENT",
          _clip),
    Check("demand-rate", "R31", "8.3", "a step beyond demand_rate_max x dt: trip, not applied", _demand_rate),
    Check("non-finite", "R31", "8.3", "a NaN demand: FAULT trip, not applied", _non_finite),
    Check("watchdog", "R29", "8.2", "WATCHDOG at sample c + W (samples), RAMPING, then TRIPPED", _watchdog),
    Check("watchdog-feed", "R29, R3", "8.2", "commands without the ENABLE flag feed the watchdog, hold the demand",
          _watchdog_feed),
    Check("trip-announce", "R32", "8.3", "the trip STATUS repeated every 10 samples until a request",
          _trip_announce),
    Check("estop", "R33", "8.3", "ESTOP: TRIPPED at once, latched, idempotent", _estop),
    Check("disable-ramp", "R22, R26", "7.1, 7.3", "DISABLE: n samples RAMPING, linear to 0, DISABLED at k0 + n",
          _disable_ramp),
    Check("ramp-rate", "R26", "7.3", "a ramp never faster than demand_rate_max (ramp_ns = 1)", _ramp_rate),
    Check("ramp-clamp", "R26", "7.3", "ramp_ns = 2**64 - 1 clamped to ramp_max (a live host)", _ramp_clamp),
    Check("ramp-watchdog", "R27", "7.3", "a silent host: a long ramp cut to the default after the watchdog",
          _ramp_watchdog),
    Check("reset", "R23", "7.1", "RESET: OK in DISABLED and TRIPPED, BAD_STATE with the drive on", _reset),
    Check("bye", "R24", "7.1", "BYE: acknowledged, last STATUS (IDLE, session over), then silence", _bye),
    Check("bye-enabled", "R24, R26", "7.1, 7.3", "BYE while ENABLED: the default ramp, then the last STATUS",
          _bye_enabled),
    Check("counters", "R34", "9", "the final counters of a scripted session, exactly; never decreasing",
          _counters),
    Check("session-timeout", "R18", "6", "silence with the drive off ends the session; a valid packet restarts it",
          _session_timeout),
)


def check_ids() -> list[str]:
    """The ids of :data:`CHECKS`, in order."""
    return [c.id for c in CHECKS]


def run(url_or_addr, options: Options | None = None, only: list[str] | None = None,
        progress: Callable[[Row], None] | None = None) -> list[Row]:
    """Run the checks against the target at ``udp://HOST:PORT`` (or a (host, port) tuple).

    Parameters
    ----------
    url_or_addr : the target.
    options : :class:`Options` (default: ``rig serve``'s settings).
    only : run only the checks with these ids (default: all).
    progress : called with each :class:`Row` as it is done.

    Returns
    -------
    One :class:`Row` per check run. A target that answers no HELLO gives one failed row, ``reach``; one
    that announces stepped timing (R35), one failed row, ``timing``.

    Raises
    ------
    ValueError
        a malformed URL, or an unknown check id in ``only`` (named).
    """
    from rig.hil.udp import parse_url

    opt = options or Options()
    if isinstance(url_or_addr, str):
        host, port, query = parse_url(url_or_addr)
        if query:
            raise ValueError(f"{url_or_addr!r}: rig conformance takes no URL options, got {sorted(query)}")
        addr = (socket.gethostbyname(host), port)
    else:
        addr = tuple(url_or_addr)
    ids = check_ids()
    if only:
        unknown = [i for i in only if i not in ids]
        if unknown:
            raise ValueError(f"unknown check '{unknown[0]}' (known: {', '.join(ids)})")
    todo = [c for c in CHECKS if not only or c.id in only]
    ctx = Context(addr, opt)
    rows: list[Row] = []
    t0 = time.perf_counter()
    probe = Probe(addr, timeout_s=opt.timeout_s)
    try:
        ctx.info = probe.hello()
        probe.bye()
    except CheckFailed as e:
        row = Row("reach", "R20", "7.1", "the target answers a HELLO", False, str(e), time.perf_counter() - t0)
        if progress:
            progress(row)
        return [row]
    finally:
        probe.close()
    if ctx.info.timing != P.TIMING_REALTIME:      # the checks time the target's samples against its dt
        name = P.TIMING_NAMES.get(ctx.info.timing, "unknown")
        row = Row("timing", "R35", "15", "the target samples in real-time timing", False,
                  f"the target announces timing {ctx.info.timing} ({name}): these checks are of a target that "
                  "samples every dt on its own clock; serve it with real-time timing to check it",
                  time.perf_counter() - t0)
        if progress:
            progress(row)
        return [row]
    stall_limit = max(10_000_000, ctx.info.watchdog_ns // 2)
    for check in todo:
        t = time.perf_counter()
        stalls = []
        for attempt in range(1 + STALL_RETRIES):
            ctx._recording_used = False
            try:
                note = check.fn(ctx)
                passed, detail = True, note or ""
            except CheckFailed as e:
                passed, detail = False, str(e)
            except Exception as e:      # noqa: BLE001 - a check that breaks is a failed row, not a crash
                passed, detail = False, f"{type(e).__name__}: {e}"
            stall = ctx.stall_ns()
            ctx.free()
            if passed or stall <= stall_limit:
                break
            stalls.append(stall)        # a failure while this host or the target stalled: once more
            if ctx._recording_used:
                ctx.forget_recording()
        if stalls:
            detail += (f" (after {len(stalls)} attempt(s) that stalled "
                       f"{', '.join(f'{x * 1e-6:.0f}' for x in stalls)} ms)")
        row = Row(check.id, check.rules, check.section, check.title, passed, detail, time.perf_counter() - t)
        rows.append(row)
        if progress:
            progress(row)
    return rows


def format_table(rows: list[Row], width: int = 100) -> str:
    """The rows as a plain-text table: check, rules, section, result, what was seen."""
    head = f"{'check':<21} {'rules':<9} {'section':<9} {'result':<6} detail"
    out = [head, "-" * len(head)]
    for r in rows:
        detail = r.detail if len(r.detail) <= width else r.detail[: width - 3] + "..."
        out.append(f"{r.id:<21} {r.rules:<9} {r.section:<9} {'pass' if r.passed else 'FAIL':<6} {detail}")
    n_pass = sum(r.passed for r in rows)
    out.append("-" * len(head))
    out.append(f"{n_pass} of {len(rows)} checks passed in {sum(r.seconds for r in rows):.1f} s")
    return "\n".join(out)
