"""Bad input to both real processes over UDP loopback: malformed and truncated datagrams, an unexpected
system id, NaN/inf values, time stamps that go backwards. Each is dropped and counted, the process keeps
running, and no NaN thrust is ever sent (what the companion sends) or applied (the plant's truth log)."""

from __future__ import annotations

import numpy as np

from qfc.procs import Child
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from sitl.truthlog import read_truth
from tests.support import LOOPBACK, counters, last_line

GARBAGE = b"\xfd\x09\x00\x00\x00garbage that is not MAVLink at all"
GOOD_FRACTION = 0.3  # below hover (0.44): the vehicle stays on the floor, the log shows what was applied


def corrupt_crc(data: bytes) -> bytes:
    return data[:-3] + bytes([data[-3] ^ 0xFF]) + data[-2:]


def is_type(name: str):
    return lambda m: m.get_type() == name


def test_plant_drops_and_counts_bad_commands(plant, mav_peer, tmp_path):
    log = tmp_path / "truth.csv"
    child, port = plant("--scenario", "hover", "--duration", "0.4", "--log", str(log), "--idle-timeout", "10")
    me = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    me.target = (LOOPBACK, port)
    expected = {"malformed": 0, "unexpected_sender": 0, "nonfinite": 0, "stale_answers": 0}

    def command(t: int, fraction, armed: bool = True) -> mavlink2.MAVLink_message:
        return wire.actuator_message(t, np.asarray(fraction, dtype=float), armed, True)

    # Before any companion has talked to it.
    me.send_raw(GARBAGE)
    me.send_raw(me.pack(command(0, [0.5] * 4))[:-6])
    expected["malformed"] += 2
    me.send(command(0, np.zeros(4), armed=False))  # hello: the plant learns where to send poses

    answered: set[int] = set()
    previous = None
    while len(answered) < 200:
        pose, _ = me.recv(is_type("ATT_POS_MOCAP"), timeout=10)
        t = pose.time_usec
        if t in answered:
            continue  # a resent pose: it has its answer already
        k = len(answered)
        good = me.pack(command(t, [GOOD_FRACTION] * 4))
        if k == 5:
            me.send_raw(GARBAGE)
            me.send_raw(b"")
            me.send_raw(good * 200)  # larger than any MAVLink datagram: cut off at MAX_DATAGRAM
            expected["malformed"] += 3
        elif k == 10:
            me.send_raw(good[:-5])  # truncated
            expected["malformed"] += 1
        elif k == 15:
            me.send_raw(good + good[:9])  # a whole message followed by a truncated one
            expected["malformed"] += 1
        elif k == 20:
            me.send_raw(corrupt_crc(me.pack(command(t, [0.9] * 4))))
            expected["malformed"] += 1
        elif k == 25:
            me.send(command(t, [0.9] * 4), sysid=7)  # someone else's vehicle
            expected["unexpected_sender"] += 1
        elif k == 30:
            me.send(command(t, [np.nan, 0.95, 0.95, 0.95]))
            me.send(command(t, [0.95, np.inf, 0.95, 0.95]))
            me.send(command(t, [0.95, 0.95, -np.inf, 0.95]))
            expected["nonfinite"] += 3
        elif k in (35, 40):
            me.send(command(previous, [0.85] * 4))  # time stamp of an earlier pose
            me.send(command(0, [0.85] * 4))
            expected["stale_answers"] += 2
        me.send_raw(good)
        answered.add(t)
        previous = t

    assert child.wait(10) == 0, child.output
    got = counters(last_line(child.output, "wire:"))
    for key, value in expected.items():
        assert got[key] == value, (key, got, child.output)
    truth = read_truth(log)
    assert len(truth["t"]) == 200
    for i in range(1, 5):
        assert np.all(np.isfinite(truth[f"T_cmd{i}"])) and np.all(np.isfinite(truth[f"T_del{i}"]))
        # Only the good commands were ever applied (none of the 0.85 / 0.9 / 0.95 ones).
        np.testing.assert_allclose(truth[f"T_cmd{i}"], np.float32(GOOD_FRACTION) * 10.0, rtol=1e-6)


