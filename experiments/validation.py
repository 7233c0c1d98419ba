#!/usr/bin/env python3
"""The paper's experimental validation (section 5, Table 4, Figs. 9-13) on the simulated rig.

The virtual component of Table 3 (1 kg, 10 N s/m, 1000 N/m) is coupled to
models_mjcf/linear_rig (cubic spring, tubular motor, cascaded drive, LuGre
guide friction) through realistic sensors (configs/validation.toml). For each
excitation of Table 4 (10 / 20 / 30 Hz at 10 / 40 / 40 N):

1. one identification run gives P_gu, shared by the two runs below;
2. the adaptation with the power-flow supervision (Algorithm 1) and without,
   from the same mu_init, chosen so that the unsupervised run is unstable;
3. unsupervised runs from Table 4's mu_init = 0.1/s upwards (where the
   adaptation turns unstable), a sensitivity sweep of Delta_down a_mu x mu_init
   around the chosen values (logs in ``sweep/``), and the supervised 10 Hz run
   with the raw (unfiltered) gap rate.

Every run writes its MCAP log; the metrics are the runner's
(:mod:`runner.metrics`), the figures (in the manner of Figs. 9-13) come from
the logs, and the summary is Markdown and JSON.

    python experiments/validation.py [--quick] [--out DIR] [--set KEY=VALUE ...]

The per-frequency values (CASES) override --config FILE; --set overrides
everything, for every run.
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

from experiments.lib import (Progress, RunSpec, block_reduce, experiment_parser, experiment_setup,  # noqa: E402
                             fail, make_config, md_table, n_jobs_for, period_ticks, prepare_figures, render_figures,
                             report, run_all, save_figure, write_summary)
from experiments.lib import adaptation_ticks as _adaptation_ticks  # noqa: E402
from runner.build import save_p_gu  # noqa: E402
from runner.metrics import FINAL_PERIODS, GROWTH_FACTOR, STABLE_TAIL_S, demand_limit, y_amp_vir  # noqa: E402

BASE_CONFIG = ROOT / "configs" / "validation.toml"

#: Table 4's excitations, with mu_init and Delta_down a_mu chosen for this rig
#: (docs/validation.md says why and shows the sensitivity)
CASES = (
    {"frequency_hz": 10.0, "amplitude_n": 10.0, "mu_init": 2500.0, "da_mu_down": 0.002},
    {"frequency_hz": 20.0, "amplitude_n": 40.0, "mu_init": 500.0, "da_mu_down": 0.002},
    {"frequency_hz": 30.0, "amplitude_n": 40.0, "mu_init": 2000.0, "da_mu_down": 0.006},
)
TABLE4_DA_MU_DOWN = 0.001
#: the control period the CASES' Delta_down a_mu are tuned for [s]. Algorithm 1 steps a_mu once per
#: violating tick, so at another run.dt the case's step is scaled by run.dt / CASES_DT to act
#: alike per second; an explicit --set supervisor.da_mu_down wins
CASES_DT = 1e-4
#: the sensitivity sweep: every Delta_down a_mu x every multiple of the case's mu_init
SWEEP = {"da_mu_down": (0.001, 0.002, 0.005, 0.006, 0.007), "mu_scale": (0.4, 1.0, 2.5)}
SWEEP_S = 6.0
#: unsupervised runs over mu_init per frequency: where the adaptation turns unstable (0.1 = Table 4)
UNSUP_SWEEP_MU = (0.1, 30.0, 100.0, 200.0, 300.0)
#: the gap-rate comparison: the supervised run at this frequency with cutoff_hz = 0
RAW_RATE_HZ = 10.0
#: low-pass cut-offs evaluated offline on the logged gap and force (noise band of P_in)
CUTOFFS_HZ = (0.0, 50.0, 100.0, 200.0, 500.0, 1000.0)
#: a sweep run is "rescued" when it ends so (the synchronization criterion: final gap <= 5 % y_amp^VIR)
SYNC_GAP_REL = 0.05

QUICK = {"identification": {"settle_s": 1.0, "record_s": 1.0}, "run": {"duration_s": 3.0}}
QUICK_SWEEP = {"da_mu_down": (0.001, 0.005), "mu_scale": (1.0,)}
QUICK_SWEEP_S = 2.0
QUICK_UNSUP_SWEEP_MU = (0.1,)


# --------------------------------------------------------------------------- configuration
def case_overrides(case: dict, dt: float = CASES_DT) -> list[str]:
    """``--set`` strings of one case (frequency, amplitude, mu_init, Delta_down a_mu at ``dt``)."""
    da = min(1.0, case["da_mu_down"] * dt / CASES_DT)
    return [f"excitation.frequency_hz={case['frequency_hz']!r}",
            f"excitation.amplitude_n=[{case['amplitude_n']!r}]",
            f"adaptation.mu_init={case['mu_init']!r}",
            f"supervisor.da_mu_down={da!r}"]


def case_config(args, base: dict, case: dict, name: str, extra: list[str] = ()):
    """Base, then ``--config``, then the case and ``extra``, then the user's ``--set`` (and ``--hil``)."""
    dt = make_config(args, base).run.dt
    return make_config(args, base, *case_overrides(case, dt), *extra, name=name)


