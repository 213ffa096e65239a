"""The plant's realism beyond the thesis model (docs/realism.md, configs/sitl/lab.toml): each effect on its own
does what it says and is seeded, and with every key at its default the plant is the model it was.

- a drawn vehicle (sitl/vehicle.py): reproducible per draw, other across draws, independent of the noise seed,
  within its spreads; draw 0 is the nominal vehicle; a heavier one needs more thrust to hover; the centre-of-mass
  offset's torque;
- rotors (sitl/rotors.py): efficiency spread; the ESC path's steady state and step response; battery sag;
  ground effect;
- the link (sitl/mocap.py): drop rate and burst length, latency jitter, outliers; a dropped frame is not sent
  (sitl/server.py, a real plant process on 127.0.0.1).
"""

from __future__ import annotations

import time

import numpy as np
import pytest

from qfc.model import g_xi, mixer_matrix, w_eta
from qfc.wire import mavlink as wire
from sitl.dynamics import ROTORS, STATE_SIZE, QuadrotorDynamics
from sitl.mocap import GilbertElliott
from sitl.noise import UniformStreams
from sitl.plant import Plant, plant_config
from sitl.rotors import Battery, BatterySettings, GroundEffect, Rotors
from sitl.truthlog import read_truth
from sitl.vehicle import DRAW_ORDER, VehicleSpread, draw_vehicles
from tests.support import LOOPBACK, counters, last_line

STEP = 0.002
NO_SPREAD = {k: 0.0 for k in VehicleSpread.__dataclass_fields__}


def plant(profile: str = "ideal", seeds=None, draws=None, **tables) -> Plant:
    return Plant(plant_config(profile, tables), seeds, draws)


# ------------------------------------------------------------------ the drawn vehicle


def test_a_draw_is_reproducible_other_across_draws_and_independent_of_the_seed(params):
    a = draw_vehicles(params, [3, 3, 4])
    b = draw_vehicles(params, [3])
    assert a.values(0) == a.values(1) == b.values(0)
    assert a.values(2) != a.values(0)
    one = plant("realistic", plant={"seed": 1, "vehicle_draw": 7})
    two = plant("realistic", plant={"seed": 2, "vehicle_draw": 7})
    assert one.body.values(0) == two.body.values(0)
    batch = plant("realistic", seeds=[1, 2], plant={"vehicle_draw": [7, 8]})
    assert batch.body.values(0) == one.body.values(0) and batch.body.values(1) != one.body.values(0)


def test_draws_stay_within_their_spreads_and_use_them(params):
    spread = VehicleSpread()
    body = draw_vehicles(params, range(1, 401), spread)
    rel = {
        "mass": body.mass / params.mass - 1,
        "inertia": body.inertia / params.inertia - 1,
        "damping": np.concatenate([body.Lambda_xi / params.Lambda_xi,
                                   body.a_eta / [params.a_phi, params.a_theta, params.a_psi]], axis=1) - 1,
        "arm": body.L / params.L - 1,
        "K_tau": body.K_tau / params.K_tau - 1,
        "rotor_efficiency": body.rotor_efficiency - 1,
        "com_offset": body.com_offset,
    }
    for group, r in rel.items():
        bound = getattr(spread, group)
        assert np.abs(r).max() <= bound * (1 + 1e-12), group
        assert np.abs(r).max() > 0.95 * bound, group  # uniform over the whole width, not a narrow spread
        assert abs(np.mean(r)) < 0.1 * bound, group  # centred on the nominal value
    # Independent draws: Jx and Jy, equal on the nominal vehicle, differ on a drawn one.
    assert np.all(body.inertia[:, 0] != body.inertia[:, 1])


def test_draw_0_is_the_nominal_vehicle(params):
    p = plant("lab", plant={"vehicle_draw": 0})
    values = p.body.values(0)
    for name in DRAW_ORDER[:12]:
        assert values[name] == getattr(params, name), name
    assert values["eta1"] == values["eta4"] == 1.0 and values["com_x"] == values["com_y"] == 0.0
    np.testing.assert_array_equal(p.body.mixer[0], mixer_matrix(params))
    assert p.cfg.vehicle == params  # the nominal vehicle file, what the companion flies with


