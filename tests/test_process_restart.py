"""Issue 10's process faults, the last two: kill -9 and restart of the companion, and the zenoh router killed
mid-flight. Real time (and one lockstep flight), the real plant and companion processes on loopback
(tests/process_faults.py); numbers from the plant's ground-truth log and the processes' output.

The physics every restart test is measured against (the hover scenario, configs/sitl/realistic.toml): the plant's
ESC timeout spins the rotors down ``command_timeout`` (0.1 s) after the last command; the rotors are a first-order
lag (15 rad/s), so from hover the thrust decays as exp(-15 t) and the vehicle falls z'' = -g (1 - exp(-15 t)):
from 0.7 m it reaches the floor 0.44 s after the spin-down, 0.54 s after the kill, at 3.6 m/s
(:func:`unpowered_drop`). A new `qfc fly` takes 0.45-0.85 s on a 2-core machine to start and say hello (up to
1.3 s on a loaded one), so an immediate restart usually picks the vehicle up from the floor; a standby companion
started beforehand takes over within 0.1 s + one 50 ms hello period of the kill and catches it a few cm lower.

The restart tests fly the baseline companion (configs/companion/baseline.toml): they are about the plant's binding
and the physics, not about fault detection. (While the default companion's diagnosers counted their ``start_time``
in sim time, 5 s, a companion started in the air armed them at once on unconverged observers: its fast estimator
named a healthy rotor 0.01-0.32 s after its first command and the supervisor gave it up within 1 s, 5 restarts in
5; qfc/diagnosers now counts it from the first pose, and the default companion caught the vehicle like the
baseline, 3 in 3.)
"""

from __future__ import annotations

import os
import re
import signal
import threading
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from qfc.ground.link import GroundLink
from qfc.ground.publisher import ZenohSink
from qfc.ground.session import RETRY, SessionSettings
from qfc.procs import Child
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from qfc.wire.signing import write_key
from sitl.plant import plant_config
from sitl.server import CommandGate
from sitl.truthlog import read_truth
from tests.ground_support import tcp_endpoint
from tests.process_faults import HOVER, mode_lines, start_realtime_hover
from tests.support import counters, last_line

PLANT = plant_config("realistic")  # the hover scenario's profile
KILL_AT = 7.0  # s of sim time: hovering at 0.7 m since about 5 s
SPARE_AT = 2.0  # s: the standby companion starts (it needs 0.85-4 s to say hello, by the machine; waited for)
RESTART_FLIGHT = 14.0  # s: a pick-up from the floor overshoots to 0.9 m and settles within 4 s
STANDBY_FLIGHT = 11.0
NO_KEY_FLIGHT = 13.0  # the restarted companion says hello 1-4 s after the kill (by the machine), then is refused
REBOUND = re.compile(r"companion re-bound: (\S+) -> (\S+) ")
BOUND = re.compile(r"companion (\S+); wire:")
SITL_TIME = re.compile(r"\[sitl t=\s*([\d.]+)\]")


def unpowered_drop(tau, omega: float = PLANT.rotor_bandwidth, g: float = PLANT.vehicle.g):
    """Height (m) lost ``tau`` s after the rotors of a hovering vehicle were commanded to zero: the thrust decays
    as exp(-omega tau) (the plant's first-order rotor lag), z'' = -g (1 - exp(-omega tau))."""
    tau = np.maximum(np.asarray(tau, dtype=float), 0.0)
    return g * (tau**2 / 2 - tau / omega + (1 - np.exp(-omega * tau)) / omega**2)


def fall_time(height: float) -> float:
    """Seconds from the spin-down until a vehicle hovering at ``height`` reaches the floor."""
    lo, hi = 0.0, 5.0
    for _ in range(60):
        mid = (lo + hi) / 2
        lo, hi = (mid, hi) if unpowered_drop(mid) < height else (lo, mid)
    return hi


FALL = fall_time(HOVER[2])  # 0.44 s


def key_args(folder: Path) -> tuple[str, str]:
    path = folder / "mavlink.key"
    write_key(path)
    return ("--key", str(path))


