"""`qfc monitor` as a person sees it: run in tmux against a real-time flight, read the screen with
capture-pane, then kill the companion and watch the screen say VEHICLE LOST."""

from __future__ import annotations

import os
import re
import shlex
import shutil
import signal
import subprocess
import sys

import pytest

from qfc.procs import Child
from tests.ground_support import tcp_endpoint, wait_until

pytestmark = pytest.mark.skipif(shutil.which("tmux") is None, reason="tmux is not installed (apt-get install tmux)")


@pytest.fixture
def tmux():
    """A private tmux server (its own socket), killed at teardown."""
    sock = f"qfc-test-{os.getpid()}"

    def run(*args: str) -> str:
        return subprocess.run(["tmux", "-L", sock, *args], capture_output=True, text=True, timeout=10).stdout

    yield run
    subprocess.run(["tmux", "-L", sock, "kill-server"], capture_output=True, timeout=10)


def test_monitor_shows_the_fields_and_vehicle_lost(children, plant, tmux):
    endpoint = tcp_endpoint()
    zenoh_args = ["--telemetry", "--vehicle", "scr", "--zenoh-connect", endpoint]
    _, port = plant("--scenario", "helix47_gusts", "--realtime", "--duration", "20", *zenoh_args)
    monitor = " ".join(shlex.quote(a) for a in [sys.executable, "-m", "qfc", "monitor", "--vehicle", "scr",
                                                 "--zenoh-listen", endpoint, "--refresh", "5"])
    # COLUMNS/LINES from pytest's environment would override the pane's size
    tmux("new-session", "-d", "-s", "mon", "-x", "160", "-y", "48",
         f"cd {shlex.quote(os.getcwd())} && env -u COLUMNS -u LINES {monitor}")
    fly = Child(["fly", "--scenario", "helix47_gusts", "--config", "baseline",
                 "--realtime", "--duration", "20", "--plant",
                 f"127.0.0.1:{port}", *zenoh_args, "--zenoh-listen", "tcp/127.0.0.1:0"], echo=False)
    children.append(fly)

    def screen() -> str:
        return tmux("capture-pane", "-p", "-t", "mon")

    def state_rate(text: str) -> float:
        m = re.search(r"│ state\s+│ (\d+)\s+│", text)
        return float(m.group(1)) if m else 0.0

    # the state rate is measured over 2 s: wait until it has had time to fill
    assert wait_until(lambda: "LINK ALIVE" in screen() and state_rate(screen()) >= 90, 25), screen()
    text = screen()
    for field in ("Position (m)", "Attitude", "Thrust (T / T_max)", "T1", "T2", "T3", "T4", "Fault diagnosis",
                  "no diagnoser", "mode nominal", "reason: armed", "latency us", "missed deadlines", "plant alive",
                  "reference", "truth"):
        assert field in text, f"{field!r} not on the screen:\n{text}"
    assert re.search(r"│ z\s+│ \+0\.\d{3}", text), text  # flying: z measured is a number
    assert re.search(r"median \d+", text), text  # loop latency is a number
    assert 90 <= state_rate(text) <= 110, text

    fly.proc.send_signal(signal.SIGKILL)
    assert wait_until(lambda: "VEHICLE LOST" in screen(), 3), screen()
