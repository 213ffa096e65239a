"""The shipped bounds files were calibrated with the companions that fly them.

A bounds file (configs/diagnoser/) records the companion settings it was measured with; a companion that differs
draws a warning at start-up, and its false-alarm rate is no longer what the calibration measured. Every shipped
companion config and every scenario must fly with bounds measured on itself: change a gain, recalibrate
(`qfc calibrate`, the command is in the bounds file's header).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from qfc.config import ConfigError
from qfc.loop import FlightStack, companion_config
from qfc.model import load_vehicle
from qfc.scenario import load_scenario

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def _warnings(name: str, overrides: dict) -> list[str]:
    cfg, src = companion_config(name, overrides)
    if "diagnoser" not in cfg:
        return []
    stack = FlightStack(cfg, src, load_vehicle(cfg.get("vehicle", {}).get("name", "qball2")))
    return stack.warnings


@pytest.mark.parametrize("name", sorted(p.stem for p in (CONFIGS / "companion").glob("*.toml")))
def test_each_companion_config_matches_its_bounds(name):
    assert _warnings(name, {}) == []


# These fly another trajectory (or rotor) than the one their bounds were measured on and warn so: the bounds of
# Ch. 3 belong to one trajectory ([fd-sharp] makes them carry over). Strict: a fix makes these pass and must
# take them off this list.
OTHER_TRAJECTORY = {"hover", "takeoff_landing", "helix47_ideal"}


@pytest.mark.parametrize("name", [
    pytest.param(n, marks=pytest.mark.xfail(strict=True, reason="bounds measured on another trajectory"))
    if n in OTHER_TRAJECTORY else n
    for n in sorted(p.stem for p in (CONFIGS / "scenarios").glob("*.toml"))])
def test_each_scenario_matches_its_bounds(name):
    scn = load_scenario(name)
    try:
        warnings = _warnings(scn.companion, scn.companion_overrides)
    except ConfigError as exc:  # a scenario that is not a whole flight on its own would say so here
        pytest.fail(f"{name}: {exc}")
    assert warnings == []
