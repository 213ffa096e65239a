"""`qfc report compare` (qfc/studies/compare.py): a short run (2 trials) whose table has a row per
controller, PNG plots, and the averaging over trials of (20)."""

from __future__ import annotations

import numpy as np
import pytest

from qfc.cli import main
from qfc.config import ConfigError
from qfc.metrics import AXES
from qfc.studies.compare import ControllerEntry, Trial, load_spec, summarize

CONTROLLERS = ("pid", "sta", "ctc", "stsmc", "ntsmc", "aem", "aem_fast")


def test_spec_lists_every_controller():
    spec = load_spec()
    assert tuple(e.name for e in spec.controllers) == CONTROLLERS
    assert spec.scenario == "helix47_gusts"


def test_short_comparison_has_a_row_per_controller(tmp_path, capsys):
    rc = main(["report", "compare", "--trials", "2", "--duration", "5.5", "--out", str(tmp_path)])
    assert rc == 0
    out = capsys.readouterr().out
    assert "2 trial(s) per controller" in out
    summary = out[out.index("Summary"):].splitlines()
    rows = {line.split()[0]: line.split()[1:] for line in summary[2:] if line and line.split()[0] in CONTROLLERS}
    assert set(rows) == set(CONTROLLERS)
    for name, cells in rows.items():
        values = [float(c) for c in cells]
        assert all(np.isfinite(values)), name
        assert 0 < values[3] < 0.5, name  # xi index mean: flying, not diverged, not zero
    for name in CONTROLLERS:
        assert f"[{name}]" in out  # its Table 5/6 block
    for png in ("position.png", "angles.png", "thrusts.png", "rms_index.png"):
        assert (tmp_path / png).stat().st_size > 10_000


def fake_trial(t: np.ndarray, level: float, tilt_deg: float) -> Trial:
    n = len(t)
    index = {axis: np.full(n, level) for axis in AXES}
    index["x"] = level * (1 + np.sin(t))
    tilt = np.zeros((n, 2))
    tilt[n // 2, 0] = np.deg2rad(tilt_deg)
    return Trial(t, index, np.zeros((n, 3)), np.zeros((n, 4)), np.zeros(n), tilt, np.full((n, 4), 4.0), 0, 0)


def test_summary_averages_the_index_over_trials_before_min_mean_max():
    t = np.arange(0.0, 10.0, 0.002)
    trials = [fake_trial(t, 0.01, 3.0), fake_trial(t, 0.03, 7.0)]
    res = summarize(ControllerEntry("x", None, {}), trials, 5.0, 4.0)
    m = t >= 5.0
    avg = 0.02 * (1 + np.sin(t[m]))  # F_bar(t) of (20)
    assert res.table["x"]["mean"] == pytest.approx(avg.mean())
    assert res.table["x"]["max"] == pytest.approx(avg.max())
    assert res.table["x"]["min"] == pytest.approx(avg.min())
    assert res.table["z"]["mean"] == pytest.approx(0.02)
    assert res.peak_roll_deg == pytest.approx(7.0)
    assert res.effort == pytest.approx(0.0)


def test_unknown_controller_in_only_is_refused():
    from qfc.studies.compare import run_campaign

    with pytest.raises(ConfigError, match="unknown controller"):
        run_campaign(load_spec(), 1, 1.0, only=["lqr"])
