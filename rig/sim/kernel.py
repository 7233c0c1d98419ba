"""The simulated rig's control period in compiled code: drive, physics substeps, sensors, limits.

:func:`step` is one :meth:`rig.sim.rig.SimRig.write` of one interface DOF:
the demand clipped to the rig's limits, ``n_sub`` physics substeps each
preceded by the drive law (the direct drive, or the cascaded P/PI/PI drive
with friction compensation and saturation, :class:`rig.sim.drives.cascaded.CascadedDrive`),
MuJoCo's own C ``mj_step`` called directly (no Python in between), then
the sensor models (bandwidth, offset, transport delay, seeded noise,
quantization, :class:`rig.sim.sensors.SensorModel`) and the one limit check
(:func:`rig.limits.limit_flags`). The arithmetic follows the reference's
order, so both give the same trajectories (``tests/test_compiled.py``).

What needs Python is reported, not done: a code with bits for a limit trip,
a demand clipped by the rig or the drive, a NaN demand, and a sensor whose
noise block is used up (:data:`RC_NOISE`: nothing was done; refill and call
again). :class:`rig.sim.compiled.CompiledSimRig` handles them.
"""
from __future__ import annotations

import ctypes
import glob
import math
import os
from typing import NamedTuple

import numpy as np

from tickjit import enabled, key_cache_on, njit
from tickjit.views import F1, I1, unpacker
from rig.limits import limit_flags

__all__ = ["RigKernel", "step", "step_table", "rig_of", "mj_step_c", "libmujoco_path", "RC_TRIP", "RC_CLIP", "RC_NAN",
           "RC_DRIVE_SAT", "RC_NOISE"]


def libmujoco_path() -> str:
    """The path of the MuJoCo shared library the ``mujoco`` wheel ships (looked up, not hard-coded)."""
    import mujoco
    here = os.path.dirname(mujoco.__file__)
    names = sorted(glob.glob(os.path.join(here, "libmujoco.so*")) + glob.glob(os.path.join(here, "libmujoco*.dylib"))
                   + glob.glob(os.path.join(here, "mujoco*.dll")))
    if not names:
        raise ImportError(f"no MuJoCo shared library next to {mujoco.__file__}")
    return names[0]


def _mj_step():
    """MuJoCo's C ``mj_step(const mjModel*, mjData*)``, called with ``MjModel._address``, ``MjData._address``.

    Compiled: an external function resolved by name in the library loaded into
    LLVM (so the machine code can be cached; a ctypes pointer could not be).
    With the compiled tick off: the same function through ctypes.
    """
    path = libmujoco_path()
    if enabled():
        import llvmlite.binding as llvm
        from numba import types
        llvm.load_library_permanently(path)
        return types.ExternalFunction("mj_step", types.void(types.intp, types.intp))
    f = ctypes.CDLL(path).mj_step
    f.argtypes = [ctypes.c_void_p, ctypes.c_void_p]
    f.restype = None
    return f


mj_step_c = _mj_step()

# float constants ``k.f`` (numba reads module-level ints as constants)
F_H = 0
F_POS_LIM = 1
F_FORCE_LIM = 2
F_VEL_LIM = 3
F_CENTER = 4
F_STROKE = 5
F_T = 6
F_A_VEL = 7
F_KP_POS = 8
F_VEL_FF = 9
F_VMAX = 10
F_KP_VEL = 11
F_KI_VEL = 12
F_FMAX = 13
F_FC_N = 14
F_FC_BAND = 15
F_KF = 16
F_VBUS = 17
F_KP_CUR = 18
F_KI_CUR = 19
F_KE = 20
F_ENC_RES = 21
F_SF_ALPHA = 22      # force sensor
F_SF_OFFSET = 23
F_SF_NOISE = 24
F_SF_RES = 25
F_SX_ALPHA = 26      # position sensor
F_SX_OFFSET = 27
F_SX_NOISE = 28
F_SX_RES = 29
F_SIZE = 30
# int constants ``k.i``
I_N_SUB = 0
I_DRIVE = 1          # 0 direct, 1 cascaded
I_IA = 2
I_IACT = 3
I_IQ = 4
I_N_DEC = 5
I_FC_MODE = 6
I_SID_F = 7
I_SID_X = 8
I_SID_V = 9
I_CHECK = 10
I_SF_IDEAL = 11
I_SX_IDEAL = 12
I_MP = 13            # MjModel* and MjData* as integers
I_DP = 14
I_SIZE = 15
# float state ``k.s``
S_DEMAND = 0
S_TIME = 1
S_I_VEL = 2
S_I_CUR = 3
S_I_REF = 4
S_V_F = 5
S_V_REF = 6
S_FORCE_DEMAND = 7
S_X_PREV = 8
S_XD_PREV = 9
S_SF_Y = 10
S_SX_Y = 11
S_EV_U = 12          # the demand an event is about
S_EV_T = 13          # the time of that event
S_X_TRUE = 14
S_F_TRUE = 15
S_SIZE = 16
# int state ``k.n``
N_COUNT = 0
N_SATURATED = 1      # the drive's saturation flag
N_STATUS = 2
N_TICKS = 3
N_SF_HEAD = 4
N_SX_HEAD = 5
N_SF_NI = 6
N_SX_NI = 7
N_XD_VALID = 8
N_TRIP = 9
N_SIZE = 10

