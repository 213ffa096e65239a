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
from qfc.diagnosers.isolation import ISOLATION_TESTS
from qfc.diagnosers.reduced_ftsmo import ReducedFTSMO
from qfc.diagnosers.testfunction import MovingAverage, Persistence, Trend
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
        chi3, mu = self.residuals(meas, expected_thrust, dt)
        if self.first_t is None:
            self.first_t = meas.t
        # A companion started in flight (restarted) waits start_time too: its observers start from that pose.
        active = meas.t - self.first_t >= self.start_time
        cc = np.cos(meas.eta1[:, 0]) * np.cos(meas.eta1[:, 1])
        sig = iso.sigma(mu, self.bounds)
        rho, lam = iso.rho_lambda(mu, sig, self.D, cc, self.p)
        if self.isolation_test == "worst_case":
            trend = self.trend.step(mu) if self.trend is not None else None
            rho_test, lam_test = iso.rho_lambda_worst_case(mu, self.bounds, cc, self.p, trend,
                                                           self.model_uncertainty)
        else:
            rho_test, lam_test = rho, lam
        detected_now = iso.detect(mu, self.D) & active
        # With the worst-case tests a rotor named by a residual's sign must pass its rho test too.
        alarms_now = iso.isolate(mu, self.D, rho_test, lam_test, self.isolation_test == "worst_case")
        alarms_now &= detected_now[:, None]
        detected = self.detection.step(detected_now[:, None])[:, 0].copy()
        alarms = self.alarms.step(alarms_now).copy()
        # (45): rho_i of (43) is row i of M^-1 zeta^-1 (sigma - mu) (tests/test_fd_isolation.py checks
        # iso.identify against it), so f_hat = A rho without forming the matrix every tick.
        f_hat = np.where(alarms, rho, 0.0)
        thrust = self.thrust_average.value
        ok = thrust > self.min_thrust
        ratio = np.clip(f_hat / np.where(ok, thrust, 1.0), 0.0, 1.0)
        self.loe_estimate = np.where(alarms, np.where(ok, ratio, self.loe_estimate), 0.0)
        return Diagnosis(chi3, mu, detected, alarms, f_hat, self.loe_estimate.copy())
