import math

import numpy as np
import pytest
import scipy.signal

from controller.basis import HarmonicBasis
from controller.identification import (
    HarmonicIdentifier,
    fit_harmonics,
    p_gu_from_response,
    response_from_p_gu,
)

TWO_PI = 2.0 * np.pi


def test_fit_harmonics_1d_and_2d():
    rng = np.random.default_rng(3)
    omegas = TWO_PI * np.array([7.0, 14.0, 21.0])
    t = np.arange(0.0, 0.8, 1e-3) + 12.3
    c = rng.normal(size=(3, 2)) + 1j * rng.normal(size=(3, 2))
    offset = np.array([0.4, -1.2])
    sig = offset + sum(np.real(c[i] * np.exp(1j * w * t)[:, None]) for i, w in enumerate(omegas))
    got = fit_harmonics(t, sig, omegas)
    assert got.shape == (3, 2)
    np.testing.assert_allclose(got, c, rtol=0, atol=1e-10)
    got1 = fit_harmonics(t, sig[:, 1], omegas)
    assert got1.shape == (3,)
    np.testing.assert_allclose(got1, c[:, 1], rtol=0, atol=1e-10)
    with pytest.raises(ValueError, match="signal"):
        fit_harmonics(t, sig[:-1], omegas)


def test_p_gu_identity_with_known_h():
    """For u = W theta, the steady gap Re(H U e^{jwt}) equals W P_gu theta (Eq. 8)."""
    rng = np.random.default_rng(4)
    n_om, n = 3, 2
    omegas = TWO_PI * 5.0 * np.arange(1, n_om + 1)
    H = rng.normal(size=(n_om, n, n)) + 1j * rng.normal(size=(n_om, n, n))
    P = p_gu_from_response(H)
    assert P.shape == (2 * n * n_om, 2 * n * n_om)
    b = HarmonicBasis(omegas, n)
    theta = rng.normal(size=b.n_theta)
    th = theta.reshape(n_om, 2, n)
    for t in rng.uniform(0.0, 5.0, size=7):
        # independent: u_i = Re((theta_c + j theta_s) e^{jwt}); g = sum Re(H_i U_i e^{jwt})
        g = sum(np.real(H[i] @ (th[i, 0] + 1j * th[i, 1]) * np.exp(1j * w * t))
                for i, w in enumerate(omegas))
        u = sum(np.real((th[i, 0] + 1j * th[i, 1]) * np.exp(1j * w * t))
                for i, w in enumerate(omegas))
        np.testing.assert_allclose(b.output(t, theta), u, atol=1e-12)
        np.testing.assert_allclose(b.matrix(t) @ P @ theta, g, atol=1e-12)


def test_p_gu_structure_and_inverse():
    rng = np.random.default_rng(5)
    H = rng.normal(size=(2, 3, 3)) + 1j * rng.normal(size=(2, 3, 3))
    P = p_gu_from_response(H)
    # off-diagonal (cross-harmonic) blocks are zero, diagonal blocks are [[Re, -Im], [Im, Re]]
    np.testing.assert_array_equal(P[:6, 6:], 0.0)
    np.testing.assert_array_equal(P[6:, :6], 0.0)
    blk = P[6:, 6:]
    np.testing.assert_array_equal(blk[:3, :3], H[1].real)
    np.testing.assert_array_equal(blk[:3, 3:], -H[1].imag)
    np.testing.assert_array_equal(blk[3:, :3], H[1].imag)
    np.testing.assert_array_equal(blk[3:, 3:], H[1].real)
    np.testing.assert_array_equal(response_from_p_gu(P, 2, 3), H)
    # SISO shortcut: 1-D H
    P1 = p_gu_from_response(np.array([2.0 - 1.0j]))
    np.testing.assert_array_equal(P1, [[2.0, 1.0], [-1.0, 2.0]])
    with pytest.raises(ValueError, match="P_gu"):
        response_from_p_gu(P, 3, 3)


