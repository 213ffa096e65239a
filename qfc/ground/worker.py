"""``python -m qfc.ground.worker``: the telemetry publisher's process (``[telemetry] publisher = "process"``).

Started by :class:`qfc.ground.process.PublisherProcess`, never by hand. It reads frames from stdin (the
protocol: qfc/ground/process.py): first its settings (the zenoh session, the vehicles, the row layouts, the
static part of the status answer), then the rows and events the loop hands over. It owns the zenoh session:
the liveliness token, the status queryable (answered from the latest mode and loop health the parent sent),
the JSON encoding and the puts, with the same samples as the publisher's thread (qfc.ground.publisher).

It exits, closing its session (so the liveliness token goes away), on a QUIT frame (after publishing what came
before it), on EOF (the parent closed the pipe, exited or died: what is still unread is not published), when
its parent is no longer its parent (``getppid()``), or on SIGTERM. SIGINT is ignored: a Ctrl-C in a terminal
reaches the whole process group, and the parent, which handles it, closes the pipe. On stdout it writes one
JSON line when ready (or the error that stopped it) and one with its counters as it exits; nothing else.
"""

from __future__ import annotations

import json
import os
import pickle
import select
import signal
import sys
import time
from typing import Any, TextIO

import numpy as np

from qfc.config import ConfigError
from qfc.ground import keys
from qfc.ground.process import (
    HAS_FAST,
    HAS_FD,
    HAS_SUPERVISOR,
    INIT,
    LENGTH,
    LOOP,
    MODE,
    QUIT,
    ROW,
    STATE,
    TRUTH,
)
from qfc.ground.publisher import (
    ZenohSink,
    finish_health,
    finish_state,
    in_order,
    status_answer,
    truth_sample,
    unpack_row,
)
from qfc.ground.session import SessionSettings

PARENT_CHECK_S = 0.2  # how often a worker waiting for its settings checks that its parent is alive
POLL_S = 0.01  # how often the worker looks into the pipe (qfc.ground.queue's thread wakes as often)


class Worker:
    """The publishing side of one CompanionTelemetry (role "companion") or PlantTelemetry (role "plant")."""

    def __init__(self, init: dict[str, Any]):
        self.role = init["role"]
        self.handled = 0
        self.sink_errors = 0
        self.sink = ZenohSink(SessionSettings(**init["settings"]))
        try:
            if self.role == "plant":
                self.vehicle = init["vehicle"]
                self.key = keys.key(self.vehicle, "truth")
                self.sink.declare_alive(keys.plant_alive_key(self.vehicle))
                return
            self.vehicles: list[str] = init["vehicles"]
            self.layouts: dict[int, list[tuple[str, str, int]]] = init["layouts"]
            self.widths = {flags: sum(w for _, _, w in layout) for flags, layout in self.layouts.items()}
            self.t_max: float = init["t_max"]
            self.thresholds: list[list[float]] | None = init["thresholds"]
            self.diagnoser: str | None = init["diagnoser"]
            self.modes: tuple[str, ...] = tuple(init["modes"])
            self.static: dict[str, Any] = init["static"]
            self.last_t: float | None = init.get("t")
            self.mode: tuple[str, str, float | None] = tuple(init["mode"])  # type: ignore[assignment]
            self.health: dict[str, Any] = self._health(*init["health"])
            for v in self.vehicles:  # the queryable first: a ground station that sees the token can ask
                self.sink.declare_queryable(keys.status_key(v), self.status)
                self.sink.declare_alive(keys.alive_key(v))
        except BaseException:
            self.sink.close()
            raise

    # ------------------------------------------------------------------ frames
    def handle(self, data: bytes) -> None:
        kind = data[4:5]
        try:
            if kind == STATE:
                self._state(*ROW.unpack_from(data)[2:], data)
            elif kind == TRUTH:
                self._truth(*ROW.unpack_from(data)[2:5], data)
            elif kind == MODE:
                self._mode(*pickle.loads(data[5:]))
            elif kind == LOOP:
                self._loop(*pickle.loads(data[5:]))
            else:
                raise ValueError(f"unknown frame kind {kind!r}")
        except Exception as exc:
            self.sink_errors += 1
            if self.sink_errors == 1:
                print(f"[telemetry] worker ({self.role}): sink failed: {exc!r}", file=sys.stderr, flush=True)
        self.handled += 1

    def _state(self, t: float, wall: float, seq: int, flags: int, data: bytes) -> None:
        self.last_t = t
        layout, width = self.layouts[flags], self.widths[flags]
        values = np.frombuffer(data, dtype=np.float64, offset=ROW.size).tolist()
        if len(values) != width * len(self.vehicles):
            raise ValueError(f"state row of {len(values)} values, want {width} x {len(self.vehicles)}")
        n = len(self.vehicles)
        for i, v in enumerate(self.vehicles):
            out: dict[str, dict[str, Any]] = {}
            unpack_row(values, layout, out, n, i)
            finish_state(out, self.t_max, self.thresholds[i] if self.thresholds else None, bool(flags & HAS_FD),
                         bool(flags & HAS_SUPERVISOR), bool(flags & HAS_FAST), self.modes)
            common = {"t": t, "wall": wall, "seq": seq, "vehicle": v}
            for name, fields in out.items():
                self.sink.put(keys.key(v, name), {**common, **fields})

    def _truth(self, t: float, wall: float, seq: int, data: bytes) -> None:
        row = np.frombuffer(data, dtype=np.float64, offset=ROW.size).tolist()
        self.sink.put(self.key, truth_sample({"t": t, "wall": wall, "seq": seq, "vehicle": self.vehicle}, row))

    def _mode(self, t: float, wall: float, seq: int, mode: tuple[str, str, float | None], armed: bool) -> None:
        self.last_t = t
        self.mode = mode
        name, reason, since = mode
        for v in self.vehicles:
            self.sink.put(keys.key(v, "mode"), {"t": t, "wall": wall, "seq": seq, "vehicle": v, "mode": name,
                                                "armed": armed, "reason": reason, "since": since,
                                                "diagnoser": self.diagnoser})

    def _health(self, base: dict[str, Any], latencies: tuple[bytes, int] | None,
                deadline_us: float | None) -> dict[str, Any]:
        lat = None if latencies is None else in_order(*latencies) * 1e6
        health = finish_health(base, lat, deadline_us)
        # the parent knows what it handed over and dropped; this process what it handled and what failed
        health["telemetry"] = {**health["telemetry"], "handled": self.handled, "sink_errors": self.sink_errors}
        return health

    def _loop(self, t: float, wall: float, seq: int, base: dict[str, Any], latencies: tuple[bytes, int] | None,
              deadline_us: float | None) -> None:
        self.last_t = t
        self.health = self._health(base, latencies, deadline_us)
        for v in self.vehicles:
            self.sink.put(keys.key(v, "loop"), {"t": t, "wall": wall, "seq": seq, "vehicle": v, **self.health})

    def status(self) -> dict[str, Any]:
        """The queryable's answer (on a zenoh thread): the latest mode and loop health the parent sent."""
        return status_answer(self.static, self.last_t, self.mode, {**self.health, "published": self.sink.published})

    def close(self) -> None:
        self.sink.close()

    def counters(self) -> dict[str, int]:
        return {"handled": self.handled, "published": self.sink.published, "sink_errors": self.sink_errors}


