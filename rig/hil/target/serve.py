"""``rig serve``: the rig emulator, a real-time target behind the HIL wire protocol.

It runs a :class:`rig.driver.RigDriver` (by default the embedded
:class:`rig.sim.rig.SimRig` built by :func:`rig.sim.rig.make_sim_rig` from the
experiment configuration) behind the UDP protocol of docs/hil-protocol.md,
as its own process, paced in real time by :class:`rig.pacing.Pacer` at
the rig's ``dt``. It is the clock master: it samples at its own period, and
the host follows.

Target-side safety, independent of the host: the watchdog (no valid command
for ``--watchdog-ms`` -> ramp to the hold position and disable), the limits
(position, velocity, force, demand rate -> trip, latched until RESET),
ESTOP (drive off at once, latched) and ramp-to-zero on DISABLE and BYE.

Usage::

    rig serve [--config FILE] [--set KEY=VALUE ...] [--host 127.0.0.1] [--port 0]
              [--watchdog-ms 20] [--once] [--faults SPEC]

It prints ``listening udp://HOST:PORT`` on stdout (flushed) when ready; a
diagnostic log goes to stderr. ``--faults`` injects faults for tests, e.g.
``drop=0.05,seed=1`` or ``outage=0.3:0.02`` (see :func:`parse_faults`).
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import json
import math
import pathlib
import random
import select
import signal
import socket
import sys
import time
from dataclasses import dataclass, field
from typing import Callable

import numpy as np

from rig.driver import Command, Lifecycle, RigDriver, SafetyStop, Status
from rig.hil import protocol as P
from rig.hil.protocol import MsgType, ProtocolError, Result, TargetState, Trip
from rig.pacing import OverrunStop, Pacer

__all__ = ["Emulator", "TargetLimits", "FaultSpec", "parse_faults", "parse_limits", "load_factory",
           "register", "run", "main"]

DEFAULT_FACTORY = "rig.sim.rig:make_sim_rig"
_RECV_MAX = 2048
_DRAIN_MAX = 256                 # datagrams processed per drain call (bounded)
_ENABLED_STATES = (TargetState.ENABLED, TargetState.RAMPING)
_DEMAND_HELD = int(Status.DEMAND_HELD)
_ANNOUNCE_EVERY = 10             # samples between repetitions of an unanswered trip STATUS


# -- configuration of the emulator ---------------------------------------------
@dataclass
class TargetLimits:
    """Limits the target enforces on its own (same value for every DOF)."""

    position_min: float = -0.05      # [m]
    position_max: float = 0.05       # [m]
    velocity_max: float = 5.0        # [m/s]
    force_max: float = 5000.0        # [N]
    demand_rate_max: float = 10.0    # [m/s]

    def describe(self) -> dict:
        return dict(self.__dict__)


def parse_limits(text: str | None, rig_cfg: dict | None = None) -> TargetLimits:
    """``position=0.03,velocity=2,force=800,rate=5`` (SI). Defaults: the rig's finite
    ``rig.limits`` of the configuration, else :class:`TargetLimits`' values."""
    lim = TargetLimits()
    rl = (rig_cfg or {}).get("limits", {})
    if math.isfinite(rl.get("position_m", math.inf)):
        lim.position_min, lim.position_max = -float(rl["position_m"]), float(rl["position_m"])
    if math.isfinite(rl.get("velocity_m_s", math.inf)):
        lim.velocity_max = float(rl["velocity_m_s"])
    if math.isfinite(rl.get("force_n", math.inf)):
        lim.force_max = float(rl["force_n"])
    for item in filter(None, (s.strip() for s in (text or "").split(","))):
        key, _, val = item.partition("=")
        try:
            v = float(val)
        except ValueError:
            raise ValueError(f"--limits {item!r}: expected KEY=NUMBER") from None
        if not v > 0:
            raise ValueError(f"--limits {item!r}: must be > 0")
        if key == "position":
            lim.position_min, lim.position_max = -v, v
        elif key == "position_min":
            lim.position_min = -abs(v)
        elif key == "position_max":
            lim.position_max = v
        elif key == "velocity":
            lim.velocity_max = v
        elif key == "force":
            lim.force_max = v
        elif key == "rate":
            lim.demand_rate_max = v
        else:
            raise ValueError(f"--limits {item!r}: unknown key '{key}' "
                             "(position, position_min, position_max, velocity, force, rate)")
    return lim


@dataclass
class FaultSpec:
    """Faults injected by the emulator (for tests). Probabilities are per packet."""

    seed: int = 0
    drop: float = 0.0          # drop outgoing packets
    drop_in: float = 0.0       # drop incoming packets
    dup: float = 0.0           # send outgoing packets twice
    reorder: float = 0.0       # hold an outgoing measurement back and send it after the next one
    late: float = 0.0          # delay an outgoing measurement by late_s
    late_s: float = 0.002
    garbage: float = 0.0       # after a measurement, also send a garbage datagram
    foreign: float = 0.0       # after a measurement, also send one of another session
    outages: list = field(default_factory=list)   # [(start_s, duration_s)] after the first ENABLE

    @property
    def active(self) -> bool:
        return bool(self.drop or self.drop_in or self.dup or self.reorder or self.late or self.garbage
                    or self.foreign or self.outages)


