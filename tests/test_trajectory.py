"""Reference trajectories (qfc/trajectory.py): the analytic derivatives of every registered trajectory
against central finite differences, and the helix (47) against its formula."""

from __future__ import annotations

import math

import numpy as np
import pytest

from qfc import registry
from qfc.config import ConfigError, Section

# Sample configs for the trajectories that need more than their type; a new trajectory that cannot be built
# from {"type": name} alone needs an entry here.
SAMPLES = {
    "helix": {"radius": 0.3, "phase": 10.0, "omega": 0.4, "z_offset": 0.5,
              "z_terms": [[0.3, 4.0, 1.5], [-0.2, 20.0, 2.0]], "yaw": 0.2},
    "hover": {"position": [0.1, -0.2, 0.7], "yaw": 0.3},
    "takeoff_landing": {"position": [0.2, 0.1, 0.0], "altitude": 0.8, "t_takeoff": 3.0, "t_land": 15.0,
                        "ramp": 0.7},
}
TIMES = np.linspace(0.0, 60.0, 241)[1:]
H = 1e-4


def build(name: str, n: int = 1):
    return registry.build("trajectory", Section({"type": name, **SAMPLES.get(name, {})}, "test.toml",
                                                ("trajectory",)), n)


@pytest.mark.parametrize("name", registry.names("trajectory"))
def test_derivatives_match_central_differences(name):
    traj = build(name)
    for t in TIMES:
        p, v, a, yaw, yaw_rate, yaw_acc = traj.point(t)
        p_lo, v_lo, _, yaw_lo, rate_lo, _ = traj.point(t - H)
        p_hi, v_hi, _, yaw_hi, rate_hi, _ = traj.point(t + H)
        # Central differences are accurate to O(H^2) times the third derivative; the references' third
        # derivatives here are below 10 (m/s^3), so 1e-6 separates a right derivative from a wrong one.
        np.testing.assert_allclose(v, (p_hi - p_lo) / (2 * H), atol=1e-6, err_msg=f"{name} velocity at {t}")
        np.testing.assert_allclose(a, (v_hi - v_lo) / (2 * H), atol=1e-6, err_msg=f"{name} accel. at {t}")
        assert yaw_rate == pytest.approx((yaw_hi - yaw_lo) / (2 * H), abs=1e-6)
        assert yaw_acc == pytest.approx((rate_hi - rate_lo) / (2 * H), abs=1e-6)


@pytest.mark.parametrize("name", registry.names("trajectory"))
def test_reference_has_a_leading_vehicle_axis(name):
    ref = build(name, 3).evaluate(12.0)
    for field in ("position", "velocity", "acceleration"):
        assert getattr(ref, field).shape == (3, 3)
    for field in ("yaw", "yaw_rate", "yaw_acceleration"):
        assert getattr(ref, field).shape == (3,)
    assert np.all(np.isfinite(ref.position))


def test_helix47_is_the_thesis_formula():
    traj = build("helix47")
    for t in (0.0, 5.0, 7.5, 15.0, 33.3, 60.0):
        rho = 0.2 * (math.atan(15.0) + math.atan(t - 15.0))
        want = [rho * math.cos(math.pi * t / 6), rho * math.sin(math.pi * t / 6),
                0.63 + 0.25 * math.tanh(t - 7.5) + 0.1 * math.tanh(t / 3 - 12)]
        np.testing.assert_allclose(traj.point(t)[0], want, atol=1e-12)
        assert traj.point(t)[3] == 0.0


def test_helix73_is_the_thesis_formula():
    traj = build("helix73")
    for t in (0.0, 7.5, 30.0):
        rho = 0.4 * (math.atan(15.0) + math.atan(t - 15.0))
        want = [rho * math.cos(math.pi * t / 10), rho * math.sin(math.pi * t / 10),
                1.5 * (1 + math.tanh(t - 7.5))]
        np.testing.assert_allclose(traj.point(t)[0], want, atol=1e-12)


def test_takeoff_landing_starts_and_ends_on_the_ground():
    traj = build("takeoff_landing")
    assert traj.point(0.0)[0][2] == pytest.approx(0.0, abs=1e-3)  # tanh ramps: 0.4 (1 - tanh(3 / 0.7))
    assert traj.point(9.0)[0][2] == pytest.approx(0.8, abs=1e-4)
    assert traj.point(25.0)[0][2] == pytest.approx(0.0, abs=1e-4)


def test_bad_trajectory_configs_name_the_key():
    with pytest.raises(ConfigError, match="t_land"):
        registry.build("trajectory", Section({"type": "takeoff_landing", "t_takeoff": 5.0, "t_land": 2.0},
                                             "test.toml", ("trajectory",)), 1)
    with pytest.raises(ConfigError, match="z_terms"):
        registry.build("trajectory", Section({**SAMPLES["helix"], "type": "helix", "z_terms": [1.0]},
                                             "test.toml", ("trajectory",)), 1)
    with pytest.raises(ConfigError, match="radius"):
        registry.build("trajectory", Section({"type": "helix"}, "test.toml", ("trajectory",)), 1)
