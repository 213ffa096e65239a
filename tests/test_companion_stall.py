"""A stall of the companion itself in real time: a gap in the poses that nobody flew.

The companion process stops (SIGSTOP, a swapped-out machine) while the plant flies on; the plant's ESC timeout
(0.1 s without a command) spins the rotors down, and the companion, woken up, flies the newest pose with
estimators that missed the whole gap. In this process (tests/companion_harness.py, real-time mode, the plant's
ESC timeout reproduced) so that the flight is deterministic. Before, a 0.29 s stall at 8 s of a hover left the
FT-SMO believing the vehicle at rest while it fell at 1.2 m/s (lowest point 0.27 m), and 1.5 s later the
supervisor accommodated a rotor that had nothing wrong (LOE 0.02-0.12); a 0.5 s stall ended in a false rotor
failure and an emergency landing. Now the estimators re-acquire from the poses (qfc.observers.reacquire) and the
supervisor keeps its fault picture of before the stall until the diagnosers are quiet.
"""

from __future__ import annotations

import numpy as np
import pytest

from qfc.config import ConfigError, Section
from qfc.failsafe import FailsafeSettings
from qfc.observers.hosm import SecondOrderDifferentiator
from qfc.observers.reacquire import SlopeWindow
from tests.companion_harness import fly_harness
from tests.process_faults import HOVER
from tests.support import free_udp_port

STALL_AT = 8.0  # s: hovering at 0.7 m
ESC_TIMEOUT = 0.1  # s, configs/sitl/realistic.toml command_timeout
PERIOD = 0.002


def stalled_hover(seconds: float, duration: float = 16.0, scenario: str = "hover"):
    """The hover with the companion seeing no pose for ``seconds`` from STALL_AT on (it was stopped)."""
    first, count = int(round(STALL_AT / PERIOD)), int(round(seconds / PERIOD))
    return fly_harness(scenario, duration, free_udp_port(), lockstep=False, command_timeout=ESC_TIMEOUT,
                       tamper=lambda k, stamp, msg: None if first <= k < first + count else [msg])


def modes(flight) -> list[str]:
    return [mode for _, _, mode, _ in flight.companion.stack.supervisor.events]


@pytest.mark.parametrize("seconds", [0.15, 0.29])
def test_a_stall_the_vehicle_survives_raises_no_false_fault(seconds):
    """The rotors were spun down for (stall - 0.1 s); the vehicle sinks and is caught. No mode changes (before:
    `accommodating` a healthy rotor 1.5 s after the stall); the estimators re-acquired once; the vehicle is back
    within 5 cm of the hover point 3 s after the stall."""
    flight = stalled_hover(seconds)
    assert modes(flight) == [], flight.companion.stack.supervisor.events
    assert flight.companion.stack.reacquisitions == 1
    t, z = flight.truth["t"], flight.truth["z"]
    after = t > STALL_AT
    assert z[after].min() > 0.3  # 0.29 s: 0.343 m (0.269 m before the re-acquisition)
    settled = t > STALL_AT + seconds + 3.0
    position = np.column_stack([flight.truth[a] for a in "xyz"])
    assert np.linalg.norm(position[settled] - HOVER, axis=1).max() < 0.05


def test_a_stall_that_drops_the_vehicle_to_the_floor_gives_it_no_failed_rotor():
    """0.5 s: the rotors are off for 0.4 s, a free fall of 0.78 m from 0.7 m; the floor is physics (the plant's
    ESC timeout, not the companion, decides). Before, the fast estimator kept the floor's reaction as its
    baseline after the vehicle lifted off again, suspected rotors 3 and 4 for good, and the supervisor gave one
    up and landed. Now the vehicle takes off again and hovers, in nominal mode."""
    flight = stalled_hover(0.5)
    t, z = flight.truth["t"], flight.truth["z"]
    assert z[t > STALL_AT].min() < 0.02  # it did reach the floor
    assert modes(flight) == [], flight.companion.stack.supervisor.events
    late = t > STALL_AT + 6.0
    position = np.column_stack([flight.truth[a] for a in "xyz"])
    assert np.linalg.norm(position[late] - HOVER, axis=1).max() < 0.05


def test_a_fault_after_a_stall_is_still_accommodated():
    """The price of waiting for quiet diagnosers: a 20 % loss on rotor 1 at 15 s of the helix, 6.7 s after a
    0.29 s stall (outside the 4 s limit), is accommodated as without the stall."""
    flight = stalled_hover(0.29, duration=20.0, scenario="helix47_loe_rotor1")
    events = flight.companion.stack.supervisor.events
    assert events and events[0][2] == "accommodating" and "rotor 1" in events[0][3], events
    assert 15.0 < events[0][0] < 16.0, events


