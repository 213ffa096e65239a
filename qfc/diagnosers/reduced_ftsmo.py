"""Reduced finite-time sliding-mode observer, FT-SMO (37), on chi1 = (z, phi, theta, psi).

    chi1_hat' = chi2_hat + K1 [e_chi]^(2/3)                                          (37a)
    chi2_hat' = zeta(chi1) M T + theta(chi2_hat) + chi3_hat + K2 [e_chi]^(1/3)        (37b)
    chi3_hat' = K3 [e_chi]^0                                                          (37c)

with e_chi = chi1 - chi1_hat, zeta(chi1) = diag(c_phi c_theta / m, 1/Jx, 1/Jy, 1/Jz), M the mixer (2) and
theta(chi2) = (-a_z z' - g, Xi w_eta(eta2) - Lambda_eta eta2) of (36b). T is the thrust the rotors are
expected to deliver for the commands sent (the companion's rotor model output), so that a loss of
effectiveness f = Gamma T shows up in the third state, the residual vector (38):

    chi3_hat = Phi = d - zeta(chi1) M f                                               (38)

whose components are (76): chi_z = d_z - (c_phi c_theta / m) sum f; chi_phi = d_phi + (L/Jx)(f4 - f3);
chi_theta = d_theta + (L/Jy)(f2 - f1); chi_psi = d_psi + (K_tau/Jz)(f3 + f4 - f1 - f2).

Gains: the non-recursive form of qfc.observers.hosm (Levant's recursive coefficients (3, 1.5, 1.1) with the
Lipschitz bound delta-bar = 10 give the thesis's 6.463 / 4.743 / 11 in recursive form, k = (6.463, 12.06, 11)
here). delta-bar may be given per channel (Theorem 5 holds per channel: each needs the Lipschitz constant of its
own total uncertainty Delta_n). Discretization: SecondOrderDifferentiator's ("euler" or "implicit").
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from qfc.jit import kernel
from qfc.model import QBall2Params, mixer_matrix
from qfc.observers.hosm import LEVANT_RECURSIVE, SecondOrderDifferentiator, levant_gains

CHANNELS = ("z", "phi", "theta", "psi")


def zeta_diagonal(p: QBall2Params, eta1: np.ndarray) -> np.ndarray:
    """Diagonal of zeta(chi1) = diag(c_phi c_theta / m, 1/Jx, 1/Jy, 1/Jz) of (36b), (N, 4)."""
    out = np.empty((eta1.shape[0], 4))
    _zeta_into(np.ascontiguousarray(eta1, dtype=float), p.mass, p.J_inv, out)
    return out


@kernel
def _zeta_into(eta1, mass, J_inv, zeta):  # pragma: no cover - compiled
    for v in range(eta1.shape[0]):
        zeta[v, 0] = np.cos(eta1[v, 0]) * np.cos(eta1[v, 1]) / mass
        for c in range(3):
            zeta[v, c + 1] = J_inv[c]


@kernel
def channel_model(eta1, rate, thrust, M, mass, J_inv, Xi, damping, g, zeta, accel):  # pragma: no cover
    """zeta(chi1) (N, 4) and the model acceleration of (36b) on (z, phi, theta, psi), (N, 4):

        accel = zeta(chi1) M T + theta(chi2),   theta(chi2) = (-a_z z' - g, Xi w_eta(eta2) - Lambda_eta eta2)

    for the angles ``eta1`` (N, 3), the channel rates ``rate`` (N, 4) (z', phi', theta', psi') and the rotor
    thrusts ``thrust`` (N, 4); ``damping`` = (a_z, Lambda_eta). Shared by the FT-SMO (37) and the fast
    estimator (qfc.diagnosers.abrupt)."""
    _zeta_into(eta1, mass, J_inv, zeta)
    for v in range(eta1.shape[0]):
        gyro = (rate[v, 2] * rate[v, 3], rate[v, 1] * rate[v, 3], rate[v, 1] * rate[v, 2])  # w_eta of (1b)
        for c in range(4):
            wrench = 0.0
            for i in range(4):
                wrench += M[c, i] * thrust[v, i]
            a = zeta[v, c] * wrench
            if c == 0:
                a -= g
            else:
                a += Xi[c - 1] * gyro[c - 1]
            accel[v, c] = a - damping[c] * rate[v, c]


class ReducedFTSMO:
    """FT-SMO (37) for N vehicles; ``residuals`` is chi3_hat (38), (N, 4) in (z, phi, theta, psi) order."""

    def __init__(self, params: QBall2Params, n_vehicles: int = 1, lipschitz: float | Sequence[float] = 10.0,
                 recursive: tuple[float, float, float] = LEVANT_RECURSIVE, discretization: str = "euler"):
        self.p = params
        deltas = np.broadcast_to(np.asarray(lipschitz, dtype=float), (4,))
        self.gains = np.stack([levant_gains(float(d), recursive) for d in deltas], axis=1)  # (3, 4)
        self.hosm = SecondOrderDifferentiator(n_vehicles, 4, self.gains, discretization)
        self._M = mixer_matrix(params)
        self._damping = np.concatenate([[params.az], params.Lambda_eta])
        self._chi1 = np.zeros((n_vehicles, 4))
        self._u, self._zeta = np.zeros((n_vehicles, 4)), np.zeros((n_vehicles, 4))

    def step(self, position: np.ndarray, eta1: np.ndarray, thrust: np.ndarray, dt: float) -> np.ndarray:
        """One step with the measured pose ((N, 3) position, (N, 3) Euler angles) and rotor thrusts (N, 4)."""
        p = self.p
        chi1 = self._chi1
        chi1[:, 0] = position[:, 2]
        chi1[:, 1:] = eta1
        u, zeta = self._u, self._zeta
        channel_model(np.ascontiguousarray(eta1, dtype=float), self.hosm.z2, np.ascontiguousarray(thrust, dtype=float),
                      self._M, p.mass, p.J_inv, p.Xi, self._damping, p.g, zeta, u)  # zeta(chi1) M T + theta(chi2_hat)
        self.hosm.step(chi1, u, dt)
        return self.hosm.z3

    def predict(self, span: float, thrust: np.ndarray, step: float) -> None:
        """Move the estimates on by ``span`` s without a measurement (a gap in the poses): the model (36b) alone,
        chi1_hat' = chi2_hat, chi2_hat' = zeta(chi1_hat) M T + theta(chi2_hat) + chi3_hat, chi3_hat held (no
        output error, so (37)'s correction terms are zero), in sub-steps no longer than ``step``. The next
        measurement then corrects them as after one period, instead of one Euler step of (37) over the whole gap
        (its correction gains applied for the gap's length) or a restart (qfc.observers.reacquire)."""
        if span <= 0.0 or not self.hosm.initialized:
            return
        p = self.p
        n_sub = max(1, int(np.ceil(span / step - 1e-9)))
        h = span / n_sub
        thrust = np.ascontiguousarray(thrust, dtype=float)
        u, zeta = self._u, self._zeta
        z1, z2, z3 = self.hosm.z1.copy(), self.hosm.z2.copy(), self.hosm.z3
        for _ in range(n_sub):
            channel_model(np.ascontiguousarray(z1[:, 1:]), z2, thrust, self._M, p.mass, p.J_inv, p.Xi, self._damping,
                          p.g, zeta, u)
            a = u + z3
            z1 += h * z2 + 0.5 * h * h * a
            z2 += h * a
        self.hosm.z1, self.hosm.z2 = z1, z2

    @property
    def residuals(self) -> np.ndarray:
        return self.hosm.z3


class GapBridge:
    """A diagnoser's residual observer (37) across gaps in the poses (a link that drops frames).

    With ``bridge_gaps`` > 0 a gap up to that long is bridged by the model (:meth:`ReducedFTSMO.predict`) and the
    next pose corrects as after one period; the restart the loop asks for after a gap of more than GAP_PERIODS
    (:meth:`reacquire`) is done at the next pose only if the gap was longer than ``bridge_gaps``. With 0 the
    restart is done at once and a gap is one step of (37). ``gap``: the time since the previous pose."""

    def __init__(self, observer: ReducedFTSMO, dt: float, bridge_gaps: float):
        self.observer = observer
        self.dt = dt
        self.bridge_gaps = bridge_gaps
        self.last_t: float | None = None
        self.gap = dt
        self._pending = 0  # samples of a restart asked for by the loop, done (or bridged) at the next pose

    def reacquire(self, samples: int) -> bool:
        """The loop saw a long gap: restart the observer now (True) or, bridging, decide at the next pose."""
        if self.bridge_gaps > 0.0:
            self._pending = samples
            return False
        self.observer.hosm.reacquire(samples)
        return True

    def step(self, position: np.ndarray, eta1: np.ndarray, thrust: np.ndarray, t: float,
             dt: float) -> tuple[np.ndarray, bool]:
        """chi3 (38) of the pose at sim time t (a copy), and whether the observer restarted before it."""
        gap = dt if self.last_t is None else t - self.last_t
        self.last_t = t
        self.gap = gap
        restarted = False
        if self.bridge_gaps > 0.0:
            if self._pending and gap > self.bridge_gaps:
                self.observer.hosm.reacquire(self._pending)
                restarted = True
            elif 1.5 * self.dt < gap <= self.bridge_gaps:
                self.observer.predict(gap - self.dt, thrust, self.dt)  # the model over the gap, then one period
                dt = self.dt
            self._pending = 0
        return self.observer.step(position, eta1, thrust, dt).copy(), restarted
