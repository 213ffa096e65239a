"""Fault tolerance over the wire: plant and companion as two processes on loopback.

- A rotor switched off in flight: the companion gives it up within 0.5 s, says so, and the vehicle stays up.
- ``qfc land`` (MAV_CMD_NAV_LAND to the companion's GCS port): accepted, the vehicle lands, rotors spun down.
- The /supervisor telemetry key carries its documented fields.
"""

from __future__ import annotations

import re
import time

import numpy as np

from qfc.procs import Child
from sitl.truthlog import read_truth
from tests.support import free_udp_port, run_qfc

FAIL_AT = 50.0


def test_a_rotor_switched_off_in_flight_is_given_up_and_the_vehicle_stays_up(plant, children, tmp_path):
    # Case 1 (ideal profile, disturbances (74), which make (69a) hold for rotor 1, rotor 1 off at 50 s) on a
    # vehicle with 15 N rotors: with the assumed 10 N, two rotors cannot carry m (g - d_z) (`qfc report ftc`).
    scenario = tmp_path / "rotor_off.toml"
    scenario.write_text('[scenario]\nbase = "ftc_case1"\nduration = 56.0\n\n[plant]\nvehicle = "qball2_t15"\n\n'
                        '[vehicle]\nname = "qball2_t15"\n')
    log = tmp_path / "truth.csv"
    sitl, port = plant("--scenario", str(scenario), "--log", str(log))
    fly = Child(["fly", "--scenario", str(scenario), "--plant", f"127.0.0.1:{port}"], echo=False)
    children.append(fly)
    assert sitl.wait(240) == 0, sitl.output[-2000:]
    assert fly.wait(30) == 0, fly.output[-2000:]
    given_up = [m for m in (re.search(r"\[fly t=\s*([\d.]+)\] mode rotor_failure: rotor (\d) given up", ln)
                            for ln in fly.lines) if m]
    assert given_up, fly.output[-2000:]
    t_engaged, rotor = float(given_up[0].group(1)), int(given_up[0].group(2))
    assert rotor == 1 and 0.0 <= t_engaged - FAIL_AT <= 0.5
    truth = read_truth(log)
    after = truth["t"] >= FAIL_AT
    tilt = np.rad2deg(np.maximum(np.abs(truth["phi"]), np.abs(truth["theta"])))
    assert truth["t"][-1] > 55.5
    assert tilt[after].max() < 45.0
    assert truth["z"][after].min() > 1.5  # the helix (73) flies at 3 m; the floor is at -1 m
    assert np.all(truth["on_ground"][after] == 0)
    assert abs(truth["r"][-500:]).mean() > 1.0  # yaw given up: the vehicle spins
    assert np.all(truth["T_cmd1"][truth["t"] > t_engaged + 0.1] <= 1.0 + 1e-6)  # the failed rotor's small command


def test_qfc_land_lands_the_vehicle_over_the_gcs_port(plant, children, tmp_path):
    log = tmp_path / "truth.csv"
    sitl, port = plant("--scenario", "hover", "--duration", "45", "--log", str(log))
    gcs = free_udp_port()
    fly = Child(["fly", "--scenario", "hover", "--duration", "45", "--plant", f"127.0.0.1:{port}",
                 "--gcs-port", str(gcs)], echo=False)
    children.append(fly)
    fly.wait_for(re.compile(r"\[fly\] lockstep"), 30)
    time.sleep(2.0)  # lockstep runs faster than the wall clock: some seconds of sim time, the vehicle is up
    answer = run_qfc(["land", "--gcs", f"127.0.0.1:{gcs}", "--timeout", "3"], timeout=30)
    assert answer.returncode == 0 and "NAV_LAND: ACCEPTED" in answer.stdout, answer.stdout + answer.stderr
    assert sitl.wait(240) == 0, sitl.output[-1500:]
    assert fly.wait(30) == 0
    landing = [ln for ln in fly.lines if "mode emergency_landing: landing commanded (MAV_CMD_NAV_LAND" in ln]
    landed = [ln for ln in fly.lines if "mode landed: touchdown" in ln]
    assert landing and landed, fly.output[-2000:]
    truth = read_truth(log)
    t_landed = float(re.search(r"t=\s*([\d.]+)", landed[0]).group(1))
    end = truth["t"] > t_landed + 1.0
    assert np.all(truth["on_ground"][end] == 1) and np.all(truth["T_cmd1"][end] == 0.0)
    # A second land is refused: there is nothing left to land (exit 1, the reason printed).
    again = run_qfc(["land", "--gcs", f"127.0.0.1:{gcs}", "--timeout", "1"], timeout=30)
    assert again.returncode in (1, 2)


def test_qfc_land_without_a_companion_says_so():
    result = run_qfc(["land", "--gcs", f"127.0.0.1:{free_udp_port()}", "--timeout", "0.5"], timeout=30)
    assert result.returncode == 2 and "no answer" in result.stdout


def test_supervisor_telemetry_key_has_its_documented_fields():
    import qfc.sim as sim
    from qfc.ground import keys
    from qfc.sim import simulate
    from tests.test_telemetry_publisher import FakeSink, _telemetry

    sink = FakeSink()
    tele: list = []
    holder: list = []
    original = sim.FlightStack

    def capture(*a, **k):
        holder.append(original(*a, **k))
        return holder[0]

    def on_tick(rec, plant):
        if not tele:
            tele.append(_telemetry(holder[0], sink))
        tele[0](rec)

    sim.FlightStack = capture
    try:
        simulate("helix47_gusts", duration=1.0, on_tick=on_tick)
    finally:
        sim.FlightStack = original
    tele[0].close()
    got = sink.samples[keys.key("unit", "supervisor")]
    assert len(got) == 100
    assert set(got[0]) == set(keys.schema("supervisor")["properties"])
    assert got[-1]["mode"] == "nominal" and got[-1]["failed_rotor"] == 0 and got[-1]["loe"] == [0.0] * 4
    assert got[-1]["fast_suspected"] == [False] * 4 and isinstance(got[-1]["fast_statistic"], float)
