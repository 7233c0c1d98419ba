"""The digital twin on a rig whose truth is known: calibrate, recover the hidden parameters, predict a hybrid test.

Usage::

    python experiments/calibration.py [--quick] [--out DIR] [--seed N] [--workers N]

1. **A rig with hidden parameters.** The simulated linear rig (configs/validation.toml)
   with its drive gains, moving mass, LuGre friction, viscous damping, springs and
   load-cell delay, offset and bandwidth moved by seeded random factors
   (:func:`perturbation`); the calibration never sees them: they are scenario
   events at t = 0 and sensor keys of the *true* rig's configuration, which only
   the recording uses.
2. **The lab's identification runs** on that rig (``rig excite``'s chirp, multi-sine
   and slow stroke, :mod:`twin.signals`), logged as a lab would log them.
3. **The calibration** of the *nominal* model (``rig calibrate --config
   configs/validation.toml``) from those logs: the twin (model folder, fragment,
   report with the truth beside the fit).
4. **The prediction.** The validation's hybrid tests (experiments/validation.py's
   CASES, supervised; the 30 Hz one at Delta_down a_mu = 0.005, see :func:`cases`) on the true rig,
   on the nominal model and on the twin:
   time to stability, final mu, final gap. The twin should predict the true rig's
   test; the nominal model is what a lab has before it calibrates.

Writes ``report.md`` (the calibration report with the truth, then the prediction
table), figures, the twin and the logs to ``--out`` (default out/calibration).
``--quick``: shorter runs, two hybrid-test cases (the test suite runs a shorter
variant of the same functions, tests/test_calibration.py).
"""
from __future__ import annotations

import argparse
import math
import pathlib
import sys
import time

ROOT = pathlib.Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from testconfig import ConfigError, load_config  # noqa: E402
from twin.excite import run_excitation  # noqa: E402
from twin.fit import FitOptions  # noqa: E402
from twin.pipeline import CalibrationError, calibrate_logs  # noqa: E402
from twin.signals import FULL, QUICK, SIGNALS, make_signal  # noqa: E402
from twin.write import fragment_overrides  # noqa: E402

BASE_CONFIG = ROOT / "configs" / "validation.toml"

#: the hidden parameters and how far each may move: (nominal, low factor, high factor); SI
HIDDEN = {
    "drive.kp_pos": (190.0, 0.8, 1.2),
    "drive.kp_vel": (700.0, 0.8, 1.25),
    "drive.ki_vel": (7.0e4, 0.75, 1.3),
    "body.thrust_rod.mass": (0.48, 0.85, 1.25),
    "actuator.guide_friction.lugre_coulomb": (4.0, 0.75, 1.3),
    "actuator.guide_friction.lugre_stribeck": (0.005, 0.7, 1.4),
    "actuator.guide_friction.damping": (6.0, 0.7, 1.4),
    "tendon.spring_*.stiffness": (6736.1, 0.95, 1.05),
    "tendon.spring_*.springlength": (0.051432, 0.997, 1.003),
}
#: the static friction is the Coulomb level plus a Stribeck excess (nominal Fs - Fc = 2 N) moved on its own
STRIBECK_EXCESS = (2.0, 0.7, 1.4)
#: the load cell: delay in whole samples (low, high), offset [N] (low, high), bandwidth factor (low, high)
SENSOR_RANGES = {"delay_samples": (0, 3), "offset_n": (-0.15, 0.15), "bandwidth": (0.6, 1.5)}


def perturbation(seed: int, dt: float = 1e-4) -> dict[str, float]:
    """The hidden true values (name -> SI) of a rig moved from the nominal by seeded random factors."""
    rng = np.random.default_rng(seed)
    out = {}
    for name, (v, lo, hi) in HIDDEN.items():
        out[name] = float(v * math.exp(rng.uniform(math.log(lo), math.log(hi))))
    fc = out["actuator.guide_friction.lugre_coulomb"]
    ex, lo, hi = STRIBECK_EXCESS
    out["actuator.guide_friction.lugre_static"] = float(fc + ex * math.exp(rng.uniform(math.log(lo), math.log(hi))))
    d0, d1 = SENSOR_RANGES["delay_samples"]
    out["sensor.force.delay_s"] = int(rng.integers(d0, d1 + 1)) * dt
    out["sensor.position.delay_s"] = int(rng.integers(d0, 2)) * dt
    out["sensor.force.offset"] = float(rng.uniform(*SENSOR_RANGES["offset_n"]))
    b0, b1 = SENSOR_RANGES["bandwidth"]
    out["sensor.force.bandwidth_hz"] = float(2000.0 * rng.uniform(b0, b1))
    return out


def truth_overrides(truth: dict[str, float]) -> list[str]:
    """``--set`` strings that make the configuration's rig the true one (model and drive values as events at 0)."""
    events = [f'{{t_s=0.0, target="{k}", value={v!r}}}' for k, v in truth.items() if not k.startswith("sensor.")]
    over = ["rig.events=[" + ", ".join(events) + "]"] if events else []
    over += [f"rig.{k.replace('sensor.', 'sensors.', 1)}={v!r}" for k, v in truth.items() if k.startswith("sensor.")]
    return over


