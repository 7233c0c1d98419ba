import numpy as np
import pytest
import scipy.signal

from controller.filters import (
    Biquad,
    Differentiator,
    LowPass1,
    PeakFilter,
    peak_filter_coefficients,
)

TWO_PI = 2.0 * np.pi
DT = 1e-4


def run(filt, x, as_array=False):
    out = np.empty_like(x)
    for k in range(x.shape[0]):
        if as_array:
            y = filt.step(np.atleast_1d(x[k]).copy())
            assert isinstance(y, np.ndarray) and y.shape == (1,)
            out[k] = y[0]
        else:
            out[k] = filt.step(float(x[k]) if x.ndim == 1 else x[k])
    return out


@pytest.mark.parametrize("n_ch", [1, 3, 20])  # scalar, python-loop and numpy paths
def test_biquad_matches_lfilter(n_ch):
    rng = np.random.default_rng(n_ch)
    b, a = [0.2, 0.3, -0.1], [2.0, -0.6, 0.2]
    x = rng.normal(size=(300, n_ch))
    f = Biquad(b, a, n_ch=n_ch)
    y = run(f, x if n_ch > 1 else x[:, 0])
    y_ref = scipy.signal.lfilter(b, a, x, axis=0)
    np.testing.assert_allclose(y.reshape(y_ref.shape), y_ref, rtol=1e-12, atol=1e-14)
    f.reset()
    y2 = run(f, x if n_ch > 1 else x[:, 0])
    np.testing.assert_array_equal(y2, y)
    if n_ch == 1:
        f.reset()
        np.testing.assert_array_equal(run(f, x[:, 0], as_array=True), y)
    w = np.array([3.0, 300.0, 3000.0])
    _, h_ref = scipy.signal.freqz(b, a, worN=w * DT)
    np.testing.assert_allclose(f.frequency_response(w, DT), h_ref, rtol=1e-12)


def test_biquad_validation():
    with pytest.raises(ValueError, match="a\\[0\\]"):
        Biquad([1, 0, 0], [0, 1, 0])
    with pytest.raises(ValueError, match="b must"):
        Biquad([1, 0], [1, 0, 0])
    with pytest.raises(ValueError, match="n_ch"):
        Biquad([1, 0, 0], [1, 0, 0], n_ch=0)


@pytest.mark.parametrize("f0,q", [(50.0, 0.7), (50.0, 5.0), (1234.0, 2.0), (4000.0, 1.0)])
def test_peak_coefficients_unit_gain_zero_phase(f0, q):
    w = TWO_PI * f0
    b, a = peak_filter_coefficients(w, q, DT)
    _, h = scipy.signal.freqz(b, a, worN=[w * DT, 0.0, np.pi])
    assert abs(h[0] - 1.0) < 1e-9  # gain 1 and phase 0 at the centre
    assert h[1] == 0.0 and abs(h[2]) < 1e-12  # DC exactly, Nyquist
    # -3 dB band edges of the pre-warped analog prototype map to the digital ones
    wc = 2.0 / DT * np.tan(w * DT / 2.0)
    edges = wc * (np.sqrt(1 + 1 / (4 * q * q)) + np.array([-1, 1]) / (2 * q))
    w_edges = 2.0 / DT * np.arctan(edges * DT / 2.0)
    _, he = scipy.signal.freqz(b, a, worN=w_edges * DT)
    np.testing.assert_allclose(np.abs(he), 1 / np.sqrt(2), rtol=1e-9)


@pytest.mark.parametrize("args,key", [
    ((0.0, 1.0, DT), "omega"), ((TWO_PI * 6000.0, 1.0, DT), "omega"),
    ((100.0, 0.0, DT), "q"), ((100.0, 1.0, -DT), "dt"),
])
def test_peak_coefficients_validation(args, key):
    with pytest.raises(ValueError, match=key):
        peak_filter_coefficients(*args)


