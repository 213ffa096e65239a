"""Batch flights: N vehicles, one seed each, in one process, through the same plant and companion code.

The plant (sitl.plant.Plant with ``seeds``) and the companion's FlightStack are written over a leading vehicle
axis; a batch flight steps both once per period for all N vehicles. The codec is left out: the poses and the
thrusts are quantized as the MAVLink fields quantize them (qfc.wire.mavlink.quantized_pose, quantized_thrust),
so vehicle i flies what the single in-process flight of seed i (qfc.sim.simulate, which packs and parses every
message) flies: bit for bit for N = 1, and for N > 1 to the last bits of the vectorized kernels, which differ
with the batch size and which the sliding-mode laws' sign() terms amplify over a long flight
(tests/test_batch_flights.py). As in qfc.sim, the companion never sees the truth: only the quantized poses.

The truth is kept per tick only when asked (``keep_truth``: (steps, N, columns) floats, 0.26 MB per vehicle
and second); campaigns score on the fly through ``on_tick``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from qfc.loop import FlightStack, TickRecord
from qfc.messages import Measurement
from qfc.sim import build
from qfc.wire import mavlink as wire
from qfc.wire.frames import YawUnwrapper
from sitl.plant import Plant
from sitl.truthlog import COLUMNS


@dataclass
class BatchFlight:
    """A batch flight's outcome: the truth per column as (steps, N) if kept, and the stepped objects."""

    seeds: list[int]
    steps: int
    wall_s: float
    stack: FlightStack
    plant: Plant
    truth: dict[str, np.ndarray] | None

    @property
    def vehicle_steps_per_s(self) -> float:
        return self.steps * len(self.seeds) / self.wall_s if self.wall_s > 0 else float("inf")

    def vehicle(self, i: int) -> dict[str, np.ndarray]:
        """Vehicle i's truth log, as qfc.sim.simulate returns it."""
        if self.truth is None:
            raise ValueError("this batch flight kept no truth (keep_truth=False)")
        return {name: column[:, i] for name, column in self.truth.items()}


def fly_batch(scenario: str, seeds: Sequence[int], duration: float | None = None, companion: str | None = None,
              companion_overrides: dict[str, Any] | None = None, plant_overrides: dict[str, Any] | None = None,
              keep_truth: bool = True,
              on_tick: Callable[[TickRecord, Plant], None] | None = None) -> BatchFlight:
    """Fly ``scenario`` for every seed at once (module docstring); ``on_tick(record, plant)`` after each step's
    companion tick, with the plant at the instant the pose was taken."""
    plant, stack = build(scenario, seeds, duration, companion, companion_overrides, plant_overrides)
    n, cfg = plant.n, plant.cfg
    unwrap = YawUnwrapper(n)
    n_steps = int(round(cfg.duration / cfg.step))
    rows = np.empty((n_steps, n, len(COLUMNS))) if keep_truth else None
    t_max = cfg.vehicle.T_max
    start = time.perf_counter()
    for k in range(n_steps):
        position, eta1 = plant.measurement()
        position, eta1 = wire.quantized_pose(position, eta1)
        eta1[:, 2] = unwrap.step(eta1[:, 2])
        stamp = int(round(plant.t * 1e6))
        record = stack.step(Measurement(stamp * 1e-6, position, eta1))
        if on_tick is not None:
            on_tick(record, plant)
        command = wire.quantized_thrust(record.rotors.thrust, t_max)
        plant.thrust_cmd = command
        if rows is not None:
            rows[k] = plant.truth_rows()
        plant.step(command)
    wall = time.perf_counter() - start
    truth = {name: rows[:, :, i] for i, name in enumerate(COLUMNS)} if rows is not None else None
    return BatchFlight([int(s) for s in seeds], n_steps, wall, stack, plant, truth)
