"""Integration: the real plant (`qfc sitl`) and companion (`qfc fly`) processes over UDP loopback in lockstep,
judged on the plant's ground-truth log with the RMS index (21) (qfc/metrics.py), from t = 5 s on.

Flights are shorter than the 60 s of the acceptance runs (tools/bench_skeleton.py) to keep the suite fast;
the bounds are the acceptance's: ideal helix <= 5 mm per axis; realistic with gusts <= 5 cm x, y and <= 2 cm z.
"""

from __future__ import annotations

import numpy as np
import pytest

from qfc.loop import build_stack
from qfc.metrics import index_table, tracking_errors
from tests.support import counters, last_line

DROPS = ("malformed", "unexpected_sender", "nonfinite", "time_backwards", "out_of_range")


def rms_after_5s(truth: dict[str, np.ndarray], scenario: str) -> dict[str, float]:
    stack, _ = build_stack(scenario, None, None)
    table = index_table(truth["t"], tracking_errors(truth, stack.trajectory), t0=5.0)
    return {axis: row["rms"] for axis, row in table.items()}


def assert_clean_flight(plant, fly) -> None:
    """Nothing dropped on either side, no NaN output replaced."""
    p = counters(last_line(plant.output, "wire:"))
    f = counters(last_line(fly.output, "[fly] wire:"))
    for key in DROPS:
        assert p[key] == 0 and f[key] == 0, (key, plant.output, fly.output)
    # At most the companion's late hello and its disarm on the way out, which the plant does not step on.
    assert p["stale_answers"] <= 2
    assert counters(last_line(fly.output, "nonfinite_outputs="))["nonfinite_outputs"] == 0


def test_hover_takes_off_from_the_floor(flights):
    truth, plant, fly, _ = flights.fly("hover", 12.0)
    assert_clean_flight(plant, fly)
    assert len(truth["t"]) == 6000 and truth["t"][-1] == pytest.approx(12.0 - 0.002)
    assert truth["on_ground"][0] == 1.0 and truth["z"][0] == 0.0
    assert truth["on_ground"][truth["t"] > 5.0].max() == 0.0
    rms = rms_after_5s(truth, "hover")
    assert rms["x"] <= 0.05 and rms["y"] <= 0.05 and rms["z"] <= 0.02, rms
    assert abs(truth["z"][-1] - 0.7) < 0.02
    for i in range(1, 5):
        T = truth[f"T_cmd{i}"]
        assert np.all(np.isfinite(T)) and np.all((T >= 0) & (T <= 10.0))


def test_helix47_ideal_within_5mm_per_axis(flights):
    truth, plant, fly, _ = flights.fly("helix47_ideal", 15.0)
    assert_clean_flight(plant, fly)
    rms = rms_after_5s(truth, "helix47_ideal")
    for axis in ("x", "y", "z"):
        assert rms[axis] <= 0.005, rms
    assert np.all(truth["d_x"] == 0.0)  # the ideal profile: no disturbance


def test_helix47_realistic_with_gusts_within_table5_bounds(flights):
    truth, plant, fly, _ = flights.fly("helix47_gusts", 20.0)
    assert_clean_flight(plant, fly)
    # The lab fan blew: a disturbance force along the +x +y diagonal.
    assert truth["d_x"].mean() > 0.01 and truth["d_y"].mean() > 0.01
    rms = rms_after_5s(truth, "helix47_gusts")
    assert rms["x"] <= 0.05 and rms["y"] <= 0.05 and rms["z"] <= 0.02, rms
    # The helix was really flown: the reference went round and climbed.
    assert np.ptp(truth["x"]) > 0.3 and truth["z"].max() > 0.75  # z_d -> 0.63 + 0.25 - 0.1


def test_same_seed_gives_the_same_truth_log(flights):
    first, *_, log1 = flights.fly("helix47_gusts", 20.0)
    again, *_, log2 = flights.fly("helix47_gusts", 20.0, tag="-again")
    assert log1 != log2
    assert log1.read_bytes() == log2.read_bytes()
    other, *_ = flights.fly("helix47_gusts", 4.0, seed=2)
    n = len(other["t"])
    assert not np.array_equal(other["d_x"], first["d_x"][:n])  # another seed, other gusts
    assert not np.array_equal(other["x"], first["x"][:n])
