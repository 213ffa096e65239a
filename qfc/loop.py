"""The companion's loop: pose in -> observer -> position and attitude control -> allocation -> thrusts out.

:class:`FlightStack` is the per-tick pipeline over N vehicles with no I/O (the real-time process runs it
with N = 1; a batch runner can run many vehicles through the same code). :class:`Companion` puts it on
the wire: it receives ATT_POS_MOCAP, converts frames (qfc.wire), ticks the stack and answers with
HIL_ACTUATOR_CONTROLS, in lockstep or in real time. Telemetry taps the loop through ``taps``: callables
that receive each :class:`TickRecord` and must not block.
"""

from __future__ import annotations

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
from qfc.model import QBall2Params, mixer_matrix
from qfc.supervisor.landing import trajectory_centre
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
# A lockstep plant sends up to two poses ahead (sitl.server.LOCKSTEP_AHEAD) and, when an answer is lost, sends
# every unanswered pose again: the companion answers a resend of its last three poses; older ones are dropped as
# time going backwards.
RESEND_WINDOW = 3


def companion_config(
    name: str | Path = "default", overrides: dict[str, Any] | None = None
) -> tuple[dict[str, Any], str]:
    path = resolve(name, "companion")
    return merge(load_toml(path), overrides or {}), str(path)


class FlightStack:
    """Observer, controllers and allocation for N vehicles, built by name from a companion config."""

    def __init__(self, config: dict[str, Any], source: str, params: QBall2Params, n_vehicles: int = 1,
                 dt: float = 0.002):
        self.p = params
        self.n = n_vehicles
        self.dt_nominal = dt
        root = Section(config, source)
        root.check_known(set(MODULE_SECTIONS) | set(OPTIONAL_SECTIONS) | {"loop", "vehicle", "actuators"})
        self.rotor_model = RotorModel.from_config(root.sub("actuators"), n_vehicles)
        self.trajectory = registry.build("trajectory", root.sub("trajectory"), n_vehicles)
        self.observer = registry.build("observer", root.sub("observer"), params, n_vehicles, dt)
        self.position = registry.build("position_controller", root.sub("position_controller"), params,
                                       n_vehicles, dt)
        self.attitude = registry.build("attitude_controller", root.sub("attitude_controller"), params,
                                       n_vehicles, dt)
        self.allocation = registry.build("allocation", root.sub("allocation"), params, n_vehicles, dt)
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
        for text in self.warnings:
            print(f"qfc: warning: {text}", file=sys.stderr, flush=True)
        self.modules = {k: root.sub(k).string("type") for k in MODULE_SECTIONS + OPTIONAL_SECTIONS if k in config}
        self.config, self.source = config, source  # as loaded (telemetry's status queryable reports them)
        self._MT = mixer_matrix(params).T
        self.applied = Wrench(np.full(n_vehicles, 0.0), np.zeros((n_vehicles, 3)))
        self.last_t: float | None = None
        self.nonfinite_outputs = 0
        self.saturated_ticks = 0

    def step(self, meas: Measurement) -> TickRecord:
        dt = self.dt_nominal if self.last_t is None else meas.t - self.last_t
        dt = min(max(dt, 1e-5), 10 * self.dt_nominal)
        self.last_t = meas.t
        est = self.observer.step(meas, self.applied, dt)
        # The diagnosers see the measurement (and the estimate) and the thrusts the rotors were expected to
        # deliver over the last step if healthy (the rotor model's output for the commands sent).
        expected = self.rotor_model.thrust
        diagnosis = self.diagnoser.step(meas, est, expected, dt) if self.diagnoser is not None else None
        fast = self.fault_estimator.step(meas, expected, dt) if self.fault_estimator is not None else None
        ref = self.trajectory.evaluate(meas.t)
        sup, decision = self.supervisor, None
        if sup is not None:
            decision = sup.decide(meas, est, diagnosis, fast, ref, dt)
            ref = decision.reference
            shift = sup.disturbance_shift(meas, est, fast, expected)
            if shift is not None:
                self.observer.shift_disturbance(shift)
                est = self.observer.estimate()
        att = self.position.step(ref, est, meas, dt)
        torque = self.attitude.step(att, est, meas, dt)
        if sup is not None:
            torque = sup.constrain(torque)  # Algorithm 3 where a rotor has failed
        wrench = Wrench(att.thrust, torque)
        rotors = self.allocation.step(wrench) if sup is None else sup.allocate(self.allocation, wrench, meas.t)
        bad = ~np.all(np.isfinite(rotors.thrust), axis=1)
        if np.any(bad):  # never send NaN: fall back to hover thrust and count it
            self.nonfinite_outputs += int(bad.sum())
            rotors.thrust[bad] = self.p.hover_thrust
        self.saturated_ticks += int(rotors.saturated.sum())
        if sup is not None:
            sup.monitor(att, est, meas, dt)
        # What the rotors will deliver over the next step, as the observer's model input: with a supervisor,
        # what they deliver with the losses it accommodates, (63) and Remark 2 (for the diagnosers the
        # healthy-rotor expectation above).
        delivered = self.rotor_model.step(rotors.thrust, self.dt_nominal)
        if decision is not None:
            delivered = delivered * (1.0 - sup.loe)
        applied = delivered @ self._MT
        self.applied = Wrench(applied[:, 0], applied[:, 1:4])
        return TickRecord(meas, ref, est, att, wrench, rotors, diagnosis, fast, decision)


