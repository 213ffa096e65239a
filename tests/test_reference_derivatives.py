"""Reference-angle derivatives phi*', phi*'' (qfc/controllers/position.py): the "nominal" mode differentiates (10)
along the reference and ignores the noisy phi*; the command filter's outputs are a consistent (angle, rate,
acceleration) triple; the position PID hands them to the attitude loop."""

from __future__ import annotations

import math

import numpy as np
import pytest

from qfc.config import ConfigError, Section
from qfc.controllers.position import PositionPID, ReferenceAngleDerivatives, thrust_and_reference_angles
from qfc.messages import Measurement, StateEstimate
from qfc.trajectory import Helix47

DT = 0.002


def nominal_angles(traj: Helix47, t: float, params) -> np.ndarray:
    r = traj.evaluate(t)
    nu_d = r.acceleration + params.Lambda_xi * r.velocity
    return thrust_and_reference_angles(nu_d, r.yaw, params, math.radians(20))[1]


def test_nominal_mode_gives_the_derivatives_of_10_along_the_reference(params):
    """Along the helix (47), against central differences of the same smooth function at a tenth of the step."""
    traj = Helix47(0.2, 15.0, math.pi / 6, 0.63, [(0.25, 7.5, 1.0), (0.1, 36.0, 3.0)])
    d = ReferenceAngleDerivatives(1, "nominal")
    rng = np.random.default_rng(0)
    t = 30.0
    for _ in range(200):
        t += DT
        noisy = nominal_angles(traj, t, params) + 0.01 * rng.standard_normal((1, 2))
        angle, rate, acc = d.step(noisy, DT, nominal_angles(traj, t, params))
    np.testing.assert_array_equal(angle, noisy)  # the attitude loop tracks phi* itself
    h = DT / 10
    y = [nominal_angles(traj, t + k * h, params) for k in (-1, 0, 1)]
    rate_ref = (y[2] - y[0]) / (2 * h)
    acc_ref = (y[2] - 2 * y[1] + y[0]) / h**2
    assert np.max(np.abs(rate_ref)) > 1e-3  # a curve that moves
    np.testing.assert_allclose(rate, rate_ref, rtol=2e-3, atol=1e-6)
    np.testing.assert_allclose(acc, acc_ref, rtol=2e-2, atol=1e-4)


def run_filter(noise: float) -> np.ndarray:
    d = ReferenceAngleDerivatives(1, "filter", bandwidth=20.0)
    rng = np.random.default_rng(1)
    rows = []
    for k in range(3000):
        target = np.array([[0.05 * math.sin(2 * k * DT), 0.0]]) + noise * rng.standard_normal((1, 2))
        rows.append(np.concatenate([x[0] for x in d.step(target, DT)]))
    return np.array(rows)


def test_filter_outputs_are_consistent_and_smooth():
    """The command filter's rate is the derivative of its angle and its acceleration that of its rate; noise in
    phi* reaches the angle attenuated (w^2/s^2) but the acceleration only through w^2 (first order)."""
    a = run_filter(0.0)
    angle, rate, acc = a[:, 0], a[:, 2], a[:, 4]
    np.testing.assert_allclose(np.diff(angle) / DT, 0.5 * (rate[1:] + rate[:-1]), atol=1e-4)
    # a'' is reported at the start of each hold interval: one step of the target (w^2 |d phi*|) apart.
    np.testing.assert_allclose(np.diff(rate) / DT, acc[:-1], atol=20.0**2 * 0.1 * DT)
    noisy = run_filter(0.002)
    assert np.std(noisy[500:, 0] - angle[500:]) < 0.2 * 0.002
    assert np.std(noisy[500:, 4] - acc[500:]) > 0.2 * 20.0**2 * 0.002


def test_position_pid_feeds_the_nominal_derivatives(params):
    pid = PositionPID(params, 1, [1.0] * 3, [3.0] * 3, [3.0] * 3,
                      reference=ReferenceAngleDerivatives(1, "nominal"))
    traj = Helix47(0.2, 15.0, math.pi / 6, 0.63, [(0.25, 7.5, 1.0), (0.1, 36.0, 3.0)])
    z = np.zeros((1, 3))
    for k in range(10):
        t = 20.0 + k * DT
        ref = traj.evaluate(t)
        est = StateEstimate(ref.position, ref.velocity, z, z, z, z)
        att = pid.step(ref, est, Measurement(t, ref.position, z), DT)
    assert np.all(np.abs(att.rates[:, :2]) > 1e-4)
    assert np.all(att.rates[:, 2] == ref.yaw_rate)


def test_unknown_mode_is_refused_with_the_key():
    with pytest.raises(ConfigError, match="reference_derivatives"):
        ReferenceAngleDerivatives.from_config(Section({"reference_derivatives": "fd"}, "c.toml",
                                                      ("position_controller",)), 1)
