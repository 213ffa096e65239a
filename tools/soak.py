"""Soak test of the whole product (issue 10): a real-time flight of the real plant, companion and recorder for
--minutes of wall time, with rotor faults injected from the shell (`qfc inject`) every --fault-every minutes.

Processes, all on 127.0.0.1 with free ports, MAVLink signed with a fresh `qfc keygen` key in the output folder:

    qfc record OUT/flight.mcap           zenoh peer listening on tcp/127.0.0.1:R, connecting to the companion's C
    qfc sitl --realtime --telemetry      the plant (--scenario, --duration = --minutes); zenoh peer connecting to R
    qfc fly --realtime --telemetry       the scenario's companion (hover: the default, fault-tolerant one);
                                         zenoh peer listening on tcp/127.0.0.1:C, connecting to R

Every session is a zenoh peer with multicast scouting off (qfc/ground/session.py) and explicit loopback
endpoints; the vehicle is named `soak` so that its keys stay apart from any other flight's. The recorder listens
before the publishers start, so it holds the flight from the first sample on.

Faults, from a shell as a user would type them: at every --fault-every minutes (the first one interval after the
plant starts, the last one so that it ends before the flight does), `qfc inject loe --rotor N --value 0.2`, then
--hold s later (20 s, at most half the interval) `qfc inject clear --rotor N`; rotors 1, 2, 3, 4, 1, ... A
complete rotor failure (`qfc inject off`) is left out: the default companion gives the rotor up (rotor_failure
mode), but in a hover the physics leaves the constrained axis without a moment of one sign, so the vehicle flips
whatever the controller does (README "Fault tolerance", docs/tuning/ftc.md); it leaves the flight volume, `qfc fly`
loses its poses and exits 3, and the soak would end there (tools/ftc_wire_check.py and `qfc report ftc` measure
rotor failures). A companion that exits before the flight's end ends the soak: the plant is stopped and what there
is gets reported.

Measured:
    resources      once a second: VmRSS (/proc/PID/status) and CPU time (/proc/PID/stat) of plant, companion and
                   recorder (OUT/resources.csv); the table: RSS after the warm-up (60 s, at most a quarter of the
                   flight) and at the flight's end, growth, peak, trend after the warm-up, CPU
    deadlines      per minute of the flight from the recording: the companion's `loop` key carries the cumulative
                   `ticks` and `missed_deadlines` (10 Hz); checked against its exit line `[fly] ticks=...`
    injections     sim time, command, exit status of `qfc inject`, what the plant said, the companion's
                   `[fly t=...] mode X: reason` lines of the episode
    recording      the MCAP read record by record to its footer (CRCs checked): messages per key against what the
                   publishers say they published (their exit lines) and against the flight's duration times the
                   key's rate, sequence gaps, the summary's statistics
    vehicle        the plant's truth log: z near the floor, on the ground or tilted past 60 deg from 10 s after
                   the companion's first command to the end
    exit codes     of every process

    python3 tools/soak.py                                   # 30 min, a fault every 3 min, folder printed
    python3 tools/soak.py --minutes 5 --fault-every 1 --out runs/soak-5min --echo

Exit status 0 when every process exited 0, every `qfc inject` did, the vehicle was not lost and the recording is
complete; 1 otherwise; 130 on Ctrl-C (everything is stopped and what there is gets reported).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from qfc.ground import keys  # noqa: E402
from qfc.procs import Child, start_plant  # noqa: E402

LOOPBACK = "127.0.0.1"
VEHICLE = "soak"
PROCESSES = ("plant", "companion", "recorder")
MODE_LINE = re.compile(r"\[fly t=\s*([\d.]+)\] mode (\S+): (.*)")
PLANT_SAYS = re.compile(r"\[sitl t=\s*([\d.]+)\] (.*)")
FLY_TOTALS = re.compile(r"\[fly\] ticks=(\d+) .*missed_deadlines=(\d+) skipped_poses=(\d+)")
FLY_TELEMETRY = re.compile(r"telemetry: (\d+) state ticks, (\d+) health ticks, (\d+) mode samples; queued=(\d+) "
                           r"dropped=(\d+).*published=(\d+)")
PLANT_TELEMETRY = re.compile(r"telemetry: (\d+) truth samples; queued=(\d+) dropped=(\d+)")
PLANT_STALLS = re.compile(r"\[sitl\] \d+ steps .* stalls=(\d+)")
FLY_MODULES = re.compile(r"\[fly\] real time with plant at \S+; (.*)")
STATE_KEYS = ("state", "reference", "estimate", "thrust")
CLK_TCK = os.sysconf("SC_CLK_TCK")
FLOOR_Z = 0.15  # m: below this the vehicle is on (or at) the floor
MAX_TILT_DEG = 60.0
SETTLE_S = 10.0  # s after the companion's first command before the vehicle must be flying
RATE_SHORTFALL = 0.05  # recorded may fall this far below duration x rate: a state sample goes out for each 10 ms
# of sim time in which the companion flew a pose (qfc/ground/publisher.py _Decimator); in real time a stretch
# whose poses were all skipped (missed deadlines) has none
RATE_EXCESS = 0.005  # and exceed it by this much (plus a few samples for the ends)


# ------------------------------------------------------------------------------------------------ processes
def free_tcp_port() -> int:
    """A TCP port of 127.0.0.1 the kernel just handed out (port 0) and we released."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((LOOPBACK, 0))
        return s.getsockname()[1]


