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

The vehicle's own trim (``trim = true``, :class:`Trim`). A real vehicle is not the model: a centre-of-mass offset, the
healthy rotors' efficiency spread and a mass that is not the nominal one leave constant terms in the residuals (38)
that (40) reads as faults (the lab profile's draw 3 looks like a 5-6 % loss on rotor 4 in a fault-free hover). Each of
them scales with the thrust, as a loss of effectiveness does: the delivered thrust of rotor i is (1 - g_i) T_i. The
diagnoser learns g = (g_1..g_4) in flight, between ``trim_start`` and ``trim_end`` s after the first pose (after the
take-off, before it arms): per tick the force that (45) would identify with no disturbance, y = M^-1 zeta^-1 (-chi3)
(the fault of (38) with d = 0), least-squares fitted by y_i = (g_i + c (t - t_end)) T_i, c the rate of a loss common
to the four rotors (a battery that sags). From then on the residuals are taken from the trimmed model,

    chi3 - chi3_trim,   chi3_trim = -zeta(chi1) M ((g + g_c(t)) o T)                          ((38) with f = g o T)

so that detection (40), isolation (Algorithms 1-2) and identification (45) act on the change from the vehicle's own
trim, and gamma_hat_i = f_hat_i / ((1 - g_i - g_c) T_i) (an LOE of the rotor's own healthy thrust). A g_i outside
+-``trim_limit`` is not a healthy rotor's (the budget is in read_settings): that rotor keeps the nominal model (its
g_i is a fault present from the start; diagnosed from the arming on) and ``trim_out_of_range`` says so.
g_c(t) is a loss common to all four rotors (battery sag: -5 %/min in the lab profile's model, i.e. a -0.0085 m/s^2/s
drift of chi_z), which no fault-free window can extrapolate over a 100 s flight: a second-order tracker (level and
rate, time constant ``drift_time``) follows the common part of chi_z that the isolated faults do not explain,
chi_z + (c_phi c_theta / m) sum f_hat (45), while nothing is detected or every detected fault is isolated, and
extrapolates its rate otherwise. Only the loss common to all four rotors is tracked: one rotor's fault also moves
chi_phi or chi_theta and chi_psi, which are never tracked. The diagnoser arms at max(start_time, trim_end + window)
(the moving average then holds trimmed residuals only).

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
from qfc.diagnosers.reduced_ftsmo import GapBridge, ReducedFTSMO, _zeta_into
from qfc.diagnosers.testfunction import MovingAverage, Persistence, Trend, average_step, persistence_step, trend_step
from qfc.jit import kernel
from qfc.messages import Diagnosis, Measurement, StateEstimate
from qfc.model import QBall2Params, mixer_matrix
from qfc.observers.hosm import DISCRETIZATIONS, LEVANT_RECURSIVE
from qfc.registry import register

KEYS = {"type", "bounds", "delta", "recursive_coefficients", "discretization", "window", "persistence",
        "start_time", "min_thrust", "isolation_test", "trend_horizon", "model_uncertainty", "trim", "trim_start",
        "trim_end", "trim_limit", "drift_time", "bridge_gaps", "identification", "track_faults"}
IDENTIFICATIONS = ("thesis", "centre")


def read_settings(s: Section) -> dict[str, Any]:
    s.check_known(KEYS)
    if any(d <= 0 for d in s.vector("delta", 4, [10.0] * 4)):
        raise ConfigError(f"{s.where} delta: must be > 0 (one value, or one per channel z, phi, theta, psi)")
    trim = s.boolean("trim", False)
    trim_start = s.number("trim_start", 4.0, lo=0.0)
    trim_end = s.number("trim_end", 13.0, lo=0.0)
    if trim and trim_end <= trim_start:
        raise ConfigError(f"{s.where} trim_end: {trim_end:g} must be after trim_start ({trim_start:g})")
    return {
        # The vehicle's trim (module docstring, class Trim): learnt from trim_start to trim_end s after the first
        # pose (s); trim_limit: the largest |g_i| (apparent LOE, fraction of the thrust) a healthy rotor may have:
        # rotor efficiency spread 3 % + the mass tolerance 5 % (common to the four) + a centre-of-mass offset of
        # 3 mm (m g c / (2 L T_hover) = 3.0 % on each rotor of its pair), the tolerances of configs/sitl/lab.toml's
        # [vehicle_spread], stacked: 11 %, plus 1 % for the fit's noise; drift_time: time constant (s) of the
        # common-loss tracker (0: none).
        # Gaps in the poses (a lossy link) up to bridge_gaps s are bridged by the residual observer's model
        # (ReducedFTSMO.predict) instead of one Euler step of (37) over the gap or, past 10 periods, a restart
        # (qfc.observers.reacquire) whose slow yaw channel re-converges for seconds; 0: off (as before).
        "bridge_gaps": s.number("bridge_gaps", 0.0, lo=0.0),
        "trim": trim,
        "trim_start": trim_start,
        "trim_end": trim_end,
        "trim_limit": s.number("trim_limit", 0.12, lo=0.0, lo_open=True, hi=0.5),
        "drift_time": s.number("drift_time", 10.0, lo=0.0),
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
        # The disturbance (45) takes: "thesis" sigma (42) (the bound in the residual's direction: the fault at
        # least this large, error up to the bounds' width (46)); "centre" the centre of the bounds (41),
        # (d_lower + d_upper) / 2, the estimate whose worst-case error over the admissible disturbances is the
        # smallest (half the bounds' width per channel).
        "identification": s.string("identification", "thesis", choices=IDENTIFICATIONS),
        # The common-loss tracker (class Trim) also runs while every detected fault is isolated (their part of
        # chi_z explained by f_hat (45)); false: only while nothing is detected, extrapolating its rate otherwise.
        "track_faults": s.boolean("track_faults", False),
    }


def arm_time(settings: dict[str, Any]) -> float:
    """Seconds after the first pose from which the diagnoser decides (and calibration measures): ``start_time``,
    and with ``trim`` not before the trim is learnt and the moving average holds trimmed residuals only."""
    if settings.get("trim", False):
        return max(settings["start_time"], settings["trim_end"] + settings["window"])
    return settings["start_time"]


class Trim:
    """The vehicle's own trim, learnt in flight (module docstring): per-rotor apparent LOEs g (N, 4) fitted over
    the trim window, and a tracked loss g_c (N,) common to the four rotors (battery sag).

    Every array has the leading vehicle axis. Before the window ends nothing is subtracted; ``learnt`` says when
    g holds. ``g_fit`` is the fit itself, ``g`` what is subtracted (0 where ``out_of_range``)."""

    def __init__(self, params: QBall2Params, n_vehicles: int, settings: dict[str, Any]):
        self.p = params
        self.enabled = bool(settings.get("trim", False))
        self.start, self.end = settings.get("trim_start", 0.0), settings.get("trim_end", 0.0)
        self.track_from = self.end + settings["window"]  # the moving average holds trimmed residuals from here
        self.limit = settings.get("trim_limit", 0.12)
        tau = settings.get("drift_time", 0.0)
        # Critically damped level-and-rate tracker: a ramp (the battery's steady sag) is followed without lag.
        self.k1, self.k2 = (2.0 / tau, 1.0 / tau ** 2) if tau > 0 else (0.0, 0.0)
        self._M = mixer_matrix(params)
        self.normal = np.zeros((n_vehicles, 5, 5))  # normal equations of the window's least squares
        self.rhs = np.zeros((n_vehicles, 5))
        self.samples = 0
        self.learnt = False
        self.g_fit = np.zeros((n_vehicles, 4))
        self.g = np.zeros((n_vehicles, 4))
        self.out_of_range = np.zeros((n_vehicles, 4), dtype=bool)
        self.rate_fit = np.zeros(n_vehicles)  # c of the window's fit, 1/s
        self.common = np.zeros(n_vehicles)  # g_c: tracked loss common to the four rotors (fraction of thrust)
        self.common_rate = np.zeros(n_vehicles)  # its rate, 1/s

    def learn(self, elapsed: float, chi3: np.ndarray, eta1: np.ndarray, thrust: np.ndarray) -> None:
        """One tick of the trim window: accumulate the least squares y_i = (g_i + c (t - t_end)) T_i with
        y = M^-1 zeta^-1 (-chi3) ((45) with sigma = 0); at its end solve it."""
        if not self.enabled or self.learnt or elapsed < self.start:
            return
        if elapsed >= self.end:
            self._solve()
            return
        cc = np.cos(eta1[:, 0]) * np.cos(eta1[:, 1])
        y = -np.einsum("nij,nj->ni", iso.identification_matrix(self.p, cc), chi3)
        tau = elapsed - self.end
        T2 = thrust * thrust
        idx = np.arange(4)
        self.normal[:, idx, idx] += T2
        self.normal[:, idx, 4] += tau * T2
        self.normal[:, 4, idx] += tau * T2
        self.normal[:, 4, 4] += tau * tau * T2.sum(axis=1)
        self.rhs[:, :4] += thrust * y
        self.rhs[:, 4] += tau * (thrust * y).sum(axis=1)
        self.samples += 1

    def _solve(self) -> None:
        self.learnt = True
        if self.samples < 10:  # no window flown (a companion started after it): nothing learnt, nominal model
            return
        ridge = 1e-9 * np.eye(5)
        x = np.linalg.solve(self.normal + ridge * np.maximum(1.0, self.normal[:, :1, :1]), self.rhs[..., None])[..., 0]
        self.g_fit = x[:, :4]
        self.rate_fit = x[:, 4]
        self.out_of_range = np.abs(self.g_fit) > self.limit
        self.g = np.where(self.out_of_range, 0.0, self.g_fit)
        self.common_rate = self.rate_fit.copy()

    def apply(self, chi3: np.ndarray, eta1: np.ndarray, thrust: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(chi3 - chi3_trim, (1 - g - g_c) T): the residuals and the thrusts of the trimmed model."""
        if not self.learnt:
            return chi3, thrust
        loss = self.g + self.common[:, None]
        delivered = loss * thrust
        zeta = np.empty_like(chi3)
        _zeta_into(np.ascontiguousarray(eta1, dtype=float), self.p.mass, self.p.J_inv, zeta)
        return chi3 + zeta * (delivered @ self._M.T), thrust - delivered

    def track(self, elapsed: float, dt: float, mu_z: np.ndarray, explained: np.ndarray, thrust_sum: np.ndarray,
              eta1: np.ndarray, run: np.ndarray) -> None:
        """One tick of the common-loss tracker on the common part of mu(chi_z) that ``explained`` (the isolated
        faults' sum f_hat (45), N) leaves, e = -(m mu_z / (c_phi c_theta) + sum f_hat) / sum T; where ``run`` is
        False (N,) the rate is extrapolated."""
        if not self.learnt or self.k1 == 0.0:
            return
        if elapsed < self.track_from:
            self.common += dt * self.common_rate
            return
        cc = np.cos(eta1[:, 0]) * np.cos(eta1[:, 1])
        ok = run & (thrust_sum > 1e-3)
        e = np.where(ok, -(self.p.mass * mu_z / cc + explained) / np.maximum(thrust_sum, 1e-3), 0.0)
        self.common += dt * (self.common_rate + self.k1 * e)
        self.common_rate += dt * self.k2 * e

    def summary(self, v: int = 0) -> dict[str, Any]:
        """What vehicle ``v`` learnt: g fitted and used, the common loss and rate now, the rotors out of range."""
        return {"learnt": self.learnt, "g_fit": self.g_fit[v].tolist(), "g": self.g[v].tolist(),
                "rate_fit": float(self.rate_fit[v]), "common": float(self.common[v]),
                "common_rate": float(self.common_rate[v]),
                "out_of_range": [i + 1 for i in range(4) if self.out_of_range[v, i]], "limit": self.limit}


class ResidualMonitor:
    """Residuals (38) and their test function, no decisions (with ``trim``: of the trimmed model)."""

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
        self.arm_time = arm_time(settings)
        self.trim = Trim(params, n_vehicles, settings)
        self.first_t: float | None = None  # sim time of the first pose seen: start_time counts from it
        self.dt_nominal = dt
        self.bridge_gaps = settings.get("bridge_gaps", 0.0)
        self.gaps = GapBridge(self.observer, dt, self.bridge_gaps)

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> ResidualMonitor:
        return cls(params, n, dt, read_settings(s))

    def reacquire(self, samples: int) -> None:
        """After a gap in the poses: the residual observer starts again from the measurements, its residuals
        (38) held over the window (qfc.observers.reacquire); with ``bridge_gaps`` a gap up to that long is
        bridged by the model instead (decided at the next step, which knows the gap: :class:`GapBridge`)."""
        self.gaps.reacquire(samples)

    def _observe(self, meas: Measurement, thrust: np.ndarray, dt: float) -> np.ndarray:
        """One step of the residual observer (37) on this pose: chi3 (38), (N, 4)."""
        return self.gaps.step(meas.position, meas.eta1, thrust, meas.t, dt)[0]

    def _trimmed(self, meas: Measurement, thrust: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, float]:
        """The residuals (38) of this tick and the thrusts, of the trimmed model once the trim is learnt, and the
        time since the first pose."""
        thrust = np.ascontiguousarray(thrust, dtype=float)
        chi3 = self._observe(meas, thrust, dt)
        if self.first_t is None:
            self.first_t = meas.t
        elapsed = meas.t - self.first_t
        self.trim.learn(elapsed, chi3, meas.eta1, thrust)
        chi3, thrust = self.trim.apply(chi3, meas.eta1, thrust)
        return np.ascontiguousarray(chi3), np.ascontiguousarray(thrust), elapsed

    def residuals(self, meas: Measurement, thrust: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        chi3, thrust, elapsed = self._trimmed(meas, thrust, dt)
        self.thrust_average.step(thrust)
        mu = self.residual_average.step(chi3).copy()
        self.trim.track(elapsed, dt, mu[:, 0], np.zeros(self.n), self.thrust_average.value.sum(axis=1), meas.eta1,
                        np.ones(self.n, dtype=bool))  # no decisions: every tick is fault-free for the tracker
        return chi3, mu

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
        self.track_faults = bool(settings.get("track_faults", False))
        self.centre_identification = settings.get("identification", "thesis") == "centre"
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
        chi3, thrust, elapsed = self._trimmed(meas, expected_thrust, dt)
        # A companion started in flight (restarted) waits start_time too: its observers start from that pose.
        active = elapsed >= self.arm_time
        n = self.n
        outputs = (np.empty((n, 4)), np.empty(n, dtype=np.bool_), np.empty((n, 4), dtype=np.bool_),
                   np.empty((n, 4)), np.empty((n, 4)))
        average, thrust_average, trend = self.residual_average, self.thrust_average, self._trend_state
        # The persistence rule counts time: a pose after a gap the observer bridged counts the gap's periods
        # (testfunction.py), so 100 samples stay 0.2 s on a link that drops frames.
        bridged = self.bridge_gaps > 0.0 and self.gaps.gap <= self.bridge_gaps
        periods = max(1, int(round(self.gaps.gap / self.dt_nominal))) if bridged else 1
        _diagnose(chi3, thrust, np.ascontiguousarray(meas.eta1, dtype=float), active, periods, self._constants,
                  self.isolation_test == "worst_case", trend is not self._no_trend, self.min_thrust,
                  self.model_uncertainty, self.centre_identification, average.buffer, average.total,
                  average.samples, average.value,
                  thrust_average.buffer, thrust_average.total, thrust_average.samples, thrust_average.value,
                  trend.buffer, trend.received, trend.change, self.detection.samples, self.detection.output,
                  self.detection.count, self.alarms.output, self.alarms.count, self.loe_estimate, *outputs)
        mu, detected, alarms, f_hat, loe = outputs
        if self.trim.learnt:
            # The common-loss tracker runs while nothing is detected, or every detected fault is isolated (its
            # part of chi_z is then explained by f_hat); during a detection that names no rotor it extrapolates.
            quiet = ~detected & ~np.any(np.abs(mu) > self.D, axis=1)
            run = quiet | (detected & np.any(alarms, axis=1)) if self.track_faults else quiet
            self.trim.track(elapsed, dt, mu[:, 0], f_hat.sum(axis=1), thrust_average.value.sum(axis=1), meas.eta1,
                            run)
        return Diagnosis(chi3, mu, detected, alarms, f_hat, loe)


@kernel
def _diagnose(chi3, thrust, eta1, active, periods, constants, worst_case_tests, with_trend, min_thrust,
              model_uncertainty, centre_identification, average_buffer, average_total, average_samples, mu_state,
              thrust_buffer, thrust_total, thrust_samples, thrust_mean, trend_buffer, trend_received, trend,
              persistence, detection, detection_count, alarms, alarm_count, loe_estimate, mu, detected, alarms_out,
              f_hat, loe):  # pragma: no cover - compiled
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
    persistence_step(detected_now, persistence, detection, detection_count, periods)
    persistence_step(alarms_now, persistence, alarms, alarm_count, periods)
    # (45): rho_i of (43) is row i of M^-1 zeta^-1 (sigma - mu) (tests/test_fd_isolation.py checks
    # iso.identify against it), so f_hat = A rho without forming the matrix every tick; "centre": the same with
    # sigma = (d_lower + d_upper) / 2.
    if centre_identification:
        for v in range(n):
            for c in range(4):
                sig[v, c] = 0.5 * (lower[c] + upper[c])
        rho_lambda_kernel(mu, sig, D, cc, mass, Jx, Jy, Jz, L, K_tau, rho, lam)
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
