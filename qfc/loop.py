"""The companion's loop: pose in -> observer -> position and attitude control -> allocation -> thrusts out.

:class:`FlightStack` is the per-tick pipeline over N vehicles with no I/O (the real-time process runs it
with N = 1; a batch runner can run many vehicles through the same code). :class:`Companion` puts it on
the wire: it receives ATT_POS_MOCAP, converts frames (qfc.wire), checks each pose (qfc.pose_gate) before
anything else sees it, ticks the stack and answers with HIL_ACTUATOR_CONTROLS, in lockstep or in real time;
without accepted poses it coasts and flies the pose-loss failsafe (qfc.failsafe). It exits 0 when the
plant says the flight is over (or at ``duration``), 2 when no plant ever answered, 3 when it lost the plant.
Telemetry taps the loop through ``taps``: callables that receive each :class:`TickRecord` and must not block.
"""

from __future__ import annotations

import copy
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from qfc import registry
from qfc.actuators import RotorModel
from qfc.config import ConfigError, Section, load_toml, merge, resolve
from qfc.failsafe import LAND, LANDED, PoseLossFailsafe
from qfc.messages import (
    AttitudeReference,
    Diagnosis,
    FaultEstimate,
    Measurement,
    Reference,
    RotorThrusts,
    StateEstimate,
    SupervisorDecision,
    Wrench,
)
from qfc.model import QBall2Params, load_vehicle, mixer_matrix
from qfc.observers.reacquire import REACQUIRE_WINDOW
from qfc.pose_gate import HeldPose, PoseGate, Prediction, predict
from qfc.realtime import LoopRuntime, LoopSettings
from qfc.scenario import Scenario, load_scenario
from qfc.supervisor.landing import trajectory_centre
from qfc.timing import LatencyRecord, StageTimes
from qfc.wire import mavlink as wire
from qfc.wire.frames import YawUnwrapper
from qfc.wire.mavlink import mavlink2


@dataclass
class TickRecord:
    """Everything one tick produced, as named messages (what telemetry sees)."""

    measurement: Measurement
    reference: Reference
    estimate: StateEstimate
    attitude_reference: AttitudeReference
    wrench: Wrench
    rotors: RotorThrusts
    diagnosis: Diagnosis | None = None
    fault_estimate: FaultEstimate | None = None
    decision: SupervisorDecision | None = None


MODULE_SECTIONS = ("trajectory", "observer", "position_controller", "attitude_controller", "allocation")
OPTIONAL_SECTIONS = ("diagnoser", "fault_estimator", "supervisor")
# Tables the Companion (the wire side) reads: qfc.pose_gate, qfc.failsafe; defaults when absent.
COMPANION_SECTIONS = ("pose_gate", "failsafe")
# A lockstep plant sends up to two poses ahead (sitl.server.LOCKSTEP_AHEAD) and, when an answer is lost, sends
# every unanswered pose again: the companion answers a resend of its last three poses; older ones are dropped as
# time going backwards.
RESEND_WINDOW = 3
# A step longer than this many periods is a gap in the poses: the estimators re-acquire (qfc.observers.reacquire).
GAP_PERIODS = 10


def tick_step(last_t: float | None, t: float, dt_nominal: float) -> tuple[float, bool]:
    """The step of a tick at sim time t after the last one at ``last_t`` (None: the first tick, one period),
    clamped to 1e-5 .. GAP_PERIODS periods, and whether it was longer: a gap in the poses, after which the
    observer and the diagnosers reacquire (:func:`reacquire_samples`)."""
    dt = dt_nominal if last_t is None else t - last_t
    return min(max(dt, 1e-5), GAP_PERIODS * dt_nominal), dt > GAP_PERIODS * dt_nominal


def reacquire_samples(dt_nominal: float) -> int:
    """Samples over which a module restarted after a gap settles (qfc.observers.reacquire's window)."""
    return max(1, int(round(REACQUIRE_WINDOW / dt_nominal)))


def companion_data(name: str | Path, seen: tuple[str, ...] = ()) -> tuple[Path, dict[str, Any]]:
    """A companion file's tables, its ``[companion]`` head resolved: ``base`` names a companion config whose
    tables this one starts from, ``tables_from`` ({TABLE: CONFIG}) takes a table whole from another; a table the
    file writes replaces the base's whole, not merged (a sequential [diagnoser] must not inherit the thesis
    diagnoser's ``bounds``)."""
    path = resolve(name, "companion")
    data = dict(load_toml(path))
    head = data.pop("companion", None)
    if head is None:
        return path, data
    if str(path) in seen:
        raise ConfigError(f"{path} [companion] base: a cycle ({' -> '.join(seen + (str(path),))})")
    if not isinstance(head, dict):
        raise ConfigError(f"{path} companion: must be a table ([companion] with base and/or tables_from)")
    sec = Section(head, str(path), ("companion",))
    sec.check_known({"base", "tables_from"})
    out: dict[str, Any] = {}
    if "base" in head:
        out = dict(companion_data(_referred(path, "base", sec.string("base")), seen + (str(path),))[1])
    sources = head.get("tables_from", {})
    if not isinstance(sources, dict):
        raise ConfigError(f"{path} [companion] tables_from: a table {{TABLE = \"CONFIG\"}}, got {sources!r}")
    for table, source in sources.items():
        if not isinstance(source, str) or not source:
            raise ConfigError(f"{path} [companion] tables_from.{table}: a companion config name, got {source!r}")
        other = companion_data(_referred(path, f"tables_from.{table}", source), seen + (str(path),))[1]
        if not isinstance(other.get(table), dict):
            raise ConfigError(f"{path} [companion] tables_from.{table}: {source} has no [{table}] table")
        out[table] = other[table]
    out.update(data)
    return path, out


def _referred(path: Path, key: str, name: str) -> Path:
    """The file a ``[companion]`` key names; a missing one is reported with the file that asked for it."""
    referred = resolve(name, "companion")
    if not referred.is_file():
        raise ConfigError(f"{path} [companion] {key} = {name!r}: no such config file ({referred})")
    return referred


