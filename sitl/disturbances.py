"""Disturbances that act on the plant: the thesis's sinusoid set (74)/(75) and the lab fan's gusts.

Both return accelerations (d_xi, d_eta) of (1), shape (N, 3) each.
"""

from __future__ import annotations

import numpy as np

from qfc.model import QBall2Params
from sitl.noise import NormalStreams
from sitl.vehicle import VehicleBody

_W = (0.2, 0.3, 0.4, 2.0, 3.0, 4.0)  # omega_1..omega_6 of (74), rad/s


class SinusoidDisturbance:
    """The (74) set, or (75) which changes d_theta's offset from 3 to 2, times ``scale``.

    d_x = 0.2 + 0.1[sin w1 t + cos w6 t]          d_phi   = -2 - 0.5[cos w3 t + sin w6 t]
    d_y = -0.2 + 0.1[sin w5 t - cos w2 t]         d_theta = 3 - 0.5[sin w1 t - cos w5 t]   (75: 2 - ...)
    d_z = -2 - sin w3 t + cos w4 t                d_psi   = 1.5 + 0.5[sin w2 t + cos w4 t]

    The thesis fails rotor 1, and its d_theta > 0 is what (69a) needs: rotor 2 can only push pitch down, the
    disturbance pushes it up. ``mirror`` = 2, 3, 4 maps the attitude disturbances the way the vehicle's
    symmetry maps rotor 1 onto that rotor, so that the same constraint holds for it: 2 flips d_theta
    ((69b)); 3 exchanges d_phi and d_theta ((69c)) and flips d_psi (rotors 3, 4 turn the other way round);
    4 puts -d_theta on roll ((69d)), d_phi on pitch and flips d_psi. 1 is the set as printed.
    """

    def __init__(self, variant: str = "74", scale: float = 1.0, mirror: int = 1):
        if variant not in ("74", "75"):
            raise ValueError(f"sinusoid variant must be '74' or '75', got {variant!r}")
        if mirror not in (1, 2, 3, 4):
            raise ValueError(f"mirror must be a rotor 1..4, got {mirror!r}")
        self.theta_offset = 3.0 if variant == "74" else 2.0
        self.scale = scale
        self.mirror = mirror

    def __call__(self, t: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        w1, w2, w3, w4, w5, w6 = _W
        s, c = np.sin, np.cos
        d_xi = np.array(
            [
                0.2 + 0.1 * (s(w1 * t) + c(w6 * t)),
                -0.2 + 0.1 * (s(w5 * t) - c(w2 * t)),
                -2.0 - s(w3 * t) + c(w4 * t),
            ]
        )
        d_eta = np.array(
            [
                -2.0 - 0.5 * (c(w3 * t) + s(w6 * t)),
                self.theta_offset - 0.5 * (s(w1 * t) - c(w5 * t)),
                1.5 + 0.5 * (s(w2 * t) + c(w4 * t)),
            ]
        )
        phi, theta, psi = d_eta
        d_eta = {1: d_eta, 2: np.array([phi, -theta, psi]), 3: np.array([theta, phi, -psi]),
                 4: np.array([-theta, phi, -psi])}[self.mirror]
        return np.tile(self.scale * d_xi, (n, 1)), np.tile(self.scale * d_eta, (n, 1))


class FanGusts:
    """Wind from the lab's industrial fan along the x-y diagonal (thesis 2.3.3, Fig. 44).

    The wind speed is an Ornstein-Uhlenbeck process around ``mean_speed`` with time constant ``tau``,
    kept within [min_speed, max_speed] (the thesis measured 2.1-4.2 m/s). The wind acts through the
    model's damping terms: the drag -Lambda_xi xi2 of (1) becomes -Lambda_xi (xi2 - v_wind), i.e.
    d_xi = drag_gain * Lambda_xi v_wind, with each vehicle's own (true) Lambda_xi where ``params`` is a drawn body.
    """

    def __init__(
        self,
        params: QBall2Params | VehicleBody,
        noise: NormalStreams,
        mean_speed: float = 3.0,
        min_speed: float = 2.0,
        max_speed: float = 4.0,
        sigma: float = 0.6,
        tau: float = 2.0,
        azimuth_deg: float = 45.0,
        drag_gain: float = 1.0,
    ):
        self.noise = noise  # width 1: one normal per vehicle and step
        self.mean = mean_speed
        self.lo, self.hi = min_speed, max_speed
        self.sigma, self.tau = sigma, tau
        az = np.deg2rad(azimuth_deg)
        self.direction = np.array([np.cos(az), np.sin(az), 0.0])
        self.gain = drag_gain * params.Lambda_xi
        self.speed = np.full(len(noise.generators), float(mean_speed))  # (N,) m/s

    def step(self, dt: float, n: int) -> tuple[np.ndarray, np.ndarray]:
        """(d_xi, d_eta) of the N = ``n`` vehicles over the next step, each in its own gusts."""
        a = np.exp(-dt / self.tau)
        noise = self.sigma * np.sqrt(1.0 - a * a) * self.noise.draw()[:, 0]
        self.speed = np.minimum(np.maximum(self.mean + a * (self.speed - self.mean) + noise, self.lo), self.hi)
        d_xi = self.gain * self.direction * self.speed[:, None]
        return d_xi, np.zeros((n, 3))

    @property
    def wind(self) -> np.ndarray:
        """(N, 3) wind velocity, m/s."""
        return self.direction * self.speed[:, None]
