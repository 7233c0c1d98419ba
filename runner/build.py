"""From a test's configuration to its parts: the controller, the rig, P_gu; and the checks before the first tick.

:func:`preflight` checks everything that can be checked before a run starts,
in the calling process: the model (it exists, loads and compiles), the
control period against the physics step, the drive's parameters and its
binding to the model, every scenario event's target, the controller's
construction (identification timing, filters) and P_gu's source and shape.
A failure is a :class:`~testconfig.spec.ConfigError`: one line naming the
key or the file.
"""
from __future__ import annotations

import json
import pathlib

import numpy as np

import tickjit
from controller.compensators import make_compensator
from controller.compiled import CompiledController
from controller.excitation import sequence_of
from controller.hybrid import HybridController
from controller.reidentify import ReidentifyParams
from controller.virtual import VirtualSubstructure
from rig.driver import RigDriver
from rig.make import make_driver
from testconfig import ConfigError, TestConfig

__all__ = ["build_controller", "make_rig", "p_gu_of", "load_p_gu", "save_p_gu", "preflight", "tick_fields", "warm_up",
           "warm_kernels", "reidentify_params", "with_identification_error", "excitation_sequence"]


def build_controller(cfg: TestConfig, compiled: bool | None = None):
    """The controller of a configuration (phase STOPPED: start identification or adaptation next).

    ``compiled`` (default: unless ``RTHT_NO_JIT=1``) gives the
    :class:`~controller.compiled.CompiledController`, the implementation;
    ``False`` the readable reference :class:`~controller.hybrid.HybridController`.
    """
    M, D, K, G = cfg.virtual.arrays()
    dt = cfg.run.dt
    virtual = VirtualSubstructure(M, D, K, G, dt)
    pf = cfg.peak_filter
    if compiled is None:
        compiled = tickjit.enabled()
    cls = CompiledController if compiled else HybridController
    comp = cfg.compensator
    pas = comp.passivity
    return cls(
        virtual, omega0=cfg.omega0, f_ext_amp=cfg.excitation.amplitude_n, dt=dt,
        supervisor=cfg.supervisor.params(cfg.adaptation.mu_init), supervised=cfg.supervisor.enabled,
        n_harmonics=cfg.adaptation.n_harmonics, peak_q=pf.q if pf.enabled else None,
        gap_rate_cutoff_hz=cfg.gap_rate.cutoff_hz, ramp_s=cfg.excitation.ramp_s,
        hold_after_glitch_s=cfg.adaptation.hold_after_glitch_s, hold_share_max=cfg.adaptation.hold_share_max,
        reidentify=reidentify_params(cfg),
        compensator=make_compensator(comp.kind, comp.params, cfg.virtual.n_iface, dt),
        passivity_alpha_max=pas.alpha_max if pas.enabled else None, f_ext_seq=excitation_sequence(cfg))


def excitation_sequence(cfg: TestConfig) -> np.ndarray | None:
    """The external force sequence of a non-harmonic excitation, ``(n, n_dof)`` [N], one value per tick of
    the adaptation phase (None: harmonic, computed in the tick)."""
    return sequence_of(cfg.excitation, cfg.run.dt, cfg.run.duration_s)


def reidentify_params(cfg: TestConfig) -> ReidentifyParams | None:
    """``[reidentify]`` in the controller's absolute terms (None when off): the thresholds from mu_init and
    y_amp^VIR, the demand limit from the rig's."""
    r = cfg.reidentify
    if not r.enabled:
        return None
    from runner.metrics import demand_limit, y_amp_vir
    return ReidentifyParams(mu_thresh=r.mu_rel * cfg.adaptation.mu_init, gap_thresh_m=r.gap_rel * y_amp_vir(cfg),
                            after_s=r.after_s, amplitude_m=r.amplitude_m, settle_s=r.settle_s, record_s=r.record_s,
                            u_limit_m=demand_limit(cfg), max_attempts=r.max_attempts,
                            mu_restart_rel=r.mu_restart_rel, grace_s=r.grace_s, grace_energy_j=r.grace_energy_j)


