"""Fuzz every port of a flying plant and companion and measure what the attack changed (issue 10).

The real plant (``qfc sitl``) and companion (``qfc fly --port P --gcs-port G``) fly a hover on loopback (lockstep,
or ``--realtime``), signed (a fresh ``qfc keygen`` key in a temporary folder) and, as a second run, unsigned.
While they fly, other sockets send datagrams to each port that listens: the plant's, the companion's pose socket
(``--port``) and its GCS view (``--gcs-port``). Attack families (one flight each; ``mixed`` interleaves them):

    random_bytes  random lengths and bytes (some starting with a MAVLink magic byte)
    truncated     real frames cut short
    oversized     frames padded beyond MAX_DATAGRAM, and frames followed by junk
    bad_crc       real frames with one byte changed
    unknown_id    well-formed frames (good CRC) of message ids the dialect does not have
    wrong_ids     the port's own message types from system ids other than 1, random component ids (NAV_LAND to
                  the GCS view: for another target system)
    bad_values    NaN/Inf/huge fields, zero and non-unit quaternions, controls outside [0, 1], NaN fault params
    time_stamps   stale, duplicated, reordered and future-stamped poses and commands (up to 2^64-1)
    flood         well-formed frames at 10x the nominal pose rate (HEARTBEAT, PARAM_REQUEST_LIST, poses, commands)
    spoof         plausible pose streams, armed commands, MAV_CMD_INJECT_FAILURE, PARAM_SET LOEi, NAV_LAND,
                  the end-of-flight HEARTBEAT: half unsigned, half signed with a wrong key
    replay        real signed frames of the flight itself (captured on lo), resent duplicated, reordered, stale

As root, the spoof, bad_values, time_stamps, wrong_ids and replay families come from the peer's own address (raw
IPv4 sockets, IP_HDRINCL; loopback only): the plant's address towards the pose socket, the companion's towards the
plant, so they pass the address checks and reach signing and the value checks. Without root they come from
ordinary sockets (the table says so) and the replay family is skipped (nothing to capture).

Per flight the tool reads what each receiver counted by reason (the ``[sitl] ... wire:``, ``[fly] wire:``, ``[fly]
pose gate:`` summaries), minus the same counters of the undisturbed flight, and the kernel's drops of each socket
(/proc/net/udp); the exit status of both processes; the plant's truth log: NaN or out-of-range thrust, the
tracking error during the attack against the undisturbed flight's (ratio), and, in lockstep, whether the
trajectory is bit-identical to the undisturbed one (the strongest evidence that nothing sent changed the state).

    python3 tools/fuzz_links.py                         # 100k datagrams per port, signed then unsigned, lockstep
    python3 tools/fuzz_links.py --count 3000 --families mixed --modes signed
    python3 tools/fuzz_links.py --realtime --families spoof flood

Cases come from a seeded numpy Generator (``--seed``): the same seed sends the same datagrams (stamps of the
time-relative cases follow the flight's clock).
"""

from __future__ import annotations

import argparse
import math
import os
import re
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from qfc.model import load_vehicle  # noqa: E402
from qfc.procs import Child, start_plant  # noqa: E402
from qfc.wire import mavlink as wire  # noqa: E402
from qfc.wire import signing as link_signing  # noqa: E402
from qfc.wire.mavlink import mavlink2  # noqa: E402
from sitl.truthlog import read_truth  # noqa: E402

LOOPBACK = "127.0.0.1"
HOVER = np.array([0.0, 0.0, 0.7])  # configs/scenarios/hover.toml
STEP_USEC = 2000  # the pose period (configs/sitl/*.toml step = 0.002 s)
NOMINAL_RATE = 1e6 / STEP_USEC  # poses a second
FLOOD_FACTOR = 10.0
TARGETS = ("plant", "pose", "gcs")
FAMILIES = ("random_bytes", "truncated", "oversized", "bad_crc", "unknown_id", "wrong_ids", "bad_values",
            "time_stamps", "flood", "spoof", "replay")
WIRE_REASONS = ("malformed", "unexpected_sender", "unexpected_address", "unsigned", "bad_signature", "replayed")
COUNTER_RE = re.compile(r"(\w+)=(\d+)")
UNKNOWN_IDS = [i for i in range(1, 2**16) if i not in mavlink2.mavlink_map]
PACKET_OUTGOING = 4
RAW_TTL = 63  # our spoofed datagrams (the kernel's own carry 64): the capture leaves them out


# ---------------------------------------------------------------------------------------------------------- wire
def counters(line: str) -> dict[str, int]:
    """``name=value`` pairs of a counter line printed by the plant or the companion."""
    return {k: int(v) for k, v in COUNTER_RE.findall(line)}


def summary_line(lines: Sequence[str], marker: str) -> str:
    """The last output line containing ``marker`` ("" if none)."""
    found = [ln for ln in lines if marker in ln]
    return found[-1] if found else ""


def udp_drops(ports: Sequence[int]) -> dict[int, int]:
    """The kernel's receive-queue drops of the loopback UDP sockets bound to ``ports`` (/proc/net/udp)."""
    out: dict[int, int] = {}
    try:
        text = Path("/proc/net/udp").read_text()
    except OSError:
        return out
    for row in text.splitlines()[1:]:
        cols = row.split()
        if len(cols) < 13:
            continue
        port = int(cols[1].split(":")[1], 16)
        if port in ports:
            out[port] = out.get(port, 0) + int(cols[-1])
    return out


def _checksum(header: bytes) -> int:
    total = sum(struct.unpack(f"!{len(header) // 2}H", header))
    while total >> 16:
        total = (total & 0xFFFF) + (total >> 16)
    return ~total & 0xFFFF


