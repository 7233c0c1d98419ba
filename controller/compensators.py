"""The compensator seam: what turns the virtual interface displacement into the actuator demand.

Between the virtual substructure's interface displacement ``y_vir`` and the actuator demand ``u``
sits one piece, chosen by the configuration's ``[compensator] kind``. ``harmonic`` (the default)
is the paper's adaptive harmonic feedforward filter with its power-flow supervisor
(:class:`controller.hybrid.HybridController` runs it itself, as it always did); the classes here
are the other kinds, and :class:`PassivityController` may sit on top of any kind. This module is
the **readable reference** of each: the compiled tick (:mod:`controller.kernel`) is the
implementation, written in the same order of operations, and ``tests/test_compiled_compensators.py``
holds the two to 1e-12. docs/compensators.md describes the interface and how to add a kind.

A kind's interface (``n`` interface DOF, SI units):

* ``__init__(params, n_iface, dt)`` with ``params`` its table (:data:`testconfig.schema.COMPENSATOR_PARAMS`);
* ``start(delay_s)``: the adaptation phase begins from rest; ``delay_s`` is the identification
  phase's delay estimate per interface DOF [s] (:meth:`HarmonicIdentifier.delay_estimate
  <controller.identification.HarmonicIdentifier.delay_estimate>`), or None when no identification ran;
* ``step(y_vir, ydot_vir, y_exp, out) -> out``: one tick, ``y_vir`` [m] and ``ydot_vir`` [m/s] the
  virtual interface displacement and velocity, ``y_exp`` [m] the measured one; writes ``u`` [m];
* ``skip(y_vir)``: a tick the rig sampled without the host (HIL), no measurement;
* ``coefficients``: ``(3 n,)`` what the tick record's ``comp`` field shows;
* ``arrays()``: its constants and state as the kernel's ``(cf, ci, cs, cb)`` arrays.
"""
from __future__ import annotations

import math

import numpy as np

from testconfig.schema import AtsParams, GainParams, NoneParams, PolynomialParams

__all__ = ["NoCompensation", "ConstantGain", "PolynomialPredictor", "AdaptiveTimeSeries", "PassivityController",
           "make_compensator", "extrapolation_weights", "butterworth2", "KINDS"]


def _delays(params, delay_s, n: int) -> np.ndarray:
    """The delay estimate per interface DOF [s]: ``params.delay_s`` or the identified one."""
    if params.delay_source == "given":
        return np.full(n, float(params.delay_s))
    if delay_s is None:
        raise ValueError("compensator.params.delay_source: 'identify' takes the delay from the identification "
                         "phase, and none ran (P_gu was given): set delay_source = 'given' and delay_s")
    d = np.atleast_1d(np.asarray(delay_s, dtype=float)).reshape(-1)
    if d.shape != (n,) or not np.all(np.isfinite(d)):
        raise ValueError(f"compensator: the identified delay must be {n} finite values, got {d!r}")
    return d


class NoCompensation:
    """No compensation: the demand is the virtual interface displacement as it is, ``u[k] = y_vir[k]``.

    What a hybrid test does without any delay or amplitude compensation; its gap is the actuation
    system's own tracking error.
    """

    kind = "none"
    needs_delay = False

    def __init__(self, params: NoneParams, n_iface: int, dt: float):
        self.params, self.n_iface, self.dt = params, int(n_iface), float(dt)
        self.coefficients = np.zeros(3 * self.n_iface)

    def start(self, delay_s=None) -> None:
        """Nothing to reset."""

    def step(self, y_vir, ydot_vir, y_exp, out):
        out[:] = y_vir
        return out

    def skip(self, y_vir) -> None:
        """Nothing to do."""

    def arrays(self):
        return np.zeros(1), np.zeros(1, dtype=np.int64), np.zeros(1), np.zeros((1, 1))


class ConstantGain(NoCompensation):
    """A constant amplitude factor, ``u[k] = g y_vir[k]``: the worked example of docs/compensators.md.

    ``coefficients`` shows ``[g, 0, 0]`` per interface DOF.
    """

    kind = "gain"

    def __init__(self, params: GainParams, n_iface: int, dt: float):
        super().__init__(params, n_iface, dt)
        self.gain = float(params.gain)
        self.coefficients[0::3] = self.gain

    def step(self, y_vir, ydot_vir, y_exp, out):
        g = self.gain
        for r in range(self.n_iface):
            out[r] = g * float(y_vir[r])
        return out

    def arrays(self):
        return np.array([self.gain]), np.zeros(1, dtype=np.int64), np.zeros(1), np.zeros((1, 1))


