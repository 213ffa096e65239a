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

from qfc.jit import contiguous, kernel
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
    mu = np.ascontiguousarray(mu, dtype=float)
    out = np.empty_like(mu)
    sigma_kernel(mu, bounds.lower, bounds.upper, bounds.D, out)
    return out


@kernel
def sigma_kernel(mu, lower, upper, D, out):  # pragma: no cover - compiled
    for v in range(mu.shape[0]):
        for c in range(mu.shape[1]):
            if not abs(mu[v, c]) > D[c]:
                out[v, c] = 0.0
            elif c == Z or not mu[v, c] > 0:
                out[v, c] = lower[c]
            else:
                out[v, c] = upper[c]


def rho_lambda(mu: np.ndarray, sig: np.ndarray, D: np.ndarray, cc: np.ndarray,
               p: QBall2Params) -> tuple[np.ndarray, np.ndarray]:
    """rho_1..4 (43a-d), (N, 4), and lambda_1, lambda_2 (43e, f), (N, 2); ``cc`` = c_phi c_theta, (N,).

    rho1 = (s_z - mu_z)/(4 cc/m) + (s_psi - mu_psi)/(4 K_tau/Jz) + (s_theta - mu_theta)/(2L/Jy); rho2 flips
    the last sign; rho3 = (s_z - mu_z)/(4 cc/m) - (s_psi - mu_psi)/(4 K_tau/Jz) + (s_phi - mu_phi)/(2L/Jx);
    rho4 flips the last sign. lambda1 = (s_z - mu_z - D_z)/(2 cc/m) + (s_psi - mu_psi - D_psi)/(2 K_tau/Jz);
    lambda2 = (s_z - mu_z - D_z)/(2 cc/m) + (mu_psi - s_psi - D_psi)/(2 K_tau/Jz).
    """
    mu = np.ascontiguousarray(mu, dtype=float)
    n = mu.shape[0]
    rho, lam = np.empty((n, 4)), np.empty((n, 2))
    rho_lambda_kernel(mu, np.ascontiguousarray(sig, dtype=float), np.asarray(D, dtype=float), contiguous(cc, (n,)),
                p.mass, p.Jx, p.Jy, p.Jz, p.L, p.K_tau, rho, lam)
    return rho, lam


@kernel
def rho_lambda_kernel(mu, sig, D, cc, mass, Jx, Jy, Jz, L, K_tau, rho, lam):  # pragma: no cover - compiled
    for v in range(mu.shape[0]):
        e_z, e_phi, e_theta, e_psi = (sig[v, Z] - mu[v, Z], sig[v, PHI] - mu[v, PHI], sig[v, THETA] - mu[v, THETA],
                                      sig[v, PSI] - mu[v, PSI])
        heave = e_z * mass / (4.0 * cc[v])
        yaw = e_psi * Jz / (4.0 * K_tau)
        pitch = e_theta * Jy / (2.0 * L)
        roll = e_phi * Jx / (2.0 * L)
        rho[v, 0] = heave + yaw + pitch
        rho[v, 1] = heave + yaw - pitch
        rho[v, 2] = heave - yaw + roll
        rho[v, 3] = heave - yaw - roll
        heave_d = (e_z - D[Z]) * mass / (2.0 * cc[v])
        lam[v, 0] = heave_d + (e_psi - D[PSI]) * Jz / (2.0 * K_tau)
        lam[v, 1] = heave_d + (-e_psi - D[PSI]) * Jz / (2.0 * K_tau)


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
    mu_n = np.ascontiguousarray(mu_n, dtype=float)
    n = mu_n.shape[0]
    a_neg, a_pos = np.empty(n, dtype=np.bool_), np.empty(n, dtype=np.bool_)
    _algorithm_pairs(mu_n, float(D_n), contiguous(rho_neg, (n,)), contiguous(rho_pos, (n,)), contiguous(lam, (n,)),
                     bool(confirm), a_neg, a_pos)
    return a_neg, a_pos


@kernel
def _pair(mu_n, D_n, rho_neg, rho_pos, lam, confirm):  # pragma: no cover - compiled
    """Algorithm 1 or 2 on one vehicle: (A_neg, A_pos) (:func:`algorithm_pair`)."""
    big = abs(mu_n) > D_n
    neg = big and mu_n < 0
    pos = big and mu_n > 0
    both = abs(mu_n) < D_n and lam > 0
    a_neg = (neg and (rho_neg > 0 or not confirm)) or (pos and rho_neg > 0) or both
    a_pos = (pos and (rho_pos > 0 or not confirm)) or (neg and rho_pos > 0) or both
    return a_neg, a_pos