@pytest.fixture
def hover_flight(tmp_path):
    """Factory of real-time hover flights (tests/process_faults.py); every process they start, spares and
    killed companions included, is stopped at teardown, also on failure."""
    made = []

    def start(duration: float, **kw):
        flight = start_realtime_hover(tmp_path / f"truth{len(made)}.csv", duration, **kw)
        made.append(flight)
        return flight

    yield start
    for flight in made:
        flight.stop()


def thrust(truth: dict[str, np.ndarray]) -> np.ndarray:
    """Collective commanded thrust (N) the plant flew at each row."""
    return np.column_stack([truth[f"T_cmd{i}"] for i in range(1, 5)]).sum(axis=1)


SIM_LAG = 0.5  # s: the plant's sim time may lag the wall clock the tests kill on (it pauses when it stalls)


def takeover_times(truth: dict[str, np.ndarray], t_kill: float, min_rows: int = 5) -> tuple[float, float | None]:
    """(the first row of the first run of zero thrust, ``min_rows`` plant steps (10 ms) or longer, from about the
    kill on: the ESC timeout, the first row after that run: the new companion's first command flown, None if
    never)."""
    t, T = truth["t"], thrust(truth)
    zero = (T == 0.0) & (t >= t_kill - SIM_LAG)
    starts = [i for i in np.flatnonzero(zero) if zero[i:i + min_rows].all() and (i == 0 or not zero[i - 1])]
    assert starts, "the rotors never spun down after the kill"
    spun = starts[0]
    back = np.flatnonzero((np.arange(len(t)) > spun) & (T > 0.0))
    return float(t[spun]), (float(t[back[0]]) if back.size else None)


def unpowered_height(truth: dict[str, np.ndarray], i: int, tau) -> np.ndarray:
    """The height ``tau`` s after row ``i`` if no thrust were commanded from row ``i`` on: from that row's height,
    vertical speed and delivered thrust (its vertical part), decaying with the rotor lag; level on the floor once
    it gets there. (From hover this is HOVER[2] - unpowered_drop(tau).)"""
    omega, g, m = PLANT.rotor_bandwidth, PLANT.vehicle.g, PLANT.vehicle.mass
    tau = np.maximum(np.asarray(tau, dtype=float), 0.0)
    delivered = sum(truth[f"T_del{k}"][i] for k in range(1, 5))
    lift = delivered * np.cos(truth["phi"][i]) * np.cos(truth["theta"][i]) / m
    lag = tau / omega - (1 - np.exp(-omega * tau)) / omega**2  # the integral, twice, of exp(-omega tau)
    z = truth["z"][i] + truth["vz"][i] * tau - g * tau**2 / 2 + lift * lag
    floor = np.flatnonzero(z <= PLANT.floor)
    if floor.size:
        z[floor[0]:] = PLANT.floor
    return z


def check_hovering(truth: dict[str, np.ndarray], t_spin: float) -> None:
    """The precondition of every restart test: over the second before the spin-down the old companion hovered
    (a loaded machine can wreck a real-time flight before any fault: then the numbers here mean nothing)."""
    rows = (truth["t"] >= t_spin - 1.0) & (truth["t"] < t_spin)
    error = np.linalg.norm(np.column_stack([truth[a] for a in "xyz"])[rows] - HOVER, axis=1)
    tilt = np.rad2deg(np.maximum(np.abs(truth["phi"]), np.abs(truth["theta"])))[rows]
    assert rows.sum() > 100 and error.max() < 0.15 and tilt.max() < 15.0, \
        f"not hovering before the kill: error {error.max():.3f} m, tilt {tilt.max():.1f} deg"


def check_unpowered_fall(truth: dict[str, np.ndarray], t_spin: float, t_end: float) -> None:
    """Between the spin-down and ``t_end`` the vehicle fell as the unpowered model says (to the floor at most):
    the restart added nothing to the fall but the time it took."""
    t = truth["t"]
    i = int(np.flatnonzero(t >= t_spin)[0])
    rows = (t >= t_spin) & (t < t_end)
    gap = np.abs(truth["z"][rows] - unpowered_height(truth, i, t[rows] - t_spin))
    assert gap.max() < 0.03, (float(gap.max()), float(t[rows][np.argmax(gap)]))


