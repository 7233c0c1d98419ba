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
* ``reidentifications``: probes of the online re-identification that started;
  ``reidentify_refused``: it did not try (the probe could pass the demand limit).

Tracking metrics, for every compensator kind alike (the field's, e.g. the RTHS benchmark of
Silva et al., MSSP 135, 2020); the *tracking window* is the last :data:`TRACK_WINDOW_S` of the
phase (at least :data:`FINAL_PERIODS` excitation periods, at most the phase):

* ``gap_rms_over_vir``: RMS of the gap over RMS of ``y_vir``, the whole phase (all interface DOF
  together); ``gap_rms_over_vir_final``: the same over the tracking window;
  ``gap_peak_over_vir``: the largest |gap| over the largest |y_vir|, the whole phase.
* ``tracking_delay_s``: the delay of ``y_exp`` behind ``y_vir`` over the tracking window, the lag of
  the largest unbiased cross-correlation of the two (means removed) within +-half an excitation
  period, refined by a parabola through its neighbours (:func:`tracking_delay`); positive: ``y_exp``
  lags; None without a peak inside that range. With several interface DOF, the largest in magnitude.
* ``harmonic_amp_error``, ``harmonic_phase_error_deg``: per basis harmonic ``k Omega_0`` (harmonic
  excitation only), ``|Y_exp / Y_vir| - 1`` and ``angle(Y_exp / Y_vir)`` [deg] (negative: ``y_exp``
  lags) of the harmonics fitted over the tracking window (:func:`controller.identification.fit_harmonics`);
  the worst interface DOF; None where ``y_vir`` has no such harmonic.
* ``pc_dissipated_j``: what the passivity controller took out of the virtual component, the last
  ``pc_energy`` minus the last ``E_in`` (with ``[compensator.passivity]`` on).
* Energy put out by the transfer system (``energy_outflow_j``), time to stability and (with the
  run's stop reason) :func:`outcome` are the definitions above, for every kind: the violation
  flag is ``P_in < P_lim`` whatever computes the demand.
"""
from __future__ import annotations

import math
from typing import Any

import numpy as np

from controller.identification import fit_harmonics
from controller.record import ADAPTATION, TickLayout
from controller.reference import harmonic_response
from tickjit import njit

__all__ = ["RunMetrics", "metrics_of_ticks", "metrics_for", "y_amp_vir", "demand_limit", "outcome", "OUTCOMES",
           "FINAL_PERIODS", "STABLE_TAIL_S", "GROWTH_FACTOR", "SYNC_GAP_REL", "TRACK_WINDOW_S", "tracking_delay",
           "harmonic_errors"]

#: excitation periods at the end of the phase over which the final gap is taken
FINAL_PERIODS = 4
#: a phase with a violation in its last this many seconds has not reached stability [s]
STABLE_TAIL_S = 0.5
#: a period whose gap amplitude exceeds this many y_amp is "growth"
GROWTH_FACTOR = 2.0
#: a completed run whose final gap is at most this many y_amp is synchronized
SYNC_GAP_REL = 0.05
#: how a run can end (:func:`outcome`)
OUTCOMES = ("synchronized", "stable", "stopped safely", "unsafe")
#: the tracking window: the last this many seconds of the phase [s] (at least FINAL_PERIODS periods)
TRACK_WINDOW_S = 2.0
_SATURATED = 1 << 5         # rig.driver.Status.DEMAND_SATURATED (the controller does not import the rig)


def outcome(stop_reason: str, metrics: dict, sync_gap_rel: float = SYNC_GAP_REL) -> str:
    """How a run ended, one of :data:`OUTCOMES`.

    ``unsafe``: the rig's own interlock tripped (the host did not stop the test before the rig's
    limits), the demand reached the rig's limit (``saturated_s``), or an error left the safe state
    unconfirmed; ``stopped safely``: the host stopped the test (divergence, its interlocks, Ctrl-C);
    ``synchronized``: completed with the final gap at most ``sync_gap_rel`` y_amp; ``stable``:
    completed, not synchronized.
    """
    if stop_reason in ("interlock", "error") or metrics.get("saturated_s") is not None:
        return "unsafe"
    if stop_reason in ("diverged", "safety", "interrupted"):
        return "stopped safely"
    g = metrics.get("final_gap_rel")
    return "synchronized" if g is not None and g <= sync_gap_rel else "stable"


def y_amp_vir(cfg) -> float:
    """Amplitude of the virtual interface alone under the excitation [m], max_i |(G (K - W^2 M + j W D)^-1 F)_i|.

    For a random excitation: sqrt(2) times its RMS response (the amplitude of a sinusoid of that
    RMS), :func:`controller.excitation.response_rms` of the run's own sequence.
    """
    M, D, K, G = cfg.virtual.arrays()
    if cfg.excitation.kind != "harmonic":
        from controller.excitation import response_rms, sequence_of
        seq = sequence_of(cfg.excitation, cfg.run.dt, cfg.run.duration_s)
        return float(math.sqrt(2.0) * np.max(response_rms(M, D, K, G, seq, cfg.run.dt)))
    X = harmonic_response(M, D, K, np.asarray(cfg.excitation.amplitude_n, dtype=float), cfg.omega0)
    return float(np.max(np.abs(G @ X)))


def demand_limit(cfg) -> float:
    """The demand the rig saturates at [m]: its position limit, or the cascaded drive's stroke, the tighter."""
    lim = cfg.rig.limits.position_m
    stroke = getattr(cfg.rig.drive_params, "stroke_limit_m", math.inf)
    return float(min(lim, stroke))


