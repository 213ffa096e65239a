"""Bad configs: a ConfigError whose one-line message names the key and the problem; ``qfc`` prints that one
line and exits 2."""

from __future__ import annotations

from pathlib import Path

import pytest

from qfc.config import ConfigError, load_toml, resolve
from qfc.loop import FlightStack, companion_config
from qfc.model import load_vehicle
from qfc.scenario import load_scenario
from sitl.plant import plant_config
from tests.support import run_qfc


def write(tmp_path: Path, name: str, text: str) -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def one_line(exc: pytest.ExceptionInfo) -> str:
    message = str(exc.value)
    assert "\n" not in message, message
    return message


# (section, override, words the message must name)
COMPANION_CASES = [
    ("observer", {"dleta": 10.0}, ["[observer]", "dleta", "unknown key"]),
    ("observer", {"delta": "ten"}, ["[observer]", "delta", "must be a number"]),
    ("observer", {"delta": -1.0}, ["[observer]", "delta", "> 0"]),
    ("observer", {"type": "kalman"}, ["[observer]", "type", "kalman", "ftsmo"]),
    ("position_controller", {"ki": [0.006] * 3, "kp": [0.08] * 3, "kd": [0.06] * 3},
     ["[position_controller]", "ki/kp/kd", "Hurwitz"]),
    ("position_controller", {"kp": [1.0, 2.0]}, ["[position_controller]", "kp", "list of 3"]),
    ("position_controller", {"max_tilt_deg": 80.0}, ["max_tilt_deg", "<= 60"]),
    ("attitude_controller", {"zeta": [0.3, 0.3, 0.0]}, ["[attitude_controller]", "zeta", "> 0"]),
    ("attitude_controller", {"gain_set": 7}, ["gain_set", "<= 4"]),
    ("attitude_controller", {"gains": [1.0, 2.0]}, ["gains", "list of 4"]),
    ("trajectory", {"type": "hover", "position": [0.0, 0.0, True]}, ["[trajectory]", "position", "finite"]),
    ("actuators", {"rotor_bandwidth": -2.0}, ["[actuators]", "rotor_bandwidth", ">= 0"]),
    ("allocation", {"type": "inverse_mixer", "yaw_first": True}, ["[allocation]", "yaw_first", "unknown key"]),
]


@pytest.mark.parametrize("section, override, words", COMPANION_CASES,
                         ids=[f"{c[0]}-{next(iter(c[1]))}" for c in COMPANION_CASES])
def test_companion_config_errors_name_the_key(params, section, override, words):
    cfg, source = companion_config("default", {section: override})
    with pytest.raises(ConfigError) as exc:
        FlightStack(cfg, source, params)
    message = one_line(exc)
    for word in words:
        assert word in message, (word, message)


def test_unknown_companion_table(params):
    cfg, source = companion_config("default", {"obsever": {"type": "ftsmo"}})
    with pytest.raises(ConfigError) as exc:
        FlightStack(cfg, source, params)
    assert "obsever" in one_line(exc)


PLANT_CASES = [
    ({"mocap": {"latency": 5.0}}, ["[mocap]", "latency", "<= 1"]),
    ({"mocap": {"position_sigma": -0.1}}, ["position_sigma", ">= 0"]),
    ({"plant": {"step": "fast"}}, ["[plant]", "step", "must be a number"]),
    ({"plant": {"ground": 1}}, ["ground", "true or false"]),
    ({"plant": {"sed": 3}}, ["sed", "unknown key"]),
    ({"disturbances": {"sinusoids": "76"}}, ["sinusoids", "74"]),
    ({"gusts": {"mean_sped": 3.0}}, ["[gusts]", "mean_sped"]),
    ({"faults": [{"rotor": 5, "loe": 0.2}]}, ["faults[0]", "rotor", "<= 4"]),
    ({"faults": [{"rotor": 1, "loe": 1.5}]}, ["faults[0]", "loe", "<= 1"]),
    ({"faults": [{"rotor": 1, "loe": 0.2, "at": 10.0, "until": 5.0}]}, ["faults[0]", "end", "after"]),
]


@pytest.mark.parametrize("override, words", PLANT_CASES, ids=[str(c[1][1]) for c in PLANT_CASES])
def test_plant_config_errors_name_the_key(override, words):
    with pytest.raises(ConfigError) as exc:
        plant_config("realistic", override)
    message = one_line(exc)
    for word in words:
        assert word in message, (word, message)


def test_vehicle_errors_name_the_key(tmp_path):
    bad = write(tmp_path, "heavy.toml", "[vehicle]\nmass = -1.79\n")
    with pytest.raises(ConfigError) as exc:
        load_vehicle(bad)
    assert "mass" in one_line(exc) and "> 0" in str(exc.value)
    bad = write(tmp_path, "typo.toml", "[vehicle]\nmas = 1.79\n")
    with pytest.raises(ConfigError, match="mas: unknown vehicle parameter"):
        load_vehicle(bad)


