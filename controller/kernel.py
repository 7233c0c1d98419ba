"""The hybrid tick in compiled code: the implementation the loop runs.

:func:`tick` is one control tick of :class:`controller.hybrid.HybridController`
(virtual substructure, gap and rate, P_in/E_in, Algorithm 1 with its hold
budget, LMS, basis, peak filter, identification probe and record) on flat
arrays, compiled with numba (``cache=True``: a second run starts at once).
The arithmetic is written in the order of the readable reference (the
component classes of this package), so that the two give the same
trajectories; ``tests/test_compiled.py`` holds them to it.

The state and the constants of one controller live in a :class:`CtrlKernel`
(a named tuple of arrays, see :func:`controller.compiled.kernel_of`); scalar
entries sit at the indices named below. ``RTHT_NO_JIT=1`` runs this module
as plain Python (slow; for debugging), see :mod:`controller.jit`.

The compensator seam (:mod:`controller.compensators`, docs/compensators.md): ``I_KIND`` selects
what computes the demand in the adaptation phase: the harmonic filter (the default, the code
path of before) or another kind, dispatched by :func:`_compensate` on the kind's number
(:data:`KIND_CODES`), each with its state in the generic arrays ``cf`` (float constants), ``ci``
(int constants and state), ``cs`` (float state) and ``cb`` (a 2-D float buffer). The compiled
code of every kind lives in this file: numba's cache of a function does not see a change in
another file it calls (a user's kind edited elsewhere would run stale).
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from tickjit import key_cache_on, njit
from tickjit.views import B2, F1, F2, F3, I1, unpacker

__all__ = ["CtrlKernel", "tick", "tick_table", "ctrl_of", "skip", "hold", "restart"]


# Indices of the float constants ``k.f`` (numba reads module-level ints as constants)
F_DT = 0
F_INV_DT = 1
F_OMEGA0 = 2
F_RAMP_S = 3
F_LP_ALPHA = 4
F_LP_BETA = 5
F_MU_INIT = 6
F_B_MU = 7
F_DA_MU_DOWN = 8
F_DA_GAMMA_UP = 9
F_DA_GAMMA_DOWN = 10
F_GAMMA_MAX = 11
F_B_GAMMA = 12
F_P_LIM = 13
F_HOLD_SHARE = 14
F_HOLD_CAP = 15
F_LAM_MAX = 16
F_ID_AMP = 17
F_E_LIM = 18
F_E_RHO = 19
F_RE_MU = 20
F_RE_GAP = 21
F_RE_AMP = 22
F_RE_ULIM = 23
F_PC_AMAX = 24
F_RE_RESTART = 25    # reidentify.mu_restart_rel: Algorithm 1 restarts at this share of mu_init
F_RE_GRACE_E = 26    # reidentify.grace_energy_j: the gross outflow the grace after a restart may let out [J]
F_SIZE = 27

# Indices of the int constants ``k.i`` (numba reads module-level ints as constants)
I_NI = 0
I_ND = 1
I_NTH = 2
I_NOM = 3
I_HAS_LP = 4
I_ENABLED = 5
I_HOLD_CAP = 6
I_PEAK = 7
I_NS = 8
I_PHASE = 9
I_ID_NTICKS = 10
I_ID_NSEG = 11
I_ID_NSETTLE = 12
I_ID_NRECORD = 13
I_ID_NRAMP = 14
I_LMS = 15
I_BASIS = 16
I_O_FEXT = 17
I_O_YVIR = 18
I_O_YEXP = 19
I_O_GAP = 20
I_O_GR = 21
I_O_FORCE = 22
I_O_U = 23
I_O_UFF = 24
I_O_PIN = 25
I_O_EIN = 26
I_O_MU = 27
I_O_MUBAR = 28
I_O_GAMMA = 29
I_O_NU = 30
I_O_AMU = 31
I_O_AGAM = 32
I_O_VIOL = 33
I_O_THETA = 34
I_ENERGY = 35
I_RE = 36
I_RE_PERIOD = 37
I_RE_NTRIG = 38
I_RE_NSEG = 39
I_RE_NSETTLE = 40
I_RE_NRAMP = 41
I_RE_NTICKS = 42
I_RE_NSEGS = 43
I_O_EOBS = 44
I_O_REID = 45
I_KIND = 46
I_PC = 47
I_EXC = 48
I_O_COMP = 49
I_O_PCA = 50
I_O_PCE = 51
I_RE_GRACE = 52      # reidentify.grace_s in ticks: the grace after a restart (0: none)
I_SIZE = 53

# Indices of the float state ``k.s``: the logged signals, then Algorithm 1's own variables (numba reads module-level ints as constants)
S_P_IN = 0
S_E_IN = 1
S_MU = 2
S_GAMMA = 3
S_MU_BAR = 4
S_NU = 5
S_A_MU = 6
S_A_GAMMA = 7
S_HOLD_BUDGET = 8
S_SUP_MU = 9
S_SUP_GAMMA = 10
S_E_OBS = 11
S_RE_UMAX = 12
S_RE_AMP = 13
S_PC_E = 14
S_PC_ALPHA = 15
S_GRACE_EOUT = 16    # gross E_out since the restart of a grace: sum of max(0, -P_in) dt [J]
S_SIZE = 17

# Indices of the int state ``k.n`` (numba reads module-level ints as constants)
N_K = 0
N_PRIMED = 1    # ticks the next gap difference spans: 1, more after a skip, 0 before the first gap
N_VIOLATED = 2
N_HELD = 3
N_VIOLATIONS = 4
N_HELD_TICKS = 5
N_HELD_VIOLATIONS = 6
N_HOLDS_CUT = 7
N_HOLD_LEFT = 8
N_RE_STATE = 9
N_RE_K0 = 10
N_RE_COUNT = 11
N_RE_INPER = 12
N_RE_NOTIFY = 13
N_RE_ATTEMPTS = 14
N_GRACE_LEFT = 15
N_GRACE_VIOL = 16
N_GRACE_END = 17     # GRACE_TIME / GRACE_ENERGY in the tick a grace ended (the runner's service clears it)
N_SIZE = 18

#: values of I_PEAK / I_LMS / I_BASIS: the paths of the reference components
PEAK_NONE, PEAK_SINGLE, PEAK_MULTI = 0, 1, 2
LMS_TINY, LMS_SMALL, LMS_LARGE = 0, 1, 2
BASIS_SINGLE, BASIS_SCALAR, BASIS_VECTOR = 0, 1, 2
IDENTIFICATION, ADAPTATION = 0, 1
#: states of the re-identification (controller.reidentify)
RE_WATCHING, RE_PROBING, RE_FIT_DUE, RE_DONE, RE_REFUSED = 0, 1, 2, 3, 4
#: values of I_KIND: the compensator kinds (testconfig.schema.COMPENSATOR_PARAMS), and I_EXC
KIND_HARMONIC, KIND_NONE, KIND_GAIN, KIND_POLYNOMIAL, KIND_ATS = 0, 1, 2, 3, 4
KIND_CODES = {"harmonic": KIND_HARMONIC, "none": KIND_NONE, "gain": KIND_GAIN, "polynomial": KIND_POLYNOMIAL,
              "ats": KIND_ATS}
EXC_HARMONIC, EXC_RANDOM = 0, 1
#: values of N_GRACE_END (controller.supervisor.GRACE_*)
GRACE_NONE, GRACE_TIME, GRACE_ENERGY = 0, 1, 2


class CtrlKernel(NamedTuple):
    """One controller's constants and state as arrays (built by :func:`controller.compiled.kernel_of`)."""

    f: F1                  # float constants, F.*
    i: I1                  # int constants, I.*
    omegas: F1             # (n_omega,) basis frequencies [rad/s]
    f_ext_amp: F1          # (n_dof,) [N]
    G: F2                  # (n_iface, n_dof)
    phi: F2                # (2 n_dof, 2 n_dof + n_iface + n_dof): x[k+1] = phi [x; f_b; f_ext]
    P: F2                  # (n_theta, n_theta) P_gu
    sections: F2           # (n_sections, 5) b0 b1 b2 a1 a2 of the peak filter
    s: F1                  # float state, S.*
    n: I1                  # int state, N.*
    x: F1                  # (2 n_dof,) virtual state [q; q']
    theta: F1              # (n_theta,)
    prev: F1               # (n_iface,) last gap (differentiator)
    lp: F1                 # (n_iface,) low pass on the rate
    s1: F2                 # (n_sections, n_iface) biquad states
    s2: F2
    gap: F1                # (n_iface,) signals of the last tick
    gap_rate: F1
    u_ff: F1
    u: F1
    f_ext: F1              # (n_dof,)
    y_vir: F1              # (n_iface,)
    W: F2                  # (n_iface, n_theta) basis matrix
    wg: F1                 # (n_theta,) scratch
    zb: F1                 # (n_theta,) scratch
    tmp_in: F1             # (n_iface,) scratch of skip()
    tmp_out: F1
    z: F1                  # (2 n_dof + n_iface + n_dof,) scratch
    rec: F3                # (n_iface, n_record, n_iface) identification record
    seen: B2               # (n_iface, n_record) bool
    re_rec: F3             # (1 + n_iface, n_record, n_iface) re-identification record (NaN: not delivered)
    re_pmax: F1            # (n_iface,) the watcher's running max / min of the gap over the period
    re_pmin: F1
    cf: F1                 # the compensator kind's float constants, int constants and state, float state,
    ci: I1                 # and 2-D buffer (controller.compensators: each kind's arrays())
    cs: F1
    cb: F2
    coef: F1               # (3 n_iface,) the compensator's coefficients (the record's comp field)
    ydot: F1               # (n_iface,) virtual interface velocity G q' of the tick
    fseq: F2               # (n, n_dof) the excitation sequence of a non-harmonic excitation
    rec_y: F3              # (n_iface, n_record, n_iface) identification record of y_exp
    force: F1              # (n_iface,) the last measured interface force [N] (skip() interpolates from it)
    f_skip: F1             # (n_iface,) scratch of skip(): the interpolated force of a missed tick