def test_a_heavier_vehicle_needs_more_thrust_to_hover(params):
    spread = dict(NO_SPREAD, mass=0.05)
    draws = range(1, 40)
    mass = draw_vehicles(params, draws, VehicleSpread(**spread)).mass
    heavy, light = int(np.argmax(mass)) + 1, int(np.argmin(mass)) + 1
    assert mass.max() > 1.03 * params.mass and mass.min() < 0.97 * params.mass
    p = plant("ideal", seeds=[0, 0, 0], draws=[0, heavy, light], plant={"initial_position": [0.0, 0.0, 1.0]},
              vehicle_spread=spread)
    for _ in range(250):  # 0.5 s on the nominal hover thrust
        p.step(np.full((3, 4), params.hover_thrust))
    z = p.state[:, 2]
    assert z[0] == pytest.approx(1.0, abs=1e-12)
    assert z[1] < 1.0 - 0.005 and z[2] > 1.0 + 0.005
    # Each holds still on its own m g / 4.
    p = plant("ideal", seeds=[0, 0], draws=[heavy, light], plant={"initial_position": [0.0, 0.0, 1.0]},
              vehicle_spread=spread)
    for _ in range(250):
        p.step(np.repeat(p.body.mass[:, None] * params.g / 4, 4, axis=1))
    np.testing.assert_allclose(p.state[:, 2], 1.0, atol=1e-9)


def test_the_centre_of_mass_offset_gives_its_torque_in_hover(params):
    spread = dict(NO_SPREAD, com_offset=0.003)
    p = plant("ideal", draws=[5], plant={"initial_position": [0.0, 0.0, 1.0]}, vehicle_spread=spread)
    p.state[:, ROTORS] = params.hover_thrust
    cx, cy = p.body.com_offset[0]
    assert 0.0 < max(abs(cx), abs(cy)) <= 0.003
    ds = p.dynamics.derivative(p.state, np.full((1, 4), params.hover_thrust), p.gamma, p.d_xi, p.d_eta)
    weight = 4 * params.hover_thrust
    np.testing.assert_allclose(ds[0, 9:11], [-cy * weight / params.Jx, cx * weight / params.Jy], rtol=1e-12)
    np.testing.assert_allclose(p.body.hover_torque[0], np.array([-cy, cx]) * params.mass * params.g)


def test_the_nominal_body_is_model_1_to_3_exactly(params):
    """The plant written over per-vehicle bodies computes, for the nominal vehicle, the very numbers of (1)-(3)
    written out with the nominal parameters (what the plant computed before it had bodies)."""
    rng = np.random.default_rng(0)
    n = 5
    s = rng.normal(size=(n, STATE_SIZE))
    s[:, 2] = 1.0  # off the floor
    cmd, gamma = rng.uniform(0, 10, (n, 4)), rng.uniform(0, 0.5, (n, 4))
    d_xi, d_eta = rng.normal(size=(n, 3)), rng.normal(size=(n, 3))
    got = QuadrotorDynamics(params, 15.0, True, 1).derivative(s, cmd, gamma, d_xi, d_eta)
    scale = np.concatenate([[1.0 / params.mass], params.J_inv])
    wrench = np.einsum("ni,nij->nj", s[:, ROTORS], (1.0 - gamma)[:, :, None] * (mixer_matrix(params).T * scale))
    want = np.empty_like(s)
    want[:, 0:3] = s[:, 3:6]
    want[:, 3:6] = (g_xi(s[:, 6:9]) * wrench[:, 0:1] + (d_xi - np.array([0.0, 0.0, params.g]))
                    - params.Lambda_xi * s[:, 3:6])
    want[:, 6:9] = s[:, 9:12]
    want[:, 9:12] = wrench[:, 1:4] + params.Xi * w_eta(s[:, 9:12]) - params.Lambda_eta * s[:, 9:12] + d_eta
    want[:, ROTORS] = 15.0 * (cmd - s[:, ROTORS])
    np.testing.assert_array_equal(got, want)


def test_the_shipped_ideal_and_realistic_profiles_have_every_new_effect_off():
    for profile in ("ideal", "realistic"):
        cfg = plant_config(profile)
        assert not cfg.realism, profile
        p = Plant(cfg)
        assert p.rotor_gain is None and p.battery is None and p.dynamics.ground_effect is None
        assert not p.mocap.lossy and p.mocap.outliers is None
    lab = plant_config("lab")
    assert lab.realism and lab.vehicle_draw == (1,) and lab.rotor_model == "esc" and lab.battery is not None
    assert lab.ground_effect and lab.latency_jitter > 0 and lab.drop_rate > 0 and lab.outlier_rate > 0
    # lab is realistic plus these: what realistic sets, lab has.
    real = plant_config("realistic")
    assert (lab.latency, lab.position_sigma, lab.rotor_bandwidth, lab.ground) == \
        (real.latency, real.position_sigma, real.rotor_bandwidth, real.ground)


