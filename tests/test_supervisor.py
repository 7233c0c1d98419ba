import math

import numpy as np
import pytest

from controller.supervisor import PowerFlowSupervisor, PowerMonitor, SupervisorParams

TABLE2 = dict(mu_init=10.0, b_mu=10.0, da_mu_down=0.001, da_gamma_up=0.01,
              da_gamma_down=0.001, gamma_max=1.0, b_gamma=2.0, p_lim=-1.0)


def reference_algorithm1(p, seq):
    """Straightforward transcription of Algorithm 1 (p: dict of parameters)."""
    a_gamma, a_mu = 0.0, 1.0
    out = []
    for P_in in seq:
        if P_in < p["p_lim"] or math.isnan(P_in):
            a_gamma = min(a_gamma + p["da_gamma_up"], 1.0)
            a_mu = max(a_mu - p["da_mu_down"], 0.0)
        if P_in > p["p_lim"]:
            a_gamma = max(a_gamma - p["da_gamma_down"], 0.0)
        gamma = p["gamma_max"] * a_gamma ** p["b_gamma"]
        mu = p["mu_init"] * a_mu ** p["b_mu"]
        out.append((a_mu, a_gamma, mu, gamma))
    return out


def check_against_reference(params, seq):
    sup = PowerFlowSupervisor(SupervisorParams(**params))
    ref = reference_algorithm1(params, seq)
    viol = 0
    for P_in, (a_mu, a_gamma, mu, gamma) in zip(seq, ref):
        got = sup.step(P_in)
        is_viol = P_in < params["p_lim"] or math.isnan(P_in)
        viol += is_viol
        assert sup.violated == is_viol
        assert sup.violations == viol
        assert sup.a_mu == pytest.approx(a_mu, abs=1e-12)
        assert sup.a_gamma == pytest.approx(a_gamma, abs=1e-12)
        assert got == (sup.mu, sup.gamma)
        assert got[0] == pytest.approx(mu, rel=1e-9, abs=1e-300)
        assert got[1] == pytest.approx(gamma, rel=1e-9, abs=1e-300)
        assert type(got[0]) is float and type(got[1]) is float
    return sup


def test_initial_state():
    sup = PowerFlowSupervisor(SupervisorParams(**TABLE2))
    assert (sup.a_mu, sup.a_gamma, sup.mu, sup.gamma) == (1.0, 0.0, 10.0, 0.0)
    assert sup.violations == 0 and sup.violated is False


def test_scripted_violation_recovery_equality():
    params = dict(TABLE2, da_mu_down=0.1, da_gamma_up=0.3, da_gamma_down=0.2, b_mu=2.0)
    seq = ([-5.0] * 3          # violations: a_gamma 0.3, 0.6, 0.9; a_mu 0.9, 0.8, 0.7
           + [-1.0] * 2        # equality: nothing changes
           + [0.5] * 2         # passive: a_gamma falls by 0.2 per tick
           + [-1.0000001]      # just below the limit: violation
           + [-0.9999999] * 6)  # just above: a_gamma back to 0 and saturates there
    sup = check_against_reference(params, seq)
    assert sup.violations == 4
    assert sup.a_gamma == 0.0
    assert sup.a_mu == pytest.approx(0.6)
    assert sup.mu == pytest.approx(10.0 * 0.6 ** 2)
    # hand values of the first three ticks
    sup.reset()
    assert sup.step(-5.0) == pytest.approx((10.0 * 0.9 ** 2, 1.0 * 0.3 ** 2))
    assert sup.step(-5.0) == pytest.approx((10.0 * 0.8 ** 2, 1.0 * 0.6 ** 2))
    assert sup.step(-1.0) == pytest.approx((10.0 * 0.8 ** 2, 1.0 * 0.6 ** 2))


