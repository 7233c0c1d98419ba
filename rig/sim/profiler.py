"""MuJoCo's built-in profiler, off while a simulated rig is active.

MuJoCo keeps timing statistics in ``mjData.timer`` whenever its C callback
``mjcb_time`` is installed: every ``mj_step`` then reads the clock at the
start and end of each of its stages (about 26 reads per step). The ``mujoco``
Python package (4.2) installs a timer of its own there when it is imported,
and ``mujoco.set_mjcb_time(None)`` puts that timer back rather than removing
it. Measured on this project's VM (``benchmarks/loop.py`` prints it in every
run): the timer takes 0.9-1.0 us of the 1.8 us ``mj_step`` of the numerical
case, more than the physics itself.

Nothing in this project reads ``mjData.timer``, and the timers are not part
of the simulation state (MuJoCo's API reference: "Timers are not part of the
state"), so the trajectories are the same with it off. A simulated rig
therefore clears the C global while it is active (:func:`hold_off` in its
``activate``) and the last active rig's ``deactivate`` puts back whatever was
there before (:func:`release`): the profiler a user installed, the package's
default, or nothing. Between runs, ``mujoco`` behaves as shipped.

Where the library does not export ``mjcb_time`` as data (a build we have not
met), this does nothing and says so in :func:`state`.
"""
from __future__ import annotations

import ctypes
import threading

__all__ = ["hold_off", "release", "state", "installed"]

_lock = threading.Lock()
_holders = 0
_saved: int | None = None
_slot: ctypes.c_void_p | None = None
_looked_up = False


def _the_slot() -> ctypes.c_void_p | None:
    """MuJoCo's C global ``mjcb_time`` (a function pointer), or None where it cannot be found."""
    global _slot, _looked_up
    if not _looked_up:
        _looked_up = True
        from rig.sim.kernel import libmujoco_path
        try:
            _slot = ctypes.c_void_p.in_dll(ctypes.CDLL(libmujoco_path()), "mjcb_time")
        except (OSError, ValueError, ImportError):
            _slot = None
    return _slot


def installed() -> bool:
    """Whether a timer is installed in ``mjcb_time`` now (MuJoCo's profiler runs in every step)."""
    slot = _the_slot()
    return bool(slot is not None and slot.value)


def hold_off() -> None:
    """Clear ``mjcb_time`` for one more holder (the first one saves what was installed)."""
    _holders_by(+1)


def release() -> None:
    """One holder fewer; the last one puts back what :func:`hold_off` found. Extra calls do nothing."""
    _holders_by(-1)


def _holders_by(step: int) -> None:
    global _holders, _saved
    slot = _the_slot()
    if slot is None:
        return
    with _lock:
        if _holders == 0:
            if step < 0:
                return
            _saved, slot.value = slot.value, None
        _holders += step
        if _holders == 0:
            slot.value, _saved = _saved, None


def state() -> dict:
    """Whether the profiler can be held off here, whether it is installed now, and how many hold it off."""
    return {"controllable": _the_slot() is not None, "installed": installed(), "holders": _holders}
