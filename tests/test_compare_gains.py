"""Each controller of the comparison (configs/compare/helix47.toml), built by name from its companion config as the
loop builds it, stabilizes the attitude error dynamics (8c)-(8d) on the rotational model (1b) with the rotor lag
of the realistic profile, from a 0.2 rad error, under a bounded disturbance."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.actuators import RotorModel
from qfc.config import Section, load_toml
from qfc.loop import FlightStack, companion_config
from qfc.messages import AttitudeReference, Measurement, StateEstimate
from qfc.model import mixer_matrix, w_eta
from qfc.studies.compare import load_spec

DT = 0.002
SPEC = load_spec()


def stack_for(entry) -> FlightStack:
    cfg, src = companion_config(entry.companion or "default", entry.overrides)
    vehicle = load_toml(src).get("vehicle", {}).get("name", "qball2")
    from qfc.model import load_vehicle

    return FlightStack(cfg, src, load_vehicle(vehicle), 1, DT)


@pytest.mark.parametrize("entry", SPEC.controllers, ids=[e.name for e in SPEC.controllers])
def test_attitude_law_stabilizes_the_error_dynamics(entry, params):
    stack = stack_for(entry)
    p = params
    law = stack.attitude
    rotors = RotorModel.from_config(Section({"rotor_bandwidth": 15.0}, "test"), 1)
    M = mixer_matrix(p)
    Minv = np.linalg.inv(M)
    eta1 = np.array([[0.2, -0.15, 0.1]])
    eta2 = np.zeros((1, 3))
    n = int(12.0 / DT)
    err = np.empty(n)
    for k in range(n):
        t = k * DT
        d = 0.2 * np.sin(0.7 * t + np.array([0.0, 1.0, 2.0]))[None, :]
        # Perfect estimates: this test is about the law and (11b), not the observer.
        est = StateEstimate(np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)), eta1.copy(), eta2.copy(),
                            d if entry.name != "aem" else np.zeros((1, 3)))
        ref = AttitudeReference(np.array([p.mass * p.g]), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)))
        tau = law.step(ref, est, Measurement(t, np.zeros((1, 3)), eta1.copy()), DT)
        thrust = (Minv @ np.concatenate([[p.mass * p.g], tau[0]]))[None, :]
        delivered = rotors.step(np.clip(thrust, 0.0, p.T_max), DT) @ M.T
        acc = p.J_inv * delivered[:, 1:4] + p.Xi * w_eta(eta2) - p.Lambda_eta * eta2 + d
        eta1, eta2 = eta1 + DT * eta2, eta2 + DT * acc
        err[k] = np.max(np.abs(eta1[0, :2]))  # roll, pitch
    assert np.all(np.isfinite(err))
    tail = err[int(8.0 / DT):]
    if entry.name == "aem":
        # No disturbance compensation in (27b): the error settles in a neighbourhood ~ |d| / |k_position|.
        k_pos = np.min(np.abs(np.diag(law.K[:, :3])[:2]))
        assert np.max(tail) < 1.5 * 0.2 / k_pos
        assert np.max(tail) < np.max(err[: int(1.0 / DT)]) * 2.0
    else:
        # the rotor lag delays the compensation of d: a residual of a few mrad remains
        assert np.max(tail) < 0.06 * 0.2