def test_saturation_at_bounds():
    params = dict(TABLE2, da_mu_down=0.3, da_gamma_up=0.4, da_gamma_down=1.0)
    sup = check_against_reference(params, [-2.0] * 6)
    assert sup.a_mu == 0.0 and sup.mu == 0.0
    assert sup.a_gamma == 1.0 and sup.gamma == params["gamma_max"]
    sup = check_against_reference(params, [-2.0] * 6 + [3.0, 3.0])
    assert sup.a_gamma == 0.0 and sup.gamma == 0.0
    assert sup.mu == 0.0  # a_mu never recovers


def test_nan_counts_as_violation():
    sup = check_against_reference(dict(TABLE2), [0.0, float("nan"), 0.0, float("nan")])
    assert sup.violations == 2
    assert sup.a_mu == pytest.approx(0.998)


@pytest.mark.parametrize("seed", range(5))
def test_random_sequences_against_reference_and_bounds(seed):
    rng = np.random.default_rng(seed)
    params = dict(
        mu_init=float(rng.uniform(0.1, 100.0)), b_mu=float(rng.uniform(0.5, 10.0)),
        da_mu_down=float(rng.uniform(0.0, 0.05)), da_gamma_up=float(rng.uniform(0.0, 0.3)),
        da_gamma_down=float(rng.uniform(0.0, 0.3)), gamma_max=float(rng.uniform(0.0, 5.0)),
        b_gamma=float(rng.uniform(1.0, 4.0)), p_lim=float(-rng.uniform(0.01, 3.0)))
    seq = rng.normal(loc=params["p_lim"], scale=2.0, size=400)
    seq[rng.integers(0, 400, size=20)] = params["p_lim"]  # exact equality sprinkled in
    sup = check_against_reference(params, seq.tolist())
    sup.reset()
    lambda_max, dt = float(rng.uniform(0.01, 10.0)), 1e-4
    prev_mu = sup.mu
    for P_in in seq.tolist():
        mu, gamma = sup.step(P_in)
        assert 0.0 <= mu <= params["mu_init"]
        assert 0.0 <= gamma <= params["gamma_max"]
        assert mu <= prev_mu  # a_mu never increases
        prev_mu = mu
        mu_bar = dt * mu / (lambda_max + gamma)
        nu = 1.0 - mu_bar * gamma
        assert 1.0 - mu_bar * params["gamma_max"] <= nu <= 1.0


def test_disabled_only_counts():
    sup = PowerFlowSupervisor(SupervisorParams(**TABLE2), enabled=False)
    seq = [-5.0, -5.0, 0.0, -1.0, float("nan"), -3.0]
    for P_in in seq:
        assert sup.step(P_in) == (10.0, 0.0)
    assert sup.violations == 4 and sup.violated is True
    assert (sup.a_mu, sup.a_gamma, sup.mu, sup.gamma) == (1.0, 0.0, 10.0, 0.0)
    sup.reset()
    assert sup.violations == 0 and sup.violated is False


def test_reset():
    sup = PowerFlowSupervisor(SupervisorParams(**TABLE2))
    for _ in range(10):
        sup.step(-3.0)
    assert sup.mu < 10.0
    sup.reset()
    assert (sup.a_mu, sup.a_gamma, sup.mu, sup.gamma, sup.violations) == (1.0, 0.0, 10.0, 0.0, 0)


def test_params_are_floats_and_frozen():
    p = SupervisorParams(**dict(TABLE2, mu_init=np.float64(3), b_mu=2))
    assert type(p.mu_init) is float and type(p.b_mu) is float
    with pytest.raises(Exception):
        p.mu_init = 2.0


