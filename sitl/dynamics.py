"""Rigid-body dynamics of the QBall2 (1)-(3) with first-order rotors and ground contact.

State per vehicle, shape (N, 16): xi1 (3), xi2 (3), eta1 (3), eta2 (3), rotor states x (4).
Integrated with classic RK4 over ``substeps`` equal sub-steps per call, so the accuracy does not depend
on the rate at which the controller answers.

The rotors (sitl.rotors.Rotors): by default the thrust itself, T_i' = omega_r (sat(T_cmd_i) - T_i) (Quanser
models the Qball-X4 rotor as a first-order lag, omega_r = 15 rad/s); with ``rotor_bandwidth = None`` the rotor is
ideal (T = sat(T_cmd)); the ``esc`` model lags the rotor speed and gives T = x^2. The delivered thrust is
(1 - gamma_i) g_i T_i (3), g_i the rotor's gain held over a step (its efficiency times the battery's factor,
sitl.plant; 1 by default), times the ground effect's gain at the current height where one is modelled.

The body: by default the nominal parameters; ``body`` (sitl.vehicle.VehicleBody) gives each vehicle its own
mass, inertia, damping, L, K_tau and centre-of-mass offset (its mixer).

Ground contact: the vehicle rests on a floor at z = ``floor`` (0 by default). While it touches the floor and the
net vertical acceleration points down, the floor holds it (no motion). A touchdown (z below the floor after a
sub-step) sets it level on the floor at rest.
"""

from __future__ import annotations

import numpy as np

from qfc.model import QBall2Params, g_xi, w_eta
from sitl.rotors import GroundEffect, Rotors
from sitl.vehicle import VehicleBody, draw_vehicles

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
        body: VehicleBody | None = None,
        rotors: Rotors | None = None,
        ground_effect: GroundEffect | None = None,
    ):
        self.p = params
        self.body = body if body is not None else draw_vehicles(params, [0])  # (1, ...) broadcasts over N
        self.M_T = np.swapaxes(self.body.mixer, 1, 2)  # (N, 4, 4): rows are rotors
        self.rotors = rotors if rotors is not None else Rotors(rotor_bandwidth)
        self.rotor_bandwidth = self.rotors.bandwidth
        self.ground = ground
        self.floor = floor
        self.ground_effect = ground_effect
        self.substeps = substeps
        self._gravity = np.array([0.0, 0.0, params.g])
        self._Lxi = self.body.Lambda_xi
        self._Leta = self.body.Lambda_eta
        self._Jinv = self.body.J_inv
        self._Xi = self.body.Xi

    def derivative(
        self,
        s: np.ndarray,
        thrust_cmd: np.ndarray,
        gamma: np.ndarray,
        d_xi: np.ndarray,
        d_eta: np.ndarray,
        rotor_gain: np.ndarray | None = None,
    ) -> np.ndarray:
        """ds/dt at state ``s`` (N, 16) with the inputs held."""
        return self._derivative(s, self.rotors.setpoint(thrust_cmd),
                                *self._step_constants(gamma, d_xi, d_eta, rotor_gain))

    def _step_constants(self, gamma: np.ndarray, d_xi: np.ndarray, d_eta: np.ndarray,
                        rotor_gain: np.ndarray | None = None):
        """What stays fixed over a step: the faulty mixer scaled by 1/m and J (N, 4, 4), and the constant
        accelerations -G + d_xi and d_eta."""
        scale = np.concatenate([(1.0 / self.body.mass)[:, None], self._Jinv], axis=1)  # (N or 1, 4)
        effective = 1.0 - gamma if rotor_gain is None else (1.0 - gamma) * rotor_gain
        mixer = effective[:, :, None] * (self.M_T * scale[:, None, :])
        return mixer, d_xi - self._gravity, d_eta

    def _rotor_thrust(self, s: np.ndarray) -> np.ndarray:
        """(N, 4) the healthy rotors' thrust at state ``s``, in ground effect where modelled (before faults and
        rotor gains)."""
        thrust = self.rotors.thrust(s[:, ROTORS])
        if self.ground_effect is not None:
            thrust = thrust * self.ground_effect.gain(s[:, 2])[:, None]
        return thrust

    def delivered(self, s: np.ndarray, gamma: np.ndarray, rotor_gain: np.ndarray | None = None) -> np.ndarray:
        """(N, 4) the thrust each rotor delivers at state ``s``: (1 - gamma) g T (3)."""
        effective = 1.0 - gamma if rotor_gain is None else (1.0 - gamma) * rotor_gain
        return effective * self._rotor_thrust(s)

    def _derivative(self, s, setpoint, mixer, acc_const, ang_const):
        ds = np.empty_like(s)
        thrust = self._rotor_thrust(s)
        wrench = np.einsum("ni,nij->nj", thrust, mixer)  # (u_z/m, J tau)
        xi2 = s[:, XI2]
        eta2 = s[:, ETA2]
        ds[:, XI1] = xi2
        ds[:, XI2] = g_xi(s[:, ETA1]) * wrench[:, 0:1] + acc_const - self._Lxi * xi2
        ds[:, ETA1] = eta2
        ds[:, ETA2] = wrench[:, 1:4] + self._Xi * w_eta(eta2) - self._Leta * eta2 + ang_const
        ds[:, ROTORS] = self.rotors.derivative(s[:, ROTORS], setpoint)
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
        rotor_gain: np.ndarray | None = None,
    ) -> np.ndarray:
        """Advance (N, 16) state ``s`` by ``dt`` with the command, faults, rotor gains and disturbances held."""
        thrust_cmd = np.minimum(np.maximum(thrust_cmd, 0.0), self.p.T_max)
        s = s.copy()
        if self.rotors.ideal:
            s[:, ROTORS] = thrust_cmd
        setpoint = self.rotors.setpoint(thrust_cmd)
        h = dt / self.substeps
        f = self._derivative
        const = self._step_constants(gamma, d_xi, d_eta, rotor_gain)
        for _ in range(self.substeps):
            k1 = f(s, setpoint, *const)
            k2 = f(s + 0.5 * h * k1, setpoint, *const)
            k3 = f(s + 0.5 * h * k2, setpoint, *const)
            k4 = f(s + h * k3, setpoint, *const)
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
        self, s: np.ndarray, gamma: np.ndarray, d_xi: np.ndarray, d_eta: np.ndarray,
        rotor_gain: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N, 6) linear and angular accelerations at state ``s`` (for the truth log)."""
        ds = self.derivative(s, self.rotors.thrust(s[:, ROTORS]), gamma, d_xi, d_eta, rotor_gain)
        return np.concatenate([ds[:, XI2], ds[:, ETA2]], axis=1)
