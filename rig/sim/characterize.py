"""Characterization runs of the simulated rig, as the paper's lab would do them on its real rig.

(a) Quasi-static stroke: a slow triangle demand through the drive, load-cell
    force against encoder position, least-squares fit of Eq. (16),
    ``f = k x + k3 x^3``.
(b) Frequency response of the actuation system, demand -> encoder position,
    by stepped sine and lock-in (least-squares) demodulation: magnitude,
    phase, -3 dB bandwidth.

Both drive a :class:`rig.sim.SimRig` at the model's physics step (one
demand per physics step), with ideal sensors except the encoder, quantized
to the drive's resolution; nothing here steps MuJoCo by itself.
"""
from __future__ import annotations

import math

import numpy as np

from rig.driver import Command
from rig.sim.rig import SimRig, load_model
from testconfig.schema import RigConfig, SensorParams, Sensors

__all__ = ["TABLE3_K", "TABLE3_K3", "fit_cubic", "quasi_static", "frequency_response", "bandwidth_3db",
           "characterization_rig"]

#: Table 3 read in SI (the paper prints 1.95 N/mm and 0.0014 N/mm^3 with "N/m" units)
TABLE3_K = 1950.0        # [N/m]
TABLE3_K3 = 1.4e6        # [N/m^3]


def characterization_rig(model: str = "linear_rig", drive_params: dict | None = None) -> tuple[SimRig, float]:
    """A configured and active SimRig stepping at the model's physics step; returns ``(rig, h)``.

    The cascaded drive with ``drive_params`` on top of its defaults; the encoder
    quantized to the drive's ``encoder_resolution_m``, the load cell ideal.
    """
    from rig.sim.drives.cascaded import CascadedDrive
    drive = CascadedDrive(**(drive_params or {}))
    rig_cfg = RigConfig(model=model, drive="cascaded", drive_params=drive.params,
                        sensors=Sensors(position=SensorParams(resolution=drive.params.encoder_resolution_m)))
    h = float(load_model(model)[1].opt.timestep)
    rig = SimRig(rig_cfg, dt=h)
    rig.configure()
    rig.activate()
    return rig, h


def _step(rig: SimRig, cmd: Command, u: float) -> None:
    cmd.position_demand[0] = u
    rig.write(cmd)


def fit_cubic(x: np.ndarray, f: np.ndarray) -> tuple[float, float, float]:
    """Least-squares fit of Eq. (16), ``f = k x + k3 x^3``.

    Returns ``(k [N/m], k3 [N/m^3], rms residual [N])``.
    """
    x = np.asarray(x, float)
    f = np.asarray(f, float)
    s = max(float(np.max(np.abs(x))), 1e-12)   # scale for conditioning
    A = np.column_stack([x / s, (x / s) ** 3])
    c, *_ = np.linalg.lstsq(A, f, rcond=None)
    k, k3 = c[0] / s, c[1] / s ** 3
    res = f - (k * x + k3 * x ** 3)
    return float(k), float(k3), float(np.sqrt(np.mean(res ** 2)))