def parse_faults(spec: str | None) -> FaultSpec:
    """Parse ``--faults``: comma-separated items.

    ``seed=N``, ``drop=P``, ``drop_in=P``, ``dup=P``, ``reorder=P``,
    ``late=P:SECONDS``, ``garbage=P``, ``foreign=P`` and (repeatable)
    ``outage=START:DURATION`` in seconds after the session's first ENABLE,
    during which nothing is sent or received (a pulled cable).
    """
    f = FaultSpec()
    for item in filter(None, (s.strip() for s in (spec or "").split(","))):
        key, sep, val = item.partition("=")
        if not sep:
            raise ValueError(f"--faults {item!r}: expected KEY=VALUE")
        try:
            if key == "seed":
                f.seed = int(val)
            elif key in ("drop", "drop_in", "dup", "reorder", "garbage", "foreign"):
                p = float(val)
                if not 0.0 <= p <= 1.0:
                    raise ValueError
                setattr(f, key, p)
            elif key == "late":
                p, _, s = val.partition(":")
                f.late = float(p)
                if s:
                    f.late_s = float(s)
                if not (0.0 <= f.late <= 1.0 and f.late_s >= 0):
                    raise ValueError
            elif key == "outage":
                a, _, b = val.partition(":")
                t0, d = float(a), float(b)
                if not (t0 >= 0 and d > 0):
                    raise ValueError
                f.outages.append((t0, d))
            else:
                raise KeyError(key)
        except KeyError:
            raise ValueError(f"--faults {item!r}: unknown fault '{key}' (seed, drop, drop_in, dup, "
                             "reorder, late, garbage, foreign, outage)") from None
        except ValueError:
            raise ValueError(f"--faults {item!r}: bad value") from None
    return f


def load_factory(spec: str) -> Callable:
    """``module:callable`` or ``path/to/file.py:callable`` -> the callable ``f(config, seed) -> RigDriver``."""
    mod_name, sep, attr = spec.rpartition(":")
    if not sep or not mod_name or not attr:
        raise ValueError(f"--rig {spec!r}: expected MODULE:CALLABLE or FILE.py:CALLABLE")
    if mod_name.endswith(".py"):
        path = pathlib.Path(mod_name)
        if not path.is_file():
            raise ValueError(f"--rig {spec!r}: no such file '{mod_name}'")
        s = importlib.util.spec_from_file_location(f"_rig_factory_{path.stem}", path)
        mod = importlib.util.module_from_spec(s)
        s.loader.exec_module(mod)
    else:
        mod = importlib.import_module(mod_name)
    try:
        return getattr(mod, attr)
    except AttributeError:
        raise ValueError(f"--rig {spec!r}: '{mod_name}' has no '{attr}'") from None


# -- the emulator ----------------------------------------------------------------
class _Session:
    """Per-session state of the target."""

    def __init__(self, sid: int, peer, n: int):
        self.sid = sid
        self.peer = peer
        self.seq_check = P.SeqWindow().check   # the host's sequence numbers: 'new', 'dup' or 'old'
        self.tx_seq = 0
        self.state = TargetState.DISABLED
        self.trip = Trip.NONE
        self.trip_flags = 0
        self.reason = ""
        self.k_sent = -1           # last sample sent
        self.enable_k = 0
        self.t_enable_ns = None    # first ENABLE (fault-injection time base)
        self.last_cmd_ns = 0
        self.last_rx_ns = 0
        self.cmd_new = False
        self.cmd_sample = -1
        self.cmd_seq = 0
        self.cmd_t = 0
        self.cmd_rx_ns = 0
        self.cmd_enable = True
        self.cmd_demand = [0.0] * n
        self.echo_seq = 0
        self.echo_t = 0
        self.echo_rx_ns = 0
        self.u = [0.0] * n         # demand applied over the current period (floats: cheaper than numpy)
        self.hold = [0.0] * n      # the hold position (rest: zero)
        self.ramp_from = [0.0] * n
        self.ramp_k0 = 0
        self.ramp_n = 1
        self.ramp_end = TargetState.DISABLED
        self.bye = False
        self.bye_seq = 0
        self.announce_k = -1       # re-send the trip STATUS at this sample (-1: no)
        self.saturated = False
        self.prev_pos = None
        self.cmd_hist = []         # [(sample answered, demand)] of the last two applied commands
        self.counters = dict.fromkeys(P.COUNTER_NAMES, 0)