def extrapolation_weights(alpha: float, order: int) -> np.ndarray:
    """Lagrange weights that extrapolate a polynomial through equally spaced past samples.

    ``p(alpha) = sum_j w_j x_j`` for the polynomial of degree ``order`` through ``(0, x_0)``,
    ``(-1, x_1)``, ..., ``(-order, x_order)`` (``x_j`` the sample ``j`` steps back):
    ``w_j = prod_{m != j} (alpha + m) / (m - j)``. For ``order = 3`` and ``alpha = 1`` they are
    Horiuchi's ``4, -6, 4, -1``.
    """
    w = np.empty(order + 1)
    for j in range(order + 1):
        num = 1.0
        den = 1.0
        for m in range(order + 1):
            if m != j:
                num *= alpha + m
                den *= m - j
        w[j] = num / den
    return w


class PolynomialPredictor(NoCompensation):
    """Polynomial forward prediction of the demand over a constant delay estimate.

    Horiuchi, Inoue, Konno and Namita (1999), *Real-time hybrid experimental system with actuator
    delay compensation and its application to a piping system with energy absorber*, Earthquake
    Engng Struct. Dyn. 28, 1121-1141: the actuator is commanded with the displacement the
    numerical model will have one delay later, extrapolated by an ``order``-th degree polynomial
    (third order in the paper) through the present and past target displacements ::

        u[k] = sum_{j=0}^{order} w_j(alpha) y_vir[k - j m],    alpha = tau / (m dt)

    with the Lagrange weights of :func:`extrapolation_weights` (for ``alpha = 1``, third order:
    ``u[k] = 4 y[k] - 6 y[k-1] + 4 y[k-2] - y[k-3]``, the paper's formula), ``m dt`` the spacing
    of the samples (``step_s``) and ``tau`` the delay estimate: given, or identified from the same
    identification phase (the phase lag of ``y_exp`` behind the demand at the excitation
    frequency, :meth:`~controller.identification.HarmonicIdentifier.delay_estimate`), times
    ``delay_scale``, at least 0. The samples before the adaptation phase are the virtual
    component's rest, 0. It compensates a delay; an amplitude error of the actuation stays.
    ``coefficients`` shows ``[tau, alpha, 0]`` per interface DOF.
    """

    kind = "polynomial"
    needs_delay = True

    def __init__(self, params: PolynomialParams, n_iface: int, dt: float):
        super().__init__(params, n_iface, dt)
        self.order = int(params.order)
        self.m = max(1, int(round(params.step_s / self.dt)))
        self.n_hist = self.order * self.m + 1
        self.hist = np.zeros((self.n_hist, self.n_iface))
        self.weights = np.zeros((self.n_iface, self.order + 1))
        self.pos = 0

    def start(self, delay_s=None) -> None:
        tau = np.maximum(_delays(self.params, delay_s, self.n_iface) * self.params.delay_scale, 0.0)
        for r in range(self.n_iface):
            a = float(tau[r]) / (self.m * self.dt)
            self.weights[r] = extrapolation_weights(a, self.order)
            self.coefficients[3 * r], self.coefficients[3 * r + 1] = float(tau[r]), a
        self.hist[:] = 0.0
        self.pos = 0

    def _push(self, y_vir) -> None:
        self.pos = p = (self.pos + 1) % self.n_hist
        for r in range(self.n_iface):
            self.hist[p, r] = float(y_vir[r])

    def step(self, y_vir, ydot_vir, y_exp, out):
        self._push(y_vir)
        p, L, m, h = self.pos, self.n_hist, self.m, self.hist
        for r in range(self.n_iface):
            w = self.weights[r]
            acc = 0.0
            for j in range(self.order + 1):
                acc += float(w[j]) * float(h[(p - j * m) % L, r])
            out[r] = acc
        return out

    def skip(self, y_vir) -> None:
        self._push(y_vir)

    def arrays(self):
        ci = np.array([self.order, self.m, self.n_hist, self.pos], dtype=np.int64)
        return self.weights.reshape(-1).copy(), ci, np.zeros(1), self.hist


