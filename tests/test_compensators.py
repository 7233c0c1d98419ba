"""Each compensator kind against a closed form or its paper's own example.

* none and gain: ``u = y_vir`` and ``u = g y_vir``, exactly;
* Horiuchi's polynomial prediction: the paper's weights ``4, -6, 4, -1``, and the extrapolation
  is exact on a cubic (and only up to its order);
* the adaptive time series: on an actuator that is a pure gain and delay, its coefficients go to
  the closed form ``a0 = 1/g, a1 = tau/g, a2 = tau^2/(2 g)`` and the tracking error vanishes; the
  Cramer solve of its normal equations is numpy's;
* the passivity observer and controller: on a scripted active interface the observed energy
  never goes below zero (and exactly its cap lets it, when alpha is capped);
* the identification's delay estimate: the phase lag of a scripted y_exp over the frequency;
* the band-limited random excitation: seeded, its RMS and band exact, and the virtual
  component's RMS response (Parseval) equals the harmonic response for a one-line spectrum.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.compensators import (AdaptiveTimeSeries, ConstantGain, NoCompensation, PassivityController,
                                     PolynomialPredictor, extrapolation_weights, make_compensator)
from testconfig.schema import AtsParams, GainParams, NoneParams, PolynomialParams


def test_none_and_gain_are_the_virtual_displacement_and_a_multiple_of_it():
    none = NoCompensation(NoneParams(), 2, 1e-3)
    gain = ConstantGain(GainParams(gain=1.7), 2, 1e-3)
    out = np.zeros(2)
    y = np.array([0.003, -0.001])
    assert np.array_equal(none.step(y, np.zeros(2), np.zeros(2), out), y)
    assert np.array_equal(gain.step(y, np.zeros(2), np.zeros(2), out), 1.7 * y)
    assert make_compensator("harmonic", None, 1, 1e-3) is None
    with pytest.raises(ValueError, match="compensator.kind"):
        make_compensator("nope", None, 1, 1e-3)


def test_horiuchi_weights_are_the_papers():
    assert extrapolation_weights(1.0, 3).tolist() == [4.0, -6.0, 4.0, -1.0]
    assert extrapolation_weights(1.0, 1).tolist() == [2.0, -1.0]
    assert np.allclose(extrapolation_weights(0.0, 3), [1, 0, 0, 0])


@pytest.mark.parametrize("step_s,tau", [(0.0, 3.7e-3), (3e-3, 11.2e-3), (1e-3, 0.4e-3)])
def test_the_polynomial_extrapolation_is_exact_on_a_cubic(step_s, tau):
    dt = 1e-3
    c = (2e-3, -0.4, 13.0, -250.0)                     # m, m/s, m/s^2, m/s^3

    def cubic(t):
        return c[0] + c[1] * t + c[2] * t ** 2 + c[3] * t ** 3

    p = PolynomialPredictor(PolynomialParams(order=3, delay_source="given", delay_s=tau, step_s=step_s), 1, dt)
    p.start(None)
    out = np.zeros(1)
    t0 = 0.05                                          # the history before the cubic: it starts at t0
    worst = 0.0
    for k in range(200):
        t = t0 + k * dt
        p.step(np.array([cubic(t)]), np.zeros(1), np.zeros(1), out)
        if k >= 3 * p.m:
            worst = max(worst, abs(out[0] - cubic(t + tau)) / abs(cubic(t + tau)))
    assert worst < 1e-9
    assert p.coefficients[0] == pytest.approx(tau) and p.coefficients[1] == pytest.approx(tau / (p.m * dt))


def test_the_extrapolation_is_exact_only_up_to_its_order():
    dt, tau = 1e-3, 5e-3
    errs = {}
    for order in (1, 2, 3):
        p = PolynomialPredictor(PolynomialParams(order=order, delay_source="given", delay_s=tau), 1, dt)
        p.start(None)
        out = np.zeros(1)
        for k in range(50):
            t = k * dt
            p.step(np.array([t ** 2]), np.zeros(1), np.zeros(1), out)
        errs[order] = abs(out[0] - (49 * dt + tau) ** 2)
    # the line through t - dt and t misses (t + tau)^2 by tau (tau + dt)
    assert errs[2] < 1e-15 and errs[3] < 1e-15 and errs[1] == pytest.approx(tau * (tau + dt), rel=1e-9)


def test_the_delay_comes_from_the_identification_or_is_given():
    p = PolynomialPredictor(PolynomialParams(), 1, 1e-4)
    with pytest.raises(ValueError, match="compensator.params.delay_source"):
        p.start(None)
    p.start([2e-3])
    assert p.coefficients[0] == 2e-3
    p2 = PolynomialPredictor(PolynomialParams(delay_source="given", delay_s=1e-3, delay_scale=1.5), 1, 1e-4)
    p2.start([9.0])                                    # given wins over the identified one
    assert p2.coefficients[0] == pytest.approx(1.5e-3)


def _signal(t):
    """Three sinusoids (m, m/s): regressors x, x', x'' are not collinear."""
    w = 2 * math.pi * np.array([2.0, 3.3, 5.1])
    a = np.array([1.0e-3, 0.6e-3, 0.3e-3])
    return float(np.sum(a * np.cos(w * t))), float(np.sum(-a * w * np.sin(w * t)))


