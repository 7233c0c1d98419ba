"""Harmonic basis functions of the adaptive feedforward filter (Eq. 7).

The actuator demand is built from a harmonic basis matrix ``W(t)`` and a
parameter vector ``theta``::

    u(t) = W(t) @ theta
         = sum_i cos(Omega_i t) theta_cos_i - sin(Omega_i t) theta_sin_i

``W(t)`` has shape ``(n_iface, n_theta)`` with ``n_theta = 2 n_omega n_iface``
and the blocks ``[I cos(Omega_i t), -I sin(Omega_i t)]`` for each harmonic
``i``; ``theta`` is ordered ``[theta_cos_1, theta_sin_1, ..., theta_cos_n,
theta_sin_n]``, each block ``n_iface`` long (docs/design.md).
"""

import math

import numpy as np

__all__ = ["harmonic_frequencies", "HarmonicBasis", "check_omegas"]


def check_omegas(omegas) -> np.ndarray:
    """Validate angular frequencies [rad/s]: a non-empty 1-D array of finite values > 0 (a copy)."""
    if np.ndim(omegas) > 1:
        raise ValueError(f"omegas must be 1-D, got shape {np.shape(omegas)}")
    om = np.array(omegas, dtype=float).reshape(-1)
    if om.size == 0:
        raise ValueError("omegas must contain at least one frequency, got an empty array")
    if not np.all(np.isfinite(om)) or np.any(om <= 0.0):
        raise ValueError(f"omegas must be finite and > 0 rad/s, got {om!r}")
    return om

# Up to this many (harmonic, interface) pairs the per-tick update writes the
# entries with scalar ``math`` calls, which is several times faster than
# numpy ufuncs on tiny arrays; above it the vectorized path wins.
_SCALAR_LIMIT = 8


def harmonic_frequencies(omega0, n_harmonics):
    """Multiples ``[1, 2, ..., n] * omega0`` of a fundamental frequency.

    Parameters
    ----------
    omega0 : float
        Fundamental angular frequency in rad/s, > 0.
    n_harmonics : int
        Number of harmonics, >= 1.

    Returns
    -------
    numpy.ndarray
        Angular frequencies in rad/s, shape ``(n_harmonics,)``.
    """
    omega0 = float(omega0)
    if not (math.isfinite(omega0) and omega0 > 0.0):
        raise ValueError(f"omega0 must be finite and > 0 rad/s, got {omega0!r}")
    if isinstance(n_harmonics, bool) or int(n_harmonics) != n_harmonics or n_harmonics < 1:
        raise ValueError(f"n_harmonics must be an integer >= 1, got {n_harmonics!r}")
    return omega0 * np.arange(1, int(n_harmonics) + 1, dtype=float)


