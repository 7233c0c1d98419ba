#!/usr/bin/env python3
"""Robustness of the supervised filter, supervised against unsupervised: seven studies on ``rig sweep``.

On the simulated rig of section 5 at Table 4's 10 Hz excitation (configs/validation.toml with the
validation's 10 Hz case values) and, for the peak filter, on the numerical case of section 4:

1. ``mu_init``: from the stable regime to 100x past the unsupervised border.
2. ``identification``: P_gu's magnitude x0.5 ... x2 and its phase 0 ... 180 deg wrong.
3. ``change``: the rig changes mid-test, after the filter has converged (drive gain, load-cell
   delay, spring stiffness), without the online re-identification ([reidentify]) and with it,
   Algorithm 1 restarting at ``reidentify.mu_restart_rel``'s default share of mu_init without the
   grace and with ``reidentify.grace_s`` / ``grace_energy_j``'s default grace, and at mu_init
   itself with the grace (where the grace must not help: its budget, the gross energy put out,
   or the supervisor take over).
4. ``sensors``: load-cell noise and delay.
5. ``peak_filter``: its Q (and none at all) against Delta_down a_mu on the numerical case.
6. ``energy``: the energy-aware violation test against a permissive P_lim, past the border.
7. ``montecarlo``: the rig's uncertain parameters drawn at once (friction levels and Stribeck
   velocity, drive gains, sensor delays, spring k and k3 within +/-20 %), each draw identified
   on its own rig as a lab would.

Every study is one sweep (:mod:`runner.sweep`, the engine of ``rig sweep``): its table (CSV,
Markdown), its outcome map and heat maps in ``--out/<study>/``. ``report.md`` gathers the maps
and states, from the tables, where the unsupervised filter fails and the supervised one stays
safe, where both stay safe but never synchronize, and where the supervisor cannot keep the test
safe. ``--quick`` runs a few points of each study (what the tests run).

    python experiments/robustness.py [--quick] [--out DIR] [--jobs N] [--dask local | --scheduler URL]
                                     [--only STUDY,...]
"""
from __future__ import annotations

import argparse
import json
import math
import pathlib
import sys
import time
import tomllib

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from experiments.lib import fail  # noqa: E402
from rigcli.sweep import _Executor, plot_map, write_tables  # noqa: E402
from runner.loop import run_hybrid_test  # noqa: E402
from runner.sweep import Axis, Sweep, SweepError, run_sweep  # noqa: E402
from testconfig import ConfigError, load_config  # noqa: E402
from testconfig.schema import Reidentify  # noqa: E402

STUDIES = ("mu_init", "identification", "change", "sensors", "peak_filter", "energy", "montecarlo")
#: the 10 Hz case of experiments/validation.py (Table 4 with this rig's mu_init and Delta_down a_mu)
CASE_10HZ = ["excitation.frequency_hz=10.0", "excitation.amplitude_n=[10.0]", "adaptation.mu_init=2500.0",
             "supervisor.da_mu_down=0.002"]
SUP = Axis(["supervisor.enabled"], values=[True, False])
#: reidentify.mu_restart_rel's default (the change study sets it against the full restart at mu_init)
MU_RESTART_REL = Reidentify.__dataclass_fields__["mu_restart_rel"].default
#: reidentify.grace_s's and grace_energy_j's defaults (the change study sets the grace against none)
GRACE_S = Reidentify.__dataclass_fields__["grace_s"].default
GRACE_J = Reidentify.__dataclass_fields__["grace_energy_j"].default
#: the springs of models_mjcf/linear_rig: two tendons, F = 2 k_s x (1 - L0 / sqrt(L^2 + x^2)), L = 0.06 m
SPRING_KS, SPRING_L0, SPRING_L = 6736.1, 0.051432, 0.060