@pytest.mark.parametrize("key,value", [
    ("mu_init", 0.0), ("mu_init", -1.0), ("b_mu", 0.0), ("da_mu_down", -0.1),
    ("da_mu_down", 1.5), ("da_gamma_up", 2.0), ("da_gamma_down", -1e-9),
    ("gamma_max", -0.5), ("b_gamma", 0.9), ("p_lim", 0.0), ("p_lim", 1.0),
    ("p_lim", float("nan")), ("mu_init", float("inf")), ("gamma_max", "abc"),
    ("b_mu", True),
])
def test_params_validation_names_field_and_value(key, value):
    with pytest.raises(ValueError) as exc:
        SupervisorParams(**dict(TABLE2, **{key: value}))
    msg = str(exc.value)
    assert key in msg
    assert repr(value) in msg or repr(float(value) if not isinstance(value, str) else value) in msg


def test_supervisor_rejects_non_params():
    with pytest.raises(ValueError, match="params"):
        PowerFlowSupervisor(dict(TABLE2))


def test_power_monitor():
    dt = 1e-3
    pm = PowerMonitor(dt)
    rng = np.random.default_rng(0)
    f = rng.normal(size=(50, 2))
    v = rng.normal(size=(50, 2))
    e = 0.0
    for k in range(50):
        p, e_in = pm.step(f[k], v[k])
        assert type(p) is float
        assert p == pytest.approx(f[k] @ v[k], rel=1e-14)
        e += p * dt
        assert e_in == pytest.approx(e, rel=1e-12)
        assert (pm.p_in, pm.e_in) == (p, e_in)
    assert pm.step(2.0, -3.0)[0] == -6.0
    assert pm.step(np.array([2.0]), np.array([0.5]))[0] == 1.0
    assert pm.step(np.array([2.0]), 0.25)[0] == 0.5
    assert pm.step([1.0, 2.0], np.array([3.0, 4.0]))[0] == 11.0
    assert pm.step(np.float64(2.0), 3)[0] == 6.0
    pm.reset()
    assert (pm.p_in, pm.e_in) == (0.0, 0.0)
    with pytest.raises(ValueError, match="dt"):
        PowerMonitor(0.0)


# -- hold (after a glitch of the link) ---------------------------------------------------
def test_hold_keeps_the_variables_and_counts_what_it_held():
    sup = PowerFlowSupervisor(SupervisorParams(**TABLE2), hold_capacity_ticks=100)
    sup.step(-5.0)                                    # one violation acted upon
    a_mu, a_gamma = sup.a_mu, sup.a_gamma
    sup.hold(3)
    for _ in range(3):
        assert sup.step(-5.0) == (sup.mu, sup.gamma)
        assert sup.held and sup.violated
        assert (sup.a_mu, sup.a_gamma) == (a_mu, a_gamma)
    assert sup.held_ticks == 3 and sup.held_violations == 3 and sup.violations == 4
    sup.step(-5.0)                                    # the hold is over: Algorithm 1 acts again
    assert not sup.held and sup.a_mu < a_mu and sup.a_gamma > a_gamma
    sup.hold(2)
    sup.step(0.5)                                     # a passive tick in a hold: no decay of a_gamma either
    assert sup.held and not sup.violated and sup.a_gamma == pytest.approx(a_gamma + TABLE2["da_gamma_up"])


def test_hold_is_a_no_op_without_a_budget_and_the_paper_algorithm_is_unchanged():
    sup = PowerFlowSupervisor(SupervisorParams(**TABLE2))        # hold_capacity_ticks = 0
    sup.hold(50)
    sup.step(-5.0)
    assert not sup.held and sup.held_ticks == 0 and sup.a_mu < 1.0
    rng = np.random.default_rng(4)
    seq = list(rng.normal(-0.8, 0.5, 3000))
    check_against_reference(TABLE2, seq)              # with the default arguments: Algorithm 1 exactly