def with_identification_error(cfg: TestConfig, p_gu: np.ndarray) -> np.ndarray:
    """P_gu as the adaptation uses it: ``identification.error_gain`` and ``error_phase_deg`` applied to H_u."""
    ident = cfg.identification
    if ident.error_gain == 1.0 and ident.error_phase_deg == 0.0:
        return p_gu
    from controller.identification import scale_response
    return scale_response(p_gu, cfg.adaptation.n_harmonics, cfg.virtual.n_iface, ident.error_gain,
                          np.deg2rad(ident.error_phase_deg))


def make_rig(cfg: TestConfig, compiled: bool | None = None) -> RigDriver:
    """The rig ``rig.kind`` names: the embedded simulated rig (compiled or its reference) or the HIL target."""
    return make_driver(cfg, compiled=compiled)


def warm_up(cfg: TestConfig) -> None:
    """Compile the tick of this configuration's controller, rig and loop now (numba caches it on disk).

    Raises
    ------
    tickjit.JitError
        One line, when numba cannot compile one of them.
    """
    if not tickjit.enabled():
        return
    ctrl = build_controller(cfg)
    if cfg.rig.kind != "sim":
        warm_kernels(ctrl)
        return
    rig = make_driver(cfg)
    rig.configure()
    try:
        warm_kernels(ctrl, rig)
    finally:
        rig.close()


def warm_kernels(ctrl, rig=None) -> None:
    """Load the compiled kernels of ``ctrl``, a configured ``rig`` and the loop that composes them.

    Each is called once on copies of the state, or on no rows: nothing moves. A kernel's first call
    in a process loads it from numba's cache (or compiles it): tens to hundreds of ms, which the
    runner pays here, before the drive goes on, not in the first ticks of a real-time test, where a
    HIL target's watchdog (20 ms) runs. A reference controller or rig (``RTHT_NO_JIT=1``) or one
    without kernels (a HIL driver) has nothing to load.

    Raises
    ------
    tickjit.JitError
        One line, when numba cannot compile one of them.
    """
    if not tickjit.enabled() or not hasattr(ctrl, "kernel_table"):
        return
    ctrl.warm_up()
    if rig is None or not hasattr(rig, "kernel_table"):
        return
    from runner import kernel as RK
    rig.warm_up()
    o = ctrl.layout.offset
    offsets = np.array([o["t"], o["phase"], o["status"], o["lateness"], o["compute_time"]], dtype=np.int64)
    tickjit.compiled("the runner's compiled loop", RK.run_block, ctrl.kernel_table, rig.kernel_table,
                     np.zeros((0, ctrl.layout.width)), 0, np.inf, 0.0, offsets, np.full(5, np.inf), 0.0,
                     np.zeros(2, dtype=np.int64))


def tick_fields(cfg_or_layout):
    """The log's fields of the tick channel (``runlog.Field``), from the tick record's layout."""
    from runlog import Field
    layout = cfg_or_layout if hasattr(cfg_or_layout, "fields") else build_controller(cfg_or_layout).layout
    return [Field(name, size, unit, doc) for name, size, unit, doc in layout.fields()]


def save_p_gu(path: str | pathlib.Path, p_gu: np.ndarray, meta: dict) -> None:
    """Write P_gu with its context as JSON."""
    pathlib.Path(path).write_text(json.dumps({"p_gu": np.asarray(p_gu).tolist(), **meta}, indent=1))


