"""Fault isolation (Algorithms 1 and 2), the sigma functions (42), rho and lambda (43), identification (45)
and the test function / persistence of Ch. 3.8, on hand-made residuals."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.diagnosers import isolation as iso
from qfc.diagnosers.isolation import DisturbanceBounds
from qfc.diagnosers.testfunction import MovingAverage, Persistence, Trend
from qfc.model import mixer_matrix

# Bounds per channel (z, phi, theta, psi): D = (0.1, 0.2, 0.3, 0.05).
BOUNDS = DisturbanceBounds(np.array([-0.1, -0.2, -0.1, -0.05]), np.array([0.05, 0.1, 0.3, 0.04]))


def residuals_76(params, f: np.ndarray, d: np.ndarray, cc: float = 1.0) -> np.ndarray:
    """(76): chi3 = d - zeta M f for one vehicle, f (4,) in N, d (4,)."""
    zeta = np.array([cc / params.mass, *params.J_inv])
    return (d - zeta * (mixer_matrix(params) @ f))[None, :]


def alarms_for(params, mu: np.ndarray, cc: float = 1.0) -> np.ndarray:
    cc_arr = np.full(mu.shape[0], cc)
    sig = iso.sigma(mu, BOUNDS)
    rho, lam = iso.rho_lambda(mu, sig, BOUNDS.D, cc_arr, params)
    return iso.isolate(mu, BOUNDS.D, rho, lam)[0]


def test_bounds_give_D_as_largest_magnitude():
    assert np.allclose(BOUNDS.D, [0.1, 0.2, 0.3, 0.05])


def test_sigma_42_cases():
    mu = np.array([[-0.05, 0.1, -0.2, 0.01],     # nothing exceeds: all zero
                   [-0.5, 0.5, 0.5, 0.5],        # all exceed, positive (z takes the lower bound anyway)
                   [0.5, -0.5, -0.5, -0.5]])     # all exceed, negative
    s = iso.sigma(mu, BOUNDS)
    assert np.all(s[0] == 0.0)
    assert np.allclose(s[1], [-0.1, 0.1, 0.3, 0.04])
    assert np.allclose(s[2], [-0.1, -0.2, -0.1, -0.05])


def test_rho_is_the_unmasked_identification_45(params):
    rng = np.random.default_rng(4)
    mu = rng.normal(size=(5, 4))
    cc = np.cos(rng.uniform(-0.3, 0.3, 5)) * np.cos(rng.uniform(-0.3, 0.3, 5))
    sig = iso.sigma(mu, BOUNDS)
    rho, _ = iso.rho_lambda(mu, sig, BOUNDS.D, cc, params)
    f_hat = iso.identify(np.ones((5, 4), dtype=bool), mu, sig, cc, params)
    assert np.allclose(rho, f_hat)
    assert np.all(iso.identify(np.zeros((5, 4), dtype=bool), mu, sig, cc, params) == 0.0)


def test_identification_recovers_f_when_sigma_equals_d(params):
    # f = (0.9, 0, 1.3, 0): chi_z < 0, chi_phi < 0, chi_theta < 0 and chi_psi > 0, so sigma picks
    # (lower_z, lower_phi, lower_theta, upper_psi); with d at exactly those values (45) is exact (79).
    f = np.array([0.9, 0.0, 1.3, 0.0])
    d = np.array([BOUNDS.lower[0], BOUNDS.lower[1], BOUNDS.lower[2], BOUNDS.upper[3]])
    mu = residuals_76(params, f, d)
    sig = iso.sigma(mu, BOUNDS)
    assert np.all(iso.exceeds(mu, BOUNDS.D))
    assert np.allclose(sig[0], d)
    f_hat = iso.identify(np.ones((1, 4), dtype=bool), mu, sig, np.ones(1), params)
    assert np.allclose(f_hat[0], f)
    # With d inside the bounds but away from them, the error is (79): M^-1 zeta^-1 (d - sigma).
    d2 = d * 0.5
    mu2 = residuals_76(params, f, d2)
    sig2 = iso.sigma(mu2, BOUNDS)
    f_hat2 = iso.identify(np.ones((1, 4), dtype=bool), mu2, sig2, np.ones(1), params)
    error = np.linalg.inv(mixer_matrix(params)) @ (np.array([params.mass, *params.inertia]) * (d2 - sig2[0]))
    assert np.allclose(f - f_hat2[0], error)
    assert not np.allclose(error, 0.0)


def test_detection_40_per_channel():
    mu = np.array([[0.09, 0.19, 0.29, 0.049], [0.09, 0.19, 0.31, 0.0], [-0.11, 0.0, 0.0, 0.0]])
    assert iso.detect(mu, BOUNDS.D).tolist() == [False, True, True]


# Algorithm 1 (rotors 1, 2, decided on chi_theta) and Algorithm 2 (rotors 3, 4, on chi_phi): every branch.
@pytest.mark.parametrize(
    "name, mu_n, rho_neg, rho_pos, lam, expected",
    [
        ("line 1-2: mu < -D, rho_pos > 0", -1.0, -5.0, 0.2, -1.0, (True, True)),
        ("line 1-3: mu < -D, rho_pos <= 0", -1.0, 5.0, -0.2, 5.0, (True, False)),
        ("line 5-6: mu > D, rho_neg > 0", 1.0, 0.2, -5.0, -1.0, (True, True)),
        ("line 5-7: mu > D, rho_neg <= 0", 1.0, -0.2, 5.0, 5.0, (False, True)),
        ("line 9: |mu| < D, lambda > 0", 0.1, 5.0, 5.0, 0.3, (True, True)),
        ("line 10: |mu| < D, lambda <= 0", 0.1, 5.0, 5.0, -0.3, (False, False)),
        ("line 10: |mu| = D is neither > D nor < D", 0.3, 5.0, 5.0, 5.0, (False, False)),
    ],
)
def test_algorithm_branches(name, mu_n, rho_neg, rho_pos, lam, expected):
    a_neg, a_pos = iso.algorithm_pair(np.array([mu_n]), 0.3, np.array([rho_neg]), np.array([rho_pos]),
                                      np.array([lam]))
    assert (bool(a_neg[0]), bool(a_pos[0])) == expected, name


def test_algorithms_route_to_the_right_rotors():
    # theta decides rotors 1, 2 (rho1, rho2, lambda1); phi decides 3, 4 (rho3, rho4, lambda2).
    D = BOUNDS.D
    mu = np.array([[0.0, 0.0, -1.0, 0.0]])
    rho = np.array([[1.0, -1.0, 1.0, 1.0]])
    lam = np.array([[-1.0, 1.0]])
    # theta negative -> A1; rho2 < 0 -> not A2; phi inside and lambda2 > 0 -> A3 = A4 = 1 (line 9 of Alg. 2).
    assert iso.isolate(mu, D, rho, lam)[0].tolist() == [True, False, True, True]
    mu = np.array([[0.0, 1.0, 0.0, 0.0]])
    rho = np.array([[1.0, 1.0, -1.0, 1.0]])
    # phi positive -> A4 (Alg. 2 line 5), rho3 < 0 -> not A3; theta inside and lambda1 > 0 -> A1 = A2 = 1.
    assert iso.isolate(mu, D, rho, lam * -1)[0].tolist() == [True, True, False, True]


@pytest.mark.parametrize(
    "f, expected",
    [
        ([1.0, 0.0, 0.0, 0.0], [True, False, False, False]),  # Alg. 1 line 1 (chi_theta < 0), rho2 < 0
        ([0.0, 1.0, 0.0, 0.0], [False, True, False, False]),  # Alg. 1 line 5
        ([0.0, 0.0, 1.0, 0.0], [False, False, True, False]),  # Alg. 2 line 1 (chi_phi < 0)
        ([0.0, 0.0, 0.0, 1.0], [False, False, False, True]),  # Alg. 2 line 5
        ([0.8, 1.3, 0.0, 0.0], [True, True, False, False]),   # Alg. 1 line 5 + line 6 (rho1 > 0)
        ([1.3, 0.8, 0.0, 0.0], [True, True, False, False]),   # Alg. 1 line 1 + line 2 (rho2 > 0)
        ([1.0, 1.0, 0.0, 0.0], [True, True, False, False]),   # Alg. 1 line 9 (chi_theta cancels)
        ([0.0, 0.0, 1.0, 1.0], [False, False, True, True]),   # Alg. 2 line 9
        ([1.0, 0.0, 0.0, 1.2], [True, False, False, True]),   # one fault per pair
    ],
)
def test_faults_through_76_are_isolated(params, f, expected):
    mu = residuals_76(params, np.array(f), np.zeros(4))
    assert alarms_for(params, mu).tolist() == expected


def test_no_fault_no_alarm(params):
    rng = np.random.default_rng(7)
    for _ in range(50):
        d = rng.uniform(BOUNDS.lower, BOUNDS.upper)
        mu = residuals_76(params, np.zeros(4), d)
        assert not iso.detect(mu, BOUNDS.D)[0]
        assert not alarms_for(params, mu).any()


def test_moving_average_matches_the_window_mean():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(1200, 2, 3))
    ma = MovingAverage(2, 3, 500)
    for k in range(len(x)):
        out = ma.step(x[k])
        lo = max(0, k - 499)
        assert np.allclose(out, x[lo:k + 1].mean(axis=0))


def test_persistence_needs_the_condition_to_hold():
    p = Persistence(1, 1, 100)
    seq = [True] * 99 + [False] + [True] * 100
    out = [bool(p.step(np.array([[c]]))[0, 0]) for c in seq]
    assert not any(out[:199])  # 99 samples, a break, then the 100th sample of the new run flips it
    assert out[199]
    # Switching off needs 100 samples of the condition being false, too.
    out = [bool(p.step(np.array([[False]]))[0, 0]) for _ in range(100)]
    assert all(out[:99]) and not out[99]


def test_worst_case_tests_never_blame_a_healthy_rotor(params):
    # rho_i, lambda of the worst-case form are the smallest f_i (f pair sum) over every d inside the bounds:
    # with rotor i healthy they cannot be positive, whatever the disturbance and the other faults.
    rng = np.random.default_rng(3)
    for _ in range(300):
        f = rng.uniform(0.0, 1.5, 4) * (rng.uniform(size=4) < 0.5)
        d = rng.uniform(BOUNDS.lower, BOUNDS.upper)
        cc = float(np.cos(rng.uniform(-0.3, 0.3)) * np.cos(rng.uniform(-0.3, 0.3)))
        mu = residuals_76(params, f, d, cc)
        rho, lam = iso.rho_lambda_worst_case(mu, BOUNDS, np.array([cc]), params)
        assert np.all(rho[0][f == 0] <= 1e-12)
        assert rho[0][f > 0].size == 0 or np.all(rho[0][f > 0] <= f[f > 0] + 1e-12)  # a lower bound of f_i
        if f[0] == f[1] == 0:
            assert lam[0, 0] <= 1e-12
        if f[2] == f[3] == 0:
            assert lam[0, 1] <= 1e-12


def test_thesis_lambda_can_blame_a_healthy_pair_with_two_sided_bounds(params):
    # Rotors 1, 2 faulty, 3, 4 healthy; d_psi at its upper bound while chi_psi < 0 makes sigma_psi the lower
    # bound: lambda_2 of (43f) is then positive by min(|d_lower_psi|, |d_upper_psi|) Jz / (2 K_tau) less what the
    # -D_z term takes away (d_z at its lower bound: D_z m / 2).
    f = np.array([1.0, 1.2, 0.0, 0.0])
    d = np.array([BOUNDS.lower[0], 0.0, 0.0, BOUNDS.upper[3]])
    mu = residuals_76(params, f, d)
    sig = iso.sigma(mu, BOUNDS)
    _, lam = iso.rho_lambda(mu, sig, BOUNDS.D, np.ones(1), params)
    _, lam_wc = iso.rho_lambda_worst_case(mu, BOUNDS, np.ones(1), params)
    expected = 0.04 * params.Jz / (2 * params.K_tau) - 0.1 * params.mass / 2
    assert lam[0, 1] == pytest.approx(expected) and expected > 0
    assert lam_wc[0, 1] <= 1e-12  # exactly 0 here: d sits on the bounds the worst case takes


def test_confirm_needs_rho_for_the_rotor_a_sign_names():
    # Lines 1 and 5 name a rotor by the residual's sign; with ``confirm`` (the worst-case tests) that rotor's
    # rho must be positive too, so an overshoot of the residual while the observers settle names nobody.
    mu = np.array([-1.0, 1.0, -1.0, 1.0])
    rho_neg = np.array([1.0, 1.0, -1.0, 1.0])
    rho_pos = np.array([-1.0, 1.0, -1.0, -1.0])
    lam = np.zeros(4)
    a_neg, a_pos = iso.algorithm_pair(mu, 0.5, rho_neg, rho_pos, lam)
    assert a_neg.tolist() == [True, True, True, True] and a_pos.tolist() == [False, True, False, True]
    a_neg, a_pos = iso.algorithm_pair(mu, 0.5, rho_neg, rho_pos, lam, confirm=True)
    assert a_neg.tolist() == [True, True, False, True]  # line 1 needs rho_neg > 0; line 6 as before
    assert a_pos.tolist() == [False, True, False, False]  # line 5 needs rho_pos > 0


def test_trend_is_the_change_over_the_horizon():
    tr = Trend(1, 1, 3)
    out = [float(tr.step(np.array([[x]]))[0, 0]) for x in [1.0, 2.0, 4.0, 7.0, 11.0, 16.0]]
    assert out == [0.0, 1.0, 3.0, 6.0, 9.0, 12.0]  # x(t) - x(t - 3), the first sample standing in before


def test_allowances_only_lower_rho_and_lambda(params):
    # The trend and the model uncertainty widen what the residuals leave open: they can withhold an alarm,
    # never raise one, and with neither the test is the plain worst case.
    rng = np.random.default_rng(5)
    for _ in range(200):
        f = rng.uniform(0.0, 1.5, 4) * (rng.uniform(size=4) < 0.5)
        mu = residuals_76(params, f, rng.uniform(BOUNDS.lower, BOUNDS.upper))
        trend = rng.normal(0.0, 0.3, (1, 4))
        cc = np.ones(1)
        plain = iso.rho_lambda_worst_case(mu, BOUNDS, cc, params)
        same = iso.rho_lambda_worst_case(mu, BOUNDS, cc, params, np.zeros((1, 4)), 0.0)
        wide = iso.rho_lambda_worst_case(mu, BOUNDS, cc, params, trend, 0.05)
        for a, b, c in zip(plain, same, wide, strict=True):
            assert np.allclose(a, b)
            assert np.all(c <= a + 1e-12)


def test_trend_covers_a_lagging_yaw_residual(params):
    # Rotor 1 faulty: z, phi, theta residuals have converged, yaw is at 40 % of its step and still moving
    # (it lags 0.2-0.3 s in flight). The plain worst case blames the healthy pair 3, 4 (lambda_2 > 0, line 9
    # of Algorithm 2); with the yaw channel allowed to reach where its trend heads, it does not.
    f = np.array([1.5, 0.0, 0.0, 0.0])
    final = residuals_76(params, f, np.zeros(4))
    lagging = final.copy()
    lagging[0, 3] *= 0.4
    trend = np.zeros((1, 4))
    trend[0, 3] = 0.6 * final[0, 3]
    _, lam_plain = iso.rho_lambda_worst_case(lagging, BOUNDS, np.ones(1), params)
    rho, lam = iso.rho_lambda_worst_case(lagging, BOUNDS, np.ones(1), params, trend)
    assert lam_plain[0, 1] > 0
    assert lam[0, 1] <= 0 and np.all(rho[0, 1:] <= 0)
    assert rho[0, 0] > 0  # rotor 1 is still isolated


def test_model_uncertainty_covers_a_weaker_signature(params):
    # Rotors 1, 2 faulty and their yaw signature 10 % weaker than the model's K_tau/Jz: plain worst case blames
    # the healthy pair 3, 4 (the error outgrows these wide bounds at 4 N per rotor); a relative uncertainty of
    # the signature of 12 % does not.
    f = np.array([4.0, 4.0, 0.0, 0.0])
    mu = residuals_76(params, f, np.zeros(4))
    mu[0, 3] *= 0.90
    _, lam_plain = iso.rho_lambda_worst_case(mu, BOUNDS, np.ones(1), params)
    rho, lam = iso.rho_lambda_worst_case(mu, BOUNDS, np.ones(1), params, None, 0.12)
    assert lam_plain[0, 1] > 0
    assert lam[0, 1] <= 0 and np.all(rho[0, :2] > 0)
