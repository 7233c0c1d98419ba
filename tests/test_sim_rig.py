"""The embedded simulated rig behind the driver interface: lifecycle, limits, sensors, scenario events."""
from __future__ import annotations

import copy

import numpy as np
import pytest

from testconfig import load_config
from rig.driver import Command, LifecycleError, SafetyStop, Status
from rig.sim.rig import SimRig, make_sim_rig


def _rig(*overrides, seed=0):
    cfg = load_config(overrides=list(overrides))
    return make_sim_rig(cfg, seed=seed)


def _run(rig, demand, n):
    cmd = Command(position_demand=np.array([demand]))
    out = np.empty((n, 2))
    for i in range(n):
        rig.write(cmd)
        m = rig.read()
        out[i] = m.position[0], m.force[0]
    return out


def test_lifecycle_is_enforced():
    rig = _rig()
    with pytest.raises(LifecycleError, match="needs state 'inactive'"):
        rig.activate()
    rig.configure()
    with pytest.raises(LifecycleError):
        rig.configure()
    rig.activate()
    assert rig.read().status & Status.ENABLED
    rig.close()
    rig.close()                      # idempotent
    assert rig.state.value == "finalized"
    with pytest.raises(TypeError, match="cannot be copied"):
        copy.copy(_rig())


def test_control_period_must_be_a_multiple_of_the_physics_step():
    with pytest.raises(ValueError, match=r"run.dt = 0.00015 s is not an integer multiple"):
        _rig("run.dt=1.5e-4")
    rig = _rig("run.dt=2e-4")
    assert rig.n_sub == 2


def test_demand_is_clipped_to_the_position_limit_and_logged():
    rig = _rig("rig.limits.position_m=0.002")
    rig.configure()
    rig.activate()
    trace = _run(rig, 0.5, 20000)             # 0.5 m asked, 2 mm allowed
    assert rig.read().status & Status.DEMAND_SATURATED
    # static: x = k_act u / (k_act + k_exp) with u clipped to 2 mm
    assert trace[-1, 0] == pytest.approx(100 * 0.002 / 1100, rel=1e-3)
    assert np.max(np.abs(trace[:, 0])) <= 0.002
    ev = rig.events()
    assert [e[1] for e in ev] == ["limit"]


def test_force_interlock_trips_to_the_safe_state():
    rig = _rig("rig.limits.force_n=0.5")
    rig.configure()
    rig.activate()
    with pytest.raises(SafetyStop, match="FORCE_LIMIT") as e:
        _run(rig, 0.01, 20000)                  # settles at 0.909 N > 0.5 N
    assert e.value.status & Status.FORCE_LIMIT
    assert not rig.read().status & Status.ENABLED
    assert rig.demand == 0.0                    # the demand was ramped to the rest position
    assert abs(rig.true_position) < 0.001       # and the rod follows it, well inside the stroke
    assert any(k == "interlock" for _, k, _ in rig.events())
    with pytest.raises(SafetyStop):             # stays tripped
        rig.write(Command(position_demand=np.zeros(1)))


def test_sensor_models_are_seeded_and_ideal_when_off():
    def run(seed, *over):
        r = _rig(*over, seed=seed)
        r.configure()
        r.activate()
        return _run(r, 0.01, 300)
    ideal = run(0)
    noisy = ("rig.sensors.force.noise_std=0.02", "rig.sensors.position.resolution=1e-6")
    a, b, c = run(1, *noisy), run(1, *noisy), run(2, *noisy)
    np.testing.assert_array_equal(a, b)
    assert not np.array_equal(a[:, 1], c[:, 1])
    assert np.std(a[:, 1] - ideal[:, 1]) == pytest.approx(0.02, rel=0.2)
    steps = a[:, 0] / 1e-6
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)
    delayed = run(0, "rig.sensors.position.delay_s=3e-4")
    np.testing.assert_allclose(delayed[3:, 0], ideal[:-3, 0], rtol=1e-12)


def test_scenario_event_changes_the_dynamics_and_is_reported():
    rig = _rig('rig.events=[{t_s=1.5, target="actuator.actuator.gain", value=200.0}]')
    rig.configure()
    rig.activate()
    tr = _run(rig, 0.011, 30000)
    # before the event: x = 100 u / 1100; after: x = 200 u / 1200
    assert tr[14990, 0] == pytest.approx(100 * 0.011 / 1100, rel=2e-3)
    assert tr[-1, 0] == pytest.approx(200 * 0.011 / 1200, rel=1e-3)
    ev = rig.events()
    assert ev and ev[0][1] == "scenario" and "actuator.actuator.gain := 200.0" in ev[0][2]
    assert ev[0][0] == pytest.approx(1.5, abs=2e-4)


