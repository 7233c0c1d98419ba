"""The calibration: the simulated rig's parameters fitted to logs by nonlinear least squares.

The residual
------------
For every log and both measured channels (position ``y_exp`` [m], force [N]):
the logged demand is replayed through the simulated rig with the trial
parameters (:class:`twin.replay.Replay`), the host's sensor models are applied
(:func:`twin.replay.apply_sensor`), and the difference to the logged reading
is low-passed (zero-phase Butterworth, ``cutoff_hz``, the excitation's band)
and decimated to about three samples per period of the cut-off. Each
(log, channel) is divided by its noise in the band (first from the sensors'
settings, then from its own residual at the previous optimum), so position
and force weigh by how well they can be fitted (a feasible generalized least
squares) and the weighted residual has unit variance at the optimum.

The chatter of the drive
------------------------
The cascaded drive closes its loops on 1 um encoder counts: the rod dithers by
a count, and the load cell sees that mass's acceleration. This chatter is
deterministic chaos: a change of 1e-7 in any parameter changes its details, so
a finite difference of the quantized rig's residual is mostly noise and the
least squares crawls. The fit therefore replays the rig with the drive's
encoder continuous (``continuous_encoder``: a smooth function of the
parameters, whose optimum lies within about 1 % of the quantized one), and then
corrects for the difference: a few Gauss-Newton steps with the continuous
replay's Jacobian and the *quantized* replay's residual (``defect_steps``, a
defect correction; steps along directions the logs do not determine are cut by
a truncated pseudo-inverse, and a step that does not lower the quantized cost
is halved, then dropped). The written twin keeps the drive's encoder.

The fit
-------
``scipy.optimize.least_squares`` on the coordinates of :mod:`twin.params`:
Levenberg-Marquardt (MINPACK; it needed a third of the Jacobians of the trust
region reflective method on our logs), polished by the latter within the
bounds when it ends outside them. The Jacobian is our own: a forward
difference of ``fd_step`` in each simulated parameter, and for a sensor
parameter the same on the stored trajectories, without a new simulation; the
simulations of one Jacobian run in ``workers`` threads (the replay's compiled
loop holds no GIL). Round 1 fits everything but the sensors' bandwidths (below
the band a first-order lag is a delay: the two make one valley) with
fractional delays; the delays are then rounded to whole samples (the sensor
models delay by whole samples) and held, the bandwidths freed, the weights
renewed and round 2 fitted; a further round only if round 2 still gained
more than 5 % (at most ``max_rounds``).

The uncertainty
---------------
At the optimum, with the weighted residual ``r`` (``N`` samples, ``p``
parameters) and Jacobian ``J``: ``s^2 = r.r / (N - p)`` and the Jacobian's
covariance ``s^2 (J^T J)^-1`` (``ci_jacobian``; through the eigen-decomposition
of the column-normalized ``J^T J``: a direction of zero curvature gives an
infinite variance to every parameter it involves, as in
``mujoco.sysid.calculate_intervals``). The chaos left in the band is
correlated over tens of milliseconds, so those intervals are optimistic (by 2
to 3 on our logs: the truth fell outside them); the intervals reported
(``ci``) are a block-robust sandwich ``A M A`` (``A = (J^T J)^-1``, ``M`` the
sum of ``(J_b^T r_b)(J_b^T r_b)^T`` over blocks of ``block_s`` = 0.1 s of
residual), at least the Jacobian's: the truth fell within 2 of their
half-widths in every case we ran. 95 % intervals ``t(0.975, N - p) sqrt(C_ii)``,
correlations ``C_ij / sqrt(C_ii C_jj)``. A parameter is *not identifiable* from
these logs when its interval exceeds ``rel_ci_max`` (5 %) of its value (a
delay: half a sample); a correlation above ``corr_max`` is reported beside it
(the pair is then identified together, well or not as the interval says).

Why not ``mujoco.sysid``: it needs ``absl`` (not installed here: the module
imports nothing), and its rollouts drive MuJoCo's own actuators with an
open-loop control sequence (``mujoco.rollout``), while our demand passes a
cascaded drive that closes three loops at every physics step; the drive and
sensor parameters are not MjSpec parameters. What it does at the optimum, the
Jacobian's confidence intervals, is done here the same way.
"""
from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import math
import time
from dataclasses import dataclass, field

