"""The embedded simulated rig: an MJCF model, its drive and its sensors behind :class:`RigDriver`.

One control period ``dt`` is ``n_sub`` physics steps of the model's own
``opt.timestep``; a ``dt`` that is not an integer multiple of it is an error
naming both numbers (dm_control's rule). The drive (:mod:`rig.sim.drives.base`)
runs before every physics step. The load cell (force sensor ``load_cell``,
component along the stroke) and the encoder (``encoder``) pass through the
sensor models of :mod:`rig.sim.sensors` once per control period.

Safety: the position demand is clipped to ``rig.limits.position_m`` (the rig
never moves beyond its limits by command); a measured position, force or
velocity beyond the limits trips an interlock: the demand ramps to the rest
position, the event is reported and :class:`SafetyStop` is raised.

Scenario events change named parameters at given times, e.g.
``joint.stroke.damping``, ``joint.stroke.frictionloss``,
``actuator.actuator.gain`` (a position servo's kp), ``actuator.motor.motor_constant`` and
``actuator.motor.resistance`` (a dcmotor), ``tendon.spring_left.stiffness``,
``sensor.force.delay_s``, ``drive.kp_pos``, ``body.load_cell.mass``.
"""
from __future__ import annotations

import math
import pathlib
import re

import mujoco
import numpy as np

from models_mjcf import model_path
from rig.driver import Command, DriverError, Measurement, RigDriver, SafetyStop, Status
from rig.sim.drives.base import make_drive
from rig.sim.sensors import SensorModel, SensorParams

__all__ = ["SimRig", "make_sim_rig", "mjcf_files"]

_JOINT_FIELDS = {"damping": "dof_damping", "frictionloss": "dof_frictionloss",
                 "armature": "dof_armature", "stiffness": "jnt_stiffness"}
_TENDON_FIELDS = {"stiffness": "tendon_stiffness", "damping": "tendon_damping",
                  "frictionloss": "tendon_frictionloss"}
_SENSOR_PARAMS = ("noise_std", "resolution", "offset", "bandwidth_hz", "delay_s")


def mjcf_files(path: str | pathlib.Path) -> dict[str, bytes]:
    """The MJCF file and the files it includes (one level deep is all our models use)."""
    path = pathlib.Path(path)
    out = {path.name: path.read_bytes()}
    for inc in re.findall(rb'<include\s+file="([^"]+)"', out[path.name]):
        p = path.parent / inc.decode()
        if p.exists():
            out[p.name] = p.read_bytes()
    return out


