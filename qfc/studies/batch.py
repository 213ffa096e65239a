"""Batch flights: N vehicles, one seed each, in one process, through the same plant and companion code.

The plant (sitl.plant.Plant with ``seeds``) and the companion's FlightStack are written over a leading vehicle
axis; a batch flight steps both once per period for all N vehicles. The codec is left out: the poses and the
thrusts are quantized as the MAVLink fields quantize them (qfc.wire.mavlink.quantized_pose, quantized_thrust),
so vehicle i flies what the single in-process flight of seed i (qfc.sim.simulate, which packs and parses every
message) flies: bit for bit for N = 1, and for N > 1 too now that every module's arithmetic is a compiled loop
over the vehicles (measured over whole 20 s gusty helices, docs/tuning/performance.md; the tests allow the last
bits, which the sliding-mode laws' sign() terms would amplify over a long flight: tests/test_batch_flights.py).
As in qfc.sim, the companion never sees the truth: only the quantized poses.

A batch may be flown in ``threads`` parts of consecutive seeds, each part its own plant and stack stepped in its
own thread (the compiled kernels release the GIL: qfc.jit). Every kernel is a loop over the vehicle axis whose
numbers for one vehicle do not depend on the others, so the rows are bit for bit those of the one-part flight
(tests/test_batch_threads.py); only the wall time changes. A part's Python glue (about a quarter of a step)
holds the GIL, so two threads can give at most about 1.6x on two free cores, and nothing on a loaded machine
(docs/tuning/performance.md): the default is one. :func:`fly_batch_processes` flies the parts in forked
processes instead, where the glue does not take turns (the rows are again those of the one-part flight).

The truth is kept per tick only when asked (``keep_truth``: (steps, N, columns) floats, 0.26 MB per vehicle
and second); campaigns score on the fly through ``on_tick``.

A plant whose motion-capture link has effects (qfc.sim.link_effects: latency jitter, dropped frames, outliers;
the ``lab`` profile) delivers each vehicle's poses at its own steps, and a vehicle without a pose is not stepped
(its next step spans the gap), as in the single flight and the two-process lockstep flight (qfc.sim.LockstepPoses).
The stack's modules take one time step for all their vehicles, so vehicles whose poses arrive at different steps
cannot share one: there each vehicle has its own one-vehicle stack, flown by LockstepPoses (the plant stays one
batch), and row i is the single flight of seed i bit for bit, for any N, at the single flights' cost per vehicle.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field, fields, is_dataclass
from typing import Any

import numpy as np

from qfc.loop import FlightStack, TickRecord
from qfc.messages import Measurement
from qfc.scenario import Scenario
from qfc.sim import LockstepPoses, build, link_effects
from qfc.wire import mavlink as wire
from qfc.wire.frames import YawUnwrapper
from sitl.plant import Plant
from sitl.truthlog import COLUMNS


@dataclass
class BatchFlight:
    """A batch flight's outcome: the truth per column as (steps, N) if kept, and the stepped objects (``stack``:
    the N-vehicle stack, or vehicle 0's where each vehicle has its own, all in ``stacks``; flown in threads, the
    first part's, and every part's flight in ``parts``). ``wall_s`` and ``cpu_s`` (the process's CPU time, every
    thread's) span the steps only, not the building."""

    seeds: list[int]
    steps: int
    wall_s: float
    stack: FlightStack
    plant: Plant
    truth: dict[str, np.ndarray] | None
    stacks: list[FlightStack] = field(default_factory=list)
    cpu_s: float = float("nan")
    parts: list[BatchFlight] = field(default_factory=list)

    @property
    def vehicle_steps_per_s(self) -> float:
        return self.steps * len(self.seeds) / self.wall_s if self.wall_s > 0 else float("inf")

    @property
    def vehicle_steps_per_cpu_s(self) -> float:
        """Vehicle-steps per CPU second of the process (every thread's CPU time)."""
        return self.steps * len(self.seeds) / self.cpu_s if self.cpu_s > 0 else float("inf")

    def vehicle(self, i: int) -> dict[str, np.ndarray]:
        """Vehicle i's truth log, as qfc.sim.simulate returns it."""
        if self.truth is None:
            raise ValueError("this batch flight kept no truth (keep_truth=False)")
        return {name: column[:, i] for name, column in self.truth.items()}


def fly_batch(scenario: str | Scenario, seeds: Sequence[int], duration: float | None = None,
              companion: str | None = None, companion_overrides: dict[str, Any] | None = None,
              plant_overrides: dict[str, Any] | None = None,
              keep_truth: bool = True,
              on_tick: Callable[[TickRecord, Plant], None] | None = None, threads: int = 1) -> BatchFlight:
    """Fly ``scenario`` for every seed at once (module docstring); ``on_tick(record, plant)`` after each step's
    companion tick, with the plant at the instant the pose was taken. Over a link with effects each vehicle ticks
    only where its pose was delivered (``plant.pose_delivered()``): a vehicle without one this step repeats the
    rows of its last tick (before its first: NaN, zero), and a step at which no vehicle ticked has no call.
    ``threads`` > 1 flies the batch in that many parts of consecutive seeds at once (module docstring; not with
    ``on_tick``, whose records are the whole batch's, nor over a link with effects)."""
    seeds = [int(s) for s in seeds]
    parts = max(1, min(int(threads), len(seeds)))
    if parts > 1:
        if on_tick is not None:
            raise ValueError("fly_batch: on_tick sees the whole batch's records; fly it with threads=1")
        groups, built = _build_parts(scenario, seeds, parts, duration, companion, companion_overrides,
                                     plant_overrides, "fly_batch: a link with effects flies one stack per vehicle; "
                                     "fly it with threads=1")

        def fly_part(i: int) -> BatchFlight:
            return _fly_steps(*built[i], groups[i], keep_truth, None)

        cpu, start = time.process_time(), time.perf_counter()
        with ThreadPoolExecutor(parts, thread_name_prefix="fly_batch") as pool:
            flights = list(pool.map(fly_part, range(parts)))
        wall, cpu = time.perf_counter() - start, time.process_time() - cpu
        truth = _joined([f.truth for f in flights]) if keep_truth else None
        first = flights[0]
        return BatchFlight(seeds, first.steps, wall, first.stack, first.plant, truth, [first.stack], cpu, flights)
    plant, stack = build(scenario, seeds, duration, companion, companion_overrides, plant_overrides)
    if link_effects(plant.cfg):
        return _fly_lossy(plant, stack, seeds, keep_truth, on_tick)
    return _fly_steps(plant, stack, seeds, keep_truth, on_tick)


def fly_batch_processes(scenario: str | Scenario, seeds: Sequence[int], processes: int,
                        duration: float | None = None, companion: str | None = None,
                        companion_overrides: dict[str, Any] | None = None,
                        plant_overrides: dict[str, Any] | None = None, keep_truth: bool = False) -> BatchFlight:
    """The batch in ``processes`` parts of consecutive seeds, each part flown in its own forked process at once:
    the cores work on one batch without sharing a GIL (two threads at N = 1,000 spent more CPU per vehicle-step
    than one: the parts' Python glue takes turns). Rows are those of the one-part flight (module docstring), the
    truth (if kept) comes back through a pipe. Each part is built here before the fork (not timed); the parts
    start together (a barrier) and ``wall_s`` spans the first part's start to the last part's end on the
    system-wide monotonic clock; ``cpu_s`` is the parts' CPU time summed. ``stack`` and ``plant`` are part 0's as
    built, not stepped (the steps happen in the children). Not over a link with effects, nor with on_tick."""
    import multiprocessing as mp

    seeds = [int(s) for s in seeds]
    parts = max(1, min(int(processes), len(seeds)))
    groups, built = _build_parts(scenario, seeds, parts, duration, companion, companion_overrides, plant_overrides,
                                 "fly_batch_processes: a link with effects flies one stack per vehicle; use fly_batch")
    ctx = mp.get_context("fork")
    barrier = ctx.Barrier(parts)
    pipes, children = [], []
    for i in range(parts):
        mine, theirs = ctx.Pipe(duplex=False)
        child = ctx.Process(target=_fly_part_process, args=(built[i], groups[i], keep_truth, barrier, theirs),
                            name=f"fly_batch-{i}", daemon=True)
        child.start()
        theirs.close()
        pipes.append(mine)
        children.append(child)
    try:
        results = []
        for i, pipe in enumerate(pipes):
            try:
                results.append(pipe.recv())
            except EOFError:
                raise RuntimeError(f"fly_batch_processes: part {i} exited without a result "
                                   f"(exit code {children[i].exitcode})") from None
    finally:
        for child in children:
            child.join(timeout=10)
            if child.is_alive():
                child.kill()
                child.join()
    errors = [r for r in results if isinstance(r, str)]
    if errors:
        raise RuntimeError(f"fly_batch_processes: a part failed: {errors[0]}")
    steps = results[0][0]
    wall = max(r[2] for r in results) - min(r[1] for r in results)
    cpu = sum(r[3] for r in results)
    truth = _joined([r[4] for r in results]) if keep_truth else None
    plant, stack = built[0]
    return BatchFlight(seeds, steps, wall, stack, plant, truth, [stack], cpu)


def _build_parts(scenario: str | Scenario, seeds: list[int], parts: int, duration: float | None,
                 companion: str | None, companion_overrides: dict[str, Any] | None,
                 plant_overrides: dict[str, Any] | None, lossy_refusal: str) -> tuple[list[list[int]], list[Any]]:
    """``seeds`` in ``parts`` groups of consecutive seeds and each group's (plant, stack); a link with effects is
    refused with ``lossy_refusal`` (its vehicles fly one stack each, not in parts)."""
    bounds = np.linspace(0, len(seeds), parts + 1).round().astype(int)
    groups = [seeds[a:b] for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    built = [build(scenario, group, duration, companion, companion_overrides, plant_overrides) for group in groups]
    if link_effects(built[0][0].cfg):
        raise ValueError(lossy_refusal)
    return groups, built


def _joined(truths: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    """The parts' truth logs (steps, N_part) side by side: the batch's (steps, N)."""
    return {name: np.concatenate([truth[name] for truth in truths], axis=1) for name in COLUMNS}


def _fly_part_process(built: tuple[Plant, FlightStack], seeds: list[int], keep_truth: bool, barrier: Any,
                      pipe: Any) -> None:
    """One part of :func:`fly_batch_processes`, in its child: wait for the others, fly, send the timings."""
    try:
        barrier.wait(timeout=60)
        start, cpu = time.monotonic(), time.process_time()
        flight = _fly_steps(*built, seeds, keep_truth, None)
        pipe.send((flight.steps, start, time.monotonic(), time.process_time() - cpu, flight.truth))
    except Exception as err:  # the parent raises it with the part's message
        pipe.send(f"{type(err).__name__}: {err}")
    finally:
        pipe.close()


def _fly_steps(plant: Plant, stack: FlightStack, seeds: list[int], keep_truth: bool,
               on_tick: Callable[[TickRecord, Plant], None] | None) -> BatchFlight:
    """The steps of a batch flight (or of one part of it) over a link without effects: pose, quantized as the
    codec quantizes it, companion tick, quantized thrusts, plant step."""
    n, cfg = plant.n, plant.cfg
    unwrap = YawUnwrapper(n)
    n_steps = int(round(cfg.duration / cfg.step))
    rows = np.empty((n_steps, n, len(COLUMNS))) if keep_truth else None
    t_max = cfg.vehicle.T_max
    cpu, start = time.process_time(), time.perf_counter()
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
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    truth = {name: rows[:, :, i] for i, name in enumerate(COLUMNS)} if rows is not None else None
    return BatchFlight(seeds, n_steps, wall, stack, plant, truth, [stack], cpu)


def _fly_lossy(plant: Plant, stack: FlightStack, seeds: list[int], keep_truth: bool,
               on_tick: Callable[[TickRecord, Plant], None] | None) -> BatchFlight:
    """A batch flight over a link with effects (module docstring): one LockstepPoses and one-vehicle stack per
    vehicle, the plant one batch."""
    n, cfg = plant.n, plant.cfg
    stacks = [FlightStack(stack.config, stack.source, stack.p, 1, cfg.step, quiet=True) for _ in range(n)]
    poses = [LockstepPoses(s, cfg.step) for s in stacks]
    n_steps = int(round(cfg.duration / cfg.step))
    rows = np.empty((n_steps, n, len(COLUMNS))) if keep_truth else None
    t_max = cfg.vehicle.T_max
    command = np.zeros((n, 4))  # the lockstep plant holds zero thrust until the companion's first answer
    last: list[TickRecord | None] = [None] * n
    cpu, start = time.process_time(), time.perf_counter()
    for k in range(n_steps):
        delivered = plant.pose_delivered()
        position, eta1 = wire.quantized_pose(*plant.measurement())
        stamp = int(round(plant.t * 1e6))
        ticked = False
        for i in np.flatnonzero(delivered):
            record = poses[i].tick(wire.Pose(stamp, position[i], eta1[i]))
            if record is not None:
                command[i] = wire.quantized_thrust(record.rotors.thrust, t_max)[0]
                last[i], ticked = record, True
        if on_tick is not None and ticked:
            on_tick(_rows_of(last, plant.t), plant)
        plant.thrust_cmd = command.copy()
        if rows is not None:
            rows[k] = plant.truth_rows()
        plant.step(command.copy())
    wall, cpu = time.perf_counter() - start, time.process_time() - cpu
    truth = {name: rows[:, :, i] for i, name in enumerate(COLUMNS)} if rows is not None else None
    return BatchFlight(seeds, n_steps, wall, stacks[0], plant, truth, stacks, cpu)


def _rows_of(records: list[TickRecord | None], t: float) -> TickRecord:
    """One N-vehicle record of the vehicles' newest one-vehicle records (a vehicle without one: NaN, zero, False),
    at sim time t."""
    template = next(r for r in records if r is not None)

    def blank(value: Any) -> Any:
        if isinstance(value, np.ndarray):
            return np.full_like(value, np.nan) if value.dtype.kind == "f" else np.zeros_like(value)
        return value

    def join(values: list[Any]) -> Any:
        first = next((v for v in values if v is not None), None)
        if first is None:
            return None
        if is_dataclass(first):
            return type(first)(**{f.name: join([None if v is None else getattr(v, f.name) for v in values])
                                  for f in fields(first)})
        if isinstance(first, np.ndarray):
            return np.concatenate([blank(first) if v is None else v for v in values])
        return t if isinstance(first, float) else first

    filled = [r if r is not None else _map_arrays(template, blank) for r in records]
    return join(filled)


def _map_arrays(record: Any, change: Callable[[Any], Any]) -> Any:
    """``record`` (a dataclass of dataclasses and arrays) with ``change`` applied to every array."""
    if is_dataclass(record):
        return type(record)(**{f.name: _map_arrays(getattr(record, f.name), change) for f in fields(record)})
    return change(record) if isinstance(record, np.ndarray) else record