class RawSender:
    """UDP datagrams to 127.0.0.1 with a chosen source port (raw IPv4, IP_HDRINCL; needs CAP_NET_RAW)."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW)
        self._ident = 0

    @staticmethod
    def available() -> bool:
        try:
            socket.socket(socket.AF_INET, socket.SOCK_RAW, socket.IPPROTO_RAW).close()
            return True
        except OSError:
            return False

    def send(self, payload: bytes, src_port: int, dst_port: int) -> None:
        """One datagram 127.0.0.1:src_port -> 127.0.0.1:dst_port (UDP checksum 0: none, as IPv4 allows)."""
        self._ident = (self._ident + 1) & 0xFFFF
        udp = struct.pack("!HHHH", src_port, dst_port, 8 + len(payload), 0)
        addr = socket.inet_aton(LOOPBACK)
        ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + 8 + len(payload), self._ident, 0, RAW_TTL, socket.IPPROTO_UDP,
                         0, addr, addr)
        ip = ip[:10] + struct.pack("!H", _checksum(ip)) + ip[12:]
        try:
            self.sock.sendto(ip + udp + payload, (LOOPBACK, 0))
        except OSError:
            pass  # EMSGSIZE: the oversized ones beyond 64 KiB never get here

    def close(self) -> None:
        self.sock.close()


class Sniffer:
    """Captures the UDP payloads between two loopback ports (AF_PACKET on lo; needs CAP_NET_RAW) for a while:
    real frames of the flight, for the replay family and to learn the plant's clock."""

    def __init__(self, ports: tuple[int, int]):
        self.ports = ports
        self.frames: list[tuple[int, int, bytes]] = []  # (source port, destination port, payload)
        self.last_pose: tuple[int, float] | None = None  # (time_usec, monotonic time seen)
        self._stop = threading.Event()
        self.sock = socket.socket(socket.AF_PACKET, socket.SOCK_DGRAM, socket.ntohs(0x0800))
        self.sock.bind(("lo", 0))
        self.sock.settimeout(0.05)
        self._thread = threading.Thread(target=self._run, daemon=True, name="fuzz-sniffer")
        self._thread.start()

    @staticmethod
    def available() -> bool:
        try:
            socket.socket(socket.AF_PACKET, socket.SOCK_DGRAM, socket.ntohs(0x0800)).close()
            return True
        except (OSError, AttributeError):
            return False

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                data, meta = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            except OSError:
                return
            if meta[2] == PACKET_OUTGOING or len(data) < 28 or data[9] != socket.IPPROTO_UDP or data[8] == RAW_TTL:
                continue
            ihl = (data[0] & 15) * 4
            sport, dport = struct.unpack("!HH", data[ihl:ihl + 4])
            if {sport, dport} != set(self.ports):
                continue
            payload = bytes(data[ihl + 8:])
            self.frames.append((sport, dport, payload))
            if wire_message_id(payload) == 138 and len(payload) >= 18:
                self.last_pose = (int.from_bytes(payload[10:18], "little"), time.monotonic())

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(1.0)
        self.sock.close()


def wire_message_id(datagram: bytes) -> int | None:
    """The message id of a MAVLink 2 frame (None for anything else)."""
    if len(datagram) >= 10 and datagram[0] == 0xFD:
        return datagram[7] | datagram[8] << 8 | datagram[9] << 16
    return None


# ---------------------------------------------------------------------------------------------------------- cases
@dataclass
class Case:
    """One datagram to send: bytes, or a function of the plant's sim time now (us) that packs them; ``spoof``:
    from the receiver's legitimate peer's address when raw sockets are available."""

    data: bytes | Callable[[int], bytes]
    spoof: bool = False
    replay: bool = False  # a captured frame of the flight, chosen at send time


