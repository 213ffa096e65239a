"""The companion's MAVLink ground-station view on its own UDP port (``qfc fly --gcs-port N``).

MAVProxy (``--master=udpout:127.0.0.1:N``), QGroundControl or a pymavlink client talks to it: the view
sends to every address that has sent it a datagram, and to the fixed ``targets`` (e.g. QGC's 14550).
It sends, as system 1 / component AUTOPILOT1, a quad-rotor:

- HEARTBEAT (1 Hz), autopilot PX4 so that a stock MAVProxy or QGroundControl names the mode (``GCS_MODES``,
  PX4's main/sub mode in custom_mode: nominal, accommodating, rotor_failure and disarmed show as OFFBOARD,
  failsafe_hold as LOITER, emergency_landing, failsafe_land and landed as LAND; the qfc mode itself is in the
  STATUSTEXT of each transition and in the telemetry), base_mode armed + custom-mode flags, system_status
  ACTIVE (CRITICAL while a rotor alarm is up, STANDBY when disarmed);
- SYS_STATUS (1 Hz): load = loop latency median / deadline (per mille), drop_rate_comm and errors_comm from
  the wire counters, errors_count1 = missed deadlines, errors_count2 = telemetry drops; no battery;
- ATTITUDE and LOCAL_POSITION_NED (``rate_hz``, sim time): the measured pose in NED/FRD, rates and velocity
  from the observer's estimate (Euler-angle rates, close to body rates near hover);
- STATUSTEXT on every mode change, on each rotor alarm raised or cleared and on detection by the fault
  diagnoser (when there is one), and relayed from the plant (fault injection), prefixed ``plant:``.

It takes COMMAND_LONG (or COMMAND_INT) MAV_CMD_NAV_LAND from any of them (QGroundControl's land, MAVProxy's
``long MAV_CMD_NAV_LAND``, ``qfc land``): the supervisor starts its landing and the view answers COMMAND_ACK
ACCEPTED, or DENIED with a STATUSTEXT saying why (no supervisor, already landing or landed); other commands
are UNSUPPORTED.

A ground station is an address that sent a datagram, so a sender of forged source addresses could make the view
stream to thousands of them, and a command flood would be answered datagram for datagram (a reflector): the view
streams to at most ``MAX_CLIENTS`` addresses (a newcomer past them is ignored until one goes quiet for
``CLIENT_TIMEOUT_S``) and answers at most ``COMMANDS_PER_SECOND`` commands a second per sender (a token bucket;
the rest are ignored). Both are counted (``refused``).

With a signing key (the companion's, qfc.wire.signing) everything it sends is signed and it takes only signed
frames: an unsigned ground station gets nothing back and cannot land the vehicle (the fixed ``targets`` still
get the signed stream).

The loop's tap only copies a few numbers on due ticks; packing, sending and reading the port happen in
:meth:`GcsView.service`. With a companion that is called by the loop itself, in the slack after each tick's
answer (``Companion.services``), at most ``DATAGRAMS_PER_SERVICE`` datagrams a call: no second thread competes
with the loop for the interpreter's lock (a thread that holds it while the kernel has preempted it delays the
next tick by milliseconds, whatever the loop's scheduling priority), and a flood on the GCS port costs the loop
a bounded share of its slack. Without a companion (tests, tools) a background thread calls it every 10 ms.
"""

from __future__ import annotations

import time

import numpy as np

from qfc.ground.mode import current_mode
from qfc.ground.queue import BackgroundQueue
from qfc.wire import frames
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2

GCS_VIEW_COMPID = mavlink2.MAV_COMP_ID_AUTOPILOT1
STATUSTEXT_LEN = 50
DATAGRAMS_PER_SERVICE = 16  # read per GcsView.service call; a ground station sends a few per second
MAX_CLIENTS = 8  # addresses the view streams to (besides its fixed targets); a newcomer past them is ignored
COMMANDS_PER_SECOND = 5.0  # COMMAND_LONG/INT answered per sender per second (burst of as many); the rest ignored
CLIENT_TIMEOUT_S = 10.0  # a client not heard for this long is no longer streamed to