def test_scenario_errors_name_the_key(tmp_path):
    with pytest.raises(ConfigError) as exc:
        load_scenario(write(tmp_path, "a.toml", "[scenario]\nduration = -5\n"))
    assert "duration" in one_line(exc)
    with pytest.raises(ConfigError) as exc:
        load_scenario(write(tmp_path, "b.toml", "[scenario]\n[trajektory]\ntype = 'hover'\n"))
    assert "trajektory" in one_line(exc)
    with pytest.raises(ConfigError) as exc:
        load_scenario(write(tmp_path, "c.toml", "[scenario]\nseed = 1.5\n"))
    assert "seed" in one_line(exc) and "integer" in str(exc.value)


def test_scenario_base_merges_under_and_refuses_cycles(tmp_path):
    base = write(tmp_path, "base.toml", "[scenario]\nduration = 30\nseed = 4\n[observer]\ndelta_xi = 10.0\n"
                 "delta_eta = 30.0\n[[faults]]\nrotor = 1\nloe = 0.2\nat = 5.0\n")
    child = write(tmp_path, "child.toml", f"[scenario]\nbase = '{base}'\nduration = 12\n[observer]\n"
                  "delta_eta = 20.0\n[[faults]]\nrotor = 3\nloe = 0.1\nat = 2.0\n")
    scn = load_scenario(child)
    assert scn.duration == 12 and scn.seed == 4 and scn.name == "child"
    assert scn.companion_overrides["observer"] == {"delta_xi": 10.0, "delta_eta": 20.0}  # merged key by key
    assert scn.plant_overrides["faults"] == [{"rotor": 3, "loe": 0.1, "at": 2.0}]  # arrays replaced whole
    loop_a = tmp_path / "loop_a.toml"
    loop_b = write(tmp_path, "loop_b.toml", f"[scenario]\nbase = '{loop_a}'\n")
    loop_a.write_text(f"[scenario]\nbase = '{loop_b}'\n")
    with pytest.raises(ConfigError, match="base: a cycle"):
        load_scenario(loop_a)
    with pytest.raises(ConfigError, match="no such config file"):
        load_scenario(write(tmp_path, "orphan.toml", "[scenario]\nbase = 'no_such_scenario'\n"))


def test_invalid_toml_and_missing_file_name_the_file(tmp_path):
    bad = write(tmp_path, "broken.toml", "[scenario\nduration = 1\n")
    with pytest.raises(ConfigError) as exc:
        load_toml(bad)
    assert str(bad) in one_line(exc) and "not valid TOML" in str(exc.value)
    with pytest.raises(ConfigError, match="no such config file"):
        load_toml(tmp_path / "absent.toml")


BAD_SCENARIOS = {
    "fly": ("[scenario]\nduration = 2\n[observer]\ntype = 'ftsmo'\ndleta = 3\n", "dleta"),
    "sitl": ("[scenario]\nduration = 2\n[mocap]\nlatency = 'slow'\n", "latency"),
    "demo": ("[scenario]\nduration = 2\nseeed = 4\n", "seeed"),
}


@pytest.mark.parametrize("verb", sorted(BAD_SCENARIOS))
def test_qfc_with_a_bad_config_prints_one_line_and_exits_2(tmp_path, verb):
    text, key = BAD_SCENARIOS[verb]
    path = write(tmp_path, f"bad_{verb}.toml", text)
    args = [verb, "--scenario", str(path)]
    if verb == "sitl":
        args += ["--port", "0", "--log", str(tmp_path / "truth.csv"), "--idle-timeout", "1"]
    if verb == "fly":
        args += ["--idle-timeout", "1"]
    if verb == "demo":
        args += ["--out", str(tmp_path / "demo")]
    result = run_qfc(args, timeout=30)
    assert result.returncode == 2, (result.stdout, result.stderr)
    assert result.stdout == ""
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1, result.stderr
    assert lines[0].startswith(f"qfc {verb}: config error:") and key in lines[0] and str(path) in lines[0]


def test_qfc_with_a_missing_scenario_exits_2(tmp_path):
    result = run_qfc(["fly", "--scenario", str(tmp_path / "nowhere.toml")], timeout=30)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and "no such config file" in result.stderr


def test_qfc_fly_with_a_bad_companion_config_file(tmp_path):
    text = (resolve("default", "companion").read_text()
            .replace("type = \"ctc\"", "type = \"ctcc\"", 1))
    assert "ctcc" in text
    path = write(tmp_path, "bad_companion.toml", text)
    result = run_qfc(["fly", "--config", str(path), "--idle-timeout", "1"], timeout=30)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and str(path) in lines[0] and "[attitude_controller] type" in lines[0]
    assert "ctcc" in lines[0] and "ctc" in lines[0].split("known:")[1]


def test_qfc_sitl_with_an_unknown_profile(tmp_path):
    result = run_qfc(["sitl", "--profile", "windy", "--port", "0", "--log", str(tmp_path / "t.csv")], timeout=30)
    assert result.returncode == 2
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and "windy.toml: no such config file" in lines[0]