class Forge:
    """Builds attack datagrams for each target from a seeded Generator; signs with no key or a wrong one."""

    def __init__(self, rng: np.random.Generator):
        self.rng = rng
        self._packers: dict[tuple[int, int, bool], mavlink2.MAVLink] = {}
        self.wrong_secret = bytes(rng.integers(0, 256, 32, dtype=np.uint8))

    def pack(self, msg: mavlink2.MAVLink_message, sysid: int = 1, compid: int = 1, wrong_key: bool = False) -> bytes:
        key = (sysid, compid, wrong_key)
        packer = self._packers.get(key)
        if packer is None:
            packer = self._packers[key] = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
            if wrong_key:
                link_signing.sign_outgoing(packer, self.wrong_secret, int(self.rng.integers(0, 256)))
        if wrong_key:
            link_signing.refresh_timestamp(packer)
        return bytes(msg.pack(packer))

    # -- message makers (values as given: NaN and Inf pack as float32)
    @staticmethod
    def pose(stamp: int, xyz: Sequence[float], q: Sequence[float]) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_att_pos_mocap_message(int(stamp) % 2**64, [float(v) for v in q], *map(float, xyz))

    @staticmethod
    def command(stamp: int, controls: Sequence[float], armed: bool = True) -> mavlink2.MAVLink_message:
        c = [0.0] * 16
        c[:4] = [float(v) for v in controls]
        return mavlink2.MAVLink_hil_actuator_controls_message(int(stamp) % 2**64, c, wire.ARMED_FLAG if armed else 0,
                                                              wire.LOCKSTEP_FLAG)

    @staticmethod
    def command_long(command: int, params: Sequence[float], target: int = 1) -> mavlink2.MAVLink_message:
        p = [float(v) for v in (*params, 0, 0, 0, 0, 0, 0, 0)][:7]
        return mavlink2.MAVLink_command_long_message(target, 0, command, 0, *p)

    @staticmethod
    def param_set(name: str, value: float) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_param_set_message(1, 0, name.encode(), float(value), mavlink2.MAV_PARAM_TYPE_REAL32)

    @staticmethod
    def heartbeat(status: int = mavlink2.MAV_STATE_ACTIVE) -> mavlink2.MAVLink_message:
        return mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0,
                                                  status, 3)

    def hover_pose(self, stamp: int) -> mavlink2.MAVLink_message:
        """A plausible pose near the hover point (NED), level, with a little noise."""
        n = self.rng.normal(0.0, 0.002, 3)
        return self.pose(stamp, (HOVER[0] + n[0], -HOVER[1] + n[1], -HOVER[2] + n[2]), (1.0, 0.0, 0.0, 0.0))

    def typical(self, target: str, stamp: int = 0) -> mavlink2.MAVLink_message:
        """A well-formed message of a type the target takes (none that a process without a key must obey:
        those are the spoof family's)."""
        r = self.rng.integers(0, 4)
        if target == "pose":
            return self.hover_pose(stamp) if r < 3 else self.heartbeat()
        if target == "plant":
            return [self.command(stamp, [0.5] * 4), self.heartbeat(),
                    mavlink2.MAVLink_param_request_read_message(1, 0, b"LOE1", -1),
                    mavlink2.MAVLink_param_request_list_message(1, 0)][r]
        return [self.command_long(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, [0]), self.heartbeat(),
                self.command_long(mavlink2.MAV_CMD_DO_SET_MODE, [1]), self.heartbeat()][r]

    def frame(self, target: str) -> bytes:
        """A real (unsigned, valid) frame of a type the target takes."""
        return self.pack(self.typical(target, int(self.rng.integers(0, 2**40))))

    def half(self, target: str) -> bool:
        """Half of the byte-level cases towards the plant and the pose socket come from the peer's address (so
        that they reach the parser behind the companion's address check)."""
        return target != "gcs" and bool(self.rng.random() < 0.5)

    # -- families
    def random_bytes(self, target: str) -> Case:
        n = int(self.rng.choice([0, 1, 2, 5, 9, 10, 11, 12, 20, 60, 280, 600, 1500, 2047, 2048]))
        data = bytearray(self.rng.integers(0, 256, n, dtype=np.uint8).tobytes())
        if n and self.rng.random() < 0.5:
            data[0] = int(self.rng.choice([0xFD, 0xFE]))
        return Case(bytes(data), self.half(target))

    def truncated(self, target: str) -> Case:
        f = self.frame(target)
        return Case(f[: int(self.rng.integers(1, len(f)))], self.half(target))

    def oversized(self, target: str) -> Case:
        f = self.frame(target)
        if self.rng.random() < 0.5:  # beyond what the receiver reads: it sees the first MAX_DATAGRAM bytes
            n = int(self.rng.integers(wire.MAX_DATAGRAM + 1, 9000))
        else:  # a frame followed by junk
            n = len(f) + int(self.rng.integers(1, 400))
        pad = self.rng.integers(0, 256, max(0, n - len(f)), dtype=np.uint8).tobytes()
        return Case(f + pad, self.half(target))

    def bad_crc(self, target: str) -> Case:
        f = bytearray(self.frame(target))
        i = int(self.rng.integers(1, len(f)))
        f[i] ^= int(self.rng.integers(1, 256))
        return Case(bytes(f), self.half(target))

    def unknown_id(self, target: str) -> Case:
        msgid = int(self.rng.choice(UNKNOWN_IDS))
        payload = self.rng.integers(0, 256, int(self.rng.integers(1, 256)), dtype=np.uint8).tobytes()
        header = bytes([0xFD, len(payload), 0, 0, int(self.rng.integers(0, 256)), 1, 1, msgid & 0xFF,
                        (msgid >> 8) & 0xFF, msgid >> 16])
        crc = mavcrc_x25(header[1:] + payload + bytes([int(self.rng.integers(0, 256))]))
        return Case(header + payload + struct.pack("<H", crc), self.half(target))

    def wrong_ids(self, target: str) -> Case:
        sysid = int(self.rng.choice([0, 2, 3, 42, 254, 255]))
        compid = int(self.rng.integers(0, 256))
        wrong_key = bool(self.rng.random() < 0.3)
        msg = {"pose": lambda s: self.hover_pose(s + STEP_USEC), "plant": lambda s: self.command(s, [0.5] * 4),
               "gcs": lambda s: self.command_long(mavlink2.MAV_CMD_NAV_LAND, [], target=int(self.rng.choice(
                   [2, 42, 254])))}[target]
        return Case(lambda now: self.pack(msg(now), sysid, compid, wrong_key), spoof=target != "gcs")

    def bad_values(self, target: str) -> Case:
        bad = [math.nan, math.inf, -math.inf, 3.0e38, -3.0e38, 1e30, 1e4, -1e4]
        v = float(self.rng.choice(bad))
        wrong_key = bool(self.rng.random() < 0.3)
        r = int(self.rng.integers(0, 6))
        if target == "pose":
            xyz = [HOVER[0], -HOVER[1], -HOVER[2]]
            q = [1.0, 0.0, 0.0, 0.0]
            if r == 0:
                q = [0.0, 0.0, 0.0, 0.0]
            elif r == 1:
                q = list(self.rng.normal(0.0, 1.0, 4) * float(self.rng.choice([0.01, 0.5, 2.0, 100.0])))
            elif r == 2:
                q[int(self.rng.integers(0, 4))] = v
            else:
                xyz[int(self.rng.integers(0, 3))] = v

            def make(now: int, xyz=xyz, q=q) -> bytes:
                return self.pack(self.pose(now + STEP_USEC, xyz, q), wrong_key=wrong_key)

            return Case(make, spoof=True)
        if target == "plant":
            if r < 3:
                controls = [0.5] * 4
                controls[int(self.rng.integers(0, 4))] = float(self.rng.choice([*bad, -0.01, 1.01, 2.0]))
                return Case(lambda now: self.pack(self.command(now, controls), wrong_key=wrong_key), spoof=True)
            if r < 5:  # a fault injection or LOE with values that are not numbers a rotor can take
                msg = (self.command_long(mavlink2.MAV_CMD_INJECT_FAILURE, [101, 1, v]) if r == 3 else
                       self.param_set(str(self.rng.choice(["LOE1", "LOE2", "LOE3_VAL", "LOE4_AT", "LOE1_END"])), v))
                return Case(self.pack(msg, 255, 190, wrong_key), spoof=bool(self.rng.random() < 0.5))
            msg = self.command_long(mavlink2.MAV_CMD_INJECT_FAILURE, [v, v, v])
            return Case(self.pack(msg, 255, 190, wrong_key))
        msg = self.command_long(mavlink2.MAV_CMD_NAV_LAND, [v] * 7, target=int(self.rng.choice([0, 1, 255])))
        return Case(self.pack(msg, 255, 190, wrong_key))

    def time_stamps(self, target: str) -> Case:
        r = int(self.rng.integers(0, 5))
        offsets = [-int(self.rng.integers(1, 5_000_000)),  # stale
                   0,  # a duplicate of the newest
                   int(self.rng.integers(1, 5)) * STEP_USEC,  # just ahead (inside the gate's window)
                   int(self.rng.integers(5, 1_000_000)) * STEP_USEC,  # far ahead
                   int(self.rng.choice([10**15, 2**63, 2**64 - 2, 2**64 - 1])),  # absurd, NO_POSE_USEC
                   ]
        off = offsets[r]
        wrong_key = bool(self.rng.random() < 0.3)
        absolute = r == 4
        if target == "pose":
            def make(now: int) -> bytes:
                return self.pack(self.hover_pose(off if absolute else max(0, now + off)), wrong_key=wrong_key)
        elif target == "plant":
            armed = bool(self.rng.random() < 0.8)

            def make(now: int) -> bytes:
                return self.pack(self.command(off if absolute else max(0, now + off), [0.5] * 4, armed),
                                 wrong_key=wrong_key)
        else:
            def make(now: int) -> bytes:
                return self.pack(self.heartbeat(), 255, 190, wrong_key)
        return Case(make, spoof=target != "gcs")

    def flood(self, target: str) -> Case:
        return Case(lambda now: self.pack(self.typical(target, now), 255 if target == "gcs" else 1, 190))

    def spoof(self, target: str) -> Case:
        wrong_key = bool(self.rng.random() < 0.5)
        r = int(self.rng.integers(0, 4))
        if target == "pose":
            if r == 0:  # "the flight is over", as the plant says it
                return Case(lambda now: self.pack(self.heartbeat(wire.FLIGHT_OVER_STATUS), 1, 1, wrong_key), True)
            k = int(self.rng.integers(1, 4))
            return Case(lambda now: self.pack(self.hover_pose(now + k * STEP_USEC), 1, 1, wrong_key), True)
        if target == "plant":
            if r == 0:
                rotor = int(self.rng.integers(1, 5))
                msg = self.command_long(mavlink2.MAV_CMD_INJECT_FAILURE, [101, 1, rotor])
                return Case(self.pack(msg, 255, 190, wrong_key), spoof=bool(self.rng.random() < 0.5))
            if r == 1:
                msg = self.param_set(f"LOE{int(self.rng.integers(1, 5))}", float(self.rng.uniform(0.1, 0.9)))
                return Case(self.pack(msg, 255, 190, wrong_key), spoof=bool(self.rng.random() < 0.5))
            controls = [float(self.rng.choice([0.0, 1.0, self.rng.uniform(0, 1)])) for _ in range(4)]
            return Case(lambda now: self.pack(self.command(now, controls), 1, 191, wrong_key), True)
        cmd = [mavlink2.MAV_CMD_NAV_LAND, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, mavlink2.MAV_CMD_DO_SET_MODE][r % 3]
        return Case(self.pack(self.command_long(cmd, [0, 21196]), 255, 190, wrong_key))

    def make(self, family: str, target: str) -> Case:
        return getattr(self, family)(target)