def qfc(args: list[str], timeout: float = 60.0) -> subprocess.CompletedProcess[str]:
    """``python -m qfc ARGS`` to the end, output captured."""
    return subprocess.run([sys.executable, "-m", "qfc", *args], capture_output=True, text=True, timeout=timeout)


def proc_numbers(pid: int) -> tuple[float | None, float | None]:
    """(VmRSS MiB, user + system CPU s) of a process; None for what /proc no longer has."""
    rss = cpu = None
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) / 1024.0
                break
        rest = Path(f"/proc/{pid}/stat").read_text().rpartition(")")[2].split()
        cpu = (int(rest[11]) + int(rest[12])) / CLK_TCK
    except (OSError, IndexError, ValueError):
        pass
    return rss, cpu


class Sampler:
    """Once a second, RSS and CPU time of each registered process, into memory and a CSV file."""

    def __init__(self, path: Path, period: float = 1.0):
        self.pids: dict[str, int] = {}
        self.rows: list[tuple[float, str, float, float]] = []  # (monotonic s, process, RSS MiB, CPU s)
        self.t0: float | None = None  # the plant's clock start (monotonic), once known
        self.period = period
        self._file = path.open("w")
        self._file.write("sim_s,process,pid,rss_mib,cpu_s\n")  # sim_s: s since the plant's clock started
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="soak-sampler")
        self._thread.start()

    def add(self, name: str, pid: int) -> None:
        with self._lock:
            self.pids[name] = pid

    def _run(self) -> None:
        next_at = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            with self._lock:
                pids = dict(self.pids)
            for name, pid in pids.items():
                rss, cpu = proc_numbers(pid)
                if rss is None or cpu is None:
                    continue
                self.rows.append((now, name, rss, cpu))
                t = "" if self.t0 is None else f"{now - self.t0:.2f}"
                self._file.write(f"{t},{name},{pid},{rss:.2f},{cpu:.2f}\n")
            self._file.flush()
            next_at += self.period
            self._stop.wait(max(0.0, next_at - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._file.close()


@dataclass
class Injection:
    episode: int
    t_sim: float  # plant sim time (s) when the command started
    took: float  # wall s the command took
    shown: str  # the command as a user types it (without --plant/--key)
    rc: int | None
    output: str


@dataclass
class Episode:
    number: int
    rotor: int
    at: float  # sim s of the fault
    clear_at: float  # sim s of the clear
    injections: list[Injection] = field(default_factory=list)


def plan_faults(duration: float, interval: float, hold: float) -> list[Episode]:
    """One fault every ``interval`` s of sim time; each ends (hold) with a margin before the flight does."""
    hold = min(hold, interval / 2.0)
    margin = min(10.0, interval / 4.0)
    slots = [k * interval for k in range(1, int(duration / interval) + 1) if k * interval + hold + margin <= duration]
    return [Episode(i + 1, i % 4 + 1, at, at + hold) for i, at in enumerate(slots)]


# ------------------------------------------------------------------------------------------------ the flight
@dataclass
class Flight:
    out: Path
    duration: float
    scenario: str
    mcap: Path
    truth: Path
    key: Path
    children: dict[str, Child] = field(default_factory=dict)
    rc: dict[str, int | None] = field(default_factory=dict)
    episodes: list[Episode] = field(default_factory=list)
    sampler: Sampler | None = None
    t0: float = 0.0  # monotonic time the plant's clock started (its "the flight's clock starts" line)
    plant_port: int = 0
    interrupted: bool = False
    error: str = ""
    wall_s: float = 0.0
    load: dict[str, tuple[float, float, float]] = field(default_factory=dict)  # os.getloadavg() at start, end

    def sim_time(self) -> float:
        return time.monotonic() - self.t0


def inject(flight: Flight, episode: Episode, args: list[str]) -> None:
    shown = "qfc inject " + " ".join(args)
    full = [sys.executable, "-m", "qfc", "inject", *args, "--plant", f"{LOOPBACK}:{flight.plant_port}",
            "--key", str(flight.key)]
    t = flight.sim_time()
    start = time.monotonic()
    try:
        done = subprocess.run(full, capture_output=True, text=True, timeout=30)
        rc: int | None = done.returncode
        output = (done.stdout + done.stderr).strip()
    except subprocess.TimeoutExpired:
        rc, output = None, "timed out after 30 s"
    episode.injections.append(Injection(episode.number, t, time.monotonic() - start, shown, rc, output))


def run_faults(flight: Flight, loe: float, echo: bool) -> None:
    """Wait for the flight's end (or a companion gone early: ``flight.error``), injecting the planned faults."""
    actions: list[tuple[float, Episode, list[str]]] = []
    for ep in flight.episodes:
        actions.append((ep.at, ep, ["loe", "--rotor", str(ep.rotor), "--value", f"{loe:g}"]))
        actions.append((ep.clear_at, ep, ["clear", "--rotor", str(ep.rotor)]))
    actions.sort(key=lambda a: a[0])
    plant, fly = flight.children["plant"], flight.children["companion"]
    deadline = flight.duration + 120.0
    while True:
        t = flight.sim_time()
        if actions and t >= actions[0][0] and plant.proc.poll() is None:
            _, ep, args = actions.pop(0)
            inject(flight, ep, args)
            if echo:
                last = ep.injections[-1]
                print(f"[soak t={last.t_sim:8.3f}] {last.shown}: exit {last.rc}", flush=True)
            continue
        if plant.proc.poll() is not None and fly.proc.poll() is not None:
            break
        if fly.proc.poll() is not None and t < flight.duration - 2.0 and not flight.error:
            # No companion: the plant would fly an empty vehicle to the end. Stop it (finally, in fly()).
            flight.error = f"the companion exited ({fly.proc.returncode}) at t={t:.1f} s, before the flight's end"
            break
        if t > deadline:
            flight.error = f"the flight did not end within {deadline:g} s of sim time"
            break
        time.sleep(0.2 if not actions else max(0.01, min(0.2, actions[0][0] - t)))


def stop_recorder(rec: Child, timeout: float = 120.0) -> int | None:
    """SIGINT (Ctrl-C) to the recorder: it closes the MCAP file and prints its summary."""
    if rec.proc.poll() is None:
        rec.proc.send_signal(signal.SIGINT)
        try:
            rec.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            return None
    return rec.proc.returncode


def fly(opts: argparse.Namespace, out: Path) -> Flight:
    """Run the whole soak; every child is stopped on the way out, whatever happens."""
    duration = opts.minutes * 60.0
    flight = Flight(out, duration, opts.scenario, out / "flight.mcap", out / "truth.csv", out / "mavlink.key")
    made = qfc(["keygen", str(flight.key), "--force"])
    if made.returncode != 0:
        raise RuntimeError(f"qfc keygen failed ({made.returncode}): {made.stdout}{made.stderr}")
    rec_port, fly_port = free_tcp_port(), free_tcp_port()
    while fly_port == rec_port:
        fly_port = free_tcp_port()
    rec_ep, fly_ep = f"tcp/{LOOPBACK}:{rec_port}", f"tcp/{LOOPBACK}:{fly_port}"
    zenoh = ["--telemetry", "--vehicle", VEHICLE, "--zenoh-mode", "peer"]
    key = ["--key", str(flight.key)]
    flight.sampler = Sampler(out / "resources.csv")
    flight.load["start"] = os.getloadavg()
    started = time.monotonic()
    try:
        rec = Child(["record", str(flight.mcap), "--vehicle", VEHICLE, "--zenoh-mode", "peer", "--zenoh-listen",
                     rec_ep, "--zenoh-connect", fly_ep], "[record] ", opts.echo)
        flight.children["recorder"] = rec
        flight.sampler.add("recorder", rec.proc.pid)
        rec.wait_for(re.compile(r"\[record\] recording"), 60)
        common = ["--realtime", "--scenario", opts.scenario, "--duration", f"{duration:g}"]
        if opts.priority is not None:  # SCHED_FIFO for the plant's stepping thread and the companion's loop
            common += ["--priority", str(opts.priority)]
        plant, flight.plant_port = start_plant([*common, "--log", str(flight.truth), *key, *zenoh, "--zenoh-listen",
                                                f"tcp/{LOOPBACK}:0", "--zenoh-connect", rec_ep], echo=opts.echo,
                                               timeout=60)
        flight.t0 = time.monotonic()
        flight.sampler.t0 = flight.t0
        flight.children["plant"] = plant
        flight.sampler.add("plant", plant.proc.pid)
        companion = Child(["fly", *common, "--plant", f"{LOOPBACK}:{flight.plant_port}", *key, *zenoh,
                           "--zenoh-listen", fly_ep, "--zenoh-connect", rec_ep], "[fly]   ", opts.echo)
        flight.children["companion"] = companion
        flight.sampler.add("companion", companion.proc.pid)
        # A real-time plant starts its clock at the companion's first command (after the companion's start-up).
        plant.wait_for(re.compile(r"the flight's clock starts"), 120)
        flight.t0 = time.monotonic()
        flight.sampler.t0 = flight.t0
        flight.episodes = plan_faults(duration, opts.fault_every * 60.0, opts.hold)
        run_faults(flight, opts.loe, opts.echo)
        for name in ("companion", "plant"):
            child = flight.children[name]
            if flight.error:  # ended early: no point waiting for the other one
                child.stop()
            try:
                flight.rc[name] = child.proc.wait(30)
            except subprocess.TimeoutExpired:
                flight.rc[name] = None
        time.sleep(2.0)  # the publishers' last samples on their way
        flight.rc["recorder"] = stop_recorder(rec)
    except KeyboardInterrupt:
        flight.interrupted = True
        print("\n[soak] interrupted: stopping every process", flush=True)
    except Exception as exc:  # report what there is
        flight.error = f"{type(exc).__name__}: {exc}"
        print(f"[soak] {flight.error}", flush=True)
    finally:
        # The publishers first (SIGTERM, then SIGKILL), then the recorder, so that it gets their last samples.
        for name in ("companion", "plant"):
            child = flight.children.get(name)
            if child is not None and child.proc.poll() is None:
                child.stop()
        rec_child = flight.children.get("recorder")
        if rec_child is not None and rec_child.proc.poll() is None:
            try:
                time.sleep(1.0)
                flight.rc["recorder"] = stop_recorder(rec_child, 60)
            except KeyboardInterrupt:
                pass
        for name in ("companion", "plant", "recorder"):
            child = flight.children.get(name)
            if child is not None:
                child.stop()
                if flight.rc.get(name) is None:
                    flight.rc[name] = child.proc.returncode
        flight.sampler.close()
        flight.load["end"] = os.getloadavg()
        flight.wall_s = time.monotonic() - started
        for name, child in flight.children.items():
            (out / f"{name}.log").write_text(child.output + "\n")
    return flight


# ------------------------------------------------------------------------------------------------ analysis
@dataclass
class Recording:
    readable: bool = False
    footer: bool = False
    error: str = ""
    size_mb: float = 0.0
    counts: dict[str, int] = field(default_factory=dict)
    gaps: dict[str, int] = field(default_factory=dict)
    repeats: dict[str, int] = field(default_factory=dict)  # seq not above the last one (duplicates, reordering)
    statistics: dict[str, int] | None = None  # the summary's channel message counts, by key
    loop: list[tuple[float, int, int, int, float]] = field(default_factory=list)  # t, ticks, missed, skipped, max us


def read_recording(path: Path) -> Recording:
    """The MCAP read record by record to its footer and closing magic, chunk and data CRCs checked: messages
    per key, sequence gaps, the ``loop`` samples (the only ones decoded)."""
    from mcap.records import Channel, Footer, Message, Statistics
    from mcap.stream_reader import StreamReader

    rec = Recording()
    if not path.exists():
        rec.error = "no file"
        return rec
    rec.size_mb = path.stat().st_size / 1e6
    names: dict[int, str] = {}
    last_seq: dict[str, int] = {}
    try:
        with path.open("rb") as f:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Message):
                    name = names.get(record.channel_id, f"channel {record.channel_id}")
                    rec.counts[name] = rec.counts.get(name, 0) + 1
                    if name == "liveliness":
                        continue
                    seq = record.sequence
                    prev = last_seq.get(name)
                    if prev is not None:
                        if seq > prev + 1:
                            rec.gaps[name] = rec.gaps.get(name, 0) + seq - prev - 1
                        elif seq <= prev:
                            rec.repeats[name] = rec.repeats.get(name, 0) + 1
                    last_seq[name] = seq if prev is None else max(prev, seq)
                    if name == "loop":
                        d = json.loads(record.data)
                        lat = d.get("latency_us") or {}
                        rec.loop.append((float(d["t"]), int(d.get("ticks", 0)), int(d.get("missed_deadlines", 0)),
                                         int(d.get("skipped_poses", 0)), float(lat.get("max") or 0.0)))
                elif isinstance(record, Channel):
                    names[record.id] = keys.name_of(record.topic)
                elif isinstance(record, Statistics):
                    rec.statistics = {names.get(cid, f"channel {cid}"): n
                                      for cid, n in record.channel_message_counts.items()}
                elif isinstance(record, Footer):
                    rec.footer = True
        rec.readable = True
    except Exception as exc:
        rec.error = f"{type(exc).__name__}: {exc}"
    return rec


@dataclass
class Truth:
    t_armed: float | None = None  # sim s of the companion's first non-zero command
    window: tuple[float, float] = (0.0, 0.0)  # where the vehicle must fly
    lost: bool = False
    lost_at: float | None = None
    why: str = ""
    min_z: float = math.nan
    max_tilt_deg: float = math.nan
    rows: int = 0
    error: str = ""


def check_truth(path: Path, until: float) -> Truth:
    """Was the vehicle lost? z under FLOOR_Z, on the ground or tilted past MAX_TILT_DEG while it should fly."""
    out = Truth()
    try:
        with path.open() as f:
            names = f.readline().strip().split(",")
        cols = ["t", "z", "phi", "theta", "on_ground", "T_cmd1", "T_cmd2", "T_cmd3", "T_cmd4"]
        data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2, usecols=[names.index(c) for c in cols])
    except (OSError, ValueError) as exc:
        out.error = f"truth log {path}: {exc}"
        out.lost = True
        out.why = out.error
        return out
    t, z, phi, theta, ground = (data[:, i] for i in range(5))
    out.rows = len(t)
    armed = np.flatnonzero(np.any(data[:, 5:9] > 0.0, axis=1))
    if not len(armed):
        out.lost, out.why = True, "the companion never commanded any thrust"
        return out
    out.t_armed = float(t[armed[0]])
    out.window = (out.t_armed + SETTLE_S, until)
    inside = (t >= out.window[0]) & (t <= out.window[1])
    if not inside.any():
        out.lost, out.why = True, "the truth log does not cover the flight"
        return out
    tilt = np.degrees(np.maximum(np.abs(phi), np.abs(theta)))
    out.min_z = float(z[inside].min())
    out.max_tilt_deg = float(tilt[inside].max())
    bad = inside & ((z < FLOOR_Z) | (ground > 0.5) | (tilt > MAX_TILT_DEG))
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        out.lost, out.lost_at = True, float(t[i])
        out.why = f"z={z[i]:.3f} m, on_ground={int(ground[i])}, tilt={tilt[i]:.1f} deg at t={t[i]:.3f} s"
    if t[-1] < out.window[1] - 1.0:
        out.lost = True
        out.why = (out.why + "; " if out.why else "") + f"the truth log ends at t={t[-1]:.3f} s"
    return out


