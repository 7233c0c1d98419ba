"""The parameters a calibration fits: their names, units, start values, bounds and how the fit moves them.

A parameter is named as a scenario event's target (:mod:`rig.sim.events`), so
that one naming serves both a run-time change and a fit:

* ``drive.<name>`` - a tunable of the drive (``drive.kp_pos`` [1/s], ``drive.kp_vel`` [N s/m], ...);
* ``sensor.(force|position).(delay_s|bandwidth_hz|offset)`` - the host's sensor models;
* ``kind.name.param`` - an element of the MJCF by name (a pattern ``tendon.spring_*.stiffness``
  ties every element it matches to one value): joint, tendon, actuator (LuGre friction
  ``actuator.guide_friction.lugre_coulomb`` [N], ...), body mass.

How the fit moves each one (:class:`ParamSpec`): a positive physical value
multiplicatively (the fit's coordinate is ``value / start``, bounded to
``[start / 5, 5 start]`` unless bounds are given); an offset additively (in
units of its ``scale``); a bandwidth through its time constant
``tau = 1 / (2 pi bandwidth_hz)``, so that an ideal sensor (``bandwidth_hz = 0``,
tau = 0) is a point of the range; a delay in samples of the log's control
period (fractional while the fit runs, a linear interpolation between two
samples, and rounded to whole samples at its end, as the sensor models delay).

Settings a lab knows (encoder resolution, limits, the current loop) are not
fitted; asking for them is an error naming the key.
"""
from __future__ import annotations

import dataclasses
import difflib
import math
from dataclasses import dataclass

import mujoco

from rig.sim.events import LUGRE_PARAMS, SENSOR_PARAMS, model_value
from testconfig.schema import CascadedDriveParams, RigConfig, SensorParams

__all__ = ["ParamSpec", "ParamError", "DEFAULT_PARAMS", "resolve_params", "model_targets", "start_value",
           "MODEL_UNITS"]

#: the parameters fitted when none are named (models_mjcf/linear_rig with the cascaded drive)
DEFAULT_PARAMS = (
    "drive.kp_pos", "drive.kp_vel", "drive.ki_vel",
    "body.thrust_rod.mass",
    "actuator.guide_friction.lugre_coulomb", "actuator.guide_friction.lugre_static",
    "actuator.guide_friction.lugre_stribeck", "actuator.guide_friction.damping",
    "tendon.spring_*.stiffness", "tendon.spring_*.springlength",
    "sensor.force.delay_s", "sensor.position.delay_s", "sensor.force.offset", "sensor.force.bandwidth_hz",
)

#: SI unit of each model parameter (by its last part)
MODEL_UNITS = {"damping": "N s/m", "frictionloss": "N", "armature": "kg", "stiffness": "N/m",
               "springlength": "m", "motor_constant": "N/A", "resistance": "Ohm", "gain": "N/m", "mass": "kg",
               "lugre_stiffness": "N/m", "lugre_damping": "N s/m", "lugre_coulomb": "N", "lugre_static": "N",
               "lugre_stribeck": "m/s"}
_JOINT = ("damping", "frictionloss", "armature", "stiffness")
_TENDON = ("stiffness", "damping", "frictionloss", "springlength")
#: drive tunables that are settings or limits, never fitted
_DRIVE_SETTINGS = ("encoder_resolution_m", "force_limit_n", "velocity_limit_m_s")
#: sensor keys that can be fitted (noise_std is estimated from the residual, resolution is a setting)
_SENSOR_FIT = ("delay_s", "bandwidth_hz", "offset")
#: additive scale of an offset: force [N], position [m]
_OFFSET_SCALE = {"force": 0.1, "position": 1e-5}
#: the largest sensor delay fitted [samples]
MAX_DELAY_SAMPLES = 20


class ParamError(ValueError):
    """A parameter name or bound the calibration cannot use; the message names it."""


