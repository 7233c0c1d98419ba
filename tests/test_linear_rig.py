"""The linear rig (models_mjcf/linear_rig) and its cascaded drive (rig_sim/cascaded.py).

Every number these tests hold the model to is stated in
models_mjcf/linear_rig/README.md.
"""
from __future__ import annotations

import math
import xml.etree.ElementTree as ET

import mujoco
import numpy as np
import pytest

from models_mjcf import model_path
from rig.sim.drives.cascaded import CascadedDrive
from rigcli.characterize import (TABLE3_K, TABLE3_K3, bandwidth_3db, fit_cubic,
                                  frequency_response, quasi_static)

ASSEMBLY = model_path("linear_rig", scene=False)


def _load():
    m = mujoco.MjModel.from_xml_path(str(model_path("linear_rig")))
    return m, mujoco.MjData(m)


def _no_warnings(d):
    bad = {k: d.warning[int(w)].number for k, w in mujoco.mjtWarning.__members__.items()
           if k != "mjNWARNING" and d.warning[int(w)].number}
    assert not bad, f"MuJoCo warnings: {bad}"


def _declared(tag: str, name: str) -> ET.Element:
    """The element ``tag`` named ``name`` as written in linear_rig.xml."""
    for el in ET.parse(ASSEMBLY).getroot().iter(tag):
        if el.get("name") == name:
            return el
    raise AssertionError(f"no <{tag} name='{name}'> in {ASSEMBLY}")


def _spring_geometry(m, d):
    """k_s, L0 of the tendons and the anchor half-distance L, from the compiled model."""
    ks = float(m.tendon_stiffness[m.tendon("spring_left").id])
    L0 = float(m.tendon_lengthspring[m.tendon("spring_left").id, 0])
    mujoco.mj_resetData(m, d)
    mujoco.mj_forward(m, d)
    L = float(np.linalg.norm(d.site("spring_anchor_left").xpos - d.site("spring_attach").xpos))
    return ks, L, L0


# -- the cubic spring ---------------------------------------------------------
def test_tendon_spring_law_matches_geometric_closed_form():
    m, d = _load()
    ks, L, L0 = _spring_geometry(m, d)
    assert m.tendon_stiffness[m.tendon("spring_right").id] == ks
    assert L > L0, "the springs must be pre-stretched"
    for x in np.linspace(-0.029, 0.029, 59):
        d.qpos[0], d.qvel[0] = x, 0.0
        d.qfrc_applied[0] = 0.0
        mujoco.mj_forward(m, d)
        closed = 2 * ks * x * (1 - L0 / math.sqrt(L * L + x * x))
        # the springs' generalized force on the stroke
        assert d.qfrc_spring[0] == pytest.approx(-closed, rel=1e-9, abs=1e-9)
        # held still, the load cell reads exactly the spring force (lambda = +F(x))
        d.qfrc_applied[0] = -d.qfrc_passive[0]
        mujoco.mj_forward(m, d)
        assert abs(d.qacc[0]) < 1e-9
        assert d.sensor("load_cell").data[0] == pytest.approx(closed, rel=1e-9, abs=1e-9)


def test_spring_design_least_squares_hits_table3():
    """The design: LS fit of the closed form over x uniform in [-25, 25] mm is Table 3."""
    m, d = _load()
    ks, L, L0 = _spring_geometry(m, d)
    x = np.linspace(-0.025, 0.025, 5001)
    k, k3, _ = fit_cubic(x, 2 * ks * x * (1 - L0 / np.sqrt(L * L + x * x)))
    assert k == pytest.approx(TABLE3_K, rel=2e-4)
    assert k3 == pytest.approx(TABLE3_K3, rel=2e-4)


