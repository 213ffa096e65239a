"""Second-order sliding-mode differentiator core shared by the FT-SMO (6)/(37) and the reference-angle
differentiator.

Non-recursive form of (6), per channel, with output error e = y - z1:

    z1' = z2 + k1 |e|^(2/3) sign(e)
    z2' = u + z3 + k2 |e|^(1/3) sign(e)
    z3' = k3 sign(e)

where u is the known part of the second derivative (the model's input terms; 0 for a pure
differentiator). Gains come from Levant's recursive coefficients (lambda2, lambda1, lambda0) and the
Lipschitz bound L (the thesis's delta-bar) as

    k1 = lambda2 L^(1/3),   k2 = lambda1 lambda2^(1/2) L^(2/3),   k3 = lambda0 L,

since the recursive form's |z1 - v0|^(1/2) equals lambda2^(1/2) L^(1/6) |e|^(1/3). The thesis's
experiment (Ch. 3.8) prints 6.463 = 3 * 10^(1/3), 4.743 = 1.5 * 10^(1/2) and 11 = 1.1 * 10: the recursive
coefficients (3, 1.5, 1.1) with L = 10 (SPEC section 3), which in this form give k = (6.463, 12.06, 11).

Discretization: explicit Euler with the newest measurement, z(k) = z(k-1) + h f(z(k-1), y(k), u(k-1)).
"""

from __future__ import annotations

import numpy as np

LEVANT_RECURSIVE = (3.0, 1.5, 1.1)  # lambda2, lambda1, lambda0 (thesis Ch. 3.8)


def spow(x: np.ndarray, p: float) -> np.ndarray:
    """Signed power |x|^p sign(x), written ``[x]^p`` in the thesis; ``[x]^0`` is sign(x)."""
    if p == 0.0:
        return np.sign(x)
    return np.sign(x) * np.abs(x) ** p


def levant_gains(lipschitz: float, recursive: tuple[float, float, float] = LEVANT_RECURSIVE) -> np.ndarray:
    """(k1, k2, k3) of the non-recursive form from the recursive coefficients and L."""
    l2, l1, l0 = recursive
    L = lipschitz
    return np.array([l2 * L ** (1.0 / 3.0), l1 * np.sqrt(l2) * L ** (2.0 / 3.0), l0 * L])


class SecondOrderDifferentiator:
    """Differentiator state for N vehicles and m channels: z1, z2, z3 each (N, m)."""

    def __init__(self, n_vehicles: int, channels: int, gains: np.ndarray):
        gains = np.asarray(gains, dtype=float)
        if gains.shape == (3,):
            gains = np.tile(gains[:, None], (1, channels))
        if gains.shape != (3, channels):
            raise ValueError(f"gains must be (3,) or (3, {channels}), got {gains.shape}")
        self.k1, self.k2, self.k3 = gains
        self.z1 = np.zeros((n_vehicles, channels))
        self.z2 = np.zeros((n_vehicles, channels))
        self.z3 = np.zeros((n_vehicles, channels))
        self.initialized = False

    def reset(self, y: np.ndarray) -> None:
        """Start at the measurement with zero derivatives."""
        self.z1 = np.array(y, dtype=float)
        self.z2 = np.zeros_like(self.z1)
        self.z3 = np.zeros_like(self.z1)
        self.initialized = True

    def step(self, y: np.ndarray, u: np.ndarray | float, dt: float) -> None:
        if not self.initialized:
            self.reset(y)
            return
        e = y - self.z1
        abs_e = np.abs(e)
        sign_e = np.sign(e)
        cbrt = np.cbrt(abs_e)
        z1 = self.z1 + dt * (self.z2 + self.k1 * sign_e * cbrt * cbrt)
        z2 = self.z2 + dt * (u + self.z3 + self.k2 * sign_e * cbrt)
        self.z3 = self.z3 + dt * (self.k3 * sign_e)
        self.z1, self.z2 = z1, z2
