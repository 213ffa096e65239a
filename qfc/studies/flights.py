"""Recorded seeded flights for the fault-tolerance reports (`qfc report fac`, `qfc report ftc`).

A flight runs in-process through qfc.sim.simulate (the pose still crosses the wire codec; the companion never
sees the truth). Per tick it keeps what the companion decided (mode, the rotor given up, the accommodated
gamma, the constraint margins, the fast estimator's suspicion) and the thrusts it commanded; the plant's truth
log is kept for scoring only. :func:`fly_many` spreads flights over processes; :func:`fly_many_batched` flies
the flights that differ only in their seed as one batch flight (qfc.studies.batch.fly_batch: N vehicles in one
process, the codec's quantization kept, the messages not packed), much faster and the same flights to the last
bits of the vectorized kernels (docs/tuning/sweep.md: the severity sweep's table reproduced to the millimetre).
"""

from __future__ import annotations

import json
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from qfc.metrics import LOST_TILT_DEG, first_tilt_past, reference_samples, tracking_errors

BATCH_SIZE = 5  # vehicles per batch flight at most (a batch flight's rows depend on its size to the last bits)


@dataclass(frozen=True)
class FlightSpec:
    """One flight to fly: a scenario, a seed, the companion config and overrides of either side."""

    scenario: str
    seed: int
    companion: str | None = None  # None: the scenario's
    companion_overrides: dict[str, Any] = field(default_factory=dict)
    plant_overrides: dict[str, Any] = field(default_factory=dict)
    duration: float | None = None
    label: str = ""


@dataclass
class FlightRecord:
    spec: FlightSpec
    t: np.ndarray  # (K,) pose time stamps
    mode: np.ndarray  # (K,) int, qfc.supervisor.modes (all 0 without a supervisor)
    failed_rotor: np.ndarray  # (K,) int
    loe: np.ndarray  # (K, 4) accommodated gamma
    margins: np.ndarray  # (K, 3) (69), (71) roll, (71) pitch; NaN where not computed
    yaw_rate: np.ndarray  # (K,) the observer's psi'
    thrust: np.ndarray  # (K, 4) commanded, N
    truth: dict[str, np.ndarray]  # the plant's truth log
    errors: dict[str, np.ndarray]  # tracking errors against the flown trajectory (qfc.metrics)
    reference: np.ndarray  # (K, 3) the reference the position controller was given (landing spiral included)
    identified: np.ndarray  # (K, 4) the Ch. 3 diagnoser's gamma_hat (45) (zeros without one)
    fast_loe: np.ndarray  # (K, 4) the abrupt-change estimator's gamma (zeros without one)
    disturbance: np.ndarray  # (K, 6) the observer's xi3_hat, eta3_hat (7), (64)
    events: list[tuple[float, int, str, str]]  # supervisor transitions (t, vehicle, mode, reason)
    t_max: float
    wall: float

    @property
    def label(self) -> str:
        return self.spec.label or self.spec.companion or self.spec.scenario


class _TickRows:
    """``on_tick`` of a flight: per tick, for every vehicle, what a :class:`FlightRecord` keeps of the companion's
    decision (t, mode, rotor given up, accommodated gamma, margins, psi', commanded thrusts, reference position,
    (45)'s and the fast estimator's LOE, the observer's disturbance estimates)."""

    def __init__(self, n: int):
        self.n = n
        self.rows: list[tuple[np.ndarray, ...]] = []

    def __call__(self, record, plant) -> None:
        n = self.n
        d, diag, fast = record.decision, record.diagnosis, record.fault_estimate
        zeros, nans = np.zeros((n, 4)), np.full((n, 3), np.nan)
        self.rows.append((np.full(n, record.measurement.t),
                          np.zeros(n, dtype=int) if d is None else d.mode.copy(),
                          np.zeros(n, dtype=int) if d is None else d.failed_rotor.copy(),
                          zeros if d is None else d.loe.copy(), nans if d is None else d.margins.copy(),
                          record.estimate.eta2[:, 2].copy(), record.rotors.thrust.copy(),
                          record.reference.position.copy(),
                          zeros if diag is None else diag.loe_estimate.copy(),
                          zeros if fast is None else fast.loe.copy(),
                          np.concatenate([record.estimate.xi3, record.estimate.eta3], axis=1)))

    def columns(self, k: int) -> list[np.ndarray]:
        """The first ``k`` ticks' rows as columns, each (k, N, ...)."""
        return [np.stack(c) for c in zip(*self.rows[:k], strict=True)]


def _record(spec: FlightSpec, columns: list[np.ndarray], i: int, truth: dict[str, np.ndarray],
            errors: dict[str, np.ndarray], events: list[tuple[float, int, str, str]], t_max: float,
            wall: float) -> FlightRecord:
    """Vehicle i's :class:`FlightRecord` from a flight's :class:`_TickRows` columns."""
    c = [col[:, i] for col in columns]
    return FlightRecord(spec, c[0], c[1], c[2], c[3], c[4], c[5], c[6], truth, errors, c[7], c[8], c[9], c[10],
                        events, t_max, wall)


