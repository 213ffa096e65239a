"""Seeded flights with the diagnoser in the loop: ``qfc calibrate`` (bounds (41), D (40)) and
``qfc report fd`` (detection, isolation, identification against the plant's truth).

Flights run in-process through qfc.sim.simulate: the pose goes through the wire codec and the companion
never sees the plant's truth; the truth columns (gamma_i, T_cmd, T_del) are only used here, to score.
"""

from __future__ import annotations

import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qfc.config import CONFIG_DIR, ConfigError, Section
from qfc.diagnosers.bounds import Calibration, flatten, observed_extremes, widen
from qfc.diagnosers.fd import read_settings
from qfc.scenario import Scenario, load_scenario


@dataclass
class Flight:
    """One flight's diagnoser outputs (per tick, vehicle 0) and the truth it is scored against."""

    seed: int
    t: np.ndarray  # (K,)
    residuals: np.ndarray  # (K, 4)
    filtered: np.ndarray  # (K, 4)
    detected: np.ndarray  # (K,) bool
    alarms: np.ndarray  # (K, 4) bool
    fault_estimate: np.ndarray  # (K, 4)
    loe_estimate: np.ndarray  # (K, 4)
    gamma: np.ndarray  # (K, 4) truth
    truth: dict[str, np.ndarray]
    wall: float


def fly(scenario: str, seed: int, overrides: dict[str, Any] | None = None, duration: float | None = None,
        plant_overrides: dict[str, Any] | None = None) -> Flight:
    """One seeded flight; ``overrides`` change the companion config, ``plant_overrides`` the plant's."""
    from qfc.sim import simulate

    scn = load_scenario(scenario)
    n = int(round((duration or scn.duration) / 0.002)) + 8
    out = {k: np.zeros((n, 4)) for k in ("residuals", "filtered", "fault_estimate", "loe_estimate")}
    alarms = np.zeros((n, 4), dtype=bool)
    detected = np.zeros(n, dtype=bool)
    t = np.zeros(n)
    k = 0

    def tap(record, plant) -> None:
        nonlocal k
        d = record.diagnosis
        t[k] = record.measurement.t
        for name, arr in out.items():
            arr[k] = getattr(d, name)[0]
        alarms[k] = d.alarms[0]
        detected[k] = d.detected[0]
        k += 1

    start = time.perf_counter()
    truth, stack = simulate(scenario, overrides, plant_overrides, duration=duration, seed=seed, on_tick=tap)
    wall = time.perf_counter() - start
    if stack.diagnoser is None:
        raise ConfigError(f"{scn.source}: no [diagnoser] table: add one (type = \"reduced_ftsmo\")")
    gamma = np.stack([truth[f"gamma{i}"] for i in range(1, 5)], axis=1)
    return Flight(seed, t[:k], out["residuals"][:k], out["filtered"][:k], detected[:k], alarms[:k],
                  out["fault_estimate"][:k], out["loe_estimate"][:k], gamma[:k], truth, wall)


def _fly_star(args: tuple) -> Flight:
    return fly(*args)


def fly_seeds(scenario: str, seeds: list[int], overrides: dict[str, Any] | None = None, jobs: int = 1,
              duration: float | None = None, progress: bool = True) -> list[Flight]:
    tasks = [(scenario, s, overrides, duration) for s in seeds]
    flights: list[Flight] = []
    if jobs <= 1:
        for task in tasks:
            flights.append(fly(*task))
            if progress:
                print(f"  seed {task[1]}: {flights[-1].wall:.1f} s wall", flush=True)
        return flights
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for f in pool.map(_fly_star, tasks):
            flights.append(f)
            if progress:
                print(f"  seed {f.seed}: {f.wall:.1f} s wall", flush=True)
    return flights


def _companion(scn: Scenario) -> dict[str, Any]:
    from qfc.loop import companion_config

    return companion_config(scn.companion, scn.companion_overrides)[0]


