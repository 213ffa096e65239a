"""Acceptance: a pymavlink client on the companion's GCS port sees HEARTBEAT, SYS_STATUS, ATTITUDE,
LOCAL_POSITION_NED, and a STATUSTEXT when a fault is injected into the plant (the companion relays the
plant's STATUSTEXT about the injection); alarms of a diagnoser give STATUSTEXT too."""

from __future__ import annotations

import dataclasses
import os
import socket
import time

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

from qfc.ground.gcs import GcsView  # noqa: E402
from qfc.messages import Diagnosis  # noqa: E402
from qfc.procs import Child  # noqa: E402
from qfc.sim import simulate  # noqa: E402
from tests.ground_support import free_port  # noqa: E402


class Client:
    """A GCS as MAVProxy is one: sends its HEARTBEAT to the vehicle's port and collects what comes back."""

    def __init__(self, port: int):
        self.conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=255, source_component=190)
        self.msgs: list = []
        self.last_hb = 0.0

    def pump(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            if time.monotonic() - self.last_hb > 0.5:
                self.conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID,
                                             0, 0, 0)
                self.last_hb = time.monotonic()
            msg = self.conn.recv_match(blocking=True, timeout=0.05)
            if msg is not None and msg.get_type() != "BAD_DATA":
                self.msgs.append(msg)

    def until(self, pred, timeout: float):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hit = [m for m in self.msgs if pred(m)]
            if hit:
                return hit
            self.pump(0.1)
        return []

    def of(self, mtype: str) -> list:
        return [m for m in self.msgs if m.get_type() == mtype]

    def close(self) -> None:
        self.conn.close()


@pytest.fixture
def client_factory():
    made: list[Client] = []

    def make(port: int) -> Client:
        c = Client(port)
        made.append(c)
        return c

    yield make
    for c in made:
        c.close()


def _text(m) -> str:
    return m.text if isinstance(m.text, str) else m.text.decode(errors="replace")


def test_gcs_client_sees_vehicle_and_injected_fault(children, plant, client_factory):
    gcs_port = free_port(socket.SOCK_DGRAM)
    _, port = plant("--scenario", "hover", "--realtime", "--duration", "9")
    fly = Child(["fly", "--scenario", "hover", "--realtime", "--duration", "9", "--plant", f"127.0.0.1:{port}",
                 "--gcs-port", str(gcs_port)], echo=False)
    children.append(fly)
    gcs = client_factory(gcs_port)
    hb = gcs.until(lambda m: m.get_type() == "HEARTBEAT" and m.get_srcSystem() == 1, 20)
    assert hb, "no HEARTBEAT from the companion's GCS view"
    assert hb[0].type == mavutil.mavlink.MAV_TYPE_QUADROTOR
    assert gcs.until(lambda m: m.get_type() == "ATTITUDE", 5)
    assert gcs.until(lambda m: m.get_type() == "SYS_STATUS", 3)
    gcs.pump(2.0)  # in the air by now (hover at 0.3 m)
    pos = gcs.of("LOCAL_POSITION_NED")
    assert pos and pos[-1].z < -0.1, "LOCAL_POSITION_NED must be NED: z < 0 above the floor"
    att = gcs.of("ATTITUDE")
    assert all(abs(m.roll) < 0.5 and abs(m.pitch) < 0.5 for m in att[-20:])
    assert hb[-1].base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED or \
        gcs.of("HEARTBEAT")[-1].base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED

    inject = Child(["inject", "loe", "--rotor", "1", "--value", "0.2", "--plant", f"127.0.0.1:{port}"], echo=False)
    children.append(inject)
    assert inject.wait(10) == 0, inject.output
    texts = gcs.until(lambda m: m.get_type() == "STATUSTEXT" and "rotor 1" in _text(m), 5)
    assert texts, [_text(m) for m in gcs.of("STATUSTEXT")]
    assert _text(texts[0]).startswith("plant: rotor 1 LOE 0.200")


