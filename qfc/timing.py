"""Time spent in the loop: latencies and per-stage durations in constant memory.

:class:`LatencyRecord` keeps a whole flight's durations as a 1 us histogram (quantiles at exit) and a ring of
the newest (live telemetry). :class:`StageTimes` times the stages of one tick, from the pose's decoding to the
telemetry hand-off, as the time between consecutive marks (``time.perf_counter_ns``; two clock reads and one
histogram increment per stage, a few microseconds a tick): ``qfc bench loop`` prints its table.
"""

from __future__ import annotations

import time

import numpy as np

# The stages of a tick in the order they run: the companion's wire side around the FlightStack's modules.
STAGES = ("decode", "gate", "frames", "observer", "diagnoser", "fault_estimator", "trajectory", "supervisor",
          "position", "attitude", "allocation", "monitor", "rotor_model", "encode", "telemetry")
TICK = "tick"  # the whole tick, from the start mark to the finish


class LatencyRecord:
    """Latencies of a whole flight in constant memory: a histogram of 1 us bins up to ``HISTOGRAM_S`` (longer
    ones in an overflow bin; the maximum kept exactly) for the quantiles at exit, and a ring of the last
    ``RECENT`` values for live telemetry (read from other threads: a copy, never an iteration). A list of every
    latency grew by one float per tick (28 MiB over 30 min at 500 Hz)."""

    HISTOGRAM_S = 0.1
    RECENT = 200

    def __init__(self, histogram_s: float | None = None) -> None:
        span = self.HISTOGRAM_S if histogram_s is None else histogram_s
        self.counts = np.zeros(int(round(span * 1e6)) + 1, dtype=np.int64)  # last bin: overflow
        self.n = 0
        self.max = 0.0
        self._ring = np.zeros(self.RECENT)

    def add(self, seconds: float) -> None:
        self.counts[min(max(int(seconds * 1e6), 0), len(self.counts) - 1)] += 1
        self._ring[self.n % self.RECENT] = seconds
        self.n += 1
        self.max = max(self.max, seconds)

    def __len__(self) -> int:
        return self.n

    def recent(self) -> np.ndarray:
        """The last (at most RECENT) latencies, oldest first, seconds."""
        ring, n = self._ring.copy(), self.n
        if n < self.RECENT:
            return ring[:n]
        return np.roll(ring, -(n % self.RECENT))

    def quantile(self, q: float) -> float:
        """The q-quantile in seconds, to the bin (1 us); inf if it lies in the overflow bin."""
        if self.n == 0:
            return float("nan")
        index = int(np.searchsorted(np.cumsum(self.counts), q * self.n, side="left"))
        return float("inf") if index >= len(self.counts) - 1 else (index + 0.5) * 1e-6



class StageTimes:
    """Durations of the stages of each tick (:data:`STAGES`) and of the whole tick (:data:`TICK`).

    ``start()`` opens a tick; ``mark(stage)`` closes ``stage`` (it took the time since the previous mark);
    ``finish()`` closes the tick. Marks outside a tick are ignored. Histograms of 1 us bins up to
    ``HISTOGRAM_S`` (the maximum is kept exactly)."""

    HISTOGRAM_S = 0.02

    def __init__(self) -> None:
        self.records = {name: LatencyRecord(self.HISTOGRAM_S) for name in (*STAGES, TICK)}
        self._start = 0
        self._last = 0
        self.open = False

    def start(self) -> None:
        self._start = self._last = time.perf_counter_ns()
        self.open = True

    def mark(self, stage: str) -> None:
        if self.open:
            now = time.perf_counter_ns()
            self.records[stage].add((now - self._last) * 1e-9)
            self._last = now

    def finish(self) -> None:
        if self.open:
            self.records[TICK].add((time.perf_counter_ns() - self._start) * 1e-9)
            self.open = False

    def table(self) -> dict[str, dict[str, float]]:
        """Per stage that ran: ticks, median, p99, p99.9 and max in microseconds (inf: beyond the histogram)."""
        out = {}
        for name, record in self.records.items():
            if len(record):
                out[name] = {"ticks": len(record), "median_us": record.quantile(0.5) * 1e6,
                             "p99_us": record.quantile(0.99) * 1e6, "p999_us": record.quantile(0.999) * 1e6,
                             "max_us": record.max * 1e6}
        return out
