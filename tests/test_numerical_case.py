"""The numerical-case MJCF and the identification of P_gu against closed forms (Table 1)."""
from __future__ import annotations

import math

import mujoco
import numpy as np
import pytest

from controller.identification import response_from_p_gu
from controller.plants import lumped_mass_gap_response
from experiments.numerical_study import plant_parameters
from models_mjcf import model_path
from runner.loop import run_hybrid_test

TABLE1 = {"m_act": 0.1, "d_act": 1.0, "k_act": 100.0, "m_exp": 0.02, "d_exp": 0.05, "k_exp": 1000.0}


def test_model_carries_table1(numerical_cfg):
    assert plant_parameters(numerical_cfg()) == pytest.approx(TABLE1, rel=1e-12)


def _free_response(demand: float, x0: float, seconds: float):
    m = mujoco.MjModel.from_xml_path(str(model_path("numerical_case")))
    d = mujoco.MjData(m)
    d.qpos[0] = x0
    d.ctrl[0] = demand
    n = int(seconds / m.opt.timestep)
    x = np.empty(n)
    lam = np.empty(n)
    acc = np.empty(n)
    vel = np.empty(n)
    for i in range(n):
        mujoco.mj_step(m, d)
        x[i] = d.sensordata[m.sensor("encoder").adr[0]]
        lam[i] = d.sensordata[m.sensor("load_cell").adr[0]]
        vel[i] = d.qvel[0]
        acc[i] = d.qacc[0]
    return m, x, lam, vel, acc


def test_natural_frequency_and_damping_against_analytic():
    """Free vibration with the demand held: omega_n = sqrt((k_act+k_exp)/(m_act+m_exp))."""
    m, x, *_ = _free_response(0.0, 1e-3, 2.0)
    dt = m.opt.timestep
    k, mass, c = 1100.0, 0.12, 1.05
    wn = math.sqrt(k / mass)
    zeta = c / (2 * math.sqrt(k * mass))
    wd = wn * math.sqrt(1 - zeta**2)
    # zero crossings give the damped frequency
    s = np.signbit(x)
    idx = np.nonzero(s[1:] != s[:-1])[0]
    t_cross = (idx + x[idx] / (x[idx] - x[idx + 1])) * dt
    wd_meas = math.pi / np.mean(np.diff(t_cross))
    assert wd_meas == pytest.approx(wd, rel=2e-3)
    # logarithmic decrement gives the damping ratio
    peaks = [np.max(np.abs(x[int(i * 2 * math.pi / wd / dt):int((i + 1) * 2 * math.pi / wd / dt)])) for i in range(10)]
    delta = math.log(peaks[1] / peaks[8]) / 7
    assert delta / (2 * math.pi) == pytest.approx(zeta, rel=0.03)


def test_static_deflection_and_load_cell():
    """u held: x = k_act u / (k_act + k_exp); the load cell reads lambda = k_exp x."""
    m, x, lam, *_ = _free_response(0.011, 0.0, 6.0)
    assert x[-1] == pytest.approx(100.0 * 0.011 / 1100.0, rel=1e-4)
    assert lam[-1] == pytest.approx(1000.0 * x[-1], rel=1e-4)


def test_load_cell_reads_the_force_on_the_experimental_component():
    """lambda = m_exp x'' + d_exp x' + k_exp x at every step of a free vibration."""
    _, x, lam, vel, acc = _free_response(0.0, 2e-3, 0.3)
    expect = 0.02 * acc + 0.05 * vel + 1000.0 * x
    assert np.max(np.abs(lam - expect)) < 1e-3 * np.max(np.abs(lam))


@pytest.mark.parametrize("settle,record", [(30.0, 20.0), (3.0, 2.0)])
def test_identified_p_gu_matches_analytic_h_u(numerical_cfg, settle, record):
    """The identification (Eq. 8) recovers H_u(Omega) of the Table 1 plant, with 50 s and with 5 s.

    The remaining phase error, about 1.9 deg, is the discrete loop itself
    (half a sample of zero-order hold plus semi-implicit Euler at
    Omega dt = 0.031 rad); the tolerance admits it, a wrong sign, a swapped
    cos/sin or a missing virtual coupling (a 10 % change of |H|) does not.
    """
    cfg = numerical_cfg(f"identification.settle_s={settle}", f"identification.record_s={record}")
    res = run_hybrid_test(cfg, None, identify_only=True)
    H = response_from_p_gu(np.array(res.p_gu), 1, 1)[0, 0, 0]
    Ha = lumped_mass_gap_response([[0.1]], [[0.05]], [[1000.0]], [[1.0]], TABLE1, 2 * math.pi * 50)[0, 0]
    assert abs(H) / abs(Ha) - 1 == pytest.approx(0, abs=2e-3)
    phase = math.degrees(np.angle(H / Ha))
    assert -2.5 < phase < 0.0
    # the discrete-time correction explains the phase: one sample of lag at 50 Hz is 1.8 deg
    assert abs(phase + math.degrees(2 * math.pi * 50 * 1e-4)) < 0.5
