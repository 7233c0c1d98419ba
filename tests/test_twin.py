"""The twin's parts: parameter names (scenario targets), the replay, the sensor models, the excitation
runs and their logs, the written model folder, and rig calibrate's one-line errors."""
from __future__ import annotations

import dataclasses
import pathlib
import re

import mujoco
import numpy as np
import pytest

from models_mjcf import model_path
from rig.driver import Status
from rig.sim.events import model_value, scenario_setter
from rig.sim.sensors import SensorModel
from runlog import Field, McapLogger, read_json_channel, read_log
from testconfig import load_config
from testconfig.schema import SensorParams
from twin.excite import run_excitation
from twin.logs import read_ident_log
from twin.params import DEFAULT_PARAMS, ParamError, resolve_params
from twin.replay import Replay, apply_sensor
from twin.signals import check_demand, chirp, make_signal, multisine, slow_stroke
from twin.write import fragment_overrides, write_fragment, write_model_folder

ROOT = pathlib.Path(__file__).resolve().parents[1]
VALIDATION = ROOT / "configs" / "validation.toml"
DT = 1e-4


def _model():
    m = mujoco.MjModel.from_xml_path(str(model_path("linear_rig")))
    return m, mujoco.MjData(m)


@pytest.mark.parametrize("target, value", [
    ("actuator.guide_friction.lugre_coulomb", 5.0), ("actuator.guide_friction.lugre_static", 7.0),
    ("actuator.guide_friction.lugre_stribeck", 0.004), ("actuator.guide_friction.lugre_stiffness", 1.5e5),
    ("actuator.guide_friction.lugre_damping", 250.0), ("actuator.guide_friction.damping", 8.0),
    ("tendon.spring_left.springlength", 0.0515), ("tendon.spring_*.stiffness", 7000.0),
    ("body.thrust_rod.mass", 0.5), ("actuator.motor.motor_constant", 12.0),
])
def test_a_scenario_target_sets_what_model_value_reads(target, value):
    m, d = _model()
    scenario_setter(m, d, None, None, target, "here")(value)
    assert model_value(m, target) == value
    if "*" in target:                              # a pattern sets every element it matches
        assert list(m.tendon_stiffness) == [value, value]


@pytest.mark.parametrize("target, msg", [
    ("tendon.nope_*.stiffness", "no tendon of the model matches 'nope_*'"),
    ("actuator.motor.lugre_coulomb", "actuator 'motor' has no LuGre friction"),
    ("body.thrust_rod.volume", "unsupported parameter 'volume' of body 'thrust_rod'"),
])
def test_a_bad_target_names_itself(target, msg):
    m, d = _model()
    with pytest.raises(ValueError, match=re.escape(msg)):
        scenario_setter(m, d, None, None, target, "here")


def test_resolve_params_names_the_bad_one_with_a_hint():
    m, _ = _model()
    rig = load_config(VALIDATION).rig
    specs = resolve_params(DEFAULT_PARAMS, m, rig, DT)
    assert {s.name for s in specs} == set(DEFAULT_PARAMS)
    assert next(s for s in specs if s.name == "drive.kp_pos").unit == "1/s"
    with pytest.raises(ParamError, match=r"unknown parameter 'drive.kp_poss' \(did you mean 'drive.kp_pos'\?\)"):
        resolve_params(["drive.kp_poss"], m, rig, DT)
    with pytest.raises(ParamError, match="'drive.encoder_resolution_m' is a setting of the drive"):
        resolve_params(["drive.encoder_resolution_m"], m, rig, DT)
    with pytest.raises(ParamError, match="'sensor.force.noise_std' is not fitted"):
        resolve_params(["sensor.force.noise_std"], m, rig, DT)
    with pytest.raises(ParamError, match="unknown parameter 'joint.stroke.dampin'"):
        resolve_params(["joint.stroke.dampin"], m, rig, DT)