def fhz(f: float) -> str:
    return f"{f:g}hz"


def adaptation_ticks(path) -> dict:
    """The adaptation phase of a log: 1-D arrays, ``t`` from 0 at its first tick."""
    return _adaptation_ticks(path, ("y_vir", "y_exp", "gap", "gap_rate", "force", "u", "power_in",
                                    "energy_in", "mu", "nu", "gamma", "violation", "status"))


def period_amplitude(t: np.ndarray, x: np.ndarray, n: int):
    """Half the peak-to-peak of ``x`` in consecutive blocks of ``n`` samples (the learning curve)."""
    tb, p2p = block_reduce(t, x, n, np.ptp)
    return tb, 0.5 * p2p


def left_stable_regime(m: dict, stop_reason: str, t_end: float) -> str | None:
    """How a run left the stable regime: the earliest of saturated, growth and a stop."""
    events = []
    if m.get("saturated_s") is not None:
        events.append((m["saturated_s"], "saturated"))
    if m.get("growth_s") is not None:
        events.append((m["growth_s"], "growth"))
    if stop_reason in ("diverged", "interlock", "safety"):
        events.append((t_end, stop_reason))
    return min(events)[1] if events else None


def p_in_noise(d: dict, cfg, cutoffs=CUTOFFS_HZ, seconds: float = 4.0) -> list[dict]:
    """P_in recomputed from the logged gap and force with other gap-rate low passes.

    Over the last ``seconds`` (at most the second half) of a converged run: the lowest P_in, the ticks
    below P_lim, the standard deviation of P_in, and the low pass's phase lag
    at the excitation frequency (the same Differentiator the controller uses).
    """
    from controller.filters import Differentiator
    dt = cfg.run.dt
    f = cfg.excitation.frequency_hz
    p_lim = cfg.supervisor.p_lim
    n = min(len(d["gap"]) // 2, int(round(seconds / dt)))     # the converged second half at most
    g, lam = d["gap"].tolist(), d["force"]
    rows = []
    for fc in cutoffs:
        diff = Differentiator(dt, cutoff_hz=fc or None)
        gr = np.fromiter((diff.step(x) for x in g), float, len(g))
        p = (lam * gr)[-n:]
        rows.append({"cutoff_hz": fc, "min_power_in_w": float(p.min()), "std_power_in_w": float(p.std()),
                     "ticks_below_p_lim": int((p < p_lim).sum()),
                     "lag_deg_at_f": math.degrees(math.atan(f / fc)) if fc else 0.0})
    return rows


# --------------------------------------------------------------------------- figures
def make_figures(out: pathlib.Path, data: dict, cases: list, extra: dict, n_jobs: int = 1) -> list[pathlib.Path]:
    """Figs. 9-13 of the paper for our runs, and the gap-rate figure. ``data[name] = (ticks, cfg)``.

    On ``n_jobs`` cores (:func:`experiments.lib.render_figures`), a figure per job.
    """
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nrow = len(cases)

    def learning(ax, name, **kw):
        if name not in data:
            return
        d, cfg = data[name]
        tb, amp = period_amplitude(d["t"], d["gap"], period_ticks(cfg))
        ax.semilogy(tb, np.maximum(amp, 1e-6) / y_amp_vir(cfg), **kw)

    def sync(ax, name, late: bool, n_periods=3):
        if name not in data:
            return
        d, cfg = data[name]
        n = n_periods * period_ticks(cfg)
        s = slice(max(0, len(d["t"]) - n), len(d["t"])) if late else slice(0, min(len(d["t"]), n))
        ax.plot(d["t"][s], 1e3 * d["y_vir"][s], label=r"$y^{VIR}$")
        ax.plot(d["t"][s], 1e3 * d["y_exp"][s], "--", label=r"$y^{EXP}$")
        ax.set_ylabel("mm")
        ax.grid(True, alpha=0.3)

    def title(case):
        return f"{case['frequency_hz']:g} Hz, {case['amplitude_n']:g} N, " + r"$\mu_{init}$" + f" = {case['mu_init']:g}/s"

    def learning_sync(fig_name, mode, fig_title):
        """Fig. 9 (unsupervised) and Fig. 13 (supervised): learning curve, synchronization early and late."""
        fig, axes = plt.subplots(nrow, 3, figsize=(13, 3.1 * nrow), squeeze=False,
                                 gridspec_kw={"width_ratios": [1.4, 1, 1]})
        for i, case in enumerate(cases):
            key = fhz(case["frequency_hz"])
            name = f"{mode}_{key}"
            ax = axes[i][0]
            learning(ax, name, label="supervised" if mode == "sup" else "unsupervised")
            other = f"{'unsup' if mode == 'sup' else 'sup'}_{key}"
            learning(ax, other, color="0.6", lw=0.8, label="unsupervised" if mode == "sup" else "supervised")
            ax.axhline(0.05, color="r", lw=0.7, ls=":", label="5 %")
            ax.set_ylabel(r"gap amplitude / $y^{VIR}_{amp}$")
            ax.set_title(title(case), fontsize=9)
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7)
            sync(axes[i][1], name, late=False)
            axes[i][1].set_title("first 3 periods", fontsize=9)
            sync(axes[i][2], name, late=True)
            axes[i][2].set_title("last 3 periods", fontsize=9)
            axes[i][2].legend(fontsize=7)
        axes[-1][0].set_xlabel("time in adaptation phase [s]")
        axes[-1][1].set_xlabel("t [s]")
        axes[-1][2].set_xlabel("t [s]")
        fig.suptitle(f"Learning curve and interface synchronization {fig_title}", fontsize=11)
        return [save_figure(fig, out / fig_name, dpi=100)]

    def power_energy(fig_name, mode, fig_title):
        """Fig. 10 (unsupervised) and Fig. 12 (supervised): power and energy inflow to the actuation system."""
        fig, axes = plt.subplots(nrow, 2, figsize=(12, 3.0 * nrow), squeeze=False)
        for i, case in enumerate(cases):
            name = f"{mode}_{fhz(case['frequency_hz'])}"
            if name not in data:
                continue
            d, cfg = data[name]
            k = max(1, period_ticks(cfg) // 20)
            tb, pmin = block_reduce(d["t"], d["power_in"], k, np.min)
            _, pmax = block_reduce(d["t"], d["power_in"], k, np.max)
            ax = axes[i][0]
            ax.fill_between(tb, pmin, pmax, lw=0, alpha=0.7, label=r"$P^{ACT}_{in}$")
            ax.axhline(cfg.supervisor.p_lim, color="r", lw=0.8, ls=":", label=r"$P_{lim}$")
            ax.set_ylabel("W")
            ax.set_title(f"power inflow, {title(case)}", fontsize=9)
            ax.legend(fontsize=7)
            ax.grid(True, alpha=0.3)
            ax = axes[i][1]
            ax.plot(d["t"][::k], d["energy_in"][::k])
            ax.set_ylabel("J")
            ax.set_title(r"energy inflow $E^{ACT}_{in}$", fontsize=9)
            ax.grid(True, alpha=0.3)
        axes[-1][0].set_xlabel("time in adaptation phase [s]")
        axes[-1][1].set_xlabel("time in adaptation phase [s]")
        fig.suptitle(f"Power and energy inflow to the actuation system {fig_title} power-flow supervision",
                     fontsize=11)
        return [save_figure(fig, out / fig_name, dpi=100)]

    def mu_nu():
        """Fig. 11: adaptation gain and leakage factor with supervision."""
        fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
        for case in cases:
            name = f"sup_{fhz(case['frequency_hz'])}"
            if name not in data:
                continue
            d, cfg = data[name]
            lab = f"{case['frequency_hz']:g} Hz"
            axes[0].plot(d["t"], d["mu"], label=lab)
            k = max(1, period_ticks(cfg) // 20)
            axes[1].plot(*block_reduce(d["t"], d["nu"], k, np.min), label=lab)
        axes[0].set_ylabel(r"$\mu$ [1/s]")
        axes[0].set_yscale("symlog", linthresh=1.0)
        axes[1].set_ylabel(r"leakage $\nu$")
        for ax in axes:
            ax.set_xlabel("time in adaptation phase [s]")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8)
            ax.set_xlim(0, 2.0)
        fig.suptitle("Adaptation gain and leakage factor with power-flow supervision (first 2 s)", fontsize=11)
        return [save_figure(fig, out / "fig11_supervised_mu_nu.png", dpi=100)]

    def gap_rate(raw):
        """The gap-rate estimate: mu with and without the low pass; P_in noise in steady state."""
        ref = f"sup_{fhz(RAW_RATE_HZ)}"
        fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
        for name, lab in ((ref, f"low pass {data[ref][1].gap_rate.cutoff_hz:g} Hz"
                           if ref in data else ""), (raw, "raw difference (cutoff 0)")):
            if name not in data:
                continue
            d, cfg = data[name]
            axes[0].plot(d["t"], d["mu"], label=lab)
            tb, amp = period_amplitude(d["t"], d["gap"], period_ticks(cfg))
            axes[1].semilogy(tb, np.maximum(amp, 1e-6) / y_amp_vir(cfg), label=lab)
        axes[0].set_ylabel(r"$\mu$ [1/s]")
        axes[0].set_yscale("symlog", linthresh=1.0)
        axes[1].set_ylabel(r"gap amplitude / $y^{VIR}_{amp}$")
        for ax in axes[:2]:
            ax.set_xlabel("time in adaptation phase [s]")
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=8)
        if ref in data:
            from controller.filters import Differentiator
            d, cfg = data[ref]
            n = int(round(0.05 / cfg.run.dt))
            g = d["gap"][-n - 1000:]
            lam = d["force"][-n - 1000:]
            tt = d["t"][-n:]
            for fc in (0.0, cfg.gap_rate.cutoff_hz):
                diff = Differentiator(cfg.run.dt, cutoff_hz=fc or None)
                gr = np.array([diff.step(float(x)) for x in g])
                axes[2].plot(tt, (lam * gr)[-n:], lw=0.8, label=f"cutoff {fc:g} Hz" if fc else "raw difference")
            axes[2].axhline(cfg.supervisor.p_lim, color="r", lw=0.8, ls=":", label=r"$P_{lim}$")
            axes[2].set_xlabel("t [s] (converged, last 50 ms)")
            axes[2].set_ylabel(r"$P^{ACT}_{in}$ [W]")
            axes[2].grid(True, alpha=0.3)
            axes[2].legend(fontsize=8)
        fig.suptitle(f"Gap-rate estimate at {RAW_RATE_HZ:g} Hz: differentiated gap with and without low pass",
                     fontsize=11)
        return [save_figure(fig, out / "fig_gap_rate_estimate.png", dpi=100)]

    jobs = [lambda a=a: learning_sync(*a) for a in (
        ("fig9_unsupervised_learning_sync.png", "unsup", "without power-flow supervision"),
        ("fig13_supervised_learning_sync.png", "sup", "with power-flow supervision"))]
    jobs += [lambda a=a: power_energy(*a) for a in (("fig10_unsupervised_power_energy.png", "unsup", "without"),
                                                    ("fig12_supervised_power_energy.png", "sup", "with"))]
    jobs.append(mu_nu)
    raw = extra.get("raw_rate_name")
    if raw and raw in data:
        jobs.append(lambda: gap_rate(raw))
    return render_figures(jobs, n_jobs)