def test_companion_drops_and_counts_bad_poses(children, mav_peer):
    me = mav_peer(wire.PLANT_SYSID, wire.PLANT_COMPID)
    # --duration 0.3: the companion stops after answering the last good pose (t = 0.298 s) below.
    fly = Child(["fly", "--scenario", "hover", "--plant", f"{LOOPBACK}:{me.port}", "--duration", "0.3",
                 "--idle-timeout", "10"], echo=False)
    children.append(fly)
    hello, me.target = me.recv(is_type("HIL_ACTUATOR_CONTROLS"), timeout=30)
    assert not hello.mode & wire.ARMED_FLAG  # disarmed until the first pose

    expected = {"malformed": 0, "unexpected_sender": 0, "nonfinite": 0, "time_backwards": 0}
    answers: list[mavlink2.MAVLink_message] = []
    good_times: list[int] = []

    def pose(t: int, position=(0.0, 0.0, 0.0), **fields) -> mavlink2.MAVLink_message:
        msg = wire.pose_message(t, np.array(position, dtype=float), np.zeros(3))
        for name, value in fields.items():
            setattr(msg, name, value)
        return msg

    def answer_to(t: int) -> mavlink2.MAVLink_message:
        while True:
            msg, _ = me.recv(is_type("HIL_ACTUATOR_CONTROLS"), timeout=10)
            answers.append(msg)
            if msg.time_usec == t:
                return msg

    for k in range(150):
        t = 2000 * k
        if k == 10:
            me.send_raw(GARBAGE)
            me.send_raw(b"")
            me.send_raw(me.pack(pose(t))[:-4])
            me.send_raw(corrupt_crc(me.pack(pose(t))))
            me.send_raw(me.pack(pose(t)) * 100)  # larger than any MAVLink datagram: cut off at MAX_DATAGRAM
            expected["malformed"] += 5
        elif k == 20:
            me.send(pose(t + 1), sysid=9)
            expected["unexpected_sender"] += 1
        elif k == 30:
            me.send(pose(t + 1, q=[np.nan, 0.0, 0.0, 0.0]))
            me.send(pose(t + 1, x=np.inf))
            me.send(pose(t + 1, z=-np.inf))
            me.send(pose(t + 1, q=[0.5, 0.0, 0.0, 0.0]))  # not a rotation
            expected["nonfinite"] += 4
        elif k == 40:
            me.send(pose(good_times[-5]))  # older than the plant's resend window (qfc.loop.RESEND_WINDOW)
            me.send(pose(0))
            expected["time_backwards"] += 2
        elif k == 50:
            # The same pose again: the plant lost our answer; the companion sends it again, not counted.
            first = next(m for m in answers if m.time_usec == good_times[-1])
            me.send(pose(good_times[-1]))
            again = answer_to(good_times[-1])
            assert list(again.controls) == list(first.controls)
        me.send(pose(t, position=(1e30, -1e30, 1e30)) if k == 149 else pose(t))  # last: absurd but finite
        good_times.append(t)
        got = answer_to(t)
        assert got.mode & wire.ARMED_FLAG

    assert fly.wait(15) == 0, fly.output
    for msg in answers:
        fractions = np.array(msg.controls[:4])
        assert np.all(np.isfinite(fractions)) and np.all((fractions >= 0) & (fractions <= 1)), msg
        assert msg.time_usec in good_times, msg  # no dropped pose was ever answered
    got = counters(last_line(fly.output, "[fly] wire:"))
    for key, value in expected.items():
        assert got[key] == value, (key, got, fly.output)
    loop = counters(last_line(fly.output, "nonfinite_outputs="))
    assert loop["ticks"] == len(good_times) and loop["nonfinite_outputs"] == 0, fly.output


def test_realtime_plant_drops_commands_from_the_past_and_spins_down_without_commands(plant, mav_peer, tmp_path):
    """Real time: the plant steps on the wall clock with the newest command. A command older than one already
    applied (reordered or replayed datagrams) is dropped and counted; when commands stop for the ESC timeout
    (0.1 s) the rotors spin down."""
    import time

    log = tmp_path / "truth.csv"
    child, port = plant("--realtime", "--scenario", "hover", "--duration", "2.0", "--log", str(log))
    me = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    me.target = (LOOPBACK, port)
    me.send(wire.actuator_message(0, np.zeros(4), False, False))
    start = time.monotonic()
    backwards_sent = False
    while time.monotonic() - start < 0.7:
        pose, _ = me.recv(is_type("ATT_POS_MOCAP"), timeout=5)
        me.send(wire.actuator_message(pose.time_usec, np.full(4, GOOD_FRACTION), True, False))
        if not backwards_sent and pose.time_usec > 200_000:
            me.send(wire.actuator_message(pose.time_usec - 100_000, np.full(4, 0.9), True, False))
            backwards_sent = True
            time.sleep(0.03)  # long enough for the plant to step on it if it took it
    assert child.wait(10) == 0, child.output
    got = counters(last_line(child.output, "wire:"))
    assert got["time_backwards"] == 1, child.output
    truth = read_truth(log)
    T = np.column_stack([truth[f"T_cmd{i}"] for i in range(1, 5)])
    assert np.all(np.isfinite(T))
    assert not np.any(np.isclose(T, np.float32(0.9) * 10.0)), "a command from the past was applied"
    assert np.any(np.isclose(T, np.float32(GOOD_FRACTION) * 10.0))
    tail = truth["t"] > truth["t"][-1] - 0.3  # commands stopped about 1.2 s before the end
    assert np.all(T[tail] == 0.0)


def test_lockstep_steps_only_on_the_armed_answer_to_its_pose(plant, mav_peer, tmp_path):
    """The companion says hello (disarmed, time 0) until the first pose arrives and disarms (time of its last
    pose) when it stops; neither is the answer to a pose. A late hello and a disarm that comes with the last
    answer must not put a zero-thrust step into the flight (it made the same seed give different logs)."""
    import time

    log = tmp_path / "truth.csv"
    child, port = plant("--scenario", "hover", "--duration", "0.1", "--log", str(log))
    me = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    me.target = (LOOPBACK, port)
    hello = wire.actuator_message(0, np.zeros(4), False, True)
    me.send(hello)
    for k in range(50):
        pose, _ = me.recv(is_type("ATT_POS_MOCAP"), timeout=10)
        assert pose.time_usec == 2000 * k
        answer = me.pack(wire.actuator_message(pose.time_usec, np.full(4, GOOD_FRACTION), True, True))
        if k == 0:
            me.send(hello)  # a second hello, sent before the first pose reached the companion
            time.sleep(0.05)
        if k == 49:  # a disarm stamped with the last pose, sent ahead of its answer: the plant must read it (and
            # not step on it) before the answer lets it finish; sent after, a loaded plant could end first
            me.send_raw(me.pack(wire.actuator_message(pose.time_usec, np.zeros(4), False, True)))
        me.send_raw(answer)
    assert child.wait(10) == 0, child.output
    truth = read_truth(log)
    for i in range(1, 5):
        np.testing.assert_allclose(truth[f"T_cmd{i}"], np.float32(GOOD_FRACTION) * 10.0, rtol=1e-6)
    assert counters(last_line(child.output, "wire:"))["stale_answers"] == 2
