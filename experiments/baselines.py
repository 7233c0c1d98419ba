#!/usr/bin/env python3
"""The supervised harmonic filter against the compensators labs use, side by side, with the field's tracking metrics.

Every compensator kind (``[compensator]``, docs/compensators.md) on five cases:

* ``numerical``: the numerical case of section 4 (Table 1 plant, 50 Hz, 10 N; configs/numerical_study.toml);
* ``rig_10hz``, ``rig_20hz``, ``rig_30hz``: the simulated rig of section 5 at Table 4's three
  excitations (configs/validation.toml with experiments/validation.py's CASES);
* ``rig_random``: the same rig under band-limited random excitation (2-20 Hz, 4 N RMS, seeded),
  where a harmonic filter has no claim.

The kinds (rows of each table): no compensation (``u = y_vir``); the adaptive harmonic filter at a
fixed mu (no supervisor) and with the power-flow supervisor (the paper); Horiuchi's polynomial
forward prediction; Chae et al.'s adaptive time series (ATS); the time-domain passivity
observer/controller of Ryu and Hannaford alone (on ``u = y_vir``) and on top of the polynomial
prediction. Each case is identified once (P_gu and the delay estimate the delay compensators
start from, from the same identification phase); each kind then gets its best settings from a
small tuning sweep (runner.sweep, the engine of ``rig sweep``): the safe run (completed) with the
lowest RMS gap over RMS y_vir, else the least bad. The chosen run is run again with its log for
the figure.

Outputs in ``--out`` (default out/baselines): ``summary.md`` (a table per case: rows kinds,
columns the tracking metrics of runner.metrics; the tuning sweeps and their choices),
``summary.json``, ``fig_<case>.png`` (the gap envelope of every kind over time, one figure per
case), ``fig_overview.png`` (all cases), and ``<case>/tuning_*/`` (each sweep's results.jsonl).
``--quick`` is a short version (the test's).

    python experiments/baselines.py [--quick] [--out DIR] [--jobs N] [--keep-logs]
"""
from __future__ import annotations

import argparse
import concurrent.futures as cf
import copy
import json
import math
import multiprocessing as mp
import pathlib
import shutil
import sys
import time
import tomllib

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from experiments import validation as val  # noqa: E402
from experiments.lib import fail, md_table, save_figure  # noqa: E402
from runner.build import preflight  # noqa: E402
from runner.loop import run_hybrid_test  # noqa: E402
from runner.metrics import y_amp_vir  # noqa: E402
from runner.sweep import Axis, Sweep, SweepError, point_config, run_point, run_sweep  # noqa: E402
from testconfig import ConfigError, config_hash, dump_toml, load_config  # noqa: E402
from testconfig.load import apply_overrides  # noqa: E402
from tickjit import JitError  # noqa: E402

#: the random case's excitation: band-limited noise on the rig (its nominal 10 Hz: Table 4's first)
RANDOM = ['excitation.kind="random"', "excitation.band_hz=[2.0, 20.0]", "excitation.amplitude_n=[4.0]",
          "excitation.seed=7"]
#: the cases: (name, title, base config, overrides, adaptation s full / quick)
CASES = (
    ("numerical", "numerical case (section 4, Table 1/2): 50 Hz, 10 N", "numerical_study.toml",
     ["identification.settle_s=10.0", "identification.record_s=5.0"], 20.0, 2.0),
    ("rig_10hz", "rig of section 5, Table 4: 10 Hz, 10 N", "validation.toml", val.case_overrides(val.CASES[0]), 10.0,
     1.5),
    ("rig_20hz", "rig of section 5, Table 4: 20 Hz, 40 N", "validation.toml", val.case_overrides(val.CASES[1]), 10.0,
     1.5),
    ("rig_30hz", "rig of section 5, Table 4: 30 Hz, 40 N", "validation.toml", val.case_overrides(val.CASES[2]), 10.0,
     1.5),
    ("rig_random", "rig of section 5, band-limited random excitation: 2-20 Hz, 4 N RMS", "validation.toml",
     [*val.case_overrides(val.CASES[0]), *RANDOM], 10.0, 1.5),
)
QUICK_IDENT = {"numerical": ["identification.settle_s=1.0", "identification.record_s=1.0"],
               "rig": ["identification.settle_s=0.5", "identification.record_s=0.5"]}
