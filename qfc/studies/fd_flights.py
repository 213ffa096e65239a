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

from qfc.config import CONFIG_DIR, ConfigError, Section, merge
from qfc.diagnosers.bounds import Calibration, flatten, observed_extremes, widen
from qfc.diagnosers.fd import arm_time, read_settings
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
    gamma: np.ndarray  # (K, 4) truth at the ticks
    truth: dict[str, np.ndarray]  # the plant's truth log's columns at the ticks (row i: tick i)
    wall: float
    vehicle: int | None = None  # the plant's [plant] vehicle_draw, where the flight set it (None: the scenario's)
    trim: dict[str, Any] | None = None  # what the diagnoser learnt of the vehicle's trim (fd.Trim.summary)
    lost_at: float | None = None  # a recording cut at its vehicle's loss: when (score_flight reads it from truth
    # phi, theta where they are kept)

    @property
    def label(self) -> str:
        """How tables name the flight: its seed, and its drawn vehicle where one was set."""
        return f"{self.seed}" if self.vehicle is None else f"{self.seed}/v{self.vehicle}"


def fly(scenario: str, seed: int, overrides: dict[str, Any] | None = None, duration: float | None = None,
        plant_overrides: dict[str, Any] | None = None, vehicle: int | None = None,
        companion: str | None = None) -> Flight:
    """One seeded flight; ``overrides`` change the companion config, ``plant_overrides`` the plant's; ``vehicle``
    the plant's drawn vehicle ([plant] vehicle_draw; the companion keeps the nominal model); ``companion`` the
    companion config flown (default: the scenario's; qfc.loop.scenario_companion)."""
    from qfc.sim import simulate

    scn = load_scenario(scenario)
    if vehicle is not None:
        plant_overrides = merge(plant_overrides or {}, {"plant": {"vehicle_draw": int(vehicle)}})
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
    truth, stack = simulate(scenario, overrides, plant_overrides, duration=duration, seed=seed, on_tick=tap,
                            companion=companion)
    wall = time.perf_counter() - start
    if stack.diagnoser is None:
        raise ConfigError(f"{scn.source}: no [diagnoser] table: add one (type = \"reduced_ftsmo\")")
    # The truth log has a row per plant step, the diagnoser one per tick; over a link that loses frames there are
    # fewer ticks than steps, so the truth is read at each tick's time (row i of every column: tick i).
    t = t[:k]
    rows = np.clip(np.searchsorted(truth["t"], t - 1e-4), 0, len(truth["t"]) - 1)  # stamps: whole us
    at_ticks = {name: column[rows] for name, column in truth.items()}
    gamma = np.stack([at_ticks[f"gamma{i}"] for i in range(1, 5)], axis=1)
    trim = getattr(stack.diagnoser, "trim", None)
    return Flight(seed, t, out["residuals"][:k], out["filtered"][:k], detected[:k], alarms[:k],
                  out["fault_estimate"][:k], out["loe_estimate"][:k], gamma, at_ticks, wall, vehicle,
                  trim.summary() if trim is not None and trim.enabled else None)


def recorded_ticks(inputs: np.ndarray, bandwidth: float, dt: float):
    """(Measurement, expected thrust) per tick of recorded diagnoser inputs (rows: t, position (3), eta1 (3),
    commanded thrust (4), as tools/fd_tune.py records them): the companion's rotor model replayed over the
    commands, as the loop feeds a diagnoser."""
    from qfc.actuators import RotorModel
    from qfc.messages import Measurement

    model = RotorModel(1, bandwidth)
    for row in inputs:
        yield Measurement(row[0], row[None, 1:4], row[None, 4:7]), model.thrust.copy()
        model.step(row[None, 7:11], dt)


def replay_flight(diag: Any, inputs: np.ndarray, bandwidth: float, dt: float, seed: int, gamma: np.ndarray,
                  truth: dict[str, np.ndarray]) -> Flight:
    """Run a one-vehicle diagnoser over recorded inputs (:func:`recorded_ticks`) into a :class:`Flight` scored
    against the recording's truth ``gamma``: the same diagnosis the recorded flight's companion would have made,
    since a companion without a supervisor never acts on it."""
    n = len(inputs)
    cols = {k: np.zeros((n, 4)) for k in ("residuals", "filtered", "fault_estimate", "loe_estimate")}
    alarms, detected = np.zeros((n, 4), dtype=bool), np.zeros(n, dtype=bool)
    start = time.perf_counter()
    for k, (meas, thrust) in enumerate(recorded_ticks(inputs, bandwidth, dt)):
        d = diag.step(meas, None, thrust, dt)
        for name, arr in cols.items():
            arr[k] = getattr(d, name)[0]
        alarms[k], detected[k] = d.alarms[0], d.detected[0]
    return Flight(seed, inputs[:, 0], cols["residuals"], cols["filtered"], detected, alarms, cols["fault_estimate"],
                  cols["loe_estimate"], gamma, truth, time.perf_counter() - start)


