"""MAVLink 2 (``common`` dialect) codec and UDP endpoint used by the plant, the companion and ``qfc inject``.

Messages on the wire (SPEC section 8):

- ATT_POS_MOCAP (#138), plant -> companion: time_usec, q = (w, x, y, z) of body FRD in world NED,
  x, y, z in metres (NED).
- HIL_ACTUATOR_CONTROLS (#93), companion -> plant: controls[0..3] = T_i / T_max in [0, 1],
  mode with MAV_MODE_FLAG_SAFETY_ARMED (128), flags bit 0 = lockstep, time_usec echoing the pose answered.
- HEARTBEAT both ways; COMMAND_LONG / COMMAND_ACK, PARAM_SET / PARAM_VALUE, STATUSTEXT for faults.

Every datagram is parsed on its own (a truncated one cannot poison the next). Whatever is malformed,
from an unexpected sender or address, unsigned or wrongly signed or replayed (on an endpoint with a signing
key, qfc.wire.signing), or carries NaN/inf is dropped and counted in :class:`WireCounters`; a dropped datagram
changes nothing.

ATT_POS_MOCAP and HIL_ACTUATOR_CONTROLS, 500 Hz each way, are packed and parsed by qfc.wire.fastpath: byte for byte
what pymavlink packs, the same message objects it parses; every other message, and every datagram that is not
one well-formed frame of those two, goes through pymavlink as before.
"""

from __future__ import annotations

import errno
import math
import os
import select
import socket
import struct
from collections import Counter
from dataclasses import dataclass

import numpy as np

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from qfc.wire import fastpath, frames  # noqa: E402
from qfc.wire import signing as link_signing  # noqa: E402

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


def one_frame(data: bytes) -> bool:
    """``data`` is exactly one MAVLink frame by its header: a v2 frame (magic 0xFD: 10 header bytes, the payload,
    the CRC, 13 signature bytes if the signed flag is set) or a v1 frame (0xFE: 6 + payload + 2). qfc sends one
    frame per datagram, as MAVProxy, QGroundControl and PX4 do; anything else is refused before pymavlink's parser
    sees it (that parser retries at every magic byte of a junk datagram: up to ~1 ms for 2 KiB of it, a cheap way
    to take a loop's period)."""
    if len(data) < 8:
        return False
    if data[0] == 0xFD:
        return len(data) == 12 + data[1] + (13 if data[2] & 0x01 else 0)
    if data[0] == 0xFE:
        return len(data) == 8 + data[1]
    return False

# Bytes of kernel receive buffer asked for each endpoint (the kernel caps it at net.core.rmem_max): a flood of
# large junk datagrams then costs the real poses behind it nothing while the loop is busy for a few ms.
RECEIVE_BUFFER = 4 * 1024 * 1024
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
    """Counts of what arrived and what was dropped, by reason (one :class:`Endpoint`'s, plus what the process
    that owns it refused after decoding).

    malformed: not MAVLink, truncated, bad CRC; unexpected_sender: a message type from a system id other than
    the one it is accepted from; unexpected_address: a datagram not from the peer an endpoint talks only to;
    unbound_sender: a command from anyone but the plant's bound companion; unsigned, bad_signature, replayed:
    refused by signing; nonfinite, out_of_range, future, time_backwards: refused values and time stamps.
    """

    DROP_REASONS = ("malformed", "unexpected_sender", "unexpected_address", "unbound_sender", "unsigned",
                    "bad_signature", "replayed", "nonfinite", "out_of_range", "future", "time_backwards")

    def dropped(self) -> int:
        return sum(self[k] for k in self.DROP_REASONS)

    def summary(self) -> str:
        """``received=N`` and every drop reason, then any other counter that is not zero."""
        listed = ("received", *self.DROP_REASONS)
        parts = [f"{k}={self[k]}" for k in listed]
        parts += [f"{k}={v}" for k, v in sorted(self.items()) if k not in listed and v]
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