def fly(spec: FlightSpec) -> FlightRecord:
    from qfc.sim import simulate

    tap = _TickRows(1)
    start = time.perf_counter()
    truth, stack = simulate(spec.scenario, spec.companion_overrides, spec.plant_overrides, duration=spec.duration,
                            seed=spec.seed, on_tick=tap, companion=spec.companion)
    wall = time.perf_counter() - start
    n = min(len(tap.rows), len(truth["t"]))
    truth = {k: v[:n] for k, v in truth.items()}
    events = list(stack.supervisor.events) if stack.supervisor is not None else []
    return _record(spec, tap.columns(n), 0, truth, tracking_errors(truth, stack.trajectory), events, stack.p.T_max,
                   wall)


def fly_many(specs: list[FlightSpec], jobs: int = 1, progress: bool = True) -> list[FlightRecord]:
    """Fly ``specs`` (in ``jobs`` processes), in order."""
    out: list[FlightRecord] = []

    def report(r: FlightRecord) -> None:
        if progress:
            print(f"  {r.spec.scenario} seed {r.spec.seed} {r.label}: {r.wall:.1f} s wall", flush=True)

    if jobs <= 1:
        for s in specs:
            out.append(fly(s))
            report(out[-1])
        return out
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for r in pool.map(fly, specs):
            out.append(r)
            report(r)
    return out


def fly_specs(specs: list[FlightSpec], jobs: int = 1, single: bool = False) -> list[FlightRecord]:
    """``specs`` flown on the batch engine (:func:`fly_many_batched`), or one by one in-process with ``single``
    (:func:`fly_many`): the reports' ``--single``."""
    return fly_many(specs, jobs) if single else fly_many_batched(specs, jobs)


def lost(record: FlightRecord, after: float = 0.0, tilt_deg: float = LOST_TILT_DEG) -> bool:
    """The vehicle is lost: after ``after`` it tipped past ``tilt_deg`` of roll or pitch."""
    m = record.truth["t"] >= after
    return first_tilt_past(record.truth["phi"][m], record.truth["theta"][m], tilt_deg) is not None


def fly_many_batched(specs: list[FlightSpec], jobs: int = 1, progress: bool = True,
                     batch: int = BATCH_SIZE) -> list[FlightRecord]:
    """Fly ``specs`` on the batch engine, in order: the specs that differ only in their seed (and label) in batch
    flights of at most ``batch`` vehicles, spread over ``jobs`` processes. A batch flight of one vehicle is the
    in-process flight (:func:`fly`) bit for bit; more vehicles give the same flights to the last bits of the
    vectorized kernels."""
    groups: dict[str, list[int]] = {}
    for i, spec in enumerate(specs):
        key = json.dumps([spec.scenario, spec.companion, spec.companion_overrides, spec.plant_overrides,
                          spec.duration], sort_keys=True, default=str)
        groups.setdefault(key, []).append(i)
    chunks = [idx[k:k + batch] for idx in groups.values() for k in range(0, len(idx), batch)]
    out: list[FlightRecord | None] = [None] * len(specs)

    def collect(chunk: list[int], records: list[FlightRecord]) -> None:
        for i, r in zip(chunk, records, strict=True):
            out[i] = r
        if progress:
            first = records[0]
            print(f"  {first.spec.scenario} {first.label}: seeds {[r.spec.seed for r in records]} in one batch "
                  f"flight, {first.wall:.1f} s wall", flush=True)

    if jobs <= 1:
        for chunk in chunks:
            collect(chunk, fly_batched([specs[i] for i in chunk]))
    else:
        with ProcessPoolExecutor(max_workers=jobs) as pool:
            for chunk, records in zip(chunks, pool.map(fly_batched, [[specs[i] for i in c] for c in chunks]),
                                      strict=True):
                collect(chunk, records)
    return [r for r in out if r is not None]


def fly_batched(specs: list[FlightSpec]) -> list[FlightRecord]:
    """Fly ``specs`` (the same flight but for the seed) as one batch flight; one record per spec, as :func:`fly`
    records it (``wall``: the batch flight's)."""
    from qfc.studies.batch import fly_batch

    first = specs[0]
    tap = _TickRows(len(specs))
    flight = fly_batch(first.scenario, [s.seed for s in specs], first.duration, first.companion,
                       first.companion_overrides, first.plant_overrides, keep_truth=True, on_tick=tap)
    k = min(len(tap.rows), flight.steps)
    columns = tap.columns(k)
    trajectory = flight.stack.trajectory
    reference = reference_samples(trajectory, flight.vehicle(0)["t"][:k])  # every vehicle flies the same one
    out = []
    for i, spec in enumerate(specs):
        truth = {name: column[:k] for name, column in flight.vehicle(i).items()}
        out.append(_record(spec, columns, i, truth, tracking_errors(truth, trajectory, reference),
                           _events_of(flight, i), flight.stack.p.T_max, flight.wall_s))
    return out


def _events_of(flight, i: int) -> list[tuple[float, int, str, str]]:
    """Vehicle i's supervisor transitions, numbered vehicle 0 as in a single flight."""
    if len(flight.stacks) > 1:  # one one-vehicle stack per vehicle (a lossy link)
        sup = flight.stacks[i].supervisor
        return [] if sup is None else list(sup.events)
    sup = flight.stack.supervisor
    return [] if sup is None else [(t, 0, mode, reason) for t, v, mode, reason in sup.events if v == i]