def test_alarm_and_detection_give_statustext(client_factory):
    """The GCS view reports each alarm raised/cleared and detection from the diagnosis (stub diagnosis on
    real tick records)."""
    records = []
    _, stack = simulate("hover", duration=0.2, on_tick=lambda rec, plant: records.append(rec))
    view = GcsView(stack, 0, rate_hz=50.0)
    try:
        gcs = client_factory(view.address[1])
        gcs.until(lambda m: m.get_type() == "HEARTBEAT", 3)  # the view learns the client from its HEARTBEAT

        def with_alarms(rec, alarms):
            a = np.array([alarms], dtype=bool)
            d = Diagnosis(np.zeros((1, 4)), np.zeros((1, 4)), a.any(axis=1), a, np.zeros((1, 4)),
                          np.where(a, 0.25, 0.0))
            return dataclasses.replace(rec, diagnosis=d)

        for k, rec in enumerate(records):
            view(with_alarms(rec, [False, 20 <= k < 60, False, False]))
        texts = gcs.until(lambda m: m.get_type() == "STATUSTEXT" and "cleared" in _text(m), 5)
        assert texts, [_text(m) for m in gcs.of("STATUSTEXT")]
        got = [_text(m) for m in gcs.of("STATUSTEXT")]
        assert "rotor 2 alarm RAISED LOE~0.25" in got and "rotor 2 alarm cleared LOE~0.00" in got
        assert any(t.startswith("fault detected") for t in got)
        assert any(t.startswith("mode nominal") for t in got)
        crit = [m for m in gcs.of("STATUSTEXT") if "RAISED" in _text(m)]
        assert crit[0].severity == mavutil.mavlink.MAV_SEVERITY_CRITICAL
    finally:
        view.close()


GCS_MODE_NAMES = [("disarmed", "OFFBOARD"), ("nominal", "OFFBOARD"), ("accommodating", "OFFBOARD"),
                  ("rotor_failure", "OFFBOARD"), ("emergency_landing", "LAND"), ("landed", "LAND"),
                  ("failsafe_hold", "LOITER"), ("failsafe_land", "LAND")]


@pytest.mark.parametrize("mode, shown", GCS_MODE_NAMES)
def test_a_stock_mavproxy_names_each_qfc_mode(mode, shown):
    """MAVProxy names the mode with pymavlink's mode_string_v10: PX4's main/sub modes, never ArduCopter's table
    (where qfc's old custom_mode 1 read as ACRO)."""
    from qfc.ground.gcs import heartbeat_message

    for armed in (False, True):
        hb = heartbeat_message(mode, armed, alarm=False)
        assert mavutil.mode_string_v10(hb) == shown
        assert bool(hb.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED) == armed


def test_every_qfc_mode_has_a_ground_station_mode():
    from qfc.ground.gcs import GCS_MODES
    from qfc.supervisor.modes import MODE_NUMBERS, MODES

    assert set(MODES) | {"disarmed"} | set(MODE_NUMBERS) <= set(GCS_MODES) == {m for m, _ in GCS_MODE_NAMES}


def test_the_gcs_views_nominal_flight_is_not_read_as_acro(client_factory):
    records = []
    _, stack = simulate("hover", duration=0.1, on_tick=lambda rec, plant: records.append(rec))
    view = GcsView(stack, 0, rate_hz=50.0)
    try:
        gcs = client_factory(view.address[1])
        assert gcs.until(lambda m: m.get_type() == "HEARTBEAT", 5)
        view(records[-1])  # a tick: the mode is the supervisor's, nominal
        gcs.pump(2.5)
        beats = [m for m in gcs.of("HEARTBEAT") if m.get_srcSystem() == 1]
        assert len(beats) >= 2 and all(m.autopilot == mavutil.mavlink.MAV_AUTOPILOT_PX4 for m in beats)
        assert {mavutil.mode_string_v10(m) for m in beats} == {"OFFBOARD"}  # disarmed, then nominal
    finally:
        view.close()


