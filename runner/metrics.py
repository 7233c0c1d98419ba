"""The metrics of a hybrid test: one definition of each, for the loop, ``rig log summary`` and every script.

:class:`RunMetrics` reads tick rows (the layout of :mod:`controller.record`)
as they come, in blocks, and keeps what the metrics need; the loop feeds it
the same blocks it hands to the log, and :func:`metrics_of_ticks` feeds it a
whole log, so the figures of a run and of its log agree to the last digit.
Only ticks of the adaptation phase count; times are from its first tick.

Definitions (SI; ``*_rel`` divided by the normalization amplitude ``y_amp``
when one is given, e.g. :func:`y_amp_vir`):

* ``peak_gap_m``: the largest |gap| of the phase (largest over the interface DOF).
* ``final_gap_m``: half the peak-to-peak gap over the last
  :data:`FINAL_PERIODS` excitation periods (its oscillation, without its
  mean); ``final_gap_offset_m``: the mean gap over those periods. A harmonic
  feedforward cannot and should not close a DC offset (the peak filter keeps
  DC out of the demand): a load-cell zero error shows in the offset.
* ``period_gap_m``: half the peak-to-peak gap of each whole excitation period
  (the learning curve); ``peak_period_gap_m`` its largest value,
  ``min_period_gap_m`` its smallest after the first period; ``growth_s``: the
  end of the first period above :data:`GROWTH_FACTOR` ``y_amp``.
* ``first_violation_s``: the first tick the supervisor counted as a violation
  (P_in < P_lim, or NaN; the ``violation`` field); ``violations``: how many.
* ``time_to_stability_s``: the last violating tick minus the first one, after
  which P_in >= P_lim to the end (0 without violations; None, "not reached",
  when a violation falls in the last :data:`STABLE_TAIL_S` of the phase).
* ``peak_power_outflow_w``: -min P_in (0 if P_in never negative);
  ``energy_outflow_j``: -min E_in (0 if E_in never negative).
* ``final_mu``, ``min_nu``, ``energy_in_final_j``: the last mu, the lowest nu, the last E_in.
* ``saturated_s``: the first tick whose demand reached the demand limit
  (``demand_limit_m``, :func:`demand_limit`) or whose rig status flags
  DEMAND_SATURATED.
* ``max_abs_u_m``, ``max_abs_y_exp_m``: the largest |demand| and |y_exp|.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from controller.record import ADAPTATION, TickLayout
from controller.reference import harmonic_response

__all__ = ["RunMetrics", "metrics_of_ticks", "y_amp_vir", "demand_limit", "FINAL_PERIODS", "STABLE_TAIL_S",
           "GROWTH_FACTOR"]

#: excitation periods at the end of the phase over which the final gap is taken
FINAL_PERIODS = 4
#: a phase with a violation in its last this many seconds has not reached stability [s]
STABLE_TAIL_S = 0.5
#: a period whose gap amplitude exceeds this many y_amp is "growth"
GROWTH_FACTOR = 2.0
_SATURATED = 1 << 5         # rig.driver.Status.DEMAND_SATURATED (the controller does not import the rig)


def y_amp_vir(cfg) -> float:
    """Amplitude of the virtual interface alone under the excitation [m], max_i |(G (K - W^2 M + j W D)^-1 F)_i|."""
    M, D, K, G = cfg.virtual.arrays()
    X = harmonic_response(M, D, K, np.asarray(cfg.excitation.amplitude_n, dtype=float), cfg.omega0)
    return float(np.max(np.abs(G @ X)))


def demand_limit(cfg) -> float:
    """The demand the rig saturates at [m]: its position limit, or the cascaded drive's stroke, the tighter."""
    lim = cfg.rig.limits.position_m
    stroke = getattr(cfg.rig.drive_params, "stroke_limit_m", math.inf)
    return float(min(lim, stroke))