import mujoco
import numpy as np
import scipy.optimize
import scipy.special
from scipy.signal import butter, sosfiltfilt

from twin.logs import IdentLog
from twin.params import ParamSpec
from twin.replay import Replay, apply_sensor

__all__ = ["FitOptions", "Calibration", "calibrate", "spring_coefficients", "CHANNELS"]

CHANNELS = ("position", "force")
#: the least noise a channel is assumed to have (the first weights), position [m], force [N]
NOISE_FLOOR = {"position": 3e-7, "force": 0.01}


@dataclass
class FitOptions:
    """Settings of a calibration (SI)."""

    cutoff_hz: float = 150.0       # the residual's low pass [Hz]
    fd_step: float = 1e-3          # relative finite-difference step of a simulated parameter
    max_rounds: int = 3            # rounds of (weights, least squares)
    max_nfev: int = 15             # least-squares evaluations of the first round (later ones: half)
    tol: float = 1e-3              # least squares' ftol and xtol
    continuous_encoder: bool = True  # replay with the drive's encoder continuous (see the module docstring)
    defect_steps: int = 3          # Gauss-Newton steps with the quantized replay after the continuous fit
    workers: int = 1               # threads for the simulations of one Jacobian
    ci_level: float = 0.95
    block_s: float = 0.1           # the robust covariance's blocks of residual [s of the log]
    rel_ci_max: float = 0.05       # an interval wider than this share of the value: not identifiable
    corr_max: float = 0.95         # a correlation above this is reported beside the parameter
    verbose: bool = False


@dataclass
class Calibration:
    """The result of :func:`calibrate` (every value SI, in the parameters' units)."""

    specs: list[ParamSpec]
    start: dict[str, float]
    values: dict[str, float]
    ci: dict[str, float]                        # 95 % half-width (block-robust, at least the Jacobian's)
    ci_jacobian: dict[str, float]               # 95 % half-width of s^2 (J^T J)^-1 alone
    interval: dict[str, tuple[float, float]]    # 95 % interval
    corr_names: list[str]                       # the continuous parameters, the order of corr
    corr: np.ndarray
    identifiable: dict[str, bool]
    reason: dict[str, str]
    derived: dict[str, dict]                    # name -> {value, ci, unit, start}
    rms: dict[str, dict[str, dict[str, float]]]  # log -> channel -> {"start", "final"} (filtered, SI)
    logs: list[IdentLog]
    traces: dict[str, dict[str, np.ndarray]]    # log -> {"y_start", "y_final", "f_start", "f_final"}
    sensors: dict[str, dict[str, float]]        # the twin's sensors: channel -> {bandwidth_hz, offset, delay_s}
    s2: float
    jacobian: np.ndarray | None                 # weighted, in the fit's coordinates (the corr_names' order)
    residual: np.ndarray | None                 # weighted, at the optimum
    segments: list[int]                         # sizes of the residual's (log, channel) parts, in order
    block: int                                  # the robust covariance's block [residual samples]
    n_residual: int
    nfev: int
    rounds: int
    wall_s: float
    options: FitOptions = field(default_factory=FitOptions)

    def relative_ci(self, name: str) -> float:
        """The interval's half-width over |value| (additive parameters: over their scale)."""
        spec = next(s for s in self.specs if s.name == name)
        v = self.values[name]
        if spec.mode == "additive":
            return self.ci[name] / spec.scale
        return self.ci[name] / abs(v) if v else math.inf