@njit(inline="always")
def _supervisor(k: CtrlKernel, p_in: float):
    """Algorithm 1 with the hold budget and the grace (controller.supervisor.PowerFlowSupervisor.step)."""
    f, i, s, n = k.f, k.i, k.s, k.n
    p_lim = f[F_P_LIM]
    enabled = i[I_ENABLED] != 0
    ev = False
    if i[I_ENERGY]:                       # the energy-aware test (beyond the paper)
        e = f[F_E_RHO] * s[S_E_OBS] + p_in * f[F_DT]
        s[S_E_OBS] = e
        ev = not e >= f[F_E_LIM]
    grace = False
    if n[N_GRACE_LEFT]:                   # after a re-identification: the bounded grace
        n[N_GRACE_LEFT] -= 1
        e = s[S_GRACE_EOUT]
        if not p_in >= 0.0:               # gross outflow only (NaN too): inflow never pays for outflow
            e = e - p_in * f[F_DT]
            s[S_GRACE_EOUT] = e
        if e <= f[F_RE_GRACE_E]:
            grace = True
            if not n[N_GRACE_LEFT]:
                n[N_GRACE_END] = GRACE_TIME
        else:                             # the budget is spent (or NaN): Algorithm 1 from this tick
            n[N_GRACE_LEFT] = 0
            n[N_GRACE_END] = GRACE_ENERGY
    cap = i[I_HOLD_CAP]
    if cap:
        b = s[S_HOLD_BUDGET] + f[F_HOLD_SHARE]
        b = b if b < cap else float(cap)
        s[S_HOLD_BUDGET] = b
        if n[N_HOLD_LEFT]:
            if b >= 1.0:
                n[N_HOLD_LEFT] -= 1
                s[S_HOLD_BUDGET] = b - 1.0
                n[N_HELD_TICKS] += 1
                n[N_HELD] = 1
                v = ev or ((not p_in > p_lim) and p_in != p_lim)
                n[N_VIOLATED] = 1 if v else 0
                if v:
                    n[N_VIOLATIONS] += 1
                    n[N_HELD_VIOLATIONS] += 1
                if not enabled:
                    return f[F_MU_INIT], 0.0
                return s[S_SUP_MU], s[S_SUP_GAMMA]
            n[N_HOLD_LEFT] = 0
            n[N_HOLDS_CUT] += 1
        n[N_HELD] = 0
    if p_in > p_lim and not ev:
        n[N_VIOLATED] = 0
        if not enabled:
            return f[F_MU_INIT], 0.0
        a = s[S_A_GAMMA] - f[F_DA_GAMMA_DOWN]
        s[S_A_GAMMA] = a if a > 0.0 else 0.0
    elif p_in == p_lim and not ev:
        n[N_VIOLATED] = 0
        if not enabled:
            return f[F_MU_INIT], 0.0
    else:  # p_in < p_lim, or NaN, or E_obs < energy_limit_j
        n[N_VIOLATED] = 1
        n[N_VIOLATIONS] += 1
        if not enabled:
            return f[F_MU_INIT], 0.0
        a = s[S_A_GAMMA] + f[F_DA_GAMMA_UP]
        s[S_A_GAMMA] = a if a < 1.0 else 1.0
        if grace:
            n[N_GRACE_VIOL] += 1
        else:
            a = s[S_A_MU] - f[F_DA_MU_DOWN]
            s[S_A_MU] = a if a > 0.0 else 0.0
    s[S_SUP_GAMMA] = f[F_GAMMA_MAX] * s[S_A_GAMMA] ** f[F_B_GAMMA]
    s[S_SUP_MU] = f[F_MU_INIT] * s[S_A_MU] ** f[F_B_MU]
    return s[S_SUP_MU], s[S_SUP_GAMMA]


