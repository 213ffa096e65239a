"""The supervisor's transitions on scripted diagnoses, its hand-overs, and its place in the companion config."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.config import ConfigError
from qfc.diagnosers.abrupt import _predict_correct
from qfc.diagnosers.reduced_ftsmo import zeta_diagonal
from qfc.loop import FlightStack, companion_config
from qfc.messages import AttitudeReference, Diagnosis, FaultEstimate, Measurement, Reference, StateEstimate, Wrench
from qfc.model import load_vehicle, mixer_matrix
from qfc.supervisor.landing import LandingSettings
from qfc.supervisor.modes import MODES
from qfc.supervisor.supervisor import Supervisor, SupervisorSettings, _shadow_step

P = load_vehicle()
DT = 0.002


class Script:
    """Drives a one-vehicle supervisor with a diagnosis and a fast estimate that the test sets."""

    def __init__(self, **settings):
        self.sup = Supervisor(P, 1, DT, SupervisorSettings(**settings), LandingSettings(descent_delay=2.0))
        self.t = 0.0
        self.alarms = np.zeros(4, dtype=bool)
        self.identified = np.zeros(4)
        self.suspected = np.zeros(4, dtype=bool)
        self.fast = np.zeros(4)
        self.z, self.vz = 1.0, 0.0
        self.eta3 = np.zeros(3)

    def tick(self, n: int = 1) -> str:
        for _ in range(n):
            self.t += DT
            meas = Measurement(self.t, np.array([[0.0, 0.0, self.z]]), np.zeros((1, 3)))
            est = StateEstimate(np.array([[0.0, 0.0, self.z]]), np.array([[0.0, 0.0, self.vz]]), np.zeros((1, 3)),
                                np.zeros((1, 3)), np.zeros((1, 3)), self.eta3[None, :].copy())
            alarms = self.alarms[None].copy()
            diag = Diagnosis(np.zeros((1, 4)), np.zeros((1, 4)), alarms.any(axis=1), alarms, np.zeros((1, 4)),
                             np.where(self.alarms, self.identified, 0.0)[None])
            fast = FaultEstimate(np.zeros((1, 4)), np.zeros((1, 4)), np.where(self.suspected, self.fast, 0.0)[None],
                                 np.zeros(1), self.suspected[None].copy())
            ref = Reference(np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros(1), np.zeros(1),
                            np.zeros(1))
            self.decision = self.sup.decide(meas, est, diag, fast, ref, DT)
            att = AttitudeReference(np.full(1, 17.0), np.zeros((1, 3)), np.zeros((1, 3)), np.zeros((1, 3)))
            self.sup.monitor(att, est, meas, DT)
        return self.sup.mode


def test_partial_loss_from_the_diagnoser_is_accommodated_then_released():
    s = Script()
    assert s.tick(10) == "nominal"
    s.alarms[1], s.identified[1] = True, 0.25
    assert s.tick() == "accommodating"
    assert "rotor 2" in s.sup.reason and "(45)" in s.sup.reason
    s.tick(600)  # (45)'s estimate is followed through the 0.1 s lag: 1.2 s is 12 time constants
    assert np.isclose(s.sup.loe[0, 1], 0.25, atol=1e-3)
    s.alarms[1] = False
    s.tick(2000)
    assert s.sup.mode == "nominal" and s.sup.loe[0, 1] == 0.0


def test_the_first_reaction_follows_the_fast_estimate_at_the_rate_limit():
    s = Script(loe_rate=50.0)
    s.tick(5)
    s.suspected[2], s.fast[2] = True, 0.4
    s.tick()
    assert s.sup.mode == "accommodating" and "fast estimate" in s.sup.reason
    assert np.isclose(s.sup.loe[0, 2], 50.0 * DT)  # no step: at most loe_rate per second
    s.tick(3)
    assert np.isclose(s.sup.loe[0, 2], 4 * 50.0 * DT)
    s.tick(10)
    assert np.isclose(s.sup.loe[0, 2], 0.4)


def test_rotor_failure_is_latched_until_the_diagnoser_clears_it():
    s = Script(failure_loe=0.6, release_time=0.5)
    s.tick(5)
    s.suspected[3], s.fast[3] = True, 0.95
    s.alarms[3], s.identified[3] = True, 0.9
    assert s.tick() == "rotor_failure"
    assert s.decision.failed_rotor[0] == 4 and s.decision.loe[0, 3] == 1.0
    assert s.decision.reference.yaw_free is not None and s.decision.reference.yaw_free[0]
    s.suspected[3] = False  # the fast estimator loses sight of a rotor commanded near zero thrust ...
    assert s.tick(500) == "rotor_failure"  # ... the diagnoser's alarm holds it
    s.alarms[3] = False
    s.tick(int(0.5 / DT) - 5)
    assert s.sup.mode == "rotor_failure"
    s.tick(10)
    assert s.sup.mode in ("nominal", "accommodating") and s.sup.failed[0] == 0
    assert "rotor 4 back" in " ".join(e[3] for e in s.sup.events)


def test_land_command_then_touchdown():
    s = Script()
    s.tick(5)
    assert s.sup.request_land("test") is None
    assert s.tick() == "emergency_landing"
    assert "landing commanded (test)" in s.sup.reason
    s.tick(int(2.0 / DT))
    assert s.sup.mode == "emergency_landing"  # the descent is not done yet
    s.z, s.vz = 0.02, -0.05
    s.tick(int(6.0 / DT))
    assert s.sup.mode == "landed" and "touchdown" in s.sup.reason
    assert s.sup.request_land("again") is not None  # nothing left to land


def test_a_violated_constraint_held_starts_the_landing():
    s = Script(failure_loe=0.6, violation_hold=0.3, tolerance_69=0.5)
    s.suspected[0], s.fast[0], s.alarms[0], s.identified[0] = True, 1.0, True, 1.0
    assert s.tick() == "rotor_failure"
    # Rotor 1 failed: (69a) asks eta_hat_theta >= (a/Jy) theta' - ... + theta*''; an identified d_theta of -2 fails.
    s.eta3[1] = -2.0
    s.tick(int(0.25 / DT))
    assert s.sup.mode == "rotor_failure"
    s.tick(int(0.4 / DT))
    assert s.sup.mode == "emergency_landing" and "(69)" in s.sup.reason


def test_no_fault_is_acted_on_near_the_floor():
    s = Script()
    s.z = 0.05
    s.suspected[0], s.fast[0], s.alarms[0], s.identified[0] = True, 1.0, True, 1.0
    assert s.tick(50) == "nominal"


def test_handover_to_three_rotors_is_slew_limited():
    from qfc.allocation import InverseMixer

    s = Script(handover_rate=300.0, handover_time=0.1)
    mixer = InverseMixer(P)
    wrench = Wrench(np.array([17.5]), np.array([[0.0, -0.05, 0.0]]))
    s.tick()
    prev = s.sup.allocate(mixer, wrench, s.t).thrust.copy()
    s.suspected[0], s.fast[0], s.alarms[0], s.identified[0] = True, 1.0, True, 1.0
    steps = []
    for _ in range(60):
        s.tick()
        now = s.sup.allocate(mixer, wrench, s.t).thrust.copy()
        steps.append(np.abs(now - prev).max())
        prev = now
    assert s.sup.mode == "rotor_failure"
    assert max(steps) <= 300.0 * DT + 1e-9  # 0.6 N a tick at most, while the commands move by ~3-4 N
    target = mixer.step(wrench, 1.0 - s.sup.loe, s.sup.failed).thrust
    assert np.allclose(prev, target)  # there within the hand-over time
    assert np.isclose(prev[0, 0], 1.0)  # rotor 1 at the failed-rotor thrust


def test_modes_have_heartbeat_numbers():
    from qfc.supervisor.modes import MODE_NUMBERS

    assert set(MODES) <= set(MODE_NUMBERS) and len(set(MODE_NUMBERS.values())) == len(MODE_NUMBERS)


def test_a_supervisor_without_a_diagnoser_is_refused():
    cfg, src = companion_config("baseline", {"supervisor": {"type": "fault_tolerant"}})
    with pytest.raises(ConfigError, match=r"\[supervisor\].*diagnoser"):
        FlightStack(cfg, src, P)


def test_the_default_companion_is_fault_tolerant_and_the_baseline_is_not():
    cfg, src = companion_config("default")
    stack = FlightStack(cfg, src, P)
    assert stack.supervisor is not None and stack.diagnoser is not None and stack.fault_estimator is not None
    cfg, src = companion_config("baseline")
    stack = FlightStack(cfg, src, P)
    assert stack.supervisor is None and stack.diagnoser is None and stack.fault_estimator is None


def test_monitor_shows_the_supervisor():
    import time

    from rich.console import Console

    from qfc.ground.monitor import MonitorState, render

    state = MonitorState("v")
    now = time.time()
    state.on_alive("alive", True, now)
    state.on_sample("mode", {"mode": "rotor_failure", "armed": True, "since": 50.05,
                             "reason": "rotor 3 given up: LOE 0.82 (fast estimate)"}, now)
    state.on_sample("supervisor", {"mode": "rotor_failure", "failed_rotor": 3, "loe": [0.0, 0.0, 1.0, 0.0],
                                   "margins": [1.25, 19.8, 20.1], "fast_loe": [0.0, 0.0, 0.93, 0.0],
                                   "fast_suspected": [False, False, True, False], "fast_statistic": 410.0}, now)
    console = Console(width=160, record=True)
    console.print(render(state))
    text = console.export_text()
    for words in ("rotor_failure", "rotor 3 given up", "rotor given up: 3", "(69) +1.25", "rotor 3 0.93"):
        assert words in text, (words, text)


@pytest.mark.parametrize("land_on_failure", [False, True])
def test_a_rotor_given_up_reseeds_the_observer_also_when_the_landing_starts_at_once(land_on_failure):
    """At a rotor failure the observer's disturbance estimate is set to the fast estimator's pre-onset baseline
    (unexplained - change). Case 3 gives the rotor up and starts the landing in the same tick; that transfer used
    to be skipped there, and the vehicle pitched past 40 deg in 0.6 s."""
    s = Script(land_on_failure=land_on_failure)
    s.tick(5)
    s.suspected[0], s.fast[0] = True, 0.95
    s.tick()
    assert s.sup.failed[0] == 1
    assert s.sup.mode == ("emergency_landing" if land_on_failure else "rotor_failure")
    unexplained, change = np.array([[0.5, 4.0, -6.0, 0.2]]), np.array([[0.3, 3.0, -7.0, 0.1]])
    fast = FaultEstimate(unexplained, change, np.array([[0.95, 0, 0, 0]]), np.zeros(1),
                         np.array([[True, False, False, False]]))
    meas = Measurement(s.t, np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)))
    est = StateEstimate(np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)), np.full((1, 3), 0.1), np.zeros((1, 3)),
                        np.zeros((1, 3)), np.full((1, 3), 2.0))
    shift = s.sup.disturbance_shift(meas, est, fast, np.full((1, 4), 4.0))
    assert shift is not None
    baseline = unexplained - change
    np.testing.assert_allclose(shift[0, 2], baseline[0, 0] - 0.1)
    np.testing.assert_allclose(shift[0, 3:6], baseline[0, 1:] - 2.0)


def test_a_fast_fit_at_the_failure_level_gives_the_rotor_up_within_the_attack_time():
    s = Script(failure_loe=0.75)
    s.tick(5)
    s.suspected[1], s.fast[1] = True, 0.5
    s.tick(10)
    s.fast[1] = 0.9
    s.tick()
    assert s.sup.failed[0] == 2 and s.sup.mode == "rotor_failure"


def test_the_shadow_filter_is_the_fast_estimators_filter_seen_by_a_thrust():
    """F_c[T_i] (the supervisor's shadow) is the fast estimator's delta estimate when channel c's unexplained
    acceleration is T_i: the same steady-state filter (qfc.diagnosers.abrupt._predict_correct), driven by a
    double integrator of T_i, in error coordinates."""
    sup = Supervisor(P, 1, DT, SupervisorSettings(), LandingSettings())
    x = np.zeros((1, 4, 3))
    q, v = np.zeros(4), np.zeros(4)
    thrust = np.zeros((1, 4))
    for k in range(150):
        thrust[0] = [0.0, 0.0, 0.0, 0.0] if k < 10 else [1.0, 2.0, 0.5, 4.0 + np.sin(0.1 * k)]
        a = np.full(4, thrust[0, 3])  # every channel sees rotor 4's thrust as its acceleration
        q, v = q + DT * v + 0.5 * DT * DT * a, v + DT * a
        _predict_correct(x, q[None], np.zeros((1, 4)), sup._shadow_K, DT)
        _shadow_step(thrust, sup._shadow_K, DT, sup._shadow[0], sup._shadow[1], sup._shadow[2])
        np.testing.assert_allclose(sup._shadow[2][0, :, 3], x[0, :, 2], atol=1e-9)


def test_in_attack_time_the_observer_follows_the_fast_filter():
    """Each tick of attack_time ("follow") the observer's z, phi, theta, psi disturbances are set to the fast
    estimator's unexplained acceleration plus zeta M (gamma F[T]): the accommodated loss, passed through the filter
    that the unexplained acceleration came through (with thrusts steady for long, F[T] = T); after attack_time the
    sliding modes are left alone (only gamma's moves shift them)."""
    s = Script(loe_rate=50.0, attack_transfer="follow")
    unexplained, change = np.array([[0.5, 20.0, -1.0, 0.2]]), np.array([[0.3, 19.0, -2.0, 0.1]])
    T = np.full((1, 4), 4.0)
    meas = Measurement(s.t, np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)))
    est = StateEstimate(np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)), np.full((1, 3), 0.1), np.zeros((1, 3)),
                        np.zeros((1, 3)), np.full((1, 3), 2.0))
    quiet = FaultEstimate(unexplained, change, np.zeros((1, 4)), np.zeros(1), np.zeros((1, 4), dtype=bool))
    for _ in range(500):  # 1 s of steady thrust: the shadow has converged
        s.tick()
        assert s.sup.disturbance_shift(meas, est, quiet, T) is None
    s.suspected[3], s.fast[3] = True, 0.4
    fast = FaultEstimate(unexplained, change, np.array([[0, 0, 0, 0.4]]), np.zeros(1),
                         np.array([[False, False, False, True]]))
    shifts = []
    for _ in range(60):
        s.tick()
        shifts.append(s.sup.disturbance_shift(meas, est, fast, T))
    assert all(shift is not None for shift in shifts)
    expected = unexplained + zeta_diagonal(P, np.zeros((1, 3))) * ((s.sup.loe * T) @ mixer_matrix(P).T)
    np.testing.assert_allclose(shifts[-1][0, 3:6], expected[0, 1:] - 2.0, atol=1e-6)
    np.testing.assert_allclose(shifts[-1][0, 2], expected[0, 0] - 0.1, atol=1e-6)
    assert expected[0, 1] < unexplained[0, 1]  # rotor 4's loss (tau_phi = L (T3 - T4)) in the model
    s.tick(20)  # after attack_time (0.15 s = 75 ticks), with gamma steady: no shift
    after = s.sup.disturbance_shift(meas, est, fast, T)
    assert after is None or np.allclose(after, 0.0, atol=1e-12)


