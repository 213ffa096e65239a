"""`qfc report compare` over drawn vehicles (issue 11): every controller flies the same seeds on each drawn vehicle,
the report has one row per vehicle and the spread (min / max over vehicles) around the mean; a controller table's
``plant`` overrides apply after the draw; ``--vehicles`` parses ranges."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.cli import main
from qfc.config import ConfigError
from qfc.studies.compare import THESIS_TABLE_5, load_spec, parse_draws, plant_overrides, run_campaign

SPEC = """
[compare]
scenario = "helix47_gusts"
companion = "baseline"
profile = "{profile}"
vehicle_draws = [1, 2]
trials = 1
t0 = 1.0
window = 0.5

[controllers.ctc]
attitude_controller = {{ type = "ctc", gain_set = 1, zeta = [0.3, 0.3, 0.003] }}
"""


def spec_file(tmp_path, profile: str):
    path = tmp_path / f"two_{profile}.toml"
    path.write_text(SPEC.format(profile=profile))
    return path


@pytest.mark.parametrize("profile", ["realistic", "lab"])
def test_two_drawn_vehicles_give_different_rows_and_a_spread_that_bounds_the_mean(tmp_path, profile):
    spec = load_spec(spec_file(tmp_path, profile))
    assert spec.vehicle_draws == [1, 2] and spec.profile == profile
    (res,) = run_campaign(spec, duration=2.0)
    assert [v.draw for v in res.vehicles] == [1, 2]
    assert [tr.draw for tr in res.trials] == [1, 2] and [tr.seed for tr in res.trials] == [1, 1]  # same seed
    a, b = res.vehicles
    # Same seed, same gusts and noise: only the drawn vehicle differs, and it must show in every position axis.
    for axis in ("x", "y", "z"):
        assert a.mean[axis] > 0 and b.mean[axis] > 0
        assert abs(a.mean[axis] - b.mean[axis]) > 1e-3 * max(a.mean[axis], b.mean[axis]), axis
    for axis in ("x", "y", "z", "xi", "psi"):
        lo, hi = res.spread[axis]
        assert lo < hi, axis
        assert lo <= res.table[axis]["mean"] <= hi, axis
        # the pooled (20) mean is the mean over vehicles of each vehicle's mean (same trials per vehicle)
        assert res.table[axis]["mean"] == pytest.approx(np.mean([v.mean[axis] for v in res.vehicles]))
    assert res.airborne == 2 and res.within_tilt == 2  # 2 s of a helix: in the air, level


def test_cli_prints_the_spread_and_a_row_per_vehicle(tmp_path, capsys):
    rc = main(["report", "compare", "--spec", str(spec_file(tmp_path, "realistic")), "--vehicles", "3-4",
               "--profile", "lab", "--trials", "1", "--duration", "2.0", "--no-plots", "--thesis"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "on each of 2 drawn vehicle(s) (draws 3, 4) on plant profile lab" in out
    spread = out[out.index("Spread over vehicles"):out.index("Per vehicle")].splitlines()
    (row,) = [line for line in spread if line.startswith("ctc ")]
    assert row.split()[-2:] == ["2/2", "2/2"]  # airborne, tilt
    per = out[out.index("Per vehicle"):].splitlines()
    rows = [line.split() for line in per if line.startswith("ctc ")]
    assert [r[1] for r in rows] == ["3", "4"]
    assert rows[0][2:6] != rows[1][2:6]
    assert f"{THESIS_TABLE_5['x'][1]:.4f}" in out  # Table 5 beside the block


def test_entry_plant_overrides_win_over_the_draw_and_keep_the_scenario():
    ov = plant_overrides("helix47_gusts", "lab", 5, {"plant": {"vehicle_draw": 0}})
    assert ov["plant"]["vehicle_draw"] == 0
    assert ov["plant"]["rotor_model"] == "esc"  # the lab profile's
    assert ov["disturbances"]["gusts"] is True  # the scenario's, over the profile's gusts = false
    assert plant_overrides("helix47_gusts", None, 3)["plant"] == {"vehicle_draw": 3}
    assert plant_overrides("helix47_gusts", None, None) == {}


def test_vehicle_ranges_parse():
    assert parse_draws("1-10") == list(range(1, 11))
    assert parse_draws("1-3,7") == [1, 2, 3, 7]
    assert parse_draws("0") == [0]
    for bad in ("3-1", "1,1", "a", "-2", ""):
        with pytest.raises(ConfigError, match="--vehicles"):
            parse_draws(bad)


def test_shipped_thesis_specs_load():
    hw = load_spec("thesis_hardware")
    assert hw.profile == "lab" and hw.vehicle_draws == list(range(1, 11)) and hw.thesis
    effects = load_spec("thesis_effects")
    assert effects.controllers[0].name == "lab" and effects.controllers[0].plant == {}
    assert all(e.plant for e in effects.controllers[1:])