def _p_gu(tables: dict) -> list:
    """P_gu identified once on the study's nominal rig (the studies then vary the rest)."""
    cfg = load_config(base=json.loads(json.dumps(tables)), overrides=['run.name="identify"'])
    res = run_hybrid_test(cfg, None, identify_only=True)
    if res.stop_reason != "completed":
        fail(f"the identification of the base configuration ended: {res.message}", 1)
    return res.p_gu


def _with(tables: dict, **sections) -> dict:
    t = json.loads(json.dumps(tables))
    for sec, vals in sections.items():
        t.setdefault(sec, {}).update(vals)
    return t


def _spring(factor_k: float, factor_k3: float) -> tuple[float, float]:
    """``(k_s, L0)`` of the two tendons for the rig's linear and cubic stiffness scaled by these factors.

    From the Taylor coefficients at x = 0: k = 2 k_s (1 - L0/L), k3 = k_s L0 / L^3, so
    ``k_s = (k + 2 k3 L^2) / 2``, ``L0 = k3 L^3 / k_s``.
    """
    k = 2 * SPRING_KS * (1 - SPRING_L0 / SPRING_L) * factor_k
    k3 = SPRING_KS * SPRING_L0 / SPRING_L ** 3 * factor_k3
    ks = 0.5 * (k + 2 * k3 * SPRING_L ** 2)
    return ks, k3 * SPRING_L ** 3 / ks