def test_a_rise_of_the_identification_is_followed_through_the_lag():
    """Only a fresh fast accommodation has an attack window: a rise of (45)'s estimate (no fast suspicion) moves
    gamma through the first-order lag, dt / loe_time_constant of the step a tick, not at loe_rate."""
    s = Script(loe_rate=50.0, loe_time_constant=0.1)
    s.tick(5)
    s.alarms[1], s.identified[1] = True, 0.25
    s.tick()
    assert np.isclose(s.sup.loe[0, 1], 0.25 * DT / 0.1)  # the lag's first step, not min(0.25, 50 DT) = 0.1
    s.identified[1] = 0.4
    before = s.sup.loe[0, 1]
    s.tick()
    assert np.isclose(s.sup.loe[0, 1], before + (0.4 - before) * DT / 0.1)


def test_after_the_attack_time_a_rise_of_the_fast_estimate_is_followed_through_the_lag():
    s = Script(loe_rate=50.0, loe_time_constant=0.1, attack_time=0.15)
    s.tick(5)
    s.suspected[2], s.fast[2] = True, 0.3
    s.tick(10)
    assert np.isclose(s.sup.loe[0, 2], 0.3)  # in the attack window: at once (rate-limited)
    s.tick(80)  # past attack_time
    s.fast[2] = 0.4
    s.tick()
    assert np.isclose(s.sup.loe[0, 2], 0.3 + 0.1 * DT / 0.1)