class Emulator:
    """The target: a RigDriver behind the HIL protocol, paced at the rig's ``dt``.

    Parameters
    ----------
    make_rig : ``make_rig() -> RigDriver`` (unconfigured); called once per session.
    host, port : where to bind (port 0: pick a free one).
    watchdog_s : no valid command for this long while enabled -> trip (a host may ask for less).
    ramp_s : default ramp time to the hold position (DISABLE, BYE, trips).
    session_timeout_s : no packet from the host for this long -> the session ends.
    limits : :class:`TargetLimits`.
    faults : :class:`FaultSpec` (tests).
    once : return after one session.
    max_seconds : stop serving after this long (0: no limit).
    extrapolate_s : when the newest command answers an older sample than the one now due (it
        came late, or none came), project it along the slope of the last two commands (per sample
        they answer), for at most this long past it (0: never; a late command is then used as it
        is, a missing one holds the demand).
    """

    def __init__(self, make_rig: Callable[[], RigDriver], *, host: str = "127.0.0.1", port: int = 0,
                 watchdog_s: float = 0.020, ramp_s: float = 0.1, session_timeout_s: float = 5.0,
                 limits: TargetLimits | None = None, faults: FaultSpec | None = None,
                 spin_s: float = 200e-6, max_consecutive_overruns: int = 100, once: bool = False,
                 max_seconds: float = 0.0, log=None, quiet: bool = False, extrapolate_s: float = 0.005):
        self.make_rig = make_rig
        self.host, self.port = host, int(port)
        self.watchdog_ns = int(round(watchdog_s * 1e9))
        self.ramp_ns = int(round(ramp_s * 1e9))
        self.session_timeout_ns = int(round(session_timeout_s * 1e9))
        self.limits = limits or TargetLimits()
        self.faults = faults or FaultSpec()
        self.spin_s = spin_s
        if not (math.isfinite(extrapolate_s) and extrapolate_s >= 0.0):
            raise ValueError(f"extrapolate_s must be >= 0 s, got {extrapolate_s!r}")
        self.extrapolate_s = float(extrapolate_s)
        self.max_consecutive_overruns = max_consecutive_overruns
        self.once = once
        self.max_seconds = float(max_seconds)
        self.log = log if log is not None else sys.stderr
        self.quiet = quiet
        self.clock = time.perf_counter_ns
        self.sock: socket.socket | None = None
        self.rig: RigDriver | None = None
        self.s: _Session | None = None
        self.stop_requested = False
        self.sessions = 0
        self.idle_counters = {"malformed": 0, "foreign": 0}
        self._rng = random.Random(self.faults.seed)
        self._held: bytes | None = None          # reorder fault: one packet held back
        self._delayed: list[tuple[int, bytes]] = []
        self._deadline_ns = None
        self.last_summary: dict | None = None

    # -- logging ---------------------------------------------------------------
    def _log(self, text: str) -> None:
        if not self.quiet:
            print(f"[rig serve] {text}", file=self.log, flush=True)

    # -- setup -------------------------------------------------------------------
    def open(self) -> tuple[str, int]:
        """Build the rig and bind the socket; return the bound (host, port)."""
        self._new_rig()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind((self.host, self.port))
        except OSError:
            self.sock.close()
            self.sock = None
            raise
        self.sock.setblocking(False)
        self.host, self.port = self.sock.getsockname()[:2]
        return self.host, self.port

    def _new_rig(self) -> None:
        rig = self.make_rig()
        if not isinstance(rig, RigDriver):
            raise TypeError(f"the rig factory returned {type(rig).__name__}, not a RigDriver")
        rig.configure()
        self.rig = rig
        n = int(rig.n_iface)
        if not 1 <= n <= P.MAX_IFACE:
            raise ValueError(f"rig n_iface = {n} outside 1..{P.MAX_IFACE}")
        self.n = n
        self.dt = float(rig.dt)
        self.dt_ns = int(round(self.dt * 1e9))
        self._extrapolate_n = int(math.floor(self.extrapolate_s / self.dt + 1e-9))
        self.cmd = Command(position_demand=np.zeros(n), enable=False)
        self._rig_dead = False
        d = rig.describe()
        self.name = f"{d.get('driver', type(rig).__name__)}:{d.get('model', '')}".rstrip(":")

    def close(self) -> None:
        if self.rig is not None:
            try:
                self.rig.close()
            except Exception as e:     # noqa: BLE001 - closing is best effort
                self._log(f"closing the rig failed: {e}")
            self.rig = None
        if self.sock is not None:
            self.sock.close()
            self.sock = None

    # -- packets out ---------------------------------------------------------------
    def _in_outage(self, now: int) -> bool:
        s = self.s
        if not self.faults.outages or s is None or s.t_enable_ns is None:
            return False
        t = (now - s.t_enable_ns) * 1e-9
        return any(a <= t < a + d for a, d in self.faults.outages)

    def _sendto(self, data: bytes, addr) -> None:
        try:
            self.sock.sendto(data, addr)
        except OSError:
            pass      # an unreachable host is the watchdog's business

    def _send(self, data: bytes, measurement: bool = False) -> None:
        s = self.s
        f = self.faults
        if not f.active:
            self._sendto(data, s.peer)
            return
        now = self.clock()
        if self._in_outage(now):
            return
        rnd = self._rng.random
        if f.drop and rnd() < f.drop:
            return
        if measurement and f.late and rnd() < f.late:
            self._delayed.append((now + int(f.late_s * 1e9), data))
            return
        if measurement and f.reorder and self._held is None and rnd() < f.reorder:
            self._held = data
            return
        self._sendto(data, s.peer)
        if f.dup and rnd() < f.dup:
            self._sendto(data, s.peer)
        if self._held is not None and measurement:
            self._sendto(self._held, s.peer)
            self._held = None
        if measurement and f.garbage and rnd() < f.garbage:
            if rnd() < 0.5:
                junk = bytes(self._rng.getrandbits(8) for _ in range(self._rng.randint(1, 120)))
            else:                                   # a real packet with one bit flipped: CRC catches it
                b = bytearray(data)
                i = self._rng.randrange(len(b))
                b[i] ^= 1 << self._rng.randrange(8)
                junk = bytes(b)
            self._sendto(junk, s.peer)
        if measurement and f.foreign and rnd() < f.foreign:
            other = (s.sid ^ 0x5A5A5A5A) or 1
            self._sendto(P.pack_status(other, self._rng.getrandbits(32), now, ack_type=0, result=0,
                                       state=TargetState.ENABLED, trip=0, ack_seq=0, status=0, sample=0,
                                       reason="a packet of another session"), s.peer)

    def _flush_delayed(self, now: int) -> None:
        if self._delayed:
            due = [d for d in self._delayed if d[0] <= now]
            if due:
                self._delayed = [d for d in self._delayed if d[0] > now]
                for _, data in due:
                    if not self._in_outage(now):
                        self._sendto(data, self.s.peer)

    def _next_seq(self) -> int:
        s = self.s
        seq = s.tx_seq
        s.tx_seq = (seq + 1) & P.U32
        return seq

    def _status_packet(self, ack_type: int, ack_seq: int, result: int, reason: str = "",
                       sample: int | None = None) -> bytes:
        s = self.s
        c = s.counters
        return P.pack_status(s.sid, self._next_seq(), self.clock(), ack_type=ack_type, result=result,
                             state=s.state, trip=s.trip, ack_seq=ack_seq, status=self._status_word(),
                             sample=s.k_sent + 1 if sample is None else sample,
                             counters=[c[k] for k in P.COUNTER_NAMES], reason=reason or s.reason)

    def _ack(self, msg, result: int = Result.OK, reason: str = "") -> None:
        self._send(self._status_packet(msg.msg_type, msg.seq, result, reason))

    def _status_word(self) -> int:
        s = self.s
        st = s.trip_flags
        if s.state in _ENABLED_STATES:
            st |= Status.ENABLED
        if s.saturated:
            st |= Status.DEMAND_SATURATED
        return int(st)

    def _hello_ack(self, sid: int, addr, watchdog_ns: int, state: int, seq: int) -> bytes:
        L, n = self.limits, self.n
        return P.pack_hello_ack(sid, seq, self.clock(), dt_ns=self.dt_ns, watchdog_ns=watchdog_ns,
                                ramp_ns=self.ramp_ns, session_timeout_ns=self.session_timeout_ns,
                                n_iface=n, state=state, name=self.name,
                                position_min=[L.position_min] * n, position_max=[L.position_max] * n,
                                velocity_max=[L.velocity_max] * n, force_max=[L.force_max] * n,
                                demand_rate_max=[L.demand_rate_max] * n)

    # -- packets in ----------------------------------------------------------------
    def _poll_sleep(self, seconds: float) -> None:
        """The pacer's sleep: wait on the socket, handle what arrives."""
        try:
            r, _, _ = select.select([self.sock], [], [], max(0.0, seconds))
        except InterruptedError:
            return
        if r:
            self._drain()

    def _drain(self) -> None:
        sock = self.sock
        for _ in range(_DRAIN_MAX):
            try:
                data, addr = sock.recvfrom(_RECV_MAX)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                continue
            self._datagram(data, addr, self.clock())

    def _datagram(self, data: bytes, addr, now: int) -> None:
        s = self.s
        f = self.faults
        if s is not None and f.active:
            if self._in_outage(now) or (f.drop_in and self._rng.random() < f.drop_in):
                return
        try:
            msg = P.unpack(data)
        except ProtocolError as e:
            self._count("malformed")
            if e.reason == "version" and e.msg_type == MsgType.HELLO and e.session:
                # answer in our version so that the host can say what is wrong
                pkt = P.pack_status(e.session, 0, now, ack_type=MsgType.HELLO, result=Result.VERSION,
                                    state=TargetState.IDLE, trip=0, ack_seq=0, status=0, sample=0,
                                    reason=f"target speaks protocol version {P.VERSION}")
                self._sendto(pkt, addr)
            return
        if msg.msg_type not in P.HOST_TYPES:
            self._count("malformed")
            return
        if s is None:
            if msg.msg_type == MsgType.HELLO:
                self._start_session(msg, addr, now)
            else:
                self._count("foreign")
            return
        if addr != s.peer or msg.session != s.sid:
            if msg.msg_type == MsgType.HELLO:
                self._sendto(P.pack_status(msg.session, 0, now, ack_type=MsgType.HELLO, result=Result.BUSY,
                                           state=s.state, trip=0, ack_seq=msg.seq, status=0, sample=0,
                                           reason=f"busy: serving {s.peer[0]}:{s.peer[1]}"), addr)
            self._count("foreign")
            return
        verdict = s.seq_check(msg.seq)
        if verdict != "new":
            s.counters["duplicate_or_old"] += 1
            return
        s.last_rx_ns = now
        t = msg.msg_type
        if t != MsgType.COMMAND:
            s.announce_k = -1                # the host has reacted: stop repeating the trip STATUS
        if t == MsgType.COMMAND:
            self._on_command(msg, now)
        elif t == MsgType.HELLO:        # our HELLO_ACK was lost: answer again
            self._send(self._hello_ack(s.sid, addr, self._session_watchdog, s.state, self._next_seq()))
        elif t == MsgType.ENABLE:
            self._on_enable(msg, now)
        elif t == MsgType.DISABLE:
            self._on_disable(msg)
        elif t == MsgType.ESTOP:
            if not (s.state == TargetState.TRIPPED and s.trip_flags & Status.ESTOP):   # idempotent
                self._trip(Trip.ESTOP, int(Status.ESTOP), "emergency stop requested by the host", immediate=True)
                s.announce_k = -1            # acknowledged right here
            self._ack(msg)
        elif t == MsgType.RESET:
            self._on_reset(msg)
        elif t == MsgType.BYE:
            self._on_bye(msg)

    def _count(self, key: str) -> None:
        if self.s is not None:
            self.s.counters[key] += 1
        else:
            self.idle_counters[key] += 1

    # -- requests ------------------------------------------------------------------
    def _start_session(self, msg: P.HelloMsg, addr, now: int) -> None:
        reason = ""
        if msg.dt_ns and msg.dt_ns != self.dt_ns:
            reason = f"period mismatch: target runs dt = {self.dt_ns} ns, host expects {msg.dt_ns} ns"
        elif msg.n_iface and msg.n_iface != self.n:
            reason = f"n_iface mismatch: target has {self.n}, host expects {msg.n_iface}"
        if reason:
            self._sendto(P.pack_status(msg.session, 0, now, ack_type=MsgType.HELLO, result=Result.REFUSED,
                                       state=TargetState.IDLE, trip=0, ack_seq=msg.seq, status=0, sample=0,
                                       reason=reason), addr)
            self._log(f"refused HELLO from {addr[0]}:{addr[1]}: {reason}")
            return
        wd = self.watchdog_ns
        if msg.watchdog_ns:
            wd = max(2 * self.dt_ns, min(int(msg.watchdog_ns), self.watchdog_ns))
        self._session_watchdog = wd
        self.s = s = _Session(msg.session, addr, self.n)
        s.seq_check(msg.seq)
        s.last_rx_ns = now
        if self.rig.state is Lifecycle.INACTIVE:
            self.rig.activate()
        self._send(self._hello_ack(s.sid, addr, wd, s.state, self._next_seq()))
        self._log(f"session 0x{s.sid:08x} from {addr[0]}:{addr[1]}: dt = {self.dt * 1e3:g} ms, "
                  f"n_iface = {self.n}, watchdog = {wd * 1e-6:g} ms, rig {self.name}")

    def _on_enable(self, msg, now: int) -> None:
        s = self.s
        if s.state == TargetState.ENABLED:
            self._ack(msg)
        elif s.state == TargetState.DISABLED:
            if self._rig_dead:
                self._ack(msg, Result.REFUSED, "the rig is stopped (its own interlock): open a new session")
                return
            s.state = TargetState.ENABLED
            s.hold = [0.0] * self.n
            s.u = [float(x) for x in self.rig.read().position]   # demand := measured position
            s.cmd_hist = []
            s.cmd_new = False
            s.enable_k = s.k_sent + 1
            s.last_cmd_ns = now
            if s.t_enable_ns is None:
                s.t_enable_ns = now
            self._ack(msg, reason="enabled")
            self._log(f"enabled at sample {s.enable_k}")
        else:
            self._ack(msg, Result.BAD_STATE, f"{s.state.name.lower()}: {s.reason or 'busy'}"
                      + ("; send RESET first" if s.state == TargetState.TRIPPED else ""))

    def _start_ramp(self, end_state: TargetState, ramp_ns: int = 0) -> None:
        s = self.s
        s.state = TargetState.RAMPING
        s.ramp_from = list(s.u)
        s.ramp_k0 = s.k_sent + 1
        s.ramp_n = max(1, int(round((ramp_ns or self.ramp_ns) / self.dt_ns)))
        s.ramp_end = end_state

    def _on_disable(self, msg) -> None:
        s = self.s
        if s.state == TargetState.ENABLED:
            self._start_ramp(TargetState.DISABLED, int(msg.ramp_ns))
            self._log("disable: ramping to the hold position")
        self._ack(msg)

    def _on_reset(self, msg) -> None:
        s = self.s
        if s.state in _ENABLED_STATES:
            self._ack(msg, Result.BAD_STATE, "reset while the drive is on")
            return
        if s.state == TargetState.TRIPPED:
            if self._rig_dead:
                self._ack(msg, Result.REFUSED, f"not resettable: {s.reason}")
                return
            m = self.rig.read()
            L = self.limits
            bad = ""
            if not all(L.position_min <= x <= L.position_max for x in m.position.tolist()):
                bad = "position still outside its limits"
            elif not all(abs(f) <= L.force_max for f in m.force.tolist()):
                bad = "force still beyond its limit"
            if bad:
                self._ack(msg, Result.REFUSED, bad)
                return
            self._log(f"reset: cleared '{s.reason}'")
            s.state = TargetState.DISABLED
            s.trip, s.trip_flags, s.reason = Trip.NONE, 0, ""
        self._ack(msg)

    def _on_bye(self, msg) -> None:
        s = self.s
        s.bye = True
        s.bye_seq = msg.seq
        if s.state == TargetState.ENABLED:
            self._start_ramp(TargetState.DISABLED)
        self._ack(msg, reason="bye")

    def _on_command(self, msg: P.CommandMsg, now: int) -> None:
        s = self.s
        c = s.counters
        c["commands_received"] += 1
        if msg.demand.size != self.n:
            c["malformed"] += 1
            return
        if msg.sample < s.k_sent:
            c["commands_late"] += 1
        s.echo_seq, s.echo_t, s.echo_rx_ns = msg.seq, msg.t_send_ns, now
        if s.state == TargetState.ENABLED:
            s.cmd_new = True
            s.cmd_sample = msg.sample
            s.cmd_enable = msg.enable
            s.cmd_demand = msg.demand.tolist()
            s.last_cmd_ns = now          # a valid command feeds the watchdog

    # -- safety ----------------------------------------------------------------------
    def _trip(self, trip: Trip, flags: int, reason: str, immediate: bool = False) -> None:
        s = self.s
        if s.trip == Trip.NONE:
            s.trip, s.reason = trip, reason[: P.REASON_SIZE]
        s.trip_flags |= flags
        if immediate or s.state not in _ENABLED_STATES:
            s.state = TargetState.TRIPPED
        elif s.state == TargetState.ENABLED:
            self._start_ramp(TargetState.TRIPPED)
        else:
            s.ramp_end = TargetState.TRIPPED
        self._log(f"trip at sample {s.k_sent + 1}: {reason}")
        self._send(self._status_packet(0, 0, Result.OK, reason))
        s.announce_k = s.k_sent + 1 + _ANNOUNCE_EVERY

    def _check(self, pos: list, force: list, now: int) -> None:
        s, L = self.s, self.limits
        if s.state == TargetState.ENABLED and now - s.last_cmd_ns > self._session_watchdog:
            self._trip(Trip.WATCHDOG, int(Status.WATCHDOG),
                       f"watchdog: no valid command for {(now - s.last_cmd_ns) * 1e-6:.1f} ms "
                       f"(limit {self._session_watchdog * 1e-6:g} ms)")
        prev = s.prev_pos
        if s.state in _ENABLED_STATES and s.trip == Trip.NONE:
            lo, hi, fmax = L.position_min, L.position_max, L.force_max
            for i, x in enumerate(pos):
                if not lo <= x <= hi:                      # also NaN
                    self._trip(Trip.POSITION, int(Status.POSITION_LIMIT),
                               f"position {x:.4g} m outside [{lo:g}, {hi:g}] m (DOF {i})")
                    break
                if not abs(force[i]) <= fmax:
                    self._trip(Trip.FORCE, int(Status.FORCE_LIMIT),
                               f"|force| {abs(force[i]):.4g} N > {fmax:g} N (DOF {i})")
                    break
                if prev is not None:
                    v = abs(x - prev[i]) / self.dt
                    if v > L.velocity_max:
                        self._trip(Trip.VELOCITY, int(Status.VELOCITY_LIMIT),
                                   f"velocity {v:.4g} m/s > {L.velocity_max:g} m/s (DOF {i})")
                        break
        s.prev_pos = pos

    def _demand(self) -> bool:
        """Set ``s.u`` for the coming period; return the drive's enable."""
        s = self.s
        if s.state == TargetState.ENABLED:
            new, s.cmd_new = s.cmd_new, False
            h = s.cmd_hist
            if new:
                if not s.cmd_enable:
                    h.clear()
                    return True
                if h and h[-1][0] >= s.cmd_sample:
                    h.clear()
                h.append((s.cmd_sample, s.cmd_demand))
                del h[:-2]
            elif not h:                              # (counted and flagged DEMAND_HELD in _tick)
                return True                          # hold the last demand
            # the command due now answers sample k_sent - 1; a late or missing one is projected
            # along the slope of the newest two, per sample they answer, within the horizon
            j1, d1 = h[-1]
            ahead = s.k_sent - 1 - j1
            if len(h) == 2 and 0 < ahead <= self._extrapolate_n:
                j0, d0 = h[0]
                r = ahead / (j1 - j0)
                return self._apply([b + (b - a) * r for a, b in zip(d0, d1)])
            return self._apply(d1) if new else True  # on time (or no slope yet); else hold
        return self._ramp_or_off()

    def _apply(self, demand: list) -> bool:
        """Check ``demand`` against the target's limits and make it ``s.u`` (ENABLED only)."""
        s, L = self.s, self.limits
        lo, hi = L.position_min, L.position_max
        max_step = L.demand_rate_max * self.dt * (1 + 1e-9)
        new = []
        sat = False
        for i, x in enumerate(demand):
            if x != x or x in (math.inf, -math.inf):
                self._trip(Trip.FAULT, int(Status.FAULT), f"non-finite position demand {x} (DOF {i})")
                return self._demand()
            if x < lo or x > hi:
                x = lo if x < lo else hi
                sat = True
            if abs(x - s.u[i]) > max_step:
                self._trip(Trip.DEMAND_RATE, int(Status.VELOCITY_LIMIT),
                           f"demand rate {abs(x - s.u[i]) / self.dt:.4g} m/s > {L.demand_rate_max:g} m/s")
                return self._demand()
            new.append(x)
        s.saturated = sat
        s.u = new
        return True

    def _ramp_or_off(self) -> bool:
        s = self.s
        if s.state == TargetState.RAMPING:
            i = s.k_sent + 1 - s.ramp_k0
            a = min(1.0, (i + 1) / s.ramp_n)
            s.u = [f + (h - f) * a for f, h in zip(s.ramp_from, s.hold)]
            if a >= 1.0:
                s.state = s.ramp_end
                self._log(f"ramp done at sample {s.k_sent + 1}: {s.state.name.lower()}")
                self._send(self._status_packet(0, 0, Result.OK, s.reason or "disabled"))
            return True
        return False                                 # drive off: the rig holds

    # -- the session loop -------------------------------------------------------------
    def _tick(self, pacer: Pacer) -> None:
        s = self.s
        pacer.wait()
        self._drain()
        now = self.clock()
        if self._delayed:
            self._flush_delayed(now)
        rig = self.rig
        m = rig.read()
        pos, force = m.position.tolist(), m.force.tolist()
        self._check(pos, force, now)
        if m.status & P.TRIP_FLAGS and s.trip == Trip.NONE and not self._rig_dead:
            self._trip(Trip.RIG, int(m.status) & P.TRIP_FLAGS, "the rig reports an interlock")
        k = s.k_sent + 1
        status = self._status_word() | (int(m.status) & P.TRIP_FLAGS)
        if not s.cmd_new and s.state == TargetState.ENABLED and k > s.enable_k:
            s.counters["samples_without_command"] += 1
            status |= _DEMAND_HELD           # _demand() extrapolates or holds the demand from this sample on
        t_tx = self.clock()
        dwell = t_tx - s.echo_rx_ns if s.echo_t else 0
        pkt = P.pack_measurement(s.sid, self._next_seq(), t_tx, sample=k, t_sample_ns=int(round(m.t * 1e9)),
                                 echo_t_ns=s.echo_t, echo_dwell_ns=dwell, echo_seq=s.echo_seq,
                                 status=status,
                                 state=s.state, commands_late=s.counters["commands_late"],
                                 position=pos, force=force, demand=s.u)
        self._send(pkt, measurement=True)
        s.k_sent = k
        enable = self._demand()
        if not self._rig_dead:
            cmd = self.cmd
            cmd.t = m.t
            cmd.position_demand[:] = s.u
            cmd.enable = enable
            try:
                rig.write(cmd)
            except SafetyStop as e:
                self._rig_dead = True
                self._trip(Trip.RIG, (int(e.status) & P.TRIP_FLAGS) or int(Status.FAULT), str(e), immediate=True)
            except Exception as e:   # noqa: BLE001 - any rig failure is a trip, reported to the host
                self._rig_dead = True
                self._trip(Trip.FAULT, int(Status.FAULT), f"rig error: {type(e).__name__}: {e}", immediate=True)
        if k == s.announce_k:                # the trip STATUS may have been lost: say it again
            self._send(self._status_packet(0, 0, Result.OK))
            s.announce_k = k + _ANNOUNCE_EVERY
        if k & 63 == 0:
            for t, kind, msg in rig.events():
                text = f"{kind}: {msg}"
                self._log(f"rig event t = {t:.4f} s {text}")
                self._send(self._status_packet(0, 0, Result.OK, text[: P.REASON_SIZE]))
        pacer.mark_done()

    def _session(self) -> None:
        s = self.s
        pacer = Pacer(1.0 / self.dt, spin_s=self.spin_s, max_consecutive_overruns=self.max_consecutive_overruns,
                      sleep=self._poll_sleep)
        pacer.start()
        check_every = max(1, int(0.01 / self.dt))
        end_reason = "?"
        try:
            for i in range(1 << 62):
                try:
                    self._tick(pacer)
                except OverrunStop as e:
                    s.counters["overruns"] = pacer.overruns
                    self._trip(Trip.OVERRUN, int(Status.FAULT), str(e)[: P.REASON_SIZE], immediate=False)
                    pacer.consecutive = 0
                if s.bye and s.state not in _ENABLED_STATES:
                    end_reason = "bye"
                    break
                if i % check_every == 0:
                    s.counters["overruns"] = pacer.overruns
                    s.counters["skipped_deadlines"] = pacer.skipped_total
                    now = self.clock()
                    if now - s.last_rx_ns > self.session_timeout_ns and s.state not in _ENABLED_STATES:
                        end_reason = f"no packet from the host for {self.session_timeout_ns * 1e-9:g} s"
                        break
                    if self._expired(now) or self.stop_requested:
                        if s.state == TargetState.ENABLED:
                            self._trip(Trip.FAULT, int(Status.FAULT), "target shutting down")
                        if s.state not in _ENABLED_STATES:
                            end_reason = "shutdown"
                            break
        finally:
            s.counters["overruns"] = pacer.overruns
            s.counters["skipped_deadlines"] = pacer.skipped_total
            if end_reason == "bye":     # a last word with the final counters (the BYE ack may be lost)
                self._send(self._status_packet(MsgType.BYE, s.bye_seq, Result.OK, "session over"))
            self.last_summary = {"session": f"0x{s.sid:08x}", "end": end_reason, "samples": s.k_sent + 1,
                                 "counters": dict(s.counters), "pacing": pacer.stats()}
            self._log("session over: " + json.dumps(self.last_summary))
            self.s = None
            self._held = None
            self._delayed = []

    def _expired(self, now: int) -> bool:
        return self._deadline_ns is not None and now >= self._deadline_ns

    def serve(self) -> int:
        """Serve sessions until ``once`` is done, ``max_seconds`` passed or a stop was requested."""
        if self.sock is None:
            self.open()
        t0 = self.clock()
        self._deadline_ns = t0 + int(self.max_seconds * 1e9) if self.max_seconds > 0 else None
        for _ in range(1 << 62):
            if self.stop_requested or self._expired(self.clock()):
                break
            try:
                r, _, _ = select.select([self.sock], [], [], 0.1)
            except InterruptedError:
                continue
            if not r:
                continue
            self._drain()
            if self.s is None:
                continue
            self._session()
            self.sessions += 1
            if self.once:
                break
            self.rig.close()
            self._new_rig()
        return 0


