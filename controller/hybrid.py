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
"""
from __future__ import annotations

import math

import numpy as np

from controller.basis import HarmonicBasis
from controller.filters import Differentiator, PeakFilter
from controller.identification import HarmonicIdentifier
from controller.lms import LMSFilter
from controller.supervisor import PowerFlowSupervisor, PowerMonitor, SupervisorParams
from controller.virtual import VirtualSubstructure

__all__ = ["HybridController", "IDENTIFICATION", "ADAPTATION", "STOPPED"]

IDENTIFICATION, ADAPTATION, STOPPED = 0, 1, 2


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
    """

    def __init__(self, virtual: VirtualSubstructure, omega0: float, f_ext_amp, dt: float,
                 supervisor: SupervisorParams, supervised: bool = True, n_harmonics: int = 1,
                 peak_q: float | None = 2.0, gap_rate_cutoff_hz: float = 0.0, ramp_s: float = 0.0,
                 hold_after_glitch_s: float = 0.0, hold_share_max: float = 0.5):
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
        self.supervisor = PowerFlowSupervisor(supervisor, enabled=supervised, hold_share_max=hold_share_max,
                                              hold_capacity_ticks=10 * self.hold_ticks)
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
        self.u = np.zeros(n)
        self.p_in = 0.0
        self.e_in = 0.0
        self.mu = 0.0
        self.mu_bar = 0.0
        self.gamma = 0.0
        self.nu = 1.0
        self.k = 0
        self._y_exp = np.zeros(n)
        self._force = np.zeros(n)
        # constants of the scalar path (step_siso)
        self._scalar = False
        self._om_list = self.omegas.tolist()
        self._w = [0.0] * (2 * len(self._om_list))
        self._g1 = np.zeros(1)
        if self.siso:
            self._g0 = float(virtual.G[0, 0])
            self._famp = float(self.f_ext_amp[0])
            self._ad = virtual.Ad.tolist()
            self._bd = virtual.Bd.tolist()

    def use_scalar(self, on: bool = True) -> None:
        """Declare which step the loop calls (for :meth:`row`); scalar needs :attr:`siso`."""
        if on and not self.siso:
            raise ValueError("step_siso needs one interface DOF and one virtual DOF")
        self._scalar = on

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

    def start_adaptation(self, p_gu: np.ndarray) -> None:
        """Begin the adaptation phase with an identified (or given) P_gu, from rest."""
        p_gu = np.asarray(p_gu, dtype=float)
        n_theta = self.basis.n_theta
        if p_gu.shape != (n_theta, n_theta):
            raise ValueError(f"p_gu: must be {n_theta}x{n_theta} for {len(self.omegas)} harmonic(s) "
                             f"and {self.n_iface} interface DOF, got shape {p_gu.shape}")
        self.lms = LMSFilter(p_gu, self.dt)
        self._lam_max = self.lms.lambda_max
        self._pt = self.lms.p_gu.T.tolist()
        self.supervisor.reset()
        self._restart(ADAPTATION)

    def _restart(self, phase: int) -> None:
        self.virtual.reset()
        self.monitor.reset()
        self.e_in = self.p_in = 0.0
        self.rate.reset()
        if self.peak is not None:
            self.peak.reset()
        self.k = 0
        self.phase = phase

    @property
    def theta(self) -> np.ndarray:
        return self.lms.theta if self.lms is not None else np.zeros(self.basis.n_theta)

    # -- the tick ------------------------------------------------------------
    @property
    def siso(self) -> bool:
        """True when :meth:`step_siso` applies (one interface DOF, one virtual DOF)."""
        return self.n_iface == 1 and self.virtual.n_dof == 1

    def row(self) -> tuple:
        """The tick's signals in the order of the log's fields ``f_ext`` ... ``theta``."""
        sup = self.supervisor
        if self._scalar:
            head = (self.f_ext, self.y_vir, self._y_exp, self.gap, self.gap_rate, self._force,
                    self.u, self.u_ff)
        else:
            head = (*self.f_ext, *self.y_vir, *self._y_exp, *self.gap, *self.gap_rate, *self._force,
                    *self.u, *self.u_ff)
        return (*head, self.p_in, self.e_in, self.mu, self.mu_bar, self.gamma, self.nu, sup.a_mu,
                sup.a_gamma, float(sup.violated), *self.theta.tolist())

    def skip(self, n: int, force) -> None:
        """Advance ``n`` ticks for which no measurement came (the rig's clock ran ahead).

        On a real-time target the rig keeps sampling when the host misses
        samples. Every state that runs on the rig's clock moves on with it:
        the virtual substructure integrates over the missed ticks with the last
        interface force held (ZOH) and the external force of each tick; the
        peak filter is fed the feedforward it would have had (the current
        ``theta`` on each tick's basis; during identification the probe), so
        it stays phase-locked to the rig instead of lagging a sample per miss;
        the tick counter moves on, so basis and excitation stay locked too.
        The gap-rate estimate restarts (its next value is 0: no false power
        spike). LMS and supervisor do not act on ticks without a measurement,
        and the adaptation then holds for ``hold_after_glitch_s`` (the rig held
        its demand meanwhile; the transient that follows is the link's).
        The demands computed for the missed ticks are never applied (the
        target held its last demand); ``u`` is left at the last one sent.
        """
        f_b = -np.atleast_1d(np.asarray(force, dtype=float))
        f_ext = np.zeros(self.virtual.n_dof)
        peak = self.peak
        for _ in range(int(n)):
            k = self.k
            t = k * self.dt
            if self.phase == ADAPTATION:
                ramp = 1.0 if t >= self.ramp_s else t / self.ramp_s
                np.multiply(self.f_ext_amp, ramp * math.cos(self.omega0 * t), out=f_ext)
                if peak is not None:
                    peak.step(self.basis.matrix(t) @ self.lms.theta)
            elif peak is not None:
                peak.step(self.identifier.demand(k))
            self.virtual.step(f_b, f_ext)
            self.k = k + 1
        self.rate.reset()
        if n > 0:
            self.hold_adaptation()

    def hold_adaptation(self) -> None:
        """Hold ``theta`` and Algorithm 1 for ``hold_after_glitch_s`` from the next tick.

        For a glitch of the link the rig reports without a missing sample: a
        HIL target that held its last demand because no new command came in
        time (``Status.DEMAND_HELD``). :meth:`skip` calls it too.
        """
        if self.phase == ADAPTATION and self.hold_ticks:
            self.supervisor.hold(self.hold_ticks)

    def step_siso(self, y_exp: float, force: float) -> float:
        """:meth:`step` for one interface and one virtual DOF, on Python floats.

        The same arithmetic as :meth:`step` (and the same component objects
        hold the state: ``lms.theta``, ``virtual.x``, the filters and the
        supervisor), without numpy's per-call overhead; the test suite checks
        that both give the same trajectory. After it, the signal attributes
        (``gap``, ``u``, ...) are floats.
        """
        k = self.k
        dt = self.dt
        t = k * dt
        vx = self.virtual.x
        q, v = vx.tolist()
        y_vir = self._g0 * q
        gap = y_vir - y_exp
        gr = self.rate.step(gap)
        p_in, self.e_in = self.monitor.step(force, gr)
        if self.phase == ADAPTATION:
            mu, gamma = self.supervisor.step(p_in)
            mu_bar = 0.0 if self.supervisor.held else dt * mu / (self._lam_max + gamma)
            nu = 1.0 - mu_bar * gamma
            w = self._w
            for i, om in enumerate(self._om_list):
                ph = om * t
                w[2 * i] = math.cos(ph)
                w[2 * i + 1] = -math.sin(ph)
            th = self.lms.theta
            tl = th.tolist()
            u_ff = 0.0
            for j, col in enumerate(self._pt):          # theta_j := nu theta_j - mu_bar g (P^T w)_j
                z = 0.0
                for pij, wi in zip(col, w):
                    z += pij * wi
                tj = nu * tl[j] - mu_bar * gap * z
                th[j] = tj
                u_ff += w[j] * tj
            self.mu, self.gamma, self.mu_bar, self.nu = mu, gamma, mu_bar, nu
            ramp = 1.0 if t >= self.ramp_s else t / self.ramp_s
            f_ext = self._famp * ramp * math.cos(self.omega0 * t)
        else:
            g1 = self._g1
            g1[0] = gap
            self.identifier.record(k, g1)
            u_ff = float(self.identifier.demand(k)[0])
            f_ext = 0.0
        u = self.peak.step(u_ff) if self.peak is not None else u_ff
        (a00, a01), (a10, a11) = self._ad
        (b0, c0), (b1, c1) = self._bd
        vx[0] = a00 * q + a01 * v - b0 * force + c0 * f_ext
        vx[1] = a10 * q + a11 * v - b1 * force + c1 * f_ext
        self.y_vir, self.gap, self.gap_rate, self.p_in = y_vir, gap, gr, p_in
        self._y_exp, self._force, self.f_ext, self.u_ff, self.u = y_exp, force, f_ext, u_ff, u
        self.k = k + 1
        return u

    def step(self, y_exp: np.ndarray, force: np.ndarray) -> np.ndarray:
        """Process one tick's measurement; return the actuator demand ``u`` [m].

        Parameters
        ----------
        y_exp : (n_iface,) measured interface displacement [m]
        force : (n_iface,) measured interface force lambda [N]
        """
        k = self.k
        t = k * self.dt
        vir = self.virtual
        y_vir = vir.y
        gap = self.gap
        np.subtract(y_vir, y_exp, out=gap)
        self.y_vir = y_vir
        self.gap_rate = gr = self.rate.step(gap)
        self.p_in, self.e_in = self.monitor.step(force, gr)
        if self.phase == ADAPTATION:
            mu, gamma = self.supervisor.step(self.p_in)
            W = self.basis.matrix(t)
            self.mu_bar, self.nu = self.lms.update(W, gap, 0.0 if self.supervisor.held else mu, gamma)
            self.mu, self.gamma = mu, gamma
            u_ff = W @ self.lms.theta
            ramp = 1.0 if t >= self.ramp_s else t / self.ramp_s
            np.multiply(self.f_ext_amp, ramp * math.cos(self.omega0 * t), out=self.f_ext)
        else:  # identification: probe the plant, excitation off
            self.identifier.record(k, gap)
            u_ff = self.identifier.demand(k)
            self.f_ext[:] = 0.0
        self.u_ff = u_ff
        self.u = self.peak.step(u_ff) if self.peak is not None else u_ff
        vir.step(-force, self.f_ext)
        self._y_exp, self._force = y_exp, force
        self.k = k + 1
        return self.u
