"""Command shaping on the target: the demand the drive gets for each period.

What docs/hil-protocol.md (sections 1, 7.3 and 8.3) asks of the demand, and
nothing else: no packets, no clock, no rig.

* :class:`Shaper` - the newest command of the period, the projection of a
  late or missing command (within the ``extrapolate_s`` horizon): the
  parabola through three commands ``S`` samples apart when the history holds
  them, else the slope of the last two; the reach that bounds a projected demand and a
  command late beyond the horizon, the clip to the position limits and the
  demand-rate check (:meth:`Shaper.limit`, which raises :class:`DemandFault`).
* :class:`Ramp` - the linear ramp from the current demand to the hold
  position (DISABLE, BYE, trips), never faster than the demand-rate limit;
  :func:`ramp_samples` its length from its time.

Demands are plain lists of floats [m], one per interface DOF (cheaper than
numpy arrays at this size); samples are the target's sample numbers.
"""
from __future__ import annotations

import math

from rig.driver import Status
from rig.hil.protocol import Trip, projection_spacing

__all__ = ["Shaper", "Ramp", "DemandFault", "ramp_samples"]

_INF = math.inf
#: a projected demand (R4), and a command late beyond the horizon, moves at most this share of the
#: demand-rate limit per sample from the demand applied: the projection of a step (the host's command
#: jumped, then a late or missing one) must not trip the target on a demand the host never sent, nor must
#: a command for a sample the projection has long passed (a host that stalled between a measurement and
#: its answer: stepping back to it is a step the host never asked for)
PROJECTION_RATE_SHARE = 0.5


class DemandFault(Exception):
    """A demand the target must not apply: the trip it causes.

    Attributes
    ----------
    trip : :class:`rig.hil.protocol.Trip` (``FAULT`` or ``DEMAND_RATE``).
    flags : the :class:`rig.driver.Status` flags the trip latches.
    reason : one line for the host (the STATUS ``reason``).
    """

    def __init__(self, trip: Trip, flags: int, reason: str):
        super().__init__(reason)
        self.trip, self.flags, self.reason = trip, flags, reason


