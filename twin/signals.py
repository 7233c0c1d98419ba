"""The identification runs a lab does on its rig: position demands, SI, on the control period's grid.

Each signal rests at the centre for ``rest_s``, fades in over ``ramp_s``
(a raised-cosine envelope), runs, fades out and rests again, so that it
starts and ends at rest with no step in the demand. Which parameters each
one identifies: docs/calibration.md.

* :func:`chirp` - a logarithmic sine sweep of constant amplitude, ``f0_hz`` to ``f1_hz``:
  the drive's loop gains, the moving mass, the sensor delays (phase at the top of the band).
* :func:`multisine` - a sum of sines on a logarithmic grid with Schroeder phases (low crest
  factor), at a small amplitude where friction is a large part of the force: friction levels.
* :func:`slow_stroke` - a triangle over most of the stroke at a slow, constant speed: the spring
  law (k, k3) from force against position, the Coulomb / Stribeck level at each reversal.

:func:`check_demand` holds a signal to the rig's limits before anything moves.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = ["Signal", "chirp", "multisine", "slow_stroke", "make_signal", "SIGNALS", "check_demand",
           "demand_limit_m", "QUICK", "FULL"]

SIGNALS = ("chirp", "multisine", "stroke")

#: the default runs: full and quick (tests), keyword arguments of each signal
FULL = {"chirp": {"duration_s": 6.0, "amplitude_m": 1e-3, "f0_hz": 1.0, "f1_hz": 60.0},
        "multisine": {"duration_s": 6.0, "amplitude_m": 3e-4, "f0_hz": 0.5, "f1_hz": 50.0, "n_lines": 20},
        "stroke": {"duration_s": 10.0, "amplitude_m": 0.02, "freq_hz": 0.1}}
QUICK = {"chirp": {"duration_s": 3.0, "amplitude_m": 1e-3, "f0_hz": 1.0, "f1_hz": 60.0},
         "multisine": {"duration_s": 2.5, "amplitude_m": 3e-4, "f0_hz": 2.0, "f1_hz": 50.0, "n_lines": 12},
         "stroke": {"duration_s": 4.0, "amplitude_m": 0.02, "freq_hz": 0.25}}


@dataclass
class Signal:
    """A position demand sampled every ``dt``.

    Attributes
    ----------
    name : ``chirp``, ``multisine`` or ``stroke``.
    dt : sampling period [s].
    demand : (n,) position demand [m].
    params : the signal's parameters (SI), for the log.
    """

    name: str
    dt: float
    demand: np.ndarray
    params: dict = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return self.demand.size * self.dt

    @property
    def peak_m(self) -> float:
        """Largest |demand| [m]."""
        return float(np.max(np.abs(self.demand)))

    @property
    def peak_velocity_m_s(self) -> float:
        """Largest |demand rate| [m/s]."""
        return float(np.max(np.abs(np.diff(self.demand)))) / self.dt


def _envelope(n_run: int, n_ramp: int, n_rest: int) -> np.ndarray:
    """0 for ``n_rest``, a raised-cosine rise over ``n_ramp``, 1, the mirror image at the end."""
    e = np.ones(n_run)
    if n_ramp > 0:
        r = 0.5 - 0.5 * np.cos(np.pi * np.arange(n_ramp) / n_ramp)
        e[:n_ramp] = r
        e[-n_ramp:] = r[::-1]
    z = np.zeros(n_rest)
    return np.concatenate([z, e, z])


def _grid(dt: float, duration_s: float, ramp_s: float, rest_s: float) -> tuple[np.ndarray, int, int]:
    n_run = int(round(duration_s / dt))
    n_ramp = int(round(ramp_s / dt))
    n_rest = int(round(rest_s / dt))
    if n_run < 2 * n_ramp + 2:
        raise ValueError(f"duration_s = {duration_s} s is shorter than its two ramps of {ramp_s} s")
    return np.arange(n_run) * dt, n_ramp, n_rest


def chirp(dt: float, duration_s: float = 6.0, amplitude_m: float = 1e-3, f0_hz: float = 1.0, f1_hz: float = 60.0,
          ramp_s: float = 0.2, rest_s: float = 0.2) -> Signal:
    """A logarithmic sweep ``amplitude_m sin(phi(t))`` from ``f0_hz`` to ``f1_hz`` over ``duration_s``."""
    if not 0 < f0_hz < f1_hz < 0.5 / dt:
        raise ValueError(f"chirp: need 0 < f0_hz < f1_hz < Nyquist {0.5 / dt:g} Hz, got {f0_hz:g}, {f1_hz:g}")
    t, n_ramp, n_rest = _grid(dt, duration_s, ramp_s, rest_s)
    k = math.log(f1_hz / f0_hz) / duration_s
    phase = 2 * math.pi * f0_hz * (np.exp(k * t) - 1.0) / k
    u = amplitude_m * np.sin(phase)
    env = _envelope(t.size, n_ramp, n_rest)
    u = np.concatenate([np.zeros(n_rest), u, np.zeros(n_rest)]) * env
    return Signal("chirp", dt, u, {"duration_s": duration_s, "amplitude_m": amplitude_m, "f0_hz": f0_hz,
                                   "f1_hz": f1_hz, "ramp_s": ramp_s, "rest_s": rest_s})


def multisine(dt: float, duration_s: float = 6.0, amplitude_m: float = 3e-4, f0_hz: float = 0.5,
              f1_hz: float = 50.0, n_lines: int = 20, ramp_s: float = 0.2, rest_s: float = 0.2) -> Signal:
    """``n_lines`` sines log-spaced in ``[f0_hz, f1_hz]`` (on the 1/duration grid), Schroeder phases,
    scaled to a peak of ``amplitude_m``."""
    if not 0 < f0_hz < f1_hz < 0.5 / dt:
        raise ValueError(f"multisine: need 0 < f0_hz < f1_hz < Nyquist {0.5 / dt:g} Hz, got {f0_hz:g}, {f1_hz:g}")
    t, n_ramp, n_rest = _grid(dt, duration_s, ramp_s, rest_s)
    df = 1.0 / duration_s
    lines = np.unique(np.maximum(1, np.round(np.geomspace(f0_hz, f1_hz, int(n_lines)) / df))) * df
    m = lines.size
    phases = -math.pi * np.arange(1, m + 1) * np.arange(m) / m        # Schroeder
    y = np.zeros_like(t)
    for fl, ph in zip(lines, phases):
        y += np.sin(2 * math.pi * fl * t + ph)
    y *= amplitude_m / np.max(np.abs(y))
    env = _envelope(t.size, n_ramp, n_rest)
    u = np.concatenate([np.zeros(n_rest), y, np.zeros(n_rest)]) * env
    return Signal("multisine", dt, u, {"duration_s": duration_s, "amplitude_m": amplitude_m, "f0_hz": f0_hz,
                                       "f1_hz": f1_hz, "lines_hz": lines.tolist(), "ramp_s": ramp_s,
                                       "rest_s": rest_s})


def slow_stroke(dt: float, duration_s: float = 10.0, amplitude_m: float = 0.02, freq_hz: float = 0.1,
                ramp_s: float = 0.0, rest_s: float = 0.2) -> Signal:
    """A triangle ``+/-amplitude_m`` at ``freq_hz`` (speed ``4 amplitude_m freq_hz``), from the centre going up;
    ``duration_s`` is rounded to whole periods, so it ends at the centre."""
    if not freq_hz > 0:
        raise ValueError(f"stroke: freq_hz must be > 0, got {freq_hz}")
    periods = max(1, int(round(duration_s * freq_hz)))
    duration_s = periods / freq_hz
    t, n_ramp, n_rest = _grid(dt, duration_s, ramp_s, rest_s)
    ph = (t * freq_hz + 0.25) % 1.0
    tri = amplitude_m * np.where(ph < 0.5, 4.0 * ph - 1.0, 3.0 - 4.0 * ph)
    env = _envelope(t.size, n_ramp, n_rest)
    u = np.concatenate([np.zeros(n_rest), tri, np.zeros(n_rest)]) * env
    return Signal("stroke", dt, u, {"duration_s": duration_s, "amplitude_m": amplitude_m, "freq_hz": freq_hz,
                                    "speed_m_s": 4 * amplitude_m * freq_hz, "ramp_s": ramp_s, "rest_s": rest_s})


def make_signal(name: str, dt: float, **kwargs) -> Signal:
    """Signal ``name`` (one of :data:`SIGNALS`) with keyword arguments."""
    makers = {"chirp": chirp, "multisine": multisine, "stroke": slow_stroke}
    if name not in makers:
        raise ValueError(f"--signal: unknown signal '{name}' (known: {', '.join(SIGNALS)})")
    return makers[name](dt, **kwargs)


def demand_limit_m(cfg) -> float:
    """The demand a rig takes [m]: the tighter of ``rig.limits.position_m`` and the drive's stroke."""
    lim = cfg.rig.limits.position_m
    stroke = getattr(cfg.rig.drive_params, "stroke_limit_m", math.inf)
    return float(min(lim, stroke, cfg.safety.position_m))


