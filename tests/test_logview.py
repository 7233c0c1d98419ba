"""`rig log summary|plot|export` and the `rig` CLI registry."""
from __future__ import annotations

import csv
import io
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from controller.record import TickLayout
from rigcli import main as cli
from runlog import McapLogger
from runner.build import tick_fields
from testconfig import dump_toml, load_config

ROOT = Path(__file__).resolve().parents[1]
N = 4000
DT = 1e-3


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    """A fake hybrid-test run with known metrics (n_iface = 1, n_Omega = 2)."""
    path = tmp_path_factory.mktemp("run") / "run.mcap"
    fields = tick_fields(TickLayout(n_iface=1, n_vir=1, n_omega=2))
    cfg = load_config(overrides=["run.dt=1e-3", "excitation.frequency_hz=5.0", "adaptation.n_harmonics=2"])
    names = [f.name for f in fields]
    t = np.arange(N) * DT
    cols = {n: np.zeros(N) for n in names}
    cols["t"] = t
    cols["phase"] = np.where(t < 1.0, 0.0, 1.0)
    cols["gap"] = 2e-3 * np.exp(-t) * np.cos(2 * np.pi * 5 * t)
    cols["mu"] = 10.0 - t  # final 10 - 3.999
    cols["nu"] = 1.0 - 1e-4 * t  # min at the end
    cols["power_in"] = np.sin(2 * np.pi * 2 * t)  # min -1 W
    cols["energy_in"] = np.cumsum(cols["power_in"]) * DT - 0.05
    cols["violation"] = (np.arange(N) % 100 == 0).astype(float)  # 40 ticks
    cols["lateness"] = np.linspace(0.0, 1e-4, N)  # 0 .. 100 us
    cols["compute_time"] = np.full(N, 2e-5)
    theta = np.column_stack([t, -t, 2 * t, 3 * t])
    with McapLogger(path, fields, metadata={"run": {"experiment": "fake", "y_amp_m": "0.004"}},
                    config_toml=dump_toml(cfg)) as lg:
        for i in range(N):
            row = []
            for f in fields:
                row += theta[i].tolist() if f.name == "theta" else [cols[f.name][i]]
            lg.record(*row)
            if i in (0, 1000):
                lg.event(t[i], "phase", f"phase {cols['phase'][i]:g}")
            if i % 1000 == 500:
                lg.event(t[i], "violation", "P_in < P_lim")
    cols["theta"] = theta
    return path, cols


def _run(argv, capsys):
    rc = cli.main(argv)
    out, err = capsys.readouterr()
    return rc, out, err


# ---------------------------------------------------------------------------- summary
def test_summary_text(run_log, capsys):
    path, _ = run_log
    rc, out, err = _run(["log", "summary", str(path)], capsys)
    assert rc == 0, err
    assert "/hybrid/tick" in out and str(N) in out and "ros2msg/cdr" in out
    assert "/events" in out and "jsonschema/json" in out
    assert "experiment = fake" in out
    assert "final_gap_rel" in out and "lateness" in out
    assert "phase 2, violation 4" in out