class RunMetrics:
    """Streaming metrics of one run's adaptation phase (see the module docstring).

    Parameters
    ----------
    layout : TickLayout
        The rows' layout.
    dt : float
        Control period [s].
    frequency_hz : float
        Excitation frequency [Hz]: an excitation period is ``round(1 / (f dt))`` ticks.
    y_amp : float, optional
        Normalization of the ``*_rel`` metrics [m].
    demand_limit_m : float, optional
        Demand at which the rig saturates [m] (inf: only the status flag counts).
    """

    def __init__(self, layout: TickLayout, dt: float, frequency_hz: float, y_amp: float | None = None,
                 demand_limit_m: float = math.inf):
        self.layout = layout
        self.dt = float(dt)
        self.period = max(1, int(round(1.0 / (frequency_hz * dt))))
        self.y_amp = y_amp
        self.demand_limit_m = float(demand_limit_m)
        o = layout.offset
        self._t, self._phase, self._status = o["t"], o["phase"], o["status"]
        self._gap, self._u, self._y = layout.slice("gap"), layout.slice("u"), layout.slice("y_exp")
        self._o_p, self._o_e, self._o_mu, self._o_nu = o["power_in"], o["energy_in"], o["mu"], o["nu"]
        self._viol = o["violation"]
        n = layout.n_iface
        self._tail = np.zeros((FINAL_PERIODS * self.period, n))
        self._n = 0                    # adaptation ticks seen
        self._t0 = self._t_last = None
        self._peak = 0.0
        self._min_p = math.inf
        self._min_e = 0.0
        self._min_nu = 1.0
        self._mu_last = None
        self._e_last = None
        self._nviol = 0
        self._t_v0 = self._t_v1 = None
        self._sat = None
        self._max_u = self._max_y = 0.0
        self._pmax = np.full(n, -math.inf)       # current period's running max / min of the gap
        self._pmin = np.full(n, math.inf)
        self._in_period = 0
        self._periods: list[float] = []

    def add(self, rows: np.ndarray) -> None:
        """Take a block of rows ``(n, width)`` in time order (rows of other phases are skipped)."""
        sel = rows[:, self._phase] == ADAPTATION
        if not sel.all():
            rows = rows[sel]
        if not len(rows):
            return
        t = rows[:, self._t]
        g = rows[:, self._gap]
        ag = np.abs(g).max(axis=1)
        if self._t0 is None:
            self._t0 = float(t[0])
        self._t_last = float(t[-1])
        m = float(np.max(ag))
        if not m <= self._peak:          # also NaN: a NaN gap is the peak (the run diverged)
            self._peak = m
        p, e = rows[:, self._o_p], rows[:, self._o_e]
        self._min_p = min(self._min_p, float(np.min(p)))
        self._min_e = min(self._min_e, float(np.min(e)))
        self._min_nu = min(self._min_nu, float(np.min(rows[:, self._o_nu])))
        self._mu_last = float(rows[-1, self._o_mu])
        self._e_last = float(e[-1])
        v = rows[:, self._viol] > 0.5
        nv = int(np.count_nonzero(v))
        if nv:
            tv = t[v]
            if self._t_v0 is None:
                self._t_v0 = float(tv[0])
            self._t_v1 = float(tv[-1])
            self._nviol += nv
        u = np.abs(rows[:, self._u]).max(axis=1)
        self._max_u = max(self._max_u, float(np.max(u)))
        self._max_y = max(self._max_y, float(np.max(np.abs(rows[:, self._y]))))
        if self._sat is None:
            sat = (u >= self.demand_limit_m * (1 - 1e-9)) | ((rows[:, self._status].astype(np.int64) & _SATURATED) > 0)
            if sat.any():
                self._sat = float(t[np.argmax(sat)])
        # the tail for the final gap: the last FINAL_PERIODS periods
        tail = self._tail
        k = len(g)
        if k >= len(tail):
            tail[:] = g[-len(tail):]
        else:
            tail[:-k] = tail[k:]
            tail[-k:] = g
        # whole periods from the phase's first tick
        P = self.period
        i = 0
        while i < k:
            j = min(k, i + P - self._in_period)
            blk = g[i:j]
            np.maximum(self._pmax, blk.max(axis=0), out=self._pmax)
            np.minimum(self._pmin, blk.min(axis=0), out=self._pmin)
            self._in_period += j - i
            i = j
            if self._in_period == P:
                self._periods.append(float(np.max(0.5 * (self._pmax - self._pmin))))
                self._pmax[:] = -math.inf
                self._pmin[:] = math.inf
                self._in_period = 0
        self._n += k

    def result(self) -> dict[str, Any]:
        """The metrics (JSON-ready: None where undefined)."""
        n = self._n
        out: dict[str, Any] = {"adaptation_ticks": n}
        if n == 0:
            return out
        t0, t1 = self._t0, self._t_last
        tail = self._tail[-min(n, len(self._tail)):]
        final = float(np.max(0.5 * (tail.max(axis=0) - tail.min(axis=0))))
        means = tail.mean(axis=0)
        offset = float(means[np.argmax(np.abs(means))])
        periods = np.asarray(self._periods)
        if self._t_v0 is None:
            tts = 0.0
        else:
            tts = self._t_v1 - self._t_v0 if self._t_v1 < t1 - STABLE_TAIL_S else None
        growth = None
        if self.y_amp and periods.size:
            above = np.flatnonzero(periods > GROWTH_FACTOR * self.y_amp)
            if above.size:
                growth = (int(above[0]) + 1) * self.period * self.dt
        out.update({
            "duration_s": t1 - t0 + self.dt,
            "peak_gap_m": self._peak,
            "final_gap_m": final,
            "final_gap_offset_m": offset,
            "peak_period_gap_m": float(periods.max()) if periods.size else None,
            "min_period_gap_m": float(periods[1:].min()) if periods.size > 1 else None,
            "growth_s": growth,
            "final_mu": self._mu_last,
            "min_nu": self._min_nu,
            "min_power_in_w": self._min_p,
            "peak_power_outflow_w": max(0.0, -self._min_p),
            "energy_outflow_j": max(0.0, -self._min_e),
            "energy_in_final_j": self._e_last,
            "violations": self._nviol,
            "first_violation_s": None if self._t_v0 is None else self._t_v0 - t0,
            "time_to_stability_s": tts,
            "saturated_s": None if self._sat is None else self._sat - t0,
            "max_abs_u_m": self._max_u,
            "max_abs_y_exp_m": self._max_y,
        })
        if self.y_amp:
            out["y_amp_m"] = self.y_amp
            for k in ("peak_gap", "final_gap", "final_gap_offset", "peak_period_gap", "min_period_gap"):
                v = out[f"{k}_m"]
                out[f"{k}_rel"] = None if v is None else v / self.y_amp
        return {k: (None if isinstance(v, float) and not math.isfinite(v) and k != "peak_gap_m" else v)
                for k, v in out.items()}

    @property
    def period_gap_m(self) -> np.ndarray:
        """Half the peak-to-peak gap of each whole excitation period so far [m] (the learning curve)."""
        return np.asarray(self._periods)


def metrics_of_ticks(ticks: dict[str, np.ndarray], cfg, y_amp: float | None = None) -> dict[str, Any]:
    """:class:`RunMetrics` of a whole log's tick arrays (``runlog.read_ticks``) and its configuration."""
    layout = TickLayout(cfg.virtual.n_dof, cfg.virtual.n_iface, cfg.adaptation.n_harmonics)
    n = len(ticks["t"])
    rows = np.zeros((n, layout.width))
    for name in layout.offset:
        if name in ticks:
            rows[:, layout.slice(name)] = np.asarray(ticks[name], dtype=float).reshape(n, -1)
    m = RunMetrics(layout, cfg.run.dt, cfg.excitation.frequency_hz, y_amp=y_amp, demand_limit_m=demand_limit(cfg))
    m.add(rows)
    return m.result()
