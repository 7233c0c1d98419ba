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
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from tickjit import njit

__all__ = ["CtrlKernel", "tick", "skip", "hold"]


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
F_SIZE = 24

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
I_SIZE = 46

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
S_SIZE = 14

# Indices of the int state ``k.n`` (numba reads module-level ints as constants)
N_K = 0
N_PRIMED = 1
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
N_SIZE = 15

#: values of I_PEAK / I_LMS / I_BASIS: the paths of the reference components
PEAK_NONE, PEAK_SINGLE, PEAK_MULTI = 0, 1, 2
LMS_TINY, LMS_SMALL, LMS_LARGE = 0, 1, 2
BASIS_SINGLE, BASIS_SCALAR, BASIS_VECTOR = 0, 1, 2
IDENTIFICATION, ADAPTATION = 0, 1
#: states of the re-identification (controller.reidentify)
RE_WATCHING, RE_PROBING, RE_FIT_DUE, RE_DONE, RE_REFUSED = 0, 1, 2, 3, 4


class CtrlKernel(NamedTuple):
    """One controller's constants and state as arrays (built by :func:`controller.compiled.kernel_of`)."""

    f: np.ndarray          # float constants, F.*
    i: np.ndarray          # int constants, I.*
    omegas: np.ndarray     # (n_omega,) basis frequencies [rad/s]
    f_ext_amp: np.ndarray  # (n_dof,) [N]
    G: np.ndarray          # (n_iface, n_dof)
    phi: np.ndarray        # (2 n_dof, 2 n_dof + n_iface + n_dof): x[k+1] = phi [x; f_b; f_ext]
    P: np.ndarray          # (n_theta, n_theta) P_gu
    sections: np.ndarray   # (n_sections, 5) b0 b1 b2 a1 a2 of the peak filter
    s: np.ndarray          # float state, S.*
    n: np.ndarray          # int state, N.*
    x: np.ndarray          # (2 n_dof,) virtual state [q; q']
    theta: np.ndarray      # (n_theta,)
    prev: np.ndarray       # (n_iface,) last gap (differentiator)
    lp: np.ndarray         # (n_iface,) low pass on the rate
    s1: np.ndarray         # (n_sections, n_iface) biquad states
    s2: np.ndarray
    gap: np.ndarray        # (n_iface,) signals of the last tick
    gap_rate: np.ndarray
    u_ff: np.ndarray
    u: np.ndarray
    f_ext: np.ndarray      # (n_dof,)
    y_vir: np.ndarray      # (n_iface,)
    W: np.ndarray          # (n_iface, n_theta) basis matrix
    wg: np.ndarray         # (n_theta,) scratch
    zb: np.ndarray         # (n_theta,) scratch
    tmp_in: np.ndarray     # (n_iface,) scratch of skip()
    tmp_out: np.ndarray
    z: np.ndarray          # (2 n_dof + n_iface + n_dof,) scratch
    rec: np.ndarray        # (n_iface, n_record, n_iface) identification record
    seen: np.ndarray       # (n_iface, n_record) bool
    re_rec: np.ndarray     # (1 + n_iface, n_record, n_iface) re-identification record (NaN: not delivered)
    re_pmax: np.ndarray    # (n_iface,) the watcher's running max / min of the gap over the period
    re_pmin: np.ndarray


@njit(inline="always")
def _supervisor(k: CtrlKernel, p_in: float):
    """Algorithm 1 with the hold budget (controller.supervisor.PowerFlowSupervisor.step)."""
    f, i, s, n = k.f, k.i, k.s, k.n
    p_lim = f[F_P_LIM]
    enabled = i[I_ENABLED] != 0
    ev = False
    if i[I_ENERGY]:                       # the energy-aware test (beyond the paper)
        e = f[F_E_RHO] * s[S_E_OBS] + p_in * f[F_DT]
        s[S_E_OBS] = e
        ev = not e >= f[F_E_LIM]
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
def _record(k: CtrlKernel, kk: int) -> None:
    """Store the gap of tick ``kk`` if it falls in a record window (HarmonicIdentifier.record)."""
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
def _virtual(k: CtrlKernel, force: np.ndarray) -> None:
    """Advance the virtual substructure by dt with f_b = -force and f_ext held (VirtualSubstructure.step)."""
    nd = k.i[I_ND]
    ni = k.i[I_NI]
    x, phi = k.x, k.phi
    if nd == 1 and ni == 1:
        q = x[0]
        v = x[1]
        fb = -force[0]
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
    for c in range(nd):
        z[m2 + ni + c] = k.f_ext[c]
    for r in range(m2):
        acc = 0.0
        for c in range(z.shape[0]):
            acc += phi[r, c] * z[c]
        x[r] = acc


