"""Online re-identification (controller.reidentify): the watcher's rule, the probe on top of a running
feedforward, and the fit against the exact response of a coupled two-input plant."""
from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from controller.identification import response_from_p_gu
from controller.reidentify import (DONE, FIT_DUE, PROBING, REFUSED, WATCHING, ReIdentifier, ReidentifyParams)
from tests.test_identification import discrete_response, mimo_plant

DT = 1e-4
OMEGA = 2 * math.pi * 25.0
PERIOD = 400                                    # ticks of 25 Hz at 10 kHz


def _params(**kw):
    p = dict(mu_thresh=0.5, gap_thresh_m=1e-3, after_s=0.05, amplitude_m=2e-3, settle_s=0.3, record_s=0.2,
             u_limit_m=0.025, max_attempts=1)
    p.update(kw)
    return ReidentifyParams(**p)


def _run(reid, n_ticks, mu=0.0, theta_amp=5e-3, dist=4e-3):
    """A coupled 2-DOF plant under a running harmonic feedforward and a harmonic disturbance of the gap.

    Returns the discrete plant (for its exact response) and the states seen.
    """
    A, B, C = mimo_plant()
    Ad, Bd, Cd, _, _ = scipy.signal.cont2discrete((A, B, C, 0 * C @ B), DT, method="zoh")
    x = np.zeros(A.shape[0])
    states = []
    for k in range(n_ticks):
        t = k * DT
        g = Cd @ x + dist * np.array([math.cos(OMEGA * t + 0.3), math.sin(OMEGA * t)])
        u = theta_amp * np.array([math.cos(OMEGA * t), -math.sin(OMEGA * t + 1.0)])   # the frozen feedforward
        reid.step(k, g, u, mu)
        states.append(reid.state)
        x = Ad @ x + Bd @ u
    return (Ad, Bd, Cd), np.array(states)


def test_watcher_probes_after_whole_periods_and_the_fit_matches_the_exact_response():
    reid = ReIdentifier(_params(), [OMEGA], 2, DT, PERIOD)
    assert reid.n_trigger == 2 * PERIOD                 # 0.05 s rounded up to whole periods
    (Ad, Bd, Cd), states = _run(reid, reid.n_trigger + reid.n_ticks + 10)
    assert np.all(states[:reid.n_trigger - 1] == WATCHING)
    assert reid.k0 == reid.n_trigger                    # the probe starts at the tick after the trigger
    assert np.all(states[reid.k0:reid.k0 + reid.n_ticks - 1] == PROBING)
    assert states[reid.k0 + reid.n_ticks - 1] == FIT_DUE and reid.notify
    P_now = np.eye(4)
    P, info = reid.finish(P_now)
    assert reid.state == DONE and reid.attempts == 1                # max_attempts = 1
    H = response_from_p_gu(P, 1, 2)[0]
    Hd = discrete_response(Ad, Bd, Cd, OMEGA, DT)
    assert abs(Hd[0, 1]) > 0.1 * abs(Hd[0, 0])                      # the plant really is coupled
    np.testing.assert_allclose(H, Hd, rtol=0, atol=2e-3 * np.abs(Hd).max())
    assert len(info["H_new"]) == 4 and len(info["H_old"]) == 4


def test_no_probe_while_mu_is_large_or_the_gap_is_small():
    for kw in ({"mu": 1.0}, {"dist": 1e-4, "theta_amp": 0.0}):
        reid = ReIdentifier(_params(), [OMEGA], 2, DT, PERIOD)
        _, states = _run(reid, 20 * PERIOD, **kw)
        assert np.all(states == WATCHING) and not reid.notify


def test_no_probe_that_could_pass_the_demand_limit():
    """A feedforward near the stroke is no state to probe a rig in: refused once, never probed."""
    reid = ReIdentifier(_params(u_limit_m=6e-3), [OMEGA], 2, DT, PERIOD)   # |u_ff| 5e-3 + 2e-3 > 6e-3
    _, states = _run(reid, 10 * PERIOD)
    assert states[-1] == REFUSED and not np.any(states == PROBING) and reid.notify


def test_a_record_with_lost_samples_is_fitted_or_refused():
    reid = ReIdentifier(_params(), [OMEGA], 2, DT, PERIOD)
    _run(reid, reid.n_trigger + reid.n_ticks)
    reid.rec[1, ::20] = np.nan                          # 5 % lost: fitted
    P, _ = reid.finish(np.eye(4))
    assert P is not None
    reid = ReIdentifier(_params(), [OMEGA], 2, DT, PERIOD)
    _run(reid, reid.n_trigger + reid.n_ticks)
    reid.rec[2, ::5] = np.nan                           # 20 % lost: not fitted
    P, info = reid.finish(np.eye(4))
    assert P is None and "segment 2" in info["reason"]


