"""experiments/validation.py and experiments/harmonics.py: their --quick runs write what they promise."""
from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]

pytestmark = pytest.mark.slow


def _run(script: str, *args: str, timeout: float = 240.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, str(ROOT / "experiments" / script), *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)


def _png(path: pathlib.Path) -> None:
    assert path.is_file(), f"missing {path.name}"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", f"{path.name} is not a PNG"
    assert path.stat().st_size > 10_000, f"{path.name} looks empty"


def _mcap(path: pathlib.Path) -> None:
    from runlog import read_ticks
    assert path.is_file(), f"missing {path.name}"
    assert len(read_ticks(path)["t"]) > 0


def test_validation_quick_writes_figures_summary_and_logs(tmp_path):
    out = tmp_path / "validation"
    p = _run("validation.py", "--quick", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    for name in ("fig9_unsupervised_learning_sync.png", "fig10_unsupervised_power_energy.png",
                 "fig11_supervised_mu_nu.png", "fig12_supervised_power_energy.png",
                 "fig13_supervised_learning_sync.png", "fig_gap_rate_estimate.png"):
        _png(out / name)
    md = (out / "summary.md").read_text()
    assert "| sup_10hz |" in md and "| unsup_30hz |" in md
    assert "## Sensitivity" in md and "## Gap-rate estimate" in md and "## Without supervision" in md
    js = json.loads((out / "summary.json").read_text())
    runs = {r["run"]: r for r in js["rows"]}
    assert set(runs) == {f"{m}_{f}hz" for m in ("sup", "unsup") for f in (10, 20, 30)}
    keys = ("frequency_hz", "amplitude_n", "mu_init", "supervised", "stop_reason", "time_to_stability_s",
            "peak_power_outflow_w", "energy_outflow_j", "final_mu", "min_nu", "final_gap_rel",
            "left_stable_regime_by")
    for r in runs.values():
        assert all(k in r for k in keys), sorted(set(keys) - set(r))
        _mcap(out / r["log"])
    for r in js["sweep"] + js["unsupervised_sweep"]:
        _mcap(out / r["log"])
    assert {r["mu_init"] for r in js["unsupervised_sweep"]} >= {0.1}     # Table 4's value
    for f in (10, 20, 30):
        _mcap(out / f"ident_{f}hz.mcap")
        assert json.loads((out / f"ident_{f}hz.json").read_text())["p_gu"]
    assert {r["gap_rate"] for r in js["gap_rate"]} == {"low pass", "raw difference"}
    assert js["p_in_noise"]


def test_harmonics_quick_writes_figures_and_summary(tmp_path):
    out = tmp_path / "harmonics"
    p = _run("harmonics.py", "--quick", "--out", str(out))
    assert p.returncode == 0, p.stderr[-3000:]
    _png(out / "fig8_harmonics.png")
    _png(out / "fig8_gap_spectrum.png")
    js = json.loads((out / "summary.json").read_text())
    assert [r["n_harmonics"] for r in js["rows"]] == [1, 2, 3]
    for r in js["rows"]:
        assert r["stop_reason"] == "completed"
        assert all(f"gap_h{k}_um" in r for k in range(1, 6))
        _mcap(out / r["log"])
    assert "| 3 |" in (out / "summary.md").read_text()


@pytest.mark.parametrize("script", ["validation.py", "harmonics.py"])
def test_a_bad_setting_is_one_line_and_exit_2_before_anything_runs(tmp_path, script):
    out = tmp_path / "never"
    p = _run(script, "--quick", "--out", str(out), "--set", "supervisor.p_lim=0.5", timeout=60)
    assert p.returncode == 2
    assert p.stderr.strip().splitlines() == ["error: supervisor.p_lim: must be < 0, got 0.5"]
    assert not out.exists()
    p = _run(script, "--quick", "--out", str(out), "--hil", "tcp://x", timeout=60)
    assert p.returncode == 2 and "--hil" in p.stderr
    assert not out.exists()


def test_the_link_section_gives_each_runs_shares_of_its_rig_samples():
    """Over HIL (or in real time) the summary says what the loop saw of the rig in each main run, so
    that a run that did not synchronize over a poor link can be told from one that failed as such."""
    from experiments import validation as val
    f = val.link_figures({"loop_ticks": 1000, "stale_ticks": 10, "demand_held_ticks": 50, "skipped_samples": 30})
    assert f["samples"] == 1020                            # 990 measurements used, 30 samples never seen
    assert f["stale_share"] == pytest.approx(10 / 1020) and f["held_share"] == pytest.approx(50 / 1020)
    assert f["skipped_share"] == pytest.approx(30 / 1020)
    t = {"main": [{"run": "sup_10hz", "link": f, "violations": 400, "da_mu_down": 0.002, "a_mu_spent": 0.8,
                   "final_mu": 12.0, "final_gap_rel": 0.01}], "sweep": [], "unsup_sweep": [], "raw_rate": []}
    md = "\n".join(val.sections(t, [], [], 6.0, "sup_10hz", link=True))
    assert "## The link, as the loop saw it" in md
    assert "| sup_10hz | 1020 | 0.9804 | 4.902 | 2.941 | 400 | 0.8 | 12 | 0.01 |" in md
    assert "The link" not in "\n".join(val.sections(t, [], [], 6.0, "sup_10hz"))
    t["main"][0]["supervised"] = False                     # mu stays at mu_init: no a_mu is spent
    assert "| sup_10hz | 1020 | 0.9804 | 4.902 | 2.941 | 400 | – | 12 | 0.01 |" in "\n".join(
        val.sections(t, [], [], 6.0, "sup_10hz", link=True))
    assert val.link_figures({})["samples"] == 1                # an embedded run's stats: no division by 0
