"""Identification of the transfer matrix ``P_gu`` (Eq. 8).

Method: harmonic probing with a least-squares (lock-in) fit.

With the external excitation switched off, each interface input ``j`` is
probed in turn. During its segment the actuator demand is ::

    u_j(t) = A r(t) sum_i cos(Omega_i t),     u_l = 0 for l != j,

all basis harmonics at once, with ``r`` a raised-cosine ramp from 0 to 1 over
the first ``ramp_periods`` periods of the slowest harmonic (the previous input
ramps down over the same interval, and a final ramp-down tail follows the last
segment, so the demand is continuous and no step excites the plant). After
``settle_s`` the gap ``g`` (all ``n_iface`` components) is recorded for
``record_s`` and fitted in least squares to ::

    g(t) ~ c_0 + sum_i Re(c_i exp(j Omega_i t))

(an offset and a cosine and a sine per harmonic, global time ``t = k dt`` for
both probe and fit), which gives the column ``H_u(Omega_i)[:, j] = c_i / A``.
``P_gu`` is then assembled from ``H_u`` with Eq. (8).

The identified ``H_u`` is the response of the sampled loop seen by the
controller (demand held over each period, gap sampled), which is what the
adaptation law needs; it includes the zero-order-hold lag ``~ Omega dt / 2``.
"""

import math
from typing import NamedTuple

import numpy as np

from controller.basis import check_omegas

__all__ = [
    "fit_harmonics",
    "p_gu_from_response",
    "response_from_p_gu",
    "scale_response",
    "HarmonicIdentifier",
    "MAX_MISSING",
    "IdentificationIncomplete",
]


class _Fit(NamedTuple):
    """One fit of the record (:meth:`HarmonicIdentifier._fit`), kept until the record changes."""

    p_gu: np.ndarray        # (n_theta, n_theta), Eq. (8)
    H: np.ndarray           # (n_omega, n_iface, n_iface) complex, the gap's response per input
    res_rms: np.ndarray     # (n_iface,) [m], residual RMS of the gap fit per input
    resp_rms: np.ndarray    # (n_iface,) [m], RMS of the fitted harmonic gap response per input
    offsets: np.ndarray     # (n_iface, n_iface) [m], fitted gap offsets, row j for input j
    A: np.ndarray           # (n_omega, n_iface, n_iface) complex, y_exp's response per input


class IdentificationIncomplete(RuntimeError):
    """More than :data:`MAX_MISSING` of the record samples did not come (a real-time link stalled):
    the fit would say nothing; the identification is to be repeated."""


def _design(t, omegas):
    phase = np.outer(t, omegas)
    X = np.empty((t.size, 1 + 2 * omegas.size))
    X[:, 0] = 1.0
    X[:, 1::2] = np.cos(phase)
    X[:, 2::2] = np.sin(phase)
    return X


def _lstsq_fit(t, sig, omegas):
    """Return (c (n_omega, n_ch), offset (n_ch,), residual (N, n_ch), harmonic part)."""
    X = _design(t, omegas)
    coef, *_ = np.linalg.lstsq(X, sig, rcond=None)
    fitted = X @ coef
    harmonic = fitted - coef[0]
    c = coef[1::2] - 1j * coef[2::2]
    return c, coef[0], sig - fitted, harmonic