class Shaper:
    """Which demand a period gets from the host's commands.

    Parameters
    ----------
    dt : the target's period [s].
    position_min, position_max : a demand outside is clipped to them [m].
    demand_rate_max : largest |demand step| / dt [m/s]; beyond it :meth:`limit` raises.
    extrapolate_s : horizon of the projection [s] (0: never project); it is
        taken in whole samples, ``H = floor(extrapolate_s / dt)``; the quadratic
        projection's spacing is ``S = projection_spacing(H)``.

    Use: :meth:`offer` each valid command as it is read (the last one read
    before a sample wins), :meth:`select` once per sample to take it,
    :meth:`limit` on what :meth:`select` returns, :meth:`reset` on ENABLE.
    """

    __slots__ = ("dt", "position_min", "position_max", "demand_rate_max", "horizon", "spacing", "_keep",
                 "_max_step", "_reach", "pending", "projected", "stale", "_sample", "_enable", "_demand", "_hist")

    def __init__(self, dt: float, position_min: float, position_max: float, demand_rate_max: float,
                 extrapolate_s: float = 0.0):
        if not (math.isfinite(extrapolate_s) and extrapolate_s >= 0.0):
            raise ValueError(f"extrapolate_s must be >= 0 s, got {extrapolate_s!r}")
        self.dt = float(dt)
        self.position_min, self.position_max = float(position_min), float(position_max)
        self.demand_rate_max = float(demand_rate_max)
        self.horizon = int(math.floor(extrapolate_s / self.dt + 1e-9))   # [samples]
        self.spacing = projection_spacing(self.horizon)                    # S [samples]
        self._keep = 2 * self.spacing + 1                                  # commands the history holds
        self._max_step = self.demand_rate_max * self.dt * (1 + 1e-9)     # [m] per sample
        self._reach = PROJECTION_RATE_SHARE * self.demand_rate_max * self.dt  # [m] per projected sample
        self.reset()

    def reset(self) -> None:
        """Forget every command (ENABLE): the next one is applied as it is, projection needs a second."""
        self.pending = False         # a command was offered since the last select()
        self.projected = False       # what the last select() returned is a projection
        self.stale = False           # ... or a command late beyond the horizon
        self._sample = -1
        self._enable = True
        self._demand: list = []
        self._hist: list = []        # [(sample answered, demand)] of the last 2 S + 1 commands taken

    def offer(self, sample: int, demand: list, enable: bool) -> bool:
        """A valid command was read: it answers ``sample``; ``enable`` is its ENABLE flag.

        Returns whether it is a new command for the demand. One with the ENABLE flag that answers
        no newer sample than the last command taken (a host repeating its last command while it
        has no new measurement) is not: the period goes on as one without a new command (projected
        or held), so a repeat never sets the demand back along the trajectory.
        """
        h = self._hist
        if enable and h and sample <= h[-1][0]:
            return False
        self.pending = True
        self._sample = sample
        self._enable = enable
        self._demand = demand
        return True

    def select(self, answering: int) -> list | None:
        """Take the newest command; the raw demand for the coming period, or None to hold.

        Parameters
        ----------
        answering : the sample the command due now answers (the sample just sent, minus one).

        Returns
        -------
        The newest command's demand when it answers ``answering`` or later (on
        time), its projection (:meth:`_project`) when it answers an older
        sample by at most the horizon (:attr:`projected`), the newest command as it is when it came
        late beyond the horizon (:attr:`stale` when the periods before it may
        have been projected: :meth:`limit` then takes it within the reach),
        else None (no new command: hold the demand). A command without the
        ENABLE flag clears the history and holds.
        """
        new, self.pending = self.pending, False
        self.projected = self.stale = False
        h = self._hist
        projecting = len(h) >= 2 and self.horizon > 0   # the periods before this one could be projected
        if new:
            if not self._enable:
                h.clear()
                return None
            h.append((self._sample, self._demand))
            if len(h) > self._keep:
                del h[0]
        elif not h:
            return None
        j1, d1 = h[-1]
        ahead = answering - j1
        if len(h) >= 2 and 0 < ahead <= self.horizon:
            self.projected = True
            return self._project(answering)
        if not new:
            return None
        self.stale = projecting and ahead > self.horizon
        return d1

    def _project(self, x: int) -> list:
        """The history's projection to the sample ``x`` (R4): the demand of a command answering ``x``.

        With ``2 S + 1`` commands answering consecutive samples (no gap since ENABLE or the last
        miss), the parabola through the newest (``j2``) and those answering ``j2 - S`` and
        ``j2 - 2 S``, in Newton's form; else the line through the last two. A harmonic demand has
        curvature: at 30 Hz and 10 kHz (S = 10) the line's worst error is 12 % of the amplitude
        2.5 ms ahead and 45 % 5 ms ahead (at a crest), the parabola's 4 % and 23 % (at a zero
        crossing).
        """
        h = self._hist
        j2, d2 = h[-1]
        if len(h) == self._keep and j2 - h[0][0] == self._keep - 1:
            s = self.spacing
            j0, d0 = h[0]
            j1, d1 = h[s]
            a = (x - j2) / s                          # ahead of j2, in spacings
            b = a * (x - j1) / (2 * s)
            return [z + (z - y) * a + ((z - y) - (y - w)) * b for w, y, z in zip(d0, d1, d2)]
        j1, d1 = h[-2]
        r = (x - j2) / (j2 - j1)
        return [b + (b - a) * r for a, b in zip(d1, d2)]

    def limit(self, demand: list, current: list) -> tuple[list, bool]:
        """``demand`` clipped to the position limits, checked against the rate limit.

        Parameters
        ----------
        demand : the raw demand [m]; a projection (:attr:`projected`) or a command late beyond the
            horizon (:attr:`stale`) is first brought within :data:`PROJECTION_RATE_SHARE` of the rate
            limit's step from ``current``.
        current : the demand applied over the period now ending [m].

        Returns
        -------
        (demand, saturated): the demand to apply [m], and whether any DOF was clipped.

        Raises
        ------
        DemandFault
            a non-finite demand (``Trip.FAULT``), or a step from ``current``
            beyond ``demand_rate_max * dt`` (``Trip.DEMAND_RATE``, checked
            after the clip). The first offending DOF is named.
        """
        lo, hi, max_step = self.position_min, self.position_max, self._max_step
        out = []
        sat = False
        reach = self._reach if self.projected or self.stale else _INF
        for i, x in enumerate(demand):
            if x != x or x == _INF or x == -_INF:
                raise DemandFault(Trip.FAULT, int(Status.FAULT), f"non-finite position demand {x} (DOF {i})")
            if reach != _INF:
                c = current[i]
                x = c - reach if x < c - reach else c + reach if x > c + reach else x
            if x < lo or x > hi:
                x = lo if x < lo else hi
                sat = True
            if abs(x - current[i]) > max_step:
                raise DemandFault(Trip.DEMAND_RATE, int(Status.VELOCITY_LIMIT),
                                  f"demand rate {abs(x - current[i]) / self.dt:.4g} m/s > "
                                  f"{self.demand_rate_max:g} m/s")
            out.append(x)
        return out, sat