def companion_config(
    name: str | Path = "default", overrides: dict[str, Any] | None = None
) -> tuple[dict[str, Any], str]:
    """A companion config (:func:`companion_data`) with ``overrides`` merged in, and its file's path."""
    path, data = companion_data(name)
    return merge(data, overrides or {}), str(path)


def scenario_companion(scn: Scenario, name: str | Path | None = None,
                       overrides: dict[str, Any] | None = None) -> tuple[dict[str, Any], str]:
    """The companion config ``name`` (default: the scenario's own) with the scenario's companion tables and then
    ``overrides`` merged in, and its file's path. The scenario's [trajectory] is its flight and always applies. Its
    table for one of the companion's own modules (a table with a ``type``: observer, laws, diagnoser, ...) is
    written for one module, the type it names or else its own companion's: where the companion flown has another
    type there (``bounds`` of the thesis's diagnoser given to a sequential one), the table is left out, with a note
    on stderr once per process."""
    path, data = companion_data(name or scn.companion)
    tables = dict(scn.companion_overrides)
    if name is not None and resolve(name, "companion") != resolve(scn.companion, "companion"):
        own = companion_data(scn.companion)[1]
        for table, value in scn.companion_overrides.items():
            if table == "trajectory":
                continue
            mine, theirs = own.get(table), data.get(table)
            if not (isinstance(value, dict) and isinstance(theirs, dict) and "type" in theirs):
                continue
            written_for = value.get("type", mine.get("type") if isinstance(mine, dict) else None)
            if written_for is None or written_for == theirs["type"]:
                continue
            del tables[table]
            note = (f"scenario {scn.name}'s [{table}] is written for {written_for}; not applied to "
                    f"{Path(name).stem}'s {theirs['type']}")
            if note not in _WARNED:
                _WARNED.add(note)
                print(f"qfc: note: {note}", file=sys.stderr, flush=True)
    return merge(merge(data, tables), overrides or {}), str(path)


def build_stack(scenario: str | None, config: str | None, trajectory: str | None) -> tuple[FlightStack, float | None]:
    """The companion a flight flies (one vehicle): the config named (else the scenario's, else default) with the
    scenario's companion overrides and ``trajectory`` as its trajectory type, on the vehicle file its [vehicle]
    names; and the scenario's duration (None without a scenario)."""
    overrides = {"trajectory": {"type": trajectory}} if trajectory else {}
    duration = None
    if scenario:
        scn = load_scenario(scenario)
        duration = scn.duration
        cfg, source = scenario_companion(scn, config, overrides)
        source = f"{source} + {scn.source}"  # a bad key may come from either file: name both, as plant_config does
    else:
        cfg, source = companion_config(config or "default", overrides)
    vehicle = load_vehicle(cfg.get("vehicle", {}).get("name", "qball2"))
    return FlightStack(cfg, source, vehicle), duration


_WARNED: set[str] = set()  # the configuration warnings this process has printed (FlightStack)


def picture_quiet(diagnosis: Diagnosis | None, fast: FaultEstimate | None) -> bool:
    """Neither diagnoser says anything: no detection (40), no alarm, no suspected rotor (every vehicle)."""
    if diagnosis is not None and (np.any(diagnosis.detected) or np.any(diagnosis.alarms)):
        return False
    return fast is None or not np.any(fast.suspected)