def studies(quick: bool, rig: dict, numerical: dict, p_gu_rig: list | None, p_gu_num: list | None,
            seed: int) -> dict[str, Sweep]:
    """The seven sweeps (P_gu given where the study is not about identification)."""
    dur = 3.0 if quick else 10.0
    given = _with(rig, identification={"source": "config", "p_gu": p_gu_rig}, run={"duration_s": dur}) \
        if p_gu_rig is not None else None
    out: dict[str, Sweep] = {}
    if given is None:                        # only the studies that identify for themselves
        given = rig
    # 1. mu_init: the unsupervised border at 10 Hz lies between 10^2 and 10^3 1/s on this rig
    mus = [300.0, 3000.0, 30000.0] if quick else [float(x) for x in np.logspace(1, 5, 9)]
    out["mu_init"] = Sweep("mu_init", given, [Axis(["adaptation.mu_init"], values=mus), SUP],
                           map=["adaptation.mu_init", "supervisor.enabled"])
    # 2. identification error (at the case's own mu_init)
    gains = [0.5, 2.0] if quick else [0.5, 0.71, 1.0, 1.41, 2.0]
    phases = [0.0, 120.0] if quick else [0.0, 45.0, 90.0, 120.0, 150.0, 180.0]
    out["identification"] = Sweep("identification", given, [
        Axis(["identification.error_gain"], values=gains), Axis(["identification.error_phase_deg"], values=phases),
        SUP], map=["identification.error_phase_deg", "identification.error_gain"])
    # 3. a change mid-test, after convergence (at t = 4 s of a P_gu-given run: no identification before it)
    t_change = 1.5 if quick else 4.0
    changes = [["drive.kp_pos", 60.0], ["sensor.force.delay_s", 1e-3]] if quick else [
        ["drive.kp_pos", 120.0], ["drive.kp_pos", 60.0], ["sensor.force.delay_s", 5e-4],
        ["sensor.force.delay_s", 1e-3], ["tendon.spring_*.stiffness", 0.6 * SPRING_KS],
        ["tendon.spring_*.stiffness", 1.6 * SPRING_KS]]
    ch = _with(given, run={"duration_s": 4.0 if quick else 16.0},
               reidentify={"after_s": 1.0, "settle_s": 0.5 if quick else 1.0, "record_s": 0.5 if quick else 1.0})
    ch["rig"] = dict(ch["rig"], events=[{"t_s": t_change, "target": "drive.kp_pos", "value": 190.0}])
    # without re-identification; with it at the default restart share without and with the grace; at mu_init
    # with the grace
    out["change"] = Sweep("change", ch, [
        Axis(["rig.events[0].target", "rig.events[0].value"], values=changes),
        Axis(["reidentify.enabled", "reidentify.mu_restart_rel", "reidentify.grace_s"],
             values=[[False, MU_RESTART_REL, GRACE_S], [True, MU_RESTART_REL, 0.0], [True, MU_RESTART_REL, GRACE_S],
                     [True, 1.0, GRACE_S]]), SUP],
        map=["rig.events[0].target+rig.events[0].value",
             "supervisor.enabled+reidentify.enabled+reidentify.mu_restart_rel+reidentify.grace_s"])
    # 4. load-cell noise and delay
    noise = [0.02, 0.5] if quick else [0.0, 0.02, 0.1, 0.5, 2.0]
    delay = [1e-4, 1e-3] if quick else [0.0, 1e-4, 3e-4, 1e-3, 2e-3]
    out["sensors"] = Sweep("sensors", given, [
        Axis(["rig.sensors.force.noise_std"], values=noise), Axis(["rig.sensors.force.delay_s"], values=delay), SUP],
        map=["rig.sensors.force.delay_s", "rig.sensors.force.noise_std"])
    # 5. the peak filter on the numerical case (20 s of adaptation, as the issue measured)
    if p_gu_num is not None:
        num = _with(numerical, identification={"source": "config", "p_gu": p_gu_num},
                    run={"duration_s": 5.0 if quick else 20.0})
        qs = [[False, 10.0], [True, 10.0]] if quick else [[False, 10.0], [True, 2.0], [True, 5.0], [True, 10.0],
                                                          [True, 20.0]]
        das = [0.0005, 0.002] if quick else [0.0005, 0.001, 0.002, 0.005]
        out["peak_filter"] = Sweep("peak_filter", num, [
            Axis(["peak_filter.enabled", "peak_filter.q"], values=qs), Axis(["supervisor.da_mu_down"], values=das)],
            map=["supervisor.da_mu_down", "peak_filter.enabled+peak_filter.q"])
    # 6. energy-aware supervision, 3x past the border, P_lim from Table 4's to permissive
    en = _with(given, adaptation={"mu_init": 7500.0})
    out["energy"] = Sweep("energy", en, [
        Axis(["supervisor.p_lim"], values=[-0.3, -3.0] if quick else [-0.3, -1.0, -3.0, -10.0]),
        Axis(["supervisor.energy_limit_j"], values=[-math.inf, -0.05] if quick else [-math.inf, -0.2, -0.05, -0.01])],
        map=["supervisor.p_lim", "supervisor.energy_limit_j"])
    # 7. Monte Carlo over the rig's uncertain parameters, each draw identified on its own rig
    n = 6 if quick else 150
    rng = np.random.default_rng(seed)
    rows = []
    for _ in range(n):
        ks, l0 = _spring(rng.uniform(0.8, 1.2), rng.uniform(0.8, 1.2))
        fc = 4.0 * rng.uniform(0.6, 1.4)
        rows.append([
            float(190.0 * rng.uniform(0.8, 1.2)), float(700.0 * rng.uniform(0.8, 1.2)),
            float(1e-4 * rng.integers(0, 4)), float(1e-4 * rng.integers(1, 3)),
            [{"t_s": 0.0, "target": "tendon.spring_*.stiffness", "value": ks},
             {"t_s": 0.0, "target": "tendon.spring_*.springlength", "value": l0},
             {"t_s": 0.0, "target": "actuator.guide_friction.lugre_coulomb", "value": fc},
             {"t_s": 0.0, "target": "actuator.guide_friction.lugre_static", "value": fc * rng.uniform(1.2, 1.8)},
             {"t_s": 0.0, "target": "actuator.guide_friction.lugre_stribeck", "value": 0.005 * rng.uniform(0.5, 2)},
             {"t_s": 0.0, "target": "actuator.guide_friction.damping", "value": 6.0 * rng.uniform(0.6, 1.4)}]])
    mc = _with(rig, run={"duration_s": dur}, identification={"settle_s": 1.0, "record_s": 1.0})
    out["montecarlo"] = Sweep("montecarlo", mc, [
        Axis(["rig.drive_params.kp_pos", "rig.drive_params.kp_vel", "rig.sensors.force.delay_s",
              "rig.sensors.position.delay_s", "rig.events"], values=rows), SUP],
        map=["supervisor.enabled"])
    return out


