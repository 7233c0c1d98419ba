"""The external force on the virtual component when it is not harmonic: band-limited random noise.

The harmonic excitation of Eq. (6) is computed in the tick (``f_ext_amp cos(Omega_0 t)``). A
non-harmonic one, where the harmonic filter has no claim, is a sequence computed once, here, before
the adaptation phase and then read tick by tick (``f_ext[k] = ramp(t) seq[k mod n]``):
:func:`band_limited_noise` is seeded, so a run and its log's ``rig log summary`` regenerate the
same sequence, and :func:`response_rms` is the virtual component's own RMS response to it (the
random case's normalization, :func:`runner.metrics.y_amp_vir`).
"""
from __future__ import annotations

import numpy as np

__all__ = ["band_limited_noise", "response_rms", "sequence_of"]


def sequence_of(excitation, dt: float, duration_s: float) -> np.ndarray | None:
    """The force sequence of an ``[excitation]`` table (:class:`testconfig.schema.Excitation`), ``(n, n_dof)``
    [N], one value per tick of a phase of ``duration_s`` [s] at ``dt`` [s]; None for the harmonic kind."""
    if excitation.kind == "harmonic":
        return None
    n = max(1, int(round(duration_s / dt)))
    return band_limited_noise(n, dt, excitation.band_hz, excitation.amplitude_n, excitation.seed)


def band_limited_noise(n: int, dt: float, band_hz, rms, seed: int) -> np.ndarray:
    """Seeded Gaussian noise with every Fourier component outside ``band_hz`` removed.

    Parameters
    ----------
    n : int
        Number of samples (ticks), >= 1.
    dt : float
        Sample period [s].
    band_hz : (low, high)
        Pass band [Hz]; the components at ``low <= f <= high`` of the discrete Fourier transform
        of white noise of length ``n`` are kept, all others zeroed.
    rms : array_like
        RMS of the result per channel [N], ``(n_ch,)``.
    seed : int
        Seed of :func:`numpy.random.default_rng`.

    Returns
    -------
    numpy.ndarray
        ``(n, n_ch)``, zero mean, each column's RMS exactly ``rms`` (0 if the band holds no bin).
    """
    n = max(1, int(n))
    rms = np.atleast_1d(np.asarray(rms, dtype=float))
    white = np.random.default_rng(int(seed)).standard_normal((n, rms.size))
    spec = np.fft.rfft(white, axis=0)
    f = np.fft.rfftfreq(n, float(dt))
    spec[(f < band_hz[0]) | (f > band_hz[1])] = 0.0
    x = np.fft.irfft(spec, n=n, axis=0)
    now = np.sqrt(np.mean(x ** 2, axis=0))
    scale = np.divide(rms, now, out=np.zeros_like(rms), where=now > 0)
    return np.ascontiguousarray(x * scale)


def response_rms(M, D, K, G, seq: np.ndarray, dt: float) -> np.ndarray:
    """RMS of the interface displacement ``G q`` of ``M q'' + D q' + K q = f`` in the periodic steady state
    under the force sequence ``seq`` ``(n, n_dof)`` [m], per interface DOF: Parseval over its DFT bins,
    ``Y(w) = G (K - w^2 M + j w D)^-1 F(w)``."""
    M, D, K, G = (np.asarray(a, dtype=float) for a in (M, D, K, G))
    n = seq.shape[0]
    F = np.fft.rfft(seq, axis=0)
    w = 2 * np.pi * np.fft.rfftfreq(n, float(dt))
    Y = np.zeros((len(w), G.shape[0]), dtype=complex)
    for i, wi in enumerate(w):
        if wi == 0.0:
            continue                          # the mean is zero: no DC response, and K may be singular
        Y[i] = G @ np.linalg.solve(K - wi ** 2 * M + 1j * wi * D, F[i])
    # one-sided spectrum: every bin but DC (and Nyquist for even n) stands for two
    weight = np.full(len(w), 2.0)
    weight[0] = 1.0
    if n % 2 == 0:
        weight[-1] = 1.0
    power = (weight[:, None] * np.abs(Y) ** 2).sum(axis=0) / n ** 2
    return np.sqrt(power)