def test_the_hold_budget_bounds_the_share_and_the_length_of_holds():
    share, cap = 0.25, 40
    sup = PowerFlowSupervisor(SupervisorParams(**TABLE2), hold_share_max=share, hold_capacity_ticks=cap)
    sup.hold(10**6)                                   # one endless hold: cut when the budget is spent
    run = 0
    while sup.step(-5.0) and sup.held:
        run += 1
    assert cap <= run <= cap / (1 - share) + 1 and sup.holds_cut == 1
    sup.reset()
    n = 20000
    for _ in range(n):                                # a hold asked for on every tick
        sup.hold(20)
        sup.step(-5.0)
    assert sup.held_ticks <= share * n + cap
    assert sup.held_ticks >= share * n - 1
    assert sup.a_mu == 0.0                            # the unheld violations still drove mu down


@pytest.mark.parametrize("kw, match", [({"hold_share_max": 1.0}, "hold_share_max"),
                                       ({"hold_share_max": -0.1}, "hold_share_max"),
                                       ({"hold_capacity_ticks": -1}, "hold_capacity_ticks")])
def test_hold_arguments_are_checked(kw, match):
    with pytest.raises(ValueError, match=match):
        PowerFlowSupervisor(SupervisorParams(**TABLE2), **kw)
    with pytest.raises(ValueError, match="n_ticks"):
        PowerFlowSupervisor(SupervisorParams(**TABLE2), hold_capacity_ticks=5).hold(-1)


def test_energy_aware_test_catches_a_slow_outflow_at_the_closed_form_time():
    """A steady outflow above P_lim never trips Algorithm 1; the leaky energy test trips it when
    E_obs = -P tau (1 - rho^k) ... crosses energy_limit_j, at tick ceil(ln(1 - E_lim/(P tau')) / ln rho)."""
    dt, tau, e_lim, p = 1e-3, 1.0, -0.2, -0.5          # P_lim = -1: the outflow is "allowed" by Algorithm 1
    plain = PowerFlowSupervisor(SupervisorParams(**TABLE2), dt=dt)
    aware = PowerFlowSupervisor(SupervisorParams(**TABLE2, energy_limit_j=e_lim, energy_leak_s=tau), dt=dt)
    assert not plain.energy_aware and aware.energy_aware
    rho = math.exp(-dt / tau)
    first = None
    for k in range(2000):
        plain.step(p)
        aware.step(p)
        if aware.violated and first is None:
            first = k
    assert plain.violations == 0 and plain.mu == TABLE2["mu_init"] and plain.e_obs == 0.0
    # E_obs[k] = p dt (1 - rho^(k+1)) / (1 - rho) < e_lim  <=>  rho^(k+1) < 1 - e_lim (1 - rho) / (p dt)
    k_closed = math.ceil(math.log(1 - e_lim * (1 - rho) / (p * dt)) / math.log(rho)) - 1
    assert first == k_closed
    assert aware.violations == 2000 - k_closed and aware.mu < TABLE2["mu_init"]
    assert aware.e_obs == pytest.approx(p * dt * (1 - rho ** 2000) / (1 - rho), rel=1e-9)


def test_energy_aware_test_forgets_a_short_burst():
    """A burst below P_lim is Algorithm 1's violations only; its energy leaks away and no energy violation follows."""
    dt = 1e-3
    sup = PowerFlowSupervisor(SupervisorParams(**TABLE2, energy_limit_j=-0.2, energy_leak_s=0.5), dt=dt)
    for _ in range(50):                # 50 ms at -3 W: 0.15 J out, less than the limit
        sup.step(-3.0)
    assert sup.violations == 50 and sup.e_obs > -0.2
    for _ in range(3000):
        sup.step(0.0)
    assert sup.violations == 50 and abs(sup.e_obs) < 0.15 * math.exp(-5)
    sup.restart()
    assert sup.a_mu == 1.0 and sup.a_gamma == 0.0 and sup.e_obs == 0.0 and sup.violations == 50


def test_energy_aware_test_needs_the_control_period():
    with pytest.raises(ValueError, match="dt"):
        PowerFlowSupervisor(SupervisorParams(**TABLE2, energy_limit_j=-0.1))