def test_an_effect_switched_on_changes_no_random_number_of_another():
    """Each effect has its own stream: outliers on leave the noise of every other frame as it was."""
    def frames(**mocap) -> np.ndarray:
        p = plant("realistic", seeds=[3, 4], plant={"initial_position": [0.0, 0.0, 2.0]}, mocap=mocap)
        out = []
        for _ in range(300):
            out.append(np.concatenate(p.measurement(), axis=1))
            p.step(np.full((2, 4), 4.0))
        return np.array(out)

    plain, swapped = frames(), frames(outlier_rate=0.05)
    same = np.all(plain == swapped, axis=2)
    assert 0.85 < same.mean() < 1.0  # about 5 % of the frames differ, the rest bit for bit


# ------------------------------------------------------------------ rotors, battery, ground effect


def test_healthy_rotors_differ_by_a_few_per_cent_on_a_drawn_vehicle():
    p = plant("ideal", seeds=list(range(20)), draws=list(range(1, 21)),
              plant={"initial_position": [0.0, 0.0, 1.0]})
    eff = p.body.rotor_efficiency
    assert np.all(np.abs(eff - 1) <= 0.03) and np.std(eff) > 0.01
    assert np.all(eff.max(axis=1) - eff.min(axis=1) > 0.0)
    p.step(np.full((20, 4), 4.0))
    np.testing.assert_allclose(p.delivered_thrust(), 4.0 * eff, rtol=1e-12)  # ideal rotors: eta c


def test_esc_rotor_steady_state_is_the_command_but_its_step_response_is_not_a_lag():
    """x_sp = sqrt(c), x' = w (x_sp - x), T = x^2: from rest T(t) = c (1 - e^{-wt})^2; steady T = c."""
    c, w = 3.0, 15.0
    got = {}
    for model in ("lag", "esc"):
        p = plant("realistic", plant={"rotor_model": model})  # on the floor, below the weight: it stays there
        thrust = []
        for _ in range(1000):
            p.step(np.full((1, 4), c))
            thrust.append(p.delivered_thrust()[0, 0])
        got[model] = np.array(thrust)
    t = STEP * np.arange(1, 1001)
    np.testing.assert_allclose(got["esc"], c * (1 - np.exp(-w * t)) ** 2, atol=1e-6)
    np.testing.assert_allclose(got["lag"], c * (1 - np.exp(-w * t)), atol=1e-6)
    assert got["esc"][-1] == pytest.approx(c, rel=1e-5)  # 2 s: steady, as the companion's model says
    # At one time constant the ESC rotor has 40 % of the step where the linear lag has 63 %.
    k = int(round(1 / w / STEP)) - 1
    assert got["esc"][k] / c == pytest.approx(0.40, abs=0.01) and got["lag"][k] / c == pytest.approx(0.63, abs=0.01)
    # Around a steady command the small-signal thrust lag is w again: a 1 % step settles like the linear lag.
    r = Rotors(w, "esc")
    x = np.full((1, 4), r.state_for(c))
    sp = r.setpoint(np.full((1, 4), 1.01 * c))
    for _ in range(int(round(1 / w / STEP))):
        x = x + STEP * r.derivative(x, sp)
    assert (r.thrust(x)[0, 0] - c) / (0.01 * c) == pytest.approx(1 - np.exp(-1), abs=0.02)


