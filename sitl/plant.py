"""The simulated QBall2: dynamics, disturbances, faults and motion capture, with no I/O.

:class:`Plant` owns the true state and the clock. ``step(thrust_cmd)`` holds the command over one step
and advances; ``measurement()`` is what the camera reports now. The server (sitl/server.py) puts this
on the wire.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from qfc.config import ConfigError, Section, load_toml, merge, resolve
from qfc.model import QBall2Params
from sitl.disturbances import FanGusts, SinusoidDisturbance
from sitl.dynamics import ETA1, ETA2, ROTORS, STATE_SIZE, XI1, XI2, QuadrotorDynamics
from sitl.faults import FaultSchedule
from sitl.mocap import MotionCapture
from sitl.noise import NormalStreams

GUST_STREAM, MOCAP_STREAM = 1, 2  # a vehicle's generators are seeded with [seed, stream]


@dataclass
class PlantConfig:
    profile: str
    vehicle: QBall2Params
    step: float = 0.002
    substeps: int = 1
    ground: bool = True
    floor: float = 0.0
    rotor_bandwidth: float | None = 15.0
    command_timeout: float = 0.1
    position_sigma: float = 0.0
    attitude_sigma: float = 0.0
    latency: float = 0.0
    sinusoids: str = "none"
    sinusoid_scale: float = 1.0
    sinusoid_mirror: int = 1
    gusts: bool = False
    gust_params: dict[str, float] = field(default_factory=dict)
    initial_position: tuple[float, float, float] = (0.0, 0.0, 0.0)
    initial_yaw: float = 0.0
    faults: list[dict[str, Any]] = field(default_factory=list)
    seed: int = 0
    duration: float = 60.0


GUST_KEYS = {"mean_speed", "min_speed", "max_speed", "sigma", "tau", "azimuth_deg", "drag_gain"}


def load_vehicle(name: str | Path = "qball2", seen: tuple[str, ...] = ()) -> QBall2Params:
    """A vehicle file (configs/vehicle/NAME.toml); ``base = "NAME"`` in its [vehicle] table starts from another
    vehicle file and states only what differs."""
    path = resolve(name, "vehicle")
    table = dict(load_toml(path).get("vehicle", {}))
    base = table.pop("base", None)
    if base is not None:
        if not isinstance(base, str) or str(path) in seen:
            raise ConfigError(f"{path} [vehicle] base: must name another vehicle file, without cycles")
        params = load_vehicle(base, seen + (str(path),))
        table = {**{k: getattr(params, k) for k in params.__dataclass_fields__}, **table}
    return QBall2Params.from_table(table, f"{path} [vehicle]")


def plant_config(
    profile: str | Path = "realistic", overrides: dict[str, Any] | None = None, source: str = ""
) -> PlantConfig:
    """Profile file (configs/sitl/NAME.toml) merged with ``overrides`` (e.g. a scenario's tables)."""
    path = resolve(profile, "sitl")
    data = merge(load_toml(path), overrides or {})
    src = f"{path}{' + ' + source if source else ''}"
    plant = Section(data.get("plant"), src, ("plant",))
    plant.check_known({"profile", "vehicle", "step", "integration_step", "ground", "floor", "rotor_bandwidth",
                       "command_timeout", "initial_position", "initial_yaw", "seed", "duration"})
    mocap = Section(data.get("mocap"), src, ("mocap",))
    mocap.check_known({"position_sigma", "attitude_sigma_deg", "latency"})
    dist = Section(data.get("disturbances"), src, ("disturbances",))
    dist.check_known({"sinusoids", "sinusoid_scale", "sinusoid_mirror", "gusts"})
    gusts = Section(data.get("gusts"), src, ("gusts",))
    gusts.check_known(GUST_KEYS)
    bandwidth = plant.number("rotor_bandwidth", 0.0, lo=0.0)
    faults = data.get("faults", [])
    if not isinstance(faults, list):
        raise ConfigError(f"{src} faults: must be an array of tables [[faults]]")
    for i, f in enumerate(faults):
        fs = Section(f, src, (f"faults[{i}]",))
        fs.check_known({"rotor", "loe", "at", "until"})
        rotor = fs.integer("rotor", lo=1, hi=4)
        value = fs.number("loe", lo=0.0, hi=1.0)
        at = fs.number("at", 0.0, lo=0.0)
        until = fs.number("until", None)
        reason = FaultSchedule.check(rotor, value, at, until)
        if reason:
            raise ConfigError(f"{fs.where}: {reason}")
    step = plant.number("step", 0.002, lo=1e-4, hi=0.05)
    integration_step = plant.number("integration_step", 0.002, lo=1e-5, hi=0.01)
    return PlantConfig(
        profile=plant.string("profile", Path(path).stem),
        vehicle=load_vehicle(plant.string("vehicle", "qball2")),
        step=step,
        substeps=max(1, int(np.ceil(step / integration_step - 1e-9))),
        ground=plant.boolean("ground", True),
        floor=plant.number("floor", 0.0, hi=0.0),
        rotor_bandwidth=bandwidth if bandwidth > 0 else None,
        command_timeout=plant.number("command_timeout", 0.1, lo=0.0, lo_open=True),
        position_sigma=mocap.number("position_sigma", 0.0, lo=0.0),
        attitude_sigma=np.deg2rad(mocap.number("attitude_sigma_deg", 0.0, lo=0.0)),
        latency=mocap.number("latency", 0.0, lo=0.0, hi=1.0),
        sinusoids=dist.string("sinusoids", "none", choices=("none", "74", "75")),
        sinusoid_scale=dist.number("sinusoid_scale", 1.0),
        sinusoid_mirror=dist.integer("sinusoid_mirror", 1, lo=1, hi=4),
        gusts=dist.boolean("gusts", False),
        gust_params={k: gusts.number(k) for k in gusts.table},
        initial_position=tuple(plant.vector("initial_position", 3, (0.0, 0.0, 0.0))),
        initial_yaw=plant.number("initial_yaw", 0.0),
        faults=faults,
        seed=plant.integer("seed", 0, lo=0),
        duration=plant.number("duration", 60.0, lo=0.0, lo_open=True),
    )


class Plant:
    """The simulated vehicles: one on the wire (``seeds`` left out: the config's seed), or a batch of N with one
    seed each (qfc.studies.batch), every array with the leading vehicle axis. Vehicle i of a batch flies what a
    single plant with seed ``seeds[i]`` flies: its own gusts and motion-capture noise (sitl.noise); the
    deterministic parts (sinusoids (74), the fault schedule) are the config's for all."""

    def __init__(self, cfg: PlantConfig, seeds: Sequence[int] | None = None):
        self.cfg = cfg
        self.p = cfg.vehicle
        self.seeds = [cfg.seed] if seeds is None else [int(s) for s in seeds]
        n = self.n = len(self.seeds)
        if n < 1:
            raise ValueError("a plant needs at least one vehicle")
        self.dynamics = QuadrotorDynamics(self.p, cfg.rotor_bandwidth, cfg.ground, cfg.substeps, cfg.floor)
        self.sinusoids = (
            SinusoidDisturbance(cfg.sinusoids, cfg.sinusoid_scale, cfg.sinusoid_mirror)
            if cfg.sinusoids != "none" else None
        )
        self.gusts = FanGusts(self.p, NormalStreams(self.seeds, GUST_STREAM, 1), **cfg.gust_params) \
            if cfg.gusts else None
        width = MotionCapture.noise_width(cfg.position_sigma, cfg.attitude_sigma)
        self.mocap = MotionCapture(
            NormalStreams(self.seeds, MOCAP_STREAM, width) if width else None, cfg.step, cfg.position_sigma,
            cfg.attitude_sigma, cfg.latency,
        )
        self.faults = FaultSchedule()
        for f in cfg.faults:
            self.faults.schedule(int(f["rotor"]), float(f["loe"]), float(f.get("at", 0.0)),
                                 None if f.get("until") is None else float(f["until"]))
        self.state = np.zeros((n, STATE_SIZE))
        self.state[:, XI1] = cfg.initial_position
        self.state[:, 8] = cfg.initial_yaw
        if cfg.rotor_bandwidth is not None and cfg.initial_position[2] > cfg.floor:  # in the air: rotors running
            self.state[:, ROTORS] = self.p.hover_thrust
        self.k = 0
        self.thrust_cmd = np.zeros((n, 4))
        self.d_xi = np.zeros((n, 3))
        self.d_eta = np.zeros((n, 3))
        self.gamma = np.zeros((n, 4))
        self._update_inputs()
        self.mocap.record(0, self.state[:, XI1], self.state[:, ETA1])

    @property
    def t(self) -> float:
        return self.k * self.cfg.step

    def _update_inputs(self) -> None:
        t, n = self.t, self.n
        d_xi = np.zeros((n, 3))
        d_eta = np.zeros((n, 3))
        if self.sinusoids is not None:
            a, b = self.sinusoids(t, n)
            d_xi += a
            d_eta += b
        if self.gusts is not None:
            a, b = self.gusts.step(self.cfg.step, n)
            d_xi += a
            d_eta += b
        self.d_xi, self.d_eta = d_xi, d_eta
        self.gamma = np.broadcast_to(self.faults.gamma(t), (n, 4))

    def measurement(self, k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pose the companion receives at step k (default: now), ((N, 3) position, (N, 3) Euler angles).

        With a mocap delay of at least one step, the pose of step k + 1 is known before step k is taken.
        """
        return self.mocap.report(self.k if k is None else k)

    def step(self, thrust_cmd: np.ndarray) -> None:
        """Hold ``thrust_cmd`` (N, 4) in newtons over one step and advance the clock."""
        self.thrust_cmd = np.minimum(np.maximum(thrust_cmd, 0.0), self.p.T_max)
        self.state = self.dynamics.step(
            self.state, self.thrust_cmd, self.gamma, self.d_xi, self.d_eta, self.cfg.step
        )
        self.k += 1
        self._update_inputs()
        self.mocap.record(self.k, self.state[:, XI1], self.state[:, ETA1])

    def truth_row(self) -> np.ndarray:
        """The log row of the current instant, in sitl.truthlog.COLUMNS order (vehicle 0)."""
        return self.truth_rows()[0]

    def truth_rows(self) -> np.ndarray:
        """(N, len(COLUMNS)): every vehicle's log row of the current instant, in sitl.truthlog.COLUMNS order."""
        s = self.state
        delivered = (1.0 - self.gamma) * s[:, ROTORS]
        return np.concatenate(
            [
                np.full((self.n, 1), self.t),
                s[:, XI1],
                s[:, XI2],
                s[:, ETA1],
                s[:, ETA2],
                self.thrust_cmd,
                delivered,
                self.gamma,
                self.d_xi,
                self.d_eta,
                self.dynamics.contact(self.state).astype(float)[:, None],
            ],
            axis=1,
        )
