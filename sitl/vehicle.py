"""The true vehicle the plant flies, which need not be the nominal one the companion models.

Draw k >= 1 of :func:`draw_vehicles` is a QBall2 whose parameters differ from the nominal ones
(configs/vehicle/qball2.toml) by independent uniform factors, p_true = p_nominal (1 + s u), u ~ U[-1, 1], with
the spread s of each group (:class:`VehicleSpread`): the mass; each of Jx, Jy, Jz; each damping term (ax, ay, az,
a_phi, a_theta, a_psi); the arm L; K_tau. Each rotor gets an efficiency eta_i = 1 + s_eta u_i (its thrust is
eta_i times what the nominal rotor gives for the same command), and the centre of mass sits (c_x, c_y) off the
rotor cross's centre, each uniform in [-s_c, s_c] (m, body x and y). Uniform, not truncated normal: every draw
stays within the stated bounds, and a bound is what a datasheet tolerance gives. The spreads are assumptions in
the range of what a hand-built vehicle differs by (the issue's figures), not measurements of a QBall2.

The centre-of-mass offset: the rotors' thrust u_z acts along body z through the cross's centre, c away from
the centre of mass the body turns about, so it adds the moment (0 - c) x (0, 0, u_z) = (-c_y u_z, c_x u_z, 0)
to (tau_phi, tau_theta): m g (-c_y, c_x) in hover (the constant torque of a trimmed vehicle), nothing on the
floor with the rotors off. It enters the mixer (2) as two extra terms of the roll and pitch rows.

A draw is reproducible and independent of the noise seed: its numbers come from numpy's generator seeded with
``[k, VEHICLE_STREAM]``, always in the order of :data:`DRAW_ORDER`. Draw 0 is the nominal vehicle (no spread).
Every array has the leading vehicle axis: vehicle i of a batch has its own draw.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property

import numpy as np

from qfc.config import Section
from qfc.model import QBall2Params

VEHICLE_STREAM = 1000  # a draw's generator is seeded with [draw, VEHICLE_STREAM] (no plant seed in it)
DRAW_ORDER = ("mass", "Jx", "Jy", "Jz", "ax", "ay", "az", "a_phi", "a_theta", "a_psi", "L", "K_tau",
              "eta1", "eta2", "eta3", "eta4", "com_x", "com_y")
_GROUP = {"mass": "mass", "Jx": "inertia", "Jy": "inertia", "Jz": "inertia", "ax": "damping", "ay": "damping",
          "az": "damping", "a_phi": "damping", "a_theta": "damping", "a_psi": "damping", "L": "arm",
          "K_tau": "K_tau"}


@dataclass(frozen=True)
class VehicleSpread:
    """Half-widths of the uniform draws: relative (0.05 = +-5 %), except ``com_offset`` (m, per body axis x, y)."""

    mass: float = 0.05
    inertia: float = 0.15
    damping: float = 0.30
    arm: float = 0.02
    K_tau: float = 0.20
    rotor_efficiency: float = 0.03
    com_offset: float = 0.003

    @classmethod
    def from_config(cls, s: Section) -> VehicleSpread:
        s.check_known(set(cls.__dataclass_fields__))
        d = cls()
        return cls(**{k: s.number(k, getattr(d, k), lo=0.0, hi=0.9 if k != "com_offset" else 0.05)
                      for k in cls.__dataclass_fields__})


def unit_draw(draw: int) -> np.ndarray:
    """The 18 numbers u in [-1, 1] of draw ``draw`` (DRAW_ORDER); zeros for draw 0, the nominal vehicle."""
    if draw == 0:
        return np.zeros(len(DRAW_ORDER))
    return np.random.default_rng([int(draw), VEHICLE_STREAM]).uniform(-1.0, 1.0, len(DRAW_ORDER))


@dataclass(frozen=True)
class VehicleBody:
    """The true parameters of N vehicles, each (N,) or (N, k); ``nominal`` is what they were drawn around."""

    nominal: QBall2Params
    draws: np.ndarray  # (N,) int
    mass: np.ndarray  # (N,) kg
    inertia: np.ndarray  # (N, 3) Jx, Jy, Jz
    Lambda_xi: np.ndarray  # (N, 3) ax, ay, az
    a_eta: np.ndarray  # (N, 3) a_phi, a_theta, a_psi
    L: np.ndarray  # (N,) m
    K_tau: np.ndarray  # (N,)
    rotor_efficiency: np.ndarray  # (N, 4)
    com_offset: np.ndarray  # (N, 2) m, body x and y

    @property
    def n(self) -> int:
        return len(self.draws)

    @property
    def g(self) -> float:
        return self.nominal.g

    @cached_property
    def J_inv(self) -> np.ndarray:
        return 1.0 / self.inertia

    @cached_property
    def Xi(self) -> np.ndarray:
        """(N, 3) Xi of (1) from the true inertia."""
        jx, jy, jz = self.inertia.T
        return np.stack([(jy - jz) / jx, (jz - jx) / jy, (jx - jy) / jz], axis=1)

    @cached_property
    def Lambda_eta(self) -> np.ndarray:
        return self.a_eta / self.inertia

    @cached_property
    def mixer(self) -> np.ndarray:
        """(N, 4, 4): mixer (2) with the true L and K_tau, plus the centre-of-mass moment (-c_y u_z, c_x u_z)
        on the roll and pitch rows (module docstring)."""
        n = self.n
        m = np.zeros((n, 4, 4))
        L, K = self.L, self.K_tau
        m[:, 0, :] = 1.0
        m[:, 1, 2], m[:, 1, 3] = L, -L
        m[:, 2, 0], m[:, 2, 1] = L, -L
        m[:, 3, :2] = K[:, None]
        m[:, 3, 2:] = -K[:, None]
        m[:, 1, :] += -self.com_offset[:, 1:2]
        m[:, 2, :] += self.com_offset[:, 0:1]
        return m

    @property
    def hover_torque(self) -> np.ndarray:
        """(N, 2) the centre-of-mass moment (tau_phi, tau_theta) at hover thrust m g, N m."""
        weight = (self.mass * self.g)[:, None]
        return weight * np.stack([-self.com_offset[:, 1], self.com_offset[:, 0]], axis=1)

    def values(self, i: int) -> dict[str, float]:
        """Vehicle i's drawn parameters by DRAW_ORDER name (com_x, com_y in m)."""
        v = [self.mass[i], *self.inertia[i], *self.Lambda_xi[i], *self.a_eta[i], self.L[i], self.K_tau[i],
             *self.rotor_efficiency[i], *self.com_offset[i]]
        return {name: float(x) for name, x in zip(DRAW_ORDER, v, strict=True)}

    def describe(self, i: int) -> str:
        """One line: vehicle i's draw, every parameter and its change from nominal."""
        v, nom = self.values(i), self.nominal
        parts = [f"{k} {v[k]:.6g} ({100 * (v[k] / getattr(nom, k) - 1):+.1f} %)" for k in _GROUP]
        eta = ", ".join(f"{v[f'eta{j}']:.4f}" for j in range(1, 5))
        tau = self.hover_torque[i]
        d = int(self.draws[i])
        com = f"({1e3 * v['com_x']:+.2f}, {1e3 * v['com_y']:+.2f}) mm"
        return (f"draw {d}{' (nominal)' if d == 0 else ''}: " + ", ".join(parts) + f"; rotor efficiency [{eta}]; "
                f"centre of mass {com} -> hover torque ({tau[0]:+.4f}, {tau[1]:+.4f}) N m")


