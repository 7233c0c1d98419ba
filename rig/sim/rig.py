"""The embedded simulated rig: an MJCF model, its drive and its sensors behind :class:`RigDriver`.

One control period ``dt`` is ``n_sub`` physics steps of the model's own
``opt.timestep``; a ``dt`` that is not an integer multiple of it is an error
naming both numbers (dm_control's rule). The drive (:mod:`rig.sim.drives`)
runs before every physics step. The load cell (force sensor ``load_cell``,
component along the stroke) and the encoder (``encoder``) pass through the
sensor models of :mod:`rig.sim.sensors` once per control period.

Safety: the position demand is clipped to ``rig.limits.position_m`` (the rig
never moves beyond its limits by command); a true position, force or rod
velocity beyond the limits (:func:`rig.limits.limit_flags`) trips an
interlock: the demand ramps to the rest position, the event is reported and
:class:`SafetyStop` is raised.

Scenario events (``[[rig.events]]``, :mod:`rig.sim.events`) change named
parameters at given times.
"""
from __future__ import annotations

import dataclasses
import pathlib
import re
import weakref

import mujoco
import numpy as np

from models_mjcf import model_path
from rig.driver import Command, DriverError, Measurement, RigDriver, SafetyStop, Status
from rig.limits import Limits, limit_flags_py
from rig.sim.profiler import hold_off as hold_profiler_off, release as release_profiler
from rig.sim.drives import make_drive
from rig.sim.events import ScenarioPlan, scenario_setter
from rig.sim.sensors import SensorModel
from testconfig.schema import RigConfig

__all__ = ["SimRig", "make_sim_rig", "mjcf_files", "WARNING_PHASE"]

#: MuJoCo's warnings are checked every 256 steps, at the step count = this mod 256: half a block
#: away from the sensors' noise draws (every NOISE_BLOCK = 256 samples, from 0), so that the two
#: never fall in one 10 kHz period
WARNING_PHASE = 128


def mjcf_files(path: str | pathlib.Path) -> dict[str, bytes]:
    """The MJCF file and the files it includes (one level deep is all our models use)."""
    path = pathlib.Path(path)
    out = {path.name: path.read_bytes()}
    for inc in re.findall(rb'<include\s+file="([^"]+)"', out[path.name]):
        p = path.parent / inc.decode()
        if p.exists():
            out[p.name] = p.read_bytes()
    return out


def load_model(name: str) -> tuple[pathlib.Path, mujoco.MjModel]:
    """Path and compiled model of assembly ``name`` (or an MJCF path); ``ValueError`` naming the file."""
    try:
        path = model_path(name)
    except ValueError as e:
        raise ValueError(f"rig.model: {e}") from None
    try:
        return path, mujoco.MjModel.from_xml_path(str(path))
    except Exception as e:          # noqa: BLE001 - MuJoCo's own parse/compile message, on one line
        raise ValueError(f"rig.model: '{name}' ({path}) does not load: {' '.join(str(e).split())}") from None


