"""The publisher's own process (``[telemetry] publisher = "process"``, qfc/ground/process.py and worker.py):
the same samples as the thread's at a real zenoh subscriber, the status queryable and the liveliness token
answered by the worker, drops counted and nothing waited for when the worker falls behind, and no worker left
behind: after close(), after a failed start, and after its parent (a real ``qfc fly``) is killed with SIGKILL.

Zenoh: peers on explicit 127.0.0.1 endpoints, multicast scouting off (qfc.ground.session); every session and
process a test starts is closed or stopped, also when it fails.
"""

from __future__ import annotations

import copy
import dataclasses
import os
import re
import signal
import threading
import time
from collections import defaultdict
from collections.abc import Iterator

import numpy as np
import pytest

from qfc.config import ConfigError
from qfc.ground import keys
from qfc.ground.link import GroundLink
from qfc.ground.publisher import CompanionTelemetry, PlantTelemetry
from qfc.ground.session import SessionSettings, TelemetryConfig
from qfc.procs import Child
from qfc.sim import simulate
from sitl.plant import Plant, plant_config
from tests.ground_support import tcp_endpoint, wait_until
from tests.support import alive, pids_with_argument

STATE_KEYS = ("state", "reference", "estimate", "thrust", "residuals", "fd", "supervisor")


def _cfg(vehicle: str, publisher: str, **overrides) -> TelemetryConfig:
    return dataclasses.replace(TelemetryConfig.load(), vehicle=vehicle, publisher=publisher, **overrides)


@pytest.fixture(scope="module")
def flight() -> tuple[list, object]:
    """0.4 s of the default companion (diagnosers and supervisor: every optional part of a state row), each
    tick's record as it was then; some with a part missing, so that every row layout is sent."""
    records: list = []
    _, stack = simulate("helix47_gusts", duration=0.4, companion="default",
                        on_tick=lambda rec, plant: records.append(copy.deepcopy(rec)))
    for k, rec in enumerate(records):
        if k % 50 in (5, 6, 7, 8, 9):
            records[k] = dataclasses.replace(rec, fault_estimate=None)  # supervisor without the fast estimate
        elif k % 50 in (10, 11, 12, 13, 14):
            records[k] = dataclasses.replace(rec, diagnosis=None)
    return records, stack


@pytest.fixture
def ground() -> Iterator[tuple[str, dict[str, list], list, GroundLink]]:
    """A subscriber listening on a free loopback port: (endpoint, samples by key name, liveliness, link)."""
    endpoint = tcp_endpoint()
    samples: dict[str, list] = defaultdict(list)
    tokens: list[tuple[str, bool]] = []
    lock = threading.Lock()

    def on_sample(name, data, wall):
        with lock:
            samples[name].append(data)

    link = GroundLink(SessionSettings("peer", [endpoint], []), "proc", on_sample,
                      lambda name, ok, wall: tokens.append((name, ok)))
    try:
        yield endpoint, samples, tokens, link
    finally:
        link.close()