RC_TRIP = 1
RC_CLIP = 2
RC_NAN = 4
RC_DRIVE_SAT = 8
RC_NOISE = 16

_SATURATED = 1 << 5      # rig.driver.Status.DEMAND_SATURATED
_ENABLED = 1 << 0


class RigKernel(NamedTuple):
    """One simulated rig's constants and state as arrays (built by :class:`rig.sim.compiled.CompiledSimRig`)."""

    f: F1                  # float constants F_*
    i: I1                  # int constants I_*
    s: F1                  # float state S_*
    n: I1                  # int state N_*
    line_f: F1             # delay lines of the two sensors
    line_x: F1
    noise_f: F1            # the current noise blocks (std already applied)
    noise_x: F1
    meas: F1               # (2,) [position, force] as measured
    ctrl: F1               # MjData views
    act: F1
    qpos: F1
    sensordata: F1


@njit(inline="always")
def _encoder(x: float, r: float) -> float:
    return round(x / r) * r if r > 0 else x


@njit(inline="always")
def _outer(k: RigKernel, demand: float) -> None:
    """Position P and velocity PI at the drive's loop rate (CascadedDrive._outer)."""
    f, s, n = k.f, k.s, k.n
    lo = f[F_CENTER] - f[F_STROKE]
    hi = f[F_CENTER] + f[F_STROKE]
    if demand > hi:
        demand = hi
        n[N_SATURATED] = 1
    elif demand < lo:
        demand = lo
        n[N_SATURATED] = 1
    elif demand != demand:
        demand = f[F_CENTER]
        n[N_SATURATED] = 1
    else:
        n[N_SATURATED] = 0
    T = f[F_T]
    x = _encoder(k.qpos[k.i[I_IQ]], f[F_ENC_RES])
    v_f = s[S_V_F] + f[F_A_VEL] * ((x - s[S_X_PREV]) / T - s[S_V_F])
    s[S_V_F] = v_f
    s[S_X_PREV] = x
    v_ref = f[F_KP_POS] * (demand - x)
    if f[F_VEL_FF] > 0.0 and n[N_XD_VALID]:
        v_ref += f[F_VEL_FF] * (demand - s[S_XD_PREV]) / T
    s[S_XD_PREV] = demand
    n[N_XD_VALID] = 1
    vmax = f[F_VMAX]
    v_ref = vmax if v_ref > vmax else (-vmax if v_ref < -vmax else v_ref)
    s[S_V_REF] = v_ref
    e = v_ref - v_f
    fmax = f[F_FMAX]
    fo = f[F_KP_VEL] * e + s[S_I_VEL]
    if not ((fo >= fmax and e > 0.0) or (fo <= -fmax and e < 0.0)):
        s[S_I_VEL] += f[F_KI_VEL] * e * T
    mode = k.i[I_FC_MODE]
    if mode != 2 and f[F_FC_N] > 0.0:
        q = (v_ref if mode == 0 else v_f) / f[F_FC_BAND]
        fo += f[F_FC_N] * (1.0 if q > 1.0 else (-1.0 if q < -1.0 else q))
    fo = fmax if fo > fmax else (-fmax if fo < -fmax else fo)
    s[S_FORCE_DEMAND] = fo
    s[S_I_REF] = fo / f[F_KF]


@njit(inline="always")
def _drive(k: RigKernel, demand: float) -> None:
    """One physics step of the drive law (DirectDrive.step / CascadedDrive.step)."""
    i = k.i
    if i[I_DRIVE] == 0:
        k.ctrl[i[I_IA]] = demand
        return
    f, s, n = k.f, k.s, k.n
    if n[N_COUNT] == 0:
        _outer(k, demand)
    n[N_COUNT] += 1
    if n[N_COUNT] >= i[I_N_DEC]:
        n[N_COUNT] = 0
    e = s[S_I_REF] - k.act[i[I_IACT]]
    vbus = f[F_VBUS]
    v = f[F_KP_CUR] * e + s[S_I_CUR] + f[F_KE] * s[S_V_F]
    if v > vbus:
        v = vbus
        if e < 0.0:
            s[S_I_CUR] += f[F_KI_CUR] * e * f[F_H]
    elif v < -vbus:
        v = -vbus
        if e > 0.0:
            s[S_I_CUR] += f[F_KI_CUR] * e * f[F_H]
    else:
        s[S_I_CUR] += f[F_KI_CUR] * e * f[F_H]
    k.ctrl[i[I_IA]] = v


