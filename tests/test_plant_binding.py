"""The plant binds its companion once per flight and checks every command before anything changes
(sitl/server.py CommandGate): a spoofed command from a second socket takes neither the pose stream nor the
vehicle; a NaN, out-of-range, stale or future-stamped command binds nobody and sets no clock; a command
stamped in the future does not lock the real companion out. Also the plant's side of the ground-station
conventions (HEARTBEAT to the ground stations that talk to it, a rate-limited parameter list) and the
end-of-flight HEARTBEAT."""

from __future__ import annotations

import signal

import numpy as np
import pytest

from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from sitl.server import CommandGate, GroundStations, RequestLimiter
from sitl.truthlog import read_truth
from tests.support import LOOPBACK, counters, last_line

GOOD_FRACTION = 0.3  # below hover: the vehicle stays on the floor and the log shows what was applied


def is_type(name: str):
    return lambda m: m.get_type() == name


def command(t: int, fraction, armed: bool = True, lockstep: bool = True) -> mavlink2.MAVLink_message:
    return wire.actuator_message(t, np.broadcast_to(np.asarray(fraction, dtype=float), (4,)), armed, lockstep)


def hello(lockstep: bool = True) -> mavlink2.MAVLink_message:
    return command(wire.NO_POSE_USEC, 0.0, armed=False, lockstep=lockstep)


def nan_command(t: int) -> mavlink2.MAVLink_message:
    msg = command(t, 0.5)
    msg.controls = [float("nan")] + [0.5] * 3 + [0.0] * 12
    return msg


def applied_thrusts(log) -> np.ndarray:
    truth = read_truth(log)
    return np.column_stack([truth[f"T_cmd{i}"] for i in range(1, 5)])


def no_pose_for(peer, seconds: float = 0.3) -> bool:
    try:
        peer.recv(is_type("ATT_POS_MOCAP"), timeout=seconds)
    except TimeoutError:
        return True
    return False


def fly_lockstep(me, steps: int, before_answer=None, after_answer=None) -> list[int]:
    """Answer ``steps`` poses with GOOD_FRACTION; ``before_answer(k, t)`` / ``after_answer(k, t)`` run before
    and after answer k (to pose time t)."""
    answered: list[int] = []
    while len(answered) < steps:
        pose, _ = me.recv(is_type("ATT_POS_MOCAP"), timeout=10)
        if pose.time_usec in answered:
            continue  # a resend
        k = len(answered)
        if before_answer is not None:
            before_answer(k, pose.time_usec)
        me.send(command(pose.time_usec, GOOD_FRACTION))
        answered.append(pose.time_usec)
        if after_answer is not None:
            after_answer(k, pose.time_usec)
    return answered


def test_a_command_from_a_second_socket_takes_neither_the_pose_stream_nor_the_vehicle(plant, mav_peer, tmp_path):
    log = tmp_path / "truth.csv"
    child, port = plant("--scenario", "hover", "--duration", "0.2", "--log", str(log), "--idle-timeout", "10")
    me = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    rogue = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    me.target = rogue.target = (LOOPBACK, port)
    me.send(hello())

    def take_the_vehicle(k: int, t: int) -> None:
        if k in (10, 50):  # the rogue's full-thrust answer reaches the plant's socket before ours
            rogue.send(command(t, 1.0))

    def take_the_poses(k: int, t: int) -> None:
        if k in (20, 60):  # ... and the rogue speaks last
            rogue.send(hello())

    fly_lockstep(me, 100, take_the_vehicle, take_the_poses)
    assert child.wait(10) == 0, child.output
    np.testing.assert_allclose(applied_thrusts(log), np.float32(GOOD_FRACTION) * 10.0, rtol=1e-6)
    assert no_pose_for(rogue)
    got = counters(last_line(child.output, "wire:"))
    assert got["unbound_sender"] == 4, got
    assert f"companion {LOOPBACK}:{me.port};" in child.output