def test_quasi_static_stroke_fit_within_3_percent_of_table3():
    qs = quasi_static("linear_rig", amplitude_m=0.025, freq_hz=0.25)
    assert qs["fit_range_m"][1] > 0.0245 and qs["fit_range_m"][0] < -0.0245
    assert abs(qs["error_k_pct"]) < 3.0, qs["k_n_per_m"]
    assert abs(qs["error_k3_pct"]) < 3.0, qs["k3_n_per_m3"]
    # the fit is not vacuous: a wrong cubic term would be seen
    assert qs["rms_residual_n"] < 0.5


# -- friction -------------------------------------------------------------------
def _lugre_declared():
    el = _declared("dcmotor", "guide_friction")
    s0, s1, fc, fs, vs = (float(v) for v in el.get("lugre").split())
    return s0, s1, fc, fs, vs, float(el.get("damping"))


def _push(m, d, force, ramp_s, t_end):
    """Ramp a force on the rod (springs removed, motor terminals at 0 V); return positions."""
    mujoco.mj_resetData(m, d)
    h = m.opt.timestep
    xs = np.empty(int(round(t_end / h)))
    for i in range(xs.size):
        d.qfrc_applied[0] = force * min(1.0, d.time / ramp_s)
        mujoco.mj_step(m, d)
        xs[i] = d.qpos[0]
    return xs


def test_below_breakaway_the_rod_stands_above_it_slides():
    m, d = _load()
    m.tendon_stiffness[:] = 0.0            # friction alone
    s0, _, fc, fs, _, _ = _lugre_declared()
    h = m.opt.timestep
    # 0.9 Fs, applied over 0.5 s: presliding -(Fs/s0) ln(1 - F/Fs) = 69 um, then no creep
    xs = _push(m, d, 0.9 * fs, 0.5, 1.5)
    presliding = -(fs / s0) * math.log(1 - 0.9)
    assert 0 < xs[-1] < 1.5 * presliding       # documented: 71 um
    creep = abs(xs[-1] - xs[int(0.75 / h)])    # documented: < 0.01 um over 0.75 s
    assert creep < 0.1e-6, f"creep {creep * 1e6:.3f} um in 0.75 s"
    _no_warnings(d)
    # 1.05 Fs: breaks away and slides (to the end stop)
    xs = _push(m, d, 1.05 * fs, 0.5, 1.5)
    assert xs[-1] > 5e-3


def test_lugre_steady_friction_follows_stribeck_curve():
    """Steady sliding at imposed velocity v: friction = Fc + (Fs-Fc) exp(-(v/vs)^2) + sigma2 v."""
    m, d = _load()
    m.tendon_stiffness[:] = 0.0
    _, _, fc, fs, vs, s2 = _lugre_declared()
    gf = m.actuator("guide_friction").id
    h = m.opt.timestep
    for v in (0.5e-3, 2e-3, 5e-3, 1e-2, 3e-2, 0.1, 0.3, -4e-3, -0.05):
        mujoco.mj_resetData(m, d)
        n = int(round(max(0.02, 20 * (fs / 2e5) / abs(v)) / h))   # 20 presliding lengths
        for _ in range(n):
            d.qvel[0] = v                   # kinematically imposed velocity
            mujoco.mj_step(m, d)
        friction = d.actuator_force[gf] + d.qfrc_damper[0]   # LuGre + its sigma2 (actuator damping)
        expected = -(math.copysign(fc + (fs - fc) * math.exp(-(v / vs) ** 2), v) + s2 * v)
        assert friction == pytest.approx(expected, rel=0.01, abs=0.01), v