# -- command line -------------------------------------------------------------------------
def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--config", metavar="FILE", help="experiment TOML file (its [run] and [rig] tables)")
    p.add_argument("--set", metavar="KEY=VALUE", action="append", default=[], dest="overrides",
                   help="override one configuration value (TOML syntax), repeatable; e.g. run.dt=0.001")
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=0, help="UDP port (default 0: pick a free one and print it)")
    p.add_argument("--watchdog-ms", type=float, default=20.0,
                   help="no valid command for this long while enabled: ramp to the hold position, disable")
    p.add_argument("--ramp-ms", type=float, default=100.0, help="ramp time to the hold position (default 100)")
    p.add_argument("--session-timeout", type=float, default=5.0, metavar="S",
                   help="end a session after this long without a packet from the host (default 5 s)")
    p.add_argument("--limits", metavar="SPEC", default=None,
                   help="target-side limits position=M,velocity=M/S,force=N,rate=M/S "
                        "(default: the rig's finite rig.limits, else 0.05 m, 5 m/s, 5000 N, 10 m/s)")
    p.add_argument("--once", action="store_true", help="exit after one session")
    p.add_argument("--max-seconds", type=float, default=0.0, metavar="S",
                   help="stop serving after this long (default 0: no limit)")
    p.add_argument("--faults", metavar="SPEC", default=None,
                   help="inject faults (tests): seed=N,drop=P,drop_in=P,dup=P,reorder=P,late=P:S,"
                        "garbage=P,foreign=P,outage=START:DURATION")
    p.add_argument("--rig", metavar="MODULE:FACTORY", default=DEFAULT_FACTORY,
                   help=f"rig factory f(config, seed) -> RigDriver (default {DEFAULT_FACTORY})")
    p.add_argument("--seed", type=int, default=None, help="seed of the rig (default: run.seed)")
    p.add_argument("--spin-us", type=float, default=200.0, help="pacer spin before each deadline (default 200)")
    p.add_argument("--extrapolate-ms", type=float, default=5.0, metavar="MS",
                   help="project a late or missing command along the slope of the last two commands "
                        "for at most this long past the newest (default 5; 0: never)")
    p.add_argument("--quiet", action="store_true", help="no diagnostic log on stderr")


