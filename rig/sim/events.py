"""Scenario events of the simulated rig: a named parameter changes at a given time.

Targets are ``kind.name.param`` for the model's elements (by name, never by
index) or ``drive.param`` / ``sensor.(force|position).param``:

* ``joint.<name>.(damping|frictionloss|armature|stiffness)``
* ``tendon.<name>.(stiffness|damping|frictionloss|springlength)`` (springlength: the
  rest length [m], both ends of the dead band)
* ``actuator.<name>.gain`` (a position servo's kp; its bias follows),
  ``actuator.<name>.(motor_constant|resistance)`` (a dcmotor),
  ``actuator.<name>.damping`` (the actuator's viscous damping [N s/m], LuGre's sigma2),
  ``actuator.<name>.lugre_(stiffness|damping|coulomb|static|stribeck)`` (a dcmotor's LuGre
  friction, MuJoCo's names: sigma0 [N/m], sigma1 [N s/m], Fc [N], Fs [N], vs [m/s] on a slide joint)
* ``body.<name>.mass`` (the body's own mass [kg])
* ``sensor.(force|position).(noise_std|resolution|offset|bandwidth_hz|delay_s)``
* ``drive.<tunable>`` (e.g. ``drive.kp_pos``)

:func:`scenario_setter` resolves a target once, before the run, into a
function that sets the value; an unknown target is a ``ValueError`` naming
it (and where it was given). A name may be a pattern (``tendon.spring_*.stiffness``,
:mod:`fnmatch`): the value is then set on every element it matches (at least one).
The fit of a digital twin (:mod:`twin`) names its parameters the same way.
"""
from __future__ import annotations

import fnmatch
import math
from typing import Callable

import mujoco
import numpy as np

__all__ = ["scenario_setter", "model_value", "ScenarioPlan", "SENSOR_PARAMS", "LUGRE_PARAMS"]

_JOINT_FIELDS = {"damping": "dof_damping", "frictionloss": "dof_frictionloss",
                 "armature": "dof_armature", "stiffness": "jnt_stiffness"}
_TENDON_FIELDS = {"stiffness": "tendon_stiffness", "damping": "tendon_damping",
                  "frictionloss": "tendon_frictionloss"}
SENSOR_PARAMS = ("noise_std", "resolution", "offset", "bandwidth_hz", "delay_s")
#: a dcmotor's LuGre parameters: (array, slot) of lugre = "stiffness damping coulomb static stribeck"
LUGRE_PARAMS = {"lugre_stiffness": ("actuator_dynprm", 5), "lugre_damping": ("actuator_dynprm", 6),
                "lugre_coulomb": ("actuator_biasprm", 3), "lugre_static": ("actuator_biasprm", 4),
                "lugre_stribeck": ("actuator_biasprm", 5)}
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
    places = _model_places(model, target, where)

    def set_value(v, places=places):
        for arr, idx, after in places:
            if after is not None:
                after(arr[idx], v)
            arr[idx] = v
            if kind == "body":
                mujoco.mj_setConst(m, data)      # a mass changes the model's derived constants
    return set_value


def model_value(model: mujoco.MjModel, target: str, where: str = "target") -> float:
    """The present value of a model target ``kind.name.param`` (the first element a pattern matches), SI.

    Raises ``ValueError`` naming ``target`` (at ``where``) as :func:`scenario_setter` does.
    """
    arr, idx, _ = _model_places(model, target, where)[0]
    return float(np.ravel(arr[idx])[0])


def _model_places(m: mujoco.MjModel, target: str, where: str) -> list[tuple[np.ndarray, object, object]]:
    """``(array, index, before_set)`` of every element value a model target names."""
    parts = target.split(".")
    if len(parts) != 3:
        raise ValueError(f"{where}: '{target}' is not 'kind.name.param'")
    kind, name, param = parts
    obj = _KINDS.get(kind)
    if obj is None:
        raise ValueError(f"{where}: unknown kind '{kind}' in '{target}' "
                         "(joint, actuator, tendon, body, sensor, drive)")
    if any(c in name for c in "*?["):
        n_of = {"joint": m.njnt, "actuator": m.nactuator, "tendon": m.ntendon, "body": m.nbody}[kind]
        names = [mujoco.mj_id2name(m, obj, j) or "" for j in range(n_of)]
        hits = [nm for nm in names if fnmatch.fnmatchcase(nm, name)]
        if not hits:
            raise ValueError(f"{where}: no {kind} of the model matches '{name}' ({kind}s: {names})")
    else:
        hits = [name]
    return [_element_place(m, kind, obj, nm, param, where) for nm in hits]


def _element_place(m: mujoco.MjModel, kind: str, obj, name: str, param: str, where: str):
    """``(array, index, before_set)`` of one named element's parameter; ``before_set(old, new)`` or None."""
    i = mujoco.mj_name2id(m, obj, name)
    if i < 0:
        raise ValueError(f"{where}: the model has no {kind} named '{name}'")
    if kind == "joint" and param in _JOINT_FIELDS:
        return getattr(m, _JOINT_FIELDS[param]), (int(m.jnt_dofadr[i]) if param != "stiffness" else i), None
    if kind == "tendon" and param in _TENDON_FIELDS:
        return getattr(m, _TENDON_FIELDS[param]), i, None
    if kind == "tendon" and param == "springlength":
        return m.tendon_lengthspring, (i, slice(None)), None
    dcmotor = kind == "actuator" and m.actuator_gaintype[i] == mujoco.mjtGain.mjGAIN_DCMOTOR
    if dcmotor and param in ("resistance", "motor_constant"):
        return m.actuator_gainprm, (i, 0 if param == "resistance" else 1), None   # dcmotor gainprm = [R, K, ...]
    if dcmotor and param == "gain":
        raise ValueError(f"{where}: actuator '{name}' is a dcmotor: use "
                         f"'actuator.{name}.motor_constant' or 'actuator.{name}.resistance'")
    if dcmotor and param in LUGRE_PARAMS:
        if not m.actuator_dynprm[i, 5] > 0:
            raise ValueError(f"{where}: actuator '{name}' has no LuGre friction (its lugre stiffness is 0)")
        arr, slot = LUGRE_PARAMS[param]
        return getattr(m, arr), (i, slot), None
    if kind == "actuator" and param == "damping":
        return m.actuator_damping, i, None
    if kind == "actuator" and param == "gain":
        def bias_follows(old, v, i=i):
            if m.actuator_biastype[i] == mujoco.mjtBias.mjBIAS_AFFINE and m.actuator_biasprm[i, 1] == -old:
                m.actuator_biasprm[i, 1] = -v     # position servo: kp appears in the bias too
        return m.actuator_gainprm, (i, 0), bias_follows
    if kind == "body" and param == "mass":
        return m.body_mass, i, None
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