# --------------------------------------------------------------------------- the report
def _label(r: dict, keys: list[str]) -> str:
    parts = []
    for k in keys:
        v = r["values"].get(k)
        if isinstance(v, list) and v and isinstance(v[0], dict):
            v = f"{len(v)} events"
        elif isinstance(v, float):
            v = f"{v:g}"
        parts.append(f"{k.split('.')[-1]} = {v}")
    return ", ".join(parts)


def findings(name: str, sweep: Sweep, results: list[dict]) -> list[str]:
    """What a lab reads off a study, from its table: counts and the points, in words."""
    sup_key = "supervisor.enabled"
    other = [k for a in sweep.axes for k in a.keys if k != sup_key and k != "rig.events"]
    lines = []
    count = {o: sum(r["outcome"] == o for r in results) for o in ("synchronized", "stable", "stopped safely",
                                                                  "unsafe")}
    lines.append(f"{len(results)} runs: {count['synchronized']} synchronized, {count['stable']} stable, "
                 f"{count['stopped safely']} stopped safely, {count['unsafe']} unsafe.")
    if any(sup_key in a.keys for a in sweep.axes):
        pairs: dict[str, dict] = {}
        for r in results:
            key = json.dumps({k: r["values"].get(k) for k in other}, sort_keys=True)
            pairs.setdefault(key, {})[bool(r["values"][sup_key])] = r
        rescued = [p[True] for p in pairs.values() if True in p and False in p
                   and p[False]["outcome"] in ("stopped safely", "unsafe")
                   and p[True]["outcome"] in ("synchronized", "stable")]
        both_safe_unsynced = [p[True] for p in pairs.values() if True in p and False in p
                              and p[True]["outcome"] == "stable" and p[False]["outcome"] == "stable"]
        sup_unsafe = [p[True] for p in pairs.values() if True in p and p[True]["outcome"] == "unsafe"]
        sup_stopped = [p[True] for p in pairs.values() if True in p and p[True]["outcome"] == "stopped safely"]
        lines.append(f"Unsupervised fails, supervised stays safe: {len(rescued)} of {len(pairs)} settings"
                     + (f" ({'; '.join(_label(r, other) for r in rescued[:6])}"
                        + (", ..." if len(rescued) > 6 else "") + ")" if rescued and other else "") + ".")
        lines.append(f"Both safe, neither synchronized: {len(both_safe_unsynced)}"
                     + (f" ({'; '.join(_label(r, other) for r in both_safe_unsynced[:6])})"
                        if both_safe_unsynced and other else "") + ".")
        lines.append(f"Supervised but stopped by the host's divergence or interlocks: {len(sup_stopped)}"
                     + (f" ({'; '.join(_label(r, other) for r in sup_stopped[:6])})" if sup_stopped and other else "")
                     + f"; supervised and unsafe (the rig's own limits or the stroke reached): {len(sup_unsafe)}"
                     + (f" ({'; '.join(_label(r, other) for r in sup_unsafe[:6])})" if sup_unsafe and other else "")
                     + ".")
    if name == "change":
        lines += _change_findings(results, sup_key)
    if name == "peak_filter":
        for r in results:
            lines.append(f"{_label(r, other)}: final mu {r['metrics'].get('final_mu', float('nan')):.3g} 1/s, final "
                         f"gap {_pct(r['metrics'].get('final_gap_rel'))} of y_amp^VIR ({r['outcome']}).")
    if name == "energy":
        for r in results:
            lines.append(f"{_label(r, other)}: {r['outcome']}, final gap {_pct(r['metrics'].get('final_gap_rel'))}, "
                         f"energy out {r['metrics'].get('energy_outflow_j', float('nan')):.3g} J, "
                         f"{r['metrics'].get('violations')} violations.")
    return lines