def butterworth2(cutoff_hz: float, dt: float) -> tuple[float, float, float, float, float]:
    """``(b0, b1, b2, a1, a2)`` of a second-order Butterworth low pass (bilinear transform, pre-warped at the cut-off)."""
    k = math.tan(math.pi * cutoff_hz * dt)
    q = math.sqrt(2.0)
    norm = 1.0 / (1.0 + q * k + k * k)
    b0 = k * k * norm
    return b0, 2.0 * b0, b0, 2.0 * (k * k - 1.0) * norm, (1.0 - q * k + k * k) * norm


# AdaptiveTimeSeries: the float state per interface DOF (stride _ATS_CS) and the int state
_A0, _A1, _A2, _VPREV, _XS1, _XS2, _US1, _US2 = range(8)
_ATS_CS = 8
_CI_S, _CI_L, _CI_NW, _CI_FILT, _CI_N = range(5)


class AdaptiveTimeSeries(NoCompensation):
    """The adaptive time series (ATS) compensator of Chae, Kazemibidokhti and Ricles (2013).

    Chae, Kazemibidokhti and Ricles (2013), *Adaptive time series compensator for delay
    compensation of servo-hydraulic actuator systems for real-time hybrid simulation*, Earthquake
    Engng Struct. Dyn. 42(11), 1697-1715. The command is a time series of the target displacement
    and its first two derivatives ::

        u[k] = a0 y_vir[k] + a1 y_vir'[k] + a2 y_vir''[k]

    (``a0`` the amplitude factor, ``a1 ~ a0 tau`` and ``a2 ~ a0 tau^2 / 2`` for a delay ``tau``),
    with the coefficients identified online, by least squares, from the measured displacement
    ``x_m = y_exp`` and the command over a moving window: the same relation written for what
    the actuator did, ``U = X_m A`` with rows ``[x_m, x_m', x_m'']`` and ``U`` the commands, gives ::

        A = [a0, a1, a2]^T = (X_m^T X_m)^-1 X_m^T U

    Each coefficient is then clipped to its range (``a*_range``, the bounds of the paper's
    Table 1) and its change per update to ``max_rate`` times the update interval. As in the
    authors' published implementation: the window (``window_s``) holds every ``skip``-th sample,
    ``x_m`` and ``u`` pass the same low pass before the fit (``filter_hz``, second-order
    Butterworth; 0: none), the derivatives of ``x_m`` are central differences over ``skip``
    samples, the coefficients update once the window is full and only while the RMS of ``x_m``
    over it exceeds ``threshold_m``, and they start at ``a0 = 1, a1 = tau, a2 = tau^2 / 2``
    with ``tau`` the delay estimate (given, or identified as for :class:`PolynomialPredictor`).
    The target's velocity is the virtual component's own, ``y_vir' = G q'``; its acceleration the
    backward difference of that velocity. ``coefficients`` shows ``[a0, a1, a2]`` per interface
    DOF; each DOF is a compensator of its own.

    The fit solves the 3 x 3 normal equations by Cramer's rule, skipping an update whose
    determinant is below ``1e-12`` of the product of the diagonal (a harmonic ``x_m`` makes
    ``x_m''`` and ``x_m`` collinear: then only ``a0 - a2 Omega^2`` and ``a1`` are determined,
    and the bounds keep the rest).
    """

    kind = "ats"
    needs_delay = True

    def __init__(self, params: AtsParams, n_iface: int, dt: float):
        super().__init__(params, n_iface, dt)
        n = self.n_iface
        self.S = int(params.skip)
        self.L = 2 * self.S + 1
        self.h = self.S * self.dt
        self.n_window = max(3, int(math.floor(params.window_s / self.h)))
        self.filtered = params.filter_hz > 0.0
        if self.filtered and not params.filter_hz < 0.5 / self.dt:
            raise ValueError(f"compensator.params.filter_hz: must be below the Nyquist frequency {0.5 / self.dt} Hz, "
                             f"got {params.filter_hz}")
        self.filt = butterworth2(params.filter_hz, self.dt) if self.filtered else (1.0, 0.0, 0.0, 0.0, 0.0)
        self.lo = [params.a0_range[0], params.a1_range[0], params.a2_range[0]]
        self.hi = [params.a0_range[1], params.a1_range[1], params.a2_range[1]]
        self.step_max = [float(r) * self.h for r in params.max_rate]
        self.inv_dt = 1.0 / self.dt
        self.inv_2h = 1.0 / (2.0 * self.h)
        self.inv_h2 = 1.0 / (self.h * self.h)
        self.threshold = float(params.threshold_m)
        self.cs = np.zeros(_ATS_CS * n)
        self.count = [0] * n
        self.wpos = [0] * n
        self.buf = np.zeros((2 * self.L + self.n_window, 4 * n))   # rows: x_m ring, u ring, the window
        self.updates = 0
        self.n = 0

    def start(self, delay_s=None) -> None:
        tau = _delays(self.params, delay_s, self.n_iface)
        self.cs[:] = 0.0
        self.buf[:] = 0.0
        for r in range(self.n_iface):
            t = float(tau[r])
            c = _ATS_CS * r
            self.cs[c + _A0], self.cs[c + _A1], self.cs[c + _A2] = 1.0, t, 0.5 * t * t
            self.coefficients[3 * r:3 * r + 3] = self.cs[c:c + 3]
            self.count[r] = self.wpos[r] = 0
        self.n = 0

    def _lowpass(self, x: float, c: int, s1: int, s2: int) -> float:
        if not self.filtered:
            return x
        b0, b1, b2, a1, a2 = self.filt
        cs = self.cs
        y = b0 * x + cs[c + s1]
        cs[c + s1] = b1 * x - a1 * y + cs[c + s2]
        cs[c + s2] = b2 * x - a2 * y
        return y

    def _fit(self, r: int) -> None:
        """Least squares over the full window of DOF ``r``; clip and rate-limit the coefficients."""
        w = self.buf[2 * self.L:, 4 * r:4 * r + 4]
        n00 = n01 = n02 = n11 = n12 = n22 = b0 = b1 = b2 = 0.0
        for j in range(self.n_window):
            x, xd, xdd, u = float(w[j, 0]), float(w[j, 1]), float(w[j, 2]), float(w[j, 3])
            n00 += x * x
            n01 += x * xd
            n02 += x * xdd
            n11 += xd * xd
            n12 += xd * xdd
            n22 += xdd * xdd
            b0 += x * u
            b1 += xd * u
            b2 += xdd * u
        if not math.sqrt(n00 / self.n_window) > self.threshold:
            return
        c11 = n11 * n22 - n12 * n12
        c12 = n01 * n22 - n12 * n02
        c13 = n01 * n12 - n11 * n02
        det = n00 * c11 - n01 * c12 + n02 * c13
        if not abs(det) > 1e-12 * (n00 * n11 * n22):
            return
        new = [(b0 * c11 - n01 * (b1 * n22 - n12 * b2) + n02 * (b1 * n12 - n11 * b2)) / det,
               (n00 * (b1 * n22 - n12 * b2) - b0 * c12 + n02 * (n01 * b2 - b1 * n02)) / det,
               (n00 * (n11 * b2 - b1 * n12) - n01 * (n01 * b2 - b1 * n02) + b0 * c13) / det]
        c = _ATS_CS * r
        for q in range(3):
            a = new[q]
            a = self.lo[q] if a < self.lo[q] else (self.hi[q] if a > self.hi[q] else a)
            old = self.cs[c + q]
            d = a - old
            if d > self.step_max[q]:
                a = old + self.step_max[q]
            elif d < -self.step_max[q]:
                a = old - self.step_max[q]
            self.cs[c + q] = a
            self.coefficients[3 * r + q] = a
        self.updates += 1

    def step(self, y_vir, ydot_vir, y_exp, out):
        n, S, L = self.n, self.S, self.L
        cs, buf = self.cs, self.buf
        row = n % L
        for r in range(self.n_iface):
            c = _ATS_CS * r
            buf[row, r] = self._lowpass(float(y_exp[r]), c, _XS1, _XS2)
            if n >= 2 * S and n % S == 0:           # a regression row centred S ticks back
                x0, x1, x2 = float(buf[(n - 2 * S) % L, r]), float(buf[(n - S) % L, r]), float(buf[row, r])
                wr = 2 * L + self.wpos[r]
                buf[wr, 4 * r] = x1
                buf[wr, 4 * r + 1] = (x2 - x0) * self.inv_2h
                buf[wr, 4 * r + 2] = (x2 - 2.0 * x1 + x0) * self.inv_h2
                buf[wr, 4 * r + 3] = buf[L + (n - S) % L, r]
                self.wpos[r] = (self.wpos[r] + 1) % self.n_window
                if self.count[r] < self.n_window:
                    self.count[r] += 1
                if self.count[r] == self.n_window:
                    self._fit(r)
            y, v = float(y_vir[r]), float(ydot_vir[r])
            acc = (v - cs[c + _VPREV]) * self.inv_dt
            cs[c + _VPREV] = v
            u = cs[c + _A0] * y + cs[c + _A1] * v + cs[c + _A2] * acc
            out[r] = u
            buf[L + row, r] = self._lowpass(u, c, _US1, _US2)
        self.n = n + 1
        return out

    def skip(self, y_vir) -> None:
        """A tick without a measurement: the histories and the window restart, the coefficients hold."""
        for r in range(self.n_iface):
            c = _ATS_CS * r
            for s in (_XS1, _XS2, _US1, _US2):
                self.cs[c + s] = 0.0
            self.count[r] = self.wpos[r] = 0
        self.n = 0

    def arrays(self):
        f = self.filt
        cf = np.array([self.inv_dt, self.inv_2h, self.inv_h2, self.threshold, f[0], f[1], f[2], f[3], f[4],
                       *self.lo, *self.hi, *self.step_max])
        ci = np.zeros(5 + 2 * self.n_iface, dtype=np.int64)
        ci[_CI_S], ci[_CI_L], ci[_CI_NW], ci[_CI_FILT], ci[_CI_N] = self.S, self.L, self.n_window, self.filtered, self.n
        ci[5::2], ci[6::2] = self.count, self.wpos
        return cf, ci, self.cs, self.buf