class _Problem:
    """The residual and its Jacobian over the continuous coordinates (weights set between rounds)."""

    def __init__(self, logs: list[IdentLog], rig, specs: list[ParamSpec], opt: FitOptions):
        self.logs, self.specs, self.opt = logs, specs, opt
        dts = {round(lg.dt, 12) for lg in logs}
        if len(dts) != 1:
            raise ValueError(f"the logs run at different control periods {sorted(dts)} s; calibrate them apart")
        self.dt = logs[0].dt
        self.replay = Replay(rig, self.dt, continuous_encoder=opt.continuous_encoder)
        self.cont = list(specs)
        self.phys_idx = [j for j, s in enumerate(self.cont) if s.where != "sensor"]
        self.phys = [self.cont[j] for j in self.phys_idx]
        self.replay.check([s.name for s in self.phys])
        self.quantized = float(getattr(rig.drive_params, "encoder_resolution_m", 0.0)) > 0
        base = rig.sensors
        self.sensor_base = {c: {"bandwidth_hz": getattr(base, c).bandwidth_hz, "offset": getattr(base, c).offset,
                                "delay_steps": getattr(base, c).delay_s / self.dt} for c in CHANNELS}
        fc = min(opt.cutoff_hz, 0.45 / self.dt)
        self.sos = butter(4, fc * 2 * self.dt, output="sos")
        self.q = max(1, int(1.0 / (self.dt * 3.0 * fc)))
        self.keep = [lg.valid[::self.q].copy() for lg in logs]
        # first weights: each channel's noise in the band, from the sensors' settings (at least a floor)
        band = math.sqrt(2.0 * fc * self.dt)
        sigma = {c: max(math.hypot(getattr(base, c).noise_std, getattr(base, c).resolution / math.sqrt(12.0)),
                        NOISE_FLOOR[c]) * band for c in CHANNELS}
        self.weights = {(i, c): 1.0 / sigma[c] for i in range(len(logs)) for c in CHANNELS}
        self.free = np.ones(len(self.cont), bool)      # coordinates the least squares moves
        self._cache: dict[tuple, list] = {}
        self._jcache: dict[bytes, dict] = {}
        self.nfev = 0
        self._pool = cf.ThreadPoolExecutor(opt.workers) if opt.workers > 1 else None

    def close(self) -> None:
        if self._pool is not None:
            self._pool.shutdown()

    # -- values ---------------------------------------------------------------------
    def values(self, x: np.ndarray) -> dict[str, float]:
        return {s.name: s.from_x(float(v)) for s, v in zip(self.cont, x)}

    def _phys_values(self, x: np.ndarray) -> tuple:
        return tuple(self.cont[j].from_x(float(x[j])) for j in self.phys_idx)

    def _sensors(self, x: np.ndarray) -> dict[str, dict]:
        sens = {c: dict(self.sensor_base[c]) for c in CHANNELS}
        for s, v in zip(self.cont, x):
            if s.where == "sensor":
                sens[s.channel]["delay_steps" if s.key == "delay_s" else s.key] = (
                    float(v) if s.key == "delay_s" else s.from_x(float(v)))
        return sens

    # -- simulation -----------------------------------------------------------------
    def trajectories(self, phys: tuple) -> list[tuple[np.ndarray, np.ndarray]]:
        """The true position and force of every log for one set of simulated parameters (cached)."""
        hit = self._cache.get(phys)
        if hit is None:
            named = {s.name: v for s, v in zip(self.phys, phys)}
            hit = [self.replay.run(lg.u, named)[:2] for lg in self.logs]
            self._store(phys, hit)
        return hit

    def _store(self, phys: tuple, trajs: list) -> None:
        self.nfev += 1
        if len(self._cache) > 48:
            self._cache.pop(next(iter(self._cache)))
        self._cache[phys] = trajs

    def _many(self, sets: list[tuple]) -> None:
        """Simulate the parameter sets not cached yet (in the thread pool when there is one)."""
        todo = [p for p in dict.fromkeys(sets) if p not in self._cache]
        if self._pool is None or len(todo) < 2:
            for p in todo:
                self.trajectories(p)
            return
        jobs = [(p, [self._pool.submit(self.replay.run, lg.u, {s.name: v for s, v in zip(self.phys, p)})
                     for lg in self.logs]) for p in todo]
        for p, js in jobs:
            self._store(p, [j.result()[:2] for j in js])

    def predictions(self, trajs, sens) -> list[tuple[np.ndarray, np.ndarray]]:
        dt = self.dt
        sp, sf = sens["position"], sens["force"]
        return [(apply_sensor(x, dt, sp["bandwidth_hz"], sp["offset"], sp["delay_steps"]),
                 apply_sensor(f, dt, sf["bandwidth_hz"], sf["offset"], sf["delay_steps"])) for x, f in trajs]

    def channel_residuals(self, preds) -> dict[tuple[int, str], np.ndarray]:
        """Filtered, decimated, unweighted residual (measured - predicted) of every (log, channel), SI."""
        out = {}
        for i, (lg, (yp, fp)) in enumerate(zip(self.logs, preds)):
            for c, meas, pred in (("position", lg.y, yp), ("force", lg.f, fp)):
                e = np.where(lg.valid, meas - pred, 0.0)
                out[(i, c)] = sosfiltfilt(self.sos, e)[::self.q][self.keep[i]]
        return out

    def _res(self, x: np.ndarray) -> dict:
        return self.channel_residuals(self.predictions(self.trajectories(self._phys_values(x)), self._sensors(x)))

    def residual(self, x: np.ndarray) -> np.ndarray:
        res = self._res(x)
        return np.concatenate([res[k] * self.weights[k] for k in sorted(res)])

    def jacobian(self, x: np.ndarray, cols=None) -> np.ndarray:
        """Forward differences of the weighted residual in the coordinates ``cols`` (default: all).

        The unweighted columns are kept for the last points, so a new weighting (the next round)
        at the same point costs no simulation.
        """
        cols = list(range(len(self.cont))) if cols is None else list(cols)
        if self.opt.verbose:
            r = self.residual(x)
            print(f"    jacobian at cost {0.5 * float(r @ r):.6g}, {self.nfev} simulations so far", flush=True)
        key = x.tobytes()
        cached = self._jcache.get(key, {})
        todo = [j for j in cols if j not in cached]
        if todo:
            res0 = self._res(x)
            lo, hi = self.full_bounds()
            steps = {}
            for j in todo:
                s = self.cont[j]
                if s.where != "sensor":
                    h = self.opt.fd_step * max(abs(x[j]), 1e-3)
                else:
                    h = {"additive": 1.0, "tau": 0.05, "samples": 0.1}[s.mode]   # offset linear; 5 us; 0.1 sample
                if x[j] + h > hi[j]:
                    h = -h
                xj = x.copy()
                xj[j] += h
                steps[j] = (xj, h)
            self._many([self._phys_values(xj) for j, (xj, _) in steps.items() if self.cont[j].where != "sensor"])
            for j, (xj, h) in steps.items():
                rj = self._res(xj)
                cached[j] = {k: (rj[k] - res0[k]) / h for k in res0}
            if len(self._jcache) > 4:
                self._jcache.pop(next(iter(self._jcache)))
            self._jcache[key] = cached
        keys = sorted(cached[cols[0]]) if cols else []
        J = np.empty((sum(cached[cols[0]][k].size for k in keys) if cols else 0, len(cols)))
        for c, j in enumerate(cols):
            J[:, c] = np.concatenate([cached[j][k] * self.weights[k] for k in keys])
        return J

    def full_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        b = np.array([s.x_bounds() for s in self.cont], dtype=float).reshape(-1, 2)
        return b[:, 0], b[:, 1]

    def reweight(self, x: np.ndarray) -> float:
        """Each (log, channel) weighed by 1 / its residual rms at ``x``; returns the largest relative change."""
        change = 0.0
        for k, r in self._res(x).items():
            rms = float(np.sqrt(np.mean(r ** 2))) if r.size else 0.0
            w = 1.0 / rms if rms > 0 else 1.0
            change = max(change, abs(w / self.weights[k] - 1.0))
            self.weights[k] = w
        return change

    def rms(self, x: np.ndarray) -> dict[tuple[int, str], float]:
        return {k: float(np.sqrt(np.mean(r ** 2))) for k, r in self._res(x).items()}

    def solve(self, x: np.ndarray, max_nfev: int) -> tuple[np.ndarray, float, float]:
        """Least squares over the free coordinates from ``x``; returns (x, cost before, cost after)."""
        free = np.nonzero(self.free)[0]
        lo, hi = self.full_bounds()

        def full(xf):
            xx = x.copy()
            xx[free] = xf
            return xx

        cost0 = 0.5 * float(np.sum(self.residual(x) ** 2))
        if free.size == 0:
            return x, cost0, cost0
        fun = lambda xf: self.residual(full(xf))          # noqa: E731
        jac = lambda xf: self.jacobian(full(xf), free)    # noqa: E731
        # Levenberg-Marquardt (MINPACK) converges here in a third of the Jacobians the trust region
        # reflective method needs; it knows no bounds, so a result outside them is polished by the latter
        sol = scipy.optimize.least_squares(fun, x[free], jac=jac, method="lm", max_nfev=max_nfev,
                                           ftol=self.opt.tol, xtol=self.opt.tol, gtol=1e-8)
        xf = sol.x
        if np.any(xf < lo[free]) or np.any(xf > hi[free]):
            span = np.where(np.isfinite(hi - lo), hi - lo, 1.0)[free]
            xf = np.clip(xf, lo[free] + 1e-6 * span, hi[free] - 1e-6 * span)
            sol = scipy.optimize.least_squares(fun, xf, jac=jac, bounds=(lo[free], hi[free]), method="trf",
                                               x_scale="jac", max_nfev=max_nfev, ftol=self.opt.tol,
                                               xtol=self.opt.tol, gtol=1e-8)
        return full(sol.x), cost0, float(sol.cost)