def last_second_error(truth: dict[str, np.ndarray]) -> float:
    end = truth["t"] > truth["t"][-1] - 1.0
    return float(np.linalg.norm(np.column_stack([truth[a] for a in "xyz"])[end] - HOVER, axis=1).max())


def plant_lines(flight, text: str) -> list[str]:
    return [ln for ln in flight.plant.lines if text in ln]


def test_an_immediate_restart_with_the_key_is_re_bound_and_picks_the_vehicle_up(hover_flight, tmp_path):
    """kill -9 of the companion at 7 s, a new `qfc fly` with the same arguments at once. Before, the plant
    refused it for ever (a new port: unbound_sender), the vehicle fell and stayed on the floor, and the new
    companion exited 2 (no pose). Now, with the key, the plant re-binds to it once the old one has been silent for
    its command timeout, and it flies the rest of the flight.

    The bound from physics (module docstring): until the new companion's first command the vehicle falls as the
    unpowered model says, no faster; it reaches the floor only if that command comes more than 0.54 s after the
    kill (measured here: 0.59-0.84 s after it, on the floor 0.1-0.35 s, at 3.6 m/s); from there the companion
    takes off as at the start (overshoot to 0.9 m, within 5 cm of the hover point 3.8-4 s after the kill)."""
    key = key_args(tmp_path)
    flight = hover_flight(RESTART_FLIGHT, fly_args=(*key, "--config", "baseline"), plant_args=key)
    flight.wait_until(KILL_AT)
    t_kill = flight.restart_companion()
    assert flight.finish(60) == (0, 0), (flight.plant.output[-2000:], flight.fly.output[-2000:])
    got = counters(last_line(flight.plant.output, "wire:"))
    assert got["rebinds"] == 1, got
    rebound = plant_lines(flight, "companion re-bound")
    assert len(rebound) == 1, flight.plant.output[-2000:]
    old, new = REBOUND.search(rebound[0]).groups()
    assert old != new and BOUND.search(last_line(flight.plant.output, "wire:")).group(1) == new
    assert counters(last_line(flight.fly.output, "[fly] ticks="))["ticks"] > 1000, flight.fly.output[-2000:]

    truth = read_truth(flight.log)
    t_spin, t_cmd = takeover_times(truth, t_kill)
    check_hovering(truth, t_spin)
    assert t_cmd is not None, "the new companion's commands were never flown"
    assert t_spin - t_kill < PLANT.command_timeout + 0.1  # the ESC timeout stops the rotors
    check_unpowered_fall(truth, t_spin, t_cmd)
    t, z = truth["t"], truth["z"]
    # Picked up: off the floor within the rotor lag of the first command, and never down again.
    assert not np.any((truth["on_ground"] > 0) & (t > t_cmd + 0.3)), (t_kill, t_spin, t_cmd)
    assert z[t > t_cmd + 1.0].min() > 0.3, (t_kill, t_spin, t_cmd)
    assert last_second_error(truth) < 0.1, (last_second_error(truth), flight.fly.output[-1500:])