@njit(inline="always")
def _basis(k: CtrlKernel, t: float) -> None:
    """W(t) of Eq. (7) into k.W (controller.basis.HarmonicBasis.matrix)."""
    ni = k.i[I_NI]
    W = k.W
    path = k.i[I_BASIS]
    for h in range(k.omegas.shape[0]):
        w = k.omegas[h]
        if path == BASIS_VECTOR:
            ph = -w * t
            c = math.cos(ph)
            sn = math.sin(ph)
        else:
            ph = w * t
            c = math.cos(ph)
            sn = -math.sin(ph)
        for r in range(ni):
            W[r, 2 * h * ni + r] = c
            W[r, (2 * h + 1) * ni + r] = sn


@njit(inline="always")
def _lms(k: CtrlKernel, mu: float, gamma: float):
    """Eq. (10)-(11) in place on k.theta (controller.lms.LMSFilter.update); returns (mu_bar, nu)."""
    f, i = k.f, k.i
    den = f[F_LAM_MAX] + gamma
    mb = f[F_DT] * mu / den
    nu = 1.0 - mb * gamma
    th, P, W, g = k.theta, k.P, k.W, k.gap
    n = th.shape[0]
    path = i[I_LMS]
    if path == LMS_TINY:
        mg = mb * g[0]
        w0 = W[0, 0]
        w1 = W[0, 1]
        t0 = th[0]
        t1 = th[1]
        th[0] = nu * t0 - mg * (P[0, 0] * w0 + P[1, 0] * w1)
        th[1] = nu * t1 - mg * (P[0, 1] * w0 + P[1, 1] * w1)
        return mb, nu
    ni = i[I_NI]
    if path == LMS_SMALL and ni == 1:
        mg = mb * g[0]
        for j in range(n):
            z = 0.0
            for q in range(n):
                z += P[q, j] * W[0, q]
            k.wg[j] = z
        for j in range(n):
            th[j] = nu * th[j] - mg * k.wg[j]
        return mb, nu
    wg = k.wg
    for q in range(n):
        wg[q] = 0.0
    for r in range(ni):
        for q in range(n):
            wg[q] += W[r, q] * g[r]
    zb = k.zb
    if path == LMS_SMALL:
        for j in range(n):
            z = 0.0
            for q in range(n):
                z += P[q, j] * wg[q]
            zb[j] = z
        for j in range(n):
            th[j] = nu * th[j] - mb * zb[j]
        return mb, nu
    # large: b2 = (g W) P; th = nu th - mu_bar b2
    b2 = zb
    for j in range(n):
        z = 0.0
        for q in range(n):
            z += wg[q] * P[q, j]
        b2[j] = z * mb
    for j in range(n):
        th[j] = nu * th[j] - b2[j]
    return mb, nu