#: the kinds, in the order of the tables' rows: (key, label)
KINDS = (
    ("none", "none (u = y_vir)"),
    ("harmonic_fixed", "harmonic filter, fixed μ"),
    ("harmonic_supervised", "harmonic filter + power-flow supervisor (the paper)"),
    ("polynomial", "polynomial prediction (Horiuchi)"),
    ("ats", "adaptive time series (Chae et al.)"),
    ("pc", "passivity controller (Ryu & Hannaford) on u = y_vir"),
    ("pc_polynomial", "passivity controller + polynomial prediction"),
)
#: the keys every tuning point sets (one linked axis of the sweep)
KEYS = ["compensator.kind", "compensator.params", "supervisor.enabled", "adaptation.mu_init",
        "compensator.passivity.enabled", "compensator.passivity.alpha_max"]
#: outcome ranks for choosing a kind's best run: completed first
_RANK = {"synchronized": 0, "stable": 0, "stopped safely": 1, "unsafe": 2}


# --------------------------------------------------------------------------- the tuning points
def _point(kind: str, params: dict | None = None, supervised: bool = True, mu: float | None = None,
           alpha_max: float | None = None, mu_case: float = 1.0) -> list:
    """The values of :data:`KEYS` for one setting."""
    return [kind, dict(params or {}), supervised, float(mu if mu is not None else mu_case), alpha_max is not None,
            float(alpha_max if alpha_max is not None else 100.0)]


def stage1(case: str, mu_case: float, tau: float, quick: bool) -> dict[str, list[tuple[str, list]]]:
    """The tuning points of every kind but the composite one: ``{kind: [(label, values of KEYS)]}``."""
    num = case == "numerical"
    given = {"delay_source": "given", "delay_s": tau}
    fixed = ([1.0] if quick else [0.3, 1.0, 3.0]) if num else ([100.0] if quick else [30.0, 100.0, 300.0, 1000.0])
    sup = [mu_case] if quick else [mu_case / 5, mu_case, 5 * mu_case]
    steps = [0.0, 1e-3] if quick else [0.0, 1e-3, 2e-3]
    scales = [1.0] if quick else [0.8, 1.0, 1.2]
    filters = [100.0] if quick else [0.0, 100.0]
    windows = [0.5] if quick else [0.5, 1.0]
    bounds = {"nominal": {}, "wide": {"a0_range": [0.1, 20.0], "a1_range": [0.0, 0.2], "a2_range": [0.0, 0.01]}}
    alphas = [100.0] if quick else [10.0, 100.0, 1000.0]
    out = {
        "none": [("—", _point("none", mu_case=mu_case))],
        "harmonic_fixed": [(f"μ = {m:g}/s", _point("harmonic", supervised=False, mu=m)) for m in fixed],
        "harmonic_supervised": [(f"μ_init = {m:g}/s", _point("harmonic", mu=m)) for m in sup],
        "polynomial": [(f"step {1e3 * s:g} ms, delay × {c:g}",
                        _point("polynomial", {**given, "step_s": s, "delay_scale": c}, mu_case=mu_case))
                       for s in steps for c in scales],
        "ats": [(f"{f'low pass {f:g} Hz' if f else 'no low pass'}, window {w:g} s, {b} bounds",
                 _point("ats", {**given, "filter_hz": f, "window_s": w, **bounds[b]}, mu_case=mu_case))
                for f in filters for w in windows for b in (["nominal"] if quick else bounds)],
        "pc": [(f"α_max = {a:g} N s/m", _point("none", alpha_max=a, mu_case=mu_case)) for a in alphas],
    }
    return out


