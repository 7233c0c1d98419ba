"""The host side of the HIL wire protocol: a :class:`RigDriver` that talks UDP to a target.

``UdpRigDriver("udp://HOST:PORT")`` drives a real-time target (Speedgoat,
dSPACE, Beckhoff, a microcontroller, or ``rig serve``) through the protocol
of docs/hil-protocol.md. The target is the clock master: :meth:`read` waits
for the target's next sample, so the loop needs no pacer of its own.

Lifecycle: ``configure`` = HELLO handshake (learns ``dt``, ``n_iface``, the
limits), ``activate`` = ENABLE handshake, ``write`` = one COMMAND,
``read`` = the MEASUREMENT of the current tick, ``deactivate`` = DISABLE
handshake (the target ramps to its hold position), ``close`` = BYE, then
the session's last STATUS (state IDLE, the target's final counters in
:meth:`stats`). Every request is sent again, with a new ``seq``, every
``handshake_timeout_s`` (0.1 s) until acknowledged, ``handshake_attempts``
(20) times; BYE 3 times; ESTOP goes out 3 times at once.

Policy on the hot path (each case is counted in :meth:`stats` and reported in
:meth:`events`):

* **lost**: no new measurement by the tick's deadline (expected arrival of
  the sample plus ``late_tolerance_s``, default :data:`LATE_TOLERANCE_SHARE`
  of a period): the last measurement is repeated with :attr:`Status.STALE`
  (``t`` advanced by one period per tick). After ``max_lost`` consecutive lost ticks or
  ``max_outage_s`` without any valid packet, :class:`SafetyStop`.
* **late**: a measurement read after its deadline is counted; it is used if
  it is the newest one (flagged STALE when its tick has already passed).
* **superseded**: several new measurements at once (the host fell behind):
  the newest is used, the others are counted.
* **duplicate / reordered / seq jump**: dropped by sequence number (64-packet
  window; a jump ahead of more than 2**16 is dropped too, docs/hil-protocol.md 5.1).
* **malformed / foreign**: bad magic, version, length, CRC, type or another
  session id: dropped and counted.
* a measurement with a trip flag (watchdog, limit, e-stop, fault), or a
  target that disables the drive on its own, raises :class:`SafetyStop`
  with the target's reason.

A target that announces **stepped** timing in HELLO_ACK (docs/hil-protocol.md
R35: it takes each sample once this host has answered the last one) sets no
deadline: :meth:`read` waits for the next sample up to ``max_outage_s``, so
no tick is lost or late; the outage limit still stops the test.
"""
from __future__ import annotations

import math
import secrets
import select
import socket
import time

import numpy as np

from rig.driver import (Command, DriverError, Episode, Lifecycle, LifecycleError, Measurement, RigDriver,
                            SafetyStop, Status, episode_samples)
from rig.hil import protocol as P
from rig.hil.protocol import MsgType, ProtocolError, Result, TargetState, Trip
from rig.pacing import BlockArray
from testconfig.schema import HIL_URL_OPTIONS, parse_hil_url

__all__ = ["UdpRigDriver", "parse_url", "LATE_TOLERANCE_SHARE"]

_RECV_MAX = 2048
_PUMP_MAX = 100_000      # datagrams handled by one pump call at most (bounds every wait)
_BACKLOG_MAX = 1024      # datagrams read past the deadline before a pump gives up (a power of 2; more
                         # than a socket's default receive buffer holds)
_ENABLED = int(Status.ENABLED)
_STALE = int(Status.STALE)
_HELD = int(Status.DEMAND_HELD)
#: after a gap (samples the host missed, ticks without a new measurement, a sample the target had no
#: command for) the target has projected or held the demand, not followed the host's trajectory: the
#: commands that rejoin it step at most this share of the target's demand-rate limit per sample (its
#: own check then sees at most twice that, with a projection step), for at most twice the gap's samples
#: plus one; a step the host asks for outside a rejoin reaches the target as it is (and trips it)
REJOIN_RATE_SHARE = 0.4
#: the default ``late_tolerance_s`` [periods]. The answer to sample k is due at the target by its next
#: sample, one period after k (docs/hil-protocol.md section 1), so the host waits for k as long as an
#: answer can still make it, and keeps the rest of the period for the tick that repeats its last command
#: when k does not come (R3): 15 us at 10 kHz, where such a tick costs ~8 us here. At half a period, a
#: target sample 50-85 us late at 10 kHz found the host busy with that repeat, and its answer came after
#: the next sample: on loopback 83 % of the late answers (677 of 815 in one 30 s run) followed a repeat,
#: and 0.85 had 0.57x the late answers and 0.49x the late commands of 0.5 (six alternating 15 s runs)
LATE_TOLERANCE_SHARE = 0.85
_TRIPS = int(P.TRIP_FLAGS)
_MEASUREMENT = int(MsgType.MEASUREMENT)


def parse_url(url: str) -> tuple[str, int, dict]:
    """``udp://HOST:PORT[?key=value&...]`` -> (host, port, options) (:func:`testconfig.schema.parse_hil_url`)."""
    try:
        return parse_hil_url(url)
    except ValueError as e:
        raise ValueError(f"HIL target: {e}") from None