def check_demand(sig: Signal, cfg, margin: float = 0.9) -> None:
    """``ValueError`` naming the limit when the signal leaves ``margin`` of the rig's stroke or speed."""
    lim = demand_limit_m(cfg)
    if sig.peak_m > margin * lim:
        raise ValueError(f"--amplitude-mm: the {sig.name} reaches {sig.peak_m * 1e3:.3g} mm, beyond {100 * margin:.0f} % "
                         f"of the rig's demand limit {lim * 1e3:.3g} mm (rig.limits.position_m, "
                         "rig.drive_params.stroke_limit_m, safety.position_m)")
    vlims = [v for v in (cfg.rig.limits.velocity_m_s, getattr(cfg.rig.drive_params, "velocity_limit_m_s", math.inf),
                         cfg.target.demand_rate_m_s if cfg.rig.kind == "udp" else math.inf) if math.isfinite(v)]
    if vlims and sig.peak_velocity_m_s > 0.5 * min(vlims):
        raise ValueError(f"--amplitude-mm: the {sig.name} moves at up to {sig.peak_velocity_m_s:.3g} m/s, beyond half "
                         f"the rig's velocity limit {min(vlims):.3g} m/s (rig.limits.velocity_m_s, "
                         "rig.drive_params.velocity_limit_m_s)")