def last_match(lines: list[str], pattern: re.Pattern[str]) -> re.Match[str] | None:
    found = None
    for line in lines:
        m = pattern.search(line)
        if m:
            found = m
    return found


# ------------------------------------------------------------------------------------------------ the table
def resource_rows(flight: Flight, warmup: float) -> list[str]:
    assert flight.sampler is not None
    rows = [f"{'process':<10}{'pid':>8}{'RSS start':>11}{'RSS end':>10}{'growth':>9}{'peak':>9}"
            f"{'trend/10min':>13}{'CPU s':>9}{'CPU %':>7}"
            f"  (MiB; start at t={warmup:g} s, end at t<={flight.duration:g} s)"]
    by: dict[str, list[tuple[float, float, float]]] = {}
    for mono, name, rss, cpu in flight.sampler.rows:
        by.setdefault(name, []).append((mono - flight.t0, rss, cpu))
    for name in PROCESSES:
        pts = by.get(name, [])
        pid = flight.sampler.pids.get(name, 0)
        during = [p for p in pts if p[0] <= flight.duration + 0.5]
        after = [p for p in during if p[0] >= warmup]
        note = ""
        if not after:  # the flight ended early: from the first sample, still worth seeing
            after = [p for p in during if p[0] >= 0.0]
            note = f"   (ended before the warm-up: start = first sample, t={after[0][0]:.0f} s)" if after else ""
        if not after:
            rows.append(f"{name:<10}{pid:>8}   no samples ({len(pts)} before the plant started)")
            continue
        start, end = after[0], during[-1]
        ts = np.array([p[0] for p in after])
        rs = np.array([p[1] for p in after])
        trend = float(np.polyfit(ts, rs, 1)[0] * 600.0) if len(ts) > 2 and np.ptp(ts) > 0 else math.nan
        cpu = pts[-1][2]
        span = max(pts[-1][0] - pts[0][0], 1e-9)
        cpu_pct = 100.0 * (pts[-1][2] - pts[0][2]) / span
        rows.append(f"{name:<10}{pid:>8}{start[1]:>11.1f}{end[1]:>10.1f}{end[1] - start[1]:>+9.1f}"
                    f"{max(p[1] for p in pts):>9.1f}{trend:>+13.2f}{cpu:>9.1f}{cpu_pct:>7.1f}{note}")
    return rows