@njit(inline="always")
def _probe(k: CtrlKernel, kk: int) -> None:
    """The identification probe demand of tick ``kk`` into k.u_ff (HarmonicIdentifier.demand)."""
    f, i = k.f, k.i
    u = k.u_ff
    ni = i[I_NI]
    for r in range(ni):
        u[r] = 0.0
    if kk < 0 or kk >= i[I_ID_NTICKS]:
        return
    t = kk * f[F_DT]
    s = 0.0
    for h in range(k.omegas.shape[0]):
        s += math.cos(k.omegas[h] * t)
    s *= f[F_ID_AMP]
    nseg = i[I_ID_NSEG]
    j = kk // nseg
    m = kk - j * nseg
    nramp = i[I_ID_NRAMP]
    ramp = 1.0 if m >= nramp else 0.5 - 0.5 * math.cos(math.pi * m / nramp)
    if j < ni:
        u[j] = ramp * s
    if m < nramp and j > 0:
        u[j - 1] = (1.0 - ramp) * s


@njit(inline="always")
def _record(k: CtrlKernel, kk: int, y_exp: np.ndarray) -> None:
    """Store the gap and y_exp of tick ``kk`` if it falls in a record window (HarmonicIdentifier.record)."""
    i = k.i
    if kk < 0:
        return
    nseg = i[I_ID_NSEG]
    j = kk // nseg
    m = kk - j * nseg
    if j >= i[I_NI]:
        return
    m -= i[I_ID_NSETTLE]
    if m < 0:
        return
    for r in range(i[I_NI]):
        k.rec[j, m, r] = k.gap[r]
        k.rec_y[j, m, r] = y_exp[r]
    k.seen[j, m] = True


@njit(inline="always")
def _re_ramp(m: int, nramp: int) -> float:
    return 1.0 if m >= nramp else 0.5 - 0.5 * math.cos(math.pi * m / nramp)


@njit(inline="always")
def _reidentify(k: CtrlKernel, kk: int, mu: float) -> None:
    """The re-identification's tick: watch, or record and add the probe to k.u_ff (ReIdentifier.step)."""
    f, i, s, n = k.f, k.i, k.s, k.n
    st = n[N_RE_STATE]
    ni = i[I_NI]
    gap, u = k.gap, k.u_ff
    if st == RE_WATCHING:
        for r in range(ni):
            g = gap[r]
            if g > k.re_pmax[r]:
                k.re_pmax[r] = g
            if g < k.re_pmin[r]:
                k.re_pmin[r] = g
            a = abs(u[r])
            if a > s[S_RE_UMAX]:
                s[S_RE_UMAX] = a
        n[N_RE_INPER] += 1
        period = i[I_RE_PERIOD]
        if n[N_RE_INPER] == period:
            amp = -np.inf
            for r in range(ni):
                amp = max(amp, 0.5 * (k.re_pmax[r] - k.re_pmin[r]))
            s[S_RE_AMP] = amp
            if mu < f[F_RE_MU] and amp > f[F_RE_GAP]:
                n[N_RE_COUNT] += period
            else:
                n[N_RE_COUNT] = 0
            if n[N_RE_COUNT] >= i[I_RE_NTRIG]:
                if s[S_RE_UMAX] + f[F_RE_AMP] * k.omegas.shape[0] > f[F_RE_ULIM]:
                    n[N_RE_STATE] = RE_REFUSED
                else:
                    n[N_RE_STATE] = RE_PROBING
                    n[N_RE_K0] = kk + 1
                    k.re_rec[:] = np.nan
                n[N_RE_NOTIFY] = 1
            n[N_RE_INPER] = 0
            s[S_RE_UMAX] = 0.0
            for r in range(ni):
                k.re_pmax[r] = -np.inf
                k.re_pmin[r] = np.inf
        return
    if st != RE_PROBING:
        return
    m = kk - n[N_RE_K0]
    if m < 0:
        return
    nseg = i[I_RE_NSEG]
    sg = m // nseg
    mm = m - sg * nseg
    nsettle = i[I_RE_NSETTLE]
    if sg < i[I_RE_NSEGS] and mm >= nsettle:
        for r in range(ni):
            k.re_rec[sg, mm - nsettle, r] = gap[r]
    t = kk * f[F_DT]
    c = 0.0
    for h in range(k.omegas.shape[0]):
        c += math.cos(k.omegas[h] * t)
    c *= f[F_RE_AMP]
    nramp = i[I_RE_NRAMP]
    if sg >= 1 and sg <= ni:
        u[sg - 1] += _re_ramp(mm, nramp) * c
    if mm < nramp and sg >= 2:
        u[sg - 2] += (1.0 - _re_ramp(mm, nramp)) * c
    if m == i[I_RE_NTICKS] - 1:
        n[N_RE_STATE] = RE_FIT_DUE
        n[N_RE_NOTIFY] = 1


@njit(inline="always")
def _peak(k: CtrlKernel, x: np.ndarray, out: np.ndarray) -> None:
    """The peak filter at the actuator input (controller.filters.PeakFilter.step), channel by channel."""
    kind = k.i[I_PEAK]
    ni = k.i[I_NI]
    if kind == PEAK_NONE:
        for r in range(ni):
            out[r] = x[r]
        return
    sec = k.sections
    for r in range(ni):
        v = x[r]
        for q in range(sec.shape[0]):
            b0, b1, b2, a1, a2 = sec[q, 0], sec[q, 1], sec[q, 2], sec[q, 3], sec[q, 4]
            y = b0 * v + k.s1[q, r]
            k.s1[q, r] = b1 * v - a1 * y + k.s2[q, r]
            k.s2[q, r] = b2 * v - a2 * y
            v = y
        out[r] = v if kind == PEAK_SINGLE else x[r] - v


