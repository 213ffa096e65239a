"""Reference trajectories with analytic first and second derivatives.

- ``helix47``: the experiment's helix (47):
  x_d = 0.2(atan 15 + atan(t - 15)) cos(pi t/6), y_d = ... sin(pi t/6),
  z_d = 0.63 + 0.25 tanh(t - 7.5) + 0.1 tanh(t/3 - 12), psi_d = 0.
- ``helix73``: the FTC simulations' helix (73): r = 0.4, omega = pi/10, z_d = 1.5(1 + tanh(t - 7.5)).
- ``helix``: the same family with every constant in the config.
- ``hover``: a fixed point and yaw.
- ``takeoff_landing``: climb to ``altitude`` around ``t_takeoff``, land around ``t_land`` (tanh ramps).

Radius rho(t) = r(atan(phi) + atan(t - phi)): rho' = r / (1 + (t - phi)^2),
rho'' = -2 r (t - phi) / (1 + (t - phi)^2)^2. A tanh term a tanh((t - c)/s) has derivative
(a/s)(1 - tanh^2) and second derivative -(2a/s^2) tanh (1 - tanh^2).
"""

from __future__ import annotations

import math

import numpy as np

from qfc.config import Section
from qfc.messages import Reference
from qfc.registry import register

TanhTerms = list[tuple[float, float, float]]  # (amplitude a, centre c, scale s)


def _tanh_profile(t: float, offset: float, terms: TanhTerms) -> tuple[float, float, float]:
    z, dz, ddz = offset, 0.0, 0.0
    for a, c, s in terms:
        th = math.tanh((t - c) / s)
        sech2 = 1.0 - th * th
        z += a * th
        dz += a / s * sech2
        ddz += -2.0 * a / (s * s) * th * sech2
    return z, dz, ddz


class Trajectory:
    """Base: ``evaluate(t)`` gives the :class:`Reference` for N vehicles."""

    def __init__(self, n_vehicles: int = 1):
        self.n = n_vehicles

    def point(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float, float]:
        raise NotImplementedError

    def evaluate(self, t: float) -> Reference:
        p, v, a, yaw, yaw_rate, yaw_acc = self.point(t)
        n = self.n
        block = np.empty((3, n, 3))  # one allocation for the three (N, 3) arrays (each C-contiguous)
        block[0], block[1], block[2] = p, v, a  # every vehicle flies the same reference
        angles = np.empty((3, n))
        angles[0], angles[1], angles[2] = yaw, yaw_rate, yaw_acc
        return Reference(block[0], block[1], block[2], angles[0], angles[1], angles[2])


@register("trajectory", "helix")
class Helix(Trajectory):
    """Growing-radius helix of (47)/(73) with a tanh altitude profile."""

    def __init__(
        self,
        radius: float,
        phase: float,
        omega: float,
        z_offset: float,
        z_terms: TanhTerms,
        yaw: float = 0.0,
        n_vehicles: int = 1,
    ):
        super().__init__(n_vehicles)
        self.r, self.phase, self.omega = radius, phase, omega
        self.z_offset, self.z_terms, self.yaw = z_offset, z_terms, yaw
        self.centre = np.zeros(2)  # the helix's axis (a landing "centre = trajectory" spirals into it)

    @classmethod
    def from_config(cls, s: Section, n: int = 1) -> Helix:
        terms = s.table.get("z_terms", [])
        if not isinstance(terms, list) or not all(isinstance(x, list) and len(x) == 3 for x in terms):
            raise s._fail("z_terms", "must be a list of [amplitude, centre, scale] triples")
        return cls(
            s.number("radius", lo=0.0), s.number("phase"), s.number("omega"), s.number("z_offset"),
            [tuple(map(float, x)) for x in terms], s.number("yaw", 0.0), n,
        )

    def point(self, t):
        r, ph, w = self.r, self.phase, self.omega
        u = t - ph
        rho = r * (math.atan(ph) + math.atan(u))
        drho = r / (1.0 + u * u)
        ddrho = -2.0 * r * u / (1.0 + u * u) ** 2
        c, s = math.cos(w * t), math.sin(w * t)
        z, dz, ddz = _tanh_profile(t, self.z_offset, self.z_terms)
        p = np.array([rho * c, rho * s, z])
        v = np.array([drho * c - rho * w * s, drho * s + rho * w * c, dz])
        a = np.array(
            [
                ddrho * c - 2.0 * drho * w * s - rho * w * w * c,
                ddrho * s + 2.0 * drho * w * c - rho * w * w * s,
                ddz,
            ]
        )
        return p, v, a, self.yaw, 0.0, 0.0