def true_derived(truth: dict[str, float], dt: float = 1e-4) -> dict[str, float]:
    """The true spring law's k and k3 (Eq. 16's least squares over +/-25 mm)."""
    import mujoco

    from models_mjcf import model_path
    from rig.sim.events import scenario_setter
    from twin.fit import spring_coefficients
    m = mujoco.MjModel.from_xml_path(str(model_path("linear_rig")))
    d = mujoco.MjData(m)
    for k, v in truth.items():
        if k.startswith("tendon."):
            scenario_setter(m, d, None, None, k, "truth")(v)
    k, k3 = spring_coefficients(m)
    return {"spring.k": k, "spring.k3": k3}


def record(truth_cfg, out: pathlib.Path, signals: dict, progress=print) -> list[pathlib.Path]:
    """The identification runs on the true rig; returns the logs' paths."""
    paths = []
    for name in SIGNALS:
        sig = make_signal(name, truth_cfg.run.dt, **signals[name])
        res = run_excitation(truth_cfg, sig, out / f"excite_{name}.mcap")
        if res.stop_reason != "completed":
            raise RuntimeError(f"{name}: {res.stop_reason}: {res.message}")
        progress(f"recorded {name}: {res.ticks} ticks in {res.wall_s:.1f} s")
        paths.append(pathlib.Path(res.path))
    return paths


#: Delta_down a_mu of the 30 Hz case predicted: the lower edge of that case's window
#: (docs/validation.md), where the test's outcome turns on the rig's parameters. The validation
#: runs the window's middle (0.006), which every rig near the nominal one passes alike: a test of
#: a twin wants the case whose outcome it has to predict
PREDICTED_30HZ_DA_MU_DOWN = 0.005


def cases() -> tuple:
    """The hybrid tests predicted: experiments/validation.py's cases (supervised), the 30 Hz one at
    :data:`PREDICTED_30HZ_DA_MU_DOWN`."""
    from experiments.validation import CASES
    return tuple({**c, "da_mu_down": PREDICTED_30HZ_DA_MU_DOWN} if c["frequency_hz"] == 30.0 else c
                 for c in CASES)


def case_overrides(case: dict) -> list[str]:
    return [f"excitation.frequency_hz={case['frequency_hz']!r}", f"excitation.amplitude_n=[{case['amplitude_n']!r}]",
            f"adaptation.mu_init={case['mu_init']!r}", f"supervisor.da_mu_down={case['da_mu_down']!r}"]


METRICS = (("time_to_stability_s", "time to stability [s]"), ("final_mu", "final mu [1/s]"),
           ("final_gap_m", "final gap [m]"))
MODELS = ("truth", "nominal", "twin")


def hybrid_predictions(truth: dict, fragment: pathlib.Path, case_list, extra: list[str], seeds, out,
                       n_jobs: int = 1, progress=None) -> list[dict]:
    """Each case's hybrid test on the true rig, the nominal model and the twin, for each sensor-noise seed.

    Per (case, model) the mean over the seeds of each metric (a time to stability not reached counts
    as the whole adaptation phase, and the seeds that reached it are counted); the errors are
    |model - true rig| of those means.
    """
    from experiments.lib import RunSpec, run_all
    twin_over = fragment_overrides(fragment)
    over = {"truth": truth_overrides(truth), "nominal": [], "twin": twin_over}
    specs = []
    for case in case_list:
        for who in MODELS:
            for seed in seeds:
                name = f"{who}_{case['frequency_hz']:g}hz_seed{seed}"
                cfg = load_config(BASE_CONFIG, case_overrides(case) + list(extra) + over[who] + [f"run.seed={seed}"])
                specs.append(RunSpec(name=name, cfg=cfg, out=out if seed == seeds[0] else None,
                                     tags={"case": case, "who": who, "seed": seed}))
    results = run_all(specs, n_jobs)
    rows = []
    for case in case_list:
        f = case["frequency_hz"]
        row = {"frequency_hz": f, "seeds": list(seeds)}
        for who in MODELS:
            ms = [results[s.name] for s in specs if s.tags["case"] is case and s.tags["who"] == who]
            dur = next(s.cfg.run.duration_s for s in specs if s.tags["case"] is case)
            tts = [r.metrics.get("time_to_stability_s") for r in ms]
            row[f"time_to_stability_s_{who}"] = float(np.mean([dur if v is None else v for v in tts]))
            row[f"reached_{who}"] = sum(v is not None for v in tts)
            row[f"final_mu_{who}"] = float(np.mean([r.metrics.get("final_mu") for r in ms]))
            row[f"final_gap_m_{who}"] = float(np.mean([r.metrics.get("final_gap_m") for r in ms]))
            row[f"stop_{who}"] = [r.stop_reason for r in ms]
            row[f"per_seed_{who}"] = [{k: r.metrics.get(k) for k, _ in METRICS} for r in ms]
            if progress is not None:
                progress(f"hybrid test {f:g} Hz on the {who}: time to stability "
                         f"{row[f'time_to_stability_s_{who}']:.3g} s ({row[f'reached_{who}']}/{len(ms)} reached), "
                         f"final mu {row[f'final_mu_{who}']:.4g}, final gap {row[f'final_gap_m_{who}']:.3g} m")
        for key, _ in METRICS:
            for who in ("nominal", "twin"):
                row[f"{key}_{who}_error"] = abs(row[f"{key}_{who}"] - row[f"{key}_truth"])
        rows.append(row)
    return rows