def deadline_rows(flight: Flight, rec: Recording, fly_lines: list[str]) -> tuple[list[str], dict[str, Any]]:
    rows = [f"{'minute':>6}{'sim s':>14}{'ticks':>9}{'missed':>8}{'missed %':>10}{'skipped':>9}{'max latency us':>16}"]
    info: dict[str, Any] = {}
    loop = sorted(rec.loop)
    n_min = max(1, math.ceil(flight.duration / 60.0 - 1e-9))
    prev_ticks = prev_missed = prev_skipped = 0
    per_minute: list[int] = []
    for m in range(n_min):
        lo, hi = 60.0 * m, min(60.0 * (m + 1), flight.duration + 1.0)  # the last minute takes the end's samples
        span = f"{lo:g}-{min(60.0 * (m + 1), flight.duration):g}"
        inside = [s for s in loop if lo <= s[0] < hi]
        if not inside:
            rows.append(f"{m:>6}{span:>14}{'-':>9}{'-':>8}{'-':>10}{'-':>9}{'-':>16}   no loop samples")
            continue
        ticks, missed, skipped = (inside[-1][k] for k in (1, 2, 3))
        d_ticks, d_missed, d_skipped = ticks - prev_ticks, missed - prev_missed, skipped - prev_skipped
        prev_ticks, prev_missed, prev_skipped = ticks, missed, skipped
        per_minute.append(d_missed)
        pct = 100.0 * d_missed / d_ticks if d_ticks else math.nan
        rows.append(f"{m:>6}{span:>14}{d_ticks:>9}{d_missed:>8}{pct:>10.3f}{d_skipped:>9}"
                    f"{max(s[4] for s in inside):>16.0f}")
    totals = last_match(fly_lines, FLY_TOTALS)
    last = loop[-1] if loop else (0.0, 0, 0, 0, 0.0)
    rows.append(f"{'all':>6}{'recorded':>14}{last[1]:>9}{last[2]:>8}"
                f"{(100.0 * last[2] / last[1]) if last[1] else math.nan:>10.3f}{last[3]:>9}")
    if totals:
        ticks, missed, skipped = map(int, totals.groups())
        rows.append(f"{'':>6}{'fly exit line':>14}{ticks:>9}{missed:>8}"
                    f"{(100.0 * missed / ticks) if ticks else math.nan:>10.3f}{skipped:>9}"
                    f"   (the recording's last loop sample is up to 0.1 s before the end)")
    else:
        rows.append("       no `[fly] ticks=... missed_deadlines=...` exit line")
    if per_minute:
        rows.append(f"missed deadlines per minute: mean {np.mean(per_minute):.1f}, max {max(per_minute)}, "
                    f"min {min(per_minute)} (a deadline is the pose period; a skipped pose counts as missed)")
    info["per_minute"] = per_minute
    return rows, info


