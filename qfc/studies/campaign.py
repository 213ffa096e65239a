"""``qfc campaign SPEC.toml``: a sweep of seeded flights on the batch engine, one results row per flight.

A campaign spec (configs/campaigns/NAME.toml, every key explained in the shipped files and docs/campaigns.md)
names a scenario, the companion, the flight length, the seeds and the sweep axes: drawn vehicles
(``vehicle_draw``), one rotor fault (``fault_rotor``, ``fault_loe``, ``fault_at``, ``fault_until``), disturbance
scales (``sinusoid_scale``, ``gust_scale``) and any plant or companion key by its dotted path
(``"companion.position_controller.kp"``). The flights are the Cartesian product of the axes (in the order written)
and the seeds (innermost); flight i is the i-th of that product.

Flights that share their overrides (everything but the vehicle draw, which the batch plant takes per vehicle)
fly together as batch flights (qfc.studies.batch.fly_batch) of at most ``batch`` vehicles, consecutive in flight
order. The rows of a chunk depend on its size to the last bits of the vectorized kernels (qfc.studies.batch), so
the chunking is fixed by the spec (and ``--batch``), never by the number of processes: the table is the same
whichever processes or cluster fly the chunks.

Each chunk is scored on the fly (``on_tick``, ``keep_truth=False``: no truth is kept):

- tracking errors against the flown trajectory as qfc.metrics.tracking_errors computes them from the truth log
  (x, y, z, psi wrapped), their RMS over t >= ``rms_from`` (metrics.index_table's ``rms``) and the peak ||e_xi||;
- the flight is lost when |roll| or |pitch| passes ``lost_tilt_deg`` (qfc.studies.flights.lost), at the first
  tick past it (``lost_at_s``);
- fault diagnosis by qfc.studies.fd_report.score_flight, the scoring of ``qfc report fd`` (false alarms in
  fault-free time apart from wrong-rotor alarms; a lost vehicle up to its loss: what a tumbling vehicle's residuals
  raise is no diagnosis), on the flight's gamma (truth), detection flag (40) and alarms A_i kept only at the ticks
  where one of them changes (plus the first and the last tick): every quantity score_flight derives (windows, edges,
  the first sample after an onset with a flag set, the flag before an onset) sits on such a tick, so the scores are
  those of the full series (tests/test_campaign.py checks it against ``qfc report fd``'s own flights);
- the supervisor's outcome: the final mode and the first rotor given up.

Chunks run in ``jobs`` local processes (concurrent.futures) or on a Dask distributed cluster (``--cluster``; the
``cluster`` extra, imported only then). The workers of a cluster must have this qfc installed; a scenario given
as a path must exist at the same path there.
"""

from __future__ import annotations

import csv
import itertools
import json
import math
import os
import queue as queue_module
import time
from collections.abc import Callable, Iterable
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from qfc.argtypes import OptionError
from qfc.config import ConfigError, Section, load_toml, merge, resolve
from qfc.metrics import LOST_TILT_DEG
from qfc.scenario import COMPANION_TABLES, PLANT_TABLES

CAMPAIGN_DIR = "campaigns"  # configs/campaigns/
CAMPAIGN_KEYS = {"name", "scenario", "companion", "duration", "batch", "rms_from", "lost_tilt_deg"}
SEED_KEYS = {"first", "count", "list"}
FAULT_AXES = ("fault_rotor", "fault_loe", "fault_at", "fault_until")
NAMED_AXES = ("vehicle_draw", *FAULT_AXES, "sinusoid_scale", "gust_scale")
DEFAULT_BATCH = 250
PROGRESS_TICKS = 250  # a worker reports its progress every this many steps

# The results table's columns, before and after the sweep axes' own.
HEAD_COLUMNS = ("flight", "scenario", "companion", "seed", "vehicle_draw")
RESULT_COLUMNS = (
    "rms_x", "rms_y", "rms_z", "rms_psi", "peak_error_m", "max_tilt_deg", "lost", "final_mode", "rotor_given_up",
    "lost_at_s", "faults", "detect_s", "detect_was_on", "isolate_s", "isolated", "isolate_max_s", "false_alarms",
    "false_alarm_first_s", "false_alarm_s", "wrong_rotor_alarms", "false_detections", "dropouts",
)


class CampaignError(ConfigError):
    """A campaign spec that cannot be flown (an unknown key, a bad axis); one line naming the file and key."""


@dataclass(frozen=True)
class Axis:
    """One sweep axis: its name as written in [sweep] and its values."""

    name: str
    values: tuple[Any, ...]


