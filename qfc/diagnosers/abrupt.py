"""A fast rotor-fault estimator: the supervisor's first reaction to an abrupt loss of effectiveness.

The Ch. 3 diagnoser needs about 0.4 s to isolate a fault (1 s moving average, 0.2 s persistence) and its
identification (45) reaches 20 % of the truth only after about 1 s. A 40 % loss on one rotor tips the vehicle
past 45 deg in about 0.5 s, and a failed rotor in about 0.3 s: the accommodation must start within tens of
milliseconds. This module trades the thesis's robustness to bounded disturbances for speed, and the
supervisor uses it as the first reaction only (qfc.supervisor).

1. Unexplained acceleration per channel c in (z, phi, theta, psi): a steady-state Kalman filter on the
   measured z, phi, theta, psi with states (q_c, q_c', delta_c),

       q'' = b_c(T, q') + delta_c,   delta_c' = w_c (white, intensity ``jerk_sigma``^2),

   where b_c is the model's acceleration (36b) for the thrusts the rotors are expected to deliver T (the
   companion's rotor model), so delta_c collects disturbances and faults: delta = d - zeta M Gamma T (38).
   An extended-state observer in the sense of Han (2009), with the gains of a Kalman filter (Kalman 1960)
   for the measurement noise ``measurement_sigma``; no sliding-mode rate limit, so a step of delta is
   followed within a few filter time constants whatever its size.
2. The change Delta = delta - delta_bar against a fault-free baseline delta_bar: the mean of delta over
   ``baseline_window`` s ending ``baseline_delay`` s ago (a step is compared with what came just before it, so
   slow disturbances, gusts and manoeuvres hardly enter), frozen while a fault is suspected.
3. Generalized likelihood ratio for an abrupt change of known signature and unknown size (Willsky and Jones
   1976), one hypothesis per rotor and per pair of rotors: Delta = -S_H gamma_H with S = zeta M diag(T) (the
   fault signature of (76)), gamma_H >= 0 by weighted least squares with W = diag(1 / (s_c^2 + sigma_d^2)),
   s_c^2 the variance the measurement noise leaves in the estimate of a constant delta_c (a Lyapunov equation of
   the filter) and ``disturbance_sigma``^2 for what the baseline does not follow. The
   statistic of H is J(no fault) - J(H); a pair must beat its best single rotor by ``pair_margin``. The best
   hypothesis is *suspected* once its statistic has exceeded ``threshold`` for ``persistence`` samples with an
   identified LOE of at least ``min_loe``, and is released after ``release`` samples below the threshold.

The psi channel's fault signature (K_tau/Jz per newton) is small against the mocap noise, so the filter
tells rotor 1 from rotor 2 by theta and z at once, and rotors (1, 2) from (3, 4) through the sign of the
phi/theta changes; gamma >= 0 (a loss, never a gain) makes a single-rotor hypothesis unique without psi.
Before ``start_time`` s after the first pose (observer convergence; a companion started in flight waits as
long) and below ``min_height`` (resting on the floor, taking off, touching
down: the floor's reaction is unexplained acceleration too) nothing is suspected, a raised suspicion is dropped,
and the baseline follows delta; when the vehicle becomes active again the baseline is learned anew from the
samples after that, and nothing is suspected before ``baseline_delay + baseline_window`` s of them.
"""

from __future__ import annotations

from itertools import combinations

import numpy as np
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov

from qfc.config import Section
from qfc.diagnosers.reduced_ftsmo import channel_model
from qfc.jit import kernel
from qfc.messages import FaultEstimate, Measurement
from qfc.model import QBall2Params, mixer_matrix
from qfc.observers.reacquire import SlopeWindow
from qfc.registry import register