class SimRig(RigDriver):
    """The simulated physical side.

    Parameters
    ----------
    rig : RigConfig
        The ``[rig]`` table of the configuration (:class:`testconfig.schema.RigConfig`).
    dt : float
        Control period [s], an integer multiple of the model's physics step.
    seed : int
        Seed of the sensor noise.
    """

    n_iface = 1

    def __init__(self, rig: RigConfig, dt: float, seed: int = 0):
        super().__init__()
        self.cfg = rig
        self.dt = float(dt)
        self.seed = int(seed)
        self.path, self.model = load_model(rig.model)
        self.data = mujoco.MjData(self.model)
        h = self.model.opt.timestep
        n_sub = self.dt / h
        if abs(n_sub - round(n_sub)) > 1e-6 or round(n_sub) < 1:
            raise ValueError(f"run.dt = {self.dt} s is not an integer multiple of the physics step "
                             f"{h} s of model '{rig.model}'")
        self.n_sub = int(round(n_sub))
        self._sid_force = self._sensor_adr("load_cell")
        self._sid_pos = self._sensor_adr("encoder")
        self._sid_vel = self._sensor_adr("rod_velocity", required=False)
        self.drive = make_drive(rig.drive, rig.drive_params)
        self.drive.bind(self.model, self.data)
        lim = rig.limits
        self.limits = Limits.symmetric(lim.position_m, lim.force_n, lim.velocity_m_s)
        self.pos_limit = lim.position_m
        self.scenario = ScenarioPlan(rig.events, self._resolve)   # every target resolved now, not mid-run
        self._profiler_held = None                    # while active: the finalizer that releases the profiler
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
            raise ValueError(f"rig.model: '{self.cfg.model}' has no sensor '{name}' (sensors: {names})")
        return int(self.model.sensor_adr[sid])

    def _resolve(self, target: str, where: str):
        """A setter for a scenario target, or ValueError naming it (:func:`rig.sim.events.scenario_setter`)."""
        return scenario_setter(self.model, self.data, self.drive, self._set_sensor, target, where)

    def _set_sensor(self, which: str, param: str, value: float) -> None:
        s = self._sensors[which]
        if param == "delay_s":
            s.set_delay(value)
        else:
            self._sensors[which] = SensorModel(dataclasses.replace(s.params, **{param: value}), self.dt, s.rng)
        self._sensor_flags()

    def _reset_state(self) -> None:
        mujoco.mj_resetData(self.model, self.data)
        mujoco.mj_forward(self.model, self.data)
        self.drive.reset()
        rng = np.random.default_rng(self.seed)
        s = self.cfg.sensors
        self._sensors = {
            "force": SensorModel(s.force, self.dt, np.random.default_rng(rng.integers(2**63))),
            "position": SensorModel(s.position, self.dt, np.random.default_rng(rng.integers(2**63))),
        }
        sd = self.data.sensordata
        self._sensors["force"].reset(float(sd[self._sid_force]))
        self._sensors["position"].reset(float(sd[self._sid_pos]))
        self._demand = 0.0
        self._status = 0
        self._tripped = ""
        self.scenario.reset()
        self._ticks = 0
        self._sd = self.data.sensordata
        self._drive_step = self.drive.step
        self._drive_sat = hasattr(self.drive, "saturated")
        self._check_limits = self.limits.finite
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
        hold_profiler_off()          # MuJoCo's profiler took half of each step (rig.sim.profiler)
        self._profiler_held = weakref.finalize(self, release_profiler)   # a rig dropped active lets go too

    def _on_deactivate(self) -> None:
        held, self._profiler_held = self._profiler_held, None
        held()                       # profiler.release(), once
        self._status &= ~Status.ENABLED
        self._meas.status = self._status

    def read(self) -> Measurement:
        return self._meas

    def write(self, command: Command) -> None:
        if self._tripped:
            raise SafetyStop(self._tripped, self._status)
        d, m = self.data, self.model
        if d.time + 1e-12 >= self.scenario.next_t:
            self._events += self.scenario.apply_due(d.time)
            self._sensor_flags()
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
        if self._check_limits:
            L = self.limits
            v = sd.item(self._sid_vel) if self._sid_vel >= 0 else 0.0
            flags = limit_flags_py(x, f, v, L.position_min, L.position_max, L.force_max, L.velocity_max)
            if flags:
                self._trip(flags, x, f)
        elif x != x:
            self._trip(int(Status.POSITION_LIMIT), x, f)
        if self._ticks & 255 == WARNING_PHASE:
            self._check_warnings()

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

    def _trip(self, flags: int, x: float, f: float) -> None:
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
        if not any(self.data.warning.number.tolist()):   # 1 us (with ndarray.any 4 us; the loop below 25)
            return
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
        lim = self.cfg.limits
        return {"driver": "SimRig", "model": self.cfg.model, "mjcf": str(self.path),
                "physics_step_s": self.model.opt.timestep, "substeps": self.n_sub,
                "control_period_s": self.dt, "drive": self.drive.describe(),
                "limits": {"position_m": lim.position_m, "force_n": lim.force_n,
                           "velocity_m_s": lim.velocity_m_s}}

    def attachments(self) -> dict[str, bytes]:
        """The MJCF files of the model, for the log."""
        return {f"mjcf/{k}": v for k, v in mjcf_files(self.path).items()}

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


def make_sim_rig(config, seed: int | None = None) -> SimRig:
    """The simulated rig of a test configuration (:class:`testconfig.schema.TestConfig`)."""
    return SimRig(config.rig, dt=config.run.dt, seed=config.run.seed if seed is None else seed)