def prediction_lines(rows: list[dict], duration_s: float) -> list[str]:
    """The prediction table as Markdown."""
    n = len(rows[0]["seeds"]) if rows else 0
    L = ["## Predicting a hybrid test: the twin against the nominal model", "",
         "The validation's supervised hybrid test (configs/validation.toml with each case of "
         "experiments/validation.py) on the true rig, on the nominal model (what a lab has before it "
         f"calibrates) and on the calibrated twin, each with {n} sensor-noise seed(s): the mean over the seeds "
         f"(a time to stability not reached counts as the whole {duration_s:g} s phase; in brackets the seeds "
         "that reached it); the error is |model - true rig|.", "",
         "| case | metric | true rig | nominal | twin | error, nominal | error, twin | twin closer |",
         "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        for key, label in METRICS:
            def v(who):
                txt = f"{r[f'{key}_{who}']:.4g}"
                return txt + (f" ({r[f'reached_{who}']}/{n})" if key == "time_to_stability_s" else "")
            en, et = r[f"{key}_nominal_error"], r[f"{key}_twin_error"]
            closer = "yes" if et < en else ("equal" if et == en else "**no**")
            L.append(f"| {r['frequency_hz']:g} Hz | {label} | {v('truth')} | {v('nominal')} | {v('twin')} | "
                     f"{en:.3g} | {et:.3g} | {closer} |")
    return L


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--quick", action="store_true", help="shorter runs, two hybrid-test cases")
    p.add_argument("--out", default="out/calibration", help="output folder (default: %(default)s)")
    p.add_argument("--seed", type=int, default=7, help="seed of the hidden parameters (default: %(default)s)")
    p.add_argument("--workers", type=int, default=2, help="threads for the fit's simulations (default: 2)")
    p.add_argument("--jobs", type=int, default=2, help="hybrid tests in parallel (default: 2)")
    p.add_argument("--keep-logs", action="store_true", help="keep the hybrid tests' logs (first seed of each)")
    args = p.parse_args(argv)
    t_start = time.perf_counter()
    out = pathlib.Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    say = (lambda s: print(s, flush=True))
    truth = perturbation(args.seed)
    try:
        truth_cfg = load_config(BASE_CONFIG, truth_overrides(truth) + ['run.name="truth"'])
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    logs = record(truth_cfg, out / "logs", QUICK if args.quick else FULL, progress=say)
    t_rec = time.perf_counter() - t_start
    opt = FitOptions(workers=args.workers, max_rounds=2 if args.quick else 3)
    truth_all = {**truth, **true_derived(truth)}
    try:
        res = calibrate_logs(logs, out, config=str(BASE_CONFIG), options=opt, progress=say, truth=truth_all,
                             title="The digital twin of a rig whose truth is known (experiments/calibration.py)")
    except CalibrationError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    t_fit = res.calibration.wall_s
    case_list = cases()[:2] if args.quick else cases()
    duration = 4.0 if args.quick else 8.0
    extra = [f"run.duration_s={duration}"] + (["identification.settle_s=1", "identification.record_s=1"]
                                               if args.quick else [])
    seeds = (1, 2) if args.quick else (1, 2, 3, 4)
    rows = hybrid_predictions(truth, res.fragment, case_list, extra, seeds,
                              out / "hybrid" if args.keep_logs else None, n_jobs=args.jobs,
                              progress=say)
    wall = time.perf_counter() - t_start
    lines = res.report.read_text().splitlines()
    lines += [""] + prediction_lines(rows, duration) + [
        "", f"Seed {args.seed}. Wall time {wall:.0f} s: recording {t_rec:.1f} s, calibration {t_fit:.1f} s "
        f"({res.calibration.nfev} simulations, {args.workers} thread(s)), hybrid tests "
        f"{wall - t_rec - t_fit:.1f} s{' (--quick)' if args.quick else ''}."]
    res.report.write_text("\n".join(lines) + "\n")
    import json
    (out / "prediction.json").write_text(json.dumps({"seed": args.seed, "truth": truth_all, "rows": rows,
                                                     "wall_s": wall}, indent=1, default=str))
    say(f"wrote {res.report} ({wall:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
