"""Leaky, normalized LMS adaptation of the harmonic coefficients (Eqs. 9-11).

The filter minimizes ``J = g^T g + gamma theta^T theta`` (Eq. 9) by the
gradient step of Eq. (10) ::

    theta[k+1] = nu theta[k] - mu_bar P_gu^T W[k]^T g[k],   nu = 1 - mu_bar gamma

with the normalized gain of Eq. (11) read as the discretization of the
continuous-time law (docs/design.md)::

    mu_bar = dt mu / (lambda_max + gamma)

``dt`` the control period in s and ``lambda_max`` the largest eigenvalue of
``P_gu^T P_gu``. ``mu`` has units of 1/s: for ``gamma = 0`` and a plant whose
``P_gu^T P_gu = lambda_max I`` (one harmonic, one interface DOF), the
period-averaged error of a static plant decays as ``exp(-mu t / 2)`` (the
``1/2`` is the time average of ``W^T W = I/2``).
"""

import math

import numpy as np

__all__ = ["LMSFilter"]

#: up to this many coefficients the update runs on Python floats, sums in index order
_SMALL_LIMIT = 16


class LMSFilter:
    """Normalized leaky LMS filter of Eqs. (10)-(11).

    Parameters
    ----------
    p_gu : array_like
        Identified transfer matrix ``P_gu`` of Eq. (8), ``(n_theta, n_theta)``,
        finite.
    dt : float
        Control period in s, > 0.
    theta0 : array_like, optional
        Initial parameter vector ``(n_theta,)``; zero when omitted. Also the
        state :meth:`reset` returns to.

    Attributes
    ----------
    theta : numpy.ndarray
        Parameter vector ``(n_theta,)``, updated in place by :meth:`update`
        (the array object never changes; assignment copies into it).
    p_gu : numpy.ndarray
        Read-only copy of ``P_gu``.
    lambda_max : float
        Largest eigenvalue of ``P_gu^T P_gu`` (``= sigma_max(P_gu)^2``).
    dt : float
        Control period in s.
    n_theta : int

    Notes
    -----
    Eq. (10) with Eq. (11) read as ``mu_bar = dt mu / (lambda_max + gamma)``
    (see module docstring). Averaged over the basis periods the update is the
    Euler step of ``theta' = -(mu / (lambda_max + gamma)) ((1/2) P^T (P theta
    + c_ext) + gamma theta)`` for a static plant ``g = W (P theta + c_ext)``,
    whose equilibrium is the regularized optimum
    ``theta* = -(P^T P + 2 gamma I)^-1 P^T c_ext``.
    """

    def __init__(self, p_gu, dt, theta0=None):
        P = np.array(p_gu, dtype=float)
        if P.ndim != 2 or P.shape[0] != P.shape[1] or P.shape[0] == 0:
            raise ValueError(f"p_gu must be a non-empty square matrix, got shape {P.shape}")
        if not np.all(np.isfinite(P)):
            raise ValueError(f"p_gu must be finite, got {P!r}")
        dt = float(dt)
        if not (math.isfinite(dt) and dt > 0.0):
            raise ValueError(f"dt must be finite and > 0 s, got {dt!r}")
        n = P.shape[0]
        self.n_theta = n
        P.setflags(write=False)
        self.p_gu = P
        self.dt = dt
        self.lambda_max = float(np.linalg.eigvalsh(P.T @ P)[-1])
        self._theta = np.zeros(n)
        self._theta0 = np.zeros(n)
        if theta0 is not None:
            th = np.array(theta0, dtype=float).reshape(-1)
            if th.shape != (n,):
                raise ValueError(f"theta0 must have shape ({n},), got {th.shape}")
            if not np.all(np.isfinite(th)):
                raise ValueError(f"theta0 must be finite, got {th!r}")
            self._theta0[:] = th
        self._theta[:] = self._theta0
        self._b1 = np.empty(n)
        self._b2 = np.empty(n)
        # 1 harmonic, 1 interface DOF: scalar arithmetic is ~3x faster.
        self._tiny = n == 2
        self._p = [float(v) for v in P.ravel()] if self._tiny else None
        # small parameter vectors: Python floats, each sum taken in index order
        self._small = n <= _SMALL_LIMIT
        self._pt = P.T.tolist() if self._small else None

    def __repr__(self):
        return f"LMSFilter(n_theta={self.n_theta}, lambda_max={self.lambda_max!r}, dt={self.dt!r})"

    @property
    def theta(self):
        """Parameter vector ``(n_theta,)``, a live array updated in place."""
        return self._theta

    @theta.setter
    def theta(self, value):
        self._theta[:] = value

    def step_size(self, mu, gamma):
        """Per-sample gain ``mu_bar = dt mu / (lambda_max + gamma)`` (Eq. 11).

        Parameters
        ----------
        mu : float
            Normalized adaptation gain in 1/s.
        gamma : float
            Regularization factor (Eq. 9), >= 0.

        Returns
        -------
        float
            ``mu_bar``, in ``1 / [P_gu]^2`` per sample.

        Raises
        ------
        ValueError
            If ``lambda_max + gamma == 0``.
        """
        den = self.lambda_max + gamma
        if den == 0.0:
            raise ValueError(f"lambda_max + gamma must be nonzero, got lambda_max="
                             f"{self.lambda_max!r}, gamma={gamma!r}")
        return self.dt * mu / den

    def update(self, W, g, mu, gamma):
        """One adaptation step, Eq. (10), in place on :attr:`theta`.

        Parameters
        ----------
        W : numpy.ndarray
            Basis matrix ``W[k]``, ``(n_iface, n_theta)`` (Eq. 7).
        g : numpy.ndarray
            Interface gap ``g[k]`` in m, ``(n_iface,)``.
        mu : float
            Normalized adaptation gain in 1/s.
        gamma : float
            Regularization factor, >= 0.

        Returns
        -------
        mu_bar : float
            Per-sample gain of Eq. (11).
        nu : float
            Leakage factor ``1 - mu_bar gamma``.

        Raises
        ------
        ValueError
            If ``lambda_max + gamma == 0``.

        Notes
        -----
        No shape validation (per-tick method).
        """
        den = self.lambda_max + gamma
        if den == 0.0:
            raise ValueError(f"lambda_max + gamma must be nonzero, got lambda_max="
                             f"{self.lambda_max!r}, gamma={gamma!r}")
        mb = self.dt * mu / den
        nu = 1.0 - mb * gamma
        th = self._theta
        if self._tiny:      # theta_j := nu theta_j - (mu_bar g) (P^T w)_j
            mg = mb * float(g[0])
            w0, w1 = W[0].tolist()
            t0, t1 = th.tolist()
            p00, p01, p10, p11 = self._p
            th[0] = nu * t0 - mg * (p00 * w0 + p10 * w1)
            th[1] = nu * t1 - mg * (p01 * w0 + p11 * w1)
            return mb, nu
        if self._small:
            tl = th.tolist()
            if len(g) == 1:     # one interface DOF: theta_j := nu theta_j - (mu_bar g) (P^T w)_j
                mg = mb * float(g[0])
                w = W[0].tolist()
                for j, col in enumerate(self._pt):
                    z = 0.0
                    for pij, wi in zip(col, w):
                        z += pij * wi
                    th[j] = nu * tl[j] - mg * z
                return mb, nu
            gl = g.tolist()
            Wl = W.tolist()
            wg = [0.0] * self.n_theta          # (W^T g)_i
            for gr, row in zip(gl, Wl):
                for i, wri in enumerate(row):
                    wg[i] += wri * gr
            for j, col in enumerate(self._pt):
                z = 0.0
                for pij, x in zip(col, wg):
                    z += pij * x
                th[j] = nu * tl[j] - mb * z
            return mb, nu
        b1 = self._b1
        b2 = self._b2
        np.dot(g, W, out=b1)
        np.dot(b1, self.p_gu, out=b2)
        b2 *= mb
        th *= nu
        th -= b2
        return mb, nu

    def set_p_gu(self, p_gu):
        """Adapt from now on with another ``P_gu`` (a re-identification); :attr:`theta` is kept.

        Parameters
        ----------
        p_gu : array_like
            The new ``(n_theta, n_theta)`` matrix, finite.
        """
        P = np.array(p_gu, dtype=float)
        if P.shape != (self.n_theta, self.n_theta) or not np.all(np.isfinite(P)):
            raise ValueError(f"p_gu must be a finite {self.n_theta}x{self.n_theta} matrix, got {P!r}")
        P.setflags(write=False)
        self.p_gu = P
        self.lambda_max = float(np.linalg.eigvalsh(P.T @ P)[-1])
        self._p = [float(v) for v in P.ravel()] if self._tiny else None
        self._pt = P.T.tolist() if self._small else None

    def reset(self):
        """Return :attr:`theta` to ``theta0``."""
        self._theta[:] = self._theta0
