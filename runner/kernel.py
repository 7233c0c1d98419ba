"""The loop of a phase in compiled code: the controller's tick and the simulated rig's step, tick after tick.

:func:`run_block` runs up to ``rows.shape[0]`` ticks of one phase without
returning to Python: the measurement of the rig (:mod:`rig.sim.kernel`), the
controller's tick (:mod:`controller.kernel`, which writes its fields of the
tick row), the rig's step with the demand, the runner's fields of the row
(time, phase, status, lateness, compute time: from the end of the tick before,
the measurement in hand, or the block's start, to the rig's step done; one
clock read per tick, as a second one cost 0.1 us of a 2.1 us tick), then the divergence check and
the host's interlocks (:func:`rig.limits.limit_flags`). It stops early, and
says why, at what needs Python: the end of the phase, a scenario event's
time, a sensor's next noise block, anything the rig's step reported (a
limit, a trip), a divergence or an interlock, and the controller's call for
attention (its online re-identification changed state). The rows are the block the log
and the metrics take (:class:`runner.loop._Rows`); the loop in Python
(:func:`runner.loop._run_phase`) does the same tick by tick for any other rig.
"""
from __future__ import annotations

import pathlib

import numpy as np

from controller import kernel as C
from rig.limits import limit_flags
from rig.sim import kernel as R
from tickjit import key_cache_on, monotonic_ns, njit

__all__ = ["run_block", "BLOCK_FULL", "PHASE_END", "EVENT_DUE", "NOISE", "RIG", "DIVERGED", "SAFETY", "CONTROLLER",
           "CALLEES"]

#: the files whose compiled functions run_block calls (and inlines), relative to the project root
CALLEES = ("controller/kernel.py", "rig/sim/kernel.py", "rig/limits.py", "tickjit/__init__.py",
           "tickjit/views.py")

BLOCK_FULL, PHASE_END, EVENT_DUE, NOISE, RIG, DIVERGED, SAFETY, CONTROLLER = range(8)


@njit
def _needs_noise(rk) -> bool:
    f, i, n = rk.f, rk.i, rk.n
    return bool((f[R.F_SF_NOISE] > 0 and not i[R.I_SF_IDEAL] and n[R.N_SF_NI] >= rk.noise_f.shape[0]) or
                (f[R.F_SX_NOISE] > 0 and not i[R.I_SX_IDEAL] and n[R.N_SX_NI] >= rk.noise_x.shape[0]))


@njit
def run_block(ctable, rtable, rows, n_ticks, next_event_t, phase_f, offsets, limits, lateness, ts):
    """Up to ``len(rows)`` ticks; returns ``(rows filled, why it stopped, the rig's last step code)``.

    Parameters
    ----------
    ctable, rtable : the tables of the controller's and the rig's kernels (:func:`tickjit.views.table_of`:
        two arrays to unbox per call, not the kernels' 54).
    rows : (n, width) float64, the rows to fill (the tick record's layout).
    n_ticks : the phase ends when the controller's tick count reaches it.
    next_event_t : rig time of the next scenario event [s] (inf: none).
    phase_f : the phase field's value.
    offsets : int64 [t, phase, status, lateness, compute_time] offsets in a row.
    limits : float64 [divergence gap, |y_exp|, |lambda|, |gap_rate|, -energy out] (inf: none).
    lateness : the lateness field of the first row [s] (0 headless).
    ts : (2,) int64 scratch of the clock.
    """
    o_t, o_phase, o_st, o_late, o_comp = offsets[0], offsets[1], offsets[2], offsets[3], offsets[4]
    div, pos_lim, f_lim, v_lim, e_lim = limits[0], limits[1], limits[2], limits[3], limits[4]
    check = pos_lim < np.inf or f_lim < np.inf or v_lim < np.inf or e_lim > -np.inf
    ck, rk = C.ctrl_of(ctable), R.rig_of(rtable)
    ni = ck.i[C.I_NI]
    j = 0
    rc = 0
    why = BLOCK_FULL
    t0 = monotonic_ns(ts)                    # one clock read per tick: a tick's end is the next one's start
    while j < rows.shape[0]:
        if ck.n[C.N_K] >= n_ticks:
            why = PHASE_END
            break
        if rk.s[R.S_TIME] + 1e-12 >= next_event_t:
            why = EVENT_DUE
            break
        if _needs_noise(rk):
            why = NOISE
            break
        row = rows[j]
        C.tick(ck, rk.meas[0:1], rk.meas[1:2], row)
        rc = R.step(rk, ck.u[0], True)
        t1 = monotonic_ns(ts)
        row[o_comp] = (t1 - t0) * 1e-9
        t0 = t1
        # as the loop in Python: the rig's measurement object is reused, so time and status are the step's
        row[o_t] = rk.s[R.S_TIME]
        row[o_phase] = phase_f
        row[o_st] = float(rk.n[R.N_STATUS])
        row[o_late] = lateness if j == 0 else 0.0
        j += 1
        g0 = 0.0
        for r in range(ni):
            a = abs(ck.gap[r])
            if not a <= g0:
                g0 = a
        if not g0 <= div:                    # also NaN: the tick is on record
            why = DIVERGED
            break
        if check:
            bad = ck.s[C.S_E_IN] < e_lim
            for r in range(ni):               # the measurement after the step, as in Python
                if limit_flags(rk.meas[0], rk.meas[1], ck.gap_rate[r], -pos_lim, pos_lim, f_lim, v_lim):
                    bad = True
            if bad:
                why = SAFETY
                break
        if rc:
            why = RIG
            break
        if ck.n[C.N_RE_NOTIFY]:              # the re-identification changed state: Python fits, logs
            why = CONTROLLER
            break
    return j, why, rc


key_cache_on((run_block, _needs_noise), [pathlib.Path(__file__).resolve().parents[1] / c for c in CALLEES])

