"""The direct drive: the demand goes straight to a MuJoCo position actuator."""
from __future__ import annotations

import mujoco

from rig.sim.drives.base import Drive
from testconfig.schema import DirectDriveParams

__all__ = ["DirectDrive"]


class DirectDrive(Drive):
    """The demand goes straight to a MuJoCo position actuator.

    This is the numerical case's "second-order response with equivalent
    mechanical properties": the actuator's stiffness and damping live in the
    MJCF (a ``position`` actuator of gain ``kp = k_ACT``).

    Parameters
    ----------
    params : DirectDriveParams, optional
        ``actuator``: name of the position actuator in the model.
    """

    def __init__(self, params: DirectDriveParams | None = None, **values):
        self.params = params if params is not None else DirectDriveParams(**values)
        self.actuator = self.params.actuator

    def bind(self, model, data):
        super().bind(model, data)
        aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, self.actuator)
        if aid < 0:
            names = [model.actuator(i).name for i in range(model.nu)]
            raise ValueError(f"rig.drive_params.actuator: no actuator named '{self.actuator}' in the model "
                             f"(actuators: {names})")
        self._ctrl = data.ctrl
        self._ia = int(model.actuator_ctrladr[aid])  # MuJoCo 4: passive actuators take no ctrl slot

    def step(self, t, demand):
        self._ctrl[self._ia] = demand