@pytest.mark.parametrize("omegas", [
    TWO_PI * np.array([50.0]),
    TWO_PI * np.array([50.0, 100.0, 150.0]),
    TWO_PI * np.array([10.0, 13.0]),  # strongly overlapping bands
])
def test_peak_filter_unit_gain_at_every_centre(omegas):
    q = 2.0
    pf = PeakFilter(omegas, q, DT)
    h = pf.frequency_response(omegas)
    np.testing.assert_allclose(h, 1.0, rtol=0, atol=1e-9)
    assert pf.frequency_response(0.0) == 0.0
    assert abs(pf.frequency_response(np.pi / DT)) < 1e-9
    # off-centre attenuation: well below and well above all centres
    assert abs(pf.frequency_response(omegas[0] / 20.0)) < 0.1
    assert abs(pf.frequency_response(omegas[-1] * 20.0)) < 0.1
    if omegas.size == 1:
        b, a = peak_filter_coefficients(omegas[0], q, DT)
        _, h_ref = scipy.signal.freqz(b, a, worN=np.array([0.3, 1.0, 3.0]) * omegas[0] * DT)
        np.testing.assert_allclose(pf.frequency_response(np.array([0.3, 1.0, 3.0]) * omegas[0]),
                                   h_ref, rtol=1e-12)
    else:
        # the plain sum of band passes would miss unit gain
        plain = sum(scipy.signal.freqz(*peak_filter_coefficients(w, q, DT), worN=omegas * DT)[1]
                    for w in omegas)
        assert np.abs(plain - 1.0).max() > 1e-3


@pytest.mark.parametrize("n_ch", [1, 2])
def test_peak_filter_time_domain(n_ch):
    omegas = TWO_PI * np.array([50.0, 100.0])
    pf = PeakFilter(omegas, 1.0, DT, n_ch=n_ch)
    t = np.arange(40000) * DT
    harm = 0.3 * np.cos(omegas[0] * t + 0.4) - 0.2 * np.sin(omegas[1] * t)
    drift = 0.5 + 0.1 * t  # offset and ramp
    x = np.tile((harm + drift)[:, None], (1, n_ch))
    y = run(pf, x if n_ch > 1 else x[:, 0]).reshape(-1, n_ch)
    # after the transients the harmonics pass unchanged and the offset is gone;
    # the single zero at DC turns the ramp (slope 0.1) into a constant residue
    # 0.1 * H'(0) = 0.1 * sum_i 1 / (q omega_i)
    tail = slice(30000, None)
    residue = 0.1 * np.sum(1.0 / (1.0 * omegas))
    np.testing.assert_allclose(y[tail, 0] - harm[tail], residue, rtol=1e-3)
    if n_ch > 1:
        np.testing.assert_array_equal(y[:, 1], y[:, 0])
    pf.reset()
    y0 = pf.step(np.zeros(n_ch) if n_ch > 1 else 0.0)
    assert np.all(np.asarray(y0) == 0.0)


def test_peak_filter_matches_lfilter_product():
    omegas = TWO_PI * np.array([50.0, 120.0])
    pf = PeakFilter(omegas, 1.5, DT)
    x = np.random.default_rng(1).normal(size=500)
    y = run(pf, x)
    v = x
    for w in omegas:
        b, a = peak_filter_coefficients(w, 1.5, DT)
        v = scipy.signal.lfilter(np.array(a) - np.array(b), a, v)  # notch 1 - B
    np.testing.assert_allclose(y, x - v, rtol=1e-10, atol=1e-12)


def test_peak_filter_validation():
    with pytest.raises(ValueError, match="distinct"):
        PeakFilter([10.0, 10.0], 1.0, DT)
    with pytest.raises(ValueError, match="omegas"):
        PeakFilter([], 1.0, DT)


@pytest.mark.parametrize("n_ch", [1, 3, 20])
def test_lowpass_exact_discretization(n_ch):
    fc, dt = 30.0, 1e-3
    lp = LowPass1(fc, dt, n_ch=n_ch)
    tau = 1.0 / (TWO_PI * fc)
    x = np.ones((200, n_ch)) * np.arange(1, n_ch + 1)
    y = run(lp, x if n_ch > 1 else x[:, 0]).reshape(-1, n_ch)
    k = np.arange(1, 201)[:, None]
    np.testing.assert_allclose(y, (1 - np.exp(-k * dt / tau)) * np.arange(1, n_ch + 1),
                               rtol=1e-12)
    assert abs(lp.frequency_response(TWO_PI * fc)) == pytest.approx(
        abs(1 / (1 + 1j)), rel=0.05)
    lp.reset()
    np.testing.assert_array_equal(lp.step(np.zeros(n_ch)), 0.0)
    with pytest.raises(ValueError, match="cutoff_hz"):
        LowPass1(0.0, dt)


