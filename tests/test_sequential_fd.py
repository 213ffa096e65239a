"""The sequential diagnoser (qfc/diagnosers/sequential.py, issue 12): CUSUM detection and isolation on synthetic
residuals (38), no alarm on fault-free noise of the calibrated spread, the two-sided release, flight-phase gating,
identification with its interval, and a short in-process flight with a fault isolated to the right rotor."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.config import ConfigError, Section
from qfc.diagnosers.sequential import SequentialDiagnoser, read_settings
from qfc.messages import Diagnosis, Measurement
from sitl.plant import load_vehicle

DT = 0.002
SIGMA = np.array([0.02, 0.2, 0.2, 0.01])  # the spread of the synthetic residuals, as the calibration measures it
HOVER_Z = 1.0


def _settings(**kw) -> dict:
    st = read_settings(Section({"sigma": SIGMA.tolist(), "correlation": 1.0, "residual_lag": 0.0,
                                "threshold": 30.0, "release_threshold": 30.0, "settle_time": 0.5,
                                "baseline_init": 0.3}, "test", ("diagnoser",)))
    st.update(kw)
    return st


class Synthetic:
    """Residuals (38) of a hovering vehicle: chi3 = d0 - zeta M (gamma o T) + white noise of spread SIGMA."""

    def __init__(self, seed: int, n: int = 1, **kw):
        self.p = load_vehicle()
        self.n = n
        self.diag = SequentialDiagnoser(self.p, n, DT, _settings(**kw))
        self.rng = np.random.default_rng(seed)
        self.T = np.full((n, 4), self.p.mass * self.p.g / 4.0)
        self.eta1 = np.zeros((n, 3))
        self.offset = np.array([0.01, -0.05, 0.03, 0.002])  # a fault-free level the baseline must learn
        self.G = self.diag.signatures(self.eta1)

    def tick(self, gamma: np.ndarray, z: float = HOVER_Z, scale: float = 1.0) -> Diagnosis:
        f = gamma * self.T
        chi3 = self.offset - np.einsum("nci,ni->nc", self.G, f) + scale * SIGMA * self.rng.standard_normal((self.n, 4))
        return self.diag.decide(chi3, np.full(self.n, z), self.eta1, self.T, DT)

    def run(self, seconds: float, gamma: np.ndarray | None = None, **kw) -> list[Diagnosis]:
        g = np.zeros((self.n, 4)) if gamma is None else np.broadcast_to(gamma, (self.n, 4))
        return [self.tick(g, **kw) for _ in range(int(round(seconds / DT)))]


def _first(ds: list[Diagnosis], what) -> float | None:
    for k, d in enumerate(ds):
        if what(d):
            return (k + 1) * DT
    return None


def test_no_alarm_on_fault_free_noise_of_the_calibrated_spread():
    # 20 vehicles x 100 s = 1e6 samples of noise at exactly the spread the weights assume: nothing accumulates
    # to the threshold, nothing is detected or alarmed.
    s = Synthetic(seed=1, n=20)
    peak = np.zeros((20, 4))
    for d in s.run(100.0):
        assert not d.detected.any() and not d.alarms.any()
        peak = np.maximum(peak, s.diag.S)
    assert peak.max() < 0.5 * s.diag.h  # with a margin: the threshold is not on the edge of the noise


@pytest.mark.parametrize("rotor", [0, 1, 2, 3])
def test_step_in_one_rotor_signature_is_isolated_to_that_rotor_and_released(rotor):
    s = Synthetic(seed=10 + rotor)
    s.run(2.0)  # take-off settling and the baseline
    assert s.diag.active.all()
    gamma = np.zeros(4)
    gamma[rotor] = 0.12
    during = s.run(1.0, gamma)
    t_alarm = _first(during, lambda d: d.alarms[0, rotor])
    assert t_alarm is not None and t_alarm < 0.05  # a 12 % loss at 0.3 % noise: a few ticks
    for d in during:
        others = np.delete(d.alarms[0], rotor)
        assert not others.any()  # never another rotor
    last = during[-1]
    assert abs(last.loe_estimate[0, rotor] - 0.12) < 0.01
    assert last.loe_interval is not None and 0.0 < last.loe_interval[0, rotor] < 0.02
    assert abs(last.loe_estimate[0, rotor] - 0.12) < 3 * last.loe_interval[0, rotor]  # the interval covers it
    after = s.run(1.0)
    t_off = _first(after, lambda d: not d.alarms[0, rotor])
    assert t_off is not None and t_off <= 0.5  # release within 0.5 s of the fault's end
    assert not any(d.alarms.any() for d in after[int(round(t_off / DT)):])


def test_simultaneous_faults_on_two_rotors_are_both_isolated():
    s = Synthetic(seed=3)
    s.run(2.0)
    ds = s.run(1.0, np.array([0.0, 0.15, 0.0, 0.2]))
    assert ds[-1].alarms[0].tolist() == [False, True, False, True]
    assert np.allclose(ds[-1].loe_estimate[0], [0.0, 0.15, 0.0, 0.2], atol=0.015)
    assert not any(d.alarms[0, 0] or d.alarms[0, 2] for d in ds)


@pytest.mark.parametrize("second", [2, 1])
def test_sequential_fault_on_a_second_rotor_while_the_first_is_alarmed(second):
    # Rotor 3 is on the other axis; rotor 2 shares rotor 1's (pitch): its loss pulls rotor 1's size in the fit over
    # the alarmed set alone down, which read as "rotor 1's loss is ending" froze every test (and raised rotor 1's
    # release sum); the fit with rotor 2 free keeps rotor 1's size, so rotor 2 is tested and alarmed.
    s = Synthetic(seed=4 if second == 2 else 8)
    s.run(2.0)
    s.run(1.0, np.array([0.2, 0.0, 0.0, 0.0]))
    gamma = np.array([0.2, 0.0, 0.0, 0.0])
    gamma[second] = 0.3
    ds = s.run(1.0, gamma)
    t2 = _first(ds, lambda d: d.alarms[0, second])
    assert t2 is not None and t2 < 0.05
    assert all(d.alarms[0, 0] for d in ds)  # the first stays up
    assert np.allclose(ds[-1].loe_estimate[0], gamma, atol=0.02)


def test_a_loss_below_the_design_size_does_not_alarm_but_a_larger_one_does():
    # The CUSUM's drift is design_loe / 2: a 1 % loss (noise of 0.3 % LOE) never reaches the threshold.
    s = Synthetic(seed=5)
    s.run(2.0)
    assert not any(d.alarms.any() for d in s.run(5.0, np.array([0.01, 0.0, 0.0, 0.0])))


def test_on_the_floor_nothing_accumulates_and_take_off_waits_settle_time():
    s = Synthetic(seed=6)
    big = np.array([0.0, 0.0, 0.5, 0.0])  # the floor's reaction looks like a huge fault
    for d in s.run(3.0, big, z=0.0):
        assert not d.detected.any() and not d.alarms.any()
        assert np.all(s.diag.S == 0.0)
    assert not s.diag.active.any()
    # Airborne: a take-off transient, then nothing before settle_time (0.5 s), whatever the residuals say.
    ds = s.run(0.15, big) + s.run(0.34)
    assert not any(d.alarms.any() or d.detected.any() for d in ds) and np.all(s.diag.S == 0.0)
    assert not s.diag.active.any()
    s.run(1.0)
    assert s.diag.active.all()
    ds = s.run(0.5, big)
    assert ds[-1].alarms[0].tolist() == [False, False, True, False]
    # Touchdown with an alarm up: it clears at once and nothing accumulates on the floor.
    ds = s.run(1.0, big, z=0.05)
    assert not any(d.alarms.any() or d.detected.any() for d in ds) and np.all(s.diag.S == 0.0)
    # Low thrust (spinning down, or up) counts as not flying too, at any height.
    s.run(2.0)
    assert s.diag.active.all()
    s.T[:] = 0.5
    assert not any(d.alarms.any() or d.detected.any() for d in s.run(1.0, big))


def test_settings_are_checked():
    with pytest.raises(ConfigError):
        read_settings(Section({"thresold": 3.0}, "test", ("diagnoser",)))
    with pytest.raises(ConfigError):
        read_settings(Section({"baseline_init": 2.0, "settle_time": 1.0}, "test", ("diagnoser",)))


def test_registered_and_the_default_companion_builds_with_it():
    from qfc.loop import FlightStack, companion_config

    cfg, src = companion_config("default", {"diagnoser": {"type": "sequential", "delta": [2.52, 30.0, 30.0, 0.63]}})
    cfg["diagnoser"].pop("bounds", None)
    stack = FlightStack(cfg, src, load_vehicle())
    assert isinstance(stack.diagnoser, SequentialDiagnoser)
    assert stack.supervisor is not None  # the supervisor takes it as it is


def test_in_process_flight_isolates_a_fault_to_the_right_rotor():
    """A short seeded flight (qfc.sim.simulate, the wire codec in the loop) of the sharp companion: take-off from
    the floor, a 25 % loss on rotor 2 from 6 s to 8 s: rotor 2 alarmed, no other rotor ever, nothing while on the
    floor, released after the end."""
    from qfc.sim import simulate

    rows = []

    def tap(record, plant) -> None:
        d = record.diagnosis
        rows.append((record.measurement.t, record.measurement.position[0, 2], d.alarms[0].copy(), bool(d.detected[0]),
                     float(d.loe_estimate[0, 1])))

    faults = {"faults": [{"rotor": 2, "loe": 0.25, "at": 6.0, "until": 8.0}]}
    truth, stack = simulate("fdsharp_nominal", None, faults, duration=9.0, seed=7, on_tick=tap)
    assert isinstance(stack.diagnoser, SequentialDiagnoser)
    t = np.array([r[0] for r in rows])
    z = np.array([r[1] for r in rows])
    alarms = np.array([r[2] for r in rows])
    detected = np.array([r[3] for r in rows])
    loe = np.array([r[4] for r in rows])
    assert not alarms[:, [0, 2, 3]].any()
    assert not detected[t < 6.0].any()
    assert not alarms[z < 0.15].any()
    on = t[alarms[:, 1]]
    assert on.size and 6.0 < on[0] < 6.35
    assert abs(loe[(t > 7.0) & (t < 8.0)].mean() - 0.25) < 0.05
    assert not alarms[t > 8.5, 1].any()


class Lagged(Synthetic):
    """Synthetic residuals whose fault force reaches chi3 through a dead time of ``delay`` ticks and a first-order
    lag ``tau`` (what the reduced FT-SMO shows of a loss, docs/fd_sharp.md)."""

    def __init__(self, seed: int, delay: int, tau: float, **kw):
        super().__init__(seed, **kw)
        self.queue = [np.zeros((1, 4))] * delay
        self.shown = np.zeros((1, 4))
        self.a = np.exp(-DT / tau)

    def tick(self, gamma: np.ndarray, z: float = HOVER_Z, scale: float = 1.0) -> Diagnosis:
        self.queue.append(gamma * self.T)
        f = self.queue.pop(0)
        self.shown = self.a * self.shown + (1.0 - self.a) * f
        chi3 = self.offset - np.einsum("nci,ni->nc", self.G, self.shown) + scale * SIGMA * self.rng.standard_normal(
            (self.n, 4))
        return self.diag.decide(chi3, np.full(self.n, z), self.eta1, self.T, DT)


@pytest.mark.parametrize("rotor", [0, 3])
def test_identification_models_the_dead_time_and_finds_the_onset(rotor):
    # A 10 % loss seen through 0.05 s of dead time and a 0.1 s lag: with the model (residual_delay, onset_search)
    # the onset fit lands within a few ticks of the true onset and gamma_hat is within 20 % by 0.2 s, within 3 %
    # on average from 0.3 s to 1.5 s. Without the dead time in the model the Kalman filter, started at Page's
    # change time with y = 0, must explain a residual already rising: it overshoots.
    errs = {}
    for model in ("dead time", "none"):
        kw = dict(residual_delay=0.05, residual_lag=0.1, onset_search=0.1) if model == "dead time" else \
            dict(residual_delay=0.0, residual_lag=0.1, onset_search=0.0)
        s = Lagged(seed=20 + rotor, delay=25, tau=0.1, **kw)
        s.run(2.0)
        onset_tick = s.diag.tick + 1
        gamma = np.zeros(4)
        gamma[rotor] = 0.1
        ds = s.run(1.5, gamma)
        est = np.array([d.loe_estimate[0, rotor] for d in ds])
        t = (np.arange(len(ds)) + 1) * DT
        assert ds[-1].alarms[0, rotor] and not np.delete(ds[-1].alarms[0], rotor).any()
        errs[model] = (est, t, int(s.diag.onset[0, rotor]) - onset_tick)
    est, t, onset_err = errs["dead time"]
    assert abs(onset_err) <= 5
    assert abs(est[int(round(0.2 / DT)) - 1] - 0.1) <= 0.02
    assert np.abs(est[t >= 0.3] - 0.1).mean() <= 0.003
    old, _, _ = errs["none"]
    early = (t >= 0.1) & (t <= 0.3)
    assert np.abs(old[early] - 0.1).mean() > np.abs(est[early] - 0.1).mean()


def test_dead_time_and_onset_search_must_fit_the_buffer():
    with pytest.raises(ConfigError):
        read_settings(Section({"residual_delay": 0.3, "onset_search": 0.25, "onset_buffer": 0.5}, "test",
                              ("diagnoser",)))


@pytest.mark.parametrize("drift_time", [0.0, 2.0])
def test_a_loss_common_to_the_four_rotors_stays_out_of_an_alarmed_rotors_estimate(drift_time):
    # A battery's sag: every rotor loses the same growing share (0.5 % a second, 3 % after 6 s) while rotor 3 is
    # alarmed at 20 %. The common loss moves chi_z alone; with drift_time the heave level follows what the alarmed
    # loss leaves of it: rotor 3's estimate stays near its own loss and no other rotor is named. Held (drift_time
    # 0), the common loss is read as rotor 4's (its pair's partner: the heave and the weak yaw evidence) and part
    # of it goes into rotor 3's estimate.
    s = Synthetic(seed=9, drift_time=drift_time)
    s.run(2.0)
    s.run(1.0, np.array([0.0, 0.0, 0.2, 0.0]))
    for k in range(int(round(6.0 / DT))):
        common = 0.005 * k * DT
        d = s.tick(np.array([[common, common, 0.2 + common, common]]))
    if drift_time > 0:
        assert d.alarms[0].tolist() == [False, False, True, False]
        assert abs(d.loe_estimate[0, 2] - 0.2) < 0.025, d.loe_estimate
    else:
        assert d.alarms[0].tolist() == [False, False, True, True]
        assert d.loe_estimate[0, 2] - 0.2 > 0.04, d.loe_estimate


def test_a_bridged_pose_gap_keeps_the_statistics():
    # A gap the loop calls one (more than 10 periods) restarts the residual observer and resets every statistic
    # (settle_time again) unless bridge_gaps covers it: then the model carries the observer over the gap.
    p = load_vehicle()
    for bridge, still_active in ((0.0, False), (0.1, True)):
        diag = SequentialDiagnoser(p, 1, DT, _settings(bridge_gaps=bridge))
        T = np.full((1, 4), p.mass * p.g / 4.0)
        position, eta1 = np.array([[0.0, 0.0, HOVER_Z]]), np.zeros((1, 3))
        t = 0.0
        for _ in range(int(round(1.5 / DT))):
            diag.step(Measurement(t, position, eta1), None, T, DT)
            t += DT
        assert diag.active[0]
        diag.reacquire(25)  # what the loop does after a gap of more than 10 periods, before the next pose
        t += 0.03
        diag.step(Measurement(t, position, eta1), None, T, 0.02)
        assert bool(diag.active[0]) is still_active


def test_a_replay_over_a_lossy_link_is_the_in_loop_diagnosis(tmp_path):
    # The lab profile's link drops frames: a recording keeps a row per delivered pose and the replay
    # (qfc.studies.fd_sequential.replay_batch) steps the diagnoser as the loop does (the time since the last tick,
    # clamped, a reacquire after a long gap). Its alarms are the ones of the same diagnoser flown in the loop.
    from pathlib import Path

    from qfc.sim import simulate
    from qfc.studies import fd_sequential as fs

    scenario, seed, vehicle, duration = "fdsharp_lab_thesis", 101, 11, 17.0
    fs.record_one(scenario, seed, tmp_path, vehicle, duration)
    rec = fs.load(Path(tmp_path))[0]
    assert rec["gaps"]  # the link dropped frames
    ticks, alarms = [], []

    def tap(record, plant) -> None:
        ticks.append(record.measurement.t)
        alarms.append(record.diagnosis.alarms[0].copy())

    simulate(scenario, None, {"plant": {"vehicle_draw": vehicle}}, duration, seed=seed, on_tick=tap)
    np.testing.assert_array_equal(np.array(ticks), rec["inputs"][:, 0])
    replayed = fs.replay_sequential_batch([rec], fs.sequential_settings(scenario))[0]["alarms"]
    np.testing.assert_array_equal(np.array(alarms), replayed)
    assert replayed[:, 0].any() and not replayed[:, 1:].any()  # rotor 1's loss at 15 s, isolated