@pytest.mark.parametrize("target,msg", [("joint.nope.damping", "no joint named 'nope'"),
                                         ("joint.stroke.colour", "unsupported parameter 'colour'"),
                                         ("drive.kp", "has no tunable 'kp'"),
                                         ("sensor.force.gain", "is not sensor")])
def test_bad_scenario_targets_fail_before_the_run(target, msg):
    with pytest.raises(ValueError, match=msg):
        _rig(f'rig.events=[{{t_s=1.0, target="{target}", value=1.0}}]')


def test_model_must_have_the_named_sensors(tmp_path):
    xml = tmp_path / "bare.xml"
    xml.write_text('<mujoco><option timestep="1e-4"/><worldbody><body><joint name="stroke" type="slide"/>'
                   '<geom size="0.01" mass="1"/></body></worldbody>'
                   '<actuator><position name="actuator" joint="stroke" kp="1"/></actuator></mujoco>')
    with pytest.raises(ValueError, match="has no sensor 'load_cell'"):
        SimRig(load_config(overrides=[f"rig.model='{xml}'"]).rig, dt=1e-4)


def test_the_drive_saturation_sets_the_status_flag():
    """The cascaded drive clips its demand at +/-25 mm; the rig reports it like its own clip."""
    rig = _rig("rig.model=linear_rig", "rig.drive=cascaded", "rig.limits.position_m=0.03")
    rig.configure()
    rig.activate()
    _run(rig, 0.02, 200)
    assert not rig.read().status & Status.DEMAND_SATURATED
    _run(rig, 0.028, 200)                        # inside the rig limit, beyond the drive's 25 mm
    assert rig.read().status & Status.DEMAND_SATURATED
    assert any("drive's saturation" in msg for _, kind, msg in rig.events() if kind == "limit")
    _run(rig, 0.0, 200)
    assert not rig.read().status & Status.DEMAND_SATURATED


def test_an_active_rig_runs_without_mujocos_profiler_and_gives_it_back():
    """MuJoCo's profiler (``mjcb_time``) is off while a rig is active, back when the last one deactivates."""
    import gc
    import mujoco
    from rig.sim import profiler
    gc.collect()                                      # rigs other tests left active let go when collected
    mujoco.set_mjcb_time(None)                        # the package's default timer (4.2 installs one)
    # the C global is found in the wheel's library, a timer is in it, nothing holds it off
    assert profiler.state() == {"controllable": True, "installed": True, "holders": 0}
    assert profiler.installed()
    a, b = _rig(), _rig()
    for r in (a, b):
        r.configure()
    a.activate()
    assert not profiler.installed()
    step = a.data.timer[mujoco.mjtTimer.mjTIMER_STEP]
    n0, t0 = step.number, step.duration
    _run(a, 1e-4, 50)
    step = a.data.timer[mujoco.mjtTimer.mjTIMER_STEP]
    assert step.number == n0 + 50 and step.duration == t0              # counted (MuJoCo does), not timed
    b.activate()
    a.deactivate()
    assert not profiler.installed()                   # b is still active
    b.close()
    assert profiler.installed()                       # the package's timer is back
    mujoco.mj_step(a.model, a.data)
    assert a.data.timer[mujoco.mjtTimer.mjTIMER_STEP].duration > t0     # timed again
    a.close()
    profiler.release()                                # an extra release does nothing
    assert profiler.installed()
    c = _rig()
    c.configure()
    c.activate()
    assert not profiler.installed()
    del c                                             # dropped while active, never closed
    gc.collect()
    assert profiler.state() == {"controllable": True, "installed": True, "holders": 0}


def test_a_python_timer_installed_by_the_user_is_put_back_after_a_run():
    import gc
    import mujoco
    from rig.sim import profiler
    gc.collect()
    calls = []

    def timer():
        calls.append(1)
        return 0.0
    mujoco.set_mjcb_time(timer)
    try:
        rig = _rig()
        rig.configure()
        rig.activate()
        calls.clear()                                 # configure's mj_forward was timed
        _run(rig, 1e-4, 20)
        assert not calls                              # off while active
        rig.close()
        mujoco.mj_step(rig.model, rig.data)
        assert calls                                  # the user's timer runs again
        assert mujoco.get_mjcb_time() is timer
    finally:
        mujoco.set_mjcb_time(None)
    assert profiler.state()["holders"] == 0


def test_the_trajectory_is_the_same_with_mujocos_profiler_on_or_off():
    import mujoco
    from rig.sim import profiler
    mujoco.set_mjcb_time(None)
    m = mujoco.MjModel.from_xml_path(str(_rig().path))
    out = []
    for off in (False, True):
        d = mujoco.MjData(m)
        d.ctrl[:] = 1e-3
        if off:
            profiler.hold_off()
        try:
            mujoco.mj_step(m, d, nstep=2000)
        finally:
            if off:
                profiler.release()
        out.append(np.concatenate([d.qpos, d.qvel, d.sensordata]))
    assert np.array_equal(out[0], out[1])