@njit(inline="always")
def _sensor(line: np.ndarray, noise: np.ndarray, s: np.ndarray, n: np.ndarray, y_at: int, head_at: int, ni_at: int,
            alpha: float, offset: float, noise_std: float, res: float, value: float) -> float:
    """One sample of a sensor model (SensorModel.sample): bandwidth, offset, delay, noise, quantization."""
    y = s[y_at] + alpha * (value - s[y_at])
    s[y_at] = y
    h = n[head_at]
    line[h] = y + offset
    h = (h + 1) % line.shape[0]
    n[head_at] = h
    v = line[h]
    if noise_std > 0:
        v += noise[n[ni_at]]
        n[ni_at] += 1
    if res > 0:
        v = round(v / res) * res
    return v


@njit
def step(k: RigKernel, u: float, enable: bool) -> int:
    """One control period (SimRig.write of one DOF); returns the RC_* bits of what Python must see to."""
    f, i, s, n = k.f, k.i, k.s, k.n
    if (f[F_SF_NOISE] > 0 and not i[I_SF_IDEAL] and n[N_SF_NI] >= k.noise_f.shape[0]) or \
            (f[F_SX_NOISE] > 0 and not i[I_SX_IDEAL] and n[N_SX_NI] >= k.noise_x.shape[0]):
        return RC_NOISE
    rc = 0
    if not enable:
        u = s[S_DEMAND]
    lim = f[F_POS_LIM]
    clipped = not (-lim <= u <= lim)
    if clipped:
        s[S_EV_T] = s[S_TIME]
        if u != u:
            rc |= RC_NAN
            u = s[S_DEMAND]
        else:
            if not n[N_STATUS] & _SATURATED:
                rc |= RC_CLIP
                s[S_EV_U] = u
            u = max(-lim, min(lim, u))
    s[S_DEMAND] = u
    h = f[F_H]
    mp, dp = i[I_MP], i[I_DP]
    for _ in range(i[I_N_SUB]):
        _drive(k, u)
        mj_step_c(mp, dp)
        s[S_TIME] += h
    n[N_TICKS] += 1
    st = n[N_STATUS]
    if clipped or (i[I_DRIVE] == 1 and n[N_SATURATED]):
        if not st & _SATURATED and not clipped:
            rc |= RC_DRIVE_SAT
        st |= _SATURATED
    elif st & _SATURATED:
        st &= ~_SATURATED
    n[N_STATUS] = st
    sd = k.sensordata
    x = sd[i[I_SID_X]]
    fo = sd[i[I_SID_F]]
    s[S_X_TRUE] = x
    s[S_F_TRUE] = fo
    if i[I_SF_IDEAL]:
        k.meas[1] = fo
    else:
        k.meas[1] = _sensor(k.line_f, k.noise_f, s, n, S_SF_Y, N_SF_HEAD, N_SF_NI, f[F_SF_ALPHA], f[F_SF_OFFSET],
                            f[F_SF_NOISE], f[F_SF_RES], fo)
    if i[I_SX_IDEAL]:
        k.meas[0] = x
    else:
        k.meas[0] = _sensor(k.line_x, k.noise_x, s, n, S_SX_Y, N_SX_HEAD, N_SX_NI, f[F_SX_ALPHA], f[F_SX_OFFSET],
                            f[F_SX_NOISE], f[F_SX_RES], x)
    if i[I_CHECK]:
        v = sd[i[I_SID_V]] if i[I_SID_V] >= 0 else 0.0
        flags = limit_flags(x, fo, v, -lim, lim, f[F_FORCE_LIM], f[F_VEL_LIM])
        if flags:
            n[N_TRIP] = flags
            rc |= RC_TRIP
    elif x != x:
        n[N_TRIP] = 1 << 1
        rc |= RC_TRIP
    return rc


#: ``rig_of(table) -> RigKernel``: the kernel of :func:`tickjit.views.table_of`'s table (compiled code only)
rig_of = unpacker(RigKernel)


@njit
def step_table(table: np.ndarray, u: float, enable: bool) -> int:
    """:func:`step` on the kernel ``table`` describes: the call Python makes every control period.

    One array to unbox instead of the kernel's thirteen (tickjit.views).
    """
    return step(rig_of(table), u, enable)


# numba keys a cache on this file only: the table's unpacking and the limit check live in other files
key_cache_on((step, step_table), ["tickjit/views.py", "rig/limits.py"])
