"""Discrete filters for the control loop: biquad, peak filter, low pass, differentiator.

All filters keep one state per channel and process one sample per call.
For ``n_ch == 1`` a scalar input gives a float back and a 1-element array
gives a reused 1-element array back; for ``n_ch > 1`` the input is an array
``(n_ch,)`` and the output a reused ``(n_ch,)`` array. Copy returned arrays
you keep past the next call. The arithmetic runs on Python floats up to
``_LOOP_LIMIT`` channels (faster than numpy on tiny arrays) and on
preallocated numpy buffers above.
"""

import math

import numpy as np

__all__ = [
    "Biquad",
    "peak_filter_coefficients",
    "PeakFilter",
    "LowPass1",
    "Differentiator",
]


_LOOP_LIMIT = 16


def _as_list(x, n):
    if isinstance(x, np.ndarray):
        return x.tolist()
    return np.asarray(x, dtype=float).reshape(n).tolist()


def _check_dt(dt):
    dt = float(dt)
    if not (math.isfinite(dt) and dt > 0.0):
        raise ValueError(f"dt must be finite and > 0 s, got {dt!r}")
    return dt


def _check_n_ch(n_ch):
    if isinstance(n_ch, bool) or int(n_ch) != n_ch or n_ch < 1:
        raise ValueError(f"n_ch must be an integer >= 1, got {n_ch!r}")
    return int(n_ch)


def _sos_response(sections, z1):
    """Product of ``(b0 + b1 z^-1 + b2 z^-2) / (1 + a1 z^-1 + a2 z^-2)`` at ``z^-1 = z1``."""
    h = np.ones_like(z1)
    for b0, b1, b2, a1, a2 in sections:
        h = h * (b0 + z1 * (b1 + z1 * b2)) / (1.0 + z1 * (a1 + z1 * a2))
    return h


class Biquad:
    """Second-order IIR section, direct form II transposed.

    Parameters
    ----------
    b : array_like
        Numerator ``[b0, b1, b2]``.
    a : array_like
        Denominator ``[a0, a1, a2]``, ``a0 != 0`` (normalized internally).
    n_ch : int, optional
        Number of independent channels. Default 1.

    Attributes
    ----------
    b, a : numpy.ndarray
        Normalized coefficients (``a[0] == 1``).
    n_ch : int

    Notes
    -----
    ``y = b0 x + s1;  s1 = b1 x - a1 y + s2;  s2 = b2 x - a2 y``.
    """

    def __init__(self, b, a, n_ch=1):
        b = np.array(b, dtype=float).reshape(-1)
        a = np.array(a, dtype=float).reshape(-1)
        if b.shape != (3,):
            raise ValueError(f"b must have 3 coefficients, got shape {b.shape}")
        if a.shape != (3,):
            raise ValueError(f"a must have 3 coefficients, got shape {a.shape}")
        if not (np.all(np.isfinite(b)) and np.all(np.isfinite(a))):
            raise ValueError(f"b and a must be finite, got b={b!r}, a={a!r}")
        if a[0] == 0.0:
            raise ValueError(f"a[0] must be nonzero, got a={a!r}")
        self.b = b / a[0]
        self.a = a / a[0]
        self.n_ch = _check_n_ch(n_ch)
        self._c = tuple(float(v) for v in (self.b[0], self.b[1], self.b[2], self.a[1], self.a[2]))
        self._loop = self.n_ch <= _LOOP_LIMIT
        self._out = np.zeros(self.n_ch)
        self._tmp = np.empty(self.n_ch)
        self._s1v = np.zeros(self.n_ch)
        self._s2v = np.zeros(self.n_ch)
        self.reset()

    def __repr__(self):
        return f"Biquad(b={self.b.tolist()!r}, a={self.a.tolist()!r}, n_ch={self.n_ch})"

    def reset(self):
        """Zero the state."""
        self._s1 = 0.0
        self._s2 = 0.0
        self._s1l = [0.0] * self.n_ch
        self._s2l = [0.0] * self.n_ch
        self._s1v[:] = 0.0
        self._s2v[:] = 0.0

    def step(self, x):
        """Filter one sample.

        Parameters
        ----------
        x : float or numpy.ndarray
            Input sample, a float or an array ``(n_ch,)``.

        Returns
        -------
        float or numpy.ndarray
            Output sample (float for a scalar input with ``n_ch == 1``, else a
            reused ``(n_ch,)`` array).
        """
        b0, b1, b2, a1, a2 = self._c
        if self.n_ch == 1:
            if isinstance(x, np.ndarray):
                xs = float(x[0])
                y = b0 * xs + self._s1
                self._s1 = b1 * xs - a1 * y + self._s2
                self._s2 = b2 * xs - a2 * y
                self._out[0] = y
                return self._out
            y = b0 * x + self._s1
            self._s1 = b1 * x - a1 * y + self._s2
            self._s2 = b2 * x - a2 * y
            return y
        if self._loop:
            s1 = self._s1l
            s2 = self._s2l
            out = self._out
            for i, xi in enumerate(_as_list(x, self.n_ch)):
                y = b0 * xi + s1[i]
                s1[i] = b1 * xi - a1 * y + s2[i]
                s2[i] = b2 * xi - a2 * y
                out[i] = y
            return out
        y = self._out
        t = self._tmp
        s1 = self._s1v
        s2 = self._s2v
        np.multiply(x, b0, out=y)
        y += s1
        np.multiply(x, b1, out=s1)
        np.multiply(y, a1, out=t)
        s1 -= t
        s1 += s2
        np.multiply(x, b2, out=s2)
        np.multiply(y, a2, out=t)
        s2 -= t
        return y

    def frequency_response(self, omega, dt):
        """Complex gain at angular frequency ``omega`` (rad/s) for period ``dt`` (s).

        Returns
        -------
        complex or numpy.ndarray
            ``H(exp(j omega dt))``, same shape as ``omega``.
        """
        z1 = np.exp(-1j * np.asarray(omega, dtype=float) * _check_dt(dt))
        return _sos_response([self._c], z1)


