"""The compiled controller: :class:`HybridController`'s interface, its tick run by :mod:`controller.kernel`.

:class:`CompiledController` is what the runner drives. It builds the
reference :class:`~controller.hybrid.HybridController` (so construction,
validation and the coefficients are the reference's own: the exact ZOH
matrices, the peak filter's sections, P_gu's eigenvalue), and at the start of
each phase packs that controller's state into a :class:`~controller.kernel.CtrlKernel`
(:func:`kernel_of`). From then on the kernel is the implementation: every
tick, skip and hold runs compiled, and the signals the runner reads come
from the kernel's arrays. The reference's arrays that hold state (theta, the
virtual state, the identification record) are shared with the kernel, so the
identification fit and ``theta`` read the same memory.
"""
from __future__ import annotations

import numpy as np

from controller import kernel as K
from controller.hybrid import HybridController
from tickjit import compiled
from tickjit.views import KernelOwner, table_of
from controller.record import ADAPTATION, IDENTIFICATION

__all__ = ["CompiledController", "kernel_of"]

_LMS_SMALL_LIMIT = 16


def kernel_of(c: HybridController) -> K.CtrlKernel:
    """The kernel arrays of controller ``c`` in its present state (see :mod:`controller.kernel`)."""
    ni, nd = c.n_iface, c.virtual.n_dof
    nth = c.basis.n_theta
    sup, rate, lms, ident, peak = c.supervisor, c.rate, c.lms, c.identifier, c.peak
    p = c.params
    lp = rate._lp
    f = np.zeros(K.F_SIZE)
    f[K.F_DT], f[K.F_INV_DT], f[K.F_OMEGA0], f[K.F_RAMP_S] = c.dt, rate._inv_dt, c.omega0, c.ramp_s
    if lp is not None:
        f[K.F_LP_ALPHA], f[K.F_LP_BETA] = lp.alpha, lp._beta
    f[K.F_MU_INIT], f[K.F_B_MU], f[K.F_DA_MU_DOWN] = p.mu_init, p.b_mu, p.da_mu_down
    f[K.F_DA_GAMMA_UP], f[K.F_DA_GAMMA_DOWN], f[K.F_GAMMA_MAX] = p.da_gamma_up, p.da_gamma_down, p.gamma_max
    f[K.F_B_GAMMA], f[K.F_P_LIM] = p.b_gamma, p.p_lim
    f[K.F_HOLD_SHARE], f[K.F_HOLD_CAP] = sup.hold_share_max, float(sup.hold_capacity_ticks)
    f[K.F_LAM_MAX] = lms.lambda_max if lms is not None else 1.0
    f[K.F_ID_AMP] = ident.amplitude if ident is not None else 0.0
    if sup.energy_aware:
        f[K.F_E_LIM], f[K.F_E_RHO] = sup._e_lim, sup._rho
    reid = c.reid
    if reid is not None:
        rp = reid.params
        f[K.F_RE_MU], f[K.F_RE_GAP], f[K.F_RE_AMP], f[K.F_RE_ULIM] = (rp.mu_thresh, rp.gap_thresh_m, rp.amplitude_m,
                                                                     rp.u_limit_m)
        f[K.F_RE_RESTART] = rp.mu_restart_rel
        f[K.F_RE_GRACE_E] = rp.grace_energy_j
    comp, pc = c.comp, c.pc
    if pc is not None:
        f[K.F_PC_AMAX] = pc.alpha_max
    i = np.zeros(K.I_SIZE, dtype=np.int64)
    i[K.I_NI], i[K.I_ND], i[K.I_NTH], i[K.I_NOM] = ni, nd, nth, len(c.omegas)
    i[K.I_HAS_LP], i[K.I_ENABLED], i[K.I_HOLD_CAP] = lp is not None, sup.enabled, sup.hold_capacity_ticks
    i[K.I_PEAK] = K.PEAK_NONE if peak is None else (K.PEAK_SINGLE if peak._single else K.PEAK_MULTI)
    i[K.I_NS] = 0 if peak is None else len(peak.sections)
    i[K.I_PHASE] = K.ADAPTATION if c.phase == ADAPTATION else K.IDENTIFICATION
    i[K.I_ENERGY] = sup.energy_aware
    if reid is not None:
        i[K.I_RE], i[K.I_RE_PERIOD], i[K.I_RE_NTRIG] = 1, reid.period, reid.n_trigger
        i[K.I_RE_NSEG], i[K.I_RE_NSETTLE], i[K.I_RE_NRAMP] = reid.n_segment, reid.n_settle, reid.n_ramp
        i[K.I_RE_NTICKS], i[K.I_RE_NSEGS] = reid.n_ticks, reid.n_segments
        i[K.I_RE_GRACE] = reid.n_grace
    if ident is not None:
        i[K.I_ID_NTICKS], i[K.I_ID_NSEG], i[K.I_ID_NSETTLE] = ident.n_ticks, ident.n_segment, ident.n_settle
        i[K.I_ID_NRECORD], i[K.I_ID_NRAMP] = ident.n_record, ident.n_ramp
    i[K.I_LMS] = K.LMS_TINY if nth == 2 else (K.LMS_SMALL if nth <= _LMS_SMALL_LIMIT else K.LMS_LARGE)
    b = c.basis
    i[K.I_BASIS] = K.BASIS_SINGLE if b._single else (K.BASIS_SCALAR if b._scalar else K.BASIS_VECTOR)
    i[K.I_KIND] = K.KIND_CODES[comp.kind] if comp is not None else K.KIND_HARMONIC
    i[K.I_PC] = pc is not None
    i[K.I_EXC] = K.EXC_RANDOM if c.f_ext_seq is not None else K.EXC_HARMONIC
    o = c.layout.offset
    for name, key in (("O_FEXT", "f_ext"), ("O_YVIR", "y_vir"), ("O_YEXP", "y_exp"), ("O_GAP", "gap"),
                      ("O_GR", "gap_rate"), ("O_FORCE", "force"), ("O_U", "u"), ("O_UFF", "u_ff"),
                      ("O_PIN", "power_in"), ("O_EIN", "energy_in"), ("O_MU", "mu"), ("O_MUBAR", "mu_bar"),
                      ("O_GAMMA", "gamma"), ("O_NU", "nu"), ("O_AMU", "a_mu"), ("O_AGAM", "a_gamma"),
                      ("O_VIOL", "violation"), ("O_THETA", "theta"), ("O_EOBS", "energy_obs"),
                      ("O_REID", "reidentify"), ("O_COMP", "comp"), ("O_PCA", "pc_alpha"), ("O_PCE", "pc_energy")):
        i[getattr(K, "I_" + name)] = o.get(key, -1)       # -1: the field is not in this run's record
    s = np.zeros(K.S_SIZE)
    s[K.S_P_IN], s[K.S_E_IN], s[K.S_MU], s[K.S_GAMMA] = c.monitor.p_in, c.monitor.e_in, c.mu, c.gamma
    s[K.S_MU_BAR], s[K.S_NU], s[K.S_A_MU], s[K.S_A_GAMMA] = c.mu_bar, c.nu, sup.a_mu, sup.a_gamma
    s[K.S_HOLD_BUDGET], s[K.S_SUP_MU], s[K.S_SUP_GAMMA] = sup._hold_budget, sup.mu, sup.gamma
    s[K.S_E_OBS], s[K.S_GRACE_EOUT] = sup.e_obs, sup.grace_e_out
    if pc is not None:
        s[K.S_PC_E], s[K.S_PC_ALPHA] = pc.energy, pc.alpha
    n = np.zeros(K.N_SIZE, dtype=np.int64)
    n[K.N_K], n[K.N_PRIMED], n[K.N_VIOLATED], n[K.N_HELD] = c.k, rate.span, sup.violated, sup.held
    n[K.N_VIOLATIONS], n[K.N_HELD_TICKS] = sup.violations, sup.held_ticks
    n[K.N_HELD_VIOLATIONS], n[K.N_HOLDS_CUT], n[K.N_HOLD_LEFT] = sup.held_violations, sup.holds_cut, sup._hold_left
    n[K.N_GRACE_LEFT], n[K.N_GRACE_VIOL], n[K.N_GRACE_END] = sup.grace_left, sup.grace_violations, sup.grace_end
    if reid is not None:
        _reid_to_kernel(reid, s, n)
    if ni == 1:
        prev = np.array([rate._prev])
        lps = np.array([lp._y if lp is not None else 0.0])
    else:
        prev = np.array(rate._prevl if rate._loop else rate._prevv, dtype=float)
        lps = np.array((lp._yl if lp._loop else lp._yv) if lp is not None else np.zeros(ni), dtype=float)
    ns = 0 if peak is None else len(peak.sections)
    s1 = np.zeros((ns, ni))
    s2 = np.zeros((ns, ni))
    for q, st in enumerate(peak._stages if peak is not None else ()):
        if ni == 1:
            s1[q, 0], s2[q, 0] = st._s1, st._s2
        else:
            s1[q], s2[q] = (st._s1l, st._s2l) if st._loop else (st._s1v, st._s2v)
    sections = np.array(peak.sections, dtype=float).reshape(ns, 5) if peak is not None else np.zeros((0, 5))
    # the compensator kind's arrays (its state shared: packed at the start of a phase, from rest)
    cf, ci, cs, cb = comp.arrays() if comp is not None else (np.zeros(1), np.zeros(1, dtype=np.int64),
                                                             np.zeros(1), np.zeros((1, 1)))
    coef = comp.coefficients if comp is not None else np.zeros(3 * ni)
    return K.CtrlKernel(
        f=f, i=i, omegas=np.array(c.omegas, dtype=float), f_ext_amp=c.f_ext_amp.copy(), G=c.virtual.G.copy(),
        phi=np.ascontiguousarray(c.virtual._phi), P=(lms.p_gu.copy() if lms is not None else np.zeros((nth, nth))),
        sections=sections, s=s, n=n, x=c.virtual.x, theta=(lms.theta if lms is not None else np.zeros(nth)),
        prev=prev, lp=lps, s1=s1, s2=s2, gap=np.array(c.gap, dtype=float).reshape(ni),
        gap_rate=np.array(c.gap_rate, dtype=float).reshape(ni), u_ff=np.array(c.u_ff, dtype=float).reshape(ni),
        u=np.array(c.u, dtype=float).reshape(ni), f_ext=np.array(c.f_ext, dtype=float).reshape(nd),
        y_vir=np.array(c.y_vir, dtype=float).reshape(ni), W=np.zeros((ni, nth)), wg=np.zeros(nth), zb=np.zeros(nth),
        tmp_in=np.zeros(ni), tmp_out=np.zeros(ni), z=np.zeros(2 * nd + ni + nd),
        rec=ident._rec if ident is not None else np.zeros((1, 1, 1)),
        seen=ident._seen if ident is not None else np.zeros((1, 1), dtype=np.bool_),
        re_rec=reid.rec if reid is not None else np.zeros((1, 1, 1)),
        re_pmax=reid._pmax if reid is not None else np.zeros(ni), re_pmin=reid._pmin if reid is not None else np.zeros(ni),
        cf=np.ascontiguousarray(cf, dtype=float), ci=np.ascontiguousarray(ci, dtype=np.int64), cs=cs, cb=cb,
        coef=coef, ydot=np.array(c.ydot, dtype=float).reshape(ni),
        fseq=c.f_ext_seq if c.f_ext_seq is not None else np.zeros((1, nd)),
        rec_y=ident._rec_y if ident is not None else np.zeros((1, 1, 1)),
        force=c._f_last, f_skip=np.zeros(ni))