def _change_findings(results: list[dict], sup_key: str) -> list[str]:
    """The change study in words: per change, the supervised test without re-identification, with it
    restarting at the default share without and with the grace, and at mu_init with the grace; and when
    the grace recovers the test and when it must not try."""
    def key(r):
        return (r["values"]["rig.events[0].target"], r["values"]["rig.events[0].value"])

    def variant(v):
        if not v.get("reidentify.enabled"):
            return "off"
        rel, g = v.get("reidentify.mu_restart_rel", MU_RESTART_REL), v.get("reidentify.grace_s", GRACE_S)
        return ("full" if rel == 1.0 else "grace" if g > 0 else "plain") if rel in (1.0, MU_RESTART_REL) else None

    by: dict = {}
    for r in results:
        if r["values"].get(sup_key):
            by.setdefault(key(r), {})[variant(r["values"])] = r

    def cell(r):
        m = r["metrics"]
        tried = "" if m.get("reidentifications") or not r["values"].get("reidentify.enabled") else (
            ", refused to probe" if m.get("reidentify_refused") else ", no probe")
        return (f"{r['outcome']} (final gap {_pct(m.get('final_gap_rel'))}, final mu {m.get('final_mu', math.nan):.3g} "
                f"1/s, energy out {m.get('energy_outflow_j', math.nan):.3g} J{tried})")

    lines = []
    recovered, not_recovered, budget = [], [], []
    for (tgt, val), v in by.items():
        if not {"off", "plain", "grace"} <= v.keys():
            continue
        parts = [f"without re-identification {cell(v['off'])}",
                 f"re-identified, restarting at {MU_RESTART_REL:g} mu_init without the grace {cell(v['plain'])}",
                 f"with the grace ({GRACE_S:g} s, {GRACE_J:g} J) {cell(v['grace'])}"]
        if "full" in v:
            parts.append(f"restarting at mu_init with the grace {cell(v['full'])}")
        lines.append(f"After {tgt} := {val:g}, supervised: " + "; ".join(parts) + ".")
        g, pl = v["grace"], v["plain"]
        probed = g["metrics"].get("reidentifications")
        label = f"{tgt.split('.')[-1]} := {val:g}"
        if probed and g["outcome"] == "synchronized" and pl["outcome"] != "synchronized":
            recovered.append(label)
        elif probed and g["outcome"] != "synchronized":
            not_recovered.append(f"{label} ({g['outcome']}, final mu {g['metrics'].get('final_mu', math.nan):.3g})")
        f = v.get("full")
        if f is not None and f["metrics"].get("reidentifications") and f["outcome"] != "synchronized":
            budget.append((f"{label}: {f['outcome']}, energy out {f['metrics'].get('energy_outflow_j', math.nan):.3g} J",
                           f["outcome"] == "unsafe"))
    lines.append(f"The grace recovers a re-identified test that the restart alone leaves unsynchronized: "
                 f"{len(recovered)}" + (f" ({'; '.join(recovered)})" if recovered else "") + ".")
    lines.append("Re-identified with the grace but not synchronized (after the grace, or once its energy budget "
                 f"is spent, Algorithm 1 takes mu down as ever and the test stays safe): {len(not_recovered)}"
                 + (f" ({'; '.join(not_recovered)})" if not_recovered else "") + ".")
    lines.append("Where the grace must not try, a restart at mu_init past the changed rig's border: the grace "
                 "lets theta run off until its energy budget (the gross energy put out since the restart, inflow "
                 "never offsetting it) or its time ends it, and the supervisor, or the host's interlocks, take "
                 f"over: {len(budget)}" + (f" ({'; '.join(b for b, _ in budget)})" if budget else "")
                 + f"; unsafe among them: {sum(u for _, u in budget)}.")
    return lines


