"""``rig run`` and ``rig sweep``: one test from a TOML file, many tests over axes, on a process pool or dask.

* the annotated template shows every key of a test and runs as it is;
* ``rig run``'s verdict is the log's: ``rig log summary`` gives the same figures;
* exit status says whether the run was safe; a bad file is one line and status 2;
* a sweep's points (grids, linked keys, Monte Carlo, scenario events) and its errors;
* the same sweep in this process and on a 2-worker dask ``LocalCluster`` gives identical tables;
* a killed sweep resumes with exactly the runs that are missing.
"""
from __future__ import annotations

import concurrent.futures as cf
import csv
import json
import os
import re
import signal
import subprocess
import sys
import time
import types

import numpy as np
import pytest

from runner.sweep import SweepError, load_sweep, points, run_sweep
from testconfig import load_config
from testconfig.schema import TestConfig
from testconfig.spec import field_docs
from tests.conftest import ROOT

TEMPLATE = ROOT / "configs" / "template.toml"
SHORT = ["run.duration_s=1", "identification.settle_s=0.5", "identification.record_s=0.5"]


def _rig(*argv, capsys):
    from rigcli.main import main
    rc = main(list(argv))
    out, err = capsys.readouterr()
    return rc, out, err


# --------------------------------------------------------------------------- the template
def test_the_template_shows_every_key_of_a_test():
    text = TEMPLATE.read_text()
    keys = {line.split("=")[0].strip().lstrip("# ").strip() for line in text.splitlines() if "=" in line}
    tables = set(re.findall(r"^[#\s]*\[+([\w.]+)\]+", text, flags=re.M))
    missing = []
    for key, *_ in field_docs(TestConfig):
        table, _, name = key.rpartition(".")
        if table.startswith("target") or key == "rig.drive_params":
            continue                                   # rig serve's own settings; the variant table
        if key == "rig.events":                        # an array of tables, shown commented out
            if "rig.events" not in tables or not {"t_s", "target", "value"} <= keys:
                missing.append(key)
        elif name not in keys or table not in tables:
            missing.append(key)
    from testconfig.schema import CascadedDriveParams
    missing += [f"rig.drive_params.{k}" for k in CascadedDriveParams.__dataclass_fields__ if k not in keys]
    assert not missing, f"configs/template.toml does not show {missing}"
    cfg = load_config(TEMPLATE)
    assert cfg.rig.model == "linear_rig" and cfg.rig.drive == "cascaded" and not cfg.reidentify.enabled


# --------------------------------------------------------------------------- rig run
def test_rig_run_verdict_is_the_logs_figure_for_figure(tmp_path, capsys):
    from rigcli.run import verdict_lines
    rc, out, err = _rig("run", str(TEMPLATE), *[f"--set={s}" for s in SHORT], "--out", str(tmp_path), "--quiet",
                        capsys=capsys)
    assert rc == 0, err
    log = tmp_path / "my_test.mcap"
    assert log.is_file()
    rc, js, err = _rig("log", "summary", str(log), "--json", capsys=capsys)
    assert rc == 0, err
    s = json.loads(js)
    assert s["stop_reason"] == "completed" and s["metrics"]["adaptation_ticks"] == 10000
    cfg = load_config(TEMPLATE, SHORT)
    res = types.SimpleNamespace(metrics=s["metrics"], stop_reason=s["stop_reason"], message=s["stop_message"],
                                log_path=str(log))
    assert out.splitlines() == verdict_lines(res, cfg)
    assert f"outcome: {s['outcome']}" in out.splitlines()[0]


def test_rig_run_exit_status_says_whether_the_run_was_safe(numerical_p_gu, tmp_path, capsys):
    p = json.dumps(np.asarray(numerical_p_gu).tolist())
    base = [str(ROOT / "configs" / "numerical_study.toml"), "--set=identification.source='config'",
            f"--set=identification.p_gu={p}", "--set=run.duration_s=6", "--set=supervisor.enabled=false",
            "--set=adaptation.mu_init=100", "--out", str(tmp_path), "--quiet"]
    rc, out, err = _rig("run", *base, capsys=capsys)
    assert rc == 1, (out, err)
    assert "stopped (diverged)" in out and "outcome: stopped safely" in out and "exit status 1" in out
    rc, out, err = _rig("run", str(TEMPLATE), "--set=adaptation.mu_int=5", capsys=capsys)
    assert rc == 2 and out == ""
    assert err.count("\n") == 1 and "adaptation.mu_int" in err and "mu_init" in err
    rc, out, err = _rig("run", str(TEMPLATE), "--hil", "tcp://x", capsys=capsys)
    assert rc == 2 and "--hil" in err


