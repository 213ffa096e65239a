"""The companion's pose-loss failsafe (qfc/failsafe.py) and its exit status when it loses the plant.

Real time, real processes on loopback (tests/process_faults.py): a 0.5 s stall of the plant (SIGSTOP, SIGCONT)
and a 0.5 s pose dropout with both processes running no longer put the hovering vehicle on the floor; kill -9 of
the plant ends the companion with a non-zero status and one line that says why. Lockstep, in this process
(tests/companion_harness.py): a run of refused poses is flown by the failsafe in sim time, deterministically,
which is where the hold, the recovery and the landing are measured against the plant's truth.
"""

from __future__ import annotations

import os
import signal
import time

import numpy as np
import pytest

from qfc.config import ConfigError, Section
from qfc.failsafe import FailsafeSettings
from qfc.ground.mode import current_mode
from qfc.procs import Child
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from sitl.truthlog import read_truth
from tests.companion_harness import fly_harness, set_fields
from tests.process_faults import (
    ATT_POS_MOCAP_ID,
    HIL_ACTUATOR_CONTROLS_ID,
    HOVER,
    mode_lines,
    recovery_numbers,
    stall,
    start_realtime_hover,
)
from tests.support import LOOPBACK, counters, free_udp_port, last_line

STALL_AT = 7.0  # s of sim time: the vehicle has taken off from the floor and hovers at 0.7 m
FLIGHT = 15.0  # s: 7.5 s after the fault for the tracking to come back


@pytest.fixture
def realtime_hover(tmp_path):
    """Factory of real-time hover flights (plant + companion, optionally through a PoseRelay); all stopped at
    teardown, also on failure."""
    made = []

    def start(**kw):
        flight = start_realtime_hover(tmp_path / f"truth{len(made)}.csv", kw.pop("duration", FLIGHT), **kw)
        made.append(flight)
        return flight

    yield start
    for flight in made:
        flight.stop()


def last_second_error(truth: dict[str, np.ndarray]) -> float:
    """Largest distance (m) from the hover point over the flight's last second."""
    end = truth["t"] > truth["t"][-1] - 1.0
    return float(np.linalg.norm(np.column_stack([truth["x"], truth["y"], truth["z"]])[end] - HOVER, axis=1).max())


def collective_thrust(truth: dict[str, np.ndarray], t0: float, t1: float) -> np.ndarray:
    """Sum of the commanded rotor thrusts (N) the plant flew between sim times t0 and t1."""
    window = (truth["t"] >= t0) & (truth["t"] <= t1)
    return np.column_stack([truth[f"T_cmd{i}"] for i in range(1, 5)])[window].sum(axis=1)


def test_a_half_second_plant_stall_does_not_reach_the_floor(realtime_hover):
    """Issue 10's acceptance: SIGSTOP of the real-time plant for 0.5 s in a hover. Before, the companion waited
    silently, the plant resumed with its ESC timeout expired, stepped the missed half second at once on zero
    thrust, and the vehicle hit the floor (and flipped). Now the companion's failsafe commands hover thrust,
    level, at its loop rate through the stall; the plant finds those commands when it resumes, and its simulated
    world resumes where it stopped."""
    flight = realtime_hover()
    flight.wait_until(STALL_AT)
    stall(flight.plant, 0.5)
    assert flight.finish(60) == (0, 0), flight.fly.output[-3000:]
    truth = read_truth(flight.log)
    after = recovery_numbers(truth, STALL_AT - 0.5)
    assert after["on_ground"] == 0.0 and after["min_z"] > 0.35, after  # the floor is at 0, the hover at 0.7 m
    modes = [m for _, m, _ in mode_lines(flight.fly)]
    assert "failsafe_hold" in modes and "nominal" in modes[modes.index("failsafe_hold"):], flight.fly.output
    # The plant found the failsafe's commands when it resumed: no spin-down (hover is 17.6 N in all).
    assert collective_thrust(truth, STALL_AT - 0.1, STALL_AT + 0.6).min() > 8.0, flight.fly.output[-1500:]
    # The plant took its own stall as a pause of the simulated world (it used to replay the half second at full
    # speed on one stale command: the vehicle swung 0.1-1.6 m; paused, 1 cm).
    assert "the clock resumes from here" in flight.plant.output, flight.plant.output[-1500:]
    # Tracking recovers: within 0.5 m of the hover point over the last second (a bound for a busy machine).
    assert last_second_error(truth) < 0.5, (last_second_error(truth), after, flight.fly.output[-1500:])