def _fly_star(args: tuple) -> Flight:
    return fly(*args)


def fly_seeds(scenario: str, seeds: list[int], overrides: dict[str, Any] | None = None, jobs: int = 1,
              duration: float | None = None, progress: bool = True,
              vehicles: list[int] | None = None, companion: str | None = None) -> list[Flight]:
    """Seeded flights of ``scenario``; ``vehicles``: the drawn vehicle of each flight (as long as ``seeds``);
    ``companion``: the companion config flown (default: the scenario's)."""
    if vehicles is not None and len(vehicles) != len(seeds):
        raise ValueError(f"{len(vehicles)} vehicles for {len(seeds)} seeds")
    draws: list[int | None] = list(vehicles) if vehicles is not None else [None] * len(seeds)
    tasks = [(scenario, s, overrides, duration, None, v, companion) for s, v in zip(seeds, draws, strict=True)]
    flights: list[Flight] = []

    def done(f: Flight) -> None:
        flights.append(f)
        if progress:
            what = f"seed {f.seed}" + ("" if f.vehicle is None else f", vehicle {f.vehicle}")
            trim = "" if not f.trim else "; trim " + trim_text(f.trim)
            print(f"  {what}: {f.wall:.1f} s wall{trim}", flush=True)

    if jobs <= 1:
        for task in tasks:
            done(fly(*task))
        return flights
    with ProcessPoolExecutor(max_workers=jobs) as pool:
        for f in pool.map(_fly_star, tasks):
            done(f)
    return flights


def trim_text(trim: dict[str, Any]) -> str:
    """A learnt trim in one line: apparent LOE g_i per rotor, the fitted common rate, rotors out of range."""
    g = " ".join(f"{x:+.3f}" for x in trim["g_fit"])
    out = (f"; rotor {', '.join(str(r) for r in trim['out_of_range'])} outside +-{trim['limit']:g}: "
           "a fault present from the start") if trim["out_of_range"] else ""
    return f"g = [{g}], common loss {trim['common']:+.3f} ({trim['common_rate'] * 60:+.3f}/min){out}"


def flight_plan(vehicles: list[int] | None, flights: int, seed0: int) -> tuple[list[int], list[int] | None]:
    """Seeds (and drawn vehicles) of a campaign: ``flights`` seeds per vehicle, every flight its own seed
    (vehicle j's k-th flight: seed seed0 + j flights + k); without vehicles seeds seed0 .. seed0 + flights - 1."""
    if not vehicles:
        return list(range(seed0, seed0 + flights)), None
    seeds = [seed0 + j * flights + k for j in range(len(vehicles)) for k in range(flights)]
    return seeds, [v for v in vehicles for _ in range(flights)]


def _companion(scn: Scenario, companion: str | None = None) -> dict[str, Any]:
    from qfc.loop import scenario_companion as flown

    return flown(scn, companion)[0]


def _settings(scn: Scenario, companion: dict[str, Any]) -> tuple[dict[str, Any], str]:
    """The [diagnoser] settings, read by its type's reader (qfc.diagnosers.fd.read_settings, or
    qfc.diagnosers.sequential.read_settings for ``type = "sequential"``), and its bounds file ("" for a diagnoser
    without one: ``sequential``)."""
    if "diagnoser" not in companion:
        raise ConfigError(f"{scn.source}: no [diagnoser] table; the scenario must choose the diagnoser settings")
    table = companion["diagnoser"]
    kind = table.get("type", "reduced_ftsmo")
    if kind == "sequential":
        from qfc.diagnosers.sequential import read_settings as sequential_settings

        return sequential_settings(Section(table, scn.source, ("diagnoser",))), ""
    return read_settings(Section(table, scn.source, ("diagnoser",))), table.get("bounds", "")


def is_sequential(settings: dict[str, Any]) -> bool:
    """Settings read by :func:`diagnoser_settings` belong to the ``sequential`` diagnoser (it has a CUSUM
    threshold, the thesis's a window)."""
    return "threshold" in settings and "window" not in settings


def companion_of(scenario: str) -> dict[str, Any]:
    """The companion config a scenario flies (its companion file with the scenario's tables merged in)."""
    return _companion(load_scenario(scenario))