def test_the_adaptive_time_series_finds_the_inverse_of_a_gain_and_delay():
    """Chae et al.'s coefficients for y_exp[k] = g u[k - d]: u = (1/g) x_m(t + tau) ~ (1/g)(x + tau x' + tau^2/2 x'')."""
    dt, g, d = 1e-3, 0.8, 10
    tau = d * dt
    ats = AdaptiveTimeSeries(AtsParams(delay_source="given", delay_s=0.0, window_s=1.0, skip=4, threshold_m=0.0),
                             1, dt)
    ats.start(None)
    assert ats.coefficients.tolist() == [1.0, 0.0, 0.0]
    out = np.zeros(1)
    u_hist = [0.0] * d
    gaps = []
    for k in range(12000):
        t = k * dt
        y, v = _signal(t)
        y_exp = g * u_hist[-d]                        # the command of d ticks ago
        ats.step(np.array([y]), np.array([v]), np.array([y_exp]), out)
        u_hist.append(out[0])
        if k > 10000:
            gaps.append((y - y_exp) / 1.9e-3)
    a0, a1, a2 = ats.coefficients
    assert ats.updates > 1000
    assert a0 == pytest.approx(1 / g, rel=0.01)
    assert a1 == pytest.approx(tau / g, rel=0.03)
    assert a2 == pytest.approx(tau ** 2 / (2 * g), rel=0.15)
    assert max(abs(x) for x in gaps) < 0.01               # 1 % of the signal's peak


def test_the_ats_solve_is_numpys_and_respects_its_bounds():
    rng = np.random.default_rng(3)
    ats = AdaptiveTimeSeries(AtsParams(delay_source="given", window_s=0.02, skip=1, threshold_m=0.0,
                                       a0_range=(-10.0, 10.0), a1_range=(-10.0, 10.0), a2_range=(-10.0, 10.0),
                                       max_rate=(1e9, 1e9, 1e9)), 1, 1e-3)
    ats.start(None)
    X = rng.standard_normal((ats.n_window, 3)) * [1.0, 0.5, 2.0]
    A = np.array([1.3, -0.2, 0.05])
    rows = ats.buf[2 * ats.L:, 0:4]
    rows[:, :3] = X
    rows[:, 3] = X @ A
    ats._fit(0)
    np.testing.assert_allclose(ats.coefficients, np.linalg.lstsq(X, X @ A, rcond=None)[0], rtol=1e-9)
    tight = AdaptiveTimeSeries(AtsParams(delay_source="given", window_s=0.02, skip=1, threshold_m=0.0,
                                         a0_range=(0.9, 1.1), max_rate=(1.0, 1e9, 1e9)), 1, 1e-3)
    tight.start(None)
    tight.buf[2 * tight.L:, 0:4] = rows
    tight._fit(0)
    assert tight.coefficients[0] == pytest.approx(1.0 + 1.0 * tight.h)      # rate limit: 1/s over one update
    assert 0.0 <= tight.coefficients[1] and tight.coefficients[2] <= 1.25e-3


def test_the_passivity_controller_keeps_the_observed_energy_nonnegative_on_an_active_interface():
    """A scripted active interface (P_in < 0 on average): E_in falls, E_obs with the controller never below 0."""
    dt = 1e-4
    pc = PassivityController(math.inf, dt, 1)
    e_in = 0.0
    lowest = math.inf
    acted = 0
    for k in range(20000):
        t = k * dt
        p_in = -0.4 + 0.6 * math.sin(2 * math.pi * 7 * t)          # W: puts energy out most of the time
        v = 0.05 * math.cos(2 * math.pi * 3 * t) + 0.01            # m/s, never zero
        a = pc.step(p_in, [v])
        e_in += p_in * dt
        lowest = min(lowest, pc.energy)
        acted += a > 0
    assert e_in < -0.5 and acted > 1000
    assert lowest >= 0.0
    # capped: it dissipates at most alpha_max v^2 dt per tick, and E_obs may go below 0 by the rest
    capped = PassivityController(5.0, dt, 1)
    e = capped.step(-1.0, [0.1])
    assert capped.alpha == 5.0 and e == 5.0 and capped.energy == pytest.approx(-1.0 * dt + 5.0 * 0.01 * dt)


