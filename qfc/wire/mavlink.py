"""MAVLink 2 (``common`` dialect) codec and UDP endpoint used by the plant, the companion and ``qfc inject``.

Messages on the wire (SPEC section 8):

- ATT_POS_MOCAP (#138), plant -> companion: time_usec, q = (w, x, y, z) of body FRD in world NED,
  x, y, z in metres (NED).
- HIL_ACTUATOR_CONTROLS (#93), companion -> plant: controls[0..3] = T_i / T_max in [0, 1],
  mode with MAV_MODE_FLAG_SAFETY_ARMED (128), flags bit 0 = lockstep, time_usec echoing the pose answered.
- HEARTBEAT both ways; COMMAND_LONG / COMMAND_ACK, PARAM_SET / PARAM_VALUE, STATUSTEXT for faults.

Every datagram is parsed on its own (a truncated one cannot poison the next). Whatever is malformed,
from an unexpected sender, or carries NaN/inf is dropped and counted in :class:`WireCounters`.
"""

from __future__ import annotations

import math
import os
import select
import socket
from collections import Counter
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from qfc.wire import frames  # noqa: E402

PLANT_SYSID = 1
PLANT_COMPID = mavlink2.MAV_COMP_ID_AUTOPILOT1
COMPANION_SYSID = 1
COMPANION_COMPID = mavlink2.MAV_COMP_ID_ONBOARD_COMPUTER
GCS_SYSID = 255
GCS_COMPID = mavlink2.MAV_COMP_ID_MISSIONPLANNER

ARMED_FLAG = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
LOCKSTEP_FLAG = 1

# HIL_ACTUATOR_CONTROLS.time_usec of a command that answers no pose (the companion's hello before the first pose,
# its disarm on the way out): no pose is ever stamped with it, so a plant that matches answers by time_usec cannot
# take either for the answer to pose 0.
NO_POSE_USEC = 2**64 - 1
# HEARTBEAT.system_status with which the plant says its flight is over (then the companion exits 0; poses that
# stop without it are a lost plant).
FLIGHT_OVER_STATUS = mavlink2.MAV_STATE_POWEROFF

MAX_DATAGRAM = 2048
QUATERNION_NORM_TOLERANCE = 0.1  # a quaternion further than this from unit norm is refused


@dataclass
class Pose:
    """A motion-capture sample in thesis frames (one vehicle)."""

    time_usec: int
    position: np.ndarray  # (3,) thesis world
    eta1: np.ndarray  # (3,) phi, theta, psi (psi wrapped)


@dataclass
class ActuatorCommand:
    """Per-rotor thrust command as a fraction of T_max (one vehicle)."""

    time_usec: int
    thrust_fraction: np.ndarray  # (4,)
    armed: bool
    lockstep: bool


class WireCounters(Counter):
    """Counts of what arrived and what was dropped, by reason."""

    DROP_REASONS = ("malformed", "unexpected_sender", "nonfinite", "time_backwards", "out_of_range")

    def dropped(self) -> int:
        return sum(self[k] for k in self.DROP_REASONS)

    def summary(self) -> str:
        parts = [f"{k}={self[k]}" for k in ("received", *self.DROP_REASONS)]
        return " ".join(parts)


def _finite(values) -> bool:
    return all(math.isfinite(v) for v in values)


def pose_message(time_usec: int, position: np.ndarray, eta1: np.ndarray) -> mavlink2.MAVLink_message:
    """ATT_POS_MOCAP from a thesis-frame pose (position (3,), Euler angles (3,))."""
    p_ned = frames.position_to_ned(position[None, :])[0]
    q = frames.euler_to_quaternion_ned(eta1[None, :])[0]
    return mavlink2.MAVLink_att_pos_mocap_message(
        int(time_usec), [float(v) for v in q], float(p_ned[0]), float(p_ned[1]), float(p_ned[2])
    )


