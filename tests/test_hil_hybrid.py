"""The hybrid test over the HIL protocol against `rig serve`, compared with the embedded run.

The emulator runs the same simulated rig behind UDP on loopback, paced in
real time (it is the clock master); the host runs the unchanged loop with
``hil="udp://..."``. The HIL loop carries one more sample of delay (the
command of sample k acts from sample k+1), which the identification takes in.
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from controller.identification import fit_harmonics
from runner.build import preflight
from runner.loop import run_hybrid_test
from runlog import read_json_channel, read_ticks
from tests.test_hil_faults import emulator, session_summary

pytestmark = pytest.mark.slow

#: a HIL run over a link whose target held more than this share of its samples says nothing about
#: the algorithm (see the validation test)
LINK_MAX_HELD = 0.05

#: the 10 Hz validation case for the real-time run at 2 kHz, the rate at which two processes on this
#: project's 2-vCPU VM hold real time reliably (at 10 kHz 3-5 % of the samples miss their command):
#: the 10 kHz values (experiments/validation.py CASES) do not carry over to 2 kHz, where the loop has
#: a sample of 0.5 ms more delay (embedded with it the case ends at 22 % with mu = 0; docs/validation.md,
#: "Over the HIL link"). da_mu_down is per 1e-4 s tick, as in CASES: 0.002 per 2 kHz tick
REALTIME_2KHZ = {"frequency_hz": 10.0, "amplitude_n": 10.0, "mu_init": 30.0, "da_mu_down": 0.0004}

NUMERICAL_1KHZ = ["run.dt=1e-3", "identification.settle_s=3", "identification.record_s=2",
                  "run.duration_s=8", "adaptation.mu_init=1"]


def _harmonic_gap(log_path, f_hz, seconds=0.4):
    d = read_ticks(log_path)
    sel = d["phase"] == 1
    t, g = d["t"][sel], d["gap"][sel].reshape(-1)
    n = int(round(seconds / (t[1] - t[0])))
    first = abs(fit_harmonics(t[:n], g[:n], [2 * math.pi * f_hz])[0])
    last = abs(fit_harmonics(t[-n:], g[-n:], [2 * math.pi * f_hz])[0])
    return first, last


def test_numerical_case_over_hil_matches_the_embedded_plant_and_stays_bounded(numerical_cfg, tmp_path):
    """Over the link the same loop identifies the same plant, up to the link's extra sample of
    delay, and the supervised test stays bounded.

    The extra delay (18 deg at 50 Hz and 1 kHz) lowers the gain at which the adaptation turns
    unstable: at mu = 1 the HIL run needs the supervisor (it lowers mu), the embedded one not.
    Synchronizing over the link as well as embedded is open (see the README's HIL limitation).
    """
    from controller.identification import response_from_p_gu
    cfg = numerical_cfg(*NUMERICAL_1KHZ, "run.name=embedded")
    emb = run_hybrid_test(cfg, tmp_path)
    assert emb.stop_reason == "completed", emb.message
    # the numerical case needs large, fast demands (its actuator is a soft spring above resonance):
    # 34 m/s at most embedded; over the link the demand is larger and the step after a held
    # sample (a late command) is two periods' worth: 103 m/s seen, so the target allows 200 m/s
    # The claim is about the plant seen over a working link: a run that a stall of this shared machine
    # stops safely (the host's lost-target limit, the target's watchdog) is printed and repeated, three
    # runs at most, as in the validation test below. The host tolerates 150 ms without a packet here
    # (a lab's default is 50 ms): a CI runner on two busy cores stalls a process for tens of ms.
    attempts = []
    for attempt in range(3):
        with emulator(tmp_path, "--set", "run.dt=1e-3", "--set", "target.position_m=0.5",
                      "--set", "target.demand_rate_m_s=200", watchdog_ms=200, max_seconds=60) as (url, proc, log):
            cfg = numerical_cfg(*NUMERICAL_1KHZ, f"run.name=hil{attempt}", 'rig.kind="udp"',
                                f'rig.url="{url}?max_outage_ms=150"')
            preflight(cfg)                           # the compiled tick loaded before the first deadline
            hil = run_hybrid_test(cfg, tmp_path, realtime=True)
        attempts.append((hil.stop_reason, hil.message))
        print(f"HIL attempt {attempt}: {hil.stop_reason} {hil.message}")
        stalled = "lost the HIL target" in hil.message or "WATCHDOG" in hil.message
        if hil.stop_reason == "completed" or not stalled:
            break
    assert hil.stop_reason == "completed", attempts
    He = response_from_p_gu(np.array(emb.p_gu), 1, 1)[0, 0, 0]
    Hh = response_from_p_gu(np.array(hil.p_gu), 1, 1)[0, 0, 0]
    lag_samples = -math.degrees(np.angle(Hh / He)) / (360 * 50 * 1e-3)
    print(f"|H| ratio {abs(Hh) / abs(He):.4f}, extra lag {lag_samples:.2f} samples; peak gap "
          f"embedded {emb.metrics['peak_gap_m']:.3e} m, HIL {hil.metrics['peak_gap_m']:.3e} m")
    assert abs(abs(Hh) / abs(He) - 1) < 0.15        # the link jitters: measured 0.93 to 1.01
    assert 0.5 < lag_samples < 2.5
    e0, e1 = _harmonic_gap(emb.log_path, 50.0)
    assert e1 < 0.05 * e0                        # the embedded run synchronizes
    # over the link the gap stays bounded (the supervisor steps in if it must) and the run completes
    assert hil.metrics["peak_gap_m"] < 0.05
    assert hil.metrics["final_mu"] > 0.0
    d = read_ticks(hil.log_path)
    assert np.all(np.isfinite(d["lateness"])) and np.all(np.isfinite(d["gap"]))
    kinds = {m["kind"] for _, m in read_json_channel(hil.log_path, "/events")}
    assert "start" in kinds


def test_supervised_10hz_validation_over_a_stepped_link_at_10khz_synchronizes_like_the_embedded_run(tmp_path):
    """The validation's supervised 10 Hz case at the paper's 10 kHz with the embedded case values
    (experiments/validation.py CASES), embedded and over the link to `rig serve --stepped`.

    Stepped timing (docs/hil-protocol.md R35): the target takes each sample once the host has answered
    the last one, so the run has the link's protocol, its target and its one more sample of delay, but
    not this machine's stalls (which no test on a shared CI machine can hold at 10 kHz; the real-time
    run at 10 kHz is the two-shell command of the README, and the real-time test below runs at 2 kHz).
    Both runs identify their own P_gu and must meet the validation's criterion: completed, final gap
    <= 5 % of y_amp^VIR, the adaptation still on (mu > 0) and the supervisor having acted (mu <
    mu_init). Over the link no tick may go without a new measurement.
    """
    from experiments import validation as val
    from tests.test_claims_rig import _cfg

    dt = 1e-4
    case = next(c for c in val.CASES if c["frequency_hz"] == 10.0)
    emb = run_hybrid_test(_cfg(case, "run.name=embedded", dt=dt), tmp_path)
    assert emb.stop_reason == "completed", emb.message
    # the host's ticks are not paced here (nor its collector off): a second of silence, on either side,
    # is a stall of this machine, not of the stepped link the claim is about
    with emulator(tmp_path, "--config", str(val.BASE_CONFIG), "--set", f"run.dt={dt}", "--stepped",
                  watchdog_ms=1000, max_seconds=120) as (url, proc, log):
        cfg = _cfg(case, "run.name=hil", 'rig.kind="udp"', f'rig.url="{url}?max_outage_ms=1000"', dt=dt)
        preflight(cfg)
        hil = run_hybrid_test(cfg, tmp_path)
        proc.wait(15)
    target = session_summary(log)
    me, mh = emb.metrics, hil.metrics
    got = {"embedded": (me["final_gap_rel"], me["final_mu"]), "hil": (mh["final_gap_rel"], mh["final_mu"]),
           "hil_stop": (hil.stop_reason, hil.message), "hil_stats": hil.stats, "target": target}
    print(f"final gap embedded {me['final_gap_rel']:.4f}, stepped link {mh['final_gap_rel']:.4f} y_amp^VIR; "
          f"final mu {me['final_mu']:.3g} and {mh['final_mu']:.3g} /s; the target took "
          f"{target['stepped_samples']} of {target['samples']} samples stepped")
    assert hil.stop_reason == "completed", got
    for m in (me, mh):
        assert m["final_gap_rel"] <= 0.05, got
        assert 0.0 < m["final_mu"] < case["mu_init"], got
    assert target["timing"] == "stepped" and target["stepped_samples"] >= hil.stats["loop_ticks"] - 10, got
    assert hil.stats["stale_ticks"] == 0, got                  # every tick had the next sample


def test_supervised_10hz_validation_over_hil_synchronizes_like_the_embedded_run(tmp_path):
    """The validation's supervised 10 Hz case, embedded and against `rig serve`, in real time at 2 kHz.

    Both at 2 kHz with the case values for that rate (REALTIME_2KHZ below), the same
    configuration (configs/validation.toml), each identifying its own P_gu. Both must meet the
    validation's final-gap criterion (docs/validation.md): final gap <= 5 % of y_amp^VIR, and the
    adaptation still on (mu > 0). Embedded the supervisor must also have acted (mu < mu_init);
    over the link it need not: the violations of the start-up vary from run to run (3 to over 1000
    measured at mu_init = 60/s). Over the link the target extrapolates the demand through a missing
    command (never by more than half its demand-rate limit per sample) and the host rejoins its
    trajectory after a gap; the adaptation does not hold after glitches (configs/validation.toml).

    The claim is about the algorithm over a working link, so two outcomes of the machine, not of
    the algorithm, are printed and the HIL run is repeated (three runs at most): a run that a stall
    of the machine stops safely (a host descheduled for tens of ms trips the target's watchdog, its
    demand-rate limit or the host's lost-target limit), and a run over a link that was too poor: the
    target had no command in time for more than LINK_MAX_HELD of its samples (its own count;
    1.5-4 % is usual on this project's 2-vCPU VM, single runs reach 7-11 %). The criterion is
    evaluated on the first run over a working link, and never retried.
    """
    from experiments import validation as val
    from tests.test_claims_rig import _cfg

    dt = 5e-4
    case = REALTIME_2KHZ
    emb = run_hybrid_test(_cfg(case, "run.name=embedded", dt=dt), tmp_path)
    assert emb.stop_reason == "completed", emb.message
    results = []
    for attempt in range(3):
        with emulator(tmp_path, "--config", str(val.BASE_CONFIG), "--set", f"run.dt={dt}",
                      watchdog_ms=50, max_seconds=90) as (url, proc, log):
            cfg = _cfg(case, f"run.name=hil{attempt}", 'rig.kind="udp"', f'rig.url="{url}"', dt=dt)
            hil = run_hybrid_test(cfg, tmp_path, realtime=True)
            proc.wait(15)                                # --once: gone after BYE, its summary written
        target = session_summary(log)
        held = target["counters"]["samples_without_command"] / target["samples"]
        results.append((hil.stop_reason, hil.message, held))
        print(f"HIL attempt {attempt}: {hil.stop_reason} {hil.message}; the target held {held:.2%} "
              f"of its samples")
        if hil.stop_reason == "completed" and held <= LINK_MAX_HELD:
            break
    assert hil.stop_reason == "completed" and held <= LINK_MAX_HELD, results
    me, mh = emb.metrics, hil.metrics
    x = {**hil.stats, **hil.metrics}
    print(f"final gap embedded {me['final_gap_rel']:.4f}, HIL {mh['final_gap_rel']:.4f} y_amp^VIR; "
          f"final mu embedded {me['final_mu']:.3g}, HIL {mh['final_mu']:.3g}/s; HIL: "
          f"{x['demand_held_ticks']} samples the target held, {x['held_ticks']} ticks held, "
          f"{x['held_violations']} violations in them, {x['violations']} in all, {x['holds_cut']} holds cut by "
          f"the budget")
    got = {"embedded": (me["final_gap_rel"], me["final_mu"]), "hil": (mh["final_gap_rel"], mh["final_mu"]),
           "attempts": results, "hil_metrics": x}
    for m in (me, mh):
        assert m["final_gap_rel"] <= 0.05, got
    assert 0.0 < me["final_mu"] < case["mu_init"], got    # embedded the supervisor acts
    assert mh["final_mu"] > 0.0, got                      # over the link it never switched adaptation off
    kinds = {m["kind"] for _, m in read_json_channel(hil.log_path, "/events")}
    assert {"start", "phase"} <= kinds
