"""The paper's claims of section 5 (Table 4, Figs. 8-13) on the simulated rig.

Each test runs hybrid tests on models_mjcf/linear_rig with the cascaded
drive and realistic sensors, configured as experiments/validation.py and
experiments/harmonics.py run them (configs/validation.toml,
configs/harmonics.toml), and fails if the rig's physics, the LMS or the
supervisor breaks. Runs are shorter than the experiments' (5 s supervised,
2.5 s unsupervised adaptation); the quantities are those of the summary
(experiments/validation.py ``analyze``, docs/validation.md).
"""
from __future__ import annotations

import math
import tomllib

import numpy as np
import pytest

from experiments import harmonics as harm
from experiments import validation as val
from testconfig import load_config
from rig.driver import Command
from runner.loop import run_hybrid_test

pytestmark = pytest.mark.slow

SUPERVISED_S = 5.0
UNSUPERVISED_S = 2.5
#: the paper's largest supervised power outflow ("constrained to approximately 3 W")
PAPER_PEAK_OUTFLOW_W = 3.0
FREQS = [c["frequency_hz"] for c in val.CASES]


def _case(f):
    return next(c for c in val.CASES if c["frequency_hz"] == f)


def _cfg(case, *extra, dt=val.CASES_DT):
    base = tomllib.loads(val.BASE_CONFIG.read_text())
    return load_config(base=base, overrides=[*val.case_overrides(case, dt), f"run.dt={dt!r}", *extra])


@pytest.fixture(scope="module")
def p_gu():
    """P_gu per frequency, identified as the experiment does (shared by both runs)."""
    out = {}
    for case in val.CASES:
        cfg = _cfg(case)
        res = run_hybrid_test(cfg, None, identify_only=True)
        assert res.stop_reason == "completed", res.message
        out[case["frequency_hz"]] = np.array(res.p_gu)
    return out


def _run(case, p, tmp, supervised, seconds):
    cfg = _cfg(case, f"supervisor.enabled={'true' if supervised else 'false'}", f"run.duration_s={seconds}",
               f"run.name={'sup' if supervised else 'unsup'}_{val.fhz(case['frequency_hz'])}")
    res = run_hybrid_test(cfg, tmp, p_gu=p)
    return res, res.metrics


