"""A sequential rotor-fault diagnoser on the residuals (38): CUSUM detection and isolation over the four rotor
signatures, a two-sided release rule, flight-phase gating and recursive identification of gamma (issue 12).

Registered as the diagnoser ``sequential``; it emits the same :class:`qfc.messages.Diagnosis` as the thesis's
``reduced_ftsmo`` (qfc/diagnosers/fd.py), with the optional ``loe_interval``. The residual generator is the same
reduced FT-SMO (37) (:class:`qfc.diagnosers.reduced_ftsmo.ReducedFTSMO`); everything after it is new.

Notation, per vehicle and tick k (residual channels c = z, phi, theta, psi; rotors i = 1..4):

1. Residuals (38) and their change. chi3_k from (37); the fault-free level b_k (an exponentially weighted mean
   of chi3 with time constant ``baseline_time`` over the quiet ticks, frozen while anything is suspected or
   alarmed, and rolled back to its value at the estimated onset when an alarm is raised), and

       e_k = chi3_k - b_k = -G_k f_k + v_k,     G_k = zeta(chi1_k) M                         ((38), (76))

   with f = Gamma T the fault forces (N), f_i >= 0 (a loss, never a gain), and v the fault-free spread,
   normalised per channel by its calibrated standard deviation s_c times a design factor k_c (``sigma_scale``:
   the yaw channel's lag makes its residual a poorer witness in transients than its noise says; k_psi = 3.16,
   a tenth of the weight): W = diag(1 / (k_c s_c)^2).
2. Rotor signatures. Column g_i of G is rotor i's fault direction (the directions (42), (43) and
   Algorithms 1-2 test: chi_z down for every rotor, chi_theta for 1/2, chi_phi for 3/4, chi_psi by the pair).
   For each rotor j the weighted least squares of e over the alarmed set A and j,

       f^(j) = argmin_f || W^(1/2) (e_k + G_(A u j) f) ||^2,   x_j,k = f^(j)_j / T_j,k,
       var x_j,k ~ sigma_j,k^2 = c / (g_j' W g_j T_j,k^2),

   the maximum-likelihood size of the change "rotor j loses x_j" with the alarmed rotors' sizes as free
   nuisance parameters (Willsky and Jones 1976; Basseville and Nikiforov 1993, Sec. 7.2, the GLR for a change
   of known direction and unknown magnitude, with nuisance parameters): what an alarmed rotor explains, at
   whatever size, is not tested again. c (``correlation``) is the ratio of the variance of a mean of the
   (coloured) fault-free x to that of white noise with the per-tick variance, calibrated.
3. Detection and isolation: one-sided CUSUM per rotor not in A (Page 1954; Basseville and Nikiforov 1993,
   Sec. 2.2, eq. (2.2.10)), the log-likelihood ratio of N(nu, sigma^2) against N(0, sigma^2), nu = ``design_loe``:

       S_j,k = max(0, S_j,k-1 + (nu / sigma_j,k^2) (x_j,k - nu / 2 - u sum_(i in A) gamma_hat_i)),

   u = ``model_uncertainty``: the alarmed losses' signatures hold to a relative u only (the yaw residual lags
   the others by 0.2-0.3 s, qfc/diagnosers/fd.py; measured on a calibration flight: 0.1 of the loss in x_j),

   ``detected`` while any S_j > h (``threshold``, calibrated on fault-free flights) or any alarm is up. At the
   crossing the rotor of largest S_j is alarmed (the hypothesis of largest likelihood ratio: the
   likelihood-ratio form of Algorithms 1-2's choice among the four signatures); the others' sums restart
   (they carried the alarmed rotor's cross-talk), so a second, simultaneous fault is alarmed on what the first
   does not explain. The onset estimate is the last tick at which S_j was 0 (Page's change time).
4. Identification (fast and unbiased, instead of (45)): the residual generator shows a loss through a dead time
   and a lag (the FT-SMO's convergence; measured on calibration fault flights: dead time D = 0.05 s
   (``residual_delay``), then first order, tau 0.13 s at a 20 % loss (``residual_lag``); the lag grows with the
   loss, 0.09 s at 10 % to 0.25 s at 30 %: one model is a compromise, docs/fd_sharp.md), so a Kalman filter
   (Kalman 1960) per alarmed rotor on the model

       gamma_k+1 = gamma_k + w_k,   y_k+1 = a y_k + (1 - a) u_k gamma_k,   f^(i)_i,k = y_k + v_k,
       u_k = T_(k-D) 1[k - D >= theta],   a = exp(-dt / residual_lag),
       var v = c / (g_i' W g_i),   var w = (var v / T^2) (dt / identification_time)^2

   (y: the fault force the residuals show, f = gamma T against the expected thrust T, reaching the residuals D
   ticks after the onset theta; the random walk's intensity makes the filter's steady time constant about
   ``identification_time``) estimates gamma ahead of the lagging residual and without the bias of a moving
   average. The onset theta is the maximum-likelihood change time of the GLR for a change of this dynamic
   profile (Willsky and Jones 1976; Basseville and Nikiforov 1993, Sec. 7.2): over the ``onset_search`` s before
   Page's change time (which lags the onset by about the dead time), the theta that maximises
   (sum_k s_(k-theta) x_k)^2 / sum_k s_(k-theta)^2 with the model's unit-loss profile s_m = 1 - a^(m - D)
   (m > D). At the alarm the filter runs over the buffered ticks since theta from a vague prior (gamma 0 +- 1,
   y = 0); the fault-free level b is rolled back to its value at theta. ``loe_interval`` is the 95 % half-width
   1.96 sqrt(P_gamma).
5. Release (two-sided rule: a second, downward CUSUM per alarmed rotor, Page 1954's two-sided scheme): the
   log-likelihood ratio of "the loss is gone" N(0, sigma^2) against "the loss as identified" N(m, sigma^2),
   m = (a y + (1 - a) T gamma_hat) / T the level the filter expects the residuals to show now,

       R_i,k = max(0, R_i,k-1 + (m / sigma_i,k^2) (m / 2 - x_i,k)),

   the alarm falls when R_i > ``release_threshold``; gamma_hat is held while R_i > 0 (the filter must not chase
   the end it is testing; y follows the model). While any R_i > 0 or x_i < m - nu / 2 (an alarmed loss seems
   to be ending), and for ``release_hold`` s (0.3 s) after a release, every other rotor's test waits with its
   sum at 0: the residuals settle from a loss that ends through the same lag as from one that begins, the yaw
   channel last, and meanwhile the ending loss's signature looks like a partner rotor's loss (wrong-rotor
   alarms 0.1-0.3 s after fault ends on fdsharp_sequence and fdsharp_simultaneous before this rule:
   docs/fd_sharp.md).
6. Flight phase (no fixed start time): the vehicle is *airborne* while its measured height above ``floor``
   exceeds ``min_height`` and the expected thrust sum exceeds ``min_thrust_ratio`` m g. On the floor, taking
   off (until ``settle_time`` s of continuous airborne flight, in whose last ``baseline_init`` s b is
   initialised as the mean of chi3) and touching down (the moment it is no longer airborne) nothing
   accumulates and nothing is alarmed: S, R, the alarms, gamma_hat and b are reset.

Calibration (qfc.studies.fd_sequential.calibrate, ``python3 -m qfc.studies.fd_sequential calibrate``): fault-free
flights, seeds apart from every evaluation seed: s_c the RMS of e over the active ticks; c from the variance of
0.5 s means of x against var x / n; h = release_threshold = (1 + margin) x the largest S_j seen.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from qfc.config import ConfigError, Section
from qfc.diagnosers.reduced_ftsmo import GapBridge, ReducedFTSMO
from qfc.messages import Diagnosis, Measurement, StateEstimate
from qfc.model import QBall2Params, mixer_matrix
from qfc.observers.hosm import DISCRETIZATIONS, LEVANT_RECURSIVE
from qfc.registry import register

KEYS = {"type", "delta", "recursive_coefficients", "discretization", "sigma", "sigma_scale", "model_uncertainty",
        "design_loe", "threshold", "release_threshold", "release_hold", "baseline_time", "baseline_init",
        "identification_time", "residual_lag", "residual_delay", "onset_search", "correlation", "floor",
        "min_height", "min_thrust_ratio", "settle_time", "min_thrust", "onset_buffer", "bridge_gaps", "drift_time"}
Z95 = 1.959964  # two-sided 95 % normal quantile


def read_settings(s: Section) -> dict[str, Any]:
    """The [diagnoser] table of ``type = "sequential"`` (configs/companion/sharp.toml describes every key)."""
    s.check_known(KEYS)
    out: dict[str, Any] = {
        "delta": s.vector("delta", 4, [2.52, 30.0, 30.0, 0.63], lo=0.0),
        "recursive_coefficients": s.vector("recursive_coefficients", 3, LEVANT_RECURSIVE, lo=0.0),
        "discretization": s.string("discretization", "euler", choices=DISCRETIZATIONS),
        "sigma": s.vector("sigma", 4, [0.1, 1.0, 1.0, 0.1], lo=0.0),
        "sigma_scale": s.vector("sigma_scale", 4, [1.0, 1.0, 1.0, 3.16], lo=0.0),
        "model_uncertainty": s.number("model_uncertainty", 0.1, lo=0.0, hi=1.0),
        "design_loe": s.number("design_loe", 0.05, lo=0.0, lo_open=True, hi=1.0),
        "threshold": s.number("threshold", 50.0, lo=0.0, lo_open=True),
        "release_threshold": s.number("release_threshold", 50.0, lo=0.0, lo_open=True),
        "release_hold": s.number("release_hold", 0.3, lo=0.0),
        "baseline_time": s.number("baseline_time", 2.0, lo=0.0),
        "baseline_init": s.number("baseline_init", 0.5, lo=0.0, lo_open=True),
        "identification_time": s.number("identification_time", 1.0, lo=0.0, lo_open=True),
        "residual_lag": s.number("residual_lag", 0.14, lo=0.0),
        "residual_delay": s.number("residual_delay", 0.0, lo=0.0),
        "onset_search": s.number("onset_search", 0.0, lo=0.0),
        "correlation": s.number("correlation", 1.0, lo=0.0, lo_open=True),
        "floor": s.number("floor", 0.0),
        "min_height": s.number("min_height", 0.15, lo=0.0),
        "min_thrust_ratio": s.number("min_thrust_ratio", 0.7, lo=0.0),
        "settle_time": s.number("settle_time", 1.5, lo=0.0),
        "min_thrust": s.number("min_thrust", 0.2, lo=0.0, lo_open=True),
        "onset_buffer": s.number("onset_buffer", 0.5, lo=0.0, lo_open=True),
        # Gaps in the poses (a lossy link) up to bridge_gaps s are bridged by the residual observer's model, as
        # the thesis diagnoser's bridge_gaps does (qfc/diagnosers/fd.py); 0: one step over the gap, and a restart
        # (every statistic settles again) after a gap the loop calls one.
        "bridge_gaps": s.number("bridge_gaps", 0.0, lo=0.0),
        # While a rotor is alarmed the heave level b_z follows what the alarmed losses leave unexplained of chi_z,
        # with this time constant (s; 0: b is held while alarmed): a loss common to the four rotors that grows
        # through a flight (the battery's sag, chi_z alone) is then no part of the alarmed rotor's estimate.
        "drift_time": s.number("drift_time", 0.0, lo=0.0),
    }
    if any(x <= 0 for x in out["delta"] + out["sigma"] + out["sigma_scale"]):
        raise ConfigError(f"{s.where} delta, sigma, sigma_scale: every value must be > 0")
    if out["residual_delay"] + out["onset_search"] >= out["onset_buffer"]:
        raise ConfigError(f"{s.where} residual_delay + onset_search: {out['residual_delay']:g} + "
                          f"{out['onset_search']:g} s must be shorter than onset_buffer ({out['onset_buffer']:g} s)")
    if out["baseline_init"] > out["settle_time"]:
        raise ConfigError(f"{s.where} baseline_init: {out['baseline_init']:g} must not exceed settle_time "
                          f"({out['settle_time']:g})")
    return out


DEFAULTS: dict[str, Any] = read_settings(Section({}, "defaults", ("diagnoser",)))


@register("diagnoser", "sequential")
class SequentialDiagnoser:
    """CUSUM detection and isolation, two-sided release, phase gating and RLS identification (module docstring)
    for N vehicles; every state array has the leading vehicle axis."""

    def __init__(self, params: QBall2Params, n_vehicles: int, dt: float, settings: dict[str, Any] | None = None):
        st = dict(DEFAULTS)
        st.update(settings or {})
        self.settings = st
        self.p = params
        self.n = n = n_vehicles
        self.dt = dt
        self.observer = ReducedFTSMO(params, n, st["delta"], tuple(st["recursive_coefficients"]), st["discretization"])
        self._M = mixer_matrix(params)
        self._zeta_const = np.concatenate([[1.0 / params.mass], params.J_inv])
        self.w = 1.0 / (np.asarray(st["sigma"], dtype=float) * np.asarray(st["sigma_scale"], dtype=float)) ** 2
        self.mu = st["model_uncertainty"]
        self.nu = st["design_loe"]
        self.h, self.h_release = st["threshold"], st["release_threshold"]
        self.baseline_gain = 0.0 if st["baseline_time"] <= 0 else 1.0 - math.exp(-dt / st["baseline_time"])
        self.lag = math.exp(-dt / st["residual_lag"]) if st["residual_lag"] > 0 else 0.0
        self.track = dt / st["identification_time"]
        self.c = st["correlation"]
        self.K = max(2, int(round(st["onset_buffer"] / dt)))
        self.D = int(round(st["residual_delay"] / dt))  # dead time, ticks
        self.search = int(round(st["onset_search"] / dt))
        self.hold_ticks = int(round(st["release_hold"] / dt))
        self.gaps = GapBridge(self.observer, dt, st["bridge_gaps"])
        self.drift_gain = 0.0 if st["drift_time"] <= 0 else 1.0 - math.exp(-dt / st["drift_time"])
        self.reset_all()

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> SequentialDiagnoser:
        return cls(params, n, dt, read_settings(s))

    # --- state ---------------------------------------------------------------------------------------------
    def reset_all(self) -> None:
        n, K = self.n, self.K
        self.S = np.zeros((n, 4))
        self.R = np.zeros((n, 4))
        self.alarms = np.zeros((n, 4), dtype=bool)
        self.gamma = np.zeros((n, 4))
        self.P = np.zeros((n, 4))  # Kalman covariance of (gamma, y): P_gg, P_gy, P_yy
        self.Pgy = np.zeros((n, 4))
        self.Pyy = np.zeros((n, 4))
        self.y = np.zeros((n, 4))  # the lagged fault force the residuals show (N)
        self.last_zero = np.zeros((n, 4), dtype=np.int64)
        self.onset = np.zeros((n, 4), dtype=np.int64)  # estimated onset tick of each alarmed loss
        self.window_start = np.zeros(n, dtype=np.int64)  # first tick whose buffered x may belong to a fault
        self.baseline = np.zeros((n, 4))
        self.init_sum = np.zeros((n, 4))
        self.init_count = np.zeros(n)
        self.airborne_time = np.zeros(n)  # s of continuous airborne flight
        self.active = np.zeros(n, dtype=bool)
        self.hold_until = np.zeros(n, dtype=np.int64)  # tick until which the tests wait after a release
        self.tick = 0
        self.hist_b = np.zeros((n, K, 4))
        self.hist_x = np.zeros((n, K, 4))
        self.hist_T = np.zeros((n, K, 4))
        self.statistic = np.zeros((n, 4))  # what the last tick output as "filtered": S_i (R_i for alarmed rotors)
        self.x_last = np.zeros((n, 4))
        self.var_last = np.ones((n, 4))

    def _reset(self, mask: np.ndarray) -> None:
        """Vehicles ``mask`` back to "not flying": nothing accumulated, nothing alarmed, b to be learnt again."""
        if not mask.any():
            return
        for arr in (self.S, self.R, self.gamma, self.P, self.Pgy, self.Pyy, self.y, self.init_sum, self.baseline):
            arr[mask] = 0.0
        self.alarms[mask] = False
        self.init_count[mask] = 0.0
        self.airborne_time[mask] = 0.0
        self.active[mask] = False
        self.last_zero[mask] = self.tick
        self.window_start[mask] = self.tick

    def reacquire(self, samples: int) -> None:
        """After a gap in the poses: the residual observer restarts from the measurements and every vehicle
        settles again as after a take-off (qfc.observers.reacquire); with ``bridge_gaps`` a gap up to that long is
        bridged by the residual observer's model instead (decided at the next step, which knows the gap:
        :class:`GapBridge`)."""
        if self.gaps.reacquire(samples):
            self._reset(np.ones(self.n, dtype=bool))

    # --- one tick ------------------------------------------------------------------------------------------
    def signatures(self, eta1: np.ndarray) -> np.ndarray:
        """G = zeta(chi1) M, (N, 4, 4): the residual change (38) per newton of each rotor's fault is -G[:, :, i]."""
        zeta = np.empty((eta1.shape[0], 4))
        zeta[:, 0] = np.cos(eta1[:, 0]) * np.cos(eta1[:, 1]) / self.p.mass
        zeta[:, 1:] = self._zeta_const[1:]
        return zeta[:, :, None] * self._M[None, :, :]

    def step(self, meas: Measurement, est: StateEstimate | None, expected_thrust: np.ndarray, dt: float) -> Diagnosis:
        """One tick: the residuals (38) of the reduced FT-SMO (37) on this pose, then :meth:`decide`."""
        T = np.ascontiguousarray(expected_thrust, dtype=float)
        eta1 = np.ascontiguousarray(meas.eta1, dtype=float)
        chi3, restarted = self.gaps.step(np.ascontiguousarray(meas.position, dtype=float), eta1, T, meas.t, dt)
        if restarted:
            self._reset(np.ones(self.n, dtype=bool))
        return self.decide(chi3, meas.position[:, 2], eta1, T, dt)

    def decide(self, chi3: np.ndarray, z: np.ndarray, eta1: np.ndarray, T: np.ndarray, dt: float) -> Diagnosis:
        """Steps 1-6 of the module docstring on this tick's residuals ``chi3`` (N, 4), the measured height ``z``
        (N,), angles ``eta1`` (N, 3) and expected thrusts ``T`` (N, 4)."""
        st = self.settings
        self.tick += 1

        # 6. Flight phase.
        height = np.asarray(z, dtype=float) - st["floor"]
        airborne = (height > st["min_height"]) & (T.sum(axis=1) > st["min_thrust_ratio"] * self.p.mass * self.p.g)
        self._reset(~airborne)
        self.airborne_time[airborne] += dt
        init = airborne & (self.airborne_time >= st["settle_time"] - st["baseline_init"]) & ~self.active
        if init.any():
            self.init_sum[init] += chi3[init]
            self.init_count[init] += 1.0
        arming = init & (self.airborne_time >= st["settle_time"])
        if arming.any():
            self.baseline[arming] = self.init_sum[arming] / np.maximum(self.init_count[arming, None], 1.0)
            self.active[arming] = True
            self.last_zero[arming] = self.tick
            self.window_start[arming] = self.tick
        active = self.active & airborne

        # 1.-2. Residual change; per rotor j the weighted least squares over the alarmed set A and j (the
        # alarmed rotors' sizes are free nuisance parameters: what they explain of e is not tested again).
        G = self.signatures(eta1)
        w = self.w
        e = chi3 - self.baseline
        normal = np.einsum("nci,c,ncj->nij", G, w, G)  # G' W G, (N, 4, 4)
        gWg = np.einsum("nii->ni", normal).copy()  # g_i' W g_i
        rhs = -np.einsum("nci,c,nc->ni", G, w, e)  # -G' W e
        Tsafe = np.maximum(T, st["min_thrust"])
        sets = self.alarms[:, None, :] | np.eye(4, dtype=bool)[None, :, :]  # (N, j, 4): A u {j}
        mask2 = sets[..., :, None] & sets[..., None, :]
        eye = np.eye(4)[None, None]
        nm = np.where(mask2, normal[:, None], eye)
        rh = np.where(sets, rhs[:, None, :], 0.0)
        f_sets = np.linalg.solve(nm, rh[..., None])[..., 0]  # (N, j, 4)
        f_own = np.einsum("njj->nj", f_sets)  # rotor j's force in the fit A u {j}
        x = f_own / Tsafe
        var = 1.0 / (gWg * Tsafe * Tsafe)
        ok_thrust = T > st["min_thrust"]
        # For an alarmed j, A u {j} = A: f_own[:, j] is the alarmed set's own fit.

        # Buffers for the onset fit and the baseline roll-back.
        slot = self.tick % self.K
        self.hist_b[:, slot] = self.baseline
        self.hist_x[:, slot] = x
        self.hist_T[:, slot] = T

        run = active[:, None] & ok_thrust
        var_eff = self.c * var  # the coloured residual's effective variance per tick (LOE^2)
        # 5. Release: downward CUSUM on the alarmed rotors against the level the identified loss should show
        # now (the Kalman model's lagged y / T); the filter (4.) updates while R = 0, predicts only otherwise.
        alarmed = self.alarms & run
        u = self._lag_input(T)  # the identification model's lag input this tick (4.)
        expect = (self.lag * self.y + (1.0 - self.lag) * u * self.gamma) / Tsafe
        # An alarmed rotor's size in each fit A u {j} (N, j, i): where another rotor j has lost thrust too, the fit
        # over A alone moves the alarmed sizes (a partner on the same axis pulls them down), the fit A u {j} does
        # not. An alarmed loss seems to be ending for the test of j where it is low in the fit A u {j} ...
        # ... and its release test reads its size in the fit with the most suspected other rotor free while one is
        # suspected (S_j > 0), in the fit over A alone otherwise. (Nothing alarmed, the common tick: neither.)
        low = np.zeros((self.n, 4), dtype=bool)  # (N, j)
        if alarmed.any():
            sized = f_sets / Tsafe[:, None, :]
            low = (alarmed[:, None, :] & (sized < expect[:, None, :] - 0.5 * self.nu)).any(axis=2)
            x_release = x
            others = np.where(self.alarms, 0.0, self.S)
            suspect = (others > 0.0).any(axis=1)
            if suspect.any():
                j = np.argmax(others, axis=1)
                x_release = np.where(suspect[:, None], sized[np.arange(self.n), j], x)
            incr = (expect / var_eff) * (0.5 * expect - x_release)
            self.R = np.where(alarmed, np.maximum(0.0, self.R + incr), self.R)
            update = alarmed & (self.R <= 0.0)
            self._kalman(update, T, f_own, 1.0 / gWg, predict=alarmed & ~update, u=u)
            released = alarmed & (self.R > self.h_release)
            if released.any():
                self.alarms &= ~released
                self.hold_until[released.any(axis=1)] = self.tick + self.hold_ticks
                self.window_start[released.any(axis=1)] = self.tick
                for arr in (self.gamma, self.P, self.Pgy, self.Pyy, self.y, self.R, self.S):
                    arr[released] = 0.0
                self.last_zero[released] = self.tick

        # 3. Detection and isolation: upward CUSUM on the rotors not alarmed.
        # Tests wait while an alarmed loss may be ending (its release sum is up; for the test of j, its size in the
        # fit A u {j} is below the level expected by more than nu / 2: ``low``) and release_hold s after a release:
        # the residuals are in transit then.
        waiting = (self.tick <= self.hold_until) | (self.R > 0.0).any(axis=1)
        free = run & ~self.alarms & ~waiting[:, None] & ~low
        # The alarmed losses' signatures are known to a relative model_uncertainty only (the yaw residual lags
        # the others while they settle): what that leaves in x_j is allowed on top of the drift.
        allowance = self.mu * np.where(self.alarms, self.gamma, 0.0).sum(axis=1, keepdims=True)
        incr = (self.nu / var_eff) * (x - 0.5 * self.nu - allowance)
        self.S = np.where(free, np.maximum(0.0, self.S + incr), 0.0)
        zero = ~free | (self.S <= 0.0)
        self.last_zero[zero] = self.tick
        over = free & (self.S > self.h)
        if over.any():
            for v in np.flatnonzero(over.any(axis=1)):
                i = int(np.argmax(np.where(over[v], self.S[v], -np.inf)))
                self._raise(v, i, 1.0 / gWg[v, i])

        # 2. Baseline: follows chi3 while quiet.
        quiet = active & ~self.alarms.any(axis=1) & ~(self.S > 0.5 * self.h).any(axis=1)
        if self.baseline_gain > 0 and quiet.any():
            self.baseline[quiet] += self.baseline_gain * (chi3[quiet] - self.baseline[quiet])
        # 2b. While alarmed, the heave level follows the common loss (``drift_time``): chi_z - b_z less what the
        # alarmed losses explain, -G_z y (y: the lagged fault force the identification model says the residuals
        # show), is the fault-free spread plus the drift.
        tracking = active & self.alarms.any(axis=1)
        if self.drift_gain > 0 and tracking.any():
            explained = -(G[:, 0, :] * np.where(self.alarms, self.y, 0.0)).sum(axis=1)
            left = chi3[:, 0] - self.baseline[:, 0] - explained
            self.baseline[tracking, 0] += self.drift_gain * left[tracking]

        detected = self.alarms.any(axis=1) | (self.S > self.h).any(axis=1)
        loe = np.clip(np.where(self.alarms, self.gamma, 0.0), 0.0, 1.0)
        interval = np.where(self.alarms, Z95 * np.sqrt(np.maximum(self.P, 0.0)), 0.0)
        self.statistic = np.where(self.alarms, self.R, self.S)
        self.x_last, self.var_last = x, var
        return Diagnosis(chi3, e, detected, self.alarms.copy(), loe * T, loe, interval)

    def _lag_input(self, T: np.ndarray) -> np.ndarray:
        """The thrust that drives the lag of the identification model now (module docstring, 4.): T_(k-D) (the
        expected thrust ``residual_delay`` ago, from the buffer) once the loss has had D ticks since its estimated
        onset to reach the residuals, else 0; (N, 4)."""
        if self.D == 0:
            return np.where(self.tick >= self.onset, T, 0.0)
        past = self.hist_T[:, (self.tick - self.D) % self.K]
        return np.where(self.tick - self.D >= self.onset, past, 0.0)

    def _kalman(self, mask: np.ndarray, T: np.ndarray, f: np.ndarray, var_f: np.ndarray | float,
                predict: np.ndarray | None = None, u: np.ndarray | None = None) -> None:
        """One Kalman step for the rotors ``mask`` (N, 4) of the model (module docstring, 4.)

            gamma_k+1 = gamma_k + w,   y_k+1 = a y_k + (1 - a) u_k gamma_k,   f_A,k = y_k + v,

        a = exp(-dt / residual_lag), u_k = T_(k-D) 1[k - D >= onset] (``u``: the lag's input, the expected thrust
        D = residual_delay ago once the loss has reached the residuals; default T: no dead time), var v = R =
        c / (g' W g), var w = (R / T^2) (dt / identification_time)^2."""
        a = self.lag
        b = (1.0 - a) * (T if u is None else u)
        R = self.c * var_f
        q = R / np.maximum(T * T, 1e-6) * self.track ** 2
        g, y = self.gamma, self.y
        Pgg, Pgy, Pyy = self.P, self.Pgy, self.Pyy
        y_p = a * y + b * g
        Pgy_p = b * Pgg + a * Pgy
        Pyy_p = b * b * Pgg + 2.0 * a * b * Pgy + a * a * Pyy + 1e-9
        Pgg_p = Pgg + q
        S = Pyy_p + R
        kg, ky = Pgy_p / S, Pyy_p / S
        innov = f - y_p
        self.gamma = np.where(mask, g + kg * innov, g)
        self.y = np.where(mask, y_p + ky * innov, y)
        self.P = np.where(mask, Pgg_p - kg * Pgy_p, Pgg)
        self.Pgy = np.where(mask, Pgy_p - kg * Pyy_p, Pgy)
        self.Pyy = np.where(mask, Pyy_p - ky * Pyy_p, Pyy)
        if predict is not None:  # gamma held, y follows the model (the level the release test expects)
            self.y = np.where(predict, y_p, self.y)

    def onset_fit(self, v: int, i: int) -> int:
        """The onset tick of rotor i's loss on vehicle v (module docstring, 4.): the maximum-likelihood change time
        of the GLR for a change of known dynamic profile (Willsky and Jones 1976; Basseville and Nikiforov 1993,
        Sec. 7.2): over the candidates theta from ``onset_search`` s before Page's change time (the last zero of
        S_i) to it, within the buffer and the flight's current window, the one that maximises

            (sum_k s_(k - theta) x_i,k)^2 / sum_k s_(k - theta)^2,   s_m = 1 - a^(m - D) for m > D, else 0,

        the profile the identification model gives a unit loss starting at theta (dead time D ticks, lag a)."""
        lz = int(self.last_zero[v, i])
        first = max(int(self.window_start[v]), self.tick - self.K + 1, lz - self.search)
        if self.search <= 0 or lz <= first:
            return max(lz, first)
        ticks = np.arange(first, self.tick + 1)
        xs = self.hist_x[v, ticks % self.K, i]
        thetas = np.arange(first, lz + 1)
        m = np.maximum(ticks[None, :] - thetas[:, None] - self.D, 0)
        prof = np.where(m > 0, 1.0 - self.lag ** m, 0.0)  # (thetas, ticks)
        num, den = prof @ xs, (prof * prof).sum(axis=1)
        llr = np.where((den > 0) & (num > 0), num * num / np.maximum(den, 1e-12), -np.inf)
        return int(thetas[int(np.argmax(llr))]) if np.isfinite(llr).any() else lz

    def _raise(self, v: int, i: int, var_f: float) -> None:
        """Alarm rotor i of vehicle v: estimate the onset (:meth:`onset_fit`), roll the baseline back to it, run the
        Kalman filter of gamma over the buffered ticks since then from a vague prior (gamma 0 +- 1, y = 0: the
        fault force was 0 before the onset; the lag's input 0 until D ticks after it), restart the other rotors'
        sums."""
        theta = self.onset_fit(v, i)
        self.onset[v, i] = theta
        ticks = np.arange(theta, self.tick + 1)  # oldest first
        mask = np.zeros((self.n, 4), dtype=bool)
        mask[v, i] = True
        self.gamma[v, i], self.y[v, i] = 0.0, 0.0
        self.P[v, i], self.Pgy[v, i], self.Pyy[v, i] = 1.0, 0.0, self.c * var_f
        Tfull = np.ones((self.n, 4))
        ffull = np.zeros((self.n, 4))
        ufull = np.zeros((self.n, 4))
        for kk in ticks:
            sl = kk % self.K
            Tfull[v, i] = self.hist_T[v, sl, i]
            ffull[v, i] = self.hist_x[v, sl, i] * max(self.hist_T[v, sl, i], self.settings["min_thrust"])
            ufull[v, i] = self.hist_T[v, (kk - self.D) % self.K, i] if kk - self.D >= theta else 0.0
            self._kalman(mask, Tfull, ffull, var_f, u=ufull)
        if not self.alarms[v].any():
            self.baseline[v] = self.hist_b[v, theta % self.K]
        self.alarms[v, i] = True
        self.R[v, i] = 0.0
        others = ~self.alarms[v]
        self.S[v, others] = 0.0
        self.last_zero[v, others] = self.tick


__all__ = ["SequentialDiagnoser", "read_settings", "KEYS"]
