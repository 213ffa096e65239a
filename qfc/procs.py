"""Child processes of ``qfc demo``, the benchmarks and the tests: plant and companion on loopback.

Every child is stopped on the way out (SIGTERM, then SIGKILL), also on Ctrl-C and on errors.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

LISTEN_RE = re.compile(r"listening on ([0-9.]+):(\d+)")


class Child:
    """A ``python -m qfc VERB ...`` process whose output is copied to ours (with a prefix) and kept."""

    def __init__(self, args: Sequence[str], prefix: str = "", echo: bool = True):
        self.args = [sys.executable, "-m", "qfc", *map(str, args)]
        self.proc = subprocess.Popen(self.args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                     bufsize=1)
        self.lines: list[str] = []
        self.cpu_seconds: float | None = None  # user + system time, once reaped by wait()
        self.prefix = prefix
        self.echo = echo
        self._seen = threading.Condition()
        self._reader = threading.Thread(target=self._pump, daemon=True)
        self._reader.start()

    def _pump(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._seen:
                self.lines.append(line.rstrip("\n"))
                self._seen.notify_all()
            if self.echo:
                print(f"{self.prefix}{line}", end="", flush=True)

    def wait_for(self, pattern: re.Pattern[str], timeout: float) -> re.Match[str]:
        deadline = time.monotonic() + timeout
        checked = 0
        with self._seen:
            while True:
                for line in self.lines[checked:]:
                    m = pattern.search(line)
                    if m:
                        return m
                checked = len(self.lines)
                if self.proc.poll() is not None and not self._reader.is_alive():
                    raise RuntimeError(f"{' '.join(self.args[2:4])} exited ({self.proc.returncode}) before "
                                       f"printing {pattern.pattern!r}:\n" + "\n".join(self.lines[-20:]))
                left = deadline - time.monotonic()
                if left <= 0:
                    raise TimeoutError(f"no {pattern.pattern!r} from {' '.join(self.args[2:4])} in {timeout} s")
                self._seen.wait(min(left, 0.2))

    def wait(self, timeout: float | None = None) -> int:
        """Reap the child (also its CPU seconds, ``cpu_seconds``); raises TimeoutExpired like Popen.wait."""
        if self.proc.returncode is None:
            deadline = None if timeout is None else time.monotonic() + timeout
            while True:
                pid, status, usage = os.wait4(self.proc.pid, 0 if deadline is None else os.WNOHANG)
                if pid == self.proc.pid:
                    self.proc.returncode = os.waitstatus_to_exitcode(status)
                    self.cpu_seconds = usage.ru_utime + usage.ru_stime
                    break
                if time.monotonic() > deadline:
                    raise subprocess.TimeoutExpired(self.args, timeout)
                time.sleep(0.01)
        self._reader.join(2.0)
        return self.proc.returncode

    def stop(self, grace: float = 3.0) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(grace)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        self._reader.join(2.0)

    @property
    def output(self) -> str:
        return "\n".join(self.lines)


def start_plant(args: Sequence[str], echo: bool = True, timeout: float = 30.0) -> tuple[Child, int]:
    """``qfc sitl ARGS --port 0``; returns the child and the port it bound."""
    plant = Child(["sitl", *args, "--port", "0"], "[plant] " if echo else "", echo)
    try:
        port = int(plant.wait_for(LISTEN_RE, timeout).group(2))
    except BaseException:
        plant.stop()
        raise
    return plant, port


def fly_pair(plant_args: Sequence[str], fly_args: Sequence[str], log: Path, echo: bool = True,
             timeout: float = 600.0) -> tuple[Child, Child, float]:
    """Run plant and companion to the end; returns both children and the wall time of the flight."""
    plant, port = start_plant([*plant_args, "--log", str(log)], echo)
    fly = None
    try:
        start = time.perf_counter()
        fly = Child(["fly", *fly_args, "--plant", f"127.0.0.1:{port}"], "[fly]   " if echo else "", echo)
        plant.wait(timeout)
        fly.wait(30.0)
        return plant, fly, time.perf_counter() - start
    finally:
        for child in (fly, plant):
            if child is not None:
                child.stop()