@pytest.fixture(scope="module")
def runs(p_gu, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("validation")
    out = {}
    for case in val.CASES:
        f = case["frequency_hz"]
        out[f] = {"sup": _run(case, p_gu[f], tmp, True, SUPERVISED_S),
                  "unsup": _run(case, p_gu[f], tmp, False, UNSUPERVISED_S)}
    return out


@pytest.mark.parametrize("f", FREQS)
def test_identified_plant_lags_like_a_drive(p_gu, f):
    """H_u (demand -> gap) is about -1 with a lag: the drive follows the demand, late."""
    H = complex(p_gu[f][0, 0], p_gu[f][1, 0])
    assert 0.3 < abs(H) < 1.2
    assert 110 < math.degrees(np.angle(H)) < 160


@pytest.mark.parametrize("f", FREQS)
def test_unsupervised_leaves_the_stable_regime(runs, f):
    """mu_init of CASES is unstable without supervision: saturation or a growing gap (Figs. 9-10)."""
    res, m = runs[f]["unsup"]
    by = val.left_stable_regime(m, res.stop_reason, res.t_end)
    assert by in ("saturated", "growth"), (res.stop_reason, m)
    assert m["saturated_s"] is not None or m["growth_s"] is not None
    assert m["peak_gap_rel"] > val.GROWTH_FACTOR
    # the paper's "high power- and energy-outflow": tens of watts
    assert m["peak_power_outflow_w"] > 20.0, m["peak_power_outflow_w"]
    assert m["final_mu"] == _case(f)["mu_init"]


@pytest.mark.parametrize("f", FREQS)
def test_supervised_is_stable_within_half_a_second(runs, f):
    """Violations (P_in < P_lim) end less than 0.5 s after the first one (Fig. 13)."""
    res, m = runs[f]["sup"]
    assert res.stop_reason == "completed", res.message
    assert m["first_violation_s"] is not None, "the supervisor must have had something to do"
    assert m["time_to_stability_s"] is not None and m["time_to_stability_s"] < 0.5, m
    assert m["saturated_s"] is None


@pytest.mark.parametrize("f", FREQS)
def test_supervised_power_outflow_stays_bounded(runs, f):
    """Peak power outflow at most the paper's ~3 W and a tenth of the unsupervised run's (Figs. 10, 12)."""
    _, m = runs[f]["sup"]
    _, mu = runs[f]["unsup"]
    assert m["peak_power_outflow_w"] < PAPER_PEAK_OUTFLOW_W, m["peak_power_outflow_w"]
    assert m["peak_power_outflow_w"] < 0.1 * mu["peak_power_outflow_w"]
    assert m["energy_outflow_j"] < 0.05


@pytest.mark.parametrize("f", FREQS)
def test_supervised_adaptation_goes_on_and_synchronizes(runs, f):
    """mu settles above zero and the gap falls to at most 5 % of y_amp^VIR (Figs. 11, 13)."""
    _, m = runs[f]["sup"]
    assert 0.0 < m["final_mu"] < _case(f)["mu_init"], m["final_mu"]
    assert m["final_gap_rel"] <= 0.05, m["final_gap_rel"]
    # the remaining mean gap is the load-cell offset acting on the virtual spring (-0.05 N / 1000 N/m):
    # the peak filter keeps DC out of the demand, so the rig does not follow it
    cfg = _cfg(_case(f))
    offset = -cfg.rig.sensors.force.offset / cfg.virtual.K[0][0]
    assert m["final_gap_offset_rel"] * m["y_amp_m"] == pytest.approx(offset, abs=2e-5)


# -- Fig. 8: harmonics in the basis ---------------------------------------------------------
@pytest.fixture(scope="module")
def harmonic_spectra(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("harmonics")
    base = tomllib.loads(harm.BASE_CONFIG.read_text())
    out = {}
    for n in (1, 3):
        cfg = load_config(base=base, overrides=[f"adaptation.n_harmonics={n}", f"run.name=harmonics_n{n}"])
        res = run_hybrid_test(cfg, tmp)
        assert res.stop_reason == "completed", res.message
        out[n] = harm.spectrum(harm.adaptation_ticks(res.log_path), cfg)
    return out


def test_slow_excitation_shows_the_cubic_spring(harmonic_spectra):
    """About 17 mm at the interface; with one harmonic the virtual side carries a strong 3rd harmonic."""
    sp = harmonic_spectra[1]
    assert 0.015 < sp["y_exp"][0] < 0.020
    assert sp["y_vir"][2] > 0.05 * sp["y_vir"][0]       # the cubic spring's force, ~2 mm of 17
    assert sp["gap"][2] > 0.05 * sp["y_vir"][0]         # ... and the rig does not follow it


def test_three_harmonics_synchronize_the_2nd_and_3rd(harmonic_spectra):
    """n_Omega = 3 cuts the gap's 3rd harmonic at least 10x against n_Omega = 1; the 2nd too,
    unless it is already at the floor: the rig is symmetric (odd spring, symmetric friction), so
    the 2nd harmonic has no source and sits below 0.1 % of the displacement either way."""
    s1, s3 = harmonic_spectra[1], harmonic_spectra[3]
    assert s3["gap"][2] <= 0.1 * s1["gap"][2], (s1["gap"], s3["gap"])
    floor = 1e-3 * s1["y_exp"][0]
    assert s3["gap"][1] <= max(0.1 * s1["gap"][1], floor), (s1["gap"], s3["gap"])
    assert s3["gap"][0] <= max(0.1 * s1["gap"][0], floor)


class _MissingSamplesRig:
    """A rig that runs one more control period, demand held, on a seeded share of the ticks
    after the first ``after`` ones: samples the host never saw, as over a jittery link."""

    def __init__(self, rig, p, seed, after):
        self._rig, self._p, self._rng, self._after = rig, p, np.random.default_rng(seed), after
        self.writes = self.missed = 0

    def __getattr__(self, name):
        return getattr(self._rig, name)

    def write(self, cmd):
        self._rig.write(cmd)
        self.writes += 1
        if self.writes > self._after and self._rng.random() < self._p:
            self._rig.write(cmd)
            self.missed += 1


def test_missed_samples_do_not_stop_the_synchronization(tmp_path):
    """The host misses 2 % of the rig's samples (as over a jittery link): the test still synchronizes.

    The 10 Hz case at 2 kHz (the HIL rate), supervised, mu_init = 30/s. On a
    seeded 2 % of the adaptation's ticks the rig runs on one more period with
    the demand held, so the loop sees the rig's clock jump and skips
    (:meth:`HybridController.skip`). With a peak filter that stood still over
    the misses this run ended with mu = 0 and a gap of 22 % of y_amp^VIR; now
    it meets the final-gap criterion (measured at d6c30a3: 2.3 %, mu 11.5/s, 454 missed;
    configs/validation.toml holds nothing after a miss, ``adaptation.hold_after_glitch_s = 0``).
    """
    from rig.sim.rig import make_sim_rig

    case = {**_case(10.0), "mu_init": 30.0}
    cfg = _cfg(case, "run.name=missed", dt=5e-4)
    ident = cfg.identification
    n_ident = int(round((ident.settle_s + ident.record_s) / cfg.run.dt))
    rig = _MissingSamplesRig(make_sim_rig(cfg), 0.02, seed=1, after=n_ident)
    res = run_hybrid_test(cfg, tmp_path, rig=rig)
    assert res.stop_reason == "completed", res.message
    assert rig.missed > 300
    m = res.metrics
    print(f"{rig.missed} samples missed: final gap {m['final_gap_rel']:.4f} y_amp^VIR, final mu {m['final_mu']:.3g}/s")
    assert m["final_gap_rel"] <= 0.05
    assert 0.0 < m["final_mu"] < case["mu_init"]


class _StallingHostLink:
    """The simulated rig as ``rig serve`` runs it for a host that stalls: each command is offered to
    the target's own :class:`rig.hil.target.shaping.Shaper` (as it is read), and on a seeded share
    of the enabled ticks after the first ``after`` the host then stalls for 1 to ``n_max`` samples,
    which the rig runs with the demand the shaper projects (R4); the loop sees the rig's clock jump
    and skips. The rig gets a command of its own: the loop's is left as the loop wrote it.

    No extra sample of delay (the command of sample k acts from k, as embedded): what this
    emulates is the link's glitches, not its latency.
    """

    def __init__(self, rig, cfg, rate_hz, n_max, seed, after):
        from rig.hil.target.serve import target_limits
        from rig.hil.target.shaping import Shaper
        L = target_limits(cfg)
        self._rig, self._after, self._n_max = rig, after, n_max
        self._p = rate_hz * cfg.run.dt
        self._rng = np.random.default_rng(seed)
        self._shaper = Shaper(cfg.run.dt, L.position_min, L.position_max, L.demand_rate_max,
                              cfg.target.extrapolate_s)
        self._demand = None
        self._cmd = Command(position_demand=np.zeros(rig.n_iface))
        self.writes = self.stalls = self.missed = 0

    def __getattr__(self, name):
        return getattr(self._rig, name)

    def _apply(self, k, cmd):
        d = self._shaper.select(k)
        if d is not None:
            self._demand, _ = self._shaper.limit(d, self._demand)
        out = self._cmd
        out.position_demand[:] = self._demand
        out.enable, out.t = cmd.enable, cmd.t
        self._rig.write(out)

    def write(self, cmd):
        k = self.writes
        if self._demand is None:
            self._demand = self._rig.read().position.tolist()
        self._shaper.offer(k, cmd.position_demand.tolist(), cmd.enable)
        self._apply(k, cmd)
        self.writes += 1
        if cmd.enable and self.writes > self._after and self._rng.random() < self._p:
            n = int(self._rng.integers(1, self._n_max + 1))
            for s in range(1, n + 1):         # the host stalls: the rig runs on, nothing answered
                self._rig.read()
                self._apply(k + s, cmd)
            self.writes += n
            self.stalls += 1
            self.missed += n


@pytest.mark.parametrize("f", FREQS)
def test_supervised_cases_synchronize_through_the_host_stalls_of_a_10khz_link(p_gu, tmp_path, f):
    """Every supervised case synchronizes when the host misses samples as over the 10 kHz link.

    Two processes spinning on this project's 2-vCPU VM: the host misses 100-300 short runs of 1-3
    samples per second (the loop's skips), the target projects the demand meanwhile. Here 250 per
    second, seeded, with the target's own projection. Margin, not luck, is what this checks: the
    30 Hz rescue ends where the violations stop, near the stability boundary (mu ~ 250-300/s), so a
    case whose embedded run only just clears it misses under the stalls (with Delta_down a_mu =
    0.005 at 30 Hz: mu 259-304/s and a final gap of 14 % in one of these three seeds; with 0.006:
    mu 144-207/s, at most 1.1 %; docs/validation.md, "Why Delta_down a_mu has to change with the
    frequency").
    """
    from rig.sim.rig import make_sim_rig

    case = _case(f)
    cfg = _cfg(case, f"run.duration_s={SUPERVISED_S}", f"run.name=stalls_{val.fhz(f)}")
    worst = []
    for seed in (1, 3, 4):
        rig = _StallingHostLink(make_sim_rig(cfg), cfg, 250.0, 3, seed, after=0)
        res = run_hybrid_test(cfg, tmp_path, p_gu=p_gu[f], rig=rig)
        m = res.metrics
        print(f"{f:g} Hz seed {seed}: {rig.stalls} stalls, {rig.missed} samples missed: "
              f"final gap {m['final_gap_rel']:.4f}, mu {m['final_mu']:.4g}/s, {m['violations']} violations")
        assert res.stop_reason == "completed", res.message
        assert rig.missed > 2 * 250 * 0.8 * SUPERVISED_S    # ~2 samples per stall
        worst.append(m["final_gap_rel"])
        assert 0.0 < m["final_mu"] < case["mu_init"], m["final_mu"]
    assert max(worst) <= 0.05, worst