@dataclass
class CampaignSpec:
    """A loaded campaign spec (module docstring; the keys in docs/campaigns.md)."""

    name: str
    source: str
    scenario: str
    companion: str | None
    duration: float
    seeds: list[int]
    batch: int = DEFAULT_BATCH
    rms_from: float = 5.0
    lost_tilt_deg: float = LOST_TILT_DEG
    axes: list[Axis] = field(default_factory=list)
    plant_overrides: dict[str, Any] = field(default_factory=dict)
    companion_overrides: dict[str, Any] = field(default_factory=dict)


@dataclass(frozen=True)
class FlightPlan:
    """One flight of a campaign: its index, seed, vehicle draw (None: the configs'), its sweep values and the
    overrides of either side it flies with (the vehicle draw left out)."""

    index: int
    seed: int
    draw: int | None
    params: tuple[tuple[str, Any], ...]
    companion_overrides: dict[str, Any]
    plant_overrides: dict[str, Any]

    @property
    def group(self) -> str:
        """Flights with the same group fly in one batch flight."""
        return json.dumps([self.companion_overrides, self.plant_overrides], sort_keys=True)


@dataclass(frozen=True)
class Chunk:
    """One batch flight of a campaign: consecutive flights of one group (picklable: a Dask task's argument)."""

    number: int
    scenario: str
    companion: str | None
    duration: float
    rms_from: float
    lost_tilt_deg: float
    flights: tuple[FlightPlan, ...]
    progress_topic: str = ""  # on a Dask worker: the event topic its progress goes to (Client.subscribe_topic)

    @property
    def seeds(self) -> list[int]:
        return [f.seed for f in self.flights]


# ---------------------------------------------------------------------------------------------------- the spec


def _scenario_path(name: str) -> str:
    """A scenario given as a path made absolute (workers may start elsewhere); a bare name kept as it is."""
    p = Path(name)
    return str(p.resolve()) if (p.suffix == ".toml" or p.exists()) else name


def load_campaign(path: str | Path) -> CampaignSpec:
    """Read and check a campaign spec (a path, or a name under configs/campaigns/)."""
    from qfc.scenario import load_scenario

    file = resolve(path, CAMPAIGN_DIR)
    src = str(file)
    data = load_toml(file)
    unknown = set(data) - {"campaign", "seeds", "sweep", "overrides"}
    if unknown:
        raise CampaignError(f"{src} [{sorted(unknown)[0]}]: unknown table (known: campaign, seeds, sweep, overrides)")
    head = Section(data.get("campaign"), src, ("campaign",))
    try:
        head.check_known(CAMPAIGN_KEYS)
        scenario = _scenario_path(head.string("scenario"))
        scn = load_scenario(scenario)
        companion = head.string("companion", "") or None
        duration = head.number("duration", scn.duration, lo=0.0, lo_open=True)
        rms_from = head.number("rms_from", 5.0, lo=0.0)
        spec = CampaignSpec(
            name=head.string("name", file.stem), source=src, scenario=scenario, companion=companion,
            duration=duration, seeds=_seeds(Section(data.get("seeds"), src, ("seeds",))),
            batch=head.integer("batch", DEFAULT_BATCH, lo=1), rms_from=rms_from,
            lost_tilt_deg=head.number("lost_tilt_deg", LOST_TILT_DEG, lo=0.0, lo_open=True, hi=180.0),
            axes=_axes(Section(data.get("sweep"), src, ("sweep",))),
        )
    except CampaignError:
        raise
    except ConfigError as exc:
        raise CampaignError(str(exc)) from None
    if rms_from >= duration:
        raise CampaignError(f"{head.where} rms_from: {rms_from:g} s leaves nothing of a {duration:g} s flight")
    over = Section(data.get("overrides"), src, ("overrides",))
    over.check_known({"plant", "companion"})
    for side, known in (("plant", PLANT_TABLES), ("companion", COMPANION_TABLES)):
        table = Section(over.table.get(side), src, ("overrides", side))
        bad = sorted(set(table.table) - set(known))
        if bad:
            raise CampaignError(f"{table.where} {bad[0]}: unknown table (known: {', '.join(known)})")
    spec.plant_overrides = dict(over.table.get("plant", {}))
    spec.companion_overrides = dict(over.table.get("companion", {}))
    return spec


def _seeds(s: Section) -> list[int]:
    s.check_known(SEED_KEYS)
    if "list" in s.table:
        if {"first", "count"} & set(s.table):
            raise CampaignError(f"{s.where} list: give either list or first/count, not both")
        items = s.table["list"]
        if not isinstance(items, list) or not items:
            raise CampaignError(f"{s.where} list: must be a non-empty array of seeds, got {items!r}")
        seeds = [Section({"list": v}, s.source, s.path).integer("list", lo=0, hi=2**32 - 1) for v in items]
        if len(set(seeds)) != len(seeds):
            raise CampaignError(f"{s.where} list: a seed appears twice")
        return seeds
    first = s.integer("first", 1, lo=0, hi=2**32 - 1)
    count = s.integer("count", lo=1)
    if first + count - 1 > 2**32 - 1:
        raise CampaignError(f"{s.where} count: seeds past 2^32 - 1")
    return list(range(first, first + count))


