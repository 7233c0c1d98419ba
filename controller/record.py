"""The tick record: every signal of one control tick, in the order of the log's ``/hybrid/tick`` channel.

This table is the one definition of a tick's row. The log's field list
(``runlog`` writes the ``ros2msg`` schema from it), the controller's writes
(:meth:`controller.hybrid.HybridController.step` fills its fields of a row)
and the runner's (time, phase, rig status, timing) all derive from it, and
so do the values of a tick outside any phase (:meth:`TickLayout.rest_row`).

Sizes: ``"1"`` a scalar, ``"vir"`` one per virtual DOF, ``"iface"`` one per
interface DOF, ``"theta"`` ``2 n_omega n_iface``, ``"coef"`` ``3 n_iface``.
A field with a ``when`` is in a row only when its run has that part:
``"compensator"`` a compensator kind other than the harmonic filter,
``"passivity"`` the passivity controller; so the default run's record (and
its log's schema, and what each tick writes) is what it was before they came. docs/logging.md shows the
same table (a test keeps them in sync).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["TickField", "TICK_FIELDS", "TickLayout", "IDENTIFICATION", "ADAPTATION", "STOPPED"]

#: values of the ``phase`` field
IDENTIFICATION, ADAPTATION, STOPPED = 0, 1, 2


@dataclass(frozen=True)
class TickField:
    """One field of the tick record: name, size kind, SI unit, meaning, value outside a phase, and when present."""

    name: str
    size: str
    unit: str
    description: str
    rest: float = 0.0
    when: str = ""           # "": always; "compensator" / "passivity": only in runs that have one


TICK_FIELDS: tuple[TickField, ...] = (
    TickField("t", "1", "s", "rig time of the tick; the MCAP log time"),
    TickField("phase", "1", "-", "0 identification, 1 adaptation, 2 stopped", float(STOPPED)),
    TickField("f_ext", "vir", "N", "external force on each virtual DOF"),
    TickField("y_vir", "iface", "m", "virtual interface displacement G q"),
    TickField("y_exp", "iface", "m", "measured experimental interface displacement"),
    TickField("gap", "iface", "m", "interface gap y_vir - y_exp (Eq. 4)"),
    TickField("gap_rate", "iface", "m/s", "time derivative of the gap (estimate)"),
    TickField("force", "iface", "N", "interface force lambda measured by the load cell"),
    TickField("u", "iface", "m", "actuator demand after the peak filter"),
    TickField("u_ff", "iface", "m", "feedforward W theta before the peak filter"),
    TickField("power_in", "1", "W", "power inflow lambda . gap_rate (Eq. 12)"),
    TickField("energy_in", "1", "J", "energy inflow, the time integral of power_in"),
    TickField("energy_obs", "1", "J", "leaky energy inflow of the energy-aware test (0 while it is off)"),
    TickField("mu", "1", "1/s", "normalized adaptation gain"),
    TickField("mu_bar", "1", "-", "per-sample LMS step dt mu / (lambda_max + gamma)"),
    TickField("gamma", "1", "-", "regularization factor"),
    TickField("nu", "1", "-", "leakage factor 1 - mu_bar gamma", 1.0),
    TickField("a_mu", "1", "-", "supervisor variable a_mu (Algorithm 1)", 1.0),
    TickField("a_gamma", "1", "-", "supervisor variable a_gamma (Algorithm 1)"),
    TickField("violation", "1", "-", "1 when power_in < P_lim (or energy_obs below its limit), else 0"),
    TickField("reidentify", "1", "-", "online re-identification: 0 watching or off, 1 probing, 2 fit due, "
                                      "3 done, 4 refused"),
    TickField("theta", "theta", "m", "filter coefficients [cos_1, sin_1, ...], each block n_iface long"),
    TickField("comp", "coef", "-", "compensator coefficients, 3 per interface DOF: ats [a0, a1 s, a2 s^2], "
                                   "polynomial [delay s, delay / step, 0], gain [g, 0, 0]; 0 for none",
              when="compensator"),
    TickField("pc_alpha", "1", "N s/m", "damping of the passivity controller at the virtual interface",
              when="passivity"),
    TickField("pc_energy", "1", "J", "energy of the passivity observer, E_in plus the controller's dissipation",
              when="passivity"),
    TickField("status", "1", "-", "rig status flags (rig.driver.Status)"),
    TickField("lateness", "1", "s", "tick start minus its deadline (real time only)"),
    TickField("compute_time", "1", "s", "time from the tick's measurement in hand to its command written"),
)


class TickLayout:
    """Where each field of :data:`TICK_FIELDS` sits in a flat float64 row, for given dimensions.

    Parameters
    ----------
    n_vir, n_iface, n_omega : virtual DOF, interface DOF, harmonics in the basis.
    compensator : bool
        The run has a compensator kind other than the harmonic filter (the ``comp`` field).
    passivity : bool
        The run has the passivity controller (``pc_alpha``, ``pc_energy``).

    Attributes
    ----------
    width : int
        Number of float64 values of a row.
    offset : dict
        Field name -> index of its first value in the row.
    size : dict
        Field name -> number of values.
    """

    def __init__(self, n_vir: int = 1, n_iface: int = 1, n_omega: int = 1, compensator: bool = False,
                 passivity: bool = False):
        self.n_vir, self.n_iface, self.n_omega = int(n_vir), int(n_iface), int(n_omega)
        self.compensator, self.passivity = bool(compensator), bool(passivity)
        sizes = {"1": 1, "vir": self.n_vir, "iface": self.n_iface, "theta": 2 * self.n_omega * self.n_iface,
                 "coef": 3 * self.n_iface}
        present = {"": True, "compensator": self.compensator, "passivity": self.passivity}
        self._fields = tuple(f for f in TICK_FIELDS if present[f.when])
        self.offset: dict[str, int] = {}
        self.size: dict[str, int] = {}
        o = 0
        for f in self._fields:
            self.offset[f.name] = o
            self.size[f.name] = sizes[f.size]
            o += sizes[f.size]
        self.width = o
        self._rest = np.zeros(o)
        for f in self._fields:
            a = self.offset[f.name]
            self._rest[a:a + self.size[f.name]] = f.rest

    def __repr__(self) -> str:
        return (f"TickLayout(n_vir={self.n_vir}, n_iface={self.n_iface}, n_omega={self.n_omega}, "
                f"compensator={self.compensator}, passivity={self.passivity}; width {self.width})")

    def slice(self, name: str) -> slice:
        """The row slice of field ``name``."""
        a = self.offset[name]
        return slice(a, a + self.size[name])

    def index(self, name: str) -> int | slice:
        """The row index of field ``name``: its column for size 1 (``rows[:, i]`` is ``(n,)``), else its slice."""
        return self.offset[name] if self.size[name] == 1 else self.slice(name)

    def fields(self) -> list[tuple[str, int, str, str]]:
        """``(name, size, unit, description)`` of every field, in row order (the log's schema)."""
        return [(f.name, self.size[f.name], f.unit, f.description) for f in self._fields]

    def new_row(self) -> np.ndarray:
        """A row holding the values of a tick outside any phase."""
        return self._rest.copy()

    def rest_row(self, row: np.ndarray) -> np.ndarray:
        """Overwrite ``row`` with the values of a tick outside any phase (phase STOPPED, nu = a_mu = 1)."""
        row[:] = self._rest
        return row

    def columns(self, rows: np.ndarray) -> dict[str, np.ndarray]:
        """Views of an ``(n, width)`` block by field: ``(n,)`` for size 1, ``(n, size)`` otherwise."""
        return {f.name: rows[:, self.index(f.name)] for f in self._fields}
