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
        # The last three ticks (oldest first; ``samples`` of them filled): (phi_d, theta_d) of the reference alone,
        # nu_d, and the dt from the tick before to each.
        self.nominal_angles = np.zeros((HISTORY, n_vehicles, 2))
        self.nominal_control = np.zeros((HISTORY, n_vehicles, 3))
        self.history_dt = np.zeros(HISTORY)
        self.samples = np.zeros(1, dtype=np.int64)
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
            rate, acc = np.empty_like(target), np.empty_like(target)
            nominal = target if nominal is None else nominal
            remember_and_differentiate(np.ascontiguousarray(nominal, dtype=float), np.zeros((len(target), 3)), dt,
                                       self.nominal_angles, self.nominal_control, self.history_dt, self.samples,
                                       rate, acc)
            return target, rate, acc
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

    def nominal_reference(self, nu: np.ndarray, ref: Reference, params: QBall2Params, max_tilt: float, dt: float,
                          thrust: np.ndarray, angles: np.ndarray, rates: np.ndarray, accs: np.ndarray) -> None:
        """Mode "nominal" for the whole tick in one compiled call (:func:`_nominal_reference`): (10) on ``nu``,
        the nominal angles of the reference alone, their backward derivatives, into the (N,), (N, 3) outputs."""
        _nominal_reference(np.ascontiguousarray(nu, dtype=float), ref.velocity, ref.acceleration, ref.yaw,
                           ref.yaw_rate, ref.yaw_acceleration, params.Lambda_xi, params.mass, params.g, max_tilt, dt,
                           self.nominal_angles, self.nominal_control, self.history_dt, self.samples, thrust, angles,
                           rates, accs)

    def rotating_derivatives(self, rows: np.ndarray, nu_fb: np.ndarray, yaw: np.ndarray, yaw_rate: np.ndarray,
                             params: QBall2Params, max_tilt: float) -> tuple[np.ndarray, np.ndarray]:
        """phi*', phi*'' (K, 2) of (67) for the vehicles ``rows`` whose yaw is free (module docstring)."""
        samples, back = [], 0.0
        for k in range(HISTORY - 1, HISTORY - 1 - int(self.samples[0]), -1):  # newest first
            h, nu_d = float(self.history_dt[k]), self.nominal_control[k]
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


HISTORY = 3  # samples the backward differences use


def backward_derivatives(samples: list[tuple[float, np.ndarray]]) -> tuple[np.ndarray, np.ndarray]:
    """First and second derivatives at the newest of up to three samples [(dt to the previous sample, y), ...]
    (oldest first) on a non-uniform grid; second-order accurate with three (:func:`_backward`)."""
    y = np.zeros((HISTORY, *np.shape(samples[-1][1])))
    h = np.zeros(HISTORY)
    for k, (dt, value) in enumerate(samples[-HISTORY:]):
        h[HISTORY - min(len(samples), HISTORY) + k], y[HISTORY - min(len(samples), HISTORY) + k] = dt, value
    flat = y.reshape(HISTORY, 1, -1)
    rate, acc = np.empty(flat.shape[1:]), np.empty(flat.shape[1:])
    _backward(flat, h, min(len(samples), HISTORY), rate, acc)
    return rate.reshape(y.shape[1:]), acc.reshape(y.shape[1:])


@kernel
def _backward(y, h, filled, rate, acc):  # pragma: no cover - compiled
    """The derivatives at the newest sample y[2] (of y (3, N, m), the last ``filled`` of them filled, h[k] the dt
    from sample k - 1 to k): rate = (y2 - y1)/h2 and acc = 0 with two samples; with three,
    acc = 2 (rate - (y1 - y0)/h1) / (h2 + h1) and rate + h2 acc / 2 (second-order accurate); zeros with one."""
    for v in range(y.shape[1]):
        for c in range(y.shape[2]):
            if filled < 2:
                rate[v, c], acc[v, c] = 0.0, 0.0
                continue
            r = (y[2, v, c] - y[1, v, c]) / h[2]
            if filled < 3:
                rate[v, c], acc[v, c] = r, 0.0
                continue
            prev_rate = (y[1, v, c] - y[0, v, c]) / h[1]
            a = 2.0 * (r - prev_rate) / (h[2] + h[1])
            rate[v, c], acc[v, c] = r + 0.5 * h[2] * a, a


@kernel
def remember_and_differentiate(nominal, nu_d, dt, angles, control, history_dt, samples, rate,
                               acc):  # pragma: no cover - compiled
    """Push this tick's nominal angles (N, 2), nu_d (N, 3) and dt into the three-sample history (oldest first),
    and the backward derivatives of the nominal angles at it into ``rate``, ``acc`` (N, 2)."""
    for k in range(HISTORY - 1):
        history_dt[k] = history_dt[k + 1]
        angles[k] = angles[k + 1]
        control[k] = control[k + 1]
    history_dt[HISTORY - 1] = dt
    angles[HISTORY - 1] = nominal
    control[HISTORY - 1] = nu_d
    samples[0] = min(samples[0] + 1, HISTORY)
    _backward(angles, history_dt, samples[0], rate, acc)


