"""The driver interface: what the hybrid-test loop sees of a rig, simulated or real.

The shape follows ros2_control's hardware components: a lifecycle
``configure -> activate -> (read, write)* -> deactivate -> close`` and a hot
path of exactly two calls per tick. The loop and the controllers never know
which implementation they drive; the embedded MuJoCo rig
(:class:`rig.sim.rig.SimRig`) and the UDP hardware driver both implement it.

All quantities are SI: metres, newtons, seconds.

Commanded and measured signals never share a name (OpenFresco's rule):
the command carries ``position_demand``, the measurement carries
``position`` and ``force``.
"""
from __future__ import annotations

import enum
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "Lifecycle",
    "Status",
    "Measurement",
    "Command",
    "RigDriver",
    "DriverError",
    "LifecycleError",
    "SafetyStop",
    "Episode",
    "episode_samples",
    "EPISODE_QUIET_S",
    "EPISODE_SPAN_S",
]


class DriverError(RuntimeError):
    """A rig could not do what was asked (I/O failure, lost target, ...)."""


class LifecycleError(DriverError):
    """A call that the driver's current lifecycle state does not allow."""


class SafetyStop(DriverError):
    """The rig went to its safe state on its own (interlock, watchdog, e-stop).

    The message says which limit or fault tripped; ``status`` holds the
    :class:`Status` flags of the last measurement.
    """

    def __init__(self, message: str, status: int = 0):
        super().__init__(message)
        self.status = status


class Lifecycle(enum.Enum):
    """Lifecycle states (ros2_control naming)."""

    UNCONFIGURED = "unconfigured"  # nothing open
    INACTIVE = "inactive"          # configured: states readable, commands ignored
    ACTIVE = "active"              # commands honoured
    FINALIZED = "finalized"        # closed for good


class Status(enum.IntFlag):
    """Status flags of a measurement (also the HIL wire format's flags)."""

    OK = 0
    ENABLED = 1 << 0            # drive enabled, commands honoured
    POSITION_LIMIT = 1 << 1     # position interlock tripped
    FORCE_LIMIT = 1 << 2        # force interlock tripped
    VELOCITY_LIMIT = 1 << 3     # velocity interlock tripped
    ENERGY_LIMIT = 1 << 4       # energy-outflow interlock tripped
    DEMAND_SATURATED = 1 << 5   # the position demand was clipped to the stroke
    WATCHDOG = 1 << 6           # no valid command in time: safe state
    ESTOP = 1 << 7              # emergency stop
    STALE = 1 << 8              # measurement repeated (lost or late packet)
    FAULT = 1 << 9              # any other fault (see the event log)
    DEMAND_HELD = 1 << 10       # HIL: no new command for this sample, the target holds the last demand


@dataclass(slots=True)
class Measurement:
    """What a rig measured at one tick. Arrays have one entry per interface DOF.

    The driver owns and reuses one instance: values are valid until the
    next :meth:`RigDriver.read`.
    """

    t: float = 0.0                      # rig time of the sample [s]
    position: np.ndarray = field(default_factory=lambda: np.zeros(1))  # y_exp [m]
    force: np.ndarray = field(default_factory=lambda: np.zeros(1))     # lambda, interface force [N]
    status: int = 0                     # Status flags


@dataclass(slots=True)
class Command:
    """What the loop asks of the rig for one tick."""

    t: float = 0.0                      # time the command is meant for [s]
    position_demand: np.ndarray = field(default_factory=lambda: np.zeros(1))  # u [m]
    enable: bool = True