def _axes(s: Section) -> list[Axis]:
    axes = []
    for name, values in s.table.items():
        where = f"{s.where} {name}"
        if not isinstance(values, list) or not values:
            raise CampaignError(f"{where}: an axis is a non-empty array of values, got {values!r}")
        if name not in NAMED_AXES:
            side, _, rest = name.partition(".")
            table = rest.split(".")[0]
            known = PLANT_TABLES if side == "plant" else COMPANION_TABLES if side == "companion" else ()
            if not known or "." not in rest or table not in known or not all(rest.split(".")):
                raise CampaignError(f"{where}: unknown axis (known: {', '.join(NAMED_AXES)}, or a dotted path "
                                    "\"plant.TABLE.KEY\" / \"companion.TABLE.KEY\" with TABLE one of the "
                                    "scenario tables)")
        for v in values:
            _check_value(name, v, where)
        if len({json.dumps(v, sort_keys=True) for v in values}) != len(values):
            raise CampaignError(f"{where}: a value appears twice")
        axes.append(Axis(name, tuple(values)))
    names = {a.name for a in axes}
    if names & set(FAULT_AXES) and not {"fault_rotor", "fault_loe"} <= names:
        raise CampaignError(f"{s.where}: a fault sweep needs both fault_rotor and fault_loe "
                            f"(given: {', '.join(sorted(names & set(FAULT_AXES)))})")
    return axes


def _check_value(name: str, v: Any, where: str) -> None:
    number = isinstance(v, int | float) and not isinstance(v, bool)
    if name == "vehicle_draw" and not (isinstance(v, int) and not isinstance(v, bool) and v >= 0):
        raise CampaignError(f"{where}: a vehicle draw is an integer >= 0 (0: the nominal vehicle), got {v!r}")
    if name == "fault_rotor" and not (isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= 4):
        raise CampaignError(f"{where}: a rotor is 1..4, got {v!r}")
    if name == "fault_loe" and not (number and 0.0 <= v <= 1.0):
        raise CampaignError(f"{where}: a loss of effectiveness is in [0, 1] (0: no fault), got {v!r}")
    if name in ("fault_at", "fault_until") and not (number and math.isfinite(v) and v >= 0):
        raise CampaignError(f"{where}: a time in s >= 0, got {v!r}")
    if name in ("sinusoid_scale", "gust_scale") and not (number and math.isfinite(v)):
        raise CampaignError(f"{where}: a scale is a finite number, got {v!r}")


def plan(spec: CampaignSpec) -> list[FlightPlan]:
    """The campaign's flights: the Cartesian product of the axes and the seeds (innermost)."""
    from sitl.faults import FaultSchedule

    out = []
    combos = itertools.product(*(a.values for a in spec.axes)) if spec.axes else [()]
    for combo in combos:
        params = tuple(zip((a.name for a in spec.axes), combo, strict=True))
        values = dict(params)
        plant: dict[str, Any] = {}
        companion: dict[str, Any] = {}
        for name, v in params:
            if name == "sinusoid_scale":
                plant = merge(plant, {"disturbances": {"sinusoid_scale": v}})
            elif name == "gust_scale":
                plant = merge(plant, {"gusts": {"drag_gain": v}})
            elif name.startswith(("plant.", "companion.")):
                side, *keys = name.split(".")
                nested: Any = v
                for key in reversed(keys):
                    nested = {key: nested}
                if side == "plant":
                    plant = merge(plant, nested)
                else:
                    companion = merge(companion, nested)
        if "fault_loe" in values:
            fault = {"rotor": values["fault_rotor"], "loe": values["fault_loe"], "at": values.get("fault_at", 0.0)}
            if values.get("fault_until") is not None:
                fault["until"] = values["fault_until"]
            reason = FaultSchedule.check(fault["rotor"], fault["loe"], fault["at"], fault.get("until"))
            if reason:
                what = ", ".join(f"{k} = {json.dumps(v)}" for k, v in params)
                raise CampaignError(f"{spec.source} [sweep]: the fault of the flights with {what}: {reason}")
            plant["faults"] = [fault] if fault["loe"] > 0 else []  # replaces the scenario's [[faults]]
        companion = merge(spec.companion_overrides, companion)
        plant = merge(spec.plant_overrides, plant)
        draw = values.get("vehicle_draw")
        for seed in spec.seeds:
            out.append(FlightPlan(len(out), seed, draw, params, companion, plant))
    return out


