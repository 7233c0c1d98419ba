"""The one limit check of the rig: position, force and velocity against their bounds.

The simulated rig (its interlocks), the host (its ``[safety]`` interlocks)
and the HIL target (its own limits) all call :func:`limit_flags`, so a limit
means the same everywhere: a value beyond its bound, or NaN, trips.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from rig.driver import Status
from tickjit import njit

__all__ = ["Limits", "limit_flags", "limit_flags_py", "POSITION", "FORCE", "VELOCITY"]

POSITION = 2     # Status.POSITION_LIMIT (plain ints: the compiled check reads them as constants)
FORCE = 4        # Status.FORCE_LIMIT
VELOCITY = 8     # Status.VELOCITY_LIMIT
assert (POSITION, FORCE, VELOCITY) == (int(Status.POSITION_LIMIT), int(Status.FORCE_LIMIT),
                                       int(Status.VELOCITY_LIMIT))


@njit
def limit_flags(position: float, force: float, velocity: float, position_min: float, position_max: float,
                force_max: float, velocity_max: float) -> int:
    """The :class:`~rig.driver.Status` limit flags that one sample trips (0: none).

    Parameters
    ----------
    position : m, tripped outside ``[position_min, position_max]`` or NaN.
    force : N, tripped when ``|force| > force_max`` or NaN.
    velocity : m/s, tripped when ``|velocity| > velocity_max`` or NaN.
    """
    flags = 0
    if not position_min <= position <= position_max:
        flags |= POSITION
    if not abs(force) <= force_max:
        flags |= FORCE
    if not abs(velocity) <= velocity_max:
        flags |= VELOCITY
    return flags


#: :func:`limit_flags` for callers in Python: the same function, run by the interpreter (a call of the
#: compiled one from Python boxes its seven arguments: 0.5 us on this machine, three times the check)
limit_flags_py = getattr(limit_flags, "py_func", limit_flags)


@dataclass(frozen=True)
class Limits:
    """Bounds of one rig side (SI); ``inf`` means no limit."""

    position_min: float = -math.inf     # [m]
    position_max: float = math.inf      # [m]
    force_max: float = math.inf         # [N]
    velocity_max: float = math.inf      # [m/s]

    @classmethod
    def symmetric(cls, position_m: float, force_n: float, velocity_m_s: float) -> "Limits":
        """``|position| <= position_m``, ``|force| <= force_n``, ``|velocity| <= velocity_m_s``."""
        return cls(-position_m, position_m, force_n, velocity_m_s)

    @property
    def finite(self) -> bool:
        """Whether any bound is finite (else checking can be skipped)."""
        return any(math.isfinite(v) for v in (self.position_min, self.position_max, self.force_max,
                                              self.velocity_max))

    def flags(self, position: float, force: float, velocity: float = 0.0) -> int:
        """:func:`limit_flags` of one sample against these bounds."""
        return limit_flags_py(position, force, velocity, self.position_min, self.position_max, self.force_max,
                           self.velocity_max)

    def explain(self, flags: int, position: float, force: float, velocity: float = 0.0) -> str:
        """One line saying which bound each flag stands for, with the values."""
        parts = []
        if flags & POSITION:
            parts.append(f"position {position:.6g} m outside [{self.position_min:g}, {self.position_max:g}] m")
        if flags & FORCE:
            parts.append(f"|force| {abs(force):.6g} N > {self.force_max:g} N")
        if flags & VELOCITY:
            parts.append(f"|velocity| {abs(velocity):.6g} m/s > {self.velocity_max:g} m/s")
        return "; ".join(parts)