def _covariance(J: np.ndarray, s2: float, r: np.ndarray | None = None, segments=(), block: int = 1
                ) -> tuple[np.ndarray, np.ndarray]:
    """The Jacobian's covariance ``s2 (J^T J)^-1`` and a block-robust one; returns ``(C_jacobian, C)``.

    Both through the eigen-decomposition of the column-normalized ``J^T J`` (the parameters' units
    differ by orders of magnitude); a direction of zero curvature (eigenvalue below 1e-12 of the
    largest) gives an infinite variance to every parameter that carries it (a component above 1e-6),
    as ``mujoco.sysid`` does. The robust one is the sandwich ``A M A`` with ``A = (J^T J)^-1`` and
    ``M = sum_b (J_b^T r_b)(J_b^T r_b)^T`` over blocks of ``block`` consecutive residual samples within
    each segment (a (log, channel) part of the residual): it holds when the residual is correlated
    over less than a block (the chaos of a quantized drive is, white noise is the case ``block = 1``).
    ``C`` keeps the robust correlations with each variance at least the Jacobian's.
    """
    norms = np.linalg.norm(J, axis=0)
    dead = ~(norms > 0)
    scale = np.where(dead, 1.0, norms)
    S = J / scale
    lam, V = np.linalg.eigh(S.T @ S)
    lam_max = float(np.max(lam)) if lam.size else 0.0
    small = lam <= 1e-12 * lam_max
    inv = np.where(small, 0.0, 1.0 / np.where(small, 1.0, lam))
    A = (V * inv) @ V.T
    outer = np.outer(scale, scale)
    C_jac = A * s2 / outer
    C = C_jac.copy()
    if r is not None and len(segments):
        M = np.zeros_like(A)
        o = 0
        for n in segments:
            for i in range(o, o + n, block):
                g = S[i:min(i + block, o + n)].T @ r[i:min(i + block, o + n)]
                M += np.outer(g, g)
            o += n
        C_rob = A @ M @ A / outer
        f = np.sqrt(np.maximum(1.0, np.diag(C_jac) / np.where(np.diag(C_rob) > 0, np.diag(C_rob), np.inf)))
        f = np.where(np.diag(C_rob) > 0, f, 1.0)
        C = C_rob * np.outer(f, f)
        C = np.where(np.diag(C_rob)[:, None] * np.diag(C_rob)[None, :] > 0, C, C_jac)
    involved = dead.copy()
    if small.any():
        involved |= (np.abs(V[:, small]) > 1e-6).any(axis=1)
    for Cm in (C_jac, C):
        for i in np.nonzero(involved)[0]:
            Cm[i, i] = math.inf
    return C_jac, C


