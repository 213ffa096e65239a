"""The fault-tolerance supervisor: turns diagnosis into fault accommodation (Ch. 4), rotor-failure control
(Ch. 5) and emergency landing, and owns the flight mode (qfc.supervisor.modes).

Every tick, per vehicle, between the diagnoser and the controllers (:meth:`Supervisor.decide`):

1. What to compensate. The loss of effectiveness gamma_i to accommodate comes from
   - the fast abrupt-change estimator (qfc.diagnosers.abrupt), where it suspects rotor i: the first reaction,
     some 50-80 ms after an onset that would tip the vehicle before the Ch. 3 diagnoser answers;
   - otherwise the Ch. 3 diagnoser's identification (45), where its alarm A_i is up (small faults the fast
     estimator does not see; and ``loe_source = "identification"``, the thesis's FAC, uses only this).
   A rotor newly accommodated on the fast estimate follows every rise of its target at ``loe_rate`` per second
   for ``attack_time`` (the fast estimate converges from below); otherwise (a rise of (45), or of the fast
   estimate after attack_time) gamma follows the target through a first-order lag (``loe_time_constant``),
   still rate-limited. With ``attack_transfer = "follow"`` (the default companion's) the observer's disturbance
   estimates follow the fast estimator's filter every tick for the same ``attack_time``, through a running
   average since the raise of ``follow_time_constant`` (:meth:`Supervisor.disturbance_shift`,
   docs/tuning/sweep.md).
2. Rotor failure. A rotor whose target reaches ``failure_loe`` is given up (mode rotor_failure): Algorithm 3
   on (11b)'s moments (qfc.controllers.rotor_failure.algorithm3), the three-rotor allocation (qfc.allocation),
   (66)-(67) with the measured psi (the reference's ``yaw_free``), and the observer fed with the thrusts the
   rotors deliver (63), Remark 2 (the loop does this for every accommodated gamma). Given up until the Ch. 3
   diagnoser, having raised the alarm for that rotor, has had it down ``release_time`` s (the allocation keeps
   commanding the failed rotor a small thrust so that a rotor that comes back shows); a failure that the Ch. 3
   diagnoser never confirmed stays given up.
3. Emergency landing (qfc.supervisor.landing), started by a GCS's MAV_CMD_NAV_LAND (:meth:`request_land`), by
   a rotor failure when ``land_on_failure`` (Case 3), or by the constraint monitors (:meth:`monitor`): the
   margins of (69) for the failed rotor and of (71) (qfc.controllers.rotor_failure.constraint_margins), each
   averaged over ``margin_window`` s; one below minus its tolerance for ``violation_hold`` s starts the landing.
   Touchdown (the estimated height within ``touchdown_height`` of the floor, descending slower than
   ``touchdown_speed``, the descent reference nearly done) ends in mode landed, the thrusts ramped to zero.

Hand-overs between allocations (four rotors <-> three) are slew-limited: for ``handover_time`` after the
switch every thrust command moves at most ``handover_rate`` N/s (300 N/s: 0.6 N a tick, twice what a 15 rad/s
rotor does after a full step; a cross-fade with the four-rotor allocation, tried first, kept commanding the
failed rotor's partner for 40 ms and doubled the pitch kick). The accommodated gamma moves continuously
(above); the spin-down after touchdown is a linear ramp.
Every transition has a reason (rotor, source, numbers) in ``reasons`` and in ``events``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from qfc.config import Section
from qfc.controllers.rotor_failure import algorithm3, margins_into, rate_bounds
from qfc.diagnosers.abrupt import DEFAULT_JERK_SIGMA, DEFAULT_MEASUREMENT_SIGMA, kalman_gains
from qfc.diagnosers.reduced_ftsmo import zeta_diagonal
from qfc.jit import kernel
from qfc.messages import (
    AttitudeReference,
    Diagnosis,
    FaultEstimate,
    Measurement,
    Reference,
    RotorThrusts,
    StateEstimate,
    SupervisorDecision,
    Wrench,
)
from qfc.model import QBall2Params, g_xi, mixer_matrix
from qfc.registry import register
from qfc.supervisor.landing import LandingSettings, SpiralLanding
from qfc.supervisor.modes import ACCOMMODATING, EMERGENCY_LANDING, LANDED, MODES, NOMINAL, ROTOR_FAILURE

LOE_SOURCES = ("fast", "identification")
ATTACK_TRANSFERS = ("follow", "edge")


@dataclass(frozen=True)
class SupervisorSettings:
    accommodation: bool = True  # FAC (52) on partial losses
    rotor_failure: bool = True  # Ch. 5 control of a failed rotor
    loe_source: str = "fast"  # "fast": abrupt-change estimator first, else (45); "identification": (45) only
    failure_loe: float = 0.75  # gamma at which a rotor is given up
    loe_time_constant: float = 0.1  # s, first-order lag of the accommodated gamma once it is accommodated
    loe_rate: float = 50.0  # 1/s, its largest rate of change
    attack_time: float = 0.15  # s after the onset during which gamma follows every rise of its target at once
    attack_transfer: str = "edge"  # observer's disturbance in attack_time: "edge": set once, at the raise;
    # "follow": set every tick from the fast filter (docs/tuning/sweep.md; the default companion's)
    follow_time_constant: float = 0.0  # s, "follow": time constant of the running average of the fast filter's
    # values since the raise (0: each tick's value as it is)
    release_time: float = 1.0  # s the Ch. 3 alarm must stay down before a given-up rotor is taken back
    handover_time: float = 0.1  # s after a rotor is given up or taken back during which ...
    handover_rate: float = 300.0  # N/s ... every thrust command moves at most this fast
    auto_land: bool = True  # land when a constraint (69), (71) stays violated
    land_on_failure: bool = False  # land as soon as a rotor fails (Case 3)
    margin_window: float = 0.2  # s, time constant of the margins' average
    tolerance_69: float = 0.5  # rad/s^2: (69) counts as violated below minus this
    tolerance_71: float = 0.0  # rad/s
    violation_hold: float = 0.3  # s
    ground_height: float = 0.1  # m above the floor below which no fault is acted on

    @classmethod
    def from_config(cls, s: Section) -> SupervisorSettings:
        d = cls()
        return cls(
            s.boolean("accommodation", d.accommodation),
            s.boolean("rotor_failure", d.rotor_failure),
            s.string("loe_source", d.loe_source, choices=LOE_SOURCES),
            s.number("failure_loe", d.failure_loe, lo=0.1, hi=1.0),
            s.number("loe_time_constant", d.loe_time_constant, lo=0.0),
            s.number("loe_rate", d.loe_rate, lo=0.0, lo_open=True),
            s.number("attack_time", d.attack_time, lo=0.0),
            s.string("attack_transfer", d.attack_transfer, choices=ATTACK_TRANSFERS),
            s.number("follow_time_constant", d.follow_time_constant, lo=0.0),
            s.number("release_time", d.release_time, lo=0.0),
            s.number("handover_time", d.handover_time, lo=0.0),
            s.number("handover_rate", d.handover_rate, lo=0.0, lo_open=True),
            s.boolean("auto_land", d.auto_land),
            s.boolean("land_on_failure", d.land_on_failure),
            s.number("margin_window", d.margin_window, lo=0.0),
            s.number("tolerance_69", d.tolerance_69, lo=0.0),
            s.number("tolerance_71", d.tolerance_71, lo=0.0),
            s.number("violation_hold", d.violation_hold, lo=0.0),
            s.number("ground_height", d.ground_height, lo=0.0),
        )


@register("supervisor", "fault_tolerant")
class Supervisor:
    def __init__(self, params: QBall2Params, n_vehicles: int, dt: float, settings: SupervisorSettings,
                 landing: LandingSettings, trajectory_centre: np.ndarray | None = None):
        self.p = params
        self.n = n_vehicles
        self.dt = dt
        self.s = settings
        self.landing = SpiralLanding(landing, n_vehicles)
        self.trajectory_centre = np.zeros(2) if trajectory_centre is None else trajectory_centre
        self.modes = np.full(n_vehicles, NOMINAL)
        self.since = np.zeros(n_vehicles)
        self.reasons = ["no fault acted on"] * n_vehicles
        self.events: list[tuple[float, int, str, str]] = []  # (t, vehicle, mode, reason) of every transition
        self.loe = np.zeros((n_vehicles, 4))  # accommodated gamma
        self._attack_since = np.full((n_vehicles, 4), np.inf)  # when each rotor's accommodation began
        self._attacking = np.zeros((n_vehicles, 4), dtype=bool)  # in its attack_time on the fast estimate now
        self._fast_seen = np.zeros((n_vehicles, 4), dtype=bool)  # the fast estimate has led this accommodation
        self.failed = np.zeros(n_vehicles, dtype=int)
        self._quiet = np.zeros(n_vehicles)  # s the failed rotor's alarm has been down
        self._confirmed = np.zeros(n_vehicles, dtype=bool)  # the Ch. 3 diagnoser has raised the failed rotor's alarm
        self.margins = np.full((n_vehicles, 3), np.nan)  # averaged (69), (71) margins
        self._violated = np.zeros(n_vehicles)  # s a constraint has been violated
        self._bad69 = np.zeros(n_vehicles, dtype=np.bool_)  # this tick's (69), (71) violations
        self._bad71 = np.zeros(n_vehicles, dtype=np.bool_)
        self._rate_bounds = rate_bounds(params)
        self.touchdown = np.full(n_vehicles, np.nan)  # t of touchdown
        self.switched = np.zeros(n_vehicles, dtype=bool)  # a rotor was given up or taken back this tick
        # Hand-over slew limit: since when, and the thrusts of the last tick.
        self._handover_start = np.full(n_vehicles, -np.inf)
        self._last_handover = -np.inf  # the latest of them
        self._any_touchdown = False  # a vehicle has touched down (its rotors spin down)
        self._idle = False  # the last decide() had nothing to do (_nothing_to_do)
        self._idle_reset = False  # _nothing_to_do has reset the per-tick state since the last full decide()
        # What an idle tick decides (every vehicle nominal, nothing failed or accommodated): read-only, shared by
        # the idle ticks' decisions (a copy per tick was a fifth of the idle tick's cost at N = 1).
        self._idle_modes = _read_only(np.full(n_vehicles, NOMINAL))
        self._idle_failed = _read_only(np.zeros(n_vehicles, dtype=int))
        self._idle_loe = _read_only(np.zeros((n_vehicles, 4)))
        self._no_switch = _read_only(np.zeros(n_vehicles, dtype=bool))
        self._shift_clear = True  # the bumpless transfer's memory is all zero (no loss, no suspicion)
        self._last_thrust = np.full((n_vehicles, 4), np.nan)
        self._shift_loe = np.zeros((n_vehicles, 4))  # gamma the observer's model had at the last transfer
        self._shift_suspected = np.zeros((n_vehicles, 4), dtype=bool)
        self._MT = mixer_matrix(params).T
        self._M = mixer_matrix(params)
        # The fast estimator's filter as seen by each rotor's expected thrust (F_c[T_i]: its delta estimate's
        # response, channel c, to an acceleration T_i), in error coordinates (q, q' errors, delta estimate).
        self._shadow_K = kalman_gains(dt, np.asarray(DEFAULT_MEASUREMENT_SIGMA), np.asarray(DEFAULT_JERK_SIGMA))[0]
        self._shadow = np.zeros((3, n_vehicles, 4, 4))
        # "follow" with follow_time_constant: running averages since the raise of the fast filter's delta and of
        # F_c[T_i]; _follow_started: the vehicle's averages hold this attack window's values.
        self._follow_delta = np.zeros((n_vehicles, 4))
        self._follow_shadow = np.zeros((n_vehicles, 4, 4))
        self._follow_started = np.zeros(n_vehicles, dtype=bool)
        self._lock = threading.Lock()
        self._land_requests: list[str] = []  # from other threads (the GCS view); read on the next tick
        self.last: SupervisorDecision | None = None

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> Supervisor:
        s.check_known({"type", *SupervisorSettings.__dataclass_fields__, "landing"})
        return cls(params, n, dt, SupervisorSettings.from_config(s), LandingSettings.from_config(s.sub("landing")))

    # ------------------------------------------------------------------ any thread
    def request_land(self, source: str) -> str | None:
        """Ask every vehicle to land (thread-safe); returns why it is refused, or None if accepted."""
        if np.all(self.modes >= EMERGENCY_LANDING):
            return "already " + MODES[int(self.modes.min())]
        with self._lock:
            self._land_requests.append(source)
        return None

    @property
    def _touched_down(self) -> np.ndarray:
        """(N,) bool: the vehicle has touched down (its rotors spin down)."""
        return ~np.isnan(self.touchdown)

    @property
    def mode(self) -> str:
        """Vehicle 0's mode name (telemetry, the GCS view)."""
        return MODES[int(self.modes[0])]

    @property
    def reason(self) -> str:
        return self.reasons[0]

    # ------------------------------------------------------------------ loop thread
    def decide(self, meas: Measurement, est: StateEstimate, diagnosis: Diagnosis, fast: FaultEstimate | None,
               ref: Reference, dt: float) -> SupervisorDecision:
        s, t = self.s, meas.t
        requests: list[str] = []
        if self._land_requests:  # filled by the GCS thread; taken under the lock (an empty list is read without)
            with self._lock:
                requests, self._land_requests = self._land_requests, []
        if (not requests and not diagnosis.alarms.any() and (fast is None or not fast.suspected.any())
                and not self.failed.any() and not self.loe.any() and not self.modes.any()):  # NOMINAL is 0
            return self._nothing_to_do(ref)
        self._idle = self._idle_reset = False
        failed_before = self.failed.copy()
        flying = self.modes < EMERGENCY_LANDING
        # 1. The gamma to accommodate.
        alarms = diagnosis.alarms
        target = np.where(alarms, diagnosis.loe_estimate, 0.0)
        source = np.where(alarms, 1, 0)  # 0 none, 1 identification (45), 2 fast estimate
        if fast is not None and s.loe_source == "fast":
            target = np.where(fast.suspected, fast.loe, target)
            source = np.where(fast.suspected, 2, source)
        if not s.accommodation:
            target = np.where(target >= s.failure_loe, target, 0.0)
        # On (or just above) the floor the floor's reaction upsets every residual: no fault is acted on there.
        airborne = est.xi1[:, 2] > self.landing.s.floor + s.ground_height
        target = np.where(airborne[:, None], target, 0.0)
        # 2. Rotor failure: a single rotor at failure_loe is given up; it is taken back when the Ch. 3 alarm
        # for it has been down release_time.
        gone = (target >= s.failure_loe) & s.rotor_failure
        new_failure = flying & (self.failed == 0) & (gone.sum(axis=1) == 1)
        for v in np.flatnonzero(new_failure):
            r = int(np.flatnonzero(gone[v])[0]) + 1
            self.failed[v] = r
            self._transition(v, ROTOR_FAILURE, t, f"rotor {r} given up: LOE {target[v, r - 1]:.2f} "
                                                  f"({_SOURCE[source[v, r - 1]]})")
            if s.land_on_failure:
                self._begin_landing(np.array([v]), t, meas, f"rotor {r} failed: landing at once")
        holding = (self.failed > 0) & flying
        failed_alarm = alarms[np.arange(self.n), np.maximum(self.failed, 1) - 1]
        self._confirmed |= holding & failed_alarm
        self._quiet = np.where(holding & self._confirmed & ~failed_alarm, self._quiet + dt, 0.0)
        back = holding & (self._quiet >= s.release_time) & ~gone.any(axis=1)
        for v in np.flatnonzero(back):
            r = int(self.failed[v])
            self.failed[v] = 0
            self._confirmed[v] = False
            self._transition(v, NOMINAL, t, f"rotor {r} back: alarm A{r} down {s.release_time:g} s")
        # While landing the fault picture is frozen (ground contact upsets every residual).
        target = np.where(flying[:, None], target, self.loe)
        given_up = np.flatnonzero(self.failed > 0)
        target[given_up] = 0.0  # with three rotors left, partial losses of the others are not compensated
        target[given_up, self.failed[given_up] - 1] = 1.0
        # The accommodated gamma follows its target through a first-order lag (the estimates are noisy, and every
        # move of gamma moves the observer's disturbance estimate with it), rate-limited; a given-up rotor jumps
        # to 1 (the hand-over's slew limit smooths the thrusts).
        step = target - self.loe
        # The fast estimate taking a rotor over for the first time in its accommodation opens the attack window,
        # also where the Ch. 3 diagnosis began it (a diagnoser that alarms before the fast estimator: its first
        # estimates lie low too, and followed through the lag a 50 % loss tipped the vehicle to 24 deg).
        fresh = ~self._fast_seen & (target > 0) & (source == 2)
        self._fast_seen |= fresh
        self._attack_since = np.where(fresh, t, np.where(target > 0, self._attack_since, np.inf))
        # The fast estimator's first estimates after an onset come from a filter that is still converging and lie
        # low: for attack_time the accommodated gamma follows every rise at once (rate-limited); falls, (45)'s
        # estimates (which can spike when an alarm rises: a FAC flight of fac_table8 was lost), and everything
        # after, through the lag.
        # A rotor with no fresh fast accommodation has no attack window (_attack_since inf: t - inf would pass
        # the test below for ever, and every rise of (45) would be followed at once).
        in_attack = np.isfinite(self._attack_since) & (t - self._attack_since < s.attack_time)
        attack = in_attack & (step > 0)
        self._attacking = in_attack & (source == 2) & (flying & airborne & (self.failed == 0))[:, None]
        if s.loe_time_constant > 0:
            step = np.where(attack, step, step * min(1.0, dt / s.loe_time_constant))
        step = np.clip(step, -s.loe_rate * dt, s.loe_rate * dt)
        self.loe = np.where(self.failed[:, None] > 0, target, self.loe + step)
        self.loe[self.loe < 1e-4] = 0.0
        self._fast_seen &= (self.loe > 0) | (target > 0)  # the accommodation has ended: the next one is new
        # 3. Landing requests, touchdown.
        if requests and np.any(flying):
            self._begin_landing(np.flatnonzero(flying), t, meas, f"landing commanded ({requests[-1]})")
        self._check_touchdown(t, est)
        # Mode of the vehicles still flying.
        accommodated_any = (self.loe > 0).any(axis=1)
        steady = (self.modes < EMERGENCY_LANDING) & (self.failed == 0)
        changing = steady & np.where(accommodated_any, self.modes == NOMINAL, self.modes == ACCOMMODATING)
        for v in np.flatnonzero(changing):  # only the vehicles whose mode changes (a loop over all was slow)
            accommodated = np.flatnonzero(self.loe[v] > 0)
            if accommodated.size and self.modes[v] == NOMINAL:
                i = int(np.argmax(self.loe[v] if target[v].max() <= 0 else target[v]))
                self._transition(v, ACCOMMODATING, t, f"rotor {i + 1} LOE {target[v, i]:.2f} "
                                                      f"({_SOURCE[source[v, i]]})")
            elif not accommodated.size and self.modes[v] == ACCOMMODATING:
                self._transition(v, NOMINAL, t, "no fault left to accommodate")
        reference = self.landing.reference(t, ref)
        free = self.failed > 0
        if np.any(free):
            if reference is ref:
                reference = Reference(ref.position, ref.velocity, ref.acceleration, ref.yaw.copy(),
                                      ref.yaw_rate.copy(), ref.yaw_acceleration.copy())
            reference.yaw[free] = meas.eta1[free, 2]
            reference.yaw_rate[free] = est.eta2[free, 2]
            reference.yaw_acceleration[free] = 0.0
            reference.yaw_free = free.copy()
        self.switched = self.failed != failed_before
        self.last = SupervisorDecision(self.modes.copy(), self.failed.copy(), self.loe.copy(), self.margins.copy(),
                                       reference)
        return self.last

    def _nothing_to_do(self, ref: Reference) -> SupervisorDecision:
        """:meth:`decide` when every vehicle flies nominal with nothing raised, nothing accommodated and no
        landing asked for (the common tick): what its steps leave, without them (the resets once, on the first
        idle tick after a full one: nothing else changes them)."""
        if not self._idle_reset:
            self._quiet[:] = 0.0
            self._attack_since[:] = np.inf
            self._attacking[:] = False
            self._fast_seen[:] = False
            self.switched = self._no_switch
            self._idle_reset = True
        self._idle = True
        self.last = SupervisorDecision(self._idle_modes, self._idle_failed, self._idle_loe, self.margins.copy(), ref)
        return self.last

    def disturbance_shift(self, meas: Measurement, est: StateEstimate, fast: FaultEstimate | None,
                          thrust: np.ndarray) -> np.ndarray | None:
        """Bumpless transfer for the observer, (N, 6) to add to (xi3_hat, eta3_hat), or None for nothing.

        The observer is fed the thrusts the rotors deliver with the accommodated losses, (1 - gamma) T (63),
        so what it had identified of a loss as a disturbance must leave its estimate when the loss enters the
        model: a rise of gamma by dgamma raises (xi3_hat, eta3_hat) by the wrench of dgamma T
        (g_xi sum(dgamma T)/m, J M(dgamma T)), and the sum of model and estimate stays continuous. Its sliding
        modes identify a step no faster than K3 (1.1 delta-bar): where the fast estimator raises or drops a
        suspicion, the estimate holds only part of the loss, and its z, phi, theta, psi channels are set to what
        the fast estimator leaves unexplained with the accommodated loss in the model (delta + zeta M (gamma T),
        no rate limit); where a rotor is given up or taken back, the thrusts have just jumped (the accommodation
        had boosted the failed rotor's command), which that filtered delta has not seen yet: there, the fast
        estimator's pre-onset baseline, the disturbance under the fault hypothesis. (Measured: with delta +
        zeta M (gamma T) at a rotor failure the pitch estimate jumped to 37 rad/s^2 and the vehicle pitched past
        80 deg; with the baseline at a partial loss, whose rate-limited gamma still moves after the edge, the
        peak error of a 50 % loss grew from 0.17-0.35 m to 1.5-2.1 m.)
        For ``attack_time`` after a fresh fast accommodation (``attack_transfer = "follow"``) the z, phi, theta,
        psi disturbances are set so every tick, not once at the raise: the raise's one sample of the filtered delta
        carries its noise and the selection of a statistic that has just crossed its threshold (on a 40 % loss of
        rotor 4, fac_sweep seed 4, it set the roll disturbance 6 rad/s^2 above the truth; the sliding modes bled it
        off at their K3 slope over 0.25 s while the attitude law compensated the phantom and rolled the vehicle
        17 deg the other way: 0.47 m). Followed every tick, the noise is not held. The delta of the fast filter
        lags the unexplained acceleration by its own dynamics (30-50 ms), while the accommodation raises the
        thrusts at once: delta + zeta M (gamma T) with the present T read the boost as a loss not yet
        accommodated (-5 to -6 rad/s^2 on roll; 0.30 m on 40 % rotor 4 seed 1). So the model's part passes
        through the same filter: delta + zeta M (gamma F[T]), F_c[T_i] the fast filter's delta estimate for an
        acceleration T_i on channel c (:func:`_shadow_step`, run every tick on the expected thrusts; the fast
        estimator's default gains, DEFAULT_MEASUREMENT_SIGMA / DEFAULT_JERK_SIGMA of qfc.diagnosers.abrupt: a
        config that changes the estimator's sigmas misaligns it, and so do periods other than the nominal one: the
        shadow steps once per tick with the nominal gains). With delta = F[d - zeta M (gamma_true T)] (38)
        this is F[d + zeta M ((gamma - gamma_true) T)]: the disturbance left with the accommodated gamma, as the
        fast filter sees it; gamma itself enters without the filter's lag. With ``follow_time_constant`` > 0,
        delta and F[T] are running averages since the raise (:meth:`_average_follow`): each tick's value swings
        3-4 rad/s^2 with the filter's noise, and the window's last one is held after it (rotor 3, 30 %, fac_sweep
        seed 5: +7 rad/s^2 held where the window's values averaged +2.5; 0.44 m).
        ``thrust``: the healthy-rotor expectation.
        """
        if self.s.attack_transfer == "follow":
            _shadow_step(np.ascontiguousarray(thrust, dtype=float), self._shadow_K, self.dt, self._shadow[0],
                         self._shadow[1], self._shadow[2])
        if self._idle and self._shift_clear:
            self._follow_started[:] = False
            return None  # nothing accommodated, suspected or switched, now or at the last transfer
        d_gamma = self.loe - self._shift_loe
        self._shift_loe = self.loe.copy()
        edges = switched = holding = np.zeros(self.n, dtype=bool)
        if fast is not None:
            # Also while landing: Case 3 gives the rotor up and starts the landing in the same tick (skipping the
            # transfer there pitched the vehicle past 40 deg in 0.6 s and lost it).
            switched = self.switched & (self.modes < LANDED)
            edges = (fast.suspected != self._shift_suspected).any(axis=1) & (self.modes < LANDED)
            self._shift_suspected[:] = fast.suspected
            if self.s.attack_transfer == "follow":
                holding = self._attacking.any(axis=1) & ~switched
                edges = edges & ~holding
                self._average_follow(fast, holding)
        self._shift_clear = not self._shift_loe.any() and not self._shift_suspected.any()
        if not d_gamma.any() and not edges.any() and not holding.any():
            return None
        wrench = (d_gamma * thrust) @ self._MT  # (sum f, tau) of the newly modelled loss
        shift = np.zeros((self.n, 6))
        shift[:, 0:3] = g_xi(meas.eta1) * (wrench[:, 0] / self.p.mass)[:, None]
        shift[:, 3:6] = self.p.J_inv * wrench[:, 1:4]
        # A suspicion raised or dropped: what the fast estimator leaves unexplained with the accommodated loss
        # in the model. A rotor given up or taken back: the thrusts have just jumped (accommodation, hand-over),
        # which the filtered unexplained acceleration has not seen yet; the pre-onset baseline instead.
        # In attack_time ("follow"), every tick: the fast filter's delta plus the accommodated loss passed through
        # that filter, delta + zeta M (gamma F[T]) (see above).
        for rows, residual in ((np.flatnonzero(edges & ~switched), None), (np.flatnonzero(switched), "baseline"),
                               (np.flatnonzero(holding), "follow")):
            if rows.size == 0:
                continue
            if residual is None:
                zeta = zeta_diagonal(self.p, meas.eta1[rows])
                value = fast.unexplained[rows] + zeta * ((self.loe[rows] * thrust[rows]) @ self._MT)
            elif residual == "follow":
                zeta = zeta_diagonal(self.p, meas.eta1[rows])
                if self.s.follow_time_constant > 0:
                    delta, response = self._follow_delta[rows], self._follow_shadow[rows]
                else:
                    delta, response = fast.unexplained[rows], self._shadow[2][rows]
                filtered = np.einsum("vci,ci,vi->vc", response, self._M, self.loe[rows])
                value = delta + zeta * filtered
            else:
                value = fast.unexplained[rows] - fast.change[rows]
            shift[rows, 2] = value[:, 0] - est.xi3[rows, 2]
            shift[rows, 3:6] = value[:, 1:] - est.eta3[rows]
        return shift

    def _average_follow(self, fast: FaultEstimate, holding: np.ndarray) -> None:
        """The running averages of "follow" (``follow_time_constant`` > 0): the fast filter's delta and F[T],
        each started at the raise from that tick's value and then averaged with weight dt / follow_time_constant.
        Both pass through the same average, so delta + zeta M (gamma avg(F[T])) stays the disturbance left with
        the accommodated gamma, avg(F[d + zeta M ((gamma - gamma_true) T)]) to first order in gamma - gamma_true:
        the filter's noise is averaged instead of one sample of it passing to the attitude law each tick and the
        window's last one being held (docs/tuning/sweep.md)."""
        if self.s.follow_time_constant <= 0:
            return
        start = holding & ~self._follow_started
        going = holding & self._follow_started
        if start.any():
            self._follow_delta[start] = fast.unexplained[start]
            self._follow_shadow[start] = self._shadow[2][start]
        if going.any():
            a = min(1.0, self.dt / self.s.follow_time_constant)
            self._follow_delta[going] += a * (fast.unexplained[going] - self._follow_delta[going])
            self._follow_shadow[going] += a * (self._shadow[2][going] - self._follow_shadow[going])
        self._follow_started = holding.copy()

    def constrain(self, torque: np.ndarray) -> np.ndarray:
        """Algorithm 3 for the vehicles with a failed rotor."""
        return algorithm3(torque, self.failed) if self.failed.any() else torque

    def allocate(self, allocation, wrench: Wrench, t: float,
                 reach: Callable[[], tuple[np.ndarray, np.ndarray] | None] | None = None) -> RotorThrusts:
        """The allocation for this tick's decision, slew-limited at hand-overs and spun down after touchdown;
        ``reach()``: what the rotors' lag lets them reach (qfc.allocation.InverseMixer.step), asked for only
        while a loss is accommodated."""
        if not self._idle and self.switched.any():  # an idle tick switches nothing
            self._handover_start[self.switched] = t
            self._last_handover = t
        if not self._idle and (self.loe.any() or self.failed.any()):
            out = allocation.step(wrench, 1.0 - self.loe, self.failed, None if reach is None else reach())
        else:  # nothing accommodated or given up: the plain allocation (the same numbers, fewer steps)
            out = allocation.step(wrench)
        if t - self._last_handover >= self.s.handover_time and not self._any_touchdown:
            self._last_thrust = out.thrust.copy()  # no hand-over under way, no touchdown: nothing to shape
            return out
        moving = np.flatnonzero((t - self._handover_start < self.s.handover_time) & ~np.isnan(self._last_thrust[:, 0]))
        if moving.size:
            limit = self.s.handover_rate * self.dt
            prev = self._last_thrust[moving]
            out.thrust[moving] = prev + np.clip(out.thrust[moving] - prev, -limit, limit)
        down = self._touched_down
        if down.any():
            ramp = np.clip(1.0 - (t - self.touchdown[down]) / self.landing.s.spin_down_time, 0.0, 1.0)
            out.thrust[down] *= ramp[:, None]
        self._last_thrust = out.thrust.copy()
        return out

    def monitor(self, att: AttitudeReference, est: StateEstimate, meas: Measurement, dt: float) -> None:
        """Constraint margins (69), (71) of this tick; a violation held ``violation_hold`` starts the landing."""
        s = self.s
        a = 1.0 if s.margin_window <= 0 else min(1.0, dt / s.margin_window)
        bad69, bad71 = self._bad69, self._bad71
        if not _monitor(self.failed, est.eta2, est.eta3, att.accelerations, self.p.Xi, self.p.Lambda_eta,
                        self._rate_bounds, a, s.tolerance_69, s.tolerance_71, dt, self.margins, self._violated, bad69,
                        bad71) or not s.auto_land:
            return  # no rotor failed ((69) is NaN, (71) is not acted on), or nothing is acted on
        start = (self._violated >= s.violation_hold) & (self.modes == ROTOR_FAILURE)
        for v in np.flatnonzero(start):
            which = (f"(69) margin {self.margins[v, 0]:.2f} rad/s^2" if bad69[v] else
                     f"(71) margins {self.margins[v, 1]:.1f}, {self.margins[v, 2]:.1f} rad/s")
            self._begin_landing(np.array([v]), meas.t, meas, f"constraint {which} for {s.violation_hold:g} s")

    # ------------------------------------------------------------------ helpers
    def _transition(self, v: int, mode: int, t: float, reason: str) -> None:
        self.modes[v] = mode
        self.since[v] = t
        self.reasons[v] = reason
        self.events.append((t, int(v), MODES[mode], reason))

    def _begin_landing(self, rows: np.ndarray, t: float, meas: Measurement, reason: str) -> None:
        rows = rows[self.modes[rows] < EMERGENCY_LANDING]
        if rows.size == 0:
            return
        self.landing.begin(rows, t, meas.position[rows], self.trajectory_centre)
        for v in rows:
            self._transition(int(v), EMERGENCY_LANDING, t, reason)

    def _check_touchdown(self, t: float, est: StateEstimate) -> None:
        if not np.any(self.modes == EMERGENCY_LANDING):
            return
        ls = self.landing.s
        down = ((self.modes == EMERGENCY_LANDING) & (est.xi1[:, 2] < ls.floor + ls.touchdown_height)
                & (np.abs(est.xi2[:, 2]) < ls.touchdown_speed) & (self.landing.descent_left(t) < 0.05))
        for v in np.flatnonzero(down):
            self.touchdown[v] = t
            self._any_touchdown = True
            self._transition(int(v), LANDED, t, f"touchdown: z {est.xi1[v, 2]:.3f} m, z' {est.xi2[v, 2]:.2f} m/s; "
                                                f"rotors spun down over {ls.spin_down_time:g} s")