class FlightStack:
    """Observer, controllers and allocation for N vehicles, built by name from a companion config."""

    def __init__(self, config: dict[str, Any], source: str, params: QBall2Params, n_vehicles: int = 1,
                 dt: float = 0.002, quiet: bool = False):
        self.p = params
        self.n = n_vehicles
        self.dt_nominal = dt
        root = Section(config, source)
        root.check_known(set(MODULE_SECTIONS) | set(OPTIONAL_SECTIONS) | set(COMPANION_SECTIONS)
                         | {"loop", "vehicle", "actuators"})
        self.rotor_model = RotorModel.from_config(root.sub("actuators"), n_vehicles)
        self.trajectory = registry.build("trajectory", root.sub("trajectory"), n_vehicles)
        self.observer = registry.build("observer", root.sub("observer"), params, n_vehicles, dt)
        self.position = registry.build("position_controller", root.sub("position_controller"), params,
                                       n_vehicles, dt)
        self.attitude = registry.build("attitude_controller", root.sub("attitude_controller"), params,
                                       n_vehicles, dt)
        self.allocation = registry.build("allocation", root.sub("allocation"), params, n_vehicles, dt)
        self._lag_horizon = float(getattr(self.allocation, "lag_horizon", 0.0))
        # Optional modules: present only when the config has their table.
        def optional(kind: str):
            return registry.build(kind, root.sub(kind), params, n_vehicles, dt) if kind in config else None

        self.diagnoser = optional("diagnoser")
        self.fault_estimator = optional("fault_estimator")
        self.supervisor = optional("supervisor")
        if self.supervisor is not None:
            if self.diagnoser is None:
                raise ConfigError(f"{source} [supervisor]: needs a fault diagnoser to act on; add a [diagnoser] "
                                  "table (type = \"reduced_ftsmo\") or remove [supervisor]")
            self.supervisor.trajectory_centre = trajectory_centre(self.trajectory)
        check = getattr(self.diagnoser, "companion_warnings", None)
        self.warnings: list[str] = check(config) if check is not None else []
        for text in self.warnings if not quiet else ():
            if text not in _WARNED:  # once per process: a campaign builds a stack per batch of flights
                _WARNED.add(text)
                print(f"qfc: warning: {text}", file=sys.stderr, flush=True)
        self.modules = {k: root.sub(k).string("type") for k in MODULE_SECTIONS + OPTIONAL_SECTIONS if k in config}
        self.config, self.source = config, source  # as loaded (telemetry's status queryable reports them)
        self._MT = mixer_matrix(params).T
        self.applied = Wrench(np.full(n_vehicles, 0.0), np.zeros((n_vehicles, 3)))
        self.last_t: float | None = None
        # Per vehicle: ticks whose outputs were not finite (replaced by hover thrust), ticks the allocation saturated.
        self.nonfinite_by_vehicle = np.zeros(n_vehicles, dtype=np.int64)
        self.saturated_by_vehicle = np.zeros(n_vehicles, dtype=np.int64)
        # What the supervisor last acted on (diagnosis, fast estimate); after a pose loss it keeps acting on the
        # picture of before the loss until sim time fault_picture_until (freeze_fault_picture).
        self._fault_picture: tuple[Diagnosis | None, FaultEstimate | None] | None = None
        self.fault_picture_until = -np.inf
        self.fault_picture_limit = -np.inf  # ... and after it, until the diagnosers are quiet, at most this
        self._frozen = False
        self._disturbance = DisturbanceMean(n_vehicles)
        self._holding = False  # the last tick was the failsafe's
        self.gap = False  # the last step was longer than GAP_PERIODS periods
        self.reacquisitions = 0  # gaps after which the estimators started again from the poses
        self.stages = StageTimes()  # per-stage durations of the ticks the caller opens (qfc.timing)
        self.loop_settings = LoopSettings.from_config(root.sub("loop"))  # what the real-time loop asks of the OS

    @property
    def nonfinite_outputs(self) -> int:
        """Vehicle-ticks whose outputs were not finite (every vehicle's)."""
        return int(self.nonfinite_by_vehicle.sum())

    @property
    def saturated_ticks(self) -> int:
        """Vehicle-ticks at which the allocation saturated (every vehicle's)."""
        return int(self.saturated_by_vehicle.sum())

    def _advance(self, t: float) -> float:
        """The step from the last tick to sim time t (:func:`tick_step`); t becomes the last tick. A longer step
        is a gap in the poses (``self.gap``)."""
        dt, self.gap = tick_step(self.last_t, t, self.dt_nominal)
        self.last_t = t
        return dt

    def _reacquire(self) -> None:
        """After a gap in the poses (this process was stopped) the observer and the diagnosers start again from
        the measurements instead of integrating a stale state across it (qfc.observers.reacquire)."""
        samples = reacquire_samples(self.dt_nominal)
        for module in (self.observer, self.diagnoser, self.fault_estimator):
            if module is not None and hasattr(module, "reacquire"):
                module.reacquire(samples)
        self.reacquisitions += 1

    def step(self, meas: Measurement, thrust_scale: float | None = None) -> TickRecord:
        """One tick on a measurement; ``thrust_scale`` (the failsafe's spin-down) scales the rotor commands."""
        dt = self._advance(meas.t)
        if self.gap:
            self._reacquire()
        stages = self.stages
        est = self.observer.step(meas, self.applied, dt)
        self._holding = False
        self._disturbance.update(est, dt)
        stages.mark("observer")
        # The diagnosers see the measurement (and the estimate) and the thrusts the rotors were expected to
        # deliver over the last step if healthy (the rotor model's output for the commands sent).
        expected = self.rotor_model.thrust
        diagnosis = self.diagnoser.step(meas, est, expected, dt) if self.diagnoser is not None else None
        stages.mark("diagnoser")
        fast = self.fault_estimator.step(meas, expected, dt) if self.fault_estimator is not None else None
        stages.mark("fault_estimator")
        ref = self.trajectory.evaluate(meas.t)
        stages.mark("trajectory")
        sup, decision = self.supervisor, None
        if sup is not None:
            if self._fault_picture is not None and (meas.t < self.fault_picture_until or (
                    meas.t < self.fault_picture_limit and not picture_quiet(diagnosis, fast))):
                seen, seen_fast = self._fault_picture  # the diagnosers are re-converging after a pose loss
            else:
                seen, seen_fast = diagnosis, fast
                self._fault_picture, self._frozen = (diagnosis, fast), False
                self.fault_picture_limit = -np.inf
            decision = sup.decide(meas, est, seen, seen_fast, ref, dt)
            ref = decision.reference
            shift = sup.disturbance_shift(meas, est, seen_fast, expected)
            if shift is not None:
                self.observer.shift_disturbance(shift)
                est = self.observer.estimate()
            stages.mark("supervisor")
        att = self.position.step(ref, est, meas, dt)
        stages.mark("position")
        wrench, rotors = self._allocate(att, est, meas, dt)
        if thrust_scale is not None:
            rotors.thrust *= thrust_scale
        self._guard(rotors)
        if sup is not None:
            sup.monitor(att, est, meas, dt)
        stages.mark("monitor")
        self._deliver(rotors, sup.loe if decision is not None else None)
        stages.mark("rotor_model")
        return TickRecord(meas, ref, est, att, wrench, rotors, diagnosis, fast, decision)

    def coasted_measurement(self, t: float) -> Measurement:
        """The pose the observer predicts for sim time t, one period on from its estimate: the measurement that
        leaves its output error at zero, so that stepping on it integrates the observer's own model with the
        thrusts commanded (no correction, the disturbance estimates held). The explicit-Euler observers (FT-SMO,
        GSTO) already hold, after a step, their estimate for the next sample: that is the prediction; the
        implicit discretization holds the estimate at the sample, moved here one step on along its velocities.
        Never the rejected data: coasting is what the companion flies when the pose gate refuses a pose."""
        est = self.observer.estimate()
        position, eta1 = est.xi1.copy(), est.eta1.copy()
        hosm = getattr(self.observer, "hosm", None)
        if getattr(hosm, "discretization", "euler") == "implicit":
            h = self.dt_nominal if self.last_t is None else \
                min(max(t - self.last_t, 0.0), GAP_PERIODS * self.dt_nominal)
            position += h * est.xi2
            eta1 += h * est.eta2
        return Measurement(t, position, eta1)

    def hold_step(self, t: float, law: PoseLossFailsafe) -> TickRecord:
        """One tick of the pose-loss failsafe (qfc.failsafe) at sim time t, without a pose: the observer coasts
        (:meth:`coasted_measurement`), the failsafe law gives the attitude reference and thrust, the attitude
        controller, the supervisor's constraint and allocation (a given-up rotor stays given up) and the rotor
        model run as in :meth:`step`; the position controller, the diagnosers and the supervisor's decisions
        wait for poses."""
        if not self._holding:  # the loss begins: coast on the recent mean of the disturbance estimates
            self.observer.shift_disturbance(self._disturbance.shift(self.observer.estimate()))
            self._holding = True
        meas = self.coasted_measurement(t)
        dt = self._advance(t)
        self.freeze_fault_picture(np.inf)
        est = self.observer.step(meas, self.applied, dt)
        ref, att = law.references(t, est)
        wrench, rotors = self._allocate(att, est, meas, dt)
        sup = self.supervisor
        rotors.thrust *= law.thrust_scale(t)
        self._guard(rotors)
        self._deliver(rotors, sup.loe if sup is not None else None)
        return TickRecord(meas, ref, est, att, wrench, rotors)

    def _allocate(self, att: AttitudeReference, est: StateEstimate, meas: Measurement,
                  dt: float) -> tuple[Wrench, RotorThrusts]:
        """Attitude law, the supervisor's constraint (Algorithm 3 where a rotor has failed) and allocation (on
        the rotors left, where one is given up)."""
        torque = self.attitude.step(att, est, meas, dt)
        self.stages.mark("attitude")
        sup = self.supervisor
        if sup is not None:
            torque = sup.constrain(torque)
        wrench = Wrench(att.thrust, torque)
        if sup is None:
            rotors = self.allocation.step(wrench)
        else:
            # The reach is what the rotor model moves in one nominal step: not after a gap (the loop flies only
            # some poses, or the link dropped some), where the commands are held longer than it assumes. Computed
            # only where the supervisor uses it (while it accommodates), not on every tick.
            reach = self._reach if self._lag_horizon > 0 and dt <= 1.5 * self.dt_nominal else None
            rotors = sup.allocate(self.allocation, wrench, meas.t, reach)
        self.stages.mark("allocation")
        return wrench, rotors

    def _reach(self) -> tuple[np.ndarray, np.ndarray] | None:
        """What the rotors can reach within the allocation's lag_horizon (qfc.actuators.RotorModel.reachable)."""
        return self.rotor_model.reachable(self._lag_horizon, self.p.T_max)

    def freeze_fault_picture(self, until: float, limit: float | None = None) -> None:
        """Until sim time ``until`` the supervisor acts on the diagnosis and fast estimate it had last, not on
        the diagnosers' outputs: after a pose loss (the failsafe flew without them) their filters see the jump
        from the coasted estimate to the measured pose, and a healthy vehicle looked like a failed rotor. After
        ``until`` the old picture stays until the diagnosers are quiet (no detection, no alarm, no suspicion:
        :func:`picture_quiet`), at most until ``limit``: after a stall of this process the plant's rotors may
        have spun down (its ESC timeout), and the residuals of the thrust deficit took 1.6 s to clear."""
        if self._fault_picture is not None and not self._frozen:
            self._fault_picture = copy.deepcopy(self._fault_picture)  # the diagnosers may update theirs in place
        self._frozen = True
        self.fault_picture_until = until
        self.fault_picture_limit = until if limit is None else max(until, limit)

    def _guard(self, rotors: RotorThrusts) -> None:
        """Never send NaN: fall back to hover thrust and count it; count saturated ticks."""
        if not np.isfinite(rotors.thrust).all():  # rare: the rows are looked at only then
            bad = ~np.all(np.isfinite(rotors.thrust), axis=1)
            self.nonfinite_by_vehicle += bad
            rotors.thrust[bad] = self.p.hover_thrust
        self.saturated_by_vehicle += rotors.saturated

    def _deliver(self, rotors: RotorThrusts, loe: np.ndarray | None) -> None:
        """What the rotors will deliver over the next step, as the observer's model input: with a supervisor,
        what they deliver with the losses ``loe`` it accommodates, (63) and Remark 2 (for the diagnosers the
        healthy-rotor expectation of the rotor model)."""
        delivered = self.rotor_model.step(rotors.thrust, self.dt_nominal)
        if loe is not None:
            delivered = delivered * (1.0 - loe)
        applied = delivered @ self._MT
        self.applied = Wrench(applied[:, 0], applied[:, 1:4])


