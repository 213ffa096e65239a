"""The simulated QBall2: dynamics, disturbances, faults and motion capture, with no I/O.

:class:`Plant` owns the true state and the clock. ``step(thrust_cmd)`` holds the command over one step
and advances; ``measurement()`` is what the camera reports now and ``pose_delivered()`` whether it reaches the
companion at all (a lossy link, sitl.mocap). The server (sitl/server.py) puts this on the wire.

The plant may fly a vehicle that is not the nominal one (docs/realism.md): a drawn body (``vehicle_draw``,
sitl.vehicle), ``esc`` rotors, battery sag and ground effect (sitl.rotors), latency jitter, dropped frames and
outliers (sitl.mocap). Each is off by default; the ``lab`` profile turns them all on. The companion is never
told: ``cfg.vehicle`` stays the nominal vehicle file.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from qfc.config import ConfigError, Section, load_toml, merge, resolve
from qfc.model import QBall2Params, load_vehicle
from sitl.disturbances import FanGusts, SinusoidDisturbance
from sitl.dynamics import ETA1, ROTORS, STATE_SIZE, XI1, QuadrotorDynamics
from sitl.faults import FaultSchedule
from sitl.mocap import GilbertElliott, MarkerSwaps, MotionCapture
from sitl.noise import NormalStreams, UniformStreams
from sitl.rotors import ROTOR_MODELS, Battery, BatterySettings, GroundEffect, Rotors
from sitl.truthlog import COLUMNS
from sitl.vehicle import VehicleSpread, draw_vehicles

# A vehicle's generators are seeded with [seed, stream]; each random effect has its own stream. (The vehicle
# draw is seeded with [draw, sitl.vehicle.VEHICLE_STREAM], without the seed.)
GUST_STREAM, MOCAP_STREAM, JITTER_STREAM, DROP_STREAM, OUTLIER_STREAM, OUTLIER_DIRECTION_STREAM = 1, 2, 3, 4, 5, 6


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
    # Realism (docs/realism.md); the defaults are the thesis's model, bit for bit.
    vehicle_draw: tuple[int, ...] = (0,)  # one draw for every vehicle, or one per vehicle of a batch
    spread: VehicleSpread = field(default_factory=VehicleSpread)
    rotor_model: str = "lag"
    rotor_radius: float = 0.127
    battery: BatterySettings | None = None
    ground_effect: bool = False
    rotor_height: float = 0.2
    latency_jitter: float = 0.0
    drop_rate: float = 0.0
    drop_burst: float = 1.0
    outlier_rate: float = 0.0
    outlier_distance: float = 0.03
    outlier_angle: float = float(np.deg2rad(3.0))

    def draws(self, n: int) -> list[int]:
        """The vehicle draw of each of n vehicles."""
        d = self.vehicle_draw
        if len(d) not in (1, n):
            raise ConfigError(f"[plant] vehicle_draw: {len(d)} draws for {n} vehicles (give one, or one each)")
        return list(d) * n if len(d) == 1 else list(d)

    @property
    def realism(self) -> bool:
        """Anything beyond the thesis model and the realistic profile is on."""
        return (any(self.vehicle_draw) or self.rotor_model != "lag" or self.battery is not None
                or self.ground_effect or self.latency_jitter > 0 or self.drop_rate > 0 or self.outlier_rate > 0)


GUST_KEYS = {"mean_speed", "min_speed", "max_speed", "sigma", "tau", "azimuth_deg", "drag_gain"}


def profile_data(name: str | Path, seen: tuple[str, ...] = ()) -> tuple[Path, dict[str, Any]]:
    """A profile file's tables; ``base = "NAME"`` in its [plant] table starts from another profile and states
    only what differs (nested tables merged key by key)."""
    path = resolve(name, "sitl")
    data = load_toml(path)
    head = data.get("plant", {})
    base = head.get("base") if isinstance(head, dict) else None
    if base is None:
        return path, data
    if not isinstance(base, str) or str(path) in seen:
        raise ConfigError(f"{path} [plant] base: must name another profile, without cycles")
    _, under = profile_data(base, seen + (str(path),))
    own = {"profile": path.stem, **{k: v for k, v in head.items() if k != "base"}}  # its own name, not the base's
    return path, merge(under, dict(data, plant=own))


def _draws(plant: Section) -> tuple[int, ...]:
    """[plant] vehicle_draw: an integer >= 0, or an array of them (one per vehicle of a batch)."""
    value = plant.table.get("vehicle_draw", 0)
    items = value if isinstance(value, list) and value else [value]
    return tuple(Section({"vehicle_draw": v}, plant.source, plant.path).integer("vehicle_draw", lo=0)
                 for v in items)


def plant_config(
    profile: str | Path = "realistic", overrides: dict[str, Any] | None = None, source: str = ""
) -> PlantConfig:
    """Profile file (configs/sitl/NAME.toml) merged with ``overrides`` (e.g. a scenario's tables)."""
    path, data = profile_data(profile)
    data = merge(data, overrides or {})
    src = f"{path}{' + ' + source if source else ''}"
    plant = Section(data.get("plant"), src, ("plant",))
    plant.check_known({"profile", "vehicle", "step", "integration_step", "ground", "floor", "rotor_bandwidth",
                       "command_timeout", "initial_position", "initial_yaw", "seed", "duration",
                       "vehicle_draw", "rotor_model", "rotor_radius"})
    mocap = Section(data.get("mocap"), src, ("mocap",))
    mocap.check_known({"position_sigma", "attitude_sigma_deg", "latency", "latency_jitter", "drop_rate",
                       "drop_burst", "outlier_rate", "outlier_distance", "outlier_angle_deg"})
    ground_effect = Section(data.get("ground_effect"), src, ("ground_effect",))
    ground_effect.check_known({"enabled", "rotor_height"})
    drop_rate = mocap.number("drop_rate", 0.0, lo=0.0, hi=0.5)
    drop_burst = mocap.number("drop_burst", 1.0, lo=1.0)
    reason = GilbertElliott.check(drop_rate, drop_burst)
    if reason:
        raise ConfigError(f"{mocap.where} drop_rate: {reason}")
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
        vehicle_draw=_draws(plant),
        spread=VehicleSpread.from_config(Section(data.get("vehicle_spread"), src, ("vehicle_spread",))),
        rotor_model=plant.string("rotor_model", "lag", choices=ROTOR_MODELS),
        rotor_radius=plant.number("rotor_radius", 0.127, lo=0.0, lo_open=True),
        battery=BatterySettings.from_config(Section(data.get("battery"), src, ("battery",))),
        ground_effect=ground_effect.boolean("enabled", False),
        rotor_height=ground_effect.number("rotor_height", 0.2, lo=0.0),
        latency_jitter=mocap.number("latency_jitter", 0.0, lo=0.0, hi=0.5),
        drop_rate=drop_rate,
        drop_burst=drop_burst,
        outlier_rate=mocap.number("outlier_rate", 0.0, lo=0.0, hi=1.0),
        outlier_distance=mocap.number("outlier_distance", 0.03, lo=0.0),
        outlier_angle=float(np.deg2rad(mocap.number("outlier_angle_deg", 3.0, lo=0.0))),
    )