# --------------------------------------------------------------------------- the runs
def identify(args, base: dict, cases: list[dict], out: pathlib.Path, n_jobs: int, progress) -> list[dict]:
    """P_gu per frequency (one identification run each, or as ``identification.source`` gives it)."""
    specs = [RunSpec(f"ident_{fhz(c['frequency_hz'])}", case_config(args, base, c, f"ident_{fhz(c['frequency_hz'])}"),
                     out, identify_only=True, realtime=args.realtime, tags={"case": c},
                     attempts=3 if args.hil else 1) for c in cases]
    todo = [s for s in specs if s.cfg.identification.source == "identify"]
    done = run_all(todo, n_jobs, progress)
    rows = []
    for s in specs:
        if s.name in done:
            res = done[s.name]
            if res.p_gu is None:
                fail(f"identification {s.name} stopped: {res.stop_reason}: {res.message}", 1)
            p_gu = np.array(res.p_gu)
        else:
            from runner.build import p_gu_of
            p_gu = p_gu_of(s.cfg)
        case = s.tags["case"]
        case["p_gu"] = p_gu
        H = complex(p_gu[0, 0], p_gu[1, 0])
        save_p_gu(out / f"{s.name}.json", p_gu, {"frequency_hz": case["frequency_hz"], "H_u": [H.real, H.imag]})
        rows.append({"frequency_hz": case["frequency_hz"], "abs_H_u": abs(H),
                     "phase_H_u_deg": math.degrees(math.atan2(H.imag, H.real))})
    return rows


