"""Allocation: the inverse of the mixer (2) with thrust saturation 0 <= T_i <= T_max.

T = M^-1 (u_z, tau_phi, tau_theta, tau_psi). When that leaves the box, yaw is given up first: the yaw
moment is scaled by the largest alpha in [0, 1] that keeps T0 + alpha dT_psi inside, where T0 carries
thrust, roll and pitch; what is still outside is clipped. ``saturated`` flags the ticks where anything
was given up.
"""

from __future__ import annotations

import numpy as np

from qfc.config import Section
from qfc.messages import RotorThrusts, Wrench
from qfc.model import QBall2Params, mixer_matrix
from qfc.registry import register


@register("allocation", "inverse_mixer")
class InverseMixer:
    def __init__(self, params: QBall2Params):
        self.T_max = params.T_max
        self.M_inv = np.linalg.inv(mixer_matrix(params))
        self._MinvT = self.M_inv.T

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> InverseMixer:
        s.check_known({"type"})
        return cls(params)

    def step(self, wrench: Wrench) -> RotorThrusts:
        tau = wrench.torque
        base = np.column_stack([wrench.thrust, tau[:, 0], tau[:, 1], np.zeros_like(wrench.thrust)]) @ self._MinvT
        yaw = tau[:, 2:3] * self._MinvT[3][None, :]
        thrust = base + yaw
        outside = np.any((thrust < 0.0) | (thrust > self.T_max), axis=1)
        if np.any(outside):
            alpha = np.ones(len(thrust))
            with np.errstate(divide="ignore", invalid="ignore"):
                up = np.where(yaw > 0, (self.T_max - base) / yaw, np.inf)
                down = np.where(yaw < 0, (0.0 - base) / yaw, np.inf)
            limit = np.clip(np.minimum(up, down).min(axis=1), 0.0, 1.0)
            alpha = np.where(outside, limit, alpha)
            thrust = np.clip(base + alpha[:, None] * yaw, 0.0, self.T_max)
        return RotorThrusts(thrust, outside)