def draw_vehicles(nominal: QBall2Params, draws: Sequence[int], spread: VehicleSpread | None = None) -> VehicleBody:
    """The true vehicles of draws ``draws`` (one per vehicle of a batch) around ``nominal`` (module docstring)."""
    spread = spread or VehicleSpread()
    u = np.array([unit_draw(int(k)) for k in draws]).reshape(len(draws), len(DRAW_ORDER))
    col = {name: u[:, j] for j, name in enumerate(DRAW_ORDER)}

    def scaled(name: str) -> np.ndarray:
        return getattr(nominal, name) * (1.0 + getattr(spread, _GROUP[name]) * col[name])

    return VehicleBody(
        nominal=nominal,
        draws=np.array([int(k) for k in draws]),
        mass=scaled("mass"),
        inertia=np.stack([scaled(k) for k in ("Jx", "Jy", "Jz")], axis=1),
        Lambda_xi=np.stack([scaled(k) for k in ("ax", "ay", "az")], axis=1),
        a_eta=np.stack([scaled(k) for k in ("a_phi", "a_theta", "a_psi")], axis=1),
        L=scaled("L"),
        K_tau=scaled("K_tau"),
        rotor_efficiency=1.0 + spread.rotor_efficiency * np.stack([col[f"eta{j}"] for j in range(1, 5)], axis=1),
        com_offset=spread.com_offset * np.stack([col["com_x"], col["com_y"]], axis=1),
    )