class LoopStats:
    """Loop health: latency from pose received to thrust sent, and missed deadlines."""

    def __init__(self, period: float):
        self.period = period
        self.latencies: list[float] = []
        self.waits: list[float] = []  # from our answer to the next pose: the plant's turnaround
        self.missed = 0
        self.skipped_poses = 0
        self.ticks = 0

    def record(self, latency: float) -> None:
        self.ticks += 1
        self.latencies.append(latency)
        if latency > self.period:
            self.missed += 1

    def summary(self) -> str:
        if not self.latencies:
            return "no ticks"
        lat = np.array(self.latencies) * 1e6
        wait = f" plant_turnaround_us median={np.median(self.waits) * 1e6:.0f}" if self.waits else ""
        return (
            f"ticks={self.ticks} latency_us median={np.median(lat):.0f} p99={np.percentile(lat, 99):.0f} "
            f"max={lat.max():.0f}{wait} missed_deadlines={self.missed} skipped_poses={self.skipped_poses}"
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
    ):
        self.stack = stack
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
        self.last_time_usec: int | None = None
        self.last_sent: float | None = None
        self.recent_answers: dict[int, mavlink2.MAVLink_message] = {}  # by pose time, for a plant's resend
        self.armed = False
        self._events_logged = 0  # supervisor transitions printed so far
        self._stop = False
        self.last_heartbeat = 0.0

    def heartbeat(self) -> None:
        now = time.monotonic()
        if now - self.last_heartbeat >= 1.0:
            self.last_heartbeat = now
            self.endpoint.send(mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER, mavlink2.MAV_AUTOPILOT_INVALID,
                wire.ARMED_FLAG if self.armed else 0, 0, mavlink2.MAV_STATE_ACTIVE, 3))

    def hello(self) -> None:
        """Tell the plant where we are (disarmed, zero thrust) until the first pose arrives."""
        self.endpoint.send(wire.actuator_message(0, np.zeros(4), False, self.lockstep))

    def tick(self, msg: mavlink2.MAVLink_message, received: float) -> None:
        pose = wire.decode_pose(msg)
        if pose is None:
            self.endpoint.counters["nonfinite"] += 1
            return
        if self.last_time_usec is not None and pose.time_usec <= self.last_time_usec:
            if pose.time_usec in self.recent_answers:
                self.endpoint.send(self.recent_answers[pose.time_usec])  # the plant resent: our answer was lost
            else:
                self.endpoint.counters["time_backwards"] += 1
            return
        if self.last_sent is not None:
            received = max(received, self.last_sent)  # a pose queued behind the previous tick starts now
        self.last_time_usec = pose.time_usec
        eta1 = pose.eta1[None, :].copy()
        eta1[:, 2] = self.unwrap.step(eta1[:, 2])
        meas = Measurement(pose.time_usec * 1e-6, pose.position[None, :], eta1)
        record = self.stack.step(meas)
        self.armed = True
        fraction = np.minimum(np.maximum(record.rotors.thrust[0] / self.stack.p.T_max, 0.0), 1.0)
        answer = wire.actuator_message(pose.time_usec, fraction, True, self.lockstep)
        self.recent_answers[pose.time_usec] = answer
        if len(self.recent_answers) > RESEND_WINDOW:
            del self.recent_answers[next(iter(self.recent_answers))]
        if self.last_sent is not None:
            self.stats.waits.append(received - self.last_sent)
        self.endpoint.send(answer)
        self.last_sent = time.perf_counter()
        self.stats.record(self.last_sent - received)
        for tap in self.taps:
            tap(record)
        sup = self.stack.supervisor
        if sup is not None and len(sup.events) > self._events_logged:
            for t, _, mode, reason in sup.events[self._events_logged:]:
                if self.verbose:
                    print(f"[fly t={t:8.3f}] mode {mode}: {reason}", flush=True)
            self._events_logged = len(sup.events)

    def run(self) -> int:
        def on_signal(signum, frame):
            self._stop = True

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        rc = 0
        last_pose_wall = time.monotonic()
        started = False
        try:
            if self.verbose:
                mods = ", ".join(f"{k}={v}" for k, v in self.stack.modules.items())
                print(f"[fly] {'lockstep' if self.lockstep else 'real time'} with plant at "
                      f"{self.endpoint.peer[0]}:{self.endpoint.peer[1]}; {mods}", flush=True)
            while not self._stop:
                if not started:
                    self.hello()
                msgs = self.endpoint.poll(0.05 if not started else 0.5)
                self.heartbeat()
                if self.message_taps:
                    for m, _ in msgs:
                        if m.get_type() != "ATT_POS_MOCAP":
                            for message_tap in self.message_taps:
                                message_tap(m)
                poses = [(m, time.perf_counter()) for m, _ in msgs if m.get_type() == "ATT_POS_MOCAP"]
                if poses:
                    started = True
                    last_pose_wall = time.monotonic()
                    if not self.lockstep and len(poses) > 1:
                        self.stats.skipped_poses += len(poses) - 1
                        self.stats.missed += len(poses) - 1
                        poses = poses[-1:]
                    for m, received in poses:
                        self.tick(m, received)
                elif time.monotonic() - last_pose_wall > self.idle_timeout:
                    if started:
                        if self.verbose:
                            print(f"[fly] no pose for {self.idle_timeout:g} s: the plant has stopped", flush=True)
                    else:
                        print(f"[fly] no pose from the plant at {self.endpoint.peer[0]}:{self.endpoint.peer[1]} "
                              f"within {self.idle_timeout:g} s; is `qfc sitl` running?", flush=True)
                        rc = 2
                    break
                if self.duration is not None and self.stack.last_t is not None and \
                        self.stack.last_t >= self.duration - 1.5 * self.stack.dt_nominal:
                    break
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            # Disarm on the way out so that a real-time plant does not keep the last thrust.
            self.endpoint.send(wire.actuator_message(self.last_time_usec or 0, np.zeros(4), False, self.lockstep))
            self.endpoint.close()
        if self.verbose:
            print(f"[fly] {self.stats.summary()} saturated_ticks={self.stack.saturated_ticks} "
                  f"nonfinite_outputs={self.stack.nonfinite_outputs}", flush=True)
            print(f"[fly] wire: {self.endpoint.counters.summary()}", flush=True)
        return rc
