"""The hybrid-test loop: rig, controller, clock and log, and nothing else.

:func:`run_hybrid_test` runs one hybrid test described by a validated
configuration (rig_sim/config.py): the identification phase (unless P_gu is
given), a rest period with zero demand, then the adaptation phase. Each tick:
``read -> controller.step -> write -> log``. Headless it runs as fast as it
can; with ``realtime=True`` a :class:`rig.pacing.Pacer` holds absolute
deadlines. The rig is either the embedded :class:`rig.sim.rig.SimRig` or,
with ``hil="udp://HOST:PORT"``, the UDP hardware driver: the loop does not
know which.

Safety (whatever the supervisor does): host interlocks on |y_exp|, |lambda|,
|gap_rate| and on the energy the transfer system puts out (-E_in) stop the
test; so do a diverging gap, a rig interlock (:class:`SafetyStop`), a lost
connection and Ctrl-C. Each stop is logged as an event, the rig is
deactivated (its safe state) and the log is closed readable.
"""
from __future__ import annotations

import json
import math
import pathlib
import time
from dataclasses import dataclass, field

import numpy as np

from controller.hybrid import ADAPTATION, IDENTIFICATION, STOPPED, HybridController
from controller.supervisor import SupervisorParams
from controller.virtual import VirtualSubstructure
from testconfig.schema import dump_toml
from rig.driver import Command, DriverError, RigDriver, SafetyStop, Status

__all__ = ["RunResult", "build_controller", "make_rig", "tick_fields", "run_hybrid_test",
           "load_p_gu", "save_p_gu"]


@dataclass
class RunResult:
    """What a run did. Metrics are SI; see :func:`run_hybrid_test`."""

    name: str
    log_path: str | None
    stop_reason: str            # "completed", "diverged", "interlock", "safety", "interrupted", "error"
    message: str
    ticks: int
    t_end: float
    p_gu: list | None = None
    metrics: dict = field(default_factory=dict)

    @property
    def diverged(self) -> bool:
        return self.stop_reason == "diverged"


def supervisor_params(cfg: dict) -> SupervisorParams:
    s = cfg["supervisor"]
    return SupervisorParams(mu_init=cfg["adaptation"]["mu_init"], b_mu=s["b_mu"],
                            da_mu_down=s["da_mu_down"], da_gamma_up=s["da_gamma_up"],
                            da_gamma_down=s["da_gamma_down"], gamma_max=s["gamma_max"],
                            b_gamma=s["b_gamma"], p_lim=s["p_lim"])


def build_controller(cfg: dict) -> HybridController:
    """The controller of a validated configuration."""
    v = cfg["virtual"]
    dt = cfg["run"]["dt"]
    virtual = VirtualSubstructure(np.array(v["M"]), np.array(v["D"]), np.array(v["K"]),
                                  np.array(v["G"]), dt)
    pf = cfg["peak_filter"]
    return HybridController(
        virtual, omega0=2 * math.pi * cfg["excitation"]["frequency_hz"],
        f_ext_amp=cfg["excitation"]["amplitude_n"], dt=dt, supervisor=supervisor_params(cfg),
        supervised=cfg["supervisor"]["enabled"], n_harmonics=cfg["adaptation"]["n_harmonics"],
        peak_q=pf["q"] if pf["enabled"] else None, gap_rate_cutoff_hz=cfg["gap_rate"]["cutoff_hz"],
        ramp_s=cfg["excitation"]["ramp_s"], hold_after_glitch_s=cfg["adaptation"]["hold_after_glitch_s"],
        hold_share_max=cfg["adaptation"]["hold_share_max"])


def make_rig(cfg: dict, hil: str | None = None) -> RigDriver:
    """The embedded simulated rig, or the hardware driver at ``hil`` (``udp://HOST:PORT``)."""
    if hil:
        from rig.hil.udp import UdpRigDriver
        # the target refuses a session whose control period differs from the configuration's
        return UdpRigDriver(hil, dt=cfg["run"]["dt"])
    from rig.sim.rig import make_sim_rig
    return make_sim_rig(cfg)


