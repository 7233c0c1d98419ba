"""Every compensator kind compiled as its readable reference, to 1e-12 (the manner of tests/test_compiled.py).

The compiled tick (controller.kernel) is the implementation of each kind; the classes of
controller.compensators are the references it is held to: whole runs of the loop (identification,
adaptation, log and metrics) on the numerical case and on the rig of section 5 with its noisy
sensors, a multi-DOF controller with skips and holds for every kind, the passivity controller on
top of a kind and the random excitation; and ``RTHT_NO_JIT=1`` runs the reference.
"""
from __future__ import annotations

import math
import os
import subprocess
import sys

import numpy as np
import pytest

from tests.conftest import ROOT
from tests.test_compiled import REL, _close, _pair, _same_logs, _same_metrics, _validation_cfg

KINDS = {
    "none": ['compensator.kind="none"'],
    "gain": ['compensator.kind="gain"', "compensator.params.gain=1.3"],
    "polynomial": ['compensator.kind="polynomial"', "compensator.params.step_s=3e-4"],
    "ats": ['compensator.kind="ats"', "compensator.params.filter_hz=150.0", "compensator.params.window_s=0.2",
            "compensator.params.skip=8", "compensator.params.threshold_m=0.0", "compensator.params.a0_range=[0.1, 12.0]"],
    "none+pc": ['compensator.kind="none"', "compensator.passivity.enabled=true"],
    "polynomial+pc": ['compensator.kind="polynomial"', "compensator.passivity.enabled=true",
                      "compensator.passivity.alpha_max=5.0"],
    "harmonic+pc": ["compensator.passivity.enabled=true", "compensator.passivity.alpha_max=20.0"],
}


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_numerical_case_every_kind(kind, numerical_cfg, tmp_path):
    cfg = numerical_cfg("identification.settle_s=1", "identification.record_s=0.5", "run.duration_s=0.8",
                        f"run.name={kind.replace('+', '_')}", *KINDS[kind])
    ref, imp = _pair(cfg, tmp_path)
    diffs = _same_logs(ref.log_path, imp.log_path)
    assert max(diffs.values()) <= REL, diffs
    _same_metrics(imp.metrics, ref.metrics)
    assert imp.delay_s == ref.delay_s and len(imp.delay_s) == 1


@pytest.mark.parametrize("kind", ["polynomial", "ats", "none+pc"])
def test_the_rig_of_section_5_every_delay_compensator(kind, tmp_path):
    """Cascaded drive, friction, noisy and delayed sensors: the kinds that use y_exp, y_vir' and the force."""
    extra = [k.replace("filter_hz=150.0", "filter_hz=40.0") for k in KINDS[kind]]
    cfg = _validation_cfg(*extra, f"run.name=rig_{kind.replace('+', '_')}")
    ref, imp = _pair(cfg, tmp_path)
    diffs = _same_logs(ref.log_path, imp.log_path)
    assert max(diffs.values()) <= REL, diffs
    _same_metrics(imp.metrics, ref.metrics)


def test_random_excitation_compiled_as_the_reference(numerical_cfg, tmp_path):
    cfg = numerical_cfg("identification.settle_s=1", "identification.record_s=0.5", "run.duration_s=0.8",
                        'excitation.kind="random"', "excitation.band_hz=[5.0, 60.0]", "excitation.seed=4",
                        "excitation.amplitude_n=[3.0]", 'compensator.kind="polynomial"', "run.name=random")
    ref, imp = _pair(cfg, tmp_path)
    assert max(_same_logs(ref.log_path, imp.log_path).values()) <= REL
    _same_metrics(imp.metrics, ref.metrics)
    from runlog import read_ticks
    f = read_ticks(imp.log_path)["f_ext"]
    ad = read_ticks(imp.log_path)["phase"] == 1
    from runner.build import excitation_sequence
    seq = excitation_sequence(cfg)[:, 0]
    np.testing.assert_array_equal(f[ad][:len(seq)], seq[:ad.sum()])      # the sequence, tick by tick