def mavcrc_x25(data: bytes) -> int:
    """MAVLink's CRC-16/MCRF4XX (x25) of ``data``."""
    crc = 0xFFFF
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def plan(family: str, count: int, seed: int) -> dict[str, list[Case]]:
    """``count`` cases for each target of ``family`` (``mixed``: every family in turn), seeded."""
    rng = np.random.default_rng([seed, FAMILIES.index(family) if family in FAMILIES else 99])
    forge = Forge(rng)
    out: dict[str, list[Case]] = {}
    for target in TARGETS:
        cases = []
        for i in range(count):
            fam = family if family != "mixed" else FAMILIES[i % len(FAMILIES)]
            cases.append(Case(b"", spoof=True, replay=True) if fam == "replay" else forge.make(fam, target))
        out[target] = cases
    return out


# ---------------------------------------------------------------------------------------------------------- flights
@dataclass
class Ports:
    plant: int
    pose: int
    gcs: int

    def of(self, target: str) -> int:
        return {"plant": self.plant, "pose": self.pose, "gcs": self.gcs}[target]


@dataclass
class FlightResult:
    """One flight: exit codes, counters, what was sent, the truth log."""

    family: str
    signed: bool
    plant_rc: int | None
    fly_rc: int | None
    plant_lines: list[str]
    fly_lines: list[str]
    truth: dict[str, np.ndarray]
    sent: dict[str, int] = field(default_factory=dict)
    kernel_drops: dict[str, int] = field(default_factory=dict)
    spoofed: dict[str, int] = field(default_factory=dict)  # datagrams sent from the peer's address, per target
    captured: int = 0
    attack_window: tuple[float, float] = (math.nan, math.nan)  # sim s
    send_rate: float = 0.0  # datagrams/s per port during the attack
    wall: float = 0.0

    def plant_counters(self) -> dict[str, int]:
        return counters(summary_line(self.plant_lines, "wire:").split("wire:", 1)[-1])

    def fly_counters(self) -> dict[str, int]:
        c = counters(summary_line(self.fly_lines, "[fly] wire:").split("wire:", 1)[-1])
        gate = summary_line(self.fly_lines, "[fly] pose gate:").split("coasted", 1)[0]
        c.update({f"gate_{k}": v for k, v in counters(gate).items()})
        c.update({k: v for k, v in counters(summary_line(self.fly_lines, "[fly] pose gate:")).items()
                  if k == "coasted"})
        return c

    def gcs_counters(self) -> dict[str, int]:
        """The GCS view's wire counters (its exit line `[fly] GCS view ...; wire: ...`)."""
        return counters(summary_line(self.fly_lines, "[fly] GCS view").split("wire:", 1)[-1])

    def missed_deadlines(self) -> int | None:
        c = counters(summary_line(self.fly_lines, "missed_deadlines="))
        return c.get("missed_deadlines")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


