"""The logs a calibration reads: demand, measured position and force of a rig, on the rig's clock.

Any run log of the project serves: an identification run of ``rig excite``
or a hybrid test of ``rig run``. A log must hold, on its tick channel
``/hybrid/tick``, the fields ``t`` (rig time [s]), ``u`` (the position demand
the rig was sent [m]), ``y_exp`` (the measured position [m]) and ``force``
(the load cell [N]), one interface DOF. Row ``k`` holds the measurement the
host read at tick ``k`` and the demand it then wrote, which acts over the
next control period (so ``y_exp[k]`` is the response to ``u[0..k-1]``).

Rows are placed on the rig's clock (``t`` in steps of the control period
``dt``): a row flagged ``STALE`` (a repeated measurement, its time the host's
guess) is dropped, and a sample the host missed leaves a hole in which nothing
is compared and the demand is interpolated between its neighbours (the host
kept sending commands that followed its signal; a target projects a late one
along its slope). A log must start at rest near the rig's centre
(the replay starts there).

Problems are :class:`LogError`, one line naming the file and what is wrong.
"""
from __future__ import annotations

import hashlib
import pathlib
import re
from dataclasses import dataclass, field

import numpy as np

from runlog import NotMcapError, read_log
from testconfig import ConfigError, TestConfig, loads_config

__all__ = ["LogError", "IdentLog", "read_ident_log", "REQUIRED_FIELDS", "mjcf_model_names"]

#: the tick fields a calibration needs
REQUIRED_FIELDS = ("t", "u", "y_exp", "force")
_STALE = 1 << 8          # rig.driver.Status.STALE
#: a log must start within this of the rig's centre [m]
START_TOLERANCE_M = 2e-4
#: fewest compared samples of a log
MIN_TICKS = 500


class LogError(ValueError):
    """A log a calibration cannot use; the message names the file and the reason."""


@dataclass
class IdentLog:
    """One log, resampled on the rig's clock.

    Attributes
    ----------
    path : the MCAP file.
    name : a short name (the file's stem).
    dt : control period [s].
    u : (n,) demand [m] written at each tick (held over missed samples).
    y : (n,) measured position [m] read at each tick (NaN where missed).
    f : (n,) measured force [N] read at each tick (NaN where missed).
    valid : (n,) bool, a fresh measurement at the tick.
    config : the run's configuration from the log (None if it carries none).
    model_names : ``model`` attributes of the MJCF files the log carries.
    signal : what excited the rig (``chirp``, ``multisine``, ``stroke``, ``hybrid test``, ...).
    sha256 : the file's hash (the twin's README names its logs by it).
    """

    path: pathlib.Path
    name: str
    dt: float
    u: np.ndarray
    y: np.ndarray
    f: np.ndarray
    valid: np.ndarray
    config: TestConfig | None
    model_names: list[str] = field(default_factory=list)
    signal: str = ""
    sha256: str = ""
    complete: bool = True

    @property
    def n(self) -> int:
        """Ticks on the rig's clock."""
        return int(self.u.size)

    @property
    def duration_s(self) -> float:
        return self.n * self.dt


def mjcf_model_names(files: dict[str, bytes]) -> list[str]:
    """The ``<mujoco model="...">`` names of MJCF files (scenes named ``'<x> scene'`` give ``x``)."""
    names = []
    for data in files.values():
        m = re.search(rb'<mujoco\s[^>]*model="([^"]*)"', data)
        if m:
            n = m.group(1).decode(errors="replace").strip()
            names.append(n[:-len(" scene")] if n.endswith(" scene") else n)
    return sorted(set(names))


