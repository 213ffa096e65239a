"""AEM (27) with GSTO observers (25): the LMIs (31), (32) solved with cvxpy are satisfied by the solved matrices,
the printed (32a) is infeasible (erratum in qfc/controllers/aem_synthesis.py), the GSTO converges on the model,
and the AEM loop (observer + (27b)) stabilizes the attitude error dynamics."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.config import ConfigError, Section
from qfc.controllers import aem_synthesis as syn
from qfc.controllers.aem import AEMAttitude, AEMPosition
from qfc.messages import AttitudeReference, Measurement, Wrench
from qfc.model import w_eta
from qfc.observers.gsto import GSTO

DT = 0.002


@pytest.fixture(scope="module")
def synthesis() -> syn.AEMSynthesis:
    return syn.synthesize()


def test_solved_matrices_satisfy_the_lmis(synthesis):
    s, p = synthesis, synthesis.params
    # Recompute each left-hand side from the solved matrices with numpy, independently of cvxpy's constraints.
    lhs = {
        "31a": syn.observer_lmi_matrix(s.observer_xi.P, s.observer_xi.Y, p.gamma_xi, p.alpha_xi, p.q_xi * np.eye(3)),
        "31b": syn.observer_lmi_matrix(s.observer_eta.P, s.observer_eta.Y, p.gamma_eta, p.alpha_eta,
                                       p.q_eta * np.eye(3)),
        "32a": syn.controller_lmi_matrix(s.controller_xi.P_bar, s.controller_xi.Y_bar, p.alpha_bar_xi,
                                         np.array(p.lambda_xi), p.q_xi * np.eye(3),
                                         (p.alpha_bar_xi - p.gamma_bar_xi**2) * s.controller_xi.S),
        "32c": syn.controller_lmi_matrix(s.controller_eta.P_bar, s.controller_eta.Y_bar, p.alpha_bar_eta,
                                         np.array(p.lambda_eta), p.q_eta * np.eye(3),
                                         (p.alpha_bar_eta - p.gamma_eta**2) * s.controller_eta.S),
        "32d": syn.coupling_lmi_matrix(s.controller_eta.P_bar, s.controller_eta.S),
        "32d_xi": syn.coupling_lmi_matrix(s.controller_xi.P_bar, s.controller_xi.S),
    }
    for name, M in lhs.items():
        assert syn.max_eig(M) <= 0.0, name
    for M in (s.observer_xi.P, s.observer_eta.P, s.controller_xi.P_bar, s.controller_eta.P_bar,
              s.controller_xi.S, s.controller_eta.S):
        assert np.min(np.linalg.eigvalsh((M + M.T) / 2)) > 0
    assert p.alpha_bar_xi > p.gamma_bar_xi**2 and p.alpha_bar_eta > p.gamma_eta**2  # (32b), (32d)
    # The gains are what the solution says: L = P^-1 Y, K = Y_bar P_bar^-1.
    L = np.linalg.solve(s.observer_xi.P, s.observer_xi.Y)
    np.testing.assert_allclose([L[0, 0], L[1, 0]], [s.observer_xi.k1[0], s.observer_xi.k2[0]])
    np.testing.assert_allclose(s.controller_eta.K @ s.controller_eta.P_bar, s.controller_eta.Y_bar, atol=1e-6)


def test_gains_are_stabilizing_and_diagonal(synthesis):
    for obs in (synthesis.observer_xi, synthesis.observer_eta):
        assert np.all(obs.k1 > 0) and np.all(obs.k2 > 0)
        np.testing.assert_allclose(obs.k1, obs.k1[0], rtol=1e-3)  # the three channels are the same problem
    A, B = syn.double_integrator()
    for ctl in (synthesis.controller_xi, synthesis.controller_eta):
        assert np.all(np.linalg.eigvals(A + B @ ctl.K).real < 0)
        off = ctl.K.copy()
        off[:, :3] -= np.diag(np.diag(ctl.K[:, :3]))
        off[:, 3:] -= np.diag(np.diag(ctl.K[:, 3:]))
        assert np.max(np.abs(off)) < 1e-4 * np.max(np.abs(ctl.K))


def test_printed_32a_is_infeasible():
    p = syn.AEMParameters()
    with pytest.raises(RuntimeError, match="infeasible"):
        syn.solve_controller_lmi(p.alpha_bar_xi, np.array(p.lambda_xi), p.q_xi, gamma=None)


def test_a_perturbed_solution_violates_the_check(synthesis):
    """The check is not vacuous: scaling P_bar down breaks (32d)."""
    s = synthesis
    assert syn.max_eig(syn.coupling_lmi_matrix(0.1 * s.controller_eta.P_bar, s.controller_eta.S)) > 0


def test_synth_writes_a_config_that_loads(tmp_path, synthesis, params):
    import tomllib

    text = syn.config_text(synthesis)
    cfg = tomllib.loads(text)
    pos = AEMPosition.from_config(Section(cfg["position_controller"], "aem.toml", ("position_controller",)),
                                  params, 1, DT)
    np.testing.assert_allclose(pos.K, synthesis.controller_xi.K, rtol=1e-5, atol=1e-9)
    gsto = GSTO.from_config(Section(cfg["observer"], "aem.toml", ("observer",)), params, 1, DT)
    np.testing.assert_allclose(gsto.k1[:3], synthesis.observer_xi.k1, rtol=1e-5)


def test_aem_refuses_a_destabilizing_gain(params):
    bad = {"type": "aem", "K": [[0.5, 0, 0, -1, 0, 0], [0, 0.5, 0, 0, -1, 0], [0, 0, 0.5, 0, 0, -1]]}
    with pytest.raises(ConfigError, match="K"):
        AEMAttitude.from_config(Section(bad, "x.toml", ("attitude_controller",)), params, 1, DT)
    with pytest.raises(ConfigError, match="K"):
        AEMAttitude.from_config(Section({"type": "aem", "K": [[1, 2]]}, "x.toml", ("attitude_controller",)),
                                params, 1, DT)


def rotational_plant_step(eta1, eta2, tau, d, p):
    acc = p.J_inv * tau + p.Xi * w_eta(eta2) - p.Lambda_eta * eta2 + d
    return eta1 + DT * eta2, eta2 + DT * acc


def fly_attitude(p, K, k_eta, amplitude: float):
    n = 2
    ctl = AEMAttitude(p, K)
    obs = GSTO(p, n, k_eta=k_eta)
    eta1 = np.array([[0.3, -0.2, 0.25], [-0.25, 0.15, 0.1]])
    eta2 = np.zeros((n, 3))
    ref = AttitudeReference(np.full(n, p.mass * p.g), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)))
    wrench = Wrench(np.full(n, p.mass * p.g), np.zeros((n, 3)))
    steps = int(30.0 / DT)
    err, rate_err = np.empty(steps), np.empty(steps)
    for k in range(steps):
        meas = Measurement(k * DT, np.zeros((n, 3)), eta1.copy())
        est = obs.step(meas, wrench, DT)
        tau = ctl.step(ref, est, meas, DT)
        wrench = Wrench(wrench.thrust, tau)
        d = amplitude * np.sin(0.5 * k * DT + np.array([0.0, 1.0, 2.0]))
        eta1, eta2 = rotational_plant_step(eta1, eta2, tau, d, p)
        err[k] = np.max(np.abs(eta1))
        rate_err[k] = np.max(np.abs(eta2 - est.eta2))
    return err, rate_err


def test_aem_with_gsto_stabilizes_the_attitude_error_dynamics(params, synthesis):
    """(24c) closed with (25b) and (27b) from a 0.3 rad error: without disturbance the error converges to zero;
    with a bounded, slow disturbance d it enters and stays in the neighbourhood |e| ~ |d| / |k_position| that a
    linear law without disturbance compensation leaves (the attractive ellipsoid's job), never more."""
    K = synthesis.controller_eta.K
    k_eta = (synthesis.observer_eta.k1, synthesis.observer_eta.k2)
    err, rate_err = fly_attitude(params, K, k_eta, 0.0)
    assert err[0] > 0.2
    assert np.max(err[int(25.0 / DT):]) < 0.01 * err[0]
    # The rate estimate converges up to explicit Euler's chattering, one step of the sign term: h k2 / 2.
    assert np.max(rate_err[int(5.0 / DT):]) < 1.1 * DT * np.max(k_eta[1]) / 2
    amplitude = 0.05
    err, _ = fly_attitude(params, K, k_eta, amplitude)
    static = amplitude / np.min(np.abs(np.diag(K[:, :3])))
    assert np.max(err[int(20.0 / DT):]) < 1.3 * static


def test_gsto_estimates_position_and_velocity(params):
    """(25a) on the translational model with the hover thrust and a bounded disturbance."""
    p = params
    obs = GSTO(p, 1)
    xi1, xi2 = np.array([[0.1, -0.2, 0.5]]), np.array([[0.2, 0.0, -0.1]])
    eta1 = np.zeros((1, 3))
    wrench = Wrench(np.array([p.mass * p.g]), np.zeros((1, 3)))
    errs = []
    for k in range(int(10.0 / DT)):
        est = obs.step(Measurement(k * DT, xi1.copy(), eta1), wrench, DT)
        d = 0.1 * np.cos(k * DT + np.array([0.0, 1.0, 2.0]))
        acc = -p.Lambda_xi * xi2 + d  # thrust balances gravity at zero tilt
        xi1, xi2 = xi1 + DT * xi2, xi2 + DT * acc
        errs.append(np.max(np.abs(est.xi2 - xi2)))
    assert errs[5] > 0.05
    # Explicit Euler leaves the sign term's chattering, of order h k2 / 2 = 0.02 m/s with the thesis's gains.
    assert max(errs[int(5.0 / DT):]) < 0.05
    assert np.mean(errs[int(5.0 / DT):]) < 0.02


def test_synth_verb_prints_the_comparison_and_writes_the_config(tmp_path, capsys):
    import tomllib

    from qfc.cli import main

    out = tmp_path / "aem.toml"
    assert main(["synth", "aem", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "5.7372" in text and "67.9953" in text  # the thesis's printed gains, next to ours
    assert "(32c)" in text
    cfg = tomllib.loads(out.read_text())
    assert cfg["observer"]["type"] == "gsto" and cfg["attitude_controller"]["type"] == "aem"
    # The printed (32a) is reported infeasible, with exit status 1 and no config written.
    bad = tmp_path / "printed.toml"
    assert main(["synth", "aem", "--form", "printed", "--out", str(bad)]) == 1
    assert "infeasible" in capsys.readouterr().out
    assert not bad.exists()