def spring_coefficients(model: mujoco.MjModel, joint: str = "stroke", half_range_m: float = 0.025,
                        n: int = 201) -> tuple[float, float]:
    """Eq. (16)'s ``k`` [N/m] and ``k3`` [N/m^3]: the least-squares fit of the model's static spring force
    over ``+/-half_range_m``, as the paper (and ``rig characterize``) fit Table 3."""
    from rig.sim.characterize import fit_cubic
    d = mujoco.MjData(model)
    jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, joint)
    qa, da = int(model.jnt_qposadr[jid]), int(model.jnt_dofadr[jid])
    xs = np.linspace(-half_range_m, half_range_m, n)
    fs = np.empty(n)
    for i, x in enumerate(xs):
        d.qpos[qa] = x
        mujoco.mj_fwdPosition(model, d)
        mujoco.mj_fwdVelocity(model, d)
        fs[i] = -d.qfrc_spring[da]          # the force the rod must exert against the springs
    k, k3, _ = fit_cubic(xs, fs)
    return k, k3


def _derived(prob: _Problem, x: np.ndarray, C: np.ndarray, level_t: float) -> dict[str, dict]:
    """k and k3 of the spring law (Table 3's form) from the model at ``x``, intervals by the delta method."""
    from rig.sim.events import scenario_setter
    base = mujoco.MjModel.from_xml_path(str(prob.replay.path))
    if base.ntendon == 0:
        return {}
    springs = [j for j, s in enumerate(prob.cont) if s.where == "model" and s.name.startswith("tendon.")]

    def at(xv):
        m = mujoco.MjModel.from_xml_path(str(prob.replay.path))
        d = mujoco.MjData(m)
        for s, v in zip(prob.cont, xv):
            if s.where == "model":
                scenario_setter(m, d, None, None, s.name, "fit")(s.from_x(float(v)))
        return np.array(spring_coefficients(m))

    k0 = np.array(spring_coefficients(base))
    kx = at(x)
    out = {"spring.k": {"unit": "N/m", "start": float(k0[0]), "value": float(kx[0]), "ci": math.nan},
           "spring.k3": {"unit": "N/m^3", "start": float(k0[1]), "value": float(kx[1]), "ci": math.nan}}
    if springs:
        G = np.zeros((2, len(springs)))
        for col, j in enumerate(springs):
            h = 1e-4 * max(abs(x[j]), 1e-3)
            xj = x.copy()
            xj[j] += h
            G[:, col] = (at(xj) - kx) / h
        cov = G @ C[np.ix_(springs, springs)] @ G.T
        for i, name in enumerate(("spring.k", "spring.k3")):
            out[name]["ci"] = float(level_t * math.sqrt(cov[i, i])) if np.isfinite(cov[i, i]) else math.inf
    return out