@njit(inline="always")
def _virtual(k: CtrlKernel, force: np.ndarray, pc: bool) -> None:
    """Advance the virtual substructure by dt with f_b = -force and f_ext held (VirtualSubstructure.step).

    ``pc``: the passivity controller's damper is on, f_b = -force - alpha y_vir'.
    """
    nd = k.i[I_ND]
    ni = k.i[I_NI]
    x, phi = k.x, k.phi
    if nd == 1 and ni == 1:
        q = x[0]
        v = x[1]
        fb = -force[0]
        if pc:
            fb = fb - k.s[S_PC_ALPHA] * k.ydot[0]
        fe = k.f_ext[0]
        x[0] = phi[0, 0] * q + phi[0, 1] * v + phi[0, 2] * fb + phi[0, 3] * fe
        x[1] = phi[1, 0] * q + phi[1, 1] * v + phi[1, 2] * fb + phi[1, 3] * fe
        return
    z = k.z                 # [x; f_b; f_ext]: x is read from z, so it can be overwritten row by row
    m2 = 2 * nd
    for c in range(m2):
        z[c] = x[c]
    for r in range(ni):
        z[m2 + r] = -force[r]
        if pc:
            z[m2 + r] = z[m2 + r] - k.s[S_PC_ALPHA] * k.ydot[r]
    for c in range(nd):
        z[m2 + ni + c] = k.f_ext[c]
    for r in range(m2):
        acc = 0.0
        for c in range(z.shape[0]):
            acc += phi[r, c] * z[c]
        x[r] = acc


@njit(inline="always")
def _power_in(k: CtrlKernel, force: np.ndarray) -> float:
    """One tick's P_in = lambda . g' (Eq. 12) with ``force`` and k.gap_rate: into S_P_IN, added to E_in
    (rectangle rule); returns it (PowerMonitor.step)."""
    gr, s = k.gap_rate, k.s
    ni = k.i[I_NI]
    if ni == 1:
        p = force[0] * gr[0]
    else:
        p = 0.0
        for r in range(ni):
            p += force[r] * gr[r]
    s[S_P_IN] = p
    s[S_E_IN] += p * k.f[F_DT]
    return p


@njit(inline="always")
def _force_between(k: CtrlKernel, force: np.ndarray, w: float) -> None:
    """The force of a missed tick into k.f_skip: ``w`` of the way from the last measured (k.force) to ``force``.

    (HybridController._force_between)
    """
    for r in range(k.i[I_NI]):
        k.f_skip[r] = k.force[r] + (force[r] - k.force[r]) * w


@njit(inline="always")
def _excite(k: CtrlKernel, kk: int, t: float) -> None:
    """The external force of tick ``kk`` into k.f_ext: Eq. (6), or the sequence (HybridController._excite)."""
    f = k.f
    nd = k.i[I_ND]
    ramp = 1.0 if t >= f[F_RAMP_S] else t / f[F_RAMP_S]
    if k.i[I_EXC] == EXC_RANDOM:
        j = kk % k.fseq.shape[0]
        for q in range(nd):
            k.f_ext[q] = k.fseq[j, q] * ramp
        return
    c = math.cos(f[F_OMEGA0] * t)
    for q in range(nd):
        k.f_ext[q] = (k.f_ext_amp[q] * ramp) * c


@njit(inline="always")
def _yvir(k: CtrlKernel, out: np.ndarray) -> None:
    """y_vir = G q of the present state into ``out`` (VirtualSubstructure.y)."""
    nd = k.i[I_ND]
    for r in range(k.i[I_NI]):
        if nd == 1 and k.i[I_NI] == 1:
            out[0] = k.G[0, 0] * k.x[0]
        else:
            acc = 0.0
            for c in range(nd):
                acc += k.G[r, c] * k.x[c]
            out[r] = acc


@njit(inline="always")
def _ydot(k: CtrlKernel) -> None:
    """y_vir' = G q' of the present state into k.ydot (VirtualSubstructure.ydot)."""
    nd = k.i[I_ND]
    for r in range(k.i[I_NI]):
        if nd == 1 and k.i[I_NI] == 1:
            k.ydot[0] = k.G[0, 0] * k.x[1]
        else:
            acc = 0.0
            for c in range(nd):
                acc += k.G[r, c] * k.x[nd + c]
            k.ydot[r] = acc


# --------------------------------------------------------------------------- the compensator kinds
@njit(inline="always")
def _polynomial(k: CtrlKernel) -> None:
    """Horiuchi's forward prediction into k.u_ff (controller.compensators.PolynomialPredictor.step)."""
    cf, ci, cb = k.cf, k.ci, k.cb
    p, m, L = ci[0], ci[1], ci[2]
    pos = (ci[3] + 1) % L
    ci[3] = pos
    ni = k.i[I_NI]
    for r in range(ni):
        cb[pos, r] = k.y_vir[r]
    for r in range(ni):
        acc = 0.0
        for j in range(p + 1):
            acc += cf[r * (p + 1) + j] * cb[(pos - j * m + L) % L, r]
        k.u_ff[r] = acc


@njit(inline="always")
def _biquad(x: float, c: np.ndarray, cs: np.ndarray, o1: int, o2: int) -> float:
    """One sample of the low pass ``c = [.., .., .., .., b0, b1, b2, a1, a2]`` (from index 4), state cs[o1], cs[o2]."""
    y = c[4] * x + cs[o1]
    cs[o1] = c[5] * x - c[7] * y + cs[o2]
    cs[o2] = c[6] * x - c[8] * y
    return y