# PX4's custom_mode (px4_custom_mode.h: main mode in bits 16-23, sub mode in bits 24-31) and the base_mode flags
# PX4 sends with it, for each qfc mode: what MAVProxy (pymavlink's mode_string_v10) and QGroundControl show.
PX4_OFFBOARD = (6, 0)  # PX4_CUSTOM_MAIN_MODE_OFFBOARD: an offboard computer flies the vehicle
PX4_AUTO_LOITER = (4, 3)  # PX4_CUSTOM_MAIN_MODE_AUTO, PX4_CUSTOM_SUB_MODE_AUTO_LOITER (PX4's "Hold")
PX4_AUTO_LAND = (4, 6)  # PX4_CUSTOM_MAIN_MODE_AUTO, PX4_CUSTOM_SUB_MODE_AUTO_LAND
PX4_AUTO_FLAGS = (mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
                  | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED)
GCS_MODES: dict[str, tuple[int, int]] = {
    "disarmed": PX4_OFFBOARD, "nominal": PX4_OFFBOARD, "accommodating": PX4_OFFBOARD,
    "rotor_failure": PX4_OFFBOARD, "emergency_landing": PX4_AUTO_LAND, "landed": PX4_AUTO_LAND,
    "failsafe_hold": PX4_AUTO_LOITER, "failsafe_land": PX4_AUTO_LAND,  # the pose-loss failsafe (qfc.failsafe)
}


def heartbeat_message(mode: str, armed: bool, alarm: bool) -> mavlink2.MAVLink_message:
    """The GCS view's HEARTBEAT in qfc mode ``mode`` (a mode not in ``GCS_MODES`` shows as OFFBOARD)."""
    main, sub = GCS_MODES.get(mode, PX4_OFFBOARD)
    status = (mavlink2.MAV_STATE_CRITICAL if alarm else
              mavlink2.MAV_STATE_ACTIVE if armed else mavlink2.MAV_STATE_STANDBY)
    return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_PX4,
                                              PX4_AUTO_FLAGS | (wire.ARMED_FLAG if armed else 0),
                                              (main << 16) | (sub << 24), status, 3)


