"""The pacer's schedule and overrun policy, on a fake clock (no wall-clock assertions)."""
from __future__ import annotations

import os

import numpy as np
import pytest

from rig.driver import SafetyStop
from rig.pacing import BlockArray, OverrunStop, Pacer, pin_cpu, pinned


class FakeClock:
    """Nanosecond clock that only moves when slept on or advanced by the test."""

    def __init__(self, t0: int = 1_000_000_000):
        self.now = t0
        self.sleeps = 0

    def clock(self) -> int:
        return self.now

    def sleep(self, seconds: float) -> None:
        self.sleeps += 1
        self.now += max(1, int(round(seconds * 1e9)))

    def advance(self, seconds: float) -> None:
        self.now += int(round(seconds * 1e9))


def make(rate=1000.0, **kw):
    fc = FakeClock()
    kw.setdefault("spin_s", 0.0)
    return fc, Pacer(rate, clock=fc.clock, sleep=fc.sleep, **kw)


def test_on_time_ticks_hit_absolute_deadlines():
    fc, p = make(1000.0)
    p.start()
    t0 = fc.now
    for k in range(100):
        tm = p.wait()
        assert tm.k == k and not tm.late and tm.skipped == 0
        assert fc.now == t0 + k * 1_000_000          # absolute: t0 + k * period, no drift
        fc.advance(300e-6)                          # work shorter than a period
        p.mark_done()
    assert (p.ticks, p.overruns, p.skipped_total) == (100, 0, 0)
    assert np.all(p.lateness_ns() == 0)
    assert np.all(p.compute_ns() == 300_000)


def test_jittery_work_does_not_drift():
    fc, p = make(1000.0)
    p.start()
    t0 = fc.now
    rng = np.random.default_rng(1)
    for k in range(500):
        p.wait()
        assert fc.now == t0 + k * 1_000_000
        fc.advance(float(rng.uniform(0, 900e-6)))
    assert p.overruns == 0 and p.skipped_total == 0


def test_non_integer_period_keeps_exact_schedule():
    fc, p = make(3000.0)                             # period 333333.33 ns
    p.start()
    t0 = fc.now
    for k in range(3001):
        p.wait()
    assert fc.now == t0 + 1_000_000_000              # deadline 3000 is exactly 1 s later


def test_first_wait_starts_the_pacer():
    fc, p = make(1000.0)
    tm = p.wait()                                    # the loop may skip start()
    assert p.started and tm.k == 0 and not tm.late


def test_late_tick_is_counted_but_not_skipped():
    fc, p = make(1000.0)                             # tolerance 0.5 ms
    p.start()
    p.wait()
    fc.advance(1.7e-3)                               # tick 1 due at 1.0 ms, starts at 1.7 ms
    tm = p.wait()
    assert tm.k == 1 and tm.late and tm.skipped == 0
    assert tm.lateness_s == pytest.approx(0.7e-3)
    tm = p.wait()                                    # tick 2 due at 2.0 ms: back on schedule
    assert tm.k == 2 and not tm.late and tm.lateness_s == 0
    assert p.overruns == 1 and p.consecutive == 0


def test_small_lateness_within_tolerance_is_not_an_overrun():
    fc, p = make(1000.0, tolerance_s=0.2e-3)
    p.start()
    p.wait()
    fc.advance(1.1e-3)
    tm = p.wait()
    assert not tm.late and tm.lateness_s == pytest.approx(0.1e-3)
    fc.advance(1.25e-3)                              # 2.35 ms: tick 2 (2.0 ms) 0.35 ms late
    tm = p.wait()
    assert tm.late and p.overruns == 1


def test_more_than_a_period_late_skips_ahead_without_a_burst():
    fc, p = make(1000.0)
    p.start()
    t0 = fc.now
    p.wait()                                         # tick 0
    fc.advance(4.3e-3)                               # a 4.3 ms stall: deadlines 1..4 passed
    tm = p.wait()
    assert tm.skipped == 4 and tm.k == 5 and tm.late
    assert fc.now == t0 + 5_000_000                  # waited for the next future deadline
    assert tm.lateness_s == pytest.approx(3.3e-3)    # relative to the first missed deadline (1 ms)
    tm = p.wait()
    assert tm.k == 6 and tm.skipped == 0 and not tm.late   # no catch-up burst
    assert p.skipped_total == 4 and p.ticks == 3
    assert p.ticks + p.skipped_total == tm.k + 1     # every deadline accounted for


