"""Power-flow supervision of the adaptation parameters (Eqs. 12-15, Algorithm 1).

The power flowing into the transfer system (control and actuation) is
``P_in = lambda . g'`` (Eq. 12). Whenever it falls below the negative limit
``P_lim`` (Eq. 13) the transfer system is generating energy, and
Algorithm 1 lowers the adaptation gain ``mu`` (Eq. 14) and raises the
regularization ``gamma`` (Eq. 15), i.e. lowers the leakage factor
``nu = 1 - mu_bar gamma`` of Eq. (10).

Beyond the paper, off by default: an energy-aware violation test. Algorithm 1
reacts only to ``P_in < P_lim``, so an outflow just above ``P_lim`` builds up
without limit. With ``energy_limit_j > -inf`` a leaky energy observer (in
the manner of the time-domain passivity observer of Ryu and Hannaford, with
a forgetting time) ::

    E_obs[k] = rho E_obs[k-1] + P_in[k] dt,    rho = exp(-dt / energy_leak_s)

also counts a tick as a violation while ``E_obs < energy_limit_j``: a steady
outflow ``P`` is caught once ``P energy_leak_s < energy_limit_j``, whatever
its level against ``P_lim``; a short burst is forgotten within a few
``energy_leak_s``.

Beyond the paper, only after a re-identification (:meth:`PowerFlowSupervisor.restart` with
``grace_ticks > 0``): a bounded grace. For ``grace_ticks`` ticks from the restart a violation
does not lower ``a_mu`` (it is counted and flagged, ``a_gamma`` rises as ever), as long as the
gross energy put out since the restart ::

    E_out[k] = E_out[k-1] + max(0, -P_in[k]) dt,    E_out = 0 at the restart

stays within ``grace_energy_j``. Only outflow counts: energy taken in never pays for energy put
out (a net integral let an inflow that built up theta buy the grace a longer outflow, and the
test went unsafe after it). The tick it exceeds it (or ``P_in`` is NaN), the grace ends and that
tick's violation test is Algorithm 1's own; the same after the last grace tick.
"""

import math

import numpy as np

from testconfig.schema import SupervisorParams   # the parameter record; each range is written there once

__all__ = ["SupervisorParams", "PowerFlowSupervisor", "PowerMonitor", "GRACE_NONE", "GRACE_TIME", "GRACE_ENERGY"]

#: values of ``grace_end``: the grace has not ended (in the last tick), ran its time, ran out of energy
GRACE_NONE, GRACE_TIME, GRACE_ENERGY = 0, 1, 2


