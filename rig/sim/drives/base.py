"""The drive interface: what sits between the position demand and the MuJoCo actuators.

A drive is part of the physical side. :class:`rig.sim.rig.SimRig` calls
:meth:`Drive.step` once per physics step, before ``mj_step``; a drive that runs
at a lower rate of its own decimates internally. Drives look their actuators
and joints up by name (never by raw index) in :meth:`Drive.bind`.
"""
from __future__ import annotations

import mujoco

__all__ = ["Drive"]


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
