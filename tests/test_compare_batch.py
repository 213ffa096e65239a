"""`qfc report compare` on the batch engine (issue 13): the trials of one controller on one vehicle fly as one batch
flight (qfc.studies.compare.fly_trials), and trial i is the single flight of seed i (fly_trial) bit for bit: the
RMS index, the logged series and the per-vehicle saturation and non-finite counts; over a lossy link (the lab
profile: one stack per vehicle) as well."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.studies.compare import fly_trial, fly_trials, load_spec


@pytest.mark.parametrize("profile, draw", [(None, None), ("lab", 2)])
def test_batch_trials_are_the_single_flights(profile, draw):
    spec = load_spec()
    entry = spec.controllers[0]
    seeds = [1, 2, 4]
    batch = fly_trials((spec.scenario, entry, seeds, 1.5, spec.window, profile, draw))
    assert [tr.seed for tr in batch] == seeds and all(tr.draw == draw for tr in batch)
    for seed, tr in zip(seeds, batch, strict=True):
        single = fly_trial((spec.scenario, entry, seed, 1.5, spec.window, profile, draw))
        for axis, index in single.index.items():
            assert np.array_equal(tr.index[axis], index, equal_nan=True), (seed, axis)
        for name in ("t", "position", "reference", "psi", "tilt", "thrust"):
            assert np.array_equal(getattr(tr, name), getattr(single, name), equal_nan=True), (seed, name)
        assert (tr.saturated, tr.nonfinite, tr.floor) == (single.saturated, single.nonfinite, single.floor)
    assert np.abs(batch[0].position - batch[1].position).max() > 1e-5  # the seeds really differ
