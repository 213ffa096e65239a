"""Controllers: the attitude laws (14)-(19) on a double integrator with a bounded disturbance, the attitude
controller (11b) on the rotational model (1b), and the position PID's Hurwitz check (13)."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.config import ConfigError, Section
from qfc.controllers.attitude import (
    CTC_TABLE_2,
    LAWS,
    NTSMC_TABLE_4,
    SUPER_TWISTING_TABLE,
    AttitudeController,
    CTCLaw,
    gains_from_rule,
)
from qfc.controllers.position import PositionPID, pid_is_hurwitz
from qfc.messages import AttitudeReference, Measurement, StateEstimate
from qfc.model import w_eta

DT = 0.002
E0 = np.array([[0.3, -0.2, 0.1], [-0.25, 0.15, 0.05]])  # two vehicles, three axes


def sinusoid_disturbance(t: float) -> np.ndarray:
    """Bounded (|d| <= 0.5) with a bounded derivative (|d'| <= 0.3): what the sliding-mode laws reject."""
    return 0.2 + 0.3 * np.sin(t + np.array([[0.0, 1.0, 2.0], [0.5, 1.5, 2.5]]))


def fly_double_integrator(law, seconds: float, disturbance) -> tuple[np.ndarray, np.ndarray]:
    """e'' = tau_bar + d(t) per axis, the law sampled every DT with tau_bar held (exact zero-order hold).
    Returns the error and its rate over the last second, (steps, N, 3) each."""
    e, eps = E0.copy(), np.zeros_like(E0)
    tail_e, tail_eps = [], []
    n = int(seconds / DT)
    for k in range(n):
        t = k * DT
        u = law.step(e, eps, DT) + disturbance(t)
        e, eps = e + DT * eps + 0.5 * DT * DT * u, eps + DT * u
        if k >= n - int(1.0 / DT):
            tail_e.append(e)
            tail_eps.append(eps)
    return np.array(tail_e), np.array(tail_eps)


ONE = np.ones(3)
CASES = {
    # law: gains (n_gains, 3) from the thesis's tables where there is one
    "ctc": gains_from_rule(CTC_TABLE_2[1], ONE),
    # zeta = 4 (k1 = 10): with zeta = 1 (k1 = 20) the terminal surface e = -k1 [eps]^(3/2) is still 5 mm
    # from the origin after 12 s (it gets there by 20 s).
    "ntsmc": gains_from_rule(NTSMC_TABLE_4[1], 4.0 * ONE),
    "sta": np.vstack([2.0 * ONE, gains_from_rule(SUPER_TWISTING_TABLE, 4.0 * ONE)]),
    "stsmc": np.vstack([2.0 * ONE, gains_from_rule(SUPER_TWISTING_TABLE, 4.0 * ONE)]),
}


@pytest.mark.parametrize("name", sorted(CASES))
def test_sliding_mode_laws_reject_a_bounded_disturbance(name):
    law = LAWS[name](CASES[name], len(E0))
    e, eps = fly_double_integrator(law, 12.0, sinusoid_disturbance)
    # Without the law e would grow as t^2 / 10; the disturbance alone would leave |e| of order 0.1.
    assert np.abs(e).max() < 2e-3, (name, np.abs(e).max())
    assert np.abs(eps).max() < 2e-2, (name, np.abs(eps).max())


def test_ctc_converges_to_sampling_accuracy():
    law = CTCLaw(gains_from_rule(CTC_TABLE_2[1], ONE), len(E0))
    e, _ = fly_double_integrator(law, 12.0, sinusoid_disturbance)
    assert np.abs(e).max() < 2e-4, np.abs(e).max()


def test_ctc_integral_term_identifies_the_disturbance():
    """In the sliding mode the CTC's integral state v carries -d (the law compensates it)."""
    law = CTCLaw(gains_from_rule(CTC_TABLE_2[1], ONE), len(E0))
    fly_double_integrator(law, 12.0, lambda t: np.full((2, 3), 0.4))
    np.testing.assert_allclose(law.v, -0.4, atol=0.05)


def test_pid_law_rejects_a_constant_disturbance_and_bounds_a_varying_one():
    gains = np.array([8.0, 12.0, 6.0])  # triple pole at -2: k3 k2 > k1 (15)
    e, _ = fly_double_integrator(LAWS["pid"](gains, len(E0)), 12.0, lambda t: np.full((2, 3), 0.5))
    assert np.abs(e).max() < 1e-3
    e, _ = fly_double_integrator(LAWS["pid"](gains, len(E0)), 12.0, sinusoid_disturbance)
    assert np.abs(e).max() < 0.05


@pytest.mark.parametrize("name", sorted(LAWS))
def test_laws_refuse_non_positive_gains(name):
    n = LAWS[name].n_gains
    with pytest.raises(ValueError):
        LAWS[name](np.r_[np.ones(n - 1), -1.0], 1)
    with pytest.raises(ValueError):
        LAWS[name](np.ones(n + 1), 1)


def test_attitude_controller_11b_on_the_rotational_model(params):
    """(11b) inverts the model (1b): with the true rates and disturbance as the estimate, the closed loop is
    e'' = tau_bar, and the CTC drives roll, pitch and yaw to a moving reference."""
    p = params
    ctrl = AttitudeController(p, CTCLaw(gains_from_rule(CTC_TABLE_2[1], ONE), 1))
    eta1 = np.array([[0.2, -0.1, 0.5]])
    eta2 = np.zeros((1, 3))
    worst = 0.0
    n = int(10.0 / DT)
    for k in range(n):
        t = k * DT
        ref = AttitudeReference(np.array([4 * p.hover_thrust]),
                                np.array([[0.1 * np.sin(t), 0.05 * np.cos(t), 0.2 * t]]),
                                np.array([[0.1 * np.cos(t), -0.05 * np.sin(t), 0.2]]),
                                np.array([[-0.1 * np.sin(t), -0.05 * np.cos(t), 0.0]]))
        d_eta = np.array([[0.5, -0.3 * np.sin(t), 0.2]])
        est = StateEstimate(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), eta1, eta2, d_eta)
        tau = ctrl.step(ref, est, Measurement(t, np.zeros((1, 3)), eta1), DT)
        if k >= n - int(1.0 / DT):
            worst = max(worst, float(np.abs(eta1 - ref.angles).max()))
        for _ in range(10):  # the model (1b) between samples, tau held
            acc = p.J_inv * tau + p.Xi * w_eta(eta2) - p.Lambda_eta * eta2 + d_eta
            eta1, eta2 = eta1 + DT / 10 * eta2, eta2 + DT / 10 * acc
    assert worst < 2e-3, worst