def read_ident_log(path: str | pathlib.Path) -> IdentLog:
    """Read one log for a calibration.

    Raises
    ------
    LogError
        The file is missing, not MCAP, lacks a needed field, has too few ticks,
        an irregular clock, or does not start at rest.
    """
    p = pathlib.Path(path)
    if not p.is_file():
        raise LogError(f"{p}: no such file")
    try:
        log = read_log(p)
    except NotMcapError as e:
        raise LogError(f"{p}: not a readable MCAP log ({e})") from None
    if log.topic("/hybrid/tick") is None:
        raise LogError(f"{p}: no tick channel /hybrid/tick (is it a run log of this project?)")
    d = log.ticks
    for name in REQUIRED_FIELDS:
        if name not in d:
            raise LogError(f"{p}: the tick channel has no field '{name}' (fields: {', '.join(d)}); "
                           f"a calibration needs {', '.join(REQUIRED_FIELDS)}")
        if d[name].ndim != 1:
            raise LogError(f"{p}: field '{name}' has {d[name].shape[1]} values per tick; "
                           "a calibration handles one interface DOF")
    status_all = np.asarray(d.get("status", np.zeros_like(d["t"])), float).astype(np.int64)
    fresh = (status_all & _STALE) == 0        # a repeated measurement (lost packet): its time is the host's guess
    t = np.asarray(d["t"], float)[fresh]
    if t.size < MIN_TICKS:
        raise LogError(f"{p}: {t.size} fresh measurements, a calibration needs at least {MIN_TICKS}")
    cfg = None
    text = log.attachments.get("config.toml")
    if text:
        try:
            cfg = loads_config(text)
        except ConfigError as e:
            raise LogError(f"{p}: its config.toml does not load: {e}") from None
    steps = np.diff(t)
    dt = float(np.median(steps))
    if cfg is not None and abs(cfg.run.dt - dt) > 1e-6 * cfg.run.dt:
        raise LogError(f"{p}: ticks {dt:.6g} s apart, its configuration says run.dt = {cfg.run.dt} s")
    if cfg is not None:
        dt = cfg.run.dt
    if not dt > 0:
        raise LogError(f"{p}: the rig time 't' does not advance")
    k = np.rint((t - t[0]) / dt).astype(np.int64)
    if np.any(np.diff(k) <= 0) or np.any(np.abs((t - t[0]) / dt - k) > 0.25):
        raise LogError(f"{p}: the rig time 't' is not on a clock of {dt:g} s (going back, or off the grid)")
    n = int(k[-1]) + 1
    u = np.empty(n)
    y = np.full(n, np.nan)
    f = np.full(n, np.nan)
    valid = np.zeros(n, bool)
    u_rows = np.asarray(d["u"], float)[fresh]
    # a missed sample: the demand between two rows is interpolated (the host kept sending commands that
    # followed its signal; a target projects a late command along its slope)
    u[:] = np.interp(np.arange(n), k, u_rows)
    y[k] = np.asarray(d["y_exp"], float)[fresh]
    f[k] = np.asarray(d["force"], float)[fresh]
    valid[k] = True
    valid &= np.isfinite(y) & np.isfinite(f) & np.isfinite(u)
    if int(valid.sum()) < MIN_TICKS:
        raise LogError(f"{p}: {int(valid.sum())} fresh measurements, a calibration needs at least {MIN_TICKS}")
    if not np.all(np.isfinite(u)):
        raise LogError(f"{p}: the demand 'u' is not finite everywhere")
    y0 = y[valid][0]
    if abs(y0) > START_TOLERANCE_M or abs(u[0]) > START_TOLERANCE_M:
        raise LogError(f"{p}: starts at y_exp = {y0:.4g} m, demand {u[0]:.4g} m; the replay starts at rest at "
                       f"the rig's centre (|y| <= {START_TOLERANCE_M} m)")
    meta = log.metadata.get("run", {})
    signal = meta.get("signal", "") or ("hybrid test" if "phase" in d else "")
    mjcf = {k_: v for k_, v in log.attachments.items() if k_.startswith("mjcf/")}
    return IdentLog(path=p, name=p.stem, dt=dt, u=u, y=y, f=f, valid=valid, config=cfg,
                    model_names=mjcf_model_names(mjcf), signal=signal,
                    sha256=hashlib.sha256(p.read_bytes()).hexdigest(), complete=log.complete)