def _episode_end(flight: Flight, i: int) -> float:
    """Sim time up to which the companion's mode lines belong to episode ``i``: 15 s after its clear, or the
    next episode, or the end."""
    ep = flight.episodes[i]
    nxt = flight.episodes[i + 1].at if i + 1 < len(flight.episodes) else math.inf
    return min(nxt, ep.clear_at + 15.0, flight.duration + 1.0)


def injection_rows(flight: Flight) -> tuple[list[str], bool]:
    fly_lines = flight.children["companion"].lines if "companion" in flight.children else []
    plant_lines = flight.children["plant"].lines if "plant" in flight.children else []
    modes = [(float(m.group(1)), m.group(2), m.group(3)) for m in map(MODE_LINE.search, fly_lines) if m]
    says = [(float(m.group(1)), m.group(2)) for m in map(PLANT_SAYS.search, plant_lines) if m]
    rows = [f"{'sim s':>9}  {'exit':>4}  command"]
    ok = True
    if not flight.episodes:
        rows.append("   (none planned: the flight is shorter than one interval plus the fault)")
    for i, ep in enumerate(flight.episodes):
        end = _episode_end(flight, i)
        if not ep.injections:
            rows.append(f"{ep.at:>9.1f}  {'-':>4}  episode {ep.number} (loe rotor {ep.rotor}) not injected")
            ok = False
            continue
        for inj in ep.injections:
            rows.append(f"{inj.t_sim:>9.3f}  {inj.rc if inj.rc is not None else '-':>4}  {inj.shown}"
                        f"   ({inj.took:.1f} s)")
            ok &= inj.rc == 0
            if inj.rc != 0:
                rows += [f"{'':>17}{line}" for line in inj.output.splitlines()]
        t_from = ep.injections[0].t_sim - 0.5
        for t, text in says:
            if t_from <= t <= end:
                rows.append(f"{'':>17}plant t={t:9.3f}: {text}")
        lines = [(t, m, r) for t, m, r in modes if t_from <= t <= end]
        for t, m, r in lines:
            rows.append(f"{'':>17}[fly t={t:9.3f}] mode {m}: {r}")
        if not lines:
            rows.append(f"{'':>17}(no mode change of the companion from t={t_from:.1f} to {end:.1f} s)")
    shown_until = [(ep.injections[0].t_sim - 0.5, _episode_end(flight, i)) for i, ep in enumerate(flight.episodes)
                   if ep.injections]
    other = [(t, m, r) for t, m, r in modes if not any(a <= t <= b for a, b in shown_until)]
    rows.append(f"mode lines outside the episodes: {len(other)}" + (" (the first 20)" if len(other) > 20 else ""))
    rows += [f"{'':>17}[fly t={t:9.3f}] mode {m}: {r}" for t, m, r in other[:20]]
    expected = 2 * len(flight.episodes)
    done = sum(len(ep.injections) for ep in flight.episodes)
    zero = sum(1 for ep in flight.episodes for j in ep.injections if j.rc == 0)
    rows.append(f"{done} of {expected} commands run, {zero} exited 0")
    return rows, ok and done == expected


