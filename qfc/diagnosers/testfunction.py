"""The test function and the persistence rule of Ch. 3.8.

Test function (moving average over the trailing window DeltaT, Ch. 3.8 after [45]):

    mu(chi_n)(t) = (1/DeltaT) int_{t-DeltaT}^{t} chi_n(tau) dtau

on samples: the mean of the last ``window`` samples (of the samples so far while fewer have arrived).
Persistence: an output (the detection flag, an alarm A_i) changes only after the condition that asks for
the change has held for ``samples`` consecutive samples (100 samples = 0.2 s in the thesis).
Trend: how much the filtered residuals moved over a short horizon, for the isolation test.
"""

from __future__ import annotations

import numpy as np


class MovingAverage:
    """Mean over the last ``window`` samples, per vehicle and channel: state is a ring buffer (window, N, m)
    (sample-major, so that a step writes one contiguous block whatever N)."""

    def __init__(self, n_vehicles: int, channels: int, window: int):
        if window < 1:
            raise ValueError(f"window must be >= 1 sample, got {window}")
        self.window = window
        self.buffer = np.zeros((window, n_vehicles, channels))
        self.total = np.zeros((n_vehicles, channels))
        self.count = 0  # samples received so far
        self.value = np.zeros((n_vehicles, channels))

    @property
    def full(self) -> bool:
        return self.count >= self.window

    def step(self, x: np.ndarray) -> np.ndarray:
        i = self.count % self.window
        self.total += x - self.buffer[i]
        self.buffer[i] = x
        self.count += 1
        if i == self.window - 1:  # once per window: exact sum, so rounding errors do not accumulate
            self.total = self.buffer.sum(axis=0)
        self.value = self.total / min(self.count, self.window)
        return self.value


class Persistence:
    """Boolean outputs that follow their condition only after it has held ``samples`` samples in a row."""

    def __init__(self, n_vehicles: int, channels: int, samples: int):
        if samples < 1:
            raise ValueError(f"persistence must be >= 1 sample, got {samples}")
        self.samples = samples
        self.output = np.zeros((n_vehicles, channels), dtype=bool)
        self.count = np.zeros((n_vehicles, channels), dtype=np.int64)

    def step(self, condition: np.ndarray) -> np.ndarray:
        asks = condition != self.output
        self.count = np.where(asks, self.count + 1, 0)
        flip = self.count >= self.samples
        self.output = np.where(flip, condition, self.output)
        self.count[flip] = 0
        return self.output


class Trend:
    """Change of a signal over the last ``samples`` samples, x(t) - x(t - samples dt), per vehicle and channel.

    The isolation test reads it as where each filtered residual is heading (qfc.diagnosers.isolation.
    rho_lambda_worst_case). Until ``samples`` samples have arrived it is the change since the first one.
    """

    def __init__(self, n_vehicles: int, channels: int, samples: int):
        if samples < 1:
            raise ValueError(f"trend horizon must be >= 1 sample, got {samples}")
        self.samples = samples
        self.buffer = np.zeros((samples, n_vehicles, channels))  # sample-major, as MovingAverage's
        self.count = 0

    def step(self, x: np.ndarray) -> np.ndarray:
        i = self.count % self.samples
        if self.count == 0:
            self.buffer[:] = x[None, :, :]
        change = x - self.buffer[i]
        self.buffer[i] = x
        self.count += 1
        return change
