"""The compiled tick is the implementation; the readable reference is what it is held to.

Trajectories of the compiled loop (controller, simulated rig, the loop that
composes them) against the reference (the component classes, SimRig, the
loop in Python), to 1e-12 relative: the numerical case, the rig of section 5
with its noisy sensors and scenario events, a multi-DOF controller, skips
and glitch holds. ``RTHT_NO_JIT=1`` runs the reference; a numba failure is
one line.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from controller.compiled import CompiledController
from controller.hybrid import HybridController
from rig.driver import Command
from rig.sim.compiled import CompiledSimRig
from rig.sim.rig import SimRig
from runlog import read_ticks
from runner.build import build_controller, make_rig
from runner.loop import run_hybrid_test
from testconfig import load_config
from tests.conftest import ROOT

REL = 1e-12
#: fields that are the machine's, not the trajectory's
TIMING = ("lateness", "compute_time")


def _close(a: np.ndarray, b: np.ndarray) -> float:
    """The largest difference of two trajectories relative to their size: max |a - b| / max |a| (0 if both 0)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    if not a.size:
        return 0.0
    scale = max(float(np.max(np.abs(a))), float(np.max(np.abs(b))))
    d = float(np.max(np.abs(a - b)))
    return d / scale if scale > 0 else d


def _same_logs(pa, pb) -> dict[str, float]:
    a, b = read_ticks(pa), read_ticks(pb)
    assert set(a) == set(b) and len(a["t"]) == len(b["t"]) > 0
    return {k: _close(a[k], b[k]) for k in a if k not in TIMING}


