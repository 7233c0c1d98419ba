"""experiments/baselines.py --quick: every kind on every case, a table and a figure per case, the tuning reported.

The claims held here are the ones that do not depend on the short runs: on band-limited random
excitation the harmonic filter (fixed or supervised) does not track while the delay compensators
do; on the numerical case of section 4 no compensation diverges and the harmonic filter does not;
the passivity controller's rows say what it dissipated and the others have nothing to say; and each
kind's settings are the best of its own tuning sweep by the stated criterion.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.slow

CASES = ("numerical", "rig_10hz", "rig_20hz", "rig_30hz", "rig_random")
N_KINDS = 7


@pytest.fixture(scope="module")
def baselines(tmp_path_factory):
    out = tmp_path_factory.mktemp("baselines")
    r = subprocess.run([sys.executable, str(ROOT / "experiments" / "baselines.py"), "--quick", "--out", str(out),
                        "--jobs", "2"], cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    assert "differ from the sweep's" not in r.stderr          # the chosen runs repeat exactly
    return out, json.loads((out / "summary.json").read_text())


def test_every_case_has_its_table_tuning_and_figure(baselines):
    out, s = baselines
    md = (out / "summary.md").read_text()
    assert s["quick"] and set(s["cases"]) == set(CASES)
    for case in CASES:
        c = s["cases"][case]
        assert len(c["rows"]) == N_KINDS and (out / f"fig_{case}.png").stat().st_size > 10_000
        assert f"## {c['title']}" in md and f"fig_{case}.png" in md
        assert sum(t["chosen"] == "◀" for t in c["tuning"]) == N_KINDS
        assert all(r["outcome"] in ("synchronized", "stable", "stopped safely", "unsafe") for r in c["rows"])
        assert not (out / case / "final").exists()             # the chosen runs' logs are not kept
    assert (out / "fig_overview.png").is_file()


def _row(s, case, label_start):
    return next(r for r in s["cases"][case]["rows"] if r["kind"].startswith(label_start))


def test_where_each_method_wins_and_loses(baselines):
    _, s = baselines
    # random excitation: a harmonic filter has no claim; the delay compensators track it
    for label in ("harmonic filter, fixed", "harmonic filter + power-flow"):
        assert _row(s, "rig_random", label)["rms"] > 50.0
        assert _row(s, "rig_random", label)["amp"] is None          # no harmonic to speak of
    for label in ("polynomial prediction", "adaptive time series"):
        assert _row(s, "rig_random", label)["rms"] < 20.0
    # the numerical case's actuator (a soft spring, 180 deg behind at 50 Hz): only the harmonic filter copes
    assert _row(s, "numerical", "none")["outcome"] == "stopped safely"
    assert _row(s, "numerical", "harmonic filter, fixed")["outcome"] in ("synchronized", "stable")
    for case in CASES:
        for r in s["cases"][case]["rows"]:
            assert (r["pc_diss"] is not None) == r["kind"].startswith("passivity controller")


def test_each_kind_gets_the_best_of_its_tuning_sweep(baselines):
    _, s = baselines
    rank = {"synchronized": 0, "stable": 0, "stopped safely": 1, "unsafe": 2}
    for case in CASES:
        for row in s["cases"][case]["rows"]:
            runs = [t for t in s["cases"][case]["tuning"] if t["kind"] == row["kind"]]
            chosen = next(t for t in runs if t["chosen"])
            key = [(rank[t["outcome"]], t["rms"] if t["rms"] is not None else math.inf) for t in runs]
            assert (rank[chosen["outcome"]], chosen["rms"] if chosen["rms"] is not None else math.inf) == min(key)
            assert chosen["settings"] == row["settings"]
