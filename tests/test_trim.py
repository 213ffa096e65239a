"""The diagnoser learns a drawn vehicle's own trim in flight (qfc/diagnosers/fd.py, class Trim; issue 11).

A centre-of-mass offset (c_x, c_y) adds the torques (c_x u_z, -c_y u_z) (docs/realism.md); in the residuals (38) it
looks like apparent LOEs g = (-2 c_x, 2 c_x, 2 c_y, -2 c_y) / L on a vehicle whose four rotors carry the same
thrust. The diagnoser learns them over its trim window and diagnoses changes from them; a fault present from the
start leaves a trim no healthy rotor has (|g_i| > trim_limit) and is diagnosed as a fault. The flights fly
fd_nominal_lab's companion and bounds (configs/diagnoser/lab_draws.toml) with the link effects off (fast flights,
no frame lost) and a vehicle whose only spread is its centre of mass.
"""

from __future__ import annotations

import numpy as np
import pytest

from qfc.cli import vehicle_list
from qfc.config import ConfigError, Section
from qfc.diagnosers.bounds import check_settings, load_calibration
from qfc.diagnosers.fd import Trim, arm_time, read_settings
from qfc.diagnosers.isolation import identification_matrix
from qfc.model import load_vehicle, mixer_matrix
from qfc.studies.fd_flights import diagnoser_settings, flight_plan, fly, vehicles_text
from sitl.vehicle import VehicleSpread, draw_vehicles

DRAW = 3  # the lab draw whose trim looked like a 5-6 % loss on rotor 4 (docs/realism.md)
ONSET = 18.0
COM_ONLY = {"vehicle_spread": {"mass": 0.0, "inertia": 0.0, "damping": 0.0, "arm": 0.0, "K_tau": 0.0,
                               "rotor_efficiency": 0.0, "com_offset": 0.003},
            "mocap": {"latency_jitter": 0.0, "drop_rate": 0.0, "outlier_rate": 0.0}}


@pytest.fixture(scope="module")
def params():
    return load_vehicle()


def _settings(**changes) -> dict:
    table = {"type": "reduced_ftsmo", "trim": True, "trim_start": 1.0, "trim_end": 3.0, **changes}
    return read_settings(Section(table, "test", ("diagnoser",)))


def test_trim_fit_recovers_apparent_loes_and_a_common_rate(params):
    settings = _settings(drift_time=0.0)
    trim = Trim(params, 2, settings)
    M = mixer_matrix(params)
    g_true = np.array([[0.03, -0.03, 0.01, -0.01], [0.2, 0.0, 0.0, 0.05]])  # vehicle 1: rotor 1 out of range
    rate = np.array([0.001, 0.0])
    rng = np.random.default_rng(0)
    eta = np.zeros((2, 3))
    for k in range(2000):
        t = k * 0.002
        thrust = 4.4 + 0.3 * rng.standard_normal((2, 4))
        loss = (g_true + (rate * (t - 3.0))[:, None]) * thrust
        cc = np.cos(eta[:, 0]) * np.cos(eta[:, 1])
        # chi3 = d - zeta M f (38) with d = 0, f = g o T: what a vehicle whose rotors deliver (1 - g) T shows
        W_inv = np.linalg.inv(identification_matrix(params, cc))
        chi3 = -np.einsum("nij,nj->ni", W_inv, loss)
        trim.learn(t, chi3, eta, thrust)
    assert trim.learnt
    assert np.allclose(trim.g_fit, g_true, atol=1e-6)
    assert np.allclose(trim.rate_fit, rate, atol=1e-6)
    assert trim.out_of_range.tolist() == [[False] * 4, [True, False, False, False]]
    assert trim.g[1, 0] == 0.0 and trim.g[1, 3] == pytest.approx(0.05)  # the implausible rotor keeps the model
    # Applied: the trimmed residuals of the healthy vehicle are zero, the out-of-range rotor's loss stays.
    thrust = np.full((2, 4), 4.4)
    loss = g_true * thrust
    zeta = np.stack([np.full(2, 1.0 / params.mass)] + [np.full(2, j) for j in params.J_inv], axis=1)
    chi3 = -zeta * (loss @ M.T)
    trimmed, delivered = trim.apply(chi3, eta, thrust)
    assert np.allclose(trimmed[0], 0.0, atol=1e-6)
    assert np.allclose(trimmed[1], -zeta[1] * (np.array([0.2 * 4.4, 0, 0, 0]) @ M.T), atol=1e-6)
    assert np.allclose(delivered, (1.0 - trim.g) * thrust)


