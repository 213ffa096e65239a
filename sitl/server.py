"""The plant's MAVLink endpoint: streams mocap poses, takes per-rotor thrusts, takes fault injection.

Lockstep (as PX4 SITL): the plant owns the clock; it sends the pose of step k and steps only when the
HIL_ACTUATOR_CONTROLS answering that pose (time_usec echoed) arrives. Real time: the plant steps on the
wall clock with the latest command; if commands stop for ``command_timeout`` the rotors spin down, as an
ESC would.

Fault injection (answered to whoever sent it):
- COMMAND_LONG MAV_CMD_INJECT_FAILURE (420): param1 = FAILURE_UNIT_SYSTEM_MOTOR (101), param2 =
  FAILURE_TYPE_OFF (1) fails rotor param3 (1..4); FAILURE_TYPE_OK (0) clears rotor param3, or every fault
  of every rotor with param3 = 0. Answered with COMMAND_ACK; anything else is DENIED/UNSUPPORTED with a
  STATUSTEXT that says why.
- PARAM_SET ``LOE1``..``LOE4``: loss of effectiveness applied now. ``LOEi_AT`` / ``LOEi_END`` (sim time, s;
  END = -1 for never) stage a window that a PARAM_SET of ``LOEi_VAL`` commits. Every PARAM_SET is answered
  with PARAM_VALUE holding the value now in force; a refused one keeps the old value and adds a
  STATUSTEXT with the reason.
"""

from __future__ import annotations

import signal
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from sitl.plant import Plant, PlantConfig
from sitl.truthlog import TruthLog

PARAM_REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
LOCKSTEP_AHEAD = 2  # poses sent ahead of the one being answered, when the mocap delay allows it


class StopFlightError(Exception):
    """The plant cannot go on (no companion, or it stopped answering)."""

    pass


