"""The physical rig's drive: cascaded position / velocity / current control of the linear motor.

Paper, section 5: "The actuator is controlled using a cascaded control
scheme acting with a proportional term on the position demand, and with a
proportional and integral term on the velocity demand. [...] a friction
compensation scheme (as described in [15]) is implemented which acts on the
input to the current control loop. The actuator operates with a position
saturation at 2.5e-2 m around the initial position."

What this module adds where the paper is silent (datasheet class of a
Copley ST2508S on a Copley servo drive; see docs/rig.md and
models_mjcf/linear_rig/README.md):

* an incremental encoder quantizing the stroke to ``encoder_resolution_m``;
  velocity = backward difference of the counts, first-order low pass;
* the position P and velocity PI loops run at ``loop_hz`` (10 kHz), decimated
  from :meth:`CascadedDrive.step`, which :class:`rig.sim.rig.SimRig` calls
  before every physics step;
* the current loop runs every physics step (20 kHz with the linear_rig
  model): a PI on the measured coil current (the ``motor`` dcmotor's
  activation) commanding the terminal voltage, plus back-EMF feedforward,
  clamped to the bus voltage with conditional-integration anti-windup;
* friction compensation, model-based feedforward in the manner of the
  paper's ref. [15]: ``friction_comp_n * sat(v_ref / friction_comp_band_m_s)``
  newtons (Coulomb estimate times the sign of the velocity reference, linear
  in a small band around zero so that it does not chatter) added to the force
  demand, i.e. ``/ kf`` amperes on the current-loop input;
* limits: demand clipped to ``center_m +/- stroke_limit_m`` (the flag
  :attr:`CascadedDrive.saturated` tells it happened at the last step),
  velocity reference clipped to ``velocity_limit_m_s``, force demand to
  ``force_limit_n``, current demand to ``current_limit_a``, voltage to
  ``bus_voltage_v``.

All parameters are SI; the velocity-loop gains are in force units
(N per m/s and N per m), converted to current through the drive's force
constant ``kf_n_per_a``.
"""
from __future__ import annotations

import dataclasses
import math

import mujoco

from rig.sim.drives.base import Drive
from testconfig.schema import CascadedDriveParams   # every parameter with its unit and range

__all__ = ["CascadedDrive"]

_SOURCES = ("reference", "measured", "off")


