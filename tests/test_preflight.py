"""Everything that can be checked before the first tick is, in the parent, as one line naming the key."""
from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest

from experiments import lib
from runner.build import preflight
from testconfig import ConfigError, load_config
from tests.conftest import ROOT


@pytest.mark.parametrize("overrides,key", [
    (["rig.model='no_such_assembly'"], "rig.model"),
    (["run.dt=1.5e-4"], "run.dt"),                                                 # not a multiple of 1e-4
    (['rig.events=[{t_s=1.0, target="joint.nope.damping", value=1.0}]'], "rig.events[0].target"),
    (['rig.events=[{t_s=1.0, target="drive.kp_pos", value=1.0}]'], "rig.events[0].target"),   # direct drive
    (["rig.drive_params.actuator='nope'"], "rig.drive_params.actuator"),
    (["identification.source='config'", "identification.p_gu=[[1.0, 0.0], [0.0, 1.0]]",
      "adaptation.n_harmonics=2"], "identification.p_gu"),
    (["identification.settle_s=0.001"], "identification.settle_s"),               # shorter than the probe ramp
])
def test_preflight_names_the_key(numerical_cfg, overrides, key):
    with pytest.raises(ConfigError) as e:
        preflight(numerical_cfg(*overrides))
    assert key in str(e.value) and "\n" not in str(e.value), str(e.value)


def test_preflight_of_the_linear_rig_checks_the_drive_binding():
    base = ["rig.model='linear_rig'", "rig.drive='cascaded'", "run.dt=1e-4"]
    preflight(load_config(overrides=base))                                         # fine as it is
    with pytest.raises(ConfigError, match="rig.drive_params.loop_hz.*not an integer multiple"):
        preflight(load_config(overrides=[*base, "rig.drive_params.loop_hz=3000"]))
    with pytest.raises(ConfigError, match="rig.drive_params.actuator.*guide_friction"):
        preflight(load_config(overrides=[*base, "rig.drive_params.actuator='guide_friction'"]))


def test_preflight_reads_a_p_gu_file(numerical_cfg, tmp_path):
    bad = tmp_path / "p.json"
    bad.write_text('{"p_gu": [[1, 2, 3]]}')
    with pytest.raises(ConfigError, match=r"identification.file: P_gu must be 2x2"):
        preflight(numerical_cfg("identification.source='file'", f"identification.file='{bad}'"))
    bad.write_text("not json")
    with pytest.raises(ConfigError, match=r"identification.file: .* is not a P_gu JSON file"):
        preflight(numerical_cfg("identification.source='file'", f"identification.file='{bad}'"))


@pytest.mark.parametrize("override,key", [("rig.model='no_such_assembly'", "rig.model"),
                                          ("rig.drive_params.actuator='nope'", "rig.drive_params.actuator"),
                                          ('rig.events=[{t_s=1.0, target="tendon.nope.stiffness", value=1.0}]',
                                           "rig.events[0].target")])
def test_experiment_script_stops_before_the_first_tick(tmp_path, override, key):
    """A check that needs the model fails in the script's own process: one line, status 2, no log."""
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, str(ROOT / "experiments" / "numerical_study.py"), "--quick",
                        "--set", override, "--out", str(out)], capture_output=True, text=True, timeout=120)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0] and "Traceback" not in p.stderr, p.stderr
    assert not list(out.glob("*.mcap"))


def _spec(numerical_cfg, name, *extra):
    return lib.RunSpec(name, numerical_cfg("run.duration_s=0.05", *extra), None,
                       p_gu=np.eye(2) * 0.01)


def test_a_run_that_raises_in_its_worker_comes_back_as_one_line(numerical_cfg, capsys):
    good = _spec(numerical_cfg, "good")
    bad = lib.RunSpec("bad", numerical_cfg("run.duration_s=0.05"), None, p_gu=np.eye(3))   # wrong shape
    with pytest.raises(SystemExit) as e:
        lib.run_all([good, bad], n_jobs=2)
    assert e.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "run bad" in err[0] and "P_gu must be 2x2" in err[0], err


def _die(spec):
    os._exit(3)


def test_a_worker_that_dies_never_leaves_the_script_waiting(numerical_cfg, capsys, monkeypatch):
    monkeypatch.setattr(lib, "_run_one", _die)        # the forked workers inherit it
    with pytest.raises(SystemExit) as e:
        lib.run_all([_spec(numerical_cfg, "a"), _spec(numerical_cfg, "b")], n_jobs=2)
    assert e.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "worker process died" in err[0], err


def _where(res, tag):
    return {"pid": os.getpid(), "ticks": res.ticks, "tag": tag, "kept": len(res.series["t"])}


def _reduce_fails(res):
    raise ValueError("no such field 'mu2'")


