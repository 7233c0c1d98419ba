"""An identification run on a rig, simulated or over HIL, into a log ``rig calibrate`` reads.

:func:`run_excitation` drives the rig of a configuration (``rig.kind``:
the simulated rig, or a HIL target through
:class:`rig.hil.udp.UdpRigDriver`, via :func:`rig.make.make_driver`) with
one :class:`twin.signals.Signal` and logs every tick on ``/hybrid/tick``:
``t`` (the measurement's rig time), ``u`` (the demand written after it: the
signal at that rig time, so a host that misses samples of a HIL target still
plays the signal on the target's clock),
``y_exp``, ``force`` and the rig's ``status`` flags, with the configuration,
the MJCF and the signal's parameters as attachments and metadata. A HIL
target is the clock master (``read`` waits for its sample); the simulated
rig runs as fast as it can.

Safety: the signal is checked against the rig's limits before anything moves
(:func:`twin.signals.check_demand`); it starts and ends at rest. A host
interlock (``[safety]`` position or force) ramps the demand to the centre
over ``RAMP_S`` and stops; a rig that goes to its safe state on its own
(:class:`~rig.driver.SafetyStop`: an interlock, a lost HIL link) or fails
(:class:`~rig.driver.DriverError`), and Ctrl-C, end the run. In every case the
rig is deactivated and closed and the log is closed readable, with the reason
as its last event.

Timing: the garbage collector is off for the run, as in a real-time hybrid
test (:func:`runner.loop.run_hybrid_test`): a full collection of a large
process stops it for tens of milliseconds (70-90 ms for a test session of
200 000 objects on this project's VM), and a HIL target's samples do not
wait for it.
"""
from __future__ import annotations

import gc
import json
import math
import pathlib
import time
from dataclasses import dataclass

import numpy as np

from rig.driver import Command, DriverError, SafetyStop
from rig.make import make_driver
from runlog import Field, McapLogger
from testconfig import dump_toml
from twin.signals import Signal, check_demand

__all__ = ["ExciteResult", "run_excitation", "EXCITE_FIELDS", "RAMP_S"]

#: the fields of an identification log, in row order
EXCITE_FIELDS = (Field("t", 1, "s", "rig time of the measurement"),
                 Field("u", 1, "m", "position demand written after the measurement"),
                 Field("y_exp", 1, "m", "measured position"),
                 Field("force", 1, "N", "measured interface force (load cell)"),
                 Field("status", 1, "-", "rig status flags (rig.driver.Status)"))
#: the ramp to the centre after a host interlock [s]
RAMP_S = 0.2
_BLOCK = 1024


@dataclass
class ExciteResult:
    """What an identification run did."""

    path: str
    signal: str
    stop_reason: str          # "completed", "interlock", "safety", "error", "interrupted"
    message: str
    ticks: int
    wall_s: float


