"""Frame conversions (qfc/wire/frames.py) and the wire codec (qfc/wire/mavlink.py): closed-form quaternion
formulas against scipy's Rotation, round trips through real MAVLink 2 bytes, yaw unwrapping across +-pi."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from qfc.model import g_xi
from qfc.wire import frames
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2

P = np.diag([1.0, -1.0, -1.0])


def random_angles(rng: np.random.Generator, n: int, max_theta: float = 1.4) -> np.ndarray:
    return np.column_stack([
        rng.uniform(-np.pi, np.pi, n), rng.uniform(-max_theta, max_theta, n), rng.uniform(-np.pi, np.pi, n)
    ])


def thesis_rotation(eta1: np.ndarray) -> np.ndarray:
    """R = Rz(psi) Ry(theta) Rx(phi) per vehicle, (N, 3, 3), from scipy."""
    return Rotation.from_euler("ZYX", eta1[:, ::-1]).as_matrix()


def wire_bytes_round_trip(msg: mavlink2.MAVLink_message, sysid: int = wire.PLANT_SYSID):
    data = msg.pack(mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=1))
    parsed = mavlink2.MAVLink(None).parse_buffer(data)
    assert parsed is not None and len(parsed) == 1
    return data, parsed[0]


def test_g_xi_is_the_third_column_of_the_zyx_rotation():
    eta1 = random_angles(np.random.default_rng(0), 300)
    np.testing.assert_allclose(g_xi(eta1), thesis_rotation(eta1)[:, :, 2], atol=1e-12)


def test_quaternion_matches_scipy_for_the_ned_frd_rotation():
    """q on the wire is the rotation P R P (FRD in NED) in (w, x, y, z) order; equal up to the sign of q."""
    eta1 = random_angles(np.random.default_rng(1), 500)
    q = frames.euler_to_quaternion_ned(eta1)
    R_ned = P @ thesis_rotation(eta1) @ P
    xyzw = Rotation.from_matrix(R_ned).as_quat()
    ref = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    sign = np.sign(np.sum(q * ref, axis=1))[:, None]
    np.testing.assert_allclose(q, sign * ref, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)


def test_euler_from_quaternion_matches_scipy():
    rng = np.random.default_rng(2)
    R_ned = Rotation.random(500, random_state=3).as_matrix()
    xyzw = Rotation.from_matrix(R_ned).as_quat()
    q = np.column_stack([xyzw[:, 3], xyzw[:, :3]])
    q *= rng.choice([-1.0, 1.0], (500, 1))  # q and -q are the same rotation
    eta1 = frames.quaternion_ned_to_euler(q)
    np.testing.assert_allclose(thesis_rotation(eta1), P @ R_ned @ P, atol=1e-9)
    assert np.all((eta1[:, 2] > -np.pi) & (eta1[:, 2] <= np.pi))


def test_euler_round_trip_and_ned_signs():
    eta1 = random_angles(np.random.default_rng(4), 500)
    back = frames.quaternion_ned_to_euler(frames.euler_to_quaternion_ned(eta1))
    np.testing.assert_allclose(back, eta1, atol=1e-9)
    # (phi, theta, psi)_ned = (phi, -theta, -psi): a left-handed yaw of +30 deg is -30 deg in NED.
    yaw = frames.euler_to_quaternion_ned(np.array([[0.0, 0.0, np.deg2rad(30.0)]]))
    np.testing.assert_allclose(Rotation.from_quat(np.r_[yaw[0, 1:], yaw[0, 0]]).as_euler("ZYX")[0],
                               np.deg2rad(-30.0), atol=1e-12)
    np.testing.assert_array_equal(frames.position_to_ned(np.array([[1.0, 2.0, 3.0]])), [[1.0, -2.0, -3.0]])
    pos = np.random.default_rng(5).normal(size=(10, 3))
    np.testing.assert_array_equal(frames.position_from_ned(frames.position_to_ned(pos)), pos)


def test_yaw_of_pi_stays_at_plus_pi():
    eta = frames.quaternion_ned_to_euler(frames.euler_to_quaternion_ned(np.array([[0.0, 0.0, np.pi]])))
    assert eta[0, 2] == pytest.approx(np.pi, abs=1e-9)


def test_pose_round_trip_through_mavlink_bytes():
    rng = np.random.default_rng(6)
    for k in range(200):
        position = rng.uniform(-5, 5, 3)
        eta1 = random_angles(rng, 1)[0]
        time_usec = 2000 * k + 17
        data, msg = wire_bytes_round_trip(wire.pose_message(time_usec, position, eta1))
        assert msg.get_type() == "ATT_POS_MOCAP" and data[0] == 0xFD  # MAVLink 2
        np.testing.assert_allclose([msg.x, msg.y, msg.z], position * [1, -1, -1], rtol=1e-6, atol=1e-6)
        pose = wire.decode_pose(msg)
        assert pose is not None and pose.time_usec == time_usec
        np.testing.assert_allclose(pose.position, position, rtol=1e-6, atol=1e-6)  # float32 on the wire
        d = np.angle(np.exp(1j * (pose.eta1 - eta1)))
        np.testing.assert_allclose(d, 0.0, atol=2e-5)


@pytest.mark.parametrize("bad", [("q", [np.nan, 0.0, 0.0, 0.0]), ("x", np.inf), ("z", -np.inf),
                                 ("q", [0.5, 0.0, 0.0, 0.0]), ("q", [0.0, 0.0, 0.0, 0.0])])
def test_decode_pose_refuses_nonfinite_and_non_unit(bad):
    field, value = bad
    msg = wire.pose_message(1000, np.zeros(3), np.zeros(3))
    setattr(msg, field, value)
    _, parsed = wire_bytes_round_trip(msg)
    assert wire.decode_pose(parsed) is None


def test_actuator_round_trip_through_mavlink_bytes():
    fraction = np.array([0.1, 0.4375, 0.9, 1.0])
    _, msg = wire_bytes_round_trip(wire.actuator_message(123456, fraction, True, True), wire.COMPANION_SYSID)
    cmd = wire.decode_actuators(msg)
    assert cmd is not None and cmd.time_usec == 123456 and cmd.armed and cmd.lockstep
    np.testing.assert_allclose(cmd.thrust_fraction, fraction, rtol=1e-7)
    msg = wire.actuator_message(5, np.array([0.0, 1.0, 0.5, 0.5]), False, False)
    cmd = wire.decode_actuators(wire_bytes_round_trip(msg)[1])
    assert not cmd.armed and not cmd.lockstep
    np.testing.assert_allclose(cmd.thrust_fraction, [0.0, 1.0, 0.5, 0.5])
    # Outside [0, 1]: refused, not clipped (a plant must not fly a command it cannot trust).
    for controls, reason in (([1.5, 0.5, 0.5, 0.5], "out_of_range"), ([0.5, -0.2, 0.5, 0.5], "out_of_range"),
                             ([np.nan, 0.0, 0.0, 0.0], "nonfinite")):
        msg.controls = controls + [0.0] * 12
        parsed = wire_bytes_round_trip(msg)[1]
        assert wire.decode_actuators(parsed) is None and wire.actuator_refusal(parsed) == reason


@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_yaw_unwrapping_across_pi_through_the_wire(direction):
    """A vehicle spinning 3.5 turns: the wire carries psi in (-pi, pi], the unwrapper gives it back whole."""
    psi_true = direction * np.linspace(0.0, 7 * np.pi, 400) + 0.3
    unwrap = frames.YawUnwrapper(1)
    got = []
    for k, psi in enumerate(psi_true):
        _, msg = wire_bytes_round_trip(wire.pose_message(k, np.zeros(3), np.array([0.05, -0.1, psi])))
        wrapped = wire.decode_pose(msg).eta1[2]
        assert -np.pi < wrapped <= np.pi
        got.append(unwrap.step(np.array([wrapped]))[0])
    np.testing.assert_allclose(got, psi_true, atol=1e-5)


def test_yaw_unwrapper_is_per_vehicle():
    unwrap = frames.YawUnwrapper(2)
    unwrap.step(np.array([3.1, -3.1]))
    out = unwrap.step(np.array([-3.1, 3.1]))  # both crossed the cut, in opposite directions
    np.testing.assert_allclose(out, [2 * np.pi - 3.1, -(2 * np.pi - 3.1)], atol=1e-12)