def test_stick_slip_at_low_velocity_through_a_soft_spring():
    """Pull the rod through a 1000 N/m spring at 5 mm/s: stick phases and slips alternate."""
    m, d = _load()
    m.tendon_stiffness[:] = 0.0
    _, _, fc, fs, _, _ = _lugre_declared()
    kp, v0, x0 = 1000.0, 5e-3, -4e-3
    h = m.opt.timestep
    n = int(round(4.0 / h))
    vel = np.empty(n)
    frc = np.empty(n)
    for i in range(n):
        f = kp * (x0 + v0 * d.time - d.qpos[0])
        d.qfrc_applied[0] = f
        mujoco.mj_step(m, d)
        vel[i], frc[i] = d.qvel[0], f
    vel, frc = vel[int(1.0 / h):], frc[int(1.0 / h):]         # after the first breakaway
    stick = np.mean(np.abs(vel) < 0.1 * v0)
    slips = int(np.sum((vel[1:] > 3 * v0) & (vel[:-1] <= 3 * v0)))
    assert stick > 0.3, f"stick fraction {stick:.2f}"
    assert slips >= 3, f"{slips} slips in 3 s"
    assert vel.max() > 4 * v0
    # the spring force saws between ~Fs (breakaway) and well below it after each slip
    assert frc.max() == pytest.approx(fs, rel=0.05)
    assert frc.min() < fc
    _no_warnings(d)


# -- end stops ------------------------------------------------------------------
@pytest.mark.parametrize("sign", [1.0, -1.0])
def test_hard_stops_hold(sign):
    """Full bus voltage (motor force at its 162 N limit) plus 200 N external push into the stop."""
    m, d = _load()
    lo, hi = m.jnt_range[m.joint("stroke").id]
    assert (lo, hi) == (-0.03, 0.03)
    h = m.opt.timestep
    vmax = m.actuator_ctrlrange[m.actuator("motor").id, 1]
    d.ctrl[m.actuator_ctrladr[m.actuator("motor").id]] = sign * vmax
    d.qfrc_applied[0] = sign * 200.0
    xs = np.empty(int(round(0.5 / h)))
    for i in range(xs.size):
        mujoco.mj_step(m, d)
        xs[i] = d.qpos[0]
    assert np.max(np.abs(xs)) < 0.0325          # documented: 1.83 mm dynamic overshoot at impact
    assert abs(xs[-1]) < 0.0301                 # documented: 27 um static penetration
    assert abs(d.actuator_force[m.actuator("motor").id]) == pytest.approx(162.4)
    _no_warnings(d)


# -- the drive ------------------------------------------------------------------
def _bound_drive(**params):
    m, d = _load()
    drive = CascadedDrive(**params)
    drive.bind(m, d)
    return m, d, drive


def test_drive_tracks_10hz_and_has_the_designed_bandwidth():
    fr = frequency_response([10.0], amplitude_m=1e-3)
    g, ph = fr["magnitude"][0], fr["phase_deg"][0]
    assert 0.9 < g < 1.0, g            # documented: 0.95 (-0.44 dB)
    assert -25.0 < ph < -12.0, ph      # documented: -18.7 deg
    fr = frequency_response([25.0, 31.6, 39.8, 50.0], amplitude_m=1e-3)
    bw = bandwidth_3db(fr["freq_hz"], fr["magnitude"])
    assert bw is not None and 30.0 <= bw <= 50.0, bw     # documented: 36 Hz


def test_drive_saturates_the_demand_at_25mm():
    m, d, drive = _bound_drive()
    h = m.opt.timestep
    for _ in range(int(0.3 / h)):
        drive.step(d.time, 0.040)
        mujoco.mj_step(m, d)
    assert drive.saturated
    assert d.qpos[0] == pytest.approx(0.025, abs=5e-6)
    for _ in range(int(0.3 / h)):
        drive.step(d.time, -0.1)
        mujoco.mj_step(m, d)
    assert drive.saturated and d.qpos[0] == pytest.approx(-0.025, abs=5e-6)
    for _ in range(int(0.3 / h)):
        drive.step(d.time, 0.010)
        mujoco.mj_step(m, d)
    assert not drive.saturated
    assert d.qpos[0] == pytest.approx(0.010, abs=3e-6)     # integral action: within the encoder's counts
    _no_warnings(d)


