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