# ---------------------------------------------------------------------------
# identification on analytic plants simulated in discrete time

def siso_plant():
    """Actuator-like second-order lag, gap = -x: x'' + 2 z w x' + w^2 x = w^2 u."""
    wn, z = TWO_PI * 30.0, 0.3
    A = np.array([[0.0, 1.0], [-wn ** 2, -2 * z * wn]])
    B = np.array([[0.0], [wn ** 2]])
    C = np.array([[-1.0, 0.0]])
    return A, B, C


def mimo_plant():
    """Two masses on actuator springs, coupled by a spring; gap = x_virtual_fixed - x."""
    m1, m2, ka, kc, d = 0.5, 0.3, 2.0e4, 5.0e3, 40.0
    M = np.diag([m1, m2])
    K = np.array([[ka + kc, -kc], [-kc, ka + kc]])
    D = d * np.eye(2)
    Mi = np.linalg.inv(M)
    A = np.block([[np.zeros((2, 2)), np.eye(2)], [-Mi @ K, -Mi @ D]])
    B = np.vstack([np.zeros((2, 2)), Mi @ (ka * np.eye(2))])
    C = np.hstack([-np.eye(2), np.zeros((2, 2))])
    return A, B, C


def run_identification(ident, A, B, C, dt, noise=0.0, seed=0):
    Ad, Bd, Cd, _, _ = scipy.signal.cont2discrete((A, B, C, 0 * C @ B), dt, method="zoh")
    x = np.zeros(A.shape[0])
    rng = np.random.default_rng(seed)
    u_log = np.empty((ident.n_ticks + 5, B.shape[1]))
    for k in range(ident.n_ticks + 5):
        g = Cd @ x  # measure, then command (strictly proper loop, as in the hybrid loop)
        if noise:
            g = g + noise * rng.normal(size=g.shape)
        ident.record(k, g)
        u = ident.demand(k)
        u_log[k] = u
        x = Ad @ x + Bd @ u
    return (Ad, Bd, Cd), u_log


def discrete_response(Ad, Bd, Cd, omega, dt):
    z = np.exp(1j * omega * dt)
    return Cd @ np.linalg.solve(z * np.eye(Ad.shape[0]) - Ad, Bd)


def continuous_response(A, B, C, omega):
    return C @ np.linalg.solve(1j * omega * np.eye(A.shape[0]) - A, B)


def assert_mag_phase(H, H_ref, rel_mag=5e-3, deg=0.5):
    mag = np.abs(H) / np.abs(H_ref)
    ph = np.degrees(np.angle(H / H_ref))
    assert np.all(np.abs(mag - 1.0) < rel_mag), mag
    assert np.all(np.abs(ph) < deg), ph


def test_identify_siso_two_harmonics():
    dt = 1e-4
    omegas = TWO_PI * np.array([20.0, 40.0])
    A, B, C = siso_plant()
    ident = HarmonicIdentifier(omegas, 1, dt, amplitude=1e-3, settle_s=0.3, record_s=0.5)
    (Ad, Bd, Cd), _ = run_identification(ident, A, B, C, dt)
    assert ident.done(ident.n_ticks) and not ident.done(ident.n_ticks - 1)
    P, H = ident.result()
    assert H.shape == (2, 1, 1) and P.shape == (4, 4)
    for i, w in enumerate(omegas):
        # the sampled loop's exact response ...
        assert_mag_phase(H[i], discrete_response(Ad, Bd, Cd, w, dt), rel_mag=1e-4, deg=0.01)
        # ... and the analytic continuous one, with the zero-order hold's
        # half-sample lag accounted for (0.5 dt is 0.36 deg at 20 Hz)
        Hc = continuous_response(A, B, C, w) * np.exp(-0.5j * w * dt)
        assert_mag_phase(H[i], Hc)
    np.testing.assert_allclose(P, p_gu_from_response(H))
    q = ident.quality()
    assert q["max_relative_residual"] < 1e-3
    assert q["response_rms"][0] > 0.5e-3


