"""Companion configs built on another (qfc.loop.companion_data): ``[companion] base`` and ``tables_from``; a
table the file writes replaces the base's whole."""

from __future__ import annotations

import pytest

from qfc.config import ConfigError
from qfc.loop import FlightStack, companion_config
from qfc.model import load_vehicle


def test_the_sequential_companion_is_the_default_with_sharps_diagnoser():
    seq, _ = companion_config("sequential")
    default, _ = companion_config("default")
    sharp, _ = companion_config("sharp")
    assert "companion" not in seq
    assert seq["diagnoser"] == sharp["diagnoser"] and "bounds" not in seq["diagnoser"]
    assert {k: v for k, v in seq.items() if k != "diagnoser"} == {k: v for k, v in default.items() if k != "diagnoser"}
    stack = FlightStack(seq, "sequential", load_vehicle())
    assert type(stack.diagnoser).__name__ == "SequentialDiagnoser" and stack.supervisor is not None


def test_a_written_table_replaces_the_bases_whole_and_overrides_still_merge(tmp_path):
    path = tmp_path / "mine.toml"
    path.write_text('[companion]\nbase = "default"\n\n[diagnoser]\ntype = "residuals"\n')
    cfg, src = companion_config(str(path), {"diagnoser": {"delta": [2.0, 30.0, 30.0, 0.6]}})
    assert src == str(path)
    assert cfg["diagnoser"] == {"type": "residuals", "delta": [2.0, 30.0, 30.0, 0.6]}  # no "bounds" from default
    assert cfg["supervisor"] == companion_config("default")[0]["supervisor"]


@pytest.mark.parametrize("head, message", [
    ('base = "default"\nparent = "x"', "parent: unknown key"),
    ('tables_from = { diagnoser = "baseline" }', "baseline has no [diagnoser]"),
    ('tables_from = { supervisor = 3 }', "a companion config name"),
    ('base = "SELF"', "a cycle"),
    ('companion = "default"', "must be a table"),
    ('base = "no_such_companion"', "bad.toml [companion] base = 'no_such_companion': no such config file"),
    ('tables_from = { diagnoser = "no_such" }', "bad.toml [companion] tables_from.diagnoser = 'no_such': no such"),
])
def test_bad_heads_are_refused(tmp_path, head, message):
    path = tmp_path / "bad.toml"
    text = head if head.startswith("companion =") else "[companion]\n" + head
    path.write_text(text.replace("SELF", str(path)) + "\n")
    with pytest.raises(ConfigError, match=message.replace("[", r"\[")):
        companion_config(str(path))


def test_a_scenarios_module_table_is_not_given_to_another_module_type(capsys, monkeypatch):
    """ftc_nominal's [diagnoser] (bounds = "ftc") is written for the default companion's thesis diagnoser: flown
    with the sequential companion it is left out (said on stderr), while its other tables still apply."""
    import qfc.loop
    from qfc.loop import scenario_companion
    from qfc.scenario import load_scenario

    monkeypatch.setattr(qfc.loop, "_WARNED", set())  # the note is said once per process
    scn = load_scenario("ftc_nominal")
    own, _ = scenario_companion(scn)
    assert own["diagnoser"]["bounds"] == "ftc"
    seq, _ = scenario_companion(scn, "sequential")
    assert "bounds" not in seq["diagnoser"]
    assert seq["diagnoser"] == companion_config("sequential")[0]["diagnoser"]
    assert seq["actuators"]["rotor_bandwidth"] == 0.0  # the scenario's table for a module-less table applies
    assert seq["fault_estimator"]["disturbance_sigma"] == own["fault_estimator"]["disturbance_sigma"]
    assert "[diagnoser] is written for reduced_ftsmo; not applied to sequential's sequential" in capsys.readouterr().err


def test_report_fd_reads_the_settings_of_the_companion_it_flies():
    from qfc.studies.fd_flights import diagnoser_settings, is_sequential

    assert not is_sequential(diagnoser_settings("fd_nominal")[0])
    settings, bounds = diagnoser_settings("fd_nominal", "sequential")
    assert is_sequential(settings) and bounds == ""


def test_a_scenarios_trajectory_applies_to_any_companion():
    """hover's [trajectory] (type = "hover") is the flight, not a module of its companion: flown with another
    companion (helix47 trajectory) it still applies."""
    from qfc.loop import scenario_companion
    from qfc.scenario import load_scenario

    scn = load_scenario("hover")
    for name in (None, "sequential", "baseline"):
        cfg, _ = scenario_companion(scn, name)
        assert cfg["trajectory"]["type"] == scn.companion_overrides["trajectory"]["type"], name