@pytest.mark.parametrize("delay", [0, 1, 3])
def test_apply_sensor_is_the_sensor_model_without_noise(delay):
    rng = np.random.default_rng(3)
    x = np.cumsum(rng.standard_normal(2000)) * 1e-4
    p = SensorParams(bandwidth_hz=800.0, offset=0.03, delay_s=delay * DT)
    sm = SensorModel(p, DT, np.random.default_rng(0))
    sm.reset(x[0])
    sm.sample(x[0])                                  # the rig's initial sample (configure)
    ref = np.array([x[0] + p.offset if delay else sm._line[(sm._head - 1) % len(sm._line)]] +
                   [sm.sample(v) for v in x[1:]])
    got = apply_sensor(x, DT, 800.0, 0.03, delay)
    np.testing.assert_allclose(got[1:], ref[1:], rtol=0, atol=1e-15)
    half = apply_sensor(x, DT, 0.0, 0.0, delay + 0.5)     # a fractional delay interpolates
    np.testing.assert_allclose(half, 0.5 * (apply_sensor(x, DT, 0, 0, delay) + apply_sensor(x, DT, 0, 0, delay + 1)))


def test_the_replay_reproduces_a_noise_free_log_exactly(tmp_path):
    """The rig's own step in the replay: a log of the same rig is matched to round-off."""
    over = ['rig.events=[{t_s=0.0, target="actuator.guide_friction.lugre_coulomb", value=5.0}, '
            '{t_s=0.0, target="drive.kp_pos", value=170.0}]',
            "rig.sensors.force.noise_std=0", "rig.sensors.position.resolution=0", "rig.sensors.force.delay_s=2e-4",
            "rig.sensors.force.bandwidth_hz=1500"]
    cfg = load_config(VALIDATION, over)
    res = run_excitation(cfg, chirp(DT, duration_s=0.6, f1_hz=40.0), tmp_path / "c.mcap")
    assert res.stop_reason == "completed"
    lg = read_ident_log(res.path)
    x, f, n_ok = Replay(cfg.rig, DT).run(lg.u, {"actuator.guide_friction.lugre_coulomb": 5.0, "drive.kp_pos": 170.0})
    assert n_ok == lg.n
    sf = cfg.rig.sensors.force
    np.testing.assert_allclose(apply_sensor(x, DT, 0, 0, 1), lg.y, rtol=0, atol=1e-15)
    np.testing.assert_allclose(apply_sensor(f, DT, sf.bandwidth_hz, sf.offset, 2), lg.f, rtol=0, atol=1e-12)


def test_signals_start_and_end_at_rest_and_keep_to_the_rig():
    cfg = load_config(VALIDATION)
    for sig in (chirp(DT, duration_s=1.0), multisine(DT, duration_s=1.0), slow_stroke(DT, duration_s=4.0, freq_hz=0.5)):
        assert sig.demand[0] == 0.0 and abs(sig.demand[-1]) < 1e-12, sig.name
        assert np.max(np.abs(np.diff(sig.demand))) / DT <= sig.peak_velocity_m_s + 1e-12
        check_demand(sig, cfg)
    with pytest.raises(ValueError, match=r"--amplitude-mm: the stroke reaches 24 mm, beyond 90 % of the rig's "
                                         r"demand limit 25 mm"):
        check_demand(slow_stroke(DT, amplitude_m=0.024, freq_hz=0.5, duration_s=2.0), cfg)
    with pytest.raises(ValueError, match="unknown signal 'sweep'"):
        make_signal("sweep", DT)


def test_a_rig_interlock_ends_the_run_safely_and_the_log_stays_readable(tmp_path):
    cfg = load_config(VALIDATION, ["rig.limits.force_n=20"])          # the stroke needs ~45 N at 20 mm
    res = run_excitation(cfg, slow_stroke(DT, duration_s=2.0, freq_hz=0.5), tmp_path / "s.mcap")
    assert res.stop_reason == "interlock" and "rig interlock" in res.message
    log = read_log(res.path)
    assert log.complete and 0 < log.ticks["t"].size < 20000
    kinds = [m["kind"] for _, m in log.json["/events"]]
    assert kinds[0] == "start" and kinds[-1] == "interlock"


def test_a_host_interlock_ramps_the_demand_to_the_centre(tmp_path):
    cfg = load_config(VALIDATION, ["safety.force_n=20"])
    res = run_excitation(cfg, slow_stroke(DT, duration_s=2.0, freq_hz=0.5), tmp_path / "s.mcap")
    assert res.stop_reason == "safety"
    d = read_log(res.path).ticks
    assert abs(d["u"][-1]) < 1e-5 and np.max(np.abs(d["u"])) > 5e-3      # ramped down from where it stopped
    steps = np.diff(d["u"][-2000:])                     # RAMP_S = 0.2 s: 2000 ticks, a straight line
    assert np.allclose(steps, steps[0], rtol=1e-6, atol=1e-15) and abs(steps[0]) <= 0.025 / 2000


