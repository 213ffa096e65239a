"""The pose gate's check against the companion's own prediction (qfc/pose_gate.py, ``prediction_jump``).

A single-frame outlier of 3 cm (a marker swap: sitl.mocap outliers, configs/sitl/lab.toml) sat at the gate's
one-period motion bound (position_noise 1 cm + 10 m/s x 2 ms + 40 m/s^2 x (2 ms)^2 / 2 = 3.0 cm): in a 15 s lab
hover (seed 1) two of the six delivered outliers passed, the jump back from one of them was refused instead (the
outlier had become the gate's reference), and the outlier accepted at 11.64 s made the fast estimator give
rotor 1 up. The observer knows the vehicle's velocity, so its prediction one period on is within a few
millimetres of every clean pose (tools/pose_gate_audit.py, docs/realism.md): a pose further from it than
prediction_noise plus what the model cannot predict over the time since the last tick is refused, once (a second
such pose in a row is the model's error, not the pose's, and is flown).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from qfc.config import ConfigError, Section
from qfc.pose_gate import PoseGate, PoseGateSettings
from qfc.sim import LockstepPoses, build
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import Pose
from tests.companion_harness import deviation, fly_harness, set_fields
from tests.support import free_udp_port

SCENARIO = "hover"  # realistic profile: takes off from the floor, hovers at 0.7 m
DURATION = 4.0
BAD_STEP = 1500  # t = 3 s: airborne, climbing to the hover


def shifted(steps, metres: float):
    """Poses of ``steps`` moved ``metres`` along x (NED x = thesis x)."""
    change = set_fields(x=lambda x: x + metres)
    return lambda k, stamp, msg: [change(msg)] if k in steps else [msg]


@pytest.fixture(scope="module")
def clean_flight():
    return fly_harness(SCENARIO, DURATION, free_udp_port())


def test_a_single_frame_outlier_inside_the_motion_bound_is_refused_and_coasted(clean_flight):
    """2.5 cm for one frame, well inside the one-period motion bound (3.0 cm): refused against the prediction,
    answered from it; the flight stays within a few millimetres of the clean one and every pose is answered."""
    flight = fly_harness(SCENARIO, DURATION, free_udp_port(), shifted({BAD_STEP}, 0.025))
    c = flight.companion
    assert dict(c.gate.rejected) == {"prediction_jump": 1} and c.coasted == 1 and not flight.unanswered
    assert c.gate.accepted == len(clean_flight.truth["t"]) - 1
    assert deviation(flight, clean_flight) < 5e-3


def test_a_real_step_is_refused_once_then_flown(clean_flight):
    """The poses really move 2.5 cm for good (a knock, a camera bumped): the first one there is refused, and from
    the second on every pose is flown (two in a row are the model's error): the check cannot lock them out."""
    flight = fly_harness(SCENARIO, DURATION, free_udp_port(), shifted(set(range(BAD_STEP, 2000)), 0.025))
    c = flight.companion
    assert dict(c.gate.rejected) == {"prediction_jump": 1} and c.gate.accepted == len(clean_flight.truth["t"]) - 1


def test_the_prediction_settings_are_checked_and_0_switches_the_check_off(clean_flight):
    with pytest.raises(ConfigError, match=r"\[pose_gate\] prediction_noise: must be >= 0"):
        PoseGateSettings.from_config(Section({"prediction_noise": -1.0}, "x.toml", ("pose_gate",)))
    flight = fly_harness(SCENARIO, DURATION, free_udp_port(), shifted({BAD_STEP}, 0.025),
                         companion_overrides={"pose_gate": {"prediction_noise": 0.0}})
    assert sum(flight.companion.gate.rejected.values()) == 0  # inside the motion bound: flown


def test_a_lockstep_gate_with_a_confirmed_stamp_takes_any_gap():
    """In process (qfc.sim) every delivered pose is the plant's next one: a 100 ms gap is no time_ahead."""
    gate = PoseGate(PoseGateSettings(), 0.002, lockstep=True)
    gate.accept(Pose(1_000_000, np.zeros(3), np.zeros(3)), 0.0)
    late = Pose(1_100_000, np.zeros(3), np.zeros(3))
    assert gate.check(late, 0.0) == "time_ahead" and gate.check(late, 0.0, confirmed=True) is None


def lab_hover(folder: Path, seed: int, duration: float):
    """The lab hover in process (qfc.sim's LockstepPoses), each delivered pose with whether it is an outlier (more
    than 1 cm from every true position of its possible sample steps) and whether the gate refused it."""
    path = folder / "hover_lab.toml"
    path.write_text('[scenario]\nbase = "hover"\nprofile = "lab"\n')
    plant, stack = build(str(path), [seed], duration)
    poses = LockstepPoses(stack, plant.cfg.step)
    history, out, refused = [], [], []
    command = np.zeros((1, 4))
    for _ in range(int(round(duration / plant.cfg.step))):
        history.append(plant.state[0, 0:3].copy())
        if plant.pose_delivered()[0]:
            position, eta1 = wire.quantized_pose(*plant.measurement())
            pose = wire.Pose(int(round(plant.t * 1e6)), position[0], eta1[0])
            out.append(min(np.linalg.norm(position[0] - p) for p in history[-7:]) > 0.01)
            before = sum(poses.gate.rejected.values())
            record = poses.tick(pose)
            refused.append(sum(poses.gate.rejected.values()) > before)
            if record is not None:
                command = wire.quantized_thrust(record.rotors.thrust, plant.p.T_max)
        plant.thrust_cmd = command
        plant.step(command)
    return np.array(out), np.array(refused), poses, stack


def test_lab_outliers_are_refused_and_no_clean_pose_is(tmp_path):
    """The lab hover of seed 1 for 14 s (the accepted outlier at 11.64 s gave rotor 1 up): every delivered
    outlier is refused, no other pose is, and the supervisor never leaves nominal."""
    out, refused, poses, stack = lab_hover(tmp_path, 1, 14.0)
    assert out.sum() >= 4
    assert np.array_equal(out, refused), (np.flatnonzero(out), np.flatnonzero(refused))
    assert set(poses.gate.rejected) <= {"prediction_jump", "position_jump"}  # a 3.03 cm one: both bounds
    assert stack.supervisor.events == [], stack.supervisor.events
