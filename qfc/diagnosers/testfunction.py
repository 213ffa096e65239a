"""The test function and the persistence rule of Ch. 3.8.

Test function (moving average over the trailing window DeltaT, Ch. 3.8 after [45]):

    mu(chi_n)(t) = (1/DeltaT) int_{t-DeltaT}^{t} chi_n(tau) dtau

on samples: the mean of the last ``window`` samples (of the samples so far while fewer have arrived).
Persistence: an output (the detection flag, an alarm A_i) changes only after the condition that asks for
the change has held for ``samples`` consecutive samples (100 samples = 0.2 s in the thesis); a sample after a gap
in the poses counts the periods of the gap (the condition is taken to have held over it), so the rule keeps its
0.2 s where the link drops frames.
Trend: how much the filtered residuals moved over a short horizon, for the isolation test.

Each class keeps its state in arrays and steps it with a compiled kernel (qfc.jit), which the diagnoser's own
kernel (qfc.diagnosers.fd) calls too: one implementation for both. A step updates the state in place: callers
that keep an output across steps copy it.
"""

from __future__ import annotations

import numpy as np

from qfc.jit import kernel


class MovingAverage:
    """Mean over the last ``window`` samples, per vehicle and channel: state is a ring buffer (window, N, m)
    (sample-major, so that a step writes one contiguous block whatever N)."""

    def __init__(self, n_vehicles: int, channels: int, window: int):
        if window < 1:
            raise ValueError(f"window must be >= 1 sample, got {window}")
        self.window = window
        self.buffer = np.zeros((window, n_vehicles, channels))
        self.total = np.zeros((n_vehicles, channels))
        self.samples = np.zeros(1, dtype=np.int64)  # samples received so far (an array: the kernels update it)
        self.value = np.zeros((n_vehicles, channels))

    @property
    def count(self) -> int:
        return int(self.samples[0])

    @property
    def full(self) -> bool:
        return self.count >= self.window

    def step(self, x: np.ndarray) -> np.ndarray:
        average_step(np.ascontiguousarray(x, dtype=float), self.buffer, self.total, self.samples, self.value)
        return self.value


@kernel
def average_step(x, buffer, total, samples, value):  # pragma: no cover - compiled
    """One sample ``x`` (N, m) into the ring ``buffer`` (window, N, m): running ``total``, ``value`` = the mean
    of the last min(samples, window) samples. Once per window the total is summed again from the buffer, so that
    rounding errors do not accumulate."""
    window = buffer.shape[0]
    i = samples[0] % window
    for v in range(x.shape[0]):
        for c in range(x.shape[1]):
            total[v, c] += x[v, c] - buffer[i, v, c]
            buffer[i, v, c] = x[v, c]
    samples[0] += 1
    if i == window - 1:
        for v in range(x.shape[0]):
            for c in range(x.shape[1]):
                s = buffer[0, v, c]
                for k in range(1, window):
                    s += buffer[k, v, c]
                total[v, c] = s
    n = min(samples[0], window)
    for v in range(x.shape[0]):
        for c in range(x.shape[1]):
            value[v, c] = total[v, c] / n


class Persistence:
    """Boolean outputs that follow their condition only after it has held ``samples`` samples in a row."""

    def __init__(self, n_vehicles: int, channels: int, samples: int):
        if samples < 1:
            raise ValueError(f"persistence must be >= 1 sample, got {samples}")
        self.samples = samples
        self.output = np.zeros((n_vehicles, channels), dtype=np.bool_)
        self.count = np.zeros((n_vehicles, channels), dtype=np.int64)

    def step(self, condition: np.ndarray, periods: int = 1) -> np.ndarray:
        """One sample; ``periods``: the nominal sample periods it stands for (a sample after a gap in the poses
        counts the gap, so that ``samples`` keeps meaning a time, 100 samples = 0.2 s, on a lossy link)."""
        persistence_step(np.ascontiguousarray(condition, dtype=np.bool_), self.samples, self.output, self.count,
                         int(periods))
        return self.output


@kernel
def persistence_step(condition, samples, output, count, periods):  # pragma: no cover - compiled
    """``output`` follows ``condition`` (both (N, m) bool) once they have differed ``samples`` sample periods in
    a row; ``count`` the periods they have differed; this sample stands for ``periods`` periods (1 without a
    gap before it)."""
    for v in range(condition.shape[0]):
        for c in range(condition.shape[1]):
            if condition[v, c] != output[v, c]:
                count[v, c] += periods
                if count[v, c] >= samples:
                    output[v, c] = condition[v, c]
                    count[v, c] = 0
            else:
                count[v, c] = 0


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
        self.received = np.zeros(1, dtype=np.int64)  # samples so far (an array: the kernels update it)
        self.change = np.zeros((n_vehicles, channels))

    @property
    def count(self) -> int:
        return int(self.received[0])

    def step(self, x: np.ndarray) -> np.ndarray:
        trend_step(np.ascontiguousarray(x, dtype=float), self.buffer, self.received, self.change)
        return self.change


@kernel
def trend_step(x, buffer, received, change):  # pragma: no cover - compiled
    """``change`` = x - the sample ``buffer.shape[0]`` samples ago (the first sample until then)."""
    horizon = buffer.shape[0]
    i = received[0] % horizon
    for v in range(x.shape[0]):
        for c in range(x.shape[1]):
            if received[0] == 0:
                for k in range(horizon):
                    buffer[k, v, c] = x[v, c]
            change[v, c] = x[v, c] - buffer[i, v, c]
            buffer[i, v, c] = x[v, c]
    received[0] += 1