def chunks(spec: CampaignSpec, flights: list[FlightPlan], batch: int | None = None) -> list[Chunk]:
    """The batch flights: the flights of each group (in order of first appearance) cut into runs of at most
    ``batch`` (default: the spec's) consecutive flights."""
    size = batch or spec.batch
    groups: dict[str, list[FlightPlan]] = {}
    for f in flights:
        groups.setdefault(f.group, []).append(f)
    out = []
    for members in groups.values():
        for i in range(0, len(members), size):
            out.append(Chunk(len(out), spec.scenario, spec.companion, spec.duration, spec.rms_from,
                             spec.lost_tilt_deg, tuple(members[i:i + size])))
    return out


def check_chunks(spec: CampaignSpec, todo: list[Chunk]) -> float:
    """Build the plant and the companion of every group once (one vehicle, here): a bad override fails now, in
    one line, and not in a worker after minutes. Returns the plant's step (s)."""
    from qfc.sim import build

    seen = set()
    step = 0.002
    for c in todo:
        f = c.flights[0]
        if f.group in seen:
            continue
        seen.add(f.group)
        try:
            plant, _ = build(c.scenario, [f.seed], c.duration, c.companion, f.companion_overrides,
                             _plant_overrides((f,)))
            step = plant.cfg.step
        except (ConfigError, ValueError) as exc:
            what = ", ".join(f"{k} = {json.dumps(v)}" for k, v in f.params) or "no sweep values"
            raise CampaignError(f"{spec.source}: flight {f.index} ({what}): {exc}") from None
    return step


def _plant_overrides(flights: tuple[FlightPlan, ...]) -> dict[str, Any]:
    """The plant overrides of one batch flight of ``flights`` (one group) with the vehicles' draws (one each),
    as fly_batch takes them."""
    base = flights[0].plant_overrides
    if all(f.draw is None for f in flights):
        return base
    draws = [0 if f.draw is None else f.draw for f in flights]
    return merge(base, {"plant": {"vehicle_draw": draws}})


# ------------------------------------------------------------------------------------------------ flying, scoring