def test_a_runs_reduce_runs_in_its_worker_and_its_value_comes_back(numerical_cfg, capsys):
    """RunSpec.reduce: called where the run ran (a worker process with n_jobs > 1, here with 1), with its
    result and the fields it kept (`keep`, which stay in the worker); the value comes back in run_all's
    `reduced`; a reduce that raises ends the script as a run does."""
    import functools
    specs = [lib.RunSpec(s.name, s.cfg, None, p_gu=s.p_gu, reduce=functools.partial(_where, tag=s.name), keep=("t",))
             for s in (_spec(numerical_cfg, "a"), _spec(numerical_cfg, "b"))]
    got: dict = {}
    res = lib.run_all(specs, n_jobs=2, reduced=got)
    assert set(got) == {"a", "b"} and all(got[n]["tag"] == n and got[n]["ticks"] == res[n].ticks > 0 for n in got)
    assert all(got[n]["kept"] == res[n].ticks and res[n].series == {} for n in got)
    assert os.getpid() not in {v["pid"] for v in got.values()}
    got1: dict = {}
    lib.run_all(specs[:1], n_jobs=1, reduced=got1)
    assert got1["a"]["pid"] == os.getpid()
    bad = lib.RunSpec("bad", specs[0].cfg, None, p_gu=specs[0].p_gu, reduce=_reduce_fails)
    with pytest.raises(SystemExit) as e:
        lib.run_all([specs[1], bad], n_jobs=2)
    assert e.value.code == 1
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "run bad" in err[0] and "no such field 'mu2'" in err[0], err


def test_the_adaptation_of_a_run_that_never_ticked_is_empty(numerical_cfg, tmp_path):
    """A run refused before its first tick (a HIL target busy with another session) leaves a log with
    no tick: the scripts read its adaptation phase as empty arrays (they summarize it), not a traceback."""
    from runlog import McapLogger
    from runner.build import build_controller, tick_fields
    layout = build_controller(numerical_cfg()).layout
    path = tmp_path / "refused.mcap"
    with McapLogger(path, tick_fields(layout)):
        pass
    d = lib.adaptation_ticks(path, ("gap", "theta", "mu"))
    assert set(d) == {"t", "gap", "theta", "mu"} and all(v.shape == (0,) for v in d.values()), \
        {k: v.shape for k, v in d.items()}


def test_an_identification_a_stall_spoiled_is_run_again_and_only_that(monkeypatch, capsys):
    """RunSpec.attempts: a run whose identification missed too many record samples (a real-time link's
    stall) runs again, each repeat said on stderr and counted; it ends the script when the last attempt
    fails too; any other failure is not repeated."""
    from controller.identification import IdentificationIncomplete
    from runner.loop import RunResult
    cfg = load_config(ROOT / "configs" / "validation.toml")
    calls = []

    def fake_run(cfg, out, **kw):
        calls.append(cfg.run.name)
        if len(calls) < 3:
            raise IdentificationIncomplete(f"identification incomplete: {2000 + len(calls)} of 20000 record "
                                           "samples missing (at most 10 % may be)")
        return RunResult(cfg.run.name, None, "completed", "", 10, 1.0)
    monkeypatch.setattr(lib, "run_hybrid_test", fake_run)
    name, res, _, _ = lib._run_one(lib.RunSpec("ident_10hz", cfg, identify_only=True, attempts=3))
    assert (name, res.stop_reason, res.stats["attempts"], len(calls)) == ("ident_10hz", "completed", 3, 3)
    err = capsys.readouterr().err
    assert "run ident_10hz: identification incomplete: 2001 of 20000" in err and "attempt 2 of 3" in err
    assert "attempt 3 of 3" in err
    calls.clear()                                   # the last attempt fails too: the script's one line
    with pytest.raises(lib.RunFailed, match="ident_10hz: IdentificationIncomplete: identification incomplete"):
        lib._run_one(lib.RunSpec("ident_10hz", cfg, identify_only=True, attempts=2))
    assert len(calls) == 2
    calls.clear()
    with pytest.raises(lib.RunFailed):             # one attempt (the default): no repeat
        lib._run_one(lib.RunSpec("ident_10hz", cfg, identify_only=True))
    assert len(calls) == 1

    def other(cfg, out, **kw):
        calls.append(cfg.run.name)
        raise RuntimeError("the rig said no")
    monkeypatch.setattr(lib, "run_hybrid_test", other)
    calls.clear()
    with pytest.raises(lib.RunFailed, match="the rig said no"):
        lib._run_one(lib.RunSpec("ident_10hz", cfg, identify_only=True, attempts=3))
    assert len(calls) == 1
    with pytest.raises(ValueError, match="attempts must be an int >= 1"):
        lib.RunSpec("x", cfg, attempts=0)


def test_meanwhile_runs_in_the_parent_once_the_workers_run_and_what_it_imports_the_figures_inherit(numerical_cfg,
                                                                                                  monkeypatch):
    """run_all(meanwhile=...) is called once, in this process, while the runs run in their workers (not at
    all without workers); prepare_figures so called leaves matplotlib's mathtext parser built here, so
    that a figure process forked by render_figures finds it built and does not build its own."""
    import functools
    from matplotlib.mathtext import MathTextParser

    monkeypatch.setattr(MathTextParser, "_parser", None)          # as in a fresh process
    specs = [lib.RunSpec(s.name, s.cfg, None, p_gu=s.p_gu, reduce=functools.partial(_where, tag=s.name), keep=("t",))
             for s in (_spec(numerical_cfg, "a"), _spec(numerical_cfg, "b"))]
    calls = []

    def meanwhile():
        calls.append(os.getpid())
        lib.prepare_figures()
    got: dict = {}
    lib.run_all(specs, n_jobs=2, reduced=got, meanwhile=meanwhile)
    assert calls == [os.getpid()] and set(got) == {"a", "b"}
    assert MathTextParser._parser is not None
    built = lib.render_figures([lambda: [MathTextParser._parser is not None]] * 2, n_jobs=2)
    assert built == [True, True]
    lib.run_all(specs[:1], n_jobs=1, meanwhile=meanwhile)
    assert calls == [os.getpid()]
