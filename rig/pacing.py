"""Real-time pacing of the tick loop: absolute deadlines, counted overruns.

Headless runs use no pacer at all: they run as fast as they can. A real-time
run (``--realtime``) calls :meth:`Pacer.wait` at the top of every tick and
:meth:`Pacer.mark_done` when the tick's command is written.

Schedule
    Tick deadlines are absolute, ``t0 + k * period`` with ``t0`` the time of
    :meth:`Pacer.start` (or of the first :meth:`Pacer.wait`). The next
    deadline is never computed from "now", so the loop does not drift slow.
    Waiting sleeps until ``spin_s`` before the deadline, then spins on the
    clock (``time.sleep`` alone overshoots by tens of microseconds).

Overrun policy
    * A tick is *late* when it starts more than ``tolerance_s`` after its
      deadline (default: half a period). Every late tick is counted in
      :attr:`Pacer.overruns` and flagged in the returned :class:`TickTiming`.
    * When :meth:`Pacer.wait` is called more than one whole period after the
      deadline it is due for, the pacer does not fire a burst of catch-up
      ticks: it skips ahead to the next deadline in the future, waits for it
      and reports the deadlines it passed over in ``TickTiming.skipped`` and
      :attr:`Pacer.skipped_total`. Such a tick is late; its ``lateness_s`` is
      how late it was with respect to the first missed deadline (when the
      pacer noticed). No deadline is lost without a record:
      ``ticks + skipped_total == k + 1`` at all times.
    * After ``max_consecutive_overruns`` late ticks in a row, :meth:`wait`
      raises :class:`OverrunStop` (a :class:`rig.driver.SafetyStop`), so
      the loop stops through its safe-stop path. The tick that trips is
      recorded first.

Phase
    A machine's periodic interrupt (a VM's timer tick: ~25-30 us every 4 ms
    on this project's VM) phase-locks to a schedule whose period divides its
    own: when it falls on the deadlines it makes one tick in 40 late at
    10 kHz (p99 lateness 13-27 us) for as long as the run lasts, and when it
    falls between them, while the pacer spins, it costs nothing (p99
    0.1-0.3 us). So when the last :data:`DODGE_COUNT` ticks late by
    :data:`DODGE_LATE_S` or more fall within :data:`DODGE_WINDOW_S` (or 12
    periods, if longer), the schedule moves on by half a period (one period
    is 1.5 periods long) and :attr:`Pacer.phase_shifts` counts it;
    ``dodge=False`` keeps the schedule. (Measured with a bare pacer at 10 kHz,
    twenty alternating 2 s runs each way: p99 lateness over 1 us in one run
    of twenty with it (3.9 us), in four without it (1.7-14.3 us); the median
    0.11 us both ways, p99.9 no different.)

Per-tick lateness and compute time live in preallocated numpy blocks (no
allocation on the hot path except one block every ``block`` ticks);
:meth:`Pacer.stats` summarizes them.
"""
from __future__ import annotations

import contextlib
import os
import time
from dataclasses import dataclass
from typing import Callable

import numpy as np

from rig.driver import SafetyStop

__all__ = ["Pacer", "TickTiming", "OverrunStop", "BlockArray", "summary_us", "pin_cpu", "unpin", "pinned",
           "DODGE_LATE_S", "DODGE_COUNT", "DODGE_WINDOW_S"]

#: a tick this late [s] or more counts towards a stall on the deadlines (the module docstring's "Phase")
DODGE_LATE_S = 5e-6
#: this many such ticks within DODGE_WINDOW_S [s] move the schedule on by half a period: a 4 ms interrupt
#: on the deadlines makes 10 in 40 ms; this VM's other stalls ~0.2-1 (5-25 a second)
DODGE_COUNT = 6
DODGE_WINDOW_S = 0.04


class OverrunStop(SafetyStop):
    """Too many consecutive late ticks: the loop cannot keep real time."""


@dataclass(slots=True)
class TickTiming:
    """Timing of one tick (the pacer owns and reuses one instance).

    ``k`` is the index of the deadline served (``t0 + k * period``),
    ``lateness_s`` the tick's start time minus its deadline (after a skip:
    minus the first missed deadline), ``skipped`` the number of deadlines
    passed over at this tick, ``late`` whether the tick counts as an overrun,
    ``shifted`` whether the schedule moved on by half a period after it (the
    module docstring's "Phase").
    """

    k: int = -1
    lateness_s: float = 0.0
    skipped: int = 0
    late: bool = False
    shifted: bool = False