class PowerFlowSupervisor:
    """Algorithm 1: adjust ``mu`` and ``gamma`` from the power inflow.

    Parameters
    ----------
    params : SupervisorParams
        Algorithm parameters.
    enabled : bool, optional
        When False the supervisor only counts violations and :meth:`step`
        returns ``(mu_init, 0.0)`` (the unsupervised LMS). Default True.
    hold_share_max : float, optional
        Largest long-run share of ticks that :meth:`hold` may hold, in [0, 1).
        Default 0.5.
    hold_capacity_ticks : int, optional
        Size of the hold budget in ticks; 0 (default) disables :meth:`hold`,
        i.e. Algorithm 1 exactly as the paper.
    dt : float, optional
        Control period [s]; needed by the energy-aware test
        (``params.energy_limit_j > -inf``).

    Attributes
    ----------
    params : SupervisorParams
    enabled : bool
    a_mu : float
        Gain variable, starts at 1, in [0, 1].
    a_gamma : float
        Regularization variable, starts at 0, in [0, 1].
    mu : float
        Current adaptation gain ``mu_init a_mu^b_mu`` in 1/s (Eq. 14).
    gamma : float
        Current regularization ``gamma_max a_gamma^b_gamma`` (Eq. 15).
    violations : int
        Number of ticks with ``P_in < P_lim`` (or NaN) since the last reset.
    violated : bool
        Whether the last tick was a violation.
    held : bool
        Whether the last tick was held (see :meth:`hold`).
    held_ticks, held_violations, holds_cut : int
        Ticks held, violations among them, and holds ended early by the
        budget, since the last reset.
    e_obs : float
        The leaky energy observer [J] (0 while the energy-aware test is off).
    grace_left : int
        Ticks of the grace after a re-identification still to run (0: none running).
    grace_e_out : float
        Gross energy put out since the last restart with a grace, the sum of ``max(0, -P_in) dt``
        [J] (counted while it runs; inflow does not lower it).
    grace_violations : int
        Violations that did not lower ``a_mu`` because of a grace, since the last reset.
    grace_end : int
        GRACE_TIME or GRACE_ENERGY in the tick a grace ended (kept until the caller clears it),
        else GRACE_NONE.

    Notes
    -----
    A NaN power inflow counts as a violation (fail safe: a broken force or
    velocity signal lowers the gain rather than letting adaptation run on).
    ``P_in == P_lim`` changes neither variable, exactly as Algorithm 1.
    Since ``a_mu`` never increases, ``mu`` is non-increasing over a run.

    Algorithm 1 of the paper, with ``mu = mu_init a_mu^b_mu`` (Eq. 14) and
    ``gamma = gamma_max a_gamma^b_gamma`` (Eq. 15), which keep
    ``mu in [0, mu_init]`` and ``nu = 1 - mu_bar gamma in
    [1 - mu_bar gamma_max, 1]``. The limit is the constraint of Eq. (13) on
    ``P_in`` of Eq. (12). All state is plain Python floats.
    """

    def __init__(self, params, enabled=True, hold_share_max=0.5, hold_capacity_ticks=0, dt=None):
        if not isinstance(params, SupervisorParams):
            raise ValueError(f"params must be a SupervisorParams, got {params!r}")
        share = float(hold_share_max)
        if not 0.0 <= share < 1.0:
            raise ValueError(f"hold_share_max must be in [0, 1), got {hold_share_max!r}")
        cap = int(hold_capacity_ticks)
        if cap < 0:
            raise ValueError(f"hold_capacity_ticks must be >= 0, got {hold_capacity_ticks!r}")
        self.params = params
        self.enabled = bool(enabled)
        self.hold_share_max = share
        self.hold_capacity_ticks = cap
        self._mu_init = params.mu_init
        self._b_mu = params.b_mu
        self._da_mu_down = params.da_mu_down
        self._da_gamma_up = params.da_gamma_up
        self._da_gamma_down = params.da_gamma_down
        self._gamma_max = params.gamma_max
        self._b_gamma = params.b_gamma
        self._p_lim = params.p_lim
        self._dt = float(dt) if dt is not None else None    # [s]: for the energy-aware test and the grace
        self._grace_e = math.inf
        self._e_lim = params.energy_limit_j
        self.energy_aware = self._e_lim > -math.inf
        if self.energy_aware:
            if dt is None or not (math.isfinite(dt) and dt > 0.0):
                raise ValueError(f"dt must be finite and > 0 s for the energy-aware test, got {dt!r}")
            self._rho = math.exp(-self._dt / params.energy_leak_s)
        self.reset()

    def __repr__(self):
        return (f"PowerFlowSupervisor({self.params!r}, enabled={self.enabled}); "
                f"mu={self.mu!r}, gamma={self.gamma!r}, violations={self.violations}")

    def reset(self):
        """Return to ``a_mu = 1``, ``a_gamma = 0`` and zero violations."""
        self.a_mu = 1.0
        self.a_gamma = 0.0
        self.mu = self._mu_init
        self.gamma = 0.0
        self.violations = 0
        self.violated = False
        self.held = False
        self.held_ticks = 0
        self.held_violations = 0
        self.holds_cut = 0
        self._hold_left = 0
        self._hold_budget = float(self.hold_capacity_ticks)
        self.e_obs = 0.0
        self.grace_left = 0
        self.grace_e_out = 0.0
        self.grace_violations = 0
        self.grace_end = GRACE_NONE

    def restart(self, mu_rel=1.0, grace_ticks=0, grace_energy_j=math.inf):
        """A fresh start of the gain after a re-identification, at ``mu = mu_rel mu_init``.

        ``a_mu = mu_rel^(1 / b_mu)`` (so that Eq. 14 gives ``mu_init mu_rel``), ``a_gamma = 0``,
        ``E_obs = 0``. ``mu_rel`` in (0, 1]; 1 is the full restart at ``mu_init``. The counters
        (violations, holds) and the hold budget are kept: it is the same test. The compiled tick
        runs the same arithmetic (``controller.kernel.restart``).

        With ``grace_ticks > 0`` a grace starts (see the module docstring): ``E_out = 0``, and for
        the next ``grace_ticks`` ticks a violation does not lower ``a_mu`` while the gross outflow
        ``E_out = sum max(0, -P_in) dt <= grace_energy_j``. The compiled restart
        (``controller.kernel.restart``) does the same.

        Parameters
        ----------
        mu_rel : float, optional
            The restart gain as a share of ``mu_init``, in (0, 1]. Default 1.
        grace_ticks : int, optional
            Ticks of the grace, >= 0; 0 (default): none.
        grace_energy_j : float, optional
            The gross energy the transfer system may put out during the grace (its outflow, not
            offset by inflow) [J], finite and > 0 when
            ``grace_ticks > 0``.
        """
        r = float(mu_rel)
        if not 0.0 < r <= 1.0:
            raise ValueError(f"mu_rel must be in (0, 1], got {mu_rel!r}")
        n = int(grace_ticks)
        if n < 0:
            raise ValueError(f"grace_ticks must be >= 0, got {grace_ticks!r}")
        if n:
            if not (math.isfinite(grace_energy_j) and grace_energy_j > 0.0):
                raise ValueError(f"grace_energy_j must be finite and > 0 J, got {grace_energy_j!r}")
            if self._dt is None or not (math.isfinite(self._dt) and self._dt > 0.0):
                raise ValueError(f"dt must be finite and > 0 s for a grace, got {self._dt!r}")
            self._grace_e = float(grace_energy_j)
        self.grace_left = n
        self.grace_e_out = 0.0
        a = r ** (1.0 / self._b_mu)
        self.a_mu = a
        self.a_gamma = 0.0
        self.mu = self._mu_init * a ** self._b_mu
        self.gamma = 0.0
        self.e_obs = 0.0

    def hold(self, n_ticks):
        """Keep ``a_mu`` and ``a_gamma`` as they are for the next ``n_ticks`` ticks.

        For ticks right after a measurement the rig could not deliver (a lost
        or superseded HIL sample, a pacing overrun): the demand was held on the
        rig meanwhile, and the transient that follows is the link's, not the
        adaptation's. Violations during a hold are counted (``violations`` and
        ``held_violations``) and flagged (``violated``) but do not move the
        variables. A new hold extends a running one.

        Holds draw on a budget (a leaky bucket) so that supervision can never
        be switched off for long: it fills by ``hold_share_max`` per tick up
        to ``hold_capacity_ticks`` and every held tick takes 1 from it. When
        it runs dry the hold ends (``holds_cut`` counts those), so over any
        long stretch at most ``hold_share_max`` of the ticks are held, and no
        more than about ``hold_capacity_ticks / (1 - hold_share_max)`` in a
        row. With ``hold_capacity_ticks = 0`` (the default) nothing is held.

        Parameters
        ----------
        n_ticks : int
            Ticks to hold, >= 0.
        """
        n = int(n_ticks)
        if n < 0:
            raise ValueError(f"n_ticks must be >= 0, got {n_ticks!r}")
        if n > self._hold_left:
            self._hold_left = n

    def step(self, p_in):
        """One tick of Algorithm 1.

        Parameters
        ----------
        p_in : float
            Power inflow ``P_in`` into the transfer system in W (Eq. 12).

        Returns
        -------
        mu : float
            Adaptation gain in 1/s.
        gamma : float
            Regularization factor.
        """
        ev = False
        if self.energy_aware:
            self.e_obs = e = self._rho * self.e_obs + p_in * self._dt
            ev = not e >= self._e_lim          # NaN too
        grace = False
        if self.grace_left:                    # after a re-identification: the bounded grace
            self.grace_left -= 1
            e = self.grace_e_out
            if not p_in >= 0.0:                # gross outflow only (NaN too): inflow never pays for outflow
                self.grace_e_out = e = e - p_in * self._dt
            if e <= self._grace_e:
                grace = True
                if not self.grace_left:
                    self.grace_end = GRACE_TIME
            else:                              # the budget is spent (or NaN): Algorithm 1 from this tick
                self.grace_left = 0
                self.grace_end = GRACE_ENERGY
        if self.hold_capacity_ticks:
            b = self._hold_budget + self.hold_share_max
            self._hold_budget = b = b if b < self.hold_capacity_ticks else float(self.hold_capacity_ticks)
            if self._hold_left:
                if b >= 1.0:
                    self._hold_left -= 1
                    self._hold_budget = b - 1.0
                    self.held_ticks += 1
                    self.held = True
                    self.violated = v = ev or (not p_in > self._p_lim and p_in != self._p_lim)
                    if v:
                        self.violations += 1
                        self.held_violations += 1
                    if not self.enabled:
                        return self._mu_init, 0.0
                    return self.mu, self.gamma
                self._hold_left = 0
                self.holds_cut += 1
            self.held = False
        if p_in > self._p_lim and not ev:
            self.violated = False
            if not self.enabled:
                return self._mu_init, 0.0
            a = self.a_gamma - self._da_gamma_down
            self.a_gamma = a if a > 0.0 else 0.0
        elif p_in == self._p_lim and not ev:
            self.violated = False
            if not self.enabled:
                return self._mu_init, 0.0
        else:  # p_in < p_lim, or NaN, or E_obs < energy_limit_j
            self.violated = True
            self.violations += 1
            if not self.enabled:
                return self._mu_init, 0.0
            a = self.a_gamma + self._da_gamma_up
            self.a_gamma = a if a < 1.0 else 1.0
            if grace:
                self.grace_violations += 1
            else:
                a = self.a_mu - self._da_mu_down
                self.a_mu = a if a > 0.0 else 0.0
        self.gamma = self._gamma_max * self.a_gamma ** self._b_gamma
        self.mu = self._mu_init * self.a_mu ** self._b_mu
        return self.mu, self.gamma