def quasi_static(model: str = "linear_rig", drive_params: dict | None = None,
                 amplitude_m: float = 0.025, freq_hz: float = 0.1, cycles: int = 1,
                 record_hz: float = 1000.0) -> dict:
    """Slow triangle demand ``+/-amplitude_m`` at ``freq_hz``; fit load-cell force vs encoder position.

    The triangle starts at 0 going up; ``cycles`` full periods are recorded
    (encoder quantized to the drive's resolution, load cell along the
    stroke). Returns the data and the fit.
    """
    rig, h = characterization_rig(model, drive_params)
    n = int(round(cycles / freq_hz / h))
    every = max(1, int(round(1.0 / (record_hz * h))))
    period = 1.0 / freq_hz
    xs = np.empty(n // every + 1)
    fs = np.empty_like(xs)
    ds = np.empty_like(xs)
    k = 0
    cmd = Command(position_demand=np.zeros(1))
    meas = rig.read()
    for i in range(n):
        t = i * h
        ph = (t / period + 0.25) % 1.0          # triangle: 0 at t = 0, rising
        u = amplitude_m * (4.0 * ph - 1.0 if ph < 0.5 else 3.0 - 4.0 * ph)
        _step(rig, cmd, u)
        if i % every == 0:
            xs[k] = meas.position[0]
            fs[k] = meas.force[0]
            ds[k] = u
            k += 1
    rig.close()
    xs, fs, ds = xs[:k], fs[:k], ds[:k]
    kk, k3, rms = fit_cubic(xs, fs)
    return {
        "amplitude_m": amplitude_m, "freq_hz": freq_hz, "cycles": cycles,
        "fit_range_m": [float(xs.min()), float(xs.max())],
        "k_n_per_m": kk, "k3_n_per_m3": k3, "rms_residual_n": rms,
        "table3": {"k_n_per_m": TABLE3_K, "k3_n_per_m3": TABLE3_K3},
        "error_k_pct": 100.0 * (kk / TABLE3_K - 1.0),
        "error_k3_pct": 100.0 * (k3 / TABLE3_K3 - 1.0),
        "max_tracking_error_m": float(np.max(np.abs(xs - ds))),
        "x_m": xs, "force_n": fs, "demand_m": ds,
    }


def _lockin(t: np.ndarray, y: np.ndarray, w: float) -> complex:
    """Complex amplitude of ``y`` at angular frequency ``w`` (least squares with offset)."""
    A = np.column_stack([np.cos(w * t), np.sin(w * t), np.ones_like(t)])
    c, *_ = np.linalg.lstsq(A, y, rcond=None)
    return complex(c[0], -c[1])


def frequency_response(freqs_hz, model: str = "linear_rig", drive_params: dict | None = None,
                       amplitude_m: float = 1e-3, settle_cycles: int = 2, measure_cycles: int = 3,
                       min_settle_s: float = 0.1) -> dict:
    """Stepped-sine response from the position demand to the (quantized) encoder position.

    Each frequency starts from rest (``mj_resetData``, drive reset) with the
    demand ``amplitude_m sin(2 pi f t)``; after ``settle_cycles`` (at least
    ``min_settle_s``) the demand and the position are demodulated over
    ``measure_cycles`` whole periods.
    """
    H = []
    cmd = Command(position_demand=np.zeros(1))
    for f in freqs_hz:
        rig, h = characterization_rig(model, drive_params)      # each frequency from rest
        meas = rig.read()
        w = 2.0 * math.pi * f
        n_settle = max(settle_cycles, int(math.ceil(min_settle_s * f)))
        n0 = int(round(n_settle / f / h))
        n1 = int(round((n_settle + measure_cycles) / f / h))
        every = max(1, (n1 - n0) // 4000)
        ts, xs, us = [], [], []
        for i in range(n1):
            t = i * h
            u = amplitude_m * math.sin(w * t)
            _step(rig, cmd, u)
            if i >= n0 and i % every == 0:
                ts.append(t + h)         # the position after the step
                xs.append(meas.position[0])
                us.append(amplitude_m * math.sin(w * (t + h)))
        rig.close()
        t_a = np.array(ts)
        H.append(_lockin(t_a, np.array(xs), w) / _lockin(t_a, np.array(us), w))
    H = np.array(H)
    freqs = np.asarray(freqs_hz, float)
    mag = np.abs(H)
    phase = np.unwrap(np.angle(H))
    return {"amplitude_m": amplitude_m, "freq_hz": freqs, "magnitude": mag,
            "magnitude_db": 20 * np.log10(mag), "phase_deg": np.degrees(phase),
            "bandwidth_3db_hz": bandwidth_3db(freqs, mag)}


def bandwidth_3db(freqs_hz, magnitude) -> float | None:
    """First frequency where the magnitude falls below -3 dB (log-interpolated); None if never."""
    f = np.asarray(freqs_hz, float)
    db = 20 * np.log10(np.asarray(magnitude, float))
    below = np.nonzero(db < -3.0103)[0]
    if below.size == 0:
        return None
    i = int(below[0])
    if i == 0:
        return float(f[0])
    lf0, lf1 = math.log(f[i - 1]), math.log(f[i])
    a = (-3.0103 - db[i - 1]) / (db[i] - db[i - 1])
    return float(math.exp(lf0 + a * (lf1 - lf0)))