class Plant:
    """The simulated vehicles: one on the wire (``seeds`` left out: the config's seed), or a batch of N with one
    seed each (qfc.studies.batch), every array with the leading vehicle axis. Vehicle i of a batch flies what a
    single plant with seed ``seeds[i]`` (and vehicle draw ``draws[i]``) flies: its own gusts, motion-capture
    noise and link (sitl.noise) and its own drawn body (sitl.vehicle); the deterministic parts (sinusoids (74),
    the fault schedule) are the config's for all. ``draws`` left out: the config's ``vehicle_draw``."""

    def __init__(self, cfg: PlantConfig, seeds: Sequence[int] | None = None, draws: Sequence[int] | None = None):
        self.cfg = cfg
        self.p = cfg.vehicle  # the nominal vehicle (the wire's T_max, the companion's model)
        self.seeds = [cfg.seed] if seeds is None else [int(s) for s in seeds]
        n = self.n = len(self.seeds)
        if n < 1:
            raise ValueError("a plant needs at least one vehicle")
        self.draws = cfg.draws(n) if draws is None else [int(d) for d in draws]
        if len(self.draws) != n or min(self.draws) < 0:
            raise ValueError(f"one vehicle draw >= 0 per vehicle, got {self.draws} for {n}")
        self.body = draw_vehicles(self.p, self.draws, cfg.spread)  # the true vehicles
        self.rotors = Rotors(cfg.rotor_bandwidth, cfg.rotor_model)
        self.battery = Battery(n, cfg.battery, cfg.rotor_radius) if cfg.battery is not None else None
        self.dynamics = QuadrotorDynamics(
            self.p, cfg.rotor_bandwidth, cfg.ground, cfg.substeps, cfg.floor, body=self.body, rotors=self.rotors,
            ground_effect=GroundEffect(cfg.rotor_radius, cfg.rotor_height, cfg.floor) if cfg.ground_effect else None,
        )
        self.sinusoids = (
            SinusoidDisturbance(cfg.sinusoids, cfg.sinusoid_scale, cfg.sinusoid_mirror)
            if cfg.sinusoids != "none" else None
        )
        self.gusts = FanGusts(self.body, NormalStreams(self.seeds, GUST_STREAM, 1), **cfg.gust_params) \
            if cfg.gusts else None
        width = MotionCapture.noise_width(cfg.position_sigma, cfg.attitude_sigma)
        self.mocap = MotionCapture(
            NormalStreams(self.seeds, MOCAP_STREAM, width) if width else None, cfg.step, cfg.position_sigma,
            cfg.attitude_sigma, cfg.latency,
            jitter=cfg.latency_jitter,
            jitter_noise=UniformStreams(self.seeds, JITTER_STREAM, 1) if cfg.latency_jitter > 0 else None,
            drops=GilbertElliott(UniformStreams(self.seeds, DROP_STREAM, 1), cfg.drop_rate, cfg.drop_burst)
            if cfg.drop_rate > 0 else None,
            outliers=MarkerSwaps(UniformStreams(self.seeds, OUTLIER_STREAM, 1),
                                 NormalStreams(self.seeds, OUTLIER_DIRECTION_STREAM, 6), cfg.outlier_rate,
                                 cfg.outlier_distance, cfg.outlier_angle) if cfg.outlier_rate > 0 else None,
        )
        self.faults = FaultSchedule()
        for f in cfg.faults:
            self.faults.schedule(int(f["rotor"]), float(f["loe"]), float(f.get("at", 0.0)),
                                 None if f.get("until") is None else float(f["until"]))
        self.state = np.zeros((n, STATE_SIZE))
        self.state[:, XI1] = cfg.initial_position
        self.state[:, 8] = cfg.initial_yaw
        if cfg.rotor_bandwidth is not None and cfg.initial_position[2] > cfg.floor:  # in the air: rotors running
            self.state[:, ROTORS] = self.rotors.state_for(self.p.hover_thrust)
        self.k = 0
        self.thrust_cmd = np.zeros((n, 4))
        self.d_xi = np.zeros((n, 3))
        self.d_eta = np.zeros((n, 3))
        self.gamma = np.zeros((n, 4))
        drawn = any(self.draws)
        self._efficiency = self.body.rotor_efficiency if drawn else None
        self.rotor_gain: np.ndarray | None = self._efficiency  # (N, 4) efficiency x battery, None: all 1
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
        # Every input (N, k) and C-contiguous: what the dynamics' kernels take without a copy.
        self.gamma = np.repeat(self.faults.gamma(t)[None, :], n, axis=0)
        if self.battery is not None:
            factor = self.battery.factor
            self.rotor_gain = factor * self._efficiency if self._efficiency is not None else \
                np.repeat(factor, 4, axis=1)

    def measurement(self, k: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Pose the companion receives at step k (default: now), ((N, 3) position, (N, 3) Euler angles); where
        :meth:`pose_delivered` is False, the last delivered pose again.

        With a mocap delay of at least one step, the pose of step k + 1 is known before step k is taken.
        """
        return self.mocap.report(self.k if k is None else k)

    def pose_delivered(self, k: int | None = None) -> np.ndarray:
        """(N,) bool: the pose of step k (default: now) reaches the companion (False: a dropped frame, or no
        new frame yet under latency jitter: nothing is sent)."""
        return self.mocap.delivered(self.k if k is None else k)

    def delivered_thrust(self) -> np.ndarray:
        """(N, 4) what each rotor delivers now, N: faults (3), efficiency, battery and ground effect included."""
        return self.dynamics.delivered(self.state, self.gamma, self.rotor_gain)

    def step(self, thrust_cmd: np.ndarray) -> None:
        """Hold ``thrust_cmd`` (N, 4) in newtons over one step and advance the clock."""
        self.thrust_cmd = np.minimum(np.maximum(thrust_cmd, 0.0), self.p.T_max)
        self.state = self.dynamics.step(
            self.state, self.thrust_cmd, self.gamma, self.d_xi, self.d_eta, self.cfg.step, self.rotor_gain
        )
        if self.battery is not None:
            self.battery.step(self.delivered_thrust(), self.cfg.step)
        self.k += 1
        self._update_inputs()
        self.mocap.record(self.k, self.state[:, XI1], self.state[:, ETA1])

    def describe(self) -> str:
        """What this plant flies, in a few lines, so that a run can be reproduced: profile, seeds, each
        vehicle's draw and drawn parameters, the rotor, battery, ground-effect and link settings."""
        c, sp = self.cfg, self.cfg.spread
        nominal = ", ".join(f"{k} {getattr(c.vehicle, k):g}" for k in c.vehicle.__dataclass_fields__)
        lines = [f"profile {c.profile}, step {c.step:g} s, seeds {self.seeds}, vehicle draws {self.draws}; "
                 f"nominal vehicle (the companion's): {nominal}",
                 f"spread (uniform, half-widths): mass {sp.mass:.0%}, inertia {sp.inertia:.0%}, damping "
                 f"{sp.damping:.0%}, L {sp.arm:.0%}, K_tau {sp.K_tau:.0%}, rotor efficiency "
                 f"{sp.rotor_efficiency:.0%}, centre of mass {1e3 * sp.com_offset:g} mm per axis"]
        lines += [f"vehicle {i}: " + self.body.describe(i) for i in range(self.n)]
        rotor = "ideal" if c.rotor_bandwidth is None else \
            f"{c.rotor_model}, bandwidth {c.rotor_bandwidth:g} rad/s"
        battery = "off" if c.battery is None else \
            (f"{c.battery.capacity:g} Wh, {c.battery.v_full:g} -> {c.battery.v_empty:g} V, efficiency "
             f"{c.battery.efficiency:g}")
        ge = f"rotor height {c.rotor_height:g} m at rest" if c.ground_effect else "off"
        lines.append(f"rotors: {rotor}, radius {c.rotor_radius:g} m; battery: {battery}; ground effect: {ge}")
        lines.append(f"mocap: latency {c.latency:g} s (+-{c.latency_jitter:g} s, {self.mocap.delay_steps}.."
                     f"{self.mocap.max_delay_steps} steps), noise {c.position_sigma:g} m / "
                     f"{np.rad2deg(c.attitude_sigma):g} deg, drops {c.drop_rate:g} (bursts {c.drop_burst:g} "
                     f"frames), outliers {c.outlier_rate:g} ({c.outlier_distance:g} m, "
                     f"{np.rad2deg(c.outlier_angle):g} deg)")
        lines.append(f"flight: {c.duration:g} s from {list(c.initial_position)}, ground {c.ground}, sinusoids "
                     f"{c.sinusoids}, gusts {'on' if c.gusts else 'off'}, {len(c.faults)} scheduled faults")
        return "\n".join(lines)

    def truth_row(self) -> np.ndarray:
        """The log row of the current instant, in sitl.truthlog.COLUMNS order (vehicle 0)."""
        return self.truth_rows()[0]

    def truth_rows(self) -> np.ndarray:
        """(N, len(COLUMNS)): every vehicle's log row of the current instant, in sitl.truthlog.COLUMNS order."""
        s = self.state
        rows = np.empty((self.n, len(COLUMNS)))
        rows[:, 0] = self.t
        rows[:, 1:13] = s[:, 0:12]  # xi1, xi2, eta1, eta2
        rows[:, 13:17] = self.thrust_cmd
        rows[:, 17:21] = self.delivered_thrust()
        rows[:, 21:25] = self.gamma
        rows[:, 25:28] = self.d_xi
        rows[:, 28:31] = self.d_eta
        rows[:, 31] = self.dynamics.contact(s)
        return rows