def stage2(best_poly: list, quick: bool) -> dict[str, list[tuple[str, list]]]:
    """The passivity controller on top of the best polynomial prediction."""
    alphas = [100.0] if quick else [10.0, 100.0, 1000.0]
    p = best_poly[1]
    return {"pc_polynomial": [(f"step {1e3 * p['step_s']:g} ms, delay × {p['delay_scale']:g}, α_max = {a:g} N s/m",
                               _point("polynomial", p, alpha_max=a, mu_case=best_poly[3])) for a in alphas]}


def best(results: list[dict]) -> dict:
    """A kind's best run: completed safely first, then the lowest RMS gap over RMS y_vir."""
    def key(r):
        g = r["metrics"].get("gap_rms_over_vir")
        return _RANK.get(r["outcome"], 3), g if g is not None else math.inf
    return min(results, key=key)


# --------------------------------------------------------------------------- one case
def case_tables(name: str, config: str, overrides: list[str], duration: float, quick: bool) -> dict:
    tables = tomllib.loads((ROOT / "configs" / config).read_text())
    apply_overrides(tables, [*overrides, *(QUICK_IDENT["numerical" if name == "numerical" else "rig"] if quick else []),
                             f"run.duration_s={duration}"])
    return tables


def identify(name: str, tables: dict) -> dict:
    """P_gu and the delay estimate of the case, from one identification phase."""
    cfg = load_config(base=copy.deepcopy(tables), overrides=[f'run.name="{name}_identify"'])
    res = run_hybrid_test(cfg, None, identify_only=True)
    if res.stop_reason != "completed" or res.p_gu is None:
        fail(f"{name}: the identification ended: {res.stop_reason}: {res.message}", 1)
    return {"p_gu": res.p_gu, "delay_s": res.delay_s[0]}


def tune(name: str, tables: dict, ident: dict, out: pathlib.Path, executor, quick: bool, log) -> dict:
    """The tuning sweeps of one case; returns ``{kind: {"label", "values", "result", "all": [...]}}``."""
    base = copy.deepcopy(tables)
    base["identification"] = {**base.get("identification", {}), "source": "config", "p_gu": ident["p_gu"]}
    mu_case = float(base.get("adaptation", {}).get("mu_init", 10.0))
    chosen: dict = {}

    def sweep(stage: str, points: dict) -> None:
        labels = [(kind, lab) for kind, pts in points.items() for lab, _ in pts]
        values = [v for pts in points.values() for _, v in pts]
        sw = Sweep(f"{name}_{stage}", base, [Axis(list(KEYS), values=values)], map=[])
        t0 = time.perf_counter()
        res = run_sweep(sw, out / name / f"tuning_{stage}", executor, logs="none")
        log(f"{name}: {stage}: {len(res)} runs in {time.perf_counter() - t0:.0f} s")
        for (kind, lab), r in zip(labels, res):
            r["label"] = lab
            chosen.setdefault(kind, {"all": []})["all"].append(r)
        for kind in points:
            b = best(chosen[kind]["all"])
            chosen[kind].update(label=b["label"], values=[b["values"][k] for k in KEYS], result=b)

    sweep("1", stage1(name, mu_case, ident["delay_s"], quick))
    sweep("2", stage2(chosen["polynomial"]["values"], quick))
    return chosen


def final_runs(name: str, tables: dict, ident: dict, chosen: dict, out: pathlib.Path, executor) -> dict:
    """The chosen setting of every kind again, with its log: its gap envelope for the figure."""
    base = copy.deepcopy(tables)
    base["identification"] = {**base.get("identification", {}), "source": "config", "p_gu": ident["p_gu"]}
    sw = Sweep(f"{name}_final", base, [Axis(list(KEYS), values=[chosen[k]["values"] for k, _ in KINDS])])
    logs = out / name / "final"
    futures = {}
    for kind, _ in KINDS:
        cfg = point_config(sw, dict(zip(KEYS, chosen[kind]["values"])), f"{name}_{kind}")
        job = {"toml": dump_toml(cfg), "hash": config_hash(cfg), "values": {}, "index": 0, "logs": "all",
               "out": str(logs.resolve()), "sync_gap_rel": val.SYNC_GAP_REL}
        futures[kind] = (executor.submit(run_point, job), cfg)
    return {kind: (fut.result(), cfg) for kind, (fut, cfg) in futures.items()}