@dataclass(frozen=True)
class ParamSpec:
    """One fitted parameter.

    Attributes
    ----------
    name : the target (``drive.kp_pos``, ``sensor.force.delay_s``, ``tendon.spring_*.stiffness``).
    where : ``"model"``, ``"drive"`` or ``"sensor"`` (sensors need no new simulation).
    unit : SI unit of the value.
    start : the value the fit starts from (SI).
    lower, upper : bounds of the value (SI).
    mode : ``"relative"`` (coordinate value / start), ``"additive"`` ((value - start) / scale),
        ``"tau"`` (a bandwidth through its time constant, coordinate tau / scale) or
        ``"samples"`` (a delay, coordinate value / scale with scale the control period).
    scale : the coordinate's unit for ``additive`` and ``tau`` [SI].
    """

    name: str
    where: str
    unit: str
    start: float
    lower: float
    upper: float
    mode: str = "relative"
    scale: float = 1.0

    @property
    def channel(self) -> str | None:
        """``force`` or ``position`` for a sensor parameter, else None."""
        return self.name.split(".")[1] if self.where == "sensor" else None

    @property
    def key(self) -> str | None:
        """The sensor key (``delay_s``, ``offset``, ``bandwidth_hz``) of a sensor parameter."""
        return self.name.split(".")[2] if self.where == "sensor" else None

    # -- the fit's coordinate -------------------------------------------------------
    def to_x(self, value: float) -> float:
        """The fit's coordinate of ``value`` (SI)."""
        if self.mode == "relative":
            return value / self.start
        if self.mode == "additive":
            return (value - self.start) / self.scale
        if self.mode == "tau":
            return _tau(value) / self.scale
        return value / self.scale

    def from_x(self, x: float) -> float:
        """The value (SI) of coordinate ``x``."""
        if self.mode == "relative":
            return x * self.start
        if self.mode == "additive":
            return self.start + x * self.scale
        if self.mode == "tau":
            return _bandwidth(x * self.scale)
        return x * self.scale

    def x_bounds(self) -> tuple[float, float]:
        """Bounds of the coordinate."""
        if self.mode == "tau":        # bandwidth up  <->  tau down
            return _tau(self.upper) / self.scale, _tau(self.lower) / self.scale
        return self.to_x(self.lower), self.to_x(self.upper)


def _tau(bandwidth_hz: float) -> float:
    """Time constant [s] of a first-order bandwidth [Hz]; 0 Hz (ideal) and inf are tau = 0."""
    return 0.0 if bandwidth_hz <= 0 or math.isinf(bandwidth_hz) else 1.0 / (2 * math.pi * bandwidth_hz)


#: a time constant below this is the ideal sensor (a bandwidth above 1.6 MHz, far above any control rate) [s]
_TAU_IDEAL_S = 1e-7


def _bandwidth(tau_s: float) -> float:
    """Bandwidth [Hz] of a time constant [s]; tau below :data:`_TAU_IDEAL_S` is the ideal sensor, 0 Hz."""
    return 0.0 if tau_s < _TAU_IDEAL_S else 1.0 / (2 * math.pi * tau_s)


def model_targets(model: mujoco.MjModel) -> list[str]:
    """Every model parameter name a calibration (and a scenario event) accepts on ``model``."""
    out = []
    for j in range(model.njnt):
        out += [f"joint.{model.joint(j).name}.{p}" for p in _JOINT]
    for j in range(model.ntendon):
        out += [f"tendon.{model.tendon(j).name}.{p}" for p in _TENDON]
    for j in range(model.nactuator):
        a = model.actuator(j).name
        if model.actuator_gaintype[j] == mujoco.mjtGain.mjGAIN_DCMOTOR:
            out += [f"actuator.{a}.{p}" for p in ("motor_constant", "resistance", "damping")]
            if model.actuator_dynprm[j, 5] > 0:
                out += [f"actuator.{a}.{p}" for p in LUGRE_PARAMS]
        else:
            out += [f"actuator.{a}.{p}" for p in ("gain", "damping")]
    for j in range(1, model.nbody):
        out.append(f"body.{model.body(j).name}.mass")
    return out


def _all_names(model: mujoco.MjModel, drive_tunable) -> list[str]:
    return ([f"drive.{p}" for p in drive_tunable if p not in _DRIVE_SETTINGS]
            + [f"sensor.{c}.{k}" for c in ("force", "position") for k in _SENSOR_FIT] + model_targets(model))


def start_value(name: str, model: mujoco.MjModel, rig: RigConfig) -> float:
    """The present value (SI) of parameter ``name`` on ``model`` with the rig configuration ``rig``."""
    parts = name.split(".")
    if parts[0] == "drive":
        return float(getattr(rig.drive_params, parts[1]))
    if parts[0] == "sensor":
        return float(getattr(getattr(rig.sensors, parts[1]), parts[2]))
    return model_value(model, name, "--params")


