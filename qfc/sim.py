"""In-process lockstep flight: the plant and the companion's FlightStack in one process, for tuning
and quick checks. The pose still goes through the wire codec (encode -> bytes -> decode), so the
companion sees exactly what it would see over UDP; only the sockets are left out.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from qfc.config import merge
from qfc.loop import FlightStack, companion_config
from qfc.messages import Measurement
from qfc.scenario import load_scenario
from qfc.wire import mavlink as wire
from qfc.wire.frames import YawUnwrapper
from sitl.plant import Plant, load_vehicle, plant_config
from sitl.truthlog import COLUMNS


def build(scenario: str, seeds: Sequence[int] | None = None, duration: float | None = None,
          companion: str | None = None, companion_overrides: dict[str, Any] | None = None,
          plant_overrides: dict[str, Any] | None = None) -> tuple[Plant, FlightStack]:
    """The plant of ``scenario`` with one vehicle per seed (default: the scenario's seed) and the companion stack
    for as many vehicles; ``companion`` names the companion config (default: the scenario's)."""
    scn = load_scenario(scenario)
    seeds = [scn.seed] if seeds is None else list(seeds)
    extra = {"plant": {"duration": duration or scn.duration, "seed": int(seeds[0])}}
    cfg = plant_config(scn.profile, merge(merge(scn.plant_overrides, plant_overrides or {}), extra), scn.source)
    plant = Plant(cfg, seeds)
    ccfg, src = companion_config(companion or scn.companion, merge(scn.companion_overrides, companion_overrides or {}))
    stack = FlightStack(ccfg, src, load_vehicle(ccfg.get("vehicle", {}).get("name", "qball2")), len(seeds), cfg.step)
    return plant, stack


def simulate(
    scenario: str,
    companion_overrides: dict[str, Any] | None = None,
    plant_overrides: dict[str, Any] | None = None,
    duration: float | None = None,
    seed: int | None = None,
    on_tick=None,
    companion: str | None = None,
) -> tuple[dict[str, np.ndarray], FlightStack]:
    """``companion`` names the companion config (default: the scenario's)."""
    plant, stack = build(scenario, None if seed is None else [seed], duration, companion, companion_overrides,
                         plant_overrides)
    cfg = plant.cfg
    unwrap = YawUnwrapper(1)
    packer = wire.mavlink2.MAVLink(None, srcSystem=wire.PLANT_SYSID)
    parser = wire.mavlink2.MAVLink(None)
    n_steps = int(round(cfg.duration / cfg.step))
    rows = np.empty((n_steps, len(COLUMNS)))
    for k in range(n_steps):
        position, eta1 = plant.measurement()
        msg = parser.parse_buffer(wire.pose_message(int(round(plant.t * 1e6)), position[0], eta1[0]).pack(packer))[0]
        pose = wire.decode_pose(msg)
        e = pose.eta1[None, :].copy()
        e[:, 2] = unwrap.step(e[:, 2])
        record = stack.step(Measurement(pose.time_usec * 1e-6, pose.position[None, :], e))
        if on_tick is not None:
            on_tick(record, plant)
        fraction = np.clip(record.rotors.thrust / stack.p.T_max, 0.0, 1.0)
        command = np.float32(fraction).astype(float) * cfg.vehicle.T_max
        plant.thrust_cmd = np.clip(command, 0.0, cfg.vehicle.T_max)
        rows[k] = plant.truth_row()
        plant.step(command)
    return {name: rows[:, i] for i, name in enumerate(COLUMNS)}, stack