class BlockArray:
    """An append-only numpy array that grows by whole preallocated blocks.

    Appending never copies old data (a new block is allocated every ``block``
    values), so the hot path stays O(1) with a bounded cost per call.
    """

    __slots__ = ("_block", "_blocks", "_cur", "_i", "_dtype", "n")

    def __init__(self, dtype=np.int64, block: int = 1 << 16):
        if block < 1:
            raise ValueError(f"block must be >= 1, got {block}")
        self._block = int(block)
        self._dtype = np.dtype(dtype)
        self._cur = np.empty(self._block, self._dtype)
        self._blocks = [self._cur]
        self._i = 0
        self.n = 0

    def append(self, value) -> None:
        i = self._i
        if i == self._block:
            self._cur = np.empty(self._block, self._dtype)
            self._blocks.append(self._cur)
            i = 0
        self._cur[i] = value
        self._i = i + 1
        self.n += 1

    def set_last(self, value) -> None:
        """Overwrite the most recently appended value."""
        if self.n == 0:
            raise IndexError("set_last on an empty BlockArray")
        self._cur[self._i - 1] = value

    def values(self) -> np.ndarray:
        """A copy of all appended values, oldest first."""
        if self.n == 0:
            return np.empty(0, self._dtype)
        full = self._blocks[:-1]
        return np.concatenate(full + [self._cur[: self._i]]) if full else self._cur[: self._i].copy()

    def __len__(self) -> int:
        return self.n


def pin_cpu(cpu: int) -> tuple[set | None, str]:
    """Pin this process to ``cpu`` (-1: leave it where it is); return (the CPUs it had, what was done).

    Two processes that spin to their deadlines (a HIL target and its host, each at 10 kHz) and share
    one core are time-sliced at the scheduler's tick: on this project's 2-vCPU VM the host then lost
    the core to the target for 4 ms at a time, 40 samples without an answer. Each pinned to a core of
    its own, they never share one. A CPU this process may not use, or a system without
    ``os.sched_setaffinity``, leaves it unpinned and says why (pinning is a placement, not a
    condition of the test).

    Returns
    -------
    (previous, note): ``previous`` the affinity to restore (None: nothing was changed); ``note`` one line.
    """
    cpu = int(cpu)
    if cpu < 0:
        return None, "not pinned"
    if not hasattr(os, "sched_setaffinity"):
        return None, f"not pinned to CPU {cpu}: this system cannot pin a process"
    allowed = os.sched_getaffinity(0)
    if cpu not in allowed:
        return None, f"not pinned to CPU {cpu}: this process may run on CPUs {sorted(allowed)} only"
    try:
        os.sched_setaffinity(0, {cpu})
    except OSError as e:
        return None, f"not pinned to CPU {cpu}: {e}"
    return allowed, f"pinned to CPU {cpu}"


def unpin(previous: set | None) -> None:
    """Give this process back the CPUs :func:`pin_cpu` returned (None: it changed nothing)."""
    if previous is not None:
        os.sched_setaffinity(0, previous)


@contextlib.contextmanager
def pinned(cpu: int):
    """:func:`pin_cpu` for the ``with`` block, the process's CPUs back after it; yields the note."""
    previous, note = pin_cpu(cpu)
    try:
        yield note
    finally:
        unpin(previous)


def summary_us(values_ns: np.ndarray) -> dict:
    """p50, p99, p99.9, max and mean of ``values_ns`` [ns], in us (``*_us`` keys; None when empty)."""
    if values_ns.size == 0:
        return {"p50_us": None, "p99_us": None, "p99_9_us": None, "max_us": None, "mean_us": None}
    v = values_ns.astype(np.float64) * 1e-3
    p50, p99, p999 = np.percentile(v, [50.0, 99.0, 99.9])
    return {"p50_us": round(float(p50), 3), "p99_us": round(float(p99), 3),
            "p99_9_us": round(float(p999), 3), "max_us": round(float(v.max()), 3),
            "mean_us": round(float(v.mean()), 3)}