def test_a_half_second_pose_dropout_is_held_and_recovered(realtime_hover):
    """Both processes run; the plant's poses are lost for 0.5 s between them. Before, the companion sent nothing,
    the plant's ESC timeout (0.1 s) spun the rotors down and the vehicle fell. Now the failsafe keeps commanding
    (so the ESC timeout never fires), holds level on hover thrust, descends slowly, and tracking comes back."""
    flight = realtime_hover(relay=True)
    flight.wait_until(STALL_AT)
    flight.relay.drop_poses(0.5)
    time.sleep(0.5)
    dropped = flight.relay.dropped
    assert flight.finish(60) == (0, 0), flight.fly.output[-3000:]
    assert dropped > 100  # about 250 poses at 500 Hz
    truth = read_truth(flight.log)
    after = recovery_numbers(truth, STALL_AT - 0.1)
    assert after["on_ground"] == 0.0 and after["min_z"] > 0.35, after
    assert collective_thrust(truth, STALL_AT, STALL_AT + 0.6).min() > 8.0  # never spun down: hover is 17.6 N
    assert last_second_error(truth) < 0.5, (last_second_error(truth), after, flight.fly.output[-1500:])
    lines = mode_lines(flight.fly)
    assert [m for _, m, _ in lines][:2] == ["failsafe_hold", "nominal"], flight.fly.output
    assert "poses back after" in lines[1][2]
    gate = counters(last_line(flight.fly.output, "[fly] pose gate:"))
    assert gate["activations"] == 1 and gate["ticks"] > 100, flight.fly.output


def test_kill_9_of_the_plant_ends_the_companion_non_zero_saying_why(realtime_hover):
    """kill -9 of the real-time plant: the companion's failsafe holds, then lands; after its idle timeout without
    the plant's end-of-flight HEARTBEAT it exits 3 with one line naming the plant (before: status 0)."""
    flight = realtime_hover(fly_args=("--idle-timeout", "1.5"))
    flight.wait_until(5.0)
    os.kill(flight.plant.proc.pid, signal.SIGKILL)
    rc = flight.fly.wait(30)
    assert rc == 3, flight.fly.output[-2000:]
    lost = [ln for ln in flight.fly.lines if "lost the plant" in ln]
    assert len(lost) == 1 and f"{LOOPBACK}:" in lost[0] and "no end-of-flight HEARTBEAT" in lost[0]
    modes = [m for _, m, _ in mode_lines(flight.fly)]
    assert modes[:2] == ["failsafe_hold", "failsafe_land"], flight.fly.output
    assert "Traceback" not in flight.fly.output


LOST_AT = 7_000_000  # us: the stamp of the datagram lost in the lockstep flights (hovering at 0.7 m)
LOCKSTEP_FLIGHT = 10.0  # s


def hover_errors(truth: dict[str, np.ndarray], after: float) -> np.ndarray:
    """Distance (m) from the hover point at each row after sim time ``after``."""
    rows = truth["t"] >= after
    return np.linalg.norm(np.column_stack([truth[a] for a in "xyz"])[rows] - HOVER, axis=1)


@pytest.fixture(scope="module")
def clean_lockstep_hover(tmp_path_factory):
    """The plant's truth of a lockstep hover through a relay that loses nothing."""
    log = tmp_path_factory.mktemp("clean") / "truth.csv"
    flight = start_realtime_hover(log, LOCKSTEP_FLIGHT, relay=True, realtime=False)
    try:
        assert flight.finish(60) == (0, 0), flight.fly.output[-3000:]
        return read_truth(flight.log)
    finally:
        flight.stop()


@pytest.mark.parametrize("lost", ["pose", "answer"])
def test_one_lost_datagram_does_not_stop_a_lockstep_flight(realtime_hover, clean_lockstep_hover, lost):
    """Lockstep with poses sent ahead (the realistic profile's 6 ms mocap delay): the plant's pose at 7 s is lost
    on the way (or the companion's answer to it). Before, a lost pose stopped the flight: the companion had
    flown the later poses and took the plant's resend as time going backwards, the plant waited for an answer
    that never came and gave up after its idle timeout. Now the resend is answered with the newest command and
    the flight ends on time. A lost answer is sent again as it was: the flight is the clean one, bit for bit. A
    lost pose is one measurement the observer never sees: the sliding-mode loop's noise-floor motion takes
    another path (a few mm in the harness too, with the command held instead), within the clean flight's own
    hover error."""
    flight = realtime_hover(relay=True, realtime=False, duration=LOCKSTEP_FLIGHT)
    flight.relay.drop_once.add((ATT_POS_MOCAP_ID if lost == "pose" else HIL_ACTUATOR_CONTROLS_ID, LOST_AT))
    assert flight.finish(60) == (0, 0), (flight.plant.output[-1500:], flight.fly.output[-1500:])
    assert flight.relay.dropped == 1
    truth, clean = read_truth(flight.log), clean_lockstep_hover
    assert truth["t"][-1] == clean["t"][-1]
    position = np.column_stack([truth[a] for a in "xyz"])
    clean_position = np.column_stack([clean[a] for a in "xyz"])
    before = truth["t"] < LOST_AT * 1e-6
    assert np.array_equal(position[before], clean_position[before])
    gate = counters(last_line(flight.fly.output, "[fly] pose gate:"))
    if lost == "answer":
        assert np.array_equal(position, clean_position)
        assert gate["late_answers"] == 0, flight.fly.output[-1500:]
        return
    assert gate["late_answers"] == 1, flight.fly.output[-1500:]
    assert np.abs(position - clean_position).max() < 0.005
    error, clean_error = hover_errors(truth, LOST_AT * 1e-6).max(), hover_errors(clean, LOST_AT * 1e-6).max()
    assert error < 1.5 * clean_error + 0.001, (error, clean_error)


