"""Configuration: TOML, --set overrides and validation with one clear line per error."""
from __future__ import annotations

import math
import subprocess
import sys

import pytest

from testconfig import ConfigError, dump_toml, load_config, parse_override
from tests.conftest import ROOT


@pytest.mark.parametrize("override,key", [
    ("supervisor.mu_init=3", "supervisor.mu_init"),            # unknown key (it lives in [adaptation])
    ("supervisor.p_lmi=-1", "supervisor.p_lmi"),               # typo
    ("adaptation.mu_init='ten'", "adaptation.mu_init"),        # wrong type
    ("supervisor.enabled=1", "supervisor.enabled"),            # wrong type
    ("virtual.M=[[-0.1]]", "virtual.M"),                       # negative mass
    ("supervisor.da_mu_down=1.5", "supervisor.da_mu_down"),    # step size outside [0, 1]
    ("supervisor.da_gamma_up=-0.1", "supervisor.da_gamma_up"),
    ("supervisor.p_lim=0.0", "supervisor.p_lim"),              # P_lim >= 0
    ("supervisor.p_lim=0.3", "supervisor.p_lim"),
    ("supervisor.b_gamma=0.5", "supervisor.b_gamma"),          # b_gamma < 1
    ("adaptation.mu_init=nan", "adaptation.mu_init"),          # NaN
    ("run.dt=-1e-4", "run.dt"),
    ("excitation.amplitude_n=[10.0, 2.0]", "excitation.amplitude_n"),
    ("rig.drive='hydraulic'", "rig.drive"),
    ("excitation.frequency_hz=6000", "excitation.frequency_hz"),
])
def test_bad_values_name_the_key(numerical_cfg, override, key):
    with pytest.raises(ConfigError) as e:
        numerical_cfg(override)
    assert str(e.value).startswith(key + ":"), str(e.value)
    assert "\n" not in str(e.value)


def test_overrides_and_round_trip(numerical_cfg, tmp_path):
    cfg = numerical_cfg("supervisor.p_lim=-2", "rig.model=numerical_case", "virtual.K=[[900.0]]")
    assert cfg.supervisor.p_lim == -2.0
    assert cfg.virtual.K == ((900.0,),)
    f = tmp_path / "c.toml"
    f.write_text(dump_toml(cfg))
    again = load_config(f)
    assert again == cfg
    assert math.isinf(load_config().safety.force_n)


def test_parse_override():
    assert parse_override("a.b=1e-3") == (["a", "b"], 1e-3)
    assert parse_override("a=true") == (["a"], True)
    assert parse_override("rig.model=linear_rig") == (["rig", "model"], "linear_rig")
    with pytest.raises(ConfigError):
        parse_override("novalue")


def test_scenario_events_are_checked(numerical_cfg):
    with pytest.raises(ConfigError, match=r"rig.events\[0\].value"):
        load_config(overrides=['rig.events=[{t_s=1.0, target="joint.stroke.damping", value=nan}]'])
    with pytest.raises(ConfigError, match=r"rig.events\[0\].t_s: missing"):
        load_config(overrides=['rig.events=[{target="joint.stroke.damping", value=1.0}]'])


@pytest.mark.parametrize("override,key", [("supervisor.p_lim=0.5", "supervisor.p_lim"),
                                          ("supervisor.b_gamma=0.9", "supervisor.b_gamma"),
                                          ("virtual.M=[[-1.0]]", "virtual.M"),
                                          ("adaptation.mu_init=nan", "adaptation.mu_init"),
                                          ("supervisor.nonsense=1", "supervisor.nonsense")])
def test_experiment_script_rejects_bad_config_in_one_line(tmp_path, override, key):
    out = tmp_path / "out"
    p = subprocess.run([sys.executable, str(ROOT / "experiments" / "numerical_study.py"), "--quick",
                        "--set", override, "--out", str(out)], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and key in lines[0], p.stderr
    assert "Traceback" not in p.stderr
    assert not out.exists()                      # nothing was run, no half-written log


def test_missing_config_file(tmp_path):
    p = subprocess.run([sys.executable, str(ROOT / "experiments" / "numerical_study.py"),
                        "--config", str(tmp_path / "nope.toml")], capture_output=True, text=True, timeout=60)
    assert p.returncode == 2 and "nope.toml" in p.stderr and "Traceback" not in p.stderr