def calibrate(logs: list[IdentLog], rig, specs: list[ParamSpec], options: FitOptions | None = None,
              progress=None) -> Calibration:
    """Fit ``specs`` of the simulated rig ``rig`` (a :class:`testconfig.schema.RigConfig`, the start) to ``logs``.

    Rounds: weights from the start's residual, least squares; weights from that
    optimum's residual, least squares again (repeated while the weights move);
    the delays rounded to whole samples and the rest polished. Then the
    intervals at the optimum.

    Parameters
    ----------
    logs : the logs (one control period).
    rig : the rig configuration to start from: model, drive and its parameters, sensors.
    specs : the parameters (:func:`twin.params.resolve_params`).
    options : :class:`FitOptions`.
    progress : callable(str) for one line per round, or None.
    """
    opt = options or FitOptions()
    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    prob = _Problem(logs, rig, specs, opt)
    try:
        lo, hi = prob.full_bounds()
        x0 = np.array([s.to_x(s.start) for s in prob.cont], dtype=float)
        span = np.where(np.isfinite(hi - lo), hi - lo, 1.0)
        x0 = np.clip(x0, lo + 1e-6 * span, hi - 1e-6 * span)    # strictly inside the box
        rms0 = prob.rms(x0)
        start_preds = prob.predictions(prob.trajectories(prob._phys_values(x0)), prob._sensors(x0))
        x = x0.copy()
        rounds = 0

        def report(what, c0, c1, change):
            say(f"{what}: cost {c0:.4g} -> {c1:.4g} (weights changed {change:.2g}), {prob.nfev} simulations, "
                f"{time.perf_counter() - t0:.1f} s")

        delays = [j for j, s in enumerate(prob.cont) if s.mode == "samples"]
        lags = [j for j, s in enumerate(prob.cont) if s.mode == "tau"]
        if delays and lags:
            # a bandwidth's lag and a delay are one valley below the band: the delays come first, alone
            prob.free[lags] = False
        gain = 1.0
        solved = 0
        for rounds in range(1, opt.max_rounds + 1):
            change = prob.reweight(x) if rounds > 1 else 0.0
            if rounds > 1 and gain < 0.05 and change < 1.0:
                break                      # the weights have settled and the last round gained little
            x, c0, c1 = prob.solve(x, opt.max_nfev if rounds == 1 else max(4, opt.max_nfev // 2))
            solved = rounds
            gain = 1.0 - c1 / c0 if c0 > 0 else 0.0
            report(f"round {rounds}", c0, c1, change)
            if rounds == 1 and delays:
                # the sensor models delay by whole samples: round them, and hold them from here on
                x[delays] = np.clip(np.round(x[delays]), lo[delays], hi[delays])
                prob.free[delays] = False
                prob.free[lags] = True
                gain = 1.0
                say("delays [samples]: " + ", ".join(f"{prob.cont[j].channel} {int(x[j])}" for j in delays))
        prob.free[:] = True
        x_lin = x.copy()
        J = prob.jacobian(x_lin)           # at the optimum (cached by the last step of the least squares)
        exact = None
        if opt.continuous_encoder and prob.quantized:
            # defect correction: the rig's own (quantized) replay gives the residual, the continuous one
            # the Jacobian; a few Gauss-Newton steps move the optimum to the quantized model's
            exact = _Problem(logs, rig, specs, dataclasses.replace(opt, continuous_encoder=False, workers=1))
            exact.weights = dict(prob.weights)
            free = np.array([s.mode != "samples" for s in prob.cont])
            Jf = J[:, free]
            norms = np.where(np.linalg.norm(Jf, axis=0) > 0, np.linalg.norm(Jf, axis=0), 1.0)
            pinv = np.linalg.pinv(Jf / norms, rcond=1e-3) / norms[:, None]   # no step along what the logs miss
            for it in range(opt.defect_steps):
                rq = exact.residual(x)
                step = -(pinv @ rq)
                for alpha in (1.0, 0.5, 0.25):
                    xn = x.copy()
                    xn[free] = np.clip(x[free] + alpha * step, lo[free], hi[free])
                    rn = exact.residual(xn)
                    if rn @ rn < rq @ rq:
                        break
                else:
                    break
                moved = float(np.max(np.abs(xn - x) / np.maximum(np.abs(x), 1e-3)))
                say(f"defect correction {it + 1}: cost {0.5 * rq @ rq:.4g} -> {0.5 * rn @ rn:.4g} (step x {alpha:g}), "
                    f"largest move {moved:.2g}")
                x = xn
                if moved < 1e-3:
                    break
        # the uncertainty at the optimum, each (log, channel) weighed by its final residual (no new simulation)
        (exact or prob).reweight(x)
        if exact is not None:
            prob.weights = exact.weights
        J = prob.jacobian(x_lin)           # cached: the continuous fit's optimum, the weights of now
        r = (exact or prob).residual(x)
        n_res, p = r.size, len(prob.cont)
        s2 = float(r @ r) / max(1, n_res - p)
        segments = [v.size for k, v in sorted((exact or prob)._res(x).items())]
        block = max(1, int(round(opt.block_s / (prob.q * prob.dt))))
        C_jac, C = _covariance(J, s2, r, segments, block)
        tq = float(scipy.special.stdtrit(max(1, n_res - p), 0.5 + opt.ci_level / 2))
        values = prob.values(x)
        sd = np.sqrt(np.abs(np.diag(C)))
        with np.errstate(invalid="ignore", divide="ignore"):
            corr = C / np.outer(sd, sd)
        corr = np.where(np.isfinite(corr), corr, np.nan)
        np.fill_diagonal(corr, 1.0)
        ci, interval, ident, reason = {}, {}, {}, {}
        sd_jac = np.sqrt(np.abs(np.diag(C_jac)))
        ci_jac = {}
        for j, s in enumerate(prob.cont):
            hj = tq * sd_jac[j]
            ci_jac[s.name] = (hj * abs(s.from_x(x[j] + 1.0) - s.from_x(x[j])) if s.mode != "tau" else
                              abs(s.from_x(x[j] + hj) - values[s.name])) if math.isfinite(hj) else math.inf
            h = tq * sd[j]
            v = values[s.name]
            if not math.isfinite(h):
                ci[s.name], interval[s.name] = math.inf, (-math.inf, math.inf)
            elif s.mode == "tau":                 # the bandwidth falls as its time constant grows
                lo_bw = s.from_x(x[j] + h)
                hi_bw = s.from_x(x[j] - h) if x[j] - h > 0 else 0.0
                hi_bw = math.inf if hi_bw == 0.0 else hi_bw     # 0 Hz: the ideal sensor, no upper bound
                ci[s.name] = abs(lo_bw - v) if v > 0 else math.inf
                interval[s.name] = (lo_bw, hi_bw)
            else:
                ci[s.name] = h * abs(s.from_x(x[j] + 1.0) - s.from_x(x[j]))
                interval[s.name] = (max(v - ci[s.name], s.lower), min(v + ci[s.name], s.upper))
        cal = Calibration(
            specs=specs, start={s.name: s.start for s in specs}, values=values, ci=ci, ci_jacobian=ci_jac,
            interval=interval,
            corr_names=[s.name for s in prob.cont], corr=corr, identifiable={}, reason={}, derived={}, rms={},
            logs=logs, traces={}, sensors={}, s2=s2, jacobian=None, residual=r, segments=[], block=block, n_residual=n_res, nfev=prob.nfev, rounds=solved,
            wall_s=0.0, options=opt)
        for j, s in enumerate(prob.cont):
            others = [(abs(corr[j, i]), cal.corr_names[i]) for i in range(p) if i != j and np.isfinite(corr[j, i])]
            worst = max(others) if others else (0.0, "")
            together = f"; correlated {worst[0]:.3f} with {worst[1]}" if worst[0] > opt.corr_max else ""
            if s.mode == "samples":
                ok = tq * sd[j] <= 0.5                       # to the sample
                why = "" if ok else f"95 % interval +/-{tq * sd[j]:.2g} samples"
            else:
                rel = cal.relative_ci(s.name)
                ok = rel <= opt.rel_ci_max
                why = "" if ok else ("the logs do not move the residual along it" if not math.isfinite(rel)
                                     else f"95 % interval +/-{100 * rel:.0f} %")
            ident[s.name] = ok
            reason[s.name] = (why + together).lstrip("; ")
        cal.identifiable, cal.reason = ident, reason
        cal.jacobian = J
        cal.segments = segments
        cal.derived = _derived(prob, x, C, tq)
        final = exact or prob
        rms1 = final.rms(x)
        final_preds = final.predictions(final.trajectories(final._phys_values(x)), final._sensors(x))
        for i, lg in enumerate(logs):
            cal.rms[lg.name] = {c: {"start": rms0[(i, c)], "final": rms1[(i, c)]} for c in CHANNELS}
            cal.traces[lg.name] = {"y_start": start_preds[i][0], "f_start": start_preds[i][1],
                                   "y_final": final_preds[i][0], "f_final": final_preds[i][1]}
        sens = prob._sensors(x)
        cal.sensors = {c: {"bandwidth_hz": float(sens[c]["bandwidth_hz"]), "offset": float(sens[c]["offset"]),
                           "delay_s": round(float(sens[c]["delay_steps"])) * prob.dt} for c in CHANNELS}
        cal.nfev = prob.nfev
        cal.wall_s = time.perf_counter() - t0
        return cal
    finally:
        prob.close()