def test_rig_run_an_identification_a_stall_spoiled_is_one_line_and_on_record(tmp_path, capsys, monkeypatch):
    """An identification whose record missed too many samples (a real-time link's stall) ends ``rig run``
    with one line and exit status 3, the rig in its safe state, and the log's summary says "error" and why."""
    from controller import identification
    monkeypatch.setattr(identification, "MAX_MISSING", -1.0)      # every record "incomplete"
    rc, out, err = _rig("run", str(TEMPLATE), *[f"--set={s}" for s in SHORT], "--out", str(tmp_path), "--quiet",
                        capsys=capsys)
    assert rc == 3 and out == "", (out, err)
    assert err.count("\n") == 1 and err.startswith("rig run: error: identification incomplete: 0 of "), err
    assert "safe state" in err and str(tmp_path / "my_test.mcap") in err
    rc, js, err = _rig("log", "summary", str(tmp_path / "my_test.mcap"), "--json", capsys=capsys)
    assert rc == 0, err
    s = json.loads(js)
    assert s["stop_reason"] == "error", s
    assert s["stop_message"].startswith("IdentificationIncomplete: identification incomplete: 0 of "), s


# --------------------------------------------------------------------------- sweep files
def _sweep_file(tmp_path, body: str, base: str = "", name: str = "sw") -> str:
    b = tmp_path / "base.toml"
    b.write_text((ROOT / "configs" / "numerical_study.toml").read_text() + base)
    f = tmp_path / f"{name}.toml"
    f.write_text(f'[sweep]\nname = "{name}"\nbase = "base.toml"\n' + body)
    return str(f)


def test_sweep_points_grids_linked_keys_montecarlo_and_events(tmp_path):
    f = _sweep_file(tmp_path, '''samples = 3
seed = 7
[[axis]]
key = "adaptation.mu_init"
logspace = [0, 2, 3]
[[axis]]
keys = ["excitation.frequency_hz", "excitation.amplitude_n"]
values = [[40.0, [5.0]], [50.0, [10.0]]]
[[axis]]
key = "rig.events[0].value"
values = [0.5, 2.0]
[[axis]]
key = "supervisor.p_lim"
distribution = "uniform"
low = -2.0
high = -0.5
''', base='\n[[rig.events]]\nt_s = 1.0\ntarget = "joint.slider.damping"\nvalue = 1.0\n')
    sw = load_sweep(f)
    pts = points(sw)
    assert len(pts) == 3 * 2 * 2 * 3
    assert sorted({p["values"]["adaptation.mu_init"] for p in pts}) == [1.0, 10.0, 100.0]
    assert {(p["values"]["excitation.frequency_hz"], tuple(p["values"]["excitation.amplitude_n"])) for p in pts} \
        == {(40.0, (5.0,)), (50.0, (10.0,))}
    draws = [p["values"]["supervisor.p_lim"] for p in pts[:3]]
    assert len(set(draws)) == 3 and all(-2.0 <= d <= -0.5 for d in draws)
    assert [p["values"]["supervisor.p_lim"] for p in points(load_sweep(f))] == [p["values"]["supervisor.p_lim"]
                                                                                for p in pts]   # seeded
    from runner.sweep import point_config
    cfg = point_config(sw, pts[-1]["values"], "x")
    assert cfg.rig.events[0].value == 2.0 and cfg.excitation.amplitude_n == (10.0,)


@pytest.mark.parametrize("body, key", [
    ('[[axis]]\nkey = "adaptation.mu_init"\nvalue = [1, 2]\n', "axis[0].value"),
    ('[[axis]]\nkey = "adaptation.mu_init"\nlinspace = [1, 2]\n', "axis[0].linspace"),
    ('[[axis]]\nkey = "adaptation.mu_init"\ndistribution = "cauchy"\n', "axis[0].distribution"),
    ('[[axis]]\nkey = "adaptation.mu_init"\ndistribution = "normal"\nmean = 1.0\nstd = 0.1\n', "sweep.samples"),
    ('[[axis]]\nkey = "adaptation.mu_init"\nvalues = [1]\n[[axis]]\nkey = "adaptation.mu_init"\nvalues = [2]\n',
     "adaptation.mu_init"),
    ('map = ["run.seed"]\n[[axis]]\nkey = "adaptation.mu_init"\nvalues = [1]\n', "sweep.map"),
    ('set = ["adaptation.mu_int=3"]\n', "adaptation.mu_int"),
])
def test_a_bad_sweep_file_names_the_key(tmp_path, body, key):
    with pytest.raises(SweepError, match=key.replace("[", r"\[").replace("]", r"\]")):
        load_sweep(_sweep_file(tmp_path, body))


def test_a_bad_point_stops_the_sweep_before_any_run(tmp_path, capsys):
    f = _sweep_file(tmp_path, '[[axis]]\nkey = "adaptation.mu_init"\nvalues = [1.0, -1.0]\n')
    rc, out, err = _rig("sweep", f, "--out", str(tmp_path / "o"), "--jobs", "1", "--quiet", capsys=capsys)
    assert rc == 2 and err.strip().count("\n") == 0
    assert "point 1" in err and "adaptation.mu_init" in err and "> 0" in err
    assert not (tmp_path / "o" / "results.jsonl").exists() or (tmp_path / "o" / "results.jsonl").read_text() == ""


# --------------------------------------------------------------------------- running sweeps
GRID = '''map = ["adaptation.mu_init", "supervisor.enabled"]
[[axis]]
key = "adaptation.mu_init"
values = [1.0, 30.0, 100.0]
[[axis]]
key = "supervisor.enabled"
values = [true, false]
[[axis]]
key = "rig.drive_params.actuator"
values = ["actuator"]
'''


