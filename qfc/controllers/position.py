"""Position controller: PID virtual control (12) through (11a), thrust and reference angles from (10).

    nu_bar = -(K_i int(e) + K_p e + K_d eps),  e = xi1 - xi_d,  eps = xi2_hat - xi_d'       (12)
    nu     = nu_bar + Lambda_xi xi2_hat + xi_d'' - xi3_hat                                   (11a)
    phi*   = asin(u_m^-1 (nu_x sin psi_d - nu_y cos psi_d))                                  (10a)
    theta* = atan((nu_z + g)^-1 (nu_x cos psi_d + nu_y sin psi_d))                           (10b)
    u_m    = sqrt(nu_x^2 + nu_y^2 + (nu_z + g)^2),  u_z = m u_m                              (10c)

Sign convention: the gains are written positive and enter with a minus sign, so (13) reads
[[0, 1, 0], [0, 0, 1], [-k_i, -k_p, -k_d]], Hurwitz iff k_i, k_p, k_d > 0 and k_p k_d > k_i. The
thesis's printed hardware gains (k_i, k_p, k_d) = (0.006, 0.08, 0.06) fail that (0.0048 < 0.006);
configs/companion/baseline.toml documents the gains used instead. Gains that are not Hurwitz are refused.

The reference angles' first and second derivatives (``reference_derivatives``), never raw finite differences
of noisy signals:

- ``"nominal"``: the derivatives of (10) along the reference itself, phi_d(t) = (10)(nu_d(t), psi_d(t)) with
  nu_d = xi_d'' + Lambda_xi xi_d' (zero tracking error, zero disturbance estimate): a smooth, noise-free
  function of time built from the trajectory's analytic derivatives, differentiated by second-order backward
  differences over the last three ticks (exact data, round-off only). The feedback part of phi* is left to
  the attitude law's robustness; it closes no loop through the estimates.
- ``"filter"``: a second-order command filter on phi*, theta* (linear, critically damped by default):
  a'' = w^2 (phi* - a) - 2 zeta w a'. The attitude loop is given (a, a', a'') as (phi*, phi*', phi*''): exact
  derivatives of the signal it tracks; noise in phi* reaches a as w^2/s^2 above w, a' as w^2/s, but a'' only
  through w^2 (a'' = w^2 (phi* - a) - ...), which is why this mode tracks worse than "nominal" on the realistic
  profile. Integrated exactly (zero-order hold on phi*, matrix exponential of the 2x2 filter).
- ``"differentiator"``: the second-order sliding-mode differentiator (qfc.observers.hosm) on phi*, theta*,
  with ``differentiator_discretization`` "euler" or "implicit".
- ``"none"``: phi*' = phi*'' = 0.

psi_d's derivatives come from the trajectory. After a rotor failure the yaw is free (the reference's
``yaw_free``): (66)-(67) put the measured psi in place of psi_d, and the vehicle spins, so the body-frame
references rotate at psi'. In "nominal" mode those rows' derivatives are those of (67) along psi(t - s) =
psi - psi' s (psi' the observer's) with nu = nu_d(t - s) + nu_fb(t): the feedback part of the virtual control,
which the nominal derivatives leave out, is held over the three ticks but turns with the vehicle (phi*'' then
carries the -psi'^2 phi* of a reference seen from a spinning body). ``thrust_and_reference_angles`` (10) and
``ReferenceAngleDerivatives`` are shared with the AEM position controller (qfc.controllers.aem).
"""

from __future__ import annotations

import numpy as np

from qfc.config import Section
from qfc.jit import contiguous, kernel
from qfc.messages import AttitudeReference, Measurement, Reference, StateEstimate
from qfc.model import QBall2Params
from qfc.observers.hosm import DISCRETIZATIONS, SecondOrderDifferentiator, levant_gains
from qfc.registry import register

REFERENCE_DERIVATIVES = ("nominal", "filter", "differentiator", "none")
REFERENCE_KEYS = {"reference_derivatives", "differentiator_lipschitz", "differentiator_discretization",
                  "reference_filter_bandwidth", "reference_filter_damping"}


def thrust_and_reference_angles(nu: np.ndarray, yaw: np.ndarray, params: QBall2Params,
                                max_tilt: float) -> tuple[np.ndarray, np.ndarray]:
    """(10): main thrust u_z = m u_m (N,) and (phi*, theta*) (N, 2) from the virtual control nu (N, 3) and psi_d.
    phi*, theta* are clipped to +-max_tilt; nu_z + g is kept >= 0.1 g (never ask for a downward thrust)."""
    nu = np.ascontiguousarray(nu, dtype=float)
    n = nu.shape[0]
    thrust, tilt = np.empty(n), np.empty((n, 2))
    _thrust_and_tilt(nu, contiguous(yaw, (n,)), params.mass,
                     params.g, max_tilt, thrust, tilt)
    return thrust, tilt