@pytest.mark.parametrize("reason, bad", [
    ("nonfinite", lambda: nan_command(wire.NO_POSE_USEC)),
    ("out_of_range", lambda: command(0, 1.5)),
    ("future", lambda: command(10**12, 0.5)),
    ("future", lambda: command(wire.NO_POSE_USEC, 0.5)),  # an armed "hello" is no hello
    ("unexpected_sender", lambda: (hello(), 2)),
])
def test_a_bad_first_command_binds_nobody_and_a_bad_one_later_hijacks_nothing(plant, mav_peer, tmp_path, reason,
                                                                              bad):
    log = tmp_path / "truth.csv"
    child, port = plant("--scenario", "hover", "--duration", "0.1", "--log", str(log), "--idle-timeout", "10")
    me = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    rogue = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    me.target = rogue.target = (LOOPBACK, port)

    def send_bad() -> None:
        made = bad()
        msg, sysid = made if isinstance(made, tuple) else (made, None)
        rogue.send(msg, sysid=sysid)

    send_bad()  # first: before any companion
    assert no_pose_for(rogue)  # not bound: no poses for it
    me.send(hello())

    def later(k: int, t: int) -> None:
        if k == 20:
            send_bad()
            rogue.send(nan_command(t))
            rogue.send(command(0, GOOD_FRACTION))  # a stale answer (pose 0)

    fly_lockstep(me, 50, later)
    assert child.wait(10) == 0, child.output
    assert no_pose_for(rogue)
    got = counters(last_line(child.output, "wire:"))
    # A wrong system id is refused before the binding is looked at (both times); the others, once bound, as
    # traffic from an unbound sender.
    wrong_sysid = reason == "unexpected_sender"
    assert got[reason] == (2 if wrong_sysid else 1), got
    assert got["unbound_sender"] == (2 if wrong_sysid else 3), got
    np.testing.assert_allclose(applied_thrusts(log), np.float32(GOOD_FRACTION) * 10.0, rtol=1e-6)


def test_an_out_of_range_answer_from_the_companion_is_refused_not_clipped(plant, mav_peer, tmp_path):
    log = tmp_path / "truth.csv"
    child, port = plant("--scenario", "hover", "--duration", "0.1", "--log", str(log), "--idle-timeout", "10")
    me = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    me.target = (LOOPBACK, port)
    me.send(hello())

    def too_much(k: int, t: int) -> None:
        if k % 10 == 5:
            me.send(command(t, [1.5, 1.0, 1.0, 1.0]))  # first answer wins: a clipped one would be flown
            me.send(command(t, [0.9, 0.9, -0.1, 0.9]))

    fly_lockstep(me, 50, too_much)
    assert child.wait(10) == 0, child.output
    np.testing.assert_allclose(applied_thrusts(log), np.float32(GOOD_FRACTION) * 10.0, rtol=1e-6)
    assert counters(last_line(child.output, "wire:"))["out_of_range"] == 10


def test_a_command_stamped_in_the_future_does_not_lock_the_companion_out(plant, mav_peer, tmp_path):
    """Real time: the plant flies the newest command and drops older ones. A command stamped far ahead (a
    glitch, or a replay with a forged stamp) must not become the newest: it is refused and sets no clock."""
    log = tmp_path / "truth.csv"
    child, port = plant("--realtime", "--scenario", "hover", "--duration", "2.0", "--log", str(log))
    me = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    me.target = (LOOPBACK, port)
    me.send(hello(lockstep=False))  # NO_POSE_USEC: sets no clock either
    future_sent_at = None
    last_answered = 0
    while last_answered < 1_200_000:
        pose, _ = me.recv(is_type("ATT_POS_MOCAP"), timeout=5)
        me.send(command(pose.time_usec, GOOD_FRACTION, lockstep=False))
        last_answered = pose.time_usec
        if future_sent_at is None and pose.time_usec > 200_000:
            me.send(command(pose.time_usec + 10**12, 0.9, lockstep=False))
            future_sent_at = pose.time_usec
    assert child.wait(10) == 0, child.output
    truth = read_truth(log)
    T = applied_thrusts(log)
    assert not np.any(np.isclose(T, np.float32(0.9) * 10.0)), "the future-stamped command was flown"
    after = (truth["t"] > future_sent_at * 1e-6 + 0.2) & (truth["t"] < last_answered * 1e-6 - 0.2)
    assert after.sum() > 100
    # Our commands kept being flown after it (a real-time plant may miss a few on a loaded machine).
    assert np.mean(np.isclose(T[after], np.float32(GOOD_FRACTION) * 10.0).all(axis=1)) > 0.5
    got = counters(last_line(child.output, "wire:"))
    assert got["future"] == 1 and got["time_backwards"] == 0, got


def test_the_plant_says_the_flight_is_over_only_when_it_ran_its_duration(plant, mav_peer, tmp_path):
    child, port = plant("--scenario", "hover", "--duration", "0.1", "--log", str(tmp_path / "a.csv"))
    me = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    me.target = (LOOPBACK, port)
    me.send(hello())
    fly_lockstep(me, 50)
    over, addr = me.recv(lambda m: m.get_type() == "HEARTBEAT" and m.system_status == wire.FLIGHT_OVER_STATUS,
                         timeout=10)
    assert addr == (LOOPBACK, port) and over.get_srcSystem() == wire.PLANT_SYSID
    assert child.wait(10) == 0, child.output

    stopped, port = plant("--scenario", "hover", "--duration", "10", "--log", str(tmp_path / "b.csv"))
    other = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    other.target = (LOOPBACK, port)
    other.send(hello())
    fly_lockstep(other, 20)
    stopped.proc.send_signal(signal.SIGTERM)  # stopped, not finished: no flight-over
    assert stopped.wait(10) == 0, stopped.output
    with pytest.raises(TimeoutError):
        other.recv(lambda m: m.get_type() == "HEARTBEAT" and m.system_status == wire.FLIGHT_OVER_STATUS,
                   timeout=1.0)