def resolve_params(names, model: mujoco.MjModel, rig: RigConfig, dt: float,
                   bounds: dict[str, tuple[float, float]] | None = None) -> list[ParamSpec]:
    """The :class:`ParamSpec` of every name, with start values from ``model`` and ``rig``.

    Raises
    ------
    ParamError
        naming the first unknown, duplicate or unfittable parameter (with a did-you-mean).
    """
    drive_tunable = _drive_tunable(rig)
    known = _all_names(model, drive_tunable)
    bounds = dict(bounds or {})
    out, seen = [], set()
    for name in names:
        name = name.strip()
        if not name:
            continue
        if name in seen:
            raise ParamError(f"--params: '{name}' is named twice")
        seen.add(name)
        parts = name.split(".")
        if parts[0] == "drive" and len(parts) == 2 and parts[1] in _DRIVE_SETTINGS:
            raise ParamError(f"--params: '{name}' is a setting of the drive, not a fitted parameter")
        if parts[0] == "sensor" and len(parts) == 3 and parts[2] in SENSOR_PARAMS and parts[2] not in _SENSOR_FIT:
            raise ParamError(f"--params: '{name}' is not fitted ({parts[2]} is "
                             + ("estimated from the residual)" if parts[2] == "noise_std" else "a setting)"))
        if parts[0] in ("drive", "sensor"):
            if name not in known:
                raise ParamError(f"--params: unknown parameter '{name}'{_hint(name, known)}")
        else:
            try:
                model_value(model, name, "--params")
            except ValueError as e:
                msg = str(e).removeprefix("--params: ")
                raise ParamError(f"--params: unknown parameter '{name}' ({msg}){_hint(name, known)}") from None
        out.append(_spec(name, model, rig, dt, bounds.pop(name, None)))
    if bounds:
        raise ParamError(f"bounds: '{next(iter(bounds))}' is not among the fitted parameters")
    if not out:
        raise ParamError("--params: no parameter to fit")
    return out


def _hint(name: str, known: list[str]) -> str:
    close = difflib.get_close_matches(name, known, n=1, cutoff=0.6)
    return f" (did you mean '{close[0]}'?)" if close else ""


def _drive_tunable(rig: RigConfig) -> tuple[str, ...]:
    from rig.sim.drives import DRIVES
    return DRIVES[rig.drive].tunable


def _spec(name: str, model, rig: RigConfig, dt: float, bound) -> ParamSpec:
    v0 = start_value(name, model, rig)
    parts = name.split(".")
    if parts[0] == "drive":
        meta = {f.name: f.metadata for f in dataclasses.fields(CascadedDriveParams)}.get(parts[1], {})
        unit = meta.get("unit", "-") or "-"
        where = "drive"
    elif parts[0] == "sensor":
        meta = {f.name: f.metadata for f in dataclasses.fields(SensorParams)}[parts[2]]
        unit = {"delay_s": "s", "bandwidth_hz": "Hz",
                "offset": "N" if parts[1] == "force" else "m"}[parts[2]]
        where = "sensor"
    else:
        unit = MODEL_UNITS.get(parts[2], "-")
        where = "model"
    if where == "sensor" and parts[2] == "delay_s":
        lo, hi = bound or (0.0, MAX_DELAY_SAMPLES * dt)
        return ParamSpec(name, where, unit, round(v0 / dt) * dt, lo, hi, mode="samples", scale=dt)
    if where == "sensor" and parts[2] == "offset":
        lo, hi = bound or (-math.inf, math.inf)
        return ParamSpec(name, where, unit, v0, lo, hi, mode="additive", scale=_OFFSET_SCALE[parts[1]])
    if where == "sensor" and parts[2] == "bandwidth_hz":
        nyquist = 0.5 / dt
        lo, hi = bound or (0.01 * nyquist, 0.0)       # 0 Hz = ideal = tau 0: the upper end
        return ParamSpec(name, where, unit, v0, lo, hi, mode="tau", scale=1e-4)
    if not v0 > 0:
        raise ParamError(f"--params: '{name}' starts at {v0:g} {unit}; only a positive value can be fitted "
                         "(give it a start value in the model or the configuration)")
    lo, hi = bound or (v0 / 5.0, v0 * 5.0)
    if not lo < v0 < hi:
        raise ParamError(f"bounds: '{name}' = [{lo:g}, {hi:g}] {unit} does not contain its start value {v0:g}")
    return ParamSpec(name, where, unit, v0, lo, hi)