def play_plant(me, poses: int) -> None:
    """Send ``poses`` lockstep poses to the companion, each after the answer to the one before."""
    for k in range(poses):
        me.send(wire.pose_message(2000 * k, np.array([0.0, 0.0, 0.0]), np.zeros(3)))
        while me.recv(lambda m: m.get_type() == "HIL_ACTUATOR_CONTROLS", timeout=10)[0].time_usec != 2000 * k:
            pass


@pytest.mark.parametrize("ending", ["flight_over", "silence"])
def test_the_plant_says_when_the_flight_is_over(children, mav_peer, ending):
    """The plant's HEARTBEAT with system_status FLIGHT_OVER_STATUS ends the companion at once with status 0;
    poses that stop without it are a lost plant: status 3 after the idle timeout (before: 0 either way)."""
    me = mav_peer(wire.PLANT_SYSID, wire.PLANT_COMPID)
    idle = "20" if ending == "flight_over" else "0.5"
    fly = Child(["fly", "--scenario", "hover", "--plant", f"{LOOPBACK}:{me.port}", "--idle-timeout", idle],
                echo=False)
    children.append(fly)
    hello, me.target = me.recv(lambda m: m.get_type() == "HIL_ACTUATOR_CONTROLS", timeout=30)
    assert hello.time_usec == wire.NO_POSE_USEC and not hello.mode & wire.ARMED_FLAG
    play_plant(me, 20)
    if ending == "flight_over":
        me.send(mavlink2.MAVLink_heartbeat_message(mavlink2.MAV_TYPE_QUADROTOR, mavlink2.MAV_AUTOPILOT_GENERIC, 0, 0,
                                                   wire.FLIGHT_OVER_STATUS, 3))
    stopped = time.monotonic()
    rc = fly.wait(15)
    assert rc == (0 if ending == "flight_over" else 3), fly.output
    assert time.monotonic() - stopped < 10.0
    if ending == "flight_over":
        assert "the plant says the flight is over" in fly.output
    else:
        assert "lost the plant" in fly.output
    disarm, _ = me.recv(lambda m: m.get_type() == "HIL_ACTUATOR_CONTROLS" and not m.mode & wire.ARMED_FLAG,
                        timeout=5)
    assert disarm.time_usec == wire.NO_POSE_USEC  # the final disarm answers no pose


def refused_between(t0: float, t1: float):
    """A tamper: the plant's poses in [t0, t1) s replaced by ones outside the flight volume."""
    bad = set_fields(x=1e4)

    def tamper(k, stamp, msg):
        return [bad(msg)] if t0 <= stamp * 1e-6 < t1 else [msg]

    return tamper


def test_refused_poses_are_held_then_recovered_without_a_false_fault():
    """Lockstep, 0.5 s of refused poses at 5 s: coasting, then the failsafe from 50 ms on, answers to every pose;
    poses back: the hover it had, and no fault reaction: the diagnosers, which the failsafe did not run, saw the
    jump back from the coasted estimate as a failed rotor until the supervisor kept the fault picture of before
    the loss for its settle time (a healthy vehicle was given up a rotor and crashed)."""
    flight = fly_harness("hover", 8.0, free_udp_port(), refused_between(5.0, 5.5))
    after = recovery_numbers(flight.truth, 5.0)
    assert after["min_z"] > 0.65 and after["max_error"] < 0.1 and after["recovery_s"] < 2.5, after
    c = flight.companion
    assert c.stack.supervisor.events == []
    assert not flight.unanswered and c.coasted == 250 and c.failsafe.ticks == 225
    assert [(round(t, 3), m) for t, m, _ in c.failsafe.events] == [(5.05, "failsafe_hold"), (5.5, "nominal")]


