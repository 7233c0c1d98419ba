"""The tracking metrics of runner.metrics against closed forms, and the loop's figures as the log's.

* the cross-correlation delay of a delayed signal (harmonic and random, a fraction of a sample);
* the amplitude and phase error at each harmonic of a scaled and shifted signal;
* RMS and peak of the gap over those of y_vir, and the passivity controller's dissipation, of
  scripted rows;
* a run of a non-harmonic kind with the passivity controller: the metrics of the loop and of its
  log (``rig log summary``) agree figure for figure, and the summary prints them.
"""
from __future__ import annotations

import json
import math

import numpy as np
import pytest

from controller.record import TickLayout
from runner.metrics import RunMetrics, harmonic_errors, metrics_of_ticks, tracking_delay


def _shifted(x: np.ndarray, shift: float) -> np.ndarray:
    """``x`` delayed by ``shift`` samples (a periodic signal, by a phase ramp in its spectrum)."""
    X = np.fft.rfft(x)
    k = np.arange(len(X))
    return np.fft.irfft(X * np.exp(-2j * np.pi * k * shift / len(x)), n=len(x))


@pytest.mark.parametrize("shift", [0.0, 3.37, 12.6, -4.2])
def test_the_delay_of_a_delayed_signal(shift):
    dt, n = 1e-4, 20000
    t = np.arange(n) * dt
    y = 1e-3 * np.cos(2 * np.pi * 10 * t) + 0.3e-3 * np.sin(2 * np.pi * 30 * t)     # 20000 ticks: whole periods
    tau = tracking_delay(y, _shifted(y, shift), dt, 500)
    assert tau == pytest.approx(shift * dt, abs=0.02 * dt)


def test_the_delay_of_band_limited_noise():
    from controller.excitation import band_limited_noise
    dt = 1e-4
    y = band_limited_noise(40000, dt, (2.0, 40.0), [1e-3], seed=2)[:, 0]
    assert tracking_delay(y, _shifted(y, 25.4), dt, 500) == pytest.approx(25.4 * dt, abs=0.1 * dt)
    assert tracking_delay(np.zeros(100), y[:100], dt, 10) is None


def test_amplitude_and_phase_error_at_each_harmonic():
    dt, n = 1e-4, 10000
    t = np.arange(n) * dt
    w = 2 * np.pi * np.array([10.0, 20.0, 30.0])
    yv = 2e-3 * np.cos(w[0] * t) + 0.5e-3 * np.cos(w[1] * t + 0.3)
    ye = (0.9 * 2e-3 * np.cos(w[0] * t - math.radians(12)) + 1.2 * 0.5e-3 * np.cos(w[1] * t + 0.3 + math.radians(5))
          + 1e-4)                                                   # an offset is not an error
    amp, ph = harmonic_errors(t, yv[:, None], ye[:, None], w)
    assert amp[0] == pytest.approx(-0.1, abs=1e-9) and ph[0] == pytest.approx(-12.0, abs=1e-7)
    assert amp[1] == pytest.approx(0.2, abs=1e-9) and ph[1] == pytest.approx(5.0, abs=1e-7)
    assert amp[2] is None and ph[2] is None                       # y_vir has no third harmonic


def test_rms_peak_and_dissipation_of_scripted_rows():
    lay = TickLayout(1, 1, 1, passivity=True)
    dt, n = 1e-3, 6000
    t = np.arange(n) * dt
    rows = np.zeros((n, lay.width))
    rows[:, lay.offset["t"]] = t
    rows[:, lay.offset["phase"]] = 1.0
    rows[:, lay.offset["nu"]] = 1.0
    yv = 1e-3 * np.sin(2 * np.pi * 5 * t)
    ye = 0.8 * yv
    rows[:, lay.offset["y_vir"]] = yv
    rows[:, lay.offset["y_exp"]] = ye
    rows[:, lay.offset["gap"]] = yv - ye
    rows[:, lay.offset["energy_in"]] = -0.2
    rows[:, lay.offset["pc_energy"]] = 0.05
    m = RunMetrics(lay, dt, 5.0, y_amp=1e-3, passivity=True)
    for a in range(0, n, 700):                                    # in blocks, as the loop hands them over
        m.add(rows[a:a + 700])
    r = m.result()
    assert r["gap_rms_over_vir"] == pytest.approx(0.2, rel=1e-12)
    assert r["gap_rms_over_vir_final"] == pytest.approx(0.2, rel=1e-12)
    assert r["gap_peak_over_vir"] == pytest.approx(0.2, rel=1e-12)
    assert r["tracking_delay_s"] == pytest.approx(0.0, abs=1e-9)
    assert r["harmonic_amp_error"][0] == pytest.approx(-0.2, abs=1e-9)
    assert r["harmonic_phase_error_deg"][0] == pytest.approx(0.0, abs=1e-7)
    assert r["pc_dissipated_j"] == pytest.approx(0.25)
    assert RunMetrics(lay, dt, 5.0).result() == {"adaptation_ticks": 0}
    off = RunMetrics(lay, dt, 5.0, harmonic=False)
    off.add(rows)
    assert off.result()["harmonic_amp_error"] is None and off.result()["pc_dissipated_j"] is None


def test_the_loop_and_the_log_agree_figure_for_figure(numerical_cfg, numerical_p_gu, tmp_path, capsys):
    """The passivity controller on u = y_vir: run metrics, metrics of the log, rig log summary."""
    from rigcli.main import main
    from runlog import read_ticks
    from runner.loop import run_hybrid_test
    cfg = numerical_cfg("run.duration_s=1.5", "run.name=track", 'compensator.kind="none"',
                        "compensator.passivity.enabled=true", "compensator.passivity.alpha_max=100.0")
    res = run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu)
    m = res.metrics
    for k in ("gap_rms_over_vir", "gap_rms_over_vir_final", "gap_peak_over_vir", "tracking_delay_s",
              "pc_dissipated_j", "energy_outflow_j"):
        assert isinstance(m[k], float), k
    assert len(m["harmonic_amp_error"]) == len(m["harmonic_phase_error_deg"]) == 1
    assert metrics_of_ticks(read_ticks(res.log_path), cfg, y_amp=m["y_amp_m"]) == m
    assert main(["log", "summary", res.log_path, "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    assert s["metrics"] == json.loads(json.dumps(m))
    assert main(["log", "summary", res.log_path]) == 0
    text = capsys.readouterr().out
    for k in ("tracking_delay_s", "gap_rms_over_vir", "harmonic_phase_error_deg", "pc_dissipated_j"):
        assert k in text