def test_identify_two_inputs():
    dt = 1e-4
    omegas = TWO_PI * np.array([25.0])
    A, B, C = mimo_plant()
    ident = HarmonicIdentifier(omegas, 2, dt, amplitude=2e-3, settle_s=0.4, record_s=0.4)
    (Ad, Bd, Cd), _ = run_identification(ident, A, B, C, dt)
    P, H = ident.result()
    assert H.shape == (1, 2, 2) and P.shape == (4, 4)
    w = omegas[0]
    Hd = discrete_response(Ad, Bd, Cd, w, dt)
    assert abs(Hd[0, 1]) > 0.1 * abs(Hd[0, 0])  # the plant really is coupled
    assert_mag_phase(H[0], Hd, rel_mag=1e-4, deg=0.01)
    assert_mag_phase(H[0], continuous_response(A, B, C, w) * np.exp(-0.5j * w * dt))
    np.testing.assert_allclose(response_from_p_gu(P, 1, 2), H)


def test_one_fit_gives_the_gap_and_the_actuator_responses_of_separate_fits(monkeypatch):
    """The gap and y_exp of each input are fitted in one solve (it runs between two ticks of a real-time
    test); each equals its own fit, the quality is the gap's alone, and asking again fits nothing."""
    import controller.identification as I
    dt = 1e-4
    omegas = TWO_PI * np.array([25.0, 50.0])
    A, B, C = mimo_plant()
    ident = HarmonicIdentifier(omegas, 2, dt, amplitude=2e-3, settle_s=0.4, record_s=0.4)
    (Ad, Bd, Cd), _ = run_identification(ident, A, B, C, dt, noise=1e-5, seed=3)
    rng = np.random.default_rng(4)
    for j in range(2):                                  # a measured displacement unlike the gap
        ident._rec_y[j] = -2.0 * ident._rec[j] + 1e-4 * rng.standard_normal(ident._rec[j].shape) + 3e-4
    fits = []
    real = I._lstsq_fit
    monkeypatch.setattr(I, "_lstsq_fit", lambda *a: fits.append(a[1].shape) or real(*a))
    P, H = ident.result()
    Act, q, tau = ident.actuator_response(), ident.quality(), ident.delay_estimate()
    assert fits == [(ident.n_record, 4)] * 2            # one solve per input, gap and y_exp together
    ident.result(), ident.actuator_response(), ident.quality(), ident.delay_estimate()
    assert len(fits) == 2                               # cached until the next record
    for j in range(2):
        t = (j * ident.n_segment + ident.n_settle + np.arange(ident.n_record)) * dt
        np.testing.assert_allclose(H[:, :, j], fit_harmonics(t, ident._rec[j], omegas) / 2e-3, rtol=1e-10, atol=1e-14)
        np.testing.assert_allclose(Act[:, :, j], fit_harmonics(t, ident._rec_y[j], omegas) / 2e-3, rtol=1e-10,
                                   atol=1e-14)
        c, off, res, harm = real(t, ident._rec[j], omegas)
        np.testing.assert_allclose(q["residual_rms"][j], math.sqrt(np.mean(res ** 2)), rtol=1e-10)
        np.testing.assert_allclose(q["response_rms"][j], math.sqrt(np.mean(harm ** 2)), rtol=1e-10)
        np.testing.assert_allclose(q["offset"][j], off, rtol=1e-10, atol=1e-15)
    np.testing.assert_allclose(Act, -2.0 * H, rtol=0.05)
    lag = -np.angle(np.diag(Act[0]))
    np.testing.assert_allclose(tau, np.where(lag <= -0.5 * math.pi, lag + TWO_PI, lag) / omegas[0])
    ident.record(ident.n_ticks - ident.n_ramp - 1, np.zeros(2))
    ident.result()
    assert fits.count((ident.n_record, 4)) == 4         # a new record: fitted again