@kernel
def _algorithm_pairs(mu_n, D_n, rho_neg, rho_pos, lam, confirm, a_neg, a_pos):  # pragma: no cover - compiled
    for v in range(mu_n.shape[0]):
        a_neg[v], a_pos[v] = _pair(mu_n[v], D_n, rho_neg[v], rho_pos[v], lam[v], confirm)


@kernel
def isolate_kernel(mu, D, rho, lam, confirm, alarms):  # pragma: no cover - compiled
    for v in range(mu.shape[0]):
        alarms[v, 0], alarms[v, 1] = _pair(mu[v, THETA], D[THETA], rho[v, 0], rho[v, 1], lam[v, 0], confirm)
        alarms[v, 2], alarms[v, 3] = _pair(mu[v, PHI], D[PHI], rho[v, 2], rho[v, 3], lam[v, 1], confirm)


def isolate(mu: np.ndarray, D: np.ndarray, rho: np.ndarray, lam: np.ndarray, confirm: bool = False) -> np.ndarray:
    """Alarms A_1..A_4 by Algorithms 1 and 2, (N, 4) bool (``confirm``: see :func:`algorithm_pair`)."""
    mu = np.ascontiguousarray(mu, dtype=float)
    alarms = np.empty((mu.shape[0], 4), dtype=np.bool_)
    isolate_kernel(mu, np.asarray(D, dtype=float), np.ascontiguousarray(rho, dtype=float),
             np.ascontiguousarray(lam, dtype=float), bool(confirm), alarms)
    return alarms


@lru_cache(maxsize=8)
def mixer_inverse(p: QBall2Params) -> np.ndarray:
    """M^-1 of the mixer (2)."""
    return np.linalg.inv(mixer_matrix(p))


def identification_matrix(p: QBall2Params, cc: np.ndarray) -> np.ndarray:
    """M^-1 zeta^-1(chi1) of (45), (N, 4, 4)."""
    cc = np.ascontiguousarray(cc, dtype=float)
    W = np.empty((cc.shape[0], 4, 4))
    identification_into(mixer_inverse(p), p.mass, np.asarray(p.inertia, dtype=float), cc, W)
    return W


@kernel
def identification_into(m_inv, mass, inertia, cc, W):  # pragma: no cover - compiled
    """W = M^-1 zeta^-1(chi1) of (45), (N, 4, 4), zeta^-1 = diag(m / (c_phi c_theta), Jx, Jy, Jz)."""
    for v in range(cc.shape[0]):
        for i in range(4):
            W[v, i, 0] = m_inv[i, 0] * (mass / cc[v])
            for j in range(1, 4):
                W[v, i, j] = m_inv[i, j] * inertia[j - 1]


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
    W = identification_matrix(p, np.asarray(cc, dtype=float))  # (N, 4, 4)
    mu = np.ascontiguousarray(mu, dtype=float)
    n = mu.shape[0]
    rho, lam = np.empty((n, 4)), np.empty((n, 2))
    worst_case(mu, np.zeros_like(mu) if trend is None else np.ascontiguousarray(trend, dtype=float),
               bounds.lower, bounds.upper, np.ascontiguousarray(W), float(model_uncertainty), rho, lam)
    return rho, lam


@kernel
def worst_case(mu, trend, lower, upper, W, model_uncertainty, rho, lam):  # pragma: no cover - compiled
    """rho_i = sum_j t_ij - u |t_ij|, t_ij = min(W_ij lo_j, W_ij hi_j), lo = lower - max(mu, mu + trend),
    hi = upper - min(mu, mu + trend); lambda_1, lambda_2 the same with the rows W_1 + W_2, W_3 + W_4."""
    lo, hi = np.empty(4), np.empty(4)
    for v in range(mu.shape[0]):
        for j in range(4):
            ahead = mu[v, j] + trend[v, j]
            lo[j] = lower[j] - max(mu[v, j], ahead)
            hi[j] = upper[j] - min(mu[v, j], ahead)
        for i in range(6):
            total = 0.0
            for j in range(4):
                w = W[v, i, j] if i < 4 else W[v, 2 * (i - 4), j] + W[v, 2 * (i - 4) + 1, j]
                term = min(w * lo[j], w * hi[j])
                total += term - model_uncertainty * abs(term)
            if i < 4:
                rho[v, i] = total
            else:
                lam[v, i - 4] = total
