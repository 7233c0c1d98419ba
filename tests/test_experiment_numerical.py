"""experiments/numerical_study.py --quick writes its logs, figures and summary (the README's main job)."""
from __future__ import annotations

import json
import subprocess
import sys

import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.slow


def test_numerical_study_quick_writes_everything(tmp_path):
    out = tmp_path / "ns"
    p = subprocess.run([sys.executable, str(ROOT / "experiments" / "numerical_study.py"), "--quick",
                        "--out", str(out)], capture_output=True, text=True, timeout=600)
    assert p.returncode == 0, p.stderr[-2000:]
    assert "done   identification" in p.stderr and "start  unsupervised" in p.stderr   # progress display
    summary = json.loads((out / "summary.json").read_text())
    rows = {r["run"]: r for r in summary["rows"]}
    assert len(rows) == 9
    assert rows["unsupervised"]["diverged"] is True
    assert all(not r["diverged"] for n, r in rows.items() if n != "unsupervised")
    for r in rows.values():
        assert (out / r["log"]).stat().st_size > 0
    for f in ("fig5_adaptation_gain.png", "fig6_power_and_gap.png", "summary.md", "identification.json",
              "identification.mcap"):
        assert (out / f).stat().st_size > 0, f
    assert abs(summary["identification"]["magnitude_error"]) < 0.01


def test_figures_render_in_forked_processes_in_order_and_raise_what_fails(tmp_path):
    """render_figures runs closures over unpicklable data in forked processes: the paths come back in
    the order of the jobs, each file written by a process other than this one, and a failing job's
    exception reaches the caller."""
    import os
    import threading

    from experiments.lib import render_figures

    lock = threading.Lock()                       # a closure over something pickle refuses

    def job(i):
        def draw():
            with lock:
                p = tmp_path / f"fig{i}.txt"
                p.write_text(str(os.getpid()))
            return [p]
        return draw

    paths = render_figures([job(i) for i in range(5)], 2)
    assert paths == [tmp_path / f"fig{i}.txt" for i in range(5)]
    pids = {int(p.read_text()) for p in paths}
    assert os.getpid() not in pids and 1 <= len(pids) <= 2
    assert render_figures([job(9)], 2) == [tmp_path / "fig9.txt"]
    assert int((tmp_path / "fig9.txt").read_text()) == os.getpid()      # one job: here, no process

    def broken():
        raise ValueError("no data for fig 7")
    with pytest.raises(ValueError, match="no data for fig 7"):
        render_figures([job(0), broken], 2)