class PlantServer:
    def __init__(
        self,
        cfg: PlantConfig,
        port: int,
        log_path: str | Path,
        lockstep: bool = True,
        host: str = "127.0.0.1",
        idle_timeout: float = 30.0,
        verbose: bool = True,
        strict_lockstep: bool = False,
    ):
        self.cfg = cfg
        self.plant = Plant(cfg)
        self.lockstep = lockstep
        self.strict_lockstep = strict_lockstep
        self.pending: dict[int, wire.ActuatorCommand] = {}  # lockstep answers by the pose time they answer
        self.idle_timeout = idle_timeout
        self.verbose = verbose
        self.endpoint = wire.Endpoint(
            (host, port),
            wire.PLANT_SYSID,
            wire.PLANT_COMPID,
            expected={"HIL_ACTUATOR_CONTROLS": wire.COMPANION_SYSID},
            learn_peer=True,
        )
        self.log = TruthLog(log_path)
        self.command = np.zeros((1, 4))
        self.armed = False
        self.last_command_wall = -np.inf
        self.last_heartbeat = 0.0
        self.staged = {i: {"AT": 0.0, "END": -1.0, "VAL": 0.0} for i in range(1, 5)}
        self.stale = 0
        self.last_command_usec = 0  # time stamp of the newest command applied
        self.steps = 0
        self._stop = False
        # Called with the Plant after each step (telemetry publishes the truth from it); must not block.
        self.after_step: Callable[[Plant], None] | None = None

    # ---------------------------------------------------------------- messages
    def say(self, text: str, severity: int = mavlink2.MAV_SEVERITY_INFO, addr=None) -> None:
        self.endpoint.send(mavlink2.MAVLink_statustext_message(severity, text[:50].encode()), addr)
        if self.verbose:
            print(f"[sitl t={self.plant.t:8.3f}] {text}", flush=True)

    def params(self) -> dict[str, float]:
        out: dict[str, float] = {}
        for i in range(1, 5):
            out[f"LOE{i}"] = float(self.plant.faults.immediate[i - 1])
            for k, v in self.staged[i].items():
                out[f"LOE{i}_{k}"] = float(v)
        return out

    def send_param(self, name: str, addr) -> None:
        names = list(self.params())
        value = self.params()[name]
        self.endpoint.send(
            mavlink2.MAVLink_param_value_message(name.encode(), value, PARAM_REAL32, len(names), names.index(name)),
            addr,
        )

    def handle_param_set(self, msg, addr) -> None:
        name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode()
        value = float(msg.param_value)
        if msg.target_system not in (0, wire.PLANT_SYSID):
            return
        if name not in self.params():
            self.say(f"PARAM_SET {name}: no such parameter", mavlink2.MAV_SEVERITY_WARNING, addr)
            return
        rotor = int(name[3])
        reason = None
        if not np.isfinite(value):
            reason = "value is not finite"
        elif name == f"LOE{rotor}":
            reason = self.plant.faults.check(rotor, value)
            if reason is None:
                self.plant.faults.set_immediate(rotor, value)
                self.say(f"rotor {rotor} LOE {value:.3f} now")
        else:
            key = name.split("_", 1)[1]
            staged = dict(self.staged[rotor])
            staged[key] = value
            if key == "VAL":
                at = max(staged["AT"], self.plant.t)
                until = None if staged["END"] < 0 else staged["END"]
                reason = self.plant.faults.check(rotor, value, at, until)
                if reason is None:
                    self.plant.faults.schedule(rotor, value, at, until)
                    self.staged[rotor] = staged
                    end = "never" if until is None else f"{until:.3f}"
                    self.say(f"rotor {rotor} LOE {value:.3f} from {at:.3f} s until {end}")
            elif key == "AT" and value < 0:
                reason = "start time must be >= 0 s"
            elif key == "END" and value != -1 and value <= staged["AT"]:
                reason = "end must be after LOE_AT, or -1"
            else:
                self.staged[rotor] = staged
        if reason:
            self.say(f"{name} refused: {reason}", mavlink2.MAV_SEVERITY_WARNING, addr)
        self.send_param(name, addr)

    def handle_command(self, msg, addr) -> None:
        if msg.target_system not in (0, wire.PLANT_SYSID):
            return

        def ack(result: int, why: str = "") -> None:
            if why:
                self.say(why, mavlink2.MAV_SEVERITY_WARNING, addr)
            self.endpoint.send(
                mavlink2.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                     msg.get_srcComponent()),
                addr,
            )

        if msg.command != mavlink2.MAV_CMD_INJECT_FAILURE:
            ack(mavlink2.MAV_RESULT_UNSUPPORTED, f"command {msg.command} not supported")
            return
        unit, ftype, instance = msg.param1, msg.param2, msg.param3
        if unit != mavlink2.FAILURE_UNIT_SYSTEM_MOTOR:
            ack(mavlink2.MAV_RESULT_UNSUPPORTED, f"failure unit {unit:g} not supported (motor=101)")
            return
        if instance != int(instance) or not 0 <= instance <= 4:
            ack(mavlink2.MAV_RESULT_DENIED, f"motor instance must be 1..4 (0 = all), got {instance:g}")
            return
        rotor = int(instance)
        if ftype == mavlink2.FAILURE_TYPE_OFF:
            if rotor == 0:
                ack(mavlink2.MAV_RESULT_DENIED, "refusing to fail all motors at once; name one (1..4)")
                return
            self.plant.faults.fail(rotor)
            ack(mavlink2.MAV_RESULT_ACCEPTED)
            self.say(f"rotor {rotor} FAILED (injected)", mavlink2.MAV_SEVERITY_CRITICAL)
        elif ftype == mavlink2.FAILURE_TYPE_OK:
            self.plant.faults.clear(rotor or None)
            for r in [rotor] if rotor else range(1, 5):
                self.staged[r] = {"AT": 0.0, "END": -1.0, "VAL": 0.0}
            ack(mavlink2.MAV_RESULT_ACCEPTED)
            self.say(f"faults cleared on {'rotor ' + str(rotor) if rotor else 'all rotors'}")
        else:
            ack(mavlink2.MAV_RESULT_UNSUPPORTED, f"failure type {ftype:g} not supported (off=1, ok=0)")

    def apply(self, cmd: wire.ActuatorCommand) -> None:
        """Hold ``cmd`` from now on (zero thrust unless armed)."""
        self.last_command_usec = cmd.time_usec
        self.armed = cmd.armed
        self.command = cmd.thrust_fraction[None, :] * self.cfg.vehicle.T_max if cmd.armed else 0 * self.command
        self.last_command_wall = time.monotonic()

    def stamp(self, k: int) -> int:
        """time_usec of step k."""
        return int(round(k * self.cfg.step * 1e6))

    def handle(self, msgs, answer_time: int | None = None) -> bool:
        """Process received messages; True if the command answering ``answer_time`` arrived."""
        answered = False
        for msg, addr in msgs:
            mtype = msg.get_type()
            if mtype == "HIL_ACTUATOR_CONTROLS":
                cmd = wire.decode_actuators(msg)
                if cmd is None:
                    self.endpoint.counters["nonfinite"] += 1
                    continue
                if self.lockstep and answer_time is not None:
                    # A lockstep answer echoes a pose not yet stepped and is armed: the companion's hello and its
                    # disarm on the way out carry a pose's time stamp too, but stepping on them made seeded
                    # flights differ.
                    if cmd.time_usec < answer_time or cmd.time_usec in self.pending or not cmd.armed:
                        self.stale += 1  # already stepped, already answered (first answer wins), or a hello
                        continue
                    self.pending[cmd.time_usec] = cmd
                    self.last_command_wall = time.monotonic()
                    answered = answered or cmd.time_usec == answer_time
                    continue
                if cmd.time_usec < self.last_command_usec:  # older than a command already applied
                    self.endpoint.counters["time_backwards"] += 1
                    continue
                self.apply(cmd)
                answered = True
            elif mtype == "COMMAND_LONG":
                self.handle_command(msg, addr)
            elif mtype == "PARAM_SET":
                self.handle_param_set(msg, addr)
            elif mtype == "PARAM_REQUEST_LIST":
                for name in self.params():
                    self.send_param(name, addr)
            elif mtype == "PARAM_REQUEST_READ":
                name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode()
                if name in self.params():
                    self.send_param(name, addr)
        return answered

    # ---------------------------------------------------------------- loop
    def heartbeat(self) -> None:
        now = time.monotonic()
        if now - self.last_heartbeat >= 1.0:
            self.last_heartbeat = now
            self.endpoint.send(
                mavlink2.MAVLink_heartbeat_message(
                    mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC,
                    wire.ARMED_FLAG if self.armed else 0, 0, mavlink2.MAV_STATE_ACTIVE, 3,
                )
            )

    def send_pose(self, k: int | None = None) -> int:
        """Send the pose of step k (default: the current step); returns its time stamp."""
        k = self.plant.k if k is None else k
        position, eta1 = self.plant.measurement(k)
        time_usec = self.stamp(k)
        self._last_pose = wire.pose_message(time_usec, position[0], eta1[0])
        self.endpoint.send(self._last_pose)
        return time_usec

    def advance(self) -> None:
        self.plant.thrust_cmd = np.clip(self.command, 0.0, self.cfg.vehicle.T_max)
        self.log.append(self.plant.truth_row())
        self.plant.step(self.command)
        self.steps += 1
        if self.after_step is not None:
            self.after_step(self.plant)

    def wait_for_peer(self) -> None:
        deadline = time.monotonic() + self.idle_timeout
        while self.endpoint.peer is None and not self._stop:
            self.handle(self.endpoint.poll(0.1))
            if time.monotonic() > deadline:
                raise StopFlightError(f"no companion talked to the plant within {self.idle_timeout:g} s")

    def run_lockstep(self) -> None:
        """The plant steps from t_k only with the answer to pose k (time_usec echoed), as PX4 SITL does.

        With a mocap delay of d steps, the poses of steps k+1 .. k+d are already determined before step k is
        integrated (they are samples of steps up to k), so up to ``min(d, LOCKSTEP_AHEAD)`` of them go out
        ahead: the companion computes the next command while the plant integrates, and the flight is the same,
        bit for bit, as with strict alternation (``strict_lockstep``, or a profile without delay).
        """
        self.wait_for_peer()
        n_steps = int(round(self.cfg.duration / self.cfg.step))
        ahead = 0 if self.strict_lockstep else min(self.plant.mocap.delay_steps, LOCKSTEP_AHEAD)
        sent: dict[int, mavlink2.MAVLink_message] = {}
        while self.plant.k < n_steps and not self._stop:
            k = self.plant.k
            for j in range(max(sent, default=k - 1) + 1, min(k + ahead, n_steps - 1) + 1):
                self.send_pose(j)
                sent[j] = self._last_pose
            if k not in sent:  # strict alternation: pose k only now that step k-1 is done
                self.send_pose(k)
                sent[k] = self._last_pose
            t_usec = self.stamp(k)
            self.heartbeat()
            waiting_since = time.monotonic()
            last_resend = waiting_since
            while not self._stop and t_usec not in self.pending:
                self.handle(self.endpoint.poll(0.2), answer_time=t_usec)
                now = time.monotonic()
                if now - waiting_since > self.idle_timeout:
                    raise StopFlightError(f"companion stopped answering at t={self.plant.t:.3f} s")
                if now - last_resend > 1.0:  # a datagram may have been lost: send the unanswered poses again
                    last_resend = now
                    for j in sorted(sent):
                        self.endpoint.send(sent[j])
            if self._stop:
                break
            self.apply(self.pending.pop(t_usec))
            del sent[k]
            self.advance()

    def run_realtime(self) -> None:
        n_steps = int(round(self.cfg.duration / self.cfg.step))
        start = time.monotonic()
        while self.plant.k < n_steps and not self._stop:
            self.handle(self.endpoint.poll(0.0))
            if time.monotonic() - self.last_command_wall > self.cfg.command_timeout:
                self.command = np.zeros((1, 4))  # ESC timeout: spin down
            self.advance()
            self.send_pose()
            self.heartbeat()
            target = start + self.plant.k * self.cfg.step
            while not self._stop:
                remaining = target - time.monotonic()
                if remaining <= 0:
                    break
                self.handle(self.endpoint.poll(remaining))

    def run(self) -> int:
        def on_signal(signum, frame):
            self._stop = True

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        rc = 0
        try:
            if self.verbose:
                mode = "lockstep" if self.lockstep else "real time"
                print(f"[sitl] {self.cfg.profile} profile, {mode}, listening on "
                      f"{self.endpoint.address[0]}:{self.endpoint.address[1]}, "
                      f"{self.cfg.duration:g} s, seed {self.cfg.seed}", flush=True)
            (self.run_lockstep if self.lockstep else self.run_realtime)()
        except StopFlightError as exc:
            print(f"[sitl] stopped: {exc}", flush=True)
            rc = 3
        finally:
            for s, h in old.items():
                signal.signal(s, h)
            self.log.close()
            self.endpoint.close()
        if self.verbose:
            print(f"[sitl] {self.steps} steps to t={self.plant.t:.3f} s; truth log {self.log.path} "
                  f"({self.log.rows_written} rows); wire: {self.endpoint.counters.summary()} "
                  f"stale_answers={self.stale}", flush=True)
        return rc
