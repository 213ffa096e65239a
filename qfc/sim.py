"""In-process lockstep flight: the plant and the companion's FlightStack in one process, for tuning
and quick checks. The pose still goes through the wire codec (encode -> bytes -> decode), so the
companion sees exactly what it would see over UDP; only the sockets are left out.

Where the plant's motion-capture link has effects (sitl.mocap: latency jitter, dropped frames, outliers; the
``lab`` profile) each vehicle's poses are flown as the two-process lockstep companion flies them
(:class:`LockstepPoses`): a frame the link does not deliver is not flown (the plant holds the last command), and
every delivered pose passes the companion's pose gate. Without them (``ideal``, ``realistic``) every pose is
delivered and flown, bit for bit as before the link effects existed.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from qfc.config import Section, merge
from qfc.loop import FlightStack, TickRecord, scenario_companion
from qfc.messages import Measurement
from qfc.model import load_vehicle
from qfc.pose_gate import PoseGate, predict
from qfc.scenario import Scenario, load_scenario
from qfc.wire import mavlink as wire
from qfc.wire.frames import YawUnwrapper
from sitl.plant import Plant, PlantConfig, plant_config
from sitl.truthlog import COLUMNS


def build(scenario: str | Scenario, seeds: Sequence[int] | None = None, duration: float | None = None,
          companion: str | None = None, companion_overrides: dict[str, Any] | None = None,
          plant_overrides: dict[str, Any] | None = None) -> tuple[Plant, FlightStack]:
    """The plant of ``scenario`` (a name, or a loaded :class:`qfc.scenario.Scenario`) with one vehicle per seed
    (default: the scenario's seed) and the companion stack for as many vehicles; ``companion`` names the companion
    config (default: the scenario's)."""
    scn = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    seeds = [scn.seed] if seeds is None else list(seeds)
    extra = {"plant": {"duration": duration or scn.duration, "seed": int(seeds[0])}}
    cfg = plant_config(scn.profile, merge(merge(scn.plant_overrides, plant_overrides or {}), extra), scn.source)
    plant = Plant(cfg, seeds)
    ccfg, src = scenario_companion(scn, companion, companion_overrides)
    stack = FlightStack(ccfg, src, load_vehicle(ccfg.get("vehicle", {}).get("name", "qball2")), len(seeds), cfg.step)
    return plant, stack


def link_effects(cfg: PlantConfig) -> bool:
    """The plant's motion-capture link can withhold a frame or corrupt one (latency jitter, dropped frames,
    outliers): in-process flights then fly each vehicle's poses through :class:`LockstepPoses`."""
    return cfg.latency_jitter > 0 or cfg.drop_rate > 0 or cfg.outlier_rate > 0


class LockstepPoses:
    """What the two-process lockstep companion (qfc.loop.Companion) does with one vehicle's poses, for a plant
    whose link has effects (:func:`link_effects`):

    - a frame the link does not deliver (``Plant.pose_delivered`` False) is not sent by the lockstep plant, which
      steps on the command it holds: :meth:`tick` is not called, the stack is not stepped (its next step spans
      the gap, as in the companion process);
    - every delivered pose is the plant's next one (the plant sends in order and waits for each: no crafted
      stamps here), so it passes the pose gate with its stamp confirmed (qfc.pose_gate, ``confirmed``) and
      the observer's prediction (qfc.pose_gate.predict): accepted, it is flown (yaw unwrapped); refused, it is
      answered from the observer's prediction (FlightStack.coasted_measurement), as Companion answers a refused
      next pose.

    Not reproduced: the pose-loss failsafe (qfc.failsafe), whose law the companion flies instead of the coasted
    tick once no pose has been accepted for ``[failsafe] hold_after`` (50 ms: 25 frames); and a refused pose
    before the first accepted one (the companion does not answer it; here it is not flown)."""

    def __init__(self, stack: FlightStack, period: float):
        self.stack = stack
        self.gate = PoseGate.from_config(Section(stack.config, stack.source).sub("pose_gate"), period, True)
        self.unwrap = YawUnwrapper(1)
        self.coasted = 0  # refused poses answered from a coasted measurement

    def tick(self, pose: wire.Pose) -> TickRecord | None:
        """Fly the delivered ``pose`` (thesis frame, one vehicle): the tick's record, or None if not flown."""
        gate, stack = self.gate, self.stack
        predicted = predict(stack, pose.time_usec * 1e-6)
        reason = gate.check(pose, 0.0, confirmed=True, predicted=predicted)
        if reason is None:
            gate.accept(pose, 0.0, predicted)
            eta1 = pose.eta1[None, :].copy()
            eta1[:, 2] = self.unwrap.step(eta1[:, 2])
            return stack.step(Measurement(pose.time_usec * 1e-6, pose.position[None, :], eta1))
        gate.reject(reason)
        if gate.last is None:
            return None
        gate.answered(pose.time_usec)
        self.coasted += 1
        return stack.step(stack.coasted_measurement(pose.time_usec * 1e-6))


def simulate(
    scenario: str | Scenario,
    companion_overrides: dict[str, Any] | None = None,
    plant_overrides: dict[str, Any] | None = None,
    duration: float | None = None,
    seed: int | None = None,
    on_tick=None,
    companion: str | None = None,
) -> tuple[dict[str, np.ndarray], FlightStack]:
    """``companion`` names the companion config (default: the scenario's). ``on_tick(record, plant)`` after each
    companion tick, with the plant at the instant the pose was taken: every step, except where the link did not
    deliver the step's pose (:class:`LockstepPoses`: no tick)."""
    plant, stack = build(scenario, None if seed is None else [seed], duration, companion, companion_overrides,
                         plant_overrides)
    cfg = plant.cfg
    unwrap = YawUnwrapper(1)
    poses = LockstepPoses(stack, cfg.step) if link_effects(cfg) else None
    packer = wire.mavlink2.MAVLink(None, srcSystem=wire.PLANT_SYSID)
    parser = wire.mavlink2.MAVLink(None)
    n_steps = int(round(cfg.duration / cfg.step))
    rows = np.empty((n_steps, len(COLUMNS)))
    command = np.zeros((1, 4))  # the lockstep plant holds zero thrust until the companion's first answer
    for k in range(n_steps):
        record: TickRecord | None = None
        if poses is None or plant.pose_delivered()[0]:
            position, eta1 = plant.measurement()
            stamp = int(round(plant.t * 1e6))
            msg = parser.parse_buffer(wire.pose_message(stamp, position[0], eta1[0]).pack(packer))[0]
            pose = wire.decode_pose(msg)
            if poses is None:
                e = pose.eta1[None, :].copy()
                e[:, 2] = unwrap.step(e[:, 2])
                record = stack.step(Measurement(pose.time_usec * 1e-6, pose.position[None, :], e))
            else:
                record = poses.tick(pose)
        if record is not None:
            if on_tick is not None:
                on_tick(record, plant)
            fraction = np.clip(record.rotors.thrust / stack.p.T_max, 0.0, 1.0)
            command = np.float32(fraction).astype(float) * cfg.vehicle.T_max
        plant.thrust_cmd = np.clip(command, 0.0, cfg.vehicle.T_max)
        rows[k] = plant.truth_row()
        plant.step(command)
    return {name: rows[:, i] for i, name in enumerate(COLUMNS)}, stack
