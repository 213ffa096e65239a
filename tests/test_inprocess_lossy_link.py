"""In-process flights over a lossy motion-capture link (configs/sitl/lab.toml): qfc/sim.py and the batch flights
(qfc/studies/batch.py) fly what the two-process lockstep flight flies.

Before, both ignored Plant.pose_delivered(): on lab about 16 % of the ticks flew the held, stale pose as if it
were a fresh one. Now a frame the link does not deliver is not flown (the companion is not stepped, the plant
holds the last command, as the lockstep plant does), and every delivered pose passes the companion's pose gate as
in the companion process. Row i of a batch flight is still the single flight of seed i, bit for bit. The two-process
flight itself: tests/test_lockstep_gaps.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from qfc.sim import simulate
from qfc.studies.batch import fly_batch


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> str:
    """The hover scenario on the lab profile (take-off from the floor to 0.7 m)."""
    path = tmp_path_factory.mktemp("scenarios") / "hover_lab.toml"
    path.write_text('[scenario]\nbase = "hover"\nprofile = "lab"\n')
    return str(path)


def test_a_frame_the_link_drops_is_not_flown(lab):
    """Every companion tick is a delivered pose, stamped at its own step; a step without one holds the command of
    the step before (the plant's held command), and nothing else does."""
    ticks: list[float] = []
    delivered: list[bool] = []

    def tap(record, plant) -> None:
        delivered.append(bool(plant.pose_delivered()[0]))
        ticks.append(record.measurement.t)
        assert record.measurement.t == pytest.approx(plant.t, abs=1e-9)

    truth, _ = simulate(lab, duration=1.0, on_tick=tap)
    assert all(delivered)
    steps = np.rint(np.array(ticks) / 0.002).astype(int)
    flown = np.zeros(len(truth["t"]), dtype=bool)
    flown[steps] = True
    assert 0.05 < 1.0 - flown.mean() < 0.3  # lab: about 16 % of the frames are not delivered
    command = np.column_stack([truth[f"T_cmd{i}"] for i in range(1, 5)])
    held = np.all(command[1:] == command[:-1], axis=1)
    assert np.all(held[~flown[1:]])  # not flown: the command of the step before
    unsaturated = np.all((command[1:] > 0.0) & (command[1:] < 10.0), axis=1)
    assert not np.any(held & flown[1:] & unsaturated)  # flown: a new command


def test_row_i_of_a_lab_batch_is_the_flight_of_seed_i(lab):
    """Seeds 1, 2, 5 of the lab hover, each with its own link (drops, jitter, outliers): bit for bit the single
    in-process flight of that seed, and the vehicles' links really differ."""
    seeds = [1, 2, 5]
    batch = fly_batch(lab, seeds, duration=1.0)
    for i, seed in enumerate(seeds):
        single, _ = simulate(lab, duration=1.0, seed=seed)
        mine = batch.vehicle(i)
        for name, column in single.items():
            assert np.array_equal(mine[name], column), (seed, name)
    commands = batch.truth["T_cmd1"]
    assert not np.array_equal(commands[:, 0] == np.roll(commands[:, 0], 1),
                              commands[:, 1] == np.roll(commands[:, 1], 1))


def test_a_lab_batch_s_on_tick_gets_every_vehicle_s_newest_tick(lab):
    """Over a lossy link the vehicles of a batch tick at their own steps: on_tick gets one N-vehicle record per
    step at which any ticked, the rows of a vehicle without a pose that step being those of its last tick."""
    calls: list[tuple[float, np.ndarray, np.ndarray, np.ndarray]] = []

    def tap(record, plant) -> None:
        assert record.rotors.thrust.shape == (2, 4) and record.measurement.t == pytest.approx(plant.t)
        calls.append((plant.t, plant.pose_delivered().copy(), record.measurement.position.copy(),
                       record.rotors.thrust.copy()))

    fly_batch(lab, [1, 2], duration=0.4, keep_truth=False, on_tick=tap)
    assert len(calls) > 150
    for (_, _, p0, f0), (_, delivered, p1, f1) in zip(calls, calls[1:], strict=False):
        for i in np.flatnonzero(~delivered):
            assert np.array_equal(p1[i], p0[i]) and np.array_equal(f1[i], f0[i])
    assert any(not d.all() for _, d, _, _ in calls)
