"""The target's session: the HIL protocol's state machine, without socket, clock or rig.

One :class:`Session` serves one host session of docs/hil-protocol.md: IDLE
until a HELLO opens it, then DISABLED / ENABLED / RAMPING / TRIPPED, until
:meth:`Session.close`. It owns the target's safety (the watchdog, the limits,
trips and their latching, the trip announcements and their repetition), the
sequence window, the counters and every packet the target sends.

Inputs (each with the time ``now_ns`` [ns] on the target's monotonic clock,
which the caller reads; the session never does):

* :meth:`Session.datagram` - a datagram read from the host, with its source
  address (:meth:`Session.receive` for one already decoded, :meth:`Session.reject`
  for one the codec refused);
* :meth:`Session.sample` - each sample's measured position [m], force [N],
  the rig's status flags and the sample time [ns] (or its two halves,
  :meth:`Session.measure`, which queues the MEASUREMENT, and
  :meth:`Session.shape`, for a caller that sends in between); then :meth:`Session.end_sample`
  once the drive has been written, :meth:`Session.rig_failed` if that failed,
  :meth:`Session.rig_event` for the rig's own events, :meth:`Session.trip`
  for the caller's own trips (the pacer's overruns).

Outputs:

* :attr:`Session.outbox` - the packets to send, in order, as
  ``(data, address, reply)`` tuples; ``reply`` is True for an answer outside
  the session (a refused, busy or wrong-version HELLO, section 4.8), False for
  the session's own traffic to its host. The caller sends and clears it.
* :meth:`Session.sample` (:meth:`Session.shape`) returns the drive's enable for the coming period,
  and :attr:`Session.demand` holds its position demand [m].
* :meth:`Session.check` says when the session is over, :meth:`Session.close`
  returns its summary.

Times on the wire are integer nanoseconds; positions m, forces N. The
watchdog counts the target's own samples (section 8.2), the session timeout
the target's clock. The rules this module implements are numbered in
docs/hil-protocol.md (R1, R2, ...); ``rig conformance`` checks them on the wire.
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Callable

from rig.driver import SafetyStop, Status
from rig.hil import protocol as P
from rig.hil.protocol import MsgType, ProtocolError, Result, TargetState, Trip
from rig.hil.target.shaping import DemandFault, Ramp, Shaper, ramp_samples
from rig.limits import FORCE, POSITION, Limits, limit_flags_py

__all__ = ["Session", "SessionParams", "TargetLimits", "ANNOUNCE_EVERY", "ENABLED_STATES", "RECHECKS"]

#: the drive is on in these states
ENABLED_STATES = (TargetState.ENABLED, TargetState.RAMPING)
#: samples between repetitions of a trip STATUS the host has not reacted to
ANNOUNCE_EVERY = 10
#: times :meth:`Session.measure` packs a MEASUREMENT again for datagrams that came while it was packed
#: (bounded: a flood cannot hold the sample)
RECHECKS = 2
_DEMAND_HELD = int(Status.DEMAND_HELD)
_TRIP_FLAGS = P.TRIP_FLAGS
_ENABLED = int(Status.ENABLED)
_SATURATED = int(Status.DEMAND_SATURATED)
_FLAG_ENABLE = P.COMMAND_FLAG_ENABLE


@dataclass(frozen=True)
class TargetLimits(Limits):
    """The limits the target enforces on its own, the same for every DOF (SI).

    Position, force and velocity are checked by :func:`rig.limits.limit_flags`
    (the one limit check of the project); ``demand_rate_max`` [m/s] bounds
    |demand step| / dt.
    """

    demand_rate_max: float = math.inf   # [m/s]

    def describe(self) -> dict:
        """The limits as a dict (for the log)."""
        return asdict(self)


@dataclass(frozen=True)
class SessionParams:
    """What a session knows of its target; fixed for the target's life.

    Parameters
    ----------
    dt : the target's period [s] (the rig's).
    n_iface : interface DOF, 1..16.
    name : the target's name in HELLO_ACK (``driver:model``).
    limits : :class:`TargetLimits`.
    watchdog_ns : no valid command for this long while ENABLED: trip [ns] (a HELLO may ask for less);
        counted in whole samples, ``ceil(watchdog_ns / dt_ns)``, at least 2.
    ramp_ns : default ramp time to the hold position [ns] (DISABLE without a time, BYE, trips).
    session_timeout_ns : no packet from the host for this long, drive off: the session ends [ns].
    extrapolate_s : horizon of the projection of late and missing commands [s] (0: never).
    ramp_max_ns : the longest ramp a DISABLE may ask for; a longer one is cut to this [ns].
    timing : :data:`rig.hil.protocol.TIMING_REALTIME` or ``TIMING_STEPPED``, announced in HELLO_ACK (R35);
        the loop that drives the session keeps it (:meth:`Session.awaits_answer`).
    """

    dt: float
    n_iface: int
    name: str
    limits: TargetLimits
    watchdog_ns: int = 20_000_000
    ramp_ns: int = 100_000_000
    session_timeout_ns: int = 5_000_000_000
    extrapolate_s: float = 0.005
    ramp_max_ns: int = 1_000_000_000
    timing: int = P.TIMING_REALTIME

    @property
    def dt_ns(self) -> int:
        """The period [ns]."""
        return int(round(self.dt * 1e9))


def _ignore(text: str) -> None:
    pass


class Session:
    """One session of the target (see the module docstring for inputs and outputs).

    Parameters
    ----------
    params : :class:`SessionParams`.
    log : ``log(text)`` for the diagnostic log (session opened, enabled, trips, ramps); default: none.

    Attributes
    ----------
    state : :class:`rig.hil.protocol.TargetState` (IDLE until a HELLO is accepted).
    demand : position demand for the coming period [m] (valid after :meth:`sample`).
    counters : the target's counters of this session (docs/hil-protocol.md section 9).
    k_sent : the last sample whose MEASUREMENT was sent (-1: none).
    wd_samples : the watchdog of this session [samples] (HELLO_ACK announces ``wd_samples * dt_ns``).
    rig_stopped : the rig stopped on its own (its write failed): do not write it again.
    late_repeats : of ``commands_late``, the commands that answered a sample no newer than a command
        read before them: a host's repeat on a tick without a new measurement (docs/hil-protocol.md R3),
        not a late answer. In the summary only (not a counter on the wire).
    outbox : packets to send, ``(data, address, reply)``.
    """

    def __init__(self, params: SessionParams, log: Callable[[str], None] | None = None):
        n = int(params.n_iface)
        if not 1 <= n <= P.MAX_IFACE:
            raise ValueError(f"n_iface = {n} outside 1..{P.MAX_IFACE}")
        if params.ramp_max_ns < params.ramp_ns:
            raise ValueError(f"ramp_max_ns = {params.ramp_max_ns} ns is shorter than the default ramp "
                             f"ramp_ns = {params.ramp_ns} ns")
        L = params.limits
        self.params = params
        self.limits = L
        self.n = n
        self.dt = float(params.dt)
        self.dt_ns = params.dt_ns
        self._log = log or _ignore
        self.outbox: list[tuple[bytes, tuple, bool]] = []
        self.idle_counters = {"malformed": 0, "foreign": 0}
        self.shaper = Shaper(self.dt, L.position_min, L.position_max, L.demand_rate_max, params.extrapolate_s)
        self._ramp_step = L.demand_rate_max * self.dt          # [m] per period: a ramp is never faster
        # the session (set by HELLO)
        self.sid = 0
        self.peer: tuple | None = None
        self.wd_samples = self._watchdog_samples(0)
        self.seq_check = P.SeqWindow().check   # the host's sequence numbers: 'new', 'far', 'dup' or 'old'
        self.tx_seq = 0
        self.state = TargetState.IDLE
        self.trip_code = Trip.NONE
        self.trip_flags = 0
        self.reason = ""
        self.k_sent = -1
        self.enable_k = 0
        self.t_enable_ns: int | None = None    # first ENABLE of the session
        self.last_cmd_k = 0                    # the sample the last valid command (or ENABLE) counts for
        self.last_rx_k = 0                     # the same for any valid packet of the session
        self.last_rx_ns = 0
        self.echo_seq = self.echo_t = self.echo_rx_ns = 0
        self.demand = [0.0] * n                # u: demand applied over the current period
        self.hold = (0.0,) * n                 # the hold position: 0 m, the rig's rest (section 7.3)
        self.saturated = False
        self.ramp: Ramp | None = None
        self.ramp_end = TargetState.DISABLED
        self._ramp_cut = False                 # the ramp was shortened by the watchdog
        self.bye = False
        self.bye_seq = 0
        self.announce_k = -1                   # repeat the trip STATUS at this sample (-1: no)
        self.rig_stopped = False
        self.prev_pos: list | None = None      # the last sample's position [m] (velocity check)
        self.prev_force: list | None = None    # the last sample's force [N] (RESET check)
        self._bumpless = False                 # ENABLE: demand := the next sample's position
        self.counters = dict.fromkeys(P.COUNTER_NAMES, 0)
        self.cmd_sample = -1                   # the newest sample a command of the session answered
        self.late_repeats = 0                  # commands_late that repeated an answer read before (summary only)
        self._read_command = P.CommandReader(n).read     # COMMANDs of this n, checked in place
        self._mpack: P.MeasurementPacker | None = None  # MEASUREMENTs of the session (set by HELLO)

    # -- state -----------------------------------------------------------------
    @property
    def open(self) -> bool:
        """A session is open (a HELLO was accepted)."""
        return self.state != TargetState.IDLE

    @property
    def finished(self) -> bool:
        """The host said BYE and the drive is off: the session is over."""
        return self.bye and self.state not in ENABLED_STATES

    @property
    def awaits_answer(self) -> bool:
        """Stepped timing (R35): the next sample waits for a new command answering the last one.

        True while ENABLED with stepped timing once a command has been taken since ENABLE (before it
        the samples go on at ``dt``, so that a host joins the sample stream), and no new command is
        pending yet.
        """
        return (self.params.timing == P.TIMING_STEPPED and self.state == TargetState.ENABLED
                and self.last_cmd_k > self.enable_k and not self.shaper.pending)

    def stepped_watchdog(self, waited_ns: int, now_ns: int) -> None:
        """Stepped timing: the host left sample :attr:`k_sent` unanswered for ``waited_ns`` [ns], the
        watchdog time: trip ``WATCHDOG`` (R35; the ramp then runs at ``dt``)."""
        self.trip(Trip.WATCHDOG, int(Status.WATCHDOG),
                  f"watchdog: no answer to sample {self.k_sent} for {waited_ns * 1e-6:.1f} ms (stepped timing, "
                  f"limit {self.watchdog_ns * 1e-6:g} ms)", now_ns)

    @property
    def watchdog_ns(self) -> int:
        """The watchdog in force [ns]: :attr:`wd_samples` whole periods."""
        return self.wd_samples * self.dt_ns

    def _watchdog_samples(self, requested_ns: int) -> int:
        """The watchdog [samples] for a HELLO asking for ``requested_ns`` [ns] (0: the target's own).

        ``max(2, ceil(min(requested, configured) / dt_ns))``: a host may shorten it, never lengthen it.
        """
        wd = self.params.watchdog_ns
        if requested_ns:
            wd = min(int(requested_ns), wd)
        return max(2, -(-wd // self.dt_ns))

    def status_word(self) -> int:
        """The session's :class:`rig.driver.Status` flags: the latched trip flags, ENABLED, DEMAND_SATURATED."""
        st = self.trip_flags
        if self.state in ENABLED_STATES:
            st |= _ENABLED
        if self.saturated:
            st |= _SATURATED
        return st

    # -- packets out -------------------------------------------------------------
    def _send(self, data: bytes) -> None:
        self.outbox.append((data, self.peer, False))

    def _reply(self, data: bytes, addr) -> None:
        self.outbox.append((data, addr, True))

    def _next_seq(self) -> int:
        seq = self.tx_seq
        self.tx_seq = (seq + 1) & P.U32
        return seq

    def _status(self, now: int, ack_type: int = 0, ack_seq: int = 0, result: int = Result.OK,
                reason: str = "") -> None:
        c = self.counters
        self._send(P.pack_status(self.sid, self._next_seq(), now, ack_type=ack_type, result=result,
                                 state=self.state, trip=self.trip_code, ack_seq=ack_seq, status=self.status_word(),
                                 sample=self.k_sent + 1, counters=[c[k] for k in P.COUNTER_NAMES],
                                 reason=reason or self.reason))

    def _ack(self, msg, now: int, result: int = Result.OK, reason: str = "") -> None:
        self._status(now, msg.msg_type, msg.seq, result, reason)

    def _hello_ack(self, now: int) -> None:
        L, n = self.limits, self.n
        p = self.params
        self._send(P.pack_hello_ack(self.sid, self._next_seq(), now, dt_ns=self.dt_ns, watchdog_ns=self.watchdog_ns,
                                    ramp_ns=p.ramp_ns, session_timeout_ns=p.session_timeout_ns, n_iface=n,
                                    state=self.state, name=p.name,
                                    position_min=[L.position_min] * n, position_max=[L.position_max] * n,
                                    velocity_max=[L.velocity_max] * n, force_max=[L.force_max] * n,
                                    demand_rate_max=[L.demand_rate_max] * n, timing=p.timing))

    # -- packets in ----------------------------------------------------------------
    def datagram(self, data, addr, now_ns: int) -> None:
        """A datagram from ``addr`` read at ``now_ns`` [ns]: decode it, then :meth:`receive` or :meth:`reject`.

        ``data``: bytes, or a memoryview of the link's receive buffer (nothing keeps it). A COMMAND of
        the session's n takes the short way: checked in place (:class:`rig.hil.protocol.CommandReader`,
        the codec's checks) and handed to :meth:`command`, as :meth:`receive` does with a decoded one.
        """
        v = self._read_command(data)
        if v is not None:
            self.command(v[4], v[5], v[6], v[7], (v[8] & _FLAG_ENABLE) != 0, v[11:], addr, now_ns)
            return
        try:
            msg = P.unpack(data if type(data) is bytes else bytes(data))
        except ProtocolError as e:
            self.reject(e, addr, now_ns)
            return
        self.receive(msg, addr, now_ns)

    def _count(self, key: str) -> None:
        if self.state != TargetState.IDLE:
            self.counters[key] += 1
        else:
            self.idle_counters[key] += 1

    def reject(self, error: ProtocolError, addr, now_ns: int) -> None:
        """A datagram the codec refused: counted malformed (R8). An intact HELLO of another version
        is answered (R9: STATUS ``VERSION``, in our version, so that the host can say what is wrong)."""
        self._count("malformed")
        if error.reason == "version" and error.msg_type == MsgType.HELLO and error.session:
            self._reply(P.pack_reply(error.session, error.seq or 0, now_ns, result=Result.VERSION,
                                     reason=f"target speaks protocol version {P.VERSION}"), addr)

    def receive(self, msg, addr, now_ns: int) -> None:
        """A decoded message from ``addr``, read at ``now_ns`` [ns] (the validation order of section 3.2)."""
        t = msg.msg_type
        if t not in P.HOST_TYPES:
            self._count("malformed")
            return
        if t == MsgType.COMMAND:
            self.command(msg.session, msg.seq, msg.t_send_ns, msg.sample, msg.enable, msg.demand.tolist(), addr,
                         now_ns)
            return
        if self.state == TargetState.IDLE:
            if t == MsgType.HELLO:
                self._open(msg, addr, now_ns)
            else:
                self._count("foreign")
            return
        if t == MsgType.HELLO and (addr != self.peer or msg.session != self.sid):
            # one session at a time (R16); the reply names no one
            self._reply(P.pack_reply(msg.session, msg.seq, now_ns, result=Result.BUSY,
                                     reason="busy: another session is open"), addr)
        if not self._admit(msg.session, msg.seq, addr, now_ns):
            return
        self.announce_k = -1                 # the host has reacted: stop repeating the trip STATUS
        if t == MsgType.HELLO:               # our HELLO_ACK was lost: answer again
            self._hello_ack(now_ns)
        elif t == MsgType.ENABLE:
            self._on_enable(msg, now_ns)
        elif t == MsgType.DISABLE:
            if self.state == TargetState.ENABLED:
                self._start_ramp(TargetState.DISABLED, int(msg.ramp_ns), "disable")
            self._ack(msg, now_ns)
        elif t == MsgType.ESTOP:
            if not (self.state == TargetState.TRIPPED and self.trip_flags & Status.ESTOP):   # idempotent
                self.trip(Trip.ESTOP, int(Status.ESTOP), "emergency stop requested by the host", now_ns,
                          immediate=True)
                self.announce_k = -1         # acknowledged right here
            self._ack(msg, now_ns)
        elif t == MsgType.RESET:
            self._on_reset(msg, now_ns)
        elif t == MsgType.BYE:
            self.bye = True
            self.bye_seq = msg.seq
            if self.state == TargetState.ENABLED:
                self._start_ramp(TargetState.DISABLED, 0, "bye")
            self._ack(msg, now_ns, reason="bye")

    # -- requests --------------------------------------------------------------------
    def _open(self, msg: P.HelloMsg, addr, now: int) -> None:
        reason = ""
        if msg.dt_ns and msg.dt_ns != self.dt_ns:
            reason = f"period mismatch: target runs dt = {self.dt_ns} ns, host expects {msg.dt_ns} ns"
        elif msg.n_iface and msg.n_iface != self.n:
            reason = f"n_iface mismatch: target has {self.n}, host expects {msg.n_iface}"
        if reason:
            self._reply(P.pack_reply(msg.session, msg.seq, now, result=Result.REFUSED, reason=reason), addr)
            self._log(f"refused HELLO from {addr[0]}:{addr[1]}: {reason}")
            return
        self.wd_samples = self._watchdog_samples(msg.watchdog_ns)
        self.sid, self.peer = msg.session, addr
        self._mpack = P.MeasurementPacker(self.sid, self.n)
        self.state = TargetState.DISABLED
        self.seq_check(msg.seq)
        self.last_rx_ns = now
        self.last_rx_k = self.k_sent + 1
        self._hello_ack(now)
        self._log(f"session 0x{self.sid:08x} from {addr[0]}:{addr[1]}: dt = {self.dt * 1e3:g} ms, "
                  f"n_iface = {self.n}, watchdog = {self.watchdog_ns * 1e-6:g} ms ({self.wd_samples} samples), "
                  f"rig {self.params.name}")

    def _on_enable(self, msg, now: int) -> None:
        st = self.state
        if st == TargetState.ENABLED:
            self._ack(msg, now)
        elif st == TargetState.DISABLED:
            if self.rig_stopped:
                self._ack(msg, now, Result.REFUSED, "the rig is stopped (its own interlock): open a new session")
                return
            self.state = TargetState.ENABLED
            # demand := measured position: the position of the next sample, the one taken just before
            # the drive is first written enabled (bumpless), set by sample()
            self._bumpless = True
            self.shaper.reset()
            self.enable_k = self.k_sent + 1
            self.last_cmd_k = self.enable_k      # the watchdog starts at ENABLE
            if self.t_enable_ns is None:
                self.t_enable_ns = now
            self._ack(msg, now, reason="enabled")
            self._log(f"enabled at sample {self.enable_k}")
        else:
            self._ack(msg, now, Result.BAD_STATE, f"{st.name.lower()}: {self.reason or 'busy'}"
                      + ("; send RESET first" if st == TargetState.TRIPPED else ""))

    def _on_reset(self, msg, now: int) -> None:
        st = self.state
        if st in ENABLED_STATES:
            self._ack(msg, now, Result.BAD_STATE, "reset while the drive is on")
            return
        if st == TargetState.TRIPPED:
            if self.rig_stopped:
                self._ack(msg, now, Result.REFUSED, f"not resettable: {self.reason}")
                return
            # the cause must be gone in the last sample taken
            pos, force = self.prev_pos, self.prev_force
            bad = "" if pos is not None else "no sample taken yet"
            if pos is not None:
                L = self.limits
                flags = 0
                for x, f in zip(pos, force):
                    flags |= limit_flags_py(x, f, 0.0, L.position_min, L.position_max, L.force_max, math.inf)
                if flags & POSITION:
                    bad = "position still outside its limits"
                elif flags & FORCE:
                    bad = "force still beyond its limit"
            if bad:
                self._ack(msg, now, Result.REFUSED, bad)
                return
            self._log(f"reset: cleared '{self.reason}'")
            self.state = TargetState.DISABLED
            self.trip_code, self.trip_flags, self.reason = Trip.NONE, 0, ""
        self._ack(msg, now)

    def _admit(self, session: int, seq: int, addr, now: int, invalid: bool = False) -> bool:
        """The checks a packet of the host passes, in order, after the codec's (section 3.2), in a session.

        Its address and session id are the session's (R16, R17; else foreign), it is not an invalid
        COMMAND (``invalid``: another n, or a sample not sent yet: R5, R8; else malformed), its seq is
        new (R12, R13; else duplicate_or_old). An admitted packet is the host's latest sign of life.
        """
        if addr != self.peer or session != self.sid:
            self.counters["foreign"] += 1
            return False
        if invalid:
            self.counters["malformed"] += 1
            return False
        if self.seq_check(seq) != "new":
            self.counters["duplicate_or_old"] += 1
            return False
        self.last_rx_ns = now
        self.last_rx_k = self.k_sent + 1
        return True

    def command(self, session: int, seq: int, t_send_ns: int, sample: int, enable: bool, demand, addr,
                now_ns: int) -> None:
        """One COMMAND from ``addr`` read at ``now_ns`` [ns], however it was decoded (``demand``: n floats [m]).

        Admitted (:meth:`_admit`), it is counted (late when it answers a sample older than the last one
        sent), echoed in the next MEASUREMENT, and offered to the shaper if ENABLED, where it feeds the
        watchdog, ENABLE flag or not (R3, R25, R29).
        """
        if self.state == TargetState.IDLE:
            self._count("foreign")
            return
        if not self._admit(session, seq, addr, now_ns, len(demand) != self.n or sample > self.k_sent):
            return
        c = self.counters
        c["commands_received"] += 1
        if sample < self.k_sent:
            c["commands_late"] += 1
            if sample <= self.cmd_sample:      # a repeat (R3) of an answer already read: not a late answer
                self.late_repeats += 1
        if sample > self.cmd_sample:
            self.cmd_sample = sample
        self.echo_seq, self.echo_t, self.echo_rx_ns = seq, t_send_ns, now_ns
        if self.state == TargetState.ENABLED:
            self.shaper.offer(sample, demand, enable)
            self.last_cmd_k = self.k_sent + 1

    # -- safety ----------------------------------------------------------------------
    def _start_ramp(self, end_state: TargetState, ramp_ns: int = 0, why: str = "trip") -> None:
        """RAMPING from the next sample: to the hold position, then ``end_state``.

        ``ramp_ns`` [ns] (0: the default) is cut to ``ramp_max_ns``; the ramp is never faster than the
        demand-rate limit (R26).
        """
        p = self.params
        want = ramp_ns or p.ramp_ns
        use = min(want, p.ramp_max_ns)
        self.state = TargetState.RAMPING
        start = None if self._bumpless else self.demand     # (set by the next sample)
        self.ramp = Ramp(start, self.hold, self.k_sent + 1, ramp_samples(use, self.dt_ns), self._ramp_step)
        self.ramp_end = end_state
        self._ramp_cut = False
        self.saturated = False
        if why != "trip":
            cut = f", {want * 1e-6:g} ms asked for, cut to {use * 1e-6:g} ms" if use < want else ""
            self._log(f"{why}: ramping to the hold position from sample {self.k_sent + 1}{cut}")

    def trip(self, trip: Trip, flags: int, reason: str, now_ns: int, immediate: bool = False) -> None:
        """Trip: latch ``trip`` (the first one keeps its reason) and ``flags``, go to the safe state,
        announce it (an unsolicited STATUS, repeated every :data:`ANNOUNCE_EVERY` samples until the
        host sends a request).

        ``immediate``: drive off at once (TRIPPED); else ENABLED ramps to the hold position
        (RAMPING, then TRIPPED), RAMPING finishes its ramp in TRIPPED, a drive already off trips at once.
        """
        if self.trip_code == Trip.NONE:
            self.trip_code, self.reason = trip, reason[: P.REASON_SIZE]
        self.trip_flags |= flags
        if immediate or self.state not in ENABLED_STATES:
            self.state = TargetState.TRIPPED
            self.saturated = False
        elif self.state == TargetState.ENABLED:
            self._start_ramp(TargetState.TRIPPED)
        else:
            self.ramp_end = TargetState.TRIPPED
        self._log(f"trip at sample {self.k_sent + 1}: {reason}")
        self._status(now_ns, reason=reason)
        self.announce_k = self.k_sent + 1 + ANNOUNCE_EVERY

    def _check(self, pos: list, force: list, now: int) -> None:
        """Sample k's watchdog, then position, force and velocity of every DOF (the first failure trips).

        The watchdog counts samples: ENABLED trips at the ``wd_samples``-th sample in a row taken
        without a valid command (R29); RAMPING with a silent host cuts a long ramp to the default one
        (R27). The limits are checked at every sample of the session until a trip is latched, whatever
        the state: a rig that still moves after its drive went off is still watched (R30).
        """
        k = self.k_sent + 1
        st = self.state
        if st == TargetState.ENABLED:
            if k - self.last_cmd_k >= self.wd_samples:
                self.trip(Trip.WATCHDOG, int(Status.WATCHDOG),
                          f"watchdog: no valid command for {k - self.last_cmd_k} samples "
                          f"({(k - self.last_cmd_k) * self.dt * 1e3:.1f} ms, limit {self.watchdog_ns * 1e-6:g} ms)",
                          now)
        elif st == TargetState.RAMPING and not self._ramp_cut and k - self.last_rx_k >= self.wd_samples:
            self._cut_ramp(k, now)
        if self.trip_code == Trip.NONE:
            prev = self.prev_pos
            L, dt = self.limits, self.dt
            lo, hi, fmax, vmax = L.position_min, L.position_max, L.force_max, L.velocity_max
            for i, x in enumerate(pos):
                f = force[i]
                v = (x - prev[i]) / dt if prev is not None else 0.0
                flags = limit_flags_py(x, f, v, lo, hi, fmax, vmax)
                if flags:
                    if flags & POSITION:                 # also NaN
                        self.trip(Trip.POSITION, POSITION, f"position {x:.4g} m outside [{lo:g}, {hi:g}] m (DOF {i})",
                                  now)
                    elif flags & FORCE:
                        self.trip(Trip.FORCE, FORCE, f"|force| {abs(f):.4g} N > {fmax:g} N (DOF {i})", now)
                    else:
                        self.trip(Trip.VELOCITY, int(Status.VELOCITY_LIMIT),
                                  f"velocity {abs(v):.4g} m/s > {vmax:g} m/s (DOF {i})", now)
                    break

    def _cut_ramp(self, k: int, now: int) -> None:
        """The host has sent nothing for the watchdog time during a ramp: a ramp that would end later
        than the default one from here is replaced by the default one (R27), announced and logged."""
        self._ramp_cut = True
        r = self.ramp
        n_default = ramp_samples(self.params.ramp_ns, self.dt_ns)
        if r.start is None or r.n_min <= n_default:      # no longer than the default: nothing to cut
            return
        short = Ramp(self.demand, self.hold, k, n_default, self._ramp_step)
        if short.end < r.end:
            self.ramp = short
            text = (f"watchdog: no packet from the host for {k - self.last_rx_k} samples while ramping: "
                    f"ramp cut to {short.n} samples")
            self._log(text)
            self._status(now, reason=text[: P.REASON_SIZE])

    # -- the sample ------------------------------------------------------------------
    def sample(self, position: list, force: list, rig_status: int, t_sample_ns: int, now_ns: int) -> bool:
        """Sample k = :attr:`k_sent` + 1 was taken: :meth:`measure` it, then :meth:`shape` the demand.

        The same arguments and result as :meth:`measure` then :meth:`shape`; a target that sends the
        MEASUREMENT between the two (``rig serve``) gives the host the time shaping takes.
        """
        self.measure(position, force, rig_status, t_sample_ns, now_ns)
        return self.shape(now_ns)

    def measure(self, position: list, force: list, rig_status: int, t_sample_ns: int, now_ns: int,
                last_drain: Callable[[], int] | None = None, pending: Callable[[], bool] | None = None) -> None:
        """Sample k = :attr:`k_sent` + 1 was taken: check it, put its MEASUREMENT in the outbox.

        Parameters
        ----------
        position, force : the measured position [m] and force [N], one float per DOF.
        rig_status : the rig's own :class:`rig.driver.Status` flags (its interlocks trip the session).
        t_sample_ns : the rig's time of the sample [ns].
        now_ns : the target's clock now [ns] (the checks' time; without ``last_drain`` also the
            MEASUREMENT's send time and the end of the command's dwell).
        last_drain : called after the sample's checks, just before the MEASUREMENT is decided (demand
            held or not) and packed; returns the clock after it [ns], the MEASUREMENT's send time. A
            target drains its link here (handing each datagram to :meth:`datagram`), so that an answer
            that arrives while the rig is read and the sample checked is on time, as the protocol
            counts it (``commands_late``: older than the newest sample *sent* when it arrived).
            None: the caller drained before the rig was read.
        pending : with ``last_drain``, asked once the MEASUREMENT is packed: whether a datagram came
            meanwhile (a poll of the socket, no read). If so, ``last_drain`` runs again and the packet
            is packed again (at most :data:`RECHECKS` times), so that an answer is late only if it
            came between that poll and the send, not while the packet was packed (2-3 us at 10 kHz
            on the development VM). None: no second look.

        Then :meth:`shape` the demand for the coming period.
        """
        if self._bumpless:
            self._bumpless = False
            self.demand = list(position)
            if self.ramp is not None and self.ramp.start is None:
                self.ramp.begin(position)
        self._check(position, force, now_ns)
        if rig_status & _TRIP_FLAGS and self.trip_code == Trip.NONE and not self.rig_stopped:
            self.trip(Trip.RIG, rig_status & _TRIP_FLAGS, "the rig reports an interlock", now_ns)
        k = self.k_sent + 1
        if self.state == TargetState.RAMPING and k >= self.ramp.end:
            # the hold position was applied over the last period and this sample checked: drive off
            self.state = self.ramp_end
            self._log(f"ramp done at sample {k}: {self.state.name.lower()}")
            self._status(now_ns, reason=self.reason or "disabled")
        if last_drain is not None:
            now_ns = last_drain()
        recheck = pending if last_drain is not None else None
        for attempt in range(RECHECKS + 1):
            data, held = self._measurement(k, now_ns, t_sample_ns, rig_status, position, force)
            if recheck is None or attempt == RECHECKS or not recheck():
                break
            # a datagram came while the packet was packed: read it (its answer is on time) and pack
            # again; the seq is taken only when the packet is sent, so a STATUS the datagram causes
            # goes out first with the next seq, the MEASUREMENT after it with the one after
            now_ns = last_drain()
        if held:
            self.counters["samples_without_command"] += 1
        self._next_seq()
        self._send(data)
        self.k_sent = k
        self.prev_pos, self.prev_force = position, force

    def _measurement(self, k: int, now_ns: int, t_sample_ns: int, rig_status: int, position: list,
                     force: list) -> tuple[bytes, bool]:
        """MEASUREMENT ``k`` as it stands at ``now_ns`` [ns] (its send time), and whether it holds the demand.

        It carries the next seq, :attr:`tx_seq`, which :meth:`measure` takes when it sends it; nothing
        changes here, so :meth:`measure` may pack it again.
        """
        status = self.status_word() | (rig_status & _TRIP_FLAGS)
        held = not self.shaper.pending and self.state == TargetState.ENABLED and k > self.enable_k
        if held:
            status |= _DEMAND_HELD           # the demand is projected or held from this sample on
        mp = self._mpack
        dwell = now_ns - self.echo_rx_ns if self.echo_t else 0
        if mp is not None:
            return mp.pack(self.tx_seq, now_ns, k, t_sample_ns, self.echo_t, dwell, self.echo_seq, status,
                           self.state, self.counters["commands_late"], position, force, self.demand), held
        return P.pack_measurement(self.sid, self.tx_seq, now_ns, sample=k, t_sample_ns=t_sample_ns,
                                  echo_t_ns=self.echo_t, echo_dwell_ns=dwell, echo_seq=self.echo_seq,
                                  status=status, state=self.state, commands_late=self.counters["commands_late"],
                                  position=position, force=force, demand=self.demand), held  # (tests: no session)

    def shape(self, now_ns: int) -> bool:
        """After :meth:`measure`: set :attr:`demand` for the coming period [m]; return the drive's enable.

        ``now_ns``: the target's clock [ns] (that of the sample, or later), for a trip's STATUS.
        """
        return self._shape(now_ns)

    def _shape(self, now: int) -> bool:
        """Set :attr:`demand` for the coming period; return the drive's enable."""
        st = self.state
        if st == TargetState.ENABLED:
            d = self.shaper.select(self.k_sent - 1)     # the command due now answers the sample before
            if d is None:
                return True                              # hold the demand
            try:
                self.demand, self.saturated = self.shaper.limit(d, self.demand)
            except DemandFault as e:
                self.trip(e.trip, e.flags, e.reason, now)
                return self._shape(now)                  # (ramping now)
            return True
        if st == TargetState.RAMPING:
            self.demand = self.ramp.at(self.k_sent)
            return True
        return False                                     # drive off: the rig holds

    def rig_failed(self, error: Exception, now_ns: int) -> None:
        """Writing the rig raised ``error``: trip at once, never write it again in this session.

        A :class:`rig.driver.SafetyStop` (the rig's own interlock) trips ``RIG`` with the rig's flags,
        anything else ``FAULT``.
        """
        self.rig_stopped = True
        if isinstance(error, SafetyStop):
            self.trip(Trip.RIG, (int(error.status) & _TRIP_FLAGS) or int(Status.FAULT), str(error), now_ns,
                      immediate=True)
        else:
            self.trip(Trip.FAULT, int(Status.FAULT), f"rig error: {type(error).__name__}: {error}", now_ns,
                      immediate=True)

    def end_sample(self, now_ns: int) -> None:
        """The sample's work is done (the drive written): repeat an unanswered trip STATUS when due."""
        if self.k_sent == self.announce_k:
            self._status(now_ns)
            self.announce_k = self.k_sent + ANNOUNCE_EVERY

    def rig_event(self, text: str, now_ns: int) -> None:
        """Forward one of the rig's own events to the host (an unsolicited STATUS, ``trip`` 0)."""
        self._status(now_ns, reason=text[: P.REASON_SIZE])

    # -- the end ---------------------------------------------------------------------
    def pacing(self, overruns: int, skipped: int) -> None:
        """The target's own late samples and skipped deadlines (its pacer's counts), for the counters."""
        c = self.counters
        c["overruns"], c["skipped_deadlines"] = overruns, skipped

    def check(self, now_ns: int, stopping: bool = False) -> str | None:
        """Whether the session is over, and why (None: not over).

        Over after ``session_timeout_ns`` without a valid packet from the host with the drive off; when
        ``stopping`` (the target shuts down), as soon as the drive is off: ENABLED trips first
        (``FAULT``, "target shutting down") and ramps down.
        """
        drive_on = self.state in ENABLED_STATES
        if now_ns - self.last_rx_ns > self.params.session_timeout_ns and not drive_on:
            return f"no packet from the host for {self.params.session_timeout_ns * 1e-9:g} s"
        if stopping:
            if self.state == TargetState.ENABLED:
                self.trip(Trip.FAULT, int(Status.FAULT), "target shutting down", now_ns)
            if self.state not in ENABLED_STATES:
                return "shutdown"
        return None

    def close(self, end: str, now_ns: int) -> dict:
        """End the session; return its summary (``session``, ``end``, ``samples``, ``counters``,
        ``late_repeats``).

        After a BYE a last STATUS goes out (R24: ``ack_type`` BYE, ``ack_seq`` of the BYE, state IDLE,
        reason "session over", the final counters): the last packet of the session. The session is
        IDLE after.
        """
        self.state = TargetState.IDLE
        if end == "bye":
            self._status(now_ns, MsgType.BYE, self.bye_seq, Result.OK, "session over")
        summary = {"session": f"0x{self.sid:08x}", "end": end, "samples": self.k_sent + 1,
                   "counters": dict(self.counters), "late_repeats": self.late_repeats}
        return summary
