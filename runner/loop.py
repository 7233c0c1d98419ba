"""The hybrid-test loop: rig, controller, clock and log, and nothing else.

:func:`run_hybrid_test` runs one hybrid test described by a configuration
(:class:`testconfig.schema.TestConfig`): the identification phase (unless
P_gu is given), a rest period with zero demand, then the adaptation phase.
Each tick: ``read -> controller.step -> write -> row``; rows go to the log
and to the metrics (:mod:`runner.metrics`) in blocks. Headless it runs as
fast as it can; with ``realtime=True`` a :class:`rig.pacing.Pacer` holds
absolute deadlines (a HIL target is its own clock master: the loop follows
its samples). Which rig runs is the configuration's ``rig.kind``.

The rig's clock comes first (any rig that samples on its own clock, the
driver interface's ``Status`` flags): a measurement flagged ``STALE`` (no
new sample) holds the demand and does not advance the controller; a rig
time that jumped by more than one period (samples the host missed) advances
the controller over them (:meth:`~controller.hybrid.HybridController.skip`);
a sample flagged ``DEMAND_HELD`` (the rig got no command in time) holds the
adaptation (:meth:`~controller.hybrid.HybridController.hold_adaptation`).

Safety (whatever the supervisor does): host interlocks on |y_exp|, |lambda|,
|gap_rate| (:func:`rig.limits.limit_flags`) and on the energy the transfer
system puts out (-E_in) stop the test; so do a diverging gap, a rig
interlock (:class:`SafetyStop`), a lost connection and Ctrl-C. Each stop is
logged as an event, the rig is deactivated (its safe state) and the log is
closed readable.
"""
from __future__ import annotations

import gc
import json
import math
import pathlib
import sys
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np

from controller.record import ADAPTATION, IDENTIFICATION, STOPPED
from rig.driver import Command, DriverError, Episode, RigDriver, SafetyStop, Status, episode_samples
from rig.limits import FORCE, POSITION, VELOCITY, limit_flags_py
from rig.pacing import DODGE_COUNT, DODGE_LATE_S, DODGE_WINDOW_S, pin_cpu, unpin
from runner.build import build_controller, make_rig, p_gu_of, tick_fields, warm_kernels, with_identification_error
from runner.metrics import metrics_for, y_amp_vir
from testconfig import TestConfig, dump_toml

__all__ = ["RunResult", "run_hybrid_test", "log_path_of", "BLOCK_TICKS"]

#: rows per block handed to the log and the metrics (headless)
BLOCK_TICKS = 2048
#: ... and in real time, where a hand-over must fit in one period's slack; the log's pipe takes each
#: block at once (the logger's batch): on this project's VM a pipe write of 16 rows (3.5 kB) took
#: 2.4-3.4 us p50 and 13-21 us p99, of 256 rows (55 kB, the headless batch) 22-46 / 63-182 us, so the
#: 64-row blocks of 256-row writes made a 10 kHz tick late every 25.6 ms
REALTIME_BLOCK_TICKS = 16
#: ... and a log chunk small enough that its end (the last compressed block, the chunk's write) costs
#: the writer little, and a writer killed in a long run loses at most 128 KiB of ticks
REALTIME_LOG_CHUNK_BYTES = 128 << 10


@dataclass
class RunResult:
    """What a run did.

    ``metrics`` holds the run metrics of :mod:`runner.metrics` (SI, and
    ``*_rel`` over ``y_amp``); ``stats`` the runner's own figures (ticks of
    the loop; ticks without a new measurement, ``stale_ticks``; samples the
    rig took without a command in time, ``demand_held_ticks``; rig samples
    the loop never saw, ``skipped_samples``; held ticks; pacing).
    """

    name: str
    log_path: str | None
    stop_reason: str            # "completed", "diverged", "interlock", "safety", "interrupted", "error"
    message: str
    ticks: int
    t_end: float
    p_gu: list | None = None
    delay_s: list | None = None             # the identification's delay estimate per interface DOF [s]
    metrics: dict = field(default_factory=dict)
    stats: dict = field(default_factory=dict)
    series: dict = field(default_factory=dict)  # the tick fields ``keep`` asked for, shaped as read_ticks gives them

    @property
    def diverged(self) -> bool:
        return self.stop_reason == "diverged"

    @property
    def safe(self) -> bool:
        """Whether the run ended in a safe state of its own choosing (not by an interlock or an error)."""
        return self.stop_reason in ("completed", "diverged", "interrupted")


