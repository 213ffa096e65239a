"""The SITL plant without its server (sitl/plant.py, sitl/dynamics.py): the model against closed-form
solutions, and what the realistic profile adds (mocap latency and noise, rotor lag, saturation, floor, LOE),
each at the value configs/sitl/realistic.toml gives."""

from __future__ import annotations

import numpy as np
import pytest

from sitl.dynamics import ROTORS
from sitl.plant import Plant, plant_config

STEP = 0.002


def plant(profile: str, **plant_keys) -> Plant:
    return Plant(plant_config(profile, {"plant": plant_keys}))


def test_hover_thrust_holds_the_ideal_vehicle_still(params):
    p = plant("ideal", initial_position=[0.3, -0.2, 1.0])
    for _ in range(500):
        p.step(np.full((1, 4), params.hover_thrust))
    np.testing.assert_allclose(p.state[0, :12], [0.3, -0.2, 1.0] + [0.0] * 9, atol=1e-12)


def test_free_fall_with_damping_matches_the_closed_form(params):
    """v' = -g - a_z v from rest: z(t) = z0 - (g/a) t + (g/a^2)(1 - exp(-a t)) (1a with u_z = 0)."""
    p = plant("ideal", initial_position=[0.0, 0.0, 5.0])
    g, a = params.g, params.az
    for k in range(1, 501):
        p.step(np.zeros((1, 4)))
        t = k * STEP
        z = 5.0 - g / a * t + g / a**2 * (1.0 - np.exp(-a * t))
        vz = -g / a * (1.0 - np.exp(-a * t))
        assert p.state[0, 2] == pytest.approx(z, abs=1e-9)
        assert p.state[0, 5] == pytest.approx(vz, abs=1e-9)


def test_realistic_mocap_is_late_and_noisy_as_configured():
    """latency = 5 ms -> 3 steps (6 ms) late; position sigma 0.3 mm, attitude sigma 0.1 deg."""
    p = plant("realistic", initial_position=[0.0, 0.0, 3.0], seed=3)
    assert p.mocap.delay_steps == 3 and p.mocap.delay_steps * STEP >= 0.005
    truth_pos, truth_eta, seen_pos, seen_eta = [], [], [], []
    rng = np.random.default_rng(0)
    for _ in range(400):
        truth_pos.append(p.state[0, 0:3].copy())
        truth_eta.append(p.state[0, 6:9].copy())
        position, eta1 = p.measurement()
        seen_pos.append(position[0])
        seen_eta.append(eta1[0])
        p.step(rng.uniform(1.0, 3.0, (1, 4)))  # falling (and tumbling a little, so every axis moves)
    truth_pos, truth_eta, seen_pos, seen_eta = map(np.array, (truth_pos, truth_eta, seen_pos, seen_eta))
    late = seen_pos[3:] - truth_pos[:-3]  # what arrives at step k is the sample of step k - 3
    assert np.abs(late.mean(axis=0)).max() < 1e-4
    assert late.std(axis=0) == pytest.approx(np.full(3, 3e-4), rel=0.15)
    eta_late = seen_eta[3:] - truth_eta[:-3]
    assert eta_late.std(axis=0) == pytest.approx(np.full(3, np.deg2rad(0.1)), rel=0.15)
    # Against the present instead, the motion of the last 6 ms shows.
    assert np.abs((seen_pos[3:] - truth_pos[3:])[:, 2]).mean() > 10 * 3e-4


def test_same_seed_same_noise_other_seed_other_noise():
    def samples(seed: int) -> np.ndarray:
        p = plant("realistic", seed=seed)
        out = []
        for _ in range(50):
            out.append(np.concatenate(p.measurement()).ravel())
            p.step(np.zeros((1, 4)))
        return np.array(out)

    np.testing.assert_array_equal(samples(4), samples(4))
    assert not np.array_equal(samples(4), samples(5))


