"""The digital twin proven on a rig whose truth is known (the short variant of experiments/calibration.py).

A seeded perturbation moves the simulated rig's drive gains, moving mass, LuGre
friction, damping, springs and load-cell delay, offset and bandwidth; the
identification runs are recorded on that rig; the *nominal* model is calibrated
from the logs alone (its start is configs/validation.toml, which knows nothing of
the perturbation); the fit must recover what it calls identifiable within a few
percent, say what it cannot identify, write a twin that loads, and predict the
true rig's hybrid test better than the nominal model does.
"""
from __future__ import annotations

import json
import math

import mujoco
import pytest

from experiments.calibration import (BASE_CONFIG, cases, hybrid_predictions, perturbation, record, true_derived,
                                     truth_overrides)
from testconfig import load_config
from twin.fit import FitOptions
from twin.pipeline import calibrate_logs

pytestmark = pytest.mark.slow

SEED = 7                       # the hidden parameters (experiments/calibration.py's default seed)
#: shorter identification runs than rig excite --quick (the test's budget)
SHORT = {"chirp": {"duration_s": 2.5, "amplitude_m": 1e-3, "f0_hz": 1.0, "f1_hz": 60.0},
         "multisine": {"duration_s": 2.0, "amplitude_m": 3e-4, "f0_hz": 2.0, "f1_hz": 50.0, "n_lines": 12},
         "stroke": {"duration_s": 2.0, "amplitude_m": 0.02, "freq_hz": 0.5}}
#: what the fit must identify on these logs (the rest it may call not identifiable, with a reason)
MUST_IDENTIFY = ("drive.kp_pos", "drive.kp_vel", "drive.ki_vel", "body.thrust_rod.mass",
                 "actuator.guide_friction.lugre_coulomb", "tendon.spring_*.stiffness",
                 "tendon.spring_*.springlength", "sensor.position.delay_s", "sensor.force.offset")
#: "a few percent"
TOLERANCE = 0.05


@pytest.fixture(scope="module")
def proof(tmp_path_factory):
    out = tmp_path_factory.mktemp("calibration")
    truth = perturbation(SEED)
    truth_cfg = load_config(BASE_CONFIG, truth_overrides(truth))
    logs = record(truth_cfg, out / "logs", SHORT, progress=lambda s: None)
    res = calibrate_logs(logs, out / "twin", config=str(BASE_CONFIG),
                         options=FitOptions(workers=2, max_rounds=2, max_nfev=10),
                         truth={**truth, **true_derived(truth)})
    case_20hz = next(c for c in cases() if c["frequency_hz"] == 20.0)
    rows = hybrid_predictions(truth, res.fragment, [case_20hz],
                              ["run.duration_s=3", "identification.settle_s=1", "identification.record_s=1"],
                              seeds=(1,), out=None, n_jobs=1)
    return {"truth": truth, "res": res, "cal": res.calibration, "rows": rows, "logs": logs}


def test_the_fit_starts_from_the_nominal_model_not_from_the_truth(proof):
    """The hidden values reach the fit only through the logs: its start is the nominal configuration."""
    cal, truth = proof["cal"], proof["truth"]
    nominal = {"drive.kp_pos": 190.0, "drive.kp_vel": 700.0, "body.thrust_rod.mass": 0.48,
               "actuator.guide_friction.lugre_coulomb": 4.0, "sensor.force.offset": 0.05}
    for name, v in nominal.items():
        assert cal.start[name] == pytest.approx(v), name
        assert abs(truth[name] / v - 1) > 0.02 or name == "drive.kp_pos", f"{name}: the truth is the nominal value"


def test_recovers_the_identifiable_parameters_within_a_few_percent(proof):
    cal, truth = proof["cal"], proof["truth"]
    lines = []
    for s in cal.specs:
        v, tv = cal.values[s.name], truth[s.name]
        err = abs(v - tv) / abs(tv) if tv else abs(v - tv) / s.scale
        lines.append(f"{s.name}: true {tv:.6g}, fitted {v:.6g} +/- {cal.ci[s.name]:.3g} ({100 * err:.2f} %), "
                     f"identifiable {cal.identifiable[s.name]} {cal.reason[s.name]}")
        if cal.identifiable[s.name]:
            assert err < TOLERANCE, "\n".join(lines)
    print("\n".join(lines))
    missing = [n for n in MUST_IDENTIFY if not cal.identifiable[n]]
    assert not missing, f"not identified: {missing}\n" + "\n".join(lines)
    for name, d in cal.derived.items():            # the spring law of Table 3's form
        tv = true_derived(truth)[name]
        assert d["value"] == pytest.approx(tv, rel=0.002), name


def test_the_report_names_what_is_not_identifiable_and_why(proof):
    cal, res = proof["cal"], proof["res"]
    # a first-order lag of ~0.1 ms and a delay of one sample are the same below the band
    assert not cal.identifiable["sensor.force.bandwidth_hz"]
    assert "sensor.force.delay_s" in cal.reason["sensor.force.bandwidth_hz"]
    md = res.report.read_text()
    section = md.split("## Not identifiable from these logs", 1)[1].split("##", 1)[0]
    listed = {ln.split("`")[1] for ln in section.splitlines() if ln.startswith("* `") and "`:" in ln}
    assert listed == {s.name for s in cal.specs if not cal.identifiable[s.name]}
    for png in ("parameters.png", "correlation.png", *(f"fit_{p.stem}.png" for p in proof["logs"])):
        assert (res.report.parent / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", png
        assert f"]({png})" in md, png


def test_the_twin_is_a_model_folder_holding_the_fitted_values(proof):
    cal, res = proof["cal"], proof["res"]
    folder = res.scene.parent
    for f in ("linear_rig.xml", "scene.xml", "README.md", "LICENSE", "CHANGELOG.md"):
        assert (folder / f).is_file(), f
    m = mujoco.MjModel.from_xml_path(str(res.scene))
    from rig.sim.events import model_value
    for s in cal.specs:
        if s.where == "model":
            assert model_value(m, s.name) == pytest.approx(cal.values[s.name], rel=1e-12), s.name
    readme = (folder / "README.md").read_text()
    for lg in cal.logs:
        assert lg.sha256 in readme
    assert "95 % interval" in readme and "`body.thrust_rod.mass`" in readme
    js = json.loads(res.summary.read_text())
    assert {p["name"] for p in js["parameters"]} == {s.name for s in cal.specs}


def test_the_twin_predicts_the_true_rigs_hybrid_test_better_than_the_nominal_model(proof):
    (row,) = proof["rows"]
    print(json.dumps({k: v for k, v in row.items() if not k.startswith("per_seed")}, indent=1, default=str))
    assert all(r == "completed" for who in ("truth", "nominal", "twin") for r in row[f"stop_{who}"])
    for key in ("time_to_stability_s", "final_mu", "final_gap_m"):
        en, et = row[f"{key}_nominal_error"], row[f"{key}_twin_error"]
        assert math.isfinite(et) and et < en, f"{key}: twin error {et:.4g}, nominal error {en:.4g}"
