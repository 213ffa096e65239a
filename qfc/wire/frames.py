"""Frame conversion between the thesis frames and the MAVLink wire frames (SPEC section 8).

The thesis uses world x forward, y left, z up and body axes aligned with it at zero attitude
(FLU-like). MAVLink uses world NED and body FRD. Both conversions flip y and z:

    p_ned = P p_thesis,   R_ned_frd = P R_thesis P,   P = diag(1, -1, -1).

Since P R_z(psi) P = R_z(-psi), P R_y(theta) P = R_y(-theta) and P R_x(phi) P = R_x(phi), the Z-Y-X
Euler angles map as (phi, theta, psi)_ned = (phi, -theta, -psi)_thesis. This module is the only place
in qfc or sitl that knows about the wire frames. Quaternions on the wire are (w, x, y, z).

The Euler <-> quaternion conversions are the closed-form Z-Y-X formulas rather than scipy's Rotation: they
run on every pose at 500 Hz and scipy's per-call overhead for one vehicle was a fifth of the lockstep step
budget. tests/test_frames.py checks them against scipy.spatial.transform.Rotation.
"""

from __future__ import annotations

import numpy as np

from qfc.jit import kernel

_FLIP = np.array([1.0, -1.0, -1.0])


def position_to_ned(position: np.ndarray) -> np.ndarray:
    """Thesis world (x fwd, y left, z up) -> NED, (N, 3)."""
    return position * _FLIP


def position_from_ned(position_ned: np.ndarray) -> np.ndarray:
    """NED -> thesis world, (N, 3)."""
    return position_ned * _FLIP


def euler_to_ned(eta1: np.ndarray) -> np.ndarray:
    """Thesis Z-Y-X Euler angles (or their rates), (N, 3) -> NED/FRD ones (phi, -theta, -psi) (GCS view)."""
    return eta1 * _FLIP


def euler_to_quaternion_ned(eta1: np.ndarray) -> np.ndarray:
    """Thesis Euler angles (phi, theta, psi), (N, 3) -> wire quaternion (w, x, y, z) of FRD in NED, (N, 4)."""
    eta1 = np.ascontiguousarray(eta1, dtype=float)
    q = np.empty((len(eta1), 4))
    _euler_to_quaternion(eta1, q)
    return q


def quaternion_ned_to_euler(q_wxyz: np.ndarray) -> np.ndarray:
    """Wire quaternion (w, x, y, z), (N, 4) -> thesis Euler angles (phi, theta, psi), psi in (-pi, pi]."""
    q_wxyz = np.ascontiguousarray(q_wxyz, dtype=float)
    eta1 = np.empty((len(q_wxyz), 3))
    _quaternion_to_euler(q_wxyz, eta1)
    return eta1


def warm_up() -> None:
    """Load the compiled conversions (numba's start-up and the cached kernels) before a clock runs."""
    quaternion_ned_to_euler(euler_to_quaternion_ned(np.zeros((1, 3))))


@kernel
def _euler_to_quaternion(eta1, q):  # pragma: no cover - compiled
    """Z-Y-X angles of NED/FRD (phi, -theta, -psi) -> (w, x, y, z)."""
    for v in range(eta1.shape[0]):
        cr, sr = np.cos(0.5 * eta1[v, 0]), np.sin(0.5 * eta1[v, 0])
        cp, sp = np.cos(0.5 * -eta1[v, 1]), np.sin(0.5 * -eta1[v, 1])
        cy, sy = np.cos(0.5 * -eta1[v, 2]), np.sin(0.5 * -eta1[v, 2])
        q[v, 0] = cr * cp * cy + sr * sp * sy
        q[v, 1] = sr * cp * cy - cr * sp * sy
        q[v, 2] = cr * sp * cy + sr * cp * sy
        q[v, 3] = cr * cp * sy - sr * sp * cy


@kernel
def _quaternion_to_euler(q, eta1):  # pragma: no cover - compiled
    for v in range(q.shape[0]):
        w, x, y, z = q[v, 0], q[v, 1], q[v, 2], q[v, 3]
        eta1[v, 0] = np.arctan2(2.0 * (w * x + y * z), 1.0 - 2.0 * (x * x + y * y))
        eta1[v, 1] = -np.arcsin(min(max(2.0 * (w * y - z * x), -1.0), 1.0))
        psi = -np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        # -(-pi) would give +pi at the branch cut's other side; keep psi in (-pi, pi].
        eta1[v, 2] = psi + 2 * np.pi if psi <= -np.pi else psi


class YawUnwrapper:
    """Turns the wire's psi in (-pi, pi] into a continuous angle (SPEC section 4).

    After a rotor failure the vehicle spins and psi grows without bound; the controller needs the
    unwrapped angle. State: the last unwrapped yaw per vehicle, (N,).
    """

    def __init__(self, n_vehicles: int):
        self.last = np.zeros(n_vehicles)
        self.started = False

    def step(self, psi_wrapped: np.ndarray) -> np.ndarray:
        if not self.started:
            self.last = psi_wrapped.astype(float).copy()
            self.started = True
            return self.last.copy()
        delta = np.remainder(psi_wrapped - self.last + np.pi, 2 * np.pi) - np.pi
        self.last = self.last + delta
        return self.last.copy()