class PowerMonitor:
    """Power and energy inflow into the transfer system (Eq. 12 and its integral).

    Parameters
    ----------
    dt : float
        Control period in s, > 0.

    Attributes
    ----------
    dt : float
    p_in : float
        Last power inflow ``lambda . g'`` in W.
    e_in : float
        Energy inflow in J, ``dt * sum_{j <= k} p_in[j]`` (rectangle rule,
        the current sample included).

    Notes
    -----
    ``P_in = f_b^VIR . y'^VIR + f_b^EXP . y'^EXP = lambda . g'`` (Eq. 12);
    ``E_in`` is its time integral (section 3).
    """

    def __init__(self, dt):
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be finite and > 0 s, got {dt!r}")
        self.dt = dt
        self.reset()

    def __repr__(self):
        return f"PowerMonitor(dt={self.dt!r}); p_in={self.p_in!r}, e_in={self.e_in!r}"

    def reset(self):
        """Zero ``p_in`` and ``e_in``."""
        self.p_in = 0.0
        self.e_in = 0.0

    def step(self, force, gap_rate):
        """Update with one tick's force and gap rate.

        Parameters
        ----------
        force : array_like or float
            Interface force ``lambda`` in N (on the experimental side),
            ``(n_iface,)``.
        gap_rate : array_like or float
            Gap rate ``g' = y_vir' - y_exp'`` in m/s, ``(n_iface,)``.

        Returns
        -------
        p_in : float
            Power inflow in W (Eq. 12).
        e_in : float
            Accumulated energy inflow in J.
        """
        if isinstance(force, np.ndarray) and isinstance(gap_rate, np.ndarray):
            if force.size == 1:
                p = force.item() * gap_rate.item()
            else:
                p = float(np.dot(force, gap_rate))
        elif isinstance(force, float) and isinstance(gap_rate, float):
            p = force * gap_rate
        else:  # mixed scalars / sequences
            p = float(np.sum(np.multiply(force, gap_rate)))
        self.p_in = p
        self.e_in += p * self.dt
        return p, self.e_in