@pytest.mark.parametrize("kind", ["none", "gain", "polynomial", "ats", "none+pc"])
@pytest.mark.parametrize("dims", [(2, 2), (3, 2)])
def test_a_multi_dof_controller_every_kind_with_skips(kind, dims):
    """n_dof, n_iface > 1: every loop over the interface DOF; skips (a HIL target's missed samples) on the way."""
    n_dof, n_iface = dims
    from controller.compensators import make_compensator
    from controller.compiled import CompiledController
    from controller.hybrid import HybridController
    from controller.virtual import VirtualSubstructure
    from testconfig import load_config
    from testconfig.schema import SupervisorParams
    cfg = load_config(overrides=[k.replace("filter_hz=150.0", "filter_hz=300.0") for k in KINDS[kind]]
                      + ["compensator.params.delay_source=\"given\"", "compensator.params.delay_s=2e-3"]
                      if kind in ("polynomial", "ats") else KINDS[kind])
    rng = np.random.default_rng(n_dof + 7 * n_iface)
    M = np.diag(rng.uniform(0.5, 2.0, n_dof))
    K = np.diag(rng.uniform(500, 2000, n_dof))
    D = 0.02 * K / 100
    G = rng.uniform(-1, 1, (n_iface, n_dof))
    G[np.arange(n_iface), np.arange(n_iface)] = 1.0
    pas = cfg.compensator.passivity

    def make(cls):
        return cls(VirtualSubstructure(M, D, K, G, 1e-4), omega0=2 * math.pi * 20, f_ext_amp=np.ones(n_dof),
                   dt=1e-4, supervisor=SupervisorParams(mu_init=5.0, p_lim=-1e-3, b_mu=2.0), peak_q=5.0,
                   gap_rate_cutoff_hz=300.0, ramp_s=0.05, hold_after_glitch_s=0.002,
                   compensator=make_compensator(cfg.compensator.kind, cfg.compensator.params, n_iface, 1e-4),
                   passivity_alpha_max=pas.alpha_max if pas.enabled else None)
    a, b = make(HybridController), make(CompiledController)
    for c in (a, b):
        c.start_adaptation(np.eye(2 * n_iface) * 0.01)
    ra, rb = a.layout.new_row(), b.layout.new_row()
    y, f = np.zeros(n_iface), np.zeros(n_iface)
    rows_a, rows_b = [], []
    for k in range(6000):
        y[:] = 1e-3 * np.sin(0.0314 * k + np.arange(n_iface)) + 1e-6 * rng.standard_normal(n_iface)
        f[:] = -0.5 * np.cos(0.0314 * k + 0.1 * np.arange(n_iface)) + 0.01 * rng.standard_normal(n_iface)
        f -= 30.0 * ra[a.layout.slice("gap_rate")]      # a negative damper: P_in < 0, an active interface
        if k % 3000 == 2900:                   # after the ATS window filled (0.2 s) and updated
            a.skip(3, f)
            b.skip(3, f)
        a.step(y, f, ra)
        b.step(y, f, rb)
        rows_a.append(ra.copy())
        rows_b.append(rb.copy())
    A, B = np.array(rows_a), np.array(rows_b)
    worst = {name: _close(A[:, a.layout.slice(name)], B[:, a.layout.slice(name)]) for name in a.layout.offset}
    assert max(worst.values()) <= REL, worst
    assert np.any(A[:, a.layout.slice("u")])
    if kind == "ats":                                  # the coefficients moved: the fit ran
        comp = A[:, a.layout.slice("comp")]
        assert np.ptp(comp[:, 0]) > 0 and np.ptp(comp[:, 3]) > 0
    if kind == "none+pc":
        assert np.max(A[:, a.layout.offset["pc_alpha"]]) > 0


def test_no_jit_runs_the_reference_of_a_compensator(tmp_path):
    code = ("import numpy as np; from runner.build import build_controller; from testconfig import load_config; "
            "c = build_controller(load_config(overrides=['compensator.kind=\"ats\"', "
            "'compensator.params.delay_source=\"given\"', 'compensator.passivity.enabled=true'])); "
            "c.start_adaptation(np.eye(2)); u = c.step(np.zeros(1), np.zeros(1)); "
            "print(type(c).__name__, type(c.comp).__name__, float(u[0]))")
    env = dict(os.environ, RTHT_NO_JIT="1", PYTHONPATH=str(ROOT))
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=120)
    assert p.returncode == 0, p.stderr
    assert p.stdout.split() == ["HybridController", "AdaptiveTimeSeries", "0.0"]