def peak_filter_coefficients(omega, q, dt):
    """Constant 0 dB peak gain band pass (RBJ audio EQ cookbook).

    Parameters
    ----------
    omega : float
        Centre angular frequency in rad/s, ``0 < omega dt < pi``.
    q : float
        Quality factor (centre frequency over -3 dB bandwidth), > 0.
    dt : float
        Sampling period in s.

    Returns
    -------
    b, a : numpy.ndarray
        Normalized coefficients (``a[0] = 1``).

    Notes
    -----
    ``H(s) = (s / Q) / (s^2 + s / Q + 1)`` mapped with the bilinear transform
    pre-warped at the centre, ``s = (1 - z^-1) / (tan(w0 / 2) (1 + z^-1))``,
    ``w0 = omega dt``; this gives the cookbook formulas
    ``b = [alpha, 0, -alpha] / (1 + alpha)``,
    ``a = [1, -2 cos w0 / (1 + alpha), (1 - alpha) / (1 + alpha)]`` with
    ``alpha = sin(w0) / (2 Q)``. Because of the pre-warping the gain at
    ``omega`` is exactly 1 with zero phase; the zeros at ``z = +-1`` give
    exactly zero gain at DC and Nyquist.
    """
    dt = _check_dt(dt)
    omega = float(omega)
    q = float(q)
    if not (math.isfinite(q) and q > 0.0):
        raise ValueError(f"q must be finite and > 0, got {q!r}")
    w0 = omega * dt
    if not (math.isfinite(w0) and 0.0 < w0 < math.pi):
        raise ValueError(f"omega must satisfy 0 < omega dt < pi (below Nyquist "
                         f"{math.pi / dt!r} rad/s), got omega={omega!r}")
    alpha = math.sin(w0) / (2.0 * q)
    n = 1.0 + alpha
    b = np.array([alpha / n, 0.0, -alpha / n])
    a = np.array([1.0, -2.0 * math.cos(w0) / n, (1.0 - alpha) / n])
    return b, a