def tick_fields(n_dof: int, n_iface: int, n_theta: int):
    """The fields of the ``/hybrid/tick`` channel, in record order (docs/logging.md)."""
    from runlog import hybrid_tick_fields
    return hybrid_tick_fields(n_iface=n_iface, n_vir=n_dof, n_omega=n_theta // (2 * n_iface))


def save_p_gu(path: str | pathlib.Path, p_gu: np.ndarray, meta: dict) -> None:
    """Write P_gu with its context as JSON."""
    pathlib.Path(path).write_text(json.dumps({"p_gu": np.asarray(p_gu).tolist(), **meta}, indent=1))


def load_p_gu(path: str | pathlib.Path) -> np.ndarray:
    """P_gu from a JSON file written by :func:`save_p_gu` or from an earlier run's MCAP log."""
    p = pathlib.Path(path)
    if not p.is_file():
        raise ValueError(f"identification.file: no such file '{path}'")
    if p.suffix == ".mcap":
        from runlog import read_json_channel
        msgs = read_json_channel(p, "/identification")
        if not msgs:
            raise ValueError(f"identification.file: '{path}' has no /identification message")
        return np.asarray(msgs[-1][1]["p_gu"], dtype=float)
    try:
        return np.asarray(json.loads(p.read_text())["p_gu"], dtype=float)
    except (KeyError, json.JSONDecodeError) as e:
        raise ValueError(f"identification.file: '{path}' is not a P_gu JSON file ({e})") from None


class _Stop(Exception):
    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason, self.message = reason, message


def run_hybrid_test(cfg: dict, out_dir: str | pathlib.Path | None = None, *, p_gu=None,
                    hil: str | None = None, realtime: bool = False, log: bool | None = None,
                    progress=None, rig: RigDriver | None = None, identify_only: bool = False,
                    meta: dict | None = None) -> RunResult:
    """Run one hybrid test.

    Parameters
    ----------
    cfg : dict
        Validated configuration.
    out_dir : directory of the MCAP log ``<run.name>.mcap`` (None: no log).
    p_gu : P_gu to use; None: by ``identification.source``.
    hil : ``udp://HOST:PORT`` of a hardware target (or ``rig serve``); None: embedded rig.
    realtime : pace ticks at ``run.dt`` against the wall clock.
    progress : callable(fraction, text) or None.
    identify_only : stop after the identification phase.
    meta : extra entries of the log's ``run`` metadata (e.g. ``y_amp_ref`` for ``rig log summary``).

    Returns
    -------
    RunResult
        ``metrics`` holds ``peak_gap``, ``final_gap`` (amplitude over the last
        excitation periods, m), ``final_mu``, ``min_nu``, ``min_power_in``,
        ``energy_out`` (J, -min E_in), ``violations`` and the pacing figures.
    """
    dt = cfg["run"]["dt"]
    name = cfg["run"]["name"]
    controller = build_controller(cfg)
    ident = cfg["identification"]
    if p_gu is None:
        if ident["source"] == "config":
            p_gu = np.asarray(ident["p_gu"], dtype=float)
        elif ident["source"] == "file":
            p_gu = load_p_gu(ident["file"])
    if p_gu is not None:
        p_gu = np.asarray(p_gu, dtype=float)
        n_theta = controller.basis.n_theta
        if p_gu.shape != (n_theta, n_theta):
            raise ValueError(f"identification: P_gu must be {n_theta}x{n_theta}, got shape {p_gu.shape}")
    rig = rig if rig is not None else make_rig(cfg, hil)
    want_log = cfg["log"]["enabled"] if log is None else log
    logger = None
    log_path = None
    n_theta = controller.basis.n_theta
    n_iface = controller.n_iface
    if out_dir is not None and want_log:
        from runlog import McapLogger
        out_dir = pathlib.Path(out_dir)
        out_dir.mkdir(parents=True, exist_ok=True)
        log_path = out_dir / f"{name}.mcap"
        attachments = {}
        if hasattr(rig, "mjcf_files"):
            attachments = {f"mjcf/{k}": v for k, v in rig.mjcf_files().items()}
        logger = McapLogger(log_path, tick_fields(controller.virtual.n_dof, n_iface, n_theta),
                            config_toml=dump_toml(cfg), attachments=attachments,
                            metadata={"run": {"name": name, "hil": hil or "", "realtime": str(realtime),
                                              "rig": json.dumps(rig.describe()),
                                              **{k: str(v) for k, v in (meta or {}).items()}}})
    pacer = None
    if realtime and hil is None:    # with --hil the target is the clock master: read() waits for it
        from rig.pacing import Pacer
        rt = cfg["realtime"]
        pacer = Pacer(1.0 / dt, spin_s=rt["spin_s"], max_consecutive_overruns=rt["max_consecutive_overruns"])
    safety = cfg["safety"]
    div = cfg["run"]["divergence_gap_m"]
    result = RunResult(name, str(log_path) if log_path else None, "completed", "", 0, 0.0)
    stats = {"peak_gap": 0.0, "min_nu": 1.0, "min_power_in": math.inf, "min_energy_in": 0.0,
             "violations": 0}
    period_ticks = max(1, int(round(2 * math.pi / controller.omega0 / dt)))
    tail = np.zeros((0,))
    try:
        try:
            rig.configure()
            if abs(rig.dt - dt) > 1e-12 * dt:
                raise DriverError(f"the rig runs at dt = {rig.dt} s, the configuration asks run.dt = {dt} s")
            rig.activate()
            cmd = Command(position_demand=np.zeros(n_iface))
            if logger:
                logger.event(0.0, "start", f"run '{name}' on {rig.describe().get('driver')}")
            phases = []
            if p_gu is None:
                n_id = controller.start_identification(ident["amplitude_m"], ident["settle_s"],
                                                       ident["record_s"]).n_ticks
                phases.append((IDENTIFICATION, n_id))
            if not identify_only:
                phases.append((ADAPTATION, int(round(cfg["run"]["duration_s"] / dt))))
            total = sum(n for _, n in phases)
            done = 0
            for phase, n_ticks in phases:
                if phase == ADAPTATION:
                    if p_gu is None:      # identified just now
                        p_gu = _identified(controller, logger, rig.read().t)
                        _rest(rig, cmd, controller, logger, 1.0, pacer)
                    result.p_gu = p_gu.tolist()
                    controller.start_adaptation(p_gu)
                    if logger:
                        logger.event(rig.read().t, "phase", "adaptation")
                elif logger:
                    logger.event(rig.read().t, "phase", "identification")
                tail = _run_phase(rig, cmd, controller, logger, pacer, n_ticks, stats, safety, div,
                                  progress, done, total, period_ticks)
                done += n_ticks
            if identify_only and p_gu is None:
                p_gu = _identified(controller, logger, rig.read().t)
                result.p_gu = p_gu.tolist()
        except _Stop as s:
            result.stop_reason, result.message = s.reason, s.message
        except SafetyStop as e:
            result.stop_reason, result.message = "interlock", str(e)
        except KeyboardInterrupt:
            result.stop_reason, result.message = "interrupted", "Ctrl-C: stopped safely"
        except DriverError as e:
            result.stop_reason, result.message = "error", str(e)
        finally:
            for t, kind, msg in _drain(rig):
                if logger:
                    logger.event(t, kind, msg)
            try:
                rig.close()                           # deactivate = the rig's safe state
            except Exception as e:                    # a lost target cannot be told
                result.message += f"; closing the rig failed: {e}"
    finally:
        result.ticks = controller.k
        result.t_end = float(getattr(rig.read(), "t", 0.0)) if rig.state.value != "unconfigured" else 0.0
        result.metrics = _metrics(stats, controller, tail, period_ticks)
        if pacer is not None:
            result.metrics["pacing"] = pacer.stats()
        if logger:
            if result.stop_reason != "completed":
                logger.event(result.t_end, result.stop_reason, result.message)
            logger.message("/summary", result.t_end, {"stop_reason": result.stop_reason,
                                                      "message": result.message, **_jsonable(result.metrics)})
            logger.close()
    return result


def _identified(controller, logger, t: float) -> np.ndarray:
    """P_gu fitted from the identification phase; logged on /identification with H_u and the fit quality."""
    p_gu, H = controller.identifier.result()
    if logger:
        logger.message("/identification", t, {
            "p_gu": p_gu.tolist(), "H_re": H.real.tolist(), "H_im": H.imag.tolist(),
            "omegas_rad_s": controller.omegas.tolist(), "quality": controller.identifier.quality()})
    return p_gu


def _drain(rig):
    try:
        return rig.events()
    except Exception:
        return []


def _rest(rig, cmd, controller, logger, duration_s, pacer) -> None:
    """Hold zero demand for ``duration_s`` so the rig settles between the phases."""
    n = int(round(duration_s / controller.dt))
    cmd.position_demand[:] = 0.0
    for _ in range(n):
        if pacer is not None:
            pacer.wait()
        m = rig.read()
        rig.write(cmd)
        if logger:
            z = (0.0,) * controller.virtual.n_dof
            zi = (0.0,) * controller.n_iface
            logger.record(m.t, float(STOPPED), *z, *zi, *m.position, *zi, *zi, *m.force, *zi, *zi,
                          0.0, 0.0, 0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 0.0,
                          *((0.0,) * controller.basis.n_theta), float(m.status), 0.0, 0.0)
        if pacer is not None:
            pacer.mark_done()


def _run_phase(rig, cmd, ctrl, logger, pacer, n_ticks, stats, safety, div, progress, done, total,
               period_ticks):
    """The hot loop of one phase. Returns the gap of the last excitation periods."""
    read, write, step = rig.read, rig.write, ctrl.step
    record = logger.record if logger else None
    sup = ctrl.supervisor
    demand = cmd.position_demand
    n_iface = ctrl.n_iface
    n_tail = 4 * period_ticks
    tail = np.zeros((min(n_tail, n_ticks), n_iface))
    tail_start = n_ticks - tail.shape[0]
    pos_lim, f_lim, v_lim = safety["position_m"], safety["force_n"], safety["velocity_m_s"]
    e_lim = -safety["energy_out_j"]
    check_safety = any(math.isfinite(x) for x in (pos_lim, f_lim, v_lim)) or math.isfinite(e_lim)
    peak_gap, min_nu, min_p, min_e, viol = (stats["peak_gap"], stats["min_nu"], stats["min_power_in"],
                                            stats["min_energy_in"], stats["violations"])
    report_every = max(1, n_ticks // 200)
    lateness = compute = 0.0
    perf = time.perf_counter
    t_phase = perf()
    i = -1
    siso = ctrl.siso
    ctrl.use_scalar(siso)
    dt = ctrl.dt
    t_prev = math.inf
    step1, row = ctrl.step_siso, ctrl.row
    phase_f = float(ctrl.phase)
    stale_flag = int(Status.STALE)
    held_flag = int(Status.DEMAND_HELD)
    n_stale = n_held_demand = 0
    try:
        while ctrl.k < n_ticks:                # ticks of the rig's clock, missed ones included
            i += 1
            if pacer is not None:
                timing = pacer.wait()
                lateness = timing.lateness_s
                if timing.skipped and logger:     # every skip-ahead is on record
                    logger.event(rig.read().t, "overrun", f"tick {lateness * 1e6:.0f} us late: "
                                 f"{timing.skipped} deadline(s) skipped, no catch-up burst",
                                 skipped=timing.skipped, lateness_s=lateness)
            t0 = perf()
            m = read()
            if m.status & stale_flag:          # HIL: no new sample in time; hold the demand
                write(cmd)
                n_stale += 1
                continue
            if m.t - t_prev > 1.5 * dt:        # the rig's clock ran ahead (HIL: samples missed)
                missed = int(round((m.t - t_prev) / dt)) - 1
                ctrl.skip(min(missed, n_ticks - 1 - ctrl.k), m.force)
                if logger:
                    held = ctrl.hold_ticks if ctrl.phase == ADAPTATION else 0
                    logger.event(m.t, "skip", f"{missed} rig sample(s) without a measurement: virtual "
                                 "substructure advanced with the last force held"
                                 + (f"; adaptation held for {held} tick(s)" if held else ""),
                                 missed=missed, hold_ticks=held)
            t_prev = m.t
            if m.status & held_flag:           # HIL: the target held its demand (our command was late)
                ctrl.hold_adaptation()
                n_held_demand += 1
            if siso:
                demand[0] = step1(m.position.item(0), m.force.item(0))
                write(cmd)
                compute = perf() - t0
                gap = ctrl.gap
                g0 = abs(gap)
            else:
                demand[:] = step(m.position, m.force)
                write(cmd)
                compute = perf() - t0
                gap = ctrl.gap
                g0 = float(np.max(np.abs(gap)))
            if g0 > peak_gap:
                peak_gap = g0
                if not g0 <= div:   # also catches NaN
                    raise _Stop("diverged", f"|gap| = {g0:.4g} m exceeds run.divergence_gap_m = {div} m "
                                            f"at t = {m.t:.4f} s: diverged, stopped")
            elif g0 != g0:
                raise _Stop("diverged", f"gap is NaN at t = {m.t:.4f} s: stopped")
            p = ctrl.p_in
            if p < min_p:
                min_p = p
            if ctrl.e_in < min_e:
                min_e = ctrl.e_in
            if ctrl.nu < min_nu:
                min_nu = ctrl.nu
            if sup.violated:
                viol += 1
            if ctrl.k > tail_start:
                tail[ctrl.k - 1 - tail_start] = gap
            if check_safety:
                _interlocks(m, ctrl, pos_lim, f_lim, v_lim, e_lim)
            if record is not None:
                record(m.t, phase_f, *row(), float(m.status), lateness, compute)
            if pacer is not None:
                pacer.mark_done()
            if i % report_every == 0:
                for ev in rig.events():
                    if logger:
                        logger.event(*ev)
                if progress is not None:
                    progress((done + i) / total, f"t = {m.t:7.2f} s")
    finally:
        stats.update(peak_gap=peak_gap, min_nu=min_nu, min_power_in=min_p, min_energy_in=min_e,
                     violations=viol)
        stats["loop_s"] = stats.get("loop_s", 0.0) + perf() - t_phase
        stats["loop_ticks"] = stats.get("loop_ticks", 0) + i + 1
        stats["stale_ticks"] = stats.get("stale_ticks", 0) + n_stale
        stats["demand_held_ticks"] = stats.get("demand_held_ticks", 0) + n_held_demand
    return tail


def _interlocks(m, ctrl, pos_lim, f_lim, v_lim, e_lim) -> None:
    if np.any(np.abs(m.position) > pos_lim):
        raise _Stop("safety", f"host interlock: |y_exp| = {np.max(np.abs(m.position)):.4g} m > "
                              f"safety.position_m = {pos_lim} m at t = {m.t:.4f} s")
    if np.any(np.abs(m.force) > f_lim):
        raise _Stop("safety", f"host interlock: |force| = {np.max(np.abs(m.force)):.4g} N > "
                              f"safety.force_n = {f_lim} N at t = {m.t:.4f} s")
    if np.any(np.abs(ctrl.gap_rate) > v_lim):
        raise _Stop("safety", f"host interlock: |gap_rate| = {np.max(np.abs(ctrl.gap_rate)):.4g} m/s > "
                              f"safety.velocity_m_s = {v_lim} m/s at t = {m.t:.4f} s")
    if ctrl.e_in < e_lim:
        raise _Stop("safety", f"host interlock: energy put out by the transfer system {-ctrl.e_in:.4g} J > "
                              f"safety.energy_out_j = {-e_lim} J at t = {m.t:.4f} s")


def _metrics(stats, ctrl, tail, period_ticks) -> dict:
    final = float(np.max(np.abs(tail))) if tail.size else math.nan
    return {
        "peak_gap": stats["peak_gap"],
        "final_gap": final,
        "final_mu": ctrl.mu,
        "min_nu": stats["min_nu"],
        "min_power_in": stats["min_power_in"] if math.isfinite(stats["min_power_in"]) else None,
        "energy_out": -stats["min_energy_in"],
        "energy_in_final": ctrl.e_in,
        "violations": stats["violations"],
        "final_a_mu": ctrl.supervisor.a_mu,
        "held_ticks": ctrl.supervisor.held_ticks,
        "held_violations": ctrl.supervisor.held_violations,
        "holds_cut": ctrl.supervisor.holds_cut,
        "loop_us_per_tick": 1e6 * stats.get("loop_s", 0.0) / max(1, stats.get("loop_ticks", 0)),
        "stale_ticks": stats.get("stale_ticks", 0),
        "demand_held_ticks": stats.get("demand_held_ticks", 0),
    }


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, (np.floating, np.integer)):
        return obj.item()
    return obj