def _status(link: GroundLink, timeout: float) -> dict | None:
    """The status queryable's answer, asked until one comes (a new peer's queryable takes a moment to reach us)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        status = link.query_status(timeout=1.0)
        if status is not None:
            return status
        time.sleep(0.1)
    return None


def _publish(tele, records) -> None:
    try:
        for rec in records:
            tele(rec)
    finally:
        tele.close()


def test_the_process_puts_the_samples_the_thread_puts(flight, ground):
    records, stack = flight
    endpoint, samples, tokens, link = ground
    got: dict[str, dict[str, list]] = {}
    for publisher in ("process", "thread"):
        tele = CompanionTelemetry(stack, _cfg("proc", publisher), SessionSettings("peer", [], [endpoint]))
        try:
            assert (tele.worker is not None) == (publisher == "process")
            assert wait_until(lambda: ("alive", True) in tokens, 10), tokens
            if publisher == "process":
                status = _status(link, 10.0)  # answered by the worker
                assert status is not None and status["vehicles"] == ["proc"]
                assert status["mode"]["mode"] == "disarmed"
                assert status["modules"]["diagnoser"] == "reduced_ftsmo"
                assert set(status["keys"]) == {*keys.COMPANION_KEYS, *keys.DIAGNOSER_KEYS, *keys.SUPERVISOR_KEYS}
        finally:
            _publish(tele, records)
        assert wait_until(lambda: len(samples["state"]) >= 40 and len(samples["loop"]) >= 4, 10), \
            {k: len(v) for k, v in samples.items()}
        time.sleep(0.3)
        got[publisher] = {k: [{f: x for f, x in d.items() if f != "wall"} for d in v] for k, v in samples.items()}
        samples.clear()
        assert "published=0" not in tele.summary() and "dropped=0" in tele.summary(), tele.summary()
        assert wait_until(lambda: ("alive", False) in tokens, 5), tokens  # the token goes with the session
        tokens.clear()
    proc, thread = got["process"], got["thread"]
    for name in (*STATE_KEYS, "mode"):
        assert len(proc[name]) == len(thread[name]) > 0, name
        assert proc[name] == thread[name], name
    # and they are the ticks' values, as the thread's tests check them
    by_t = {round(r.measurement.t, 6): r for r in records}
    for s in proc["estimate"][::7]:
        rec = by_t[round(s["t"], 6)]
        assert s["velocity"] == rec.estimate.xi2[0].tolist() and s["d_eta"] == rec.estimate.eta3[0].tolist()
    for s in proc["thrust"]:
        assert isinstance(s["saturated"], bool) and s["t_max"] == float(stack.p.T_max)
    sup = proc["supervisor"]
    assert any(s["fast_loe"] is None for s in sup) and any(s["fast_loe"] is not None for s in sup)
    assert all(isinstance(s["mode"], str) and isinstance(s["failed_rotor"], int) for s in sup)
    assert [d["seq"] for d in proc["fd"]] != [d["seq"] for d in proc["state"]]  # some ticks had no diagnosis
    loop = proc["loop"][-1]
    assert set(loop) == set(keys.schema("loop")["properties"]) - {"wall"}
    assert loop["telemetry"]["dropped"] == 0 and loop["telemetry"]["sink_errors"] == 0


def test_two_vehicles_through_the_process(ground):
    """A batch stack (N = 2): the process's field-major row gives each vehicle its own values, as the thread."""
    from qfc.studies.batch import fly_batch

    endpoint, samples, _, _ = ground  # vehicle "proc"
    endpoint2 = tcp_endpoint()
    other: dict[str, list] = defaultdict(list)
    link2 = GroundLink(SessionSettings("peer", [endpoint2], []), "proc2",
                       lambda name, data, wall: other[name].append(data))
    records: list = []
    try:
        batch = fly_batch("helix47_gusts", [1, 2], duration=0.1, companion="default",
                          on_tick=lambda rec, plant: records.append(copy.deepcopy(rec)))
        got = {}
        for publisher in ("process", "thread"):
            tele = CompanionTelemetry(batch.stack, _cfg("proc", publisher),
                                      SessionSettings("peer", [], [endpoint, endpoint2]), vehicles=["proc", "proc2"])
            time.sleep(0.5)  # both subscribers connected
            _publish(tele, records)
            assert wait_until(lambda: len(samples["state"]) >= 10 and len(other["state"]) >= 10, 10), \
                (len(samples["state"]), len(other["state"]))
            time.sleep(0.3)
            got[publisher] = [{k: [{f: x for f, x in d.items() if f != "wall"} for d in v]
                               for k, v in side.items() if k in STATE_KEYS} for side in (samples, other)]
            samples.clear()
            other.clear()
    finally:
        link2.close()
    assert got["process"] == got["thread"]
    first, second = got["process"]
    by_t = {round(r.measurement.t, 6): r for r in records}
    for a, b in zip(first["estimate"], second["estimate"], strict=True):
        rec = by_t[round(a["t"], 6)]
        assert a["position"] == rec.estimate.xi1[0].tolist() and b["position"] == rec.estimate.xi1[1].tolist()
        assert a["position"] != b["position"]