def test_the_differentiator_takes_the_slope_after_a_gap():
    """A ramp y = 2 t measured every 2 ms; after a gap the state is re-seeded: z1 on the first sample, z2 the
    slope over the window, z3 held (exact data: exactly)."""
    d = SecondOrderDifferentiator(1, 1, np.array([6.463, 12.06, 11.0]))
    for k in range(200):
        d.step(np.array([[2.0 * k * PERIOD]]), 0.0, PERIOD)
    z3 = d.z3.copy()
    d.z2[:] = 0.0  # a stale derivative, as after a stall
    d.reacquire(10)
    t0 = 1.0
    d.step(np.array([[2.0 * t0]]), 0.0, PERIOD)
    assert d.z1[0, 0] == 2.0 * t0
    for k in range(1, 11):
        d.step(np.array([[2.0 * (t0 + k * PERIOD)]]), 0.0, PERIOD)
        assert np.array_equal(d.z3, z3)
    assert d.z2[0, 0] == pytest.approx(2.0, rel=1e-9)
    assert d.z1[0, 0] == pytest.approx(2.0 * (t0 + 10 * PERIOD))


def test_slope_window_phases():
    w = SlopeWindow()
    assert not w.active
    w.start(2)
    assert w.step(np.array([1.0]), 0.1) == ("anchor", None)
    assert w.step(np.array([2.0]), 0.1)[0] == "window"
    phase, slope = w.step(np.array([3.0]), 0.1)
    assert phase == "done" and slope == pytest.approx([10.0]) and not w.active
    w.start(2)  # steps whose stamps hardly moved (clamped to 1e-5 s): no slope, the derivative is kept
    w.step(np.array([1.0]), 1e-5)
    w.step(np.array([2.0]), 1e-5)
    assert w.step(np.array([3.0]), 1e-5) == ("done", None)


def test_settle_limit_is_checked():
    with pytest.raises(ConfigError, match="settle_limit"):
        FailsafeSettings.from_config(Section({"settle_time": 2.0, "settle_limit": 1.0}, "x.toml", ("failsafe",)))
    s = FailsafeSettings.from_config(Section({"settle_time": 6.0}, "x.toml", ("failsafe",)))
    assert s.settle_limit == 6.0  # the default limit never cuts settle_time short


def test_a_companion_started_in_flight_waits_before_it_diagnoses(params):
    """A companion (re)started with the vehicle in the air: the plant hovers open loop on hover thrust, the
    companion's first pose comes at 7 s. Its diagnosers counted start_time (5 s) from t = 0 and armed at once on
    observers just started from that pose: the fast estimator gave a healthy rotor up within 0.25 s and the
    vehicle crashed (3.96 m off at the end). start_time now counts from the first pose."""
    flight = fly_harness("hover", 16.0, free_udp_port(), tamper=lambda k, stamp, msg: [] if k < 3500 else [msg],
                         plant_overrides={"plant": {"initial_position": [0.0, 0.0, 0.7]}},
                         initial_command=params.hover_thrust)
    assert modes(flight) == [], flight.companion.stack.supervisor.events
    position = np.column_stack([flight.truth[a] for a in "xyz"])
    assert np.linalg.norm(position[flight.truth["t"] > 12.0] - HOVER, axis=1).max() < 0.05
    assert flight.companion.stack.diagnoser.first_t == pytest.approx(7.0)


@pytest.mark.parametrize("seed", [1, 2])
def test_a_loop_that_flies_a_third_of_its_poses_gives_no_healthy_rotor_up(seed):
    """A real-time loop slower than the pose rate flies every k-th pose (the newest; the stamps are the plant's
    period apart). In this process: each pose flown with probability 0.35, the plant holding the last command
    otherwise. Before, the fast estimator ran its one-period gains on k-period steps and gave up a healthy rotor
    at its arming (rotor 2 at 6.7 s for seed 1, rotor 4 at 7.0 s for seed 2) and the landing tipped the vehicle
    (1.4 and 3.3 m off); with gains per step length it gives nothing up (0.6-0.7 m off at worst over 20 s: the
    control laws at an effective 175 Hz with jitter; at a quarter of the poses the baseline itself is lost)."""
    from qfc.messages import Measurement
    from qfc.sim import build
    from qfc.wire import mavlink as wire
    from qfc.wire.frames import YawUnwrapper
    from sitl.dynamics import XI1

    plant, stack = build("hover", [seed], 10.0)
    rng = np.random.default_rng(100 + seed)
    unwrap, command = YawUnwrapper(1), np.zeros((1, 4))
    worst = 0.0
    for k in range(int(round(plant.cfg.duration / plant.cfg.step))):
        position, eta1 = wire.quantized_pose(*plant.measurement())
        eta1[:, 2] = unwrap.step(eta1[:, 2])
        if k < 10 or rng.random() < 0.35:
            record = stack.step(Measurement(round(plant.t * 1e6) * 1e-6, position, eta1))
            command = wire.quantized_thrust(record.rotors.thrust, plant.cfg.vehicle.T_max)
        plant.thrust_cmd = command
        plant.step(command)
        if plant.t > 6.0:
            worst = max(worst, float(np.linalg.norm(plant.state[0, XI1] - np.asarray(HOVER))))
    given_up = [e for e in stack.supervisor.events if e[2] in ("rotor_failure", "emergency_landing")]
    assert not given_up, given_up
    assert worst < 1.0, worst
