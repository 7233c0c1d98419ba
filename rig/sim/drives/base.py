"""Drive models: what sits between the position demand and the MuJoCo actuators.

A drive is part of the physical side. :class:`rig.sim.rig.SimRig` calls
:meth:`Drive.step` once per physics step, before ``mj_step``; a drive that runs
at a lower rate of its own decimates internally. Drives look their actuators
and joints up by name (never by raw index) in :meth:`Drive.bind`.
"""
from __future__ import annotations

import mujoco

__all__ = ["Drive", "DirectDrive", "make_drive"]


class Drive:
    """Base class of the drive models.

    Parameters are SI. Subclasses set ``data.ctrl`` in :meth:`step`.
    """

    #: drive parameters that scenario events may change (name -> attribute)
    tunable: tuple[str, ...] = ()

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Look up the actuators and joints this drive uses."""
        self.model, self.data = model, data

    def reset(self) -> None:
        """Reset the drive's internal states (integrators, filters)."""

    def step(self, t: float, demand: float) -> None:
        """Apply the drive law for physics time ``t`` [s] and ``demand`` [m]."""
        raise NotImplementedError

    def set_param(self, name: str, value: float) -> None:
        """Change a tunable drive parameter (scenario events)."""
        if name not in self.tunable:
            raise ValueError(f"drive {type(self).__name__} has no tunable parameter '{name}' "
                             f"(tunable: {list(self.tunable)})")
        setattr(self, name, float(value))

    def describe(self) -> dict:
        return {"drive": type(self).__name__, **{k: getattr(self, k) for k in self.tunable}}


class DirectDrive(Drive):
    """The demand goes straight to a MuJoCo position actuator.

    This is the numerical case's "second-order response with equivalent
    mechanical properties": the actuator's stiffness and damping live in the
    MJCF (a ``position`` actuator of gain ``kp = k_ACT``).

    Parameters
    ----------
    actuator : str
        Name of the position actuator in the model.
    """

    def __init__(self, actuator: str = "actuator"):
        self.actuator = actuator

    def bind(self, model, data):
        super().bind(model, data)
        aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, self.actuator)
        if aid < 0:
            names = [model.actuator(i).name for i in range(model.nu)]
            raise ValueError(f"drive.actuator: no actuator named '{self.actuator}' in the model "
                             f"(actuators: {names})")
        self._ctrl = data.ctrl
        self._ia = int(model.actuator_ctrladr[aid])  # MuJoCo 4: passive actuators take no ctrl slot

    def step(self, t, demand):
        self._ctrl[self._ia] = demand


def make_drive(kind: str, params: dict | None = None) -> Drive:
    """Build a drive from its configuration name and parameters."""
    params = dict(params or {})
    if kind == "direct":
        return DirectDrive(**params)
    if kind == "cascaded":
        from rig.sim.drives.cascaded import CascadedDrive  # the physical rig's drive (issue 3)
        return CascadedDrive(**params)
    raise ValueError(f"rig.drive: unknown drive '{kind}' (known: 'direct', 'cascaded')")
