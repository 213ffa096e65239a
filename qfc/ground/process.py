"""The publisher's own process (``[telemetry] publisher = "process"``): the parent's side and the pipe protocol.

A publisher thread in the loop's process turns rows into JSON and calls zenoh in Python, holding the GIL
that the loop thread then waits for (issue 13). With ``publisher = "process"`` the loop's process keeps only the
hand-off: the tap builds each frame (a flat float64 row and a small header, or a small pickle) and writes it
to a pipe whose write end is non-blocking; ``python -m qfc.ground.worker`` (qfc/ground/worker.py) reads
the pipe, owns the zenoh session, encodes and puts, and answers the status queryable.

:class:`PublisherProcess` is the parent's handle. Nothing on the loop thread waits: ``put`` queues a frame
(at most ``maxlen``: the oldest is dropped and counted, as qfc.ground.queue does) and ``flush`` writes what
the pipe takes now (one ``writev``); the rest goes with the next ``flush``. The worker exits when the pipe
reaches EOF (the parent closed it, exited or died; it also checks ``getppid()``); ``close`` sends what is
queued and a QUIT frame, closes the pipe and waits for the worker's last report (its counters) and exit,
killing it after ``timeout``.

Frames: a 4-byte little-endian length of what follows, then a kind byte. ``S`` (a state row: t, wall, seq,
flags of the optional row parts, then the float64 row of every vehicle) and ``T`` (the plant's truth row) use
:data:`ROW`; ``I`` (the worker's settings), ``M`` (mode) and ``L`` (loop health) carry a pickle; ``Q`` ends the
stream. The worker answers on its stdout with one JSON line when ready (or the error that stopped it) and one
with its counters when it exits.
"""

from __future__ import annotations

import fcntl
import json
import os
import pickle
import select
import struct
import subprocess
import sys
import time
import weakref
from collections import deque
from pathlib import Path
from typing import Any

from qfc.config import ConfigError

INIT, STATE, TRUTH, MODE, LOOP, QUIT = b"I", b"S", b"T", b"M", b"L", b"Q"
LENGTH = struct.Struct("<I")  # bytes after the length field
ROW = struct.Struct("<IcddQB")  # length, kind, t, wall, seq, flags; then the float64 row
# Flags of a state row: which optional parts follow the main layout (qfc.ground.publisher).
HAS_FD, HAS_SUPERVISOR, HAS_FAST = 1, 2, 4
WORKER_MODULE = "qfc.ground.worker"
_WRITEV_MAX = 64  # buffers per writev (IOV_MAX is 1024 on Linux)
PIPE_SIZE = 1 << 20  # ask Linux for a 1 MiB pipe (about 2,000 state rows of one vehicle); best effort
_ROOT = str(Path(__file__).resolve().parents[2])  # the folder that holds the qfc package


def frame(kind: bytes, payload: bytes) -> bytes:
    """A frame of ``kind`` with a payload (INIT, MODE, LOOP: a pickle; QUIT: nothing)."""
    return LENGTH.pack(1 + len(payload)) + kind + payload


def pickled(kind: bytes, obj: Any) -> bytes:
    return frame(kind, pickle.dumps(obj, protocol=pickle.HIGHEST_PROTOCOL))


def row_frame(kind: bytes, t: float, wall: float, seq: int, flags: int, row: bytes) -> bytes:
    """A STATE or TRUTH frame: the header and the row's float64 bytes."""
    return ROW.pack(ROW.size - LENGTH.size + len(row), kind, t, wall, seq, flags) + row