def _reid_to_kernel(reid, s: np.ndarray, n: np.ndarray) -> None:
    """The re-identifier's scalar state into the kernel's (its arrays are shared)."""
    s[K.S_RE_UMAX], s[K.S_RE_AMP] = reid.u_max, reid.last_amp
    n[K.N_RE_STATE], n[K.N_RE_K0], n[K.N_RE_COUNT] = reid.state, reid.k0, reid.count
    n[K.N_RE_INPER], n[K.N_RE_NOTIFY], n[K.N_RE_ATTEMPTS] = reid.in_period, reid.notify, reid.attempts


def _reid_from_kernel(reid, s: np.ndarray, n: np.ndarray) -> None:
    reid.u_max, reid.last_amp = float(s[K.S_RE_UMAX]), float(s[K.S_RE_AMP])
    reid.state, reid.k0, reid.count = int(n[K.N_RE_STATE]), int(n[K.N_RE_K0]), int(n[K.N_RE_COUNT])
    reid.in_period, reid.notify, reid.attempts = int(n[K.N_RE_INPER]), bool(n[K.N_RE_NOTIFY]), int(n[K.N_RE_ATTEMPTS])


class _SupervisorView:
    """The supervisor's counters as the kernel holds them (read-only)."""

    def __init__(self, k: K.CtrlKernel, enabled: bool, params):
        self._k, self.enabled, self.params = k, enabled, params

    a_mu = property(lambda self: float(self._k.s[K.S_A_MU]))
    a_gamma = property(lambda self: float(self._k.s[K.S_A_GAMMA]))
    mu = property(lambda self: float(self._k.s[K.S_SUP_MU]))
    gamma = property(lambda self: float(self._k.s[K.S_SUP_GAMMA]))
    violations = property(lambda self: int(self._k.n[K.N_VIOLATIONS]))
    violated = property(lambda self: bool(self._k.n[K.N_VIOLATED]))
    held = property(lambda self: bool(self._k.n[K.N_HELD]))
    held_ticks = property(lambda self: int(self._k.n[K.N_HELD_TICKS]))
    held_violations = property(lambda self: int(self._k.n[K.N_HELD_VIOLATIONS]))
    holds_cut = property(lambda self: int(self._k.n[K.N_HOLDS_CUT]))
    e_obs = property(lambda self: float(self._k.s[K.S_E_OBS]))
    grace_left = property(lambda self: int(self._k.n[K.N_GRACE_LEFT]))
    grace_e_out = property(lambda self: float(self._k.s[K.S_GRACE_EOUT]))
    grace_violations = property(lambda self: int(self._k.n[K.N_GRACE_VIOL]))