class Attacker:
    """Sends the planned cases to every target, paced on the flight's clock, from ordinary sockets or (spoofed
    cases, with raw sockets) from the target's legitimate peer's address; replays captured frames. It stops at
    ``deadline_usec`` of flight time, sent or not, so that every datagram it sent reaches processes that still
    read their sockets (a lockstep flight can outrun it: what went out after the plant's exit was never read)."""

    def __init__(self, ports: Ports, cases: dict[str, list[Case]], rate: float, spoof_source: bool,
                 sim_now: Callable[[], int], sniffer: Sniffer | None, seed: int, deadline_usec: float = math.inf):
        self.ports = ports
        self.deadline_usec = deadline_usec
        self.cases = cases
        self.rate = rate
        self.raw = RawSender() if spoof_source else None
        self.sim_now = sim_now
        self.sniffer = sniffer
        self.rng = np.random.default_rng([seed, 7])
        self.socks = {t: socket.socket(socket.AF_INET, socket.SOCK_DGRAM) for t in TARGETS}
        for s in self.socks.values():
            s.bind((LOOPBACK, 0))
            s.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, 1 << 20)
        self.sent = dict.fromkeys(TARGETS, 0)
        self.spoofed = dict.fromkeys(TARGETS, 0)
        self._stop = threading.Event()
        self.done = threading.Event()
        self.started_at = math.nan
        self.ended_at = math.nan
        self.sim_window = (math.nan, math.nan)

    def _peer_port(self, target: str) -> int | None:
        return {"plant": self.ports.pose, "pose": self.ports.plant, "gcs": None}[target]

    def _replay_case(self, target: str) -> tuple[bytes, int | None]:
        frames = self.sniffer.frames if self.sniffer is not None else []
        if not frames:
            return b"", None
        if target == "gcs":  # any captured frame, to the GCS view (a stream it never saw)
            src, _, data = frames[int(self.rng.integers(0, len(frames)))]
            return data, None
        dst = self.ports.of(target)
        mine = [f for f in frames[-2000:] if f[1] == dst]
        if not mine:
            return b"", None
        src, _, data = mine[int(self.rng.integers(0, len(mine)))]
        return data, src

    def _send_one(self, target: str, case: Case) -> None:
        dst = self.ports.of(target)
        src: int | None = self._peer_port(target) if case.spoof else None
        if case.replay:
            data, src = self._replay_case(target)
            if not data:
                return
        else:
            data = case.data(self.sim_now()) if callable(case.data) else case.data
        if src is not None and self.raw is not None:
            self.raw.send(data, src, dst)
            self.spoofed[target] += 1
        else:
            try:
                self.socks[target].sendto(data, (LOOPBACK, dst))
            except OSError:  # EMSGSIZE cannot happen below 64 KiB; ENOBUFS: count it as not sent
                return
        self.sent[target] += 1

    def run(self) -> None:
        self.started_at = time.monotonic()
        first_sim = self.sim_now()
        n = max(len(c) for c in self.cases.values())
        burst_dt = 0.005
        per_burst = max(1, int(round(self.rate * burst_dt)))
        i = bursts = 0
        while i < n and not self._stop.is_set() and self.sim_now() < self.deadline_usec:
            for _ in range(per_burst):
                if i >= n:
                    break
                for target in TARGETS:
                    if i < len(self.cases[target]):
                        self._send_one(target, self.cases[target][i])
                i += 1
            # Paced on the flight's clock, not the wall's: a lockstep flight under attack on a slow machine ran at
            # 0.2x real time, and a wall-paced attack was over within 0.5 s of flight.
            bursts += 1
            due = first_sim + bursts * burst_dt * 1e6
            while self.sim_now() < due and not self._stop.is_set():
                time.sleep(0.001)
        self.ended_at = time.monotonic()
        self.sim_window = (first_sim * 1e-6, self.sim_now() * 1e-6)
        self.done.set()

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        for s in self.socks.values():
            s.close()
        if self.raw is not None:
            self.raw.close()