@njit
def _ats_fit(k: CtrlKernel, r: int) -> None:
    """The least-squares update of DOF ``r``'s coefficients (AdaptiveTimeSeries._fit)."""
    cf, ci, cs, cb = k.cf, k.ci, k.cs, k.cb
    L, nw = ci[1], ci[2]
    base = 2 * L
    n00 = n01 = n02 = n11 = n12 = n22 = b0 = b1 = b2 = 0.0
    for j in range(nw):
        x = cb[base + j, 4 * r]
        xd = cb[base + j, 4 * r + 1]
        xdd = cb[base + j, 4 * r + 2]
        u = cb[base + j, 4 * r + 3]
        n00 += x * x
        n01 += x * xd
        n02 += x * xdd
        n11 += xd * xd
        n12 += xd * xdd
        n22 += xdd * xdd
        b0 += x * u
        b1 += xd * u
        b2 += xdd * u
    if not math.sqrt(n00 / nw) > cf[3]:
        return
    c11 = n11 * n22 - n12 * n12
    c12 = n01 * n22 - n12 * n02
    c13 = n01 * n12 - n11 * n02
    det = n00 * c11 - n01 * c12 + n02 * c13
    if not abs(det) > 1e-12 * (n00 * n11 * n22):
        return
    for q in range(3):
        if q == 0:
            a = (b0 * c11 - n01 * (b1 * n22 - n12 * b2) + n02 * (b1 * n12 - n11 * b2)) / det
        elif q == 1:
            a = (n00 * (b1 * n22 - n12 * b2) - b0 * c12 + n02 * (n01 * b2 - b1 * n02)) / det
        else:
            a = (n00 * (n11 * b2 - b1 * n12) - n01 * (n01 * b2 - b1 * n02) + b0 * c13) / det
        lo = cf[9 + q]
        hi = cf[12 + q]
        smax = cf[15 + q]
        a = lo if a < lo else (hi if a > hi else a)
        old = cs[8 * r + q]
        d = a - old
        if d > smax:
            a = old + smax
        elif d < -smax:
            a = old - smax
        cs[8 * r + q] = a
        k.coef[3 * r + q] = a


@njit(inline="always")
def _ats(k: CtrlKernel, y_exp: np.ndarray) -> None:
    """Chae et al.'s adaptive time series into k.u_ff (controller.compensators.AdaptiveTimeSeries.step)."""
    cf, ci, cs, cb = k.cf, k.ci, k.cs, k.cb
    S, L, nw, filt, n = ci[0], ci[1], ci[2], ci[3] != 0, ci[4]
    row = n % L
    for r in range(k.i[I_NI]):
        c = 8 * r
        x = y_exp[r]
        if filt:
            x = _biquad(x, cf, cs, c + 4, c + 5)
        cb[row, r] = x
        if n >= 2 * S and n % S == 0:
            x0 = cb[(n - 2 * S) % L, r]
            x1 = cb[(n - S) % L, r]
            x2 = cb[row, r]
            wr = 2 * L + ci[6 + 2 * r]
            cb[wr, 4 * r] = x1
            cb[wr, 4 * r + 1] = (x2 - x0) * cf[1]
            cb[wr, 4 * r + 2] = (x2 - 2.0 * x1 + x0) * cf[2]
            cb[wr, 4 * r + 3] = cb[L + (n - S) % L, r]
            ci[6 + 2 * r] = (ci[6 + 2 * r] + 1) % nw
            if ci[5 + 2 * r] < nw:
                ci[5 + 2 * r] += 1
            if ci[5 + 2 * r] == nw:
                _ats_fit(k, r)
        y = k.y_vir[r]
        v = k.ydot[r]
        acc = (v - cs[c + 3]) * cf[0]
        cs[c + 3] = v
        u = cs[c] * y + cs[c + 1] * v + cs[c + 2] * acc
        k.u_ff[r] = u
        if filt:
            u = _biquad(u, cf, cs, c + 6, c + 7)
        cb[L + row, r] = u
    ci[4] = n + 1


@njit(inline="always")
def _compensate(k: CtrlKernel, y_exp: np.ndarray) -> None:
    """The demand of a compensator kind other than the harmonic filter into k.u_ff (one line per kind)."""
    kind = k.i[I_KIND]
    if kind == KIND_NONE:
        for r in range(k.i[I_NI]):
            k.u_ff[r] = k.y_vir[r]
    elif kind == KIND_GAIN:
        g = k.cf[0]
        for r in range(k.i[I_NI]):
            k.u_ff[r] = g * k.y_vir[r]
    elif kind == KIND_POLYNOMIAL:
        _polynomial(k)
    elif kind == KIND_ATS:
        _ats(k, y_exp)


@njit(inline="always")
def _compensator_skip(k: CtrlKernel) -> None:
    """A tick without a measurement for a compensator kind (the reference's ``skip``)."""
    kind = k.i[I_KIND]
    if kind == KIND_POLYNOMIAL:
        ci, cb = k.ci, k.cb
        pos = (ci[3] + 1) % ci[2]
        ci[3] = pos
        _yvir(k, k.tmp_in)
        for r in range(k.i[I_NI]):
            cb[pos, r] = k.tmp_in[r]
    elif kind == KIND_ATS:
        for r in range(k.i[I_NI]):
            for o in range(4, 8):
                k.cs[8 * r + o] = 0.0
            k.ci[5 + 2 * r] = 0
            k.ci[6 + 2 * r] = 0
        k.ci[4] = 0


@njit(inline="always")
def _passivity(k: CtrlKernel, p_in: float) -> None:
    """The passivity observer and controller: alpha into k.s (controller.compensators.PassivityController.step)."""
    f, s = k.f, k.s
    dt = f[F_DT]
    e = s[S_PC_E] + p_in * dt
    v2 = 0.0
    for r in range(k.i[I_NI]):
        v = k.ydot[r]
        v2 += v * v
    a = 0.0
    if e < 0.0 and v2 > 0.0:
        a = -e / (dt * v2)
        if a >= f[F_PC_AMAX]:
            a = f[F_PC_AMAX]
            e = e + a * v2 * dt
        else:
            e = 0.0
    s[S_PC_ALPHA] = a
    s[S_PC_E] = e