def diagnoser_settings(scenario: str, companion: str | None = None) -> tuple[dict[str, Any], str]:
    """The scenario's diagnoser settings (its type's read_settings; flown with ``companion``, default the
    scenario's) and the name of its bounds file ("" where the diagnoser has none)."""
    scn = load_scenario(scenario)
    return _settings(scn, _companion(scn, companion))


def calibrate(scenarios: str | list[str], flights: int, seed0: int, margin: float, out: Path | None, jobs: int = 1,
              duration: float | None = None, vehicles: list[int] | None = None) -> int:
    """Fly ``flights`` fault-free seeded flights of each scenario (of each drawn vehicle of ``vehicles``, the
    plant's [plant] vehicle_draw; every flight its own seed) and write the bounds (41) and D (40) that cover them
    all (several scenarios: e.g. the same flight under each mirrored disturbance set; they must fly the same
    companion). With the diagnoser's ``trim`` the residuals measured are the trimmed ones (fd.Trim), from the
    arming on."""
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
    if is_sequential(settings):
        raise ConfigError(f"{scn.source} [diagnoser] type = \"sequential\": it has no bounds (41); calibrate it with "
                          "python3 -m qfc.studies.fd_sequential calibrate (docs/fd_sharp.md)")
    if out is None:
        if not bounds_name:
            raise ConfigError(f"{scn.source} [diagnoser] bounds: missing; name the bounds file there or give --out")
        out = CONFIG_DIR / "diagnoser" / f"{Path(bounds_name).stem}.toml"
    seeds, draws = flight_plan(vehicles, flights, seed0)
    runs: list[Flight] = []
    for name, s in zip(names, scns, strict=True):
        on = "" if draws is None else f" on drawn vehicles {vehicles_text(vehicles or [])} ({flights} each)"
        print(f"qfc calibrate: {s.name}{on}, {len(seeds)} fault-free flights (seeds {seeds[0]}..{seeds[-1]}), "
              f"{duration or s.duration:g} s each, profile {s.profile}; residual monitor only (no bounds needed)",
              flush=True)
        runs += fly_seeds(name, seeds, {"diagnoser": {"type": "residuals"}}, jobs, duration, vehicles=draws)
    per_flight, lo, hi = observed_extremes(((f.t, f.filtered) for f in runs), arm_time(settings))
    bounds = widen(lo, hi, margin)
    command = f"qfc calibrate {' '.join(names)} --flights {flights} --seed0 {seed0} --margin {margin:g}"
    if vehicles:
        command += f" --vehicles {vehicles_text(vehicles)}"
    if duration is not None:
        command += f" --duration {duration:g}"
    profiles = sorted({s.profile for s in scns})
    cal = Calibration(bounds, lo, hi, margin, settings, {
        "command": command, "scenario": ", ".join(s.name for s in scns), "flights": len(runs),
        "seeds": sorted(set(seeds)), "duration": duration or scn.duration, "profile": ", ".join(profiles),
        "vehicles": [f.vehicle for f in runs] if draws is not None else [],
        "flight_seeds": [f.seed for f in runs] if draws is not None else [],
        "date": time.strftime("%Y-%m-%d %H:%M:%S UTC", time.gmtime())}, flatten(companion))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(cal.to_toml())
    print(f"\nextremes of mu(chi3) per flight (t >= {arm_time(settings):g} s), channels z, phi, theta, psi:")
    for f, (flo, fhi) in zip(runs, per_flight, strict=True):
        print(f"  seed {f.label:>8}: lower {_fmt(flo)}  upper {_fmt(fhi)}")
    print(f"\n{'':10}{'z':>10}{'phi':>10}{'theta':>10}{'psi':>10}")
    print(f"{'observed-':10}{_fmt(lo)}\n{'observed+':10}{_fmt(hi)}")
    print(f"{'lower(41)':10}{_fmt(bounds.lower)}\n{'upper(41)':10}{_fmt(bounds.upper)}\n{'D (40)':10}{_fmt(bounds.D)}")
    print(f"\nmargin {margin:g}: bounds = (1 + margin) x observed extremes; written to {out}")
    return 0


def vehicles_text(vehicles: list[int]) -> str:
    """A list of draws as the --vehicles option writes it: runs as A-B, the rest comma-separated."""
    parts: list[str] = []
    i = 0
    while i < len(vehicles):
        j = i
        while j + 1 < len(vehicles) and vehicles[j + 1] == vehicles[j] + 1:
            j += 1
        parts.append(f"{vehicles[i]}-{vehicles[j]}" if j > i else f"{vehicles[i]}")
        i = j + 1
    return ",".join(parts)


def _fmt(v: np.ndarray) -> str:
    return "".join(f"{x:>10.4f}" for x in v)
