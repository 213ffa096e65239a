"""The companion's pose plausibility gate (qfc/pose_gate.py), on crafted poses: one bad pose, and the flight.

Each finding of issue 10 at the level where it is decided, a real Companion's tick, flying the real plant model in
this process (tests/companion_harness.py): x = 1e30 sent every rotor to full thrust; x = 1e4 swung the vehicle
11 m; one pose stamped 0.5 s ahead made the companion drop the real poses after it; one stamped 1e15 us made it
believe the flight was over (that one with the real `qfc fly` process and a crafted plant on loopback).
A rejected pose changes nothing; in lockstep it is still answered, from a coasted measurement.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from qfc.config import ConfigError, Section
from qfc.pose_gate import PoseGate, PoseGateSettings
from qfc.procs import Child
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import Pose
from tests.companion_harness import deviation, fly_harness, replace_at, set_fields, wire_pose
from tests.support import LOOPBACK, REPO, counters, free_udp_port, last_line, run_qfc

SCENARIO = "hover"  # realistic profile: takes off from the floor, hovers at 0.7 m
DURATION = 4.0
BAD_STEP = 1500  # t = 3 s: airborne, climbing to the hover


@pytest.fixture(scope="module")
def clean_flight():
    """The same flight with nothing tampered: what each tampered one is compared with."""
    return fly_harness(SCENARIO, DURATION, free_udp_port())


def thrust_fractions(flight) -> np.ndarray:
    return np.array([list(m.controls[:4]) for m in flight.sent
                     if m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.mode & wire.ARMED_FLAG])


def test_nothing_rejected_flies_bit_for_bit_as_the_stack_alone(clean_flight):
    """With no pose refused, the gate is invisible: the same truth as qfc.sim (the FlightStack without a
    Companion), bit for bit."""
    from qfc.sim import simulate

    truth, _ = simulate(SCENARIO, duration=DURATION)
    assert clean_flight.companion.gate.accepted == len(truth["t"]) and not clean_flight.unanswered
    for name, column in truth.items():
        assert np.array_equal(column, clean_flight.truth[name]), name


@pytest.mark.parametrize("x_ned", [1e30, 1e4])
def test_one_absurd_position_is_refused_and_coasted(clean_flight, x_ned):
    """x = 1e30 sent every rotor to full thrust (650 m up), x = 1e4 swung the vehicle 11 m: now the pose is
    refused (outside the flight volume), answered from the observer's prediction, and the flight goes on as
    without it."""
    flight = fly_harness(SCENARIO, DURATION, free_udp_port(), replace_at({BAD_STEP}, set_fields(x=x_ned)))
    assert deviation(flight, clean_flight) < 0.01
    after = thrust_fractions(flight)[BAD_STEP:]
    assert after.max() < thrust_fractions(clean_flight)[BAD_STEP:].max() + 0.05  # 1e30 gave 1.0 (full thrust)
    assert not flight.unanswered  # lockstep: the plant got its answer
    gate = flight.companion.gate
    assert gate.rejected["outside_volume"] == 1 and flight.companion.coasted == 1
    assert flight.companion.endpoint.counters["out_of_range"] == 1


@pytest.mark.parametrize("field,change,reason", [
    ("x", lambda x: x + 1.0, "position_jump"),  # 1 m in 2 ms, inside the volume
    ("q", lambda q: [math.cos(0.25), math.sin(0.25), 0.0, 0.0], "attitude_jump"),  # roll 0.5 rad in 2 ms
])
def test_a_jump_the_vehicle_cannot_make_is_refused(clean_flight, field, change, reason):
    flight = fly_harness(SCENARIO, DURATION, free_udp_port(), replace_at({BAD_STEP}, set_fields(**{field: change})))
    assert deviation(flight, clean_flight) < 0.01
    assert flight.companion.gate.rejected[reason] == 1 and flight.companion.coasted == 1


def ahead_by(usec: int):
    """A tamper that adds, after the plant's pose at BAD_STEP, a copy stamped ``usec`` later."""
    def tamper(k, stamp, msg):
        if k != BAD_STEP:
            return [msg]
        return [msg, set_fields(time_usec=stamp + usec)(msg)]

    return tamper


@pytest.mark.parametrize("lockstep", [True, False], ids=["lockstep", "realtime"])
def test_a_pose_stamped_half_a_second_ahead_drops_no_real_pose(clean_flight, lockstep):
    """One pose stamped 0.5 s ahead made the companion drop the 250 real poses after it (time going backwards)
    and the vehicle hit the floor: it is refused (time_ahead), not answered, and every real pose is flown."""
    flight = fly_harness(SCENARIO, DURATION, free_udp_port(), ahead_by(500_000), lockstep=lockstep)
    assert flight.companion.endpoint.counters["time_backwards"] == 0
    assert not flight.unanswered
    ahead = BAD_STEP * 2000 + 500_000  # the stamp of the plant's own pose 250 steps later: answered once, then
    assert sum(m.time_usec == ahead for m in flight.sent) == 1
    assert flight.companion.gate.rejected["time_ahead"] == 1
    if lockstep:
        assert deviation(flight, clean_flight) == 0.0  # refused before it changed anything