class _Stop(Exception):
    def __init__(self, reason: str, message: str):
        super().__init__(message)
        self.reason, self.message = reason, message


class _Rows:
    """Tick rows in blocks: every ``every`` rows go to the log and to the metrics.

    Headless ``every`` is the whole block. In real time it is
    :data:`REALTIME_BLOCK_TICKS`, and the rows are handed over by
    :meth:`commit`, i.e. right after the tick's command was written: in the
    wait for the next sample, not between a HIL target's measurement and the
    command that answers it (a hand-over of 2048 rows there cost the host a
    millisecond, ten samples at 10 kHz). Events go through :meth:`event`,
    which hands the log the rows before them first, so that it stays in time
    order; the metrics, the kept fields and the live view get the block as
    ever. In real time the log holds its events until the block's hand-over
    (``McapLogger(hold_messages=True)``): an event costs its encoding, not two
    pipe writes. The loop's own events (skips, overruns, the driver's) go
    through :meth:`event_later` and :meth:`emit_one`: queued where they
    happen, between a measurement and the command that answers it, and
    written one per tick once the command is out (a drain of a HIL driver's
    events wrote several in a row, 100-350 us on this project's VM, and made
    the next samples late). Their log time is when they happened; any
    :meth:`event` writes the queued ones first, so events stay in order.
    """

    def __init__(self, width: int, logger, metrics: RunMetrics, live=None, keep: dict | None = None,
                 every: int = BLOCK_TICKS):
        self.block = np.zeros((BLOCK_TICKS, width))
        self.n = 0
        self.logged = 0                                   # rows of the block the log already has
        self.later: deque = deque()                       # events queued by event_later: (t, kind, message, data)
        self.every = min(int(every), BLOCK_TICKS)
        self.logger, self.metrics, self.live = logger, metrics, live
        self.keep = keep or {}                            # field -> its row index, kept in memory
        self.kept = {k: [] for k in self.keep}            # field -> its blocks

    def series(self) -> dict[str, np.ndarray]:
        """The kept fields of every row handed over, shaped as :func:`runlog.read_ticks` gives them."""
        return {k: np.concatenate(v) if v else self.block[:0, self.keep[k]].copy() for k, v in self.kept.items()}

    def free(self) -> np.ndarray:
        """The rows still free in the block (a full block is handed over first)."""
        if self.n == BLOCK_TICKS:
            self.flush()
        return self.block[self.n:]

    def event(self, t: float, kind: str, message: str, **data) -> None:
        """An event on the log and the live view now (the queued ones first)."""
        if self.later:
            self.emit_all()
        self._event(t, kind, message, data)

    def event_later(self, t: float, kind: str, message: str, **data) -> None:
        """An event queued for :meth:`emit_one` (or the next :meth:`event`, :meth:`emit_all`)."""
        self.later.append((t, kind, message, data))

    def emit_one(self) -> None:
        """Write the oldest queued event, if any."""
        if self.later:
            self._event(*self.later.popleft())

    def emit_all(self) -> None:
        """Write every queued event."""
        while self.later:
            self._event(*self.later.popleft())

    def _event(self, t: float, kind: str, message: str, data: dict) -> None:
        if self.logger is not None:
            if self.n > self.logged:
                self.logger.record_rows(self.block[self.logged:self.n])
                self.logged = self.n
            self.logger.event(t, kind, message, **data)
        if self.live is not None:
            self.live.event(t, kind, message, data)

    def next(self) -> np.ndarray:
        """The next row to fill; it is kept only once :meth:`commit` is called."""
        if self.n == BLOCK_TICKS:
            self.flush()
        return self.block[self.n]

    def commit(self) -> None:
        """Keep the row :meth:`next` gave (a tick whose write raised is not on record); hand over every ``every``."""
        self.n += 1
        if self.n >= self.every:
            self.flush()

    def flush(self) -> None:
        if self.n:
            rows = self.block[:self.n]
            if self.logger is not None and self.n > self.logged:
                self.logger.record_rows(rows[self.logged:])
            self.metrics.add(rows)
            for k, i in self.keep.items():
                self.kept[k].append(rows[:, i].copy())     # the block is filled again
            if self.live is not None:
                self.live.rows(rows)
            self.n = self.logged = 0