class Pacer:
    """Absolute-deadline pacer for a loop running at ``rate_hz``.

    Parameters
    ----------
    rate_hz : tick rate [Hz].
    spin_s : spin on the clock for this long before each deadline [s]
        (0: sleep only).
    max_consecutive_overruns : raise :class:`OverrunStop` after this many
        late ticks in a row.
    tolerance_s : a tick starting more than this after its deadline is late
        (default: half a period).
    clock : integer nanosecond clock (monotonic).
    sleep : ``sleep(seconds)``; may return early (it is called again). Tests
        pass a fake clock and a sleep that advances it; the HIL emulator
        passes one that polls its socket while waiting.
    poll : called at every turn of the spin before a deadline (None: nothing);
        the HIL emulator reads its socket there, so that a datagram is read
        when it arrives, not at the next deadline.
    block : per-tick records grow by blocks of this many ticks.
    dodge : move the schedule on by half a period when stalls keep landing
        on the deadlines (:data:`DODGE_COUNT` ticks late by :data:`DODGE_LATE_S`
        within :data:`DODGE_WINDOW_S`; the module docstring's "Phase").

    See the module docstring for the overrun policy.
    """

    def __init__(self, rate_hz: float, *, spin_s: float = 200e-6, max_consecutive_overruns: int = 50,
                 tolerance_s: float | None = None,
                 clock: Callable[[], int] = time.perf_counter_ns,
                 sleep: Callable[[float], None] = time.sleep, poll: Callable[[], None] | None = None,
                 block: int = 1 << 16, dodge: bool = True):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be > 0, got {rate_hz!r}")
        if spin_s < 0:
            raise ValueError(f"spin_s must be >= 0, got {spin_s!r}")
        if max_consecutive_overruns < 1:
            raise ValueError(f"max_consecutive_overruns must be >= 1, got {max_consecutive_overruns!r}")
        self.rate_hz = float(rate_hz)
        self.period_s = 1.0 / self.rate_hz
        self._period_ns = 1e9 / self.rate_hz            # float: deadlines are t0 + round(k * period)
        self._period_int = max(1, int(round(self._period_ns)))
        self.spin_s = float(spin_s)
        self._spin_ns = int(round(spin_s * 1e9))
        self.tolerance_s = 0.5 * self.period_s if tolerance_s is None else float(tolerance_s)
        if self.tolerance_s < 0:
            raise ValueError(f"tolerance_s must be >= 0, got {tolerance_s!r}")
        self._tol_ns = int(round(self.tolerance_s * 1e9))
        self.max_consecutive_overruns = int(max_consecutive_overruns)
        self._clock = clock
        self._sleep = sleep
        self._poll = poll
        # one spin iteration costs well over 10 ns; a clock that does not advance is a bug
        self._max_iter = 10_000_000 + self._spin_ns // 10
        self._block = block
        self.dodge = bool(dodge)
        self._dodge_ns = int(round(DODGE_LATE_S * 1e9))
        self._dodge_window = max(12, int(round(DODGE_WINDOW_S * self.rate_hz)))   # [ticks]
        self.timing = TickTiming()
        self._t0: int | None = None
        self._reset_counters()

    def _reset_counters(self) -> None:
        self.ticks = 0               # ticks served (wait() returned)
        self.overruns = 0            # late ticks
        self.skipped_total = 0       # deadlines passed over without a tick
        self.consecutive = 0         # current run of late ticks
        self.max_consecutive = 0     # longest run of late ticks seen
        self.phase_shifts = 0        # times the schedule moved on by half a period (dodge)
        self._forget_stalls()
        self._k_next = 0
        self._t_start = 0
        self._lateness = BlockArray(np.int64, self._block)
        self._compute = BlockArray(np.int64, self._block)

    # -- schedule ------------------------------------------------------------
    def start(self) -> None:
        """Set ``t0`` := now; the first :meth:`wait` returns at once (deadline 0)."""
        self._reset_counters()
        self._t0 = self._clock()

    def rebase(self) -> None:
        """Go on with the schedule from now: the next deadline is now, the counters are kept.

        For a loop that left the schedule for a while (a stepped HIL target takes its samples when
        the host answers, then paces again): without it the next :meth:`wait` would skip the deadlines
        of the time spent off the schedule, or wait for those it ran ahead of.
        """
        if self._t0 is None:
            self.start()
            return
        self._t0 = self._clock() - int(round(self._k_next * self._period_ns))

    @property
    def started(self) -> bool:
        return self._t0 is not None

    def deadline_ns(self, k: int) -> int:
        """Absolute clock value of deadline ``k``."""
        if self._t0 is None:
            raise RuntimeError("Pacer.deadline_ns() before start()")
        return self._t0 + int(round(k * self._period_ns))

    def _sleep_until(self, deadline: int) -> int:
        clock, spin, sleep, poll = self._clock, self._spin_ns, self._sleep, self._poll
        for _ in range(self._max_iter):
            now = clock()
            rem = deadline - now
            if rem <= 0:
                return now
            if rem > spin:
                sleep((rem - spin) * 1e-9)
            elif poll is not None:
                poll()
        raise RuntimeError("Pacer: the clock does not advance (spin loop bound reached)")

    def wait(self) -> TickTiming:
        """Block until the next deadline; return the (reused) :class:`TickTiming`.

        Raises
        ------
        OverrunStop
            after ``max_consecutive_overruns`` late ticks in a row.
        """
        if self._t0 is None:
            self.start()
        t0, P = self._t0, self._period_ns
        k = self._k_next
        due = t0 + int(round(k * P))
        now = self._clock()
        behind = now - due
        skipped = 0
        shifted = False
        if behind > self._period_int:
            # more than one period late: skip to the next deadline in the future
            n = int(behind // P) + 1
            while t0 + int(round((k + n) * P)) <= now:     # float rounding guard (runs at most twice)
                n += 1
            while n > 1 and t0 + int(round((k + n - 1) * P)) > now:
                n -= 1
            skipped = n
            k += n
            start = self._sleep_until(t0 + int(round(k * P)))
            lateness = behind
            late = True
        else:
            start = self._sleep_until(due) if behind < 0 else now
            lateness = start - due
            late = lateness > self._tol_ns
            if lateness >= self._dodge_ns and self.dodge:
                shifted = self._periodic_stall(k)
        self._k_next = k + 1
        self._t_start = start
        self.ticks += 1
        self._lateness.append(lateness)
        self._compute.append(-1)
        tm = self.timing
        tm.k, tm.lateness_s, tm.skipped, tm.late, tm.shifted = k, lateness * 1e-9, skipped, late, shifted
        if skipped:
            self.skipped_total += skipped
        if late:
            self.overruns += 1
            self.consecutive += 1
            if self.consecutive > self.max_consecutive:
                self.max_consecutive = self.consecutive
            if self.consecutive >= self.max_consecutive_overruns:
                raise OverrunStop(
                    f"pacer: {self.consecutive} consecutive late ticks at {self.rate_hz:g} Hz "
                    f"(limit {self.max_consecutive_overruns}); last tick {lateness * 1e-3:.1f} us late, "
                    f"{self.skipped_total} deadlines skipped in all: the loop cannot keep real time")
        else:
            self.consecutive = 0
        return tm

    def _forget_stalls(self) -> None:
        self._late_ks = [-(1 << 62)] * DODGE_COUNT   # the last ticks late by DODGE_LATE_S (a ring)
        self._late_i = 0

    def _periodic_stall(self, k: int) -> bool:
        """Tick ``k`` was late by a stall: DODGE_COUNT of them within the window move the schedule on (True)."""
        ks, i = self._late_ks, self._late_i
        ks[i] = k
        self._late_i = i = (i + 1) % DODGE_COUNT
        if k - ks[i] <= self._dodge_window:          # ks[i]: the oldest of the last DODGE_COUNT
            self._t0 += self._period_int // 2          # every later deadline half a period on
            self.phase_shifts += 1
            self._forget_stalls()
            return True
        return False

    def mark_done(self) -> None:
        """Record the compute time of the current tick (from :meth:`wait`'s return to now)."""
        if self.ticks:
            self._compute.set_last(self._clock() - self._t_start)

    # -- results -------------------------------------------------------------
    def lateness_ns(self) -> np.ndarray:
        """Per-tick lateness [ns] (a copy)."""
        return self._lateness.values()

    def compute_ns(self) -> np.ndarray:
        """Per-tick compute time [ns], -1 where :meth:`mark_done` was not called (a copy)."""
        return self._compute.values()

    def stats(self) -> dict:
        """Lateness and compute-time percentiles [us] and the counts (JSON-ready)."""
        lat = self.lateness_ns()
        comp = self.compute_ns()
        comp = comp[comp >= 0]
        return {
            "rate_hz": self.rate_hz,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "skipped_total": self.skipped_total,
            "max_consecutive_overruns": self.max_consecutive,
            "phase_shifts": self.phase_shifts,
            "tolerance_us": round(self.tolerance_s * 1e6, 3),
            "spin_us": round(self.spin_s * 1e6, 3),
            "lateness": summary_us(lat),
            "compute": summary_us(comp),
        }