#: points of a gap envelope at most (blocks of whole excitation periods)
ENVELOPE_POINTS = 150


def envelope(log_path: str, cfg) -> tuple[np.ndarray, np.ndarray]:
    """Half the peak-to-peak gap over blocks of whole excitation periods (at most :data:`ENVELOPE_POINTS`
    blocks) over y_amp^VIR, against the phase's time."""
    from experiments.lib import adaptation_ticks, block_reduce, period_ticks
    d = adaptation_ticks(log_path, ("gap",))
    per = period_ticks(cfg)
    n = per * max(1, math.ceil(len(d["t"]) / per / ENVELOPE_POINTS))
    tb, p2p = block_reduce(d["t"], d["gap"], n, np.ptp)
    return tb, 0.5 * p2p / y_amp_vir(cfg)


def _plain(m: dict) -> dict:
    """Metrics as results.jsonl holds them (NaN as None), to compare a re-run with its sweep's run."""
    return json.loads(json.dumps(m, default=lambda o: None).replace("NaN", "null"))


# --------------------------------------------------------------------------- tables and figures
def _pct(x):
    return None if x is None else 100.0 * x


def row_of(kind_label: str, chosen: dict) -> dict:
    r = chosen["result"]
    m = r["metrics"]
    amp, ph = m.get("harmonic_amp_error"), m.get("harmonic_phase_error_deg")
    return {"kind": kind_label, "settings": chosen["label"], "outcome": r["outcome"],
            "delay_ms": None if m.get("tracking_delay_s") is None else 1e3 * m["tracking_delay_s"],
            "rms": _pct(m.get("gap_rms_over_vir")), "rms_final": _pct(m.get("gap_rms_over_vir_final")),
            "peak": _pct(m.get("gap_peak_over_vir")),
            "amp": _pct(amp[0]) if amp else None, "phase": ph[0] if ph else None,
            "energy_out": m.get("energy_outflow_j"), "tts": m.get("time_to_stability_s"),
            "pc_diss": m.get("pc_dissipated_j"), "final_gap": _pct(m.get("final_gap_rel")),
            "offset": _pct(m.get("final_gap_offset_rel"))}


COLUMNS = [("kind", "kind"), ("settings", "best settings (tuning sweep)"), ("outcome", "outcome"),
           ("delay_ms", "delay [ms]"), ("rms", "RMS gap / RMS y_vir [%]"), ("rms_final", "… last 2 s [%]"),
           ("peak", "peak gap / peak y_vir [%]"), ("final_gap", "final gap / y_amp^VIR [%]"),
           ("offset", "gap offset / y_amp^VIR [%]"), ("amp", "amplitude error at Ω [%]"),
           ("phase", "phase error at Ω [°]"), ("energy_out", "energy out [J]"), ("tts", "time to stability [s]"),
           ("pc_diss", "PC dissipated [J]")]
TUNING_COLUMNS = [("kind", "kind"), ("settings", "settings"), ("outcome", "outcome"), ("rms", "RMS gap / RMS y_vir [%]"),
                  ("rms_final", "… last 2 s [%]"), ("peak", "peak gap / peak y_vir [%]"),
                  ("final_gap", "final gap / y_amp^VIR [%]"), ("chosen", "chosen")]


#: how a column's numbers are written: fixed decimals for ms and degrees, three significant digits else
_DECIMALS = {"delay_ms": 3, "phase": 2}


def _cell(key: str, v):
    if not isinstance(v, float):
        return v
    if key in _DECIMALS:
        d = _DECIMALS[key]
        return f"{round(v, d) + 0.0:.{d}f}"          # + 0.0: no "-0.000"
    return f"{v:.3g}"


