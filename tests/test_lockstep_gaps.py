"""Lockstep over a lossy motion-capture link (configs/sitl/lab.toml): the plant sends only the frames the link
delivers (sitl.mocap) and waits for the answer to each one it sends, so a pose that comes after dropped frames is
still the next pose it waits on, however far its stamp is from the last one answered.

Before, after four or more dropped frames the companion's pose gate refused the next pose as ``time_ahead``
(``lockstep_periods_ahead`` = 4) and answered nobody, and the plant waited for ever: a lab flight in two-process
lockstep stopped at 1.69 s. A refused outlier just after a gap stalled it the same way. Now such a pose is held
until the plant's stream says whose it is (qfc.pose_gate.PoseGate.hold): the pose after it, or its resend, makes
it the plant's and it is answered; a pose stamped between the clock and it makes it a crafted one, dropped. A
single crafted far-future stamp still moves no clock (tests/test_pose_gate.py).
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from qfc.loop import Companion, FlightStack, companion_config
from qfc.model import load_vehicle
from qfc.procs import fly_pair
from qfc.scenario import load_scenario
from qfc.sim import simulate
from qfc.wire import mavlink as wire
from sitl.truthlog import read_truth
from tests.companion_harness import wire_pose
from tests.support import counters, free_udp_port, last_line

PERIOD_USEC = 2000
REST = (0.0, 0.0, 0.0)  # the hover scenario's vehicle on the floor


@pytest.fixture
def companion() -> Iterator[tuple[Companion, list]]:
    """A lockstep Companion of the hover scenario whose answers are captured (nothing goes on the wire)."""
    scn = load_scenario("hover")
    cfg, source = companion_config(scn.companion, scn.companion_overrides)
    stack = FlightStack(cfg, source, load_vehicle("qball2"), 1, PERIOD_USEC * 1e-6, quiet=True)
    c = Companion(stack, ("127.0.0.1", free_udp_port()), lockstep=True, verbose=False)
    sent: list = []

    def capture(msg, addr=None) -> bool:
        sent.append(msg)
        return True

    c.endpoint.send = capture  # type: ignore[method-assign]
    yield c, sent
    c.endpoint.close()


def feed(c: Companion, k: int, position=REST) -> None:
    """The plant's pose of step k (at rest unless ``position``)."""
    c.tick(wire_pose(k * PERIOD_USEC, position, (0.0, 0.0, 0.0)), k * PERIOD_USEC * 1e-6)


def answers(sent: list) -> list[int]:
    """The steps answered, in the order the answers went out (armed HIL_ACTUATOR_CONTROLS)."""
    return [m.time_usec // PERIOD_USEC for m in sent
            if m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.mode & wire.ARMED_FLAG]


def test_the_pose_after_a_long_gap_is_answered(companion):
    """Six frames dropped after step 49: the plant sends step 56 and then (ahead) 57; both are answered, in order,
    and 56 is flown as a measurement (accepted), not refused."""
    c, sent = companion
    for k in range(50):
        feed(c, k)
    for k in (56, 57, 58):
        feed(c, k)
    assert answers(sent) == [*range(50), 56, 57, 58]
    assert c.gate.accepted == 53 and sum(c.gate.rejected.values()) == 0 and c.coasted == 0


def test_a_held_pose_is_answered_when_the_plant_sends_it_again(companion):
    """Strict lockstep sends nothing ahead: the plant resends the pose it waits for (sitl.server LOCKSTEP_RESEND),
    and that answers it."""
    c, sent = companion
    for k in range(50):
        feed(c, k)
    feed(c, 60)
    assert answers(sent) == list(range(50))  # held: not yet known to be the plant's
    feed(c, 60)  # the resend
    assert answers(sent) == [*range(50), 60] and c.gate.accepted == 51


def test_a_refused_outlier_after_a_gap_is_coasted_and_answered(companion):
    """Two frames dropped, then a marker swap (10 cm off: refused as a jump): it is the pose the plant waits on,
    answered from the observer's prediction; the next poses are flown as usual."""
    c, sent = companion
    for k in range(50):
        feed(c, k)
    feed(c, 53, (0.1, 0.0, 0.0))
    feed(c, 54)
    feed(c, 55)
    assert answers(sent) == [*range(50), 53, 54, 55]
    assert c.gate.rejected["position_jump"] == 1 and c.coasted == 1 and c.gate.accepted == 52


def test_a_crafted_far_stamp_is_dropped_when_the_plant_s_next_pose_comes(companion):
    """A pose stamped 1e15 us (or 0.5 s ahead) and then the plant's next one: the crafted pose is dropped
    (counted as time_ahead), never answered, and the plant's poses are all answered in order."""
    c, sent = companion
    for k in range(50):
        feed(c, k)
    c.tick(wire_pose(10**15, REST, (0.0, 0.0, 0.0)), 0.1)
    feed(c, 50)
    feed(c, 250 + 49, (0.01, 0.0, 0.0))  # 0.5 s ahead, plausible data
    feed(c, 51)
    assert answers(sent) == list(range(52))
    assert c.gate.rejected["time_ahead"] == 2 and c.gate.accepted == 52 and c.coasted == 0
    assert c.endpoint.counters["gate_time_ahead"] == 2


def lab_scenario(folder) -> str:
    path = folder / "hover_lab.toml"
    path.write_text('[scenario]\nbase = "hover"\nprofile = "lab"\n')
    return str(path)


def test_a_lab_lockstep_flight_flies_to_the_end(tmp_path):
    """The real plant and companion processes, lab profile, 3 s: the plant runs every step and exits 0 (it stopped
    at 1.69 s, waiting for an answer that never came); frames were dropped and no pose of the plant's was
    refused for its stamp. The in-process flight (qfc/sim.py, tests/test_inprocess_lossy_link.py) is the same
    flight."""
    scenario = lab_scenario(tmp_path)
    log = tmp_path / "truth.csv"
    common = ["--scenario", scenario, "--duration", "3", "--idle-timeout", "20"]
    plant, fly, _ = fly_pair(common, common, log, echo=False, timeout=240.0)
    assert plant.proc.returncode == 0, plant.output
    assert fly.proc.returncode == 0, fly.output
    assert "stopped" not in plant.output
    assert len(read_truth(log)["t"]) == 1500
    dropped = counters(last_line(plant.output, "poses_dropped="))["poses_dropped"]
    gate = counters(last_line(fly.output, "[fly] pose gate:"))
    assert dropped > 100 and gate["time_ahead"] == 0 and gate["held_answered"] > 0, fly.output
    assert gate["accepted"] + sum(gate[r] for r in ("position_jump", "attitude_jump")) == 1500 - dropped
    udp = read_truth(log)
    inproc, _ = simulate(scenario, duration=3.0)
    for column in ("x", "y", "z", "phi", "theta", "psi", "T_cmd1", "T_cmd4", "T_del2"):
        # The truth log is written with 9 significant digits.
        np.testing.assert_allclose(inproc[column], udp[column], rtol=1e-8, atol=1e-9, err_msg=column)