@pytest.mark.parametrize("n_ch", [1, 3, 20])
def test_differentiator_ramp_and_sine(n_ch):
    dt = 1e-4
    d = Differentiator(dt, n_ch=n_ch)
    slopes = np.arange(1, n_ch + 1) * 0.7
    t = np.arange(500) * dt
    ramp = 0.2 + t[:, None] * slopes
    v = run(d, ramp if n_ch > 1 else ramp[:, 0]).reshape(-1, n_ch)
    np.testing.assert_array_equal(v[0], 0.0)  # no history on the first call
    np.testing.assert_allclose(v[1:], np.broadcast_to(slopes, v[1:].shape), rtol=1e-8)

    w = TWO_PI * 80.0
    d.reset()
    x = np.sin(w * t)[:, None] * slopes
    v = run(d, x if n_ch > 1 else x[:, 0]).reshape(-1, n_ch)
    exact = (2.0 / dt) * np.sin(w * dt / 2) * np.cos(w * (t - dt / 2))[:, None] * slopes
    np.testing.assert_array_equal(v[0], 0.0)
    np.testing.assert_allclose(v[1:], exact[1:], rtol=0, atol=1e-9 * w)
    # and it is close to the true derivative
    np.testing.assert_allclose(v[1:], (w * np.cos(w * t)[:, None] * slopes)[1:],
                               rtol=0, atol=0.03 * w * slopes.max())


@pytest.mark.parametrize("n_ch", [1, 3, 20])
@pytest.mark.parametrize("cutoff_hz", [None, 200.0])
def test_differentiator_spans_skipped_samples_with_its_low_pass_held(n_ch, cutoff_hz):
    """After skip(n) the next rate is the mean over the n + 1 samples since the last one seen, and
    the low pass holds its state over the skipped ones (a ramp reads its slope straight through)."""
    dt = 1e-4
    d = Differentiator(dt, cutoff_hz=cutoff_hz, n_ch=n_ch)
    slopes = np.arange(1, n_ch + 1) * 0.7
    x = lambda k: 0.2 + k * dt * slopes if n_ch > 1 else 0.2 + k * dt * slopes[0]  # noqa: E731
    for k in range(400):                   # settled on the ramp
        v_before = np.atleast_1d(np.array(d.step(x(k)), dtype=float))
    assert d.span == 1
    d.skip(3)
    d.skip(2)                              # two skips in a row add up
    assert d.span == 6
    v = np.atleast_1d(np.array(d.step(x(405)), dtype=float))
    np.testing.assert_allclose(v, v_before, rtol=1e-9)           # no spike, no restart from 0
    np.testing.assert_allclose(v, np.broadcast_to(slopes, v.shape), rtol=1e-6 if cutoff_hz else 1e-9)
    assert d.span == 1
    d.reset()
    d.skip(3)                              # without a history nothing is spanned
    assert d.span == 0 and np.all(np.array(d.step(x(0))) == 0.0)


def test_differentiator_with_lowpass():
    dt, fc = 1e-4, 200.0
    d = Differentiator(dt, cutoff_hz=fc)
    lp = LowPass1(fc, dt)
    t = np.arange(2000) * dt
    x = 0.01 * np.sin(TWO_PI * 20.0 * t) + 3.0 * t
    v = run(d, x)
    raw = np.concatenate([[0.0], np.diff(x) / dt])
    np.testing.assert_allclose(v, run(lp, raw), rtol=1e-12, atol=1e-12)
    d.reset()
    assert d.step(np.array([5.0]))[0] == 0.0
    assert d.step(np.array([5.0 + 1e-4]))[0] == pytest.approx((1 - lp.alpha) * 1.0)