def test_a_standby_companion_catches_the_vehicle_before_the_floor(hover_flight, tmp_path):
    """A second `qfc fly` with the same arguments started before the kill (a warm standby): refused while the
    bound companion commands (said once), it takes over at its first hello after the bound one has been silent
    for the command timeout. The bound from physics: that is at most 0.1 s + one 50 ms hello period (+ a plant
    step) after the kill, 50 ms after the spin-down, when the unpowered fall has lost 5 mm; the vehicle reaches
    the floor only if the first command comes 0.44 s after the spin-down. Measured: taken over 0.11 s after the
    kill, 5 cm lower at the lowest, within 5 cm of the hover point 0.8 s after the kill; z > 0.3 m leaves room for
    a loaded machine. Before, the standby was refused for ever and the vehicle fell to the floor."""
    key = key_args(tmp_path)
    flight = hover_flight(STANDBY_FLIGHT, fly_args=(*key, "--config", "baseline"), plant_args=key)
    flight.wait_until(SPARE_AT)
    spare = flight.spare_companion()
    flight.plant.wait_for(re.compile("refusing commands from"), 30.0)  # the standby is up and saying hello
    flight.wait_until(KILL_AT)
    t_kill = flight.restart_companion(spare)
    assert flight.finish(60) == (0, 0), (flight.plant.output[-2000:], flight.fly.output[-2000:])
    refused = plant_lines(flight, "refusing commands from")
    assert len(refused) == 1 and "is still commanding" in refused[0], flight.plant.output[-2000:]
    assert float(SITL_TIME.search(refused[0]).group(1)) < KILL_AT  # it was up and refused before the kill
    got = counters(last_line(flight.plant.output, "wire:"))
    assert got["rebinds"] == 1 and got["unbound_sender"] >= 5, got
    assert len(plant_lines(flight, "companion re-bound")) == 1

    truth = read_truth(flight.log)
    after = truth["t"] >= t_kill - SIM_LAG
    assert truth["on_ground"][after].max() == 0.0
    assert truth["z"][after].min() > 0.3, float(truth["z"][after].min())
    # The flight up to its last powered row (the companion's disarm on the way out is no spin-down). The standby
    # may take over within a few plant steps of the ESC timeout, or even before it fires: any zero row counts.
    flown = truth["t"] <= truth["t"][np.flatnonzero(thrust(truth) > 0.0)[-1]]
    flown_truth = {name: column[flown] for name, column in truth.items()}
    if np.any((thrust(flown_truth) == 0.0) & (flown_truth["t"] >= t_kill - SIM_LAG)):
        t_spin, t_cmd = takeover_times(flown_truth, t_kill, min_rows=1)
        assert t_cmd is not None
        check_hovering(truth, t_spin)
        check_unpowered_fall(truth, t_spin, t_cmd)
    assert last_second_error(truth) < 0.1, (last_second_error(truth), flight.fly.output[-1500:])


def test_without_a_key_a_restarted_companion_is_refused_and_the_vehicle_falls(hover_flight):
    """Without a key the plant never re-binds (any local process could take the vehicle by speaking when the
    companion is gone): the restarted companion is refused, counted (unbound_sender, each of its hellos), and the
    plant says why in one line, once; the vehicle falls as the unpowered model says and stays on the floor; the new
    companion, which never gets a pose, exits 2. Before, the refusal was only a count at exit."""
    flight = hover_flight(NO_KEY_FLIGHT, fly_args=("--no-key", "--config", "baseline"), plant_args=("--no-key",))
    flight.wait_until(KILL_AT)
    t_kill = flight.restart_companion()
    assert flight.plant.wait(60) == 0, flight.plant.output[-2000:]
    assert flight.fly.wait(60) == 2, flight.fly.output[-2000:]
    assert "no pose from the plant" in flight.fly.output
    refused = plant_lines(flight, "refusing commands from")
    assert len(refused) == 1, flight.plant.output[-3000:]
    assert "never re-binds without a signing key" in refused[0] and "--key" in refused[0]
    got = counters(last_line(flight.plant.output, "wire:"))
    assert got["rebinds"] == 0 and got["unbound_sender"] >= 20, got  # hellos at 20 Hz while it waits
    bound = BOUND.search(last_line(flight.plant.output, "wire:")).group(1)
    assert f"bound to {bound} " in refused[0]  # still the killed companion

    truth = read_truth(flight.log)
    t_spin, t_cmd = takeover_times(truth, t_kill)
    check_hovering(truth, t_spin)
    assert t_cmd is None
    check_unpowered_fall(truth, t_spin, truth["t"][-1] + 1.0)
    down = truth["t"] > t_spin + FALL + 0.05
    assert down.sum() > 500 and truth["on_ground"][down].min() == 1.0