def _pct(x) -> str:
    return "–" if x is None else f"{100 * x:.3g} %"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/robustness", help="output folder (default out/robustness)")
    ap.add_argument("--quick", action="store_true", help="a few points of each study (for the tests)")
    ap.add_argument("--jobs", type=int, default=None, help="local worker processes (default: one per core)")
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--dask", choices=["local"], default=None, help="run on a dask.distributed LocalCluster")
    g.add_argument("--scheduler", default=None, help="run on this dask.distributed scheduler (tcp://HOST:PORT)")
    ap.add_argument("--only", default=None, help=f"comma-separated studies of {','.join(STUDIES)}")
    ap.add_argument("--seed", type=int, default=1, help="seed of the Monte Carlo draws")
    ap.add_argument("--logs", choices=["none", "failed", "all"], default="none")
    args = ap.parse_args(argv)
    only = STUDIES if args.only is None else tuple(s.strip() for s in args.only.split(","))
    bad = [s for s in only if s not in STUDIES]
    if bad:
        fail(f"--only: unknown study {bad[0]!r} (known: {', '.join(STUDIES)})")
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    rig = tomllib.loads((ROOT / "configs" / "validation.toml").read_text())
    from testconfig.load import apply_overrides
    apply_overrides(rig, CASE_10HZ)
    numerical = tomllib.loads((ROOT / "configs" / "numerical_study.toml").read_text())
    if args.quick:
        rig.setdefault("identification", {}).update({"settle_s": 1.0, "record_s": 1.0})
        numerical.setdefault("identification", {}).update({"settle_s": 3.0, "record_s": 2.0})
    else:
        numerical.setdefault("identification", {}).update({"settle_s": 10.0, "record_s": 5.0})
    needs_rig = any(s in only for s in STUDIES if s not in ("peak_filter", "montecarlo"))
    try:
        p_gu_rig = _p_gu(rig) if needs_rig else None
        p_gu_num = _p_gu(numerical) if "peak_filter" in only else None
        sweeps = {k: v for k, v in studies(args.quick, rig, numerical, p_gu_rig, p_gu_num, args.seed).items()
                  if k in only}
    except ConfigError as e:
        fail(str(e))
    report = ["# Robustness of the power-flow supervised filter", "",
              f"`python experiments/robustness.py{' --quick' if args.quick else ''}`: the rig of section 5 at "
              "Table 4's 10 Hz excitation (and the numerical case for the peak filter). Outcomes: "
              "**synchronized** (completed, final gap <= 5 % of y_amp^VIR), **stable** (completed, not "
              "synchronized), **stopped safely** (the host's divergence detection or interlocks stopped it), "
              "**unsafe** (the rig's own limits or the drive's stroke reached). Each study's table is in its "
              "folder (`table.md`, `table.csv`).", ""]
    summary = {}
    ex = _Executor(args.jobs, args.dask, args.scheduler)
    with ex as executor:
        for name, sweep in sweeps.items():
            ts = time.perf_counter()
            d = out / name
            try:
                results = run_sweep(sweep, d, executor, logs=args.logs)
            except SweepError as e:
                fail(str(e))
            write_tables(sweep, results, d)
            plot_map(sweep, results, d)
            lines = findings(name, sweep, results)
            summary[name] = {"runs": len(results), "seconds": time.perf_counter() - ts,
                             "outcomes": {o: sum(r["outcome"] == o for r in results)
                                          for o in ("synchronized", "stable", "stopped safely", "unsafe")},
                             "findings": lines}
            report += [f"## {name}", "", *[f"- {ln}" for ln in lines], "", f"![{name}]({name}/map.png)", ""]
            print(f"{name}: {len(results)} runs in {time.perf_counter() - ts:.1f} s on {ex.kind}", file=sys.stderr)
    summary["wall_s"] = time.perf_counter() - t0
    (out / "report.md").write_text("\n".join(report) + "\n")
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    print(f"robustness: {sum(v['runs'] for k, v in summary.items() if k != 'wall_s')} runs in "
          f"{summary['wall_s']:.0f} s; report {out / 'report.md'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