def plan(args, base: dict, cases: list[dict], out: pathlib.Path, sweep: dict, unsup_mu: tuple,
         sweep_s: float) -> list[RunSpec]:
    """Every adaptation run: supervised and unsupervised per case, the raw gap rate, the sweeps."""
    specs = []

    def add(name, case, extra, group, folder, **tags):
        specs.append(RunSpec(name, case_config(args, base, case, name, extra), folder, p_gu=case["p_gu"],
                             realtime=args.realtime, tags={"case": case, "group": group, **tags}))

    for case in cases:
        key = fhz(case["frequency_hz"])
        for mode, enabled in (("sup", "true"), ("unsup", "false")):
            add(f"{mode}_{key}", case, [f"supervisor.enabled={enabled}"], "main", out)
        if case["frequency_hz"] == RAW_RATE_HZ:
            add(f"sup_{key}_raw_rate", case, ["gap_rate.cutoff_hz=0"], "raw_rate", out)
    sweep_dir = out / "sweep"
    for case in cases:
        key = fhz(case["frequency_hz"])
        for da in sweep["da_mu_down"]:
            for scale in sweep["mu_scale"]:
                mu = case["mu_init"] * scale
                add(f"sweep_{key}_da{da:g}_mu{mu:g}", {**case, "mu_init": mu, "da_mu_down": da},
                    [f"run.duration_s={sweep_s}"], "sweep", sweep_dir, mu_scale=scale)
        for mu in unsup_mu:
            add(f"unsup_sweep_{key}_mu{mu:g}", {**case, "mu_init": mu},
                [f"run.duration_s={sweep_s}", "supervisor.enabled=false"], "unsup_sweep", sweep_dir)
    return specs