def test_ground_stations_that_talk_to_the_plant_get_its_heartbeat(plant, mav_peer):
    child, port = plant("--scenario", "hover", "--idle-timeout", "30")  # waiting for a companion
    gcs = mav_peer(wire.GCS_SYSID, wire.GCS_COMPID)
    gcs.target = (LOOPBACK, port)
    gcs.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_GCS, mavlink2.MAV_AUTOPILOT_INVALID, 0, 0, 0, 3))
    beats = [gcs.recv(is_type("HEARTBEAT"), timeout=5) for _ in range(2)]
    for msg, addr in beats:
        assert addr == (LOOPBACK, port) and msg.get_srcSystem() == wire.PLANT_SYSID
        assert msg.type == mavlink2.MAV_TYPE_QUADROTOR
    assert child.proc.poll() is None


def test_a_parameter_list_flood_gets_less_back_than_it_sent(plant, mav_peer):
    child, port = plant("--scenario", "hover", "--idle-timeout", "30")
    gcs = mav_peer(wire.GCS_SYSID, wire.GCS_COMPID)
    gcs.target = (LOOPBACK, port)
    flood = 200
    sent = sum(len(gcs.send(mavlink2.MAVLink_param_request_list_message(wire.PLANT_SYSID, wire.PLANT_COMPID)))
               for _ in range(flood))
    received, values = 0, 0
    gcs.sock.settimeout(0.5)
    while True:
        try:
            data, _ = gcs.sock.recvfrom(wire.MAX_DATAGRAM)
        except TimeoutError:
            break
        received += len(data)
        values += data[7] == mavlink2.MAVLINK_MSG_ID_PARAM_VALUE  # msgid low byte (PARAM_VALUE = 22)
    assert values >= 16  # the first list was answered in full
    assert received < sent, (received, sent)
    child.proc.send_signal(signal.SIGTERM)
    assert child.wait(10) == 0
    lists = values // 16
    assert counters(last_line(child.output, "wire:"))["rate_limited"] == flood - lists


# ------------------------------------------------------------------ the objects, on a fake clock
class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def test_ground_stations_are_the_recent_few():
    clock = FakeClock()
    stations = GroundStations(window=10.0, limit=3, clock=clock)
    for i in range(5):
        stations.heard(("127.0.0.1", 1000 + i))
        clock.now += 1.0
    assert stations.current() == [("127.0.0.1", 1002), ("127.0.0.1", 1003), ("127.0.0.1", 1004)]
    stations.heard(("127.0.0.1", 1002))  # heard again: now the newest
    clock.now = 14.5
    assert stations.current() == [("127.0.0.1", 1002)]  # 1003, 1004 quiet for more than 10 s
    clock.now = 30.0
    assert stations.current() == []


def test_request_limiter_answers_each_sender_once_a_second():
    clock = FakeClock()
    limiter = RequestLimiter(interval=1.0, limit=2, clock=clock)
    a, b, c = ("127.0.0.1", 1), ("127.0.0.1", 2), ("127.0.0.1", 3)
    assert limiter.allow(a) and not limiter.allow(a) and limiter.allow(b)
    assert not limiter.allow(c)  # the table is full of senders answered this second
    clock.now = 1.0
    assert limiter.allow(a) and limiter.allow(c)


def test_a_refused_command_changes_nothing_in_the_gate():
    gate = CommandGate(wire.WireCounters())
    them, us = ("127.0.0.1", 1), ("127.0.0.1", 2)
    for msg in (nan_command(0), command(0, 1.5), command(5, 0.5)):  # no pose sent yet: 5 is in the future
        assert gate.admit(msg, them) is None
    assert gate.companion is None and gate.newest_pose_usec is None
    assert dict(gate.counters) == {"nonfinite": 1, "out_of_range": 1, "future": 1}
    cmd = gate.admit(command(0, 0.0, armed=False), us)  # the hello of a companion from before NO_POSE_USEC
    assert cmd is not None and gate.companion == us
    gate.pose_sent(2000)
    assert gate.admit(command(2000, 0.5), them) is None and gate.counters["unbound_sender"] == 1
    assert gate.admit(command(2000, 0.5), us) is not None
    assert gate.admit(command(4000, 0.5), us) is None and gate.counters["future"] == 2