def _one_blas_thread():
    """Limit the BLAS and OpenMP libraries loaded in this process to one thread until the limiter's
    ``restore_original_limits()`` (threadpoolctl).

    A run's linear algebra is small (the identification's fits, P_gu), and one thread does it as fast.
    With OpenBLAS's default pool (a thread per core) every call woke a worker that then spun on the
    other core for 20-110 ms (measured: 10 of its CPU ticks in the half second after one 200 x 200
    product): in real time, the core of a HIL target or of the writer; in a sweep, the other worker's.
    """
    from threadpoolctl import ThreadpoolController
    return ThreadpoolController().limit(limits=1)


def _keep_index(layout, keep) -> dict:
    """``{field: row index}`` of the tick fields ``keep`` names; an unknown name is a ValueError."""
    unknown = [k for k in keep if k not in layout.offset]
    if unknown:
        raise ValueError(f"keep: no tick field {unknown[0]!r} in this run (its fields: {', '.join(layout.offset)})")
    return {k: layout.index(k) for k in keep}


def run_hybrid_test(cfg: TestConfig, out_dir: str | pathlib.Path | None = None, *, p_gu=None,
                    realtime: bool = False, log: bool | None = None, progress=None, rig: RigDriver | None = None,
                    identify_only: bool = False, meta: dict | None = None, y_amp: float | None = None,
                    compiled: bool | None = None, live=None, keep: tuple[str, ...] = (),
                    keep_writer: bool = False) -> RunResult:
    """Run one hybrid test.

    Parameters
    ----------
    cfg : TestConfig
        The test (checked; :func:`runner.build.preflight` checks the rest before the first tick).
    out_dir : directory of the MCAP log ``<run.name>.mcap`` (None: no log).
    p_gu : P_gu to use; None: by ``identification.source``.
    realtime : pace ticks at ``run.dt`` against the wall clock.
    progress : callable(fraction, text) or None.
    rig : a rig to drive instead of the one ``rig.kind`` names (tests).
    identify_only : stop after the identification phase.
    meta : extra entries of the log's ``run`` metadata.
    y_amp : normalization of the ``*_rel`` metrics [m] (default: :func:`runner.metrics.y_amp_vir`).
    compiled : run the compiled tick (default: unless ``RTHT_NO_JIT=1``) or the readable reference.
    live : a :class:`runlog.live.LiveView` that streams the run to Foxglove while it runs (None: off).
    keep : tick fields (names of :func:`runner.build.tick_fields`) to keep in memory: every tick the log
        gets, in ``RunResult.series`` as :func:`runlog.read_ticks` would read them back (what a study
        plots, without reading its log again). An unknown name is a ValueError that names it.
    keep_writer : headless, log through the writer process kept by the run before in this process, and
        keep it for the next (``McapLogger(keep_writer=True)``, docs/logging.md): a writer's start
        (~0.14 s of a new interpreter's imports) is then paid once per process. For callers that run
        run after run in one process (a study's or a sweep's workers). Never in real time.

    Returns
    -------
    RunResult
    """
    dt = cfg.run.dt
    name = cfg.run.name
    controller = build_controller(cfg, compiled=compiled)
    layout = controller.layout
    keep = _keep_index(layout, keep)
    if p_gu is None:
        p_gu = p_gu_of(cfg)
    if p_gu is not None:
        p_gu = np.asarray(p_gu, dtype=float)
        n_theta = controller.basis.n_theta
        if p_gu.shape != (n_theta, n_theta):
            raise ValueError(f"identification: P_gu must be {n_theta}x{n_theta}, got shape {p_gu.shape}")
    rig = rig if rig is not None else make_rig(cfg, compiled=compiled)
    y_amp = y_amp_vir(cfg) if y_amp is None else float(y_amp)
    metrics = metrics_for(cfg, layout, y_amp)
    logger = None
    log_path = log_path_of(cfg, out_dir, log)
    if log_path is not None:
        from runlog import McapLogger
        from runlog.writer import HEADLESS_POLL_S
        log_path.parent.mkdir(parents=True, exist_ok=True)
        logger = McapLogger(log_path, tick_fields(layout), config_toml=dump_toml(cfg),
                            attachments=rig.attachments(),
                            backlog_max_bytes=(cfg.log.backlog_mb << 20) if realtime else 0,
                            chunk_size=REALTIME_LOG_CHUNK_BYTES if realtime else 1 << 20,
                            **({"batch": REALTIME_BLOCK_TICKS, "hold_messages": True} if realtime else
                               {"keep_writer": bool(keep_writer), "poll_s": HEADLESS_POLL_S}),
                            metadata={"run": {"name": name, "rig_kind": cfg.rig.kind, "rig_url": cfg.rig.url,
                                              "realtime": str(realtime), "rig": json.dumps(rig.describe()),
                                              "y_amp_m": repr(y_amp),
                                              **{k: str(v) for k, v in (meta or {}).items()}}})
    rows = _Rows(layout.width, logger, metrics, live, keep, every=REALTIME_BLOCK_TICKS if realtime else BLOCK_TICKS)
    if live is not None:
        live.start_run(tick_fields(layout), name, *_live_model(cfg, rig))
    pacer = None
    if realtime and cfg.rig.kind == "sim":     # a HIL target is the clock master: read() waits for it
        from rig.pacing import Pacer
        rt = cfg.realtime
        pacer = Pacer(1.0 / dt, spin_s=rt.spin_s, max_consecutive_overruns=rt.max_consecutive_overruns)
    result = RunResult(name, str(log_path) if log_path else None, "completed", "", 0, 0.0)
    stats = {"loop_s": 0.0, "loop_ticks": 0, "stale_ticks": 0, "demand_held_ticks": 0, "skipped_samples": 0}
    blas = _one_blas_thread()     # first: should it raise, nothing below is left changed
    gc_was_on = gc.isenabled()
    if realtime:
        gc.disable()          # a collection is tens of microseconds at any tick: none while the test runs
    cpus, pin_note = pin_cpu(cfg.realtime.cpu if realtime else -1)
    try:
        try:
            if realtime and cfg.realtime.cpu >= 0:
                rows.event(0.0, "realtime", f"the run is {pin_note} (realtime.cpu)")
            rig.configure()
            if abs(rig.dt - dt) > 1e-12 * dt:
                raise DriverError(f"the rig runs at dt = {rig.dt} s, the configuration asks run.dt = {dt} s")
            cmd = Command(position_demand=np.zeros(controller.n_iface))
            rows.event(0.0, "start", f"run '{name}' on {rig.describe().get('driver')}")
            phases = []
            ident = cfg.identification
            if p_gu is None:
                n_id = controller.start_identification(ident.amplitude_m, ident.settle_s, ident.record_s).n_ticks
                phases.append((IDENTIFICATION, n_id))
            if not identify_only:
                phases.append((ADAPTATION, int(round(cfg.run.duration_s / dt))))
            warm_kernels(controller, rig)   # loaded now, not in the first ticks (without preflight: 100 ms)
            rig.activate()            # the drive on when the loop is ready to command it (a HIL watchdog runs)
            total = sum(n for _, n in phases)
            done = 0
            for phase, n_ticks in phases:
                if phase == ADAPTATION:
                    if p_gu is None:      # identified just now
                        rows.flush()
                        p_gu = _identified(controller, logger, rig.read().t)
                        result.delay_s = controller.identifier.delay_estimate().tolist()
                        _rest(rig, cmd, controller, rows, 1.0, pacer)
                    result.p_gu = p_gu.tolist()
                    used = with_identification_error(cfg, p_gu)
                    controller.start_adaptation(used, delay_s=result.delay_s)
                    rows.flush()
                    if used is not p_gu:
                        ie = cfg.identification
                        rows.event(rig.read().t, "identification_error",
                                     f"the adaptation uses P_gu with |H_u| x {ie.error_gain:g} and its phase "
                                     f"{ie.error_phase_deg:+g} deg (identification.error_*)", p_gu=used.tolist())
                    rows.event(rig.read().t, "phase", "adaptation")
                else:
                    rows.event(rig.read().t, "phase", "identification")
                _run_phase(rig, cmd, controller, rows, logger, pacer, n_ticks, stats, cfg, progress, done, total)
                done += n_ticks
            if identify_only and p_gu is None:
                rows.flush()
                p_gu = _identified(controller, logger, rig.read().t)
                result.p_gu = p_gu.tolist()
                result.delay_s = controller.identifier.delay_estimate().tolist()
        except _Stop as s:
            result.stop_reason, result.message = s.reason, s.message
        except SafetyStop as e:
            result.stop_reason, result.message = "interlock", str(e)
        except KeyboardInterrupt:
            result.stop_reason, result.message = "interrupted", "Ctrl-C: stopped safely"
        except DriverError as e:
            result.stop_reason, result.message = "error", str(e)
        except Exception as e:
            # no stop of the loop's own (a fault in code, an identification a stall spoiled): the rig is
            # closed below, the log says "error" and why, not "completed", and the caller gets the exception
            result.stop_reason, result.message = "error", f"{type(e).__name__}: {' '.join(str(e).split())}"
            raise
        finally:
            rows.flush()
            for t, kind, msg in _drain(rig):
                rows.event(t, kind, msg)
            try:
                rig.close()                           # deactivate = the rig's safe state
            except Exception as e:                    # a lost target cannot be told
                result.message += f"; closing the rig failed: {e}"
    finally:
        blas.restore_original_limits()
        unpin(cpus)
        if gc_was_on:
            gc.enable()
        result.ticks = controller.k
        result.t_end = float(getattr(rig.read(), "t", 0.0)) if rig.state.value != "unconfigured" else 0.0
        result.metrics = metrics.result()
        result.series = rows.series()
        sup = controller.supervisor
        result.stats = {
            "loop_us_per_tick": 1e6 * stats["loop_s"] / max(1, stats["loop_ticks"]),
            "loop_ticks": stats["loop_ticks"], "stale_ticks": stats["stale_ticks"],
            "demand_held_ticks": stats["demand_held_ticks"], "skipped_samples": stats["skipped_samples"],
            "final_a_mu": sup.a_mu,
            "held_ticks": sup.held_ticks, "held_violations": sup.held_violations, "holds_cut": sup.holds_cut}
        if pacer is not None:
            result.stats["pacing"] = pacer.stats()
        if logger:
            result.stats["log_backlog_peak_bytes"] = logger.backlog_peak_bytes
            if result.stop_reason != "completed":
                rows.event(result.t_end, result.stop_reason, result.message)
            logger.message("/summary", result.t_end, {"stop_reason": result.stop_reason, "message": result.message,
                                                      **_jsonable(result.metrics), **_jsonable(result.stats)})
            logger.close()
        if live is not None:
            live.event(result.t_end, "end", f"run '{name}' {result.stop_reason}"
                       + (f": {result.message}" if result.message else ""), {"stop_reason": result.stop_reason})
    return result