class PublisherProcess:
    """Starts the worker with ``init`` (see qfc/ground/worker.py), waits until it is ready, then feeds it:
    ``put`` queues a frame, ``flush`` writes what is queued (one ``writev``: the tap calls it once per tick
    that handed something over, so a health tick's three frames cost one system call).

    Duck-types the parts of :class:`qfc.ground.queue.BackgroundQueue` the publishers use (``put``,
    ``counters``, ``close``, ``queued``, ``dropped``, ``handled``, ``sink_errors``) and of the zenoh sink
    (``published``). The worker's own counters (handled, published, sink_errors) reach the parent with its last
    report, at ``close``; while it runs they are in the ``loop`` key it publishes.
    """

    def __init__(self, init: dict[str, Any], maxlen: int = 4096, name: str = "qfc-telemetry",
                 start_timeout: float = 30.0):
        if maxlen < 1:
            raise ValueError("maxlen must be >= 1")
        self.name = name
        self.maxlen = maxlen
        self.queued = 0  # frames handed over by put()
        self.dropped = 0  # frames dropped: the oldest of a full queue, or every one after the worker died
        self.sent = 0  # frames written whole into the pipe
        self.handled = 0  # the worker's counters, from its last report
        self.published = 0
        self.sink_errors = 0
        self.returncode: int | None = None
        self._pending: deque[bytes] = deque()
        self._offset = 0  # bytes of _pending[0] already written
        self._broken = False
        self._reply = b""
        read_end, self._fd = os.pipe()
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(p for p in (_ROOT, env.get("PYTHONPATH")) if p)
        try:
            self.proc = subprocess.Popen(
                [sys.executable, "-m", WORKER_MODULE, f"--parent={os.getpid()}", f"--name={name}"],
                stdin=read_end, stdout=subprocess.PIPE, env=env, close_fds=True)
        except BaseException:
            os.close(self._fd)
            raise
        finally:
            os.close(read_end)
        assert self.proc.stdout is not None
        self._out = self.proc.stdout.fileno()
        self._finalizer = weakref.finalize(self, _reap, self.proc, self._fd)
        try:
            try:
                fcntl.fcntl(self._fd, getattr(fcntl, "F_SETPIPE_SZ", 1031), PIPE_SIZE)
            except OSError:
                pass  # the default 64 KiB pipe
            self._write_all(pickled(INIT, init), time.monotonic() + start_timeout)
            reply = self._read_reply(time.monotonic() + start_timeout)
            if reply is None or "ready" not in reply:
                why = (reply or {}).get("error") or f"exited ({self.proc.poll()}) before it was ready"
                if (reply or {}).get("config_error"):
                    raise ConfigError(why)
                raise RuntimeError(f"telemetry publisher process ({name}): {why}")
        except BaseException:
            self._kill()
            raise
        os.set_blocking(self._fd, False)

    @property
    def pid(self) -> int:
        return self.proc.pid

    # ------------------------------------------------------------------ loop thread
    def put(self, item: bytes) -> None:
        """Queue a frame (at most ``maxlen``: the oldest not yet begun is dropped and counted); ``flush`` sends."""
        self.queued += 1
        if self._broken:
            self.dropped += 1
            return
        pending = self._pending
        pending.append(item)
        if len(pending) > self.maxlen:
            # the oldest frame not yet begun (a frame half in the pipe must be finished)
            del pending[1 if self._offset else 0]
            self.dropped += 1

    @property
    def pending(self) -> int:
        return len(self._pending)

    def flush(self) -> None:
        """Never blocks: one ``writev`` of what is queued, as much as the pipe takes now; the rest stays queued."""
        pending = self._pending
        while pending:
            bufs = [memoryview(pending[0])[self._offset:] if self._offset else pending[0]]
            bufs.extend(pending[i] for i in range(1, min(len(pending), _WRITEV_MAX)))
            try:
                n = os.writev(self._fd, bufs)
            except BlockingIOError:
                return
            except OSError as exc:  # the worker is gone (EPIPE)
                self._lost(exc)
                return
            n += self._offset
            while pending and n >= len(pending[0]):
                n -= len(pending.popleft())
                self.sent += 1
            self._offset = n
            if n or len(bufs) < _WRITEV_MAX:
                return  # the pipe is full (a partial write), or everything went

    def _lost(self, exc: OSError) -> None:
        self._broken = True
        self.dropped += len(self._pending)
        self._pending.clear()
        self._offset = 0
        print(f"[telemetry] {self.name}: the publisher process is gone ({exc.strerror or exc!r}, exit status "
              f"{self.proc.poll()}); telemetry stops, the loop goes on", file=sys.stderr, flush=True)

    def __len__(self) -> int:
        return len(self._pending)

    def counters(self) -> dict[str, int]:
        return {"queued": self.queued, "dropped": self.dropped, "handled": self.handled,
                "pending": len(self._pending), "sink_errors": self.sink_errors}

    # ------------------------------------------------------------------ start and stop
    def _write_all(self, data: bytes, deadline: float) -> bool:
        view = memoryview(data)
        while view:
            if not select.select([], [self._fd], [], max(deadline - time.monotonic(), 0.0))[1]:
                return False
            try:
                n = os.write(self._fd, view)
            except BlockingIOError:
                continue
            view = view[n:]
        return True

    def _read_reply(self, deadline: float) -> dict[str, Any] | None:
        """The worker's next JSON line on its stdout, or None at EOF or the deadline."""
        while b"\n" not in self._reply:
            left = deadline - time.monotonic()
            if left <= 0 or not select.select([self._out], [], [], left)[0]:
                return None
            chunk = os.read(self._out, 65536)
            if not chunk:
                return None
            self._reply += chunk
        line, self._reply = self._reply.split(b"\n", 1)
        try:
            return json.loads(line)
        except ValueError:
            return None

    def close(self, timeout: float = 5.0) -> None:
        """Send what is queued and QUIT, close the pipe, take the worker's counters, wait for it to exit."""
        if not self._finalizer.alive:
            return
        deadline = time.monotonic() + timeout
        try:
            if not self._broken:  # (the pipe stays non-blocking: a stuck worker costs at most ``timeout``)
                while self._pending:
                    start, self._offset = self._offset, 0
                    if not self._write_all(self._pending[0][start:], deadline):
                        break
                    self._pending.popleft()
                    self.sent += 1
                else:
                    self._write_all(frame(QUIT, b""), deadline)
        except OSError:
            pass  # the worker is gone: nothing more to send
        self._finalizer.detach()
        os.close(self._fd)
        while (reply := self._read_reply(deadline)) is not None:
            final = reply.get("final")
            if final:
                self.handled = int(final.get("handled", 0))
                self.published = int(final.get("published", 0))
                self.sink_errors = int(final.get("sink_errors", 0))
        try:
            self.returncode = self.proc.wait(max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            print(f"[telemetry] {self.name}: the publisher process did not exit in {timeout:g} s; killed",
                  file=sys.stderr, flush=True)
            self._kill()
        finally:
            if self.proc.stdout is not None:
                self.proc.stdout.close()

    def _kill(self) -> None:
        if self._finalizer.alive:
            self._finalizer()
        else:
            _reap(self.proc, None)
        self.returncode = self.proc.returncode


def _reap(proc: subprocess.Popen, fd: int | None) -> None:
    """Close the pipe (the worker sees EOF), give it a moment, then kill and reap it."""
    if fd is not None:
        try:
            os.close(fd)
        except OSError:
            pass
    try:
        proc.wait(1.0)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
    if proc.stdout is not None:
        proc.stdout.close()