class HarmonicBasis:
    """Harmonic basis function matrix ``W(t)`` of Eq. (7).

    Parameters
    ----------
    omegas : array_like
        Basis angular frequencies ``Omega_i`` in rad/s, 1-D, finite, > 0.
    n_iface : int, optional
        Number of interface DOF (rows of ``W``). Default 1.

    Attributes
    ----------
    omegas : numpy.ndarray
        Basis angular frequencies in rad/s, shape ``(n_omega,)``.
    n_omega : int
        Number of frequencies.
    n_iface : int
        Number of interface DOF.
    n_theta : int
        Length of the parameter vector, ``2 * n_omega * n_iface``.

    Notes
    -----
    Eq. (7): ``W[k]`` is ``W(t)`` at ``t = k dt``. Column ``2 i n + r`` holds
    ``cos(Omega_i t)`` in row ``r`` and column ``(2 i + 1) n + r`` holds
    ``-sin(Omega_i t)`` in row ``r`` (``n = n_iface``, ``i`` zero based), all
    other entries are zero. Over an integer number of periods of all
    ``Omega_i`` (distinct), the time average of ``W^T W`` is ``I / 2``.
    """

    def __init__(self, omegas, n_iface=1):
        om = check_omegas(omegas)
        if isinstance(n_iface, bool) or int(n_iface) != n_iface or n_iface < 1:
            raise ValueError(f"n_iface must be an integer >= 1, got {n_iface!r}")
        n = int(n_iface)
        om.setflags(write=False)
        self.omegas = om
        self.n_omega = int(om.size)
        self.n_iface = n
        self.n_theta = 2 * self.n_omega * n

        self._W = np.zeros((n, self.n_theta))
        self._phase = np.empty(self.n_omega)
        # Scalar path: (omega, flat cos indices, flat sin indices).
        flat = self._W.reshape(-1)
        self._flat = flat
        self._scalar = self.n_omega * n <= _SCALAR_LIMIT
        self._single = self.n_omega == 1 and n == 1
        self._w0 = float(om[0])
        self._idx = [
            (float(om[i]),
             tuple(r * self.n_theta + 2 * i * n + r for r in range(n)),
             tuple(r * self.n_theta + (2 * i + 1) * n + r for r in range(n)))
            for i in range(self.n_omega)
        ]
        # Vectorized path: strided views on the nonzero entries of W.
        st = self._W.strides
        shape = (self.n_omega, n)
        strides = (2 * n * st[1], st[0] + st[1])
        self._cos_view = np.lib.stride_tricks.as_strided(self._W, shape, strides)
        self._sin_view = np.lib.stride_tricks.as_strided(self._W[:, n:], shape, strides)
        self._neg_omegas = -om
        self._neg_phase = np.empty(self.n_omega)
        self._neg_phase_col = self._neg_phase[:, None]

    def __repr__(self):
        return f"HarmonicBasis(omegas={self.omegas.tolist()!r}, n_iface={self.n_iface})"

    def phases(self, t):
        """Phases ``Omega_i t`` in rad.

        Parameters
        ----------
        t : float
            Time in s.

        Returns
        -------
        numpy.ndarray
            Shape ``(n_omega,)``. An internal buffer, overwritten by the next
            call: copy it if you keep it.
        """
        return np.multiply(self.omegas, t, out=self._phase)

    def matrix(self, t):
        """Basis matrix ``W(t)`` of Eq. (7).

        Parameters
        ----------
        t : float
            Time in s (``k dt`` for tick ``k``).

        Returns
        -------
        numpy.ndarray
            Shape ``(n_iface, n_theta)``. An internal buffer reused between
            calls (only its nonzero entries are rewritten): copy it if you keep
            it past the next call.
        """
        if self._scalar:
            flat = self._flat
            if self._single:
                p = self._w0 * t
                flat[0] = math.cos(p)
                flat[1] = -math.sin(p)
                return self._W
            cos = math.cos
            sin = math.sin
            for w, ic, is_ in self._idx:
                p = w * t
                c = cos(p)
                s = -sin(p)
                for j in ic:
                    flat[j] = c
                for j in is_:
                    flat[j] = s
            return self._W
        np.multiply(self._neg_omegas, t, out=self._neg_phase)
        np.cos(self._neg_phase_col, out=self._cos_view)
        np.sin(self._neg_phase_col, out=self._sin_view)
        return self._W

    def output(self, t, theta, out=None):
        """Actuator demand ``u = W(t) @ theta``.

        Parameters
        ----------
        t : float
            Time in s.
        theta : array_like
            Parameter vector, shape ``(n_theta,)``.
        out : numpy.ndarray, optional
            Destination of shape ``(n_iface,)``; a new array when omitted.

        Returns
        -------
        numpy.ndarray
            ``u``, shape ``(n_iface,)``, in the units of ``theta`` (m for a
            position demand).

        Notes
        -----
        Like :meth:`matrix`, this leaves ``W(t)`` in the internal buffer that
        :meth:`matrix` returns.
        """
        if self._single and isinstance(theta, np.ndarray):
            p = self._w0 * t
            c = math.cos(p)
            s = -math.sin(p)
            flat = self._flat
            flat[0] = c
            flat[1] = s
            t0, t1 = theta.tolist()
            if out is None:
                out = np.empty(1)
            out[0] = c * t0 + s * t1
            return out
        W = self.matrix(t)
        if self._scalar and isinstance(theta, np.ndarray):     # Python floats, sums in index order
            if out is None:
                out = np.empty(self.n_iface)
            th = theta.tolist()
            for r, row in enumerate(W.tolist()):
                u = 0.0
                for wj, tj in zip(row, th):
                    u += wj * tj
                out[r] = u
            return out
        if out is None:
            return W @ theta
        return np.dot(W, theta, out=out)
