"""Helpers of the ground-station tests: free loopback ports, waiting for a condition."""

from __future__ import annotations

import socket
import time
from collections.abc import Callable


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port of 127.0.0.1 that the kernel just handed out (port 0) and we released."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def tcp_endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


def wait_until(condition: Callable[[], object], timeout: float, poll: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(poll)
    return bool(condition())
