"""The simulated rig with its control period compiled: :class:`SimRig`'s interface, :mod:`rig.sim.kernel`'s step.

:class:`CompiledSimRig` is a :class:`~rig.sim.rig.SimRig` (the same model,
drive, sensors, scenario plan, limits and lifecycle, built the same way)
whose :meth:`write` runs :func:`rig.sim.kernel.step`. The kernel's arrays
are packed from the reference objects when the rig is configured or
activated, and the two are brought back in line around what stays in Python:
a scenario event (the reference applies it, the kernel takes the new
parameters), a sensor's next noise block (drawn from the sensor's own seeded
generator, as the reference draws it), and a trip (the reference's ramp to
rest). ``step_kernel`` exposes the compiled step to the runner's compiled
loop, which calls it without Python in between.
"""
from __future__ import annotations

import math

import mujoco
import numpy as np

from rig.driver import Command, Measurement, SafetyStop, Status
from rig.sim import kernel as K
from rig.sim.drives.cascaded import CascadedDrive
from rig.sim.rig import WARNING_PHASE, SimRig
from tickjit import compiled
from tickjit.views import KernelOwner, table_of

__all__ = ["CompiledSimRig"]


class CompiledSimRig(KernelOwner, SimRig):
    """A :class:`SimRig` whose control period is compiled (see the module docstring)."""

    def _reset_state(self) -> None:
        super()._reset_state()
        self._pack()

    # -- packing ---------------------------------------------------------------
    def _pack(self) -> None:
        """Build the kernel from the reference objects (constants and state)."""
        f = np.zeros(K.F_SIZE)
        i = np.zeros(K.I_SIZE, dtype=np.int64)
        s = np.zeros(K.S_SIZE)
        n = np.zeros(K.N_SIZE, dtype=np.int64)
        self.kernel = K.RigKernel(f=f, i=i, s=s, n=n, line_f=np.zeros(1), line_x=np.zeros(1),
                                  noise_f=np.zeros(self._sensors["force"]._noise_block),     # a sensor's block
                                  noise_x=np.zeros(self._sensors["position"]._noise_block), meas=np.zeros(2),
                                  ctrl=self.data.ctrl, act=self.data.act, qpos=self.data.qpos,
                                  sensordata=self.data.sensordata)
        self._pack_constants()
        self._pack_state()

    def _pack_constants(self) -> None:
        k, d = self.kernel, self.drive
        f, i = k.f, k.i
        f[K.F_H] = self.model.opt.timestep
        f[K.F_POS_LIM], f[K.F_FORCE_LIM], f[K.F_VEL_LIM] = self.pos_limit, self.limits.force_max, self.limits.velocity_max
        i[K.I_N_SUB] = self.n_sub
        i[K.I_IA] = d._ia
        if isinstance(d, CascadedDrive):
            i[K.I_DRIVE] = 1
            i[K.I_IACT], i[K.I_IQ], i[K.I_N_DEC], i[K.I_FC_MODE] = d._iact, d._iq, d._n_dec, d._fc_mode
            for key, value in ((K.F_CENTER, d.center_m), (K.F_STROKE, d.stroke_limit_m), (K.F_T, d._T),
                               (K.F_A_VEL, d._a_vel), (K.F_KP_POS, d.kp_pos), (K.F_VEL_FF, d.vel_ff),
                               (K.F_VMAX, d.velocity_limit_m_s), (K.F_KP_VEL, d.kp_vel), (K.F_KI_VEL, d.ki_vel),
                               (K.F_FMAX, d._i_max_force), (K.F_FC_N, d.friction_comp_n),
                               (K.F_FC_BAND, d.friction_comp_band_m_s), (K.F_KF, d.kf_n_per_a),
                               (K.F_VBUS, d.bus_voltage_v), (K.F_KP_CUR, d.kp_cur), (K.F_KI_CUR, d.ki_cur),
                               (K.F_KE, d.ke_v_s_per_m), (K.F_ENC_RES, d.encoder_resolution_m)):
                f[key] = value
        else:
            i[K.I_DRIVE] = 0
        i[K.I_SID_F], i[K.I_SID_X], i[K.I_SID_V] = self._sid_force, self._sid_pos, self._sid_vel
        i[K.I_CHECK] = self._check_limits
        i[K.I_MP], i[K.I_DP] = self.model._address, self.data._address
        self._pack_sensor_constants()

    def _pack_sensor_constants(self) -> None:
        f, i = self.kernel.f, self.kernel.i
        for which, (a, o, ns, r), ideal in (("force", (K.F_SF_ALPHA, K.F_SF_OFFSET, K.F_SF_NOISE, K.F_SF_RES), K.I_SF_IDEAL),
                                            ("position", (K.F_SX_ALPHA, K.F_SX_OFFSET, K.F_SX_NOISE, K.F_SX_RES),
                                             K.I_SX_IDEAL)):
            sm = self._sensors[which]
            f[a], f[o], f[ns], f[r] = sm._alpha, sm.params.offset, sm.params.noise_std, sm.params.resolution
            i[ideal] = sm.ideal

    def _pack_state(self) -> None:
        """The reference's state into the kernel (after configure, activate, an event)."""
        k, d = self.kernel, self.drive
        s, n = k.s, k.n
        s[K.S_DEMAND], s[K.S_TIME] = self._demand, self.data.time
        n[K.N_STATUS], n[K.N_TICKS] = self._status, self._ticks
        if isinstance(d, CascadedDrive):
            s[K.S_I_VEL], s[K.S_I_CUR], s[K.S_I_REF], s[K.S_V_F] = d._i_vel, d._i_cur, d._i_ref, d._v_f
            s[K.S_V_REF], s[K.S_FORCE_DEMAND], s[K.S_X_PREV] = d._v_ref, d._force_demand, d._x_prev
            n[K.N_XD_VALID] = d._xd_prev is not None
            s[K.S_XD_PREV] = d._xd_prev if d._xd_prev is not None else 0.0
            n[K.N_COUNT], n[K.N_SATURATED] = d._count, d.saturated
        self._pack_sensor_state()
        m = self._meas
        k.meas[0], k.meas[1] = m.position[0], m.force[0]

    def _pack_sensor_state(self) -> None:
        k = self.kernel
        lines = {}
        for which, y_at, head_at, ni_at, noise in (("force", K.S_SF_Y, K.N_SF_HEAD, K.N_SF_NI, k.noise_f),
                                                   ("position", K.S_SX_Y, K.N_SX_HEAD, K.N_SX_NI, k.noise_x)):
            sm = self._sensors[which]
            k.s[y_at], k.n[head_at] = sm._y, sm._head
            lines[which] = np.array(sm._line, dtype=float)
            m = sm._noise.size
            noise[:m] = sm._noise
            k.n[ni_at] = sm._ni if m else noise.size        # an empty block is a used-up one
        self.kernel = k._replace(line_f=lines["force"], line_x=lines["position"])

    def _to_reference(self) -> None:
        """The kernel's state back into the reference objects (before Python acts on them)."""
        k, d = self.kernel, self.drive
        s, n = k.s, k.n
        self._demand, self._status, self._ticks = float(s[K.S_DEMAND]), int(n[K.N_STATUS]), int(n[K.N_TICKS])
        if isinstance(d, CascadedDrive):
            d._i_vel, d._i_cur, d._i_ref, d._v_f = (float(s[j]) for j in (K.S_I_VEL, K.S_I_CUR, K.S_I_REF, K.S_V_F))
            d._v_ref, d._force_demand, d._x_prev = float(s[K.S_V_REF]), float(s[K.S_FORCE_DEMAND]), float(s[K.S_X_PREV])
            d._xd_prev = float(s[K.S_XD_PREV]) if n[K.N_XD_VALID] else None
            d._count, d.saturated = int(n[K.N_COUNT]), bool(n[K.N_SATURATED])
        for which, y_at, head_at, ni_at, noise, line in (
                ("force", K.S_SF_Y, K.N_SF_HEAD, K.N_SF_NI, k.noise_f, k.line_f),
                ("position", K.S_SX_Y, K.N_SX_HEAD, K.N_SX_NI, k.noise_x, k.line_x)):
            sm = self._sensors[which]
            sm._y, sm._head = float(s[y_at]), int(n[head_at])
            sm._line = line.tolist()
            if sm._noise.size:
                sm._ni = int(n[ni_at])

    def _refill(self, which: str) -> None:
        """The sensor's next noise block, drawn as SensorModel.sample draws it."""
        sm = self._sensors[which]
        sm._noise = sm.rng.standard_normal(sm._noise_block) * sm.params.noise_std
        sm._ni = 0
        k = self.kernel
        (k.noise_f if which == "force" else k.noise_x)[:] = sm._noise
        k.n[K.N_SF_NI if which == "force" else K.N_SX_NI] = 0

    # -- lifecycle -------------------------------------------------------------------
    def _on_activate(self) -> None:
        super()._on_activate()
        self._pack_state()

    def _on_deactivate(self) -> None:
        self._to_reference()
        super()._on_deactivate()
        self._pack_state()

    def warm_up(self) -> None:
        """Compile the step now, on scratch data of the rig's model; a numba failure is a JitError.

        ``mj_step`` takes the model as ``const``: a scratch ``MjData`` of it (and copies of the kernel's
        state) leave the rig where it is, without parsing the MJCF again, which each run paid.
        """
        d2 = mujoco.MjData(self.model)
        k = self.kernel
        i2 = k.i.copy()
        i2[K.I_MP], i2[K.I_DP] = self.model._address, d2._address
        k2 = K.RigKernel(k.f.copy(), i2, k.s.copy(), k.n.copy(), k.line_f.copy(), k.line_x.copy(), k.noise_f.copy(),
                         k.noise_x.copy(), k.meas.copy(), d2.ctrl, d2.act, d2.qpos, d2.sensordata)
        k2.n[K.N_SF_NI] = k2.n[K.N_SX_NI] = 0
        compiled("the simulated rig's step", K.step_table, table_of(k2), 0.0, True)

    # -- the hot path ---------------------------------------------------------------
    def write(self, command: Command) -> None:
        if self._tripped:
            raise SafetyStop(self._tripped, self._status)
        if self.kernel.s[K.S_TIME] + 1e-12 >= self.scenario.next_t:
            self.apply_due_events()
        u = command.position_demand.item(0)
        rc = K.step_table(self.kernel_table, u, command.enable)
        while rc & K.RC_NOISE:
            self.refill()
            rc = K.step_table(self.kernel_table, u, command.enable)
        self.after_steps(rc, 1)

    @property
    def tripped(self) -> bool:
        """Whether the rig went to its safe state (the next write raises :class:`SafetyStop`)."""
        return bool(self._tripped)

    def apply_due_events(self) -> None:
        """Apply the scenario events due now (the reference applies them; the kernel takes the result)."""
        self._to_reference()
        self._events += self.scenario.apply_due(float(self.kernel.s[K.S_TIME]))
        self._sensor_flags()
        self._pack_constants()
        self._pack_sensor_state()

    def refill(self) -> None:
        """The next noise block of every sensor that has used its block up."""
        k = self.kernel
        if k.n[K.N_SF_NI] >= k.noise_f.size and not k.i[K.I_SF_IDEAL] and k.f[K.F_SF_NOISE] > 0:
            self._refill("force")
        if k.n[K.N_SX_NI] >= k.noise_x.size and not k.i[K.I_SX_IDEAL] and k.f[K.F_SX_NOISE] > 0:
            self._refill("position")

    def after_steps(self, rc: int, steps: int) -> None:
        """After ``steps`` compiled steps, the last of which returned ``rc``: events, a trip, the measurement."""
        before = int(self.kernel.n[K.N_TICKS]) - steps
        n = int(self.kernel.n[K.N_TICKS]) - WARNING_PHASE
        self._after_step(rc, (n >> 8) != ((before - WARNING_PHASE) >> 8))

    def _after_step(self, rc: int, check_warnings: bool) -> None:
        """What a step reported, as the reference does it: events, a trip; the measurement."""
        k = self.kernel
        if rc & K.RC_NAN:
            self._events.append((float(k.s[K.S_EV_T]), "fault", "NaN position demand replaced by the last valid one"))
        if rc & K.RC_CLIP:
            self._events.append((float(k.s[K.S_EV_T]), "limit", f"position demand {k.s[K.S_EV_U]:.6g} m clipped to "
                                                                 f"+/-{self.pos_limit} m"))
        if rc & K.RC_DRIVE_SAT:
            self._events.append((float(k.s[K.S_TIME]), "limit", "position demand clipped by the drive's saturation"))
        meas = self._meas
        meas.t = float(k.s[K.S_TIME])
        meas.position[0] = k.meas[0]
        meas.force[0] = k.meas[1]
        meas.status = int(k.n[K.N_STATUS])
        self._status = meas.status
        if rc & K.RC_TRIP:
            self._to_reference()
            self._trip(int(k.n[K.N_TRIP]), float(k.s[K.S_X_TRUE]), float(k.s[K.S_F_TRUE]))
            self._pack_state()
        if check_warnings:            # as the reference, every 256 steps (here: once per 256 crossed)
            self._check_warnings()

    @property
    def demand(self) -> float:
        return float(self.kernel.s[K.S_DEMAND])

    @property
    def ticks(self) -> int:
        return int(self.kernel.n[K.N_TICKS])
