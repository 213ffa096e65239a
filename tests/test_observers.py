"""Observers on known signals: the second-order sliding-mode differentiator (qfc/observers/hosm.py) and
the full FT-SMO (6) (qfc/observers/ftsmo.py) on the model (1) with a known disturbance."""

from __future__ import annotations

from dataclasses import fields

import numpy as np
import pytest

from qfc.messages import Measurement, StateEstimate, Wrench
from qfc.model import g_xi, mixer_matrix, w_eta
from qfc.observers.ftsmo import FTSMO
from qfc.observers.hosm import DISCRETIZATIONS, LEVANT_RECURSIVE, SecondOrderDifferentiator, levant_gains, spow

DT = 0.002


def test_spow_and_levant_gains():
    x = np.array([-8.0, -1.0, 0.0, 1.0, 27.0])
    np.testing.assert_allclose(spow(x, 1 / 3), [-2.0, -1.0, 0.0, 1.0, 3.0])
    np.testing.assert_array_equal(spow(x, 0.0), np.sign(x))
    # The thesis's experiment gains (Ch. 3.8): 6.463 = 3 * 10^(1/3); k2 = 1.5 sqrt(3) 10^(2/3); k3 = 11.
    np.testing.assert_allclose(levant_gains(10.0, LEVANT_RECURSIVE), [6.463, 12.06, 11.0], rtol=1e-3)


@pytest.mark.parametrize("discretization", DISCRETIZATIONS)
def test_differentiator_tracks_a_known_signal_and_its_derivatives(discretization):
    """y = 1 + 0.5 sin(2t) + 0.3 cos(t) on two vehicles x two channels (the second time-shifted):
    z1 -> y, z2 -> y', z3 -> y'' (|y'''| <= 4.3 < L = 10)."""
    diff = SecondOrderDifferentiator(2, 2, levant_gains(10.0), discretization=discretization)
    shifts = np.array([[0.0, 0.4], [0.8, 1.2]])
    errors = []
    for k in range(int(8.0 / DT)):
        t = k * DT + shifts
        y = 1 + 0.5 * np.sin(2 * t) + 0.3 * np.cos(t)
        diff.step(y, 0.0, DT)
        if k * DT >= 4.0:
            dy = np.cos(2 * t) - 0.3 * np.sin(t)
            ddy = -2 * np.sin(2 * t) - 0.3 * np.cos(t)
            errors.append([np.abs(diff.z1 - y).max(), np.abs(diff.z2 - dy).max(), np.abs(diff.z3 - ddy).max()])
    err = np.max(errors, axis=0)
    # Explicit Euler with the newest measurement makes z1 after the step at t_k a prediction of y(t_k + h):
    # at most one step of y' (|y'| <= 1.3) away from y(t_k).
    assert err[0] < 1.05 * DT * 1.3, err
    assert err[1] < 1e-2, err
    assert err[2] < 0.1, err  # explicit Euler chatter on z3 is about k3 dt = 0.022; ddy reaches 2.3


@pytest.mark.parametrize("discretization", DISCRETIZATIONS)
def test_differentiator_with_known_input_identifies_the_unknown_part(discretization):
    """y'' = u + d with u known: z3 converges to d, not to y''."""
    diff = SecondOrderDifferentiator(1, 1, levant_gains(10.0), discretization=discretization)
    x, v = 0.0, 0.0
    errors = []
    for k in range(int(6.0 / DT)):
        t = k * DT
        u, d = 3.0 * np.cos(t), 0.8 + 0.4 * np.sin(1.5 * t)
        diff.step(np.array([[x]]), np.array([[u]]), DT)
        if t >= 3.0:
            errors.append(abs(diff.z3[0, 0] - d))
        x, v = x + DT * v + 0.5 * DT * DT * (u + d), v + DT * (u + d)
    assert max(errors) < 0.1, max(errors)