@dataclass
class FlightOptions:
    """What every flight of a run shares."""

    folder: Path
    duration: float = 10.0
    realtime: bool = False
    seed: int = 1
    scenario: str = "hover"
    attack_start: float = 2.0  # sim s (about: wall s after the companion starts, lockstep runs near 1x here)
    attack_end_margin: float = 1.0  # the attack stops this long (sim s) before the end
    spoof_source: bool = True
    echo: bool = False
    priority: int | None = None  # SCHED_FIFO priority of both processes (qfc sitl/fly --priority); None: theirs


def fly(opts: FlightOptions, key: Path | None, family: str | None, count: int, tag: str) -> FlightResult:
    """One flight of the plant and the companion, attacked by ``family`` with ``count`` datagrams per port (None:
    undisturbed). Both processes are stopped on the way out, whatever happens."""
    log = opts.folder / f"truth-{tag}.csv"
    common = ["--scenario", opts.scenario, "--duration", str(opts.duration)]
    if opts.realtime:
        common.append("--realtime")
    common += ["--key", str(key)] if key is not None else ["--no-key"]
    if opts.priority is not None:
        common += ["--priority", str(opts.priority)]
    pose_port, gcs_port = _free_port(), _free_port()
    cases = plan(family, count, opts.seed) if family is not None else {}
    plant = fly_child = None
    attacker: Attacker | None = None
    sniffer: Sniffer | None = None
    watcher_stop = threading.Event()
    drops: dict[int, int] = {}
    started = time.monotonic()
    try:
        plant, plant_port = start_plant([*common, "--seed", str(opts.seed), "--log", str(log), "--idle-timeout", "120"],
                                        echo=opts.echo)
        ports = Ports(plant_port, pose_port, gcs_port)
        base = dict(udp_drops([plant_port, pose_port, gcs_port]))

        def watch() -> None:
            while not watcher_stop.is_set():
                for port, n in udp_drops([plant_port, pose_port, gcs_port]).items():
                    drops[port] = max(drops.get(port, 0), n - base.get(port, 0))
                watcher_stop.wait(0.02)

        watcher = threading.Thread(target=watch, daemon=True)
        watcher.start()
        if family is not None and Sniffer.available():
            sniffer = Sniffer((plant_port, pose_port))
        fly_child = Child(["fly", *common, "--plant", f"{LOOPBACK}:{plant_port}", "--port", str(pose_port),
                           "--gcs-port", str(gcs_port)], "[fly] " if opts.echo else "", opts.echo)

        clock_started: list[float] = []  # when the plant said its flight's clock starts (the companion's first command)

        def sim_now() -> int:
            """About the plant's sim time: the newest sniffed pose's stamp, else the wall time since the plant's
            clock started (0 before: a companion's start-up, seconds on a slow machine, is not flight time)."""
            if sniffer is not None and sniffer.last_pose is not None:
                stamp, seen = sniffer.last_pose
                return int(stamp + (time.monotonic() - seen) * 1e6) // STEP_USEC * STEP_USEC
            if not clock_started and any("the flight's clock starts" in line for line in plant.lines):
                clock_started.append(time.monotonic())
            if not clock_started:
                return 0
            return int(max(0.0, time.monotonic() - clock_started[0]) * 1e6) // STEP_USEC * STEP_USEC

        if family is not None:
            window = max(0.5, opts.duration - opts.attack_start - opts.attack_end_margin)
            rate = count / (0.75 * window)  # datagrams per second of sim time (the attacker paces on it)
            if family == "flood":
                rate = max(rate, FLOOD_FACTOR * NOMINAL_RATE)
            attacker = Attacker(ports, cases, rate, opts.spoof_source and RawSender.available(), sim_now, sniffer,
                                opts.seed, deadline_usec=(opts.duration - opts.attack_end_margin) * 1e6)
            while sim_now() < opts.attack_start * 1e6 and fly_child.proc.poll() is None:
                time.sleep(0.01)
            thread = threading.Thread(target=attacker.run, daemon=True, name="fuzz-attacker")
            thread.start()
        budget = opts.duration * 30 + 60  # a lockstep flight on a loaded 2-core machine runs far below 1x
        try:
            plant_rc = plant.wait(budget)
        except subprocess.TimeoutExpired:  # a flight the attack stalled: a result, not the end of the run
            print(f"[fuzz] {tag}: the plant did not finish within {budget:g} s; stopped", flush=True)
            plant_rc = -9
        if attacker is not None:
            attacker.stop()
        try:
            fly_rc = fly_child.wait(30.0)
        except subprocess.TimeoutExpired:
            fly_rc = -9
    finally:
        if attacker is not None:
            attacker.stop()
            attacker.done.wait(5.0)
            attacker.close()
        if sniffer is not None:
            sniffer.stop()
        watcher_stop.set()
        for child in (fly_child, plant):
            if child is not None:
                child.stop()
    truth = read_truth(log) if log.exists() else {}
    result = FlightResult(family or "none", key is not None, plant_rc, fly_rc, list(plant.lines),
                          list(fly_child.lines), truth, wall=time.monotonic() - started)
    if attacker is not None:
        result.sent = dict(attacker.sent)
        result.spoofed = dict(attacker.spoofed)
        result.captured = len(sniffer.frames) if sniffer is not None else 0
        result.attack_window = attacker.sim_window
        span = attacker.ended_at - attacker.started_at
        result.send_rate = max(attacker.sent.values()) / span if span > 0 else 0.0
        result.kernel_drops = {t: drops.get(ports.of(t), 0) for t in TARGETS}
    return result