def warm_up(stack: FlightStack, ticks: int = 3) -> None:
    """Run every compiled kernel of ``stack``'s modules once (qfc.jit), on a spare stack of the same config fed a
    vehicle resting at the origin, so that numba's start-up and the loading of the cached kernels (0.8-1 s on a
    slow machine) happen before the first pose and not in its tick."""
    from qfc.wire import frames

    frames.warm_up()  # the pose's decoding
    spare = FlightStack(stack.config, stack.source, stack.p, 1, stack.dt_nominal, quiet=True)
    for k in range(ticks):
        spare.step(Measurement(k * stack.dt_nominal, np.zeros((1, 3)), np.zeros((1, 3))))


class DisturbanceMean:
    """Running mean (time constant ``tau`` s) of the observer's disturbance estimates (xi3_hat, eta3_hat), (N, 6).

    The sliding-mode observers' disturbance estimates chatter on mocap noise; coasting on the sample of the
    instant a pose loss begins tilted the hovering vehicle 3.5 deg in 0.5 s and 36 deg in 3 s (lockstep, hover
    scenario, poses refused from 5 s on), on this mean 3 deg and 21 deg."""

    def __init__(self, n_vehicles: int, tau: float = 0.2):
        self.tau = tau
        self.mean = np.zeros((n_vehicles, 6))
        self.started = False

    def update(self, est: StateEstimate, dt: float) -> None:
        value = np.concatenate([est.xi3, est.eta3], axis=1)
        if not self.started:
            self.mean, self.started = value, True
            return
        self.mean += min(1.0, dt / self.tau) * (value - self.mean)

    def shift(self, est: StateEstimate) -> np.ndarray:
        """What to add to the estimates (observer.shift_disturbance) to put them at the mean."""
        return self.mean - np.concatenate([est.xi3, est.eta3], axis=1)


