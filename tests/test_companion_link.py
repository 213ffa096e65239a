"""The companion's pose link (qfc.wire.Endpoint with peer_only, as qfc/loop.py builds it): poses are taken
from the plant's address only, so a second local socket cannot feed the companion a pose stream; with a key,
only frames signed with it are taken, also from the plant's own address."""

from __future__ import annotations

import hashlib

import numpy as np

from qfc.procs import Child
from qfc.wire import mavlink as wire
from qfc.wire import signing
from qfc.wire.mavlink import mavlink2
from tests.support import LOOPBACK, counters, last_line


def is_type(name: str):
    return lambda m: m.get_type() == name


def pose(t: int, x: float = 0.0) -> mavlink2.MAVLink_message:
    return wire.pose_message(t, np.array([x, 0.0, 0.0]), np.zeros(3))


def test_the_companion_takes_poses_only_from_its_plants_address(children, mav_peer):
    me = mav_peer(wire.PLANT_SYSID, wire.PLANT_COMPID)
    rogue = mav_peer(wire.PLANT_SYSID, wire.PLANT_COMPID)
    fly = Child(["fly", "--scenario", "hover", "--plant", f"{LOOPBACK}:{me.port}", "--duration", "0.2",
                 "--idle-timeout", "10"], echo=False)
    children.append(fly)
    _, me.target = me.recv(is_type("HIL_ACTUATOR_CONTROLS"), timeout=30)
    rogue.target = me.target
    good_times: list[int] = []
    answers: list[int] = []
    for k in range(100):
        t = 2000 * k
        if k % 10 == 5:
            rogue.send(pose(t - 1000, x=5.0))  # between two of ours: the companion would fly it
        me.send(pose(t))
        good_times.append(t)
        while True:
            msg, _ = me.recv(is_type("HIL_ACTUATOR_CONTROLS"), timeout=10)
            answers.append(msg.time_usec)
            if msg.time_usec == t:
                break
    assert fly.wait(15) == 0, fly.output
    flown = [a for a in answers if a not in (wire.NO_POSE_USEC, 0)]
    assert set(flown) <= set(good_times), sorted(set(flown) - set(good_times))
    got = counters(last_line(fly.output, "[fly] wire:"))
    assert got["unexpected_address"] == 10, got


def test_a_companion_with_a_key_flies_only_signed_poses(children, tmp_path):
    key = tmp_path / "mavlink.key"
    secret = signing.write_key(key)
    with wire.Endpoint((LOOPBACK, 0), wire.PLANT_SYSID, wire.PLANT_COMPID, signing=secret) as plant:
        fly = Child(["fly", "--scenario", "hover", "--plant", f"{LOOPBACK}:{plant.address[1]}", "--duration",
                     "0.2", "--idle-timeout", "10", "--key", str(key)], echo=False)
        children.append(fly)
        companion = None
        while companion is None:  # its signed hello
            companion = next((a for m, a in plant.poll(1.0) if m.get_type() == "HIL_ACTUATOR_CONTROLS"), None)
        plain = mavlink2.MAVLink(None, srcSystem=wire.PLANT_SYSID, srcComponent=wire.PLANT_COMPID)
        forger = mavlink2.MAVLink(None, srcSystem=wire.PLANT_SYSID, srcComponent=wire.PLANT_COMPID)
        signing.sign_outgoing(forger, hashlib.sha256(b"not the key").digest(), 0)
        answers: list[int] = []
        for k in range(100):
            t = 2000 * k
            if k % 10 == 5:  # from the plant's own address, unsigned and wrongly signed
                plant.sock.sendto(pose(t - 1000, x=5.0).pack(plain), companion)
                plant.sock.sendto(pose(t - 500, x=5.0).pack(forger), companion)
            plant.send(pose(t), companion)
            while t not in answers:
                answers += [m.time_usec for m, _ in plant.poll(1.0) if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
        assert plant.counters["unsigned"] == 0 and plant.counters["bad_signature"] == 0  # the companion signs
    assert fly.wait(15) == 0, fly.output
    assert all(a % 2000 == 0 or a == wire.NO_POSE_USEC for a in answers), answers
    got = counters(last_line(fly.output, "[fly] wire:"))
    assert got["unsigned"] == 10 and got["bad_signature"] == 10, got