def test_plant_truth_through_the_process(ground):
    endpoint, samples, tokens, _ = ground
    cfg = plant_config("realistic", {"plant": {"duration": 0.2, "seed": 3}})
    got = {}
    for publisher in ("process", "thread"):
        plant = Plant(cfg)
        tele = PlantTelemetry(_cfg("proc", publisher), SessionSettings("peer", [], [endpoint]))
        try:
            assert wait_until(lambda: ("plant/alive", True) in tokens, 10), tokens
            for _ in range(int(round(0.2 / cfg.step))):
                plant.step(np.full((1, 4), 4.4))
                tele.after_step(plant)
        finally:
            tele.close()
        assert wait_until(lambda: len(samples["truth"]) >= 21, 10), len(samples["truth"])
        time.sleep(0.2)
        got[publisher] = [{f: x for f, x in d.items() if f != "wall"} for d in samples.pop("truth")]
        assert "dropped=0" in tele.summary() and "published=21" in tele.summary(), tele.summary()
    assert got["process"] == got["thread"] and len(got["process"]) == 21
    assert set(got["process"][0]) == set(keys.schema("truth")["properties"]) - {"wall"}


def test_the_worker_is_gone_after_close(flight):
    records, stack = flight
    tele = CompanionTelemetry(stack, _cfg("proc", "process"), SessionSettings("peer", ["tcp/127.0.0.1:0"], []))
    pid = tele.worker.pid
    try:
        assert alive(pid) and pids_with_argument(f"--parent={os.getpid()} ") == [pid]
        for rec in records[:50]:
            tele(rec)
    finally:
        tele.close()
    assert tele.worker.returncode == 0 and not alive(pid)
    assert "published=" in tele.summary() and "published=0" not in tele.summary()
    tele.close()  # twice is harmless


def test_a_stalled_worker_costs_the_loop_nothing_and_drops_are_counted(flight):
    """SIGSTOP the worker: the pipe fills, then the bounded queue; every hand-off still returns at once, the
    oldest frames are dropped and counted; SIGCONT: what is left is published, the counters add up."""
    records, stack = flight
    tele = CompanionTelemetry(stack, _cfg("proc", "process", queue_length=8),
                              SessionSettings("peer", ["tcp/127.0.0.1:0"], []))
    worker = tele.worker
    rec = copy.deepcopy(records[-1])
    slowest = 0.0
    os.kill(worker.pid, signal.SIGSTOP)
    try:
        for k in range(4000):  # 4000 state ticks: more than a 1 MiB pipe holds
            rec.measurement.t = 10.0 + k * 0.01
            t0 = time.perf_counter()
            tele(rec)
            slowest = max(slowest, time.perf_counter() - t0)
        counters = worker.counters()
        assert counters["dropped"] > 0 and counters["pending"] <= 8, counters
    finally:
        os.kill(worker.pid, signal.SIGCONT)
        tele.close()
    assert slowest < 0.05, slowest  # never waited for the worker (a scheduling hiccup at most)
    q = worker.counters()
    assert q["queued"] == worker.sent + q["dropped"], (q, worker.sent)
    assert q["handled"] == q["queued"] - q["dropped"] and q["sink_errors"] == 0, q
    assert f"dropped={q['dropped']}" in tele.summary()


def test_close_kills_a_worker_that_does_not_exit(flight, capsys):
    """A worker that cannot answer (SIGSTOP): close() gives up after its timeout, kills it and returns."""
    records, stack = flight
    tele = CompanionTelemetry(stack, _cfg("proc", "process"), SessionSettings("peer", ["tcp/127.0.0.1:0"], []))
    pid = tele.worker.pid
    try:
        for rec in records[:20]:
            tele(rec)
        os.kill(pid, signal.SIGSTOP)
        t0 = time.monotonic()
        tele.worker.close(timeout=1.0)
        took = time.monotonic() - t0
    finally:
        if alive(pid):
            os.kill(pid, signal.SIGKILL)
        tele.close()
    assert took < 4.0, took
    assert tele.worker.returncode == -signal.SIGKILL and not alive(pid)
    assert "did not exit" in capsys.readouterr().err