def test_bad_settings_are_refused():
    with pytest.raises(ValueError, match="record_s"):
        ReIdentifier(_params(record_s=1e-4), [OMEGA], 2, DT, PERIOD)
    with pytest.raises(ValueError, match="settle_s"):
        ReIdentifier(_params(settle_s=0.0), [OMEGA], 2, DT, PERIOD)
    with pytest.raises(ValueError, match="mu_restart_rel"):
        ReIdentifier(_params(mu_restart_rel=0.0), [OMEGA], 2, DT, PERIOD)
    with pytest.raises(ValueError, match="mu_restart_rel"):
        ReIdentifier(_params(mu_restart_rel=1.5), [OMEGA], 2, DT, PERIOD)


@pytest.mark.parametrize("r", [1.0, 0.1, 0.01])
def test_after_a_reidentification_algorithm1_restarts_at_its_share_of_mu_init(numerical_cfg, r):
    """``reidentify.mu_restart_rel`` from the configuration to the restart: the reference's and the kernel's.

    After a re-identification the supervisor restarts at ``mu = r mu_init`` (``a_mu = r^(1/b_mu)``,
    ``a_gamma = 0``, ``E_obs = 0``), its counters kept; the compiled restart gives the same bits.
    """
    from controller import kernel as K
    from runner.build import build_controller
    cfg = numerical_cfg("reidentify.enabled=true", f"reidentify.mu_restart_rel={r}",
                        "supervisor.energy_limit_j=-0.01")
    ctrl = build_controller(cfg, compiled=True)
    assert ctrl.ref.reid.params.mu_restart_rel == r
    ctrl.start_adaptation(np.eye(ctrl.basis.n_theta))
    ref, k = ctrl.ref, ctrl.kernel
    for p_in in (-5.0, -5.0, 1.0, float("nan")):          # some violations: a_mu < 1, a_gamma > 0, E_obs < 0
        ref.supervisor.step(p_in)
    k.s[K.S_A_MU], k.s[K.S_A_GAMMA] = ref.supervisor.a_mu, ref.supervisor.a_gamma
    k.s[K.S_SUP_MU], k.s[K.S_SUP_GAMMA], k.s[K.S_E_OBS] = ref.supervisor.mu, ref.supervisor.gamma, 7.0
    violations = ref.supervisor.violations
    assert violations == 3 and ref.supervisor.a_mu < 1.0
    ref._install(np.eye(ctrl.basis.n_theta))              # what a usable fit does
    K.restart(k)
    sup, mu_init, b_mu = ref.supervisor, cfg.adaptation.mu_init, cfg.supervisor.b_mu
    assert sup.mu == pytest.approx(r * mu_init, rel=1e-12) and sup.a_mu == r ** (1.0 / b_mu)
    assert sup.a_gamma == sup.gamma == sup.e_obs == 0.0 and sup.violations == violations
    if r == 1.0:
        assert sup.mu == mu_init and sup.a_mu == 1.0
    for idx, v in ((K.S_A_MU, sup.a_mu), (K.S_A_GAMMA, sup.a_gamma), (K.S_SUP_MU, sup.mu),
                   (K.S_SUP_GAMMA, sup.gamma), (K.S_E_OBS, sup.e_obs)):
        assert k.s[idx] == v                              # bit for bit
    assert k.f[K.F_RE_RESTART] == r


def test_a_restart_share_outside_0_1_is_a_config_error_naming_the_key(numerical_cfg):
    from testconfig import ConfigError
    for v in ("0", "-0.1", "1.5", "nan"):
        with pytest.raises(ConfigError, match=r"reidentify\.mu_restart_rel"):
            numerical_cfg("reidentify.enabled=true", f"reidentify.mu_restart_rel={v}")


# --------------------------------------------------------------------------- the grace after a restart
GRACE_SUP = dict(mu_init=100.0, b_mu=2.0, da_mu_down=0.01, da_gamma_up=0.01, da_gamma_down=0.001, gamma_max=1.0,
                 b_gamma=2.0, p_lim=-0.3)


def _sup(**kw):
    from controller.supervisor import PowerFlowSupervisor, SupervisorParams
    return PowerFlowSupervisor(SupervisorParams(**(GRACE_SUP | kw)), dt=1e-3)