def test_summary_json_metrics(run_log, capsys):
    path, c = run_log
    rc, out, err = _run(["log", "summary", str(path), "--json"], capsys)
    assert rc == 0, err
    s = json.loads(out)
    assert s["complete"] and s["ticks"] == N
    assert s["duration_s"] == pytest.approx((N - 1) * DT)
    topics = {x["topic"]: x for x in s["topics"]}
    assert topics["/hybrid/tick"]["messages"] == N and topics["/events"]["messages"] == 6
    assert topics["/hybrid/tick"]["schema_encoding"] == "ros2msg"
    assert s["run"] == {"experiment": "fake", "y_amp_m": "0.004"}
    m = s["metrics"]                                   # runner.metrics, over the adaptation phase (t >= 1 s)
    a = c["phase"] == 1
    g = c["gap"][a]
    assert m["adaptation_ticks"] == a.sum() == 3000
    assert m["peak_gap_m"] == pytest.approx(np.abs(g).max())
    tail = g[-4 * 200:]                                # 4 periods of 5 Hz at 1 kHz
    assert m["final_gap_m"] == pytest.approx(0.5 * (tail.max() - tail.min()))
    assert m["final_gap_offset_m"] == pytest.approx(tail.mean())
    assert m["final_gap_rel"] == pytest.approx(0.5 * (tail.max() - tail.min()) / 0.004)
    assert m["peak_gap_rel"] == pytest.approx(np.abs(g).max() / 0.004)
    assert m["final_mu"] == pytest.approx(c["mu"][-1])
    assert m["min_nu"] == pytest.approx(c["nu"][a].min())
    assert m["min_power_in_w"] == pytest.approx(c["power_in"][a].min())
    assert m["energy_outflow_j"] == pytest.approx(max(0.0, -c["energy_in"][a].min()))
    assert m["violations"] == 30
    assert m["first_violation_s"] == pytest.approx(0.0)          # tick 1000 is the phase's first
    assert s["events"] == {"phase": 2, "violation": 4}
    lat = s["timing"]["lateness"]
    assert lat["max_us"] == pytest.approx(100.0)
    assert lat["p50_us"] == pytest.approx(50.0, rel=1e-3)
    assert lat["p99_us"] == pytest.approx(99.0, rel=1e-3)
    assert lat["p99.9_us"] == pytest.approx(99.9, rel=1e-3)
    assert s["timing"]["compute_time"]["p99_us"] == pytest.approx(20.0)


# ---------------------------------------------------------------------------- plot
def test_plot_writes_a_png(run_log, tmp_path, capsys):
    path, _ = run_log
    out = tmp_path / "p.png"
    rc, o, err = _run(["log", "plot", str(path), "-f", "gap", "-f", "mu", "-f", "theta", "-o", str(out),
                       "--t0", "0.5", "--t1", "2.5"], capsys)
    assert rc == 0, err
    data = out.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 10_000
    out2 = tmp_path / "q.png"
    rc, _, err = _run(["log", "plot", str(path), "-f", "theta[3]", "-o", str(out2)], capsys)
    assert rc == 0, err
    assert out2.stat().st_size > 5_000


def test_plot_needs_fields(run_log, tmp_path, capsys):
    path, _ = run_log
    rc, _, err = _run(["log", "plot", str(path), "-o", str(tmp_path / "x.png")], capsys)
    assert rc != 0 and "gap" in err and len(err.strip().splitlines()) == 1


# ---------------------------------------------------------------------------- export
def test_export_csv(run_log, tmp_path, capsys):
    path, c = run_log
    out = tmp_path / "e.csv"
    rc, _, err = _run(["log", "export", str(path), "-f", "gap", "-f", "theta", "-f", "mu", "-o", str(out)], capsys)
    assert rc == 0, err
    with out.open() as fh:
        rows = list(csv.reader(fh))
    assert rows[0] == ["t", "gap", "theta[0]", "theta[1]", "theta[2]", "theta[3]", "mu"]
    assert len(rows) == N + 1
    table = np.array(rows[1:], dtype=float)
    np.testing.assert_array_equal(table[:, 0], c["t"])  # %.17g round-trips exactly
    np.testing.assert_array_equal(table[:, 1], c["gap"])
    np.testing.assert_array_equal(table[:, 2:6], c["theta"])
    np.testing.assert_array_equal(table[:, 6], c["mu"])


def test_export_all_fields_to_stdout_with_window(run_log, capsys):
    path, c = run_log
    rc, out, err = _run(["log", "export", str(path), "-o", "-", "--t0", "1", "--t1", "1.0095"], capsys)
    assert rc == 0, err
    rows = list(csv.reader(io.StringIO(out)))
    assert rows[0][:3] == ["t", "phase", "f_ext"] and rows[0][-1] == "compute_time"
    assert "theta[3]" in rows[0] and len(rows[0]) == 28  # 24 scalars + theta[4]
    assert len(rows) - 1 == 10  # t = 1.000 .. 1.009