def implausible_ahead_by(periods: int):
    """A tamper that adds, after the plant's pose at BAD_STEP, a copy stamped ``periods`` steps later and 1 m off
    (inside the lockstep window, so refused as a jump, not as time_ahead)."""
    def tamper(k, stamp, msg):
        if k != BAD_STEP:
            return [msg]
        return [msg, set_fields(time_usec=stamp + 2000 * periods, x=lambda x: x + 1.0)(msg)]

    return tamper


def test_a_refused_pose_stamped_ahead_moves_no_lockstep_clock(clean_flight):
    """Lockstep: a refused pose stamped 3 periods ahead was answered from a coasted measurement and moved the
    companion's clock to its stamp: the plant's next two poses were then time going backwards (a plant that
    sends ahead waits for their answers). Only the next pose is coasted now; this one is answered by nobody,
    and the flight is the clean one, bit for bit."""
    flight = fly_harness(SCENARIO, DURATION, free_udp_port(), implausible_ahead_by(3))
    c = flight.companion
    assert c.gate.rejected["position_jump"] == 1 and c.coasted == 0 and c.late_answers == 0
    assert c.endpoint.counters["time_backwards"] == 0 and not flight.unanswered
    assert deviation(flight, clean_flight) == 0.0


def test_a_rejected_pose_changes_no_state():
    """Real time (no coasting): after a refused pose the clock, the yaw unwrapper, the observer and the gate's
    reference are what they were."""
    flight = fly_harness(SCENARIO, 0.2, free_udp_port(), lockstep=False)
    c = flight.companion
    c.endpoint.send = lambda msg, addr=None: True  # the harness closed the socket
    before = (c.last_time_usec, c.unwrap.last.copy(), c.stack.observer.estimate().xi1.copy(),
              c.stack.observer.estimate().eta2.copy(), c.gate.last, c.stack.last_t, c.stats.ticks)
    t = c.last_time_usec + 2000
    for bad in (wire_pose(t, [1e4, 0.0, 0.0], [0.0, 0.0, 0.0]), wire_pose(t, [0.0, 0.0, 3.0], [0.0, 0.0, 0.0]),
                wire_pose(t, [0.0, 0.0, 0.0], [0.0, 0.0, 3.0]), wire_pose(t + 10**9, [0.0, 0.0, 0.0], [0.0] * 3)):
        assert c.tick(bad, t * 1e-6) is False
    after = (c.last_time_usec, c.unwrap.last.copy(), c.stack.observer.estimate().xi1.copy(),
             c.stack.observer.estimate().eta2.copy(), c.gate.last, c.stack.last_t, c.stats.ticks)
    for a, b in zip(before, after, strict=True):
        assert np.array_equal(a, b) if isinstance(a, np.ndarray) else a == b
    assert sum(c.gate.rejected.values()) == 4


def pose(t_usec: int, position=(0.0, 0.0, 1.0), eta1=(0.0, 0.0, 0.0)) -> Pose:
    return Pose(t_usec, np.array(position, float), np.array(eta1, float))


def test_bounds_grow_with_the_gap_so_tracking_is_reacquired():
    gate = PoseGate(PoseGateSettings(), 0.002, lockstep=False)
    gate.accept(pose(1_000_000), 1.0)
    assert gate.check(pose(1_002_000, (0.05, 0.0, 1.0)), 1.002) == "position_jump"  # 5 cm in 2 ms
    assert gate.check(pose(1_500_000, (0.5, 0.0, 1.0)), 1.5) is None  # 0.5 m after a 0.5 s dropout
    assert gate.check(pose(1_002_000, (0.0, 0.0, 1.0), (0.3, 0.0, 0.0)), 1.002) == "attitude_jump"  # tilt
    assert gate.check(pose(1_002_000, (0.0, 0.0, 1.0), (0.0, 0.0, 0.5)), 1.002) is None  # a spinning yaw
    assert gate.check(pose(1_002_000, (0.0, 0.0, 1.0), (0.0, 0.0, 1.0)), 1.002) == "attitude_jump"
    assert gate.check(pose(1_500_000, (0.0, 0.0, 1.0), (1.0, 0.5, 2.0)), 1.5) is None
    # The yaw cut at +-pi is no jump: the angle between rotations is measured, not between Euler angles.
    gate.accept(pose(1_502_000, (0.0, 0.0, 1.0), (0.0, 0.0, math.pi - 0.001)), 1.502)
    assert gate.check(pose(1_504_000, (0.0, 0.0, 1.0), (0.0, 0.0, -math.pi + 0.001)), 1.504) is None
    # Real time: a stamp ahead of the last one plus the wall time since it (and the window) is refused.
    yaw_pi = (0.0, 0.0, math.pi - 0.001)
    assert gate.check(pose(1_504_000 + 60_000, eta1=yaw_pi), 1.504) == "time_ahead"
    assert gate.check(pose(1_504_000 + 40_000, eta1=yaw_pi), 1.504) is None
    assert gate.check(pose(1_504_000, eta1=yaw_pi), 1.502 + 0.5) is None  # late (a plant catching up a stall)


