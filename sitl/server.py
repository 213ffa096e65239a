"""The plant's MAVLink endpoint: streams mocap poses, takes per-rotor thrusts, takes fault injection.

Lockstep (as PX4 SITL): the plant owns the clock; it sends the pose of step k and steps only when the
HIL_ACTUATOR_CONTROLS answering that pose (time_usec echoed) arrives. Real time: the plant steps on the
wall clock with the latest command; if commands stop for ``command_timeout`` the rotors spin down, as an
ESC would; if the plant process itself falls more than STALL_REANCHOR behind the wall clock (stopped, starved)
the simulated world pauses with it instead of replaying the lost time at full speed. When the flight has run
its duration the plant tells its companion so with a few HEARTBEATs
whose system_status is wire.FLIGHT_OVER_STATUS.

A pose frame the motion-capture link does not deliver (sitl.mocap: a dropped frame, or no new frame under
latency jitter; Plant.pose_delivered) is not sent. In lockstep the plant then steps on without an answer, on the
command it holds (an ESC keeps its last command), as the vehicle flies on while the companion waits for a pose.

The companion is bound once per flight (:class:`CommandGate`): the first valid, fresh HIL_ACTUATOR_CONTROLS
(signed, with a key) from system id 1 fixes the address poses go to and the only address commands are taken
from. With a key, and only then, a restarted companion (a new address) takes over once the bound one has sent
no command for longer than ``command_timeout``: it is gone, not racing; without a key nobody else ever does.
Ground stations (:class:`GroundStations`) get a HEARTBEAT a second while they talk to the plant; a full
parameter list goes to each at most once a second (:class:`RequestLimiter`).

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

from qfc.wire import frames
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from sitl.plant import Plant, PlantConfig
from sitl.truthlog import TruthLog

PARAM_REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
LOCKSTEP_AHEAD = 2  # poses sent ahead of the one being answered, when the mocap delay allows it
LOCKSTEP_RESEND = 0.25  # s without the answer awaited: every unanswered pose is sent again (a datagram was lost)
STALL_REANCHOR = 0.1  # s behind real time after which a real-time plant takes its own stall as a pause
GROUND_STATION_WINDOW = 10.0  # s: a ground station is an address that talked to the plant this recently
MAX_GROUND_STATIONS = 4  # HEARTBEAT goes to at most this many (the least recently heard gives way)
PARAM_LIST_INTERVAL = 1.0  # s: at most one full parameter list per sender in this time
FLIGHT_OVER_REPEATS = 3  # end-of-flight HEARTBEATs to the companion, FLIGHT_OVER_GAP s apart
FLIGHT_OVER_GAP = 0.01
GROUND_STATION_TYPES = ("COMMAND_LONG", "PARAM_SET", "PARAM_REQUEST_LIST", "PARAM_REQUEST_READ", "HEARTBEAT")


class StopFlightError(Exception):
    """The plant cannot go on (no companion, or it stopped answering)."""

    pass


class CommandGate:
    """Which HIL_ACTUATOR_CONTROLS the plant may fly, and who its companion is (bound once per flight).

    A command gets through if it comes from the bound companion (or, before one is bound, from anyone), every
    control is finite and in [0, 1] (refused, never clipped), and it is fresh: a hello (disarmed, time_usec
    wire.NO_POSE_USEC, or 0 from a companion older than NO_POSE_USEC) or stamped no later than the newest pose
    sent. The first command that gets through binds its sender. A refused command is counted by reason in
    ``counters`` (unbound_sender, nonfinite, out_of_range, future) and changes nothing: no binding, no clock.
    Malformed, unsigned and wrong-system-id datagrams never get here (wire.Endpoint drops them).

    Re-binding (a companion restarted after a crash comes from a new port): only when the plant is ``signed``
    (the endpoint let through nothing but frames signed with the flight's key, so the new sender holds the key)
    and the bound companion has had no command admitted for longer than ``silence`` s (the plant's command
    timeout: it is gone, its rotors already spun down, not merely racing a second process). Then a command
    that passes every other check binds its sender instead (counted in ``rebinds``). Unsigned, a new sender is
    never bound: any local process could take the vehicle. Each refused sender is named once (``say``), with
    the reason, not per datagram (at most MAX_REFUSAL_NOTES senders a flight).
    """

    MAX_REFUSAL_NOTES = 4

    def __init__(self, counters: wire.WireCounters, signed: bool = False, silence: float = 0.1,
                 clock: Callable[[], float] = time.monotonic, say: Callable[[str], None] | None = None):
        self.counters = counters
        self.signed = signed
        self.silence = silence
        self.clock = clock
        self.say = say
        self.companion: tuple[str, int] | None = None
        self.newest_pose_usec: int | None = None
        self.last_admitted: float | None = None  # clock time of the bound companion's newest admitted command
        self.rebinds = 0
        self.noted: set[tuple[str, int]] = set()  # refused senders already named

    def pose_sent(self, time_usec: int) -> None:
        if self.newest_pose_usec is None or time_usec > self.newest_pose_usec:
            self.newest_pose_usec = time_usec

    def silent_for(self) -> float:
        """Seconds since the bound companion's newest admitted command (inf before one is bound)."""
        return np.inf if self.last_admitted is None else self.clock() - self.last_admitted

    def admit(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int]) -> wire.ActuatorCommand | None:
        """The command ``msg`` from ``addr`` if the plant may act on it, else None (counted)."""
        other = self.companion is not None and addr != self.companion
        takeover = other and self.signed and self.silent_for() > self.silence
        reason = "unbound_sender" if other and not takeover else wire.actuator_refusal(msg)
        cmd = wire.decode_actuators(msg) if reason is None else None
        if cmd is not None and not wire.is_hello(cmd) and \
                (self.newest_pose_usec is None or cmd.time_usec > self.newest_pose_usec):
            reason, cmd = "future", None
        if cmd is None:
            self.counters[reason] += 1
            if reason == "unbound_sender":
                self._note_refusal(addr)
            return None
        if takeover:
            previous, silent = self.companion, self.silent_for()
            self.rebinds += 1
            self._tell(f"companion re-bound: {_fmt(previous)} -> {_fmt(addr)} (signed; {_fmt(previous)} sent no "
                       f"command for {silent:.3f} s)")
        if self.companion is None or takeover:
            self.companion = addr
        self.last_admitted = self.clock()
        return cmd

    def _note_refusal(self, addr: tuple[str, int]) -> None:
        if addr in self.noted or len(self.noted) >= self.MAX_REFUSAL_NOTES:
            return
        self.noted.add(addr)
        bound = _fmt(self.companion)
        if not self.signed:
            why = (f"the plant is bound to {bound} and never re-binds without a signing key (any local process "
                   "could take the vehicle); run the plant and its companions with --key to let a restarted "
                   "companion take over")
        else:
            why = (f"the bound companion {bound} is still commanding (last {self.silent_for():.3f} s ago); a signed "
                   f"companion takes over only after {self.silence:g} s without one")
        self._tell(f"refusing commands from {_fmt(addr)}: {why} (counted as unbound_sender; said once)")

    def _tell(self, text: str) -> None:
        if self.say is not None:
            self.say(text)


