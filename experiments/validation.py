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

Every run writes its MCAP log; the figures (in the manner of Figs. 9-13) and
the summary (Markdown and JSON) are computed from those logs. Definitions of
the reported quantities: :func:`analyze` and docs/validation.md.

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

from testconfig.schema import ConfigError, load_config  # noqa: E402
from rig.driver import Status  # noqa: E402
from experiments.lib import (Progress, experiment_parser, experiment_setup, fail, md_table,  # noqa: E402
                                n_jobs_for, report, run_parallel, save_figure, write_summary)
from experiments.lib import adaptation_ticks as _adaptation_ticks  # noqa: E402
from runner.loop import run_hybrid_test, save_p_gu  # noqa: E402

BASE_CONFIG = ROOT / "configs" / "validation.toml"

#: Table 4's excitations, with mu_init and Delta_down a_mu chosen for this rig
#: (docs/validation.md says why and shows the sensitivity)
CASES = (
    {"frequency_hz": 10.0, "amplitude_n": 10.0, "mu_init": 2500.0, "da_mu_down": 0.002},
    {"frequency_hz": 20.0, "amplitude_n": 40.0, "mu_init": 500.0, "da_mu_down": 0.002},
    {"frequency_hz": 30.0, "amplitude_n": 40.0, "mu_init": 2000.0, "da_mu_down": 0.005},
)
TABLE4_DA_MU_DOWN = 0.001
#: the control period the CASES' Delta_down a_mu are tuned for [s]. Algorithm 1 steps a_mu once per
#: violating tick, so at another run.dt the case's step is scaled by run.dt / CASES_DT to act
#: alike per second (the HIL emulator runs at 2 kHz); an explicit --set supervisor.da_mu_down wins
CASES_DT = 1e-4
#: case values at other control periods [s -> {Hz: {key: value}}], in the CASES' units (so
#: da_mu_down is per CASES_DT and case_overrides scales it). At 2 kHz, the HIL emulator's rate, the
#: loop carries one or two samples of delay (embedded / over the link) instead of 0.1 ms, and the
#: 10 kHz values diverge before the supervisor can act (docs/validation.md, "Over the HIL link").
#: At 10 Hz the step is 0.002 per 2 kHz tick: with 0.01 the violations of the start-up over the link
#: drove mu to 0 in one run of five
CASES_AT_DT = {5e-4: {10.0: {"mu_init": 30.0, "da_mu_down": 0.0004},
                      20.0: {"mu_init": 60.0}, 30.0: {"mu_init": 100.0}}}
#: the sensitivity sweep: every Delta_down a_mu x every multiple of the case's mu_init
SWEEP = {"da_mu_down": (0.001, 0.002, 0.005), "mu_scale": (0.4, 1.0, 2.5)}
SWEEP_S = 6.0
#: unsupervised runs over mu_init per frequency: where the adaptation turns unstable (0.1 = Table 4)
UNSUP_SWEEP_MU = (0.1, 30.0, 100.0, 200.0, 300.0)
#: the gap-rate comparison: the supervised run at this frequency with cutoff_hz = 0
RAW_RATE_HZ = 10.0
#: low-pass cut-offs evaluated offline on the logged gap and force (noise band of P_in)
CUTOFFS_HZ = (0.0, 50.0, 100.0, 200.0, 500.0, 1000.0)
#: a run "grows" once its per-period gap amplitude exceeds this many y_amp^VIR
GROWTH_FACTOR = 2.0
FINAL_PERIODS = 4
#: a run whose P_in < P_lim in its last this many seconds has not reached stability
STABLE_TAIL_S = 0.5

QUICK = {"identification": {"settle_s": 1.0, "record_s": 1.0}, "run": {"duration_s": 3.0}}
QUICK_SWEEP = {"da_mu_down": (0.001, 0.005), "mu_scale": (1.0,)}
QUICK_SWEEP_S = 2.0
QUICK_UNSUP_SWEEP_MU = (0.1,)


# --------------------------------------------------------------------------- configuration
def cases_for(dt: float) -> list[dict]:
    """The CASES with the values of :data:`CASES_AT_DT` at control period ``dt`` [s], if it has any."""
    table = next((v for k, v in CASES_AT_DT.items() if abs(k - dt) <= 1e-9 * k), {})
    return [{**c, **table.get(c["frequency_hz"], {})} for c in CASES]


