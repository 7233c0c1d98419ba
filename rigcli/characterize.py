"""``rig characterize``: identify the simulated rig the way the paper's lab would.

(a) Quasi-static stroke: Eq. (16) fitted to load-cell force against encoder
    position, printed against Table 3 (k = 1950 N/m, k3 = 1.4e6 N/m^3) with the
    error in %. (b) Frequency response of the actuation system, demand ->
    encoder position, -3 dB bandwidth. The runs are :mod:`rig.sim.characterize`'s.

Outputs in ``--out DIR``: ``characterize.json`` (both parts),
``force_displacement.png``, ``bode.png``, ``frequency_response.csv``.
"""
from __future__ import annotations

import argparse
import csv
import json
import math
import pathlib
import sys
import time

import numpy as np

from models_mjcf import model_path
from rig.sim.characterize import (TABLE3_K, TABLE3_K3, bandwidth_3db, fit_cubic, frequency_response,
                                  quasi_static)
from rig.sim.drives.cascaded import CascadedDrive

__all__ = ["TABLE3_K", "TABLE3_K3", "fit_cubic", "quasi_static", "frequency_response",
           "bandwidth_3db", "register", "run", "main"]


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