class ChunkScorer:
    """``on_tick`` of a chunk's batch flight: accumulates what the results row needs, vectorized over vehicles
    (module docstring)."""

    def __init__(self, n: int, trajectory: Any, rms_from: float,
                 progress: Callable[[int], None] | None = None, lost_tilt_deg: float = LOST_TILT_DEG):
        self.n, self.trajectory, self.rms_from = n, trajectory, rms_from
        self.lost_tilt = float(np.deg2rad(lost_tilt_deg))
        self.lost_at = np.full(n, np.nan)  # sim time of the first tick past lost_tilt_deg (NaN: never)
        self.sq = np.zeros((n, 4))  # sums of e_x^2, e_y^2, e_z^2, e_psi^2 over t >= rms_from
        self.samples = 0
        self.peak = np.zeros(n)  # max ||e_xi|| over t >= rms_from
        self.tilt = np.zeros(n)  # max(|phi|, |theta|) over the flight, rad
        self.ticks = 0
        self.events: list[list[tuple[int, float, np.ndarray, np.ndarray]]] = [[] for _ in range(n)]
        self.gamma: np.ndarray | None = None
        self.flags: np.ndarray | None = None
        self.last_t = 0.0
        self.mode: np.ndarray | None = None
        self.given_up = np.zeros(n, dtype=int)
        self.progress = progress

    def __call__(self, record: Any, plant: Any) -> None:
        n, k = self.n, self.ticks
        s = plant.state
        t = plant.t  # the truth log's time, as qfc.metrics uses it
        if t >= self.rms_from:
            p, _, _, psi_ref, _, _ = self.trajectory.point(t)
            e = s[:, 0:3] - p
            self.sq[:, 0:3] += e * e
            epsi = np.angle(np.exp(1j * (s[:, 8] - psi_ref)))
            self.sq[:, 3] += epsi * epsi
            np.maximum(self.peak, np.sqrt(e[:, 0] ** 2 + e[:, 1] ** 2 + e[:, 2] ** 2), out=self.peak)
            self.samples += 1
        tilt = np.maximum(np.abs(s[:, 6]), np.abs(s[:, 7]))
        np.maximum(self.tilt, tilt, out=self.tilt)
        newly_lost = (tilt > self.lost_tilt) & np.isnan(self.lost_at)
        if newly_lost.any():
            self.lost_at[newly_lost] = record.measurement.t  # the tick's time, as the diagnosis is stamped
        gamma = plant.gamma
        flags = np.empty((n, 5), dtype=bool)
        d = record.diagnosis
        if d is not None:
            flags[:, 0] = d.detected
            flags[:, 1:] = d.alarms
        else:
            flags[:] = False
        tm = record.measurement.t  # the diagnoser's time, as qfc report fd scores it
        if self.gamma is None:
            changed: Iterable[int] = range(n)
        elif not (np.array_equal(gamma, self.gamma) and np.array_equal(flags, self.flags)):
            changed = np.flatnonzero((gamma != self.gamma).any(axis=1) | (flags != self.flags).any(axis=1))
        else:
            changed = ()
        for i in changed:
            self.events[i].append((k, tm, gamma[i].copy(), flags[i].copy()))
        self.gamma, self.flags, self.last_t = gamma.copy(), flags, tm
        dec = record.decision
        if dec is not None:
            self.mode = dec.mode
            failed = dec.failed_rotor
            self.given_up = np.where((self.given_up == 0) & (failed != 0), failed, self.given_up)
        self.ticks = k + 1
        if self.progress is not None and self.ticks % PROGRESS_TICKS == 0:
            self.progress(PROGRESS_TICKS * n)

    def flight(self, i: int, seed: int) -> Any:
        """Vehicle i's diagnosis as a qfc.studies.fd_flights.Flight on its change ticks (module docstring)."""
        from qfc.studies.fd_flights import Flight

        ev = list(self.events[i])
        if ev and ev[-1][0] != self.ticks - 1:  # the last tick, with the values it held
            ev.append((self.ticks - 1, self.last_t, self.gamma[i].copy(), self.flags[i].copy()))
        m = len(ev)
        t = np.array([e[1] for e in ev])
        gamma = np.array([e[2] for e in ev]).reshape(m, 4)
        flags = np.array([e[3] for e in ev]).reshape(m, 5)
        zeros = np.zeros((m, 4))
        lost = None if np.isnan(self.lost_at[i]) else float(self.lost_at[i])
        return Flight(seed, t, zeros, zeros, flags[:, 0], flags[:, 1:], zeros, zeros, gamma, {}, 0.0,
                      lost_at=lost), np.array([e[0] for e in ev] + [self.ticks])

    def row(self, i: int, seed: int, period: float, tilt_deg: float) -> dict[str, Any]:
        """The results of vehicle i (RESULT_COLUMNS)."""
        from qfc.studies.fd_report import score_flight
        from qfc.supervisor.modes import MODES

        f, ticks = self.flight(i, seed)
        sc = score_flight(f)
        healthy_alarm = f.alarms & (f.gamma == 0)
        if sc["lost_at"] is not None:  # scored up to the loss
            healthy_alarm = healthy_alarm & (f.t < sc["lost_at"])[:, None]
        false_alarm_s = float(np.sum(healthy_alarm.sum(axis=1) * np.diff(ticks))) * period
        rms = np.sqrt(self.sq[i] / self.samples) if self.samples else np.full(4, np.nan)
        onsets = sc["onsets"]
        iso = [o["isolate"] for o in onsets if o["isolate"] is not None]
        first = onsets[0] if onsets else None
        tilt = float(np.rad2deg(self.tilt[i]))
        return {
            "rms_x": float(rms[0]), "rms_y": float(rms[1]), "rms_z": float(rms[2]), "rms_psi": float(rms[3]),
            "peak_error_m": float(self.peak[i]), "max_tilt_deg": tilt, "lost": tilt > tilt_deg,
            "lost_at_s": sc["lost_at"],
            "final_mode": "none" if self.mode is None else MODES[int(self.mode[i])],
            "rotor_given_up": int(self.given_up[i]),
            "faults": len(onsets),
            "detect_s": None if first is None else first["detect"],
            "detect_was_on": None if first is None else first["detect_was_on"],
            "isolate_s": None if first is None else first["isolate"],
            "isolated": len(iso), "isolate_max_s": max(iso) if iso else None,
            "false_alarms": len(sc["false_alarms"]),
            "false_alarm_first_s": min((x for _, x in sc["false_alarms"]), default=None),
            "false_alarm_s": false_alarm_s, "wrong_rotor_alarms": len(sc["wrong_rotor"]),
            "false_detections": len(sc["false_detections"]), "dropouts": len(sc["dropouts"]),
        }


_PROGRESS: Any = None  # a worker process's progress queue (ProcessPoolExecutor initializer)


def _set_progress_queue(q: Any) -> None:
    global _PROGRESS
    _PROGRESS = q