def test_the_twin_folder_takes_values_that_events_set_and_fragments_load(tmp_path):
    """A value written into the MJCF is the value a scenario event sets: the same trajectories."""
    values = {"actuator.guide_friction.lugre_coulomb": 4.7, "tendon.spring_*.stiffness": 7100.0,
              "body.thrust_rod.mass": 0.52, "actuator.guide_friction.damping": 7.5}
    scene = write_model_folder(model_path("linear_rig"), tmp_path, values, "# readme\n", "## entry")
    assert (scene.parent / "CHANGELOG.md").read_text().count("## entry") == 1
    cfg = load_config(VALIDATION)
    u = chirp(DT, duration_s=0.5, f1_hz=30.0).demand
    a = Replay(cfg.rig, DT).run(u, values)
    b = Replay(dataclasses.replace(cfg.rig, model=str(scene)), DT).run(u)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    frag = write_fragment(tmp_path / "t.toml", scene, {"kp_pos": (171.0, 0.5, "1/s")},
                          {"force": {"delay_s": (2e-4, "whole samples")}, "position": {}}, "a twin")
    cfg2 = load_config(VALIDATION, fragment_overrides(frag))
    assert cfg2.rig.model == str(scene) and cfg2.rig.drive_params.kp_pos == 171.0
    assert cfg2.rig.sensors.force.delay_s == 2e-4


# -- rig calibrate's bad input: one line, status 2 ---------------------------------------------
def _calibrate(capsys, *argv):
    from rigcli import calibrate
    code = calibrate.main(list(argv))
    err = capsys.readouterr().err.strip()
    return code, err


@pytest.fixture(scope="module")
def short_log(tmp_path_factory):
    cfg = load_config(VALIDATION)
    return run_excitation(cfg, chirp(DT, duration_s=0.5, ramp_s=0.1), tmp_path_factory.mktemp("log") / "chirp.mcap").path


def test_an_excitation_runs_without_the_garbage_collector_and_turns_it_back_on(tmp_path):
    """A full collection of a test session's process took 70-90 ms here: a HIL target's samples do
    not wait for it, so the collector is off for the run and on again after it, whatever the end."""
    import gc
    cfg = load_config(VALIDATION)
    sig = chirp(DT, duration_s=0.3, ramp_s=0.05)
    seen = []
    assert gc.isenabled()
    res = run_excitation(cfg, sig, tmp_path / "a.mcap", progress=lambda f: seen.append(gc.isenabled()))
    assert res.stop_reason == "completed" and seen and not any(seen) and gc.isenabled()

    def interrupt(f):
        raise KeyboardInterrupt
    res = run_excitation(cfg, sig, tmp_path / "b.mcap", progress=interrupt)
    assert res.stop_reason == "interrupted" and gc.isenabled()
    gc.disable()                        # a caller that had it off keeps it off
    try:
        run_excitation(cfg, sig, tmp_path / "c.mcap")
        assert not gc.isenabled()
    finally:
        gc.enable()


def test_calibrate_names_an_unknown_parameter(capsys, short_log, tmp_path):
    code, err = _calibrate(capsys, short_log, "--params", "drive.kp_pos,drive.kpvel", "--out", str(tmp_path))
    assert code == 2 and len(err.splitlines()) == 1
    assert "unknown parameter 'drive.kpvel'" in err and "did you mean 'drive.kp_vel'" in err
    assert not any(tmp_path.iterdir())                         # nothing written


def test_calibrate_names_a_missing_channel(capsys, tmp_path):
    path = tmp_path / "noforce.mcap"
    with McapLogger(path, [Field("t", 1, "s"), Field("u", 1, "m"), Field("y_exp", 1, "m")]) as log:
        log.record_rows(np.zeros((1000, 3)) + np.arange(1000)[:, None] * np.array([DT, 0, 0]))
    code, err = _calibrate(capsys, str(path), "--config", str(VALIDATION), "--out", str(tmp_path / "o"))
    assert code == 2 and len(err.splitlines()) == 1
    assert "has no field 'force'" in err and str(path) in err


