"""The emulated HIL target of ``rig serve``: the simulated rig behind the wire protocol, paced in real time.

The target runs the rig of a test configuration (``[rig]``, which must be
the simulated rig, ``rig.kind = "sim"``) behind the UDP protocol of
docs/hil-protocol.md, as its own process, paced by one
:class:`rig.pacing.Pacer` at the rig's ``dt``. It is the clock master: it
samples at its own period, and the host follows. One module per
responsibility:

* :mod:`rig.hil.target.session` - the protocol's state machine and the
  target's own safety (watchdog, limits, trips, ESTOP, ramps on DISABLE and
  BYE), without socket, clock or rig;
* :mod:`rig.hil.target.shaping` - which demand each period gets;
* :mod:`rig.hil.target.link` - the socket, and the faults tests inject;
* this module - the loop, and building the target from a configuration:
  its settings from ``[target]``, its faults from ``[target.faults]``, its
  limits the tighter of ``[target]`` and the rig's own ``[rig.limits]``
  (:func:`target_limits`).

With ``[target] timing = "stepped"`` (docs/hil-protocol.md R35) the target
takes each sample while ENABLED once the host has answered the last one (or
trips its watchdog), and paces at ``dt`` otherwise: the link, its protocol and
its one sample of delay without the timing of the machine it runs on.

Each sample: drain the link, read the rig, the session's step (watchdog,
limits, MEASUREMENT out, the demand), send, write the rig. Between samples
the pacer sleeps on the socket, then spins to the deadline reading it, so
every datagram is handled (and its arrival stamped) as it comes; during a
session the garbage collector is frozen and off (a collection costs tens of
microseconds, a period at 10 kHz is 100). The command line is
:mod:`rigcli.serve`.
"""
from __future__ import annotations

import gc
import json
import sys
import time
from typing import Callable

import numpy as np

from rig.driver import Command, Lifecycle, RigDriver, Status
from rig.hil import protocol as P
from rig.hil.protocol import Trip
from rig.hil.target.link import FaultyLink, UdpLink
from rig.hil.target.session import Session, SessionParams, TargetLimits
from rig.pacing import OverrunStop, Pacer, pinned

__all__ = ["Emulator", "build_emulator", "target_limits"]


def target_limits(cfg) -> TargetLimits:
    """The limits the target enforces: the tighter of ``[target]`` and the rig's own ``[rig.limits]``.

    Parameters
    ----------
    cfg : :class:`testconfig.schema.TestConfig`.
    """
    t, r = cfg.target, cfg.rig.limits
    p = min(t.position_m, r.position_m)
    return TargetLimits(position_min=-p, position_max=p, force_max=min(t.force_n, r.force_n),
                        velocity_max=min(t.velocity_m_s, r.velocity_m_s), demand_rate_max=t.demand_rate_m_s)


def build_emulator(cfg, *, host: str = "127.0.0.1", port: int = 0, once: bool = False, max_seconds: float = 0.0,
                   seed: int | None = None, quiet: bool = False, log=None) -> "Emulator":
    """The target of a test configuration (the rig is built by :meth:`Emulator.open`).

    Parameters
    ----------
    cfg : :class:`testconfig.schema.TestConfig`; ``rig.kind`` must be ``"sim"``.
    host, port : where to bind (port 0: a free one).
    once : return after one session.
    max_seconds : stop serving after this long [s] (0: no limit).
    seed : seed of the rig (default ``run.seed``).
    quiet, log : see :class:`Emulator`.

    Raises
    ------
    testconfig.ConfigError
        ``rig.kind`` is not ``"sim"`` (a target serves the simulated rig, not another target).
    """
    from rig.make import make_driver
    from testconfig import ConfigError

    if cfg.rig.kind != "sim":
        raise ConfigError("rig.kind", f"rig serve serves the simulated rig ('sim'), not {cfg.rig.kind!r}")
    return Emulator(lambda: make_driver(cfg, seed), cfg.target, limits=target_limits(cfg), host=host, port=port,
                    once=once, max_seconds=max_seconds, quiet=quiet, log=log)


