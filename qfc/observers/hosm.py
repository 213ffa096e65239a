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

Discretizations (``discretization=``):

- ``"euler"`` (default): explicit Euler with the newest measurement, z(k) = z(k-1) + h f(z(k-1), y(k), u(k-1)).
  At h = 2 ms the sign term makes z3 (and through it z2) chatter with amplitude ~ h k3 even on exact data.
- ``"implicit"``: implicit (backward) Euler with the set-valued sign, in the manner of Acary and Brogliato
  (2010) for sliding-mode systems and of Mojallizadeh, Brogliato and Acary (2021) for Levant's differentiator:

      z1(k) = z1(k-1) + h (z2(k) + k1 [e(k)]^(2/3))
      z2(k) = z2(k-1) + h (u + z3(k) + k2 [e(k)]^(1/3))
      z3(k) = z3(k-1) + h k3 Sgn(e(k)),      e(k) = y(k) - z1(k),  Sgn(0) = [-1, 1].

  Eliminating z2(k), z3(k) leaves one scalar generalized equation per channel in s = e(k):

      w = s + h k1 [s]^(2/3) + h^2 k2 [s]^(1/3) + h^3 k3 Sgn(s),
      w = y(k) - z1(k-1) - h z2(k-1) - h^2 (u + z3(k-1))

  whose right-hand side is maximal monotone, so it has exactly one solution: s = 0 with
  Sgn(s) = w / (h^3 k3) when |w| <= h^3 k3 (the discrete sliding mode: no numerical chattering),
  otherwise s = sign(w) r^3 with r > 0 the single positive root of r^3 + h k1 r^2 + h^2 k2 r = |w| - h^3 k3
  (Newton's method from the right, monotone for this convex cubic). The model input u is taken explicitly.
"""

from __future__ import annotations

import numpy as np

from qfc.jit import contiguous, kernel
from qfc.observers.reacquire import SlopeWindow

LEVANT_RECURSIVE = (3.0, 1.5, 1.1)  # lambda2, lambda1, lambda0 (thesis Ch. 3.8)
DISCRETIZATIONS = ("euler", "implicit")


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

    def __init__(self, n_vehicles: int, channels: int, gains: np.ndarray, discretization: str = "euler"):
        if discretization not in DISCRETIZATIONS:
            raise ValueError(f"discretization must be one of {', '.join(DISCRETIZATIONS)}, got {discretization!r}")
        self.discretization = discretization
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
        self._window = SlopeWindow()
        self._held_z3: np.ndarray | None = None

    def reacquire(self, samples: int) -> None:
        """After a gap in the measurements: the next sample becomes z1, the slope of the ``samples`` after it z2;
        z3 is held meanwhile (qfc.observers.reacquire)."""
        if self.initialized:
            self._window.start(samples)
            self._held_z3 = self.z3.copy()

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
        if self._window.active:
            self._reacquire_step(y, u, dt)
            return
        if self.discretization == "implicit":
            self._step_implicit(y, u, dt)
            return
        self._step_euler(y, u, dt)

    def _reacquire_step(self, y: np.ndarray, u: np.ndarray | float, dt: float) -> None:
        phase, slope = self._window.step(y, dt)
        if phase == "anchor":
            self.z1 = np.array(y, dtype=float)
            return
        if self.discretization == "implicit":
            self._step_implicit(y, u, dt)
        else:
            self._step_euler(y, u, dt)
        self.z3 = self._held_z3.copy()
        if phase == "done":
            self.z1 = np.array(y, dtype=float)
            if slope is not None:
                self.z2 = slope

    def _step_euler(self, y: np.ndarray, u: np.ndarray | float, dt: float) -> None:
        """Explicit Euler (:func:`_euler`); new arrays each step, so estimates handed out before stay as they were."""
        y = np.ascontiguousarray(y, dtype=float)
        u = contiguous(u, y.shape)
        z1, z2, z3 = np.empty_like(y), np.empty_like(y), np.empty_like(y)
        _euler(y, u, dt, self.z1, self.z2, self.z3, self.k1, self.k2, self.k3, z1, z2, z3)
        self.z1, self.z2, self.z3 = z1, z2, z3

    def _step_implicit(self, y: np.ndarray, u: np.ndarray | float, h: float) -> None:
        """Backward Euler with the set-valued sign (see the module docstring)."""
        k1, k2, k3 = self.k1, self.k2, self.k3
        w = y - self.z1 - h * self.z2 - h * h * (u + self.z3)
        jump = h**3 * k3
        c = np.abs(w) - jump
        sliding = c <= 0.0
        r = solve_positive_cubic(h * k1, h * h * k2, np.maximum(c, 0.0))
        sign_w = np.sign(w)
        sgn = np.where(sliding, w / np.where(jump > 0.0, jump, 1.0), sign_w)  # the selection of Sgn(s)
        s13 = np.where(sliding, 0.0, sign_w * r)  # [s]^(1/3)
        self.z3 = self.z3 + h * k3 * sgn
        self.z2 = self.z2 + h * (u + self.z3 + k2 * s13)
        self.z1 = y - s13**3


@kernel
def _euler(y, u, dt, z1, z2, z3, k1, k2, k3, z1_next, z2_next, z3_next):  # pragma: no cover - compiled
    """One explicit Euler step of the differentiator with input u, per vehicle and channel (e = y - z1):

        z1' = z2 + k1 |e|^(2/3) sign(e),   z2' = u + z3 + k2 |e|^(1/3) sign(e),   z3' = k3 sign(e)."""
    for v in range(y.shape[0]):
        for c in range(y.shape[1]):
            e = y[v, c] - z1[v, c]
            sign_e = np.sign(e)
            cbrt = np.cbrt(abs(e))
            z1_next[v, c] = z1[v, c] + dt * (z2[v, c] + k1[c] * sign_e * cbrt * cbrt)
            z2_next[v, c] = z2[v, c] + dt * (u[v, c] + z3[v, c] + k2[c] * sign_e * cbrt)
            z3_next[v, c] = z3[v, c] + dt * (k3[c] * sign_e)


def solve_positive_cubic(a: np.ndarray | float, b: np.ndarray | float, c: np.ndarray, iterations: int = 60,
                         rtol: float = 1e-12) -> np.ndarray:
    """The root r >= 0 of r^3 + a r^2 + b r = c for a, b >= 0, c >= 0 (elementwise).

    f(r) = r^3 + a r^2 + b r - c is increasing and convex on r >= 0 with f(0) = -c <= 0, and f(c^(1/3)) >= 0,
    so Newton's method started at r = c^(1/3) decreases monotonically to the root.
    """
    c = np.asarray(c, dtype=float)
    a = np.broadcast_to(np.asarray(a, dtype=float), c.shape)
    b = np.broadcast_to(np.asarray(b, dtype=float), c.shape)
    r = np.cbrt(c)
    for _ in range(iterations):
        f = ((r + a) * r + b) * r - c
        df = (3.0 * r + 2.0 * a) * r + b
        step = np.where(df > 0.0, f / np.where(df > 0.0, df, 1.0), 0.0)
        r = np.maximum(r - step, 0.0)
        if np.all(np.abs(step) <= rtol * np.maximum(r, 1e-300)):
            break
    return r
