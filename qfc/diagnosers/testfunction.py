"""The test function and the persistence rule of Ch. 3.8.

Test function (moving average over the trailing window DeltaT, Ch. 3.8 after [45]):

    mu(chi_n)(t) = (1/DeltaT) int_{t-DeltaT}^{t} chi_n(tau) dtau

on samples: the mean of the last ``window`` samples (of the samples so far while fewer have arrived).
Persistence: an output (the detection flag, an alarm A_i) changes only after the condition that asks for
the change has held for ``samples`` consecutive samples (100 samples = 0.2 s in the thesis).
"""

from __future__ import annotations

import numpy as np


class MovingAverage:
    """Mean over the last ``window`` samples, per vehicle and channel: state is a ring buffer (N, window, m)."""

    def __init__(self, n_vehicles: int, channels: int, window: int):
        if window < 1:
            raise ValueError(f"window must be >= 1 sample, got {window}")
        self.window = window
        self.buffer = np.zeros((n_vehicles, window, channels))
        self.total = np.zeros((n_vehicles, channels))
        self.count = 0  # samples received so far
        self.value = np.zeros((n_vehicles, channels))

    @property
    def full(self) -> bool:
        return self.count >= self.window

    def step(self, x: np.ndarray) -> np.ndarray:
        i = self.count % self.window
        self.total += x - self.buffer[:, i]
        self.buffer[:, i] = x
        self.count += 1
        if i == self.window - 1:  # once per window: exact sum, so rounding errors do not accumulate
            self.total = self.buffer.sum(axis=1)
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


class AlarmLatch:
    """Persistence for the alarms A_i with two kinds of evidence (Ch. 3.8 and Remark 1).

    An alarm switches on when its condition has held ``primary`` samples in a row with a primary reason
    (Algorithm 1/2 lines 1 and 5: a residual's own sign), or ``secondary`` samples in a row with any reason
    (also rho and lambda, lines 2, 6, 9, which combine channels whose observers converge at different speeds
    after a fault step, so they can be wrong for about the window plus the convergence time); it switches off
    when the condition has been false ``off`` samples in a row, so a secondary reason keeps a raised alarm up
    while a residual changes sign.
    """

    def __init__(self, n_vehicles: int, channels: int, primary: int, secondary: int, off: int):
        if min(primary, secondary, off) < 1:
            raise ValueError("persistence must be >= 1 sample")
        self.primary, self.secondary, self.off = primary, secondary, off
        self.output = np.zeros((n_vehicles, channels), dtype=bool)
        self.run_primary = np.zeros((n_vehicles, channels), dtype=np.int64)
        self.run_any = np.zeros((n_vehicles, channels), dtype=np.int64)
        self.run_false = np.zeros((n_vehicles, channels), dtype=np.int64)

    def step(self, primary: np.ndarray, any_reason: np.ndarray) -> np.ndarray:
        any_reason = any_reason | primary
        self.run_primary = np.where(primary, self.run_primary + 1, 0)
        self.run_any = np.where(any_reason, self.run_any + 1, 0)
        self.run_false = np.where(any_reason, 0, self.run_false + 1)
        on = (self.run_primary >= self.primary) | (self.run_any >= self.secondary)
        self.output = np.where(self.output, self.run_false < self.off, on)
        return self.output
