"""The emergency landing of Case 3 (5.4.3), started from wherever the vehicle is.

The thesis multiplies the helix (73) by theta(t) = exp(-0.1 (t - t_f)) after the failure and lowers z_d with
1.5 [tanh(t - phi/2) - tanh((t - t_f - 40)/3)]. Here, for a landing started at t0 over the landing point c
(the vehicle's position at t0, or the trajectory's centre):

    xy_d(t) = c + (xy_ref(t) - c) exp(-k (t - t0))                       spiral in, k = ``spiral_rate``
    z_d(t)  = z_floor + (z_ref(t) - z_floor) sigma(t),
    sigma(t) = (1 - tanh((t - t0 - t_delay) / s)) / (1 + tanh(t_delay / s))

with xy_ref, z_ref the trajectory that was being flown; sigma(t0) = 1, so the reference is continuous at t0
(the normalization differs from the thesis's 1/2 by 2.6e-12 for Case 3's 40 s and 3 s); the derivatives follow
analytically.
Case 3 is k = 0.1 1/s, t_delay = 40 s, s = 3 s with c the helix's axis (the origin).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qfc.config import Section
from qfc.messages import Reference

CENTRES = ("below", "trajectory")


@dataclass(frozen=True)
class LandingSettings:
    spiral_rate: float = 0.1  # 1/s
    descent_delay: float = 10.0  # s from the start of the landing to the middle of the descent
    descent_scale: float = 3.0  # s
    centre: str = "below"  # "below": the vehicle's position when the landing starts; "trajectory": its axis
    floor: float = 0.0  # m, height of the floor the reference descends to
    touchdown_height: float = 0.05  # m above the floor: touchdown when the estimate is below it ...
    touchdown_speed: float = 0.25  # m/s ... and descending slower than this, with the reference down
    spin_down_time: float = 0.5  # s: thrusts ramp to zero after touchdown

    @classmethod
    def from_config(cls, s: Section) -> LandingSettings:
        s.check_known(set(cls.__dataclass_fields__))
        d = cls()
        return cls(
            s.number("spiral_rate", d.spiral_rate, lo=0.0),
            s.number("descent_delay", d.descent_delay, lo=0.0),
            s.number("descent_scale", d.descent_scale, lo=0.0, lo_open=True),
            s.string("centre", d.centre, choices=CENTRES),
            s.number("floor", d.floor),
            s.number("touchdown_height", d.touchdown_height, lo=0.0, lo_open=True),
            s.number("touchdown_speed", d.touchdown_speed, lo=0.0, lo_open=True),
            s.number("spin_down_time", d.spin_down_time, lo=0.0, lo_open=True),
        )


class SpiralLanding:
    """Landing references for the vehicles that are landing; the others keep the flown reference."""

    def __init__(self, settings: LandingSettings, n_vehicles: int):
        self.s = settings
        self.start = np.full(n_vehicles, np.nan)  # t0 per vehicle (NaN: not landing)
        self.centre = np.zeros((n_vehicles, 2))

    def begin(self, rows: np.ndarray, t: float, position: np.ndarray, trajectory_centre: np.ndarray) -> None:
        """Start landing ``rows`` at time t from the measured ``position`` (K, 3)."""
        self.start[rows] = t
        self.centre[rows] = position[:, :2] if self.s.centre == "below" else trajectory_centre[None, :2]

    @property
    def landing(self) -> np.ndarray:
        return ~np.isnan(self.start)

    def descent_left(self, t: float) -> np.ndarray:
        """(N,) sigma(t), the fraction of the height still to descend; 1 if not landing."""
        u = (t - self.start - self.s.descent_delay) / self.s.descent_scale
        return np.where(self.landing, self._scale * (1.0 - np.tanh(np.nan_to_num(u))), 1.0)

    @property
    def _scale(self) -> float:
        return 1.0 / (1.0 + np.tanh(self.s.descent_delay / self.s.descent_scale))

    def reference(self, t: float, ref: Reference) -> Reference:
        rows = np.flatnonzero(self.landing)
        if rows.size == 0:
            return ref
        s = self.s
        out = Reference(ref.position.copy(), ref.velocity.copy(), ref.acceleration.copy(), ref.yaw.copy(),
                        ref.yaw_rate.copy(), ref.yaw_acceleration.copy(),
                        None if ref.yaw_free is None else ref.yaw_free.copy())
        tau = t - self.start[rows]
        k = s.spiral_rate
        decay = np.exp(-k * tau)[:, None]
        c = self.centre[rows]
        rel, drel, ddrel = ref.position[rows, :2] - c, ref.velocity[rows, :2], ref.acceleration[rows, :2]
        out.position[rows, :2] = c + rel * decay
        out.velocity[rows, :2] = (drel - k * rel) * decay
        out.acceleration[rows, :2] = (ddrel - 2.0 * k * drel + k * k * rel) * decay
        th = np.tanh((tau - s.descent_delay) / s.descent_scale)
        c = self._scale
        sigma = c * (1.0 - th)
        dsigma = -c * (1.0 - th * th) / s.descent_scale
        ddsigma = 2.0 * c * (1.0 - th * th) * th / (s.descent_scale * s.descent_scale)
        h, dh, ddh = ref.position[rows, 2] - s.floor, ref.velocity[rows, 2], ref.acceleration[rows, 2]
        out.position[rows, 2] = s.floor + h * sigma
        out.velocity[rows, 2] = dh * sigma + h * dsigma
        out.acceleration[rows, 2] = ddh * sigma + 2.0 * dh * dsigma + h * ddsigma
        return out


def trajectory_centre(trajectory) -> np.ndarray:
    """The xy point a trajectory turns around (its ``centre`` attribute if it has one, else the origin)."""
    centre = getattr(trajectory, "centre", None)
    return np.zeros(2) if centre is None else np.asarray(centre, dtype=float)[:2]