def test_gate_settings_are_checked():
    with pytest.raises(ConfigError, match=r"\[pose_gate\] volume_max: must be above volume_min"):
        PoseGateSettings.from_config(Section({"volume_min": [0, 0, 0], "volume_max": [1, 1, 0]}, "x.toml",
                                             ("pose_gate",)))
    with pytest.raises(ConfigError, match=r"max_speed: must be > 0"):
        PoseGateSettings.from_config(Section({"max_speed": 0}, "x.toml", ("pose_gate",)))
    with pytest.raises(ConfigError, match=r"unknown key"):
        PoseGateSettings.from_config(Section({"max_sped": 1}, "x.toml", ("pose_gate",)))


def test_a_pose_stamped_1e15_us_does_not_end_the_flight(children, mav_peer):
    """One pose stamped 1e15 us made the companion believe its --duration had passed and exit 0 at once, the
    vehicle left without commands. Now it is refused and counted, and every real pose to the end is answered.
    The real `qfc fly` process in lockstep; this test plays the plant on loopback."""
    me = mav_peer(wire.PLANT_SYSID, wire.PLANT_COMPID)
    fly = Child(["fly", "--scenario", SCENARIO, "--plant", f"{LOOPBACK}:{me.port}", "--duration", "0.3",
                 "--idle-timeout", "10"], echo=False)
    children.append(fly)
    _, me.target = me.recv(lambda m: m.get_type() == "HIL_ACTUATOR_CONTROLS", timeout=30)
    answered = 0
    for k in range(150):
        t = 2000 * k
        me.send(wire.pose_message(t, np.array([0.0, 0.0, 0.0]), np.zeros(3)))
        if k == 50:
            me.send(wire.pose_message(10**15, np.array([0.0, 0.0, 0.0]), np.zeros(3)))
        try:
            while True:
                msg, _ = me.recv(lambda m: m.get_type() == "HIL_ACTUATOR_CONTROLS", timeout=5)
                assert msg.time_usec != 10**15
                if msg.time_usec == t:
                    answered += 1
                    break
        except TimeoutError:
            break
    assert answered == 150, fly.output
    assert fly.wait(15) == 0, fly.output
    gate = counters(last_line(fly.output, "[fly] pose gate:"))
    assert gate["time_ahead"] == 1 and gate["accepted"] == 150, fly.output


def test_huge_numbers_never_reach_the_rotors(clean_flight):
    """Finite but absurd values in a run of poses: every answer is finite and in [0, 1], the flight goes on."""
    bad = {1400: dict(x=1e38), 1401: dict(y=-1e38), 1402: dict(z=3e38), 1403: dict(q=[0.0, 1.0, 0.0, 0.0])}
    # (1403: upside down)

    def tamper(k, stamp, msg):
        if k in bad:
            return [set_fields(**bad[k])(msg)]  # instead of the plant's pose
        if k == 1404:
            return [set_fields(time_usec=2**63)(msg), msg]  # before the plant's pose
        return [msg]

    flight = fly_harness(SCENARIO, DURATION, free_udp_port(), tamper)
    fractions = thrust_fractions(flight)
    assert np.all(np.isfinite(fractions)) and fractions.min() >= 0.0 and fractions.max() <= 1.0
    assert deviation(flight, clean_flight) < 0.01 and not flight.unanswered
    assert dict(flight.companion.gate.rejected) == {"outside_volume": 3, "attitude_jump": 1, "time_ahead": 1}


@pytest.mark.parametrize("table,line", [("pose_gate", "max_sped = 1.0"), ("failsafe", "hold_after = -1")])
def test_a_bad_gate_or_failsafe_key_is_one_line_and_exit_2(tmp_path, table, line):
    config = tmp_path / "companion.toml"
    config.write_text((REPO / "configs" / "companion" / "baseline.toml").read_text().split(f"[{table}]")[0]
                      + f"[{table}]\n{line}\n")
    result = run_qfc(["fly", "--config", str(config), "--plant", f"{LOOPBACK}:{free_udp_port()}",
                      "--idle-timeout", "0.5"], timeout=60)
    assert result.returncode == 2, result.stdout + result.stderr
    errors = [ln for ln in result.stderr.splitlines() if "config error" in ln]
    assert len(errors) == 1 and f"[{table}]" in errors[0] and line.split()[0] in errors[0], result.stderr
    assert "Traceback" not in result.stderr