def test_exactly_on_a_future_deadline_boundary():
    fc, p = make(1000.0)
    p.start()
    t0 = fc.now
    p.wait()
    fc.advance(3e-3)                                 # now == deadline 3, deadline 1 is 2 ms behind
    tm = p.wait()
    assert fc.now > t0 + 3_000_000 - 1
    assert tm.k == 4 and tm.skipped == 3             # deadline 3 is not in the future: skipped too
    assert p.ticks + p.skipped_total == tm.k + 1


def test_consecutive_overruns_raise_overrun_stop():
    fc, p = make(1000.0, max_consecutive_overruns=5)
    p.start()
    p.wait()
    with pytest.raises(OverrunStop) as ei:
        for i in range(100):
            fc.advance(1.8e-3)                       # every tick takes 1.8 periods
            p.wait()
    assert isinstance(ei.value, SafetyStop)
    assert "5 consecutive late ticks" in str(ei.value)
    assert p.consecutive == 5 and p.overruns == 5
    assert p.ticks == 6                              # the tripping tick is recorded first
    assert p.skipped_total > 0


def test_an_on_time_tick_resets_the_consecutive_count():
    fc, p = make(1000.0, max_consecutive_overruns=3)
    p.start()
    p.wait()
    for _ in range(10):
        fc.advance(1.7e-3)
        p.wait()                                     # late
        fc.advance(0.1e-3)
        p.wait()                                     # on time
    assert p.overruns == 10 and p.max_consecutive == 1


def test_stats_report_percentiles_and_counts():
    fc, p = make(1000.0, block=7)                    # small blocks: growth is exercised
    p.start()
    for k in range(50):
        p.wait()
        fc.advance(200e-6)
        p.mark_done()
    fc.advance(2.5e-3)
    p.wait()
    s = p.stats()
    assert s["ticks"] == 51 and s["overruns"] == 1 and s["skipped_total"] == 2
    assert s["compute"]["p50_us"] == pytest.approx(200.0)
    assert s["lateness"]["max_us"] == pytest.approx(1700.0)
    assert set(s["lateness"]) == {"p50_us", "p99_us", "p99_9_us", "max_us", "mean_us"}
    assert len(p.compute_ns()) == 51 and p.compute_ns()[-1] == -1   # last tick not marked done
    import json
    json.dumps(s)


def test_block_array_grows_without_losing_values():
    b = BlockArray(np.int64, block=4)
    for i in range(11):
        b.append(i)
    b.set_last(100)
    assert b.values().tolist() == list(range(10)) + [100]
    assert len(b) == 11
    assert BlockArray().values().size == 0


def test_bad_arguments():
    with pytest.raises(ValueError):
        Pacer(0)
    with pytest.raises(ValueError):
        Pacer(1000, spin_s=-1)
    with pytest.raises(ValueError):
        Pacer(1000, max_consecutive_overruns=0)


def test_stuck_clock_is_detected_not_spun_on_forever():
    p = Pacer(1000.0, spin_s=0.0, clock=lambda: 5, sleep=lambda s: None)
    p._max_iter = 1000                               # keep the test fast
    p.start()
    p.wait()
    with pytest.raises(RuntimeError, match="does not advance"):
        p.wait()


def test_real_clock_smoke():
    """A few real ticks: counts only, never latency figures."""
    p = Pacer(2000.0)
    for _ in range(20):
        p.wait()
        p.mark_done()
    assert p.ticks + p.skipped_total == p.timing.k + 1
    assert p.stats()["ticks"] == 20


def test_rebase_goes_on_from_now_without_skips_and_keeps_the_counters():
    """A loop that left the schedule (a stepped HIL target) rebases: no skip for the time off it, no
    wait for deadlines it ran ahead of, and what was counted before stays."""
    fc, p = make(1000.0)
    p.start()
    for _ in range(3):
        p.wait()
    fc.advance(0.0025)                               # late by 1.5 periods: one overrun, skips
    p.wait()
    before = (p.ticks, p.overruns, p.skipped_total)
    assert before[2] > 0
    fc.advance(0.050)                                # 50 ms off the schedule
    p.rebase()
    t = fc.now
    tm = p.wait()
    assert fc.now == t and tm.skipped == 0 and not tm.late       # the next deadline is now
    assert (p.ticks, p.overruns, p.skipped_total) == (before[0] + 1, before[1], before[2])
    p.wait()
    assert fc.now == t + 1_000_000                   # and the schedule goes on from it
    fc2, q = make(1000.0)
    q.rebase()                                       # before start: it starts
    assert q.started and q.wait().k == 0


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="this system cannot pin a process")
def test_pinned_pins_the_process_and_gives_its_cpus_back():
    """realtime.cpu / target.cpu: pinned for the run, the CPUs back after it; a CPU the process may not
    use (or -1) leaves it where it is, and the note says why."""
    before = os.sched_getaffinity(0)
    cpu = max(before)
    with pinned(cpu) as note:
        assert os.sched_getaffinity(0) == {cpu} and note == f"pinned to CPU {cpu}"
    assert os.sched_getaffinity(0) == before
    previous, note = pin_cpu(cpu + 1000)
    assert previous is None and "may run on CPUs" in note and os.sched_getaffinity(0) == before
    assert pin_cpu(-1) == (None, "not pinned") and os.sched_getaffinity(0) == before


