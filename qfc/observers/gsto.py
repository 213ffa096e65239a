"""Generalized super-twisting observers, GSTO (25), for the AEM controller (27).

(25) is written on the tracking errors e = (q - q_d, q' - q_d'); with the same model terms it is the same
observer as this one on the states q = (xi1, eta1) themselves (e_hat = q_hat - (q_d, q_d'), so the q_d'' in
(25) cancels), which keeps the observer independent of how the references are differentiated. Per channel,
with output error eps = y - z1 (measured minus estimated):

    z1' = z2 + k1 phi1(eps),                  phi1(s) = [s]^(1/2) + s
    z2' = u + k2 phi2(eps),                   phi2(s) = (1/2)[s]^0 + (3/2)[s]^(1/2) + (1/2) s

with the known part u = g_xi(eta1) u_z/m - G - Lambda_xi xi2_hat for xi (25a) and
u = J tau + Xi w_eta(eta2_hat) - Lambda_eta eta2_hat for eta (25b) (the wrench the rotors deliver, as for the
FT-SMO). K^_1 = diag(k1), K^_2 = diag(k2) come from the LMIs (31) (``qfc synth aem``); the defaults are the
thesis's printed gains (2.4.4). Explicit Euler at the loop step, as the thesis's experiment.

(25) has no disturbance state: the estimate's xi3, eta3 are zero (the AEM (27) does not use them; pairing
this observer with a law of (11) leaves that law without the disturbance compensation of (7)).
"""

from __future__ import annotations

import numpy as np

from qfc.config import Section
from qfc.messages import Measurement, StateEstimate, Wrench
from qfc.model import QBall2Params, g_xi, w_eta
from qfc.observers.hosm import spow
from qfc.observers.reacquire import SlopeWindow
from qfc.registry import register

THESIS_K_XI = ((5.7372, 5.7372, 5.7372), (20.1109, 20.1108, 20.1109))  # K^_xi1, K^_xi2 (2.4.4)
THESIS_K_ETA = ((11.8497, 11.8497, 11.8497), (67.9953, 67.9938, 67.9956))  # K^_eta1, K^_eta2


def phi1(s: np.ndarray) -> np.ndarray:
    """phi1(s) = [s]^(1/2) + s of (25)."""
    return spow(s, 0.5) + s


def phi2(s: np.ndarray) -> np.ndarray:
    """phi2(s) = (1/2)[s]^0 + (3/2)[s]^(1/2) + (1/2) s as (25) prints it (Moreno's GSTA, phi2 = phi1' phi1, would
    have s instead of s/2 for the linear term; the printed form is kept: it changes only the linear gain)."""
    return 0.5 * np.sign(s) + 1.5 * spow(s, 0.5) + 0.5 * s


@register("observer", "gsto")
class GSTO:
    def __init__(self, params: QBall2Params, n_vehicles: int = 1,
                 k_xi: tuple = THESIS_K_XI, k_eta: tuple = THESIS_K_ETA):
        self.p = params
        k_xi, k_eta = np.asarray(k_xi, dtype=float), np.asarray(k_eta, dtype=float)
        if k_xi.shape != (2, 3) or k_eta.shape != (2, 3) or np.any(k_xi <= 0) or np.any(k_eta <= 0):
            raise ValueError("GSTO gains must be positive, (K1, K2) with three entries each")
        self.k1 = np.concatenate([k_xi[0], k_eta[0]])  # (6,): x, y, z, phi, theta, psi
        self.k2 = np.concatenate([k_xi[1], k_eta[1]])
        self.z1 = np.zeros((n_vehicles, 6))
        self.z2 = np.zeros((n_vehicles, 6))
        self.initialized = False
        self._gravity = np.array([0.0, 0.0, params.g])
        self._damping = np.concatenate([params.Lambda_xi, params.Lambda_eta])
        self._zeros = np.zeros((n_vehicles, 3))
        self._window = SlopeWindow()

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> GSTO:
        s.check_known({"type", "k1_xi", "k2_xi", "k1_eta", "k2_eta"})
        k_xi = (s.vector("k1_xi", 3, THESIS_K_XI[0], lo=0.0), s.vector("k2_xi", 3, THESIS_K_XI[1], lo=0.0))
        k_eta = (s.vector("k1_eta", 3, THESIS_K_ETA[0], lo=0.0), s.vector("k2_eta", 3, THESIS_K_ETA[1], lo=0.0))
        for key, v in zip(("k1_xi", "k2_xi", "k1_eta", "k2_eta"), (*k_xi, *k_eta), strict=True):
            if min(v) <= 0:
                raise s._fail(key, "entries must be > 0")
        return cls(params, n, k_xi, k_eta)

    def step(self, meas: Measurement, wrench: Wrench, dt: float) -> StateEstimate:
        p = self.p
        y = np.concatenate([meas.position, meas.eta1], axis=1)
        if not self.initialized:
            self.z1, self.z2 = y.copy(), np.zeros_like(y)
            self.initialized = True
            return self.estimate()
        phase, slope = self._window.step(y, dt) if self._window.active else ("", None)
        if phase == "anchor":
            self.z1 = y.copy()
            return self.estimate()
        u = np.empty_like(y)
        u[:, 0:3] = g_xi(meas.eta1) * (wrench.thrust / p.mass)[:, None] - self._gravity
        u[:, 3:6] = p.J_inv * wrench.torque + p.Xi * w_eta(self.z2[:, 3:6])
        u -= self._damping * self.z2
        eps = y - self.z1
        z1 = self.z1 + dt * (self.z2 + self.k1 * phi1(eps))
        self.z2 = self.z2 + dt * (u + self.k2 * phi2(eps))
        self.z1 = z1
        if phase == "done":
            self.z1 = y.copy()
            if slope is not None:
                self.z2 = slope
        return self.estimate()

    def reacquire(self, samples: int) -> None:
        """After a gap in the poses: start again from the measurements (qfc.observers.reacquire)."""
        if self.initialized:
            self._window.start(samples)

    def shift_disturbance(self, shift: np.ndarray) -> None:
        """(25) identifies no disturbance: nothing to move (qfc.observers.ftsmo.FTSMO.shift_disturbance)."""

    def estimate(self) -> StateEstimate:
        z1, z2, zero = self.z1, self.z2, self._zeros
        return StateEstimate(z1[:, 0:3], z2[:, 0:3], zero, z1[:, 3:6], z2[:, 3:6], zero)