def test_a_long_loss_lands_and_spins_down():
    """Lockstep, poses refused from 5 s on: hold, then after 1 s the landing at the configured rate, touchdown
    on the coasted estimate, rotors spun down; blind, the vehicle drifts, but it comes down upright."""
    flight = fly_harness("hover", 10.0, free_udp_port(), refused_between(5.0, 99.0))
    truth, t = flight.truth, flight.truth["t"]
    down = np.flatnonzero((truth["on_ground"] > 0) & (t > 5.0))
    assert down.size, "never came down"
    i = down[0]
    assert truth["vz"][i - 1] > -1.5  # m/s at touchdown
    tilt = np.rad2deg(np.maximum(np.abs(truth["phi"]), np.abs(truth["theta"])))[(t > 5.0) & (t < t[i])]
    assert tilt.max() < 45.0
    assert np.all(np.column_stack([truth[f"T_cmd{k}"] for k in range(1, 5)])[t > 9.5] == 0.0)
    events = flight.companion.failsafe.events
    assert [m for _, m, _ in events] == ["failsafe_hold", "failsafe_land", "landed"]
    assert events[1][0] == pytest.approx(6.0, abs=0.005)  # land_after = 1 s
    assert events[2][0] + flight.companion.failsafe.s.spin_down_time < 9.5


def test_the_failsafe_and_the_gate_reach_telemetry():
    """The companion's telemetry (CompanionTelemetry, a tap of the loop) publishes the failsafe as the ``mode`` key's
    mode and reason (the GCS view's HEARTBEAT and STATUSTEXT read the same qfc.ground.mode.current_mode), and
    the gate's refusals in the ``loop`` key's wire counters."""
    from qfc.ground import keys
    from tests.test_telemetry_publisher import FakeSink, _telemetry

    sink = FakeSink()
    taps = []
    seen: list[tuple[str, str]] = []

    def setup(companion):
        taps.append(_telemetry(companion.stack, sink))
        taps[0].companion = companion
        companion.taps.append(taps[0])

        def watch(record):
            mode = current_mode(companion.stack, companion)
            if not seen or seen[-1] != mode:
                seen.append(mode)

        companion.taps.append(watch)

    fly_harness("hover", 6.0, free_udp_port(), refused_between(5.0, 5.3), setup=setup)
    taps[0].close()
    assert [m for m, _ in seen] == ["nominal", "failsafe_hold", "nominal"], seen
    assert seen[1][1].startswith("no pose for") and seen[2][1].startswith("poses back after")
    published = [(m["mode"], m["reason"]) for m in sink.samples[keys.key("unit", "mode")]]
    assert seen[1] in published and seen[2] in published
    wire_counters = sink.samples[keys.key("unit", "loop")][-1]["wire"]
    assert wire_counters["gate_outside_volume"] == 150 and wire_counters["out_of_range"] == 150


def test_failsafe_settings_are_checked():
    with pytest.raises(ConfigError, match=r"\[failsafe\] land_after: must be >= hold_after"):
        FailsafeSettings.from_config(Section({"hold_after": 0.5, "land_after": 0.2}, "x.toml", ("failsafe",)))
    with pytest.raises(ConfigError, match=r"hold_after: must be > 0"):
        FailsafeSettings.from_config(Section({"hold_after": 0}, "x.toml", ("failsafe",)))


def test_a_loss_on_the_floor_stops_the_rotors_and_the_flight_goes_on():
    """Poses lost while the vehicle rests on the floor (a 50 ms hiccup on a busy machine before the take-off
    landed the companion for good): the rotors stop, nothing takes off blind, and with the poses back the
    flight goes on."""
    flight = fly_harness("takeoff_landing", 6.0, free_udp_port(), refused_between(1.0, 2.0))
    c = flight.companion
    assert [m for _, m, _ in c.failsafe.events] == ["failsafe_hold", "nominal"]
    assert "on the floor" in c.failsafe.events[0][2]
    truth, t = flight.truth, flight.truth["t"]
    held = (t > 1.06) & (t < 2.0)
    assert np.all(np.column_stack([truth[f"T_cmd{k}"] for k in range(1, 5)])[held] == 0.0)
    assert truth["z"][t < 2.0].max() < 0.01 and truth["z"][-1] > 0.5  # took off after, not before


def test_poses_back_while_landing_hand_the_landing_to_the_supervisor():
    """Poses return after the failsafe began to land: the supervisor lands from there, with the poses."""
    flight = fly_harness("hover", 7.5, free_udp_port(), refused_between(5.0, 6.3))
    c = flight.companion
    assert [m for _, m, _ in c.failsafe.events] == ["failsafe_hold", "failsafe_land", "nominal"]
    landing = [e for e in c.stack.supervisor.events if e[2] == "emergency_landing"]
    assert landing and "failsafe: poses back after" in landing[0][3] and landing[0][0] >= 6.3
    assert current_mode(c.stack, c)[0] == "emergency_landing"
    assert flight.truth["on_ground"][flight.truth["t"] > 5.0].max() == 0.0  # the spiral landing takes its time
