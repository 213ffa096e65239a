"""Mixer (2) and its inverse with saturation (qfc/allocation.py): yaw is given up first, thrusts stay in
[0, T_max]."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.allocation import InverseMixer
from qfc.messages import Wrench
from qfc.model import mixer_matrix


def wrench_of(T: np.ndarray, p) -> np.ndarray:
    """(2) written out per rotor: (u_z, tau_phi, tau_theta, tau_psi) for T (N, 4)."""
    T1, T2, T3, T4 = T.T
    return np.column_stack([T1 + T2 + T3 + T4, p.L * (T3 - T4), p.L * (T1 - T2), p.K_tau * (T1 + T2 - T3 - T4)])


def as_wrench(w: np.ndarray) -> Wrench:
    return Wrench(w[:, 0].copy(), w[:, 1:4].copy())


def test_mixer_matrix_is_equation_2(params):
    rng = np.random.default_rng(0)
    T = rng.uniform(0, params.T_max, (200, 4))
    M = mixer_matrix(params)
    np.testing.assert_allclose(T @ M.T, wrench_of(T, params), rtol=0, atol=1e-12)
    assert np.linalg.matrix_rank(M) == 4


def test_inverse_recovers_feasible_thrusts_for_a_batch(params):
    rng = np.random.default_rng(1)
    T = rng.uniform(0.2, params.T_max - 0.2, (500, 4))
    out = InverseMixer(params).step(as_wrench(wrench_of(T, params)))
    assert out.thrust.shape == (500, 4)
    np.testing.assert_allclose(out.thrust, T, atol=1e-9)
    assert not out.saturated.any()


def test_large_yaw_moment_is_given_up_first(params):
    """Hover thrust with some roll and pitch and far too much yaw: u_z, tau_phi, tau_theta are kept exactly,
    the yaw moment is cut to the largest feasible one (a rotor sits on a bound) and keeps its sign."""
    hover = params.hover_thrust
    want = np.array([[4 * hover, 0.1, -0.15, 0.5], [4 * hover, -0.05, 0.2, -0.5]])
    out = InverseMixer(params).step(as_wrench(want))
    T = out.thrust
    assert out.saturated.all()
    assert np.all((T >= 0) & (T <= params.T_max))
    got = wrench_of(T, params)
    np.testing.assert_allclose(got[:, :3], want[:, :3], atol=1e-9)
    assert np.all(np.sign(got[:, 3]) == np.sign(want[:, 3]))
    assert np.all(np.abs(got[:, 3]) < np.abs(want[:, 3]))
    at_bound = np.isclose(T, 0.0, atol=1e-9) | np.isclose(T, params.T_max, atol=1e-9)
    assert at_bound.any(axis=1).all(), T


def test_infeasible_thrust_is_clipped_to_the_box(params):
    want = np.array([[5 * params.T_max, 0.0, 0.0, 0.01], [-3.0, 0.0, 0.0, 0.0], [1.0, 5.0, -5.0, 0.0]])
    out = InverseMixer(params).step(as_wrench(want))
    assert out.saturated.all()
    assert np.all((out.thrust >= 0) & (out.thrust <= params.T_max))
    np.testing.assert_allclose(out.thrust[0], params.T_max)
    np.testing.assert_allclose(out.thrust[1], 0.0)


@pytest.mark.parametrize("seed", [2, 3])
def test_random_wrenches_stay_in_the_box_and_keep_what_is_feasible(params, seed):
    rng = np.random.default_rng(seed)
    n = 20000
    w = np.column_stack([
        rng.uniform(-5, 5 * params.T_max, n),
        rng.uniform(-3, 3, n),
        rng.uniform(-3, 3, n),
        rng.uniform(-0.3, 0.3, n),
    ])
    out = InverseMixer(params).step(as_wrench(w))
    T = out.thrust
    assert np.all(np.isfinite(T))
    assert np.all((T >= 0) & (T <= params.T_max))
    # Where thrust, roll and pitch fit without any yaw, they are delivered exactly and yaw is only reduced.
    no_yaw = np.column_stack([w[:, :3], np.zeros(n)]) @ np.linalg.inv(mixer_matrix(params)).T
    fits = np.all((no_yaw >= 0) & (no_yaw <= params.T_max), axis=1)
    assert fits.sum() > 1000 and (~fits).sum() > 1000  # both cases are exercised
    got = wrench_of(T, params)
    np.testing.assert_allclose(got[fits, :3], w[fits, :3], atol=1e-9)
    yaw_ratio = got[fits, 3] / w[fits, 3]
    assert np.all((yaw_ratio >= -1e-9) & (yaw_ratio <= 1 + 1e-9))
    # Unsaturated rows are the plain inverse.
    free = ~out.saturated
    np.testing.assert_allclose(got[free], w[free], atol=1e-9)