def recording_rows(flight: Flight, rec: Recording, truth: Truth, modules: str) -> tuple[list[str], bool]:
    fly_lines = flight.children["companion"].lines if "companion" in flight.children else []
    plant_lines = flight.children["plant"].lines if "plant" in flight.children else []
    ft = last_match(fly_lines, FLY_TELEMETRY)
    pt = last_match(plant_lines, PLANT_TELEMETRY)
    published: dict[str, int | None] = {}
    dropped = {"companion": int(ft.group(5)) if ft else None, "plant": int(pt.group(3)) if pt else None}
    state_keys = list(STATE_KEYS)
    if "diagnoser=" in modules:
        state_keys += list(keys.DIAGNOSER_KEYS)
    if "supervisor=" in modules:
        state_keys += list(keys.SUPERVISOR_KEYS)
    for name in state_keys:  # the exit line counts the state ticks; the diagnoser's keys: the total below
        published[name] = int(ft.group(1)) if ft and name in STATE_KEYS else None
    published["loop"] = int(ft.group(2)) if ft else None
    published["mode"] = int(ft.group(3)) if ft else None
    published["truth"] = int(pt.group(1)) if pt else None
    state_hz, health_hz = 100.0, 10.0  # configs/telemetry/default.toml
    t_on = truth.t_armed if truth.t_armed is not None else math.nan
    expect: dict[str, float] = {name: (flight.duration - t_on) * state_hz for name in state_keys}
    expect["loop"] = (flight.duration - t_on) * health_hz
    expect["mode"] = expect["loop"]  # at the health rate, and once more on each change
    expect["truth"] = flight.duration * state_hz
    rows = [f"{'key':<12}{'recorded':>10}{'published':>11}{'expected':>10}{'gaps':>6}{'repeats':>9}{'stats':>9}"
            "  verdict"]
    ok = rec.readable and rec.footer
    for name in [*state_keys, "mode", "loop", "truth"]:
        got = rec.counts.get(name, 0)
        pub = published.get(name)
        exp = expect[name]
        gaps, repeats = rec.gaps.get(name, 0), rec.repeats.get(name, 0)
        stat = rec.statistics.get(name) if rec.statistics is not None else None
        problems, notes = [], []
        own_count = name in STATE_KEYS or name in ("loop", "mode", "truth")
        if pub is None:
            if own_count:
                problems.append("no publisher count")
        elif got != pub:
            problems.append(f"{pub - got:+d} missing")
        if gaps and not own_count:
            # The diagnoser's and the supervisor's keys share the tick's sequence number and are not published on
            # ticks without a diagnosis (the failsafe flies without the diagnosers); a loss on the way shows in
            # the companion's total below.
            notes.append(f"{gaps} ticks without a diagnosis")
        elif gaps:
            problems.append("gaps")
        if repeats:
            problems.append("repeats")
        if stat is not None and stat != got:
            problems.append("stats differ")
        if not math.isfinite(exp):
            problems.append("no expectation")
        elif got < exp * (1.0 - RATE_SHORTFALL) - 3 or (name != "mode" and got > exp * (1.0 + RATE_EXCESS) + 3):
            problems.append(f"{got - exp:+.0f} vs rate")
        ok &= not problems
        rows.append(f"{name:<12}{got:>10}{pub if pub is not None else '-':>11}{exp:>10.0f}{gaps:>6}{repeats:>9}"
                    f"{stat if stat is not None else '-':>9}  {', '.join(problems) if problems else 'ok'}"
                    + (f" ({', '.join(notes)})" if notes else ""))
    # The diagnoser's and the supervisor's keys have no count of their own in the exit line: all of the
    # companion's samples together must be in the recording.
    companion_got = sum(n for k, n in rec.counts.items() if k not in ("truth", "liveliness"))
    companion_pub = int(ft.group(6)) if ft else None
    rows.append(f"{'companion':<12}{companion_got:>10}{companion_pub if companion_pub is not None else '-':>11}"
                f"{'':>10}{'':>6}{'':>9}{'':>9}  "
                + ("ok" if companion_got == companion_pub else "no publisher count" if companion_pub is None
                   else f"{companion_pub - companion_got:+d} missing") + "   (all its keys)")
    ok &= companion_got == companion_pub
    others = sorted(set(rec.counts) - set(expect))
    if others:
        rows.append("other channels: " + ", ".join(f"{n} {rec.counts[n]}" for n in others))
    rows.append(f"expected = ({flight.duration:g} s - t_armed {t_on:.2f} s) x rate (state 100 Hz, health 10 Hz; "
                f"truth: {flight.duration:g} s x 100 Hz), -{RATE_SHORTFALL:.0%} allowed: no state sample for 10 ms "
                "whose poses were all skipped; published = the publishers' exit lines (the diagnoser's and "
                "supervisor's keys: in the companion's total)")
    rows.append(f"publisher queue drops: companion {dropped['companion']}, plant {dropped['plant']}")
    ok &= dropped["companion"] == 0 and dropped["plant"] == 0
    rows.append(f"file {flight.mcap} ({rec.size_mb:.1f} MB): "
                + ("read to the footer and closing magic, CRCs valid" if rec.readable and rec.footer
                   else f"NOT readable to the end: {rec.error or 'no footer'}")
                + ("" if rec.statistics is not None else "; no statistics record in the summary"))
    ok &= rec.statistics is not None
    return rows, ok