def case_overrides(case: dict, dt: float = CASES_DT) -> list[str]:
    """``--set`` strings of one case (frequency, amplitude, mu_init, Delta_down a_mu at ``dt``)."""
    da = min(1.0, case["da_mu_down"] * dt / CASES_DT)
    return [f"excitation.frequency_hz={case['frequency_hz']!r}",
            f"excitation.amplitude_n=[{case['amplitude_n']!r}]",
            f"adaptation.mu_init={case['mu_init']!r}",
            f"supervisor.da_mu_down={da!r}"]


def make_config(args, base: dict, case: dict, name: str, extra: list[str] = ()) -> dict:
    """Base, then ``--config``, then the case and ``extra``, then the user's ``--set``."""
    try:
        dt = load_config(args.config, args.overrides, base=base)["run"]["dt"]
        cfg = load_config(args.config, [*case_overrides(case, dt), *extra, *args.overrides], base=base)
    except ConfigError as e:
        fail(str(e))
    cfg["run"]["name"] = name
    return cfg


def fhz(f: float) -> str:
    return f"{f:g}hz"


def y_amp_vir(cfg: dict) -> float:
    """Amplitude of the virtual interface alone under the excitation, |G (K - W^2 M + j W D)^-1 F|."""
    v = cfg["virtual"]
    M, D, K, G = (np.array(v[k], dtype=float) for k in "MDKG")
    w = 2 * math.pi * cfg["excitation"]["frequency_hz"]
    F = np.array(cfg["excitation"]["amplitude_n"], dtype=float)
    return float(np.max(np.abs(G @ np.linalg.solve(K - w * w * M + 1j * w * D, F))))


def stroke_limit(cfg: dict) -> float:
    """The drive's demand saturation [m] (CascadedDrive ``stroke_limit_m``, paper: 2.5e-2 m)."""
    return float(cfg["rig"]["drive_params"].get("stroke_limit_m", 0.025))


# --------------------------------------------------------------------------- runs
def _worker(job):
    kind, name, cfg, out, p_gu, hil, realtime = job
    t0 = time.perf_counter()
    if kind == "identify":
        res = run_hybrid_test(cfg, out, hil=hil, realtime=realtime, identify_only=True)
    else:
        res = run_hybrid_test(cfg, out, p_gu=p_gu, hil=hil, realtime=realtime)
    return name, res, time.perf_counter() - t0


def run_jobs(jobs, n_jobs: int, progress: Progress) -> dict:
    for job in jobs:
        progress.start(job[1])
    return run_parallel(_worker, jobs, n_jobs, progress)


# --------------------------------------------------------------------------- analysis
def adaptation_ticks(path) -> dict:
    """The adaptation phase of a log: 1-D arrays, ``t`` from 0 at its first tick."""
    return _adaptation_ticks(path, ("y_vir", "y_exp", "gap", "gap_rate", "force", "u", "power_in",
                                    "energy_in", "mu", "nu", "gamma", "violation", "status"))


