"""The compiled plant step (sitl/dynamics.py) against what does not depend on how it is written: RK4's order of
accuracy, a touchdown's closed-form free fall and the floor's hold, hover in ground effect on ESC rotors, ideal
rotors taking the saturated command, and a batch being its vehicles one by one (each with its own body).

(The rates themselves against model (1)-(3) written out: tests/test_realism.py; the rotor lag's and the ESC's step
responses, free fall without a floor and hover of the ideal vehicle: tests/test_plant.py, tests/test_realism.py.)
"""

from __future__ import annotations

import numpy as np
import pytest

from sitl.dynamics import ROTORS, STATE_SIZE, QuadrotorDynamics
from sitl.rotors import GroundEffect, Rotors
from sitl.vehicle import draw_vehicles

STEP = 0.002


def tumbling_state(n: int = 1) -> np.ndarray:
    """In the air, tilted, turning fast about every axis (gyroscopic coupling), rotors off their commands."""
    s = np.zeros((n, STATE_SIZE))
    s[:, 0:3] = [0.2, -0.1, 1.5]
    s[:, 3:6] = [0.5, -0.3, 0.4]
    s[:, 6:9] = [0.3, -0.2, 0.8]
    s[:, 9:12] = [2.0, -3.0, 1.5]
    s[:, ROTORS] = [1.0, 3.0, 2.0, 4.0]
    return s


@pytest.mark.parametrize("model", ["lag", "esc"])
def test_rk4_is_fourth_order(params, model):
    """Halving the sub-step divides the error of a tumbling flight by 2^4 (a lower-order scheme: by 2 or 4)."""
    body = draw_vehicles(params, [3])
    cmd, gamma = np.array([[2.0, 1.0, 4.0, 3.0]]), np.array([[0.0, 0.2, 0.0, 0.0]])
    d_xi, d_eta = np.array([[0.3, -0.2, 0.1]]), np.array([[0.5, -0.4, 0.2]])

    def fly(substeps: int) -> np.ndarray:
        dyn = QuadrotorDynamics(params, 15.0, False, substeps, body=body, rotors=Rotors(15.0, model))
        s = tumbling_state()
        for _ in range(10):  # 0.2 s in steps of 0.02 s, each of ``substeps`` RK4 sub-steps
            s = dyn.step(s, cmd, gamma, d_xi, d_eta, 0.02)
        return s

    exact = fly(256)
    e1, e2, e4 = (np.abs(fly(n) - exact).max() for n in (1, 2, 4))
    assert 1e-8 < e4 < e2 < e1 < 1e-3
    assert 14.0 < e1 / e2 < 19.0 and 14.0 < e2 / e4 < 19.0


def test_touchdown_sets_the_vehicle_level_on_the_floor_at_rest_and_the_floor_holds_it(params):
    """Rotors off, tilted, from z0 above a floor at -0.1: z follows the damped free fall
    z(t) = z0 - (g/a) t + (g/a^2)(1 - exp(-a t)) (1a) while it is clear of the floor; it touches down when that
    reaches the floor, and from then on it lies on the floor, level (phi = theta = 0, the yaw kept) and at rest."""
    floor, z0, psi = -0.1, 0.3, 0.7
    dyn = QuadrotorDynamics(params, 15.0, True, 1, floor=floor)
    s = np.zeros((1, STATE_SIZE))
    s[0, 2], s[0, 6:9] = z0, [0.1, -0.05, psi]
    zeros4, zeros3 = np.zeros((1, 4)), np.zeros((1, 3))
    g, a = params.g, params.az
    clear, landed = 0, None
    for k in range(1, 401):
        s = dyn.step(s, zeros4, zeros4, zeros3, zeros3, STEP)
        t = k * STEP
        z = z0 - g / a * t + g / a**2 * (1.0 - np.exp(-a * t))
        if z - 0.02 > floor:  # clear of the floor over the whole step (it falls about 6 mm per step at most)
            clear += 1
            assert s[0, 2] == pytest.approx(z, abs=1e-9)
            assert s[0, 5] == pytest.approx(-g / a * (1.0 - np.exp(-a * t)), abs=1e-9)
            np.testing.assert_array_equal(s[0, 6:9], [0.1, -0.05, psi])  # nothing turns it
            assert not dyn.contact(s)[0]
        elif landed is None and s[0, 2] == floor:
            landed = t
        if landed is not None:
            np.testing.assert_array_equal(s[0, :12], [0.0, 0.0, floor, 0.0, 0.0, 0.0, 0.0, 0.0, psi, 0.0, 0.0, 0.0])
            assert dyn.contact(s)[0]
    touchdown = np.sqrt(2.0 * (z0 - floor) / g)  # without drag; the drag a_z delays it a little
    assert clear > 100 and landed is not None and touchdown < landed < touchdown + 0.02
    # Resting, pushed sideways and turned by disturbances, with the rotors spun up below the weight: the floor
    # holds it still (the rotors alone move).
    rest = s.copy()
    d_xi, d_eta = np.array([[0.3, -0.2, 0.0]]), np.array([[0.5, -0.4, 0.2]])
    for _ in range(100):
        s = dyn.step(s, np.full((1, 4), 1.0), zeros4, d_xi, d_eta, STEP)
    np.testing.assert_array_equal(s[0, :12], rest[0, :12])
    assert 0.5 < s[0, 12] < 1.0


