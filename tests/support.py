"""Helpers shared by the tests: running ``qfc``, reading counter lines, /proc checks, a raw MAVLink peer,
memoized two-process flights."""

from __future__ import annotations

import os
import re
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from qfc.procs import Child, fly_pair
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from sitl.truthlog import read_truth

REPO = Path(__file__).resolve().parent.parent
LOOPBACK = "127.0.0.1"
COUNTER_RE = re.compile(r"(\w+)=(\d+)")


def run_qfc(args: Sequence[str], timeout: float = 60.0, **kw) -> subprocess.CompletedProcess[str]:
    """``python -m qfc ARGS`` to the end; stdout and stderr captured."""
    return subprocess.run([sys.executable, "-m", "qfc", *map(str, args)], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, **kw)


def counters(line: str) -> dict[str, int]:
    """``name=value`` pairs of a counter line printed by the plant or the companion."""
    return {k: int(v) for k, v in COUNTER_RE.findall(line)}


def last_line(output: str, marker: str) -> str:
    lines = [ln for ln in output.splitlines() if marker in ln]
    assert lines, f"no line with {marker!r} in:\n{output}"
    return lines[-1]


def free_udp_port() -> int:
    """A loopback UDP port that nothing is bound to right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def alive(pid: int) -> bool:
    """True if ``pid`` is a running (not zombie) process, read from /proc."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return False
    return stat.rsplit(")", 1)[1].split()[0] not in ("Z", "X")


def pids_with_argument(text: str) -> list[int]:
    """Live processes (other than this one) whose command line contains ``text``."""
    out = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            cmdline = (entry / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if text in cmdline and alive(int(entry.name)):
            out.append(int(entry.name))
    return out


class MavPeer:
    """A raw MAVLink 2 peer on a loopback UDP socket, for crafting good and bad datagrams.

    ``send`` packs a message as (sysid, compid); ``send_raw`` sends any bytes. ``recv`` parses each datagram
    on its own and returns the first message that matches.
    """

    def __init__(self, sysid: int, compid: int):
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind((LOOPBACK, 0))
        self.port = self.sock.getsockname()[1]
        self.sysid, self.compid = sysid, compid
        self._packers: dict[tuple[int, int], mavlink2.MAVLink] = {}
        self.target: tuple[str, int] | None = None

    def close(self) -> None:
        self.sock.close()

    def pack(self, msg: mavlink2.MAVLink_message, sysid: int | None = None) -> bytes:
        key = (self.sysid if sysid is None else sysid, self.compid)
        if key not in self._packers:
            self._packers[key] = mavlink2.MAVLink(None, srcSystem=key[0], srcComponent=key[1])
        return msg.pack(self._packers[key])

    def send(self, msg: mavlink2.MAVLink_message, sysid: int | None = None) -> bytes:
        data = self.pack(msg, sysid)
        self.send_raw(data)
        return data

    def send_raw(self, data: bytes) -> None:
        assert self.target is not None, "no target address"
        self.sock.sendto(data, self.target)

    def recv(self, match: Callable[[mavlink2.MAVLink_message], bool], timeout: float = 5.0,
             ) -> tuple[mavlink2.MAVLink_message, tuple[str, int]]:
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                raise TimeoutError("no matching MAVLink message")
            self.sock.settimeout(left)
            try:
                data, addr = self.sock.recvfrom(wire.MAX_DATAGRAM)
            except TimeoutError:
                continue
            parser = mavlink2.MAVLink(None)
            parser.robust_parsing = True
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() != "BAD_DATA" and match(msg):
                    return msg, addr


class Flights:
    """Lockstep flights of the real plant and companion processes over UDP loopback, memoized per session
    so that several tests can assert on one flight."""

    def __init__(self, folder: Path):
        self.folder = folder
        self._done: dict[tuple, tuple[dict[str, np.ndarray], Child, Child, Path]] = {}

    def fly(self, scenario: str, duration: float, seed: int | None = None, tag: str = "",
            ) -> tuple[dict[str, np.ndarray], Child, Child, Path]:
        key = (scenario, duration, seed, tag)
        if key not in self._done:
            log = self.folder / f"{scenario}-{duration:g}-{seed}{tag}.csv"
            common = ["--scenario", scenario, "--duration", str(duration)]
            plant_args = common + (["--seed", str(seed)] if seed is not None else [])
            plant_child, fly_child, _ = fly_pair(plant_args, common, log, echo=False, timeout=120.0)
            assert plant_child.proc.returncode == 0, plant_child.output
            assert fly_child.proc.returncode == 0, fly_child.output
            self._done[key] = (read_truth(log), plant_child, fly_child, log)
        return self._done[key]