def period_amplitude(t: np.ndarray, x: np.ndarray, n: int):
    """Half the peak-to-peak of ``x`` in consecutive blocks of ``n`` samples: (t_block, amplitude)."""
    m = (len(x) // n) * n
    if m == 0:
        return t[:1], np.array([0.5 * (x.max() - x.min())]) if x.size else np.zeros(1)
    b = x[:m].reshape(-1, n)
    return t[:m:n], 0.5 * (b.max(axis=1) - b.min(axis=1))


def analyze(d: dict, cfg: dict) -> dict:
    """Metrics of one adaptation phase (SI; ``*_rel`` divided by y_amp^VIR).

    * ``first_violation_s``: first tick with P_in < P_lim (None: none).
    * ``time_to_stability_s``: last violating tick minus the first; after it
      P_in >= P_lim for the rest of the run (0 without violations; None, "not
      reached", when a violation falls in the last STABLE_TAIL_S of the run).
    * ``peak_power_outflow_w``: -min P_in; ``energy_outflow_j``: -min E_in.
    * ``final_gap_rel``: half the peak-to-peak gap over the last 4 excitation
      periods (the oscillation, without its mean) / y_amp^VIR;
      ``final_gap_offset_rel``: the mean gap over those periods / y_amp^VIR.
    * ``saturated_s``: first tick whose demand reached the drive's stroke
      saturation (or that the rig flagged DEMAND_SATURATED);
      ``growth_s``: end of the first period whose gap amplitude exceeds
      GROWTH_FACTOR y_amp^VIR. ``left_by``: the earliest of these and of a
      divergence / interlock stop, else None.
    """
    yv = y_amp_vir(cfg)
    dt = cfg["run"]["dt"]
    n = max(1, int(round(1.0 / (cfg["excitation"]["frequency_hz"] * dt))))
    t, g = d["t"], d["gap"]
    viol = d["violation"] > 0.5
    tv = t[viol]
    m = {"y_amp_vir_m": yv, "violations": int(viol.sum()),
         "first_violation_s": float(tv[0]) if tv.size else None,
         "time_to_stability_s": (float(tv[-1] - tv[0]) if tv.size else 0.0)
         if not tv.size or tv[-1] < t[-1] - STABLE_TAIL_S else None,
         "peak_power_outflow_w": float(max(0.0, -d["power_in"].min())) if t.size else 0.0,
         "energy_outflow_j": float(max(0.0, -d["energy_in"].min())) if t.size else 0.0,
         "final_mu": float(d["mu"][-1]) if t.size else None,
         "min_nu": float(d["nu"].min()) if t.size else None}
    tail = g[-FINAL_PERIODS * n:]
    m["final_gap_rel"] = float(0.5 * (tail.max() - tail.min()) / yv) if tail.size else None
    m["final_gap_offset_rel"] = float(tail.mean() / yv) if tail.size else None
    tb, amp = period_amplitude(t, g, n)
    m["peak_gap_rel"] = float(amp.max() / yv) if amp.size else None
    m["min_gap_rel"] = float(amp[1:].min() / yv) if amp.size > 1 else None
    lim = stroke_limit(cfg)
    sat = (np.abs(d["u"]) >= lim * (1 - 1e-9)) | ((d["status"].astype(np.int64) & int(Status.DEMAND_SATURATED)) > 0)
    m["saturated_s"] = float(t[sat][0]) if sat.any() else None
    grow = amp > GROWTH_FACTOR * yv
    m["growth_s"] = float(tb[grow][0] + n * dt) if grow.any() else None
    m["max_abs_u_m"] = float(np.abs(d["u"]).max()) if t.size else 0.0
    m["max_abs_y_exp_m"] = float(np.abs(d["y_exp"]).max()) if t.size else 0.0
    return m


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


def p_in_noise(d: dict, cfg: dict, cutoffs=CUTOFFS_HZ, seconds: float = 4.0) -> list[dict]:
    """P_in recomputed from the logged gap and force with other gap-rate low passes.

    Over the last ``seconds`` (at most the second half) of a converged run: the lowest P_in, the ticks
    below P_lim, the standard deviation of P_in, and the low pass's phase lag
    at the excitation frequency (the same Differentiator the controller uses).
    """
    from controller.filters import Differentiator
    dt = cfg["run"]["dt"]
    f = cfg["excitation"]["frequency_hz"]
    p_lim = cfg["supervisor"]["p_lim"]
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
def _blocks(t, x, n, how):
    m = (len(x) // n) * n
    if m == 0:
        return t, x
    return t[:m:n], how(x[:m].reshape(-1, n), axis=1)


def make_figures(out: pathlib.Path, data: dict, cases: list, extra: dict) -> list[pathlib.Path]:
    """Figs. 9-13 of the paper for our runs, and the gap-rate figure. ``data[name] = (ticks, cfg)``."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    figs = []
    nrow = len(cases)

    def per(cfg):
        return max(1, int(round(1.0 / (cfg["excitation"]["frequency_hz"] * cfg["run"]["dt"]))))

    def learning(ax, name, **kw):
        if name not in data:
            return
        d, cfg = data[name]
        tb, amp = period_amplitude(d["t"], d["gap"], per(cfg))
        ax.semilogy(tb, np.maximum(amp, 1e-6) / y_amp_vir(cfg), **kw)

    def sync(ax, name, late: bool, n_periods=3):
        if name not in data:
            return
        d, cfg = data[name]
        n = n_periods * per(cfg)
        s = slice(max(0, len(d["t"]) - n), len(d["t"])) if late else slice(0, min(len(d["t"]), n))
        ax.plot(d["t"][s], 1e3 * d["y_vir"][s], label=r"$y^{VIR}$")
        ax.plot(d["t"][s], 1e3 * d["y_exp"][s], "--", label=r"$y^{EXP}$")
        ax.set_ylabel("mm")
        ax.grid(True, alpha=0.3)

    def title(case):
        return f"{case['frequency_hz']:g} Hz, {case['amplitude_n']:g} N, " + r"$\mu_{init}$" + f" = {case['mu_init']:g}/s"

    # Fig. 9 (unsupervised) and Fig. 13 (supervised): learning curve, synchronization early and late
    for fig_name, mode, fig_title in (("fig9_unsupervised_learning_sync.png", "unsup", "without power-flow supervision"),
                                      ("fig13_supervised_learning_sync.png", "sup", "with power-flow supervision")):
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
        figs.append(save_figure(fig, out / fig_name, dpi=100))

    # Fig. 10 (unsupervised) and Fig. 12 (supervised): power and energy inflow to the actuation system
    for fig_name, mode, fig_title in (("fig10_unsupervised_power_energy.png", "unsup", "without"),
                                      ("fig12_supervised_power_energy.png", "sup", "with")):
        fig, axes = plt.subplots(nrow, 2, figsize=(12, 3.0 * nrow), squeeze=False)
        for i, case in enumerate(cases):
            name = f"{mode}_{fhz(case['frequency_hz'])}"
            if name not in data:
                continue
            d, cfg = data[name]
            k = max(1, per(cfg) // 20)
            tb, pmin = _blocks(d["t"], d["power_in"], k, np.min)
            _, pmax = _blocks(d["t"], d["power_in"], k, np.max)
            ax = axes[i][0]
            ax.fill_between(tb, pmin, pmax, lw=0, alpha=0.7, label=r"$P^{ACT}_{in}$")
            ax.axhline(cfg["supervisor"]["p_lim"], color="r", lw=0.8, ls=":", label=r"$P_{lim}$")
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
        figs.append(save_figure(fig, out / fig_name, dpi=100))

    # Fig. 11: adaptation gain and leakage factor with supervision
    fig, axes = plt.subplots(1, 2, figsize=(12, 3.8))
    for case in cases:
        name = f"sup_{fhz(case['frequency_hz'])}"
        if name not in data:
            continue
        d, cfg = data[name]
        lab = f"{case['frequency_hz']:g} Hz"
        axes[0].plot(d["t"], d["mu"], label=lab)
        k = max(1, per(cfg) // 20)
        axes[1].plot(*_blocks(d["t"], d["nu"], k, np.min), label=lab)
    axes[0].set_ylabel(r"$\mu$ [1/s]")
    axes[0].set_yscale("symlog", linthresh=1.0)
    axes[1].set_ylabel(r"leakage $\nu$")
    for ax in axes:
        ax.set_xlabel("time in adaptation phase [s]")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        ax.set_xlim(0, 2.0)
    fig.suptitle("Adaptation gain and leakage factor with power-flow supervision (first 2 s)", fontsize=11)
    figs.append(save_figure(fig, out / "fig11_supervised_mu_nu.png", dpi=100))

    # the gap-rate estimate: mu with and without the low pass; P_in noise in steady state
    raw = extra.get("raw_rate_name")
    if raw and raw in data:
        ref = f"sup_{fhz(RAW_RATE_HZ)}"
        fig, axes = plt.subplots(1, 3, figsize=(15, 3.8))
        for name, lab in ((ref, f"low pass {data[ref][1]['gap_rate']['cutoff_hz']:g} Hz"
                           if ref in data else ""), (raw, "raw difference (cutoff 0)")):
            if name not in data:
                continue
            d, cfg = data[name]
            axes[0].plot(d["t"], d["mu"], label=lab)
            tb, amp = period_amplitude(d["t"], d["gap"], per(cfg))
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
            n = int(round(0.05 / cfg["run"]["dt"]))
            g = d["gap"][-n - 1000:]
            lam = d["force"][-n - 1000:]
            tt = d["t"][-n:]
            for fc in (0.0, cfg["gap_rate"]["cutoff_hz"]):
                diff = Differentiator(cfg["run"]["dt"], cutoff_hz=fc or None)
                gr = np.array([diff.step(float(x)) for x in g])
                axes[2].plot(tt, (lam * gr)[-n:], lw=0.8, label=f"cutoff {fc:g} Hz" if fc else "raw difference")
            axes[2].axhline(cfg["supervisor"]["p_lim"], color="r", lw=0.8, ls=":", label=r"$P_{lim}$")
            axes[2].set_xlabel("t [s] (converged, last 50 ms)")
            axes[2].set_ylabel(r"$P^{ACT}_{in}$ [W]")
            axes[2].grid(True, alpha=0.3)
            axes[2].legend(fontsize=8)
        fig.suptitle(f"Gap-rate estimate at {RAW_RATE_HZ:g} Hz: differentiated gap with and without low pass",
                     fontsize=11)
        figs.append(save_figure(fig, out / "fig_gap_rate_estimate.png", dpi=100))
    return figs


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    parser = experiment_parser(__doc__.splitlines()[1], default_out="out/validation")
    parser.add_argument("--no-sweep", action="store_true", help="only the six Table 4 runs, no sensitivity sweeps")
    parser.add_argument("--sweep", action="store_true", help="run the sweeps also with --hil / --realtime")
    args = parser.parse_args(argv)
    t_start = time.perf_counter()
    base, cfg0, out = experiment_setup(args, BASE_CONFIG, QUICK)
    run_dt = cfg0["run"]["dt"]
    sweep = QUICK_SWEEP if args.quick else SWEEP
    if args.no_sweep or ((args.hil or args.realtime) and not args.sweep):
        sweep, unsup_skip = {"da_mu_down": (), "mu_scale": ()}, True
        print("note: sensitivity sweeps skipped (--no-sweep, or --hil/--realtime without --sweep)",
              file=sys.stderr)
    else:
        unsup_skip = False
    sweep_s = QUICK_SWEEP_S if args.quick else SWEEP_S
    n_jobs = n_jobs_for(args)
    cases = cases_for(run_dt)
    unsup_mu = () if unsup_skip else (QUICK_UNSUP_SWEEP_MU if args.quick else UNSUP_SWEEP_MU)
    n_sweep = len(cases) * (len(sweep["da_mu_down"]) * len(sweep["mu_scale"]) + len(unsup_mu))
    progress = Progress(2 * len(cases) + len(cases) + 1 + n_sweep)

    # 1. identification, one per frequency
    jobs = []
    for case in cases:
        name = f"ident_{fhz(case['frequency_hz'])}"
        cfg = make_config(args, base, case, name)
        case["cfg_ident"] = cfg
        if cfg["identification"]["source"] == "identify":
            jobs.append(("identify", name, cfg, out, None, args.hil, args.realtime))
    idents = run_jobs(jobs, n_jobs, progress)
    ident_rows = []
    for case in cases:
        name = f"ident_{fhz(case['frequency_hz'])}"
        cfg = case["cfg_ident"]
        if name in idents:
            res = idents[name]
            if res.p_gu is None:
                print(f"error: identification {name} stopped: {res.stop_reason}: {res.message}", file=sys.stderr)
                return 1
            p_gu = np.array(res.p_gu)
        else:
            from runner.loop import load_p_gu
            ident = cfg["identification"]
            p_gu = np.array(ident["p_gu"]) if ident["source"] == "config" else load_p_gu(ident["file"])
        case["p_gu"] = p_gu
        H = complex(p_gu[0, 0], p_gu[1, 0])
        save_p_gu(out / f"{name}.json", p_gu, {"frequency_hz": case["frequency_hz"],
                                               "H_u": [H.real, H.imag]})
        ident_rows.append({"frequency_hz": case["frequency_hz"], "abs_H_u": abs(H),
                           "phase_H_u_deg": math.degrees(math.atan2(H.imag, H.real))})

    # 2. supervised / unsupervised per frequency, the raw-gap-rate run and the sweep
    jobs, meta = [], {}
    for case in cases:
        key = fhz(case["frequency_hz"])
        for mode, enabled in (("sup", "true"), ("unsup", "false")):
            name = f"{mode}_{key}"
            cfg = make_config(args, base, case, name, [f"supervisor.enabled={enabled}"])
            jobs.append(("run", name, cfg, out, case["p_gu"], args.hil, args.realtime))
            meta[name] = {"case": case, "cfg": cfg, "group": "main"}
        if case["frequency_hz"] == RAW_RATE_HZ:
            name = f"sup_{key}_raw_rate"
            cfg = make_config(args, base, case, name, ["gap_rate.cutoff_hz=0"])
            jobs.append(("run", name, cfg, out, case["p_gu"], args.hil, args.realtime))
            meta[name] = {"case": case, "cfg": cfg, "group": "raw_rate"}
    sweep_dir = out / "sweep"
    for case in cases:
        key = fhz(case["frequency_hz"])
        for da in sweep["da_mu_down"]:
            for scale in sweep["mu_scale"]:
                mu = case["mu_init"] * scale
                name = f"sweep_{key}_da{da:g}_mu{mu:g}"
                c2 = {**case, "mu_init": mu, "da_mu_down": da}
                cfg = make_config(args, base, c2, name, [f"run.duration_s={sweep_s}"])
                jobs.append(("run", name, cfg, sweep_dir, case["p_gu"], args.hil, args.realtime))
                meta[name] = {"case": c2, "cfg": cfg, "group": "sweep", "mu_scale": scale}
        for mu in unsup_mu:
            name = f"unsup_sweep_{key}_mu{mu:g}"
            c2 = {**case, "mu_init": mu}
            cfg = make_config(args, base, c2, name, [f"run.duration_s={sweep_s}", "supervisor.enabled=false"])
            jobs.append(("run", name, cfg, sweep_dir, case["p_gu"], args.hil, args.realtime))
            meta[name] = {"case": c2, "cfg": cfg, "group": "unsup_sweep"}
    results = run_jobs(jobs, n_jobs, progress)

    # 3. analysis from the logs
    data, rows, sweep_rows = {}, [], []
    for name, res in results.items():
        mm = meta[name]
        cfg = mm["cfg"]
        if res.log_path:
            d = adaptation_ticks(res.log_path)
            m = analyze(d, cfg)
            if mm["group"] not in ("sweep", "unsup_sweep"):
                data[name] = (d, cfg)
        else:
            m = {}
        mm["metrics"] = m
        mm["left_by"] = left_stable_regime(m, res.stop_reason, res.t_end) if m else None
    for case in cases:
        key = fhz(case["frequency_hz"])
        for mode in ("sup", "unsup"):
            name = f"{mode}_{key}"
            r, mm = results[name], meta[name]
            m = mm["metrics"]
            rows.append({"run": name, "frequency_hz": case["frequency_hz"], "amplitude_n": case["amplitude_n"],
                         "mu_init": mm["cfg"]["adaptation"]["mu_init"],
                         "da_mu_down": mm["cfg"]["supervisor"]["da_mu_down"],
                         "supervised": mm["cfg"]["supervisor"]["enabled"], "stop_reason": r.stop_reason,
                         "left_stable_regime_by": mm["left_by"], **m, "t_end_s": r.t_end,
                         "message": r.message,
                         "log": pathlib.Path(r.log_path).name if r.log_path else None})
    for name, mm in meta.items():
        if mm["group"] != "sweep":
            continue
        r, m = results[name], mm["metrics"]
        c = mm["case"]
        ok = (r.stop_reason == "completed" and m.get("final_mu") is not None and m["final_mu"] > 0
              and m["final_gap_rel"] is not None and m["final_gap_rel"] <= 0.05
              and m.get("time_to_stability_s") is not None and m["time_to_stability_s"] < 0.5
              and m.get("saturated_s") is None)
        sweep_rows.append({"frequency_hz": c["frequency_hz"], "da_mu_down": c["da_mu_down"],
                           "mu_init": c["mu_init"], "mu_scale": mm["mu_scale"], "stop_reason": r.stop_reason,
                           "rescued": ok, **{k: m.get(k) for k in (
                               "time_to_stability_s", "peak_power_outflow_w", "final_mu",
                               "final_gap_rel", "violations")},
                           "log": str(pathlib.Path(r.log_path).relative_to(out)) if r.log_path else None})
    sweep_rows.sort(key=lambda r: (r["frequency_hz"], r["da_mu_down"], r["mu_init"]))
    unsup_rows = []
    for name, mm in meta.items():
        if mm["group"] != "unsup_sweep":
            continue
        r, m = results[name], mm["metrics"]
        unsup_rows.append({"frequency_hz": mm["case"]["frequency_hz"], "mu_init": mm["case"]["mu_init"],
                           "stop_reason": r.stop_reason, "left_stable_regime_by": mm["left_by"],
                           **{k: m.get(k) for k in ("min_gap_rel", "final_gap_rel", "peak_power_outflow_w",
                                                    "violations")},
                           "log": str(pathlib.Path(r.log_path).relative_to(out)) if r.log_path else None})
    unsup_rows.sort(key=lambda r: (r["frequency_hz"], r["mu_init"]))
    raw_rows = []
    for name, mm in meta.items():
        if mm["group"] != "raw_rate":
            continue
        r, m = results[name], mm["metrics"]
        ref = meta[f"sup_{fhz(RAW_RATE_HZ)}"]
        for lab, mmx, rx in (("low pass", ref, results[f"sup_{fhz(RAW_RATE_HZ)}"]), ("raw difference", mm, r)):
            mx = mmx["metrics"]
            raw_rows.append({"gap_rate": lab, "cutoff_hz": mmx["cfg"]["gap_rate"]["cutoff_hz"],
                             "stop_reason": rx.stop_reason, **{k: mx.get(k) for k in (
                                 "violations", "time_to_stability_s", "peak_power_outflow_w", "final_mu",
                                 "final_gap_rel")}})
    ref_name = f"sup_{fhz(RAW_RATE_HZ)}"
    noise_rows = p_in_noise(*data[ref_name]) if ref_name in data else []

    cols = [("run", "run"), ("frequency_hz", "f [Hz]"), ("amplitude_n", "F [N]"), ("mu_init", "μ_init [1/s]"),
            ("da_mu_down", "Δ↓a_μ"), ("supervised", "supervised"), ("stop_reason", "stop reason"),
            ("left_stable_regime_by", "left stable regime by"), ("saturated_s", "saturated at [s]"),
            ("first_violation_s", "1st violation [s]"), ("time_to_stability_s", "time to stability [s]"),
            ("peak_power_outflow_w", "peak power outflow [W]"), ("energy_outflow_j", "energy outflow [J]"),
            ("final_mu", "final μ [1/s]"), ("min_nu", "min ν"), ("final_gap_rel", "final gap / y_amp^VIR"),
            ("final_gap_offset_rel", "gap offset / y_amp^VIR"), ("peak_gap_rel", "peak gap / y_amp^VIR")]
    c0 = make_config(args, base, cases[0], "x")
    notes = (
        "Adaptation phase of each run "
        f"{c0['run']['duration_s']:g} s (unsupervised runs stop earlier on "
        "divergence or an interlock). Definitions (times from the start of the adaptation phase): "
        "*time to stability* = last tick with P_in < P_lim minus the first one, after which P_in >= P_lim "
        "for the rest of the run (– = not reached: a violation in the last "
        f"{STABLE_TAIL_S:g} s); *peak power outflow* = −min P_in; *energy outflow* = −min E_in; "
        f"*final gap* = half the peak-to-peak gap over the last {FINAL_PERIODS} excitation periods "
        "/ y_amp^VIR = |F/(k − mΩ² + j dΩ)| (the virtual component alone under the excitation); "
        "*gap offset* = the mean gap over those periods / y_amp^VIR (the load-cell offset seen by the "
        "virtual component; the peak filter keeps DC out of the demand); *peak gap* = largest per-period "
        f"gap amplitude / y_amp^VIR; *left stable regime by* = the earliest of: demand at the drive's "
        f"±{1e3 * stroke_limit(c0):g} mm saturation (*saturated*), "
        f"per-period gap amplitude above {GROWTH_FACTOR:g} y_amp^VIR (*growth*), a divergence or interlock "
        f"stop. Supervisor: P_lim = {c0['supervisor']['p_lim']} W, b_μ = {c0['supervisor']['b_mu']:g}, "
        f"Δ↓a_γ = {c0['supervisor']['da_gamma_down']:g}, Δ↑a_γ = {c0['supervisor']['da_gamma_up']:g} "
        f"(blank in Table 4), γ_max = {c0['supervisor']['gamma_max']:g}, b_γ = {c0['supervisor']['b_gamma']:g}; "
        f"Table 4's Δ↓a_μ is {TABLE4_DA_MU_DOWN:g}.")
    extra_md = ["", "## Identification (H_u at the excitation frequency, demand → gap)", ""]
    extra_md += md_table(ident_rows, [("frequency_hz", "f [Hz]"), ("abs_H_u", "abs H_u"),
                                      ("phase_H_u_deg", "∠H_u [deg]")])
    extra_md += ["", f"## Without supervision: μ_init from Table 4's 0.1/s upwards ({sweep_s:g} s runs)", "",
                 "*min gap* = smallest per-period gap amplitude after the first period; a final gap above it "
                 "that has not left the stable regime is a slow growth.", ""]
    extra_md += md_table(unsup_rows, [("frequency_hz", "f [Hz]"), ("mu_init", "μ_init [1/s]"),
                                      ("stop_reason", "stop reason"),
                                      ("left_stable_regime_by", "left stable regime by"),
                                      ("min_gap_rel", "min gap / y_amp^VIR"),
                                      ("final_gap_rel", "final gap / y_amp^VIR"),
                                      ("peak_power_outflow_w", "peak outflow [W]"),
                                      ("violations", "ticks P_in<P_lim")])
    extra_md += ["", f"## Sensitivity: Δ↓a_μ × μ_init ({sweep_s:g} s runs, supervised)", "",
                 "*rescued* = completed, final μ > 0, final gap ≤ 5 % y_amp^VIR, time to stability < 0.5 s, "
                 "never saturated.", ""]
    extra_md += md_table(sweep_rows, [("frequency_hz", "f [Hz]"), ("da_mu_down", "Δ↓a_μ"),
                                      ("mu_init", "μ_init [1/s]"), ("rescued", "rescued"),
                                      ("time_to_stability_s", "time to stability [s]"),
                                      ("peak_power_outflow_w", "peak outflow [W]"), ("final_mu", "final μ"),
                                      ("final_gap_rel", "final gap / y_amp^VIR"), ("violations", "violations")])
    extra_md += ["", f"## Gap-rate estimate ({RAW_RATE_HZ:g} Hz, supervised)", ""]
    extra_md += md_table(raw_rows, [("gap_rate", "g' estimate"), ("cutoff_hz", "cutoff [Hz]"),
                                    ("stop_reason", "stop reason"), ("violations", "violations"),
                                    ("time_to_stability_s", "time to stability [s]"),
                                    ("peak_power_outflow_w", "peak outflow [W]"), ("final_mu", "final μ"),
                                    ("final_gap_rel", "final gap / y_amp^VIR")])
    if noise_rows:
        extra_md += ["", f"P_in recomputed from the logged gap and force of `{ref_name}` over its last 4 s "
                     "(converged) with other low passes on the differentiated gap:", ""]
        extra_md += md_table(noise_rows, [("cutoff_hz", "cutoff [Hz]"), ("min_power_in_w", "min P_in [W]"),
                                          ("std_power_in_w", "std P_in [W]"),
                                          ("ticks_below_p_lim", "ticks < P_lim"),
                                          ("lag_deg_at_f", f"lag at {RAW_RATE_HZ:g} Hz [deg]")])
    figs = make_figures(out, data, cases, {"raw_rate_name": f"sup_{fhz(RAW_RATE_HZ)}_raw_rate"})
    extra = dict(identification=ident_rows, sweep=sweep_rows, unsupervised_sweep=unsup_rows, gap_rate=raw_rows,
                 p_in_noise=noise_rows,
                 cases=[{k: c[k] for k in ("frequency_hz", "amplitude_n", "mu_init", "da_mu_down")} for c in cases],
                 table4_da_mu_down=TABLE4_DA_MU_DOWN, config=str(BASE_CONFIG), quick=bool(args.quick),
                 wall_time_s=time.perf_counter() - t_start)
    md, js = write_summary(out, rows, cols, "Experimental validation on the simulated rig (paper section 5, Table 4)",
                           notes, extra=extra, sections=extra_md)
    report([md, js, *figs], t_start)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
