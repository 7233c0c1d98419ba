"""A log's demand replayed through the simulated rig: the twin's position and force, before and after its sensors.

:class:`Replay` builds the simulated rig of a rig configuration
(:class:`rig.sim.compiled.CompiledSimRig`, or with ``RTHT_NO_JIT=1`` the
reference :class:`rig.sim.rig.SimRig`) with the parameters of one fit
evaluation applied as scenario events at t = 0 (the same names, the same
setters), and steps it over a demand sequence in compiled code
(:func:`_replay_block`, the rig's own step, no Python in between). It
returns the *true* encoder position and load-cell force before each write.

The host's sensor models (bandwidth, offset, delay; :mod:`rig.sim.sensors`)
act on those outside the loop: the drive reads its own encoder, so what the
host's sensors do never feeds back while a logged demand is replayed, and a
sensor parameter needs no new simulation (:func:`apply_sensor`). Noise and
quantization are left out: the twin predicts the expected reading.

Interlocks are off in the replay (the logged rig did not trip, a trial
parameter set may); the drive's own saturation stays, it is part of the rig.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

import tickjit
from rig.driver import Command
from rig.sim import kernel as R
from testconfig.schema import RigConfig, RigLimits, ScenarioEvent, SensorParams, Sensors
from tickjit import key_cache_on, njit

__all__ = ["Replay", "apply_sensor", "sensor_lowpass"]


@njit                      # without the GIL (tickjit): a fit replays in threads
def _replay_block(rk, u, x, f, j0):
    """Steps ``j0..`` of demand ``u``; ``x[j+1]``, ``f[j+1]`` the true position and force after step ``j``.

    Returns ``(next step, the rig's code)``; stops early on a code Python must see.
    """
    j = j0
    rc = 0
    while j < u.shape[0]:
        rc = R.step(rk, u[j], True)
        x[j + 1] = rk.s[R.S_X_TRUE]
        f[j + 1] = rk.s[R.S_F_TRUE]
        j += 1
        if rc:
            break
    return j, rc


# numba keys a cache on this file only: the rig's step compiled into it lives in rig/sim/kernel.py (with rig/limits.py)
key_cache_on((_replay_block,), ["rig/sim/kernel.py", "rig/limits.py"])


class Replay:
    """The simulated rig of ``rig`` at control period ``dt``, replaying demands with parameters set by name.

    Parameters
    ----------
    rig : RigConfig
        The rig (model, drive, drive parameters); its sensors, events and limits are replaced.
    dt : float
        Control period [s] (the log's).
    continuous_encoder : bool
        Replay with the drive's encoder continuous (``encoder_resolution_m = 0``):
        a fit's replays (see :mod:`twin.fit`: quantized counts make the drive's
        loop chatter chaotically).
    """

    def __init__(self, rig: RigConfig, dt: float, continuous_encoder: bool = False):
        inf = math.inf
        drive_params = rig.drive_params
        if continuous_encoder and hasattr(drive_params, "encoder_resolution_m"):
            drive_params = dataclasses.replace(drive_params, encoder_resolution_m=0.0)
        self.rig = dataclasses.replace(rig, kind="sim", url="", sensors=Sensors(), events=(), drive_params=drive_params,
                                       limits=RigLimits(position_m=inf, force_n=inf, velocity_m_s=inf))
        self.dt = float(dt)
        self.path = self._make(()).path   # the model loads, the drive binds, the clock fits: now, not mid-fit

    def _make(self, events):
        cfg = dataclasses.replace(self.rig, events=events)
        if tickjit.enabled():
            from rig.sim.compiled import CompiledSimRig
            return CompiledSimRig(cfg, dt=self.dt)
        from rig.sim.rig import SimRig
        return SimRig(cfg, dt=self.dt)

    def check(self, names) -> None:
        """Resolve every model and drive parameter name now (``ValueError`` naming the first bad one)."""
        self._make(tuple(ScenarioEvent(t_s=0.0, target=n, value=1.0) for n in names))

    def run(self, u: np.ndarray, values: dict[str, float] | None = None) -> tuple[np.ndarray, np.ndarray, int]:
        """Replay demand ``u`` [m] with model/drive parameters ``values`` (name -> SI value).

        Returns
        -------
        x, f : (n,) the true position [m] and load-cell force [N] before each write (index 0: at rest).
        n_ok : steps simulated before the rig failed (``n`` when it did not).
        """
        events = tuple(ScenarioEvent(t_s=0.0, target=k, value=float(v)) for k, v in (values or {}).items())
        rig = self._make(events)
        u = np.ascontiguousarray(u, dtype=float)
        n = u.size
        x = np.empty(n + 1)
        f = np.empty(n + 1)
        j, n_ok = 0, n
        try:
            rig.configure()
            rig.activate()
            x[0], f[0] = rig.true_position, rig.true_force
            cmd = Command(position_demand=np.zeros(1))
            cmd.position_demand[0] = u[0]
            rig.write(cmd)                        # applies the events at t = 0, in Python
            x[1], f[1] = rig.true_position, rig.true_force
            j = 1
            if hasattr(rig, "kernel"):
                while j < n:
                    j, rc = _replay_block(rig.kernel, u, x, f, j)
                    if rc:
                        rig.after_steps(rc, 1)
                        if rig.tripped:           # NaN: the simulation failed
                            n_ok = j
                            break
            else:
                for j in range(1, n):
                    cmd.position_demand[0] = u[j]
                    rig.write(cmd)
                    x[j + 1], f[j + 1] = rig.true_position, rig.true_force
        except Exception:                          # noqa: BLE001 - a trial set that breaks the simulation
            n_ok = j
        finally:
            rig.close()
        finite = np.isfinite(x) & np.isfinite(f)
        if n_ok < n or not np.all(finite):
            bad = np.nonzero(~finite)[0]
            n_ok = max(0, min(n_ok, int(bad[0]) - 1 if bad.size else n_ok))
            x[n_ok + 1:] = x[n_ok] if np.isfinite(x[n_ok]) else 0.0
            f[n_ok + 1:] = f[n_ok] if np.isfinite(f[n_ok]) else 0.0
        return x[:n], f[:n], n_ok


def sensor_lowpass(x: np.ndarray, alpha: float) -> np.ndarray:
    """``y[j] = y[j-1] + alpha (x[j] - y[j-1])``, ``y[-1] = x[0]`` (:class:`rig.sim.sensors.SensorModel`'s filter)."""
    if alpha >= 1.0:
        return np.array(x, dtype=float)
    from scipy.signal import lfilter
    y, _ = lfilter([alpha], [1.0, -(1.0 - alpha)], x, zi=[(1.0 - alpha) * x[0]])
    return y


def _shift(y: np.ndarray, d: int, first: float) -> np.ndarray:
    """``y`` delayed by ``d`` whole samples, the history before it ``first``."""
    if d <= 0:
        return y
    if d >= y.size:
        return np.full(y.size, first)
    return np.concatenate([np.full(d, first), y[:-d]])


def apply_sensor(x: np.ndarray, dt: float, bandwidth_hz: float = 0.0, offset: float = 0.0,
                 delay_steps: float = 0.0) -> np.ndarray:
    """The reading of a sensor model (without noise and quantization) of the true values ``x``.

    The order is :class:`rig.sim.sensors.SensorModel`'s: first-order bandwidth
    [Hz] (0: none), then the offset, then the delay, the history before the
    first sample being the first value. A delay of whole samples is the sensor
    model's; a fractional one (while a fit runs) interpolates linearly between
    the two whole delays around it.
    """
    alpha = 1.0 - math.exp(-2 * math.pi * bandwidth_hz * dt) if bandwidth_hz > 0 else 1.0
    y = sensor_lowpass(x, alpha) + offset
    first = x[0] + offset
    d = max(0.0, float(delay_steps))
    d0 = int(math.floor(d))
    a = d - d0
    out = _shift(y, d0, first)
    if a > 1e-12:
        out = (1.0 - a) * out + a * _shift(y, d0 + 1, first)
    return out


def sensor_params(bandwidth_hz: float, offset: float, delay_s: float) -> SensorParams:
    """A :class:`SensorParams` of the fitted keys (noise and resolution zero)."""
    return SensorParams(bandwidth_hz=bandwidth_hz, offset=offset, delay_s=delay_s)