class CompiledController(KernelOwner):
    """:class:`HybridController`'s interface with the tick compiled.

    Parameters
    ----------
    *args, **kwargs
        Those of :class:`~controller.hybrid.HybridController`.
    """

    def __init__(self, *args, **kwargs):
        self.ref = HybridController(*args, **kwargs)
        r = self.ref
        self.dt, self.n_iface, self.omega0, self.omegas = r.dt, r.n_iface, r.omega0, r.omegas
        self.layout, self.basis, self.virtual, self.params = r.layout, r.basis, r.virtual, r.params
        self.hold_ticks = r.hold_ticks
        self._fitted_at = -1              # the kernel's tick when the identifier's fit was last valid
        self._pack()

    def _pack(self) -> None:
        self.kernel = k = kernel_of(self.ref)
        self.supervisor = _SupervisorView(k, self.ref.supervisor.enabled, self.ref.params)

    # -- phases (the reference's, then packed) --------------------------------------
    def start_identification(self, amplitude: float, settle_s: float, record_s: float, ramp_s: float = 1.0):
        ident = self.ref.start_identification(amplitude, settle_s, record_s, ramp_s)
        self._pack()
        return ident

    def start_adaptation(self, p_gu: np.ndarray, delay_s=None) -> None:
        self.ref.start_adaptation(p_gu, delay_s)
        self._pack()

    @property
    def identifier(self):
        """The reference's identifier; its record is the kernel's (shared arrays)."""
        ident = self.ref.identifier
        if ident is not None and self._fitted_at != self.k:
            ident._result = None          # the kernel recorded behind its back since: fit again
            self._fitted_at = self.k
        return ident

    @property
    def lms(self):
        return self.ref.lms

    @property
    def phase(self) -> int:
        return self.ref.phase

    # -- the tick ------------------------------------------------------------------
    def step(self, y_exp: np.ndarray, force: np.ndarray, row: np.ndarray | None = None) -> np.ndarray:
        """One tick (compiled); returns the demand ``u`` (a buffer reused by the next call)."""
        if row is None:
            row = self.layout.new_row()
        K.tick_table(self.kernel_table, y_exp, force, row)
        return self._kernel.u

    def warm_up(self) -> None:
        """Compile the kernels now (on copies: the state does not move); a numba failure is a JitError."""
        k = K.CtrlKernel(*(a.copy() for a in self.kernel))
        k.i[K.I_PHASE] = K.ADAPTATION          # a valid tick whatever the phase (all of tick compiles at once)
        ni = self.n_iface
        compiled("the controller's tick", K.tick_table, table_of(k), np.zeros(ni), np.zeros(ni), self.layout.new_row())
        compiled("the controller's skip", K.skip, k, 1, np.zeros(ni), 0)
        compiled("the controller's hold", K.hold, k, 0)
        if self.ref.reid is not None:
            compiled("the re-identification's restart", K.restart, k)

    def skip(self, n: int, force) -> None:
        K.skip(self.kernel, int(n), np.atleast_1d(np.asarray(force, dtype=float)), self.hold_ticks)

    def hold_adaptation(self) -> None:
        if self.hold_ticks:
            K.hold(self.kernel, self.hold_ticks)

    # -- the signals of the last tick -------------------------------------------------
    k = property(lambda self: int(self.kernel.n[K.N_K]))
    gap = property(lambda self: self.kernel.gap)
    gap_rate = property(lambda self: self.kernel.gap_rate)
    u = property(lambda self: self.kernel.u)
    u_ff = property(lambda self: self.kernel.u_ff)
    y_vir = property(lambda self: self.kernel.y_vir)
    f_ext = property(lambda self: self.kernel.f_ext)
    theta = property(lambda self: self.kernel.theta)
    p_in = property(lambda self: float(self.kernel.s[K.S_P_IN]))
    e_in = property(lambda self: float(self.kernel.s[K.S_E_IN]))
    mu = property(lambda self: float(self.kernel.s[K.S_MU]))
    gamma = property(lambda self: float(self.kernel.s[K.S_GAMMA]))
    mu_bar = property(lambda self: float(self.kernel.s[K.S_MU_BAR]))
    nu = property(lambda self: float(self.kernel.s[K.S_NU]))

    @property
    def siso(self) -> bool:
        return self.ref.siso

    # -- online re-identification: the reference's fit on the kernel's record ----------
    @property
    def reid(self):
        return self.ref.reid

    @property
    def needs_service(self) -> bool:
        """The re-identification changed state in the last tick: call :meth:`service`."""
        return bool(self.kernel.n[K.N_RE_NOTIFY])

    def service(self) -> list[tuple[str, str, dict]]:
        """:meth:`HybridController.service` on the kernel's state (the fit is the reference's one function)."""
        reid = self.ref.reid
        k = self.kernel
        if reid is None or not k.n[K.N_RE_NOTIFY]:
            return []
        _reid_from_kernel(reid, k.s, k.n)
        ref = self.ref
        ref.k = self.k
        sup = ref.supervisor
        sup.mu = float(k.s[K.S_SUP_MU])
        sup.grace_end, sup.grace_e_out = int(k.n[K.N_GRACE_END]), float(k.s[K.S_GRACE_EOUT])   # for the message
        sup.grace_violations = int(k.n[K.N_GRACE_VIOL])
        events = ref.service()
        _reid_to_kernel(reid, k.s, k.n)
        k.n[K.N_GRACE_END] = sup.grace_end                   # logged: cleared
        if any(e[2].get("state") == "installed" for e in events):   # ref installed P_gu and restarted Algorithm 1
            k.P[:] = ref.lms.p_gu
            k.f[K.F_LAM_MAX] = ref.lms.lambda_max
            K.restart(k)                  # Algorithm 1 afresh at mu_restart_rel mu_init, the grace: the kernel's arithmetic
        return events
