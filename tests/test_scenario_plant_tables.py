"""A scenario may override every table of a plant profile (qfc/scenario.py PLANT_TABLES), the realism tables of
configs/sitl/lab.toml included: [vehicle_spread], [battery], [ground_effect] (docs/realism.md). Before, a scenario
with one of them was refused as an unknown table."""

from __future__ import annotations

import pytest

from qfc.config import ConfigError
from qfc.scenario import PLANT_TABLES, load_scenario
from qfc.sim import build
from sitl.plant import profile_data


def test_every_table_of_a_shipped_profile_is_a_plant_table():
    for profile in ("ideal", "realistic", "lab"):
        _, data = profile_data(profile)
        assert set(data) <= set(PLANT_TABLES), (profile, sorted(set(data) - set(PLANT_TABLES)))


def test_a_scenario_override_of_the_realism_tables_reaches_the_plant(tmp_path):
    path = tmp_path / "hover_lab_variant.toml"
    path.write_text('[scenario]\nbase = "hover"\nprofile = "lab"\n'
                    "[vehicle_spread]\nmass = 0.2\ncom_offset = 0.001\n"
                    "[battery]\ncapacity = 5.0\nv_empty = 9.9\n"
                    "[ground_effect]\nrotor_height = 0.35\n")
    scn = load_scenario(path)
    assert {"vehicle_spread", "battery", "ground_effect"} <= set(scn.plant_overrides)
    plant, _ = build(str(path), duration=0.1)
    cfg = plant.cfg
    assert cfg.spread.mass == 0.2 and cfg.spread.com_offset == 0.001
    assert cfg.spread.inertia == 0.15  # the profile's, not overridden
    assert cfg.battery is not None and cfg.battery.capacity == 5.0 and cfg.battery.v_empty == 9.9
    assert cfg.battery.v_full == 12.6
    assert cfg.ground_effect and cfg.rotor_height == 0.35
    # The drawn vehicle uses the scenario's spread: draw 1's mass moves 4x as far from the nominal as with 5 %.
    plain = tmp_path / "hover_lab.toml"
    plain.write_text('[scenario]\nbase = "hover"\nprofile = "lab"\n')
    lab, _ = build(str(plain), duration=0.1)
    nominal = plant.p.mass
    wide, narrow = float(plant.body.mass[0]) - nominal, float(lab.body.mass[0]) - nominal
    assert wide == pytest.approx(4.0 * narrow, rel=1e-9) and narrow != 0.0


def test_a_misspelt_key_in_a_realism_table_of_a_scenario_is_refused(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text('[scenario]\nbase = "hover"\nprofile = "lab"\n[battery]\ncapacty = 5.0\n')
    with pytest.raises(ConfigError, match=r"\[battery\].*capacty"):
        build(str(path), duration=0.1)