def _fmt(addr: tuple[str, int] | None) -> str:
    return "none" if addr is None else f"{addr[0]}:{addr[1]}"


class GroundStations:
    """The addresses that talked to the plant as a ground station (COMMAND_LONG, PARAM_*, HEARTBEAT) in the
    last ``window`` s, at most ``limit`` of them: the plant's HEARTBEAT goes to these."""

    def __init__(self, window: float = GROUND_STATION_WINDOW, limit: int = MAX_GROUND_STATIONS,
                 clock: Callable[[], float] = time.monotonic):
        self.window, self.limit, self.clock = window, limit, clock
        self.last_heard: dict[tuple[str, int], float] = {}

    def heard(self, addr: tuple[str, int]) -> None:
        self.last_heard.pop(addr, None)
        self.last_heard[addr] = self.clock()  # newest last
        while len(self.last_heard) > self.limit:
            del self.last_heard[next(iter(self.last_heard))]

    def current(self) -> list[tuple[str, int]]:
        now = self.clock()
        for addr in [a for a, t in self.last_heard.items() if now - t > self.window]:
            del self.last_heard[addr]
        return list(self.last_heard)


class RequestLimiter:
    """At most one answer per ``interval`` s to each sender (a PARAM_REQUEST_LIST flood gets one list a second
    back, less than its own size); the table of senders holds at most ``limit`` recent ones."""

    def __init__(self, interval: float = PARAM_LIST_INTERVAL, limit: int = 64,
                 clock: Callable[[], float] = time.monotonic):
        self.interval, self.limit, self.clock = interval, limit, clock
        self.last_answered: dict[tuple[str, int], float] = {}

    def allow(self, addr: tuple[str, int]) -> bool:
        now = self.clock()
        last = self.last_answered.get(addr)
        if last is not None and now - last < self.interval:
            return False
        if last is None and len(self.last_answered) >= self.limit:
            for a in [a for a, t in self.last_answered.items() if now - t >= self.interval]:
                del self.last_answered[a]
            if len(self.last_answered) >= self.limit:
                return False
        self.last_answered[addr] = now
        return True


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
        signing: bytes | None = None,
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
            signing=signing,
        )
        self.gate = CommandGate(self.endpoint.counters, signed=signing is not None, silence=cfg.command_timeout,
                                say=self.note)
        self.ground = GroundStations()
        self.param_lists = RequestLimiter()
        try:
            self.log = TruthLog(log_path)
        except BaseException:
            self.endpoint.close()
            raise
        self.command = np.zeros((1, 4))
        self.armed = False
        self.last_command_wall = -np.inf
        self._flight_started: tuple[float, float] | None = None  # (monotonic, process CPU) at the first command
        self.last_heartbeat = 0.0
        self.staged = {i: {"AT": 0.0, "END": -1.0, "VAL": 0.0} for i in range(1, 5)}
        self.stale = 0
        self.stalls = 0  # real time: times the process fell STALL_REANCHOR behind and the clock was re-anchored
        self.poses_dropped = 0  # poses the motion-capture link did not deliver (not sent)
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

    def note(self, text: str) -> None:
        """A line in the plant's log only (nothing goes on the wire)."""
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
        if not np.isfinite(instance) or instance != int(instance) or not 0 <= instance <= 4:  # NaN/inf: no crash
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
        """Hold ``cmd`` from now on (zero thrust unless armed); a hello sets no clock."""
        if not wire.is_hello(cmd):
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
                cmd = self.gate.admit(msg, addr)
                if cmd is None:
                    continue
                self.endpoint.peer = self.gate.companion  # poses go to the bound companion only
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
                continue
            if mtype in GROUND_STATION_TYPES and addr != self.gate.companion:
                self.ground.heard(addr)
            if mtype == "COMMAND_LONG":
                self.handle_command(msg, addr)
            elif mtype == "PARAM_SET":
                self.handle_param_set(msg, addr)
            elif mtype == "PARAM_REQUEST_LIST":
                if not self.param_lists.allow(addr):
                    self.endpoint.counters["rate_limited"] += 1
                    continue
                for name in self.params():
                    self.send_param(name, addr)
            elif mtype == "PARAM_REQUEST_READ":
                name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else msg.param_id.decode()
                if name in self.params():
                    self.send_param(name, addr)
        return answered

    # ---------------------------------------------------------------- loop
    def heartbeat_message(self, status: int = mavlink2.MAV_STATE_ACTIVE) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC,
                                                  wire.ARMED_FLAG if self.armed else 0, 0, status, 3)

    def heartbeat(self) -> None:
        """Once a second: HEARTBEAT to the companion and to the ground stations that talk to the plant."""
        now = time.monotonic()
        if now - self.last_heartbeat >= 1.0:
            self.last_heartbeat = now
            msg = self.heartbeat_message()
            self.endpoint.send(msg)
            for addr in self.ground.current():
                if addr != self.gate.companion:
                    self.endpoint.send(msg, addr)

    def flight_over(self) -> None:
        """The flight has run its duration: tell the companion (a few times, UDP may lose one)."""
        msg = self.heartbeat_message(wire.FLIGHT_OVER_STATUS)
        for i in range(FLIGHT_OVER_REPEATS if self.gate.companion is not None else 0):
            if i:
                time.sleep(FLIGHT_OVER_GAP)
            self.endpoint.send(msg)

    def send_pose(self, k: int | None = None) -> int | None:
        """Send the pose of step k (default: the current step); returns its time stamp, or None where the link
        did not deliver it (nothing sent)."""
        k = self.plant.k if k is None else k
        if not self.plant.pose_delivered(k)[0]:
            self.poses_dropped += 1
            self._last_pose = None
            return None
        position, eta1 = self.plant.measurement(k)
        time_usec = self.stamp(k)
        self._last_pose = wire.pose_message(time_usec, position[0], eta1[0])
        if self.endpoint.send(self._last_pose):
            self.gate.pose_sent(time_usec)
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
        while self.gate.companion is None and not self._stop:
            self.handle(self.endpoint.poll(0.1))
            self.heartbeat()  # ground stations that talk to a waiting plant see it alive
            if time.monotonic() > deadline:
                raise StopFlightError(f"no companion talked to the plant within {self.idle_timeout:g} s")

    def run_lockstep(self) -> None:
        """The plant steps from t_k only with the answer to pose k (time_usec echoed), as PX4 SITL does.

        With a mocap delay of d steps, the poses of steps k+1 .. k+d are already determined before step k is
        integrated (they are samples of steps up to k), so up to ``min(d, LOCKSTEP_AHEAD)`` of them go out
        ahead: the companion computes the next command while the plant integrates, and the flight is the same,
        bit for bit, as with strict alternation (``strict_lockstep``, or a profile without delay). A pose the
        link does not deliver is not sent and not waited for (``sent[k]`` None): step k holds the last command.
        """
        self.wait_for_peer()
        self._start_flight()
        n_steps = int(round(self.cfg.duration / self.cfg.step))
        ahead = 0 if self.strict_lockstep else min(self.plant.mocap.delay_steps, LOCKSTEP_AHEAD)
        sent: dict[int, mavlink2.MAVLink_message | None] = {}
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
            if sent[k] is None:  # not delivered: nobody answers it; the vehicle flies on the held command
                self.handle(self.endpoint.poll(0.0), answer_time=t_usec)
                del sent[k]
                self.advance()
                continue
            waiting_since = time.monotonic()
            last_resend = waiting_since
            while not self._stop and t_usec not in self.pending:
                self.handle(self.endpoint.poll(0.2), answer_time=t_usec)
                self.heartbeat()
                now = time.monotonic()
                if now - waiting_since > self.idle_timeout:
                    raise StopFlightError(f"companion stopped answering at t={self.plant.t:.3f} s")
                if now - last_resend > LOCKSTEP_RESEND:
                    last_resend = now
                    for j in sorted(sent):
                        if sent[j] is not None:
                            self.endpoint.send(sent[j])
            if self._stop:
                break
            self.apply(self.pending.pop(t_usec))
            del sent[k]
            self.advance()

    def run_realtime(self) -> None:
        """The plant steps on the wall clock from the first command of a companion (the flight's time, and the
        scenario's faults with it, count from there: a companion's start-up, seconds on a slow machine, does not
        eat into the flight), whether or not later commands come."""
        n_steps = int(round(self.cfg.duration / self.cfg.step))
        self.wait_for_peer()
        self.last_command_wall = time.monotonic()
        self._start_flight()
        start = time.monotonic()
        while self.plant.k < n_steps and not self._stop:
            self.handle(self.endpoint.poll(0.0))
            if time.monotonic() - self.last_command_wall > self.cfg.command_timeout:
                self.command = np.zeros((1, 4))  # ESC timeout: spin down
            self.advance()
            self.send_pose()
            self.heartbeat()
            target = start + self.plant.k * self.cfg.step
            behind = time.monotonic() - target
            if behind > STALL_REANCHOR:
                # The plant process itself was stopped (SIGSTOP, a swapped-out machine): the simulated world
                # pauses with it rather than replaying the lost time at full speed on one stale command.
                # (A motion-capture or link stall, where the vehicle flies on, is a dropped pose, not this.)
                start += behind
                target += behind
                self.stalls += 1
                if self.verbose:
                    print(f"[sitl t={self.plant.t:8.3f}] fell {behind:.3f} s behind real time (the process was "
                          "stalled): the clock resumes from here", flush=True)
            while not self._stop:
                remaining = target - time.monotonic()
                if remaining <= 0:
                    break
                self.handle(self.endpoint.poll(remaining))

    def _start_flight(self) -> None:
        """The companion is bound: the flight's clock starts now (said once, for the tools that time a flight)."""
        self._flight_started = (time.monotonic(), time.process_time())
        if self.verbose:
            print(f"[sitl] companion {_fmt(self.gate.companion)}: the flight's clock starts", flush=True)

    def _flight_time(self) -> str:
        """`` flight_wall_s=W flight_cpu_s=C``: wall and CPU seconds from the companion's first command to the end
        (start-up and the wait for a companion left out), or nothing if the flight never started."""
        if self._flight_started is None:
            return ""
        wall, cpu = time.monotonic() - self._flight_started[0], time.process_time() - self._flight_started[1]
        return f" flight_wall_s={wall:.3f} flight_cpu_s={cpu:.3f}"

    def run(self) -> int:
        def on_signal(signum, frame):
            self._stop = True

        old = {s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        rc = 0
        # The frame conversions are compiled kernels (qfc.jit): load them before the clock can start, not in the
        # first step (numba's start-up is 0.8-1.5 s on a slow machine; a real-time plant fell that far behind).
        frames.warm_up()
        try:
            if self.verbose:
                mode = "lockstep" if self.lockstep else "real time"
                signed = "signed" if self.endpoint.signing_key is not None else "unsigned"
                print(f"[sitl] {self.cfg.profile} profile, {mode}, listening on "
                      f"{self.endpoint.address[0]}:{self.endpoint.address[1]} ({signed} MAVLink 2), "
                      f"{self.cfg.duration:g} s, seed {self.cfg.seed}", flush=True)
                if self.cfg.realism:  # what this plant flies beyond the model (sitl/plant.py Plant.describe)
                    for line in self.plant.describe().splitlines():
                        print(f"[sitl] {line}", flush=True)
            (self.run_lockstep if self.lockstep else self.run_realtime)()
            if not self._stop:
                self.flight_over()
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
                  f"({self.log.rows_written} rows); companion {_fmt(self.gate.companion)}; wire: "
                  f"{self.endpoint.counters.summary()} stale_answers={self.stale} stalls={self.stalls} "
                  f"rebinds={self.gate.rebinds}"
                  f"{f' poses_dropped={self.poses_dropped}' if self.plant.mocap.lossy else ''}"
                  f"{self._flight_time()}", flush=True)
        return rc
