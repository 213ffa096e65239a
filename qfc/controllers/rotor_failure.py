"""Attitude control after a complete rotor failure (Ch. 5): Algorithm 3 and the constraints (69), (71).

With rotor r failed, tau_theta = L(T1 - T2) and tau_phi = L(T3 - T4) lose one sign, because thrusts are never
negative: rotor 1 failed leaves tau_theta = -L T2 <= 0, rotor 2 tau_theta = L T1 >= 0, rotor 3
tau_phi = -L T4 <= 0, rotor 4 tau_phi = L T3 >= 0. Algorithm 3 (corrected in SPEC section 7: the text's
"if gamma_1 = 0" means the failed rotor) keeps (11b) on the free axis and clips the constrained one:

    F_phi = tau_bar_phi + f_phi,  F_theta = tau_bar_theta + f_theta,
    f_phi   = -b_phi theta' psi' + (a_phi/Jx) phi' - eta_hat_phi + phi*''
    f_theta = -b_theta phi' psi' + (a_theta/Jy) theta' - eta_hat_theta + theta*''

    rotor 1: tau_phi = Jx F_phi,  tau_theta = (Jy/2)(F_theta - |F_theta|) = Jy min(F_theta, 0)
    rotor 2: tau_phi = Jx F_phi,  tau_theta = (Jy/2)(F_theta + |F_theta|) = Jy max(F_theta, 0)
    rotor 3: tau_phi = (Jx/2)(F_phi - |F_phi|),  tau_theta = Jy F_theta
    rotor 4: tau_phi = (Jx/2)(F_phi + |F_phi|),  tau_theta = Jy F_theta

J F is exactly what (11b) computes (qfc.controllers.attitude), so Algorithm 3 is a sign clip of its output.
tau_psi is given up: the three healthy rotors deliver (u_z, tau_phi, tau_theta) and tau_psi follows (61)-(62).

Lemma 2's constraints (69) say when the clipped law can still hold the attitude: the disturbance must supply
what the missing sign cannot, e.g. rotor 1 failed:

    d_theta >= (a_theta/Jy) theta' - b_theta phi' psi' + theta*''      (69a), i.e. -f_theta >= 0

with d_theta identified by the observer (eta_hat_theta, (64b)); (69b)-(69d) likewise (margins f_theta,
-f_phi, f_phi for rotors 2, 3, 4; the printed (69c) writes b_theta where b_phi theta' psi' is meant).
Lemma 3's (71) bounds the roll and pitch rates for the yaw rate to stay bounded:
|phi'| <= L a_psi / (2 K_tau Jy |b_theta|) and |theta'| <= L a_psi / (2 K_tau Jx |b_phi|).
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np

from qfc.jit import kernel
from qfc.messages import AttitudeReference, StateEstimate
from qfc.model import QBall2Params

# For each failed rotor: the constrained axis (0 roll, 1 pitch) and the sign its moment keeps.
CONSTRAINED_AXIS = {1: (1, -1.0), 2: (1, 1.0), 3: (0, -1.0), 4: (0, 1.0)}


def algorithm3(torque: np.ndarray, failed_rotor: np.ndarray) -> np.ndarray:
    """Algorithm 3 on (11b)'s moments ``torque`` (N, 3) for ``failed_rotor`` (N,) in 0..4 (0: unchanged);
    tau_psi is set to 0 where a rotor has failed (yaw is given up)."""
    out = torque.copy()
    for rotor, (axis, sign) in CONSTRAINED_AXIS.items():
        rows = failed_rotor == rotor
        if np.any(rows):
            out[rows, axis] = sign * np.maximum(sign * out[rows, axis], 0.0)
            out[rows, 2] = 0.0
    return out


def feedforward_terms(est: StateEstimate, att: AttitudeReference, p: QBall2Params) -> np.ndarray:
    """(f_phi, f_theta) of Algorithm 3, (N, 2)."""
    rates = est.eta2
    f_phi = (-p.Xi[0] * rates[:, 1] * rates[:, 2] + p.Lambda_eta[0] * rates[:, 0] - est.eta3[:, 0]
             + att.accelerations[:, 0])
    f_theta = (-p.Xi[1] * rates[:, 0] * rates[:, 2] + p.Lambda_eta[1] * rates[:, 1] - est.eta3[:, 1]
               + att.accelerations[:, 1])
    return np.column_stack([f_phi, f_theta])


def rate_bounds(p: QBall2Params) -> np.ndarray:
    """(71): the roll and pitch rate bounds, rad/s."""
    return np.array([p.L * p.a_psi / (2.0 * p.K_tau * p.Jy * abs(p.Xi[1])),
                     p.L * p.a_psi / (2.0 * p.K_tau * p.Jx * abs(p.Xi[0]))])


def constraint_margins(failed_rotor: np.ndarray, est: StateEstimate, att: AttitudeReference,
                       p: QBall2Params) -> np.ndarray:
    """Margins (N, 3): (69) for the failed rotor (rad/s^2; NaN where no rotor has failed), and (71) for the
    roll and pitch rates (rad/s). A negative margin is a violated constraint (:func:`margins_into`)."""
    margins = np.empty((len(failed_rotor), 3))
    margins_into(np.ascontiguousarray(failed_rotor, dtype=np.int64), est.eta2, est.eta3, att.accelerations, p.Xi,
                 p.Lambda_eta, _rate_bounds(p), margins)
    return margins


@kernel
def margins_into(failed_rotor, eta2, eta3, accelerations, Xi, Lambda_eta, bounds, margins):  # pragma: no cover
    """:func:`constraint_margins` per vehicle: (69) = sign f_axis of :data:`CONSTRAINED_AXIS` with f of
    :func:`feedforward_terms`, (71) = ``bounds`` - |(phi', theta')|."""
    for v in range(failed_rotor.shape[0]):
        rotor = failed_rotor[v]
        margins[v, 0] = np.nan
        if rotor == 1 or rotor == 2:  # pitch constrained
            f = -Xi[1] * eta2[v, 0] * eta2[v, 2] + Lambda_eta[1] * eta2[v, 1] - eta3[v, 1] + accelerations[v, 1]
            margins[v, 0] = -f if rotor == 1 else f
        elif rotor == 3 or rotor == 4:  # roll constrained
            f = -Xi[0] * eta2[v, 1] * eta2[v, 2] + Lambda_eta[0] * eta2[v, 0] - eta3[v, 0] + accelerations[v, 0]
            margins[v, 0] = -f if rotor == 3 else f
        for a in range(2):
            margins[v, 1 + a] = bounds[a] - abs(eta2[v, a])


@lru_cache(maxsize=8)
def _rate_bounds(p: QBall2Params) -> np.ndarray:
    """:func:`rate_bounds`, once per vehicle model (read-only)."""
    bounds = rate_bounds(p)
    bounds.flags.writeable = False
    return bounds