def rescued(r, m: dict) -> bool:
    """Completed, mu > 0, synchronized, stable within 0.5 s, never saturated."""
    return (r.stop_reason == "completed" and (m.get("final_mu") or 0) > 0
            and m.get("final_gap_rel") is not None and m["final_gap_rel"] <= SYNC_GAP_REL
            and m.get("time_to_stability_s") is not None and m["time_to_stability_s"] < 0.5
            and m.get("saturated_s") is None)


def link_figures(stats: dict) -> dict:
    """What the loop saw of its rig, as shares of the rig's samples: ticks without a new measurement
    (lost), samples the rig took without a command in time (held), samples the loop never saw (skipped)."""
    seen = stats.get("loop_ticks", 0) - stats.get("stale_ticks", 0)
    samples = max(1, seen + stats.get("skipped_samples", 0))
    return {"samples": samples, "stale_share": stats.get("stale_ticks", 0) / samples,
            "held_share": stats.get("demand_held_ticks", 0) / samples,
            "skipped_share": stats.get("skipped_samples", 0) / samples}


def tables(specs: list[RunSpec], results: dict, out: pathlib.Path) -> dict[str, list[dict]]:
    """The summary's tables: main runs, the sweep, the unsupervised sweep, the gap-rate pair."""
    def log(r, rel_to=None):
        if not r.log_path:
            return None
        p = pathlib.Path(r.log_path)
        return str(p.relative_to(rel_to)) if rel_to else p.name

    t = {"main": [], "sweep": [], "unsup_sweep": [], "raw_rate": []}
    by_name = {s.name: s for s in specs}
    for s in specs:
        r, m, c, g = results[s.name], results[s.name].metrics, s.tags["case"], s.tags["group"]
        left = left_stable_regime(m, r.stop_reason, r.t_end)
        if g == "main":
            t["main"].append({"run": s.name, "frequency_hz": c["frequency_hz"], "amplitude_n": c["amplitude_n"],
                              "mu_init": s.cfg.adaptation.mu_init, "da_mu_down": s.cfg.supervisor.da_mu_down,
                              "supervised": s.cfg.supervisor.enabled, "stop_reason": r.stop_reason,
                              "left_stable_regime_by": left, **m, "t_end_s": r.t_end, "message": r.message,
                              "log": log(r), "link": link_figures(r.stats),
                              "a_mu_spent": 1.0 - r.stats["final_a_mu"] if "final_a_mu" in r.stats else None})
        elif g == "sweep":
            t["sweep"].append({"frequency_hz": c["frequency_hz"], "da_mu_down": c["da_mu_down"],
                               "mu_init": c["mu_init"], "mu_scale": s.tags["mu_scale"], "stop_reason": r.stop_reason,
                               "rescued": rescued(r, m), **{k: m.get(k) for k in (
                                   "time_to_stability_s", "peak_power_outflow_w", "final_mu", "final_gap_rel",
                                   "violations")}, "log": log(r, out)})
        elif g == "unsup_sweep":
            t["unsup_sweep"].append({"frequency_hz": c["frequency_hz"], "mu_init": c["mu_init"],
                                     "stop_reason": r.stop_reason, "left_stable_regime_by": left,
                                     **{k: m.get(k) for k in ("min_period_gap_rel", "final_gap_rel",
                                                              "peak_power_outflow_w", "violations")},
                                     "log": log(r, out)})
        elif g == "raw_rate":
            ref = by_name[f"sup_{fhz(RAW_RATE_HZ)}"]
            for lab, sx in (("low pass", ref), ("raw difference", s)):
                rx = results[sx.name]
                t["raw_rate"].append({"gap_rate": lab, "cutoff_hz": sx.cfg.gap_rate.cutoff_hz,
                                      "stop_reason": rx.stop_reason, **{k: rx.metrics.get(k) for k in (
                                          "violations", "time_to_stability_s", "peak_power_outflow_w",
                                          "final_mu", "final_gap_rel")}})
    t["sweep"].sort(key=lambda r: (r["frequency_hz"], r["da_mu_down"], r["mu_init"]))
    t["unsup_sweep"].sort(key=lambda r: (r["frequency_hz"], r["mu_init"]))
    return t