class UdpRigDriver(RigDriver):
    """A rig on the other end of a UDP link (docs/hil-protocol.md).

    Parameters
    ----------
    url : ``udp://HOST:PORT``; options may also be given as a query, e.g.
        ``udp://127.0.0.1:5555?max_outage_ms=100&max_lost=20``
        (``handshake_ms``, ``late_ms``, ``max_lost``, ``max_outage_ms``,
        ``watchdog_ms``, ``ramp_ms``, ``busy_wait_ms``). Keyword arguments win.
    dt : the control period the host expects [s]; the target refuses the
        session if it runs another one (None: accept the target's).
    n_iface : the DOF count the host expects (None: accept the target's).
    handshake_timeout_s : wait this long for each acknowledgement before
        sending the request again (``handshake_attempts`` times).
    late_tolerance_s : a measurement is late when it arrives this long after
        its expected arrival, and a tick without it repeats the last command
        (default: :data:`LATE_TOLERANCE_SHARE` of a period, 85 us at 10 kHz).
    max_lost : consecutive lost ticks before :class:`SafetyStop` (default: the
        ticks of ``max_outage_s`` at the target's period, at least 50).
    max_outage_s : time without any valid packet before :class:`SafetyStop`.
    watchdog_s : ask the target for a shorter watchdog (None: its default).
    ramp_s : ramp time of DISABLE (None: the target's default).
    spin_s : :meth:`read` sleeps on the socket until this long before the next
        measurement is due, then spins on it (default 200 us; 0: sleep only).
        At 10 kHz a wake-up from sleep costs a good part of the period.
    busy_wait_s : a target that answers HELLO with BUSY (another session is open) is asked again
        every ``handshake_timeout_s`` for this long before ``configure`` fails (default 6 s: a session
        whose host was lost ends at the target's session timeout, 5 s for ``rig serve``; the BYE of a
        host that gave the target up can drown in a stalled target's full receive buffer). 0: fail at
        once. The wait is logged (``hil.busy``).
    """

    def __init__(self, url: str, *, dt: float | None = None, n_iface: int | None = None,
                 handshake_timeout_s: float | None = None, handshake_attempts: int = 20,
                 late_tolerance_s: float | None = None, max_lost: int | None = None,
                 max_outage_s: float | None = None, watchdog_s: float | None = None,
                 ramp_s: float | None = None, max_events: int = 10_000, spin_s: float = 200e-6,
                 busy_wait_s: float | None = None):
        super().__init__()
        host, port, opts = parse_url(url)

        def opt(value, key, scale, default):
            if value is not None:
                return value
            if key in opts:
                try:
                    return float(opts[key]) * scale
                except ValueError:
                    raise ValueError(f"HIL target {url!r}: option {key}={opts[key]!r} is not a number") from None
            return default

        known = set(HIL_URL_OPTIONS)
        unknown = set(opts) - known
        if unknown:
            raise ValueError(f"HIL target {url!r}: unknown option '{sorted(unknown)[0]}' "
                             f"(known: {', '.join(sorted(known))})")
        self.url = f"udp://{host}:{port}"
        self.address = (host, port)
        self.expect_dt = dt
        self.expect_n = n_iface
        self.handshake_timeout_s = opt(handshake_timeout_s, "handshake_ms", 1e-3, 0.1)
        self.handshake_attempts = int(handshake_attempts)
        self.late_tolerance_s = opt(late_tolerance_s, "late_ms", 1e-3, None)
        if self.late_tolerance_s is not None and not self.late_tolerance_s >= 0:
            raise ValueError(f"HIL target {url!r}: late tolerance must be >= 0 s, got {self.late_tolerance_s!r}")
        self._max_lost_given = max_lost is not None or "max_lost" in opts
        self.max_lost = int(opt(max_lost, "max_lost", 1, 50))
        self.max_outage_s = opt(max_outage_s, "max_outage_ms", 1e-3, 0.05)
        self.watchdog_req_s = opt(watchdog_s, "watchdog_ms", 1e-3, None)
        self.ramp_s = opt(ramp_s, "ramp_ms", 1e-3, None)
        self.busy_wait_s = opt(busy_wait_s, "busy_wait_ms", 1e-3, 6.0)
        if not self.busy_wait_s >= 0:
            raise ValueError(f"HIL target {url!r}: busy_wait must be >= 0 s, got {self.busy_wait_s!r}")
        self.max_events = int(max_events)
        if not spin_s >= 0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s!r}")
        self._spin_ns = int(round(spin_s * 1e9))
        self._rbuf = bytearray(_RECV_MAX)          # every datagram is read into this buffer
        self._rview = memoryview(self._rbuf)
        self.stepped = False                       # the target's timing is stepped (R35; known after HELLO_ACK)
        self._outage_ns = int(round(self.max_outage_s * 1e9))
        if self.max_lost < 1 or not self.max_outage_s > 0 or not self.handshake_timeout_s > 0:
            raise ValueError("max_lost must be >= 1, max_outage_s and handshake_timeout_s > 0")
        self.clock = time.perf_counter_ns
        self.sock: socket.socket | None = None
        self.sid = 0
        self.target: P.HelloAckMsg | None = None
        self._meas = Measurement(position=np.zeros(1), force=np.zeros(1))
        self.applied_demand = np.zeros(1)       # the demand the target reports it applied
        self._events: list[tuple[float, str, str]] = []
        self._events_dropped = 0
        self._rtt = BlockArray(np.int64, 1 << 14)
        self.counters = dict.fromkeys(
            ("rx_measurements", "lost", "late", "superseded", "gaps", "duplicate", "reordered", "seq_jump",
             "malformed", "foreign", "refused", "tx_commands", "rejoin_slewed"), 0)
        self._reset_link()

    def _reset_link(self) -> None:
        self._tx_seq = secrets.randbits(32)
        self._seq_check = P.SeqWindow().check   # the target's sequence numbers
        self._rx: P.MeasurementMsg | None = None   # newest measurement received
        self._rx_t = 0                             # its arrival time [ns]
        self._dt_ns = 0                            # the target's period [ns] (known after HELLO_ACK)
        self._rx_sample = -1
        self._new_since_tick = 0                   # measurements received since the last tick used one
        self._punctual = False                     # the last measurement was the next sample, on time
        self._used_sample = -1                     # sample whose values are in self._meas
        self._t_last_rx = 0                        # last valid packet of the session [ns]
        self._last_echo = None
        self._acks: dict[int, P.StatusMsg] = {}
        self._status: P.StatusMsg | None = None    # newest STATUS
        self._trip_reason = ""
        self._last_unsolicited = None
        self._hello: P.HelloAckMsg | None = None
        self._hello_refusal: P.StatusMsg | None = None
        self._final: P.StatusMsg | None = None     # the session's last STATUS (after BYE: state IDLE)
        self._version_error: ProtocolError | None = None
        self._refused_recent = False
        self._lost_consec = 0
        self._late = Episode()                    # late measurements (hil.late)
        self._episode_quiet = self._episode_span = 1   # [samples] (set by the handshake from dt)
        self._lost = Episode()                    # ticks without a new measurement (hil.lost)
        self._target_lost = False
        self._rejoin = False                       # the target may have projected or held: rejoin slowly
        self._rejoin_first = False
        self._rejoin_left = 0                      # commands the rejoin may still slew
        self._rejoin_slewed = 0                    # commands slewed in this rejoin
        self._rejoin_step = np.zeros(1)            # largest step per command while rejoining [m], per DOF
        self._last_sent = np.zeros(1)
        self._fresh = True                         # read() must fetch a new sample (a write happened)
        self._anchor_t = 0
        self._anchor_s = 0
        self._enabled_from = None                  # first sample that must show ENABLED
        self._read_meas = None                     # MEASUREMENTs of the session's n, checked in place
        self._cpack: P.CommandPacker | None = None
        self._rxm: P.MeasurementMsg | None = None  # the newest measurement, filled in place

    # -- events ----------------------------------------------------------------
    def _event(self, kind: str, message: str) -> None:
        if len(self._events) < self.max_events:
            self._events.append((self._meas.t, kind, message))
        else:
            self._events_dropped += 1

    def events(self) -> list[tuple[float, str, str]]:
        ev, self._events = self._events, []
        if self._events_dropped:
            ev.append((self._meas.t, "hil.events_dropped",
                       f"{self._events_dropped} HIL events not recorded (more than {self.max_events} between drains)"))
            self._events_dropped = 0
        return ev

    # -- packets in ----------------------------------------------------------------
    def _datagram(self, data: bytes, t_rx: int) -> None:
        c = self.counters
        try:
            msg = P.unpack(data, self.sid)
        except ProtocolError as e:
            if e.reason == "session":
                c["foreign"] += 1
                self._event("hil.foreign", f"dropped a packet of another session: {e}")
            else:
                c["malformed"] += 1
                if e.reason == "version":
                    self._version_error = e
                self._event("hil.malformed", f"dropped a {len(data)}-byte datagram: {e}")
            return
        if msg.msg_type not in P.TARGET_TYPES:
            c["malformed"] += 1
            self._event("hil.malformed", f"dropped a {MsgType(msg.msg_type).name} packet: not a target message")
            return
        t = msg.msg_type
        if t == MsgType.STATUS and msg.ack_type == MsgType.HELLO and msg.result != Result.OK:
            # a reply outside a session (REFUSED, BUSY, VERSION: seq 0, no packet of the session,
            # docs/hil-protocol.md 4.8): it never enters the sequence window
            if self._hello is None:
                self._on_status(msg)
            return
        if not self._admit(t, msg.seq, t_rx):
            return
        if t == MsgType.MEASUREMENT:
            if self.target is not None and msg.position.size != self.target.n_iface:
                c["malformed"] += 1
                self._event("hil.malformed", f"measurement with {msg.position.size} DOF, "
                                             f"expected {self.target.n_iface}")
                return
            self._measurement(msg.sample, msg.t_sample_ns, msg.echo_t_ns, msg.echo_dwell_ns, msg.echo_seq,
                              msg.status, msg.state, msg.commands_late, msg.position, msg.force, msg.demand, t_rx)
        elif t == MsgType.STATUS:
            self._on_status(msg)
        elif t == MsgType.HELLO_ACK:
            self._hello = msg

    def _fast_measurement(self, buf, nbytes: int, t_rx: int) -> bool:
        """A MEASUREMENT of the session read in place (the codec's checks); False: not one, see _datagram."""
        v = self._read_meas(buf, nbytes)
        self._punctual = False
        if v is None or v[P.M_SESSION] != self.sid:
            return False
        if self._admit(_MEASUREMENT, v[P.M_SEQ], t_rx):
            n, a = self.n_iface, P.M_ARRAYS
            self._measurement(v[P.M_SAMPLE], v[P.M_T_SAMPLE], v[P.M_ECHO_T], v[P.M_ECHO_DWELL], v[P.M_ECHO_SEQ],
                              v[P.M_STATUS], v[P.M_STATE], v[P.M_COMMANDS_LATE], v[a:a + n], v[a + n:a + 2 * n],
                              v[a + 2 * n:a + 3 * n], t_rx)
        return True

    def _admit(self, msg_type: int, seq: int, t_rx: int) -> bool:
        """The sequence check of a packet of the session (docs/hil-protocol.md 5.1): new, or counted and dropped.

        A jump ahead is accepted up to 2**16, plus 8 for every period since the last packet taken
        (the target sends a MEASUREMENT and the odd STATUS per period: a host that read nothing for
        a while must not take the target's own stream for a jump).
        """
        jump = P.MAX_SEQ_JUMP
        if self._t_last_rx and self._dt_ns:
            jump = min((1 << 31) - 1, jump + 8 * max(0, t_rx - self._t_last_rx) // self._dt_ns)
        v = self._seq_check(seq, jump)
        if v != "new":
            key = {"dup": "duplicate", "far": "seq_jump"}.get(v, "reordered")
            self.counters[key] += 1
            self._event(f"hil.{key}", f"dropped {MsgType(msg_type).name} seq {seq}: {key}")
            return False
        self._t_last_rx = t_rx
        self._refused_recent = False
        return True

    def _measurement(self, s: int, t_sample_ns: int, echo_t_ns: int, echo_dwell_ns: int, echo_seq: int,
                     status: int, state: int, commands_late: int, position, force, demand, t_rx: int) -> None:
        """A MEASUREMENT of the session taken by the sequence check, however it was decoded."""
        c = self.counters
        if s <= self._rx_sample:
            c["reordered"] += 1
            self._event("hil.reordered", f"dropped measurement of sample {s}: sample {self._rx_sample} already in")
            return
        c["rx_measurements"] += 1
        punctual = False
        if self._rx_sample >= 0 and s > self._rx_sample + 1:
            c["gaps"] += s - self._rx_sample - 1
        if self._enabled_from is not None and self.state is Lifecycle.ACTIVE and not self.stepped:
            due = self._anchor_t + (s - self._anchor_s) * self._dt_ns + self._tol_ns
            punctual = t_rx <= due and s == self._rx_sample + 1
            if t_rx > due:                           # an episode of late ones: its first, then its sum
                c["late"] += 1
                if self._late.hit(s, t_rx - due):
                    self._event("hil.late", f"measurement of sample {s} arrived {(t_rx - due) * 1e-3:.0f} us "
                                            f"after its deadline")
            if self._late.n and self._late.over(s, self._episode_quiet, self._episode_span):
                self._sum_late()
        if echo_t_ns and echo_seq != self._last_echo:
            self._last_echo = echo_seq
            rtt = t_rx - echo_t_ns - echo_dwell_ns
            if 0 < rtt < 10**10:
                self._rtt.append(rtt)
        rx = self._rxm
        if rx is None:                               # (before the handshake: any n)
            rx = P.MeasurementMsg(self.sid, 0, 0, s, 0, 0, 0, 0, 0, 0, 0, np.array(position, dtype=float),
                                  np.array(force, dtype=float), np.array(demand, dtype=float))
        elif len(position) == 1:                     # (one DOF: an item costs a tenth of a slice)
            rx.position[0], rx.force[0], rx.demand[0] = position[0], force[0], demand[0]
        else:
            rx.position[:] = position
            rx.force[:] = force
            rx.demand[:] = demand
        rx.sample, rx.t_sample_ns, rx.echo_t_ns, rx.echo_dwell_ns, rx.echo_seq = (s, t_sample_ns, echo_t_ns,
                                                                                   echo_dwell_ns, echo_seq)
        rx.status, rx.state, rx.commands_late = status, state, commands_late
        self._rx, self._rx_t, self._rx_sample = rx, t_rx, s
        self._new_since_tick += 1
        self._punctual = punctual

    def _on_status(self, msg: P.StatusMsg) -> None:
        self._status = msg
        if msg.ack_type == MsgType.BYE and msg.state == TargetState.IDLE:
            self._final = msg
        if msg.ack_type:
            self._acks[msg.ack_type] = msg
            if msg.ack_type == MsgType.HELLO and msg.result != Result.OK:
                self._hello_refusal = msg
        if msg.trip != Trip.NONE and msg.reason:
            if not self._trip_reason:
                self._trip_reason = f"{Trip(msg.trip).name.lower()}: {msg.reason}"
        if msg.ack_type == 0:
            key = (msg.state, msg.trip, msg.reason)
            if key != self._last_unsolicited:        # repetitions are not new events
                self._last_unsolicited = key
                kind = "hil.trip" if msg.trip != Trip.NONE else "hil.target"
                self._event(kind, f"target {TargetState(msg.state).name.lower()}: {msg.reason}")

    def _pump(self, deadline_ns: int, done=None, due_ns: int | None = None) -> bool:
        """Handle datagrams until ``done()`` is true (after draining the socket, unless the measurement
        that made it true came on time and in order: nothing newer is queued behind it) or the deadline.

        Waiting sleeps on the socket, except within ``spin_s`` of ``due_ns`` (when the next
        measurement is due; None: never), where it spins on it. Every datagram is read into one
        buffer; a MEASUREMENT of the session is taken from it in place, anything else is copied for
        :meth:`_datagram`.
        """
        sock, clock, handle, fast = self.sock, self.clock, self._datagram, self._fast_measurement
        recv_into, buf, view, sel = sock.recv_into, self._rbuf, self._rview, select.select
        read_fast = self._read_meas is not None
        if due_ns is None or not self._spin_ns:
            spin_from = spin_to = deadline_ns
        else:
            spin_from, spin_to = due_ns - self._spin_ns, min(deadline_ns, due_ns + self._spin_ns)
        n_handled = 0
        while n_handled < _PUMP_MAX:
            try:
                m = recv_into(buf)
            except BlockingIOError:
                if done is not None and done():
                    return True
                now = clock()
                if now >= deadline_ns:
                    return False
                if now < spin_from or now >= spin_to:
                    try:
                        sel([sock], [], [], ((spin_from if now < spin_from else deadline_ns) - now) * 1e-9)
                    except InterruptedError:
                        pass
                continue
            except ConnectionRefusedError:
                self.counters["refused"] += 1
                self._refused_recent = True
                continue
            except InterruptedError:
                continue
            except OSError as e:
                self._event("hil.socket", f"receive failed: {e}")
                continue
            t_rx = clock()
            if not (read_fast and fast(buf, m, t_rx)):
                handle(bytes(view[:m]), t_rx)
            elif self._punctual and done is not None and done():
                # the sample due, on time: nothing newer can be queued behind it (the next one is a
                # period away), so the read that would find the socket empty (~4 us here) is skipped
                self._punctual = False
                return True
            n_handled += 1
            # a flood must not hold the tick; a backlog (the host was descheduled) is read to its end, so
            # that the tick uses the newest sample and the target's current demand: at 32 a 20 ms stall
            # left the host 170 samples behind, rejoining from a demand the target had long left
            if n_handled & (_BACKLOG_MAX - 1) == 0 and clock() > deadline_ns:
                return done is not None and done()
        return done is not None and done()

    # -- packets out ---------------------------------------------------------------
    def _seq(self) -> int:
        s = self._tx_seq
        self._tx_seq = (s + 1) & P.U32
        return s

    def _send(self, data: bytes) -> None:
        try:
            self.sock.send(data)
        except ConnectionRefusedError:
            self.counters["refused"] += 1
            self._refused_recent = True
        except OSError as e:
            self._event("hil.socket", f"send failed: {e}")

    def _request(self, msg_type: MsgType, make, attempts: int | None = None) -> P.StatusMsg:
        """Send a request until its STATUS acknowledgement arrives (requests are idempotent)."""
        attempts = self.handshake_attempts if attempts is None else attempts
        first = None
        self._acks.pop(msg_type, None)
        timeout = int(self.handshake_timeout_s * 1e9)

        def acked():
            a = self._acks.get(msg_type)
            return a is not None and P.seq_diff(a.ack_seq, first) >= 0

        for _ in range(max(1, attempts)):
            seq = self._seq()
            first = seq if first is None else first
            self._send(make(seq))
            if self._pump(self.clock() + timeout, acked):
                return self._acks[msg_type]
        why = (" (connection refused: nothing listens there)" if self._refused_recent else "")
        raise DriverError(f"HIL target {self.url}: no answer to {msg_type.name} after {attempts} attempts "
                          f"({attempts * self.handshake_timeout_s:g} s){why}")

    # -- lifecycle -----------------------------------------------------------------
    def _on_configure(self) -> None:
        self._reset_link()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.setblocking(False)
            self.sock.connect(self.address)
            self._handshake()
        except BaseException:
            self.sock.close()
            self.sock = None
            raise

    def _handshake(self) -> None:
        self.sid = secrets.randbits(32) or 1
        dt_ns = int(round(self.expect_dt * 1e9)) if self.expect_dt else 0
        wd_ns = int(round(self.watchdog_req_s * 1e9)) if self.watchdog_req_s else 0
        n_req = int(self.expect_n or 0)
        timeout = int(self.handshake_timeout_s * 1e9)
        done = lambda: self._hello is not None or self._hello_refusal is not None or self._version_error  # noqa: E731
        busy_until = self.clock() + int(self.busy_wait_s * 1e9)
        busy_since = None
        while True:
            for _ in range(self.handshake_attempts):
                self._send(P.pack_hello(self.sid, self._seq(), self.clock(), dt_ns=dt_ns, watchdog_ns=wd_ns,
                                        n_iface=n_req))
                if self._pump(self.clock() + timeout, done):
                    break
            r = self._hello_refusal
            if r is None or r.result != Result.BUSY or self.clock() >= busy_until:
                break
            if busy_since is None:                    # another session is open: it may be ending (R16, R18)
                busy_since = self.clock()
                self._event("hil.busy", f"target busy ({r.reason}): asking again for up to {self.busy_wait_s:g} s")
            self._hello_refusal = None
            self._pump(min(busy_until, self.clock() + timeout), lambda: False)
        if busy_since is not None and self._hello is not None:
            self._event("hil.busy", f"session opened after {(self.clock() - busy_since) * 1e-9:.2f} s "
                                    f"of a busy target")
        if self._version_error is not None:
            raise DriverError(f"HIL target {self.url}: protocol mismatch: {self._version_error}")
        if self._hello_refusal is not None:
            r = self._hello_refusal
            waited = f" (still, after asking for {self.busy_wait_s:g} s)" if busy_since is not None else ""
            raise DriverError(f"HIL target {self.url} refused the session: {Result(r.result).name}: {r.reason}"
                              + waited)
        if self._hello is None:
            why = " (connection refused: nothing listens there)" if self._refused_recent else ""
            raise DriverError(f"HIL target {self.url}: no answer to HELLO after {self.handshake_attempts} "
                              f"attempts ({self.handshake_attempts * self.handshake_timeout_s:g} s){why}")
        h = self.target = self._hello
        if h.timing not in P.TIMING_NAMES:
            raise DriverError(f"HIL target {self.url} announces timing {h.timing} in HELLO_ACK; this host knows "
                              + ", ".join(f"{v} ({k})" for k, v in P.TIMINGS.items()))
        self.stepped = h.timing == P.TIMING_STEPPED
        self.dt = h.dt_ns * 1e-9
        self._episode_quiet, self._episode_span = episode_samples(self.dt)   # [samples]
        self.n_iface = int(h.n_iface)
        self._dt_ns = int(h.dt_ns)
        if not self._max_lost_given:     # the outage limit in ticks: 50 ticks are only 5 ms at 10 kHz
            self.max_lost = max(50, int(math.ceil(self.max_outage_s / self.dt - 1e-9)))
        self._tol_ns = self._tolerance_ns()
        n = self.n_iface
        self._meas = Measurement(position=np.zeros(n), force=np.zeros(n))
        self.applied_demand = np.zeros(n)
        self._last_sent = np.zeros(n)
        self._rejoin_step = REJOIN_RATE_SHARE * np.asarray(h.demand_rate_max, dtype=float) * self.dt
        self._read_meas = P.MeasurementReader(n).read
        self._cpack = P.CommandPacker(self.sid, n)
        self._rxm = P.MeasurementMsg(self.sid, 0, 0, -1, 0, 0, 0, 0, 0, 0, 0, np.zeros(n), np.zeros(n), np.zeros(n))
        self._pump(self.clock() + max(timeout, 3 * self._dt_ns), lambda: self._rx is not None)
        if self._rx is not None:
            self._use(self._rx, stale=False)
            self._new_since_tick = 0
        self._event("hil.session", f"session 0x{self.sid:08x} with {h.name or 'target'} at {self.url}: "
                                   f"dt = {self.dt * 1e3:g} ms, n_iface = {n}, watchdog = {h.watchdog_ns * 1e-6:g} ms")

    def _tolerance_ns(self) -> int:
        """The late tolerance at the target's period [ns]: ``late_tolerance_s``, or :data:`LATE_TOLERANCE_SHARE`
        of the period."""
        tol = self.late_tolerance_s if self.late_tolerance_s is not None else LATE_TOLERANCE_SHARE * self.dt
        return int(round(tol * 1e9))

    def _on_activate(self) -> None:
        self._pump(self.clock())                        # what queued up while inactive
        ack = self._request(MsgType.ENABLE, lambda seq: P.pack_enable(self.sid, seq, self.clock()))
        if ack.result != Result.OK:
            raise DriverError(f"HIL target {self.url} refused ENABLE: {Result(ack.result).name}: {ack.reason}")
        self._trip_reason = ""
        self._enabled_from = ack.sample
        if self._rx is not None:                       # ticks start after the newest sample
            self._use(self._rx, stale=False)
            self._new_since_tick = 0
            self._anchor_t, self._anchor_s = self._rx_t, self._rx_sample
        else:
            self._anchor_t, self._anchor_s = self.clock(), ack.sample - 1
        self._lost_consec = 0
        self._last_sent[:] = self._meas.position        # ENABLE: demand := measured position (what a repeat sends)
        self._rejoin, self._rejoin_left, self._rejoin_slewed = False, 0, 0
        self._fresh = True
        self._event("hil.enable", f"drive enabled from sample {ack.sample}")

    def _sum_late(self) -> None:
        n, a, b, worst, _, runs, longest = self._late.take()
        if n > 1:
            self._event("hil.late", f"{n} measurements arrived late between samples {a} and {b} ({runs} run(s), "
                                    f"the longest {longest} in a row; worst {worst * 1e-3:.0f} us after its deadline)")

    def _sum_lost(self) -> None:
        n, a, b, _, _, runs, longest = self._lost.take()
        if n > 1:
            self._event("hil.lost", f"{n} ticks without a new measurement between samples {a} and {b} "
                                    f"({runs} run(s), the longest {longest} in a row)")

    def _on_deactivate(self) -> None:
        self._sum_late()                                # open episodes go on record now
        self._sum_lost()
        self._enabled_from = None
        if self.sock is None:
            return
        if self._target_lost:
            for _ in range(2):                          # best effort: the loss is already reported
                self._send(P.pack_disable(self.sid, self._seq(), self.clock()))
            self._event("hil.disable", "target lost: DISABLE sent without confirmation")
            return
        ramp_ns = int(round(self.ramp_s * 1e9)) if self.ramp_s else 0
        ack = self._request(MsgType.DISABLE, lambda seq: P.pack_disable(self.sid, seq, self.clock(), ramp_ns))
        ramp = (ramp_ns or self.target.ramp_ns) * 1e-9
        first = ack.sample

        def safe():
            m = self._rx
            return m is not None and m.sample >= first and not m.status & Status.ENABLED

        end = self.clock() + int((ramp + 1.0) * 1e9)
        if ramp_ns > self.target.ramp_ns:
            # a ramp longer than the default lasts only while the host is heard (docs/hil-protocol.md
            # R27): say DISABLE again (idempotent) every half watchdog until the drive is off
            every = max(self._dt_ns, self.target.watchdog_ns // 2)
            while not safe() and self.clock() < end:
                self._pump(min(end, self.clock() + every), safe)
                if not safe():
                    self._send(P.pack_disable(self.sid, self._seq(), self.clock(), ramp_ns))
        if not self._pump(end, safe):
            raise DriverError(f"HIL target {self.url}: DISABLE acknowledged but the drive still reports "
                              f"ENABLED {ramp + 1.0:g} s later")
        self._use(self._rx, stale=False)
        self._event("hil.disable", f"drive disabled at sample {self._rx_sample} "
                                   f"(state {TargetState(self._rx.state).name.lower()})")

    def _on_close(self) -> None:
        if self.sock is None:
            return
        try:
            if self._target_lost:                       # one word, in case it is still there
                self._send(P.pack_bye(self.sid, self._seq(), self.clock()))
            else:
                try:
                    ack = self._request(MsgType.BYE, lambda seq: P.pack_bye(self.sid, seq, self.clock()),
                                        attempts=3)
                except DriverError as e:
                    self._event("hil.bye", str(e))
                else:
                    # the session's last STATUS (state IDLE, the final counters) follows the drive's ramp
                    ramp = self.target.ramp_ns if ack.state == TargetState.RAMPING and self.target else 0
                    wait = ramp + int(self.handshake_timeout_s * 1e9)
                    if not self._pump(self.clock() + wait, lambda: self._final is not None):
                        self._event("hil.bye", f"BYE acknowledged, no final STATUS within {wait * 1e-9:g} s")
        finally:
            self.sock.close()
            self.sock = None

    # -- extra requests --------------------------------------------------------------
    def estop(self) -> None:
        """Emergency stop: the target turns the drive off at once and latches ESTOP.

        The next :meth:`read` raises :class:`SafetyStop`; re-enabling needs
        :meth:`deactivate`, :meth:`reset_faults` and :meth:`activate`.
        """
        if self.sock is None:
            raise LifecycleError("UdpRigDriver.estop() needs an open session")
        for _ in range(3):
            self._send(P.pack_estop(self.sid, self._seq(), self.clock()))
        if not self._pump(self.clock() + int(self.handshake_timeout_s * 1e9),
                          lambda: MsgType.ESTOP in self._acks):
            self._event("hil.estop", "ESTOP sent, no acknowledgement yet")
        self._acks.pop(MsgType.ESTOP, None)

    def reset_faults(self) -> None:
        """Clear a latched trip on the target (explicit re-enable path; state INACTIVE)."""
        self._require(Lifecycle.INACTIVE, "reset_faults")
        ack = self._request(MsgType.RESET, lambda seq: P.pack_reset(self.sid, seq, self.clock()))
        if ack.result != Result.OK:
            raise DriverError(f"HIL target {self.url} refused RESET: {Result(ack.result).name}: {ack.reason}")
        self._trip_reason = ""
        self._event("hil.reset", "latched trip cleared")

    # -- hot path ----------------------------------------------------------------------
    def _use(self, msg: P.MeasurementMsg, stale: bool) -> None:
        m = self._meas
        if m.position.size == 1 == msg.position.size:
            m.position[0], m.force[0], self.applied_demand[0] = msg.position[0], msg.force[0], msg.demand[0]
        else:
            m.position[:] = msg.position
            m.force[:] = msg.force
            self.applied_demand[:] = msg.demand
        m.status = msg.status | _STALE if stale else msg.status
        m.t = msg.t_sample_ns * 1e-9
        self._used_sample = msg.sample

    def read(self) -> Measurement:
        """The measurement of the current tick (reused object).

        In the ACTIVE state the first call after a :meth:`write` waits for the
        target's next sample (repeated calls without a write return the same
        measurement); INACTIVE returns the newest sample without waiting.
        """
        st = self.state
        if st is Lifecycle.ACTIVE:
            if self._fresh:
                self._fresh = False
                self._next_tick()
        elif st is Lifecycle.INACTIVE and self.sock is not None:
            self._pump(self.clock())
            if self._rx is not None and self._rx_sample > self._used_sample:
                self._use(self._rx, stale=False)
                self._new_since_tick = 0
        elif st is Lifecycle.UNCONFIGURED:
            raise LifecycleError("UdpRigDriver.read() before configure()")
        return self._meas

    def _next_tick(self) -> None:
        used = self._used_sample
        if self.stepped:     # the target waits for this host's answer (R35): no deadline but the outage limit
            due = self.clock()
            deadline = due + self._outage_ns
        else:                # one period after the last sample used (plus one per lost tick) + tolerance
            due = self._anchor_t + (1 + self._lost_consec) * self._dt_ns
            deadline = due + self._tol_ns
        self._pump(deadline, lambda: self._rx_sample > used, due)
        c = self.counters
        if self._rx_sample > used:
            if self._new_since_tick > 1:
                c["superseded"] += self._new_since_tick - 1
            self._new_since_tick = 0
            msg = self._rx
            self._use(msg, stale=False)
            self._anchor_t, self._anchor_s = self._rx_t, msg.sample
            lost = self._lost_consec
            if self._lost.n and self._lost.over(msg.sample, self._episode_quiet, self._episode_span):
                self._sum_lost()
            if lost or msg.sample > used + 1 or msg.status & _HELD:     # a gap: the next commands rejoin
                gap = msg.sample - used + lost
                self._rejoin, self._rejoin_first = True, True
                self._rejoin_left = max(self._rejoin_left, 2 * gap + 1)
                self._lost_consec = 0
            st = msg.status
            if st & _TRIPS:
                if not self._trip_reason:            # the target repeats its trip STATUS: wait a little
                    wait = min(0.1, 25 * self.dt)
                    self._pump(self.clock() + int(wait * 1e9), lambda: bool(self._trip_reason))
                raise SafetyStop(self._trip_message(st), st)
            if not st & _ENABLED and self._enabled_from is not None and msg.sample >= self._enabled_from:
                raise SafetyStop(f"HIL target {self.url} disabled the drive on its own at sample {msg.sample} "
                                 f"(state {TargetState(msg.state).name.lower()}, status {Status(st)!r})", st)
            return
        # lost: nothing new by the deadline: repeat the last measurement, one period later
        c["lost"] += 1
        self._lost_consec += 1
        m = self._meas
        m.status |= _STALE
        m.t += self.dt
        if self._lost.hit(used + self._lost_consec):   # the first of an episode; its end sums it up
            self._event("hil.lost", f"no new measurement by the deadline: repeated sample {used} (STALE)")
        now = self.clock()
        silent = (now - self._t_last_rx) * 1e-9
        if self._lost_consec >= self.max_lost or silent >= self.max_outage_s:
            self._target_lost = True
            why = ("; the target answers 'connection refused': its process is gone or it stopped listening"
                   if self._refused_recent or c["refused"] else "")
            raise SafetyStop(f"lost the HIL target {self.url}: no measurement for {silent * 1e3:.1f} ms "
                             f"({self._lost_consec} ticks in a row; limits max_lost = {self.max_lost}, "
                             f"max_outage = {self.max_outage_s * 1e3:g} ms){why}",
                             int(m.status) | Status.STALE)

    def _trip_message(self, st: int) -> str:
        flags = Status(st & P.TRIP_FLAGS)
        why = self._trip_reason or (self._status.reason if self._status is not None and self._status.trip else "")
        return (f"HIL target {self.url} went to its safe state: {flags!r}"
                + (f" ({why})" if why else "") + f" at t = {self._meas.t:.4f} s")

    def write(self, command: Command) -> None:
        """Send the COMMAND answering the current tick's sample (applied at the next one).

        In a tick without a new measurement (lost: :meth:`read` returned it STALE) the last command
        goes again as it was, whatever ``command`` says: it answers the same sample, and the target
        takes it for a repeat, no new demand (docs/hil-protocol.md R3). After a gap the demand
        rejoins the host's within the target's demand-rate limit (:data:`REJOIN_RATE_SHARE`).
        """
        if self.state is not Lifecycle.ACTIVE:
            raise LifecycleError(f"UdpRigDriver.write() needs state 'active', it is '{self.state.value}'")
        d = command.position_demand
        if len(d) != self.n_iface:
            raise ValueError(f"position_demand has {len(d)} entries, the target has n_iface = {self.n_iface}")
        if self._lost_consec:        # no new measurement: the last command again, as it was (a repeat; R3)
            d = self._last_sent
        elif self._rejoin:
            d = self._rejoin_demand(d)
        self._send(self._cpack.pack(self._seq(), self.clock(), self._used_sample,
                                    d.tolist() if type(d) is np.ndarray else d, command.enable))  # (floats pack faster)
        self._last_sent[:] = d
        self.counters["tx_commands"] += 1
        self._fresh = True

    def _rejoin_demand(self, d: np.ndarray) -> np.ndarray:
        """``d`` within the step of :data:`REJOIN_RATE_SHARE` from the target's demand (first) or the last sent."""
        ref = (self.applied_demand if self._rejoin_first else self._last_sent).tolist()
        self._rejoin_first = False
        step = self._rejoin_step.tolist()     # (plain floats: numpy on n <= 16 values cost 18 us a command here)
        left = self._rejoin_left
        want = d.tolist()
        if left <= 0 or all(abs(x - r) <= s for x, r, s in zip(want, ref, step)):
            if self._rejoin_slewed:
                self._event("hil.rejoin", f"the demand rejoined the host's after {self._rejoin_slewed} slewed "
                                          f"command(s)" + ("" if left > 0 else " (the rejoin's budget is spent)"))
            self._rejoin, self._rejoin_left, self._rejoin_slewed = False, 0, 0
            return d
        if not self._rejoin_slewed:
            far = max(abs(x - r) for x, r in zip(want, ref))
            self._event("hil.rejoin", f"after a gap the host's demand is {far * 1e3:.3g} mm from the target's: "
                                      f"slewed at {REJOIN_RATE_SHARE:g} x the demand-rate limit until it rejoins")
        self._rejoin_left = left - 1
        self._rejoin_slewed += 1
        self.counters["rejoin_slewed"] += 1
        return np.array([r - s if x < r - s else (r + s if x > r + s else x) for x, r, s in zip(want, ref, step)])

    # -- facts and figures -------------------------------------------------------------
    def describe(self) -> dict:
        d = {"driver": "UdpRigDriver", "url": self.url, "protocol_version": P.VERSION}
        h = self.target
        if h is not None:
            d.update({"target": h.name, "control_period_s": h.dt_ns * 1e-9, "n_iface": h.n_iface,
                      "watchdog_s": h.watchdog_ns * 1e-9, "ramp_s": h.ramp_ns * 1e-9,
                      "limits": {"position_min_m": h.position_min.tolist(), "position_max_m": h.position_max.tolist(),
                                 "velocity_m_s": h.velocity_max.tolist(), "force_n": h.force_max.tolist(),
                                 "demand_rate_m_s": h.demand_rate_max.tolist()},
                      "timing": P.TIMING_NAMES[h.timing],
                      "late_tolerance_s": self._tol_ns * 1e-9, "max_lost": self.max_lost,
                      "max_outage_s": self.max_outage_s})
        return d

    def stats(self) -> dict:
        """Link figures: round trip [us], the counts of every anomaly, the target's counters.

        ``target`` holds the counters of the target's newest STATUS; ``session_over`` says whether that
        is the session's last one (after :meth:`close`: the final counters).
        """
        rtt = self._rtt.values().astype(np.float64) * 1e-3
        if rtt.size:
            p50, p99 = np.percentile(rtt, [50, 99])
            r = {"n": int(rtt.size), "p50_us": round(float(p50), 1), "p99_us": round(float(p99), 1),
                 "max_us": round(float(rtt.max()), 1)}
        else:
            r = {"n": 0, "p50_us": None, "p99_us": None, "max_us": None}
        out = {"rtt": r, **self.counters, "session_over": self._final is not None}
        if self._status is not None:
            out["target"] = self._status.counter_dict()
        if self._rx is not None:
            out.setdefault("target", {})["commands_late_last"] = int(self._rx.commands_late)
        return out

    def rtt_ns(self) -> np.ndarray:
        """Every round trip measured [ns] (network and stacks, the target's dwell removed)."""
        return self._rtt.values()