class PeakFilter:
    """Unit-gain, zero-phase peak filter at the basis frequencies.

    Applied at the actuator input (section 4) so that only the basis
    harmonics pass: it removes drift (DC) and broadband content while leaving
    the steady harmonic demand unchanged.

    Parameters
    ----------
    omegas : array_like
        Centre angular frequencies in rad/s, distinct, ``0 < omega dt < pi``.
    q : float
        Quality factor of each band (same for all), > 0.
    dt : float
        Sampling period in s.
    n_ch : int, optional
        Number of channels. Default 1.

    Attributes
    ----------
    omegas : numpy.ndarray
    q, dt : float
    n_ch : int
    sections : list of tuple
        ``(b0, b1, b2, a1, a2)`` of the sections (see Notes).

    Notes
    -----
    For one frequency the filter is exactly the RBJ band pass of
    :func:`peak_filter_coefficients`. For several, a plain sum of band passes
    does not have unit gain at each centre when the bands overlap. Instead
    the filter is built from the complementary notches ``N_i = 1 - B_i``
    (each exactly zero at ``omega_i`` and exactly one at DC) as ::

        H(z) = 1 - prod_i N_i(z)

    so ``H(exp(j omega_i dt)) = 1`` exactly (unit gain, zero phase) at every
    centre, ``H = 0`` exactly at DC and Nyquist, and ``|H|`` is small away
    from all centres. It is computed as the input minus the output of the
    cascade of notch sections. Between close centres ``|H|`` may exceed 1
    slightly.
    """

    def __init__(self, omegas, q, dt, n_ch=1):
        if np.ndim(omegas) > 1:
            raise ValueError(f"omegas must be 1-D, got shape {np.shape(omegas)}")
        om = np.array(omegas, dtype=float).reshape(-1)
        if om.size == 0:
            raise ValueError("omegas must contain at least one frequency, got an empty array")
        if np.unique(om).size != om.size:
            raise ValueError(f"omegas must be distinct, got {om!r}")
        self.dt = _check_dt(dt)
        self.q = float(q)
        self.n_ch = _check_n_ch(n_ch)
        bp = [peak_filter_coefficients(w, q, dt) for w in om]
        om.setflags(write=False)
        self.omegas = om
        self._single = om.size == 1
        if self._single:
            b, a = bp[0]
            self.sections = [(b[0], b[1], b[2], a[1], a[2])]
        else:
            # notch N = 1 - B = [1 - b0, a1, a2 - b2] / a  (b1 = 0)
            self.sections = [(1.0 - b[0], a[1], a[2] - b[2], a[1], a[2]) for b, a in bp]
        self.sections = [tuple(float(c) for c in s) for s in self.sections]
        self._stages = [Biquad([s[0], s[1], s[2]], [1.0, s[3], s[4]], n_ch=self.n_ch)
                        for s in self.sections]
        self._first = self._stages[0]
        self._out = np.zeros(self.n_ch)

    def __repr__(self):
        return (f"PeakFilter(omegas={self.omegas.tolist()!r}, q={self.q!r}, "
                f"dt={self.dt!r}, n_ch={self.n_ch})")

    def reset(self):
        """Zero the state."""
        for s in self._stages:
            s.reset()

    def step(self, x):
        """Filter one sample (float, or array ``(n_ch,)``); see :class:`Biquad`."""
        if self._single:
            return self._first.step(x)
        v = x
        for s in self._stages:
            v = s.step(v)
        if isinstance(v, np.ndarray):
            return np.subtract(x, v, out=self._out)
        return x - v

    def frequency_response(self, omega):
        """Complex gain at angular frequency ``omega`` (rad/s), same shape as ``omega``."""
        z1 = np.exp(-1j * np.asarray(omega, dtype=float) * self.dt)
        if self._single:
            return _sos_response(self.sections, z1)
        return 1.0 - _sos_response(self.sections, z1)


class LowPass1:
    """First-order low pass ``tau y' + y = x``, exactly discretized.

    Parameters
    ----------
    cutoff_hz : float
        Cut-off frequency in Hz (``1 / (2 pi tau)``), > 0.
    dt : float
        Sampling period in s.
    n_ch : int, optional
        Number of channels. Default 1.

    Attributes
    ----------
    cutoff_hz, dt : float
    n_ch : int
    alpha : float
        Pole ``exp(-2 pi cutoff_hz dt)``.

    Notes
    -----
    ``y[k] = alpha y[k-1] + (1 - alpha) x[k]``: the exact response at
    ``t_k`` of the continuous filter to the input held at ``x[k]`` over
    ``(t_{k-1}, t_k]``. DC gain exactly 1. The state starts at zero.
    """

    def __init__(self, cutoff_hz, dt, n_ch=1):
        self.dt = _check_dt(dt)
        fc = float(cutoff_hz)
        if not (math.isfinite(fc) and fc > 0.0):
            raise ValueError(f"cutoff_hz must be finite and > 0 Hz, got {cutoff_hz!r}")
        self.cutoff_hz = fc
        self.n_ch = _check_n_ch(n_ch)
        self.alpha = math.exp(-2.0 * math.pi * fc * self.dt)
        self._beta = 1.0 - self.alpha
        self._loop = self.n_ch <= _LOOP_LIMIT
        self._yv = np.zeros(self.n_ch)
        self._tmp = np.empty(self.n_ch)
        self._out = np.zeros(self.n_ch)
        self.reset()

    def __repr__(self):
        return f"LowPass1(cutoff_hz={self.cutoff_hz!r}, dt={self.dt!r}, n_ch={self.n_ch})"

    def reset(self):
        """Zero the state."""
        self._y = 0.0
        self._yl = [0.0] * self.n_ch
        self._yv[:] = 0.0

    def step(self, x):
        """Filter one sample (float, or array ``(n_ch,)``); see :class:`Biquad`."""
        if self.n_ch == 1:
            if isinstance(x, np.ndarray):
                y = self.alpha * self._y + self._beta * float(x[0])
                self._y = y
                self._out[0] = y
                return self._out
            y = self.alpha * self._y + self._beta * x
            self._y = y
            return y
        if self._loop:
            al = self.alpha
            be = self._beta
            yl = self._yl
            out = self._out
            for i, xi in enumerate(_as_list(x, self.n_ch)):
                y = al * yl[i] + be * xi
                yl[i] = y
                out[i] = y
            return out
        yv = self._yv
        yv *= self.alpha
        np.multiply(x, self._beta, out=self._tmp)
        yv += self._tmp
        self._out[:] = yv
        return self._out

    def frequency_response(self, omega):
        """Complex gain at angular frequency ``omega`` (rad/s)."""
        z1 = np.exp(-1j * np.asarray(omega, dtype=float) * self.dt)
        return self._beta / (1.0 - self.alpha * z1)


