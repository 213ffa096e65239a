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


def test_reach_that_holds_changes_nothing(params):
    """A reach box wider than any allocation (lo 0, hi T_max) leaves the accommodated allocation as it was."""
    rng = np.random.default_rng(5)
    T = rng.uniform(0.5, 6.0, (200, 4))
    e = rng.uniform(0.5, 1.0, (200, 4))
    w = as_wrench(wrench_of(T * e, params))
    mixer = InverseMixer(params, saturation="collective", lag_horizon=0.02)
    plain = mixer.step(w, e, np.zeros(200, dtype=int))
    wide = (np.zeros((200, 4)), np.full((200, 4), params.T_max))
    reached = mixer.step(w, e, np.zeros(200, dtype=int), wide)
    np.testing.assert_array_equal(reached.thrust, plain.thrust)
    np.testing.assert_array_equal(reached.saturated, plain.saturated)


def test_a_lagging_weak_rotor_is_pushed_and_its_partner_set_against_what_it_delivers(params):
    """Rotor 2 at half effectiveness, its lag state 4.4 N: the instant allocation commands it 10 N and sets
    rotor 1 against the 5 N that promises; within reach (hi 6 N now, 3 N delivered) rotor 2 keeps its 10 N,
    rotor 1 is set 2 N lower, and the pitch moment the rotors can deliver is the demanded one."""
    e = np.array([[1.0, 0.5, 1.0, 1.0]])
    demanded = np.array([[4.0, 5.0, 4.5, 4.5]])  # delivered thrusts the wrench asks for
    w = as_wrench(wrench_of(demanded, params))
    w.torque[:, 2] = 0.0  # no yaw: the rows to compare are roll and pitch
    mixer = InverseMixer(params, saturation="collective", lag_horizon=0.02)
    plain = mixer.step(w, e, np.zeros(1, dtype=int))
    lo, hi = np.array([[1.5, 3.0, 2.0, 2.0]]), np.array([[6.0, 6.0, 6.0, 6.0]])
    out = mixer.step(w, e, np.zeros(1, dtype=int), (lo, hi))
    assert plain.thrust[0, 1] == pytest.approx(10.0)
    assert out.thrust[0, 1] == pytest.approx(plain.thrust[0, 1])  # the instant allocation's T_max: as fast as it goes
    delivered = out.thrust * e
    delivered[0, 1] = e[0, 1] * hi[0, 1]  # what rotor 2 reaches, not what it is sent
    assert np.all(delivered[0, [0, 2, 3]] >= e[0, [0, 2, 3]] * lo[0, [0, 2, 3]] - 1e-9)
    assert np.all(delivered[0, [0, 2, 3]] <= e[0, [0, 2, 3]] * hi[0, [0, 2, 3]] + 1e-9)
    got, want = wrench_of(delivered, params)[0], wrench_of(demanded, params)[0]
    assert got[2] == pytest.approx(want[2], abs=1e-9)  # pitch kept
    assert got[1] == pytest.approx(want[1], abs=1e-9)  # roll kept
    assert out.thrust[0, 0] == pytest.approx(plain.thrust[0, 0] - 2.0, abs=1e-9)
    assert out.saturated[0]


def test_a_rotor_held_at_its_lower_reach_is_commanded_off_and_the_others_follow_what_it_delivers(params):
    """Rotor 1 asked for 1 N while its lag keeps it at 2.5 N or more: it is commanded 0 (it falls as fast as it
    can), and rotor 2 is raised against the 2.5 N so that pitch is kept."""
    e = np.array([[1.0, 0.5, 1.0, 1.0]])
    demanded = np.array([[1.0, 3.0, 4.5, 4.5]])
    w = as_wrench(wrench_of(demanded, params))
    w.torque[:, 2] = 0.0
    lo, hi = np.array([[2.5, 4.0, 3.0, 3.0]]), np.array([[7.0, params.T_max, 7.0, 7.0]])
    mixer = InverseMixer(params, saturation="collective", lag_horizon=0.02)
    plain = mixer.step(w, e, np.zeros(1, dtype=int))
    out = mixer.step(w, e, np.zeros(1, dtype=int), (lo, hi))
    assert out.thrust[0, 0] == 0.0 < plain.thrust[0, 0]
    delivered = out.thrust * e
    delivered[0, 0] = lo[0, 0]
    got, want = wrench_of(delivered, params)[0], wrench_of(demanded, params)[0]
    assert got[2] == pytest.approx(want[2], abs=1e-9)
    assert out.thrust[0, 1] > plain.thrust[0, 1]