def test_hover_in_ground_effect_on_esc_rotors_stays_put(params):
    """Each rotor commanded m g / (4 G(z)), G the ground effect's gain (sitl.rotors.GroundEffect) at the height z,
    its speed x = sqrt of the command: the rotors deliver m g / 4 each and the vehicle stays where it is."""
    ge = GroundEffect(0.127, 0.2)
    dyn = QuadrotorDynamics(params, 15.0, True, 1, rotors=Rotors(15.0, "esc"), ground_effect=ge)
    z = np.array([0.02, 0.1, 0.5])
    s = np.zeros((3, STATE_SIZE))
    s[:, 2] = z
    cmd = np.repeat((params.mass * params.g / (4.0 * ge.gain(z)))[:, None], 4, axis=1)
    assert cmd[0, 0] < cmd[1, 0] < cmd[2, 0] < params.hover_thrust  # the floor helps, less as it gets further
    s[:, ROTORS] = np.sqrt(cmd)
    zeros = np.zeros((3, 4)), np.zeros((3, 3)), np.zeros((3, 3))
    np.testing.assert_allclose(dyn.delivered(s, zeros[0]), params.mass * params.g / 4.0, rtol=1e-12)
    np.testing.assert_allclose(dyn.derivative(s, cmd, *zeros), 0.0, atol=1e-12)
    start = s.copy()
    for _ in range(500):
        s = dyn.step(s, cmd, *zeros, STEP)
    np.testing.assert_allclose(s, start, atol=1e-9)


def test_ideal_rotors_take_the_saturated_command(params):
    dyn = QuadrotorDynamics(params, None, False, 2)
    s = np.zeros((1, STATE_SIZE))
    s[0, 2] = 1.0
    cmd = np.array([[-1.0, 3.0, 2.0 * params.T_max, 0.5]])
    out = dyn.step(s, cmd, np.zeros((1, 4)), np.zeros((1, 3)), np.zeros((1, 3)), STEP)
    np.testing.assert_array_equal(out[0, ROTORS], [0.0, 3.0, params.T_max, 0.5])
    assert np.all(s == np.where(np.arange(STATE_SIZE) == 2, 1.0, 0.0))  # the input state is not changed
    np.testing.assert_array_equal(dyn.derivative(out, cmd, np.zeros((1, 4)), np.zeros((1, 3)), np.zeros((1, 3)))
                                  [0, ROTORS], 0.0)


@pytest.mark.parametrize("model", [None, "lag", "esc"])
def test_a_batch_is_its_vehicles_one_by_one(params, model):
    """Seven drawn vehicles near and on the floor, in ground effect, each with its own command, faults, rotor
    gains and disturbances: the batch's step, rates and delivered thrusts are, bit for bit, those of each vehicle
    flown alone with its own body."""
    rng = np.random.default_rng(7)
    n, draws = 7, [1, 2, 3, 4, 5, 6, 7]
    bw = None if model is None else 15.0

    def dynamics(d: list[int]) -> QuadrotorDynamics:
        return QuadrotorDynamics(params, bw, True, 2, body=draw_vehicles(params, d), rotors=Rotors(bw, model or "lag"),
                                 ground_effect=GroundEffect(0.127, 0.2))

    batch = dynamics(draws)
    s = tumbling_state(n) * rng.uniform(0.5, 1.5, (n, STATE_SIZE))
    s[:, 2] = [0.0, 0.0, 0.001, 0.05, 0.3, 1.0, -0.01]
    cmd = rng.uniform(0.0, 6.0, (n, 4))
    cmd[0:2] = 0.0  # resting: the floor holds these
    gamma = np.zeros((n, 4))
    gamma[3, 1], gamma[4, 2] = 0.4, 1.0
    gain = rng.uniform(0.95, 1.05, (n, 4))
    d_xi, d_eta = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    states = [s]
    for _ in range(20):
        states.append(batch.step(states[-1], cmd, gamma, d_xi, d_eta, STEP, gain))
    rates = batch.derivative(s, cmd, gamma, d_xi, d_eta, gain)
    delivered = batch.delivered(states[-1], gamma, gain)
    assert np.ptp(states[-1][:, 2]) > 0.1
    for i, d in enumerate(draws):
        one = dynamics([d])
        r = slice(i, i + 1)
        x = s[r]
        for k in range(20):
            x = one.step(x, cmd[r], gamma[r], d_xi[r], d_eta[r], STEP, gain[r])
            np.testing.assert_array_equal(x, states[k + 1][r])
        np.testing.assert_array_equal(one.derivative(s[r], cmd[r], gamma[r], d_xi[r], d_eta[r], gain[r]), rates[r])
        np.testing.assert_array_equal(one.delivered(x, gamma[r], gain[r]), delivered[r])


def test_one_body_serves_every_vehicle_and_a_wrong_count_is_refused(params):
    dyn = QuadrotorDynamics(params, 15.0, True, 1)  # the nominal body, one row
    s = tumbling_state(3)
    out = dyn.step(s, np.full((3, 4), 2.0), np.zeros((3, 4)), np.zeros((3, 3)), np.zeros((3, 3)), STEP)
    np.testing.assert_array_equal(out[0], out[1])
    np.testing.assert_array_equal(out[0], out[2])
    two = QuadrotorDynamics(params, 15.0, True, 1, body=draw_vehicles(params, [1, 2]))
    with pytest.raises(ValueError, match="2 vehicle bodies for 3 states"):
        two.step(s, np.full((3, 4), 2.0), np.zeros((3, 4)), np.zeros((3, 3)), np.zeros((3, 3)), STEP)
