"""Fault injection into the real plant process: `qfc inject` (a subprocess, as a user would run it) changes
the delivered thrust in the truth log; out-of-range requests are refused with a reason and change nothing;
with nothing listening, `qfc inject` exits non-zero with a clear message."""

from __future__ import annotations

import time

import numpy as np
import pytest

from qfc.cli import main as qfc_main
from qfc.procs import Child
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from sitl.truthlog import read_truth
from tests.support import LOOPBACK, free_udp_port, run_qfc


def rows(log) -> int:
    try:
        with open(log) as f:
            return sum(1 for _ in f) - 1
    except FileNotFoundError:
        return 0


def test_injected_loe_changes_the_delivered_thrust(plant, children, tmp_path):
    log = tmp_path / "truth.csv"
    sitl, port = plant("--scenario", "hover", "--duration", "12", "--log", str(log))
    address = f"{LOOPBACK}:{port}"
    # Small losses, so that the flight stays near hover and the thrust ratios are clean: the baseline companion
    # does not ride out a 20 % step on rotor 1 (x off by 2.5 m after 2 s; a finding, not this test's subject).
    staged = run_qfc(["inject", "loe", "--rotor", "1", "--value", "0.1", "--at", "4", "--until", "7",
                      "--plant", address], timeout=30)
    assert staged.returncode == 0, staged.stdout + staged.stderr
    assert staged.stdout.count("accepted") == 3 and "REFUSED" not in staged.stdout
    fly = Child(["fly", "--scenario", "hover", "--duration", "12", "--plant", address], echo=False)
    children.append(fly)
    deadline = time.monotonic() + 60
    while rows(log) < 2000 and time.monotonic() < deadline:  # mid-flight: t >= 4 s in the truth log
        time.sleep(0.05)
    now = run_qfc(["inject", "loe", "--rotor", "2", "--value", "0.05", "--plant", address], timeout=30)
    assert now.returncode == 0, now.stdout + now.stderr
    assert "PARAM LOE2 = 0.05: accepted (plant holds 0.05)" in now.stdout
    assert sitl.wait(60) == 0 and fly.wait(30) == 0, sitl.output + fly.output

    truth = read_truth(log)
    t = truth["t"]
    window = (t >= 4.0) & (t < 7.0)
    np.testing.assert_allclose(truth["gamma1"][window], 0.1, atol=1e-6)  # float32 on the wire
    assert np.all(truth["gamma1"][~window] == 0.0)
    # The loss scales the delivered thrust, not the command: T_del = (1 - gamma) T_rotor, the rotor lagging
    # T_cmd at 15 rad/s (so the ratio is 0.9 up to the lag while the command moves).
    flying = (t > 2.0) & (truth["T_cmd1"] > 1.0)  # airborne, and a ratio well defined
    assert flying.mean() > 0.7
    ratio1 = truth["T_del1"][flying] / truth["T_cmd1"][flying]
    t, window = t[flying], window[flying]
    assert np.median(ratio1[window & (t > 4.5)]) == pytest.approx(0.9, abs=0.02)
    assert np.median(ratio1[~window & (t < 3.9)]) == pytest.approx(1.0, abs=0.02)
    # The mid-flight injection: a single step from 0 to 0.05, after t = 4 s.
    gamma2 = truth["gamma2"]
    assert np.all(gamma2[truth["t"] < 4.0] == 0.0) and gamma2[-1] == pytest.approx(0.05, abs=1e-6)
    assert np.all((gamma2 == 0.0) | np.isclose(gamma2, 0.05, atol=1e-6)) and np.all(np.diff(gamma2) >= 0)
    assert np.median((truth["T_del2"] / truth["T_cmd2"])[-500:]) == pytest.approx(0.95, abs=0.02)
    assert np.all(truth["gamma3"] == 0.0) and np.all(truth["gamma4"] == 0.0)
    # The companion flew on: it was still near the hover point after the faults.
    assert abs(truth["z"][-1] - 0.7) < 0.05


def test_inject_without_a_plant_exits_non_zero_with_a_clear_message():
    port = free_udp_port()
    start = time.monotonic()
    result = run_qfc(["inject", "loe", "--rotor", "1", "--value", "0.2", "--plant", f"{LOOPBACK}:{port}",
                      "--timeout", "0.5"], timeout=30)
    assert result.returncode == 2
    assert f"no answer from a plant at {LOOPBACK}:{port} within 0.5 s" in result.stdout
    assert time.monotonic() - start < 20


def inject(capsys, *args: str) -> tuple[int, str]:
    """`qfc inject ARGS` in this process (the same code path as the command line, without its start-up)."""
    rc = qfc_main(["inject", *args])
    return rc, capsys.readouterr().out


def read_param(peer, name: str) -> float:
    peer.send(mavlink2.MAVLink_param_request_read_message(wire.PLANT_SYSID, wire.PLANT_COMPID, name.encode(), -1))
    msg, _ = peer.recv(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == name, timeout=5)
    return msg.param_value