def test_follow_with_a_time_constant_averages_the_fast_filter_since_the_raise():
    """With follow_time_constant the observer is set to the running average (since the raise) of the fast
    filter's delta, plus zeta M (gamma avg(F[T])): the raise's own value at the raise, and the filter's noise
    averaged after it (an alternating +-5 rad/s^2 on roll leaves a fraction of it)."""
    tau = 0.02
    s = Script(loe_rate=50.0, attack_transfer="follow", follow_time_constant=tau)
    mean = np.array([0.5, 20.0, -1.0, 0.2])
    T = np.full((1, 4), 4.0)
    meas = Measurement(s.t, np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)))
    est = StateEstimate(np.array([[0.0, 0.0, 1.0]]), np.zeros((1, 3)), np.full((1, 3), 0.1), np.zeros((1, 3)),
                        np.zeros((1, 3)), np.full((1, 3), 2.0))
    quiet = FaultEstimate(mean[None], np.zeros((1, 4)), np.zeros((1, 4)), np.zeros(1), np.zeros((1, 4), dtype=bool))
    for _ in range(500):
        s.tick()
        assert s.sup.disturbance_shift(meas, est, quiet, T) is None
    s.suspected[3], s.fast[3] = True, 0.4
    zeta = zeta_diagonal(P, np.zeros((1, 3)))
    rolls = []
    for k in range(60):
        noise = np.array([[0.0, 5.0 if k % 2 else -5.0, 0.0, 0.0]])
        fast = FaultEstimate(mean[None] + noise, np.zeros((1, 4)), np.array([[0, 0, 0, 0.4]]), np.zeros(1),
                             np.array([[False, False, False, True]]))
        s.tick()
        shift = s.sup.disturbance_shift(meas, est, fast, T)
        model = zeta * ((s.sup.loe * T) @ mixer_matrix(P).T)  # F[T] = T: thrust steady for long
        if k == 0:  # the raise: its own value
            np.testing.assert_allclose(shift[0, 3:6], (mean + noise[0] + model[0])[1:] - 2.0, atol=1e-6)
        rolls.append(shift[0, 3] + 2.0 - model[0, 1])
    late = np.array(rolls[30:])
    assert abs(late.mean() - mean[1]) < 0.5  # the mean is kept ...
    assert np.abs(late - mean[1]).max() < 0.5 * 5.0  # ... and the +-5 noise averaged (raw: 5)


def test_a_fast_estimate_after_the_diagnosis_began_the_accommodation_opens_the_attack_window():
    """A diagnoser faster than the fast estimator (the sequential one) begins the accommodation with a low first
    estimate; the fast estimate taking the rotor over then opens the attack window as on a fresh accommodation:
    followed at once (rate-limited), not through the lag (fac_sweep rotor 2 50 % with the sequential diagnoser:
    1.21 m and 24 deg through the lag)."""
    s = Script(loe_rate=50.0, loe_time_constant=0.1, attack_time=0.15)
    s.tick(5)
    s.alarms[1], s.identified[1] = True, 0.1
    s.tick(3)
    assert 0.0 < s.sup.loe[0, 1] < 0.1
    s.suspected[1], s.fast[1] = True, 0.5
    s.tick(10)
    assert np.isclose(s.sup.loe[0, 1], 0.5)
