"""``rig characterize``: identify the simulated rig the way the paper's lab would.

(a) Quasi-static stroke: a slow triangle demand through the drive, load-cell
    force against encoder position, least-squares fit of Eq. (16),
    ``f = k x + k3 x^3``, printed against Table 3 (k = 1950 N/m,
    k3 = 1.4e6 N/m^3) with the error in %.
(b) Frequency response of the actuation system, demand -> encoder position,
    by stepped sine and lock-in (least-squares) demodulation: magnitude,
    phase, -3 dB bandwidth.

Outputs in ``--out DIR``: ``characterize.json`` (both parts),
``force_displacement.png``, ``bode.png``, ``frequency_response.csv``.

MuJoCo is used directly: model + data, :meth:`CascadedDrive.bind`,
:meth:`CascadedDrive.step` before every ``mj_step`` (as
:class:`rig.sim.rig.SimRig` does). Sensor values are the model's ideal
sensors, the encoder quantized to the drive's resolution.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib
import sys
import time

import mujoco
import numpy as np

from models_mjcf import model_path
from rig.sim.drives.cascaded import CascadedDrive

__all__ = ["TABLE3_K", "TABLE3_K3", "fit_cubic", "quasi_static", "frequency_response",
           "bandwidth_3db", "register", "run", "main"]

#: Table 3 read in SI (the paper prints 1.95 N/mm and 0.0014 N/mm^3 with "N/m" units)
TABLE3_K = 1950.0        # [N/m]
TABLE3_K3 = 1.4e6        # [N/m^3]


def _setup(model: str, drive_params: dict | None):
    m = mujoco.MjModel.from_xml_path(str(model_path(model)))
    d = mujoco.MjData(m)
    drive = CascadedDrive(**(drive_params or {}))
    drive.bind(m, d)
    for name in ("load_cell", "encoder"):
        if mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, name) < 0:
            raise ValueError(f"model '{model}' has no sensor '{name}'")
    return m, d, drive


def _sensor_adr(m, name: str) -> int:
    return int(m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, name)])


def _restart(m, d, drive) -> None:
    mujoco.mj_resetData(m, d)
    mujoco.mj_forward(m, d)
    drive.reset()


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
    m, d, drive = _setup(model, drive_params)
    _restart(m, d, drive)
    h = m.opt.timestep
    n = int(round(cycles / freq_hz / h))
    every = max(1, int(round(1.0 / (record_hz * h))))
    ix, iF = _sensor_adr(m, "encoder"), _sensor_adr(m, "load_cell")
    sd = d.sensordata
    res = drive.encoder_resolution_m
    period = 1.0 / freq_hz
    xs = np.empty(n // every + 1)
    fs = np.empty_like(xs)
    ds = np.empty_like(xs)
    k = 0
    step, mj_step = drive.step, mujoco.mj_step
    for i in range(n):
        t = i * h
        ph = (t / period + 0.25) % 1.0          # triangle: 0 at t = 0, rising
        u = amplitude_m * (4.0 * ph - 1.0 if ph < 0.5 else 3.0 - 4.0 * ph)
        step(t, u)
        mj_step(m, d)
        if i % every == 0:
            x = sd[ix]
            xs[k] = round(x / res) * res if res > 0 else x
            fs[k] = sd[iF]
            ds[k] = u
            k += 1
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
    m, d, drive = _setup(model, drive_params)
    h = m.opt.timestep
    ix = _sensor_adr(m, "encoder")
    sd = d.sensordata
    res = drive.encoder_resolution_m
    step, mj_step = drive.step, mujoco.mj_step
    H = []
    for f in freqs_hz:
        w = 2.0 * math.pi * f
        n_settle = max(settle_cycles, int(math.ceil(min_settle_s * f)))
        n0 = int(round(n_settle / f / h))
        n1 = int(round((n_settle + measure_cycles) / f / h))
        _restart(m, d, drive)
        every = max(1, (n1 - n0) // 4000)
        ts, xs, us = [], [], []
        for i in range(n1):
            t = i * h
            u = amplitude_m * math.sin(w * t)
            step(t, u)
            mj_step(m, d)
            if i >= n0 and i % every == 0:
                x = sd[ix]
                ts.append(t + h)         # the position after the step
                xs.append(round(x / res) * res if res > 0 else x)
                us.append(amplitude_m * math.sin(w * (t + h)))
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


# -- figures -----------------------------------------------------------------
def _plot_force_displacement(qs: dict, path: pathlib.Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 4.4))
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    x = qs["x_m"] * 1e3
    ax.plot(x, qs["force_n"], ".", ms=1.5, color="0.4", label="simulated load cell")
    xx = np.linspace(x.min(), x.max(), 200) / 1e3
    k, k3 = qs["k_n_per_m"], qs["k3_n_per_m3"]
    ax.plot(xx * 1e3, k * xx + k3 * xx ** 3, "-", color="C0",
            label=f"LS fit: k = {k:.0f} N/m, k3 = {k3:.3g} N/m³")
    ax.plot(xx * 1e3, TABLE3_K * xx + TABLE3_K3 * xx ** 3, "--", color="C3",
            label="Table 3: k = 1950 N/m, k3 = 1.4e6 N/m³")
    ax.set_xlabel("encoder position [mm]")
    ax.set_ylabel("load-cell force λ [N]")
    ax.set_title("Quasi-static stroke of the cubic spring")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _plot_bode(fr: dict, path: pathlib.Path) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(6.4, 5.6))
    FigureCanvasAgg(fig)
    a1, a2 = fig.subplots(2, 1, sharex=True)
    f = fr["freq_hz"]
    a1.semilogx(f, fr["magnitude_db"], "o-", ms=3)
    a1.axhline(-3.0103, color="0.5", ls=":", lw=1)
    bw = fr["bandwidth_3db_hz"]
    if bw is not None:
        a1.axvline(bw, color="C3", ls="--", lw=1, label=f"-3 dB at {bw:.1f} Hz")
        a1.legend(fontsize=8)
    a1.set_ylabel("magnitude [dB]")
    a1.set_title(f"Demand → position, {fr['amplitude_m'] * 1e3:g} mm stepped sine")
    a1.grid(True, which="both", alpha=0.3)
    a2.semilogx(f, fr["phase_deg"], "o-", ms=3)
    a2.set_ylabel("phase [deg]")
    a2.set_xlabel("frequency [Hz]")
    a2.grid(True, which="both", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {k: _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


# -- command line ------------------------------------------------------------
def _parse_params(items) -> dict:
    out = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--drive-param: expected KEY=VALUE, got '{item}'")
        k, v = item.split("=", 1)
        try:
            out[k.strip()] = float(v)
        except ValueError:
            out[k.strip()] = v.strip()
    return out


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="out/characterize", help="output folder (default: %(default)s)")
    p.add_argument("--model", default="linear_rig", help="model name or MJCF path (default: %(default)s)")
    p.add_argument("--quick", action="store_true", help="shorter runs (for tests)")
    p.add_argument("--drive-param", action="append", metavar="KEY=VALUE",
                   help="CascadedDrive parameter (repeatable), e.g. kp_pos=150")
    p.add_argument("--amplitude-mm", type=float, default=1.0,
                   help="stepped-sine demand amplitude [mm] (default: %(default)s)")


def register(subparsers) -> argparse.ArgumentParser:
    """Add the ``characterize`` subcommand to a ``rig`` CLI (sets ``func``)."""
    p = subparsers.add_parser("characterize", help="quasi-static spring fit and drive frequency response",
                              description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    p.set_defaults(func=run)
    return p


def run(args) -> int:
    """Run both characterizations; write JSON, CSV and PNGs to ``args.out``."""
    t0 = time.perf_counter()
    params = _parse_params(getattr(args, "drive_param", None))
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    quick = bool(getattr(args, "quick", False))
    model = getattr(args, "model", "linear_rig")
    amp = float(getattr(args, "amplitude_mm", 1.0)) * 1e-3

    qs = quasi_static(model, params, amplitude_m=0.025, freq_hz=0.25 if quick else 0.1)
    print("quasi-static stroke: triangle +/-25 mm at %.2f Hz, fit over %.2f..%.2f mm"
          % (qs["freq_hz"], qs["fit_range_m"][0] * 1e3, qs["fit_range_m"][1] * 1e3))
    print("  k  = %10.1f N/m    Table 3: %10.1f N/m    error %+6.2f %%"
          % (qs["k_n_per_m"], TABLE3_K, qs["error_k_pct"]))
    print("  k3 = %10.4g N/m^3  Table 3: %10.4g N/m^3  error %+6.2f %%"
          % (qs["k3_n_per_m3"], TABLE3_K3, qs["error_k3_pct"]))
    print("  rms residual %.3f N" % qs["rms_residual_n"])

    n_f = 8 if quick else 18
    freqs = np.round(np.logspace(0, math.log10(50.0), n_f), 3)
    fr = frequency_response(freqs, model, params, amplitude_m=amp,
                            settle_cycles=2, measure_cycles=2 if quick else 3,
                            min_settle_s=0.05 if quick else 0.1)
    bw = fr["bandwidth_3db_hz"]
    print("frequency response demand -> position (%g mm): -3 dB bandwidth %s"
          % (amp * 1e3, "above 50 Hz" if bw is None else f"{bw:.1f} Hz"))
    for f, mdb, ph in zip(fr["freq_hz"], fr["magnitude_db"], fr["phase_deg"]):
        print(f"  {f:7.3f} Hz  {mdb:+7.2f} dB  {ph:+7.1f} deg")

    _plot_force_displacement(qs, out / "force_displacement.png")
    _plot_bode(fr, out / "bode.png")
    with open(out / "frequency_response.csv", "w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["freq_hz", "magnitude", "magnitude_db", "phase_deg"])
        for row in zip(fr["freq_hz"], fr["magnitude"], fr["magnitude_db"], fr["phase_deg"]):
            w.writerow([f"{v:.6g}" for v in row])
    drive = CascadedDrive(**params)
    summary = {
        "model": str(model_path(model)),
        "drive": drive.describe(),
        "quasi_static": {k: v for k, v in qs.items() if k not in ("x_m", "force_n", "demand_m")},
        "frequency_response": fr,
        "wall_time_s": time.perf_counter() - t0,
    }
    (out / "characterize.json").write_text(json.dumps(_jsonable(summary), indent=2))
    print(f"wrote {out}/characterize.json, force_displacement.png, bode.png, frequency_response.csv "
          f"({summary['wall_time_s']:.1f} s)")
    return 0


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="rig characterize", description=__doc__.split("\n\n")[0])
    _add_arguments(p)
    return run(p.parse_args(argv))


if __name__ == "__main__":
    sys.exit(main())