@kernel
def _thrust_and_tilt(nu, yaw, mass, g, max_tilt, thrust, tilt):  # pragma: no cover - compiled
    for v in range(nu.shape[0]):
        nu_z_g = max(nu[v, 2] + g, 0.1 * g)
        u_m = np.sqrt(nu[v, 0] ** 2 + nu[v, 1] ** 2 + nu_z_g**2)
        spsi, cpsi = np.sin(yaw[v]), np.cos(yaw[v])
        phi = np.arcsin(min(max((nu[v, 0] * spsi - nu[v, 1] * cpsi) / u_m, -1.0), 1.0))
        theta = np.arctan((nu[v, 0] * cpsi + nu[v, 1] * spsi) / nu_z_g)
        tilt[v, 0] = min(max(phi, -max_tilt), max_tilt)
        tilt[v, 1] = min(max(theta, -max_tilt), max_tilt)
        thrust[v] = mass * u_m


class ReferenceAngleDerivatives:
    """(phi*, theta*) -> the angles the attitude loop tracks and their first and second derivatives (N, 2) each;
    see the module docstring for the three modes."""

    def __init__(self, n_vehicles: int, mode: str = "nominal", bandwidth: float = 40.0, damping: float = 1.0,
                 lipschitz: float = 20.0, discretization: str = "euler"):
        if mode not in REFERENCE_DERIVATIVES:
            raise ValueError(f"reference_derivatives must be one of {', '.join(REFERENCE_DERIVATIVES)}, got {mode!r}")
        self.mode = mode
        self.w, self.zeta = bandwidth, damping
        self.angle = np.zeros((n_vehicles, 2))
        self.rate = np.zeros((n_vehicles, 2))
        self.initialized = False
        self.diff = SecondOrderDifferentiator(n_vehicles, 2, levant_gains(lipschitz), discretization)
        self._nominal: list[tuple[float, np.ndarray]] = []  # (dt to the previous sample, phi_d) for 3 ticks
        self._nu_d: list[tuple[float, np.ndarray]] = []  # (dt to the previous sample, nu_d) for 3 ticks
        self._dt: float | None = None
        self._Phi = np.eye(2)
        self._Gam = np.zeros(2)

    def _discretize(self, dt: float) -> None:
        """Exact zero-order-hold discretization of x' = F x + G u, x = (a, a'), F = [[0, 1], [-w^2, -2 zeta w]]."""
        from scipy.linalg import expm

        w, z = self.w, self.zeta
        M = np.zeros((3, 3))
        M[0, 1] = 1.0
        M[1, 0], M[1, 1], M[1, 2] = -w * w, -2.0 * z * w, w * w
        E = expm(M * dt)
        self._Phi, self._Gam, self._dt = E[0:2, 0:2], E[0:2, 2], dt

    def step(self, target: np.ndarray, dt: float,
             nominal: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``target``: phi*, theta* (N, 2); ``nominal``: the same from the reference alone (mode "nominal")."""
        if self.mode == "nominal":
            return (target, *self._nominal_derivatives(target if nominal is None else nominal, dt))
        if self.mode == "none":
            return target, np.zeros_like(target), np.zeros_like(target)
        if self.mode == "differentiator":
            self.diff.step(target, 0.0, dt)
            return target, self.diff.z2.copy(), self.diff.z3.copy()
        if not self.initialized:
            self.angle, self.rate = np.array(target, dtype=float), np.zeros_like(target)
            self.initialized = True
        else:
            if self._dt is None or abs(dt - self._dt) > 1e-12:
                self._discretize(dt)
            P, G = self._Phi, self._Gam
            angle = P[0, 0] * self.angle + P[0, 1] * self.rate + G[0] * target
            self.rate = P[1, 0] * self.angle + P[1, 1] * self.rate + G[1] * target
            self.angle = angle
        acc = self.w * self.w * (target - self.angle) - 2.0 * self.zeta * self.w * self.rate
        return self.angle.copy(), self.rate.copy(), acc

    def _nominal_derivatives(self, nominal: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """Backward differences on a non-uniform grid of the last three nominal angles."""
        self._nominal = [*self._nominal[-2:], (dt, np.array(nominal, dtype=float))]
        return backward_derivatives(self._nominal)

    def remember_nominal_control(self, nu_d: np.ndarray, dt: float) -> None:
        """Keep nu_d (N, 3) of the last three ticks for :meth:`rotating_derivatives`."""
        self._nu_d = [*self._nu_d[-2:], (dt, np.array(nu_d, dtype=float))]

    def rotating_derivatives(self, rows: np.ndarray, nu_fb: np.ndarray, yaw: np.ndarray, yaw_rate: np.ndarray,
                             params: QBall2Params, max_tilt: float) -> tuple[np.ndarray, np.ndarray]:
        """phi*', phi*'' (K, 2) of (67) for the vehicles ``rows`` whose yaw is free (module docstring)."""
        samples, back = [], 0.0
        for h, nu_d in reversed(self._nu_d):
            nu = nu_d[rows] + nu_fb
            samples.append((h, thrust_and_reference_angles(nu, yaw - yaw_rate * back, params, max_tilt)[1]))
            back += h
        return backward_derivatives(samples[::-1])


    @classmethod
    def from_config(cls, s: Section, n: int, default: str = "nominal") -> ReferenceAngleDerivatives:
        return cls(
            n, s.string("reference_derivatives", default, choices=REFERENCE_DERIVATIVES),
            s.number("reference_filter_bandwidth", 40.0, lo=0.0, lo_open=True),
            s.number("reference_filter_damping", 1.0, lo=0.0, lo_open=True),
            s.number("differentiator_lipschitz", 20.0, lo=0.0, lo_open=True),
            s.string("differentiator_discretization", "euler", choices=DISCRETIZATIONS),
        )


def backward_derivatives(samples: list[tuple[float, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """First and second derivatives at the newest of up to three samples [(dt to the previous sample, y), ...]
    (oldest first) on a non-uniform grid; second-order accurate with three."""
    zero = np.zeros_like(samples[-1][1])
    if len(samples) < 2:
        return zero, zero
    h1, y1 = samples[-2]
    h0, y0 = samples[-1]
    rate = (y0 - y1) / h0
    if len(samples) < 3:
        return rate, zero
    y2 = samples[-3][1]
    prev_rate = (y1 - y2) / h1
    acc = 2.0 * (rate - prev_rate) / (h0 + h1)
    rate = rate + 0.5 * h0 * acc  # second-order accurate at the newest sample
    return rate, acc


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
        reference: ReferenceAngleDerivatives | None = None,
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
        self.reference = reference or ReferenceAngleDerivatives(n_vehicles)

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> PositionPID:
        s.check_known({"type", "ki", "kp", "kd", "max_tilt_deg", "integral_limit"} | REFERENCE_KEYS)
        with s.refusals("ki/kp/kd"):
            return cls(
                params, n,
                s.vector("ki", 3, lo=0.0), s.vector("kp", 3, lo=0.0), s.vector("kd", 3, lo=0.0),
                np.deg2rad(s.number("max_tilt_deg", 20.0, lo=1.0, hi=60.0)),
                s.number("integral_limit", 0.5, lo=0.0),
                ReferenceAngleDerivatives.from_config(s, n),
            )

    def step(self, ref: Reference, est: StateEstimate, meas: Measurement, dt: float) -> AttitudeReference:
        p = self.p
        e = meas.position - ref.position
        eps = est.xi2 - ref.velocity
        lim = self.integral_limit
        self.integral = np.minimum(np.maximum(self.integral + dt * e, -lim), lim)
        nu_bar = -(self.ki * self.integral + self.kp * e + self.kd * eps)
        nu = nu_bar + p.Lambda_xi * est.xi2 + ref.acceleration - est.xi3
        return attitude_reference(nu, ref, self.p, self.max_tilt, self.reference, dt, meas.eta1)


def attitude_reference(nu: np.ndarray, ref: Reference, params: QBall2Params, max_tilt: float,
                       derivatives: ReferenceAngleDerivatives, dt: float,
                       eta1: np.ndarray | None = None) -> AttitudeReference:
    """(10) and the reference angles' derivatives: the position controllers' common output. Where the yaw is
    free (a rotor has failed) and the measured angles ``eta1`` are given, u_z = m (nu_z + g) / (c_phi c_theta)
    with the measured roll and pitch instead of (67a): a spinning vehicle's attitude lags its rotating references,
    and (67a) then lifts it by the vertical part of the tilt it did not reach (measured: a runaway climb to 35 m
    in Case 1 after a failure at 20 s)."""
    thrust, tilt = thrust_and_reference_angles(nu, ref.yaw, params, max_tilt)
    if eta1 is not None and ref.yaw_free is not None and np.any(ref.yaw_free):
        rows = np.flatnonzero(ref.yaw_free)
        cc = np.maximum(np.cos(eta1[rows, 0]) * np.cos(eta1[rows, 1]), np.cos(max_tilt))
        thrust[rows] = params.mass * np.maximum(nu[rows, 2] + params.g, 0.1 * params.g) / cc
    nominal = None
    if derivatives.mode == "nominal":
        nu_d = ref.acceleration + params.Lambda_xi * ref.velocity
        nominal = thrust_and_reference_angles(nu_d, ref.yaw, params, max_tilt)[1]
        derivatives.remember_nominal_control(nu_d, dt)
    angle, rate, acc = derivatives.step(tilt, dt, nominal)
    if nominal is not None and ref.yaw_free is not None and np.any(ref.yaw_free):
        rows = np.flatnonzero(ref.yaw_free)
        rate[rows], acc[rows] = derivatives.rotating_derivatives(rows, nu[rows] - nu_d[rows], ref.yaw[rows],
                                                                 ref.yaw_rate[rows], params, max_tilt)
    n = len(thrust)
    angles, rates, accs = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    angles[:, :2], rates[:, :2], accs[:, :2] = angle, rate, acc
    angles[:, 2], rates[:, 2], accs[:, 2] = ref.yaw, ref.yaw_rate, ref.yaw_acceleration
    return AttitudeReference(thrust, angles, rates, accs)