def test_without_a_grace_the_first_violation_after_a_restart_lowers_a_mu():
    sup = _sup()
    sup.restart(0.01)                                    # grace_ticks = 0: Algorithm 1 as ever
    a0 = sup.a_mu
    sup.step(-1.0)
    assert sup.a_mu == a0 - GRACE_SUP["da_mu_down"] and sup.grace_end == 0 and sup.grace_violations == 0


def test_a_grace_that_runs_out_of_energy_hands_back_to_algorithm1_that_tick():
    """P_in = -1 W at dt = 1 ms: E_out grows by 1 mJ a tick; a 50.5 mJ budget holds a_mu for 50 ticks."""
    from controller.supervisor import GRACE_ENERGY
    sup = _sup()
    sup.restart(0.01, grace_ticks=1000, grace_energy_j=0.0505)
    a0 = sup.a_mu
    seen = []
    for j in range(60):
        sup.step(-1.0)
        seen.append((sup.a_mu, sup.grace_end, sup.violated))
    assert all(v for _, _, v in seen) and sup.violations == 60           # every tick is counted as a violation
    assert all(a == a0 and e == 0 for a, e, _ in seen[:50])             # E_out <= 50 mJ: a_mu kept
    assert seen[50][1] == GRACE_ENERGY and seen[50][0] == pytest.approx(a0 - GRACE_SUP["da_mu_down"])
    assert sup.grace_left == 0 and sup.grace_violations == 50
    assert sup.a_gamma == pytest.approx(min(1.0, 60 * GRACE_SUP["da_gamma_up"]))   # gamma rises as ever
    assert sup.mu < 0.01 * GRACE_SUP["mu_init"]


def test_a_grace_that_runs_its_time_and_a_nan_that_ends_one():
    from controller.supervisor import GRACE_ENERGY, GRACE_TIME
    sup = _sup()
    sup.restart(0.01, grace_ticks=40, grace_energy_j=0.05)
    a0 = sup.a_mu
    for j in range(40):                                  # -0.5 W: 20 mJ in 40 ticks, within the budget
        sup.step(-0.5)
        assert sup.a_mu == a0 and sup.grace_end == (GRACE_TIME if j == 39 else 0)
    sup.step(-0.5)                                       # the grace is over: the violation lowers a_mu
    assert sup.a_mu == pytest.approx(a0 - GRACE_SUP["da_mu_down"]) and sup.grace_violations == 40
    sup.restart(0.01, grace_ticks=40, grace_energy_j=0.05)
    sup.grace_end = 0
    sup.step(float("nan"))                               # a broken signal ends the grace (fail safe)
    assert sup.grace_end == GRACE_ENERGY and sup.a_mu == pytest.approx(a0 - GRACE_SUP["da_mu_down"])