class GcsView:
    """The GCS view of one vehicle of ``stack`` on UDP ``host``:``port``; ``signing``: the signing secret (default:
    the companion's, that of its pose link)."""

    def __init__(self, stack, port: int, host: str = "127.0.0.1", targets: list[tuple[str, int]] | None = None,
                 companion=None, rate_hz: float = 20.0, vehicle_index: int = 0, queue_length: int = 1024,
                 signing: bytes | None = None):
        self.stack = stack
        self.companion = companion
        self.vehicle_index = vehicle_index
        self.rate_hz = rate_hz
        if signing is None and companion is not None:
            signing = companion.endpoint.signing_key
        self.endpoint = wire.Endpoint((host, port), wire.COMPANION_SYSID, GCS_VIEW_COMPID, signing=signing)
        self.address = self.endpoint.address
        self.targets = list(targets or [])
        self.clients: dict[tuple[str, int], float] = {}  # address -> wall time last heard
        self._command_budget: dict[tuple[str, int], tuple[float, float]] = {}  # address -> (tokens, when)
        self.refused = {"clients": 0, "commands": 0}  # newcomers past MAX_CLIENTS, commands past the budget
        self.sent = {"HEARTBEAT": 0, "SYS_STATUS": 0, "ATTITUDE": 0, "LOCAL_POSITION_NED": 0, "STATUSTEXT": 0}
        self._last = -1
        self._mode = ("disarmed", "waiting for the first pose")
        self._alarms: tuple[bool, ...] = (False,) * 4
        self._detected = False
        self._t_ms = 0
        self._next_second = 0.0
        self.queue = BackgroundQueue(self._send, queue_length, poll_s=0.01, name="qfc-gcs", on_wake=self._timers,
                                     threaded=companion is None)
        if companion is not None:
            companion.taps.append(self)
            companion.message_taps.append(self.on_plant_message)
            companion.services.append(self.service)

    def service(self) -> None:
        """Send what the taps queued, read the port (commands, new clients), the 1 Hz messages when due."""
        self.queue.service()

    # ------------------------------------------------------------------ loop thread
    def __call__(self, record) -> None:
        t = record.measurement.t
        n = int(t * self.rate_hz + 1e-6)
        if n <= self._last:
            return
        self._last = n
        i = self.vehicle_index
        m, e = record.measurement, record.estimate
        self.queue.put(("pose", t, m.position[i].tolist(), m.eta1[i].tolist(), e.eta2[i].tolist(),
                        e.xi2[i].tolist()))
        mode = current_mode(self.stack, self.companion)
        if mode != self._mode:
            self._mode = mode
            self.queue.put(("text", mavlink2.MAV_SEVERITY_NOTICE, f"mode {mode[0]}: {mode[1]}"))
        d = record.diagnosis
        if d is not None:
            alarms = tuple(bool(a) for a in d.alarms[i])
            for rotor, (was, now) in enumerate(zip(self._alarms, alarms, strict=True), start=1):
                if now != was:
                    loe = float(d.loe_estimate[i, rotor - 1])
                    self.queue.put(("text", mavlink2.MAV_SEVERITY_CRITICAL if now else mavlink2.MAV_SEVERITY_INFO,
                                    f"rotor {rotor} alarm {'RAISED' if now else 'cleared'} LOE~{loe:.2f}"))
            self._alarms = alarms
            detected = bool(d.detected[i])
            if detected != self._detected:
                self._detected = detected
                self.queue.put(("text", mavlink2.MAV_SEVERITY_WARNING if detected else mavlink2.MAV_SEVERITY_INFO,
                                f"fault {'detected' if detected else 'no longer detected'} t={t:.2f}s"))

    def on_plant_message(self, msg) -> None:
        """Companion.message_taps: relay the plant's STATUSTEXT (fault injection, refusals)."""
        if msg.get_type() == "STATUSTEXT":
            text = msg.text if isinstance(msg.text, str) else msg.text.decode(errors="replace")
            self.queue.put(("text", int(msg.severity), "plant: " + text.rstrip("\x00")))

    # ------------------------------------------------------------------ service (the loop's slack, or a thread)
    def _destinations(self) -> list[tuple[str, int]]:
        return [*self.targets, *(a for a in self.clients if a not in self.targets)]

    def _emit(self, msg) -> None:
        for addr in self._destinations():
            self.endpoint.send(msg, addr)
        self.sent[msg.get_type()] += 1

    def _send(self, batch: list[tuple]) -> None:
        latest_pose = None
        for item in batch:
            if item[0] == "pose":
                latest_pose = item
            else:
                self._emit(mavlink2.MAVLink_statustext_message(item[1], item[2][:STATUSTEXT_LEN].encode()))
        if latest_pose is not None:  # a late batch sends only its newest pose
            _, t, position, eta1, rates, velocity = latest_pose
            self._t_ms = int(round(t * 1e3))
            att = frames.euler_to_ned(np.array([eta1]))[0]
            att[2] = float(np.angle(np.exp(1j * att[2])))  # yaw in (-pi, pi]
            w = frames.euler_to_ned(np.array([rates]))[0]
            p = frames.position_to_ned(np.array([position]))[0]
            v = frames.position_to_ned(np.array([velocity]))[0]
            self._emit(mavlink2.MAVLink_attitude_message(self._t_ms, *map(float, att), *map(float, w)))
            self._emit(mavlink2.MAVLink_local_position_ned_message(self._t_ms, *map(float, p), *map(float, v)))

    def _timers(self) -> None:
        for msg, addr in self.endpoint.poll(0.0, limit=DATAGRAMS_PER_SERVICE):
            now = time.monotonic()
            if addr not in self.clients and addr not in self.targets and len(self.clients) >= MAX_CLIENTS:
                self.refused["clients"] += 1
                continue
            self.clients[addr] = now
            if msg.get_type() in ("COMMAND_LONG", "COMMAND_INT"):
                if self._take_command_token(addr, now):
                    self._command(msg, addr)
                else:
                    self.refused["commands"] += 1
        now = time.monotonic()
        if now < self._next_second:
            return
        self._next_second = now + 1.0
        for addr, heard in list(self.clients.items()):
            if now - heard > CLIENT_TIMEOUT_S and addr not in self.targets:
                del self.clients[addr]  # a GCS that went quiet
                self._command_budget.pop(addr, None)
        mode, _ = self._mode
        armed = self.companion.armed if self.companion is not None else True
        self._emit(heartbeat_message(mode, armed, any(self._alarms)))
        load, drop_rate, errors, missed = 0, 0, 0, 0
        queue = getattr(self, "queue", None)  # the worker may wake before __init__ has stored it
        c = self.companion
        if c is not None:
            lat = c.stats.latencies.recent()
            if len(lat):
                load = int(min(1000, 1000 * float(np.median(lat)) / c.stats.period))
            counters = c.endpoint.counters
            errors = min(65535, counters.dropped())
            drop_rate = int(min(10000, 10000 * counters.dropped() / max(1, counters["received"])))
            missed = min(65535, c.stats.missed)
        self._emit(mavlink2.MAVLink_sys_status_message(0, 0, 0, load, 65535, -1, -1, drop_rate, errors, missed,
                                                       min(65535, queue.dropped if queue else 0), 0, 0))

    def _take_command_token(self, addr: tuple[str, int], now: float) -> bool:
        """Token bucket per sender: COMMANDS_PER_SECOND tokens a second, at most that many saved up."""
        tokens, when = self._command_budget.get(addr, (COMMANDS_PER_SECOND, now))
        tokens = min(COMMANDS_PER_SECOND, tokens + (now - when) * COMMANDS_PER_SECOND)
        ok = tokens >= 1.0
        self._command_budget[addr] = (tokens - 1.0 if ok else tokens, now)
        return ok

    def _command(self, msg, addr) -> None:
        """MAV_CMD_NAV_LAND: ask the supervisor to land; anything else is unsupported. Answered with COMMAND_ACK
        (and a STATUSTEXT saying why when refused)."""
        if msg.target_system not in (0, wire.COMPANION_SYSID):
            return
        refusal = None
        if msg.command != mavlink2.MAV_CMD_NAV_LAND:
            result, refusal = mavlink2.MAV_RESULT_UNSUPPORTED, f"command {msg.command} not supported"
        else:
            sup = getattr(self.stack, "supervisor", None)
            refusal = ("no supervisor in this companion: it cannot land by itself" if sup is None
                       else sup.request_land(f"MAV_CMD_NAV_LAND from {addr[0]}:{addr[1]}"))
            result = mavlink2.MAV_RESULT_DENIED if refusal else mavlink2.MAV_RESULT_ACCEPTED
        if refusal:
            self.endpoint.send(mavlink2.MAVLink_statustext_message(
                mavlink2.MAV_SEVERITY_WARNING, refusal[:STATUSTEXT_LEN].encode()), addr)
        self.endpoint.send(mavlink2.MAVLink_command_ack_message(msg.command, result, 0, 0, msg.get_srcSystem(),
                                                                msg.get_srcComponent()), addr)

    def close(self) -> None:
        if self.companion is not None:
            for taps, fn in ((self.companion.taps, self), (self.companion.message_taps, self.on_plant_message),
                             (self.companion.services, self.service)):
                if fn in taps:
                    taps.remove(fn)
        self.queue.close()
        self.endpoint.close()

    def summary(self) -> str:
        return (f"GCS view {self.address[0]}:{self.address[1]} clients={len(self._destinations())} "
                + " ".join(f"{k}={v}" for k, v in self.sent.items()) + f" dropped={self.queue.dropped}"
                + (f" refused clients={self.refused['clients']} commands={self.refused['commands']}"
                   if any(self.refused.values()) else "")
                + f"; wire: {self.endpoint.counters.summary()}")