class Reacquisition:
    """Bumpless return from the failsafe's coasting to measured poses: the offset between the coasted prediction
    and the first pose accepted again (cm and degrees after 0.5 s blind) is added to the poses the stack gets and
    decays linearly to zero over ``duration`` s, so that the observer and the controllers see the measured
    motion at once but no step (a step kicks the sliding-mode observer's rates and disturbance estimates).
    Measured, real time, 0.5 s pose dropout, four flights each on a loaded 2-core machine: largest error after
    it 0.11-0.36 m with the step, 0.04-0.16 m with 0.3 s (a second, busier set: 0.10-2.3 m and 0.12-0.90 m);
    in lockstep the two are within 3 mm of each other."""

    def __init__(self, predicted: Measurement, measured: Measurement, duration: float):
        self.t0 = measured.t
        self.duration = duration
        self.position = predicted.position - measured.position
        self.eta1 = predicted.eta1 - measured.eta1
        self.eta1[:, 2] = np.remainder(self.eta1[:, 2] + np.pi, 2 * np.pi) - np.pi  # yaw unwrapped across the gap

    def blend(self, meas: Measurement) -> Measurement:
        left = 0.0 if self.duration <= 0 else min(max(1.0 - (meas.t - self.t0) / self.duration, 0.0), 1.0)
        return Measurement(meas.t, meas.position + left * self.position, meas.eta1 + left * self.eta1)

    def done(self, t: float) -> bool:
        return t - self.t0 >= self.duration


SERVICE_PERIOD = 0.01  # s: the longest the loop waits for a pose before it runs its services (Companion.services)


class LoopStats:
    """Loop health: latency from pose received to thrust sent, and missed deadlines."""

    def __init__(self, period: float):
        self.period = period
        self.latencies = LatencyRecord()
        self.waits = LatencyRecord()  # from our answer to the next pose: the plant's turnaround
        self.missed = 0
        self.skipped_poses = 0
        self.ticks = 0
        self.first_tick: tuple[float, float] | None = None  # (perf_counter, process CPU) at the first tick

    def record(self, latency: float) -> None:
        if self.first_tick is None:
            self.first_tick = (time.perf_counter(), time.process_time())
        self.ticks += 1
        self.latencies.add(latency)
        if latency > self.period:
            self.missed += 1

    def summary(self) -> str:
        lat = self.latencies
        if not len(lat):
            return "no ticks"
        wait = f" plant_turnaround_us median={self.waits.quantile(0.5) * 1e6:.0f}" if len(self.waits) else ""
        flight = ""
        if self.first_tick is not None:  # start-up (imports, kernels, the wait for the plant) left out
            flight = (f" flight_wall_s={time.perf_counter() - self.first_tick[0]:.3f} "
                      f"flight_cpu_s={time.process_time() - self.first_tick[1]:.3f}")
        return (
            f"ticks={self.ticks} latency_us median={lat.quantile(0.5) * 1e6:.0f} "
            f"p99={lat.quantile(0.99) * 1e6:.0f} max={lat.max * 1e6:.0f}{wait} missed_deadlines={self.missed} "
            f"skipped_poses={self.skipped_poses}{flight}"
        )