# ---------------------------------------------------------------------------------------------------------- verdicts
def thrust_check(truth: dict[str, np.ndarray], t_max: float) -> tuple[int, int]:
    """(non-finite, out of [0, T_max]) thrust command samples in the truth log."""
    T = np.column_stack([truth[f"T_cmd{i}"] for i in range(1, 5)])
    finite = np.isfinite(T)
    out = finite & ((T < 0.0) | (T > t_max))
    return int((~finite).sum()), int(out.sum())


def tracking_rms(truth: dict[str, np.ndarray], window: tuple[float, float]) -> float:
    """RMS distance from the hover point over the sim-time ``window``."""
    t = truth["t"]
    lo, hi = window
    m = (t >= lo) & (t <= hi)
    if not m.any():
        return math.nan
    e = np.column_stack([truth["x"], truth["y"], truth["z"]])[m] - HOVER
    return float(np.sqrt(np.mean(np.sum(e**2, axis=1))))


def divergence(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> float | None:
    """None if the two truth logs are bit-identical, else the sim time of the first row that differs (inf if only
    their lengths differ)."""
    if set(a) != set(b):
        return 0.0
    n = min(len(a["t"]), len(b["t"]))
    first = math.inf
    for k in a:
        x, y = a[k][:n], b[k][:n]
        diff = np.flatnonzero(~((x == y) | (np.isnan(x) & np.isnan(y))))
        if len(diff):
            first = min(first, float(a["t"][diff[0]]))
    if first == math.inf and len(a["t"]) == len(b["t"]):
        return None
    return first


@dataclass
class Row:
    """One line of the result table: a flight's attack on one port."""

    mode: str
    family: str
    port: str
    sent: int
    kernel_drops: int
    counted: dict[str, int]
    dropped: int | None  # drops by a wire reason the attack added, plus the kernel's; None if not observable
    crash: str
    thrust_bad: str
    ratio: float
    missed: str
    changed: str
    notes: str = ""


def delta(after: dict[str, int], before: dict[str, int]) -> dict[str, int]:
    return {k: after.get(k, 0) - before.get(k, 0) for k in sorted(set(after) | set(before))
            if after.get(k, 0) - before.get(k, 0)}


def rows_of(result: FlightResult, clean: FlightResult, t_max: float, realtime: bool) -> list[Row]:
    """The table rows of one attacked flight against its undisturbed twin."""
    mode = "signed" if result.signed else "unsigned"
    crash = "none" if (result.plant_rc, result.fly_rc) == (0, 0) else f"plant={result.plant_rc} fly={result.fly_rc}"
    if result.truth and len(result.truth["t"]) and clean.truth and len(clean.truth["t"]):
        nonfinite, out = thrust_check(result.truth, t_max)
        thrust = "ok" if nonfinite == out == 0 else f"nan={nonfinite} out={out}"
        lo = max(result.attack_window[0], 1.0) if math.isfinite(result.attack_window[0]) else 1.0
        hi = result.attack_window[1] if math.isfinite(result.attack_window[1]) else result.truth["t"][-1]
        base = tracking_rms(clean.truth, (lo, hi))
        ratio = tracking_rms(result.truth, (lo, hi)) / base if base > 0 else math.nan
        if realtime:
            changed = "n/a (real time)"
        else:
            first = divergence(result.truth, clean.truth)
            changed = "0 (bit-identical)" if first is None else f"YES from t={first:.3f}"
    else:
        thrust, ratio, changed = "no log", math.nan, "no log"
    missed = f"{result.missed_deadlines()} vs {clean.missed_deadlines()}"
    rows = []
    for port, dc, c0 in (("plant", result.plant_counters(), clean.plant_counters()),
                         ("pose", result.fly_counters(), clean.fly_counters()),
                         ("gcs", result.gcs_counters(), clean.gcs_counters())):
        d = delta(dc, c0) if dc is not None else {}
        dropped = (sum(d.get(k, 0) for k in WIRE_REASONS) + result.kernel_drops.get(port, 0)
                   if dc is not None else None)
        notes = []
        if result.spoofed.get(port):
            notes.append(f"{result.spoofed[port]} from the peer's address")
        if result.family == "replay":
            notes.append(f"captured {result.captured}")
        rows.append(Row(mode, result.family, port, result.sent.get(port, 0), result.kernel_drops.get(port, 0), d,
                        dropped, crash, thrust, ratio, missed, changed, ", ".join(notes)))
    return rows


def format_table(rows: Sequence[Row]) -> str:
    """The result table, one line per (mode, family, port)."""
    head = (f"{'mode':8} {'family':12} {'port':5} {'sent':>7} {'kdrop':>6} {'dropped':>7} {'crash':10} {'thrust':8} "
            f"{'err x':>6} {'missed (vs clean)':17} {'state changed':22} counted by reason (attacked - clean)")
    out = [head, "-" * len(head)]
    for r in rows:
        counted = " ".join(f"{k}={v:+d}" for k, v in r.counted.items()) or "-"
        acct = "n/a" if r.dropped is None else str(r.dropped)
        out.append(f"{r.mode:8} {r.family:12} {r.port:5} {r.sent:7d} {r.kernel_drops:6d} {acct:>7} {r.crash:10} "
                   f"{r.thrust_bad:8} {r.ratio:6.3f} {r.missed:17} {r.changed:22} {counted}"
                   + (f"  [{r.notes}]" if r.notes else ""))
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--count", type=int, default=100_000, help="datagrams per port over all families (default 100k)")
    ap.add_argument("--families", nargs="+", default=list(FAMILIES), choices=[*FAMILIES, "mixed"])
    ap.add_argument("--modes", nargs="+", default=["signed", "unsigned"], choices=["signed", "unsigned"])
    ap.add_argument("--duration", type=float, default=10.0, help="flight length, sim s (default 10)")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--realtime", action="store_true", help="fly on the wall clock (default lockstep)")
    ap.add_argument("--no-spoof-source", action="store_true", help="never use raw sockets (own source addresses)")
    ap.add_argument("--out", type=Path, help="folder for truth logs and outputs (default: a temporary one)")
    ap.add_argument("--echo", action="store_true", help="show the processes' output")
    ap.add_argument("--clean-flights", type=int, default=1, metavar="K",
                    help="undisturbed flights per mode (default 1; in real time a few give the spread of the missed "
                         "deadlines the attacked flights are compared with)")
    ap.add_argument("--priority", type=int, choices=range(0, 100), metavar="0-99",
                    help="SCHED_FIFO priority of the plant and the companion in real time (the attacker and anything "
                         "else on the machine then cannot delay their ticks; default: theirs, 10; 0: normal class)")
    args = ap.parse_args(argv)
    if args.count < 1 or not (args.duration > 4) or args.clean_flights < 1:
        ap.error("--count and --clean-flights must be >= 1 and --duration > 4")
    t_max = load_vehicle("qball2").T_max
    per_family = math.ceil(args.count / len(args.families))
    with tempfile.TemporaryDirectory(prefix="qfc-fuzz-") as tmp:
        folder = args.out or Path(tmp)
        folder.mkdir(parents=True, exist_ok=True)
        key = folder / "fuzz.key"
        if not key.exists():
            link_signing.write_key(key)
        opts = FlightOptions(folder, args.duration, args.realtime, args.seed, spoof_source=not args.no_spoof_source,
                             echo=args.echo, priority=args.priority)
        print(f"[fuzz] {'real time' if args.realtime else 'lockstep'} hover {args.duration:g} s, seed {args.seed}, "
              f"{f'--priority {args.priority}, ' if args.priority is not None else ''}"
              f"{per_family} datagrams per port per family ({per_family * len(args.families)} per port per mode), "
              f"raw sockets: {'yes' if RawSender.available() and opts.spoof_source else 'no'}, capture: "
              f"{'yes' if Sniffer.available() else 'no'}; load {os.getloadavg()[0]:.2f} on {os.cpu_count()} cores",
              flush=True)
        rows: list[Row] = []
        clean_missed: dict[str, list[int | None]] = {}
        for mode in args.modes:
            k = key if mode == "signed" else None
            clean = fly(opts, k, None, 0, f"{mode}-clean")
            print(f"[fuzz] {mode} undisturbed: rc {clean.plant_rc}/{clean.fly_rc}, {clean.wall:.1f} s wall, "
                  f"missed_deadlines={clean.missed_deadlines()}", flush=True)
            clean_missed[mode] = [clean.missed_deadlines()]
            for j in range(1, args.clean_flights):  # the spread of an undisturbed real-time flight's misses
                again = fly(opts, k, None, 0, f"{mode}-clean{j}")
                clean_missed[mode].append(again.missed_deadlines())
                print(f"[fuzz] {mode} undisturbed #{j + 1}: rc {again.plant_rc}/{again.fly_rc}, "
                      f"missed_deadlines={again.missed_deadlines()}", flush=True)
            for family in args.families:
                result = fly(opts, k, family, per_family, f"{mode}-{family}")
                new = rows_of(result, clean, t_max, args.realtime)
                rows += new
                print(f"[fuzz] {mode} {family}: sent {result.sent} at {result.send_rate:.0f}/s per port, "
                      f"{result.wall:.1f} s wall, {new[0].changed}, rc {result.plant_rc}/{result.fly_rc}",
                      flush=True)
                if (result.plant_rc, result.fly_rc) != (0, 0):
                    tail = "\n".join([*result.plant_lines[-6:], *result.fly_lines[-6:]])
                    print(f"[fuzz] {mode} {family}: a process failed; last lines:\n{tail}", flush=True)
        print(format_table(rows), flush=True)
        total = {m: sum(r.sent for r in rows if r.mode == m) for m in args.modes}
        print(f"[fuzz] sent per mode: {total}; load {os.getloadavg()[0]:.2f}", flush=True)
        for mode in args.modes:
            mine = [r for r in rows if r.mode == mode]
            flights = {r.family: r for r in mine}
            same = sum(1 for r in flights.values() if r.changed.startswith("0"))
            ports = {p: sum(r.sent for r in mine if r.port == p) for p in TARGETS}
            ratios = [r.ratio for r in flights.values() if math.isfinite(r.ratio)]
            print(f"[fuzz] {mode}: {ports} datagrams per port; {same} of {len(flights)} flights bit-identical to the "
                  f"undisturbed one; crashes in {sum(1 for r in flights.values() if r.crash != 'none')}; bad thrust "
                  f"in {sum(1 for r in flights.values() if r.thrust_bad != 'ok')}; tracking ratio max "
                  f"{max(ratios, default=math.nan):.3f}", flush=True)
            attacked = [r.missed.split(" vs ")[0] for r in flights.values()]
            print(f"[fuzz] {mode}: missed deadlines, undisturbed flights {clean_missed[mode]}, attacked flights "
                  f"{attacked}", flush=True)
        bad = [r for r in rows if r.mode == "signed" and (r.crash != "none" or r.thrust_bad != "ok"
                                                           or not r.changed.startswith(("0", "n/a"))
                                                           or not r.ratio <= 2.0)]
        return 1 if bad else 0


if __name__ == "__main__":
    sys.exit(main())