class RigDriver(ABC):
    """A rig: lifecycle plus a two-call hot path.

    Subclasses implement the ``_on_*`` hooks; the public methods check the
    lifecycle so that every implementation fails the same way when misused.
    One owner per device: drivers are not copyable.
    """

    #: number of interface degrees of freedom
    n_iface: int = 1
    #: control period the rig expects between writes [s]
    dt: float = 1e-4

    def __init__(self) -> None:
        self.state = Lifecycle.UNCONFIGURED

    def __copy__(self):
        raise TypeError(f"{type(self).__name__} owns a device and cannot be copied")

    __deepcopy__ = lambda self, memo: self.__copy__()  # noqa: E731

    # -- lifecycle -----------------------------------------------------------
    def configure(self) -> None:
        """Open the device and reset it; states become readable."""
        self._require(Lifecycle.UNCONFIGURED, "configure")
        self._on_configure()
        self.state = Lifecycle.INACTIVE

    def activate(self) -> None:
        """Start honouring commands (command := measured state first)."""
        self._require(Lifecycle.INACTIVE, "activate")
        self._on_activate()
        self.state = Lifecycle.ACTIVE

    def deactivate(self) -> None:
        """Bring the rig to its safe state and stop honouring commands."""
        if self.state is Lifecycle.ACTIVE:
            self._on_deactivate()
            self.state = Lifecycle.INACTIVE

    def close(self) -> None:
        """Release the device. Safe to call in any state, more than once."""
        if self.state is Lifecycle.FINALIZED:
            return
        try:
            self.deactivate()
        finally:
            if self.state is not Lifecycle.UNCONFIGURED:
                self._on_close()
            self.state = Lifecycle.FINALIZED

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    # -- hot path ------------------------------------------------------------
    @abstractmethod
    def read(self) -> Measurement:
        """Return the measurement of the current tick (reused object)."""

    @abstractmethod
    def write(self, command: Command) -> None:
        """Apply ``command`` and advance the rig by one control period."""

    # -- hooks ---------------------------------------------------------------
    def _on_configure(self) -> None:  # pragma: no cover - trivial default
        pass

    def _on_activate(self) -> None:  # pragma: no cover
        pass

    def _on_deactivate(self) -> None:  # pragma: no cover
        pass

    def _on_close(self) -> None:  # pragma: no cover
        pass

    def events(self) -> list[tuple[float, str, str]]:
        """Drain the rig's own events since the last call: ``(t, kind, message)``.

        Safety trips, watchdog, scenario changes and faults are reported here
        so that the loop logs every one of them.
        """
        return []

    def describe(self) -> dict:
        """Static facts for the log: the kind of rig, its model, limits."""
        return {"driver": type(self).__name__}

    def attachments(self) -> dict[str, bytes]:
        """Files that describe this rig (e.g. its MJCF model), for the log: name -> content."""
        return {}

    def _require(self, state: Lifecycle, what: str) -> None:
        if self.state is not state:
            raise LifecycleError(
                f"{type(self).__name__}.{what}() needs state '{state.value}', "
                f"it is '{self.state.value}'"
            )


#: an episode of occurrences (late or lost measurements, skipped samples) ends once this long passed
#: without one [s] ...
EPISODE_QUIET_S = 0.01
#: ... or, sustained, is summed up once it has lasted this long [s]
EPISODE_SPAN_S = 1.0


class Episode:
    """Occurrences of a per-sample irregularity summed up in episodes, to log two events each.

    An episode starts with an occurrence (its event is logged at once by the caller) and is over
    once ``quiet`` samples passed without one, or once it spans ``span`` samples; the caller then
    logs its sum (:meth:`take`). Every occurrence still counts in the caller's counters. Why: an
    event costs a real-time loop ~22 us (a JSON message through the log's pipe, measured), and a
    link that delivered every third measurement late at 10 kHz made ~950 events a second when each
    run of late ones was an episode of its own: a load on the host that made the link worse.

    Use: ``if ep.hit(k, size): log the first``; each sample ``if ep.n and ep.over(k, quiet, span):
    log ep.take()``; at the end ``log ep.take()`` if ``ep.n``.
    """

    __slots__ = ("n", "first", "last", "worst", "total", "runs", "run", "longest")

    def __init__(self) -> None:
        self.n = 0

    def hit(self, sample: int, size: float = 0) -> bool:
        """An occurrence at ``sample`` of ``size`` (e.g. lateness [ns], samples missed); True when it starts an episode."""
        start = self.n == 0
        if start:
            self.first, self.worst, self.total, self.runs, self.run, self.longest = sample, size, 0, 0, 0, 0
        elif sample > self.last + 1:
            self.run = 0
        if self.run == 0:
            self.runs += 1
        self.run += 1
        if self.run > self.longest:
            self.longest = self.run
        self.n += 1
        self.last = sample
        self.total += size
        if size > self.worst:
            self.worst = size
        return start

    def over(self, sample: int, quiet: int, span: int) -> bool:
        """Whether the episode is over at ``sample``: ``quiet`` samples without an occurrence, or ``span`` long."""
        return self.n > 0 and (sample - self.last >= quiet or sample - self.first >= span)

    def take(self) -> tuple:
        """``(n, first, last, worst, total, runs, longest)`` of the episode, which ends (all 0: none open)."""
        if self.n == 0:
            return 0, 0, 0, 0, 0, 0, 0
        out = (self.n, self.first, self.last, self.worst, self.total, self.runs, self.longest)
        self.n = 0
        return out


def episode_samples(dt: float) -> tuple[int, int]:
    """``(quiet, span)`` of :class:`Episode` in samples of ``dt`` [s]."""
    return max(1, int(round(EPISODE_QUIET_S / dt))), max(1, int(round(EPISODE_SPAN_S / dt)))