def wait_for_rows(log: Path, rows: int, timeout: float = 60.0) -> None:
    """Until the plant's truth log holds ``rows`` rows (it flushes every 500: 1 s of sim time)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with log.open() as f:
                if sum(1 for _ in f) - 1 >= rows:
                    return
        except FileNotFoundError:
            pass
        time.sleep(0.05)
    raise TimeoutError(f"{log} never reached {rows} rows")


def test_in_lockstep_the_plant_waits_for_the_restarted_companion(hover_flight, tmp_path):
    """Lockstep: the simulated world stops with the companion (the plant steps only on answers); with the key the
    restarted companion is bound at its first hello, gets the unanswered poses the plant sends again every 0.25 s,
    and the hover goes on from where it stopped. What is left is the new companion's own start: its observer
    starts from the pose (no velocity, no disturbance estimate) and its rotor model from zero thrust, and the
    thrust swings for half a second (measured: 13-21 N around the 17.6 N hover, a sag of 1-6 cm, back within
    2 cm after 0.8 s). Before, the plant waited for the dead companion and gave up after its idle timeout (30 s)."""
    key = key_args(tmp_path)
    flight = hover_flight(10.0, fly_args=(*key, "--config", "baseline"), plant_args=key, realtime=False)
    wait_for_rows(flight.log, 3000)  # sim time >= 6 s
    flight.restart_companion()
    assert flight.finish(60) == (0, 0), (flight.plant.output[-2000:], flight.fly.output[-2000:])
    rebound = plant_lines(flight, "companion re-bound")
    assert len(rebound) == 1 and counters(last_line(flight.plant.output, "wire:"))["rebinds"] == 1
    t_rebind = float(SITL_TIME.search(rebound[0]).group(1))
    truth = read_truth(flight.log)
    after = truth["t"] >= t_rebind
    assert t_rebind >= 6.0 and after.sum() > 100
    error = np.linalg.norm(np.column_stack([truth[a] for a in "xyz"])[after] - HOVER, axis=1)
    assert truth["on_ground"][after].max() == 0.0 and error.max() < 0.1, float(error.max())
    assert last_second_error(truth) < 0.02, last_second_error(truth)


# ------------------------------------------------------------------ the gate itself, on a fake clock
class FakeClock:
    def __init__(self) -> None:
        self.now = 0.0

    def __call__(self) -> float:
        return self.now


def command(t: int, fraction: float, armed: bool = True) -> mavlink2.MAVLink_message:
    return wire.actuator_message(t, np.full(4, fraction), armed, False)


def hello() -> mavlink2.MAVLink_message:
    return command(wire.NO_POSE_USEC, 0.0, armed=False)


def nan_command(t: int) -> mavlink2.MAVLink_message:
    msg = command(t, 0.5)
    msg.controls = [float("nan")] + [0.5] * 3 + [0.0] * 12
    return msg


OLD, NEW, OTHER = ("127.0.0.1", 1001), ("127.0.0.1", 1002), ("127.0.0.1", 1003)


def test_a_signed_gate_re_binds_only_after_the_silence_and_only_on_a_good_command():
    clock, said = FakeClock(), []
    gate = CommandGate(wire.WireCounters(), signed=True, silence=0.1, clock=clock, say=said.append)
    assert gate.admit(hello(), OLD) is not None and gate.companion == OLD
    gate.pose_sent(2000)
    assert gate.admit(command(2000, 0.5), OLD) is not None
    clock.now = 0.05  # the bound companion commanded 50 ms ago: a second signed sender is racing, not a restart
    for _ in range(3):
        assert gate.admit(hello(), NEW) is None
    assert gate.companion == OLD and gate.counters["unbound_sender"] == 3 and gate.rebinds == 0
    assert len(said) == 1 and "127.0.0.1:1002" in said[0] and "still commanding" in said[0]
    clock.now = 0.2  # silent for 0.2 s > 0.1 s: gone
    # What fails a check changes nothing, also when it would re-bind.
    assert gate.admit(nan_command(2000), NEW) is None and gate.counters["nonfinite"] == 1
    assert gate.admit(command(10**12, 0.5), NEW) is None and gate.counters["future"] == 1
    assert gate.companion == OLD and gate.rebinds == 0
    assert gate.admit(hello(), NEW) is not None
    assert gate.companion == NEW and gate.rebinds == 1
    assert "re-bound: 127.0.0.1:1001 -> 127.0.0.1:1002" in said[-1]
    # Now the old one (back from a stall) is the unbound sender, and the new one keeps the vehicle.
    assert gate.admit(command(2000, 0.5), OLD) is None and gate.counters["unbound_sender"] == 4
    assert gate.admit(command(2000, 0.5), NEW) is not None and gate.companion == NEW


def test_an_unsigned_gate_never_re_binds_and_says_why_once():
    clock, said = FakeClock(), []
    gate = CommandGate(wire.WireCounters(), signed=False, silence=0.1, clock=clock, say=said.append)
    gate.admit(hello(), OLD)
    clock.now = 100.0
    for _ in range(50):
        assert gate.admit(hello(), NEW) is None
    assert gate.companion == OLD and gate.rebinds == 0 and gate.counters["unbound_sender"] == 50
    assert len(said) == 1 and "never re-binds without a signing key" in said[0] and "127.0.0.1:1001" in said[0]
    for port in range(2000, 2000 + 3 * CommandGate.MAX_REFUSAL_NOTES):  # a flood from many ports: a few lines
        gate.admit(hello(), ("127.0.0.1", port))
    assert len(said) == CommandGate.MAX_REFUSAL_NOTES
    assert gate.admit(hello(), OLD) is not None  # the bound companion is still flown


def test_the_gate_re_binds_again_after_a_second_restart():
    clock = FakeClock()
    gate = CommandGate(wire.WireCounters(), signed=True, silence=0.1, clock=clock)
    gate.admit(hello(), OLD)
    clock.now = 1.0
    assert gate.admit(hello(), NEW) is not None
    clock.now = 1.05
    assert gate.admit(hello(), OTHER) is None
    clock.now = 2.0
    assert gate.admit(hello(), OTHER) is not None and gate.companion == OTHER and gate.rebinds == 2


# ------------------------------------------------------------------ the zenoh router killed mid-flight
ROUTER_KILL_AT = 7.0
ROUTER_BACK_AT = 9.5  # s: `qfc router` started again on the same port (it needs about 1 s to listen)
ROUTER_FLIGHT = 14.0
VEHICLE = "routerkill"


def rms_error(truth: dict[str, np.ndarray], t0: float, t1: float) -> float:
    rows = (truth["t"] >= t0) & (truth["t"] < t1)
    error = np.linalg.norm(np.column_stack([truth[a] for a in "xyz"])[rows] - HOVER, axis=1)
    return float(np.sqrt(np.mean(error**2)))


def start_router(children: list[Child], endpoint: str) -> Child:
    router = Child(["router", "--listen", endpoint], echo=False)
    children.append(router)
    router.wait_for(re.compile(r"listening on"), 20)
    return router


def test_telemetry_clients_reconnect_to_a_restarted_router_within_a_second(children):
    """kill -9 of the router, and a new one on the same port about 4 s later: a publisher (qfc's ZenohSink) and a
    subscriber (GroundLink), both clients, get samples through it again within a second of its listening. Before,
    clients had zenoh's default reconnect schedule (1 s, backing off to 4 s: attempts 1, 3, 7 s after the loss), so
    a router back at 4 s carried samples only from 7 s on. No put waited while the router was gone."""
    endpoint = tcp_endpoint()
    first = start_router(children, endpoint)
    client = SessionSettings("client", [], [endpoint])
    assert RETRY["period_max_ms"] <= 1000
    received: list[float] = []
    link = GroundLink(client, VEHICLE, lambda name, data, wall: received.append(time.monotonic()))
    sink = None
    stop = threading.Event()
    slowest = [0.0]
    try:
        sink = ZenohSink(client)

        def publish() -> None:
            seq = 0
            while not stop.is_set():
                t0 = time.perf_counter()
                sink.put(f"qfc/{VEHICLE}/state", {"t": seq * 0.01, "seq": seq})
                slowest[0] = max(slowest[0], time.perf_counter() - t0)
                seq += 1
                stop.wait(0.01)

        worker = threading.Thread(target=publish, daemon=True)
        worker.start()
        time.sleep(1.0)
        assert received, "nothing through the first router"
        os.kill(first.proc.pid, signal.SIGKILL)
        first.wait(10)
        killed = time.monotonic()
        time.sleep(3.0)  # the new router listens about 4 s after the kill (it takes about a second to start)
        start_router(children, endpoint)
        listening = time.monotonic()
        deadline = listening + 10.0
        while time.monotonic() < deadline and not any(r > listening for r in received):
            time.sleep(0.01)
        stop.set()
        worker.join(5)
    finally:
        stop.set()
        if sink is not None:
            sink.close()
        link.close()
    back = [r - listening for r in received if r > listening]
    assert back, "no sample through the restarted router in 10 s"
    assert 3.05 < listening - killed < 6.5  # where zenoh's default schedule has its 3 to 7 s gap
    assert back[0] < 1.5, (back[0], listening - killed)
    assert slowest[0] < 0.05, slowest[0]  # a put without a route returns at once


def test_the_flight_goes_on_when_the_zenoh_router_is_killed(hover_flight, children):
    """Plant and companion publish telemetry as zenoh clients of a `qfc router`; a ground subscriber is a client of
    it too. kill -9 of the router at 7 s: the flight completes (exit 0 both), the tracking after the kill stays
    within 2x the error before it (RMS over 2.5 s windows, against a noise floor of 5 mm), nothing prints a
    traceback, the telemetry queue drops nothing and its sink never fails (a put without a route returns at once);
    the subscriber gets nothing while the router is gone. A router started again on the same port: the three
    clients reconnect by themselves and the samples come again (within a second of its listening: the test
    before). The baseline companion: the default one flies the same through the kill (measured: RMS 6.6-8.3 mm
    before and 6.6-6.8 mm after, no mode change), but on a machine loaded by other work its diagnosers take a
    starved loop for a fault now and then, which is no zenoh matter."""
    endpoint = tcp_endpoint()
    first = start_router(children, endpoint)
    samples: dict[str, list[float]] = defaultdict(list)
    lock = threading.Lock()

    def on_sample(name, data, wall):
        with lock:
            samples[name].append(data["t"])

    link = GroundLink(SessionSettings("client", [], [endpoint]), VEHICLE, on_sample)
    try:
        zenoh_args = ("--telemetry", "--vehicle", VEHICLE, "--zenoh-mode", "client", "--zenoh-connect", endpoint,
                      "--no-key")
        flight = hover_flight(ROUTER_FLIGHT, fly_args=(*zenoh_args, "--config", "baseline"), plant_args=zenoh_args)
        flight.wait_until(ROUTER_KILL_AT)
        os.kill(first.proc.pid, signal.SIGKILL)
        first.wait(10)
        flight.wait_until(ROUTER_BACK_AT)
        second = start_router(children, endpoint)
        rc = flight.finish(60)
        time.sleep(0.5)  # the last samples on their way
        with lock:
            seen = {k: np.array(v) for k, v in samples.items()}
    finally:
        link.close()
    assert rc == (0, 0), (flight.plant.output[-2000:], flight.fly.output[-2000:])
    for child in (flight.plant, flight.fly):
        assert "Traceback" not in child.output, child.output[-3000:]
    tele = counters(last_line(flight.fly.output, "[fly] telemetry:"))
    assert tele["dropped"] == 0 and tele["sink_errors"] == 0, tele
    plant_tele = counters(last_line(flight.plant.output, "[sitl] telemetry:"))
    assert plant_tele["dropped"] == 0 and plant_tele["sink_errors"] == 0, plant_tele

    truth = read_truth(flight.log)
    window = ROUTER_BACK_AT - ROUTER_KILL_AT
    before = rms_error(truth, ROUTER_KILL_AT - window, ROUTER_KILL_AT)
    after = rms_error(truth, ROUTER_KILL_AT, ROUTER_BACK_AT)
    assert after <= 2 * max(before, 0.005), (before, after, mode_lines(flight.fly), flight.fly.output[-800:])

    for name in ("state", "truth"):
        t = seen.get(name, np.array([]))
        assert np.sum(t < ROUTER_KILL_AT) > 100, name  # through the first router
        # The sim time the companion or plant stamps lags the wall-clock kill by a tick or a queue's worth.
        assert np.sum((t > ROUTER_KILL_AT + 0.3) & (t < ROUTER_BACK_AT)) == 0, name  # no router, no route
        assert np.sum(t > ROUTER_BACK_AT + 1.5) > 50, (name, t.max() if t.size else None)  # through the second
    second.stop()
    assert second.proc.returncode == 0 and "[router] closed" in second.output