@pytest.mark.parametrize("gains, hurwitz", [
    ((0.006, 0.08, 0.06), False),  # the thesis's printed hardware gains (2.3.3): 0.08 * 0.06 < 0.006
    ((1.0, 3.0, 3.0), True),       # triple pole at -1
    ((8.0, 12.0, 6.0), True),      # triple pole at -2
    ((1.0, 1.0, 1.0), False),      # k_p k_d = k_i: a pair on the imaginary axis
    ((0.0, 1.0, 1.0), False),      # k_i = 0: a pole at the origin
    ((1.0, 3.0, -3.0), False),
])
def test_pid_hurwitz_check_13(gains, hurwitz):
    assert pid_is_hurwitz(*gains) is hurwitz
    ki, kp, kd = gains
    A = np.array([[0, 1, 0], [0, 0, 1], [-ki, -kp, -kd]], dtype=float)
    assert bool(np.linalg.eigvals(A).real.max() < 0) is hurwitz


def test_position_pid_refuses_the_thesis_printed_gains(params):
    with pytest.raises(ValueError, match="Hurwitz"):
        PositionPID(params, 1, [0.006] * 3, [0.08] * 3, [0.06] * 3)
    section = Section({"type": "pid", "ki": 0.006, "kp": 0.08, "kd": 0.06}, "test.toml", ("position_controller",))
    with pytest.raises(ConfigError) as info:
        PositionPID.from_config(section, params, 1, DT)
    message = str(info.value)
    assert "position_controller" in message and "ki/kp/kd" in message and "\n" not in message
    # One bad axis is enough to refuse.
    with pytest.raises(ValueError, match="for z"):
        PositionPID(params, 1, [1.0, 1.0, 0.006], [3.0, 3.0, 0.08], [3.0, 3.0, 0.06])
    PositionPID(params, 1, [1.0, 1.0, 8.0], [3.0, 3.0, 12.0], [3.0, 3.0, 6.0])  # the default gains load
