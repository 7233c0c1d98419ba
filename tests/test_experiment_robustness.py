"""experiments/robustness.py --quick: every study runs on the sweep engine and its report says what it found.

The claims held here are the physics' and the algorithm's: past the unsupervised border the
unsupervised filter leaves the safe range while the supervised one, with the same gain, stays safe;
the online re-identification probes only where it is enabled.
"""
from __future__ import annotations

import csv
import json
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def robustness(tmp_path_factory):
    out = tmp_path_factory.mktemp("robustness")
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "robustness.py"), "--quick", "--out", str(out),
                        "--jobs", "2"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


def _rows(path):
    with open(path) as fh:
        return list(csv.DictReader(fh))


def test_every_study_writes_its_table_map_and_findings(robustness):
    summary = json.loads((robustness / "summary.json").read_text())
    report = (robustness / "report.md").read_text()
    for study in ("mu_init", "identification", "change", "sensors", "peak_filter", "energy", "montecarlo"):
        d = robustness / study
        rows = _rows(d / "table.csv")
        assert len(rows) == summary[study]["runs"] > 0
        assert (d / "map.png").is_file() and f"## {study}" in report
        assert sum(summary[study]["outcomes"].values()) == len(rows)


def test_past_the_border_only_the_supervised_filter_stays_safe(robustness):
    rows = _rows(robustness / "mu_init" / "table.csv")
    top = max(float(r["adaptation.mu_init"]) for r in rows)
    by = {(float(r["adaptation.mu_init"]), r["supervisor.enabled"]): r for r in rows}
    assert by[(top, "False")]["outcome"] in ("stopped safely", "unsafe")
    assert all(r["outcome"] in ("synchronized", "stable") for r in rows if r["supervisor.enabled"] == "True")


def test_the_reidentification_probes_only_where_it_is_enabled(robustness):
    res = [json.loads(ln) for ln in (robustness / "change" / "results.jsonl").read_text().splitlines()]
    off = [r for r in res if not r["values"]["reidentify.enabled"]]
    on = [r for r in res if r["values"]["reidentify.enabled"] and r["values"]["supervisor.enabled"]]
    assert all(r["metrics"]["reidentifications"] == 0 for r in off)
    assert any(r["metrics"]["reidentifications"] >= 1 for r in on)
    from testconfig.schema import Reidentify
    default = Reidentify.__dataclass_fields__["mu_restart_rel"].default
    assert {r["values"]["reidentify.mu_restart_rel"] for r in on} == {1.0, default}   # the restart shown
    grace = Reidentify.__dataclass_fields__["grace_s"].default
    assert {(r["values"]["reidentify.mu_restart_rel"], r["values"]["reidentify.grace_s"]) for r in on} == {
        (default, 0.0), (default, grace), (1.0, grace)}                               # without and with the grace
    report = (robustness / "report.md").read_text()
    assert f"restarting at {default:g} mu_init without the grace" in report
    assert f"with the grace ({grace:g} s, " in report and "The grace recovers" in report
    assert "Where the grace must not try" in report and "unsafe among them: " in report
