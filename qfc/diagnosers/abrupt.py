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
from qfc.messages import FaultEstimate, Measurement
from qfc.model import QBall2Params, mixer_matrix, w_eta
from qfc.observers.reacquire import SlopeWindow
from qfc.registry import register

HYPOTHESES: tuple[tuple[int, ...], ...] = tuple((i,) for i in range(4)) + tuple(combinations(range(4), 2))
MEMBERS = np.array([[i in h for i in range(4)] for h in HYPOTHESES])  # (H, 4) bool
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
                 measurement_sigma=(3e-4, 1.75e-3, 1.75e-3, 1.75e-3), jerk_sigma=(3.0, 45.0, 45.0, 3.0),
                 disturbance_sigma=(0.05, 0.3, 0.3, 0.05), baseline_delay: float = 0.1,
                 baseline_window: float = 0.2, threshold: float = 30.0,
                 pair_margin: float = 30.0, persistence: int = 4, release: int = 50, min_loe: float = 0.08,
                 min_thrust: float = 0.3, start_time: float = 5.0, min_height: float = 0.1):
        self.p = params
        self.n = n_vehicles
        self.dt = dt
        self.K, var = kalman_gains(dt, np.asarray(measurement_sigma, float), np.asarray(jerk_sigma, float))
        self.weights = 1.0 / (var + np.asarray(disturbance_sigma, float) ** 2)  # (4,) W of the GLR
        self._delay = max(1, int(round(baseline_delay / dt)))
        self._window = max(1, int(round(baseline_window / dt)))
        self._history = np.zeros((n_vehicles, self._delay + self._window, 4))  # ring buffer of calm delta
        self._filled = np.zeros(n_vehicles, dtype=np.int64)
        self._head = np.zeros(n_vehicles, dtype=np.int64)  # next slot to write, per vehicle
        self._was_active = np.zeros(n_vehicles, dtype=bool)  # after start_time and above min_height last step
        self.first_t: float | None = None  # sim time of the first pose seen: start_time counts from it
        self._sum = np.zeros((n_vehicles, 4))  # sum of the samples in the baseline's window
        self._count = np.zeros(n_vehicles, dtype=np.int64)  # samples in the baseline's window
        self.threshold, self.pair_margin = threshold, pair_margin
        self.persistence, self.release = persistence, release
        self.min_loe, self.min_thrust, self.start_time, self.min_height = min_loe, min_thrust, start_time, min_height
        self._M = mixer_matrix(params)
        self._MT = self._M.T
        self._damping = np.concatenate([[params.az], params.Lambda_eta])
        self.x = np.zeros((n_vehicles, 4, 3))  # (q, q', delta) per channel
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
            measurement_sigma=s.vector("measurement_sigma", 4, (3e-4, 1.75e-3, 1.75e-3, 1.75e-3), lo=1e-9),
            jerk_sigma=s.vector("jerk_sigma", 4, (3.0, 45.0, 45.0, 3.0), lo=1e-6),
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
        """One Kalman step; returns delta (N, 4) and zeta(chi1) (N, 4)."""
        p = self.p
        y = np.empty((self.n, 4))
        y[:, 0] = meas.position[:, 2]
        y[:, 1:] = meas.eta1
        zeta = np.empty((self.n, 4))
        zeta[:, 0] = np.cos(meas.eta1[:, 0]) * np.cos(meas.eta1[:, 1]) / p.mass
        zeta[:, 1:] = p.J_inv
        if not self.initialized:
            self.x[:, :, 0] = y
            self.initialized = True
            return self.x[:, :, 2], zeta
        x = self.x
        phase, slope = self._reacquiring.step(y, dt) if self._reacquiring.active else ("", None)
        if phase == "anchor":
            x[:, :, 0] = y
            return x[:, :, 2], zeta
        rate = x[:, :, 1]
        accel = zeta * (thrust @ self._MT)  # (36b) with the expected thrusts
        accel[:, 0] -= p.g
        accel[:, 1:] += p.Xi * w_eta(rate[:, 1:])
        accel -= self._damping * rate
        accel += x[:, :, 2]
        q = x[:, :, 0] + dt * rate + 0.5 * dt * dt * accel
        v = rate + dt * accel
        innovation = y - q
        x[:, :, 0] = q + self.K[:, 0] * innovation
        x[:, :, 1] = v + self.K[:, 1] * innovation
        x[:, :, 2] += self.K[:, 2] * innovation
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
        delta, zeta = self._filter(meas, thrust, dt)
        change = delta - self.baseline
        # Fault signatures per unit gamma: column i = zeta M e_i T_i (delta = -S gamma).
        usable = thrust > self.min_thrust
        S = zeta[:, :, None] * self._M[None, :, :] * np.where(usable, thrust, 0.0)[:, None, :]
        best, stat, gammas = self._best_hypothesis(S, change)
        rows = np.arange(self.n)
        if self.first_t is None:
            self.first_t = meas.t
        active = (meas.t - self.first_t >= self.start_time) & (meas.position[:, 2] >= self.min_height)
        # A vehicle that becomes active (after start_time, lifting off) learns its baseline again from airborne
        # samples and is armed once the baseline's history is full: a baseline taken on the floor holds the
        # floor's reaction, and a suspicion raised on it froze that baseline for the rest of the flight.
        self._forget(active & ~self._was_active)
        self._was_active = active
        armed = active & (self._filled >= self._delay + self._window)
        alarm = armed & (stat > self.threshold) & (gammas[rows, best].max(axis=1) >= self.min_loe)
        # A hypothesis other than the raised one must win `persistence` samples in a row to be raised (it
        # replaces the raised one: a second rotor failing makes a pair win); the raised one is dropped after
        # `release` samples without an alarm.
        candidate = alarm & (best != self.current)
        self._count = np.where(candidate & (best == self._pending), self._count + 1, candidate.astype(np.int64))
        self._pending = np.where(candidate, best, -1)
        switch = candidate & (self._count >= self.persistence)
        self.current = np.where(switch, best, self.current)
        self._quiet = np.where(~alarm & (self.current >= 0), self._quiet + 1, 0)
        self.current = np.where((self._quiet >= self.release) | ~armed, -1, self.current)
        raised = self.current >= 0
        self.suspected = np.where(raised[:, None], MEMBERS[np.maximum(self.current, 0)], False)
        # gamma of the raised hypothesis from the newest fit; a rotor whose thrust is too small to tell
        # holds its last value.
        fit = gammas[rows, np.maximum(self.current, 0)]
        self.loe = np.where(self.suspected, np.where(usable, fit, self.loe), 0.0)
        self._remember(delta, ~raised & ~alarm)
        return FaultEstimate(delta.copy(), change, self.loe.copy(), stat, self.suspected.copy())

    def _forget(self, rows: np.ndarray) -> None:
        """The vehicles ``rows`` (bool (N,)) start their baseline's history again."""
        self._filled[rows] = 0
        self._sum[rows] = 0.0
        self._count[rows] = 0

    def _remember(self, delta: np.ndarray, calm: np.ndarray) -> None:
        """Append delta of the calm vehicles to their history and update their baselines: the mean of the
        oldest ``window`` remembered samples (of the oldest max(1, k - delay) while k < delay + window have
        been remembered), kept as a running sum (the window moves by one sample per call at most)."""
        rows = np.flatnonzero(calm)
        if rows.size == 0:
            return
        size, window, delay = self._delay + self._window, self._window, self._delay
        head, filled = self._head[rows], self._filled[rows]
        full = filled == size
        f_rows, f_head = rows[full], head[full]
        # Full: the oldest sample (overwritten now) leaves the window, the one `window` after it enters.
        self._sum[f_rows] += self._history[f_rows, (f_head + window) % size] - self._history[f_rows, f_head]
        self._history[rows, head] = delta[rows]
        # Filling: the window grows by the sample at offset m_old from the oldest when m grows.
        g = ~full
        g_rows, g_filled = rows[g], filled[g]
        m_old = np.where(g_filled > 0, np.minimum(np.maximum(1, g_filled - delay), window), 0)
        m_new = np.minimum(np.maximum(1, g_filled + 1 - delay), window)
        grows = m_new > m_old
        oldest = (head[g] - g_filled) % size
        add_rows = g_rows[grows]
        self._sum[add_rows] += self._history[add_rows, (oldest[grows] + m_old[grows]) % size]
        self._count[g_rows] = m_new
        self._count[f_rows] = window
        self._head[rows] = (head + 1) % size
        self._filled[rows] = np.minimum(filled + 1, size)
        self.baseline[rows] = self._sum[rows] / self._count[rows, None]

    def _best_hypothesis(self, S: np.ndarray, change: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Index into HYPOTHESES and statistic (N,) of the best admissible hypothesis, and every hypothesis's
        gamma (N, H, 4), clipped to [0, 1]."""
        n = self.n
        W = self.weights
        WS = W[None, :, None] * S  # (N, 4 channels, 4 rotors)
        b = -np.einsum("nci,nc->ni", WS, change)  # S^T W (-change)
        G = np.einsum("nci,ncj->nij", S, WS)  # S^T W S
        stats = np.full((n, len(HYPOTHESES)), -np.inf)
        gammas = np.zeros((n, len(HYPOTHESES), 4))
        for h, members in enumerate(HYPOTHESES):
            if len(members) == 1:
                i = members[0]
                g = b[:, i] / np.where(G[:, i, i] > 0, G[:, i, i], np.inf)
                ok = g > 0
                stats[:, h] = np.where(ok, g * b[:, i], -np.inf)
                gammas[:, h, i] = np.minimum(np.maximum(g, 0.0), 1.0)
            else:
                i, j = members
                a, c, d = G[:, i, i], G[:, i, j], G[:, j, j]
                det = a * d - c * c
                safe = np.where(np.abs(det) > 1e-12 * np.maximum(a * d, 1e-300), det, np.inf)
                gi = (d * b[:, i] - c * b[:, j]) / safe
                gj = (a * b[:, j] - c * b[:, i]) / safe
                ok = (gi > 0) & (gj > 0)
                stats[:, h] = np.where(ok, gi * b[:, i] + gj * b[:, j] - self.pair_margin, -np.inf)
                gammas[:, h, i] = np.minimum(np.maximum(gi, 0.0), 1.0)
                gammas[:, h, j] = np.minimum(np.maximum(gj, 0.0), 1.0)
        best = np.argmax(stats, axis=1)
        stat = stats[np.arange(n), best]
        return best, np.where(np.isfinite(stat), stat, 0.0), gammas