@kernel
def _nominal_reference(nu, ref_velocity, ref_acceleration, yaw, yaw_rate, yaw_acceleration, Lambda_xi, mass, g,
                       max_tilt, dt, angles_history, control_history, history_dt, samples, thrust, angles, rates,
                       accs):  # pragma: no cover - compiled
    """Reference derivatives "nominal" (module docstring) for one tick: u_z and (phi*, theta*) of (10) from nu,
    the nominal angles from nu_d = xi_d'' + Lambda_xi xi_d', and their backward derivatives; psi_d and its
    derivatives from the reference."""
    n = nu.shape[0]
    tilt = np.empty((n, 2))
    _thrust_and_tilt(nu, yaw, mass, g, max_tilt, thrust, tilt)
    nu_d = np.empty((n, 3))
    for v in range(n):
        for a in range(3):
            nu_d[v, a] = ref_acceleration[v, a] + Lambda_xi[a] * ref_velocity[v, a]
    nominal, unused = np.empty((n, 2)), np.empty(n)
    _thrust_and_tilt(nu_d, yaw, mass, g, max_tilt, unused, nominal)
    rate, acc = np.empty((n, 2)), np.empty((n, 2))
    remember_and_differentiate(nominal, nu_d, dt, angles_history, control_history, history_dt, samples, rate, acc)
    for v in range(n):
        for a in range(2):
            angles[v, a], rates[v, a], accs[v, a] = tilt[v, a], rate[v, a], acc[v, a]
        angles[v, 2], rates[v, 2], accs[v, 2] = yaw[v], yaw_rate[v], yaw_acceleration[v]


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
        nu = np.empty((len(meas.position), 3))
        _pid_virtual_control(np.ascontiguousarray(meas.position, dtype=float), ref.position, est.xi2, ref.velocity,
                             ref.acceleration, est.xi3, self.p.Lambda_xi, self.ki, self.kp, self.kd,
                             self.integral_limit, dt, self.integral, nu)
        return attitude_reference(nu, ref, self.p, self.max_tilt, self.reference, dt, meas.eta1)


@kernel
def _pid_virtual_control(position, ref_position, velocity, ref_velocity, ref_acceleration, xi3, Lambda_xi, ki, kp,
                         kd, limit, dt, integral, nu):  # pragma: no cover - compiled
    """(12) with the integral clipped to +-``limit`` (updated in place) and (11a): nu (N, 3)."""
    for v in range(position.shape[0]):
        for a in range(3):
            e = position[v, a] - ref_position[v, a]
            eps = velocity[v, a] - ref_velocity[v, a]
            i = min(max(integral[v, a] + dt * e, -limit), limit)
            integral[v, a] = i
            nu_bar = -(ki[a] * i + kp[a] * e + kd[a] * eps)
            nu[v, a] = nu_bar + Lambda_xi[a] * velocity[v, a] + ref_acceleration[v, a] - xi3[v, a]


def attitude_reference(nu: np.ndarray, ref: Reference, params: QBall2Params, max_tilt: float,
                       derivatives: ReferenceAngleDerivatives, dt: float,
                       eta1: np.ndarray | None = None) -> AttitudeReference:
    """(10) and the reference angles' derivatives: the position controllers' common output. Where the yaw is
    free (a rotor has failed) and the measured angles ``eta1`` are given, u_z = m (nu_z + g) / (c_phi c_theta)
    with the measured roll and pitch instead of (67a): a spinning vehicle's attitude lags its rotating references,
    and (67a) then lifts it by the vertical part of the tilt it did not reach (measured: a runaway climb to 35 m
    in Case 1 after a failure at 20 s)."""
    n = len(nu)
    thrust, angles, rates, accs = np.empty(n), np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    if derivatives.mode == "nominal":
        derivatives.nominal_reference(nu, ref, params, max_tilt, dt, thrust, angles, rates, accs)
    else:
        thrust[:], tilt = thrust_and_reference_angles(nu, ref.yaw, params, max_tilt)
        angles[:, :2], rates[:, :2], accs[:, :2] = derivatives.step(tilt, dt)
        angles[:, 2], rates[:, 2], accs[:, 2] = ref.yaw, ref.yaw_rate, ref.yaw_acceleration
    if ref.yaw_free is not None and ref.yaw_free.any():
        rows = np.flatnonzero(ref.yaw_free)
        if eta1 is not None:
            cc = np.maximum(np.cos(eta1[rows, 0]) * np.cos(eta1[rows, 1]), np.cos(max_tilt))
            thrust[rows] = params.mass * np.maximum(nu[rows, 2] + params.g, 0.1 * params.g) / cc
        if derivatives.mode == "nominal":
            nu_d = derivatives.nominal_control[HISTORY - 1]
            rates[rows, :2], accs[rows, :2] = derivatives.rotating_derivatives(
                rows, nu[rows] - nu_d[rows], ref.yaw[rows], ref.yaw_rate[rows], params, max_tilt)
    return AttitudeReference(thrust, angles, rates, accs)
