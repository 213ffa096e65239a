"""Full finite-time sliding-mode observer, FT-SMO (6).

    xi1_hat'  = xi2_hat + K1 [e_xi]^(2/3)                                   (6a)
    xi2_hat'  = g_xi(eta1) u_z/m - G - Lambda_xi xi2_hat + xi3_hat + K2 [e_xi]^(1/3)   (6b)
    xi3_hat'  = K3 [e_xi]^0                                                 (6c)
    eta1_hat' = eta2_hat + K4 [e_eta]^(2/3)                                 (6d)
    eta2_hat' = J tau + Xi w_eta(eta2_hat) - Lambda_eta eta2_hat + eta3_hat + K5 [e_eta]^(1/3) (6e)
    eta3_hat' = K6 [e_eta]^0                                                (6f)

with e_xi = xi1 - xi1_hat and e_eta = eta1 - eta1_hat (measured minus estimated). The model terms use the
estimated velocities (the true ones are not measured) and the wrench the loop commanded on the previous
tick. xi3_hat and eta3_hat identify the disturbances d_xi, d_eta (7). Gains: see qfc.observers.hosm.

Discretization (config key ``discretization``): ``"euler"`` (explicit) or ``"implicit"`` (backward Euler with
the set-valued sign, chattering-free; qfc.observers.hosm). tools/observer_discretization.py compares them.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from qfc.config import Section
from qfc.jit import kernel
from qfc.messages import Measurement, StateEstimate, Wrench
from qfc.model import QBall2Params
from qfc.observers.hosm import DISCRETIZATIONS, LEVANT_RECURSIVE, SecondOrderDifferentiator, levant_gains
from qfc.registry import register


@register("observer", "ftsmo")
class FTSMO:
    def __init__(
        self,
        params: QBall2Params,
        n_vehicles: int = 1,
        lipschitz_xi: float | Sequence[float] = 10.0,
        lipschitz_eta: float | Sequence[float] = 10.0,
        recursive: tuple[float, float, float] = LEVANT_RECURSIVE,
        discretization: str = "euler",
    ):
        self.p = params
        # delta-bar per channel (x, y, z, phi, theta, psi); a number stands for its three channels.
        deltas = np.concatenate([np.broadcast_to(np.asarray(lipschitz_xi, float), (3,)),
                                 np.broadcast_to(np.asarray(lipschitz_eta, float), (3,))])
        # One differentiator over the six channels: (6a)-(6c) and (6d)-(6f) have the same form, so a single step
        # serves both.
        gains = np.stack([levant_gains(float(d), recursive) for d in deltas], axis=1)  # (3, 6)
        self.gains_xi, self.gains_eta = gains[:, :3], gains[:, 3:]
        self.hosm = SecondOrderDifferentiator(n_vehicles, 6, gains, discretization)
        self._damping = np.concatenate([params.Lambda_xi, params.Lambda_eta])
        self._y = np.zeros((n_vehicles, 6))
        self._u = np.zeros((n_vehicles, 6))

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> FTSMO:
        s.check_known({"type", "delta", "delta_xi", "delta_eta", "recursive_coefficients", "discretization"})
        delta = s.number("delta", 10.0, lo=0.0, lo_open=True)
        rec = s.vector("recursive_coefficients", 3, LEVANT_RECURSIVE, lo=0.0)
        per_channel = []
        for key in ("delta_xi", "delta_eta"):  # a number, or one per channel (x, y, z) / (phi, theta, psi)
            values = s.vector(key, 3, [delta] * 3, lo=0.0)
            if min(values) <= 0:
                raise s._fail(key, "must be > 0")
            per_channel.append(values[0] if len(set(values)) == 1 else values)
        return cls(params, n, per_channel[0], per_channel[1], tuple(rec),
                   s.string("discretization", "euler", choices=DISCRETIZATIONS))

    def step(self, meas: Measurement, wrench: Wrench, dt: float) -> StateEstimate:
        p = self.p
        u, y = self._u, self._y
        _model_input(np.ascontiguousarray(meas.eta1, dtype=float), self.hosm.z2,
                     np.ascontiguousarray(wrench.thrust, dtype=float), np.ascontiguousarray(wrench.torque, dtype=float),
                     p.mass, p.g, p.J_inv, p.Xi, self._damping, u)
        y[:, 0:3] = meas.position
        y[:, 3:6] = meas.eta1
        self.hosm.step(y, u, dt)
        return self.estimate()

    def shift_disturbance(self, shift: np.ndarray) -> None:
        """Add ``shift`` (N, 6) to the disturbance identifications (xi3_hat, eta3_hat): the supervisor's bumpless
        transfer when it moves part of what they identified into the model input (a loss it accommodates)."""
        self.hosm.z3 = self.hosm.z3 + shift

    def reacquire(self, samples: int) -> None:
        """After a gap in the poses: start again from the measurements (qfc.observers.reacquire)."""
        self.hosm.reacquire(samples)

    def estimate(self) -> StateEstimate:
        h = self.hosm
        return StateEstimate(h.z1[:, 0:3], h.z2[:, 0:3], h.z3[:, 0:3], h.z1[:, 3:6], h.z2[:, 3:6], h.z3[:, 3:6])


@kernel
def _model_input(eta1, z2, thrust, torque, mass, g, J_inv, Xi, damping, u):  # pragma: no cover - compiled
    """The model part of (6b) and (6e) per vehicle, into ``u`` (N, 6): g_xi(eta1) u_z / m - G - Lambda_xi xi2_hat
    and J tau + Xi w_eta(eta2_hat) - Lambda_eta eta2_hat, on the estimated velocities ``z2`` (N, 6)."""
    for v in range(eta1.shape[0]):
        cphi, sphi = np.cos(eta1[v, 0]), np.sin(eta1[v, 0])
        cth, sth = np.cos(eta1[v, 1]), np.sin(eta1[v, 1])
        cpsi, spsi = np.cos(eta1[v, 2]), np.sin(eta1[v, 2])
        a = thrust[v] / mass
        u[v, 0] = (cphi * sth * cpsi + sphi * spsi) * a - damping[0] * z2[v, 0]
        u[v, 1] = (cphi * sth * spsi - sphi * cpsi) * a - damping[1] * z2[v, 1]
        u[v, 2] = (cphi * cth) * a - g - damping[2] * z2[v, 2]
        p_rate, t_rate, s_rate = z2[v, 3], z2[v, 4], z2[v, 5]
        gyro = (t_rate * s_rate, p_rate * s_rate, p_rate * t_rate)  # w_eta of (1b)
        for c in range(3):
            u[v, 3 + c] = J_inv[c] * torque[v, c] + Xi[c] * gyro[c] - damping[3 + c] * z2[v, 3 + c]