def test_a_session_error_is_a_config_error_and_leaves_no_worker(flight):
    """The listen endpoint taken: the worker's session fails; the parent raises the one-line ConfigError the
    thread's session would (the CLI's exit 2) and the worker is gone."""
    from qfc.ground.session import open_session

    _, stack = flight
    endpoint = tcp_endpoint()
    holder = open_session(SessionSettings("peer", [endpoint], []))
    try:
        before = set(pids_with_argument(f"--parent={os.getpid()} "))
        with pytest.raises(ConfigError) as err:
            CompanionTelemetry(stack, _cfg("proc", "process"), SessionSettings("peer", [endpoint], []))
        assert endpoint in str(err.value) and "zenoh" in str(err.value) and "\n" not in str(err.value)
        assert wait_until(lambda: set(pids_with_argument(f"--parent={os.getpid()} ")) <= before, 5)
    finally:
        holder.close()


def test_a_worker_that_dies_stops_the_telemetry_not_the_loop(flight, capsys):
    records, stack = flight
    tele = CompanionTelemetry(stack, _cfg("proc", "process"), SessionSettings("peer", ["tcp/127.0.0.1:0"], []))
    try:
        os.kill(tele.worker.pid, signal.SIGKILL)
        tele.worker.proc.wait(5)
        for rec in records:
            tele(rec)  # never raises
    finally:
        tele.close()
    q = tele.queue.counters()
    assert q["dropped"] == q["queued"] > 0, q  # every frame after the worker died
    assert "publisher process is gone" in capsys.readouterr().err


def test_bad_publisher_in_the_config_names_the_key():
    with pytest.raises(ConfigError, match="publisher"):
        TelemetryConfig.from_table({"telemetry": {"publisher": "fork"}}, "t.toml")
    assert TelemetryConfig.from_table({}, "t.toml").publisher == "process"
    assert TelemetryConfig.from_table({"telemetry": {"publisher": "thread"}}, "t.toml").publisher == "thread"


def test_the_worker_exits_when_its_companion_is_killed(children, plant, ground):
    """A real ``qfc fly --telemetry`` (the default publisher: a process) in flight, then SIGKILL: its worker
    (found by its ``--parent=PID`` argument) closes its session and exits within a few seconds, and the
    companion's liveliness token goes away with it."""
    endpoint, samples, tokens, _ = ground
    zenoh_args = ["--telemetry", "--vehicle", "proc", "--zenoh-connect", endpoint]
    _, port = plant("--scenario", "hover", "--realtime", "--duration", "30", *zenoh_args)
    fly = Child(["fly", "--scenario", "hover", "--config", "baseline", "--realtime", "--duration", "30",
                 "--plant", f"127.0.0.1:{port}", *zenoh_args, "--zenoh-listen", "tcp/127.0.0.1:0"], echo=False)
    children.append(fly)
    fly.wait_for(re.compile(r"telemetry on zenoh"), 30)
    workers = pids_with_argument(f"--parent={fly.proc.pid} ")
    try:
        assert len(workers) == 1, workers
        assert wait_until(lambda: len(samples["state"]) >= 50, 15), {k: len(v) for k, v in samples.items()}
        assert ("alive", True) in tokens
        fly.proc.send_signal(signal.SIGKILL)
        fly.wait(10)
        assert wait_until(lambda: not alive(workers[0]), 5.0), "the worker outlived its companion"
        assert wait_until(lambda: ("alive", False) in tokens, 3.0), tokens
    finally:
        for pid in workers:
            if alive(pid):
                os.kill(pid, signal.SIGKILL)


@pytest.mark.parametrize("added", [0, 5, 200, 201, 1234])
def test_the_recent_latencies_reach_the_worker_in_order(added):
    """The loop thread sends LatencyRecord's ring as it lies (cheap); the worker orders it as recent() does."""
    from qfc.ground.publisher import in_order, recent_latencies
    from qfc.timing import LatencyRecord

    record = LatencyRecord()
    for i in range(added):
        record.add(i * 1e-6)
    assert np.array_equal(in_order(*recent_latencies(record)), record.recent())