@njit
def tick(k: CtrlKernel, y_exp: np.ndarray, force: np.ndarray, row: np.ndarray) -> None:
    """One control tick (HybridController.step): the demand goes to ``k.u``, the signals into ``row``."""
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
    primed = n[N_PRIMED] != 0
    for r in range(ni):
        if primed:
            v = (gap[r] - k.prev[r]) * f[F_INV_DT]
        else:
            v = 0.0
        k.prev[r] = gap[r]
        if i[I_HAS_LP]:
            v = f[F_LP_ALPHA] * k.lp[r] + f[F_LP_BETA] * v
            k.lp[r] = v
        gr[r] = v
    n[N_PRIMED] = 1
    # 3. P_in = lambda . g' (Eq. 12) and its integral
    if ni == 1:
        p_in = force[0] * gr[0]
    else:
        p_in = 0.0
        for r in range(ni):
            p_in += force[r] * gr[r]
    s[S_P_IN] = p_in
    s[S_E_IN] += p_in * dt
    if i[I_PHASE] == ADAPTATION:
        # 4. Algorithm 1; 5. LMS (Eqs. 10-11); 6. u_ff = W theta
        mu, gamma = _supervisor(k, p_in)
        _basis(k, t)
        re_on = i[I_RE] != 0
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
        ramp = 1.0 if t >= f[F_RAMP_S] else t / f[F_RAMP_S]
        c = math.cos(f[F_OMEGA0] * t)
        for q in range(nd):
            k.f_ext[q] = (k.f_ext_amp[q] * ramp) * c
    else:  # identification: probe the plant, excitation off
        _record(k, kk)
        _probe(k, kk)
        for q in range(nd):
            k.f_ext[q] = 0.0
    # 7. the peak filter at the actuator input; 8. the virtual substructure with f_b = -lambda (ZOH)
    _peak(k, k.u_ff, k.u)
    _virtual(k, force)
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


@njit
def hold(k: CtrlKernel, n_ticks: int) -> None:
    """Hold theta and Algorithm 1 for ``n_ticks`` from the next tick (PowerFlowSupervisor.hold)."""
    if k.i[I_PHASE] == ADAPTATION and n_ticks > k.n[N_HOLD_LEFT]:
        k.n[N_HOLD_LEFT] = n_ticks


@njit
def skip(k: CtrlKernel, count: int, force: np.ndarray, hold_ticks: int) -> None:
    """Advance ``count`` ticks without a measurement (HybridController.skip)."""
    f, i, n = k.f, k.i, k.n
    nd = i[I_ND]
    for _ in range(count):
        kk = n[N_K]
        t = kk * f[F_DT]
        if i[I_PHASE] == ADAPTATION:
            ramp = 1.0 if t >= f[F_RAMP_S] else t / f[F_RAMP_S]
            c = math.cos(f[F_OMEGA0] * t)
            for q in range(nd):
                k.f_ext[q] = (k.f_ext_amp[q] * ramp) * c
            if i[I_PEAK] != PEAK_NONE:      # the feedforward of the missed tick, theta held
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
        _virtual(k, force)
        n[N_K] = kk + 1
    n[N_PRIMED] = 0
    if i[I_HAS_LP]:
        for r in range(i[I_NI]):
            k.lp[r] = 0.0
    if count > 0 and hold_ticks:
        hold(k, hold_ticks)
