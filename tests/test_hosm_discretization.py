"""Implicit (backward) Euler discretization of the second-order sliding-mode differentiator (qfc/observers/hosm.py)
next to explicit Euler: the implicit scheme solves its generalized equation exactly, and on exact data it removes
the numerical chattering that explicit Euler's sign term leaves at h = 2 ms."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.observers.hosm import SecondOrderDifferentiator, levant_gains, solve_positive_cubic, spow

H = 0.002


def test_positive_cubic_root():
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 2, 200), rng.uniform(0, 2, 200)
    c = np.concatenate([[0.0, 1e-15], 10.0 ** rng.uniform(-12, 2, 198)])
    r = solve_positive_cubic(a, b, c)
    assert np.all(r >= 0)
    np.testing.assert_allclose(r**3 + a * r**2 + b * r, c, rtol=1e-9, atol=1e-15)


def test_implicit_step_satisfies_the_backward_euler_equations():
    """z(k) from the implicit step satisfies z(k) = z(k-1) + h f(z(k), y(k)) with a selection of Sgn(e(k))."""
    rng = np.random.default_rng(0)
    gains = levant_gains(10.0)
    k1, k2, k3 = gains
    d = SecondOrderDifferentiator(4, 5, gains, discretization="implicit")
    d.reset(rng.normal(size=(4, 5)))
    for scale in (1e-6, 1e-3, 1.0):  # inside and outside the discrete sliding set
        z1, z2, z3 = d.z1.copy(), d.z2.copy(), d.z3.copy()
        y, u = z1 + scale * rng.normal(size=(4, 5)), rng.normal(size=(4, 5))
        d.step(y, u, H)
        e = y - d.z1
        sgn = (d.z3 - z3) / (H * k3)
        assert np.all(np.abs(sgn) <= 1 + 1e-9)
        assert np.all((e == 0) | np.isclose(sgn, np.sign(e)))
        np.testing.assert_allclose(d.z2, z2 + H * (u + d.z3 + k2 * spow(e, 1 / 3)), atol=1e-12)
        np.testing.assert_allclose(d.z1, z1 + H * (d.z2 + k1 * spow(e, 2 / 3)), atol=1e-12)


def run(discretization: str, noise: float) -> tuple[float, float]:
    """Differentiate y = sin t + 0.2 sin 2t (|y'''| <= 2.6 < L = 10): RMS error of z3 against y'' and RMS of
    z3's step-to-step change, after 5 s."""
    t = np.arange(0.0, 10.0, H)
    y = np.sin(t) + 0.2 * np.sin(2 * t)
    ydd = -np.sin(t) - 0.8 * np.sin(2 * t)
    rng = np.random.default_rng(1)
    d = SecondOrderDifferentiator(1, 1, levant_gains(10.0), discretization)
    z3 = np.empty_like(t)
    for k in range(len(t)):
        d.step(np.array([[y[k] + noise * rng.standard_normal()]]), 0.0, H)
        z3[k] = d.z3[0, 0]
    m = t > 5.0
    return float(np.sqrt(np.mean((z3[m] - ydd[m]) ** 2))), float(np.sqrt(np.mean(np.diff(z3[m]) ** 2)))


def test_implicit_removes_numerical_chattering_on_exact_data():
    err_e, steps_e = run("euler", 0.0)
    err_i, steps_i = run("implicit", 0.0)
    # Explicit Euler's z3 jumps by h k3 = 0.022 every step; implicit settles in the discrete sliding set.
    assert steps_e == pytest.approx(H * 11.0, rel=0.05)
    assert steps_i < 0.3 * steps_e
    assert err_i < 0.3 * err_e


def test_both_schemes_converge_on_noisy_data():
    """With mocap-like noise the error is noise-driven for both; neither diverges."""
    for disc in ("euler", "implicit"):
        err, _ = run(disc, 3e-4)
        assert err < 0.3


def test_unknown_discretization_is_refused():
    with pytest.raises(ValueError, match="discretization"):
        SecondOrderDifferentiator(1, 1, levant_gains(10.0), discretization="rk4")


def test_default_is_explicit_euler():
    assert SecondOrderDifferentiator(1, 2, levant_gains(10.0)).discretization == "euler"