def test_battery_sag_lowers_the_attainable_thrust_over_a_flight():
    settings = BatterySettings(capacity=0.4)  # a small battery: half drawn in 400 steps at full thrust
    p = plant("ideal", plant={"initial_position": [0.0, 0.0, 50.0]},
              battery={"enabled": True, "capacity": settings.capacity})
    full = []
    for _ in range(400):
        p.step(np.full((1, 4), 10.0))  # full scale all the time
        full.append(p.delivered_thrust()[0].copy())
    full = np.array(full)
    assert full[0, 0] == pytest.approx(10.0, rel=1e-3)
    assert np.all(np.diff(full[:, 0]) < 0)  # falls every step
    v = p.battery.voltage[0]
    assert full[-1, 0] == pytest.approx(10.0 * (v / settings.v_full) ** 2, rel=1e-12)
    assert 0.8 < full[-1, 0] / full[0, 0] < 0.9
    # Energy: the rotors' ideal power T^1.5 / sqrt(2 rho A) over the efficiency, summed over the steps.
    ideal = np.sqrt(2 * settings.air_density * np.pi * 0.127**2)
    energy = np.sum(full**1.5) / ideal / settings.efficiency * STEP
    assert p.battery.drawn[0] == pytest.approx(energy, rel=2e-3)
    # Once the capacity is drawn the voltage holds at v_empty.
    b = Battery(1, settings, 0.127)
    b.step(np.full((1, 4), 10.0), 1e3)
    assert b.voltage[0] == settings.v_empty
    # The lab battery over a 60 s hover: a few per cent.
    lab = Battery(1, BatterySettings(), 0.127)
    for _ in range(60):
        lab.step(np.full((1, 4), 1.79 * 9.81 / 4), 1.0)
    assert 0.93 < lab.factor[0, 0] < 0.97


def test_ground_effect_raises_thrust_near_the_floor_and_vanishes_above_a_rotor_diameter():
    R = 0.127
    ge = GroundEffect(R, rotor_height=0.0)
    gain = ge.gain(np.array([0.0, R / 2, R, 2 * R, 4 * R, 10 * R]))
    assert gain[0] == gain[1] == pytest.approx(4 / 3)  # clamped at z_r = R/2
    assert gain[2] == pytest.approx(1 / (1 - 1 / 16))
    assert gain[3] < 1.02 and gain[4] < 1.005 and gain[5] < 1.001
    assert np.all(np.diff(gain[1:]) < 0)
    # In the lab profile's plant, the same rotor state gives more thrust on the floor than at 1 m.
    p = plant("lab", seeds=[1, 1], plant={"vehicle_draw": 0, "initial_position": [0.0, 0.0, 0.0]})
    p.state[1, 2] = 1.0
    p.state[:, ROTORS] = p.rotors.state_for(4.0)
    t = p.delivered_thrust()
    zr = 0.2  # rotor_height of configs/sitl/lab.toml
    assert t[0, 0] / t[1, 0] == pytest.approx((1 - (R / (4 * 1.2)) ** 2) / (1 - (R / (4 * zr)) ** 2), rel=1e-9)


# ------------------------------------------------------------------ the link


def test_gilbert_elliott_drops_at_the_configured_rate_in_bursts_of_the_configured_length():
    rate, burst = 0.05, 4.0
    chain = GilbertElliott(UniformStreams(list(range(40)), 4, 1), rate, burst)
    lost = np.array([chain.step() for _ in range(5000)])  # (frames, vehicles)
    assert lost.mean() == pytest.approx(rate, rel=0.1)
    starts = np.sum(lost[1:] & ~lost[:-1]) + np.sum(lost[0])
    assert lost.sum() / starts == pytest.approx(burst, rel=0.1)
    assert GilbertElliott.check(0.6, 1.0) is not None and GilbertElliott.check(0.6, 1.5) is None


def test_a_dropped_frame_is_not_delivered_and_the_pose_stands_still():
    p = plant("realistic", seeds=[1, 2], plant={"initial_position": [0.0, 0.0, 3.0]},
              mocap={"drop_rate": 0.1, "drop_burst": 2.0})
    seen, fresh = [], []
    for _ in range(2000):
        seen.append(p.measurement()[0].copy())
        fresh.append(p.pose_delivered().copy())
        p.step(np.full((2, 4), 4.0))  # falling: every true pose differs from the last
    seen, fresh = np.array(seen), np.array(fresh)
    assert (~fresh).mean() == pytest.approx(0.1, abs=0.03)
    moved = np.any(seen[1:] != seen[:-1], axis=2)
    # A dropped frame repeats the last delivered pose (after the start, where the sample of step 0 is repeated
    # for the 3 steps of latency, as without drops).
    np.testing.assert_array_equal(moved[4:], fresh[5:])