def notes(c0, sweep_s: float) -> str:
    s = c0.supervisor
    return (
        f"Adaptation phase of each run {c0.run.duration_s:g} s (unsupervised runs stop earlier on "
        "divergence or an interlock). Definitions (runner.metrics; times from the start of the adaptation "
        "phase): *time to stability* = last tick with P_in < P_lim minus the first one, after which P_in >= "
        "P_lim for the rest of the run (– = not reached: a violation in the last "
        f"{STABLE_TAIL_S:g} s); *peak power outflow* = −min P_in; *energy outflow* = −min E_in; "
        f"*final gap* = half the peak-to-peak gap over the last {FINAL_PERIODS} excitation periods "
        "/ y_amp^VIR = |F/(k − mΩ² + j dΩ)| (the virtual component alone under the excitation); "
        "*gap offset* = the mean gap over those periods / y_amp^VIR (the load-cell offset seen by the "
        "virtual component; the peak filter keeps DC out of the demand); *peak gap* = largest |gap| "
        f"/ y_amp^VIR; *left stable regime by* = the earliest of: demand at the drive's "
        f"±{1e3 * demand_limit(c0):g} mm saturation (*saturated*), "
        f"per-period gap amplitude above {GROWTH_FACTOR:g} y_amp^VIR (*growth*), a divergence or interlock "
        f"stop. Supervisor: P_lim = {s.p_lim} W, b_μ = {s.b_mu:g}, Δ↓a_γ = {s.da_gamma_down:g}, "
        f"Δ↑a_γ = {s.da_gamma_up:g} (blank in Table 4), γ_max = {s.gamma_max:g}, b_γ = {s.b_gamma:g}; "
        f"Table 4's Δ↓a_μ is {TABLE4_DA_MU_DOWN:g}.")