def fit_harmonics(t, signal, omegas):
    """Least-squares fit of an offset and harmonics to a sampled signal.

    Parameters
    ----------
    t : array_like
        Sample times in s, shape ``(N,)``.
    signal : array_like
        Samples, shape ``(N,)`` or ``(N, n_ch)``.
    omegas : array_like
        Angular frequencies ``Omega_i`` in rad/s, shape ``(n_omega,)``.

    Returns
    -------
    numpy.ndarray
        Complex amplitudes ``c``, shape ``(n_omega, n_ch)`` for a 2-D signal
        and ``(n_omega,)`` for a 1-D signal, such that
        ``signal ~ offset + sum_i Re(c_i exp(j Omega_i t))``.

    Notes
    -----
    The model ``c_0 + sum_i a_i cos(Omega_i t) + b_i sin(Omega_i t)`` is
    solved with :func:`numpy.linalg.lstsq`; ``c_i = a_i - j b_i``. It needs
    ``N >= 1 + 2 n_omega`` samples and distinct frequencies.
    """
    t = np.asarray(t, dtype=float).reshape(-1)
    sig = np.asarray(signal, dtype=float)
    om = check_omegas(omegas)
    if sig.ndim not in (1, 2) or sig.shape[0] != t.size:
        raise ValueError(
            f"signal must have shape (N,) or (N, n_ch) with N = len(t) = {t.size}, "
            f"got {sig.shape}")
    if t.size < 1 + 2 * om.size:
        raise ValueError(f"need at least {1 + 2 * om.size} samples, got {t.size}")
    c, _, _, _ = _lstsq_fit(t, sig, om)
    return c


def p_gu_from_response(H):
    """Assemble the real ``P_gu`` of Eq. (8) from ``H_u(Omega_i)``.

    Parameters
    ----------
    H : array_like
        Complex frequency responses from demand to gap, shape
        ``(n_omega, n_iface, n_iface)`` (m/m for a position demand).
        A 1-D array is read as ``n_iface = 1``.

    Returns
    -------
    numpy.ndarray
        ``P_gu``, shape ``(n_theta, n_theta)`` with
        ``n_theta = 2 n_omega n_iface``.

    Notes
    -----
    Eq. (8): block diagonal, one block ``[[Re H, -Im H], [Im H, Re H]]`` per
    harmonic, in the ``theta`` ordering ``[cos_1, sin_1, cos_2, ...]`` of
    Eq. (7). For ``u = W theta`` the steady-state gap is then
    ``g = W P_gu theta``.
    """
    H = np.asarray(H, dtype=complex)
    if H.ndim == 1:
        H = H.reshape(-1, 1, 1)
    if H.ndim != 3 or H.shape[1] != H.shape[2]:
        raise ValueError(f"H must have shape (n_omega, n_iface, n_iface), got {H.shape}")
    n_om, n = H.shape[0], H.shape[1]
    P = np.zeros((2 * n * n_om, 2 * n * n_om))
    for i in range(n_om):
        o = 2 * n * i
        re, im = H[i].real, H[i].imag
        P[o:o + n, o:o + n] = re
        P[o:o + n, o + n:o + 2 * n] = -im
        P[o + n:o + 2 * n, o:o + n] = im
        P[o + n:o + 2 * n, o + n:o + 2 * n] = re
    return P


def response_from_p_gu(P_gu, n_omega, n_iface):
    """Extract ``H_u(Omega_i)`` from ``P_gu`` (inverse of :func:`p_gu_from_response`).

    Parameters
    ----------
    P_gu : array_like
        Shape ``(2 n_omega n_iface, 2 n_omega n_iface)``.
    n_omega, n_iface : int
        Number of harmonics and of interface DOF.

    Returns
    -------
    numpy.ndarray
        Complex ``H``, shape ``(n_omega, n_iface, n_iface)``, read from the
        left block column of each diagonal block (``Re H`` above ``Im H``).
    """
    P = np.asarray(P_gu, dtype=float)
    n_om, n = int(n_omega), int(n_iface)
    m = 2 * n_om * n
    if P.shape != (m, m):
        raise ValueError(f"P_gu must have shape ({m}, {m}) for n_omega={n_om}, "
                         f"n_iface={n}, got {P.shape}")
    H = np.empty((n_om, n, n), dtype=complex)
    for i in range(n_om):
        o = 2 * n * i
        H[i] = P[o:o + n, o:o + n] + 1j * P[o + n:o + 2 * n, o:o + n]
    return H


