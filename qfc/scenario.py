"""Scenario files (configs/scenarios/NAME.toml): a whole flight in one place.

    [scenario]   description, duration (s), seed, profile (configs/sitl/), companion (configs/companion/),
                 base (another scenario this one starts from)
    [plant] [mocap] [disturbances] [gusts] [[faults]]        -> override the plant profile
    [vehicle_spread] [battery] [ground_effect]               -> (the realism tables, docs/realism.md)
    [trajectory] [observer] [position_controller] [attitude_controller] [allocation]
                                                             -> override the companion config

With ``base``, the base scenario's tables are merged under this file's (nested tables key by key; arrays such
as [[faults]] replaced whole), so a family of flights (configs/scenarios/fd_*.toml) keeps its common setup in
one file and each member states only what differs.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from qfc.config import ConfigError, Section, load_toml, merge, resolve

PLANT_TABLES = ("plant", "mocap", "disturbances", "gusts", "faults", "vehicle_spread", "battery", "ground_effect")
COMPANION_TABLES = (
    "vehicle", "trajectory", "observer", "position_controller", "attitude_controller", "allocation", "actuators",
    "diagnoser", "fault_estimator", "supervisor", "pose_gate", "failsafe",
)


@dataclass
class Scenario:
    name: str
    source: str
    description: str = ""
    duration: float = 60.0
    seed: int = 1
    profile: str = "realistic"
    companion: str = "default"
    plant_overrides: dict[str, Any] = field(default_factory=dict)
    companion_overrides: dict[str, Any] = field(default_factory=dict)


def scenario_data(name: str | Path, seen: tuple[str, ...] = ()) -> tuple[Path, dict[str, Any]]:
    """A scenario file's tables with its ``base`` chain merged under them (``base`` itself removed)."""
    path = resolve(name, "scenarios")
    if str(path) in seen:
        raise ConfigError(f"{path} [scenario] base: a cycle ({' -> '.join(seen + (str(path),))})")
    data = load_toml(path)
    head = data.get("scenario", {})
    base = head.get("base") if isinstance(head, dict) else None
    if base is None:
        return path, data
    if not isinstance(base, str) or not base:
        raise ConfigError(f"{path} [scenario] base: must be a scenario name, got {base!r}")
    _, under = scenario_data(base, seen + (str(path),))
    own = dict(data, scenario={k: v for k, v in head.items() if k != "base"})
    return path, merge(under, own)


def load_scenario(name: str | Path) -> Scenario:
    path, data = scenario_data(name)
    src = str(path)
    head = Section(data.get("scenario"), src, ("scenario",))
    head.check_known({"description", "duration", "seed", "profile", "companion"})
    unknown = set(data) - {"scenario", *PLANT_TABLES, *COMPANION_TABLES}
    if unknown:
        raise ConfigError(f"{src} [{sorted(unknown)[0]}]: unknown table (known: scenario, "
                          f"{', '.join(PLANT_TABLES + COMPANION_TABLES)})")
    return Scenario(
        name=path.stem,
        source=src,
        description=head.string("description", ""),
        duration=head.number("duration", 60.0, lo=0.0, lo_open=True),
        seed=head.integer("seed", 1, lo=0),
        profile=head.string("profile", "realistic"),
        companion=head.string("companion", "default"),
        plant_overrides={k: data[k] for k in PLANT_TABLES if k in data},
        companion_overrides={k: data[k] for k in COMPANION_TABLES if k in data},
    )
