"""Position controller: PID virtual control (12) through (11a), thrust and reference angles from (10).

    nu_bar = -(K_i int(e) + K_p e + K_d eps),  e = xi1 - xi_d,  eps = xi2_hat - xi_d'       (12)
    nu     = nu_bar + Lambda_xi xi2_hat + xi_d'' - xi3_hat                                   (11a)
    phi*   = asin(u_m^-1 (nu_x sin psi_d - nu_y cos psi_d))                                  (10a)
    theta* = atan((nu_z + g)^-1 (nu_x cos psi_d + nu_y sin psi_d))                           (10b)
    u_m    = sqrt(nu_x^2 + nu_y^2 + (nu_z + g)^2),  u_z = m u_m                              (10c)

Sign convention: the gains are written positive and enter with a minus sign, so (13) reads
[[0, 1, 0], [0, 0, 1], [-k_i, -k_p, -k_d]], Hurwitz iff k_i, k_p, k_d > 0 and k_p k_d > k_i. The
thesis's printed hardware gains (k_i, k_p, k_d) = (0.006, 0.08, 0.06) fail that (0.0048 < 0.006);
configs/companion/default.toml documents the gains used instead. Gains that are not Hurwitz are refused.

The reference angles' first and second derivatives come from a second-order sliding-mode
differentiator (qfc.observers.hosm) on phi*, theta*; psi_d's come from the trajectory.
"""

from __future__ import annotations

import numpy as np

from qfc.config import ConfigError, Section
from qfc.messages import AttitudeReference, Measurement, Reference, StateEstimate
from qfc.model import QBall2Params
from qfc.observers.hosm import SecondOrderDifferentiator, levant_gains
from qfc.registry import register


def pid_is_hurwitz(ki: float, kp: float, kd: float) -> bool:
    """(13) with the minus-sign convention: all eigenvalues in the open left half-plane."""
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-ki, -kp, -kd]])
    return bool(np.all(np.linalg.eigvals(A).real < 0))


@register("position_controller", "pid")
class PositionPID:
    def __init__(
        self,
        params: QBall2Params,
        n_vehicles: int,
        ki: np.ndarray,
        kp: np.ndarray,
        kd: np.ndarray,
        max_tilt: float = np.deg2rad(20.0),
        integral_limit: float = 0.5,
        reference_derivatives: str = "differentiator",
        differentiator_lipschitz: float = 20.0,
    ):
        self.p = params
        self.ki, self.kp, self.kd = (np.asarray(k, dtype=float) for k in (ki, kp, kd))
        for axis, gains in zip("xyz", zip(self.ki, self.kp, self.kd, strict=True), strict=True):
            if not pid_is_hurwitz(*gains):
                raise ValueError(
                    f"position PID gains for {axis} (k_i, k_p, k_d) = {gains} do not make (13) Hurwitz "
                    "(need all > 0 and k_p k_d > k_i)"
                )
        self.max_tilt = max_tilt
        self.integral_limit = integral_limit
        self.integral = np.zeros((n_vehicles, 3))
        self.reference_derivatives = reference_derivatives
        self.angle_diff = SecondOrderDifferentiator(n_vehicles, 2, levant_gains(differentiator_lipschitz))

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> PositionPID:
        s.check_known({"type", "ki", "kp", "kd", "max_tilt_deg", "integral_limit", "reference_derivatives",
                       "differentiator_lipschitz"})
        try:
            return cls(
                params, n,
                s.vector("ki", 3, lo=0.0), s.vector("kp", 3, lo=0.0), s.vector("kd", 3, lo=0.0),
                np.deg2rad(s.number("max_tilt_deg", 20.0, lo=1.0, hi=60.0)),
                s.number("integral_limit", 0.5, lo=0.0),
                s.string("reference_derivatives", "differentiator", choices=("differentiator", "none")),
                s.number("differentiator_lipschitz", 20.0, lo=0.0, lo_open=True),
            )
        except ValueError as exc:
            if isinstance(exc, ConfigError):
                raise
            raise ConfigError(f"{s.where} ki/kp/kd: {exc}") from None

    def step(self, ref: Reference, est: StateEstimate, meas: Measurement, dt: float) -> AttitudeReference:
        p = self.p
        e = meas.position - ref.position
        eps = est.xi2 - ref.velocity
        lim = self.integral_limit
        self.integral = np.minimum(np.maximum(self.integral + dt * e, -lim), lim)
        nu_bar = -(self.ki * self.integral + self.kp * e + self.kd * eps)
        nu = nu_bar + p.Lambda_xi * est.xi2 + ref.acceleration - est.xi3
        nu_z_g = np.maximum(nu[:, 2] + p.g, 0.1 * p.g)  # never ask for a downward thrust
        u_m = np.sqrt(nu[:, 0] ** 2 + nu[:, 1] ** 2 + nu_z_g**2)
        spsi, cpsi = np.sin(ref.yaw), np.cos(ref.yaw)
        n = len(u_m)
        angles = np.empty((n, 3))
        angles[:, 0] = np.arcsin(np.minimum(np.maximum((nu[:, 0] * spsi - nu[:, 1] * cpsi) / u_m, -1.0), 1.0))
        angles[:, 1] = np.arctan((nu[:, 0] * cpsi + nu[:, 1] * spsi) / nu_z_g)
        tilt = angles[:, 0:2]
        np.minimum(np.maximum(tilt, -self.max_tilt, out=tilt), self.max_tilt, out=tilt)
        angles[:, 2] = ref.yaw
        rates = np.zeros((n, 3))
        accs = np.zeros((n, 3))
        if self.reference_derivatives == "differentiator":
            self.angle_diff.step(tilt, 0.0, dt)
            rates[:, :2] = self.angle_diff.z2
            accs[:, :2] = self.angle_diff.z3
        rates[:, 2] = ref.yaw_rate
        accs[:, 2] = ref.yaw_acceleration
        return AttitudeReference(p.mass * u_m, angles, rates, accs)