def table(rows: list[dict], columns: list[tuple[str, str]]) -> list[str]:
    """:func:`experiments.lib.md_table` of ``rows`` with the numbers written as :func:`_cell` does."""
    return md_table([{k: _cell(k, v) for k, v in r.items()} for r in rows], columns)


def figure(path: pathlib.Path, title: str, curves: dict, axes=None):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    own = axes is None
    if own:
        fig, axes = plt.subplots(figsize=(9, 4.2))
    styles = {"none": ("0.4", "-"), "harmonic_fixed": ("#1f77b4", "--"), "harmonic_supervised": ("#1f77b4", "-"),
              "polynomial": ("#ff7f0e", "-"), "ats": ("#2ca02c", "-"), "pc": ("#d62728", ":"),
              "pc_polynomial": ("#9467bd", "-.")}
    for kind, label in KINDS:
        if kind in curves:
            t, e = curves[kind]
            c, ls = styles[kind]
            axes.semilogy(t, np.maximum(e, 1e-5), color=c, ls=ls, lw=1.2, label=label)
    axes.set_xlabel("time in the adaptation phase [s]")
    axes.set_ylabel(r"gap envelope / $y^{VIR}_{amp}$")
    axes.set_title(title, fontsize=9)
    axes.grid(True, which="both", alpha=0.3)
    if own:
        axes.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
        return save_figure(fig, path, dpi=100)
    return None