MAX_STEP_PERIODS = 10  # steps up to this many periods get their own gains (the loop clamps longer ones: a gap)
HYPOTHESES: tuple[tuple[int, ...], ...] = tuple((i,) for i in range(4)) + tuple(combinations(range(4), 2))
MEMBERS = np.array([[i in h for i in range(4)] for h in HYPOTHESES])  # (H, 4) bool
DEFAULT_MEASUREMENT_SIGMA = (3e-4, 1.75e-3, 1.75e-3, 1.75e-3)  # z m, angles rad
DEFAULT_JERK_SIGMA = (3.0, 45.0, 45.0, 3.0)  # z m/s^3, angles rad/s^3, per sqrt(Hz)
KEYS = {"type", "measurement_sigma", "jerk_sigma", "disturbance_sigma", "baseline_delay", "baseline_window",
        "threshold",
        "pair_margin", "persistence", "release", "min_loe", "min_thrust", "start_time", "min_height"}


def kalman_gains(dt: float, measurement_sigma: np.ndarray, jerk_sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state gains (4, 3) of the (q, q', delta) filter per channel, and the variance (4,) of its delta
    estimate when delta is constant (the spread the measurement noise alone leaves: the GLR's noise)."""
    F = np.array([[1.0, dt, 0.5 * dt * dt], [0.0, 1.0, dt], [0.0, 0.0, 1.0]])
    H = np.array([[1.0, 0.0, 0.0]])
    gains, variances = [], []
    for r, j in zip(measurement_sigma, jerk_sigma, strict=True):
        # delta' = w integrated over one step (continuous white noise of intensity j^2, discretized exactly).
        Q = j * j * np.array([[dt**5 / 20, dt**4 / 8, dt**3 / 6], [dt**4 / 8, dt**3 / 3, dt**2 / 2],
                              [dt**3 / 6, dt**2 / 2, dt]])
        P = solve_discrete_are(F.T, H.T, Q, np.array([[r * r]]))  # prior covariance
        K = P[:, 0] / float(P[0, 0] + r * r)
        gains.append(K)
        # Error x(k) = (I - K H) F x(k-1) - K v(k) for a constant delta: a discrete Lyapunov equation.
        A = (np.eye(3) - np.outer(K, H)) @ F
        variances.append(solve_discrete_lyapunov(A, np.outer(K, K) * r * r)[2, 2])
    return np.array(gains), np.array(variances)


@register("fault_estimator", "abrupt_change")
class AbruptChangeEstimator:
    def __init__(self, params: QBall2Params, n_vehicles: int, dt: float, *,
                 measurement_sigma=DEFAULT_MEASUREMENT_SIGMA, jerk_sigma=DEFAULT_JERK_SIGMA,
                 disturbance_sigma=(0.05, 0.3, 0.3, 0.05), baseline_delay: float = 0.1,
                 baseline_window: float = 0.2, threshold: float = 30.0,
                 pair_margin: float = 30.0, persistence: int = 4, release: int = 50, min_loe: float = 0.08,
                 min_thrust: float = 0.3, start_time: float = 5.0, min_height: float = 0.1):
        self.p = params
        self.n = n_vehicles
        self.dt = dt
        # Gains and GLR weights for steps of 1 .. MAX_STEP_PERIODS periods: a real-time loop that misses deadlines
        # flies every k-th pose (the poses are stamped on the plant's period), and the gains of one period on a
        # k-period step mistook the model's own prediction error for a fault (measured: a hover flying 25-35 % of
        # its poses gave up a healthy rotor at the arming, 6 s, and was lost).
        sigma_m, sigma_j = np.asarray(measurement_sigma, float), np.asarray(jerk_sigma, float)
        disturbance = np.asarray(disturbance_sigma, float) ** 2
        self._gains, self._weights = [], []
        for k in range(1, MAX_STEP_PERIODS + 1):
            gains, var = kalman_gains(k * dt, sigma_m, sigma_j)
            self._gains.append(gains)
            self._weights.append(1.0 / (var + disturbance))
        self.K, self.weights = self._gains[0], self._weights[0]  # (4, 3), (4,) of the last step
        self._delay = max(1, int(round(baseline_delay / dt)))
        self._window = max(1, int(round(baseline_window / dt)))
        self._history = np.zeros((n_vehicles, self._delay + self._window, 4))  # ring buffer of calm delta
        self._filled = np.zeros(n_vehicles, dtype=np.int64)
        self._head = np.zeros(n_vehicles, dtype=np.int64)  # next slot to write, per vehicle
        self._was_active = np.zeros(n_vehicles, dtype=bool)  # after start_time and above min_height last step
        self.first_t: float | None = None  # sim time of the first pose seen: start_time counts from it
        self._sum = np.zeros((n_vehicles, 4))  # sum of the samples in the baseline's window
        self._in_window = np.zeros(n_vehicles, dtype=np.int64)  # samples in the baseline's window
        self.threshold, self.pair_margin = threshold, pair_margin
        self.persistence, self.release = persistence, release
        self.min_loe, self.min_thrust, self.start_time, self.min_height = min_loe, min_thrust, start_time, min_height
        self._M = mixer_matrix(params)
        self._damping = np.concatenate([[params.az], params.Lambda_eta])
        self.x = np.zeros((n_vehicles, 4, 3))  # (q, q', delta) per channel
        # This step's measurement, zeta(chi1) and model acceleration, reused.
        self._y, self._zeta, self._accel = (np.zeros((n_vehicles, 4)) for _ in range(3))
        self._best = np.zeros(n_vehicles, dtype=np.int64)  # this step's best hypothesis, statistic and gammas
        self._stat, self._gammas = np.zeros(n_vehicles), np.zeros((n_vehicles, len(HYPOTHESES), 4))
        self._calm = np.zeros(n_vehicles, dtype=bool)
        self._reacquiring = SlopeWindow()
        self._held_delta = np.zeros((n_vehicles, 4))
        self.baseline = np.zeros((n_vehicles, 4))
        self.initialized = False
        self.suspected = np.zeros((n_vehicles, 4), dtype=bool)
        self.loe = np.zeros((n_vehicles, 4))
        self.current = np.full(n_vehicles, -1)  # raised hypothesis, index into HYPOTHESES (-1: none)
        self._pending = np.full(n_vehicles, -1)  # hypothesis waiting for its persistence
        self._count = np.zeros(n_vehicles, dtype=np.int64)  # samples the pending hypothesis has won in a row
        self._quiet = np.zeros(n_vehicles, dtype=np.int64)  # samples without an alarm while one is raised

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> AbruptChangeEstimator:
        s.check_known(KEYS)
        return cls(
            params, n, dt,
            measurement_sigma=s.vector("measurement_sigma", 4, DEFAULT_MEASUREMENT_SIGMA, lo=1e-9),
            jerk_sigma=s.vector("jerk_sigma", 4, DEFAULT_JERK_SIGMA, lo=1e-6),
            disturbance_sigma=s.vector("disturbance_sigma", 4, (0.05, 0.3, 0.3, 0.05), lo=0.0),
            baseline_delay=s.number("baseline_delay", 0.1, lo=0.0),
            baseline_window=s.number("baseline_window", 0.2, lo=0.0, lo_open=True),
            threshold=s.number("threshold", 30.0, lo=0.0, lo_open=True),
            pair_margin=s.number("pair_margin", 30.0, lo=0.0),
            persistence=s.integer("persistence", 4, lo=1),
            release=s.integer("release", 50, lo=1),
            min_loe=s.number("min_loe", 0.08, lo=0.0, hi=1.0),
            min_thrust=s.number("min_thrust", 0.3, lo=0.0, lo_open=True),
            start_time=s.number("start_time", 5.0, lo=0.0),
            min_height=s.number("min_height", 0.1),
        )

    def _filter(self, meas: Measurement, thrust: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One Kalman step (:func:`_predict_correct`); returns delta (N, 4) and zeta(chi1) (N, 4)."""
        p = self.p
        y = self._y
        y[:, 0] = meas.position[:, 2]
        y[:, 1:] = meas.eta1
        zeta, accel = self._zeta, self._accel
        channel_model(np.ascontiguousarray(meas.eta1, dtype=float), np.ascontiguousarray(self.x[:, :, 1]),
                      np.ascontiguousarray(thrust, dtype=float), self._M, p.mass, p.J_inv, p.Xi, self._damping,
                      p.g, zeta, accel)
        if not self.initialized:
            self.x[:, :, 0] = y
            self.initialized = True
            return self.x[:, :, 2], zeta
        x = self.x
        phase, slope = self._reacquiring.step(y, dt) if self._reacquiring.active else ("", None)
        if phase == "anchor":
            x[:, :, 0] = y
            return x[:, :, 2], zeta
        periods = min(max(int(round(dt / self.dt)), 1), MAX_STEP_PERIODS)
        self.K, self.weights = self._gains[periods - 1], self._weights[periods - 1]
        _predict_correct(x, y, accel, self.K, dt)
        if phase:  # inside the window: delta held
            x[:, :, 2] = self._held_delta
        if phase == "done":
            x[:, :, 0] = y
            if slope is not None:
                x[:, :, 1] = slope
        return x[:, :, 2], zeta

    def reacquire(self, samples: int) -> None:
        """After a gap in the poses: the filter starts again from the measurements, delta held over the window
        (qfc.observers.reacquire)."""
        if self.initialized:
            self._reacquiring.start(samples)
            self._held_delta = self.x[:, :, 2].copy()

    def step(self, meas: Measurement, thrust: np.ndarray, dt: float) -> FaultEstimate:
        """``thrust``: (N, 4) thrusts the rotors were expected to deliver over the last step (no fault)."""
        if self.initialized and not self._reacquiring.active:
            return self._step_compiled(meas, thrust, dt)
        delta, zeta = self._filter(meas, thrust, dt)
        change = delta - self.baseline
        usable = thrust > self.min_thrust
        best, stat, gammas = self._best_hypothesis(zeta, np.where(usable, thrust, 0.0), change)
        if self.first_t is None:
            self.first_t = meas.t
        active = (meas.position[:, 2] >= self.min_height) & (
            meas.t - self.first_t >= self.start_time)
        calm = self._calm
        _track_hypotheses(active, best, stat, gammas, usable, MEMBERS, self.threshold, self.min_loe,
                          self.persistence, self.release, self._delay + self._window, self._was_active,
                          self._filled, self._sum, self._in_window, self.current, self._pending, self._count,
                          self._quiet, self.suspected, self.loe, calm)
        self._remember(delta, calm)
        return FaultEstimate(delta.copy(), change, self.loe.copy(), stat.copy(), self.suspected.copy())

    def _step_compiled(self, meas: Measurement, thrust: np.ndarray, dt: float) -> FaultEstimate:
        """:meth:`step` in one compiled call (:func:`_estimate`) where the filter runs on its own (initialized, no
        re-acquisition window): the same steps, the same numbers."""
        if self.first_t is None:
            self.first_t = meas.t
        periods = min(max(int(round(dt / self.dt)), 1), MAX_STEP_PERIODS)
        self.K, self.weights = self._gains[periods - 1], self._weights[periods - 1]
        p, n = self.p, self.n
        delta, change = np.empty((n, 4)), np.empty((n, 4))
        _estimate(np.ascontiguousarray(meas.position, dtype=float), np.ascontiguousarray(meas.eta1, dtype=float),
                  np.ascontiguousarray(thrust, dtype=float), meas.t - self.first_t >= self.start_time, dt, self._M,
                  p.mass, p.J_inv, p.Xi, self._damping, p.g, self.K, self.weights, self.pair_margin, PAIRS, MEMBERS,
                  self.threshold, self.min_loe, self.persistence, self.release, self._delay, self._window,
                  self.min_thrust, self.min_height, self.x, self._zeta, self._accel, self.baseline, self._best,
                  self._stat, self._gammas, self._was_active, self._filled, self._sum, self._in_window, self.current,
                  self._pending, self._count, self._quiet, self.suspected, self.loe, self._calm, self._history,
                  self._head, delta, change)
        return FaultEstimate(delta, change, self.loe.copy(), self._stat.copy(), self.suspected.copy())

    def _forget(self, rows: np.ndarray) -> None:
        """The vehicles ``rows`` (bool (N,)) start their baseline's history again."""
        self._filled[rows] = 0
        self._sum[rows] = 0.0
        self._in_window[rows] = 0

    def _remember(self, delta: np.ndarray, calm: np.ndarray) -> None:
        """Append delta of the calm vehicles to their history and update their baselines (:func:`_remember`)."""
        _remember(np.ascontiguousarray(delta, dtype=float), np.ascontiguousarray(calm, dtype=np.bool_),
                  self._history, self._head, self._filled, self._sum, self._in_window, self.baseline,
                  self._delay, self._window)

    def _best_hypothesis(self, zeta: np.ndarray, thrust: np.ndarray,
                         change: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Index into HYPOTHESES and statistic (N,) of the best admissible hypothesis, and every hypothesis's
        gamma (N, H, 4), clipped to [0, 1] (:func:`_fit_hypotheses`); ``thrust`` (N, 4) is 0 where too small to
        tell."""
        best, stat, gammas = self._best, self._stat, self._gammas
        _fit_hypotheses(zeta, self._M, np.ascontiguousarray(thrust, dtype=float),
                        np.ascontiguousarray(change, dtype=float), self.weights, self.pair_margin, PAIRS,
                        best, stat, gammas)
        return best, stat, gammas


# ---------------------------------------------------------------------------------------------- step kernels
# Written over the leading vehicle axis and compiled (qfc.jit); the class above holds the state.

PAIRS = np.array([h for h in HYPOTHESES if len(h) == 2], dtype=np.int64)  # (6, 2), after the 4 singles


@kernel
def _predict_correct(x, y, accel, K, dt):  # pragma: no cover - compiled
    """One steady-state Kalman step of the (q, q', delta) filter per channel, in place on ``x`` (N, 4, 3):
    q'' = ``accel`` + delta, with ``accel`` the model acceleration (36b) of the expected thrusts
    (qfc.diagnosers.reduced_ftsmo.channel_model), predicted over dt with delta held, then corrected by the
    gains K (4, 3) on the innovation y - q."""
    for v in range(x.shape[0]):
        for c in range(4):
            rate = x[v, c, 1]
            a = accel[v, c] + x[v, c, 2]
            q = x[v, c, 0] + dt * rate + 0.5 * dt * dt * a
            innovation = y[v, c] - q
            x[v, c, 0] = q + K[c, 0] * innovation
            x[v, c, 1] = rate + dt * a + K[c, 1] * innovation
            x[v, c, 2] += K[c, 2] * innovation


@kernel
def _fit_hypotheses(zeta, M, thrust, change, W, pair_margin, pairs, best, stat, gammas):  # pragma: no cover
    """The GLR of every hypothesis (module docstring, 3.) per vehicle, into ``best`` (N,), ``stat`` (N,) and
    ``gammas`` (N, H, 4).

    With the signature S = zeta M diag(T) (delta = -S gamma), b = S^T W (-change) and G = S^T W S: a single rotor
    i has gamma = b_i / G_ii and statistic gamma b_i; a pair (i, j) solves the 2x2 system G_HH gamma = b_H and
    scores gamma . b_H - pair_margin; a hypothesis is admissible only with every gamma > 0. The best is the
    first of the highest statistic (0 with statistic 0 where none is admissible)."""
    n_singles = 4
    S = np.empty((4, 4))  # per-vehicle scratch, allocated once per call (not once per vehicle)
    b = np.empty(4)
    G = np.empty((4, 4))
    for v in range(zeta.shape[0]):
        for c in range(4):
            for i in range(4):
                S[c, i] = zeta[v, c] * M[c, i] * thrust[v, i]
        for i in range(4):
            b[i] = 0.0
            for j in range(4):
                G[i, j] = 0.0
        for c in range(4):
            for i in range(4):
                b[i] -= W[c] * S[c, i] * change[v, c]
                for j in range(4):
                    G[i, j] += S[c, i] * (W[c] * S[c, j])
        top, top_h = -np.inf, 0
        for h in range(gammas.shape[1]):
            for i in range(4):
                gammas[v, h, i] = 0.0
        for i in range(n_singles):
            g = b[i] / G[i, i] if G[i, i] > 0 else 0.0
            gammas[v, i, i] = min(max(g, 0.0), 1.0)
            score = g * b[i] if g > 0 else -np.inf
            if score > top:
                top, top_h = score, i
        for k in range(pairs.shape[0]):
            h = n_singles + k
            i, j = pairs[k, 0], pairs[k, 1]
            a, c, d = G[i, i], G[i, j], G[j, j]
            det = a * d - c * c
            if not abs(det) > 1e-12 * max(a * d, 1e-300):
                det = np.inf
            gi = (d * b[i] - c * b[j]) / det
            gj = (a * b[j] - c * b[i]) / det
            gammas[v, h, i] = min(max(gi, 0.0), 1.0)
            gammas[v, h, j] = min(max(gj, 0.0), 1.0)
            score = gi * b[i] + gj * b[j] - pair_margin if (gi > 0 and gj > 0) else -np.inf
            if score > top:
                top, top_h = score, h
        best[v] = top_h
        stat[v] = top if np.isfinite(top) else 0.0


@kernel
def _track_hypotheses(active, best, stat, gammas, usable, members, threshold, min_loe, persistence, release, size,
                      was_active, filled, window_sum, in_window, current, pending, count, quiet, suspected, loe,
                      calm):  # pragma: no cover - compiled
    """The suspicion's state machine per vehicle (module docstring, 3.), in place; ``calm`` (N,) receives which
    vehicles' delta joins the baseline (neither raised nor alarming).

    A vehicle that becomes ``active`` (after start_time, lifting off) learns its baseline again from airborne
    samples and is armed once the baseline's history (``size`` samples) is full: a baseline taken on the floor
    holds the floor's reaction, and a suspicion raised on it froze that baseline for the rest of the flight.
    An alarm is an armed vehicle whose best statistic passes ``threshold`` with an identified LOE of at least
    ``min_loe``. A hypothesis other than the raised one must win ``persistence`` samples in a row to be raised
    (it replaces the raised one: a second rotor failing makes a pair win); the raised one is dropped after
    ``release`` samples without an alarm, and at once when the vehicle is not armed. The LOE of the raised
    hypothesis is its newest fit; a rotor whose thrust is too small to tell (not ``usable``) holds its last
    value."""
    for v in range(best.shape[0]):
        if active[v] and not was_active[v]:
            filled[v] = 0
            in_window[v] = 0
            for c in range(4):
                window_sum[v, c] = 0.0
        was_active[v] = active[v]
        armed = active[v] and filled[v] >= size
        h = best[v]
        top_loe = 0.0
        for i in range(4):
            top_loe = max(top_loe, gammas[v, h, i])
        alarm = armed and stat[v] > threshold and top_loe >= min_loe
        candidate = alarm and h != current[v]
        count[v] = count[v] + 1 if (candidate and h == pending[v]) else (1 if candidate else 0)
        pending[v] = h if candidate else -1
        if candidate and count[v] >= persistence:
            current[v] = h
        quiet[v] = quiet[v] + 1 if (not alarm and current[v] >= 0) else 0
        if quiet[v] >= release or not armed:
            current[v] = -1
        raised = current[v] >= 0
        for i in range(4):
            suspected[v, i] = raised and members[current[v], i]
            if not suspected[v, i]:
                loe[v, i] = 0.0
            elif usable[v, i]:
                loe[v, i] = gammas[v, current[v], i]
        calm[v] = not raised and not alarm


@kernel
def _remember(delta, calm, history, head, filled, window_sum, in_window, baseline, delay,
              window):  # pragma: no cover - compiled
    """Append delta of the calm vehicles to their ring buffer ``history`` (N, delay + window, 4) and update their
    baselines: the mean of the oldest ``window`` remembered samples (of the oldest max(1, k - delay) while
    k < delay + window have been remembered), kept as a running sum ``window_sum`` over ``in_window`` samples
    (the window moves by one sample per call at most)."""
    size = delay + window
    for v in range(delta.shape[0]):
        if not calm[v]:
            continue
        k, f = head[v], filled[v]
        if f == size:  # full: the oldest sample (overwritten now) leaves the window, the one `window` after it enters
            for c in range(4):
                window_sum[v, c] += history[v, (k + window) % size, c] - history[v, k, c]
        for c in range(4):
            history[v, k, c] = delta[v, c]
        if f == size:
            in_window[v] = window
        else:  # filling: the window grows by the sample at offset m_old from the oldest when m grows
            m_old = min(max(1, f - delay), window) if f > 0 else 0
            m_new = min(max(1, f + 1 - delay), window)
            if m_new > m_old:
                oldest = (k - f) % size
                for c in range(4):
                    window_sum[v, c] += history[v, (oldest + m_old) % size, c]
            in_window[v] = m_new
        head[v] = (k + 1) % size
        filled[v] = min(f + 1, size)
        for c in range(4):
            baseline[v, c] = window_sum[v, c] / in_window[v]


@kernel
def _estimate(position, eta1, thrust, started, dt, M, mass, J_inv, Xi, damping, g, K, weights, pair_margin, pairs,
              members, threshold, min_loe, persistence, release, delay, window, min_thrust, min_height, x, zeta,
              accel, baseline, best, stat, gammas, was_active, filled, window_sum, in_window, current, pending, count,
              quiet, suspected, loe, calm, history, head, delta, change):  # pragma: no cover - compiled
    """One step of the estimator (:meth:`AbruptChangeEstimator.step`) once its filter runs on its own: the model
    acceleration (qfc.diagnosers.reduced_ftsmo.channel_model), the Kalman step (:func:`_predict_correct`), the
    change of delta from its baseline, the hypotheses' fit (:func:`_fit_hypotheses`), the suspicion's state
    machine (:func:`_track_hypotheses`) and the baseline's history (:func:`_remember`); this step's delta and
    change into ``delta``, ``change`` (N, 4)."""
    n = eta1.shape[0]
    rate = np.empty((n, 4))
    y = np.empty((n, 4))
    for v in range(n):
        y[v, 0] = position[v, 2]
        for c in range(4):
            rate[v, c] = x[v, c, 1]
            if c > 0:
                y[v, c] = eta1[v, c - 1]
    channel_model(eta1, rate, thrust, M, mass, J_inv, Xi, damping, g, zeta, accel)
    _predict_correct(x, y, accel, K, dt)
    usable = np.empty((n, 4), dtype=np.bool_)
    usable_thrust = np.empty((n, 4))
    active = np.empty(n, dtype=np.bool_)
    for v in range(n):
        for c in range(4):
            delta[v, c] = x[v, c, 2]
            change[v, c] = delta[v, c] - baseline[v, c]
            usable[v, c] = thrust[v, c] > min_thrust
            usable_thrust[v, c] = thrust[v, c] if usable[v, c] else 0.0
        active[v] = position[v, 2] >= min_height and started
    _fit_hypotheses(zeta, M, usable_thrust, change, weights, pair_margin, pairs, best, stat, gammas)
    _track_hypotheses(active, best, stat, gammas, usable, members, threshold, min_loe, persistence, release,
                      delay + window, was_active, filled, window_sum, in_window, current, pending, count, quiet,
                      suspected, loe, calm)
    _remember(delta, calm, history, head, filled, window_sum, in_window, baseline, delay, window)
