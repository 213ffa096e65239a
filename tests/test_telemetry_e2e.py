"""Acceptance: plant + companion + a monitor-side subscriber in separate processes (this test is the
subscriber). Every key arrives at its rate within 10 %, numbered without gaps, as JSON; the status queryable
answers; the liveliness token goes away within 1 s of killing the companion (SIGKILL)."""

from __future__ import annotations

import re
import signal
import threading
import time
from collections import defaultdict

import numpy as np
import pytest

from qfc.ground.link import GroundLink
from qfc.ground.session import SessionSettings
from qfc.procs import Child
from tests.ground_support import tcp_endpoint, wait_until

FLIGHT_S = 7.0
RATES = {"state": 100.0, "reference": 100.0, "estimate": 100.0, "thrust": 100.0, "truth": 100.0, "mode": 10.0,
         "loop": 10.0}  # /residuals and /fd (with a diagnoser): tests/test_telemetry_publisher.py


@pytest.fixture
def subscriber():
    """The ground side listens; the plant and the companion connect to it (so nothing is missed at start)."""
    endpoint = tcp_endpoint()
    samples: dict[str, list] = defaultdict(list)
    alive: list[tuple[str, bool, float]] = []
    lock = threading.Lock()

    def on_sample(name, data, wall):
        with lock:
            samples[name].append((wall, data))

    link = GroundLink(SessionSettings("peer", [endpoint], []), "qtest", on_sample,
                      lambda name, ok, wall: alive.append((name, ok, wall)), include_raw=True)
    try:
        yield endpoint, samples, alive, link
    finally:
        link.close()


def test_every_key_at_its_rate_and_liveliness(children, plant, subscriber):
    endpoint, samples, alive, link = subscriber
    zenoh_args = ["--telemetry", "--vehicle", "qtest", "--zenoh-connect", endpoint]
    _, port = plant("--scenario", "helix47_gusts", "--realtime", "--duration", str(FLIGHT_S), *zenoh_args)
    fly = Child(["fly", "--scenario", "helix47_gusts", "--config", "baseline",
                 "--realtime", "--duration", str(FLIGHT_S),
                 "--plant", f"127.0.0.1:{port}", *zenoh_args, "--zenoh-listen", "tcp/127.0.0.1:0"], echo=False)
    children.append(fly)
    fly.wait_for(re.compile(r"telemetry on zenoh"), 30)
    assert wait_until(lambda: ("alive", True) in [(n, a) for n, a, _ in alive], 10), alive
    assert wait_until(lambda: len(samples["state"]) >= 100 * (FLIGHT_S - 2.5), FLIGHT_S + 10), \
        {k: len(v) for k, v in samples.items()}

    status = link.query_status(timeout=2.0)
    assert status is not None and status["vehicles"] == ["qtest"]
    assert "diagnoser" not in status["modules"] and status["mode"]["mode"] == "nominal"
    assert set(status["keys"]) == {"state", "reference", "estimate", "thrust", "mode", "loop"}
    assert status["config"]["observer"]["type"] == "ftsmo"

    killed = time.time()
    fly.proc.send_signal(signal.SIGKILL)
    assert wait_until(lambda: ("alive", False) in [(n, a) for n, a, _ in alive], 3.0), alive
    lost = next(w for n, a, w in alive if n == "alive" and not a)
    assert lost - killed < 1.0, f"liveliness token went away {lost - killed:.3f} s after the kill"

    got = {k: list(v) for k, v in samples.items()}
    assert set(RATES) <= set(got), f"keys missing: {set(RATES) - set(got)}"
    for name, rate in RATES.items():
        rows = [(w, d) for w, d in got[name] if w <= killed]
        assert rows[0][1]["_encoding"].startswith("application/json"), rows[0][1]["_encoding"]
        walls = [w for w, _ in rows]
        sims = [d["t"] for _, d in rows]
        seqs = [d["seq"] for _, d in rows]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs))), f"{name}: sequence gaps"
        assert all(d["vehicle"] == "qtest" for _, d in rows)
        sim_rate = (len(rows) - 1) / (sims[-1] - sims[0])
        # Real time: arrival (wall) time against the sample's sim time has slope 1. A least-squares slope, not the
        # first and last arrivals: those two alone read a publisher starved for a moment at either end (it runs
        # in the normal scheduling class) as a rate off by 15 %, while the samples were published on time.
        wall_per_sim = float(np.polyfit(sims, walls, 1)[0])
        # mode is published at the health rate and once more on each change
        assert abs(sim_rate - rate) <= 0.1 * rate, f"{name}: {sim_rate:.1f} Hz of sim time, want {rate:g}"
        assert abs(wall_per_sim - 1.0) <= 0.1, f"{name}: {wall_per_sim:.3f} s of wall time per s of sim time"
    # the fields the README documents are there
    state = got["state"][-1][1]
    assert len(state["position"]) == 3 and len(state["attitude"]) == 3
    assert "fd" not in got and "residuals" not in got  # no diagnoser in this flight
    assert got["mode"][-1][1]["diagnoser"] is None
    assert got["loop"][-1][1]["telemetry"]["dropped"] == 0


def test_diagnoser_keys_from_a_flight_with_the_fault_diagnoser(children, plant, subscriber):
    """fd_nominal flies the baseline with the reduced FT-SMO diagnoser: /residuals and /fd come with every
    state sample (lockstep, so all of them), with the thresholds D (40). (3 s is before the diagnoser's
    start time: the alarm path itself is tested in test_telemetry_publisher.py and test_gcs.py.)"""
    endpoint, samples, alive, link = subscriber
    zenoh_args = ["--telemetry", "--vehicle", "qtest", "--zenoh-connect", endpoint]
    _, port = plant("--scenario", "fd_nominal", "--duration", "3", *zenoh_args)
    fly = Child(["fly", "--scenario", "fd_nominal", "--duration", "3", "--plant", f"127.0.0.1:{port}", *zenoh_args,
                 "--zenoh-listen", "tcp/127.0.0.1:0"], echo=False)
    children.append(fly)
    assert fly.wait(60) == 0, fly.output
    assert wait_until(lambda: len(samples["fd"]) >= 300 and len(samples["residuals"]) >= 300, 5), \
        {k: len(v) for k, v in samples.items()}
    for name in ("state", "residuals", "fd"):
        assert [d["seq"] for _, d in samples[name]] == list(range(300)), name
    res = [d for _, d in samples["residuals"]]
    assert all(len(d["thresholds"]) == 4 and min(d["thresholds"]) > 0 for d in res)
    assert all(isinstance(d["detected"], bool) and len(d["alarms"]) == 4 for _, d in samples["fd"])
    assert any(r != 0.0 for d in res for r in d["residuals"])  # real residuals, not a zero placeholder
    assert samples["mode"][-1][1]["diagnoser"] == "reduced_ftsmo"
