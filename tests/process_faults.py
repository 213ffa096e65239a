"""Process and link faults of a real-time flight, for tests/test_failsafe.py, tests/test_process_restart.py and
tools/failsafe_check.py.

A real-time hover of the real plant (`qfc sitl --realtime`) and companion (`qfc fly --realtime`) on loopback;
faults: a stall of either process (SIGSTOP, then SIGCONT), kill -9 of the plant, kill -9 of the companion and a
new one started with the same arguments (:meth:`RealtimeHover.restart_companion`), and a pose dropout with both
processes running (:class:`PoseRelay` between them drops the plant's ATT_POS_MOCAP for a while). Numbers come
from the plant's ground-truth log and the companion's output.
"""

from __future__ import annotations

import os
import re
import select
import signal
import socket
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from qfc.procs import Child, start_plant
from sitl.truthlog import read_truth

LOOPBACK = "127.0.0.1"
HOVER = np.array([0.0, 0.0, 0.7])  # the hover scenario's reference (configs/scenarios/hover.toml)
ATT_POS_MOCAP_ID = 138
HIL_ACTUATOR_CONTROLS_ID = 93
MODE_LINE = re.compile(r"\[fly t=\s*([\d.]+)\] mode (\S+): (.*)")


def message_id(datagram: bytes) -> int | None:
    """The message id of a MAVLink 2 frame (None for anything else)."""
    if len(datagram) >= 10 and datagram[0] == 0xFD:
        return datagram[7] | datagram[8] << 8 | datagram[9] << 16
    return None


def stamped(datagram: bytes) -> tuple[int, int] | None:
    """(message id, time_usec) of an ATT_POS_MOCAP or HIL_ACTUATOR_CONTROLS frame (time_usec is the first field
    of both, uint64 little endian), None for anything else."""
    mid = message_id(datagram)
    if mid not in (ATT_POS_MOCAP_ID, HIL_ACTUATOR_CONTROLS_ID) or len(datagram) < 18:
        return None
    return mid, int.from_bytes(datagram[10:18], "little")


class PoseRelay:
    """A UDP relay on loopback between a companion (which names ``port`` as its plant) and the plant at
    ``plant_port``: every datagram passes unchanged, except the plant's poses while :meth:`drop_poses` says so
    and the first datagram of each (message id, time_usec) in ``drop_once``, either way (a lost pose or a lost
    answer; what is sent again passes)."""

    def __init__(self, plant_port: int):
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind((LOOPBACK, 0))
        self.port = self.front.getsockname()[1]
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind((LOOPBACK, 0))
        self.plant = (LOOPBACK, plant_port)
        self.companion: tuple[str, int] | None = None
        self.drop_until = -np.inf
        self.dropped = 0
        self.dropping_since: float | None = None
        self.drop_once: set[tuple[int, int]] = set()  # (message id, time_usec) to lose once
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="pose-relay")
        self._thread.start()

    def drop_poses(self, seconds: float) -> None:
        """Drop the plant's poses for the next ``seconds`` s (wall time)."""
        self.dropping_since = time.monotonic()
        self.drop_until = self.dropping_since + seconds

    def _run(self) -> None:
        while not self._stop.is_set():
            ready, _, _ = select.select([self.front, self.back], [], [], 0.05)
            for sock in ready:
                try:
                    data, addr = sock.recvfrom(4096)
                except OSError:
                    continue
                key = stamped(data)
                if key is not None and key in self.drop_once:
                    self.drop_once.discard(key)
                    self.dropped += 1
                    continue
                if sock is self.front:
                    self.companion = addr
                    self.back.sendto(data, self.plant)
                elif self.companion is not None:
                    if message_id(data) == ATT_POS_MOCAP_ID and time.monotonic() < self.drop_until:
                        self.dropped += 1
                        continue
                    self.front.sendto(data, self.companion)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(2.0)
        self.front.close()
        self.back.close()


def stall(child: Child, seconds: float) -> None:
    """Stop ``child`` (SIGSTOP) for ``seconds`` s of wall time, then let it go on (SIGCONT)."""
    os.kill(child.proc.pid, signal.SIGSTOP)
    try:
        time.sleep(seconds)
    finally:
        os.kill(child.proc.pid, signal.SIGCONT)