class Differentiator:
    """Backward-difference differentiator, optionally low-pass filtered.

    Parameters
    ----------
    dt : float
        Sampling period in s.
    cutoff_hz : float, optional
        Cut-off in Hz of a :class:`LowPass1` applied to the difference;
        none when omitted.
    n_ch : int, optional
        Number of channels. Default 1.

    Attributes
    ----------
    dt : float
    cutoff_hz : float or None
    n_ch : int

    Notes
    -----
    ``v[k] = (x[k] - x[k-1]) / dt``; the first call after construction or
    :meth:`reset` has no history and returns 0 (and primes the low pass
    with 0). After :meth:`skip` of ``n`` samples the next difference spans
    them, ``(x[k] - x[k-n-1]) / ((n + 1) dt)``, and the low pass holds its
    state over them. For a sine, the backward difference equals
    ``(2 / dt) sin(omega dt / 2)`` times the derivative delayed by ``dt / 2``.
    """

    def __init__(self, dt, cutoff_hz=None, n_ch=1):
        self.dt = _check_dt(dt)
        self.n_ch = _check_n_ch(n_ch)
        self.cutoff_hz = None if cutoff_hz is None else float(cutoff_hz)
        self._lp = None if cutoff_hz is None else LowPass1(cutoff_hz, dt, n_ch)
        self._inv_dt = 1.0 / self.dt
        self._loop = self.n_ch <= _LOOP_LIMIT
        self._prev = 0.0
        self._prevl = [0.0] * self.n_ch
        self._prevv = np.zeros(self.n_ch)
        self._out = np.zeros(self.n_ch)
        self._span = 0                     # samples the next difference spans (0: no history yet)

    def __repr__(self):
        return f"Differentiator(dt={self.dt!r}, cutoff_hz={self.cutoff_hz!r}, n_ch={self.n_ch})"

    @property
    def span(self) -> int:
        """Samples the next difference spans: 1, ``n + 1`` after :meth:`skip`, 0 without a history."""
        return self._span

    def reset(self):
        """Forget the history (the next call returns 0)."""
        self._span = 0
        if self._lp is not None:
            self._lp.reset()

    def skip(self, n: int) -> None:
        """``n`` samples went by unseen: the next difference is the mean rate over them and the one after.

        Without a history (after construction or :meth:`reset`) there is nothing to span: the next
        call still returns 0.
        """
        if self._span and n > 0:
            self._span += int(n)

    def step(self, x):
        """Differentiate one sample (float, or array ``(n_ch,)``), in units of x per s."""
        if self.n_ch == 1:
            arr = isinstance(x, np.ndarray)
            xs = float(x[0]) if arr else x
            v = (xs - self._prev) * self._inv_dt / self._span if self._span else 0.0
            self._span = 1
            self._prev = xs
            if self._lp is not None:
                v = self._lp.step(v)
            if arr:
                self._out[0] = v
                return self._out
            return v
        out = self._out
        if self._loop:
            xl = _as_list(x, self.n_ch)
            if self._span:
                inv, span = self._inv_dt, self._span
                for i, (xi, pi) in enumerate(zip(xl, self._prevl)):
                    out[i] = (xi - pi) * inv / span
            else:
                out[:] = 0.0
            self._span = 1
            self._prevl = xl
            if self._lp is not None:
                return self._lp.step(out)
            return out
        if self._span:
            np.subtract(x, self._prevv, out=out)
            out *= self._inv_dt
            if self._span != 1:            # (x / 1 is x: the common case spares the division)
                out /= self._span
        else:
            out[:] = 0.0
        self._span = 1
        self._prevv[:] = x
        if self._lp is not None:
            return self._lp.step(out)
        return out
