"""The loop's telemetry publisher without the network: the bounded drop-oldest queue, sim-time decimation,
what each key carries (against the schema and the tick it came from), the diagnoser's keys, the plant's truth,
and config errors."""

from __future__ import annotations

import copy
import dataclasses
import threading

import numpy as np
import pytest

from qfc.cli import main
from qfc.config import ConfigError
from qfc.ground import keys
from qfc.ground.publisher import CompanionTelemetry, PlantTelemetry
from qfc.ground.queue import BackgroundQueue
from qfc.ground.session import SessionSettings, TelemetryConfig
from qfc.messages import Diagnosis
from qfc.sim import simulate
from sitl.plant import Plant, plant_config


class FakeSink:
    """Stands in for ZenohSink: keeps what would have been put."""

    def __init__(self) -> None:
        self.samples: dict[str, list[dict]] = {}
        self.tokens: list[str] = []
        self.queryables: dict[str, object] = {}
        self.published = 0
        self.closed = False

    def declare_alive(self, key_expr: str) -> None:
        self.tokens.append(key_expr)

    def declare_queryable(self, key_expr: str, answer) -> None:
        self.queryables[key_expr] = answer

    def put(self, key_expr: str, sample: dict) -> None:
        self.samples.setdefault(key_expr, []).append(sample)
        self.published += 1

    def close(self) -> None:
        self.closed = True


def test_queue_drops_oldest_and_counts():
    release = threading.Event()
    batches: list[list[int]] = []

    def sink(batch):
        release.wait(5)
        batches.append(batch)

    q = BackgroundQueue(sink, maxlen=10, poll_s=0.001)
    q.put(-1)  # the worker takes this one and blocks in the sink
    deadline = 0
    while q.handled == 0 and len(q) and deadline < 1000:
        threading.Event().wait(0.001)
        deadline += 1
    for i in range(25):
        q.put(i)
    release.set()
    q.close()
    delivered = [x for b in batches for x in b]
    assert delivered == [-1, *range(15, 25)]  # the newest 10 survive, in order
    assert q.dropped == 15 and q.queued == 26 and q.handled == 11


def test_sink_failure_never_reaches_the_caller(capsys):
    def sink(batch):
        raise RuntimeError("network down")

    q = BackgroundQueue(sink, maxlen=4, poll_s=0.001)
    for i in range(3):
        q.put(i)
    q.close()
    assert q.sink_errors >= 1 and q.handled == 3
    assert "network down" in capsys.readouterr().err


def _telemetry(stack, sink, **cfg_overrides):
    cfg = TelemetryConfig.load()
    cfg = dataclasses.replace(cfg, vehicle="unit", **cfg_overrides)
    return CompanionTelemetry(stack, cfg, SessionSettings(), sink=sink)


def test_every_key_carries_its_documented_fields_from_its_own_tick():
    ticks: list = []
    tele: list[CompanionTelemetry] = []
    sink = FakeSink()

    def on_tick(rec, plant):
        if not tele:
            tele.append(_telemetry(stack_holder[0], sink))
        ticks.append(copy.deepcopy(rec))  # what the tick said, before the observer moves on
        tele[0](rec)

    stack_holder: list = []
    import qfc.sim as sim

    original = sim.FlightStack

    def capture(*a, **k):
        stack_holder.append(original(*a, **k))
        return stack_holder[0]

    sim.FlightStack = capture
    try:
        simulate("helix47_gusts", duration=1.0, on_tick=on_tick, companion="baseline")
    finally:
        sim.FlightStack = original
    tele[0].close()
    assert sink.tokens == ["qfc/unit/alive"] and "qfc/unit/status" in sink.queryables

    for name in ("state", "reference", "estimate", "thrust", "mode", "loop"):
        got = sink.samples[keys.key("unit", name)]
        want = {"mode": 11, "loop": 10}.get(name, 100)  # mode: 10 Hz + the change disarmed -> nominal at t = 0
        assert len(got) == want, (name, len(got))
        assert set(got[0]) == set(keys.schema(name)["properties"]), name
        assert [s["seq"] for s in got] == list(range(len(got)))
    assert not any(k.endswith(("/fd", "/residuals")) for k in sink.samples)
    by_t = {round(r.measurement.t, 6): r for r in ticks}
    for s in sink.samples["qfc/unit/estimate"][::17]:
        rec = by_t[round(s["t"], 6)]
        assert s["velocity"] == rec.estimate.xi2[0].tolist() and s["d_eta"] == rec.estimate.eta3[0].tolist()
    for s in sink.samples["qfc/unit/state"][::13]:
        rec = by_t[round(s["t"], 6)]
        assert s["position"] == rec.measurement.position[0].tolist()
    th = sink.samples["qfc/unit/thrust"][-1]
    assert th["t_max"] == 10.0 and isinstance(th["saturated"], bool) and len(th["thrust"]) == 4
    status = sink.queryables["qfc/unit/status"]()
    assert status["modules"]["observer"] == "ftsmo" and status["mode"]["mode"] == "nominal"
    assert status["counters"]["telemetry"]["dropped"] == 0