def report(flight: Flight, warmup: float) -> tuple[str, bool]:
    fly_lines = flight.children["companion"].lines if "companion" in flight.children else []
    modules_m = last_match(fly_lines, FLY_MODULES)
    modules = modules_m.group(1) if modules_m else ""
    truth = check_truth(flight.truth, flight.duration)
    rec = read_recording(flight.mcap)
    lines = [f"== soak: {flight.scenario}, {flight.duration:g} s real time ({flight.duration / 60:g} min), "
             f"{len(flight.episodes)} fault episode(s); {flight.wall_s:.0f} s wall in all; out {flight.out}",
             f"companion modules: {modules or '?'}",
             f"{os.cpu_count()} CPUs; load average (1, 5, 15 min) at the start "
             + " ".join(f"{x:.2f}" for x in flight.load.get("start", ()))
             + ", at the end " + " ".join(f"{x:.2f}" for x in flight.load.get("end", ())), ""]
    lines += ["-- resources (RSS MiB, CPU: user + system seconds; samples once a second in resources.csv)"]
    lines += resource_rows(flight, warmup)
    lines += ["", "-- missed deadlines per minute (companion `loop` key in the recording, cumulative counters "
                  "differenced)"]
    rows, _ = deadline_rows(flight, rec, fly_lines)
    lines += rows
    lines += ["", "-- injections (`qfc inject`, exit status; the plant's answer and the companion's mode lines "
                  "of each episode)"]
    rows, injections_ok = injection_rows(flight)
    lines += rows
    lines += ["", "-- recording complete (messages per telemetry key)"]
    rows, recording_ok = recording_rows(flight, rec, truth, modules)
    lines += rows
    lines += ["", "-- vehicle (plant truth log)"]
    if truth.error:
        lines.append(truth.error)
    else:
        armed = truth.t_armed if truth.t_armed is not None else math.nan
        lines.append(f"{truth.rows} rows; companion's first command at t={armed:.3f} s; "
                     f"flying checked over t={truth.window[0]:.1f}..{truth.window[1]:.1f} s: "
                     f"min z {truth.min_z:.3f} m, max tilt {truth.max_tilt_deg:.1f} deg")
    lines.append(f"vehicle lost: {'YES: ' + truth.why if truth.lost else 'no'}")
    plant_lines = flight.children["plant"].lines if "plant" in flight.children else []
    stalls = last_match(plant_lines, PLANT_STALLS)
    if stalls:
        lines.append(f"plant stalls (the plant process itself fell > 0.1 s behind real time, clock re-anchored): "
                     f"{stalls.group(1)}")
    lines += ["", "-- exit codes"]
    crashed = False
    for name in PROCESSES:
        rc = flight.rc.get(name)
        crashed |= rc != 0
        lines.append(f"{name:<10} {rc if rc is not None else 'still running / killed'}")
    if flight.error:
        lines.append(f"soak error: {flight.error}")
    ok = not crashed and not truth.lost and recording_ok and injections_ok and not flight.error \
        and not flight.interrupted
    verdict = []
    if crashed:
        verdict.append("a process exited non-zero")
    if truth.lost:
        verdict.append("vehicle lost")
    if not recording_ok:
        verdict.append("recording incomplete")
    if not injections_ok:
        verdict.append("an injection failed")
    if flight.interrupted:
        verdict.append("interrupted")
    if flight.error:
        verdict.append("soak error")
    lines += ["", f"== verdict: {'PASS' if ok else 'FAIL: ' + ', '.join(verdict)}"]
    return "\n".join(lines), ok


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0], epilog=__doc__.split("\n\n", 1)[1],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--minutes", type=float, default=30.0, help="flight length in minutes of real time (default 30)")
    ap.add_argument("--fault-every", type=float, default=3.0, metavar="MINUTES",
                    help="minutes between faults (default 3)")
    ap.add_argument("--out", type=Path, help="output folder (default: a new temporary folder, printed)")
    ap.add_argument("--scenario", default="hover",
                    help="scenario (configs/scenarios/), flown for --minutes; one that stays airborne to the end "
                         "(default hover: the default companion, no fault of its own)")
    ap.add_argument("--echo", action="store_true", help="copy the processes' output to ours, prefixed")
    ap.add_argument("--loe", type=float, default=0.2, help="loss of effectiveness of each fault (default 0.2)")
    ap.add_argument("--hold", type=float, default=20.0,
                    help="seconds each loss lasts before `qfc inject clear` (default 20; at most half the interval)")
    ap.add_argument("--priority", type=int, choices=range(0, 100), metavar="0-99",
                    help="SCHED_FIFO priority of the plant and the companion (qfc sitl/fly --priority; default: "
                         "theirs, 10 in real time; 0: the normal class)")
    args = ap.parse_args(argv)
    if not (args.minutes > 0 and math.isfinite(args.minutes)):
        ap.error("--minutes must be a positive number")
    if not (args.fault_every > 0 and math.isfinite(args.fault_every)):
        ap.error("--fault-every must be a positive number")
    if not 0.0 < args.loe <= 1.0:
        ap.error("--loe must be in (0, 1]")
    if not args.hold > 0:
        ap.error("--hold must be positive")
    out = args.out if args.out is not None else Path(tempfile.mkdtemp(prefix="qfc-soak-"))
    out.mkdir(parents=True, exist_ok=True)
    out = out.resolve()
    print(f"[soak] output folder {out}", flush=True)

    def on_term(signum: int, frame: object) -> None:
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, on_term)
    flight = fly(args, out)
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    table, ok = report(flight, min(60.0, flight.duration / 4.0))
    print(table, flush=True)
    (out / "soak-table.txt").write_text(table + "\n")
    if flight.interrupted:
        return 130
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
