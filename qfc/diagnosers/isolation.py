"""Fault detection (40), isolation (Algorithms 1 and 2 with (42), (43)) and identification (45), Ch. 3.4-3.6.

Every function works on arrays with a leading vehicle axis; residual channels are (z, phi, theta, psi) in
columns 0..3 and rotors 1..4 in columns 0..3. The residuals given here are the test functions mu(chi3) of
the residuals (38) (Ch. 3.8 evaluates every condition on the filtered residuals).

Conventions stated here (the thesis leaves them open):
- A channel "exceeds" when |mu_n| > D_n, with D_n = max(|d_lower_n|, |d_upper_n|) from the calibrated bounds
  (41); this is the per-channel ||chi_n||_inf > D_n that (42) and Algorithms 1, 2 use.
- Detection (40) is read per channel, ||diag(D)^-1 mu(chi3)||_inf > 1: a fault is detected when any channel
  exceeds its bound (the channels have different units, so a single norm of the raw vector would let the
  largest bound mask the others).
- Errata of (42)/(43) from SPEC section 5: sigma_theta tests chi_theta (the text prints phi in two cases);
  rho3, rho4 use sigma_phi, chi_phi and Jx.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

from qfc.model import QBall2Params, mixer_matrix

Z, PHI, THETA, PSI = 0, 1, 2, 3
ISOLATION_TESTS = ("worst_case", "thesis")


@dataclass(frozen=True)
class DisturbanceBounds:
    """Bounds (41) of the disturbances per channel (z, phi, theta, psi) and D of (40)."""

    lower: np.ndarray  # (4,) d_lower
    upper: np.ndarray  # (4,) d_upper

    @property
    def D(self) -> np.ndarray:
        return np.maximum(np.abs(self.lower), np.abs(self.upper))


def exceeds(mu: np.ndarray, D: np.ndarray) -> np.ndarray:
    """|mu_n| > D_n per channel, (N, 4) bool."""
    return np.abs(mu) > D


def detect(mu: np.ndarray, D: np.ndarray) -> np.ndarray:
    """Detection (40), per channel: any |mu_n| > D_n, (N,) bool."""
    return np.any(exceeds(mu, D), axis=1)


def sigma(mu: np.ndarray, bounds: DisturbanceBounds) -> np.ndarray:
    """Disturbance approximations (42), (N, 4).

    sigma_z = 0 if |mu_z| <= D3, else d_lower_z (faults only push chi_z down);
    sigma_n = 0 if |mu_n| <= D_n, d_upper_n if mu_n > 0, d_lower_n if mu_n < 0, for n = phi, theta, psi.
    """
    out = np.where(mu > 0, bounds.upper, bounds.lower)
    out[:, Z] = bounds.lower[Z]
    return np.where(exceeds(mu, bounds.D), out, 0.0)


def rho_lambda(mu: np.ndarray, sig: np.ndarray, D: np.ndarray, cc: np.ndarray,
               p: QBall2Params) -> tuple[np.ndarray, np.ndarray]:
    """rho_1..4 (43a-d), (N, 4), and lambda_1, lambda_2 (43e, f), (N, 2); ``cc`` = c_phi c_theta, (N,).

    rho1 = (s_z - mu_z)/(4 cc/m) + (s_psi - mu_psi)/(4 K_tau/Jz) + (s_theta - mu_theta)/(2L/Jy); rho2 flips
    the last sign; rho3 = (s_z - mu_z)/(4 cc/m) - (s_psi - mu_psi)/(4 K_tau/Jz) + (s_phi - mu_phi)/(2L/Jx);
    rho4 flips the last sign. lambda1 = (s_z - mu_z - D_z)/(2 cc/m) + (s_psi - mu_psi - D_psi)/(2 K_tau/Jz);
    lambda2 = (s_z - mu_z - D_z)/(2 cc/m) + (mu_psi - s_psi - D_psi)/(2 K_tau/Jz).
    """
    e = sig - mu
    heave = e[:, Z] * p.mass / (4.0 * cc)
    yaw = e[:, PSI] * p.Jz / (4.0 * p.K_tau)
    pitch = e[:, THETA] * p.Jy / (2.0 * p.L)
    roll = e[:, PHI] * p.Jx / (2.0 * p.L)
    rho = np.stack([heave + yaw + pitch, heave + yaw - pitch, heave - yaw + roll, heave - yaw - roll], axis=1)
    heave_d = (e[:, Z] - D[Z]) * p.mass / (2.0 * cc)
    lam = np.stack([heave_d + (e[:, PSI] - D[PSI]) * p.Jz / (2.0 * p.K_tau),
                    heave_d + (-e[:, PSI] - D[PSI]) * p.Jz / (2.0 * p.K_tau)], axis=1)
    return rho, lam


def algorithm_pair(mu_n: np.ndarray, D_n: float, rho_neg: np.ndarray, rho_pos: np.ndarray,
                   lam: np.ndarray, confirm: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Algorithm 1 (rotors 1, 2 on chi_theta) or 2 (rotors 3, 4 on chi_phi) for one pair, (N,) each.

    ``rho_neg`` belongs to the rotor that drives the residual negative (rotor 1 for theta, 3 for phi) and
    ``rho_pos`` to the other. Returns (A_neg, A_pos):
      line 1:  |mu| > D and mu < 0 -> A_neg = 1, A_pos = (rho_pos > 0)      (lines 2, 3)
      line 5:  |mu| > D and mu > 0 -> A_pos = 1, A_neg = (rho_neg > 0)      (lines 6, 7)
      line 9:  |mu| < D and lam > 0 -> A_neg = A_pos = 1
      line 10: otherwise A_neg = A_pos = 0
    ``confirm``: the rotor that lines 1 and 5 name from the residual's sign must also have rho > 0 (with the
    worst-case tests: no admissible disturbance explains the other channels with that rotor healthy). A
    residual that overshoots its bound while an observer settles after a fault ends then names no rotor.
    """
    big = np.abs(mu_n) > D_n
    neg = big & (mu_n < 0)
    pos = big & (mu_n > 0)
    both = (np.abs(mu_n) < D_n) & (lam > 0)
    a_neg = (neg & (rho_neg > 0 if confirm else True)) | (pos & (rho_neg > 0)) | both
    a_pos = (pos & (rho_pos > 0 if confirm else True)) | (neg & (rho_pos > 0)) | both
    return a_neg, a_pos