def fly_chunk(chunk: Chunk, progress: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """Fly one chunk as a batch flight and score it: one row per flight (HEAD_COLUMNS, the axes,
    RESULT_COLUMNS). ``progress(vehicle_steps)`` now and then (in a pool's worker: its progress queue)."""
    from qfc import registry
    from qfc.loop import scenario_companion
    from qfc.scenario import load_scenario
    from qfc.studies.batch import fly_batch

    if progress is None and _PROGRESS is not None:
        q = _PROGRESS

        def progress(steps: int) -> None:
            q.put(steps)
    elif progress is None and chunk.progress_topic:
        from distributed import get_worker

        worker, topic = get_worker(), chunk.progress_topic

        def progress(steps: int) -> None:
            worker.log_event(topic, steps)

    scn = load_scenario(chunk.scenario)
    first = chunk.flights[0]
    companion = chunk.companion or scn.companion
    ccfg, src = scenario_companion(scn, chunk.companion, first.companion_overrides)
    trajectory = registry.build("trajectory", Section(ccfg, src).sub("trajectory"), 1)
    scorer = ChunkScorer(len(chunk.flights), trajectory, chunk.rms_from, progress, chunk.lost_tilt_deg)
    plant_overrides = _plant_overrides(chunk.flights)
    flight = fly_batch(chunk.scenario, chunk.seeds, chunk.duration, chunk.companion, first.companion_overrides,
                       plant_overrides, keep_truth=False, on_tick=scorer)
    rest = (flight.steps - PROGRESS_TICKS * (scorer.ticks // PROGRESS_TICKS)) * len(chunk.flights)
    if progress is not None and rest > 0:
        progress(rest)
    draws = flight.plant.draws
    rows = []
    for i, f in enumerate(chunk.flights):
        row: dict[str, Any] = {"flight": f.index, "scenario": scn.name, "companion": companion, "seed": f.seed,
                               "vehicle_draw": int(draws[i])}
        row.update({name: value for name, value in f.params if name != "vehicle_draw"})
        row.update(scorer.row(i, f.seed, flight.plant.cfg.step, chunk.lost_tilt_deg))
        rows.append(row)
    return rows


# ----------------------------------------------------------------------------------------------------- running


@dataclass
class CampaignResult:
    """A campaign's rows (sorted by flight), where they were written and what it cost."""

    spec: CampaignSpec
    rows: list[dict[str, Any]]
    columns: list[str]
    wall_s: float
    vehicle_steps: int
    out: Path | None = None
    where: str = ""

    @property
    def vehicle_steps_per_s(self) -> float:
        return self.vehicle_steps / self.wall_s if self.wall_s > 0 else float("inf")


def columns(spec: CampaignSpec) -> list[str]:
    return [*HEAD_COLUMNS, *(a.name for a in spec.axes if a.name != "vehicle_draw"), *RESULT_COLUMNS]


def cluster_client(address: str) -> Any:
    """A Dask distributed Client of the cluster at ``address`` (tcp://HOST:PORT); an OptionError of --cluster
    (one line) if dask is not installed or no scheduler answers."""
    try:
        from distributed import Client
    except ImportError:
        raise OptionError("--cluster", "needs Dask distributed, which is not installed: python3 -m pip install "
                          "'qfc[cluster]' (or 'dask[distributed]')") from None
    try:
        return Client(address, timeout="10s")
    except (OSError, TimeoutError) as exc:
        raise OptionError("--cluster", f"no Dask scheduler answers at {address}: {exc}") from None


def run_chunks(todo: list[Chunk], jobs: int = 1, client: Any = None,
               advance: Callable[[int], None] | None = None) -> list[dict[str, Any]]:
    """Fly the chunks: in this process (jobs 1), in ``jobs`` processes, or on a Dask ``client``'s cluster; the
    rows of all of them, in any order. ``advance(vehicle_steps)`` as they progress."""
    advance = advance or (lambda _steps: None)
    rows: list[dict[str, Any]] = []
    if client is not None:
        import uuid

        from distributed import as_completed

        topic = f"qfc-campaign-{uuid.uuid4().hex}"
        client.subscribe_topic(topic, lambda event: advance(event[1]))
        futures = client.map(fly_chunk, [replace(c, progress_topic=topic) for c in todo], pure=False)
        try:
            for fut in as_completed(futures):
                rows += fut.result()
        finally:
            client.cancel(futures)
            client.unsubscribe_topic(topic)
        return rows
    if jobs <= 1 or len(todo) == 1:
        for c in todo:
            rows += fly_chunk(c, advance)
        return rows
    import multiprocessing as mp

    q = mp.get_context().Queue()
    with ProcessPoolExecutor(max_workers=min(jobs, len(todo)), initializer=_set_progress_queue,
                             initargs=(q,)) as pool:
        pending = {pool.submit(fly_chunk, c) for c in todo}
        try:
            while pending:
                done, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                _drain(q, advance)
                for fut in done:
                    rows += fut.result()
        except BaseException:  # a failed chunk, Ctrl-C: drop what has not started, do not wait for it
            pool.shutdown(wait=False, cancel_futures=True)
            raise
        _drain(q, advance)
    return rows


def _drain(q: Any, advance: Callable[[int], None]) -> None:
    while True:
        try:
            advance(q.get_nowait())
        except queue_module.Empty:
            return


def run_campaign(spec: CampaignSpec, jobs: int | None = None, batch: int | None = None, cluster: str | None = None,
                 out: Path | None = None, limit: int | None = None, show_progress: bool = True) -> CampaignResult:
    """Fly ``spec`` (its first ``limit`` flights), write the table to ``out`` (CSV; Parquet for a .parquet name,
    which needs pyarrow) and return the result. ``jobs`` default: every core."""
    flights = plan(spec)[:limit] if limit else plan(spec)
    todo = chunks(spec, flights, batch)
    if out is not None:
        check_out(out)
    step = check_chunks(spec, todo)
    client = cluster_client(cluster) if cluster else None
    jobs = jobs or _cores()
    steps_per_flight = int(round(spec.duration / step))
    total = sum(len(c.flights) for c in todo) * steps_per_flight
    where = f"Dask cluster {cluster}" if client is not None else \
        (f"{min(jobs, len(todo))} local processes" if jobs > 1 and len(todo) > 1 else "this process")
    print(f"qfc campaign: {spec.name}: {len(flights)} flights of {Path(spec.scenario).stem}, {spec.duration:g} s "
          f"each, in {len(todo)} batch flights of <= {batch or spec.batch} vehicles, on {where}", flush=True)
    start = time.perf_counter()
    try:
        rows = _with_progress(lambda advance: run_chunks(todo, jobs, client, advance), total, show_progress)
    finally:
        if client is not None:
            client.close()
    wall = time.perf_counter() - start
    rows.sort(key=lambda r: r["flight"])
    result = CampaignResult(spec, rows, columns(spec), wall, total, out, where)
    if out is not None:
        write_table(result, out)
    return result


def _cores() -> int:
    """The cores this process may run on (its CPU affinity where the OS has one)."""
    affinity = getattr(os, "sched_getaffinity", None)
    return len(affinity(0)) if affinity is not None else (os.cpu_count() or 1)


def _with_progress(work: Callable[[Callable[[int], None]], list[dict[str, Any]]], total: int,
                   show: bool) -> list[dict[str, Any]]:
    """Run ``work(advance)`` under a rich progress line (vehicle-steps, elapsed, ETA) on stderr; where stderr is
    no terminal (a log file), a plain line every 15 s instead. ``advance`` may be called from any thread (a Dask
    client's event loop); whatever it did not count is counted when ``work`` returns."""
    if not show:
        return work(lambda _steps: None)
    import sys
    import threading

    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    lock, start, state = threading.Lock(), time.perf_counter(), {"done": 0, "shown": 0.0}
    console = Console(stderr=True)
    bar = None if not console.is_terminal else Progress(
        TextColumn("vehicle-steps"), BarColumn(), MofNCompleteColumn(), TextColumn("elapsed"), TimeElapsedColumn(),
        TextColumn("ETA"), TimeRemainingColumn(), console=console)
    task = bar.add_task("campaign", total=total) if bar is not None else None

    def advance(steps: int) -> None:
        with lock:
            steps = min(steps, total - state["done"])
            if steps <= 0:
                return
            state["done"] += steps
            if bar is not None:
                bar.advance(task, steps)
                return
            now = time.perf_counter() - start
            if now - state["shown"] >= 15.0 or state["done"] >= total:
                state["shown"] = now
                rate = state["done"] / now if now > 0 else 0.0
                eta = (total - state["done"]) / rate if rate > 0 else float("nan")
                print(f"[campaign] {state['done']:,} of {total:,} vehicle-steps ({100 * state['done'] / total:.0f} %"
                      f"), {now:.0f} s, {rate:,.0f}/s, ETA {eta:.0f} s", file=sys.stderr, flush=True)

    if bar is not None:
        bar.start()
    try:
        rows = work(advance)
        advance(total)  # what the workers' reports did not count (events still under way)
        return rows
    finally:
        if bar is not None:
            bar.stop()


def _cell(value: Any) -> Any:
    """A CSV cell: None empty, floats as repr (round trip), lists/tables as JSON."""
    if value is None:
        return ""
    if isinstance(value, bool | np.bool_):
        return "true" if value else "false"
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list | dict | tuple):
        return json.dumps(value, sort_keys=True)
    return value


def check_out(out: Path) -> None:
    """``--out`` can be written (before any flight): its folder is made; a .parquet name needs pyarrow."""
    if out.suffix == ".parquet":
        try:
            import pyarrow  # noqa: F401
        except ImportError:
            raise OptionError("--out", f"{out}: a .parquet table needs pyarrow, which is not installed; "
                              "name a .csv file") from None
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        existed = out.exists()
        with out.open("a"):
            pass
        if not existed:
            out.unlink()
    except OSError as exc:
        raise OptionError("--out", f"cannot write {out}: {exc.strerror or exc}") from None


def write_table(result: CampaignResult, out: Path) -> None:
    """The rows as CSV (stdlib csv), or Parquet for a ``.parquet`` name (pyarrow)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    if out.suffix == ".parquet":
        import pyarrow as pa
        import pyarrow.parquet as pq

        table = {c: [_cell(r.get(c)) if isinstance(r.get(c), list | dict | tuple) else r.get(c)
                     for r in result.rows] for c in result.columns}
        pq.write_table(pa.table(table), out)
        return
    with out.open("w", newline="") as f:
        w = csv.writer(f)
        w.writerow(result.columns)
        for r in result.rows:
            w.writerow([_cell(r.get(c)) for c in result.columns])


def summary(result: CampaignResult) -> str:
    """The summary printed at the end: flights, lost, false alarms, detection where there were faults, RMS."""
    rows = result.rows
    n = len(rows)
    lost = sum(bool(r["lost"]) for r in rows)
    fa = sum(r["false_alarms"] for r in rows)
    fa_flights = sum(r["false_alarms"] > 0 for r in rows)
    fdet = sum(r["false_detections"] for r in rows)
    lines = [f"flights {n}, lost {lost} (tilt > {result.spec.lost_tilt_deg:g} deg)",
             f"false alarms (A_i rising in fault-free time, before any loss): {fa} in total, {fa_flights} of {n} "
             f"flights with any; healthy rotors alarmed {sum(r['false_alarm_s'] for r in rows):.2f} s in all; "
             f"wrong-rotor alarms {sum(r['wrong_rotor_alarms'] for r in rows)}; false detections (flag (40) with "
             f"every gamma_i = 0): {fdet}"]
    faulty = [r for r in rows if r["faults"]]
    if faulty:
        det = [r["detect_s"] for r in faulty if r["detect_s"] is not None]
        iso = [r["isolate_s"] for r in faulty if r["isolate_s"] is not None]
        onsets = sum(r["faults"] for r in faulty)
        lines.append(f"faulty flights {len(faulty)} ({onsets} onsets): isolated {sum(r['isolated'] for r in faulty)}"
                     f" of {onsets} onsets; first onset detected in {len(det)} flights" +
                     (f" (delay mean {np.mean(det):.3f} s, max {np.max(det):.3f} s)" if det else "") +
                     f", isolated in {len(iso)}" +
                     (f" (delay mean {np.mean(iso):.3f} s, median {np.median(iso):.3f} s, max {np.max(iso):.3f} s)"
                      if iso else ""))
    modes: dict[str, int] = {}
    for r in rows:
        modes[r["final_mode"]] = modes.get(r["final_mode"], 0) + 1
    given = sum(r["rotor_given_up"] > 0 for r in rows)
    lines.append("final modes: " + ", ".join(f"{k} {v}" for k, v in sorted(modes.items()))
                 + f"; a rotor given up in {given} flights")
    ok = [r for r in rows if not r["lost"]]
    if ok:
        lines.append(f"RMS over t >= {result.spec.rms_from:g} s, mean over the {len(ok)} flights not lost: " +
                     ", ".join(f"{a} {np.mean([r['rms_' + a] for r in ok]):.4f} {'rad' if a == 'psi' else 'm'}"
                               for a in ("x", "y", "z", "psi")) +
                     f"; peak position error max {max(r['peak_error_m'] for r in ok):.4f} m")
    lines.append(f"wall {result.wall_s:.1f} s on {result.where}: {result.vehicle_steps:,} vehicle-steps, "
                 f"{result.vehicle_steps_per_s:,.0f} vehicle-steps/s" +
                 (f"; table {result.out}" if result.out is not None else ""))
    return "\n".join(lines)


def default_out(spec: CampaignSpec) -> Path:
    return Path("runs") / f"campaign-{spec.name}-{time.strftime('%Y%m%d-%H%M%S')}.csv"


def read_table(path: Path) -> list[dict[str, str]]:
    """A results CSV's rows as strings (for comparing tables)."""
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


def run_cli(spec_path: str, jobs: int | None, batch: int | None, cluster: str | None, out: Path | None,
            limit: int | None) -> int:
    """``qfc campaign`` (qfc.cli's thin handler calls this): flies, writes the table, prints the summary."""
    spec = load_campaign(spec_path)
    out = out or default_out(spec)
    result = run_campaign(spec, jobs, batch, cluster, out, limit)
    print(summary(result), flush=True)
    return 0