def test_drive_limits_current_and_velocity():
    m, d, drive = _bound_drive(velocity_limit_m_s=0.5)
    h = m.opt.timestep
    ia = m.actuator("motor").id
    iact = m.actuator_actadr[ia]
    vmax = imax = 0.0
    for _ in range(int(0.2 / h)):
        drive.step(d.time, 0.02)
        mujoco.mj_step(m, d)
        vmax = max(vmax, abs(d.qvel[0]))
        imax = max(imax, abs(d.act[iact]))
    assert vmax < 0.55
    assert imax < drive.current_limit_a * 1.05
    assert abs(drive.current_demand) <= drive.current_limit_a


def test_drive_parameters_are_checked():
    with pytest.raises(TypeError, match="kp_position"):
        CascadedDrive(kp_position=10.0)
    with pytest.raises(ValueError, match="kp_pos"):
        CascadedDrive(kp_pos=-1.0)
    with pytest.raises(ValueError, match="friction_comp_source"):
        CascadedDrive(friction_comp_source="both")
    m, d = _load()
    with pytest.raises(ValueError, match="not an integer multiple"):
        CascadedDrive(loop_hz=3000.0).bind(m, d)
    with pytest.raises(ValueError, match="no actuator named"):
        CascadedDrive(actuator="nope").bind(m, d)
    with pytest.raises(ValueError, match="exactly one control"):
        CascadedDrive(actuator="guide_friction").bind(m, d)
    drive = CascadedDrive(kp_pos=150)       # TOML ints are fine
    desc = drive.describe()
    assert desc["kp_pos"] == 150.0 and desc["drive"] == "CascadedDrive"
    assert {"kp_pos", "kp_vel", "ki_vel", "friction_comp_n"} <= set(drive.tunable)
    drive.set_param("friction_comp_n", 2.0)
    assert drive.friction_comp_n == 2.0
    with pytest.raises(ValueError):
        drive.set_param("bus_voltage_v", 10.0)       # not tunable
    with pytest.raises(ValueError):
        drive.set_param("kp_vel", -5.0)              # rejected, old value kept
    assert drive.kp_vel == CascadedDrive().kp_vel


def test_make_drive_builds_the_cascaded_drive():
    from rig.sim.drives import make_drive
    drive = make_drive("cascaded", {"kp_pos": 100.0, "encoder_resolution_m": 5e-7})
    assert isinstance(drive, CascadedDrive) and drive.encoder_resolution_m == 5e-7


def test_encoder_quantizes_the_drive_position():
    """A demand between two counts settles within one count, not on the demand."""
    m, d, drive = _bound_drive(encoder_resolution_m=1e-5)
    h = m.opt.timestep
    for _ in range(int(0.3 / h)):
        drive.step(d.time, 0.001305)
        mujoco.mj_step(m, d)
    assert abs(d.qpos[0] - 0.001305) < 1e-5


# -- rig characterize -----------------------------------------------------------
def test_characterize_quick_writes_its_outputs(tmp_path, capsys):
    import argparse
    import json

    from rigcli import characterize

    parser = argparse.ArgumentParser(prog="rig")
    characterize.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(["characterize", "--quick", "--out", str(tmp_path)])
    assert args.func(args) == 0
    out = json.loads((tmp_path / "characterize.json").read_text())
    qs, fr = out["quasi_static"], out["frequency_response"]
    assert abs(qs["error_k_pct"]) < 3 and abs(qs["error_k3_pct"]) < 3
    assert 30.0 <= fr["bandwidth_3db_hz"] <= 50.0
    assert len(fr["freq_hz"]) == len(fr["magnitude_db"]) == len(fr["phase_deg"]) >= 8
    assert fr["freq_hz"][0] == 1.0 and fr["freq_hz"][-1] == 50.0
    for f in ("force_displacement.png", "bode.png", "frequency_response.csv"):
        assert (tmp_path / f).stat().st_size > 0
    assert "Table 3" in capsys.readouterr().out