def test_the_passivity_controller_in_the_loop_on_a_delayed_spring(numerical_cfg):
    """Closed loop: a rig that is a pure delay and a spring (active at this frequency) under kind none.

    Without the controller the transfer system puts energy out; with it the observer's energy stays >= 0
    on every tick, compiled as the reference.
    """
    from controller.compiled import CompiledController
    from controller.hybrid import HybridController
    from runner.build import build_controller
    rows, layouts = {}, {}
    for name, extra in (("off", ()), ("on", ("compensator.passivity.enabled=true", "compensator.passivity.alpha_max=inf"))):
        cfg = numerical_cfg('compensator.kind="none"', *extra)
        for compiled in (False, True):
            c = build_controller(cfg, compiled=compiled)
            assert isinstance(c, CompiledController if compiled else HybridController)
            c.start_adaptation(np.eye(2))
            d, k_e = 40, 800.0                      # 4 ms delay, a 800 N/m spring on the rig side
            u_hist = [0.0] * (d + 1)
            out = []
            for k in range(20000):
                y_exp = u_hist[-d - 1]
                row = c.layout.new_row()
                u = c.step(np.array([y_exp]), np.array([k_e * y_exp]), row)
                u_hist.append(float(u[0]))
                out.append(row.copy())
            rows[name, compiled] = np.array(out)
            layouts[name] = c.layout
    assert "pc_energy" not in layouts["off"].offset                      # only in a run that has the controller
    for compiled in (False, True):
        off, on = rows["off", compiled], rows["on", compiled]
        assert np.min(off[:, layouts["off"].offset["energy_in"]]) < -1e-3  # an active interface
        assert np.min(on[:, layouts["on"].offset["pc_energy"]]) >= 0.0
        assert np.max(on[:, layouts["on"].offset["pc_alpha"]]) > 0.0
    np.testing.assert_allclose(rows["on", True], rows["on", False], rtol=0, atol=1e-12 * np.abs(rows["on", False]).max())


def test_the_identifications_delay_is_the_phase_lag_over_the_frequency():
    from controller.identification import HarmonicIdentifier
    w, dt, lag = 2 * math.pi * 20.0, 1e-4, 0.7          # rad/s, s, rad
    ident = HarmonicIdentifier([w], 1, dt, 1e-3, 0.1, 0.2)
    for k in range(ident.n_ticks):
        u = ident.demand(k)[0]
        a = ident.amplitude
        y_exp = 0.8 * a * math.cos(w * k * dt - lag) if k * dt > 0.05 else 0.8 * u
        ident.record(k, np.array([0.0]), np.array([y_exp]))
    A = ident.actuator_response()[0, 0, 0]
    assert abs(A) == pytest.approx(0.8, rel=1e-6)
    assert ident.delay_estimate()[0] == pytest.approx(lag / w, rel=1e-6)


def test_the_random_excitation_is_seeded_band_limited_and_of_its_rms():
    from controller.excitation import band_limited_noise, response_rms
    dt, n = 1e-3, 20000
    a = band_limited_noise(n, dt, (2.0, 20.0), [3.0, 1.0], seed=5)
    b = band_limited_noise(n, dt, (2.0, 20.0), [3.0, 1.0], seed=5)
    assert np.array_equal(a, b) and a.shape == (n, 2)
    np.testing.assert_allclose(np.sqrt(np.mean(a ** 2, axis=0)), [3.0, 1.0], rtol=1e-12)
    f = np.fft.rfftfreq(n, dt)
    spec = np.abs(np.fft.rfft(a[:, 0]))
    assert spec[(f < 2.0) | (f > 20.0)].max() < 1e-9 * spec.max()
    assert not np.array_equal(a, band_limited_noise(n, dt, (2.0, 20.0), [3.0, 1.0], seed=6))
    # one spectral line (7 Hz): the RMS response is the harmonic one over sqrt(2)
    one = band_limited_noise(n, dt, (7.0, 7.0), [2.0], seed=1)
    M, D, K, G = [[1.0]], [[10.0]], [[1000.0]], [[1.0]]
    w = 2 * math.pi * 7.0
    amp = 2.0 * math.sqrt(2) / abs(1000.0 - w ** 2 + 1j * 10.0 * w)
    assert response_rms(M, D, K, G, one, dt)[0] == pytest.approx(amp / math.sqrt(2), rel=1e-9)