def register(subparsers) -> argparse.ArgumentParser:
    """Add ``serve`` to the ``rig`` command line."""
    p = subparsers.add_parser("serve", help="run the rig emulator behind the HIL UDP protocol",
                              description=__doc__.split("\n\n")[1] if __doc__ else None)
    _add_arguments(p)
    p.set_defaults(func=run)
    return p


def build_emulator(args) -> Emulator:
    from testconfig.schema import load_config

    cfg = load_config(args.config, args.overrides)
    seed = cfg["run"]["seed"] if args.seed is None else args.seed
    factory = load_factory(args.rig)
    limits = parse_limits(args.limits, cfg.get("rig"))
    faults = parse_faults(args.faults)
    return Emulator(lambda: factory(cfg, seed), host=args.host, port=args.port,
                    watchdog_s=args.watchdog_ms * 1e-3, ramp_s=args.ramp_ms * 1e-3,
                    session_timeout_s=args.session_timeout, limits=limits, faults=faults,
                    spin_s=args.spin_us * 1e-6, once=args.once, max_seconds=args.max_seconds,
                    quiet=args.quiet, extrapolate_s=args.extrapolate_ms * 1e-3)


def run(args) -> int:
    """``rig serve``: returns the exit status."""
    try:
        emu = build_emulator(args)
    except Exception as e:      # noqa: BLE001 - one line, no traceback
        print(f"rig serve: error: {e}", file=sys.stderr)
        return 2
    try:
        host, port = emu.open()
    except Exception as e:      # noqa: BLE001
        print(f"rig serve: error: {type(e).__name__}: {e}", file=sys.stderr)
        emu.close()
        return 2

    def _stop(signum, frame):
        emu.stop_requested = True

    old = {sig: signal.signal(sig, _stop) for sig in (signal.SIGTERM, signal.SIGINT)}
    try:
        emu._log(f"rig {emu.name}, dt = {emu.dt * 1e3:g} ms, n_iface = {emu.n}, limits {emu.limits.describe()}"
                 + (f", faults {emu.faults}" if emu.faults.active else ""))
        print(f"listening udp://{host}:{port}", flush=True)
        return emu.serve()
    finally:
        for sig, h in old.items():
            signal.signal(sig, h)
        emu.close()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="rig serve", description="the rig emulator (HIL target)")
    _add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