class PassivityController:
    """The time-domain passivity observer (PO) and controller (PC) at the virtual interface.

    Hannaford and Ryu (2002), *Time-domain passivity control of haptic interfaces*, IEEE Trans.
    Robotics and Automation 18(1), 1-10, applied to the transfer system of a hybrid test as the
    passivity-based alternative to the power-flow supervisor (section 1 of the paper: a variable
    virtual damper at the numerical substructure, driven by the energy the actuator put in).
    The observer integrates the power into the transfer system, ``P_in = lambda . g'`` (Eq. 12),
    and the controller's own dissipation ::

        E_obs[k] = dt sum_{j <= k} P_in[j] + dt sum_{j < k} alpha[j] |v[j]|^2,    v = y_vir'

    and the controller, an impedance-causality series damper at the port the virtual component
    sees (it receives the force, its velocity is known exactly), acts while the observed energy is
    negative ::

        alpha[k] = -E_obs[k] / (dt |v[k]|^2)  if E_obs[k] < 0 (else 0), at most alpha_max
        f_b^VIR[k] = -lambda[k] - alpha[k] v[k]

    so ``E_obs[k] + dt alpha[k] |v[k]|^2 = 0`` whenever ``alpha`` is not capped: the transfer system
    with its controller never puts out energy. It changes the test where it acts (the virtual
    component is damped): ``energy`` minus ``E_in`` is what it took out.

    Attributes
    ----------
    alpha : float
        The damping of the last tick [N s/m].
    energy : float
        ``E_obs[k] + dt alpha[k] |v[k]|^2`` [J], the tick record's ``pc_energy``.
    """

    def __init__(self, alpha_max: float, dt: float, n_iface: int):
        self.alpha_max, self.dt, self.n_iface = float(alpha_max), float(dt), int(n_iface)
        self.reset()

    def reset(self) -> None:
        self.alpha = 0.0
        self.energy = 0.0

    def step(self, p_in: float, ydot_vir) -> float:
        """This tick's damping ``alpha`` [N s/m] from its ``P_in`` [W] and the virtual interface velocity [m/s]."""
        e = self.energy + p_in * self.dt
        v2 = 0.0
        for r in range(self.n_iface):
            v = float(ydot_vir[r])
            v2 += v * v
        a = 0.0
        if e < 0.0 and v2 > 0.0:
            a = -e / (self.dt * v2)
            if a >= self.alpha_max:
                a = self.alpha_max
                e = e + a * v2 * self.dt
            else:
                e = 0.0
        self.alpha, self.energy = a, e
        return a


#: the reference class of each kind but ``harmonic`` (which HybridController runs itself)
KINDS = {"none": NoCompensation, "gain": ConstantGain, "polynomial": PolynomialPredictor,
         "ats": AdaptiveTimeSeries}


def make_compensator(kind: str, params, n_iface: int, dt: float):
    """The reference compensator of ``kind`` (None for ``harmonic``: the controller's own filter)."""
    if kind == "harmonic":
        return None
    try:
        cls = KINDS[kind]
    except KeyError:
        raise ValueError(f"compensator.kind: no compensator {kind!r} (known: harmonic, {', '.join(KINDS)})") from None
    return cls(params, n_iface, dt)
