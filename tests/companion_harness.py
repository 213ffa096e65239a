"""A real :class:`qfc.loop.Companion` flying the real plant model (sitl.plant.Plant) in this process, through
``Companion.tick``: each pose goes through the wire codec (packed, parsed) as on UDP, the companion's answers are
taken from what it sends, and the plant steps on them as the lockstep plant does (the first armed answer echoing
the pose's stamp; none: the last command held). A ``tamper`` hook replaces or adds poses at chosen steps: the
level at which crafted poses are an honest test of the companion's checks (sitl/server.py adds only sockets).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

from qfc.config import merge
from qfc.loop import Companion, FlightStack, companion_config
from qfc.model import load_vehicle
from qfc.scenario import load_scenario
from qfc.wire import mavlink as wire
from qfc.wire.mavlink import mavlink2
from sitl.plant import Plant, plant_config
from sitl.truthlog import COLUMNS

# tamper(k, time_usec, the plant's pose message) -> the messages the companion gets at step k, in order; in real
# time [] is a step without a pose (the loop runs: its failsafe ticks) and None a step the companion process did
# not run at all (it was stopped)
Tamper = Callable[[int, int, mavlink2.MAVLink_message], list[mavlink2.MAVLink_message]]


def wire_pose(time_usec: int, position, eta1) -> mavlink2.MAVLink_message:
    """ATT_POS_MOCAP as the companion's socket parses it from the plant's bytes (thesis-frame input)."""
    data = wire.pose_message(time_usec, np.asarray(position, float), np.asarray(eta1, float)).pack(
        mavlink2.MAVLink(None, srcSystem=wire.PLANT_SYSID, srcComponent=wire.PLANT_COMPID))
    return mavlink2.MAVLink(None).parse_buffer(data)[0]


def reparse(msg: mavlink2.MAVLink_message) -> mavlink2.MAVLink_message:
    """``msg`` packed as the plant would and parsed again (after a test changed its fields)."""
    data = msg.pack(mavlink2.MAVLink(None, srcSystem=wire.PLANT_SYSID, srcComponent=wire.PLANT_COMPID))
    return mavlink2.MAVLink(None).parse_buffer(data)[0]


@dataclass
class HarnessFlight:
    truth: dict[str, np.ndarray]
    companion: Companion
    sent: list[mavlink2.MAVLink_message]
    unanswered: list[int] = field(default_factory=list)  # plant stamps no answer came for
    lines: list[str] = field(default_factory=list)


def fly_harness(scenario: str, duration: float, peer_port: int, tamper: Tamper | None = None,
                lockstep: bool = True, companion_overrides: dict | None = None,
                setup: Callable[[Companion], None] | None = None, seed: int | None = None,
                command_timeout: float | None = None, plant_overrides: dict | None = None,
                initial_command: float = 0.0) -> HarnessFlight:
    """Fly ``scenario`` for ``duration`` s; ``peer_port``: a loopback port the companion's endpoint names as the
    plant (nothing is sent there: the harness takes the answers). In real time (``lockstep=False``) the
    companion's receive time is the pose's sim time (a plant on time, no jitter). ``setup`` gets the companion
    before the first pose (to add taps); ``seed``: the plant's (default: the scenario's); ``command_timeout``: s
    without an answer after which the plant spins the rotors down, as the real-time plant's ESC timeout does
    (default: the last command is held); ``plant_overrides``: tables merged into the scenario's plant config;
    ``initial_command``: N per rotor the plant holds until the first answer (a companion that starts late)."""
    scn = load_scenario(scenario)
    run = {"plant": {"duration": duration, "seed": scn.seed if seed is None else seed}}
    cfg = plant_config(scn.profile, merge(merge(scn.plant_overrides, plant_overrides or {}), run), scn.source)
    plant = Plant(cfg)
    ccfg, src = companion_config(scn.companion, merge(scn.companion_overrides, companion_overrides or {}))
    stack = FlightStack(ccfg, src, load_vehicle(ccfg.get("vehicle", {}).get("name", "qball2")), 1, cfg.step)
    companion = Companion(stack, ("127.0.0.1", peer_port), lockstep=lockstep, verbose=False)
    sent: list[mavlink2.MAVLink_message] = []
    packer = mavlink2.MAVLink(None, srcSystem=wire.COMPANION_SYSID, srcComponent=wire.COMPANION_COMPID)

    def capture(msg, addr=None) -> bool:  # what the plant would parse (controls as float32)
        sent.append(mavlink2.MAVLink(None).parse_buffer(msg.pack(packer))[0])
        return True

    companion.endpoint.send = capture  # type: ignore[method-assign]
    if setup is not None:
        setup(companion)
    n_steps = int(round(cfg.duration / cfg.step))
    rows = np.empty((n_steps, len(COLUMNS)))
    command = np.full((1, 4), float(initial_command))
    unanswered: list[int] = []
    last_answer = 0  # stamp of the last answered pose
    try:
        for k in range(n_steps):
            position, eta1 = plant.measurement()
            stamp = int(round(plant.t * 1e6))
            msg = wire_pose(stamp, position[0], eta1[0])
            first = len(sent)
            given = tamper(k, stamp, msg) if tamper is not None else [msg]
            for m in given or []:
                companion.tick(m, stamp * 1e-6)
            if not lockstep and given is not None:  # the loop ran (None: the companion process was stopped)
                companion.failsafe_tick(stamp * 1e-6)
            armed = [a for a in sent[first:] if a.get_type() == "HIL_ACTUATOR_CONTROLS" and a.mode & wire.ARMED_FLAG
                     and (a.time_usec == stamp or not lockstep)]  # real time: the newest command is flown
            answer = armed[-1] if armed else None
            if answer is None:
                unanswered.append(stamp)
                if command_timeout is not None and stamp - last_answer > command_timeout * 1e6:
                    command = np.zeros((1, 4))
            else:
                command = np.array([list(answer.controls[:4])]) * cfg.vehicle.T_max
                last_answer = stamp
            plant.thrust_cmd = np.clip(command, 0.0, cfg.vehicle.T_max)
            rows[k] = plant.truth_row()
            plant.step(command)
    finally:
        companion.endpoint.close()
    return HarnessFlight({name: rows[:, i] for i, name in enumerate(COLUMNS)}, companion, sent, unanswered)


def deviation(flight, clean) -> float:
    """Largest distance (m) between the vehicle's true positions in two harness flights."""
    d = np.column_stack([flight.truth[a] - clean.truth[a] for a in ("x", "y", "z")])
    return float(np.linalg.norm(d, axis=1).max())


def replace_at(steps: set[int], change: Callable[[mavlink2.MAVLink_message], mavlink2.MAVLink_message]) -> Tamper:
    """A tamper that gives the companion ``change(pose)`` instead of the plant's pose at the chosen steps."""
    def tamper(k: int, stamp: int, msg: mavlink2.MAVLink_message) -> list[mavlink2.MAVLink_message]:
        return [change(msg)] if k in steps else [msg]

    return tamper


def set_fields(**fields) -> Callable[[mavlink2.MAVLink_message], mavlink2.MAVLink_message]:
    """A pose with some fields (x, y, z in NED, q, time_usec) set, packed and parsed again."""
    def change(msg: mavlink2.MAVLink_message) -> mavlink2.MAVLink_message:
        out = mavlink2.MAVLink_att_pos_mocap_message(msg.time_usec, list(msg.q), msg.x, msg.y, msg.z)
        for name, value in fields.items():
            setattr(out, name, value(getattr(msg, name)) if callable(value) else value)
        return reparse(out)

    return change