def decode_pose(msg: mavlink2.MAVLink_message) -> Pose | None:
    """Thesis-frame pose from ATT_POS_MOCAP, or None if it holds NaN/inf or a non-unit quaternion."""
    q = msg.q
    p_ned = (msg.x, msg.y, msg.z)
    if not (_finite(q) and _finite(p_ned)):
        return None
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        return None
    eta1 = frames.quaternion_ned_to_euler(np.array([q], dtype=float) / norm)[0]
    return Pose(int(msg.time_usec), frames.position_from_ned(np.array([p_ned], dtype=float))[0], eta1)


def actuator_message(
    time_usec: int, thrust_fraction: np.ndarray, armed: bool, lockstep: bool
) -> mavlink2.MAVLink_message:
    controls = [0.0] * 16
    controls[:4] = [float(v) for v in thrust_fraction]
    return mavlink2.MAVLink_hil_actuator_controls_message(
        int(time_usec), controls, ARMED_FLAG if armed else 0, LOCKSTEP_FLAG if lockstep else 0
    )


def decode_actuators(msg: mavlink2.MAVLink_message) -> ActuatorCommand | None:
    """Per-rotor fractions from HIL_ACTUATOR_CONTROLS, or None if any is NaN/inf."""
    controls = list(msg.controls[:4])
    if not _finite(controls):
        return None
    return ActuatorCommand(
        int(msg.time_usec),
        np.clip(np.array(controls, dtype=float), 0.0, 1.0),
        bool(msg.mode & ARMED_FLAG),
        bool(msg.flags & LOCKSTEP_FLAG),
    )


class Endpoint:
    """A UDP socket that speaks MAVLink 2 as one (sysid, compid).

    ``expected`` maps a message type (e.g. ``"HIL_ACTUATOR_CONTROLS"``) to the only system id it is
    accepted from; other message types are accepted from anyone. ``peer`` is where :meth:`send` goes by
    default; with ``learn_peer`` the first accepted message of a type in ``expected`` sets it.
    """

    def __init__(
        self,
        bind: tuple[str, int],
        sysid: int,
        compid: int,
        peer: tuple[str, int] | None = None,
        expected: dict[str, int] | None = None,
        learn_peer: bool = False,
    ):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(bind)
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self.peer = peer
        self.learn_peer = learn_peer
        self.expected = expected or {}
        self.counters = WireCounters()
        self._packer = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> Endpoint:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def send(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int] | None = None) -> bool:
        target = addr or self.peer
        if target is None:
            return False
        try:
            self.sock.sendto(msg.pack(self._packer), target)
        except OSError:
            self.counters["send_failed"] += 1
            return False
        return True

    def _parse(self, data: bytes) -> list[mavlink2.MAVLink_message]:
        p = self._parser
        p.buf = bytearray()
        p.buf_index = 0
        p.expected_length = mavlink2.HEADER_LEN_V1 + 2
        p.have_prefix_error = False
        try:
            msgs = p.parse_buffer(data) or []
        except Exception:  # pymavlink raises a variety of errors on garbage
            return []
        good = [m for m in msgs if m.get_type() != "BAD_DATA"]
        if len(good) != len(msgs) or p.buf_len() > 0:
            return []
        return good

    def poll(self, timeout: float = 0.0) -> list[tuple[mavlink2.MAVLink_message, tuple[str, int]]]:
        """Wait up to ``timeout`` s for datagrams, then drain the socket; returns accepted messages."""
        out: list[tuple[mavlink2.MAVLink_message, tuple[str, int]]] = []
        if timeout > 0:
            ready, _, _ = select.select([self.sock], [], [], timeout)
            if not ready:
                return out
        while True:
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on a connected peer
                continue
            msgs = self._parse(data)
            if not msgs:
                self.counters["malformed"] += 1
                continue
            for msg in msgs:
                mtype = msg.get_type()
                want = self.expected.get(mtype)
                if want is not None and msg.get_srcSystem() != want:
                    self.counters["unexpected_sender"] += 1
                    continue
                if want is not None and self.learn_peer and self.peer != addr:
                    self.peer = addr
                self.counters["received"] += 1
                out.append((msg, addr))
        return out
