"""The diagnoser in the loop: a short faulty flight on the realistic profile with the committed bounds
(configs/diagnoser/helix47_gusts.toml), the refusals without valid bounds, and the `qfc calibrate` /
`qfc report fd` verbs."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.cli import main
from qfc.config import ConfigError
from qfc.diagnosers.bounds import load_calibration
from qfc.loop import FlightStack, companion_config
from qfc.scenario import load_scenario
from qfc.sim import simulate
from qfc.studies.fd_flights import fly

ONSET, END = 8.0, 14.0


@pytest.fixture(scope="module")
def faulty_flight():
    faults = [{"rotor": 1, "loe": 0.2, "at": ONSET, "until": END}]
    return fly("fd_nominal", seed=21, duration=18.0, plant_overrides={"faults": faults})


def test_fault_is_detected_isolated_and_identified(faulty_flight):
    f = faulty_flight
    t = f.t
    assert np.all(f.gamma[(t >= ONSET) & (t < END), 0] == pytest.approx(0.2))
    assert not f.alarms[t < ONSET].any() and not f.detected[t < ONSET].any()
    t_on = t[np.flatnonzero(f.alarms[:, 0])[0]]
    assert ONSET < t_on <= ONSET + 0.5  # thesis: 0.42 s
    assert not f.alarms[:, 1:].any()  # rotors 2, 3, 4 never
    on = (t >= ONSET + 1.5) & (t < END)
    assert f.alarms[on, 0].all()
    assert np.mean(f.loe_estimate[on, 0]) == pytest.approx(0.2, abs=0.04)
    # After the end: A_1 falls once the 1 s window has forgotten the fault (the observer's return, about
    # |chi_theta| / k3 = 7.3 / 11 = 0.7 s, + the window 1 s + persistence 0.2 s), and stays down.
    off = np.flatnonzero((t >= END) & ~f.alarms[:, 0])
    assert off.size and t[off[0]] - END <= 2.5
    assert not f.alarms[t >= t[off[0]], 0].any()
    assert np.all(f.loe_estimate[t >= t[off[0]], 0] == 0.0)


def test_diagnoser_refuses_to_start_without_bounds(params):
    cfg, src = companion_config("baseline", {"diagnoser": {"type": "reduced_ftsmo"}})
    with pytest.raises(ConfigError, match="qfc calibrate"):
        FlightStack(cfg, src, params)
    cfg, src = companion_config("baseline", {"diagnoser": {"type": "reduced_ftsmo", "bounds": "no_such_bounds"}})
    with pytest.raises(ConfigError, match=r"no bounds file .*qfc calibrate"):
        FlightStack(cfg, src, params)


def test_diagnoser_refuses_bounds_calibrated_with_other_settings(params):
    same = load_calibration("helix47_gusts", "test").settings["delta"]
    cfg, src = companion_config("baseline", {"diagnoser": {"type": "reduced_ftsmo", "bounds": "helix47_gusts",
                                                          "delta": same, "window": 0.5}})
    with pytest.raises(ConfigError, match="window: 0.5 differs"):
        FlightStack(cfg, src, params)


def test_bounds_warn_when_the_companion_differs(params, capsys):
    from qfc.studies.fd_flights import companion_of

    cfg = companion_of("fd_nominal")  # the companion helix47_gusts was calibrated with
    assert FlightStack(cfg, "fd_nominal", params).warnings == []
    cfg["position_controller"] = dict(cfg["position_controller"], kp=[4.0, 4.0, 12.0])
    stack = FlightStack(cfg, "fd_nominal", params)
    assert len(stack.warnings) == 1 and "position_controller.kp" in stack.warnings[0]
    assert "qfc: warning:" in capsys.readouterr().err


def test_calibrate_records_the_companion(tmp_path, params):
    out = tmp_path / "bounds.toml"
    assert main(["calibrate", "fd_nominal", "--flights", "1", "--duration", "5.2", "--out", str(out)]) == 0
    cal = load_calibration(str(out), "test")
    assert cal.companion["position_controller.kp"] == [3.0, 3.0, 12.0]
    assert cal.companion["observer.delta_eta"] == 30.0 and "diagnoser.type" not in cal.companion


def test_unknown_diagnoser_key_names_the_key(params):
    cfg, src = companion_config("baseline", {"diagnoser": {"type": "reduced_ftsmo", "bounds": "helix47_gusts",
                                                          "windwo": 1.0}})
    with pytest.raises(ConfigError, match="windwo"):
        FlightStack(cfg, src, params)


def test_calibrate_writes_bounds_the_diagnoser_accepts(tmp_path, params, capsys):
    out = tmp_path / "bounds.toml"
    assert main(["calibrate", "fd_nominal", "--flights", "1", "--duration", "7", "--margin", "0.25",
                 "--out", str(out)]) == 0
    cal = load_calibration(str(out), "test")
    assert cal.margin == 0.25
    assert np.allclose(cal.bounds.lower, 1.25 * np.minimum(cal.observed_lower, 0), rtol=1e-4)
    assert np.allclose(cal.bounds.upper, 1.25 * np.maximum(cal.observed_upper, 0), rtol=1e-4)
    assert np.all(cal.bounds.D > 0) and np.all(cal.bounds.D < 1.0)
    assert "margin 0.25" in capsys.readouterr().out
    # A faulty scenario cannot be used for calibration.
    assert main(["calibrate", "fd_thesis", "--flights", "1", "--out", str(tmp_path / "x.toml")]) == 2


def test_report_fd_prints_tables_and_saves_figures(tmp_path, capsys):
    assert load_scenario("fd_thesis").plant_overrides["faults"][0]["at"] == 15.0
    assert main(["report", "fd", "fd_thesis", "--seeds", "1", "--seed0", "31", "--duration", "17",
                 "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "onset rotor 1 at 15.00 s: isolated in 1/1 flights" in text
    assert "false alarms 0" in text
    for name in ("fig13_residuals", "fig14_detection", "fig15_isolation", "fig16-17_identification_rotor1",
                 "fig18_loe_error"):
        assert (tmp_path / f"{name}.png").stat().st_size > 10_000


def test_simulate_with_diagnoser_fills_the_tick_record():
    seen = []
    simulate("fd_nominal", duration=0.1, on_tick=lambda r, p: seen.append(r.diagnosis))
    assert len(seen) == 50 and all(d is not None and d.residuals.shape == (1, 4) for d in seen)
