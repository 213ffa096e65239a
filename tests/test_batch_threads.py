"""Batch flights in threads (qfc/studies/batch.py, ``threads``): the batch flown in parts of consecutive seeds,
each part its own plant and stack in its own thread, gives the one-part flight's rows bit for bit (every kernel's
numbers for one vehicle do not depend on the others in its batch)."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.studies.batch import fly_batch, fly_batch_processes


@pytest.mark.parametrize("threads", [2, 3])
def test_a_batch_in_threads_is_the_one_part_batch_bit_for_bit(threads):
    seeds = [1, 2, 5, 8, 13]  # 5 vehicles: parts of 2 and 3 (threads 2), 2, 1 and 2 (threads 3)
    whole = fly_batch("helix47_gusts", seeds, duration=1.0)
    parts = fly_batch("helix47_gusts", seeds, duration=1.0, threads=threads)
    assert len(parts.parts) == threads and [s for f in parts.parts for s in f.seeds] == seeds
    assert parts.steps == whole.steps and parts.cpu_s > 0 and parts.wall_s > 0
    for name, column in whole.truth.items():
        assert parts.truth[name].shape == column.shape
        assert np.array_equal(parts.truth[name], column, equal_nan=True), name
    assert np.abs(whole.truth["x"][:, 0] - whole.truth["x"][:, 1]).max() > 1e-5  # the vehicles differ


def test_a_batch_in_processes_is_the_one_part_batch_bit_for_bit():
    seeds = [1, 2, 5, 8, 13]
    whole = fly_batch("helix47_gusts", seeds, duration=1.0)
    parts = fly_batch_processes("helix47_gusts", seeds, 2, duration=1.0, keep_truth=True)
    assert parts.steps == whole.steps and parts.cpu_s > 0 and parts.wall_s > 0
    for name, column in whole.truth.items():
        assert np.array_equal(parts.truth[name], column, equal_nan=True), name


def test_a_failing_part_is_reported_and_no_child_is_left(monkeypatch):
    import multiprocessing as mp

    import qfc.studies.batch as batch

    def broken(*args, **kwargs):
        raise FloatingPointError("the part's flight broke")

    monkeypatch.setattr(batch, "_fly_steps", broken)  # the forked children inherit it
    with pytest.raises(RuntimeError, match="a part failed: FloatingPointError: the part's flight broke"):
        fly_batch_processes("hover", [1, 2], 2, duration=0.1)
    assert not mp.active_children()


def test_threads_do_not_take_a_tap_or_a_lossy_link():
    with pytest.raises(ValueError, match="on_tick"):
        fly_batch("hover", [1, 2], duration=0.1, keep_truth=False, on_tick=lambda record, plant: None, threads=2)
    with pytest.raises(ValueError, match="link with effects"):
        fly_batch("hover", [1, 2], duration=0.1, keep_truth=False, threads=2,
                  plant_overrides={"mocap": {"drop_rate": 0.1}})


def test_more_threads_than_vehicles_fly_one_part_per_vehicle():
    flight = fly_batch("hover", [4, 6], duration=0.1, keep_truth=False, threads=8)
    assert [f.seeds for f in flight.parts] == [[4], [6]]


BLAS_PROBE = """
import os
import numpy
import qfc.jit
from threadpoolctl import threadpool_info
threads = [info["num_threads"] for info in threadpool_info() if info["user_api"] == "blas"]
print(os.environ.get("OPENBLAS_NUM_THREADS"), threads)
"""


@pytest.mark.parametrize("user, expected", [(None, "1"), ("2", "2")])
def test_blas_runs_on_one_thread_unless_the_user_says_otherwise(user, expected):
    """qfc.jit limits OpenBLAS to one thread on import (its pool cost more than the loop's 4 x 4 products), for the
    libraries already loaded (numpy's) and through the variable for later ones and child processes; a user's
    OPENBLAS_NUM_THREADS is kept."""
    import ast
    import os
    import subprocess
    import sys

    env = {k: v for k, v in os.environ.items() if k != "OPENBLAS_NUM_THREADS"}
    if user is not None:
        env["OPENBLAS_NUM_THREADS"] = user
    out = subprocess.run([sys.executable, "-c", BLAS_PROBE], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    variable, threads = out.stdout.split(maxsplit=1)
    assert variable == expected
    if threads.strip() == "[]":
        pytest.skip("threadpoolctl finds no BLAS library")
    assert all(t == int(expected) for t in ast.literal_eval(threads)), threads
