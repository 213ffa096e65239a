"""Rigid-body dynamics of the QBall2 (1)-(3) with first-order rotors and ground contact.

State per vehicle, shape (N, 16): xi1 (3), xi2 (3), eta1 (3), eta2 (3), rotor thrusts T (4).
Integrated with classic RK4 over ``substeps`` equal sub-steps per call, so the accuracy does not depend
on the rate at which the controller answers.

Rotor i follows T_i' = omega_r (sat(T_cmd_i) - T_i) (Quanser models the Qball-X4 rotor as a first-order
lag, omega_r = 15 rad/s); with ``rotor_bandwidth = None`` the rotor is ideal (T = sat(T_cmd)). The
delivered thrust is (1 - gamma_i) T_i (3).

Ground contact: the vehicle rests on a floor at z = ``floor`` (0 by default). While it touches the floor and the
net vertical acceleration points down, the floor holds it (no motion). A touchdown (z below the floor after a
sub-step) sets it level on the floor at rest.
"""

from __future__ import annotations

import numpy as np

from qfc.model import QBall2Params, g_xi, mixer_matrix, w_eta

XI1 = slice(0, 3)
XI2 = slice(3, 6)
ETA1 = slice(6, 9)
ETA2 = slice(9, 12)
ROTORS = slice(12, 16)
STATE_SIZE = 16


class QuadrotorDynamics:
    """One integrator for N vehicles; ``step`` advances the state by ``dt``."""

    def __init__(
        self,
        params: QBall2Params,
        rotor_bandwidth: float | None,
        ground: bool,
        substeps: int = 2,
        floor: float = 0.0,
    ):
        self.p = params
        self.M_T = mixer_matrix(params).T
        self.rotor_bandwidth = rotor_bandwidth
        self.ground = ground
        self.floor = floor
        self.substeps = substeps
        self._gravity = np.array([0.0, 0.0, params.g])
        self._Lxi = params.Lambda_xi
        self._Leta = params.Lambda_eta
        self._Jinv = params.J_inv
        self._Xi = params.Xi

    def derivative(
        self,
        s: np.ndarray,
        thrust_cmd: np.ndarray,
        gamma: np.ndarray,
        d_xi: np.ndarray,
        d_eta: np.ndarray,
    ) -> np.ndarray:
        """ds/dt at state ``s`` (N, 16) with the inputs held."""
        return self._derivative(s, thrust_cmd, *self._step_constants(gamma, d_xi, d_eta))

    def _step_constants(self, gamma: np.ndarray, d_xi: np.ndarray, d_eta: np.ndarray):
        """What stays fixed over a step: the faulty mixer scaled by 1/m and J (N, 4, 4), and the constant
        accelerations -G + d_xi and d_eta."""
        scale = np.concatenate([[1.0 / self.p.mass], self._Jinv])
        mixer = (1.0 - gamma)[:, :, None] * (self.M_T * scale)[None, :, :]
        return mixer, d_xi - self._gravity, d_eta

    def _derivative(self, s, thrust_cmd, mixer, acc_const, ang_const):
        ds = np.empty_like(s)
        thrust = s[:, ROTORS]
        wrench = np.einsum("ni,nij->nj", thrust, mixer)  # (u_z/m, J tau)
        xi2 = s[:, XI2]
        eta2 = s[:, ETA2]
        ds[:, XI1] = xi2
        ds[:, XI2] = g_xi(s[:, ETA1]) * wrench[:, 0:1] + acc_const - self._Lxi * xi2
        ds[:, ETA1] = eta2
        ds[:, ETA2] = wrench[:, 1:4] + self._Xi * w_eta(eta2) - self._Leta * eta2 + ang_const
        if self.rotor_bandwidth is None:
            ds[:, ROTORS] = 0.0
        else:
            ds[:, ROTORS] = self.rotor_bandwidth * (thrust_cmd - thrust)
        if self.ground:
            held = (s[:, 2] <= self.floor) & (ds[:, 5] <= 0.0)
            if held.any():
                ds[held, 0:12] = 0.0
        return ds

    def contact(self, s: np.ndarray) -> np.ndarray:
        """(N,) bool: the vehicle touches the floor."""
        return s[:, 2] <= self.floor

    def step(
        self,
        s: np.ndarray,
        thrust_cmd: np.ndarray,
        gamma: np.ndarray,
        d_xi: np.ndarray,
        d_eta: np.ndarray,
        dt: float,
    ) -> np.ndarray:
        """Advance (N, 16) state ``s`` by ``dt`` with the command, faults and disturbances held."""
        thrust_cmd = np.minimum(np.maximum(thrust_cmd, 0.0), self.p.T_max)
        s = s.copy()
        if self.rotor_bandwidth is None:
            s[:, ROTORS] = thrust_cmd
        h = dt / self.substeps
        f = self._derivative
        const = self._step_constants(gamma, d_xi, d_eta)
        for _ in range(self.substeps):
            k1 = f(s, thrust_cmd, *const)
            k2 = f(s + 0.5 * h * k1, thrust_cmd, *const)
            k3 = f(s + 0.5 * h * k2, thrust_cmd, *const)
            k4 = f(s + h * k3, thrust_cmd, *const)
            s = s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            if self.ground:
                below = s[:, 2] < self.floor
                if np.any(below):
                    s[below, 2] = self.floor
                    s[below, 3:6] = 0.0
                    s[below, 6:8] = 0.0
                    s[below, 9:12] = 0.0
        return s

    def accelerations(
        self, s: np.ndarray, gamma: np.ndarray, d_xi: np.ndarray, d_eta: np.ndarray
    ) -> np.ndarray:
        """(N, 6) linear and angular accelerations at state ``s`` (for the truth log)."""
        ds = self.derivative(s, s[:, ROTORS], gamma, d_xi, d_eta)
        return np.concatenate([ds[:, XI2], ds[:, ETA2]], axis=1)
