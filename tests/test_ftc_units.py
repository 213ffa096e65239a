"""Fault tolerance, piece by piece: Algorithm 3, the allocations, the landing reference, the fast estimator."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.allocation import InverseMixer
from qfc.controllers.rotor_failure import CONSTRAINED_AXIS, algorithm3, constraint_margins, rate_bounds
from qfc.diagnosers.abrupt import AbruptChangeEstimator
from qfc.messages import AttitudeReference, Measurement, StateEstimate, Wrench
from qfc.model import load_vehicle, mixer_matrix
from qfc.supervisor.landing import LandingSettings, SpiralLanding

P = load_vehicle()
M = mixer_matrix(P)


@pytest.mark.parametrize("rotor", [1, 2, 3, 4])
def test_algorithm3_keeps_the_sign_the_failed_rotor_leaves(rotor):
    rng = np.random.default_rng(rotor)
    torque = rng.normal(0.0, 0.3, (200, 3))
    out = algorithm3(torque, np.full(200, rotor))
    axis, sign = CONSTRAINED_AXIS[rotor]
    assert np.all(sign * out[:, axis] >= 0.0)
    # Where (11b) already had the admissible sign it is kept; otherwise the moment is zero (J/2 (F -+ |F|)).
    ok = sign * torque[:, axis] >= 0
    assert np.allclose(out[ok, axis], torque[ok, axis]) and np.all(out[~ok, axis] == 0.0)
    free = 1 - axis
    assert np.allclose(out[:, free], torque[:, free])  # the other axis is untouched
    assert np.all(out[:, 2] == 0.0)  # yaw given up
    # Healthy vehicles pass through unchanged.
    assert np.array_equal(algorithm3(torque, np.zeros(200, dtype=int)), torque)


@pytest.mark.parametrize("rotor", [1, 2, 3, 4])
def test_three_rotor_allocation_delivers_thrust_roll_and_pitch(rotor):
    mixer = InverseMixer(P, failed_rotor_thrust=1.0)
    rng = np.random.default_rng(10 + rotor)
    axis, sign = CONSTRAINED_AXIS[rotor]
    tau = np.column_stack([rng.uniform(-0.15, 0.15, 50), rng.uniform(-0.15, 0.15, 50), rng.uniform(-0.05, 0.05, 50)])
    tau[:, axis] = sign * np.abs(tau[:, axis])  # what Algorithm 3 hands over
    u_z = rng.uniform(12.0, 18.0, 50)
    out = mixer.step(Wrench(u_z, tau), np.ones((50, 4)), np.full(50, rotor))
    delivered = out.thrust.copy()
    delivered[:, rotor - 1] = 0.0  # a failed rotor delivers nothing, whatever it is sent
    assert np.all(out.thrust[:, rotor - 1] == 1.0)
    assert np.all((delivered >= 0.0) & (delivered <= P.T_max))
    w = delivered @ M.T
    assert np.allclose(w[:, 0], u_z) and np.allclose(w[:, 1:3], tau[:, :2])
    assert not out.saturated.any()
    # tau_psi follows (61)-(62), e.g. rotor 1: K_tau (-u_z - 2 tau_theta / L).
    expected = {1: P.K_tau * (-u_z - 2 * tau[:, 1] / P.L), 2: P.K_tau * (-u_z + 2 * tau[:, 1] / P.L),
                3: P.K_tau * (u_z + 2 * tau[:, 0] / P.L), 4: P.K_tau * (u_z - 2 * tau[:, 0] / P.L)}[rotor]
    assert np.allclose(w[:, 3], expected)


def test_three_rotor_allocation_keeps_moments_over_thrust_at_saturation():
    mixer = InverseMixer(P)
    # Rotor 1 failed; 19 N with a strong roll moment cannot be had on rotors 3, 4 under 10 N each.
    out = mixer.step(Wrench(np.array([19.5]), np.array([[0.6, -0.1, 0.0]])), np.ones((1, 4)), np.array([1]))
    delivered = out.thrust[0].copy()
    delivered[0] = 0.0
    w = M @ delivered
    assert out.saturated[0]
    assert np.all(delivered <= P.T_max + 1e-9) and np.all(delivered >= 0)
    assert np.isclose(w[1], 0.6) and np.isclose(w[2], -0.1)  # roll and pitch kept ...
    assert w[0] < 19.5  # ... the collective gave way


def test_accommodation_divides_by_the_effectiveness_and_delivers_the_wrench():
    mixer = InverseMixer(P, saturation="collective")
    wrench = Wrench(np.array([17.5, 17.5]), np.array([[0.05, -0.03, 0.01], [0.0, 0.02, -0.01]]))
    e = np.array([[0.7, 1.0, 1.0, 1.0], [1.0, 1.0, 0.8, 0.9]])
    out = mixer.step(wrench, e, np.zeros(2, dtype=int))
    plain = mixer.step(wrench)
    assert np.allclose(out.thrust * e, plain.thrust)  # T = M^-1 u / (1 - gamma): (52) with f_hat = gamma T
    assert np.allclose((out.thrust * e) @ M.T, np.column_stack([wrench.thrust, wrench.torque]))


def test_collective_saturation_gives_up_yaw_and_collective_before_roll():
    clip = InverseMixer(P)
    coll = InverseMixer(P, saturation="collective")
    wrench = Wrench(np.array([17.5]), np.array([[0.5, 0.0, -0.01]]))
    e = np.array([[1.0, 1.0, 0.5, 1.0]])  # rotor 3 can deliver 5 N; D3 = 17.5/4 + 0.5/(2L) = 5.6 N asked
    c = coll.step(wrench, e, np.array([0]))
    k = clip.step(wrench, e, np.array([0]))
    wc, wk = M @ (c.thrust[0] * e[0]), M @ (k.thrust[0] * e[0])
    assert np.isclose(wc[1], 0.5)  # roll kept
    assert wk[1] < 0.5 - 1e-3  # clipping lost roll
    assert abs(wc[3]) < 0.01  # yaw given up (first)
    assert np.all(c.thrust[0] * e[0] <= P.T_max * e[0] + 1e-9)


def test_constraint_margins_are_the_feedforward_sign_of_algorithm3():
    n = 4
    est = StateEstimate(np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)),
                        np.tile([0.1, -0.2, 3.0], (n, 1)), np.tile([-2.0, 3.0, 1.5], (n, 1)))
    att = AttitudeReference(np.full(n, 17.0), np.zeros((n, 3)), np.zeros((n, 3)), np.tile([0.5, -0.4, 0.0], (n, 1)))
    margins = constraint_margins(np.array([1, 2, 3, 4]), est, att, P)
    rates = est.eta2[0]
    f_phi = -P.Xi[0] * rates[1] * rates[2] + P.Lambda_eta[0] * rates[0] - est.eta3[0, 0] + 0.5
    f_theta = -P.Xi[1] * rates[0] * rates[2] + P.Lambda_eta[1] * rates[1] - est.eta3[0, 1] - 0.4
    # (69a): d_theta >= (a/Jy) theta' - b phi' psi' + theta*''  <=>  -f_theta >= 0; (69b)-(69d) likewise.
    assert np.allclose(margins[:, 0], [-f_theta, f_theta, -f_phi, f_phi])
    assert np.allclose(margins[:, 1:], rate_bounds(P) - np.abs(rates[:2]))
    assert np.all(np.isnan(constraint_margins(np.zeros(n, dtype=int), est, att, P)[:, 0]))


def test_landing_reference_is_continuous_and_its_derivatives_agree():
    from qfc.trajectory import Helix73

    traj = Helix73(0.4, 15.0, np.pi / 10, 1.5, [(1.5, 7.5, 1.0)])
    landing = SpiralLanding(LandingSettings(descent_delay=5.0, centre="below"), 1)
    t0 = 30.0
    before = traj.evaluate(t0)
    landing.begin(np.array([0]), t0, np.array([[0.3, -0.2, 2.9]]), np.zeros(2))
    at = landing.reference(t0, traj.evaluate(t0))
    assert np.allclose(at.position, before.position, atol=1e-3)
    h = 1e-4
    for t in (31.0, 34.0, 36.0, 40.0):
        r0, rm, rp = (landing.reference(x, traj.evaluate(x)) for x in (t, t - h, t + h))
        assert np.allclose((rp.position - rm.position) / (2 * h), r0.velocity, atol=1e-5)
        assert np.allclose((rp.velocity - rm.velocity) / (2 * h), r0.acceleration, atol=1e-4)
    late = landing.reference(60.0, traj.evaluate(60.0))
    assert abs(late.position[0, 2] - 0.0) < 1e-3  # down on the floor
    assert np.linalg.norm(late.position[0, :2] - [0.3, -0.2]) < 0.1 * np.linalg.norm(before.position[0, :2])


def _estimator_run(gamma_step: float, rotor: int, seed: int, n_steps: int = 1500, onset: int = 1000):
    """Hover data for the estimator: constant thrust, mocap-like noise, an LOE step on ``rotor`` at ``onset``
    (the truth integrated exactly by the same model the estimator assumes, so that what is tested is the
    detection logic, not modelling error)."""
    rng = np.random.default_rng(seed)
    dt = 0.002
    est = AbruptChangeEstimator(P, 1, dt, start_time=0.0, min_height=-1.0)
    T = np.full((1, 4), P.hover_thrust)
    q = np.zeros(4)
    v = np.zeros(4)
    inertia = P.J_inv
    raised = None
    out = None
    history = []
    for k in range(n_steps):
        gamma = np.zeros(4)
        if k >= onset:
            gamma[rotor - 1] = gamma_step
        zeta = np.array([np.cos(q[1]) * np.cos(q[2]) / P.mass, *inertia])  # the model the estimator assumes
        accel = zeta * (M @ ((1 - gamma) * T[0]))
        accel[0] -= P.g
        v = v + dt * accel
        q = q + dt * v
        noise = rng.normal(0.0, [3e-4, 1.75e-3, 1.75e-3, 1.75e-3])
        meas = Measurement(k * dt, np.array([[0.0, 0.0, 1.0 + q[0] + noise[0]]]), (q[1:] + noise[1:])[None, :])
        out = est.step(meas, T, dt)
        history.append(out.loe[0].copy())
        if raised is None and out.suspected.any():
            raised = k
    return raised, out, np.array(history)


@pytest.mark.parametrize("rotor", [1, 2, 3, 4])
def test_fast_estimator_isolates_a_large_loss_within_100_ms(rotor):
    # Open loop: 0.3 s after the onset the vehicle has rolled or pitched ~0.6 rad, and stays in the model.
    raised, out, history = _estimator_run(0.5, rotor, seed=rotor, n_steps=1150)
    assert raised is not None and raised >= 1000, "no suspicion, or one before the onset"
    assert (raised - 1000) * 0.002 <= 0.1
    assert np.flatnonzero(out.suspected[0]).tolist() == [rotor - 1]
    settled = history[-50:, rotor - 1]  # the last 0.1 s
    assert abs(settled.mean() - 0.5) < 0.1 and settled.std() < 0.15


def test_fast_estimator_stays_quiet_without_a_fault():
    for seed in range(3):
        raised, _, _ = _estimator_run(0.0, 1, seed=100 + seed, n_steps=5000, onset=10**9)
        assert raised is None
