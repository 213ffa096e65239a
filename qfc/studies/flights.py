"""Recorded seeded flights for the fault-tolerance reports (`qfc report fac`, `qfc report ftc`).

A flight runs in-process through qfc.sim.simulate (the pose still crosses the wire codec; the companion never
sees the truth). Per tick it keeps what the companion decided (mode, the rotor given up, the accommodated
gamma, the constraint margins, the fast estimator's suspicion) and the thrusts it commanded; the plant's truth
log is kept for scoring only. :func:`fly_many` spreads flights over processes.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from qfc.metrics import tracking_errors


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


def fly(spec: FlightSpec) -> FlightRecord:
    from qfc.sim import simulate

    rows: list[tuple] = []
    zeros, nans = np.zeros(4), np.full(3, np.nan)

    def tap(record, plant) -> None:
        d, diag, fast = record.decision, record.diagnosis, record.fault_estimate
        mode, failed = (0, 0) if d is None else (int(d.mode[0]), int(d.failed_rotor[0]))
        rows.append((record.measurement.t, mode, failed,
                     zeros if d is None else d.loe[0].copy(), nans if d is None else d.margins[0].copy(),
                     record.estimate.eta2[0, 2], record.rotors.thrust[0].copy(), record.reference.position[0].copy(),
                     zeros if diag is None else diag.loe_estimate[0].copy(),
                     zeros if fast is None else fast.loe[0].copy(),
                     np.concatenate([record.estimate.xi3[0], record.estimate.eta3[0]])))

    start = time.perf_counter()
    truth, stack = simulate(spec.scenario, spec.companion_overrides, spec.plant_overrides, duration=spec.duration,
                            seed=spec.seed, on_tick=tap, companion=spec.companion)
    wall = time.perf_counter() - start
    n = min(len(rows), len(truth["t"]))
    col = list(zip(*rows[:n], strict=True))
    truth = {k: v[:n] for k, v in truth.items()}
    events = list(stack.supervisor.events) if stack.supervisor is not None else []
    return FlightRecord(spec, np.array(col[0]), np.array(col[1]), np.array(col[2]), np.array(col[3]),
                        np.array(col[4]), np.array(col[5]), np.array(col[6]), truth,
                        tracking_errors(truth, stack.trajectory), np.array(col[7]), np.array(col[8]),
                        np.array(col[9]), np.array(col[10]), events, stack.p.T_max, wall)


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


def lost(record: FlightRecord, after: float = 0.0, tilt_deg: float = 60.0) -> bool:
    """The vehicle is lost: after ``after`` it tipped past ``tilt_deg`` of roll or pitch."""
    m = record.truth["t"] >= after
    tilt = np.rad2deg(np.maximum(np.abs(record.truth["phi"][m]), np.abs(record.truth["theta"][m])))
    return bool(tilt.size and tilt.max() > tilt_deg)
