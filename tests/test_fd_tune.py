"""tools/fd_tune.py: a replay of recorded diagnoser inputs is the in-loop diagnosis, sample for sample."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np

from qfc.diagnosers.bounds import load_calibration
from qfc.studies.fd_flights import diagnoser_settings, fly

ROOT = Path(__file__).resolve().parents[1]
spec = importlib.util.spec_from_file_location("fd_tune", ROOT / "tools" / "fd_tune.py")
fd_tune = importlib.util.module_from_spec(spec)
spec.loader.exec_module(fd_tune)

FAULTS = [{"rotor": 2, "loe": 0.25, "at": 6.0}]


def test_replay_equals_the_in_loop_diagnosis(tmp_path, monkeypatch):
    import qfc.scenario as scenario_module

    # fd_nominal with a fault from 6 s: the same plant overrides for the recording and the in-loop flight.
    real = scenario_module.load_scenario

    def with_fault(name):
        scn = real(name)
        scn.plant_overrides = dict(scn.plant_overrides, faults=FAULTS)
        return scn

    monkeypatch.setattr("qfc.sim.load_scenario", with_fault)
    fd_tune.record_one("fd_nominal", 21, 8.0, tmp_path)
    in_loop = fly("fd_nominal", seed=21, duration=8.0, plant_overrides={"faults": FAULTS})
    settings, bounds = diagnoser_settings("fd_nominal")
    rec = fd_tune.load_recordings(tmp_path)[0]
    replayed = fd_tune.replay_one(rec, settings, load_calibration(bounds, "test"))
    assert np.array_equal(replayed.gamma, in_loop.gamma) and replayed.gamma[-1, 1] == 0.25
    # Equal to rounding (1e-12 on residuals of order 10: the rotor model's floating-point path differs).
    assert np.allclose(replayed.filtered, in_loop.filtered, rtol=1e-9, atol=1e-9)
    assert np.array_equal(replayed.alarms, in_loop.alarms) and replayed.alarms[:, 1].any()
    assert np.allclose(replayed.loe_estimate, in_loop.loe_estimate, rtol=1e-9, atol=1e-9)


def test_replay_cli_refuses_observer_settings_without_nominal_flights(tmp_path):
    fd_tune.record_one("fd_nominal", 22, 5.2, tmp_path)
    run = subprocess.run([sys.executable, str(ROOT / "tools" / "fd_tune.py"), "replay", str(tmp_path),
                          "--set", "delta=[1, 10, 10, 0.2]"], capture_output=True, text=True, timeout=120)
    assert run.returncode == 2 and "--nominal" in run.stderr and "delta" in run.stderr
    ok = subprocess.run([sys.executable, str(ROOT / "tools" / "fd_tune.py"), "replay", str(tmp_path),
                         "--nominal", str(tmp_path), "--set", "delta=[1, 10, 10, 0.2]"],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    assert "replay of" in ok.stdout and "false alarms 0" in ok.stdout