def _limits_of(settings) -> TargetLimits:
    p = settings.position_m
    return TargetLimits(position_min=-p, position_max=p, force_max=settings.force_n,
                        velocity_max=settings.velocity_m_s, demand_rate_max=settings.demand_rate_m_s)


class Emulator:
    """The target: a rig behind the HIL protocol, paced at the rig's ``dt``.

    Parameters
    ----------
    make_rig : ``make_rig() -> RigDriver`` (unconfigured); called once per session.
    settings : :class:`testconfig.schema.Target` (``[target]``: watchdog, ramp, session
        timeout, extrapolation horizon, pacing, limits, faults); default: its defaults.
    limits : :class:`~rig.hil.target.session.TargetLimits` (default: those of ``settings``).
    host, port : where to bind (port 0: pick a free one).
    once : return after one session.
    max_seconds : stop serving after this long [s] (0: no limit).
    log : stream of the diagnostic log (default stderr); ``quiet``: none.
    clock : integer nanosecond clock of the target (monotonic) [ns].

    Attributes
    ----------
    session_class : the :class:`~rig.hil.target.session.Session` (sub)class each session is made of.
    stop_requested : set it to end serving (the drive is ramped down first).
    last_summary : the summary of the last session (also logged as ``session over: {json}``).
    """

    session_class = Session

    def __init__(self, make_rig: Callable[[], RigDriver], settings=None, *, limits: TargetLimits | None = None,
                 host: str = "127.0.0.1", port: int = 0, once: bool = False, max_seconds: float = 0.0,
                 log=None, quiet: bool = False, clock: Callable[[], int] = time.perf_counter_ns):
        if settings is None:
            from testconfig.schema import Target
            settings = Target()
        self.make_rig = make_rig
        self.settings = settings
        self.host, self.port = host, int(port)
        self.limits = limits or _limits_of(settings)
        self.faults = settings.faults
        self.once = once
        self.max_seconds = float(max_seconds)
        self.stream = log if log is not None else sys.stderr
        self.quiet = quiet
        self.clock = clock
        self.link: UdpLink | FaultyLink | None = None
        self.rig: RigDriver | None = None
        self.session: Session | None = None
        self.stop_requested = False
        self.sessions = 0
        self.last_summary: dict | None = None
        self._deadline_ns: int | None = None
        self._stepped = settings.timing == "stepped"
        self._off_schedule = False                     # stepped samples were taken since the pacer's last
        self.stepped_samples = 0                       # samples of the session taken stepped (R35)
        self._spin_ns = int(round(settings.spin_s * 1e9))

    # -- logging ---------------------------------------------------------------
    def log_line(self, text: str) -> None:
        """One line of the diagnostic log (``[rig serve] text``)."""
        if not self.quiet:
            print(f"[rig serve] {text}", file=self.stream, flush=True)

    # -- setup -------------------------------------------------------------------
    def open(self) -> tuple[str, int]:
        """Build the rig and bind the socket; return the bound (host, port).

        A second, scratch rig is built, stepped once (drive off) and closed: one-time start-up
        costs of the rig (a compiled rig loads its machine code at its first write, 0.3 s and more)
        are paid here, before the target listens, not in the first samples of a session.
        """
        self._new_rig()
        self._warm_up()
        link = UdpLink.bind(self.host, self.port, self.clock)
        self.link = FaultyLink(link, self.faults) if self.faults.active else link
        self.host, self.port = link.address
        return self.host, self.port

    def _warm_up(self) -> None:
        rig = self.make_rig()
        try:
            rig.configure()
            rig.activate()
            m = rig.read()
            rig.write(Command(t=m.t, position_demand=np.array(m.position, dtype=float), enable=False))
        finally:
            rig.close()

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
        self.cmd = Command(position_demand=np.zeros(n), enable=False)
        d = rig.describe()
        self.name = f"{d.get('driver', type(rig).__name__)}:{d.get('model', '')}".rstrip(":")
        s = self.settings
        self.session = self.session_class(
            SessionParams(dt=self.dt, n_iface=n, name=self.name, limits=self.limits,
                          watchdog_ns=int(round(s.watchdog_s * 1e9)), ramp_ns=int(round(s.ramp_s * 1e9)),
                          session_timeout_ns=int(round(s.session_timeout_s * 1e9)),
                          extrapolate_s=s.extrapolate_s, ramp_max_ns=int(round(s.ramp_max_s * 1e9)),
                          timing=P.TIMINGS[s.timing]),
            log=self.log_line)

    def close(self) -> None:
        """Close the rig and the socket (safe to call more than once)."""
        if self.rig is not None:
            try:
                self.rig.close()
            except Exception as e:     # noqa: BLE001 - closing is best effort
                self.log_line(f"closing the rig failed: {e}")
            self.rig = None
        if self.link is not None:
            self.link.close()
            self.link = None

    # -- the link --------------------------------------------------------------------
    def _send_out(self) -> None:
        """Send the session's outbox, in order."""
        out = self.session.outbox
        link = self.link
        for data, addr, reply in out:
            if reply:
                link.reply(data, addr)
            else:
                link.send(data, addr)
        out.clear()

    def _datagram(self, data: bytes, addr, now: int) -> None:
        s = self.session
        s.datagram(data, addr, now)
        if s.outbox:
            self._send_out()

    def _drain(self) -> None:
        self.link.drain(self._datagram)

    def _last_drain(self) -> int:
        """:meth:`_drain` just before a MEASUREMENT is packed; the clock after it [ns] (its send time)."""
        self._drain()
        return self.clock()

    def _poll_sleep(self, seconds: float) -> None:
        """The pacer's sleep: wait on the socket, handle what arrives."""
        if self.link.wait(seconds):
            self._drain()

    # -- the session loop -------------------------------------------------------------
    def _await_answer(self) -> None:
        """Stepped timing (R35): handle datagrams until the host has answered the last sample, the
        session leaves ENABLED, or the watchdog time passed (a trip)."""
        s, clock = self.session, self.clock
        self._drain()
        if not s.awaits_answer:
            return
        t0 = clock()
        spin_to, end = t0 + self._spin_ns, t0 + s.watchdog_ns
        link = self.link
        for _ in range(1 << 62):
            now = clock()
            if now >= end:
                s.stepped_watchdog(now - t0, now)
                self._send_out()
                return
            if now < spin_to or link.wait(min(end - now, 1_000_000) * 1e-9):   # spin, then sleep on the socket
                self._drain()
            if not s.awaits_answer:
                return

    def _tick(self, pacer: Pacer) -> None:
        """One sample: wait for it (the pacer's deadline, or in stepped timing the host's answer), read
        the rig, check the sample, drain the link, send the MEASUREMENT, shape the demand, write the rig.

        The link is drained after the rig is read and the sample checked, just before the MEASUREMENT
        is decided and packed (:meth:`Session.measure`'s ``last_drain``), and polled once it is packed
        (``pending``: a datagram that came meanwhile is read and the packet packed again): an answer
        that comes in while the rig is read, or while the MEASUREMENT is packed, is on time, and the
        window in which an answer is late though it came before the MEASUREMENT went out is from
        that poll to the send.
        """
        s = self.session
        stepped = self._stepped and s.awaits_answer
        if stepped:
            self._await_answer()
            self._off_schedule = True
            self.stepped_samples += 1
        else:
            if self._off_schedule:                   # back from stepping: the schedule starts now
                pacer.rebase()
                self._off_schedule = False
            pacer.wait()
        clock, link = self.clock, self.link
        now = clock()
        link.flush(now)
        rig = self.rig
        m = rig.read()
        s.measure(m.position.tolist(), m.force.tolist(), int(m.status), int(round(m.t * 1e9)), now,
                  self._last_drain, link.pending)
        out = s.outbox                       # the MEASUREMENT goes out before the demand is shaped
        for data, addr, reply in out:        # and the rig steps: the host's answer is due one period on
            if reply:
                link.reply(data, addr)
            else:
                link.send(data, addr)
        out.clear()
        enable = s.shape(now)
        if not s.rig_stopped:
            cmd = self.cmd
            cmd.t = m.t
            cmd.position_demand[:] = s.demand
            cmd.enable = enable
            try:
                rig.write(cmd)
            except Exception as e:   # noqa: BLE001 - any rig failure is a trip, reported to the host
                s.rig_failed(e, clock())
        now = clock()
        s.end_sample(now)
        if s.k_sent & 63 == 0:
            for t, kind, msg in rig.events():
                text = f"{kind}: {msg}"
                self.log_line(f"rig event t = {t:.4f} s {text}")
                s.rig_event(text, now)
        if s.outbox:
            self._send_out()
        if not stepped:
            pacer.mark_done()

    def _session_pacer(self) -> Pacer:
        """The pacer of a session: the rig's ``dt``, ``target.spin_s``, sleeping and spinning on the link.

        ``dodge=False``: the samples keep one period apart. This target's lateness is mostly its own drain
        of a command that came just before a deadline (5-20 us), not a stall phase-locked to the deadlines,
        and the pacer's half-period move (:mod:`rig.pacing`, "Phase") fired 5-840 times a 16 s session on it.
        """
        st = self.settings
        return Pacer(1.0 / self.dt, spin_s=st.spin_s, max_consecutive_overruns=st.max_consecutive_overruns,
                     clock=self.clock, sleep=self._poll_sleep, poll=self._drain, dodge=False)

    def _session(self) -> None:
        s = self.session
        pacer = self._session_pacer()
        check_every = max(1, int(0.01 / self.dt))
        self.stepped_samples = 0
        self._off_schedule = False
        end = "?"
        gc.collect()
        gc.freeze()                          # what exists now is never scanned again
        gc.disable()
        pacer.start()
        try:
            for i in range(1 << 62):
                try:
                    self._tick(pacer)
                except OverrunStop as e:
                    s.counters["overruns"] = pacer.overruns
                    s.trip(Trip.OVERRUN, int(Status.FAULT), str(e)[: P.REASON_SIZE], self.clock())
                    self._send_out()
                    pacer.consecutive = 0
                if s.finished:
                    end = "bye"
                    break
                if i % check_every == 0:
                    s.pacing(pacer.overruns, pacer.skipped_total)
                    now = self.clock()
                    reason = s.check(now, self.stop_requested or self._expired(now))
                    self._send_out()
                    if reason is not None:
                        end = reason
                        break
        finally:
            gc.enable()
            gc.unfreeze()
            s.pacing(pacer.overruns, pacer.skipped_total)
            summary = s.close(end, self.clock())
            self._send_out()
            summary["pacing"] = pacer.stats()
            summary["timing"] = self.settings.timing
            summary["stepped_samples"] = self.stepped_samples
            self.last_summary = summary
            self.log_line("session over: " + json.dumps(summary))
            self.link.reset()

    def _expired(self, now: int) -> bool:
        return self._deadline_ns is not None and now >= self._deadline_ns

    def serve(self) -> int:
        """Serve sessions until ``once`` is done, ``max_seconds`` passed or a stop was requested; return 0.

        Pinned to ``target.cpu`` meanwhile (:func:`rig.pacing.pinned`; -1: not pinned).
        """
        with pinned(self.settings.cpu) as note:
            if self.settings.cpu >= 0:
                self.log_line(note)
            return self._serve()

    def _serve(self) -> int:
        if self.link is None:
            self.open()
        t0 = self.clock()
        self._deadline_ns = t0 + int(self.max_seconds * 1e9) if self.max_seconds > 0 else None
        for _ in range(1 << 62):
            if self.stop_requested or self._expired(self.clock()):
                break
            if not self.link.wait(0.1):
                continue
            self._drain()
            if not self.session.open:
                continue
            if self.rig.state is Lifecycle.INACTIVE:
                self.rig.activate()
            self._session()
            self.sessions += 1
            if self.once:
                break
            self.rig.close()
            self._new_rig()
        return 0