def test_inflow_during_the_grace_never_pays_for_outflow():
    """The budget counts the gross outflow, integral max(0, -P_in) dt: alternating -1 W and +1 W
    (net ~0, which a net E_out = -integral P_in dt would let run the whole grace) spends the
    50.5 mJ budget in the 51st outflow tick."""
    from controller.supervisor import GRACE_ENERGY
    sup = _sup()
    sup.restart(0.01, grace_ticks=1000, grace_energy_j=0.0505)
    a0 = sup.a_mu
    net = 0.0
    for j in range(100):
        p = -1.0 if j % 2 == 0 else 1.0
        sup.step(p)
        net -= p * 1e-3
        assert sup.a_mu == a0 and sup.grace_end == 0
        assert sup.grace_e_out == pytest.approx(1e-3 * (j // 2 + 1))   # inflow ticks leave it as it was
    assert abs(net) <= 1e-3 + 1e-15                      # the net integral would still be within 1 mJ
    sup.step(-1.0)                                       # the 51st outflow tick: the budget is spent
    assert sup.grace_end == GRACE_ENERGY and sup.grace_left == 0
    assert sup.a_mu == pytest.approx(a0 - GRACE_SUP["da_mu_down"])


def test_an_inflow_first_buys_the_grace_no_outflow():
    """The safety gap of the net budget (spring x1.6 restarted at mu_init: energy flowed in while
    theta built up, and the net E_out never reached the budget): 1 J taken in at the start of the
    grace must not let more than grace_energy_j out after it."""
    from controller.supervisor import GRACE_ENERGY
    sup = _sup()
    sup.restart(0.01, grace_ticks=1000, grace_energy_j=0.0505)
    a0 = sup.a_mu
    for _ in range(100):                                 # +10 W for 100 ms: 1 J in, no violation
        sup.step(10.0)
    assert sup.grace_e_out == 0.0 and sup.a_mu == a0
    ended = None
    for j in range(200):                                 # then -1 W: 1 mJ out a tick
        sup.step(-1.0)
        if sup.grace_end and ended is None:
            ended = j
    assert ended == 50                                   # net, it would have run to the end of the grace
    assert sup.grace_end == GRACE_ENERGY and sup.grace_violations == 50
    assert sup.a_mu == 0.0 and sup.mu == 0.0             # Algorithm 1 acted on the violations after it


def test_bad_grace_settings_are_refused():
    with pytest.raises(ValueError, match="grace_s"):
        ReIdentifier(_params(grace_s=-1.0), [OMEGA], 2, DT, PERIOD)
    with pytest.raises(ValueError, match="grace_energy_j"):
        ReIdentifier(_params(grace_energy_j=0.0), [OMEGA], 2, DT, PERIOD)
    with pytest.raises(ValueError, match="grace_energy_j"):
        ReIdentifier(_params(grace_energy_j=math.inf), [OMEGA], 2, DT, PERIOD)
    with pytest.raises(ValueError, match="grace_energy_j"):
        _sup().restart(0.1, grace_ticks=10, grace_energy_j=-1.0)
    assert ReIdentifier(_params(grace_s=0.05), [OMEGA], 2, DT, PERIOD).n_grace == 500


@pytest.mark.parametrize("key, value", [("grace_s", "-1"), ("grace_s", "nan"), ("grace_s", "inf"),
                                        ("grace_energy_j", "0"), ("grace_energy_j", "-0.1"),
                                        ("grace_energy_j", "inf"), ("grace_energy_j", "nan")])
def test_a_bad_grace_is_a_config_error_naming_the_key(numerical_cfg, key, value):
    from testconfig import ConfigError
    with pytest.raises(ConfigError, match=rf"reidentify\.{key}"):
        numerical_cfg("reidentify.enabled=true", f"reidentify.{key}={value}")


@pytest.mark.slow
def test_on_the_rig_the_grace_lets_a_changed_test_synchronize_and_its_budget_hands_back_safely(tmp_path):
    """drive.kp_pos 190 -> 60 at t = 4 s on the rig of section 5 (experiments/robustness.py's change study).

    Re-identified, restarted at the default 0.01 mu_init: without a grace Algorithm 1 takes mu to 0
    within tens of ms and the gap stays ~50 % of y_amp^VIR; with the default grace (2 s, 0.2 J) the
    filter closes it (< 5 %), the grace running its time; with a budget too small for the transient
    (0.05 J) the grace runs out of energy and the supervisor takes over, safely.
    """
    import tomllib
    import experiments.robustness as R
    from runlog import read_json_channel
    from runner.loop import run_hybrid_test
    from runner.metrics import outcome
    from runner.sweep import point_config
    from testconfig.load import apply_overrides
    from testconfig.schema import Reidentify
    from tests.conftest import ROOT
    rig = tomllib.loads((ROOT / "configs" / "validation.toml").read_text())
    apply_overrides(rig, R.CASE_10HZ)
    sw = R.studies(False, rig, {}, R._p_gu(rig), None, 1)["change"]
    d = Reidentify.__dataclass_fields__
    assert (d["grace_s"].default, d["grace_energy_j"].default) == (2.0, 0.2)
    got = {}
    for name, grace in (("none", {"reidentify.grace_s": 0.0}), ("default", {}),
                        ("tight", {"reidentify.grace_energy_j": 0.05})):
        vals = {"rig.events[0].target": "drive.kp_pos", "rig.events[0].value": 60.0, "reidentify.enabled": True,
                "supervisor.enabled": True, "reidentify.mu_restart_rel": Reidentify().mu_restart_rel} | grace
        res = run_hybrid_test(point_config(sw, vals, name), tmp_path / name)
        ev = [m.get("data", m) for _, m in read_json_channel(res.log_path, "/events") if m["kind"] == "reidentify"]
        got[name] = (outcome(res.stop_reason, res.metrics), res.metrics["final_gap_rel"], res.metrics["final_mu"],
                     [e.get("by") for e in ev if e.get("state") == "grace ended"])
        assert res.metrics["reidentifications"] == 1, name
    assert got["none"][0] == "stable" and got["none"][1] > 0.3 and got["none"][2] == 0.0, got
    assert got["default"][0] == "synchronized" and got["default"][1] < 0.05 and got["default"][3] == ["time"], got
    assert got["tight"][0] == "stable" and got["tight"][3] == ["energy"] and got["tight"][2] == 0.0, got