class Companion:
    """The real-time loop process (``qfc fly``)."""

    def __init__(
        self,
        stack: FlightStack,
        plant: tuple[str, int],
        lockstep: bool = True,
        bind: tuple[str, int] = ("127.0.0.1", 0),
        duration: float | None = None,
        idle_timeout: float = 5.0,
        verbose: bool = True,
        signing: bytes | None = None,
        stage_times: Path | None = None,
    ):
        self.stack = stack
        self.stage_times = stage_times  # where to write the per-stage tick durations at exit (JSON), if anywhere
        # Ticks are timed by stage only when the times are written: the 16 clock reads and histogram increments
        # of a tick cost about 15 us of CPU on the 2-core machine, a tenth of the tick (docs/tuning/performance.md).
        self._timed = stage_times is not None
        self.lockstep = lockstep
        self.duration = duration
        self.idle_timeout = idle_timeout
        self.verbose = verbose
        self.endpoint = wire.Endpoint(  # only the plant's address, signed with ``signing`` (qfc.wire.signing) if set
            bind, wire.COMPANION_SYSID, wire.COMPANION_COMPID, peer=plant,
            expected={"ATT_POS_MOCAP": wire.PLANT_SYSID}, peer_only=True, signing=signing,
        )
        self.unwrap = YawUnwrapper(1)
        self.stats = LoopStats(stack.dt_nominal)
        self.taps: list[Callable[[TickRecord], None]] = []
        # Callables that get every other message the plant sends (STATUSTEXT, HEARTBEAT...); must not block.
        self.message_taps: list[Callable[[mavlink2.MAVLink_message], None]] = []
        # Work the loop does itself in its slack, after each tick's answer and at least every SERVICE_PERIOD s
        # (the GCS view: qfc.ground.gcs); each call must be short and bounded.
        self.services: list[Callable[[], None]] = []
        self.last_time_usec: int | None = None
        self.last_sent: float | None = None
        self.recent_answers: dict[int, mavlink2.MAVLink_message] = {}  # by pose time, for a plant's resend
        self.armed = False
        self._events_logged = 0  # supervisor transitions printed so far
        self._stop = False
        self.last_heartbeat = 0.0
        root = Section(stack.config, stack.source)
        # Every pose passes the plausibility gate before anything else sees it; without accepted poses the
        # failsafe flies (qfc.pose_gate, qfc.failsafe; the [pose_gate] and [failsafe] tables).
        self.gate = PoseGate.from_config(root.sub("pose_gate"), stack.dt_nominal, lockstep)
        landing = getattr(stack.supervisor, "landing", None)  # the floor the supervisor lands on, if it has one
        self.failsafe = PoseLossFailsafe.from_config(root.sub("failsafe"), stack.p,
                                                     landing.s.floor if landing is not None else 0.0)
        self.coasted = 0  # lockstep: rejected poses answered from a coasted measurement
        self.late_answers = 0  # lockstep: resent poses that never arrived first, answered with the newest command
        self._failsafe_logged = 0  # failsafe transitions printed so far
        self._last_hold_tick = -np.inf  # perf_counter time of the last real-time failsafe tick
        self.flight_over = False  # the plant said so (HEARTBEAT system_status FLIGHT_OVER_STATUS)
        self._reacquire: Reacquisition | None = None  # poses back after the failsafe: the offset decaying
        self.runtime = LoopRuntime(stack.loop_settings)  # garbage collection, scheduling class, CPU (qfc.realtime)

    def heartbeat(self) -> None:
        now = time.monotonic()
        if now - self.last_heartbeat >= 1.0:
            self.last_heartbeat = now
            self.endpoint.send(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID,
                wire.ARMED_FLAG if self.armed else 0, 0, mavlink2.MAV_STATE_ACTIVE, 3))

    def hello(self) -> None:
        """Tell the plant where we are (disarmed, zero thrust, time_usec NO_POSE_USEC: it answers no pose) until
        the first pose is accepted."""
        self.endpoint.send(wire.actuator_message(wire.NO_POSE_USEC, np.zeros(4), False, self.lockstep))

    def tick(self, msg: mavlink2.MAVLink_message, received: float) -> bool:
        """Answer one ATT_POS_MOCAP received at perf_counter time ``received``; True if the pose gate accepted it.

        A rejected pose changes nothing (clock, yaw unwrapper, observer); in lockstep, where the plant waits for
        an answer to every pose, one with a plausible time stamp is still answered, from a coasted measurement
        (FlightStack.coasted_measurement) or, once the loss is the failsafe's, from the failsafe law. In lockstep a
        pose the gate cannot place at once (after frames the link dropped: stamped past its window, or refused and
        not the next one) waits, unanswered, for the next pose to say whether it is the plant's (qfc.pose_gate:
        the pose after it or its resend; then it is answered first) or a crafted one (a pose stamped before it;
        then it is dropped)."""
        stages = self.stack.stages
        if self._timed:
            stages.start()
        pose = wire.decode_pose(msg)
        stages.mark("decode")
        if pose is None:
            self.endpoint.counters["nonfinite"] += 1
            return False
        if self.last_time_usec is not None and pose.time_usec <= self.last_time_usec:
            if pose.time_usec in self.recent_answers:
                self.endpoint.send(self.recent_answers[pose.time_usec])  # the plant resent: our answer was lost
            elif self.lockstep and self.recent_answers and \
                    pose.time_usec >= self.last_time_usec - RESEND_WINDOW * self.gate.period_usec:
                self._answer_late(pose.time_usec)
            else:
                self.endpoint.counters["time_backwards"] += 1
            return False
        held = self.gate.take_held()
        if held is not None:
            if not self.gate.confirms(held, pose.time_usec):
                self._refuse(held.reason, answered=False)
            else:
                flown = self._fly_held(held, received)
                if held.pose.time_usec == pose.time_usec:  # the plant's resend of it: answered now
                    return flown
                if self._timed:
                    stages.start()  # this pose's own tick
        predicted = self._predicted(pose.time_usec)
        reason = self.gate.check(pose, received, predicted=predicted)
        stages.mark("gate")
        if reason is not None:
            if self.lockstep and self.gate.holds(pose.time_usec):
                self.gate.hold(pose, reason)
                return False
            self._refuse(reason)
            if self.lockstep and self.gate.is_next(pose.time_usec):
                self._coast(pose.time_usec, received)
            return False
        return self._fly(pose, received, predicted)

    def _predicted(self, time_usec: int) -> Prediction | None:
        """Where the observer expects the vehicle at pose stamp ``time_usec``, for the pose gate (qfc.pose_gate
        predict); None while the failsafe flies or the poses are being blended back in after it (the stack then
        follows the coasted or the blended pose, not the measured one)."""
        if self.failsafe.active or self._reacquire is not None:
            return None
        return predict(self.stack, time_usec * 1e-6)

    def _refuse(self, reason: str, answered: bool = True) -> None:
        """Count a pose the gate refused, by reason (the gate's and the wire's counters); ``answered`` False: a held
        pose dropped as not the plant's."""
        self.gate.reject(reason, answered)
        self.endpoint.counters["nonfinite" if reason == "nonfinite" else "out_of_range"] += 1
        self.endpoint.counters["gate_" + reason] += 1

    def _fly_held(self, held: HeldPose, received: float) -> bool:
        """Lockstep: answer the held pose that the plant's stream confirmed as its own: checked again without the
        time window (its stamp came after frames the link dropped) and flown, or refused and coasted; True if it
        was flown."""
        predicted = self._predicted(held.pose.time_usec)
        reason = self.gate.check(held.pose, received, confirmed=True, predicted=predicted)
        if reason is None:
            return self._fly(held.pose, received, predicted)
        self._refuse(reason)
        self._coast(held.pose.time_usec, received)
        return False

    def _fly(self, pose: wire.Pose, received: float, predicted: Prediction | None) -> bool:
        """Fly a pose the gate accepted (checked with ``predicted``) and answer it."""
        stages = self.stack.stages
        lost_for = self._lost_for(pose.time_usec, received)
        self.gate.accept(pose, received, predicted)  # when it arrived, for the real-time checks
        if self.last_sent is not None:
            received = max(received, self.last_sent)  # a pose queued behind the previous tick starts now
        self.last_time_usec = pose.time_usec
        eta1 = pose.eta1[None, :].copy()
        eta1[:, 2] = self.unwrap.step(eta1[:, 2])
        meas = Measurement(pose.time_usec * 1e-6, pose.position[None, :], eta1)
        fs = self.failsafe
        if fs.active:
            left = fs.recovered(meas.t, lost_for, self._flown_mode())
            if left is not None:
                self.stack.freeze_fault_picture(meas.t + fs.s.settle_time, meas.t + fs.s.settle_limit)
                self._reacquire = Reacquisition(self.stack.coasted_measurement(meas.t), meas, fs.s.reacquire_time)
            if left == LAND and self.stack.supervisor is not None:
                self.stack.supervisor.request_land(f"failsafe: poses back after {lost_for:.3f} s while landing")
        elif lost_for >= fs.s.hold_after and not self.lockstep:
            # A gap nobody flew (this process was stopped): the diagnosers see the jump as well.
            self.stack.freeze_fault_picture(meas.t + fs.s.settle_time, meas.t + fs.s.settle_limit)
        if self._reacquire is not None:
            meas = self._reacquire.blend(meas)
            if self._reacquire.done(meas.t):
                self._reacquire = None
        stages.mark("frames")
        record = self.stack.step(meas, fs.thrust_scale(meas.t) if fs.mode == LANDED else None)
        self.armed = True
        self._answer(record, pose.time_usec, received)
        return True

    def _answer_late(self, time_usec: int) -> None:
        """Lockstep: the plant resent pose ``time_usec``, which never arrived the first time (a lost datagram),
        while the companion has flown later poses: the plant cannot step on without an answer to it, and the
        companion cannot go back in time, so the newest command answers it (one period early: it was computed
        for a later pose). Without this one lost pose stops the flight (the plant waits for ever)."""
        newest = self.recent_answers[next(reversed(self.recent_answers))]
        answer = wire.actuator_message(time_usec, np.asarray(newest.controls[:4], float), True, self.lockstep)
        self._keep_answer(time_usec, answer)
        self.late_answers += 1
        self.endpoint.send(answer)

    def _keep_answer(self, time_usec: int, answer: mavlink2.MAVLink_message) -> None:
        """Remember the answer to pose ``time_usec`` for a resend (the last RESEND_WINDOW)."""
        self.recent_answers[time_usec] = answer
        if len(self.recent_answers) > RESEND_WINDOW:
            del self.recent_answers[next(iter(self.recent_answers))]

    def _lost_for(self, time_usec: int, received: float) -> float:
        """How long no pose has been accepted: sim time in lockstep (the plant's clock), wall time in real time."""
        last = self.gate.last
        if last is None:
            return 0.0
        return (time_usec - last.time_usec) * 1e-6 if self.lockstep else received - last.received

    def _flown_mode(self) -> str:
        sup = self.stack.supervisor
        return sup.mode if sup is not None else "nominal"

    def _coast(self, time_usec: int, received: float) -> None:
        """Lockstep: answer the plant's pose ``time_usec``, which the gate refused, without its data."""
        t = time_usec * 1e-6
        fs = self.failsafe
        lost_for = self._lost_for(time_usec, received)
        if fs.due(lost_for):
            fs.lost(lost_for, t, self.stack.observer.estimate())
            record = self.stack.hold_step(t, fs)
            fs.ticks += 1
        else:
            record = self.stack.step(self.stack.coasted_measurement(t))
        self.coasted += 1
        self.gate.answered(time_usec)
        self.last_time_usec = time_usec
        self._answer(record, time_usec, received)

    def failsafe_tick(self, now: float) -> bool:
        """Real time: fly the failsafe law once if no pose has been accepted for its ``hold_after`` and a loop
        period has passed since its last tick (``now``: perf_counter); True if it did. The command echoes the
        last accepted pose's stamp (the plant applies commands in stamp order)."""
        last = self.gate.last
        if self.lockstep or last is None:
            return False
        lost_for = now - last.received
        fs = self.failsafe
        if not fs.due(lost_for) or now - self._last_hold_tick < self.stack.dt_nominal:
            return False
        self._last_hold_tick = now
        t = last.time_usec * 1e-6 + lost_for
        fs.lost(lost_for, t, self.stack.observer.estimate())
        record = self.stack.hold_step(t, fs)
        fs.ticks += 1
        self._answer(record, last.time_usec, now, from_pose=False)
        return True

    def _answer(self, record: TickRecord, time_usec: int, received: float, from_pose: bool = True) -> None:
        """Send the thrusts of ``record`` as the answer to pose ``time_usec``; taps, loop statistics, log."""
        fraction = np.minimum(np.maximum(record.rotors.thrust[0] / self.stack.p.T_max, 0.0), 1.0)
        answer = wire.actuator_message(time_usec, fraction, True, self.lockstep)
        if from_pose:
            self._keep_answer(time_usec, answer)
            if self.last_sent is not None:
                self.stats.waits.add(received - self.last_sent)
        self.endpoint.send(answer)
        self.last_sent = time.perf_counter()
        stages = self.stack.stages
        stages.mark("encode")
        if from_pose:
            self.stats.record(self.last_sent - received)
        for tap in self.taps:
            tap(record)
        stages.mark("telemetry")
        stages.finish()
        self._log_events()

    def _log_events(self) -> None:
        """Print the supervisor's and the failsafe's new transitions (``[fly t=...] mode X: reason``)."""
        sup = self.stack.supervisor
        if sup is not None and len(sup.events) > self._events_logged:
            for t, _, mode, reason in sup.events[self._events_logged:]:
                if self.verbose:
                    print(f"[fly t={t:8.3f}] mode {mode}: {reason}", flush=True)
            self._events_logged = len(sup.events)
        events = self.failsafe.events
        if len(events) > self._failsafe_logged:
            for t, mode, reason in events[self._failsafe_logged:]:
                if self.verbose:
                    print(f"[fly t={t:8.3f}] mode {mode}: {reason}", flush=True)
            self._failsafe_logged = len(events)

    def run(self) -> int:
        def on_signal(signum, frame):
            self._stop = True

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        rc = 0
        started_wall = time.perf_counter()
        try:
            if self.verbose:
                mods = ", ".join(f"{k}={v}" for k, v in self.stack.modules.items())
                print(f"[fly] {'lockstep' if self.lockstep else 'real time'} with plant at "
                      f"{self.endpoint.peer[0]}:{self.endpoint.peer[1]}; {mods}", flush=True)
            warm_up(self.stack)
            self.runtime.enter(realtime=not self.lockstep)
            started_wall = time.perf_counter()  # the idle timeout counts from here, not from before the warm-up
            if self.verbose and self.runtime.notes:
                print(f"[fly] loop: {'; '.join(self.runtime.notes)}", flush=True)
            while not self._stop:
                if not self.armed:
                    self.hello()
                msgs = self.endpoint.poll(self._poll_timeout())
                self.heartbeat()
                for m, addr in msgs:
                    if m.get_type() == "ATT_POS_MOCAP":
                        continue
                    if m.get_type() == "HEARTBEAT" and self._from_plant(m, addr) and \
                            m.system_status == wire.FLIGHT_OVER_STATUS:
                        self.flight_over = True
                    for message_tap in self.message_taps:
                        message_tap(m)
                poses = [(m, time.perf_counter()) for m, _ in msgs if m.get_type() == "ATT_POS_MOCAP"]
                if self.lockstep:
                    for m, received in poses:
                        self.tick(m, received)
                elif poses:
                    # Real time: only the newest pose the gate accepts is flown; the older ones are skipped.
                    for i in range(len(poses) - 1, -1, -1):
                        if self.tick(*poses[i]):
                            self.stats.skipped_poses += i
                            self.stats.missed += i
                            break
                if poses:
                    self.runtime.between_ticks()
                for service in self.services:
                    service()
                now = time.perf_counter()
                if not self.lockstep:
                    self.failsafe_tick(now)
                if self.flight_over:
                    if self.verbose:
                        print("[fly] the plant says the flight is over", flush=True)
                    break
                last = self.gate.last
                if now - (last.received if last is not None else started_wall) > self.idle_timeout:
                    peer = f"{self.endpoint.peer[0]}:{self.endpoint.peer[1]}"
                    if last is not None:
                        print(f"[fly] lost the plant at {peer}: no pose accepted for {self.idle_timeout:g} s "
                              f"(last at t={last.time_usec * 1e-6:.3f} s) and no end-of-flight HEARTBEAT",
                              flush=True)
                        rc = 3
                    else:
                        print(f"[fly] no pose from the plant at {peer} within {self.idle_timeout:g} s; "
                              f"is `qfc sitl` running?", flush=True)
                        rc = 2
                    break
                if self.duration is not None and self.last_time_usec is not None and \
                        self.last_time_usec * 1e-6 >= self.duration - 1.5 * self.stack.dt_nominal:
                    break
        finally:
            self.runtime.exit()
            for s, h in old.items():
                signal.signal(s, h)
            # Disarm on the way out so that a real-time plant does not keep the last thrust; it answers no pose.
            self.endpoint.send(wire.actuator_message(wire.NO_POSE_USEC, np.zeros(4), False, self.lockstep))
            self.endpoint.close()
        if self.verbose:
            print(f"[fly] {self.stats.summary()} saturated_ticks={self.stack.saturated_ticks} "
                  f"nonfinite_outputs={self.stack.nonfinite_outputs}", flush=True)
            print(f"[fly] wire: {self.endpoint.counters.summary()}", flush=True)
            fs = self.failsafe
            print(f"[fly] pose gate: {self.gate.summary()} coasted={self.coasted}; failsafe: "
                  f"activations={fs.activations} ticks={fs.ticks} longest_loss_s={fs.longest_loss:.3f} "
                  f"mode={fs.mode or 'none'} late_answers={self.late_answers}", flush=True)
            if self.runtime.s.gc == "between_ticks":
                print(f"[fly] garbage collections between ticks (generations 0/1/2): "
                      f"{'/'.join(map(str, self.runtime.collections))}", flush=True)
        if self.stage_times is not None:
            self._write_stage_times(self.stage_times)
        return rc

    def _write_stage_times(self, path: Path) -> None:
        """The per-stage durations (qfc.timing) with the loop statistics, as JSON; a write error is reported, not
        raised (the flight is over)."""
        import json

        stats = self.stats
        doc = {"stages": self.stack.stages.table(), "ticks": stats.ticks, "missed_deadlines": stats.missed,
               "skipped_poses": stats.skipped_poses, "period_s": stats.period,
               "latency_us": {"median": stats.latencies.quantile(0.5) * 1e6,
                              "p99": stats.latencies.quantile(0.99) * 1e6, "max": stats.latencies.max * 1e6},
               "lockstep": self.lockstep, "modules": self.stack.modules, "loop": self.runtime.notes,
               "gc_collections": self.runtime.collections}
        try:
            path.write_text(json.dumps(doc, indent=1) + "\n")
        except OSError as exc:
            print(f"[fly] could not write the stage times to {path}: {exc.strerror or exc}", flush=True)

    def _poll_timeout(self) -> float:
        """How long the loop may wait for datagrams: until the next failsafe tick is due in real time, and at
        most SERVICE_PERIOD while it has services."""
        idle = SERVICE_PERIOD if self.services else 0.5
        if not self.armed:
            return min(0.05, idle)
        last = self.gate.last
        if self.lockstep or last is None:
            return idle
        if self.failsafe.active:
            due = self._last_hold_tick + self.stack.dt_nominal
        else:
            due = last.received + self.failsafe.s.hold_after
        return min(idle, max(0.0, due - time.perf_counter()))

    def _from_plant(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> bool:
        """The message comes from the plant: its system and component id, from the plant's port."""
        return (msg.get_srcSystem() == wire.PLANT_SYSID and msg.get_srcComponent() == wire.PLANT_COMPID
                and addr[1] == self.endpoint.peer[1])
