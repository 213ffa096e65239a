"""The RMS index (21) over a window of time, also where samples are missing."""

from __future__ import annotations

import numpy as np

from qfc.metrics import rms_index, windows


def test_uniform_sampling_gives_the_last_window_over_dt_samples() -> None:
    dt, window = 0.002, 2.0
    t = 5.0 + dt * np.arange(20_000)
    e = np.random.default_rng(3).normal(size=t.size)
    n = int(round(window / dt))
    index = rms_index(t, e, window)
    for k in (0, 10, n - 1, n, n + 1, 12_345, t.size - 1):
        lo = max(0, k - n + 1)
        assert np.isclose(index[k], np.sqrt(np.mean(e[lo:k + 1] ** 2)), rtol=1e-12)


def test_missing_samples_keep_the_window_in_seconds() -> None:
    """A lossy link drops 30 % of the samples: the index 1 s after a step from 1 to 2 reads 2 (a window of
    500 samples would reach 1.4 s back, into the ones)."""
    rng = np.random.default_rng(4)
    t = np.arange(0.0, 20.0, 0.002)
    t = t[rng.random(t.size) > 0.3]
    e = np.where(t > 10.0, 2.0, 1.0)
    index = rms_index(t, e, 1.0)
    assert index[np.searchsorted(t, 11.0)] == 2.0
    assert np.isclose(index[np.searchsorted(t, 10.5)], np.sqrt(0.5 * 1.0 + 0.5 * 4.0), atol=0.05)


def test_windows_of_a_flag() -> None:
    t = np.arange(10.0)
    flag = np.array([0, 1, 1, 0, 0, 1, 0, 0, 1, 1], dtype=bool)
    assert windows(t, flag) == [(1.0, 3.0), (5.0, 6.0), (8.0, None)]