_SOURCE = {0: "none", 1: "Ch. 3 identification (45)", 2: "fast estimate"}


def _read_only(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@kernel
def _shadow_step(thrust, K, dt, eq, ev, dh):  # pragma: no cover - compiled
    """One step of the fast estimator's steady-state filter (qfc.diagnosers.abrupt._predict_correct) driven by
    an acceleration equal to each rotor's expected thrust, per channel c and rotor i, in error coordinates: ``eq``,
    ``ev`` (N, 4, 4) the q, q' errors, ``dh`` (N, 4, 4) its delta estimate F_c[T_i], in place."""
    for v in range(eq.shape[0]):
        for c in range(4):
            for i in range(4):
                a = thrust[v, i] - dh[v, c, i]
                innovation = eq[v, c, i] + dt * ev[v, c, i] + 0.5 * dt * dt * a
                ev[v, c, i] = ev[v, c, i] + dt * a - K[c, 1] * innovation
                eq[v, c, i] = (1.0 - K[c, 0]) * innovation
                dh[v, c, i] += K[c, 2] * innovation


@kernel
def _monitor(failed, eta2, eta3, accelerations, Xi, Lambda_eta, bounds, alpha, tolerance_69, tolerance_71, dt,
             margins, violated, bad69, bad71):  # pragma: no cover - compiled
    """:meth:`Supervisor.monitor`'s arithmetic: this tick's margins (qfc.controllers.rotor_failure.margins_into)
    averaged into ``margins`` with weight ``alpha`` (taken as they are where the average is NaN); where a rotor
    has failed, ``violated`` counts the time a margin has been below -tolerance (else 0). Returns whether any
    vehicle has a failed rotor."""
    n = failed.shape[0]
    raw = np.empty((n, 3))
    margins_into(failed, eta2, eta3, accelerations, Xi, Lambda_eta, bounds, raw)
    any_failed = False
    for v in range(n):
        for c in range(3):
            m = margins[v, c]
            margins[v, c] = raw[v, c] if np.isnan(m) else m + alpha * (raw[v, c] - m)
        any_failed = any_failed or failed[v] > 0
    for v in range(n):
        if not any_failed:
            violated[v], bad69[v], bad71[v] = 0.0, False, False
            continue
        bad69[v] = failed[v] > 0 and margins[v, 0] < -tolerance_69
        bad71[v] = failed[v] > 0 and (margins[v, 1] < -tolerance_71 or margins[v, 2] < -tolerance_71)
        violated[v] = violated[v] + dt if bad69[v] or bad71[v] else 0.0
    return any_failed
