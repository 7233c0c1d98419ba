"""The per-tick hybrid-test controller: virtual substructure, gap, supervisor, LMS, command.

This is the algorithm of Fig. 2 of the paper with the power-flow supervision
of section 3, free of I/O: it gets the measured interface displacement and
force of one tick and returns the actuator demand for the next control
period. The loop in :mod:`runner.loop` owns the rig, the clock and the log.

Tick ``k`` (time ``t = k dt``), adaptation phase:

1. ``y_vir = G q_vir[k]``, ``gap = y_vir - y_exp`` (Eq. 4)
2. ``gap_rate`` = differentiated gap (optionally low-passed)
3. ``power_in = lambda . gap_rate`` (Eq. 12), ``energy_in += power_in dt``
4. supervisor (Algorithm 1): ``mu, gamma``; unsupervised: ``mu_init, 0``
5. LMS (Eqs. 10-11): ``theta[k+1] = nu theta[k] - mu_bar P_gu^T W[k]^T gap``
6. ``u_ff = W[k] theta[k+1]``; ``u = PeakFilter(u_ff)`` (section 4)
7. the virtual substructure advances with ``f_b = -lambda[k]`` and ``f_ext[k]`` (ZOH)

Identification phase: the external excitation is off, the demand is the
identifier's probe (through the same peak filter), and the gap is recorded
for the fit of ``P_gu`` (Eq. 8); see :mod:`controller.identification`.

The compensator seam (``compensator``, :mod:`controller.compensators`): steps 4-6 are the
harmonic filter's, the default kind. Another kind computes ``u`` from ``y_vir`` instead (no peak
filter, no LMS; Algorithm 1 only counts the ticks with ``P_in < P_lim``, for the time to
stability), and the passivity controller (``passivity_alpha_max``) may add its damper
``-alpha y_vir'`` to the virtual component's interface force in step 7, whatever the kind.
"""
from __future__ import annotations

import math

import numpy as np

from controller.basis import HarmonicBasis
from controller.compensators import PassivityController
from controller.filters import Differentiator, PeakFilter
from controller.identification import HarmonicIdentifier
from controller.lms import LMSFilter
from controller.record import ADAPTATION, IDENTIFICATION, STOPPED, TickLayout
from controller.reidentify import FIT_DUE, PROBING, REFUSED, ReIdentifier, ReidentifyParams
from controller.supervisor import GRACE_ENERGY, GRACE_NONE, PowerFlowSupervisor, PowerMonitor, SupervisorParams
from controller.virtual import VirtualSubstructure

__all__ = ["HybridController", "IDENTIFICATION", "ADAPTATION", "STOPPED"]