def test_rotor_lag_saturation_and_floor(params):
    """From rest on the floor: T' = 15 (sat(T_cmd) - T); below hover thrust the floor holds the vehicle; the
    command is saturated at T_max."""
    p = plant("realistic", seed=0)
    assert p.truth_row()[-1] == 1.0  # on the ground
    command = np.array([[2.0, 3.0, 25.0, -1.0]])
    for k in range(1, 201):
        p.step(command)
        t = k * STEP
        want = np.array([2.0, 3.0, params.T_max, 0.0]) * (1.0 - np.exp(-15.0 * t))
        np.testing.assert_allclose(p.state[0, ROTORS], want, atol=1e-7)
    np.testing.assert_array_equal(p.thrust_cmd, [[2.0, 3.0, params.T_max, 0.0]])
    assert 15.0 * (1 - np.exp(-15.0 * 0.4)) < params.mass * params.g  # total thrust stays below the weight
    np.testing.assert_array_equal(p.state[0, 0:3], 0.0)  # the floor held it


def test_takes_off_above_the_weight(params):
    p = plant("realistic", seed=0)
    for _ in range(500):
        p.step(np.full((1, 4), 1.2 * params.hover_thrust))
    assert p.state[0, 2] > 0.05 and p.truth_row()[-1] == 0.0


def test_loss_of_effectiveness_scales_the_delivered_thrust(params):
    p = Plant(plant_config("realistic", {"faults": [{"rotor": 2, "loe": 0.25, "at": 0.1}]}))
    for _ in range(100):
        p.step(np.full((1, 4), 3.0))
    row = dict(zip(["T_del1", "T_del2", "gamma2"], p.truth_row()[[17, 18, 22]], strict=True))
    assert row["gamma2"] == 0.25
    assert row["T_del2"] == pytest.approx(0.75 * row["T_del1"], rel=1e-12)


def thesis_74(t: float, theta_offset: float = 3.0) -> np.ndarray:
    """(74a)-(74f) as printed in the thesis (Ch. 5.4.1); (75) changes 3 to 2 in (74e)."""
    w1, w2, w3, w4, w5, w6 = 0.2, 0.3, 0.4, 2.0, 3.0, 4.0
    return np.array([
        0.2 + 0.1 * (np.sin(w1 * t) + np.cos(w6 * t)),
        -0.2 + 0.1 * (np.sin(w5 * t) - np.cos(w2 * t)),
        -2.0 - np.sin(w3 * t) + np.cos(w4 * t),
        -2.0 - 0.5 * (np.cos(w3 * t) + np.sin(w6 * t)),
        theta_offset - 0.5 * (np.sin(w1 * t) - np.cos(w5 * t)),
        1.5 + 0.5 * (np.sin(w2 * t) + np.cos(w4 * t)),
    ])


@pytest.mark.parametrize("variant, offset, scale", [("74", 3.0, 1.0), ("75", 2.0, 1.0), ("74", 3.0, 0.5)])
def test_sinusoid_disturbances_are_74_and_75(variant, offset, scale):
    from sitl.disturbances import SinusoidDisturbance

    dist = SinusoidDisturbance(variant, scale)
    for t in (0.0, 1.3, 17.0, 52.5):
        d_xi, d_eta = dist(t, 2)
        assert d_xi.shape == d_eta.shape == (2, 3)
        np.testing.assert_allclose(np.concatenate([d_xi[1], d_eta[1]]), scale * thesis_74(t, offset), atol=1e-12)


def test_fan_gusts_blow_2_to_4_m_s_along_the_diagonal(params):
    p = Plant(plant_config("realistic", {"disturbances": {"gusts": True}, "plant": {"seed": 7}}))
    for _ in range(10):  # what the plant applies is the gust force of its step
        p.step(np.zeros((1, 4)))
        np.testing.assert_allclose(p.d_xi[0], params.Lambda_xi * p.gusts.wind[0], rtol=1e-12)
        assert np.all(p.d_eta == 0.0)
    speeds, forces = [], []
    for _ in range(30000):  # 60 s of the gust process the plant uses
        d_xi, _ = p.gusts.step(STEP, 1)
        speeds.append(p.gusts.speed[0])
        forces.append(d_xi[0])
    speeds, forces = np.array(speeds), np.array(forces)
    assert speeds.min() >= 2.0 and speeds.max() <= 4.0
    assert 2.5 < speeds.mean() < 3.5 and speeds.std() > 0.2  # it gusts
    np.testing.assert_allclose(forces[:, 0], forces[:, 1], rtol=1e-12)  # along the x-y diagonal
    np.testing.assert_allclose(forces[:, 0], params.ax * np.sqrt(0.5) * speeds, rtol=1e-12)
    assert np.all(forces[:, 2] == 0.0)
