"""Residuals (76) of the reduced FT-SMO (37) against the plant's true fault forces in a lockstep flight.

The flight runs in-process (qfc.sim.simulate: lockstep, the pose through the wire codec, realistic profile with
gusts); the diagnoser is the bare residual monitor. From the plant's truth log: f_i = gamma_i T_i with T_i the
rotor's thrust before the loss (T_del_i / (1 - gamma_i)), d = (d_z, d_phi, d_theta, d_psi), and (76)
chi3 = d - zeta(chi1) M f. Both go through the same 1 s moving average and are compared where the observer
has converged (2.5 s after each change: the sign term of (37c) moves chi3 at k3 = 11 per second, plus the
window).
"""

from __future__ import annotations

import numpy as np
import pytest

from qfc.diagnosers.bounds import load_calibration
from qfc.diagnosers.testfunction import MovingAverage
from qfc.model import mixer_matrix
from qfc.sim import simulate

FAULTS = [{"rotor": 1, "loe": 0.2, "at": 7.0, "until": 14.0}, {"rotor": 3, "loe": 0.2, "at": 10.5}]
SEGMENTS = {"fault-free": (5.0, 7.0), "rotor 1": (9.5, 10.5), "rotors 1+3": (13.0, 14.0), "rotor 3": (16.5, 19.0)}


@pytest.fixture(scope="module")
def flight(params):
    rows = []

    def tap(record, plant):
        rows.append(np.concatenate([[record.measurement.t], record.diagnosis.filtered[0]]))

    truth, _ = simulate("fd_nominal", {"diagnoser": {"type": "residuals"}}, {"faults": FAULTS}, duration=19.0,
                        seed=11, on_tick=tap)
    a = np.array(rows)
    gamma = np.stack([truth[f"gamma{i}"] for i in range(1, 5)], axis=1)
    delivered = np.stack([truth[f"T_del{i}"] for i in range(1, 5)], axis=1)
    f = gamma / (1.0 - gamma) * delivered  # gamma_i T_i: what the loss takes away
    cc = np.cos(truth["phi"]) * np.cos(truth["theta"])
    d = np.stack([truth["d_z"], truth["d_phi"], truth["d_theta"], truth["d_psi"]], axis=1)
    zeta = np.stack([cc / params.mass] + [np.full_like(cc, j) for j in params.J_inv], axis=1)
    chi_76 = d - zeta * (f @ mixer_matrix(params).T)
    average = MovingAverage(1, 4, 500)
    mu_76 = np.array([average.step(c[None])[0].copy() for c in chi_76])
    return a[:, 0], a[:, 1:], mu_76


@pytest.mark.parametrize("segment", list(SEGMENTS))
def test_residuals_follow_76(flight, segment):
    t, mu, mu_76 = flight
    lo, hi = SEGMENTS[segment]
    m = (t >= lo) & (t < hi)
    err = np.abs(mu[m] - mu_76[m]).max(axis=0)
    # Noise floor: the calibrated D (40), the largest fault-free excursion of mu with the 1.5 margin, for the
    # observer gains these scenarios use; plus 3 % of the fault's effect.
    tol = load_calibration("helix47_gusts", "test").bounds.D + 0.03 * np.abs(mu_76[m]).max(axis=0)
    assert np.all(err <= tol), f"{segment}: max |mu - mu(76)| {err} > {tol}"


def test_faults_move_the_residuals_as_76_says(flight):
    t, mu, mu_76 = flight
    seg = {k: (t >= a) & (t < b) for k, (a, b) in SEGMENTS.items()}
    # Rotor 1 (f1 > 0): chi_z and chi_theta negative (76a, b), chi_psi negative (76d), chi_phi untouched.
    r1 = mu[seg["rotor 1"]].mean(axis=0)
    assert r1[0] < -0.3 and r1[2] < -5.0 and r1[3] < -0.1 and abs(r1[1]) < 0.1
    # Rotor 3 alone: chi_phi negative (76c), chi_psi positive, chi_theta back to the disturbance.
    r3 = mu[seg["rotor 3"]].mean(axis=0)
    assert r3[1] < -5.0 and r3[3] > 0.1 and abs(r3[2]) < 0.1
    # The residuals are the faults, not the disturbance alone: without f the comparison fails.
    assert np.abs(mu[seg["rotors 1+3"]] - mu_76[seg["rotors 1+3"]]).max() < 0.5
    assert np.abs(r1 - mu_76[seg["fault-free"]].mean(axis=0)).max() > 5.0
