#!/usr/bin/env python3
"""Fig. 8 of the paper on the simulated rig: the cubic spring and the harmonics in the basis.

A 0.5 Hz excitation large enough that the cubic spring of models_mjcf/linear_rig
shows (about 17 mm at the interface, inside the +/-25 mm stroke) is run with
n_Omega = 1, 2 and 3 harmonics in the basis W[k] (Omega_k = k Omega_0). Each run
identifies its own P_gu (one block per harmonic), rests 1 s and adapts. From
the MCAP logs: the amplitudes of the 1st-5th harmonics of the gap (and of
y_vir, y_exp) over the last two excitation periods, and the time plots of
y_vir against y_exp. Configuration: configs/harmonics.toml.

    python experiments/harmonics.py [--quick] [--out DIR] [--set KEY=VALUE ...]

``adaptation.n_harmonics`` is set per run (N_HARMONICS); --set overrides
everything else, for every run.
"""
from __future__ import annotations

import math
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from controller.identification import fit_harmonics  # noqa: E402
from experiments.lib import (Progress, RunSpec, experiment_parser, experiment_setup, make_config,  # noqa: E402
                             n_jobs_for, report, run_all, save_figure, write_summary)
from experiments.lib import adaptation_ticks as _adaptation_ticks  # noqa: E402

BASE_CONFIG = ROOT / "configs" / "harmonics.toml"
N_HARMONICS = (1, 2, 3)
N_SPECTRUM = 5           # harmonics of the gap reported
SPECTRUM_PERIODS = 2     # excitation periods at the end of the run that are analysed
QUICK = {"identification": {"settle_s": 2.0, "record_s": 2.0},
         "run": {"duration_s": 12.0}, "excitation": {"ramp_s": 4.0}}


def adaptation_ticks(path) -> dict:
    """The adaptation phase of a log as 1-D arrays; ``t`` keeps the log's time."""
    return _adaptation_ticks(path, ("y_vir", "y_exp", "gap", "u", "power_in", "violation"), rebase=False)


def spectrum(d: dict, cfg: dict, periods: int = SPECTRUM_PERIODS, n_harm: int = N_SPECTRUM) -> dict:
    """Amplitudes [m] of harmonics 1..n_harm of gap, y_vir and y_exp over the last ``periods`` periods.

    Least-squares (lock-in) fit of an offset and the harmonics on the global
    time of the samples (controller.identification.fit_harmonics).
    """
    f0 = cfg.excitation.frequency_hz
    n = int(round(periods / (f0 * cfg.run.dt)))
    t = d["t"][-n:]
    om = 2 * math.pi * f0 * np.arange(1, n_harm + 1)
    out = {k: np.abs(fit_harmonics(t, d[k][-n:], om)).tolist() for k in ("gap", "y_vir", "y_exp")}
    g = d["gap"][-n:]
    out["gap_max_abs"] = float(np.abs(g).max())
    out["gap_mean"] = float(g.mean())
    return out


def make_figures(out: pathlib.Path, data: dict) -> list[pathlib.Path]:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ns = sorted(data)
    figs = []
    fig, axes = plt.subplots(len(ns), 2, figsize=(12, 3.0 * len(ns)), squeeze=False,
                             gridspec_kw={"width_ratios": [1.6, 1]})
    for i, n in enumerate(ns):
        d, cfg, sp = data[n]
        f0 = cfg.excitation.frequency_hz
        m = int(round(SPECTRUM_PERIODS / (f0 * cfg.run.dt)))
        t = d["t"][-m:] - d["t"][-m]
        ax = axes[i][0]
        ax.plot(t, 1e3 * d["y_vir"][-m:], label=r"$y^{VIR}$")
        ax.plot(t, 1e3 * d["y_exp"][-m:], "--", label=r"$y^{EXP}$")
        ax.plot(t, 1e3 * d["gap"][-m:], lw=0.8, label="gap")
        ax.set_ylabel("mm")
        ax.set_title(f"$n_\\Omega$ = {n}: last {SPECTRUM_PERIODS} periods", fontsize=9)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, loc="upper right")
        ax = axes[i][1]
        k = np.arange(1, N_SPECTRUM + 1)
        ax.bar(k - 0.2, np.maximum(1e6 * np.array(sp["gap"]), 1e-3), 0.4, label="gap")
        ax.bar(k + 0.2, np.maximum(1e6 * np.array(sp["y_vir"]), 1e-3), 0.4, label=r"$y^{VIR}$", alpha=0.6)
        ax.set_yscale("log")
        ax.set_ylabel(r"amplitude [$\mu$m]")
        ax.set_xticks(k)
        ax.grid(True, alpha=0.3, axis="y")
        ax.legend(fontsize=7)
    axes[-1][0].set_xlabel("t [s]")
    axes[-1][1].set_xlabel(r"harmonic of $\Omega_0$")
    fig.suptitle(f"Interface displacements at {f0:g} Hz for 1-{ns[-1]} harmonics in the basis (cf. Fig. 8)",
                 fontsize=11)
    figs.append(save_figure(fig, out / "fig8_harmonics.png", dpi=100))
    # the gap spectra side by side
    fig, ax = plt.subplots(figsize=(7, 3.8))
    w = 0.8 / len(ns)
    for j, n in enumerate(ns):
        sp = data[n][2]
        ax.bar(np.arange(1, N_SPECTRUM + 1) + (j - (len(ns) - 1) / 2) * w,
               np.maximum(1e6 * np.array(sp["gap"]), 1e-3), w, label=f"$n_\\Omega$ = {n}")
    ax.set_yscale("log")
    ax.set_xlabel(r"harmonic of $\Omega_0$")
    ax.set_ylabel(r"gap amplitude [$\mu$m]")
    ax.set_xticks(np.arange(1, N_SPECTRUM + 1))
    ax.grid(True, alpha=0.3, axis="y")
    ax.legend(fontsize=8)
    ax.set_title("Spectrum of the interface gap (last periods)", fontsize=10)
    figs.append(save_figure(fig, out / "fig8_gap_spectrum.png", dpi=100))
    return figs