# the accumulator's float state (NaN: not seen yet) and int state
(_T0, _T1, _PEAK, _MIN_P, _MIN_E, _MIN_NU, _MU, _E_LAST, _TV0, _TV1, _SAT, _MAX_U, _MAX_Y, _SG2, _SV2, _VPEAK,
 _PCE_LAST) = range(17)
(_N, _NVIOL, _IN_PERIOD, _N_PERIODS, _TAIL_POS, _TAIL_FILL, _REID_LAST, _REID_N, _REID_REFUSED, _TRK_POS,
 _TRK_FILL) = range(11)


@njit
def _accumulate(rows, off, f, st, tail, pmax, pmin, periods, period, demand_limit_m, track):
    """Fold a block of tick rows into the accumulator (the one implementation of the metrics' bookkeeping).

    ``off`` = offsets [t, phase, status, power_in, energy_in, mu, nu, violation, gap, u, y_exp] and n_iface,
    then the offsets of the reidentify, y_vir and pc_energy fields. ``track`` is the tracking window's ring,
    rows ``[t, y_vir..., y_exp...]``.
    Returns the number of adaptation rows taken; ``periods`` must have room for every period the block ends.
    """
    o_t, o_ph, o_st, o_p, o_e, o_mu, o_nu, o_v = off[0], off[1], off[2], off[3], off[4], off[5], off[6], off[7]
    o_g, o_u, o_y, ni, o_re, o_yv, o_pce = off[8], off[9], off[10], off[11], off[12], off[13], off[14]
    L = tail.shape[0]
    LT = track.shape[0]
    taken = 0
    for j in range(rows.shape[0]):
        row = rows[j]
        if row[o_ph] != 1.0:                  # controller.record.ADAPTATION
            continue
        t = row[o_t]
        if f[_T0] != f[_T0]:
            f[_T0] = t
        f[_T1] = t
        ag = 0.0
        au = 0.0
        ay = 0.0
        tp = st[_TRK_POS]
        track[tp, 0] = t
        for r in range(ni):
            g = row[o_g + r]
            a = abs(g)
            if not a <= ag:                   # a NaN gap is the largest (the run diverged)
                ag = a
            au = max(au, abs(row[o_u + r]))
            ay = max(ay, abs(row[o_y + r]))
            yv = row[o_yv + r]
            f[_SG2] += g * g
            f[_SV2] += yv * yv
            f[_VPEAK] = max(f[_VPEAK], abs(yv))
            track[tp, 1 + r] = yv
            track[tp, 1 + ni + r] = row[o_y + r]
            tail[st[_TAIL_POS], r] = g
            if g > pmax[r]:
                pmax[r] = g
            if g < pmin[r]:
                pmin[r] = g
        if not ag <= f[_PEAK]:
            f[_PEAK] = ag
        p, e = row[o_p], row[o_e]
        f[_MIN_P] = min(f[_MIN_P], p)
        f[_MIN_E] = min(f[_MIN_E], e)
        f[_MIN_NU] = min(f[_MIN_NU], row[o_nu])
        f[_MU] = row[o_mu]
        f[_E_LAST] = e
        if o_pce >= 0:                        # the passivity controller's field, in runs that have it
            f[_PCE_LAST] = row[o_pce]
        tp += 1
        st[_TRK_POS] = tp if tp < LT else 0
        if st[_TRK_FILL] < LT:
            st[_TRK_FILL] += 1
        re = int(row[o_re])
        if re != st[_REID_LAST]:
            if re == 1:                       # controller.reidentify.PROBING: a probe started
                st[_REID_N] += 1
            elif re == 4:                     # REFUSED
                st[_REID_REFUSED] = 1
            st[_REID_LAST] = re
        if row[o_v] > 0.5:
            if f[_TV0] != f[_TV0]:
                f[_TV0] = t
            f[_TV1] = t
            st[_NVIOL] += 1
        f[_MAX_U] = max(f[_MAX_U], au)
        f[_MAX_Y] = max(f[_MAX_Y], ay)
        if f[_SAT] != f[_SAT] and (au >= demand_limit_m * (1 - 1e-9) or (int(row[o_st]) & _SATURATED) != 0):
            f[_SAT] = t
        st[_TAIL_POS] = (st[_TAIL_POS] + 1) % L
        st[_TAIL_FILL] = min(st[_TAIL_FILL] + 1, L)
        st[_IN_PERIOD] += 1
        if st[_IN_PERIOD] == period:          # a whole excitation period from the phase's first tick
            amp = -np.inf
            for r in range(ni):
                amp = max(amp, 0.5 * (pmax[r] - pmin[r]))
                pmax[r] = -np.inf
                pmin[r] = np.inf
            periods[st[_N_PERIODS]] = amp
            st[_N_PERIODS] += 1
            st[_IN_PERIOD] = 0
        st[_N] += 1
        taken += 1
    return taken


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
    harmonic : bool, optional
        The excitation is harmonic (the harmonic errors are defined). Default True.
    passivity : bool, optional
        The passivity controller is on (``pc_dissipated_j`` is defined). Default False.
    """

    def __init__(self, layout: TickLayout, dt: float, frequency_hz: float, y_amp: float | None = None,
                 demand_limit_m: float = math.inf, harmonic: bool = True, passivity: bool = False):
        self.layout = layout
        self.dt = float(dt)
        self.frequency_hz = float(frequency_hz)
        self.period = max(1, int(round(1.0 / (frequency_hz * dt))))
        self.y_amp = y_amp
        self.demand_limit_m = float(demand_limit_m)
        self.harmonic, self.passivity = bool(harmonic), bool(passivity)
        o = layout.offset
        n = layout.n_iface
        self._off = np.array([o["t"], o["phase"], o["status"], o["power_in"], o["energy_in"], o["mu"], o["nu"],
                              o["violation"], o["gap"], o["u"], o["y_exp"], n, o["reidentify"], o["y_vir"],
                              o.get("pc_energy", -1)], dtype=np.int64)
        self._f = np.full(17, np.nan)
        self._f[[_PEAK, _MIN_E, _MAX_U, _MAX_Y, _SG2, _SV2, _VPEAK, _PCE_LAST]] = 0.0
        self._f[_MIN_P] = np.inf
        self._f[_MIN_NU] = 1.0
        self._st = np.zeros(11, dtype=np.int64)
        self._track = np.zeros((max(FINAL_PERIODS * self.period, int(round(TRACK_WINDOW_S / self.dt))), 1 + 2 * n))
        self._tail = np.zeros((FINAL_PERIODS * self.period, n))
        self._pmax = np.full(n, -np.inf)         # the current period's running max / min of the gap
        self._pmin = np.full(n, np.inf)
        self._periods = np.zeros(256)
        self.add(np.zeros((0, layout.width)))  # load the compiled fold now, not at the loop's first block

    def add(self, rows: np.ndarray) -> None:
        """Take a block of rows ``(n, width)`` in time order (rows of other phases are skipped)."""
        need = int(self._st[_N_PERIODS]) + len(rows) // self.period + 2
        if need > len(self._periods):
            self._periods = np.concatenate([self._periods, np.zeros(max(need, 2 * len(self._periods)))])
        _accumulate(np.ascontiguousarray(rows), self._off, self._f, self._st, self._tail, self._pmax, self._pmin,
                    self._periods, self.period, self.demand_limit_m, self._track)

    def result(self) -> dict[str, Any]:
        """The metrics (JSON-ready: None where undefined)."""
        f, st = self._f, self._st
        n = int(st[_N])
        out: dict[str, Any] = {"adaptation_ticks": n}
        if n == 0:
            return out
        t0, t1 = float(f[_T0]), float(f[_T1])
        fill, pos = int(st[_TAIL_FILL]), int(st[_TAIL_POS])
        tail = np.roll(self._tail, -pos, axis=0)[len(self._tail) - fill:]      # the last rows, oldest first
        final = float(np.max(0.5 * (tail.max(axis=0) - tail.min(axis=0))))
        means = tail.mean(axis=0)
        offset = float(means[np.argmax(np.abs(means))])
        periods = self.period_gap_m
        if f[_TV0] != f[_TV0]:
            tts = 0.0
        else:
            tts = float(f[_TV1] - f[_TV0]) if f[_TV1] < t1 - STABLE_TAIL_S else None
        growth = None
        if self.y_amp and periods.size:
            above = np.flatnonzero(periods > GROWTH_FACTOR * self.y_amp)
            if above.size:
                growth = (int(above[0]) + 1) * self.period * self.dt
        out.update({
            "duration_s": t1 - t0 + self.dt,
            "peak_gap_m": float(f[_PEAK]),
            "final_gap_m": final,
            "final_gap_offset_m": offset,
            "peak_period_gap_m": float(periods.max()) if periods.size else None,
            "min_period_gap_m": float(periods[1:].min()) if periods.size > 1 else None,
            "growth_s": growth,
            "final_mu": float(f[_MU]),
            "min_nu": float(f[_MIN_NU]),
            "min_power_in_w": float(f[_MIN_P]),
            "peak_power_outflow_w": max(0.0, -float(f[_MIN_P])),
            "energy_outflow_j": max(0.0, -float(f[_MIN_E])),
            "energy_in_final_j": float(f[_E_LAST]),
            "violations": int(st[_NVIOL]),
            "first_violation_s": None if f[_TV0] != f[_TV0] else float(f[_TV0]) - t0,
            "time_to_stability_s": tts,
            "saturated_s": None if f[_SAT] != f[_SAT] else float(f[_SAT]) - t0,
            "max_abs_u_m": float(f[_MAX_U]),
            "max_abs_y_exp_m": float(f[_MAX_Y]),
            "reidentifications": int(st[_REID_N]),
            "reidentify_refused": bool(st[_REID_REFUSED]),
        })
        out.update(self._tracking())
        if self.y_amp:
            out["y_amp_m"] = self.y_amp
            for k in ("peak_gap", "final_gap", "final_gap_offset", "peak_period_gap", "min_period_gap"):
                v = out[f"{k}_m"]
                out[f"{k}_rel"] = None if v is None else v / self.y_amp
        return {k: (None if isinstance(v, float) and not math.isfinite(v) and k != "peak_gap_m" else v)
                for k, v in out.items()}

    def _tracking(self) -> dict[str, Any]:
        """The tracking metrics (module docstring) from the sums and the tracking window."""
        f, st = self._f, self._st
        ni = self.layout.n_iface
        out: dict[str, Any] = {
            "gap_rms_over_vir": math.sqrt(f[_SG2] / f[_SV2]) if f[_SV2] > 0 else None,
            "gap_peak_over_vir": float(f[_PEAK] / f[_VPEAK]) if f[_VPEAK] > 0 else None,
            "gap_rms_over_vir_final": None, "tracking_delay_s": None,
            "harmonic_amp_error": None, "harmonic_phase_error_deg": None,
            "pc_dissipated_j": float(f[_PCE_LAST] - f[_E_LAST]) if self.passivity else None}
        fill, pos = int(st[_TRK_FILL]), int(st[_TRK_POS])
        w = np.roll(self._track, -pos, axis=0)[len(self._track) - fill:]      # oldest first
        t, yv, ye = w[:, 0], w[:, 1:1 + ni], w[:, 1 + ni:]
        if not (len(w) > 8 and np.all(np.isfinite(w))):
            return out
        v2 = float(np.sum(yv ** 2))
        if v2 > 0:
            out["gap_rms_over_vir_final"] = math.sqrt(float(np.sum((yv - ye) ** 2)) / v2)
        lags = [tracking_delay(yv[:, r], ye[:, r], self.dt, max(1, int(round(0.5 / (self.frequency_hz * self.dt)))))
                for r in range(ni)]
        lags = [x for x in lags if x is not None]
        if lags:
            out["tracking_delay_s"] = max(lags, key=abs)
        if self.harmonic:
            n_om = self.layout.n_omega
            if len(w) >= 1 + 2 * n_om:
                amp, ph = harmonic_errors(t - t[0], yv, ye, 2 * math.pi * self.frequency_hz * np.arange(1, n_om + 1))
                out["harmonic_amp_error"], out["harmonic_phase_error_deg"] = amp, ph
        return out

    @property
    def period_gap_m(self) -> np.ndarray:
        """Half the peak-to-peak gap of each whole excitation period so far [m] (the learning curve)."""
        return self._periods[:int(self._st[_N_PERIODS])].copy()


def tracking_delay(y_vir: np.ndarray, y_exp: np.ndarray, dt: float, max_lag: int) -> float | None:
    """The delay of ``y_exp`` behind ``y_vir`` [s] by cross-correlation (None if either is constant).

    With ``a``, ``b`` the two signals less their means, the normalized cross-correlation over the
    samples the two overlap at lag ``l`` ::

        rho(l) = sum_n a[n] b[n + l] / sqrt(sum_n a[n]^2 sum_n b[n + l]^2)

    (1 exactly at the shift of a shifted copy, where a plain correlation's peak moves with the
    edges of the window), for ``|l| <= min(max_lag, N / 4)`` samples; the lag of its largest
    value, refined by the vertex of the parabola through it and its neighbours, times ``dt``; None
    when the largest value is at an end of the range (no peak within it).
    """
    a = np.asarray(y_vir, dtype=float) - np.mean(y_vir)
    b = np.asarray(y_exp, dtype=float) - np.mean(y_exp)
    n = len(a)
    if n < 8 or not np.any(a) or not np.any(b):
        return None
    L = int(max(1, min(max_lag, n // 4)))
    nfft = 1 << int(math.ceil(math.log2(2 * n)))
    c = np.fft.irfft(np.fft.rfft(b, nfft) * np.conj(np.fft.rfft(a, nfft)), nfft)
    lags = np.arange(-L, L + 1)
    ca = np.concatenate([[0.0], np.cumsum(a * a)])      # ca[m] = sum_{n < m} a[n]^2
    cb = np.concatenate([[0.0], np.cumsum(b * b)])
    pos = lags >= 0
    # overlap at lag l >= 0: a[0 : n - l], b[l : n]; at l < 0: a[-l : n], b[0 : n + l]
    ea = np.where(pos, ca[n - np.abs(lags)], ca[n] - ca[np.abs(lags)])
    eb = np.where(pos, cb[n] - cb[np.abs(lags)], cb[n - np.abs(lags)])
    den = np.sqrt(ea * eb)
    vals = np.divide(c[lags % nfft], den, out=np.zeros(len(lags)), where=den > 0)
    j = int(np.argmax(vals))
    if j == 0 or j == len(vals) - 1:
        return None                                   # no peak inside the range: no delay to tell
    shift = 0.0
    curv = vals[j - 1] - 2.0 * vals[j] + vals[j + 1]
    if curv < 0:
        shift = 0.5 * (vals[j - 1] - vals[j + 1]) / curv
    return float((lags[j] + shift) * dt)


def harmonic_errors(t: np.ndarray, y_vir: np.ndarray, y_exp: np.ndarray, omegas: np.ndarray):
    """Amplitude and phase error of ``y_exp`` against ``y_vir`` at each of ``omegas`` [rad/s].

    ``y_vir``, ``y_exp``: ``(N, n_iface)``. Both are fitted with an offset and the harmonics
    (:func:`controller.identification.fit_harmonics`); ``E = Y_exp / Y_vir``, the amplitude error
    ``|E| - 1`` and the phase error ``angle(E)`` [deg], for each harmonic the interface DOF with
    the largest magnitude of each. A harmonic ``y_vir`` lacks (below 1e-9 of its largest) is None.
    Returns two lists, one entry per harmonic.
    """
    cv = np.atleast_2d(fit_harmonics(t, y_vir, omegas).reshape(len(omegas), -1))
    ce = np.atleast_2d(fit_harmonics(t, y_exp, omegas).reshape(len(omegas), -1))
    big = np.max(np.abs(cv))
    amp, ph = [], []
    for h in range(len(omegas)):
        ok = np.abs(cv[h]) > 1e-9 * big
        if big == 0 or not np.any(ok):
            amp.append(None)
            ph.append(None)
            continue
        e = ce[h][ok] / cv[h][ok]
        a = np.abs(e) - 1.0
        p = np.degrees(np.angle(e))
        amp.append(float(a[np.argmax(np.abs(a))]))
        ph.append(float(p[np.argmax(np.abs(p))]))
    return amp, ph


def metrics_for(cfg, layout: TickLayout, y_amp: float | None = None) -> RunMetrics:
    """The :class:`RunMetrics` of a configuration's run: the loop's and the log's (:func:`metrics_of_ticks`)."""
    return RunMetrics(layout, cfg.run.dt, cfg.excitation.frequency_hz, y_amp=y_amp, demand_limit_m=demand_limit(cfg),
                      harmonic=cfg.excitation.kind == "harmonic", passivity=cfg.compensator.passivity.enabled)


def metrics_of_ticks(ticks: dict[str, np.ndarray], cfg, y_amp: float | None = None) -> dict[str, Any]:
    """:class:`RunMetrics` of a whole log's tick arrays (``runlog.read_ticks``) and its configuration."""
    layout = TickLayout(cfg.virtual.n_dof, cfg.virtual.n_iface, cfg.adaptation.n_harmonics,
                        compensator=cfg.compensator.kind != "harmonic", passivity=cfg.compensator.passivity.enabled)
    n = len(ticks["t"])
    rows = np.zeros((n, layout.width))
    for name in layout.offset:
        if name in ticks:
            rows[:, layout.slice(name)] = np.asarray(ticks[name], dtype=float).reshape(n, -1)
    m = metrics_for(cfg, layout, y_amp)
    m.add(rows)
    return m.result()