def _same_metrics(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        if a[k] is None or b[k] is None:
            assert a[k] is b[k] is None, k
        else:
            assert _close(a[k], b[k]) <= REL, (k, a[k], b[k])


def _pair(cfg, tmp_path, **kw):
    ref = run_hybrid_test(cfg, tmp_path / "ref", compiled=False, **kw)
    imp = run_hybrid_test(cfg, tmp_path / "imp", compiled=True, **kw)
    assert ref.stop_reason == imp.stop_reason and ref.ticks == imp.ticks, (ref.message, imp.message)
    return ref, imp


def test_the_runner_builds_the_compiled_tick_by_default(numerical_cfg):
    cfg = numerical_cfg()
    assert isinstance(build_controller(cfg), CompiledController)
    assert isinstance(make_rig(cfg), CompiledSimRig)
    assert type(build_controller(cfg, compiled=False)) is HybridController
    assert type(make_rig(cfg, compiled=False)) is SimRig


def test_numerical_case_identification_and_adaptation(numerical_cfg, tmp_path):
    cfg = numerical_cfg("identification.settle_s=1", "identification.record_s=0.5", "run.duration_s=1.5",
                        "run.name=nc")
    ref, imp = _pair(cfg, tmp_path)
    diffs = _same_logs(ref.log_path, imp.log_path)
    assert max(diffs.values()) <= REL, diffs
    np.testing.assert_allclose(imp.p_gu, ref.p_gu, rtol=REL, atol=0)
    _same_metrics(imp.metrics, ref.metrics)


def _validation_cfg(*extra):
    from experiments import validation as val
    base = tomllib.loads(val.BASE_CONFIG.read_text())
    return load_config(base=base, overrides=[*val.case_overrides(val.CASES[0]), "identification.settle_s=0.5",
                                            "identification.record_s=0.5", "run.duration_s=1.0", *extra])


def test_the_rig_of_section_5_with_noise_and_scenario_events(tmp_path):
    """Cascaded drive, LuGre friction, noisy and delayed sensors, and a change of the rig mid-run."""
    events = ('rig.events=[{t_s=1.2, target="sensor.force.delay_s", value=3e-4}, '
              '{t_s=1.5, target="drive.kp_pos", value=150.0}, {t_s=1.8, target="sensor.force.noise_std", value=0.05}, '
              '{t_s=2.0, target="tendon.spring_left.stiffness", value=900.0}]')
    cfg = _validation_cfg(events, "run.name=rig")
    assert cfg.rig.sensors.force.noise_std > 0 and cfg.rig.drive == "cascaded"
    ref, imp = _pair(cfg, tmp_path)
    diffs = _same_logs(ref.log_path, imp.log_path)
    assert max(diffs.values()) <= REL, diffs
    _same_metrics(imp.metrics, ref.metrics)
    from runlog import read_json_channel
    ea = [(m["kind"], m["message"]) for _, m in read_json_channel(ref.log_path, "/events")]
    eb = [(m["kind"], m["message"]) for _, m in read_json_channel(imp.log_path, "/events")]
    assert ea == eb and sum(k == "scenario" for k, _ in ea) == 4


def test_an_interlock_and_a_divergence_stop_alike(numerical_cfg, numerical_p_gu, tmp_path):
    for extra, why in ((("safety.energy_out_j=0.005",), "safety"), (("run.divergence_gap_m=0.004",), "diverged")):
        cfg = numerical_cfg("supervisor.enabled=false", "run.duration_s=6", f"run.name={why}", *extra)
        ref, imp = _pair(cfg, tmp_path, p_gu=numerical_p_gu)
        assert imp.stop_reason == why and imp.message == ref.message
        assert max(_same_logs(ref.log_path, imp.log_path).values()) <= REL


def test_the_rig_step_alone_equals_simrig_with_its_own_interlock():
    """Tick by tick, a demand that runs the rig into its own force limit: same trip, same ramp."""
    cfg = _validation_cfg("rig.limits.force_n=15.0")
    a, b = SimRig(cfg.rig, cfg.run.dt, seed=5), CompiledSimRig(cfg.rig, cfg.run.dt, seed=5)
    for r in (a, b):
        r.configure()
        r.activate()
    cmd = Command(position_demand=np.zeros(1))
    from rig.driver import SafetyStop
    for k in range(20000):
        cmd.position_demand[0] = 0.004 * math.sin(2 * math.pi * 3 * k * cfg.run.dt) * (1 + k / 4000)
        raised = []
        for r in (a, b):
            try:
                r.write(cmd)
                raised.append(None)
            except SafetyStop as e:
                raised.append(str(e))
        assert raised[0] == raised[1]
        if raised[0]:
            break
        ma, mb = a.read(), b.read()
        assert (ma.t, ma.position[0], ma.force[0], ma.status) == (mb.t, mb.position[0], mb.force[0], mb.status), k
    assert raised[0] and "FORCE_LIMIT" in raised[0]
    assert a.events() == b.events()
    np.testing.assert_array_equal(a.data.qpos, b.data.qpos)      # the same ramp to rest


def test_the_rigs_warm_up_leaves_it_where_it_was():
    """``CompiledSimRig.warm_up`` steps scratch data of the rig's own model: mid-run, the rig's data,
    kernel state and model are as they were, and its next samples those of a rig that was not warmed."""
    cfg = _validation_cfg()
    a, b = CompiledSimRig(cfg.rig, cfg.run.dt, seed=5), CompiledSimRig(cfg.rig, cfg.run.dt, seed=5)
    cmd = Command(position_demand=np.zeros(1))
    for r in (a, b):
        r.configure()
        r.activate()
        for k in range(500):
            cmd.position_demand[0] = 1e-3 * math.sin(2 * math.pi * 10 * k * cfg.run.dt)
            r.write(cmd)
    before = ([x.copy() for x in a.kernel], a.data.qpos.copy(), a.data.qvel.copy(), a.model.body_mass.copy())
    a.warm_up()
    for x, y in zip(before[0], a.kernel):
        np.testing.assert_array_equal(x, y)
    np.testing.assert_array_equal(before[1], a.data.qpos)
    np.testing.assert_array_equal(before[2], a.data.qvel)
    np.testing.assert_array_equal(before[3], a.model.body_mass)
    for k in range(500, 1000):
        cmd.position_demand[0] = 1e-3 * math.sin(2 * math.pi * 10 * k * cfg.run.dt)
        a.write(cmd)
        b.write(cmd)
        ma, mb = a.read(), b.read()
        assert (ma.t, ma.position[0], ma.force[0], ma.status) == (mb.t, mb.position[0], mb.force[0], mb.status), k


@pytest.mark.parametrize("kind", [SimRig, CompiledSimRig])
def test_a_mujoco_warning_stops_the_rig_within_256_steps_and_is_named(kind):
    import mujoco

    from rig.driver import DriverError
    cfg = _validation_cfg()
    r = kind(cfg.rig, cfg.run.dt, seed=1)
    r.configure()
    r.activate()
    cmd = Command(position_demand=np.zeros(1))
    for _ in range(300):                                     # no warning: no error
        r.write(cmd)
    r.data.warning[int(mujoco.mjtWarning.mjWARN_BADQACC)].number = 1
    with pytest.raises(DriverError, match="MuJoCo warning mjWARN_BADQACC"):
        for _ in range(257):
            r.write(cmd)


def test_in_real_time_every_deadline_has_its_tick_through_noise_blocks_and_events(tmp_path):
    """The compiled loop in real time stops for what needs Python (a sensor's next noise block, every
    256 samples, a scenario event) without a tick; that tick is still the deadline's: the pacer waits
    once per tick logged, not once more per stop (before, a period went by without a tick at each).
    The count holds whether or not the ticks are in time, so a busy CI machine (late ticks in a row)
    does not stop the run: the pacer's overrun limit is lifted."""
    cfg = _validation_cfg("run.dt=1e-4", "rig.sensors.position.noise_std=1e-6",
                          'rig.events=[{t_s=0.35, target="sensor.force.noise_std", value=0.03}]',
                          "realtime.max_consecutive_overruns=1000000000")
    r = run_hybrid_test(cfg, tmp_path, realtime=True)
    assert r.stop_reason == "completed", r.message
    logged = len(read_ticks(r.log_path)["t"])
    assert logged > 4 * 256 and r.stats["pacing"]["ticks"] == logged


def test_the_sensors_noise_block_sets_when_the_noise_is_drawn_not_what_it_is(monkeypatch):
    """The noise is drawn NOISE_BLOCK samples at a time (small, so that no draw costs a 10 kHz period on a
    HIL target); the readings are the same, bit for bit, as with blocks of 4096, in the reference and
    in the compiled rig."""
    import rig.sim.sensors as RS

    cfg = _validation_cfg("rig.sensors.position.noise_std=1e-6")   # both sensors noisy
    assert cfg.rig.sensors.force.noise_std > 0 and cfg.rig.sensors.position.noise_std > 0
    cmd = Command(position_demand=np.zeros(1))

    def readings(block):
        monkeypatch.setattr(RS, "NOISE_BLOCK", block)
        out = []
        for r in (SimRig(cfg.rig, cfg.run.dt, seed=9), CompiledSimRig(cfg.rig, cfg.run.dt, seed=9)):
            r.configure()
            r.activate()
            if isinstance(r, CompiledSimRig):            # its noise buffers are its sensors' blocks
                assert r.kernel.noise_f.size == r.kernel.noise_x.size == block
            rows = []
            for k in range(3 * 4096 + 17):
                cmd.position_demand[0] = 0.002 * math.sin(2 * math.pi * 10 * k * cfg.run.dt)
                r.write(cmd)
                m = r.read()
                rows.append((m.position[0], m.force[0]))
            out.append(np.array(rows))
        return out
    block = RS.NOISE_BLOCK
    assert block < 4096
    small, large = readings(block), readings(4096)
    for a, b in zip(small, large):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(small[0], small[1])


@pytest.mark.parametrize("dims", [(1, 1, 1), (1, 1, 3), (2, 2, 1), (3, 2, 2), (1, 2, 9)])
def test_a_multi_dof_controller_with_skips_and_holds(dims):
    """n_dof, n_iface, n_harmonics: every path of the LMS and of the basis; skips and holds on the way."""
    n_dof, n_iface, n_h = dims
    from controller.virtual import VirtualSubstructure
    from testconfig.schema import SupervisorParams
    rng = np.random.default_rng(sum(dims))
    M = np.diag(rng.uniform(0.5, 2.0, n_dof))
    K = np.diag(rng.uniform(500, 2000, n_dof))
    D = 0.02 * K / 100
    G = rng.uniform(-1, 1, (n_iface, n_dof))
    m = min(n_iface, n_dof)
    G[np.arange(m), np.arange(m)] = 1.0

    def make(cls):
        return cls(VirtualSubstructure(M, D, K, G, 1e-4), omega0=2 * math.pi * 20, f_ext_amp=np.ones(n_dof),
                   dt=1e-4, supervisor=SupervisorParams(mu_init=5.0, p_lim=-1e-3, b_mu=2.0), n_harmonics=n_h,
                   peak_q=5.0, gap_rate_cutoff_hz=300.0, ramp_s=0.05, hold_after_glitch_s=0.002)
    a, b = make(HybridController), make(CompiledController)
    for c in (a, b):
        c.start_identification(1e-3, 0.1, 0.05)
    ra, rb = a.layout.new_row(), b.layout.new_row()
    y, f = np.zeros(n_iface), np.zeros(n_iface)

    def inputs(k):
        y[:] = 1e-3 * np.sin(0.0314 * k + np.arange(n_iface)) + 1e-6 * rng.standard_normal(n_iface)
        f[:] = 0.5 * np.cos(0.0314 * k + 0.1 * np.arange(n_iface)) + 0.01 * rng.standard_normal(n_iface)

    rows_a, rows_b = [], []
    for k in range(a.identifier.n_ticks):
        inputs(k)
        a.step(y, f, ra)
        b.step(y, f, rb)
        rows_a.append(ra.copy())
        rows_b.append(rb.copy())
    Pa, _ = a.identifier.result()
    Pb, _ = b.identifier.result()
    assert _close(Pa, Pb) <= REL
    n_theta = 2 * n_h * n_iface
    P = np.eye(n_theta) * 0.01 + 0.002 * rng.standard_normal((n_theta, n_theta))
    for c in (a, b):
        c.start_adaptation(P)
    for k in range(4000):
        inputs(k)
        if k % 900 == 450:
            a.skip(3, f)
            b.skip(3, f)
        if k % 700 == 3:
            a.hold_adaptation()
            b.hold_adaptation()
        a.step(y, f, ra)
        b.step(y, f, rb)
        rows_a.append(ra.copy())
        rows_b.append(rb.copy())
    A, B = np.array(rows_a), np.array(rows_b)
    worst = {name: _close(A[:, a.layout.slice(name)], B[:, a.layout.slice(name)]) for name in a.layout.offset}
    assert max(worst.values()) <= REL, worst
    assert a.supervisor.violations == b.supervisor.violations > 0
    assert a.supervisor.held_ticks == b.supervisor.held_ticks > 0


def test_no_jit_runs_the_reference(tmp_path):
    code = ("from runner.build import build_controller, make_rig; from testconfig import load_config; "
            "c = load_config(); print(type(build_controller(c)).__name__, type(make_rig(c)).__name__)")
    env = dict(os.environ, RTHT_NO_JIT="1", PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["HybridController", "SimRig"]


def test_a_numba_failure_is_one_line():
    from controller import kernel as K
    from tickjit import JitError, compiled
    with pytest.raises(JitError) as e:
        compiled("the controller's tick", K.tick, "not a kernel", np.zeros(1), np.zeros(1), np.zeros(3))
    msg = str(e.value)
    assert "\n" not in msg and "the controller's tick" in msg and "RTHT_NO_JIT=1" in msg


@pytest.mark.parametrize("grace_s", [0.0, 0.5])
def test_energy_aware_supervision_and_online_reidentification(numerical_cfg, numerical_p_gu, tmp_path, grace_s):
    """Beyond the paper: the leaky energy test and a re-identification of P_gu mid-run, compiled as the reference.

    P_gu is given 120 deg wrong: the supervisor takes mu to ~0, the watcher probes, the fit (one
    function for both) installs a new P_gu and Algorithm 1 restarts at ``mu_restart_rel`` mu_init
    (< 1: a_mu = r^(1/b_mu), the kernel's restart against the supervisor's), with a grace of
    ``grace_s`` that runs its time (this case takes energy in after the restart; a grace that runs
    out of energy: :func:`test_the_grace_after_a_reidentification_in_algorithm1`).
    """
    r = 0.3
    cfg = numerical_cfg("run.duration_s=6", "run.name=reid", "identification.error_phase_deg=120",
                        "supervisor.energy_limit_j=-0.002", "supervisor.energy_leak_s=0.2",
                        "reidentify.enabled=true", "reidentify.after_s=0.5", "reidentify.settle_s=0.4",
                        "reidentify.record_s=0.4", f"reidentify.mu_restart_rel={r}", f"reidentify.grace_s={grace_s}",
                        "reidentify.grace_energy_j=1.0")
    ref, imp = _pair(cfg, tmp_path, p_gu=numerical_p_gu)
    diffs = _same_logs(ref.log_path, imp.log_path)
    assert max(diffs.values()) <= REL, diffs
    _same_metrics(imp.metrics, ref.metrics)
    from runlog import read_json_channel
    ev = [[(m["kind"], m["message"], m.get("data", {}).get("state")) for _, m in read_json_channel(r.log_path, "/events")
           if m["kind"] == "reidentify"] for r in (ref, imp)]
    assert ev[0] == ev[1]
    assert [s for _, _, s in ev[1]] == ["probing", "installed"] + (["grace ended"] if grace_s else []), ev[1]
    ticks = read_ticks(imp.log_path)
    ad = ticks["phase"] == 1
    assert set(np.unique(ticks["reidentify"][ad])) == {0.0, 1.0, 2.0, 3.0}
    assert np.min(ticks["energy_obs"][ad]) < -0.002           # the energy test had something to do
    probing = ad & (ticks["reidentify"] == 1.0)
    th = ticks["theta"][probing]
    assert np.all(th == th[0])                               # theta frozen while probing
    # the tick after the install: Algorithm 1 from a_mu = r^(1/b_mu), one step of it at most
    first = np.flatnonzero(ad & (ticks["reidentify"] == 3.0))[0]
    a0 = r ** (1.0 / cfg.supervisor.b_mu)
    a = ticks["a_mu"][first]
    assert a0 - cfg.supervisor.da_mu_down - 1e-12 <= a <= a0 + 1e-12, (a, a0)
    assert ticks["mu"][first] <= r * cfg.adaptation.mu_init * (1 + 1e-12)
    assert f"({r:g} mu_init)" in ev[1][1][1]
    if grace_s:
        assert "ended after 0.5 s" in ev[1][2][1]


def test_the_grace_after_a_reidentification_in_algorithm1(numerical_cfg):
    """The supervisor's grace, scripted: the kernel's Algorithm 1 against the reference, bit for bit,
    through a grace that runs out of energy, one that runs its time, a NaN that ends one, and one
    whose inflow would have offset its outflow under a net E_out (the gross outflow ends it)."""
    from controller import kernel as K
    cfg = numerical_cfg("reidentify.enabled=true", "supervisor.energy_limit_j=-0.01", "reidentify.grace_s=0.01",
                        "reidentify.grace_energy_j=0.004")
    ctrl = build_controller(cfg, compiled=True)
    ctrl.start_adaptation(np.eye(ctrl.basis.n_theta))
    ref, k = ctrl.ref.supervisor, ctrl.kernel
    n_grace = ctrl.ref.reid.n_grace
    assert n_grace == round(0.01 / cfg.run.dt) > 10
    rng = np.random.default_rng(3)
    p_lim = cfg.supervisor.p_lim
    ends = []
    cases = ("energy", "time", "nan", "offset")
    net = {}
    for case in cases:
        ref.restart(cfg.reidentify.mu_restart_rel, n_grace, cfg.reidentify.grace_energy_j)
        K.restart(k)
        ref.grace_end = k.n[K.N_GRACE_END] = 0
        a0 = ref.a_mu
        for j in range(n_grace + 20):
            if case == "energy":          # a steady outflow past P_lim: the budget goes in about 8 ticks
                p = min(1.5 * p_lim, -cfg.reidentify.grace_energy_j / (8 * cfg.run.dt)) * (1.0 + 0.1 * rng.uniform())
            elif case == "time":          # violations, but little (gross) energy out
                p = p_lim * (1.0 + 0.5 * rng.uniform()) if j % 4 == 1 else -p_lim
            elif case == "nan":
                p = float("nan") if j == 5 else p_lim * 1.1
            else:                         # as much in as out, tick for tick: the net E_out stays ~0
                p = (1.0 if j % 2 else -1.0) * -cfg.reidentify.grace_energy_j / (8 * cfg.run.dt)
                p *= 1.0 + 0.1 * rng.uniform() if j % 2 else 1.0
                net[j] = net.get(j - 1, 0.0) - p * cfg.run.dt
            got = ref.step(p), K._supervisor(k, p)
            assert got[0] == got[1], (case, j)
            for idx, v in ((K.S_A_MU, ref.a_mu), (K.S_A_GAMMA, ref.a_gamma), (K.S_E_OBS, ref.e_obs),
                           (K.S_GRACE_EOUT, ref.grace_e_out)):
                assert k.s[idx] == v or (math.isnan(v) and math.isnan(k.s[idx])), (case, j, idx)
            for idx, v in ((K.N_GRACE_LEFT, ref.grace_left), (K.N_GRACE_VIOL, ref.grace_violations),
                           (K.N_GRACE_END, ref.grace_end), (K.N_VIOLATIONS, ref.violations),
                           (K.N_VIOLATED, ref.violated)):
                assert k.n[idx] == v, (case, j, idx)
            if ref.grace_end and len(ends) < cases.index(case) + 1:
                ends.append((case, j, ref.grace_end))
            if j == 2:
                assert ref.a_mu == a0                     # violations in the grace leave a_mu
        assert ref.a_mu < a0                              # and after it they lower it again
    from controller.supervisor import GRACE_ENERGY, GRACE_TIME
    assert ends[0][0] == "energy" and ends[0][2] == GRACE_ENERGY and 4 <= ends[0][1] < n_grace - 1
    assert ends[1] == ("time", n_grace - 1, GRACE_TIME)
    assert ends[2] == ("nan", 5, GRACE_ENERGY)
    # the gross outflow ends the grace in about 16 ticks (8 outflow ticks), where the net one never would
    assert ends[3][0] == "offset" and ends[3][2] == GRACE_ENERGY and 10 <= ends[3][1] < n_grace - 1
    assert all(e <= cfg.reidentify.grace_energy_j for j, e in net.items() if j < n_grace), net


def test_the_kernels_record_is_fitted_once_until_the_kernel_ticks_again(monkeypatch):
    """Between identification and adaptation the runner asks for P_gu, H, A and the delay: one fit per
    input (it runs between two ticks of a real-time test, with a HIL target holding the demand)."""
    import controller.identification as I
    from controller.virtual import VirtualSubstructure
    from testconfig.schema import SupervisorParams
    c = CompiledController(VirtualSubstructure(np.eye(1), 0.2 * np.eye(1), 1e3 * np.eye(1), np.eye(1), 1e-4),
                           omega0=2 * math.pi * 20, f_ext_amp=np.ones(1), dt=1e-4,
                           supervisor=SupervisorParams(mu_init=5.0, p_lim=-1e-3, b_mu=2.0), n_harmonics=1,
                           peak_q=5.0, gap_rate_cutoff_hz=300.0, ramp_s=0.05, hold_after_glitch_s=0.002)
    c.start_identification(1e-3, 0.1, 0.05)
    row, f = c.layout.new_row(), np.zeros(1)
    for k in range(c.identifier.n_ticks):
        c.step(np.array([0.5 * c.u[0] + 1e-4 * math.sin(0.02 * k)]), f, row)
    fits, real = [], I._lstsq_fit
    monkeypatch.setattr(I, "_lstsq_fit", lambda *a: fits.append(1) or real(*a))
    P, H = c.identifier.result()
    A, tau = c.identifier.actuator_response(), c.identifier.delay_estimate()
    c.identifier.quality()
    assert len(fits) == 1 and np.all(np.isfinite(P)) and np.all(np.isfinite(A)) and np.isfinite(tau[0])
    c.step(np.zeros(1), f, row)                   # the kernel ticked: its record may have changed
    c.identifier.result()
    assert len(fits) == 2


def test_a_run_loads_its_kernels_and_modules_before_the_drive_goes_on():
    """Called without preflight, in a process that never ran a tick, ``run_hybrid_test`` loads the compiled
    controller, rig and loop (from numba's cache, ~0.35 s) before ``rig.activate()``, and imports nothing
    while the drive is on: either would land in the first ticks of a real-time test, beyond a HIL
    target's 20 ms watchdog (a HIL host imported MuJoCo and OpenGL there, 0.1-0.4 s). A rig that is
    not the compiled simulated one (here the reference, as a HIL driver) runs the loop tick by tick."""
    code = """if True:
        import sys
        import numpy as np
        from controller import kernel as CK
        from rig.sim import kernel as SK
        from runner import kernel as RK
        from runner.build import build_controller, make_rig
        from runner.loop import run_hybrid_test
        from testconfig import load_config
        cfg = load_config(overrides=["run.duration_s=0.05", "log.enabled=false"])
        n_theta = build_controller(cfg).basis.n_theta
        for compiled in (True, False):
            if not compiled:
                sys.modules.pop("rig.sim.compiled")      # as in a HIL host, which never imports it
            rig = make_rig(cfg, compiled=compiled)
            activate, close, seen = rig.activate, rig.close, []
            def on():
                seen.append([len(f.signatures) for f in (CK.tick_table, SK.step_table, RK.run_block)])
                seen.append(set(sys.modules))
                activate()
            def off():
                close()
                seen.append(sorted(set(sys.modules) - seen[1]))
            rig.activate, rig.close = on, off
            r = run_hybrid_test(cfg, rig=rig, p_gu=np.eye(n_theta) * 0.01)
            print(type(rig).__name__, r.stop_reason, r.ticks, seen[0], seen[2])
    """
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300,
                       env=dict(os.environ, PYTHONPATH=str(ROOT)), cwd=ROOT)
    assert p.returncode == 0, p.stderr
    lines = p.stdout.splitlines()
    assert lines[0].split(None, 3) == ["CompiledSimRig", "completed", "500", "[1, 1, 1] []"], p.stdout
    assert lines[1].split(None, 3)[:3] == ["SimRig", "completed", "500"], p.stdout
    assert lines[1].endswith(" []"), p.stdout                 # nothing imported with the drive on