def test_quality_flags_noise():
    dt = 1e-4
    omegas = TWO_PI * np.array([20.0])
    A, B, C = siso_plant()
    ident = HarmonicIdentifier(omegas, 1, dt, amplitude=1e-3, settle_s=0.1, record_s=0.2)
    run_identification(ident, A, B, C, dt, noise=2e-4)
    q = ident.quality()
    # noise rms 2e-4 against a ~0.8e-3 rms response
    assert 0.1 < q["max_relative_residual"] < 0.5
    np.testing.assert_allclose(q["residual_rms"], [2e-4], rtol=0.1)


def test_demand_schedule():
    dt = 1e-3
    omegas = TWO_PI * np.array([10.0, 20.0])
    A = 0.5
    ident = HarmonicIdentifier(omegas, 3, dt, amplitude=A, settle_s=0.25, record_s=0.3)
    assert ident.n_ramp == 100  # one period of 10 Hz
    assert ident.n_segment == 550
    assert ident.n_ticks == 3 * 550 + 100
    u = np.array([ident.demand(k).copy() for k in range(-2, ident.n_ticks + 3)])
    k = np.arange(-2, ident.n_ticks + 3)
    probe = A * (np.cos(omegas[0] * k * dt) + np.cos(omegas[1] * k * dt))
    np.testing.assert_array_equal(u[:2], 0.0)
    np.testing.assert_array_equal(u[-3:], 0.0)
    for j in range(3):
        rec = slice(2 + j * 550 + 250, 2 + (j + 1) * 550)
        np.testing.assert_allclose(u[rec, j], probe[rec], atol=1e-12)
        others = [i for i in range(3) if i != j]
        np.testing.assert_array_equal(u[rec][:, others], 0.0)
    # smooth: no step anywhere (largest per-tick change bounded by the probe slope)
    max_slope = A * (omegas[0] + omegas[1]) * dt
    assert np.abs(np.diff(u, axis=0)).max() < 1.01 * max_slope
    assert np.abs(u[2]).max() == 0.0  # starts from zero


def test_result_requires_complete_record():
    ident = HarmonicIdentifier([TWO_PI * 10.0], 1, 1e-3, 1.0, 0.1, 0.2)
    for k in range(ident.n_ticks - 200):
        ident.record(k, np.array([0.0]))
    with pytest.raises(RuntimeError, match="incomplete"):
        ident.result()


@pytest.mark.parametrize("kwargs,key", [
    (dict(amplitude=0.0), "amplitude"),
    (dict(dt=-1e-3), "dt"),
    (dict(record_s=0.0), "record_s"),
    (dict(settle_s=0.05), "settle_s"),  # shorter than one 10 Hz period
    (dict(settle_s=-1.0), "settle_s"),
    (dict(n_iface=0), "n_iface"),
    (dict(omegas=[-1.0]), "omegas"),
    (dict(omegas=[TWO_PI * 600.0]), "Nyquist"),
])
def test_validation(kwargs, key):
    args = dict(omegas=[TWO_PI * 10.0], n_iface=1, dt=1e-3, amplitude=1.0,
                settle_s=0.2, record_s=0.5)
    args.update(kwargs)
    with pytest.raises(ValueError, match=key):
        HarmonicIdentifier(**args)


def test_scale_response_is_an_identification_error_of_known_size():
    from controller.identification import scale_response
    H = np.array([[[1.0 + 2.0j, 0.5j], [0.2, -1.0]], [[3.0, 1.0 - 1.0j], [0.0, 2.0j]]])
    P = p_gu_from_response(H)
    P2 = scale_response(P, 2, 2, 0.5, math.radians(90.0))
    np.testing.assert_allclose(response_from_p_gu(P2, 2, 2), 0.5j * H, atol=1e-15)
    np.testing.assert_allclose(scale_response(P, 2, 2, 1.0, 0.0), P, atol=0)