# --------------------------------------------------------------------------- main
def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/baselines", help="output folder (default out/baselines)")
    ap.add_argument("--quick", action="store_true", help="short runs and one setting per kind (for the tests)")
    ap.add_argument("--jobs", type=int, default=None, help="worker processes (default: the CPU count)")
    ap.add_argument("--keep-logs", action="store_true", help="keep the MCAP logs of the chosen runs")
    args = ap.parse_args(argv)
    t_start = time.perf_counter()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    def log(text):
        print(f"[{time.perf_counter() - t_start:6.1f} s] {text}", file=sys.stderr, flush=True)

    cases = []
    try:
        for name, title, config, over, dur, qdur in CASES:
            tables = case_tables(name, config, over, qdur if args.quick else dur, args.quick)
            cfg = load_config(base=copy.deepcopy(tables))
            preflight(cfg)
            cases.append((name, title, tables))
    except ConfigError as e:
        fail(str(e))
    except JitError as e:
        fail(str(e), 1)
    for name, _, _ in cases:
        shutil.rmtree(out / name, ignore_errors=True)        # a fresh run: no results of other code reused
    jobs = args.jobs or mp.cpu_count()
    idents = {}
    with cf.ProcessPoolExecutor(jobs, mp_context=mp.get_context("spawn")) as pool:
        for (name, _, tables), ident in zip(cases, pool.map(identify, [c[0] for c in cases], [c[2] for c in cases])):
            idents[name] = ident
            log(f"{name}: identified, delay {1e3 * ident['delay_s']:.3f} ms")
        # the cases' sweeps side by side on the one pool (each run_sweep waits for its own runs)
        try:
            with cf.ThreadPoolExecutor(len(cases)) as th:
                tuned = dict(zip([c[0] for c in cases], th.map(
                    lambda c: tune(c[0], c[2], idents[c[0]], out, pool, args.quick, log), cases)))
        except SweepError as e:
            fail(str(e))
        finals = {}
        with cf.ThreadPoolExecutor(len(cases)) as th:
            for c, f in zip(cases, th.map(lambda c: final_runs(c[0], c[2], idents[c[0]], tuned[c[0]], out, pool),
                                          cases)):
                finals[c[0]] = f
    log("runs done; tables and figures")

    md = ["# Baselines side by side: the supervised harmonic filter and the compensators labs use", "",
          f"`python experiments/baselines.py{' --quick' if args.quick else ''}`. Metrics of runner.metrics over the "
          "adaptation phase: *delay* = lag of y_exp behind y_vir by normalized cross-correlation over the last 2 s; "
          "*RMS gap / RMS y_vir* over the whole phase and over its last 2 s; *peak gap / peak y_vir* over the "
          "whole phase; *final gap* = half the peak-to-peak gap over the last 4 excitation periods and *gap "
          "offset* = its mean, both over y_amp^VIR (the virtual component's own amplitude; the harmonic filter's "
          "peak filter keeps DC, such as a load-cell zero error, out of its demand by design); "
          "*amplitude / phase error at Ω* = |Y_exp/Y_vir| − 1 and ∠(Y_exp/Y_vir) of the fitted "
          "fundamental over the last 2 s (harmonic excitation only); *energy out* = −min E_in of the transfer "
          "system (the actuation; with a passivity controller it took *PC dissipated* out again); *time to "
          "stability* = last tick with P_in < P_lim minus the first (– = not reached), P_lim of [supervisor] for "
          "every kind; *outcome* as runner.metrics.outcome (synchronized: final gap ≤ 5 % y_amp^VIR). Each kind's "
          "settings are the best of its tuning sweep (completed safely, then the lowest whole-phase RMS ratio; "
          "below each table).", ""]
    summary = {"quick": bool(args.quick), "cases": {}}
    curves_all = {}
    for name, title, tables in cases:
        chosen, fin = tuned[name], finals[name]
        rows = [row_of(label, chosen[kind]) for kind, label in KINDS]
        curves = {}
        for kind, _ in KINDS:
            r, cfg = fin[kind]
            same = _plain(r["metrics"]) == _plain(chosen[kind]["result"]["metrics"])
            if not same:
                log(f"{name}: {kind}: the re-run's metrics differ from the sweep's (not deterministic?)")
            if r.get("log"):
                curves[kind] = envelope(r["log"], cfg)
        curves_all[name] = curves
        ident = idents[name]
        cfg0 = load_config(base=copy.deepcopy(tables))
        md += [f"## {title}", "",
               f"y_amp^VIR = {1e3 * y_amp_vir(cfg0):.4g} mm; identified delay (phase lag of y_exp behind the demand "
               f"at {cfg0.excitation.frequency_hz:g} Hz) {1e3 * ident['delay_s']:.3f} ms; "
               f"{cfg0.run.duration_s:g} s of adaptation per run.", ""]
        md += table(rows, COLUMNS)
        tuning = []
        for kind, label in KINDS:
            for r in chosen[kind]["all"]:
                tr = row_of(label, {"result": r, "label": r["label"]})
                tr["chosen"] = "◀" if r is chosen[kind]["result"] else ""
                tuning.append(tr)
        md += ["", f"Tuning sweep ({len(tuning)} runs):", ""] + table(tuning, TUNING_COLUMNS) + [""]
        fig = figure(out / f"fig_{name}.png", title, curves)
        md += [f"![gap envelopes, {name}](fig_{name}.png)", ""]
        summary["cases"][name] = {"title": title, "identification": ident, "rows": rows, "tuning": tuning,
                                  "figure": str(fig)}
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(cases), 1, figsize=(9, 2.5 * len(cases) + 0.8), sharex=False)
    for ax, (name, title, _) in zip(np.atleast_1d(axes), cases):
        figure(None, title, curves_all[name], axes=ax)
    handles, labels = np.atleast_1d(axes)[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=3, fontsize=7)
    fig.tight_layout(rect=(0, 0.045, 1, 1))
    fig.savefig(out / "fig_overview.png", dpi=90)
    plt.close(fig)
    wall = time.perf_counter() - t_start
    md += [f"Wall time {wall:.0f} s with {jobs} worker process(es)."]
    summary["wall_s"] = wall
    (out / "summary.md").write_text("\n".join(md) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=1, default=lambda o: None) + "\n")
    if not args.keep_logs:
        for name, _, _ in cases:
            shutil.rmtree(out / name / "final", ignore_errors=True)
    print((out / "summary.md").read_text())
    print(f"wrote {out / 'summary.md'}, {out / 'summary.json'}, {out / 'fig_overview.png'} and one figure per case")
    print(f"wall time {wall:.1f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
