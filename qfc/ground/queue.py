"""A bounded drop-oldest queue drained by a background thread: the loop hands items over and returns.

``put`` is the only call the control loop makes: a lock-protected append (the lock is only ever held for an
append or a swap, never while the sink runs). When the queue is full the oldest item is dropped and counted.
The worker wakes every ``poll_s`` seconds (and calls ``on_wake``), takes everything queued and hands it to
``sink`` as one batch; an exception in the sink is counted and printed once, never raised into the loop.

With ``threaded=False`` there is no worker: the owner calls :meth:`service` (one wake-up's work) where it has
time, e.g. the control loop in the slack after a tick's answer (qfc.ground.gcs: no second thread then competes with the
loop for the interpreter's lock).
"""

from __future__ import annotations

import sys
import threading
from collections import deque
from collections.abc import Callable
from typing import Any


class BackgroundQueue:
    def __init__(self, sink: Callable[[list[Any]], None], maxlen: int = 4096, poll_s: float = 0.002,
                 name: str = "qfc-telemetry", on_wake: Callable[[], None] | None = None, threaded: bool = True):
        if maxlen < 1:
            raise ValueError("maxlen must be >= 1")
        self.sink = sink
        self.on_wake = on_wake  # called on the worker thread at every wake-up, items or not (timers, polling)
        self.maxlen = maxlen
        self.poll_s = poll_s
        self._items: deque[Any] = deque()
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self.queued = 0  # items handed over by put()
        self.dropped = 0  # oldest items pushed out of a full queue
        self.handled = 0  # items given to the sink
        self.sink_errors = 0
        self.name = name
        self._thread: threading.Thread | None = None
        if threaded:
            self._thread = threading.Thread(target=self._run, name=name, daemon=True)
            self._thread.start()

    def put(self, item: Any) -> None:
        """Never blocks (beyond a short uncontended lock): drops the oldest item when full."""
        with self._lock:
            if len(self._items) >= self.maxlen:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.queued += 1

    def __len__(self) -> int:
        return len(self._items)

    def _take(self) -> list[Any]:
        with self._lock:
            if not self._items:
                return []
            batch = list(self._items)
            self._items.clear()
        return batch

    def _deliver(self, batch: list[Any]) -> None:
        try:
            self.sink(batch)
        except Exception as exc:  # the loop must never see a telemetry failure
            self.sink_errors += 1
            if self.sink_errors == 1:
                print(f"[telemetry] {self.name}: sink failed: {exc!r}", file=sys.stderr, flush=True)
        self.handled += len(batch)

    def service(self) -> bool:
        """One wake-up: hand everything queued to the sink, then call ``on_wake``; True if there was a batch."""
        batch = self._take()
        if batch:
            self._deliver(batch)
        if self.on_wake is not None:
            try:
                self.on_wake()
            except Exception as exc:
                self.sink_errors += 1
                if self.sink_errors == 1:
                    print(f"[telemetry] {self.name}: {exc!r}", file=sys.stderr, flush=True)
        return bool(batch)

    def _run(self) -> None:
        while not self._stop.is_set():
            if not self.service():
                self._stop.wait(self.poll_s)

    def close(self, timeout: float = 2.0) -> None:
        """Stop the worker after it has delivered what is queued."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout)
        batch = self._take()
        if batch:
            self._deliver(batch)

    def counters(self) -> dict[str, int]:
        return {"queued": self.queued, "dropped": self.dropped, "handled": self.handled,
                "pending": len(self._items), "sink_errors": self.sink_errors}