# ---------------------------------------------------------------------------- errors
def _one_line_error(rc, err):
    assert rc != 0
    lines = err.strip().splitlines()
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def test_missing_file(tmp_path, capsys):
    rc, _, err = _run(["log", "summary", str(tmp_path / "nope.mcap")], capsys)
    assert "no such file" in _one_line_error(rc, err)


def test_not_an_mcap_file(tmp_path, capsys):
    bad = tmp_path / "bad.mcap"
    bad.write_text("hello, I am not MCAP\n")
    for cmd in (["summary"], ["plot", "-f", "gap"], ["export"]):
        rc, _, err = _run(["log", cmd[0], str(bad), *cmd[1:]], capsys)
        assert "not an MCAP file" in _one_line_error(rc, err)


def test_unknown_field_names_it_and_lists_the_available(run_log, tmp_path, capsys):
    path, _ = run_log
    for cmd in ("plot", "export"):
        rc, _, err = _run(["log", cmd, str(path), "-f", "gap", "-f", "gapp", "-o", str(tmp_path / "x")], capsys)
        line = _one_line_error(rc, err)
        assert "'gapp'" in line and "power_in" in line and "theta" in line
    rc, _, err = _run(["log", "export", str(path), "-f", "theta[9]"], capsys)
    assert "out of range" in _one_line_error(rc, err)


def test_errors_from_a_real_process_have_no_traceback(tmp_path):
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + (os.pathsep + env["PYTHONPATH"] if env.get("PYTHONPATH") else "")
    r = subprocess.run([sys.executable, "-m", "rigcli.main", "log", "summary", str(tmp_path / "missing.mcap")],
                       capture_output=True, text=True, env=env, timeout=60)
    assert r.returncode != 0 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [f"rig log: error: no such file: {tmp_path / 'missing.mcap'}"]


# ---------------------------------------------------------------------------- registry
def test_registry_and_help(capsys):
    assert cli.SUBCOMMANDS["log"] == "rigcli.log"
    with pytest.raises(SystemExit) as e:
        cli.main(["-h"])
    assert e.value.code == 0
    assert "log" in capsys.readouterr().out
    assert cli.main([]) == 2
    assert "usage" in capsys.readouterr().err


def test_a_broken_subcommand_does_not_break_the_others(run_log, monkeypatch, capsys):
    path, _ = run_log
    monkeypatch.setitem(cli.SUBCOMMANDS, "broken", "rig_sim.no_such_module_for_test")
    rc, _, err = _run(["broken", "x"], capsys)
    assert "unavailable" in _one_line_error(rc, err)
    rc, out, err = _run(["log", "summary", str(path)], capsys)
    assert rc == 0 and "/hybrid/tick" in out
    with pytest.raises(SystemExit):
        cli.main(["--help"])
    assert "broken" in capsys.readouterr().out


def test_summary_of_a_run_log_agrees_with_the_run_figure_for_figure(numerical_cfg, numerical_p_gu, tmp_path):
    """`rig log summary` and the run that wrote the log compute the same metrics (runner.metrics)."""
    from rigcli.log import summarize
    from runlog import read_json_channel, read_log
    from runner.loop import run_hybrid_test
    cfg = numerical_cfg("run.duration_s=0.6", "run.name=agree", "supervisor.p_lim=-0.01")
    res = run_hybrid_test(cfg, tmp_path, p_gu=numerical_p_gu)
    s = summarize(read_log(res.log_path))
    assert s["metrics"] == res.metrics
    assert res.metrics["violations"] > 0 and res.metrics["final_gap_m"] > 0
    logged = read_json_channel(res.log_path, "/summary")[-1][1]
    assert {k: logged[k] for k in res.metrics} == res.metrics