def sections(t: dict, ident_rows: list[dict], noise_rows: list[dict], sweep_s: float, ref_name: str,
             link: bool = False) -> list[str]:
    md = []
    if link:
        rows = [{"run": r["run"], "samples": r["link"]["samples"],
                 **{k: 100 * r["link"][k] for k in ("stale_share", "held_share", "skipped_share")},
                 **{k: r.get(k) for k in ("violations", "final_mu", "final_gap_rel")},
                 "budget": r.get("a_mu_spent") if r.get("supervised", True) else None}
                for r in t["main"]]
        md += ["", "## The link, as the loop saw it", "",
               "Shares of the rig's samples in each run (the identification is its own run): *lost* = ticks "
               "the loop waited out without a new measurement, *held* = samples the rig took with no new "
               "command in time (it projected or held the demand), *skipped* = samples the loop never had a "
               "measurement of (the virtual component ran over them). *a_μ spent* = 1 − a_μ at the end (Algorithm 1 "
               "takes Δ↓a_μ off a_μ per violation; at 1 it has taken μ to 0; supervised runs; the link's glitches "
               "add violations).", ""]
        md += md_table(rows, [("run", "run"), ("samples", "rig samples"), ("stale_share", "lost [%]"),
                              ("held_share", "held [%]"), ("skipped_share", "skipped [%]"), ("violations", "violations"),
                              ("budget", "a_μ spent"), ("final_mu", "final μ [1/s]"),
                              ("final_gap_rel", "final gap / y_amp^VIR")])
    md += ["", "## Identification (H_u at the excitation frequency, demand → gap)", ""]
    md += md_table(ident_rows, [("frequency_hz", "f [Hz]"), ("abs_H_u", "abs H_u"), ("phase_H_u_deg", "∠H_u [deg]")])
    md += ["", f"## Without supervision: μ_init from Table 4's 0.1/s upwards ({sweep_s:g} s runs)", "",
           "*min gap* = smallest per-period gap amplitude after the first period; a final gap above it "
           "that has not left the stable regime is a slow growth.", ""]
    md += md_table(t["unsup_sweep"], [("frequency_hz", "f [Hz]"), ("mu_init", "μ_init [1/s]"),
                                      ("stop_reason", "stop reason"), ("left_stable_regime_by", "left stable regime by"),
                                      ("min_period_gap_rel", "min gap / y_amp^VIR"),
                                      ("final_gap_rel", "final gap / y_amp^VIR"),
                                      ("peak_power_outflow_w", "peak outflow [W]"), ("violations", "ticks P_in<P_lim")])
    md += ["", f"## Sensitivity: Δ↓a_μ × μ_init ({sweep_s:g} s runs, supervised)", "",
           f"*rescued* = completed, final μ > 0, final gap ≤ {100 * SYNC_GAP_REL:g} % y_amp^VIR, time to stability "
           "< 0.5 s, never saturated.", ""]
    md += md_table(t["sweep"], [("frequency_hz", "f [Hz]"), ("da_mu_down", "Δ↓a_μ"), ("mu_init", "μ_init [1/s]"),
                                ("rescued", "rescued"), ("time_to_stability_s", "time to stability [s]"),
                                ("peak_power_outflow_w", "peak outflow [W]"), ("final_mu", "final μ"),
                                ("final_gap_rel", "final gap / y_amp^VIR"), ("violations", "violations")])
    md += ["", f"## Gap-rate estimate ({RAW_RATE_HZ:g} Hz, supervised)", ""]
    md += md_table(t["raw_rate"], [("gap_rate", "g' estimate"), ("cutoff_hz", "cutoff [Hz]"),
                                   ("stop_reason", "stop reason"), ("violations", "violations"),
                                   ("time_to_stability_s", "time to stability [s]"),
                                   ("peak_power_outflow_w", "peak outflow [W]"), ("final_mu", "final μ"),
                                   ("final_gap_rel", "final gap / y_amp^VIR")])
    if noise_rows:
        md += ["", f"P_in recomputed from the logged gap and force of `{ref_name}` over its last 4 s "
               "(converged) with other low passes on the differentiated gap:", ""]
        md += md_table(noise_rows, [("cutoff_hz", "cutoff [Hz]"), ("min_power_in_w", "min P_in [W]"),
                                    ("std_power_in_w", "std P_in [W]"), ("ticks_below_p_lim", "ticks < P_lim"),
                                    ("lag_deg_at_f", f"lag at {RAW_RATE_HZ:g} Hz [deg]")])
    return md