def test_latency_jitter_spreads_the_delay_around_its_mean_and_keeps_the_order():
    latency, jitter = 0.005, 0.002
    p = plant("realistic", seeds=list(range(10)), plant={"initial_position": [0.0, 0.0, 50.0]},
              mocap={"latency": latency, "latency_jitter": jitter, "position_sigma": 0.0})
    assert (p.mocap.delay_steps, p.mocap.max_delay_steps) == (2, 4)
    z_true, z_seen, fresh = [], [], []
    for _ in range(1500):
        z_true.append(p.state[:, 2].copy())
        z_seen.append(p.measurement()[0][:, 2].copy())
        fresh.append(p.pose_delivered().copy())
        p.step(np.zeros((10, 4)))  # free fall: z tells which step a sample is of
    z_true, z_seen, fresh = np.array(z_true), np.array(z_seen), np.array(fresh)
    ages = []
    for k in range(200, 1500):
        for i in np.flatnonzero(fresh[k]):
            j = np.flatnonzero(z_true[:, i] == z_seen[k, i])
            assert len(j) == 1
            ages.append(k - j[0])
    ages = np.array(ages)
    assert set(ages) <= {2, 3, 4} and set(ages) >= {2, 3, 4}
    # Uniform latency in 3..7 ms, ceiled to 2 ms steps, the newest kept: the mean age stays near 5 ms.
    assert ages.mean() * STEP == pytest.approx(latency, abs=0.001)
    assert np.all(np.diff(z_seen[200:], axis=0) <= 0)  # never an older sample after a newer one
    assert 0.1 < (~fresh[200:]).mean() < 0.5  # steps without a new frame


def test_outliers_appear_at_the_configured_rate_off_by_the_configured_distance():
    rate, distance = 0.01, 0.03
    p = plant("ideal", seeds=list(range(20)), plant={"initial_position": [0.0, 0.0, 1.0]},
              mocap={"outlier_rate": rate, "outlier_distance": distance, "outlier_angle_deg": 2.0})
    hover = np.full((20, 4), 1.79 * 9.81 / 4)
    offsets, angles = [], []
    for _ in range(2000):
        position, eta1 = p.measurement()
        offsets.append(np.linalg.norm(position - p.state[:, 0:3], axis=1))
        angles.append(np.linalg.norm(eta1 - p.state[:, 6:9], axis=1))
        p.step(hover)
    offsets, angles = np.array(offsets), np.array(angles)
    hit = offsets > 1e-9
    assert hit.mean() == pytest.approx(rate, rel=0.2)
    np.testing.assert_allclose(offsets[hit], distance, rtol=1e-9)
    np.testing.assert_allclose(angles[hit], np.deg2rad(2.0), rtol=1e-9)
    assert np.mean(hit[1:][hit[:-1]]) < 0.05  # for one frame: the next one is clean (unless an outlier itself)
    assert p.mocap.outliers.count.sum() == hit.sum()


def test_a_dropped_frame_is_not_sent_and_the_lockstep_plant_flies_on(plant, mav_peer, tmp_path):
    """A real plant process: a link that drops 20 % of frames sends 20 % fewer poses, never waits for their
    answers, logs every step, and counts them."""
    profile = tmp_path / "lossy.toml"
    profile.write_text('[plant]\nbase = "realistic"\n[mocap]\ndrop_rate = 0.2\ndrop_burst = 2.0\n')
    log = tmp_path / "truth.csv"
    child, port = plant("--profile", str(profile), "--duration", "0.4", "--log", str(log), "--idle-timeout", "10")
    me = mav_peer(wire.COMPANION_SYSID, wire.COMPANION_COMPID)
    me.target = (LOOPBACK, port)
    me.send(wire.actuator_message(wire.NO_POSE_USEC, np.zeros(4), False, True))
    stamps: set[int] = set()
    deadline = time.monotonic() + 20
    while time.monotonic() < deadline:
        try:
            pose, _ = me.recv(lambda m: m.get_type() in ("ATT_POS_MOCAP", "HEARTBEAT"), timeout=2)
        except TimeoutError:
            break
        if pose.get_type() == "HEARTBEAT":
            if pose.system_status == wire.FLIGHT_OVER_STATUS:
                break
            continue
        if pose.time_usec not in stamps:
            stamps.add(pose.time_usec)
            me.send(wire.actuator_message(pose.time_usec, np.full(4, 0.3), True, True))
    assert child.wait(10) == 0, child.output
    steps = 200
    dropped = counters(last_line(child.output, "poses_dropped="))["poses_dropped"]
    assert len(stamps) + dropped == steps
    assert 0.1 * steps < dropped < 0.3 * steps
    assert len(read_truth(log)["t"]) == steps
    gaps = np.diff(sorted(stamps))
    assert gaps.max() > 2000  # missing stamps: the frames were not sent
