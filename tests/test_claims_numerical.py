"""The paper's claims on the numerical case (section 4, Tables 1-2, Figs. 5-6).

Each test runs the simulated hybrid test (MuJoCo plant, identified P_gu)
and fails if the physics, the LMS or the supervisor breaks.
"""
from __future__ import annotations

import numpy as np
import pytest

from controller.identification import fit_harmonics
from runner.loop import build_controller, make_rig, run_hybrid_test
from rig.driver import Command

pytestmark = pytest.mark.slow

Y_AMP_REF = 1.0159e-3   # m, the monolithic reference system's amplitude (controller.reference)


def _trace(cfg, p_gu, seconds):
    """Run the loop without a log and keep mu, nu, p_in and |gap| per tick."""
    ctrl = build_controller(cfg)
    rig = make_rig(cfg)
    rig.configure()
    rig.activate()
    ctrl.start_adaptation(p_gu)
    cmd = Command(position_demand=np.zeros(1))
    n = int(round(seconds / cfg.run.dt))
    out = {k: np.empty(n) for k in ("mu", "nu", "p_in", "gap", "a_gamma", "sgap")}
    for i in range(n):
        m = rig.read()
        cmd.position_demand[:] = ctrl.step(m.position, m.force)
        rig.write(cmd)
        out["mu"][i], out["nu"][i], out["p_in"][i] = ctrl.mu, ctrl.nu, ctrl.p_in
        out["gap"][i], out["a_gamma"][i] = abs(ctrl.gap[0]), ctrl.supervisor.a_gamma
        out["sgap"][i] = ctrl.gap[0]
        assert abs(ctrl.gap[0]) < 0.05, f"gap diverged at t = {m.t:.3f} s"
    rig.close()
    return out


def test_unsupervised_mu10_diverges(numerical_cfg, numerical_p_gu):
    cfg = numerical_cfg("supervisor.enabled=false", "run.duration_s=20")
    res = run_hybrid_test(cfg, None, p_gu=numerical_p_gu)
    assert res.stop_reason == "diverged", res.metrics
    assert res.t_end < 20.0


def test_unsupervised_small_gains_are_stable(numerical_cfg, numerical_p_gu):
    """The instability is the gain's: mu = 1 converges with the same P_gu."""
    cfg = numerical_cfg("supervisor.enabled=false", "adaptation.mu_init=1", "run.duration_s=12")
    res = run_hybrid_test(cfg, None, p_gu=numerical_p_gu)
    assert res.stop_reason == "completed"
    assert res.metrics["final_gap_m"] < 0.3 * res.metrics["peak_gap_m"]


@pytest.fixture(scope="module")
def supervised(numerical_cfg, numerical_p_gu):
    cfg = numerical_cfg()
    return cfg, _trace(cfg, numerical_p_gu, 14.0)


def test_supervised_mu10_stays_bounded_and_synchronizes(supervised):
    cfg, tr = supervised
    dt = cfg.run.dt
    gap = tr["gap"]
    # bounded: the gap never leaves 15 y_amp^REF (y_amp^REF is about 1e-3 m) ...
    assert gap.max() < 0.015
    # ... and the adaptation goes on after the stabilization: the gap's component at the
    # excitation frequency, which the filter acts on, falls to a small part of its peak
    win = int(0.2 / dt)                                    # 10 periods of 50 Hz
    t = np.arange(len(gap)) * dt
    amp = [abs(fit_harmonics(t[i:i + win], tr["sgap"][i:i + win], [2 * np.pi * 50])[0])
           for i in range(0, len(gap) - win + 1, win)]
    assert amp[-1] < 0.1 * max(amp)
    assert amp[-1] < 0.1 * Y_AMP_REF


def test_supervised_mu_settles_inside_the_open_interval(supervised):
    cfg, tr = supervised
    mu_init = cfg.adaptation.mu_init
    n_last = int(2.0 / cfg.run.dt)
    final = tr["mu"][-n_last:]
    assert 0.0 < final.min() and final.max() < mu_init
    assert np.ptp(final) == 0.0          # settled: no violation in the last 2 s
    assert tr["mu"].min() >= 0 and tr["mu"].max() <= mu_init


def test_supervised_power_returns_above_p_lim(supervised):
    cfg, tr = supervised
    p_lim = cfg.supervisor.p_lim
    n_last = int(2.0 / cfg.run.dt)
    assert tr["p_in"].min() < p_lim                 # the supervisor had something to do
    assert tr["p_in"][-n_last:].min() > p_lim       # and restored the passivity constraint


def test_leakage_stays_in_its_bounds(supervised):
    cfg, tr = supervised
    # nu = 1 - mu_bar gamma with mu_bar = dt mu / (lambda_max + gamma) <= dt mu_init / gamma
    nu = tr["nu"]
    assert nu.max() <= 1.0
    assert nu.min() >= 1.0 - cfg.run.dt * cfg.adaptation.mu_init
    assert nu.min() < 1.0                            # the leakage did act


def _time_to(x, level, dt):
    idx = np.nonzero(x <= level)[0]
    return idx[0] * dt if idx.size else np.inf


def test_larger_mu_step_makes_mu_fall_faster_and_end_lower(numerical_cfg, numerical_p_gu):
    """Fig. 5, top: Delta_down a_mu = 0.0005 vs 0.005 (the extremes of our sweep)."""
    dt = 1e-4
    tr = {d: _trace(numerical_cfg(f"supervisor.da_mu_down={d}"), numerical_p_gu, 9.0)
          for d in (0.0005, 0.005)}
    slow, fast = tr[0.0005], tr[0.005]
    assert _time_to(fast["mu"], 5.0, dt) < _time_to(slow["mu"], 5.0, dt)
    assert fast["mu"][-1] < slow["mu"][-1]


def test_larger_gamma_step_makes_nu_drop_lower(numerical_cfg, numerical_p_gu):
    """Fig. 5, middle: Delta_up a_gamma = 0.001 vs 0.1."""
    tr = {d: _trace(numerical_cfg(f"supervisor.da_gamma_up={d}"), numerical_p_gu, 6.0)
          for d in (0.001, 0.1)}
    assert tr[0.1]["nu"].min() < tr[0.001]["nu"].min()
    assert tr[0.1]["a_gamma"].max() > tr[0.001]["a_gamma"].max()
