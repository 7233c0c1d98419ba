#!/usr/bin/env python3
"""The paper's numerical study (section 4, Figs. 5-6): Table 1 plant, Table 2 parameters.

1. One identification run (the paper's 50 s: 30 s settling + 20 s recording
   of the lock-in fit) identifies P_gu; it is saved to ``identification.json``
   and every later run loads it, as the paper's runs share one plant.
2. Sweeps of the supervisor's step sizes Delta_down a_mu, Delta_up a_gamma and
   of P_lim around Table 2, and the unsupervised run with mu_init = 10.
3. Each run writes its MCAP log; figures in the manner of Figs. 5 and 6
   (normalized by the monolithic reference system, as the paper does) are
   drawn from those logs (each run's worker reads its own back and returns
   the per-period series the figures plot), and a summary table (Markdown
   and JSON) from the runs' metrics.

    python experiments/numerical_study.py [--quick] [--out DIR] [--set KEY=VALUE ...]

Runs go in parallel (``--jobs``, default the CPU count); with ``--hil`` or
``--realtime`` they run one after the other.
"""
from __future__ import annotations

import functools
import math
import pathlib
import sys

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from controller.identification import response_from_p_gu  # noqa: E402
from controller.plants import lumped_mass_gap_response  # noqa: E402
from controller.reference import reference_metrics_joined  # noqa: E402
from experiments.lib import (Progress, RunSpec, block_reduce, experiment_parser, experiment_setup,  # noqa: E402
                             fail, make_config, n_jobs_for, period_ticks, prepare_figures, render_figures, report,
                             run_all, save_figure, write_summary)
from runner.build import p_gu_of, save_p_gu  # noqa: E402
from runner.metrics import FINAL_PERIODS  # noqa: E402

BASE_CONFIG = ROOT / "configs" / "numerical_study.toml"

#: the sweeps of Figs. 5 and 6; Table 2's value is in each
SWEEPS = {
    "da_mu_down": [0.0005, 0.001, 0.002, 0.005],
    "da_gamma_up": [0.001, 0.01, 0.1],
    "p_lim": [-0.5, -1.0, -2.0],
}
QUICK = {"identification": {"settle_s": 3.0, "record_s": 2.0}, "run": {"duration_s": 8.0}}


def plant_parameters(cfg) -> dict:
    """Table 1's actuator and experimental values, read from the MJCF the run uses."""
    import mujoco
    from models_mjcf import model_path
    m = mujoco.MjModel.from_xml_path(str(model_path(cfg.rig.model)))
    body = lambda n: m.body(n).mass[0]  # noqa: E731
    ten = m.tendon("exp_spring").id
    return {"m_act": float(body("actuator")), "m_exp": float(body("load_cell")),
            "d_act": float(m.dof_damping[m.joint("stroke").dofadr[0]]),
            "k_act": float(m.actuator("actuator").gainprm[0]),
            "d_exp": float(m.tendon_damping[ten]), "k_exp": float(m.tendon_stiffness[ten])}


def reference(cfg, plant: dict):
    """The monolithic reference system: virtual and experimental joined, no actuator."""
    M, D, K, G = cfg.virtual.arrays()
    return reference_metrics_joined(
        virtual=(M, D, K, G), experimental=([plant["m_exp"]], [plant["d_exp"]], [plant["k_exp"]]),
        f_ext_amp=np.array(cfg.excitation.amplitude_n), omega=cfg.omega0)


def run_plan(cfg) -> list[tuple[str, dict, dict]]:
    """(name, supervisor overrides, labels) of every run: the unsupervised one and the sweeps."""
    plan = [("unsupervised", {"enabled": False}, {"sweep": "unsupervised"})]
    seen = {}
    for key, values in SWEEPS.items():
        for val in values:
            params = {k: getattr(cfg.supervisor, k) for k in SWEEPS}
            params[key] = val
            name = "sup_" + "_".join(f"{k}={params[k]:g}" for k in SWEEPS)
            if name in seen:
                seen[name]["sweeps"].append(key)
                continue
            labels = {"sweeps": [key]}
            seen[name] = labels
            plan.append((name, dict(params), labels))
    return plan


#: the tick fields :func:`figure_series` reduces (each run keeps them in memory: ``RunSpec.keep``)
SERIES_FIELDS = ("t", "phase", "mu", "nu", "power_in", "energy_in", "gap")