class StallClock(FakeClock):
    """A FakeClock frozen for ``stall_ns`` every ``every_ns`` from ``first_ns`` on (a VM's timer tick)."""

    def __init__(self, first_ns: int, every_ns: int, stall_ns: int, t0: int = 1_000_000_000):
        super().__init__(t0)
        self.first, self.every, self.stall = first_ns, every_ns, stall_ns

    def clock(self) -> int:
        into = (self.now - self.first) % self.every
        if self.now >= self.first and into < self.stall:
            self.now += self.stall - into            # the process did not run meanwhile
        return self.now


def deadline_stall() -> StallClock:
    """A 25 us stall every 4 ms, starting 5 us before every 40th deadline of a 10 kHz schedule from 1 s."""
    return StallClock(first_ns=1_004_000_000 - 5_000, every_ns=4_000_000, stall_ns=25_000)


def run_ticks(p: Pacer, fc: FakeClock, n: int = 4000, work_s: float = 3e-6) -> np.ndarray:
    """``n`` ticks of ``work_s`` each on ``p``; their lateness [ns]."""
    p.start()
    for _ in range(n):
        p.wait()
        fc.advance(work_s)
        p.mark_done()
    return p.lateness_ns()


@pytest.mark.parametrize("dodge", [True, False])
def test_a_periodic_stall_on_the_deadlines_is_dodged_by_half_a_period(dodge):
    """A 25 us stall every 4 ms starting 5 us before every 40th deadline of a 10 kHz schedule: without the
    dodge each of those ticks is 20 us late for the whole run; with it the schedule moves on by half a
    period after DODGE_COUNT of them, and the stall falls between two deadlines from then on."""
    from rig.pacing import DODGE_COUNT
    fc = deadline_stall()
    p = Pacer(10_000.0, clock=fc.clock, sleep=fc.sleep, spin_s=0.0, dodge=dodge, max_consecutive_overruns=10)
    lat = run_ticks(p, fc)
    late = np.flatnonzero(lat >= 5_000)
    assert (p.ticks, p.skipped_total, p.overruns) == (4000, 0, 0)   # within tolerance: late, not overruns
    assert np.all(lat >= 0)
    if dodge:
        assert p.phase_shifts == 1 and late.tolist() == [40 * j for j in range(1, DODGE_COUNT + 1)]
        assert np.all(lat[late] == 20_000) and p.stats()["phase_shifts"] == 1
        assert p.deadline_ns(3999) == 1_000_000_000 + 3999 * 100_000 + 50_000
    else:
        assert p.phase_shifts == 0 and late.tolist() == list(range(40, 4000, 40))


def test_rig_serve_keeps_one_period_between_samples_through_a_stall_on_its_deadlines():
    """rig serve's pacer (Emulator._session_pacer, target.spin_s as configured, draining the link while
    it spins) does not move its schedule: the same stall as above makes every 40th sample 20 us late,
    and every sample stays on the grid of one period from the first."""
    from rig.hil.target.serve import Emulator
    fc = deadline_stall()
    e = Emulator(lambda: None, clock=fc.clock, quiet=True)
    e.dt = 1e-4
    e._poll_sleep = fc.sleep
    e._drain = lambda: fc.advance(1e-6)              # a drain of the socket while spinning: 1 us
    p = e._session_pacer()
    assert p.spin_s == e.settings.spin_s > 0
    lat = run_ticks(p, fc)
    assert p.phase_shifts == 0 and p.stats()["phase_shifts"] == 0
    assert np.flatnonzero(lat >= 5_000).tolist() == list(range(40, 4000, 40))
    assert p.deadline_ns(3999) == 1_000_000_000 + 3999 * 100_000