def main(argv=None) -> int:
    parser = experiment_parser(__doc__.splitlines()[1], default_out="out/harmonics")
    args = parser.parse_args(argv)
    t_start = time.perf_counter()
    base, _, out = experiment_setup(args, BASE_CONFIG, QUICK)
    specs = [RunSpec(f"harmonics_n{n}", make_config(args, base, f"adaptation.n_harmonics={n}"), out,
                     realtime=args.realtime, tags={"n": n}) for n in N_HARMONICS]
    by_name = run_all(specs, n_jobs_for(args), Progress(len(specs)))
    results = {s.tags["n"]: by_name[s.name] for s in specs}
    cfgs = {s.tags["n"]: s.cfg for s in specs}

    data, rows = {}, []
    for n in N_HARMONICS:
        r, cfg = results[n], cfgs[n]
        row = {"n_harmonics": n, "stop_reason": r.stop_reason, "message": r.message,
               "violations": r.metrics.get("violations"),
               "min_power_in_w": r.metrics.get("min_power_in_w"),
               "log": pathlib.Path(r.log_path).name if r.log_path else None}
        if r.log_path:
            d = adaptation_ticks(r.log_path)
            if len(d["t"]) >= int(round(SPECTRUM_PERIODS / (cfg.excitation.frequency_hz * cfg.run.dt))):
                sp = spectrum(d, cfg)
                data[n] = (d, cfg, sp)
                row.update({f"gap_h{k + 1}_um": 1e6 * a for k, a in enumerate(sp["gap"])})
                row.update({f"y_vir_h{k + 1}_um": 1e6 * a for k, a in enumerate(sp["y_vir"])})
                row.update({f"y_exp_h{k + 1}_um": 1e6 * a for k, a in enumerate(sp["y_exp"])})
                row["gap_max_abs_um"] = 1e6 * sp["gap_max_abs"]
                row["gap_mean_um"] = 1e6 * sp["gap_mean"]
                row["y_exp_amp_mm"] = 1e3 * sp["y_exp"][0]
        rows.append(row)
    ref = rows[0]
    for row in rows:
        for k in (2, 3):
            a, b = row.get(f"gap_h{k}_um"), ref.get(f"gap_h{k}_um")
            row[f"gap_h{k}_vs_n1"] = a / b if a is not None and b else None
    cols = [("n_harmonics", "n_Ω"), ("stop_reason", "stop reason"), ("y_exp_amp_mm", "y_exp 1st harm. [mm]"),
            *[(f"gap_h{k}_um", f"gap h{k} [µm]") for k in range(1, N_SPECTRUM + 1)],
            ("gap_h2_vs_n1", "h2 / h2(n_Ω=1)"), ("gap_h3_vs_n1", "h3 / h3(n_Ω=1)"),
            ("gap_max_abs_um", "max abs gap [µm]"), ("y_vir_h3_um", "y_vir h3 [µm]"),
            ("y_exp_h3_um", "y_exp h3 [µm]"), ("violations", "ticks P_in<P_lim")]
    c0 = cfgs[N_HARMONICS[0]]
    notes = (f"Excitation {c0.excitation.amplitude_n[0]:g} N at {c0.excitation.frequency_hz:g} Hz "
             f"(ramped over {c0.excitation.ramp_s:g} s), run.dt = {c0.run.dt:g} s, adaptation "
             f"{c0.run.duration_s:g} s with μ = {c0.adaptation.mu_init:g}/s, supervisor "
             f"{'on' if c0.supervisor.enabled else 'off'}, peak filter Q = {c0.peak_filter.q:g}. "
             f"Harmonic amplitudes: least-squares fit over the last {SPECTRUM_PERIODS} excitation periods. "
             "Ticks P_in<P_lim are counted by the loop even without supervision.")
    figs = make_figures(out, data) if data else []
    md, js = write_summary(out, rows, cols, "Harmonics in the basis (paper Fig. 8) on the simulated rig", notes,
                           extra={"config": str(BASE_CONFIG), "quick": bool(args.quick),
                                  "wall_time_s": time.perf_counter() - t_start})
    report([md, js, *figs], t_start)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