def test_arming_waits_for_the_trim_and_its_window(params):
    assert arm_time(_settings(start_time=2.0)) == 4.0  # trim_end 3 + window 1 > start_time
    assert arm_time(_settings()) == 5.0  # start_time 5 (the default) is later
    assert arm_time(read_settings(Section({"type": "reduced_ftsmo"}, "t", ("diagnoser",)))) == 5.0
    with pytest.raises(ConfigError, match="trim_end"):
        _settings(trim_start=3.0, trim_end=2.0)


def test_bounds_refuse_other_trim_settings_and_record_the_vehicles():
    cal = load_calibration("lab_draws", "test")
    assert cal.provenance["vehicles"] == list(range(1, 11))
    assert cal.provenance["profile"] == "lab"
    assert not set(cal.provenance["flight_seeds"]) & set(range(1, 21))  # apart from the evaluation seeds
    settings = diagnoser_settings("fd_nominal_lab")[0]
    check_settings(cal, settings, "test")
    with pytest.raises(ConfigError, match="trim_end"):
        check_settings(cal, dict(settings, trim_end=12.0), "test")
    # Files written before the trim existed measured untrimmed residuals: a trimmed diagnoser refuses them.
    with pytest.raises(ConfigError, match="trim"):
        check_settings(load_calibration("helix47_gusts", "test"), settings, "test")


def test_vehicle_lists_and_flight_plans():
    assert vehicle_list("1-3,7") == [1, 2, 3, 7]
    assert vehicles_text([1, 2, 3, 7, 9, 10]) == "1-3,7,9-10"
    assert flight_plan([11, 12], 2, 1) == ([1, 2, 3, 4], [11, 11, 12, 12])
    assert flight_plan(None, 3, 5) == ([5, 6, 7], None)


def _com_flight(faults: list[dict], duration: float):
    return fly("fd_nominal_lab", seed=7, duration=duration, plant_overrides={**COM_ONLY, "faults": faults},
               vehicle=DRAW)


@pytest.fixture(scope="module")
def late_fault():
    return _com_flight([{"rotor": 1, "loe": 0.2, "at": ONSET}], 20.0)


def test_a_centre_of_mass_offset_is_learnt_as_trim_not_raised(late_fault, params):
    f = late_fault
    c_x, c_y = draw_vehicles(params, [DRAW], VehicleSpread(**COM_ONLY["vehicle_spread"])).com_offset[0]
    expected = np.array([-2 * c_x, 2 * c_x, 2 * c_y, -2 * c_y]) / params.L
    assert np.abs(expected).max() > 0.01  # a trim the untrimmed diagnoser raised alarms on
    g = np.array(f.trim["g_fit"])
    # The differential parts are the offset's (the common part is the battery's sag over the window).
    assert g - g.mean() == pytest.approx(expected - expected.mean(), abs=0.006)
    assert f.trim["out_of_range"] == []
    settled = (f.t >= arm_time(diagnoser_settings("fd_nominal_lab")[0])) & (f.t < ONSET)
    assert not f.detected[settled].any() and not f.alarms[settled].any()


def test_a_fault_after_the_trim_is_isolated_and_identified(late_fault):
    f = late_fault
    after = f.t >= ONSET + 1.0
    assert f.alarms[after, 0].all() and not f.alarms[f.t >= ONSET][:, 1:].any()
    assert np.median(f.loe_estimate[after, 0]) == pytest.approx(0.2, abs=0.03)


def test_a_fault_present_from_the_start_is_reported_as_an_implausible_trim():
    f = _com_flight([{"rotor": 3, "loe": 0.25, "at": 0.0}], 17.0)
    assert f.trim["out_of_range"] == [3]
    assert f.trim["g_fit"][2] == pytest.approx(0.25, abs=0.04)
    late = f.t >= 16.0
    assert f.alarms[late, 2].all() and not f.alarms[late][:, [0, 1, 3]].any()
    assert np.median(f.loe_estimate[late, 2]) == pytest.approx(0.25, abs=0.04)


def test_calibrate_over_drawn_vehicles_records_them(tmp_path, capsys):
    from qfc.cli import main

    out = tmp_path / "b.toml"
    assert main(["calibrate", "fd_nominal_lab", "--vehicles", "2,5", "--flights", "1", "--seed0", "3001",
                 "--duration", "15", "--out", str(out)]) == 0
    cal = load_calibration(str(out), "test")
    assert cal.provenance["vehicles"] == [2, 5] and cal.provenance["flight_seeds"] == [3001, 3002]
    assert cal.provenance["profile"] == "lab" and cal.settings["trim"] is True
    text = out.read_text()
    assert "--vehicles 2,5" in text and "trim_end = 13  # s after the first pose" in text
    assert "vehicle 5" in capsys.readouterr().out