@njit(inline="always")
def tick(k: CtrlKernel, y_exp: np.ndarray, force: np.ndarray, row: np.ndarray) -> None:
    """One control tick (HybridController.step): the demand goes to ``k.u``, the signals into ``row``.

    Inlined into the runner's compiled loop (runner.kernel.run_block): a call passes the kernel's
    named tuple of arrays by value, which cost more than the tick's own branches.
    """
    f, i, s, n = k.f, k.i, k.s, k.n
    kk = n[N_K]
    dt = f[F_DT]
    t = kk * dt
    ni = i[I_NI]
    nd = i[I_ND]
    x = k.x
    gap, gr = k.gap, k.gap_rate
    # 1. y_vir = G q, gap = y_vir - y_exp (Eq. 4)
    for r in range(ni):
        if nd == 1 and ni == 1:
            yv = k.G[0, 0] * x[0]
        else:
            yv = 0.0
            for c in range(nd):
                yv += k.G[r, c] * x[c]
        k.y_vir[r] = yv
        gap[r] = yv - y_exp[r]
    # 2. gap rate: backward difference, optional first-order low pass
    span = n[N_PRIMED]                     # ticks since the last gap (1; more after a skip; 0: none yet)
    for r in range(ni):
        if span:
            v = (gap[r] - k.prev[r]) * f[F_INV_DT] / span
        else:
            v = 0.0
        k.prev[r] = gap[r]
        if i[I_HAS_LP]:
            v = f[F_LP_ALPHA] * k.lp[r] + f[F_LP_BETA] * v
            k.lp[r] = v
        gr[r] = v
    n[N_PRIMED] = 1
    # 2b. after a skip, the ticks the rig ran without a measurement: their power (the interpolated force
    # of skip() times the rate over the span) into E_in and, adapting, Algorithm 1, tick by tick
    if span > 1:
        for j in range(1, span):
            _force_between(k, force, j / span)
            p = _power_in(k, k.f_skip)
            if i[I_PHASE] == ADAPTATION:
                _supervisor(k, p)
    # 3. P_in = lambda . g' (Eq. 12) and its integral
    p_in = _power_in(k, force)
    adapting = i[I_PHASE] == ADAPTATION
    harmonic = i[I_KIND] == KIND_HARMONIC
    if adapting and not harmonic:
        # another compensator kind: u_ff from y_vir; Algorithm 1 (disabled) counts the violations only
        _supervisor(k, p_in)
        _ydot(k)
        _compensate(k, y_exp)
        _excite(k, kk, t)
    elif adapting:
        # 4. Algorithm 1; 5. LMS (Eqs. 10-11); 6. u_ff = W theta
        mu, gamma = _supervisor(k, p_in)
        _basis(k, t)
        re_on = i[I_RE] != 0
        if re_on and n[N_GRACE_END]:
            n[N_RE_NOTIFY] = 1            # the grace ended: the runner logs it (HybridController.service)
        frozen = n[N_HELD] != 0 or (re_on and (n[N_RE_STATE] == RE_PROBING or n[N_RE_STATE] == RE_FIT_DUE))
        mb, nu = _lms(k, 0.0 if frozen else mu, gamma)
        s[S_MU_BAR] = mb
        s[S_NU] = nu
        s[S_MU] = mu
        s[S_GAMMA] = gamma
        W, th = k.W, k.theta
        if i[I_BASIS] == BASIS_SINGLE:
            k.u_ff[0] = W[0, 0] * th[0] + W[0, 1] * th[1]
        else:
            for r in range(ni):
                acc = 0.0
                for q in range(th.shape[0]):
                    acc += W[r, q] * th[q]
                k.u_ff[r] = acc
        if re_on:
            _reidentify(k, kk, mu)
        _excite(k, kk, t)
    else:  # identification: probe the plant, excitation off
        _record(k, kk, y_exp)
        _probe(k, kk)
        for q in range(nd):
            k.f_ext[q] = 0.0
    # 7. the peak filter at the actuator input (the harmonic filter's and the probe's)
    if harmonic or not adapting:
        _peak(k, k.u_ff, k.u)
    else:
        for r in range(ni):
            k.u[r] = k.u_ff[r]
    # 8. the virtual substructure with f_b = -lambda (ZOH), and the passivity controller's damper
    pc = adapting and i[I_PC] != 0
    if pc:
        if harmonic:
            _ydot(k)
        _passivity(k, p_in)
    _virtual(k, force, pc)
    for r in range(ni):
        k.force[r] = force[r]
    n[N_K] = kk + 1
    _fill(k, y_exp, force, row)


