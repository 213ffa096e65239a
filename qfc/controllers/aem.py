"""Attractive-ellipsoid (AEM) tracking control (27) on the GSTO estimates (25).

    nu  = K_xi e_xi_hat + Lambda_xi xi2_hat + xi_d''                                       (27a)
    tau = J^-1 (K_eta e_eta_hat - Xi w_eta(eta2_hat) + Lambda_eta eta2_hat + eta_d'')       (27b)

with e_xi_hat = (xi1_hat - xi_d, xi2_hat - xi_d') and e_eta_hat = (eta1_hat - eta_d, eta2_hat - eta_d') (6-vectors
(position-like, rate-like)), K = Y_bar P_bar^-1 from the LMIs (32) (qfc.controllers.aem_synthesis, ``qfc synth
aem``). The thrust and the reference angles phi*, theta* follow from nu through (10), shared with the PID
position controller, as are the reference angles' derivatives (``reference_derivatives``). The yaw channel
uses the observer's (unwrapped) psi.

Registered as ``aem`` for both ``position_controller`` and ``attitude_controller``; pair them with
``[observer] type = "gsto"`` (configs/companion/aem.toml).
"""

from __future__ import annotations

import numpy as np

from qfc.config import Section
from qfc.controllers.attitude import attitude_error
from qfc.controllers.position import REFERENCE_KEYS, ReferenceAngleDerivatives, attitude_reference
from qfc.messages import AttitudeReference, Measurement, Reference, StateEstimate
from qfc.model import QBall2Params, w_eta
from qfc.registry import register


def gain_matrix(s: Section, key: str) -> np.ndarray:
    """A (3, 6) gain from the config: three rows of six numbers."""
    raw = s.table.get(key)
    if raw is None:
        raise s._fail(key, "missing (run `qfc synth aem` to write the gains)")
    if not (isinstance(raw, list) and len(raw) == 3 and all(isinstance(r, list) and len(r) == 6 for r in raw)):
        raise s._fail(key, "must be three rows of six numbers (a 3x6 matrix)")
    rows = [Section({"r": r}, s.source, s.path).vector("r", 6) for r in raw]
    return np.array(rows)


def check_stabilizing(K: np.ndarray, name: str) -> None:
    """A + B K must be Hurwitz for the double integrator (22)."""
    A = np.zeros((6, 6))
    A[0:3, 3:6] = np.eye(3)
    A[3:6, :] = K
    if not np.all(np.linalg.eigvals(A).real < 0):
        raise ValueError(f"{name} does not make A + B K Hurwitz (eigenvalues {np.linalg.eigvals(A).round(3)})")


@register("position_controller", "aem")
class AEMPosition:
    def __init__(self, params: QBall2Params, n_vehicles: int, K: np.ndarray, max_tilt: float = np.deg2rad(20.0),
                 reference: ReferenceAngleDerivatives | None = None):
        check_stabilizing(K, "K_xi")
        self.p = params
        self.K = np.asarray(K, dtype=float)
        self.max_tilt = max_tilt
        self.reference = reference or ReferenceAngleDerivatives(n_vehicles)

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> AEMPosition:
        s.check_known({"type", "K", "max_tilt_deg"} | REFERENCE_KEYS)
        with s.refusals("K"):
            return cls(params, n, gain_matrix(s, "K"), np.deg2rad(s.number("max_tilt_deg", 20.0, lo=1.0, hi=60.0)),
                       ReferenceAngleDerivatives.from_config(s, n))

    def step(self, ref: Reference, est: StateEstimate, meas: Measurement, dt: float) -> AttitudeReference:
        e_hat = np.concatenate([est.xi1 - ref.position, est.xi2 - ref.velocity], axis=1)
        nu = e_hat @ self.K.T + self.p.Lambda_xi * est.xi2 + ref.acceleration
        return attitude_reference(nu, ref, self.p, self.max_tilt, self.reference, dt)


@register("attitude_controller", "aem")
class AEMAttitude:
    def __init__(self, params: QBall2Params, K: np.ndarray):
        check_stabilizing(K, "K_eta")
        self.p = params
        self.K = np.asarray(K, dtype=float)

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> AEMAttitude:
        s.check_known({"type", "K"})
        with s.refusals("K"):
            return cls(params, gain_matrix(s, "K"))

    def step(self, ref: AttitudeReference, est: StateEstimate, meas: Measurement, dt: float) -> np.ndarray:
        p = self.p
        e_hat = np.concatenate([attitude_error(est.eta1, ref.angles), est.eta2 - ref.rates], axis=1)
        return p.inertia * (e_hat @ self.K.T - p.Xi * w_eta(est.eta2) + p.Lambda_eta * est.eta2
                            + ref.accelerations)