def test_out_of_range_injections_are_refused_with_a_reason(plant, mav_peer, capsys):
    sitl, port = plant("--scenario", "hover", "--duration", "1", "--idle-timeout", "60")
    address = f"{LOOPBACK}:{port}"
    gcs = mav_peer(wire.GCS_SYSID, wire.GCS_COMPID)
    gcs.target = (LOOPBACK, port)

    rc, out = inject(capsys, "loe", "--rotor", "1", "--value", "0.25", "--plant", address)
    assert rc == 0 and "accepted (plant holds 0.25)" in out
    for value in ("1.5", "-0.1"):
        rc, out = inject(capsys, "loe", "--rotor", "1", "--value", value, "--plant", address)
        assert rc == 1, out
        assert "REFUSED (plant holds 0.25)" in out and "plant says: LOE1 refused" in out and "[0, 1]" in out
    assert read_param(gcs, "LOE1") == pytest.approx(0.25)

    rc, out = inject(capsys, "loe", "--rotor", "2", "--value", "0.2", "--at", "5", "--until", "3", "--plant", address)
    assert rc == 1 and "PARAM LOE2_END = 3: REFUSED" in out and "plant says: LOE2_END refused" in out, out
    assert "LOE2_VAL" not in out  # nothing committed after a refusal
    assert read_param(gcs, "LOE2_END") == -1.0
    # A negative start time: `qfc inject` refuses it itself now (one line naming --at, exit 2); the plant, asked
    # directly, refuses it too.
    with pytest.raises(SystemExit) as exc:
        inject(capsys, "loe", "--rotor", "3", "--value", "0.2", "--at", "-2", "--plant", address)
    assert exc.value.code == 2 and "argument --at" in capsys.readouterr().err
    gcs.send(mavlink2.MAVLink_param_set_message(wire.PLANT_SYSID, wire.PLANT_COMPID, b"LOE3_AT", -2.0,
                                                mavlink2.MAV_PARAM_TYPE_REAL32))
    msg, _ = gcs.recv(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "LOE3_AT", timeout=5)
    assert msg.param_value == 0.0

    # PARAM_SET of a value that is not finite, straight from a ground station.
    gcs.send(mavlink2.MAVLink_param_set_message(wire.PLANT_SYSID, wire.PLANT_COMPID, b"LOE4", float("nan"),
                                                mavlink2.MAV_PARAM_TYPE_REAL32))
    msg, _ = gcs.recv(lambda m: m.get_type() == "PARAM_VALUE" and m.param_id == "LOE4", timeout=5)
    assert msg.param_value == 0.0

    # MAV_CMD_INJECT_FAILURE out of range: NACK and a STATUSTEXT that says why.
    for unit, ftype, instance, result in [
        (mavlink2.FAILURE_UNIT_SYSTEM_MOTOR, mavlink2.FAILURE_TYPE_OFF, 7, mavlink2.MAV_RESULT_DENIED),
        (mavlink2.FAILURE_UNIT_SYSTEM_MOTOR, mavlink2.FAILURE_TYPE_OFF, 0, mavlink2.MAV_RESULT_DENIED),
        (mavlink2.FAILURE_UNIT_SYSTEM_MOTOR, mavlink2.FAILURE_TYPE_OFF, 1.5, mavlink2.MAV_RESULT_DENIED),
        (mavlink2.FAILURE_UNIT_SENSOR_GPS, mavlink2.FAILURE_TYPE_OFF, 1, mavlink2.MAV_RESULT_UNSUPPORTED),
        (mavlink2.FAILURE_UNIT_SYSTEM_MOTOR, mavlink2.FAILURE_TYPE_SLOW, 1, mavlink2.MAV_RESULT_UNSUPPORTED),
    ]:
        gcs.send(mavlink2.MAVLink_command_long_message(wire.PLANT_SYSID, wire.PLANT_COMPID,
                                                       mavlink2.MAV_CMD_INJECT_FAILURE, 0, unit, ftype, instance,
                                                       0, 0, 0, 0))
        text, _ = gcs.recv(lambda m: m.get_type() == "STATUSTEXT", timeout=5)
        ack, _ = gcs.recv(lambda m: m.get_type() == "COMMAND_ACK", timeout=5)
        assert ack.command == mavlink2.MAV_CMD_INJECT_FAILURE and ack.result == result, (instance, ack, text)
        assert text.text, "a refusal says why"

    rc, out = inject(capsys, "off", "--rotor", "3", "--plant", address)
    assert rc == 0 and "INJECT_FAILURE off rotor 3: ACCEPTED" in out, out
    rc, out = inject(capsys, "clear", "--plant", address)
    assert rc == 0 and "ACCEPTED" in out, out
    assert read_param(gcs, "LOE1") == 0.0  # clear removes every fault
    assert sitl.proc.poll() is None  # the plant is still waiting for a companion, alive


@pytest.mark.parametrize("instance", [float("nan"), float("inf")])
def test_a_motor_instance_that_is_not_a_number_is_denied_not_a_crash(plant, mav_peer, instance):
    """Found by tools/fuzz_links.py: INJECT_FAILURE with NaN or inf as the motor instance made the plant raise
    (int(nan)) and exit with a traceback. It is denied like any other bad instance, and the plant flies on."""
    sitl, port = plant("--scenario", "hover", "--duration", "2", "--idle-timeout", "60")
    gcs = mav_peer(wire.GCS_SYSID, wire.GCS_COMPID)
    gcs.target = (LOOPBACK, port)
    gcs.send(mavlink2.MAVLink_command_long_message(wire.PLANT_SYSID, wire.PLANT_COMPID,
                                                   mavlink2.MAV_CMD_INJECT_FAILURE, 0,
                                                   mavlink2.FAILURE_UNIT_SYSTEM_MOTOR, mavlink2.FAILURE_TYPE_OFF,
                                                   instance, 0, 0, 0, 0))
    msg, _ = gcs.recv(lambda m: m.get_type() == "COMMAND_ACK", timeout=5)
    assert msg.result == mavlink2.MAV_RESULT_DENIED
    time.sleep(0.2)
    assert sitl.proc.poll() is None, sitl.output[-2000:]