class HybridController:
    """One hybrid test's algorithms, stepped once per control period.

    Parameters
    ----------
    virtual : VirtualSubstructure
        The simulated component (Eq. 1), already discretized at ``dt``.
    omega0 : float
        Excitation frequency Omega_0 [rad/s]; the basis holds ``n_harmonics``
        multiples of it.
    f_ext_amp : array_like
        Amplitude of the harmonic external force on each virtual DOF [N]:
        ``f_ext(t) = f_ext_amp cos(Omega_0 t)`` (Eq. 6).
    dt : float
        Control period [s].
    supervisor : SupervisorParams
        Algorithm 1's parameters; ``mu_init`` is used with or without supervision.
    supervised : bool
        Whether Algorithm 1 adjusts mu and gamma.
    n_harmonics : int
    peak_q : float or None
        Quality factor of the peak filter at the actuator input; None: no filter.
    gap_rate_cutoff_hz : float
        Low pass on the differentiated gap [Hz]; 0: none.
    ramp_s : float
        Linear ramp-up of the excitation [s].
    hold_after_glitch_s : float
        After a glitch of the link (ticks without a measurement,
        :meth:`skip`; a target that held its demand,
        :meth:`hold_adaptation`) the adaptation holds for this long [s]:
        ``theta`` is not updated (``mu_bar = 0``, ``nu = 1``) and Algorithm 1
        keeps ``a_mu`` and ``a_gamma``. 0: never (the paper's algorithm). The
        budget of :meth:`~controller.supervisor.PowerFlowSupervisor.hold` is
        ten such holds, refilled at ``hold_share_max`` per tick.
    hold_share_max : float
        Largest long-run share of held ticks, in [0, 1).
    reidentify : ReidentifyParams or None
        Online re-identification of P_gu (:mod:`controller.reidentify`); None: off (the paper).
        While it probes, theta is frozen and the probe adds to ``u_ff``; when it wants the
        caller's attention (:attr:`needs_service`) the caller calls :meth:`service` after the tick.
    compensator : object or None
        The compensator kind of :mod:`controller.compensators` that computes the demand in the
        adaptation phase; None: the harmonic filter (the paper). Another kind has no supervisor.
    passivity_alpha_max : float or None
        The passivity observer and controller at the virtual interface with this largest damping
        [N s/m] (:class:`~controller.compensators.PassivityController`); None: off.
    f_ext_seq : numpy.ndarray or None
        ``(n, n_dof)`` external force sequence [N] of a non-harmonic excitation
        (:func:`controller.excitation.band_limited_noise`), read as ``f_ext[k] = ramp seq[k mod n]``;
        None: the harmonic ``f_ext_amp cos(Omega_0 t)``.
    """

    def __init__(self, virtual: VirtualSubstructure, omega0: float, f_ext_amp, dt: float,
                 supervisor: SupervisorParams, supervised: bool = True, n_harmonics: int = 1,
                 peak_q: float | None = 2.0, gap_rate_cutoff_hz: float = 0.0, ramp_s: float = 0.0,
                 hold_after_glitch_s: float = 0.0, hold_share_max: float = 0.5,
                 reidentify: ReidentifyParams | None = None, compensator=None,
                 passivity_alpha_max: float | None = None, f_ext_seq: np.ndarray | None = None):
        self.virtual = virtual
        self.dt = float(dt)
        self.n_iface = virtual.n_iface
        self.omega0 = float(omega0)
        self.omegas = self.omega0 * np.arange(1, n_harmonics + 1)
        self.basis = HarmonicBasis(self.omegas, self.n_iface)
        self.f_ext_amp = np.asarray(f_ext_amp, dtype=float).reshape(virtual.n_dof)
        self.params = supervisor
        if not (math.isfinite(hold_after_glitch_s) and hold_after_glitch_s >= 0.0):
            raise ValueError(f"hold_after_glitch_s must be >= 0 s, got {hold_after_glitch_s!r}")
        self.hold_ticks = int(math.ceil(hold_after_glitch_s / self.dt - 1e-9))
        self.comp = compensator
        if compensator is not None and reidentify is not None:
            raise ValueError("reidentify: re-identifies the harmonic filter's P_gu, not a compensator's")
        self.supervisor = PowerFlowSupervisor(supervisor, enabled=supervised and compensator is None,
                                              hold_share_max=hold_share_max,
                                              hold_capacity_ticks=10 * self.hold_ticks, dt=self.dt)
        self.pc = (PassivityController(passivity_alpha_max, self.dt, self.n_iface)
                   if passivity_alpha_max is not None else None)
        if f_ext_seq is not None:
            f_ext_seq = np.ascontiguousarray(f_ext_seq, dtype=float).reshape(-1, virtual.n_dof)
            if not (len(f_ext_seq) and np.all(np.isfinite(f_ext_seq))):
                raise ValueError("f_ext_seq: must be a non-empty finite (n, n_dof) sequence")
        self.f_ext_seq = f_ext_seq
        period = max(1, int(round(2 * math.pi / (self.omega0 * self.dt))))
        self.reid = (ReIdentifier(reidentify, self.omegas, self.n_iface, self.dt, period)
                     if reidentify is not None else None)
        self.monitor = PowerMonitor(self.dt)
        self.peak = PeakFilter(self.omegas, peak_q, self.dt, n_ch=self.n_iface) if peak_q else None
        self.rate = Differentiator(self.dt, cutoff_hz=gap_rate_cutoff_hz or None, n_ch=self.n_iface)
        self.ramp_s = float(ramp_s)
        self.lms: LMSFilter | None = None
        self.identifier: HarmonicIdentifier | None = None
        self.phase = STOPPED
        n = self.n_iface
        # latest signals of the tick, for the log
        self.f_ext = np.zeros(virtual.n_dof)
        self.y_vir = np.zeros(n)
        self.gap = np.zeros(n)
        self.gap_rate = np.zeros(n)
        self.u_ff = np.zeros(n)
        self._u_ff = np.zeros(n)
        self.u = np.zeros(n)
        self.p_in = 0.0
        self.e_in = 0.0
        self.mu = 0.0
        self.mu_bar = 0.0
        self.gamma = 0.0
        self.nu = 1.0
        self.k = 0
        self._y_exp = np.zeros(n)
        self._f_last = np.zeros(n)           # the last measured force [N] (the row's; skip interpolates from it)
        self._f_b = np.zeros(n)
        self._no_coef = np.zeros(3 * n)
        self.ydot = np.zeros(n)
        #: where the controller's signals go in a tick's row (controller.record)
        self.layout = TickLayout(virtual.n_dof, n, len(self.omegas), compensator=self.comp is not None,
                                 passivity=self.pc is not None)
        self._fill = self._row_writer()

    # -- phases --------------------------------------------------------------
    def start_identification(self, amplitude: float, settle_s: float, record_s: float,
                             ramp_s: float = 1.0) -> HarmonicIdentifier:
        """Begin the identification phase (external excitation off).

        The probe ramps up over ``ramp_s`` seconds (at most half the settling
        time) so that it excites the plant's own modes as little as possible.
        """
        ramp_s = min(ramp_s, 0.5 * settle_s)
        periods = max(1.0, ramp_s * self.omega0 / (2 * math.pi))
        self.identifier = HarmonicIdentifier(self.omegas, self.n_iface, self.dt, amplitude, settle_s,
                                             record_s, ramp_periods=periods)
        self._restart(IDENTIFICATION)
        return self.identifier

    def start_adaptation(self, p_gu: np.ndarray, delay_s=None) -> None:
        """Begin the adaptation phase with an identified (or given) P_gu, from rest.

        ``delay_s``: the identification phase's delay estimate per interface DOF [s]
        (:meth:`~controller.identification.HarmonicIdentifier.delay_estimate`), for a compensator
        that predicts over it; None when no identification ran.
        """
        p_gu = np.asarray(p_gu, dtype=float)
        n_theta = self.basis.n_theta
        if p_gu.shape != (n_theta, n_theta):
            raise ValueError(f"p_gu: must be {n_theta}x{n_theta} for {len(self.omegas)} harmonic(s) "
                             f"and {self.n_iface} interface DOF, got shape {p_gu.shape}")
        self.lms = LMSFilter(p_gu, self.dt)
        self._lam_max = self.lms.lambda_max
        self._pt = self.lms.p_gu.T.tolist()
        self.supervisor.reset()
        if self.reid is not None:
            self.reid.reset()
        if self.comp is not None:
            self.comp.start(delay_s)
        self._restart(ADAPTATION)

    def _restart(self, phase: int) -> None:
        self.virtual.reset()
        self.monitor.reset()
        self.e_in = self.p_in = 0.0
        self.rate.reset()
        if self.peak is not None:
            self.peak.reset()
        if self.pc is not None:
            self.pc.reset()
        self.k = 0
        self.phase = phase

    @property
    def theta(self) -> np.ndarray:
        return self.lms.theta if self.lms is not None else np.zeros(self.basis.n_theta)

    # -- the tick ------------------------------------------------------------
    @property
    def siso(self) -> bool:
        """True for one interface DOF and one virtual DOF."""
        return self.n_iface == 1 and self.virtual.n_dof == 1

    def _row_writer(self):
        """A function writing this tick's signals into a row at :attr:`layout`'s offsets."""
        ofs = self.layout.offset
        scalars = [(ofs[k], k) for k in ("power_in", "energy_in", "mu", "mu_bar", "gamma", "nu")]
        o_amu, o_agam, o_viol, o_eobs, o_reid = (ofs["a_mu"], ofs["a_gamma"], ofs["violation"], ofs["energy_obs"],
                                                 ofs["reidentify"])
        reid = self.reid
        vectors = [(self.layout.slice(k), k) for k in ("f_ext", "y_vir", "y_exp", "gap", "gap_rate", "force",
                                                       "u", "u_ff")]
        s_theta = self.layout.slice("theta")
        s_comp = self.layout.slice("comp") if "comp" in ofs else None          # only in runs that have them
        o_pca, o_pce = ofs.get("pc_alpha"), ofs.get("pc_energy")
        attr = {"power_in": "p_in", "energy_in": "e_in", "y_exp": "_y_exp", "force": "_f_last"}
        names = [(o, attr.get(k, k)) for o, k in scalars]
        vnames = [(s, attr.get(k, k)) for s, k in vectors]
        sup = self.supervisor
        comp, pc = self.comp, self.pc
        coef = comp.coefficients if comp is not None else self._no_coef

        def fill(row: np.ndarray) -> None:
            for o, a in names:
                row[o] = getattr(self, a)
            row[o_amu] = sup.a_mu
            row[o_agam] = sup.a_gamma
            row[o_viol] = 1.0 if sup.violated else 0.0
            row[o_eobs] = sup.e_obs
            row[o_reid] = float(reid.state) if reid is not None else 0.0
            for s, a in vnames:
                row[s] = getattr(self, a)
            row[s_theta] = self.theta
            if s_comp is not None:
                row[s_comp] = coef
            if o_pca is not None:
                row[o_pca] = pc.alpha
                row[o_pce] = pc.energy

        return fill

    def fill_row(self, row: np.ndarray) -> None:
        """Write the last tick's signals (``f_ext`` ... ``theta``) into ``row`` (:attr:`layout`)."""
        self._fill(row)

    def skip(self, n: int, force) -> None:
        """Advance ``n`` ticks for which no measurement came (the rig's clock ran ahead).

        On a real-time target the rig keeps sampling when the host misses
        samples. Every state that runs on the rig's clock moves on with it:
        the virtual substructure integrates over the missed ticks with the
        interface force on the line from the last measured one to ``force``
        (the measurement after them) and the external force of each tick;
        holding either end instead (ZOH) is an impulse error of half the force's
        change times the miss, which the virtual substructure then rings with
        at its natural frequency (after a 4.5 ms host stall at 10 Hz, 0.2 mm
        for seconds over a link, 6 % of y_amp^VIR); the
        peak filter is fed the feedforward it would have had (the current
        ``theta`` on each tick's basis; during identification the probe), so
        it stays phase-locked to the rig instead of lagging a sample per miss;
        the tick counter moves on, so basis and excitation stay locked too.
        The gap-rate estimate spans the missed ticks: its next difference is
        the mean rate since the last measured gap (no false power spike), and
        its low pass holds its state over them (a restart from 0 took the
        rate, and P_in with it, towards 0 for the filter's time constant after
        every skip, hiding power outflow from Algorithm 1). The LMS does not
        act on ticks without a measurement; their power goes into E_in and
        Algorithm 1 with the next measurement, which tells what they were
        (:meth:`_missed_power`). The adaptation then holds over the missed
        ticks and for ``hold_after_glitch_s`` after them (the rig projected or
        held its demand meanwhile; the transient that follows is the link's).
        The demands computed for the missed ticks are never applied (the
        target held its last demand); ``u`` is left at the last one sent.
        """
        f_new = np.atleast_1d(np.asarray(force, dtype=float))
        f_ext = np.zeros(self.virtual.n_dof)
        peak = self.peak
        count = int(n)
        for j in range(count):
            k = self.k
            t = k * self.dt
            if self.phase == ADAPTATION:
                self._excite(k, t, f_ext)
                if self.comp is not None:
                    self.comp.skip(self.virtual.y)
                elif peak is not None:
                    peak.step(self.basis.output(t, self.lms.theta, out=self._u_ff))
            elif peak is not None:
                peak.step(self.identifier.demand(k))
            self.virtual.step(-self._force_between(f_new, (j + 1) / (count + 1)), f_ext)
            self.k = k + 1
        self.rate.skip(count)
        if count > 0:
            self.hold_adaptation(count)

    def hold_adaptation(self, missed: int = 0) -> None:
        """Hold ``theta`` and Algorithm 1 for ``hold_after_glitch_s`` from the next tick.

        For a glitch of the link the rig reports without a missing sample: a
        HIL target that held its last demand because no new command came in
        time (``Status.DEMAND_HELD``). :meth:`skip` holds the same way with
        ``missed``, its missed ticks, held first (their Algorithm 1 comes with
        the next measurement).
        """
        if self.phase == ADAPTATION and self.hold_ticks:
            self.supervisor.hold(self.hold_ticks + missed)

    def step(self, y_exp: np.ndarray, force: np.ndarray, row: np.ndarray | None = None) -> np.ndarray:
        """Process one tick's measurement; return the actuator demand ``u`` [m].

        Parameters
        ----------
        y_exp : (n_iface,) measured interface displacement [m]
        force : (n_iface,) measured interface force lambda [N]
        row : optional tick row (:attr:`layout`) that receives this tick's signals

        Returns
        -------
        numpy.ndarray
            ``u``, (n_iface,), a buffer reused by the next call.
        """
        k = self.k
        t = k * self.dt
        vir = self.virtual
        y_vir = vir.y
        gap = self.gap
        np.subtract(y_vir, y_exp, out=gap)
        self.y_vir = y_vir
        span = self.rate.span
        self.gap_rate = gr = self.rate.step(gap)
        if span > 1:
            self._missed_power(span, force, gr)
        self.p_in, self.e_in = self.monitor.step(force, gr)
        comp = self.comp
        if self.phase == ADAPTATION and comp is not None:       # another kind of compensator
            self.supervisor.step(self.p_in)                     # disabled: it counts violations only
            self.ydot = ydot = vir.ydot
            u_ff = comp.step(y_vir, ydot, y_exp, self._u_ff)
            self._excite(k, t, self.f_ext)
        elif self.phase == ADAPTATION:
            mu, gamma = self.supervisor.step(self.p_in)
            W = self.basis.matrix(t)
            reid = self.reid
            if reid is not None and self.supervisor.grace_end:
                reid.notify = True                    # the grace after a re-identification ended: log it
            frozen = self.supervisor.held or (reid is not None and reid.probing)
            self.mu_bar, self.nu = self.lms.update(W, gap, 0.0 if frozen else mu, gamma)
            self.mu, self.gamma = mu, gamma
            u_ff = self.basis.output(t, self.lms.theta, out=self._u_ff)
            if reid is not None:
                reid.step(k, gap, u_ff, mu)
            self._excite(k, t, self.f_ext)
        else:  # identification: probe the plant, excitation off
            self.identifier.record(k, gap, y_exp)
            u_ff = self.identifier.demand(k)
            self.f_ext[:] = 0.0
        self.u_ff = u_ff
        filtered = self.peak is not None and (comp is None or self.phase != ADAPTATION)
        self.u = self.peak.step(u_ff) if filtered else u_ff
        pc = self.pc
        if pc is not None and self.phase == ADAPTATION:         # the passivity controller's damper
            if comp is None:
                self.ydot = vir.ydot
            a = pc.step(self.p_in, self.ydot)
            f_b = self._f_b
            for r in range(self.n_iface):
                f_b[r] = -float(force[r]) - a * float(self.ydot[r])
            vir.step(f_b, self.f_ext)
        else:
            vir.step(-force, self.f_ext)
        self._y_exp = y_exp
        self._f_last[:] = force
        self.k = k + 1
        if row is not None:
            self._fill(row)
        return self.u

    def _missed_power(self, span: int, force: np.ndarray, gap_rate: np.ndarray) -> None:
        """The power of the ``span - 1`` ticks a skip passed over, into E_in and Algorithm 1.

        The rig ran them without a measurement; the first measurement after them
        tells what they were: the interface force on the line of :meth:`skip`
        and the gap rate over the span. Each adds its ``P_in`` to ``E_in`` (the
        energy interlock sees the whole run) and, in the adaptation phase, is a
        tick of Algorithm 1: a violation the host missed still lowers mu.
        Without this, every miss during the start-up's power outflow was a
        violation uncounted, and mu ended higher than in the run without misses
        (two-shell 10 kHz at 30 Hz: 124 violating ticks and mu = 289 /s
        against 133 and 224 embedded, and the adaptation swung).
        """
        adapting = self.phase == ADAPTATION
        for j in range(1, span):
            p, _ = self.monitor.step(self._force_between(force, j / span), gap_rate)
            if adapting:
                self.supervisor.step(p)

    def _force_between(self, force: np.ndarray, w: float) -> np.ndarray:
        """The interface force of a missed tick [N]: ``w`` of the way from the last measured one to ``force``."""
        return self._f_last + (force - self._f_last) * w

    def _excite(self, k: int, t: float, out: np.ndarray) -> None:
        """The external force of tick ``k`` (time ``t``) into ``out``: Eq. (6), or the sequence, with the ramp."""
        ramp = 1.0 if t >= self.ramp_s else t / self.ramp_s
        if self.f_ext_seq is None:
            np.multiply(self.f_ext_amp * ramp, math.cos(self.omega0 * t), out=out)
        else:
            seq = self.f_ext_seq
            np.multiply(seq[k % len(seq)], ramp, out=out)

    # -- online re-identification ------------------------------------------------
    @property
    def needs_service(self) -> bool:
        """The re-identification changed state: call :meth:`service` after this tick."""
        return self.reid is not None and self.reid.notify

    def service(self) -> list[tuple[str, str, dict]]:
        """Act on the re-identification's change of state; return what to log, ``(kind, message, data)``.

        A probe that ended is fitted (:func:`controller.reidentify.fit_segments`); a usable
        P_gu is installed and Algorithm 1 restarts at ``mu_restart_rel mu_init``, theta kept, with
        its grace of ``grace_s`` / ``grace_energy_j``; the end of that grace is logged too.
        """
        reid = self.reid
        if reid is None or not reid.notify:
            return []
        reid.notify = False
        t = self.k * self.dt
        sup = self.supervisor
        grace = []
        if sup.grace_end:
            by_energy = sup.grace_end == GRACE_ENERGY
            grace = [("reidentify", (f"grace after the re-identification ended: the transfer system put out (gross) "
                                     f"{sup.grace_e_out:.3g} J > grace_energy_j = {reid.params.grace_energy_j:g} J; "
                                     "Algorithm 1 acts on every violation again" if by_energy else
                                     f"grace after the re-identification ended after {reid.params.grace_s:g} s "
                                     f"(gross energy put out {sup.grace_e_out:.3g} J of {reid.params.grace_energy_j:g} J)")
                      + f", mu = {sup.mu:.3g} 1/s, {sup.grace_violations} violations did not lower a_mu",
                      {"state": "grace ended", "by": "energy" if by_energy else "time", "e_out_j": sup.grace_e_out,
                       "grace_violations": sup.grace_violations, "adaptation_t_s": t})]
            sup.grace_end = GRACE_NONE
        return grace + self._service_state(reid, t)

    def _service_state(self, reid: ReIdentifier, t: float) -> list[tuple[str, str, dict]]:
        if reid.state == PROBING:
            return [("reidentify", f"re-identification {reid.attempts + 1}: mu = {self.supervisor.mu:.3g} 1/s "
                                   f"and gap amplitude {reid.last_amp:.3g} m for {reid.n_trigger * self.dt:.3g} s: "
                                   f"theta frozen, probing for {reid.n_ticks * self.dt:.3g} s from the next tick",
                     {"state": "probing", "adaptation_t_s": reid.k0 * self.dt})]
        if reid.state == REFUSED:
            return [("reidentify", "re-identification not tried: the feedforward reached "
                                   f"{reid.u_max:.3g} m, a probe of {reid.params.amplitude_m:g} m per harmonic "
                                   f"could pass the demand limit {reid.params.u_limit_m:g} m",
                     {"state": "refused"})]
        if reid.state != FIT_DUE:
            return []
        P, info = reid.finish(self.lms.p_gu)
        if P is None:
            return [("reidentify", f"re-identification failed ({info['reason']}): adaptation resumes with "
                                   "the P_gu it had", {"state": "failed", **info})]
        self._install(P)
        grace = (f", violations do not lower a_mu for {reid.params.grace_s:g} s while the gross energy put out stays "
                 f"within {reid.params.grace_energy_j:g} J" if reid.n_grace else "")
        return [("reidentify", f"P_gu re-identified ({reid.attempts} of {reid.params.max_attempts}); adaptation "
                               f"resumes from mu = {self.supervisor.mu:.6g} 1/s "
                               f"({reid.params.mu_restart_rel:g} mu_init){grace}",
                 {"state": "installed", "adaptation_t_s": t, "p_gu": P.tolist(), **info})]

    def _install(self, P: np.ndarray) -> None:
        """Adapt with ``P`` from the next tick, Algorithm 1 afresh at ``mu = mu_restart_rel mu_init``, with the grace."""
        self.lms.set_p_gu(P)
        self._lam_max = self.lms.lambda_max
        self._pt = self.lms.p_gu.T.tolist()
        self.supervisor.restart(self.reid.params.mu_restart_rel, self.reid.n_grace, self.reid.params.grace_energy_j)