@dataclass
class RealtimeHover:
    """A real-time hover flight of the two processes, optionally through a :class:`PoseRelay`."""

    plant: Child
    fly: Child
    log: Path
    started: float | None  # monotonic time the plant started its clock (None: not yet seen, see sim_time)
    relay: PoseRelay | None = None
    children: list[Child] = field(default_factory=list)  # companions killed by restart_companion (first), spares
    fly_command: list[str] = field(default_factory=list)  # the companion's `qfc` arguments
    echo: bool = False

    def spare_companion(self) -> Child:
        """Start another companion with the same arguments now (a warm standby: it says hello to the plant and
        is refused while the bound one commands); give it to :meth:`restart_companion`. Stopped by ``stop()``."""
        spare = Child(self.fly_command, "[fly2] " if self.echo else "", self.echo)
        self.children.append(spare)
        return spare

    def restart_companion(self, spare: Child | None = None) -> float:
        """kill -9 the companion, reap it, and start a new one with the same arguments at once (or let ``spare``,
        from :meth:`spare_companion`, go on): it becomes ``fly``, the old one goes to ``children``. Returns the
        sim time of the kill."""
        t_kill = self.sim_time()
        os.kill(self.fly.proc.pid, signal.SIGKILL)
        self.fly.wait(10)
        killed, self.fly = self.fly, spare if spare is not None else self.spare_companion()
        self.children.remove(self.fly)
        self.children.insert(0, killed)
        return t_kill

    def sim_time(self) -> float:
        """About the plant's sim time now: a real-time plant steps on the wall clock from the companion's first
        command (its "the flight's clock starts" line, waited for here the first time)."""
        if self.started is None:
            self._clock_seen.wait(120.0)
            if self.started is None:
                raise TimeoutError("the plant's flight clock never started (no companion command)")
        return time.monotonic() - self.started

    def __post_init__(self) -> None:
        self._clock_seen = threading.Event()
        if self.started is None:  # note the moment the plant says its clock starts, whenever sim_time is asked
            threading.Thread(target=self._watch_clock, daemon=True).start()

    def _watch_clock(self) -> None:
        try:
            self.plant.wait_for(CLOCK_STARTS, 120.0)
            self.started = time.monotonic()
        except (TimeoutError, RuntimeError):
            pass
        self._clock_seen.set()

    def wait_until(self, t: float) -> None:
        """Sleep until the plant's sim time is about ``t``."""
        time.sleep(max(0.0, t - self.sim_time()))

    def finish(self, timeout: float = 60.0) -> tuple[int, int]:
        """Wait for both processes to end; their exit codes (plant, companion)."""
        return self.plant.wait(timeout), self.fly.wait(timeout)

    def stop(self) -> None:
        for child in (self.fly, *self.children, self.plant):
            child.stop()
        if self.relay is not None:
            self.relay.close()


CLOCK_STARTS = re.compile(r"the flight's clock starts")


def start_realtime_hover(log: Path, duration: float, relay: bool = False, fly_args: tuple[str, ...] = (),
                         echo: bool = False, scenario: str = "hover", realtime: bool = True,
                         plant_args: tuple[str, ...] = ()) -> RealtimeHover:
    """Start the plant and the companion of a real-time hover of ``duration`` s (``stop()`` them in any case);
    ``scenario``: the hover scenario or one based on it; ``realtime=False``: the same in lockstep;
    ``plant_args`` / ``fly_args``: more arguments of `qfc sitl` / `qfc fly` (a key, telemetry)."""
    common = [*(["--realtime"] if realtime else []), "--scenario", scenario, "--duration", str(duration)]
    plant, port = start_plant([*common, "--log", str(log), *plant_args], echo=echo)
    started = None if realtime else time.monotonic()
    the_relay = None
    try:
        the_relay = PoseRelay(port) if relay else None
        target = the_relay.port if the_relay is not None else port
        fly_command = ["fly", *common, "--plant", f"{LOOPBACK}:{target}", *fly_args]
        fly = Child(fly_command, "[fly] " if echo else "", echo)
    except BaseException:
        plant.stop()
        if the_relay is not None:
            the_relay.close()
        raise
    return RealtimeHover(plant, fly, log, started, the_relay, fly_command=fly_command, echo=echo)


def mode_lines(fly: Child) -> list[tuple[float, str, str]]:
    """The companion's ``[fly t=...] mode X: reason`` lines as (t, mode, reason)."""
    return [(float(m.group(1)), m.group(2), m.group(3)) for m in (MODE_LINE.search(ln) for ln in fly.lines) if m]


def longest_constant_command(truth: dict[str, np.ndarray], after: float) -> int:
    """The most consecutive plant steps after sim time ``after`` that flew one and the same command: a plant that
    catches up a stall steps many at once with the command it holds."""
    T = np.column_stack([truth[f"T_cmd{i}"] for i in range(1, 5)])[truth["t"] >= after]
    if len(T) < 2:
        return len(T)
    same = np.all(T[1:] == T[:-1], axis=1)
    best = run = 0
    for s in same:
        run = run + 1 if s else 0
        best = max(best, run)
    return best + 1


def recovery_numbers(truth: dict[str, np.ndarray], t_event: float, within: float = 0.05) -> dict[str, float]:
    """After ``t_event`` (sim s): the lowest height, the largest distance from the hover point, and the time from
    the event until the vehicle stays within ``within`` m of it to the end (inf if never)."""
    t = truth["t"]
    after = t >= t_event
    p = np.column_stack([truth["x"], truth["y"], truth["z"]])[after]
    error = np.linalg.norm(p - HOVER, axis=1)
    outside = np.flatnonzero(error > within)
    if len(outside) and outside[-1] == len(error) - 1:
        recovery = np.inf
    else:
        recovery = float(t[after][outside[-1] + 1] - t_event) if len(outside) else 0.0
    return {"min_z": float(p[:, 2].min()) if len(p) else np.nan, "max_error": float(error.max()) if len(p) else np.nan,
            "recovery_s": recovery, "on_ground": float(truth["on_ground"][after].max()) if len(p) else np.nan}


def read_flight(log: Path) -> dict[str, np.ndarray]:
    return read_truth(log)