def _settings(scn: Scenario, companion: dict[str, Any]) -> tuple[dict[str, Any], str]:
    if "diagnoser" not in companion:
        raise ConfigError(f"{scn.source}: no [diagnoser] table; the scenario must choose the diagnoser settings")
    table = companion["diagnoser"]
    return read_settings(Section(table, scn.source, ("diagnoser",))), table.get("bounds", "")


def scenario_companion(scenario: str) -> dict[str, Any]:
    """The companion config a scenario flies (its companion file with the scenario's tables merged in)."""
    return _companion(load_scenario(scenario))


def diagnoser_settings(scenario: str) -> tuple[dict[str, Any], str]:
    """The scenario's diagnoser settings (read_settings) and the name of its bounds file."""
    scn = load_scenario(scenario)
    return _settings(scn, _companion(scn))


def calibrate(scenarios: str | list[str], flights: int, seed0: int, margin: float, out: Path | None, jobs: int = 1,
              duration: float | None = None) -> int:
    """Fly ``flights`` fault-free seeded flights of each scenario and write the bounds (41) and D (40) that cover
    them all (several scenarios: e.g. the same flight under each mirrored disturbance set; they must fly the
    same companion)."""
    names = [scenarios] if isinstance(scenarios, str) else list(scenarios)
    scns = [load_scenario(name) for name in names]
    for scn in scns:
        if scn.plant_overrides.get("faults"):
            raise ConfigError(f"{scn.source} faults: calibration needs fault-free flights; use the scenario's "
                              "fault-free twin")
    scn = scns[0]
    companion = _companion(scn)
    for other in scns[1:]:
        if flatten(_companion(other)) != flatten(companion):
            raise ConfigError(f"{other.source}: flies another companion than {scn.source}; one bounds file "
                              "belongs to one companion")
    settings, bounds_name = _settings(scn, companion)
    if out is None:
        if not bounds_name:
            raise ConfigError(f"{scn.source} [diagnoser] bounds: missing; name the bounds file there or give --out")
        out = CONFIG_DIR / "diagnoser" / f"{Path(bounds_name).stem}.toml"
    seeds = list(range(seed0, seed0 + flights))
    runs: list[Flight] = []
    for name, s in zip(names, scns, strict=True):
        print(f"qfc calibrate: {s.name}, {flights} fault-free flights (seeds {seeds[0]}..{seeds[-1]}), "
              f"{duration or s.duration:g} s each; residual monitor only (no bounds needed)", flush=True)
        runs += fly_seeds(name, seeds, {"diagnoser": {"type": "residuals"}}, jobs, duration)
    per_flight, lo, hi = observed_extremes(((f.t, f.filtered) for f in runs), settings["start_time"])
    bounds = widen(lo, hi, margin)
    command = f"qfc calibrate {' '.join(names)} --flights {flights} --seed0 {seed0} --margin {margin:g}"
    if duration is not None:
        command += f" --duration {duration:g}"
    cal = Calibration(bounds, lo, hi, margin, settings, {
        "command": command, "scenario": ", ".join(s.name for s in scns), "flights": flights * len(scns),
        "seeds": seeds, "duration": duration or scn.duration,
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}, flatten(companion))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(cal.to_toml())
    print(f"\nextremes of mu(chi3) per flight (t >= {settings['start_time']:g} s), channels z, phi, theta, psi:")
    for f, (flo, fhi) in zip(runs, per_flight, strict=True):
        print(f"  seed {f.seed:>5}: lower {_fmt(flo)}  upper {_fmt(fhi)}")
    print(f"\n{'':10}{'z':>10}{'phi':>10}{'theta':>10}{'psi':>10}")
    print(f"{'observed-':10}{_fmt(lo)}\n{'observed+':10}{_fmt(hi)}")
    print(f"{'lower(41)':10}{_fmt(bounds.lower)}\n{'upper(41)':10}{_fmt(bounds.upper)}\n{'D (40)':10}{_fmt(bounds.D)}")
    print(f"\nmargin {margin:g}: bounds = (1 + margin) x observed extremes; written to {out}")
    return 0


def _fmt(v: np.ndarray) -> str:
    return "".join(f"{x:>10.4f}" for x in v)