def isolate(mu: np.ndarray, D: np.ndarray, rho: np.ndarray, lam: np.ndarray, confirm: bool = False) -> np.ndarray:
    """Alarms A_1..A_4 by Algorithms 1 and 2, (N, 4) bool (``confirm``: see :func:`algorithm_pair`)."""
    a1, a2 = algorithm_pair(mu[:, THETA], D[THETA], rho[:, 0], rho[:, 1], lam[:, 0], confirm)
    a3, a4 = algorithm_pair(mu[:, PHI], D[PHI], rho[:, 2], rho[:, 3], lam[:, 1], confirm)
    return np.stack([a1, a2, a3, a4], axis=1)


@lru_cache(maxsize=8)
def mixer_inverse(p: QBall2Params) -> np.ndarray:
    """M^-1 of the mixer (2)."""
    return np.linalg.inv(mixer_matrix(p))


def identification_matrix(p: QBall2Params, cc: np.ndarray) -> np.ndarray:
    """M^-1 zeta^-1(chi1) of (45), (N, 4, 4)."""
    m_inv = mixer_inverse(p)
    zeta_inv = np.empty((cc.shape[0], 4))
    zeta_inv[:, 0] = p.mass / cc
    zeta_inv[:, 1:] = p.inertia
    return m_inv[None, :, :] * zeta_inv[:, None, :]


def identify(alarms: np.ndarray, mu: np.ndarray, sig: np.ndarray, cc: np.ndarray, p: QBall2Params) -> np.ndarray:
    """Fault identification (45): f_hat = A M^-1 zeta^-1(chi1) (sigma - mu(chi3)), (N, 4) in N."""
    unmasked = np.einsum("nij,nj->ni", identification_matrix(p, cc), sig - mu)
    return np.where(alarms, unmasked, 0.0)


def rho_lambda_worst_case(mu: np.ndarray, bounds: DisturbanceBounds, cc: np.ndarray, p: QBall2Params,
                          trend: np.ndarray | None = None,
                          model_uncertainty: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Isolation tests that hold for every disturbance inside the bounds (41), (N, 4) and (N, 2).

    From (76)/(78), f = W (d - chi3) with W = M^-1 zeta^-1(chi1). rho_i here is the smallest f_i and
    lambda_1, lambda_2 the smallest f1 + f2 and f3 + f4 over everything the residuals leave open, so rho_i > 0
    (lambda > 0) means nothing admissible explains the residuals with a healthy rotor i (pair). What is open:

    - the disturbance, d_n in [d_lower_n, d_upper_n] (41);
    - where each residual is heading (``trend``, (N, 4), the change of mu(chi3) over the last trend horizon,
      or None): the residual may be anywhere between mu_n and mu_n + trend_n. After a fault starts or ends the
      channels' observers converge at different speeds (Remark 1): the yaw channel, whose fault signature
      K_tau/Jz is small against the mocap noise, moves 0.2-0.3 s after z and theta, and without this a healthy
      rotor's rho or lambda is positive until it catches up;
    - the fault signature's gain, each term W_in (d_n - mu_n) known to within a relative ``model_uncertainty``:
      fault-free bounds do not cover an error that grows with the fault (measured on the realistic profile
      over the FD scenarios, more than 3.5 s after a fault starts or ends: up to 3.9 % of the signature per
      channel, with the observer gains of configs/scenarios/fd_*.toml and with 3x smaller ones; with the mocap
      noise switched off it falls below 0.4 %, so it comes from the noise through the loop, not from the
      model's parameters).

    The thesis's (43) puts sigma (42) in place of d; with bounds on both sides of zero its rho and lambda can be
    positive for a healthy rotor by up to min(|d_lower|, |d_upper|) times the yaw gain Jz/(2 K_tau) (measured:
    false A3 = A4 alarms during rotor 1-2 faults, see `qfc report fd`); ``isolation_test = "thesis"`` selects
    (43). Every allowance only lowers rho and lambda: it can delay or withhold an alarm, never raise one.
    """
    W = identification_matrix(p, cc)  # (N, 4, 4)
    mu_low, mu_high = (mu, mu) if trend is None else (np.minimum(mu, mu + trend), np.maximum(mu, mu + trend))
    lo = (bounds.lower - mu_high)[:, None, :]
    hi = (bounds.upper - mu_low)[:, None, :]

    def smallest(weights: np.ndarray) -> np.ndarray:
        terms = np.minimum(weights * lo, weights * hi)
        return (terms - model_uncertainty * np.abs(terms)).sum(axis=2)

    rho = smallest(W)
    lam = smallest(np.stack([W[:, 0] + W[:, 1], W[:, 2] + W[:, 3]], axis=1))
    return rho, lam
