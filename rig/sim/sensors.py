"""Sensor models of the physical side: offset, finite bandwidth, sample delay, noise, quantization.

Each model is ideal when its parameters are left at their defaults (zero),
and seeded: two runs with the same seed give the same noise. The order of
the chain is physical: the true value passes the sensor's bandwidth (first
order low pass, exact discretization), gets the offset, is delayed by whole
samples (the transport of the digital value), gets white Gaussian noise and
is quantized to the resolution of the converter.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

from testconfig.schema import SensorParams   # the parameter record; its ranges are written there once

__all__ = ["SensorParams", "SensorModel", "NOISE_BLOCK"]

#: a sensor draws its noise this many samples at a time. The stream is the same whatever the block
#: (numpy's Generator draws variate after variate), so this only sets when the draw is paid: 4096 at
#: once cost 100-120 us on this VM, a whole 10 kHz period and a late sample every 0.4 s on the
#: HIL target; 256 cost 5-9 us.
NOISE_BLOCK = 256


class SensorModel:
    """One sensor channel sampled every ``dt`` seconds.

    Parameters
    ----------
    params : SensorParams
    dt : float
        Sampling period [s].
    rng : numpy.random.Generator
        Source of the noise (seeded by the caller).
    """

    def __init__(self, params: SensorParams, dt: float, rng: np.random.Generator):
        if not dt > 0:
            raise ValueError(f"dt: must be > 0, got {dt!r}")
        self.params, self.dt, self.rng = params, dt, rng
        self.ideal = params.ideal
        self._alpha = (1.0 - math.exp(-2 * math.pi * params.bandwidth_hz * dt)
                       if params.bandwidth_hz > 0 else 1.0)
        self.delay_steps = int(round(params.delay_s / dt))
        self._noise_block = NOISE_BLOCK
        self.reset()

    def reset(self, value: float = 0.0) -> None:
        """Forget the history; the filter and the delay line start at ``value``."""
        self._y = value
        self._line = [value + self.params.offset] * (self.delay_steps + 1)
        self._head = 0
        self._noise = np.empty(0)
        self._ni = 0

    def set_delay(self, delay_s: float) -> None:
        """Change the transport delay during a run (scenario events)."""
        last = self._line[(self._head - 1) % len(self._line)] if self._line else 0.0
        self.params = dataclasses.replace(self.params, delay_s=delay_s)
        self.delay_steps = int(round(delay_s / self.dt))
        self._line = [last] * (self.delay_steps + 1)
        self._head = 0
        self.ideal = self.params.ideal

    def sample(self, true_value: float) -> float:
        """Return the reading for the true value at this sample."""
        if self.ideal:
            return true_value
        p = self.params
        self._y += self._alpha * (true_value - self._y)
        line = self._line
        line[self._head] = self._y + p.offset
        self._head = (self._head + 1) % len(line)
        v = line[self._head]           # the oldest entry: delay_steps samples ago
        if p.noise_std > 0:
            if self._ni >= self._noise.size:
                self._noise = self.rng.standard_normal(self._noise_block) * p.noise_std
                self._ni = 0
            v += self._noise[self._ni]
            self._ni += 1
        if p.resolution > 0:
            v = round(v / p.resolution) * p.resolution
        return v