class CascadedDrive(Drive):
    """Cascaded P (position) / PI (velocity) / PI (current) drive of a dcmotor actuator.

    Parameters
    ----------
    params : CascadedDriveParams, optional
        The drive's parameters (SI; :class:`testconfig.schema.CascadedDriveParams`
        lists each with its unit, default and range).
    **values
        Parameters by name, instead of or on top of ``params``. Unknown names
        raise ``TypeError``, impossible values ``ConfigError`` (a ValueError).

    Notes
    -----
    With the defaults on models_mjcf/linear_rig (springs attached) the
    demand -> position response has a -3 dB bandwidth of about 40 Hz at
    1 mm amplitude (``rig characterize`` measures it).
    """

    tunable = ("kp_pos", "kp_vel", "ki_vel", "vel_ff", "vel_filter_hz", "friction_comp_n",
               "friction_comp_band_m_s", "encoder_resolution_m", "force_limit_n",
               "velocity_limit_m_s", "kf_n_per_a")

    def __init__(self, params: CascadedDriveParams | None = None, **values):
        if params is None:
            params = CascadedDriveParams(**values)      # unknown names: TypeError; bad values: ConfigError
        elif values:
            params = dataclasses.replace(params, **values)
        self._use(params)
        self.saturated = False
        self.model = self.data = None

    def _use(self, params: CascadedDriveParams) -> None:
        self.params = params
        for f in dataclasses.fields(params):
            setattr(self, f.name, getattr(params, f.name))

    # -- configuration -------------------------------------------------------
    def set_param(self, name: str, value: float) -> None:
        """Change a tunable parameter (scenario events); takes effect at the next loop tick."""
        if name not in self.tunable:
            raise ValueError(f"drive CascadedDrive has no tunable parameter '{name}' "
                             f"(tunable: {list(self.tunable)})")
        self._use(dataclasses.replace(self.params, **{name: value}))   # checked like the configuration
        if self.model is not None:
            self._derive()

    def bind(self, model: mujoco.MjModel, data: mujoco.MjData) -> None:
        """Look up the motor actuator (its ctrl slot and coil-current activation) and the joint."""
        super().bind(model, data)
        aid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, self.actuator)
        if aid < 0:
            names = [model.actuator(i).name for i in range(model.nactuator)]
            raise ValueError(f"rig.drive_params.actuator: no actuator named '{self.actuator}' in the model "
                             f"(actuators: {names})")
        if model.actuator_dyntype[aid] != mujoco.mjtDyn.mjDYN_DCMOTOR or model.actuator_actnum[aid] < 1:
            raise ValueError(f"rig.drive_params.actuator: '{self.actuator}' must be a dcmotor with inductance "
                             "(the current loop reads the coil current from its activation)")
        if model.actuator_ctrlnum[aid] != 1:
            raise ValueError(f"rig.drive_params.actuator: '{self.actuator}' must take exactly one control "
                             f"(the terminal voltage), it takes {int(model.actuator_ctrlnum[aid])}")
        jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, self.joint)
        if jid < 0:
            names = [model.joint(i).name for i in range(model.njnt)]
            raise ValueError(f"rig.drive_params.joint: no joint named '{self.joint}' in the model (joints: {names})")
        self._ia = int(model.actuator_ctrladr[aid])
        self._iact = int(model.actuator_actadr[aid])   # first activation of a dcmotor = coil current
        self._iq = int(model.jnt_qposadr[jid])
        self._ctrl, self._act, self._qpos = data.ctrl, data.act, data.qpos
        h = float(model.opt.timestep)
        n = 1.0 / (self.loop_hz * h)
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(f"rig.drive_params.loop_hz = {self.loop_hz} Hz: its period {1 / self.loop_hz} s is not "
                             f"an integer multiple of the physics step {h} s")
        self._h = h
        self._n_dec = int(round(n))
        self._T = self._n_dec * h
        self._derive()
        self.reset()

    def _derive(self) -> None:
        """Precompute the per-tick constants from the parameters."""
        self._a_vel = 1.0 - math.exp(-2.0 * math.pi * self.vel_filter_hz * self._T)
        self._i_max_force = min(self.force_limit_n, self.current_limit_a * self.kf_n_per_a)
        self._fc_mode = _SOURCES.index(self.friction_comp_source)

    def reset(self) -> None:
        """Zero the integrators and filters; the encoder starts at the present position."""
        self._count = 0
        self._i_vel = 0.0        # velocity-loop integrator [N]
        self._i_cur = 0.0        # current-loop integrator [V]
        self._i_ref = 0.0        # current demand [A]
        self._v_f = 0.0          # filtered velocity estimate [m/s]
        self._v_ref = 0.0
        self._force_demand = 0.0
        self.saturated = False
        if self.data is not None:
            self._x_prev = self._encoder(self._qpos[self._iq])
            self._xd_prev = None
            self._ctrl[self._ia] = 0.0

    # -- the control law -----------------------------------------------------
    def _encoder(self, x: float) -> float:
        r = self.encoder_resolution_m
        return round(x / r) * r if r > 0 else float(x)

    def _outer(self, demand: float) -> None:
        """Position P and velocity PI at loop_hz: sets the current demand."""
        lo = self.center_m - self.stroke_limit_m
        hi = self.center_m + self.stroke_limit_m
        if demand > hi:
            demand, self.saturated = hi, True
        elif demand < lo:
            demand, self.saturated = lo, True
        elif demand != demand:          # NaN: hold the centre, flag it
            demand, self.saturated = self.center_m, True
        else:
            self.saturated = False
        T = self._T
        x = self._encoder(self._qpos[self._iq])
        v_f = self._v_f + self._a_vel * ((x - self._x_prev) / T - self._v_f)
        self._v_f, self._x_prev = v_f, x
        v_ref = self.kp_pos * (demand - x)
        if self.vel_ff > 0.0 and self._xd_prev is not None:
            v_ref += self.vel_ff * (demand - self._xd_prev) / T
        self._xd_prev = demand
        vmax = self.velocity_limit_m_s
        v_ref = vmax if v_ref > vmax else (-vmax if v_ref < -vmax else v_ref)
        self._v_ref = v_ref
        e = v_ref - v_f
        fmax = self._i_max_force
        f = self.kp_vel * e + self._i_vel
        # conditional integration: do not wind up into the force limit
        if not ((f >= fmax and e > 0.0) or (f <= -fmax and e < 0.0)):
            self._i_vel += self.ki_vel * e * T
        mode = self._fc_mode
        if mode != 2 and self.friction_comp_n > 0.0:
            s = (v_ref if mode == 0 else v_f) / self.friction_comp_band_m_s
            f += self.friction_comp_n * (1.0 if s > 1.0 else (-1.0 if s < -1.0 else s))
        f = fmax if f > fmax else (-fmax if f < -fmax else f)
        self._force_demand = f
        self._i_ref = f / self.kf_n_per_a

    def step(self, t: float, demand: float) -> None:
        """One physics step: the outer loops every ``n_dec`` calls, the current loop every call."""
        if self._count == 0:
            self._outer(demand)
        self._count += 1
        if self._count >= self._n_dec:
            self._count = 0
        e = self._i_ref - self._act[self._iact]
        vbus = self.bus_voltage_v
        v = self.kp_cur * e + self._i_cur + self.ke_v_s_per_m * self._v_f
        if v > vbus:
            v = vbus
            if e < 0.0:
                self._i_cur += self.ki_cur * e * self._h
        elif v < -vbus:
            v = -vbus
            if e > 0.0:
                self._i_cur += self.ki_cur * e * self._h
        else:
            self._i_cur += self.ki_cur * e * self._h
        self._ctrl[self._ia] = v

    # -- introspection -------------------------------------------------------
    @property
    def current_demand(self) -> float:
        """Current demand of the current loop [A]."""
        return self._i_ref

    @property
    def force_demand(self) -> float:
        """Force demand of the velocity loop incl. friction compensation [N]."""
        return self._force_demand

    @property
    def velocity_estimate(self) -> float:
        """Filtered encoder velocity [m/s]."""
        return self._v_f

    def describe(self) -> dict:
        """All parameters, for the log."""
        out = {"drive": type(self).__name__}
        out.update(dataclasses.asdict(self.params))
        out["tunable"] = list(self.tunable)
        return out