@register("trajectory", "helix47")
class Helix47(Helix):
    """(47): the thesis's FD/controller experiment helix."""

    @classmethod
    def from_config(cls, s: Section, n: int = 1) -> Helix47:
        s.check_known({"type"})
        return cls(0.2, 15.0, math.pi / 6.0, 0.63, [(0.25, 7.5, 1.0), (0.1, 36.0, 3.0)], 0.0, n)


@register("trajectory", "helix73")
class Helix73(Helix):
    """(73): the rotor-failure FTC simulations' helix."""

    @classmethod
    def from_config(cls, s: Section, n: int = 1) -> Helix73:
        s.check_known({"type"})
        return cls(0.4, 15.0, math.pi / 10.0, 1.5, [(1.5, 7.5, 1.0)], 0.0, n)


@register("trajectory", "hover")
class Hover(Trajectory):
    def __init__(self, position: list[float], yaw: float = 0.0, n_vehicles: int = 1):
        super().__init__(n_vehicles)
        self.position = np.array(position, dtype=float)
        self.yaw = yaw
        self.centre = self.position[:2]

    @classmethod
    def from_config(cls, s: Section, n: int = 1) -> Hover:
        s.check_known({"type", "position", "yaw"})
        return cls(s.vector("position", 3, (0.0, 0.0, 0.5)), s.number("yaw", 0.0), n)

    def point(self, t):
        z = np.zeros(3)
        return self.position, z, z, self.yaw, 0.0, 0.0


@register("trajectory", "takeoff_landing")
class TakeoffLanding(Trajectory):
    """Climb and land over a fixed x, y: z_d = z_0 + (h/2)[tanh((t - t_takeoff)/s) - tanh((t - t_land)/s)]."""

    def __init__(self, position: list[float], altitude: float, t_takeoff: float, t_land: float,
                 ramp: float = 1.0, yaw: float = 0.0, n_vehicles: int = 1):
        super().__init__(n_vehicles)
        self.xy = np.array(position[:2], dtype=float)
        self.centre = self.xy
        self.ground = float(position[2])
        self.terms = [(altitude / 2.0, t_takeoff, ramp), (-altitude / 2.0, t_land, ramp)]
        self.yaw = yaw

    @classmethod
    def from_config(cls, s: Section, n: int = 1) -> TakeoffLanding:
        s.check_known({"type", "position", "altitude", "t_takeoff", "t_land", "ramp", "yaw"})
        t_up = s.number("t_takeoff", 3.0, lo=0.0)
        t_land = s.number("t_land", 20.0, lo=0.0)
        if t_land <= t_up:
            raise s._fail("t_land", f"must be after t_takeoff ({t_up:g} s), got {t_land:g}")
        return cls(s.vector("position", 3, (0.0, 0.0, 0.0)), s.number("altitude", 0.7, lo=0.0, lo_open=True),
                   t_up, t_land, s.number("ramp", 1.0, lo=0.0, lo_open=True), s.number("yaw", 0.0), n)

    def point(self, t):
        z, dz, ddz = _tanh_profile(t, self.ground, self.terms)
        return (np.array([*self.xy, z]), np.array([0.0, 0.0, dz]), np.array([0.0, 0.0, ddz]),
                self.yaw, 0.0, 0.0)