def log_path_of(cfg: TestConfig, out_dir: str | pathlib.Path | None, log: bool | None = None) -> pathlib.Path | None:
    """The MCAP log :func:`run_hybrid_test` writes for ``cfg`` into ``out_dir``: ``<run.name>.mcap``, or None
    (no ``out_dir``, or ``log`` False, or ``log`` None and ``log.enabled`` false)."""
    if out_dir is None or not (cfg.log.enabled if log is None else log):
        return None
    return pathlib.Path(out_dir) / f"{cfg.run.name}.mcap"


def _live_model(cfg: TestConfig, rig) -> tuple[str | None, str | None]:
    """The MJCF the live view draws and the joint whose position is y_exp (None, None: none)."""
    path = rig.describe().get("mjcf")
    if path is None:
        try:
            from models_mjcf import model_path
            path = str(model_path(cfg.rig.model))
        except Exception:            # noqa: BLE001 - no 3D view is no reason to stop a test
            return None, None
    return path, getattr(cfg.rig.drive_params, "joint", None)


def _pacing_events(rows: _Rows, timing, t: float) -> None:
    """The pacer's skip-ahead and its move of the schedule at this tick, as events at rig time ``t`` [s]."""
    lateness = timing.lateness_s
    if timing.skipped:
        rows.event_later(t, "overrun", f"tick {lateness * 1e6:.0f} us late: {timing.skipped} deadline(s) skipped, "
                         "no catch-up burst", skipped=timing.skipped, lateness_s=lateness)
    if timing.shifted:
        rows.event_later(t, "phase_shift", f"tick {lateness * 1e6:.0f} us late, {DODGE_COUNT} ticks late by "
                         f"{DODGE_LATE_S * 1e6:g} us or more within {DODGE_WINDOW_S * 1e3:g} ms: stalls keep landing "
                         "on the deadlines, the schedule moved on by half a period", lateness_s=lateness)