class SimRig(RigDriver):
    """The simulated physical side.

    Parameters
    ----------
    rig : dict
        The validated ``[rig]`` table of the configuration (see rig_sim/config.py).
    dt : float
        Control period [s].
    seed : int
        Seed of the sensor noise.
    """

    n_iface = 1

    def __init__(self, rig: dict, dt: float, seed: int = 0):
        super().__init__()
        self.cfg = rig
        self.dt = float(dt)
        self.seed = int(seed)
        self.path = model_path(rig["model"])
        self.model = mujoco.MjModel.from_xml_path(str(self.path))
        self.data = mujoco.MjData(self.model)
        h = self.model.opt.timestep
        n_sub = self.dt / h
        if abs(n_sub - round(n_sub)) > 1e-6 or round(n_sub) < 1:
            raise ValueError(f"run.dt = {self.dt} s is not an integer multiple of the physics step "
                             f"{h} s of model '{rig['model']}'")
        self.n_sub = int(round(n_sub))
        self._sid_force = self._sensor_adr("load_cell")
        self._sid_pos = self._sensor_adr("encoder")
        self._sid_vel = self._sensor_adr("rod_velocity", required=False)
        self.drive = make_drive(rig["drive"], rig.get("drive_params", {}))
        self.drive.bind(self.model, self.data)
        lim = rig["limits"]
        self.pos_limit = float(lim["position_m"])
        self.force_limit = float(lim["force_n"])
        self.vel_limit = float(lim["velocity_m_s"])
        self.events_plan = list(rig.get("events", []))
        for i, e in enumerate(self.events_plan):   # fail before the run, not in the middle
            self._resolve(e["target"], f"rig.events[{i}].target")
        self._meas = Measurement(position=np.zeros(1), force=np.zeros(1))
        self._events: list[tuple[float, str, str]] = []
        self._reset_state()

    # -- helpers -------------------------------------------------------------
    def _sensor_adr(self, name: str, required: bool = True) -> int:
        sid = mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_SENSOR, name)
        if sid < 0:
            if not required:
                return -1
            names = [self.model.sensor(i).name for i in range(self.model.nsensor)]
            raise ValueError(f"rig.model: '{self.cfg['model']}' has no sensor '{name}' (sensors: {names})")
        return int(self.model.sensor_adr[sid])

    def _resolve(self, target: str, where: str):
        """Return a setter for a scenario target, or raise ValueError naming it."""
        parts = target.split(".")
        kind = parts[0]
        m = self.model
        if kind == "drive" and len(parts) == 2:
            if parts[1] not in self.drive.tunable:
                raise ValueError(f"{where}: drive {type(self.drive).__name__} has no tunable "
                                 f"'{parts[1]}' (tunable: {list(self.drive.tunable)})")
            return lambda v: self.drive.set_param(parts[1], v)
        if kind == "sensor" and len(parts) == 3:
            which, param = parts[1], parts[2]
            if which not in ("force", "position") or param not in _SENSOR_PARAMS:
                raise ValueError(f"{where}: '{target}' is not sensor.(force|position).({'|'.join(_SENSOR_PARAMS)})")
            return lambda v: self._set_sensor(which, param, v)
        if len(parts) != 3:
            raise ValueError(f"{where}: '{target}' is not 'kind.name.param'")
        _, name, param = parts
        obj = {"joint": mujoco.mjtObj.mjOBJ_JOINT, "actuator": mujoco.mjtObj.mjOBJ_ACTUATOR,
               "tendon": mujoco.mjtObj.mjOBJ_TENDON, "body": mujoco.mjtObj.mjOBJ_BODY}.get(kind)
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
            return lambda v: (m.body_mass.__setitem__(i, v), mujoco.mj_setConst(m, self.data))
        raise ValueError(f"{where}: unsupported parameter '{param}' of {kind} '{name}'")

    def _set_sensor(self, which: str, param: str, value: float) -> None:
        s = self._sensors[which]
        if param == "delay_s":
            s.set_delay(value)
        else:
            p = SensorParams(**{**s.params.__dict__, param: value})
            self._sensors[which] = SensorModel(p, self.dt, s.rng)
        self._sensor_flags()

    def _reset_state(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        self.drive.reset()
        rng = np.random.default_rng(self.seed)
        s = self.cfg["sensors"]
        self._sensors = {
            "force": SensorModel(SensorParams(**s["force"]), self.dt, np.random.default_rng(rng.integers(2**63))),
            "position": SensorModel(SensorParams(**s["position"]), self.dt, np.random.default_rng(rng.integers(2**63))),
        }
        sd = self.data.sensordata
        self._sensors["force"].reset(float(sd[self._sid_force]))
        self._sensors["position"].reset(float(sd[self._sid_pos]))
        self._demand = 0.0
        self._status = 0
        self._tripped = ""
        self._next_event = 0
        self._next_event_t = self.events_plan[0]["t_s"] if self.events_plan else math.inf
        self._ticks = 0
        self._sd = self.data.sensordata
        self._drive_step = self.drive.step
        self._drive_sat = hasattr(self.drive, "saturated")
        self._check_limits = any(math.isfinite(v) for v in (self.pos_limit, self.force_limit, self.vel_limit))
        self._sensor_flags()
        self._sample()

    def _sample(self) -> None:
        sd = self.data.sensordata
        meas = self._meas
        meas.t = self.data.time  # initial sample (configure)
        meas.force[0] = self._sensors["force"].sample(sd[self._sid_force])
        meas.position[0] = self._sensors["position"].sample(sd[self._sid_pos])
        meas.status = self._status

    # -- lifecycle -----------------------------------------------------------
    def _on_configure(self) -> None:
        self._reset_state()

    def _on_activate(self) -> None:
        self._demand = float(self.data.sensordata[self._sid_pos])   # command := state
        self._status |= Status.ENABLED
        self._meas.status = self._status

    def _on_deactivate(self) -> None:
        self._status &= ~Status.ENABLED
        self._meas.status = self._status

    def read(self) -> Measurement:
        return self._meas

    def write(self, command: Command) -> None:
        if self._tripped:
            raise SafetyStop(self._tripped, self._status)
        d, m = self.data, self.model
        if d.time + 1e-12 >= self._next_event_t:
            self._apply_events()
        u = command.position_demand.item(0) if command.enable else self._demand
        clipped = not (-self.pos_limit <= u <= self.pos_limit)
        if clipped:
            u = self._clip_demand(u)
        self._demand = u
        if self.n_sub == 1:
            self._drive_step(d.time, u)
            mujoco.mj_step(m, d)
        else:
            t, h = d.time, m.opt.timestep
            for i in range(self.n_sub):
                self._drive_step(t + i * h, u)
                mujoco.mj_step(m, d)
        self._ticks += 1
        if clipped or (self._drive_sat and self.drive.saturated):   # the rig's or the drive's own clip
            if not self._status & Status.DEMAND_SATURATED and not clipped:
                self._events.append((d.time, "limit", "position demand clipped by the drive's saturation"))
            self._status |= Status.DEMAND_SATURATED
        elif self._status & Status.DEMAND_SATURATED:
            self._status &= ~Status.DEMAND_SATURATED
        sd = self._sd
        x = sd.item(self._sid_pos)
        f = sd.item(self._sid_force)
        meas = self._meas
        meas.t = d.time
        meas.force[0] = f if self._force_ideal else self._sensors["force"].sample(f)
        meas.position[0] = x if self._pos_ideal else self._sensors["position"].sample(x)
        meas.status = self._status
        if self._check_limits and (abs(x) > self.pos_limit or abs(f) > self.force_limit or (
                self._sid_vel >= 0 and abs(sd[self._sid_vel]) > self.vel_limit)) or x != x:
            self._trip(x, f)
        if self._ticks & 255 == 0:
            self._check_warnings()

    def _apply_events(self) -> None:
        t = self.data.time
        while self._next_event < len(self.events_plan) and self.events_plan[self._next_event]["t_s"] <= t + 1e-12:
            e = self.events_plan[self._next_event]
            self._resolve(e["target"], "rig.events")(e["value"])
            self._events.append((t, "scenario", f"{e['target']} := {e['value']}"))
            self._next_event += 1
        self._next_event_t = (self.events_plan[self._next_event]["t_s"]
                              if self._next_event < len(self.events_plan) else math.inf)
        self._sensor_flags()

    def _clip_demand(self, u: float) -> float:
        t = self.data.time
        if u != u:  # NaN demand: hold the last valid one
            self._events.append((t, "fault", "NaN position demand replaced by the last valid one"))
            return self._demand
        if not self._status & Status.DEMAND_SATURATED:
            self._events.append((t, "limit", f"position demand {u:.6g} m clipped to +/-{self.pos_limit} m"))
        return max(-self.pos_limit, min(self.pos_limit, u))

    def _sensor_flags(self) -> None:
        self._force_ideal = self._sensors["force"].ideal
        self._pos_ideal = self._sensors["position"].ideal

    def _trip(self, x: float, f: float) -> None:
        flags = 0
        if abs(x) > self.pos_limit or x != x:
            flags |= Status.POSITION_LIMIT
        if abs(f) > self.force_limit:
            flags |= Status.FORCE_LIMIT
        if self._sid_vel >= 0 and abs(self.data.sensordata[self._sid_vel]) > self.vel_limit:
            flags |= Status.VELOCITY_LIMIT
        self._status = (self._status | flags) & ~Status.ENABLED
        self._meas.status = self._status
        self._tripped = (f"rig interlock at t = {self.data.time:.4f} s: {Status(flags)!r} "
                         f"(position {x:.6g} m, force {f:.6g} N); demand ramped to rest")
        self._events.append((self.data.time, "interlock", self._tripped))
        self._ramp_to_rest()

    def _ramp_to_rest(self, duration_s: float = 0.05) -> None:
        """Safe state: ramp the demand linearly from its last value to 0 over ``duration_s``."""
        n = max(1, int(duration_s / self.model.opt.timestep))
        u0 = self._demand
        for i in range(n):
            self.drive.step(self.data.time, u0 * (1 - (i + 1) / n))
            mujoco.mj_step(self.model, self.data)
        self._demand = 0.0

    def _check_warnings(self) -> None:
        for name, w in mujoco.mjtWarning.__members__.items():
            if name == "mjNWARNING":
                continue
            info = self.data.warning[int(w)]
            if info.number > 0:
                raise DriverError(f"MuJoCo warning {name} at t = {self.data.time:.4f} s "
                                  f"(info {info.lastinfo}): the simulation is not valid")

    def events(self):
        ev, self._events = self._events, []
        return ev

    def describe(self) -> dict:
        return {"driver": "SimRig", "model": self.cfg["model"], "mjcf": str(self.path),
                "physics_step_s": self.model.opt.timestep, "substeps": self.n_sub,
                "control_period_s": self.dt, "drive": self.drive.describe(),
                "limits": {"position_m": self.pos_limit, "force_n": self.force_limit,
                           "velocity_m_s": self.vel_limit}}

    def mjcf_files(self) -> dict[str, bytes]:
        return mjcf_files(self.path)

    # -- for tests and characterization --------------------------------------
    @property
    def demand(self) -> float:
        """The position demand applied in the last control period [m] (after clipping)."""
        return self._demand

    @property
    def true_position(self) -> float:
        """Noise-free stroke position [m] (simulation truth)."""
        return float(self.data.sensordata[self._sid_pos])

    @property
    def true_force(self) -> float:
        """Noise-free load-cell force [N] (simulation truth)."""
        return float(self.data.sensordata[self._sid_force])


def make_sim_rig(config: dict, seed: int | None = None) -> SimRig:
    """Build the simulated rig of a validated experiment configuration."""
    return SimRig(config["rig"], dt=config["run"]["dt"],
                  seed=config["run"]["seed"] if seed is None else seed)