COLUMNS = [("run", "run"), ("frequency_hz", "f [Hz]"), ("amplitude_n", "F [N]"), ("mu_init", "μ_init [1/s]"),
           ("da_mu_down", "Δ↓a_μ"), ("supervised", "supervised"), ("stop_reason", "stop reason"),
           ("left_stable_regime_by", "left stable regime by"), ("saturated_s", "saturated at [s]"),
           ("first_violation_s", "1st violation [s]"), ("time_to_stability_s", "time to stability [s]"),
           ("peak_power_outflow_w", "peak power outflow [W]"), ("energy_outflow_j", "energy outflow [J]"),
           ("final_mu", "final μ [1/s]"), ("min_nu", "min ν"), ("final_gap_rel", "final gap / y_amp^VIR"),
           ("final_gap_offset_rel", "gap offset / y_amp^VIR"), ("peak_gap_rel", "peak gap / y_amp^VIR")]


def main(argv=None) -> int:
    parser = experiment_parser(__doc__.splitlines()[1], default_out="out/validation")
    parser.add_argument("--no-sweep", action="store_true", help="only the six Table 4 runs, no sensitivity sweeps")
    parser.add_argument("--sweep", action="store_true", help="run the sweeps also with --hil / --realtime")
    args = parser.parse_args(argv)
    t_start = time.perf_counter()
    base, cfg0, out = experiment_setup(args, BASE_CONFIG, QUICK)
    sweep = QUICK_SWEEP if args.quick else SWEEP
    skip = args.no_sweep or ((args.hil or args.realtime) and not args.sweep)
    if skip:
        sweep = {"da_mu_down": (), "mu_scale": ()}
        print("note: sensitivity sweeps skipped (--no-sweep, or --hil/--realtime without --sweep)", file=sys.stderr)
    sweep_s = QUICK_SWEEP_S if args.quick else SWEEP_S
    unsup_mu = () if skip else (QUICK_UNSUP_SWEEP_MU if args.quick else UNSUP_SWEEP_MU)
    n_jobs = n_jobs_for(args)
    cases = list(CASES)
    n_sweep = len(cases) * (len(sweep["da_mu_down"]) * len(sweep["mu_scale"]) + len(unsup_mu))
    progress = Progress(2 * len(cases) + len(cases) + 1 + n_sweep)

    ident_rows = identify(args, base, cases, out, n_jobs, progress)
    specs = plan(args, base, cases, out, sweep, unsup_mu, sweep_s)
    results = run_all(specs, n_jobs, progress, meanwhile=prepare_figures)

    t = tables(specs, results, out)
    data = {s.name: (adaptation_ticks(results[s.name].log_path), s.cfg) for s in specs
            if s.tags["group"] in ("main", "raw_rate") and results[s.name].log_path}
    ref_name = f"sup_{fhz(RAW_RATE_HZ)}"
    noise_rows = p_in_noise(*data[ref_name]) if ref_name in data else []
    c0 = case_config(args, base, cases[0], "x")
    figs = make_figures(out, data, cases, {"raw_rate_name": f"{ref_name}_raw_rate"}, n_jobs)
    extra = dict(identification=ident_rows, sweep=t["sweep"], unsupervised_sweep=t["unsup_sweep"],
                 gap_rate=t["raw_rate"], p_in_noise=noise_rows,
                 cases=[{k: c[k] for k in ("frequency_hz", "amplitude_n", "mu_init", "da_mu_down")} for c in cases],
                 table4_da_mu_down=TABLE4_DA_MU_DOWN, config=str(BASE_CONFIG), quick=bool(args.quick),
                 wall_time_s=time.perf_counter() - t_start)
    md, js = write_summary(out, t["main"], COLUMNS, "Experimental validation on the simulated rig (paper section 5, "
                           "Table 4)", notes(c0, sweep_s), extra=extra,
                           sections=sections(t, ident_rows, noise_rows, sweep_s, ref_name,
                                             link=bool(args.hil or args.realtime)))
    report([md, js, *figs], t_start)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
