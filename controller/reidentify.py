"""Online re-identification of ``P_gu`` while the test runs (beyond the paper, off by default).

When the rig changes during a test, or ``P_gu`` was wrong from the start,
Algorithm 1 does what it should: it takes ``mu`` towards 0 and keeps the test
safe. The test is then safe but useless, the gap stays large. This module
watches for that state and, when it lasts, re-identifies ``P_gu`` with a
short probe on top of the running feedforward, after which the adaptation
resumes from a fresh, reduced ``mu`` under the same supervisor.

Watching (every excitation period of ``period_ticks``): the gap amplitude
``A_g = max_i (max g_i - min g_i) / 2`` over the period, the largest
feedforward ``|u_ff|`` over it and the supervisor's ``mu`` at its end. When
``mu < mu_thresh`` and ``A_g > gap_thresh_m`` for ``n_trigger`` ticks of
whole periods in a row, a probe starts at the next tick, unless the probe
could take the demand past ``u_limit_m`` (``max |u_ff| + amplitude
n_omega > u_limit_m``): then it is refused once and for all (a large
feedforward at the stroke limit is no state in which to probe a rig).

Probing (``theta`` frozen: the LMS runs with ``mu = 0``): ``1 + n_iface``
segments of ``n_settle + n_record`` ticks. Segment 0 is the baseline (no
probe), segment ``s >= 1`` adds to input ``j = s - 1`` the probe of the
first identification (:class:`controller.identification.HarmonicIdentifier`)
::

    u_j += A r(m) sum_i cos(Omega_i t),   t = k dt (the basis' own time)

ramped in over ``n_ramp`` ticks while the previous input ramps out, and a
tail of ``n_ramp`` ticks ramps the last one out. The gap of the last
``n_record`` ticks of each segment is recorded; a tick the rig did not
deliver stays NaN and is left out of the fit.

The fit (:func:`fit_segments`) takes the offset and the basis harmonics of
each segment in least squares (the identification's own fit) and, the
system being linear around its periodic state, ``H_u[:, :, j] = (c_{j+1} -
c_0) / A``; ``P_gu`` follows from Eq. (8). The controller then installs it
(:meth:`controller.lms.LMSFilter.set_p_gu`) and restarts Algorithm 1 at
``mu = mu_restart_rel mu_init`` (``a_mu = mu_restart_rel^(1/b_mu)``, ``a_gamma = 0``): a changed
rig's unsupervised border can lie far below ``mu_init``, and a restart past it throws theta off
before the supervisor takes mu down again (``drive.kp_pos`` 190 -> 60 on the rig of section 5 at
10 Hz: final gap 48 % -> 92 % of y_amp^VIR at mu_init; the border lies between 0.01 and 0.03
mu_init). A low restart does not by itself close a large gap: the mistracking gap's own power
outflow keeps ``P_in`` below ``P_lim`` and Algorithm 1 takes mu to 0 within tens of ms. Hence the
grace (:meth:`controller.supervisor.PowerFlowSupervisor.restart`): for ``grace_s`` after the
restart a violation does not lower ``a_mu`` while the gross energy put out since the restart
(``integral max(0, -P_in) dt``, inflow never offsets it) stays within ``grace_energy_j``;
past either, Algorithm 1 as ever. At most ``max_attempts`` re-identifications run in one test.

The per-tick part is :meth:`ReIdentifier.step` here (the readable reference)
and ``controller.kernel._reidentify`` (the implementation); the fit is this
module's :func:`fit_segments` for both.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from controller.identification import MAX_MISSING, _lstsq_fit, p_gu_from_response
from testconfig.schema import Reidentify as _Section   # the defaults and ranges are written there once

__all__ = ["ReidentifyParams", "ReIdentifier", "fit_segments", "WATCHING", "PROBING", "FIT_DUE", "DONE",
           "REFUSED", "STATE_NAMES"]

#: states (the ``reidentify`` field of the tick record)
WATCHING, PROBING, FIT_DUE, DONE, REFUSED = 0, 1, 2, 3, 4
STATE_NAMES = {WATCHING: "watching", PROBING: "probing", FIT_DUE: "fit due", DONE: "done", REFUSED: "refused"}


@dataclass(frozen=True)
class ReidentifyParams:
    """The re-identification's settings in absolute SI values (the runner derives them from ``[reidentify]``).

    Attributes
    ----------
    mu_thresh : trigger: the supervisor's mu below this [1/s] ...
    gap_thresh_m : ... and the gap amplitude above this [m] ...
    after_s : ... for this long [s] (whole excitation periods).
    amplitude_m : probe amplitude per harmonic [m].
    settle_s, record_s : per segment [s].
    u_limit_m : the demand the probe must never push the feedforward past [m].
    max_attempts : re-identifications per test, >= 1.
    mu_restart_rel : after an installed P_gu, Algorithm 1 restarts at ``mu = mu_restart_rel mu_init``, in (0, 1] [-].
    grace_s : after the restart, violations do not lower a_mu for this long [s], >= 0 (0: no grace) ...
    grace_energy_j : ... while the gross energy put out since the restart stays within this [J], finite and > 0.
    """

    mu_thresh: float
    gap_thresh_m: float
    after_s: float
    amplitude_m: float
    settle_s: float
    record_s: float
    u_limit_m: float = math.inf
    max_attempts: int = 1
    mu_restart_rel: float = _Section.__dataclass_fields__["mu_restart_rel"].default
    grace_s: float = _Section.__dataclass_fields__["grace_s"].default
    grace_energy_j: float = _Section.__dataclass_fields__["grace_energy_j"].default


class ReIdentifier:
    """The watcher and the probe of an online re-identification (see the module docstring).

    Parameters
    ----------
    params : ReidentifyParams
    omegas : (n_omega,) basis frequencies [rad/s].
    n_iface : interface DOF.
    dt : control period [s].
    period_ticks : ticks of one excitation period (the watcher's window).

    Attributes
    ----------
    state : one of WATCHING, PROBING, FIT_DUE, DONE, REFUSED.
    attempts : re-identifications done.
    k0 : the first tick of the running (or last) probe.
    notify : set on every change of state (the runner logs it and clears it).
    rec : (1 + n_iface, n_record, n_iface) the gaps recorded [m] (NaN: not delivered).
    """

    def __init__(self, params: ReidentifyParams, omegas, n_iface: int, dt: float, period_ticks: int):
        self.params = p = params
        self.omegas = np.asarray(omegas, dtype=float)
        self.n_iface = n = int(n_iface)
        self.dt = float(dt)
        self.period = max(1, int(period_ticks))
        for name in ("after_s", "amplitude_m", "settle_s", "record_s"):
            v = getattr(p, name)
            if not (math.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if not (isinstance(p.mu_restart_rel, (int, float)) and 0.0 < p.mu_restart_rel <= 1.0):
            raise ValueError(f"mu_restart_rel must be in (0, 1], got {p.mu_restart_rel!r}")
        if not (isinstance(p.grace_s, (int, float)) and math.isfinite(p.grace_s) and p.grace_s >= 0.0):
            raise ValueError(f"grace_s must be finite and >= 0 s, got {p.grace_s!r}")
        if not (isinstance(p.grace_energy_j, (int, float)) and math.isfinite(p.grace_energy_j)
                and p.grace_energy_j > 0.0):
            raise ValueError(f"grace_energy_j must be finite and > 0 J, got {p.grace_energy_j!r}")
        #: ticks of the grace after a restart (PowerFlowSupervisor.restart)
        self.n_grace = int(round(p.grace_s / self.dt))
        if int(p.max_attempts) < 1:
            raise ValueError(f"max_attempts must be >= 1, got {p.max_attempts!r}")
        self.n_trigger = self.period * max(1, int(math.ceil(p.after_s / (self.period * self.dt) - 1e-9)))
        self.n_settle = max(1, int(round(p.settle_s / self.dt)))
        self.n_record = int(round(p.record_s / self.dt))
        if self.n_record < 1 + 2 * self.omegas.size:
            raise ValueError(f"record_s must span at least {1 + 2 * self.omegas.size} ticks, got {p.record_s!r} s")
        self.n_ramp = max(1, self.n_settle // 2)
        self.n_segment = self.n_settle + self.n_record
        self.n_segments = n + 1
        self.n_ticks = self.n_segments * self.n_segment + self.n_ramp
        self.rec = np.full((self.n_segments, self.n_record, n), np.nan)
        self._pmax = np.full(n, -np.inf)
        self._pmin = np.full(n, np.inf)
        self.reset()

    def reset(self) -> None:
        """Back to watching, nothing recorded, no attempt made."""
        self.state = WATCHING
        self.attempts = 0
        self.k0 = 0
        self.count = 0
        self.in_period = 0
        self.u_max = 0.0
        self.notify = False
        self.last_amp = 0.0
        self._pmax[:] = -np.inf
        self._pmin[:] = np.inf
        self.rec[:] = np.nan

    @property
    def probing(self) -> bool:
        """Theta is frozen (probing, or the fit is due)."""
        return self.state == PROBING or self.state == FIT_DUE

    def _ramp(self, m: int) -> float:
        return 1.0 if m >= self.n_ramp else 0.5 - 0.5 * math.cos(math.pi * m / self.n_ramp)

    def step(self, k: int, gap: np.ndarray, u_ff: np.ndarray, mu: float) -> None:
        """Tick ``k`` of the adaptation: watch, or record and add the probe to ``u_ff`` [m] in place."""
        st = self.state
        n = self.n_iface
        if st == WATCHING:
            for r in range(n):
                g = float(gap[r])
                if g > self._pmax[r]:
                    self._pmax[r] = g
                if g < self._pmin[r]:
                    self._pmin[r] = g
                a = abs(float(u_ff[r]))
                if a > self.u_max:
                    self.u_max = a
            self.in_period += 1
            if self.in_period == self.period:
                amp = -math.inf
                for r in range(n):
                    amp = max(amp, 0.5 * (self._pmax[r] - self._pmin[r]))
                self.last_amp = amp
                p = self.params
                if mu < p.mu_thresh and amp > p.gap_thresh_m:
                    self.count += self.period
                else:
                    self.count = 0
                if self.count >= self.n_trigger:
                    if self.u_max + p.amplitude_m * self.omegas.size > p.u_limit_m:
                        self.state = REFUSED
                    else:
                        self.state = PROBING
                        self.k0 = k + 1
                        self.rec[:] = np.nan
                    self.notify = True
                self.in_period = 0
                self.u_max = 0.0
                self._pmax[:] = -np.inf
                self._pmin[:] = np.inf
            return
        if st != PROBING:
            return
        m = k - self.k0
        if m < 0:
            return
        s, mm = divmod(m, self.n_segment)
        if s < self.n_segments and mm >= self.n_settle:
            self.rec[s, mm - self.n_settle] = gap
        t = k * self.dt
        c = 0.0
        for w in self.omegas.tolist():
            c += math.cos(w * t)
        c *= self.params.amplitude_m
        if 1 <= s <= n:
            u_ff[s - 1] += self._ramp(mm) * c
        if mm < self.n_ramp and s >= 2:
            u_ff[s - 2] += (1.0 - self._ramp(mm)) * c
        if m == self.n_ticks - 1:
            self.state = FIT_DUE
            self.notify = True

    def finish(self, p_gu_now: np.ndarray) -> tuple[np.ndarray | None, dict]:
        """After the probe: the fitted P_gu (None when the fit is unusable) and what to log.

        Sets the state to WATCHING (or DONE after the last attempt); the caller installs P_gu
        and restarts Algorithm 1.
        """
        P, info = fit_segments(self.rec, self.k0, self.n_segment, self.n_settle, self.dt, self.omegas,
                               self.params.amplitude_m, p_gu_now)
        self.attempts += 1
        self.state = DONE if self.attempts >= self.params.max_attempts else WATCHING
        self.count = 0
        self.in_period = 0
        self.u_max = 0.0
        self._pmax[:] = -np.inf
        self._pmin[:] = np.inf
        self.notify = True
        return P, info


def fit_segments(rec: np.ndarray, k0: int, n_segment: int, n_settle: int, dt: float, omegas: np.ndarray,
                 amplitude: float, p_gu_now: np.ndarray) -> tuple[np.ndarray | None, dict]:
    """``P_gu`` from a baseline segment and one probe segment per input (see the module docstring).

    Parameters
    ----------
    rec : (1 + n_iface, n_record, n_iface) recorded gaps [m], NaN where not delivered.
    k0, n_segment, n_settle : the probe's first tick and its segment timing [ticks].
    dt : control period [s].
    omegas : (n_omega,) [rad/s].
    amplitude : the probe amplitude [m].
    p_gu_now : the P_gu in use (for the record of the change).

    Returns
    -------
    P_gu : (n_theta, n_theta), or None when a segment lacks samples or the fit is not finite.
    info : ``H_old``, ``H_new`` (lists of [re, im], per harmonic, row-major), ``reason`` if None.
    """
    from controller.identification import response_from_p_gu
    n_seg, n_rec, n = rec.shape
    om = np.asarray(omegas, dtype=float)
    cs = []
    for s in range(n_seg):
        ok = np.all(np.isfinite(rec[s]), axis=1)
        if n_rec - int(ok.sum()) > MAX_MISSING * n_rec:
            return None, {"reason": f"segment {s}: {n_rec - int(ok.sum())} of {n_rec} samples missing"}
        t = (k0 + s * n_segment + n_settle + np.arange(n_rec))[ok] * dt
        c, _, _, _ = _lstsq_fit(t, rec[s][ok], om)
        cs.append(c)                                  # (n_omega, n_iface)
    H = np.empty((om.size, n, n), dtype=complex)
    for j in range(n):
        H[:, :, j] = (cs[j + 1] - cs[0]) / amplitude
    H_old = response_from_p_gu(p_gu_now, om.size, n)

    def pairs(A):
        return [[float(z.real), float(z.imag)] for z in A.ravel()]

    info = {"H_old": pairs(H_old), "H_new": pairs(H)}
    if not np.all(np.isfinite(H)) or not np.any(np.abs(H) > 0):
        return None, info | {"reason": "the fitted H_u is not finite or zero"}
    return p_gu_from_response(H), info