def test_calibrate_refuses_a_log_of_another_model(capsys, tmp_path):
    cfg = load_config(ROOT / "configs" / "numerical_study.toml", ["rig.limits.position_m=0.01"])
    lg = run_excitation(cfg, chirp(cfg.run.dt, duration_s=0.5, amplitude_m=1e-4, f1_hz=40.0, ramp_s=0.1), tmp_path / "n.mcap")
    code, err = _calibrate(capsys, lg.path, "--model", "linear_rig", "--out", str(tmp_path / "o"))
    assert code == 2 and len(err.splitlines()) == 1
    assert "recorded on model 'numerical_case', not 'linear_rig'" in err


def test_calibrate_names_a_bad_params_file_and_a_non_log(capsys, short_log, tmp_path):
    bad = tmp_path / "p.toml"
    bad.write_text('[calibrate]\nparams = ["drive.kp_pos"]\nbound = {}\n')
    code, err = _calibrate(capsys, short_log, "--params", str(bad), "--out", str(tmp_path / "o"))
    assert code == 2 and "unknown key 'calibrate.bound'" in err
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not a log")
    code, err = _calibrate(capsys, str(junk), "--out", str(tmp_path / "o"))
    assert code == 2 and "not a readable MCAP log" in err and len(err.splitlines()) == 1


# -- the identification runs over HIL (rig serve on loopback) ----------------------------------
@pytest.mark.slow
def test_excite_over_hil_logs_what_calibrate_reads_and_a_lost_link_ends_safely(tmp_path):
    from tests.test_hil_faults import emulator
    serve = ("--config", str(VALIDATION))
    cfg_of = lambda url: load_config(VALIDATION, ["run.dt=0.001", 'rig.kind="udp"', f'rig.url="{url}"'])  # noqa: E731
    sig = chirp(1e-3, duration_s=1.0, f1_hz=20.0, ramp_s=0.1, rest_s=0.1)
    from rig.hil.udp import UdpRigDriver
    # the target goes silent for 0.1 s mid-chirp, so the log must hold repeats and say which they are
    with emulator(tmp_path, *serve, "--set", "target.faults.outages=[[0.5, 0.1]]",
                  watchdog_ms=1000, max_seconds=30) as (url, proc, log):
        # a loaded machine may stall the loopback for tenths of a second on top: a tolerant driver
        rig = UdpRigDriver(url, dt=1e-3, max_outage_s=1.0, max_lost=1000)
        res = run_excitation(cfg_of(url), sig, tmp_path / "hil.mcap", rig=rig)
    assert res.stop_reason == "completed", res.message
    lg = read_ident_log(res.path)                     # the log rig calibrate reads
    assert lg.dt == 1e-3 and lg.n >= sig.demand.size - 5
    # How many samples the loopback delivered in time is this machine's business (a CI runner's stall
    # of 0.4 s left 802 of 1200): the claim is that the log tells the fresh ones from the repeats
    # exactly as the driver counted them, and that calibrate keeps only the fresh ones.
    status = np.asarray(read_log(res.path).ticks["status"]).astype(np.int64)
    repeats = int(np.count_nonzero(status & int(Status.STALE)))
    assert repeats >= 95 and repeats == rig.counters["lost"], (repeats, rig.counters)
    assert int(lg.valid.sum()) == status.size - repeats, (int(lg.valid.sum()), status.size, repeats)
    assert "linear_rig" in lg.model_names or lg.config.rig.model == "linear_rig"
    # the link goes silent for a second mid-run: the driver's SafetyStop ends the run, the log closes readable
    with emulator(tmp_path, *serve, "--set", "target.faults.outages=[[0.5, 1.0]]", max_seconds=30) as (url, _, _):
        res = run_excitation(cfg_of(url), sig, tmp_path / "lost.mcap")
    assert res.stop_reason == "interlock" and "lost the HIL target" in res.message, res.message
    log = read_log(res.path)
    assert log.complete and 300 < log.ticks["t"].size < sig.demand.size
    assert [m["kind"] for _, m in read_json_channel(res.path, "/events")][-1] == "interlock"
