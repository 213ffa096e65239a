"""The rotor fault diagnoser of Ch. 3 as loop modules (kind "diagnoser").

``reduced_ftsmo`` (:class:`FaultDiagnoser`), every tick:
  1. residuals chi3 (38) from the reduced FT-SMO (37) fed with the expected rotor thrusts T;
  2. test function mu(chi3), the moving average over ``window`` s (Ch. 3.8);
  3. detection (40), disturbance approximations sigma (42), isolation by Algorithms 1 and 2 on the
     worst-case tests of qfc.diagnosers.isolation.rho_lambda_worst_case (rho, lambda over the bounds (41),
     the residuals' trend over ``trend_horizon`` s and a relative ``model_uncertainty`` of the fault
     signature; a rotor that lines 1 and 5 name by a residual's sign must pass its rho test too;
     ``isolation_test = "thesis"``: (43) as printed, sign alone); the detection flag and each alarm A_i change
     only after their condition has held ``persistence`` samples (Ch. 3.8: 100 samples, 0.2 s);
  4. identification (45) f_hat = A M^-1 zeta^-1 (sigma - mu(chi3)) with the persistent alarms A, and the LOE
     estimate gamma_hat_i = f_hat_i / T_i (Ch. 3.7) with T_i averaged over the same window as the residuals
     (so both refer to the same interval), clipped to [0, 1]; where T_i < ``min_thrust`` the last estimate is
     held (f/T is meaningless near T = 0).
Before ``start_time`` s after the first pose (take-off from the floor, observer convergence; a companion started
in flight waits as long) nothing is raised.

``residuals`` (:class:`ResidualMonitor`): steps 1-2 only, with no bounds; ``qfc calibrate`` flies it to
measure the bounds (41).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from qfc.config import ConfigError, Section
from qfc.diagnosers import isolation as iso
from qfc.diagnosers.bounds import Calibration, check_settings, companion_differences, load_calibration
from qfc.diagnosers.isolation import (
    ISOLATION_TESTS,
    identification_into,
    isolate_kernel,
    rho_lambda_kernel,
    sigma_kernel,
    worst_case,
)
from qfc.diagnosers.reduced_ftsmo import ReducedFTSMO
from qfc.diagnosers.testfunction import MovingAverage, Persistence, Trend, average_step, persistence_step, trend_step
from qfc.jit import kernel
from qfc.messages import Diagnosis, Measurement, StateEstimate
from qfc.model import QBall2Params
from qfc.observers.hosm import DISCRETIZATIONS, LEVANT_RECURSIVE
from qfc.registry import register

KEYS = {"type", "bounds", "delta", "recursive_coefficients", "discretization", "window", "persistence",
        "start_time", "min_thrust", "isolation_test", "trend_horizon", "model_uncertainty"}


def read_settings(s: Section) -> dict[str, Any]:
    s.check_known(KEYS)
    if any(d <= 0 for d in s.vector("delta", 4, [10.0] * 4)):
        raise ConfigError(f"{s.where} delta: must be > 0 (one value, or one per channel z, phi, theta, psi)")
    return {
        "delta": s.vector("delta", 4, [10.0] * 4, lo=0.0),
        "recursive_coefficients": s.vector("recursive_coefficients", 3, LEVANT_RECURSIVE, lo=0.0),
        "discretization": s.string("discretization", "euler", choices=DISCRETIZATIONS),
        "window": s.number("window", 1.0, lo=0.0, lo_open=True),
        "start_time": s.number("start_time", 5.0, lo=0.0),
        "persistence": s.integer("persistence", 100, lo=1),
        # Measured on fd_thesis (docstring of rho_lambda_worst_case): the yaw residual reaches half its step
        # 0.18-0.29 s after the heave residual; steady model error up to 3.9 % of the signature, times 1.5
        # (the calibration margin of the bounds).
        "trend_horizon": s.number("trend_horizon", 0.3, lo=0.0),
        "model_uncertainty": s.number("model_uncertainty", 0.06, lo=0.0, hi=0.5),
        "min_thrust": s.number("min_thrust", 0.2, lo=0.0, lo_open=True),
        "isolation_test": s.string("isolation_test", "worst_case", choices=ISOLATION_TESTS),
    }


class ResidualMonitor:
    """Residuals (38) and their test function, no decisions."""

    def __init__(self, params: QBall2Params, n_vehicles: int, dt: float, settings: dict[str, Any]):
        self.p = params
        self.n = n_vehicles
        self.settings = settings
        self.observer = ReducedFTSMO(params, n_vehicles, settings["delta"], tuple(settings["recursive_coefficients"]),
                                     settings["discretization"])
        window = max(1, int(round(settings["window"] / dt)))
        self.residual_average = MovingAverage(n_vehicles, 4, window)
        self.thrust_average = MovingAverage(n_vehicles, 4, window)
        self.start_time = settings["start_time"]
        self.first_t: float | None = None  # sim time of the first pose seen: start_time counts from it

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> ResidualMonitor:
        return cls(params, n, dt, read_settings(s))

    def reacquire(self, samples: int) -> None:
        """After a gap in the poses: the residual observer starts again from the measurements, its residuals
        (38) held over the window (qfc.observers.reacquire)."""
        self.observer.hosm.reacquire(samples)

    def residuals(self, meas: Measurement, thrust: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        chi3 = self.observer.step(meas.position, meas.eta1, thrust, dt).copy()
        self.thrust_average.step(thrust)
        return chi3, self.residual_average.step(chi3).copy()

    def step(self, meas: Measurement, est: StateEstimate, expected_thrust: np.ndarray, dt: float) -> Diagnosis:
        chi3, mu = self.residuals(meas, expected_thrust, dt)
        n = self.n
        return Diagnosis(chi3, mu, np.zeros(n, dtype=bool), np.zeros((n, 4), dtype=bool), np.zeros((n, 4)),
                         np.zeros((n, 4)))


register("diagnoser", "residuals")(ResidualMonitor)


@register("diagnoser", "reduced_ftsmo")
class FaultDiagnoser(ResidualMonitor):
    """Detection, isolation and identification of rotor LOEs (Ch. 3) on calibrated bounds."""

    def __init__(self, params: QBall2Params, n_vehicles: int, dt: float, settings: dict[str, Any],
                 calibration: Calibration):
        super().__init__(params, n_vehicles, dt, settings)
        self.calibration = calibration
        self.bounds = calibration.bounds
        self.D = calibration.bounds.D
        self.detection = Persistence(n_vehicles, 1, settings["persistence"])
        self.alarms = Persistence(n_vehicles, 4, settings["persistence"])
        horizon = int(round(settings["trend_horizon"] / dt))
        worst_case = settings["isolation_test"] == "worst_case"
        self.trend = Trend(n_vehicles, 4, horizon) if horizon >= 1 and worst_case else None
        self.model_uncertainty = settings["model_uncertainty"]
        self.min_thrust = settings["min_thrust"]
        self.isolation_test = settings["isolation_test"]
        self.loe_estimate = np.zeros((n_vehicles, 4))
        self._no_trend = Trend(n_vehicles, 4, 1)  # the kernel's stand-in where no trend is taken
        self._trend_state = self.trend if self.trend is not None else self._no_trend
        self._constants = self._pack_constants()

    def _pack_constants(self) -> np.ndarray:
        """What :func:`_diagnose` reads and never changes, in one array: d_lower, d_upper, D (41), (40); m, Jx,
        Jy, Jz, L, K_tau; M^-1 (row-major)."""
        p, b = self.p, self.bounds
        return np.concatenate([b.lower, b.upper, b.D, [p.mass, p.Jx, p.Jy, p.Jz, p.L, p.K_tau],
                               iso.mixer_inverse(p).ravel()]).astype(float)

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> FaultDiagnoser:
        settings = read_settings(s)
        calibration = load_calibration(s.string("bounds", ""), s.where)
        check_settings(calibration, settings, s.where)
        return cls(params, n, dt, settings, calibration)

    def companion_warnings(self, config: dict[str, Any]) -> list[str]:
        """What is wrong with using these bounds in the companion ``config`` (empty: nothing)."""
        src = self.calibration.provenance.get("source")
        if not self.calibration.companion:
            return [f"{src} records no companion: it cannot be checked against this one; recalibrate "
                    "(`qfc calibrate`) to record it"]
        diffs = companion_differences(self.calibration.companion, config)
        if not diffs:
            return []
        shown = ", ".join(diffs[:6]) + (f" and {len(diffs) - 6} more" if len(diffs) > 6 else "")
        return [f"the bounds in {src} were calibrated with another companion ({shown} differ): false alarms or "
                "missed faults are possible; recalibrate (`qfc calibrate`) with this companion"]

    def step(self, meas: Measurement, est: StateEstimate, expected_thrust: np.ndarray, dt: float) -> Diagnosis:
        thrust = np.ascontiguousarray(expected_thrust, dtype=float)
        chi3 = self.observer.step(meas.position, meas.eta1, thrust, dt).copy()
        if self.first_t is None:
            self.first_t = meas.t
        # A companion started in flight (restarted) waits start_time too: its observers start from that pose.
        active = meas.t - self.first_t >= self.start_time
        n = self.n
        outputs = (np.empty((n, 4)), np.empty(n, dtype=np.bool_), np.empty((n, 4), dtype=np.bool_),
                   np.empty((n, 4)), np.empty((n, 4)))
        average, thrust_average, trend = self.residual_average, self.thrust_average, self._trend_state
        _diagnose(chi3, thrust, np.ascontiguousarray(meas.eta1, dtype=float), active, self._constants,
                  self.isolation_test == "worst_case", trend is not self._no_trend, self.min_thrust,
                  self.model_uncertainty, average.buffer, average.total, average.samples, average.value,
                  thrust_average.buffer, thrust_average.total, thrust_average.samples, thrust_average.value,
                  trend.buffer, trend.received, trend.change, self.detection.samples, self.detection.output,
                  self.detection.count, self.alarms.output, self.alarms.count, self.loe_estimate, *outputs)
        mu, detected, alarms, f_hat, loe = outputs
        return Diagnosis(chi3, mu, detected, alarms, f_hat, loe)


@kernel
def _diagnose(chi3, thrust, eta1, active, constants, worst_case_tests, with_trend, min_thrust, model_uncertainty,
              average_buffer, average_total, average_samples, mu_state, thrust_buffer, thrust_total, thrust_samples,
              thrust_mean, trend_buffer, trend_received, trend, persistence, detection, detection_count, alarms,
              alarm_count, loe_estimate, mu, detected, alarms_out, f_hat, loe):  # pragma: no cover - compiled
    """Steps 2-4 of the module docstring on the residuals ``chi3`` (N, 4) of this tick (one compiled call, for
    the tick's cost at N = 1): the moving averages of the residuals and the thrusts, the trend, detection (40),
    sigma (42), rho and lambda (43) or their worst-case form, Algorithms 1-2, the persistence rule and the
    identification (45). ``constants`` = :meth:`FaultDiagnoser._pack_constants`. The state arrays are updated
    in place; the tick's outputs go to ``mu``, ``detected``, ``alarms_out``, ``f_hat`` and ``loe``."""
    lower, upper, D = constants[0:4], constants[4:8], constants[8:12]
    mass, Jx, Jy, Jz, L, K_tau = constants[12], constants[13], constants[14], constants[15], constants[16], \
        constants[17]
    inertia = constants[13:16]
    m_inv = constants[18:34].reshape((4, 4))
    n = chi3.shape[0]
    average_step(thrust, thrust_buffer, thrust_total, thrust_samples, thrust_mean)
    average_step(chi3, average_buffer, average_total, average_samples, mu_state)
    mu[:] = mu_state
    cc = np.empty(n)
    for v in range(n):
        cc[v] = np.cos(eta1[v, 0]) * np.cos(eta1[v, 1])
    sig = np.empty((n, 4))
    sigma_kernel(mu, lower, upper, D, sig)
    rho, lam = np.empty((n, 4)), np.empty((n, 2))
    rho_lambda_kernel(mu, sig, D, cc, mass, Jx, Jy, Jz, L, K_tau, rho, lam)
    if worst_case_tests:
        if with_trend:
            trend_step(mu, trend_buffer, trend_received, trend)
        else:
            trend[:] = 0.0
        W = np.empty((n, 4, 4))
        identification_into(m_inv, mass, inertia, cc, W)
        rho_test, lam_test = np.empty((n, 4)), np.empty((n, 2))
        worst_case(mu, trend, lower, upper, W, model_uncertainty, rho_test, lam_test)
    else:
        rho_test, lam_test = rho, lam
    alarms_now = np.empty((n, 4), dtype=np.bool_)
    isolate_kernel(mu, D, rho_test, lam_test, worst_case_tests, alarms_now)
    detected_now = np.empty((n, 1), dtype=np.bool_)
    for v in range(n):
        exceeded = False
        for c in range(4):
            if abs(mu[v, c]) > D[c]:
                exceeded = True
        detected_now[v, 0] = exceeded and active
        for c in range(4):
            alarms_now[v, c] = alarms_now[v, c] and detected_now[v, 0]
    persistence_step(detected_now, persistence, detection, detection_count)
    persistence_step(alarms_now, persistence, alarms, alarm_count)
    # (45): rho_i of (43) is row i of M^-1 zeta^-1 (sigma - mu) (tests/test_fd_isolation.py checks
    # iso.identify against it), so f_hat = A rho without forming the matrix every tick.
    for v in range(n):
        detected[v] = detection[v, 0]
        for i in range(4):
            alarms_out[v, i] = alarms[v, i]
            f_hat[v, i] = rho[v, i] if alarms[v, i] else 0.0
            if not alarms[v, i]:
                loe_estimate[v, i] = 0.0
            elif thrust_mean[v, i] > min_thrust:  # else the last estimate is held (f/T is meaningless near T = 0)
                loe_estimate[v, i] = min(max(f_hat[v, i] / thrust_mean[v, i], 0.0), 1.0)
            loe[v, i] = loe_estimate[v, i]