def figure_series(res, period: int, p_max: float, e_max: float, y_amp: float) -> dict | None:
    """What Figs. 5 and 6 plot of one run, per excitation period of ``period`` ticks (a
    :class:`experiments.lib.RunSpec` ``reduce``: it runs in the run's worker, on the
    :data:`SERIES_FIELDS` the run kept, the same values its log holds). Times from the start of the
    adaptation phase [s]; power over ``p_max`` [W], energy over ``e_max`` [J], the gap envelope over
    ``y_amp`` [m]."""
    d = res.series
    if not d:
        return None
    sel = d["phase"] == 1
    d = {k: v[sel] for k, v in d.items()}
    t = d["t"] - d["t"][0]
    return {"mu": block_reduce(t, d["mu"], period, np.min), "nu": block_reduce(t, d["nu"], period, np.min),
            "power": block_reduce(t, d["power_in"] / p_max, period, np.min),
            "energy": (t[::period], d["energy_in"][::period] / e_max),
            "gap": block_reduce(t, np.abs(d["gap"].reshape(len(t), -1)[:, 0]) / y_amp, period, np.max)}


def make_figures(out: pathlib.Path, data: dict, plan, ref, cfg, n_jobs: int = 1) -> list[pathlib.Path]:
    """Figs. 5 and 6 of the paper for our runs, ``data[name]`` from :func:`figure_series` (on ``n_jobs``
    cores: :func:`experiments.lib.render_figures`)."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    def runs_of(key):
        rows = []
        for name, over, labels in plan:
            if key in labels.get("sweeps", []):
                rows.append((over[key], name))
        return sorted(rows)

    sym = {"da_mu_down": r"$\Delta_\downarrow a_\mu$", "da_gamma_up": r"$\Delta_\uparrow a_\gamma$",
           "p_lim": r"$P_{lim}$ [W]"}

    def fig5():
        """The adaptation gain for the three sweeps."""
        fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
        for ax, key in zip(axes, SWEEPS):
            for val, name in runs_of(key):
                if name in data:
                    tt, mu = data[name]["mu"]
                    ax.plot(tt, np.maximum(mu, 1e-6), label=f"{sym[key]} = {val:g}")
            ax.set_ylabel(r"$\mu$ [1/s] (floor 1e-6)")
            ax.set_yscale("log")
            ax.legend(fontsize=8)
            ax.grid(True, alpha=0.3)
            ax.set_title(f"adaptation gain, sweep of {sym[key]} (others as Table 2)", fontsize=9)
        axes[-1].set_xlabel("time in adaptation phase [s]")
        return [save_figure(fig, out / "fig5_adaptation_gain.png", dpi=110)]

    def fig6():
        """Leakage, power inflow, energy inflow and gap envelope for the Delta_down a_mu sweep."""
        fig, axes = plt.subplots(4, 1, figsize=(8, 11), sharex=True)
        for val, name in runs_of("da_mu_down"):
            if name not in data:
                continue
            d = data[name]
            lab = f"{sym['da_mu_down']} = {val:g}"
            axes[0].plot(*d["nu"], label=lab)
            axes[1].plot(*d["power"], label=lab)
            axes[2].plot(*d["energy"], label=lab)
            axes[3].semilogy(*d["gap"], label=lab)
        if "unsupervised" in data:
            axes[3].semilogy(*data["unsupervised"]["gap"], "k--", label="unsupervised")
        axes[0].set_ylabel(r"leakage $\nu$ (min per period)")
        axes[1].set_ylabel(r"$P_{in}^{ACT} / P^{REF}_{in,max}$")
        axes[1].axhline(cfg.supervisor.p_lim / ref.p_max, color="r", lw=0.8, ls=":", label=r"$P_{lim}$")
        axes[2].set_ylabel(r"$E_{in}^{ACT} / E^{REF}_{max}$")
        axes[3].set_ylabel(r"envelope $|g| / y^{REF}_{amp}$")
        axes[3].set_xlabel("time in adaptation phase [s]")
        for ax in axes:
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
        return [save_figure(fig, out / "fig6_power_and_gap.png", dpi=110)]

    return render_figures([fig5, fig6], n_jobs)


def identify(args, base: dict, cfg, out: pathlib.Path, progress: Progress) -> np.ndarray:
    """P_gu for every run: identified in one run of its own (or as ``identification.source`` gives it)."""
    if cfg.identification.source != "identify":
        return p_gu_of(cfg)
    spec = RunSpec("identification", cfg, out, identify_only=True, realtime=args.realtime,
                   attempts=3 if args.hil else 1)
    res = run_all([spec], 1, progress)["identification"]
    if res.p_gu is None:
        fail(f"identification stopped: {res.stop_reason}: {res.message}", 1)
    return np.array(res.p_gu)


def main(argv=None) -> int:
    parser = experiment_parser(__doc__.splitlines()[1], default_out="out/numerical_study")
    args = parser.parse_args(argv)
    base, cfg, out = experiment_setup(args, BASE_CONFIG, QUICK)
    plan = run_plan(cfg)
    progress = Progress(len(plan) + 1)
    plant = plant_parameters(cfg)
    ref = reference(cfg, plant)

    # 1. identification, shared by all runs
    p_gu = identify(args, base, cfg, out, progress)
    H_id = response_from_p_gu(p_gu, cfg.adaptation.n_harmonics, 1)[0, 0, 0]
    M, D, K, G = cfg.virtual.arrays()
    H_an = lumped_mass_gap_response(M, D, K, G, plant, cfg.omega0)[0, 0]
    ident = {"H_identified": [H_id.real, H_id.imag], "H_analytic": [H_an.real, H_an.imag],
             "magnitude_error": abs(H_id) / abs(H_an) - 1,
             "phase_error_deg": math.degrees(np.angle(H_id / H_an))}
    save_p_gu(out / "identification.json", p_gu, {"source": "identification run", **ident,
                                                   "plant": plant, "omega_rad_s": cfg.omega0})
    print(f"identification: |H| error {100 * ident['magnitude_error']:+.3f} %, "
          f"phase error {ident['phase_error_deg']:+.3f} deg", file=sys.stderr)

    # 2. the runs, all from the identified P_gu, normalized by the reference system
    specs = []
    for name, over, _ in plan:
        rcfg = make_config(args, base, *[f"supervisor.{k}={str(v).lower()}" for k, v in over.items()],
                           f'identification.source="file"', f'identification.file="{out / "identification.json"}"')
        specs.append(RunSpec(name, rcfg, out, p_gu=p_gu, realtime=args.realtime,
                             meta={"y_amp_ref": ref.y_amp}, y_amp=ref.y_amp,
                             reduce=functools.partial(figure_series, period=period_ticks(cfg), p_max=ref.p_max,
                                                      e_max=ref.e_max, y_amp=ref.y_amp),
                             keep=SERIES_FIELDS))
    series: dict = {}
    results = run_all(specs, n_jobs_for(args), progress, reduced=series, meanwhile=prepare_figures)

    # 3. summary and figures
    rows = []
    for name, over, labels in plan:
        r = results[name]
        m = r.metrics
        rows.append({
            "run": name, "supervised": over.get("enabled", True),
            **{k: over.get(k) for k in SWEEPS},
            "stop_reason": r.stop_reason, "diverged": r.diverged,
            "peak_gap_rel": m.get("peak_gap_rel"), "final_gap_rel": m.get("final_gap_rel"),
            "final_mu": m.get("final_mu"), "min_nu": m.get("min_nu"), "min_power_in_w": m.get("min_power_in_w"),
            "energy_out_j": m.get("energy_outflow_j"), "violations": m.get("violations"), "t_end_s": r.t_end,
            "log": pathlib.Path(r.log_path).name if r.log_path else None,
        })
    cols = [("run", "run"), ("da_mu_down", "Δ↓a_μ"), ("da_gamma_up", "Δ↑a_γ"), ("p_lim", "P_lim [W]"),
            ("diverged", "diverged"), ("peak_gap_rel", "peak gap / y_amp^REF"),
            ("final_gap_rel", "final gap / y_amp^REF"), ("final_mu", "final μ [1/s]"), ("min_nu", "lowest ν"),
            ("min_power_in_w", "lowest P_in [W]"), ("energy_out_j", "energy outflow [J]"),
            ("violations", "ticks P_in<P_lim")]
    notes = (f"Reference system (virtual and experimental joined, no actuator): y_amp^REF = "
             f"{ref.y_amp:.4e} m, P^REF_in,max = {ref.p_max:.4g} W, E^REF_max = {ref.e_max:.4g} J. "
             f"Identification: |H_u| error {100 * ident['magnitude_error']:+.3f} %, phase error "
             f"{ident['phase_error_deg']:+.3f} deg against the analytic Table 1 plant. "
             f"Adaptation phase {cfg.run.duration_s} s per run; peak gap = largest |gap| of the phase, "
             f"final gap = half the peak-to-peak gap over the last {FINAL_PERIODS} excitation periods "
             "(runner.metrics); energy outflow = -min E_in.")
    figs = make_figures(out, series, plan, ref, cfg, n_jobs_for(args))
    md, js = write_summary(out, rows, cols, "Numerical study (paper section 4, Tables 1-2)", notes, extra={
        "reference": {"y_amp_m": ref.y_amp, "p_max_w": ref.p_max, "e_max_j": ref.e_max},
        "identification": ident, "config": str(BASE_CONFIG)})
    report([md, js, *figs])
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