def simulate_model(params, seconds: float, d_xi, d_eta, observer: FTSMO):
    """The model (1) with the mixer (2), Euler-integrated at DT/4, hovering under a PD on the true attitude
    and altitude (the test's stand-in for a pilot; the observer sees only the pose and the wrench)."""
    p = params
    M = mixer_matrix(p)
    xi1, xi2, eta1, eta2 = (np.zeros((1, 3)) for _ in range(4))
    xi1[0, 2] = 1.0
    history = []
    for k in range(int(seconds / DT)):
        t = k * DT
        thrust = p.mass * (p.g + 4.0 * (1.0 - xi1[0, 2]) - 3.0 * xi2[0, 2]) / (np.cos(eta1[0, 0]) * np.cos(eta1[0, 1]))
        torque = p.inertia * (-16.0 * eta1[0] - 8.0 * eta2[0])
        T = np.linalg.solve(M, np.r_[thrust, torque])
        applied = M @ T
        wrench = Wrench(applied[:1], applied[None, 1:])
        est = observer.step(Measurement(t, xi1.copy(), eta1.copy()), wrench, DT)
        est = StateEstimate(*(getattr(est, f.name).copy() for f in fields(StateEstimate)))  # a snapshot
        history.append((t, xi2.copy(), eta2.copy(), d_xi(t), d_eta(t), est))
        for j in range(4):
            tj = t + j * DT / 4
            a_xi = g_xi(eta1) * applied[0] / p.mass - [0, 0, p.g] - p.Lambda_xi * xi2 + d_xi(tj)
            a_eta = p.J_inv * applied[1:] + p.Xi * w_eta(eta2) - p.Lambda_eta * eta2 + d_eta(tj)
            xi1, eta1 = xi1 + DT / 4 * xi2, eta1 + DT / 4 * eta2
            xi2, eta2 = xi2 + DT / 4 * a_xi, eta2 + DT / 4 * a_eta
    return history


@pytest.mark.parametrize("discretization", DISCRETIZATIONS)
def test_ftsmo_converges_and_identifies_the_disturbance(params, discretization):
    """FT-SMO (6) with the thesis gains (delta = 10): velocities and the disturbances d_xi, d_eta of (1) are
    recovered after the finite-time transient (7). The disturbances are 0.3-0.6 m/s^2 (rad/s^2), so an observer
    that did not identify them would be off by that much."""
    d_xi = lambda t: np.array([[0.5 * np.sin(0.7 * t), -0.4, 0.3 * np.cos(0.5 * t)]])  # noqa: E731
    d_eta = lambda t: np.array([[0.4 * np.sin(t), -0.3, 0.6 * np.cos(0.8 * t)]])  # noqa: E731
    history = simulate_model(params, 8.0, d_xi, d_eta, FTSMO(params, 1, 10.0, 10.0, discretization=discretization))
    late = [h for h in history if h[0] >= 4.0]
    vel_err = max(np.abs(h[5].xi2 - h[1]).max() for h in late)
    rate_err = max(np.abs(h[5].eta2 - h[2]).max() for h in late)
    dxi_err = np.array([np.abs(h[5].xi3 - h[3]) for h in late])
    deta_err = np.array([np.abs(h[5].eta3 - h[4]) for h in late])
    assert vel_err < 5e-3 and rate_err < 5e-3, (vel_err, rate_err)
    # Explicit Euler makes xi3/eta3 chatter by about K3 h = 0.022: the mean error is small, the peak bounded
    # (the implicit discretization does not chatter and is well inside).
    assert dxi_err.mean() < 0.03 and dxi_err.max() < 0.1, (dxi_err.mean(), dxi_err.max())
    assert deta_err.mean() < 0.03 and deta_err.max() < 0.1, (deta_err.mean(), deta_err.max())


@pytest.mark.parametrize("n", [1, 3])
def test_ftsmo_state_has_a_leading_vehicle_axis(params, n):
    obs = FTSMO(params, n)
    meas = Measurement(0.0, np.zeros((n, 3)), np.zeros((n, 3)))
    est = obs.step(meas, Wrench(np.full(n, 4 * params.hover_thrust), np.zeros((n, 3))), DT)
    for field in ("xi1", "xi2", "xi3", "eta1", "eta2", "eta3"):
        assert getattr(est, field).shape == (n, 3)