def scale_response(P_gu, n_omega, n_iface, gain, phase_rad):
    """``P_gu`` of ``gain exp(j phase_rad) H_u``: an identification error of known size (robustness studies).

    Parameters
    ----------
    P_gu : array_like
        ``(n_theta, n_theta)``, of the form of Eq. (8).
    n_omega, n_iface : int
    gain : float
        Factor on every ``|H_u|``, > 0.
    phase_rad : float
        Added to every phase of ``H_u`` [rad].
    """
    H = response_from_p_gu(P_gu, n_omega, n_iface)
    return p_gu_from_response(H * (float(gain) * np.exp(1j * float(phase_rad))))


#: the largest share of an identification's record (or of a re-identification's segment) that may be
#: missing, i.e. lost or superseded on a real-time link; the fit uses the samples that came
MAX_MISSING = 0.1


class HarmonicIdentifier:
    """Online harmonic-probing identification of ``P_gu`` (see module docstring).

    Parameters
    ----------
    omegas : array_like
        Basis angular frequencies ``Omega_i`` in rad/s (those of Eq. 7).
    n_iface : int
        Number of interface DOF.
    dt : float
        Control period in s.
    amplitude : float
        Probe amplitude ``A`` per harmonic, in demand units (m), > 0.
    settle_s : float
        Settling time in s at the start of each input segment, before
        recording; it must cover the ramp (``ramp_periods`` periods of the
        slowest harmonic).
    record_s : float
        Recording time in s per input segment; at least
        ``(1 + 2 n_omega) dt`` and best an integer number of periods of
        every harmonic.
    ramp_periods : float, optional
        Ramp length in periods of the slowest harmonic. Default 1. For
        lightly damped plants with modes below the probe frequency, a longer
        ramp (tens of periods) excites them far less and shortens the settling
        needed: on the Table 1 case at 50 Hz, 5 s of settling gave a relative
        fit residual of 1.7 with a 1-period ramp and 6e-4 with a 50-period
        (1 s) ramp.

    Attributes
    ----------
    omegas : numpy.ndarray
        Frequencies in rad/s.
    n_omega, n_iface : int
    dt, amplitude, settle_s, record_s : float
    n_settle, n_record, n_segment, n_ramp : int
        Ticks of settling, recording, one segment, and of the ramps.
    n_ticks : int
        Total ticks of the identification: ``n_iface * n_segment + n_ramp``
        (the last ``n_ramp`` ticks ramp the final probe down to zero).
        Ticks ``0 .. n_ticks - 1`` belong to it.

    Notes
    -----
    Segment ``j`` covers ticks ``[j n_segment, (j+1) n_segment)``; its record
    window is the last ``n_record`` ticks. The fit uses the global time
    ``t = k dt`` of both the probe and the samples, so no phase bookkeeping
    is needed. The result feeds Eq. (8) (:func:`p_gu_from_response`).
    """

    def __init__(self, omegas, n_iface, dt, amplitude, settle_s, record_s,
                 ramp_periods=1.0):
        om = check_omegas(omegas)
        if isinstance(n_iface, bool) or int(n_iface) != n_iface or n_iface < 1:
            raise ValueError(f"n_iface must be an integer >= 1, got {n_iface!r}")
        for name, v in (("dt", dt), ("amplitude", amplitude), ("record_s", record_s),
                        ("ramp_periods", ramp_periods)):
            if not (math.isfinite(float(v)) and float(v) > 0.0):
                raise ValueError(f"{name} must be finite and > 0, got {v!r}")
        if not (math.isfinite(float(settle_s)) and float(settle_s) >= 0.0):
            raise ValueError(f"settle_s must be finite and >= 0 s, got {settle_s!r}")
        self.omegas = om
        self.n_omega = int(om.size)
        self.n_iface = n = int(n_iface)
        self.dt = dt = float(dt)
        self.amplitude = float(amplitude)
        self.settle_s = float(settle_s)
        self.record_s = float(record_s)
        self.ramp_periods = float(ramp_periods)

        if np.any(om * dt >= math.pi):
            raise ValueError(f"omegas must stay below the Nyquist frequency pi/dt = "
                             f"{math.pi / dt!r} rad/s, got {om!r}")
        self.n_ramp = max(1, int(round(self.ramp_periods * 2.0 * math.pi / om.min() / dt)))
        self.n_settle = int(round(self.settle_s / dt))
        self.n_record = int(round(self.record_s / dt))
        if self.n_settle < self.n_ramp:
            raise ValueError(
                f"settle_s must cover the ramp of {self.n_ramp * dt!r} s "
                f"({self.ramp_periods!r} periods of the slowest harmonic), got {settle_s!r}")
        if self.n_record < 1 + 2 * self.n_omega:
            raise ValueError(f"record_s must span at least {1 + 2 * self.n_omega} ticks, "
                             f"got {record_s!r} s = {self.n_record} ticks")
        self.n_segment = self.n_settle + self.n_record
        self.n_ticks = n * self.n_segment + self.n_ramp

        self._w = [float(w) for w in om]
        self._u = np.zeros(n)
        self._rec = np.zeros((n, self.n_record, n))
        self._rec_y = np.zeros((n, self.n_record, n))      # y_exp, for the demand -> y_exp response
        self._seen = np.zeros((n, self.n_record), dtype=bool)
        self._result = None

    def __repr__(self):
        return (f"HarmonicIdentifier(omegas={self.omegas.tolist()!r}, n_iface={self.n_iface}, "
                f"dt={self.dt!r}, amplitude={self.amplitude!r}, settle_s={self.settle_s!r}, "
                f"record_s={self.record_s!r})")

    def _ramp(self, m):
        if m >= self.n_ramp:
            return 1.0
        return 0.5 - 0.5 * math.cos(math.pi * m / self.n_ramp)

    def demand(self, k):
        """Probe demand at tick ``k``.

        Parameters
        ----------
        k : int
            Tick index, ``t = k dt``.

        Returns
        -------
        numpy.ndarray
            Demand ``u`` (m), shape ``(n_iface,)``; zero outside
            ``0 <= k < n_ticks``. An internal buffer overwritten by the next
            call: copy it if you keep it.
        """
        u = self._u
        u[:] = 0.0
        if k < 0 or k >= self.n_ticks:
            return u
        t = k * self.dt
        s = 0.0
        for w in self._w:
            s += math.cos(w * t)
        s *= self.amplitude
        j, m = divmod(k, self.n_segment)
        if j < self.n_iface:
            u[j] = self._ramp(m) * s
        if m < self.n_ramp and j > 0:
            # ramp down the previous input while this one ramps up
            u[j - 1] = (1.0 - self._ramp(m)) * s
        return u

    def record(self, k, gap, y_exp=None):
        """Store the gap (and the measured displacement) of tick ``k`` if it falls in a record window.

        Parameters
        ----------
        k : int
            Tick index.
        gap : array_like or float
            Interface gap ``y_vir - y_exp`` in m, ``(n_iface,)``.
        y_exp : array_like or float, optional
            Measured interface displacement in m, ``(n_iface,)``, for :meth:`actuator_response`.
        """
        if k < 0:
            return
        j, m = divmod(k, self.n_segment)
        if j >= self.n_iface:
            return
        m -= self.n_settle
        if m < 0:
            return
        self._rec[j, m] = gap
        if y_exp is not None:
            self._rec_y[j, m] = y_exp
        self._seen[j, m] = True
        self._result = None

    def done(self, k):
        """True once tick ``k`` is past the identification (``k >= n_ticks``)."""
        return k >= self.n_ticks

    def _fit(self):
        if self._result is not None:
            return self._result
        # a real-time target samples on when the host misses a sample: the fit
        # uses the samples that came, at their own times, up to MAX_MISSING of them lost
        missing = int(self._seen.size - np.count_nonzero(self._seen))
        if missing > MAX_MISSING * self._seen.size:
            raise IdentificationIncomplete(f"identification incomplete: {missing} of "
                               f"{self._seen.size} record samples missing "
                               f"(at most {100 * MAX_MISSING:g} % may be)")
        n = self.n_iface
        H = np.empty((self.n_omega, n, n), dtype=complex)
        A = np.empty((self.n_omega, n, n), dtype=complex)
        res_rms = np.empty(n)
        resp_rms = np.empty(n)
        offsets = np.empty((n, n))
        for j in range(n):
            # one design and one solve per input for the gap and y_exp together: the fit runs
            # between two ticks of a real-time test, while a HIL target holds the demand
            k0 = j * self.n_segment + self.n_settle
            seen = self._seen[j]
            t = (k0 + np.arange(self.n_record))[seen] * self.dt
            sig = np.concatenate((self._rec[j][seen], self._rec_y[j][seen]), axis=1)
            c, off, res, harm = _lstsq_fit(t, sig, self.omegas)
            H[:, :, j] = c[:, :n] / self.amplitude
            A[:, :, j] = c[:, n:] / self.amplitude
            res_rms[j] = math.sqrt(float(np.mean(res[:, :n] ** 2)))
            resp_rms[j] = math.sqrt(float(np.mean(harm[:, :n] ** 2)))
            offsets[j] = off[:n]
        self._result = _Fit(p_gu_from_response(H), H, res_rms, resp_rms, offsets, A)
        return self._result

    def result(self):
        """Fit the recorded gaps.

        Returns
        -------
        P_gu : numpy.ndarray
            Real ``(n_theta, n_theta)`` matrix of Eq. (8).
        H : numpy.ndarray
            Complex ``H_u(Omega_i)``, shape ``(n_omega, n_iface, n_iface)``,
            ``H[i, :, j]`` the response of all gap components to input ``j``.

        Raises
        ------
        RuntimeError
            If some record samples are missing.
        """
        f = self._fit()
        return f.p_gu.copy(), f.H.copy()

    def quality(self):
        """Fit quality per probed input.

        Returns
        -------
        dict
            ``residual_rms`` (m) and ``response_rms`` (m), arrays
            ``(n_iface,)``: RMS over the record window and all gap components
            of the fit residual and of the fitted harmonic part;
            ``relative_residual`` their ratio, and ``max_relative_residual``
            its maximum (float); ``offset`` (m), ``(n_iface, n_iface)``,
            fitted gap offsets, row ``j`` for input ``j``.
        """
        f = self._fit()
        res, resp, off = f.res_rms, f.resp_rms, f.offsets
        with np.errstate(divide="ignore", invalid="ignore"):
            rel = np.where(resp > 0.0, res / np.where(resp > 0.0, resp, 1.0), np.inf)
        return {
            "residual_rms": res.copy(),
            "response_rms": resp.copy(),
            "relative_residual": rel,
            "max_relative_residual": float(rel.max()),
            "offset": off.copy(),
        }

    def actuator_response(self):
        """The response of the measured displacement to the demand, ``A(Omega_i)`` [m/m].

        Returns
        -------
        numpy.ndarray
            Complex, ``(n_omega, n_iface, n_iface)``, ``A[i, :, j]`` the fitted harmonic ``i`` of
            ``y_exp`` (all components) over the probe amplitude, for input ``j``: the actuation
            system with the experimental component and the coupled virtual one, as the loop sees it.
        """
        return self._fit().A.copy()

    def delay_estimate(self):
        """The equivalent delay of the actuation system per interface DOF [s], from :meth:`actuator_response`.

        ``tau_r = phi_r / Omega_1`` with ``phi_r`` the phase lag of ``A(Omega_1)[r, r]`` (the
        fundamental), taken in ``(-pi/2, 3 pi/2]``: a lag, or a small lead (negative). What the
        delay compensators (:mod:`controller.compensators`) predict over.
        """
        A = self._fit().A[0]
        lag = -np.angle(np.diag(A))
        lag = np.where(lag <= -0.5 * math.pi, lag + 2 * math.pi, lag)
        return lag / float(self.omegas[0])

    def reset(self):
        """Forget all recorded samples."""
        self._rec[:] = 0.0
        self._rec_y[:] = 0.0
        self._seen[:] = False
        self._result = None