def _identified(controller, logger, t: float) -> np.ndarray:
    """P_gu fitted from the identification phase; logged on /identification with H_u and the fit quality."""
    p_gu, H = controller.identifier.result()
    if logger:
        A = controller.identifier.actuator_response()
        logger.message("/identification", t, {
            "p_gu": p_gu.tolist(), "H_re": H.real.tolist(), "H_im": H.imag.tolist(),
            "omegas_rad_s": controller.omegas.tolist(), "quality": controller.identifier.quality(),
            "actuator_re": A.real.tolist(), "actuator_im": A.imag.tolist(),
            "delay_s": controller.identifier.delay_estimate().tolist()})
    return p_gu


def _drain(rig):
    try:
        return rig.events()
    except Exception:
        return []


def _rest(rig, cmd, controller, rows: _Rows, duration_s, pacer) -> None:
    """Hold zero demand for ``duration_s`` so the rig settles between the phases."""
    n = int(round(duration_s / controller.dt))
    cmd.position_demand[:] = 0.0
    layout = controller.layout
    o_t, o_st = layout.offset["t"], layout.offset["status"]
    s_y, s_f = layout.slice("y_exp"), layout.slice("force")
    for _ in range(n):
        if pacer is not None:
            pacer.wait()
        m = rig.read()
        rig.write(cmd)
        row = layout.rest_row(rows.next())
        row[o_t] = m.t
        row[s_y] = m.position
        row[s_f] = m.force
        row[o_st] = float(m.status)
        rows.commit()
        if pacer is not None:
            pacer.mark_done()


