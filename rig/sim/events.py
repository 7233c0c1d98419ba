"""Scenario events of the simulated rig: a named parameter changes at a given time.

Targets are ``kind.name.param`` for the model's elements (by name, never by
index) or ``drive.param`` / ``sensor.(force|position).param``:

* ``joint.<name>.(damping|frictionloss|armature|stiffness)``
* ``tendon.<name>.(stiffness|damping|frictionloss)``
* ``actuator.<name>.gain`` (a position servo's kp; its bias follows),
  ``actuator.<name>.(motor_constant|resistance)`` (a dcmotor)
* ``body.<name>.mass``
* ``sensor.(force|position).(noise_std|resolution|offset|bandwidth_hz|delay_s)``
* ``drive.<tunable>`` (e.g. ``drive.kp_pos``)

:func:`scenario_setter` resolves a target once, before the run, into a
function that sets the value; an unknown target is a ``ValueError`` naming
it (and where it was given).
"""
from __future__ import annotations

import math
from typing import Callable

import mujoco

__all__ = ["scenario_setter", "ScenarioPlan", "SENSOR_PARAMS"]

_JOINT_FIELDS = {"damping": "dof_damping", "frictionloss": "dof_frictionloss",
                 "armature": "dof_armature", "stiffness": "jnt_stiffness"}
_TENDON_FIELDS = {"stiffness": "tendon_stiffness", "damping": "tendon_damping",
                  "frictionloss": "tendon_frictionloss"}
SENSOR_PARAMS = ("noise_std", "resolution", "offset", "bandwidth_hz", "delay_s")
_KINDS = {"joint": mujoco.mjtObj.mjOBJ_JOINT, "actuator": mujoco.mjtObj.mjOBJ_ACTUATOR,
          "tendon": mujoco.mjtObj.mjOBJ_TENDON, "body": mujoco.mjtObj.mjOBJ_BODY}


def scenario_setter(model: mujoco.MjModel, data: mujoco.MjData, drive, set_sensor: Callable[[str, str, float], None],
                    target: str, where: str) -> Callable[[float], None]:
    """A setter ``f(value)`` for scenario ``target``, or ``ValueError`` naming it at ``where``."""
    parts = target.split(".")
    kind = parts[0]
    m = model
    if kind == "drive" and len(parts) == 2:
        if parts[1] not in drive.tunable:
            raise ValueError(f"{where}: drive {type(drive).__name__} has no tunable "
                             f"'{parts[1]}' (tunable: {list(drive.tunable)})")
        return lambda v: drive.set_param(parts[1], v)
    if kind == "sensor" and len(parts) == 3:
        which, param = parts[1], parts[2]
        if which not in ("force", "position") or param not in SENSOR_PARAMS:
            raise ValueError(f"{where}: '{target}' is not sensor.(force|position).({'|'.join(SENSOR_PARAMS)})")
        return lambda v: set_sensor(which, param, v)
    if len(parts) != 3:
        raise ValueError(f"{where}: '{target}' is not 'kind.name.param'")
    _, name, param = parts
    obj = _KINDS.get(kind)
    if obj is None:
        raise ValueError(f"{where}: unknown kind '{kind}' in '{target}' "
                         "(joint, actuator, tendon, body, sensor, drive)")
    i = mujoco.mj_name2id(m, obj, name)
    if i < 0:
        raise ValueError(f"{where}: the model has no {kind} named '{name}'")
    if kind == "joint" and param in _JOINT_FIELDS:
        arr = getattr(m, _JOINT_FIELDS[param])
        idx = int(m.jnt_dofadr[i]) if param != "stiffness" else i
        return lambda v: arr.__setitem__(idx, v)
    if kind == "tendon" and param in _TENDON_FIELDS:
        arr = getattr(m, _TENDON_FIELDS[param])
        return lambda v: arr.__setitem__(i, v)
    dcmotor = kind == "actuator" and m.actuator_gaintype[i] == mujoco.mjtGain.mjGAIN_DCMOTOR
    if dcmotor and param in ("resistance", "motor_constant"):
        slot = 0 if param == "resistance" else 1     # dcmotor gainprm = [R, K, ...]
        return lambda v: m.actuator_gainprm.__setitem__((i, slot), v)
    if dcmotor and param == "gain":
        raise ValueError(f"{where}: actuator '{name}' is a dcmotor: use "
                         f"'actuator.{name}.motor_constant' or 'actuator.{name}.resistance'")
    if kind == "actuator" and param == "gain":
        def set_gain(v, i=i):
            old = m.actuator_gainprm[i, 0]
            m.actuator_gainprm[i, 0] = v
            if m.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_AFFINE and m.actuator_biasprm[i, 1] == -old:
                m.actuator_biasprm[i, 1] = -v     # position servo: kp appears in the bias too
        return set_gain
    if kind == "body" and param == "mass":
        return lambda v: (m.body_mass.__setitem__(i, v), mujoco.mj_setConst(m, data))
    raise ValueError(f"{where}: unsupported parameter '{param}' of {kind} '{name}'")


class ScenarioPlan:
    """The scenario events of a run, resolved once, applied when their time comes.

    Parameters
    ----------
    events : sequence of objects with ``t_s``, ``target``, ``value`` (sorted by ``t_s``).
    resolve : ``resolve(target, where) -> setter``; called for every event at construction.
    """

    def __init__(self, events, resolve: Callable[[str, str], Callable[[float], None]]):
        self.events = list(events)
        self._setters = [resolve(e.target, f"rig.events[{i}].target") for i, e in enumerate(self.events)]
        self.reset()

    def reset(self) -> None:
        """Back to the first event."""
        self._next = 0
        self.next_t = self.events[0].t_s if self.events else math.inf

    def apply_due(self, t: float) -> list[tuple[float, str, str]]:
        """Apply every event due at rig time ``t`` [s]; return their ``(t, "scenario", text)`` records."""
        done = []
        while self._next < len(self.events) and self.events[self._next].t_s <= t + 1e-12:
            e = self.events[self._next]
            self._setters[self._next](e.value)
            done.append((t, "scenario", f"{e.target} := {e.value}"))
            self._next += 1
        self.next_t = self.events[self._next].t_s if self._next < len(self.events) else math.inf
        return done