def run_excitation(cfg, sig: Signal, path: str | pathlib.Path, rig=None, progress=None) -> ExciteResult:
    """Drive ``cfg``'s rig (or ``rig``) with ``sig`` and log it to ``path``.

    Parameters
    ----------
    cfg : TestConfig
        The rig (``[rig]``, ``run.dt``, ``[safety]``); ``sig.dt`` must be ``run.dt``.
    sig : the demand.
    path : the MCAP file to write.
    rig : a rig driver to use instead of ``make_driver(cfg)`` (tests).
    progress : callable(fraction) or None.

    Raises
    ------
    ValueError
        Before anything moves: the signal is off the rig's limits or its clock.
    """
    dt = cfg.run.dt
    if abs(sig.dt - dt) > 1e-12 * dt:
        raise ValueError(f"run.dt = {dt} s, the signal is sampled every {sig.dt} s")
    check_demand(sig, cfg)
    rig = rig if rig is not None else make_driver(cfg)
    path = pathlib.Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    t_wall = time.perf_counter()
    logger = McapLogger(path, EXCITE_FIELDS, config_toml=dump_toml(cfg), attachments=rig.attachments(),
                        metadata={"run": {"name": path.stem, "kind": "excite", "signal": sig.name,
                                          "rig_kind": cfg.rig.kind, "rig_url": cfg.rig.url,
                                          "signal_params": json.dumps(sig.params)}},
                        schema_name="rtht_rig/msg/ExciteTick")
    rows = np.zeros((_BLOCK, len(EXCITE_FIELDS)))
    n_rows = 0
    reason, message = "completed", f"{sig.name}: {sig.duration_s:.2f} s"
    pos_lim, f_lim = cfg.safety.position_m, cfg.safety.force_n
    u_all = sig.demand
    cmd = Command(position_demand=np.zeros(1))
    t_last = 0.0
    n_logged = 0

    def row(m, u):
        nonlocal n_rows, t_last, n_logged
        rows[n_rows] = (m.t, u, float(m.position[0]), float(m.force[0]), float(m.status))
        t_last = m.t
        n_rows += 1
        n_logged += 1
        if n_rows == _BLOCK:
            n_rows = _flush(logger, rows, n_rows)

    def event(t, kind, text, **data):
        nonlocal n_rows
        n_rows = _flush(logger, rows, n_rows)      # the file stays in time order
        logger.event(t, kind, text, **data)

    gc_was_on = gc.isenabled()
    gc.disable()        # a HIL target does not wait: no collection of this process's heap during the run
    try:
        try:
            rig.configure()
            if abs(rig.dt - dt) > 1e-9 * dt:
                raise DriverError(f"the rig runs at dt = {rig.dt} s, the configuration asks run.dt = {dt} s")
            rig.activate()
            event(rig.read().t, "start", f"{sig.name} on {rig.describe().get('driver')}", **sig.params)
            n = u_all.size
            every = max(1, n // 100)
            t0 = None
            ticks = 0
            while True:
                m = rig.read()
                if t0 is None:
                    t0 = m.t
                k = int(round((m.t - t0) / dt))        # the rig's clock, not the host's ticks, plays the signal
                if k >= n:
                    break
                x, f = float(m.position[0]), float(m.force[0])
                if not (abs(x) <= pos_lim and abs(f) <= f_lim):
                    reason = "safety"
                    message = (f"host interlock at t = {m.t:.4f} s: position {x:.4g} m (limit {pos_lim:g}), "
                               f"force {f:.4g} N (limit {f_lim:g}); demand ramped to the centre")
                    event(m.t, "safety", message)
                    _ramp_to_centre(rig, cmd, float(cmd.position_demand[0]), dt, row)   # from the last demand
                    break
                u = float(u_all[max(k, 0)])
                row(m, u)
                cmd.position_demand[0] = u
                rig.write(cmd)
                ticks += 1
                if ticks % every == 0:
                    for ev in rig.events():
                        event(*ev)
                    if progress is not None:
                        progress(k / n)
        except SafetyStop as e:
            reason, message = "interlock", str(e)
        except DriverError as e:
            reason, message = "error", str(e)
        except KeyboardInterrupt:
            reason, message = "interrupted", "Ctrl-C: stopped safely"
        finally:
            n_rows = _flush(logger, rows, n_rows)
            try:
                for ev in rig.events():
                    event(*ev)
            except Exception:           # noqa: BLE001 - a lost target has no more events to give
                pass
            try:
                rig.close()             # deactivate: the rig's safe state
            except Exception as e:      # noqa: BLE001 - a lost target cannot be told
                message += f"; closing the rig failed: {e}"
    finally:
        if gc_was_on:
            gc.enable()
        t_end = t_last
        logger.event(t_end, reason if reason != "completed" else "end", message)
        logger.message("/summary", t_end, {"stop_reason": reason, "message": message, "ticks": n_logged,
                                           "signal": sig.name})
        logger.close(status="closed" if reason == "completed" else reason)
    return ExciteResult(str(path), sig.name, reason, message, n_logged, time.perf_counter() - t_wall)


def _flush(logger, rows: np.ndarray, n: int) -> int:
    if n:
        logger.record_rows(np.ascontiguousarray(rows[:n]))
    return 0


def _ramp_to_centre(rig, cmd: Command, u0: float, dt: float, row) -> None:
    """Ramp the demand linearly from ``u0`` to 0 over :data:`RAMP_S` (a host interlock); every tick logged."""
    n = max(1, int(math.ceil(RAMP_S / dt)))
    for i in range(n):
        m = rig.read()
        cmd.position_demand[0] = u0 * (1.0 - (i + 1) / n)
        row(m, cmd.position_demand[0])
        rig.write(cmd)