def load_p_gu(path: str | pathlib.Path) -> np.ndarray:
    """P_gu from a JSON file written by :func:`save_p_gu` or from an earlier run's MCAP log.

    Raises
    ------
    ConfigError
        ``identification.file: ...`` when the file is missing or holds no P_gu.
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise ConfigError("identification.file", f"no such file '{path}'")
    if p.suffix == ".mcap":
        from runlog import read_json_channel
        try:
            msgs = read_json_channel(p, "/identification")
        except Exception as e:      # noqa: BLE001 - a damaged log is the file's fault: one line
            raise ConfigError("identification.file", f"'{path}' cannot be read: {e}") from None
        if not msgs:
            raise ConfigError("identification.file", f"'{path}' has no /identification message")
        return np.asarray(msgs[-1][1]["p_gu"], dtype=float)
    try:
        return np.asarray(json.loads(p.read_text())["p_gu"], dtype=float)
    except (KeyError, TypeError, ValueError) as e:
        raise ConfigError("identification.file", f"'{path}' is not a P_gu JSON file ({e})") from None


def p_gu_of(cfg: TestConfig) -> np.ndarray | None:
    """P_gu as ``identification.source`` gives it (None: identify it in the run), shape-checked."""
    ident = cfg.identification
    if ident.source == "identify":
        return None
    if ident.source == "config":
        p_gu = np.asarray(ident.p_gu, dtype=float)
    else:
        p_gu = load_p_gu(ident.file)
    n = cfg.n_theta
    if p_gu.shape != (n, n):
        key = "identification.p_gu" if ident.source == "config" else "identification.file"
        raise ConfigError(key, f"P_gu must be {n}x{n} for {cfg.adaptation.n_harmonics} harmonic(s) and "
                               f"{cfg.virtual.n_iface} interface DOF, got shape {p_gu.shape}")
    if not np.all(np.isfinite(p_gu)):
        raise ConfigError("identification.file" if ident.source == "file" else "identification.p_gu",
                          "P_gu must be finite")
    return p_gu


def _as_config_error(e: Exception, section: str) -> ConfigError:
    """A component's ValueError as the configuration's one-line error, naming the key where it can.

    A message that starts with a key path (``rig.model: ...``) is kept; one that starts with the
    name of a key of ``section`` (``settle_s must cover ...``) gets the section's path.
    """
    if isinstance(e, ConfigError):
        return e
    text = " ".join(str(e).split())
    head = text.split(":", 1)[0].split(" ", 1)[0]
    if "." in head and head.split(".")[0] in TestConfig.__dataclass_fields__:
        return ConfigError("", text)                 # the message already names its key
    names = getattr(getattr(TestConfig(), section, None), "__dataclass_fields__", {})
    if head in names:
        return ConfigError(f"{section}.{head}", text[len(head):].lstrip(" :"))
    return ConfigError(section, text)


def preflight(cfg: TestConfig, warm: bool = True) -> np.ndarray | None:
    """Check everything that can be checked before the first tick; return P_gu from its source (or None).

    ``warm``: also compile (or load from numba's cache) the tick, so that a numba failure shows
    here (:func:`warm_up`); a sweep checks its points with ``warm=False`` and warms up once.

    Raises
    ------
    ConfigError
        One line naming the key (or the file) at fault.
    tickjit.JitError
        One line, when numba cannot compile the tick (see :func:`warm_up`).
    """
    try:
        controller = build_controller(cfg, compiled=False)
        if cfg.identification.source == "identify":
            ident = cfg.identification
            controller.start_identification(ident.amplitude_m, ident.settle_s, ident.record_s)
    except (ValueError, TypeError) as e:
        raise _as_config_error(e, "identification") from None
    p_gu = p_gu_of(cfg)
    if p_gu is not None:
        try:
            controller.start_adaptation(p_gu)
        except ValueError as e:
            raise _as_config_error(e, "identification") from None
    if cfg.rig.kind == "sim":
        try:
            make_driver(cfg, compiled=False)   # loads and compiles the model, binds the drive, resolves the events
        except (ValueError, TypeError) as e:
            raise _as_config_error(e, "rig") from None
    if warm:
        warm_up(cfg)                           # the compiled tick: a numba failure is one JitError line, now
    return p_gu