def test_with_a_companion_the_view_is_serviced_by_the_loop_and_a_flood_costs_it_a_bounded_slice(client_factory):
    """Issue 10 (missed deadlines under a GCS-port flood): with a companion the GCS view runs no thread of its
    own (a thread holding the interpreter's lock while preempted delayed the loop's ticks by milliseconds under
    load, whatever the loop's priority); the loop calls its service in the slack, and one call reads at most
    DATAGRAMS_PER_SERVICE datagrams, so a flood on the GCS port cannot take a whole period from the loop."""
    import threading

    from qfc.ground.gcs import DATAGRAMS_PER_SERVICE
    from qfc.loop import Companion

    records = []
    _, stack = simulate("hover", duration=0.1, on_tick=lambda rec, plant: records.append(rec))
    companion = Companion(stack, ("127.0.0.1", free_port()), verbose=False)
    view = GcsView(stack, 0, rate_hz=50.0, companion=companion)
    junk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        assert companion.services == [view.service]
        assert not [t for t in threading.enumerate() if t.name == "qfc-gcs"]
        for _ in range(10 * DATAGRAMS_PER_SERVICE):
            junk.sendto(b"\xfd\x09junk-junk-junk", view.address)
        time.sleep(0.2)
        view.service()
        assert view.endpoint.counters["malformed"] == DATAGRAMS_PER_SERVICE  # the rest waits in the socket
        for _ in range(20):
            view.service()
        assert view.endpoint.counters["malformed"] == 10 * DATAGRAMS_PER_SERVICE
        gcs = client_factory(view.address[1])
        deadline = time.monotonic() + 5
        while not (gcs.of("ATTITUDE") and gcs.of("HEARTBEAT")) and time.monotonic() < deadline:
            view(records[-1])
            records[-1] = dataclasses.replace(records[-1], measurement=dataclasses.replace(
                records[-1].measurement, t=records[-1].measurement.t + 0.02))
            view.service()
            gcs.pump(0.05)
        assert gcs.of("HEARTBEAT") and gcs.of("ATTITUDE")
    finally:
        junk.close()
        view.close()
        companion.endpoint.close()
    assert companion.services == []


def test_forged_senders_and_a_command_flood_are_bounded():
    """A sender of forged addresses must not make the view stream to each of them, and a command flood must not
    be answered datagram for datagram: at most MAX_CLIENTS clients, COMMANDS_PER_SECOND answers per sender."""
    from qfc.ground.gcs import COMMANDS_PER_SECOND, MAX_CLIENTS
    from qfc.loop import Companion
    from qfc.wire.mavlink import mavlink2

    _, stack = simulate("hover", duration=0.05)
    companion = Companion(stack, ("127.0.0.1", free_port()), verbose=False)
    view = GcsView(stack, 0, companion=companion)
    senders = [mavutil.mavlink_connection(f"udpout:127.0.0.1:{view.address[1]}", source_system=200 + k,
                                          source_component=190) for k in range(MAX_CLIENTS + 4)]
    try:
        for conn in senders:
            conn.mav.heartbeat_send(mavutil.mavlink.MAV_TYPE_GCS, mavutil.mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        time.sleep(0.1)
        for _ in range(4):
            view.service()
        assert len(view.clients) == MAX_CLIENTS
        assert view.refused["clients"] == 4

        flooder = senders[0]
        start = time.monotonic()
        for _ in range(60):
            flooder.mav.command_long_send(1, 0, 31000, 0, 0, 0, 0, 0, 0, 0, 0)  # an unsupported command
        time.sleep(0.1)
        for _ in range(10):
            view.service()
        elapsed = time.monotonic() - start
        acks = []
        while (m := flooder.recv_match(type="COMMAND_ACK", blocking=True, timeout=0.2)) is not None:
            acks.append(m)
        assert acks and all(m.result == mavlink2.MAV_RESULT_UNSUPPORTED for m in acks)
        assert len(acks) <= COMMANDS_PER_SECOND + elapsed * COMMANDS_PER_SECOND + 1
        assert view.refused["commands"] == 60 - len(acks)
    finally:
        for conn in senders:
            conn.close()
        view.close()
        companion.endpoint.close()