def _fast_base(p_gu) -> str:
    return (f"\n[identification]\nsource = \"config\"\np_gu = {json.dumps(np.asarray(p_gu).tolist())}\n"
            "[run]\nduration_s = 2.0\n")


def _fast_sweep(tmp_path, p_gu, body=GRID, name="grid") -> str:
    text = (ROOT / "configs" / "numerical_study.toml").read_text()
    text = text.replace('source = "identify"', f'source = "config"\np_gu = {json.dumps(np.asarray(p_gu).tolist())}')
    text = text.replace("duration_s = 40.0", "duration_s = 2.0")
    (tmp_path / "base.toml").write_text(text)
    f = tmp_path / f"{name}.toml"
    f.write_text(f'[sweep]\nname = "{name}"\nbase = "base.toml"\n' + body)
    return str(f)


def _table(path):
    with open(path) as fh:
        return list(csv.reader(fh))


def test_the_same_sweep_here_and_on_a_two_worker_local_cluster_gives_identical_tables(numerical_p_gu, tmp_path,
                                                                                     capsys):
    f = _fast_sweep(tmp_path, numerical_p_gu)
    rc, out, err = _rig("sweep", f, "--out", str(tmp_path / "here"), "--jobs", "1", "--quiet", capsys=capsys)
    assert rc == 0, err
    rc, out2, err = _rig("sweep", f, "--out", str(tmp_path / "dask"), "--dask", "local", "--jobs", "2", "--quiet",
                         capsys=capsys)
    assert rc == 0, err
    assert "LocalCluster, 2 workers" in out2
    a, b = _table(tmp_path / "here" / "table.csv"), _table(tmp_path / "dask" / "table.csv")
    assert a == b and len(a) == 1 + 6
    outcomes = {(r[1], r[2]): r[4] for r in a[1:]}
    assert outcomes[("100.0", "False")] == "stopped safely"        # unsupervised past the border diverges ...
    assert outcomes[("100.0", "True")] != "stopped safely"         # ... the supervised run does not
    for name in ("table.md", "map.png", "summary.json", "heat_final_gap_rel.png"):
        assert (tmp_path / "dask" / name).is_file(), name
    s = json.loads((tmp_path / "dask" / "summary.json").read_text())
    assert s["runs"] == 6 and sum(s["outcomes"].values()) == 6


class _Counting(cf.ThreadPoolExecutor):
    def __init__(self):
        super().__init__(1)
        self.submitted = 0

    def submit(self, fn, *a, **kw):
        self.submitted += 1
        return super().submit(fn, *a, **kw)


def test_a_stopped_sweep_runs_only_the_missing_runs(numerical_p_gu, tmp_path):
    sw = load_sweep(_fast_sweep(tmp_path, numerical_p_gu))
    out = tmp_path / "o"
    full = run_sweep(sw, out, None, logs="none")
    lines = (out / "results.jsonl").read_text().splitlines()
    assert len(lines) == 6
    # as a kill leaves it: two results and half a line
    (out / "results.jsonl").write_text("\n".join(lines[:2]) + "\n" + lines[2][:40])
    with _Counting() as ex:
        again = run_sweep(sw, out, ex, logs="none")
        assert ex.submitted == 4
    assert [r["metrics"] for r in again] == [r["metrics"] for r in full]
    with _Counting() as ex:
        run_sweep(sw, out, ex, logs="none")
        assert ex.submitted == 0


def test_a_killed_sweep_continues_where_it_stopped(numerical_p_gu, tmp_path):
    """SIGKILL to `rig sweep` mid-way; the same command again runs the rest, each configuration once."""
    body = GRID.replace("values = [1.0, 30.0, 100.0]", "values = [1.0, 3.0, 10.0, 30.0, 100.0]")
    f = _fast_sweep(tmp_path, numerical_p_gu, body)
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "rigcli.main", "sweep", f, "--out", str(out), "--jobs", "1", "--quiet",
           "--logs", "failed"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))
    p = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    res = out / "results.jsonl"
    t0 = time.monotonic()
    while time.monotonic() - t0 < 120:
        if res.is_file() and len(res.read_text().splitlines()) >= 3:
            break
        time.sleep(0.02)
    p.send_signal(signal.SIGKILL)
    p.wait()
    n_before = len([ln for ln in res.read_text().splitlines() if ln.strip()])
    assert 3 <= n_before < 10, "the sweep was not killed mid-way"
    r = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    hashes = [json.loads(ln)["hash"] for ln in res.read_text().splitlines() if ln.strip().endswith("}")]
    assert len(hashes) == len(set(hashes)) == 10
    assert len(_table(out / "table.csv")) == 11
    logs = sorted(p.name for p in (out / "logs").glob("*.mcap"))
    failed = [r for r in map(json.loads, res.read_text().splitlines()) if r["outcome"] == "stopped safely"]
    assert len(logs) == len(failed) >= 1                          # --logs failed: the stopped runs' logs