def ramp_samples(ramp_ns: int, dt_ns: int) -> int:
    """Length of a ramp of ``ramp_ns`` [ns] at the period ``dt_ns`` [ns]: ``round(ramp_ns / dt_ns)``, at least 1."""
    return max(1, int(round(ramp_ns / dt_ns)))


class Ramp:
    """A linear ramp of the demand from ``start`` to ``hold`` [m], from sample ``k0`` on.

    The ramp takes ``n`` periods: the demand chosen at sample ``k0 + i`` (for the
    period ``[t_k0+i, t_k0+i+1)``) is ``start + (hold - start) (i + 1) / n`` for
    ``i = 0 .. n - 1``, so the hold position is applied over the period that ends
    at sample :attr:`end` ``= k0 + n``, the first sample taken with the drive
    about to go off (docs/hil-protocol.md section 7.3). ``n`` is the larger of
    ``n_min`` and the number of steps that keeps every step within ``max_step``
    [m] (the demand-rate limit times the period): a ramp is never faster than
    the target would let the host move the demand.

    ``start`` may be None while the demand it starts from is not known yet
    (ENABLE and DISABLE read in the same period: it is the measured position of
    the next sample); :meth:`begin` sets it, and ``n`` with it.

    Parameters
    ----------
    start : the demand applied when the ramp begins [m], one per DOF, or None.
    hold : the hold position [m], one per DOF.
    k0 : the first sample whose MEASUREMENT shows RAMPING.
    n_min : the ramp's length from its time [samples], at least 1.
    max_step : the largest change of the demand per period [m] (inf: no rate limit).
    """

    __slots__ = ("start", "hold", "k0", "n_min", "max_step", "n")

    def __init__(self, start: list | None, hold: list, k0: int, n_min: int, max_step: float = _INF):
        self.hold, self.k0, self.n_min, self.max_step = hold, k0, max(1, int(n_min)), float(max_step)
        self.start = None
        self.n = self.n_min
        if start is not None:
            self.begin(start)

    def begin(self, start: list) -> None:
        """Set the demand the ramp starts from [m], and the ramp's length with it."""
        self.start = list(start)
        n = self.n_min
        if self.max_step < _INF:
            dist = max((abs(h - f) for f, h in zip(self.start, self.hold)), default=0.0)
            n = max(n, int(math.ceil(dist / self.max_step - 1e-9)))
        self.n = n

    @property
    def end(self) -> int:
        """The first sample after the ramp: the drive goes off there (its MEASUREMENT shows the end state)."""
        return self.k0 + self.n

    def at(self, k: int) -> list:
        """The demand chosen at sample ``k`` for the period ``[t_k, t_k+1)`` [m].

        Step ``k - k0 + 1`` of ``n`` (before ``k0``: the start; from ``end - 1`` on: the hold position).
        """
        a = (k - self.k0 + 1) / self.n
        a = 0.0 if a < 0.0 else (1.0 if a > 1.0 else a)
        return [f + (h - f) * a for f, h in zip(self.start, self.hold)]