def _run_phase(rig, cmd, ctrl, rows: _Rows, logger, pacer, n_ticks, stats, cfg: TestConfig, progress, done, total):
    """One phase: the compiled loop when controller and rig are both compiled, else tick by tick in Python."""
    from controller.compiled import CompiledController
    # a rig is a CompiledSimRig only once its module is imported: a HIL host never imports it (here it took
    # 0.1-0.4 s of MuJoCo and OpenGL imports, with the target's drive on and its watchdog running)
    sim = sys.modules.get("rig.sim.compiled")
    if (sim is not None and isinstance(rig, sim.CompiledSimRig) and isinstance(ctrl, CompiledController)
            and rig.n_iface == 1):
        _run_phase_compiled(rig, ctrl, rows, pacer, n_ticks, stats, cfg, progress, done, total)
    else:
        _run_phase_python(rig, cmd, ctrl, rows, pacer, n_ticks, stats, cfg, progress, done, total)


def _limits(cfg: TestConfig) -> tuple[float, float, float, float, float]:
    s = cfg.safety
    return cfg.run.divergence_gap_m, s.position_m, s.force_n, s.velocity_m_s, -s.energy_out_j


def _diverged(ctrl, t: float, div: float) -> _Stop:
    g0 = float(np.max(np.abs(ctrl.gap)))
    return _Stop("diverged", f"|gap| = {g0:.4g} m exceeds run.divergence_gap_m = {div} m at t = {t:.4f} s: "
                             "diverged, stopped" if g0 == g0 else f"gap is NaN at t = {t:.4f} s: stopped")