class FrameReader:
    """Whole frames from a file descriptor (stdin); ``read`` returns [] on a timeout and None at EOF."""

    def __init__(self, fd: int):
        self.fd = fd
        self.buf = bytearray()

    def read(self, timeout: float) -> list[bytes] | None:
        if not select.select([self.fd], [], [], timeout)[0]:
            return []
        chunk = os.read(self.fd, 1 << 20)
        if not chunk:
            return None
        buf = self.buf
        buf += chunk
        frames, p = [], 0
        while len(buf) - p >= LENGTH.size:
            n = LENGTH.unpack_from(buf, p)[0] + LENGTH.size
            if len(buf) - p < n:
                break
            frames.append(bytes(buf[p:p + n]))
            p += n
        del buf[:p]
        return frames


def _reply(out: TextIO, doc: dict[str, Any]) -> None:
    try:
        out.write(json.dumps(doc) + "\n")
        out.flush()
    except (OSError, ValueError):
        pass  # the parent is gone


def _detach_from_the_loop() -> None:
    """Never take a CPU from the loop: SCHED_BATCH (it never preempts a running task when it wakes up: without
    it, the pipe's write that woke it could hand the loop thread's CPU to it in the middle of a tick; a parent
    under SCHED_FIFO does not pass that on either), and a little nicer than the loop."""
    try:
        os.sched_setscheduler(0, os.SCHED_BATCH, os.sched_param(0))
    except (OSError, AttributeError):
        pass
    try:
        os.nice(5)
    except OSError:
        pass


def _parent_pid(argv: list[str]) -> int:
    """``--parent=PID`` (the pid of the process that started us; it and ``--name=NAME`` also name the worker
    in ``ps``), else our parent now."""
    for arg in argv:
        if arg.startswith("--parent="):
            return int(arg.split("=", 1)[1])
    return os.getppid()


def main(argv: list[str] | None = None) -> int:
    """Run the worker on stdin/stdout; the exit status is 0 after a clean stop, 2 on a session error."""
    parent = _parent_pid(sys.argv[1:] if argv is None else argv)
    stopping: list[int] = []
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, lambda signum, frame: stopping.append(signum))
    # stdout is the reply channel: anything else printed goes to stderr
    out = os.fdopen(os.dup(sys.stdout.fileno()), "w")
    sys.stdout = sys.stderr
    _detach_from_the_loop()
    reader = FrameReader(sys.stdin.fileno())
    frames: list[bytes] | None = []
    while frames == [] and not stopping:
        frames = reader.read(PARENT_CHECK_S)
    if not frames or frames[0][4:5] != INIT:
        return 1
    try:
        worker = Worker(pickle.loads(frames[0][5:]))
    except ConfigError as exc:
        _reply(out, {"error": str(exc), "config_error": True})
        return 2
    except Exception as exc:
        _reply(out, {"error": repr(exc)})
        return 1
    _reply(out, {"ready": True, "pid": os.getpid()})
    frames = frames[1:]
    quit_ = False
    try:
        while True:
            for data in frames:
                if data[4:5] == QUIT:
                    quit_ = True
                    break
                worker.handle(data)
            if quit_ or stopping:
                break
            frames = reader.read(0.0)
            if frames is None:
                break  # EOF without QUIT: the parent exited or died
            if not frames:
                if os.getppid() != parent:
                    break
                # Poll, not wait in select(): a write into the pipe then wakes nobody (waking a process on
                # another CPU cost the loop thread's write 10-15 us more on a 2-core VM), and what came in
                # POLL_S is handled in one go.
                time.sleep(POLL_S)
    finally:
        worker.close()
        _reply(out, {"final": {**worker.counters(), "quit": quit_}})
    return 0


if __name__ == "__main__":
    sys.exit(main())