def quantized_pose(position: np.ndarray, eta1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """What the companion decodes from ATT_POS_MOCAP for thesis-frame poses ((N, 3), (N, 3)), without packing:
    the NED position and the quaternion as the message's float32 fields, the quaternion normalized and turned
    back into Euler angles as :func:`decode_pose` does. The batch flights' stand-in for the codec
    (qfc.studies.batch): for one vehicle, bit for bit what a packed and parsed message gives."""
    p_ned = frames.position_to_ned(position).astype(np.float32).astype(float)
    q = frames.euler_to_quaternion_ned(eta1).astype(np.float32).astype(float)
    norm = np.sqrt(q[:, 0] * q[:, 0] + q[:, 1] * q[:, 1] + q[:, 2] * q[:, 2] + q[:, 3] * q[:, 3])
    return frames.position_from_ned(p_ned), frames.quaternion_ned_to_euler(q / norm[:, None])


def quantized_thrust(thrust: np.ndarray, t_max: float) -> np.ndarray:
    """The thrusts (N, 4) the plant flies for the companion's ``thrust``: T / T_max clipped to [0, 1] as the
    companion sends it, a float32 control as HIL_ACTUATOR_CONTROLS carries it, times T_max."""
    fraction = np.minimum(np.maximum(thrust / t_max, 0.0), 1.0)
    return fraction.astype(np.float32).astype(float) * t_max


def actuator_message(
    time_usec: int, thrust_fraction: np.ndarray, armed: bool, lockstep: bool
) -> mavlink2.MAVLink_message:
    controls = [0.0] * 16
    controls[:4] = [float(v) for v in thrust_fraction]
    return mavlink2.MAVLink_hil_actuator_controls_message(
        int(time_usec), controls, ARMED_FLAG if armed else 0, LOCKSTEP_FLAG if lockstep else 0
    )


def actuator_refusal(msg: mavlink2.MAVLink_message) -> str | None:
    """Why HIL_ACTUATOR_CONTROLS cannot be flown: "nonfinite" (a NaN/inf control) or "out_of_range" (a
    control outside [0, 1]: refused, never clipped); None if it can."""
    controls = list(msg.controls[:4])
    if not _finite(controls):
        return "nonfinite"
    if not all(0.0 <= v <= 1.0 for v in controls):
        return "out_of_range"
    return None


def decode_actuators(msg: mavlink2.MAVLink_message) -> ActuatorCommand | None:
    """Per-rotor fractions from HIL_ACTUATOR_CONTROLS, or None if any is NaN/inf or outside [0, 1]
    (:func:`actuator_refusal` says which)."""
    if actuator_refusal(msg) is not None:
        return None
    return ActuatorCommand(
        int(msg.time_usec),
        np.array(msg.controls[:4], dtype=float),
        bool(msg.mode & ARMED_FLAG),
        bool(msg.flags & LOCKSTEP_FLAG),
    )


def is_hello(cmd: ActuatorCommand) -> bool:
    """A disarmed command that answers no pose: the companion's hello or its final disarm (time_usec =
    NO_POSE_USEC; a companion from before NO_POSE_USEC sends its hello with time_usec 0)."""
    return not cmd.armed and cmd.time_usec in (NO_POSE_USEC, 0)


class BindError(OSError):
    """A UDP address that cannot be bound; the message is one line naming the address. ``host_problem``: the
    host is not an address of this machine or does not resolve (else the port is in use or not allowed)."""

    def __init__(self, address: tuple[str, int], reason: str, host_problem: bool):
        super().__init__(f"cannot bind UDP {address[0]}:{address[1]}: {reason}")
        self.address = address
        self.host_problem = host_problem


def resolve(address: tuple[str, int]) -> tuple[str, int]:
    """``(host, port)`` with the host as a dotted IPv4 address (as ``recvfrom`` reports senders)."""
    infos = socket.getaddrinfo(address[0], address[1], socket.AF_INET, socket.SOCK_DGRAM)
    return infos[0][4][0], int(address[1])


class Endpoint:
    """A UDP socket that speaks MAVLink 2 as one (sysid, compid).

    ``expected`` maps a message type (e.g. ``"HIL_ACTUATOR_CONTROLS"``) to the only system id it is
    accepted from; other message types are accepted from anyone. ``peer`` is where :meth:`send` goes by
    default (its owner may set it later); with ``peer_only`` only datagrams from ``peer`` are accepted
    (others are counted as unexpected_address). With a ``signing`` secret (qfc.wire.signing) every frame
    sent is signed on ``link_id`` and every frame received must be signed with it: unsigned, wrongly signed
    and replayed frames are counted by reason and dropped. Without one the link is unauthenticated.
    """

    def __init__(
        self,
        bind: tuple[str, int],
        sysid: int,
        compid: int,
        peer: tuple[str, int] | None = None,
        expected: dict[str, int] | None = None,
        peer_only: bool = False,
        signing: bytes | None = None,
        link_id: int = 0,
    ):
        if peer_only and peer is None:
            raise ValueError("peer_only needs a peer")
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            self.sock.bind(bind)
        except (OSError, OverflowError) as exc:
            self.sock.close()
            reason = exc.strerror if isinstance(exc, OSError) and exc.strerror else str(exc)
            host_problem = isinstance(exc, socket.gaierror) or getattr(exc, "errno", None) == errno.EADDRNOTAVAIL
            raise BindError(bind, reason, host_problem) from None
        try:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, RECEIVE_BUFFER)
        except OSError:
            pass  # the default buffer still works
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self.peer = resolve(peer) if peer is not None else None
        self.peer_only = peer_only
        self.expected = expected or {}
        self.counters = WireCounters()
        self.signing_key = signing
        self._packer = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        self._verifier: link_signing.SignatureVerifier | None = None
        if signing is not None:
            self._verifier = link_signing.SignatureVerifier(signing)
            link_signing.sign_outgoing(self._packer, signing, link_id)
        self._fast_packer = fastpath.FramePacker(self._packer)  # the two 500 Hz messages, byte for byte
        self._parser = mavlink2.MAVLink(None)
        self._parser.robust_parsing = True

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> Endpoint:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def send(self, msg: mavlink2.MAVLink_message, addr: tuple[str, int] | None = None) -> bool:
        """Pack (and sign) ``msg`` and send it to ``addr`` (default: the peer); False if it did not go."""
        target = addr or self.peer
        if target is None:
            return False
        if self._verifier is not None:
            link_signing.refresh_timestamp(self._packer)
        try:
            data = self._fast_packer.pack(msg)
            if data is None:
                data = msg.pack(self._packer)
            self.sock.sendto(data, target)
        except (OSError, OverflowError, struct.error):  # no route; a value a MAVLink field cannot hold
            self.counters["send_failed"] += 1
            return False
        # The packet sequence advances per frame sent, as pymavlink's MAVLink.send does: a ground station counts
        # gaps in it as link loss (MAVProxy's "link 1 ... lost" figure).
        self._packer.seq = (self._packer.seq + 1) % 256
        return True

    def _parse(self, data: bytes) -> list[mavlink2.MAVLink_message]:
        fast = fastpath.decode_frame(data, self._parser)  # one good pose or command frame; else pymavlink's parse
        if fast is not None:
            return [fast]
        if not one_frame(data):
            return []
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

    def poll(self, timeout: float = 0.0,
             limit: int | None = None) -> list[tuple[mavlink2.MAVLink_message, tuple[str, int]]]:
        """Wait up to ``timeout`` s for datagrams, then drain the socket (at most ``limit`` datagrams: the rest
        wait in the socket for the next call); returns accepted messages."""
        out: list[tuple[mavlink2.MAVLink_message, tuple[str, int]]] = []
        if timeout > 0:
            ready, _, _ = select.select([self.sock], [], [], timeout)
            if not ready:
                return out
        budget = -1 if limit is None else limit
        while budget != 0:
            budget -= 1
            try:
                data, addr = self.sock.recvfrom(MAX_DATAGRAM)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:  # e.g. ICMP port unreachable reported on a connected peer
                continue
            if self.peer_only and addr != self.peer:
                self.counters["unexpected_address"] += 1
                continue
            msgs = self._parse(data)
            if not msgs:
                self.counters["malformed"] += 1
                continue
            for msg in msgs:
                if self._verifier is not None:
                    refusal = self._verifier.refusal(msg.get_msgbuf())
                    if refusal is not None:
                        self.counters[refusal] += 1
                        continue
                want = self.expected.get(msg.get_type())
                if want is not None and msg.get_srcSystem() != want:
                    self.counters["unexpected_sender"] += 1
                    continue
                self.counters["received"] += 1
                out.append((msg, addr))
        return out