@njit(inline="always")
def _fill(k: CtrlKernel, y_exp: np.ndarray, force: np.ndarray, row: np.ndarray) -> None:
    """The controller's fields of the tick row (controller.record), at the offsets in k.i."""
    i, s, n = k.i, k.s, k.n
    ni = i[I_NI]
    for q in range(i[I_ND]):
        row[i[I_O_FEXT] + q] = k.f_ext[q]
    for r in range(ni):
        row[i[I_O_YVIR] + r] = k.y_vir[r]
        row[i[I_O_YEXP] + r] = y_exp[r]
        row[i[I_O_GAP] + r] = k.gap[r]
        row[i[I_O_GR] + r] = k.gap_rate[r]
        row[i[I_O_FORCE] + r] = force[r]
        row[i[I_O_U] + r] = k.u[r]
        row[i[I_O_UFF] + r] = k.u_ff[r]
    row[i[I_O_PIN]] = s[S_P_IN]
    row[i[I_O_EIN]] = s[S_E_IN]
    row[i[I_O_MU]] = s[S_MU]
    row[i[I_O_MUBAR]] = s[S_MU_BAR]
    row[i[I_O_GAMMA]] = s[S_GAMMA]
    row[i[I_O_NU]] = s[S_NU]
    row[i[I_O_AMU]] = s[S_A_MU]
    row[i[I_O_AGAM]] = s[S_A_GAMMA]
    row[i[I_O_VIOL]] = 1.0 if n[N_VIOLATED] else 0.0
    row[i[I_O_EOBS]] = s[S_E_OBS]
    row[i[I_O_REID]] = float(n[N_RE_STATE])
    for q in range(k.theta.shape[0]):
        row[i[I_O_THETA] + q] = k.theta[q]
    if i[I_O_COMP] >= 0:                      # only in the record of a run that has them
        for q in range(3 * ni):
            row[i[I_O_COMP] + q] = k.coef[q]
    if i[I_O_PCA] >= 0:
        row[i[I_O_PCA]] = s[S_PC_ALPHA]
        row[i[I_O_PCE]] = s[S_PC_E]


@njit
def hold(k: CtrlKernel, n_ticks: int) -> None:
    """Hold theta and Algorithm 1 for ``n_ticks`` from the next tick (PowerFlowSupervisor.hold)."""
    if k.i[I_PHASE] == ADAPTATION and n_ticks > k.n[N_HOLD_LEFT]:
        k.n[N_HOLD_LEFT] = n_ticks


@njit
def restart(k: CtrlKernel) -> None:
    """Algorithm 1 afresh after a re-identification, at ``mu = mu_restart_rel mu_init`` (PowerFlowSupervisor.restart).

    ``a_mu = r^(1 / b_mu)`` with ``r = F_RE_RESTART`` in (0, 1], so that Eq. (14) gives ``r mu_init``;
    ``a_gamma = 0``, ``gamma = 0``, ``E_obs = 0``; the counters and the hold budget are kept.
    A grace of ``I_RE_GRACE`` ticks starts with the gross outflow ``E_out = 0`` (none when 0).
    """
    f, s, n = k.f, k.s, k.n
    a = f[F_RE_RESTART] ** (1.0 / f[F_B_MU])
    s[S_A_MU] = a
    s[S_A_GAMMA] = 0.0
    s[S_SUP_MU] = f[F_MU_INIT] * a ** f[F_B_MU]
    s[S_SUP_GAMMA] = 0.0
    s[S_E_OBS] = 0.0
    n[N_GRACE_LEFT] = k.i[I_RE_GRACE]
    s[S_GRACE_EOUT] = 0.0


@njit
def skip(k: CtrlKernel, count: int, force: np.ndarray, hold_ticks: int) -> None:
    """Advance ``count`` ticks without a measurement up to the one of ``force`` (HybridController.skip)."""
    f, i, n = k.f, k.i, k.n
    nd = i[I_ND]
    for j in range(count):
        kk = n[N_K]
        t = kk * f[F_DT]
        if i[I_PHASE] == ADAPTATION:
            _excite(k, kk, t)
            if i[I_KIND] != KIND_HARMONIC:
                _compensator_skip(k)
            elif i[I_PEAK] != PEAK_NONE:    # the feedforward of the missed tick, theta held
                _basis(k, t)
                th = k.theta
                for r in range(i[I_NI]):
                    if i[I_BASIS] == BASIS_SINGLE:
                        k.tmp_in[0] = k.W[0, 0] * th[0] + k.W[0, 1] * th[1]
                    else:
                        acc = 0.0
                        for q in range(th.shape[0]):
                            acc += k.W[r, q] * th[q]
                        k.tmp_in[r] = acc
                _peak(k, k.tmp_in, k.tmp_out)
        else:
            for q in range(nd):
                k.f_ext[q] = 0.0
            if i[I_PEAK] != PEAK_NONE:
                for r in range(i[I_NI]):
                    k.tmp_in[r] = k.u_ff[r]
                _probe(k, kk)
                _peak(k, k.u_ff, k.tmp_out)
                for r in range(i[I_NI]):
                    k.u_ff[r] = k.tmp_in[r]
        _force_between(k, force, (j + 1) / (count + 1))
        _virtual(k, k.f_skip, False)
        n[N_K] = kk + 1
    if n[N_PRIMED] and count > 0:          # the next difference spans the missed ticks (its mean rate);
        n[N_PRIMED] += count               # the low pass holds its state over them
    if count > 0 and hold_ticks:           # held over the missed ticks (their Algorithm 1 comes with the
        hold(k, hold_ticks + count)        # next measurement), then for hold_ticks


#: ``ctrl_of(table) -> CtrlKernel``: the kernel of :func:`tickjit.views.table_of`'s table (compiled code only)
ctrl_of = unpacker(CtrlKernel)


@njit
def tick_table(table: np.ndarray, y_exp: np.ndarray, force: np.ndarray, row: np.ndarray) -> None:
    """:func:`tick` on the kernel ``table`` describes: the call Python makes every tick.

    One array to unbox instead of the kernel's forty-one (tickjit.views): 0.3 us a call instead of 4.5-6.
    """
    tick(ctrl_of(table), y_exp, force, row)


# numba keys a cache on this file only: the table's unpacking lives in tickjit/views.py
key_cache_on((tick_table,), ["tickjit/views.py"])