def _run_phase_compiled(rig, ctrl, rows: _Rows, pacer, n_ticks, stats, cfg, progress, done, total):
    """The phase in blocks of compiled ticks (runner.kernel.run_block); one tick per deadline in real time."""
    from runner import kernel as RK
    layout = ctrl.layout
    o = layout.offset
    offsets = np.array([o["t"], o["phase"], o["status"], o["lateness"], o["compute_time"]], dtype=np.int64)
    div, pos_lim, f_lim, v_lim, e_lim = lim = _limits(cfg)
    limits = np.array(lim)
    phase_f = float(ctrl.phase)
    ts = np.zeros(2, dtype=np.int64)
    perf = time.perf_counter
    t_phase = perf()
    k0 = ctrl.k
    report_every = max(1, n_ticks // 200)
    next_report = 0
    lateness = 0.0
    due = True                               # (real time) the next block waits for the next deadline
    try:
        while ctrl.k < n_ticks:
            if rig.tripped:                  # as tick by tick: the controller steps, the write raises SafetyStop
                m = rig.read()
                ctrl.step(m.position, m.force, rows.next())
                rig.write(Command(position_demand=np.array(ctrl.u, dtype=float)))
            free = rows.free()
            if pacer is not None and due:
                timing = pacer.wait()
                lateness = timing.lateness_s
                if timing.skipped or timing.shifted:     # on record once this tick's command is out
                    _pacing_events(rows, timing, rig.read().t)
                free = rows.free()[:1]
            elif pacer is not None:          # the block before stopped without a tick (a noise block, an
                free = free[:1]              # event due): this deadline's tick, and its lateness, are still to come
            j, why, rc = RK.run_block(ctrl.kernel_table, rig.kernel_table, free, n_ticks, rig.scenario.next_t,
                                      phase_f, offsets, limits, lateness, ts)
            due = j > 0
            rows.n += j
            if j:
                rig.after_steps(rc, j)
            if pacer is not None and j:
                pacer.mark_done()
                if rows.n >= rows.every:
                    rows.flush()
                rows.emit_one()
            if why == RK.NOISE:
                rig.refill()
            elif why == RK.EVENT_DUE:
                rig.apply_due_events()
            elif why == RK.DIVERGED:
                raise _diverged(ctrl, rig.read().t, div)
            elif why == RK.SAFETY:
                _interlocks(rig.read(), ctrl, pos_lim, f_lim, v_lim, e_lim)
            elif why == RK.CONTROLLER:
                _service(ctrl, rows, rig.read().t)
            if ctrl.k - k0 >= next_report:
                next_report += report_every
                for ev in rig.events():
                    rows.event_later(*ev)
                if pacer is None:
                    rows.emit_all()
                if progress is not None:
                    progress((done + ctrl.k - k0) / total, f"t = {rig.read().t:7.2f} s")
    finally:
        stats["loop_s"] += perf() - t_phase
        stats["loop_ticks"] += ctrl.k - k0
        try:                                 # the queued events on record; a broken log must not mask
            rows.emit_all()                  # what ended the phase
        except Exception:                    # noqa: BLE001
            pass


def _run_phase_python(rig, cmd, ctrl, rows: _Rows, pacer, n_ticks, stats, cfg: TestConfig, progress, done, total):
    """The hot loop of one phase, tick by tick."""
    read, write, step = rig.read, rig.write, ctrl.step
    demand = cmd.position_demand
    layout = ctrl.layout
    o_t, o_phase, o_st = layout.offset["t"], layout.offset["phase"], layout.offset["status"]
    o_late, o_comp = layout.offset["lateness"], layout.offset["compute_time"]
    div, pos_lim, f_lim, v_lim, e_lim = _limits(cfg)
    check_safety = any(math.isfinite(x) for x in (pos_lim, f_lim, v_lim, e_lim))
    report_every = max(1, n_ticks // 200)
    lateness = compute = 0.0
    perf = time.perf_counter
    t_phase = perf()
    i = -1
    dt = ctrl.dt
    t_prev = math.inf
    phase_f = float(ctrl.phase)
    stale_flag = int(Status.STALE)
    held_flag = int(Status.DEMAND_HELD)
    n_stale = n_held_demand = n_skipped = 0
    skips = Episode()                          # rig samples missed: an event at the first, one per episode
    quiet, span = episode_samples(dt)
    try:
        while ctrl.k < n_ticks:                # ticks of the rig's clock, missed ones included
            i += 1
            if pacer is not None:
                timing = pacer.wait()
                lateness = timing.lateness_s
                if timing.skipped or timing.shifted:     # every one on record (once the command is out)
                    _pacing_events(rows, timing, rig.read().t)
            m = read()                         # a HIL target's sample: waits for it (the clock master)
            t0 = perf()                        # the tick's compute starts with its measurement in hand
            if m.status & stale_flag:          # no new sample in time: hold the demand
                write(cmd)
                n_stale += 1
                continue
            if m.t - t_prev > 1.5 * dt:        # the rig's clock ran ahead (samples missed)
                missed = int(round((m.t - t_prev) / dt)) - 1
                n_skipped += missed
                ctrl.skip(min(missed, n_ticks - 1 - ctrl.k), m.force)
                held = ctrl.hold_ticks if ctrl.phase == ADAPTATION else 0
                if skips.hit(ctrl.k, missed):
                    rows.event_later(m.t, "skip", f"{missed} rig sample(s) without a measurement: virtual "
                                     "substructure advanced with the force interpolated between the measurements "
                                     "around them" + (f"; adaptation held for {held} tick(s)" if held else ""),
                                     missed=missed, hold_ticks=held)
            elif skips.n and skips.over(ctrl.k, quiet, span):
                _sum_skips(skips, rows, m.t)
            t_prev = m.t
            if m.status & held_flag:           # the rig held its demand (our command was late)
                ctrl.hold_adaptation()
                n_held_demand += 1
            row = rows.next()
            demand[:] = step(m.position, m.force, row)
            write(cmd)
            compute = perf() - t0
            row[o_t] = m.t
            row[o_phase] = phase_f
            row[o_st] = float(m.status)
            row[o_late] = lateness
            row[o_comp] = compute
            rows.commit()
            if ctrl.needs_service:
                _service(ctrl, rows, m.t)
            if not all(abs(g) <= div for g in _values(ctrl.gap)):   # also NaN; the tick is on record
                raise _diverged(ctrl, m.t, div)
            if check_safety:
                _interlocks(m, ctrl, pos_lim, f_lim, v_lim, e_lim)
            if pacer is not None:
                pacer.mark_done()
            rows.emit_one()                    # the queued events, one per tick, in the wait for the next
            if i % report_every == 0:
                for ev in rig.events():
                    rows.event_later(*ev)
                if progress is not None:
                    progress((done + i) / total, f"t = {m.t:7.2f} s")
    finally:
        stats["loop_s"] += perf() - t_phase
        try:                                   # the open episode and the queued events on record; a broken
            if skips.n:                        # log must not mask what ended the phase
                _sum_skips(skips, rows, t_prev if math.isfinite(t_prev) else 0.0)
            rows.emit_all()
        except Exception:                      # noqa: BLE001
            pass
        stats["loop_ticks"] += i + 1
        stats["stale_ticks"] += n_stale
        stats["demand_held_ticks"] += n_held_demand
        stats["skipped_samples"] += n_skipped


def _sum_skips(skips: Episode, rows: _Rows, t: float) -> None:
    """The sum of an episode of skipped rig samples, after its first (logged as it happened)."""
    n, a, b, worst, total, _, _ = skips.take()
    if n > 1:
        rows.event_later(t, "skip", f"{n} skips between ticks {a} and {b} of the phase: {total} rig sample(s) "
                         f"without a measurement in all, at most {worst} at once; virtual substructure advanced "
                         "with the force interpolated each time", skips=n, missed=total, worst=worst, from_tick=a,
                         to_tick=b)


def _service(ctrl, rows: _Rows, t: float) -> None:
    """The controller asked for attention after a tick (the re-identification): act, and log what it did."""
    for kind, message, data in ctrl.service():
        rows.event(t, kind, message, **data)


def _values(a) -> list:
    """The values of a signal (an array of any shape, or a scalar) as a list of floats.

    The tick's checks are on a few values: numpy's calls on them cost 15-25 us a tick on this VM,
    which a HIL host at 10 kHz cannot spare; the same checks on Python floats cost 1-2 us.
    """
    return a.tolist() if type(a) is np.ndarray and a.ndim == 1 else np.ravel(a).tolist()


def _interlocks(m, ctrl, pos_lim, f_lim, v_lim, e_lim) -> None:
    """The host's interlocks: the rig's one limit check on y_exp, lambda and the gap rate, and E_in."""
    for x, f, v in zip(m.position.tolist(), m.force.tolist(), _values(ctrl.gap_rate)):
        flags = limit_flags_py(x, f, v, -pos_lim, pos_lim, f_lim, v_lim)
        if flags & POSITION:
            raise _Stop("safety", f"host interlock: |y_exp| = {np.max(np.abs(m.position)):.4g} m > "
                                  f"safety.position_m = {pos_lim} m at t = {m.t:.4f} s")
        if flags & FORCE:
            raise _Stop("safety", f"host interlock: |force| = {np.max(np.abs(m.force)):.4g} N > "
                                  f"safety.force_n = {f_lim} N at t = {m.t:.4f} s")
        if flags & VELOCITY:
            raise _Stop("safety", f"host interlock: |gap_rate| = {np.max(np.abs(ctrl.gap_rate)):.4g} m/s > "
                                  f"safety.velocity_m_s = {v_lim} m/s at t = {m.t:.4f} s")
    if ctrl.e_in < e_lim:
        raise _Stop("safety", f"host interlock: energy put out by the transfer system {-ctrl.e_in:.4g} J > "
                              f"safety.energy_out_j = {-e_lim} J at t = {m.t:.4f} s")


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