def test_diagnosis_is_published_on_fd_and_residuals():
    records: list = []
    _, stack = simulate("hover", duration=0.1, on_tick=lambda rec, plant: records.append(rec))
    stack.diagnoser = type("StubDiagnoser", (), {"D": np.array([0.1, 0.2, 0.3, 0.4])})()
    stack.modules = {**stack.modules, "diagnoser": "stub"}
    sink = FakeSink()
    tele = _telemetry(stack, sink)
    for k, rec in enumerate(records):
        alarms = np.array([[False, k >= 25, False, False]])
        d = Diagnosis(np.full((1, 4), 0.5 + k), np.full((1, 4), 0.25), alarms.any(axis=1), alarms,
                      np.array([[0.0, 1.0, 0.0, 0.0]]), np.array([[0.0, 0.2, 0.0, 0.0]]))
        tele(dataclasses.replace(rec, diagnosis=d))
    tele.close()
    fd, res = sink.samples["qfc/unit/fd"], sink.samples["qfc/unit/residuals"]
    assert len(fd) == len(res) == 10
    assert set(fd[0]) == set(keys.schema("fd")["properties"])
    assert set(res[0]) == set(keys.schema("residuals")["properties"])
    assert res[0]["thresholds"] == [0.1, 0.2, 0.3, 0.4]
    assert fd[0]["alarms"] == [False, False, False, False] and fd[-1]["alarms"] == [False, True, False, False]
    assert fd[-1]["detected"] is True and fd[-1]["loe_estimate"][1] == pytest.approx(0.2)
    assert sink.samples["qfc/unit/mode"][-1]["diagnoser"] == "stub"


def test_plant_truth_at_the_state_rate():
    cfg = plant_config("realistic", {"plant": {"duration": 1.0, "seed": 3}})
    plant = Plant(cfg)
    sink = FakeSink()
    tele = PlantTelemetry(dataclasses.replace(TelemetryConfig.load(), vehicle="unit"), SessionSettings(), sink=sink)
    for _ in range(int(round(1.0 / cfg.step))):
        plant.step(np.full((1, 4), 4.4))
        tele.after_step(plant)
    tele.close()
    truth = sink.samples["qfc/unit/truth"]
    # one per 10 ms of sim time: the first step (t = 2 ms, interval 0), then t = 0.01, 0.02, ..., 1.0
    assert len(truth) == 101 and sink.tokens == ["qfc/unit/plant/alive"]
    assert np.allclose(np.diff([s["t"] for s in truth[1:]]), 0.01)
    assert set(truth[0]) == set(keys.schema("truth")["properties"])
    assert truth[-1]["t"] == pytest.approx(1.0) and len(truth[-1]["loe"]) == 4


@pytest.mark.parametrize("table, key", [
    ({"telemetry": {"vehicle": "a/b"}}, "vehicle"),
    ({"telemetry": {"mode": "router"}}, "mode"),
    ({"telemetry": {"state_rate_hz": 0}}, "state_rate_hz"),
    ({"telemetry": {"companion": {"listen": "tcp/127.0.0.1:7450"}}}, "listen"),
    ({"telemetry": {"plant": {"conect": []}}}, "conect"),
])
def test_bad_telemetry_config_names_the_key(table, key):
    with pytest.raises(ConfigError) as err:
        TelemetryConfig.from_table(table, "t.toml")
    assert key in str(err.value) and "\n" not in str(err.value)


def test_bad_vehicle_on_the_command_line_is_one_line(capsys):
    assert main(["fly", "--telemetry", "--vehicle", "a*b", "--plant", "127.0.0.1:9", "--idle-timeout", "0.1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--vehicle" in err[0]


def test_listen_endpoint_taken_is_one_line(capsys):
    from qfc.ground.session import open_session
    from tests.ground_support import tcp_endpoint

    endpoint = tcp_endpoint()
    holder = open_session(SessionSettings("peer", [endpoint], []))
    try:
        assert main(["fly", "--telemetry", "--zenoh-listen", endpoint, "--plant", "127.0.0.1:9",
                     "--idle-timeout", "0.1"]) == 2
    finally:
        holder.close()
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and endpoint in err[0] and "zenoh" in err[0], err
