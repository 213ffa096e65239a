"""Every user error of the command line is one line naming the option and a non-zero exit, never a
traceback: every numeric option of every verb refuses NaN/inf and values out of its range (qfc/argtypes.py),
addresses are checked, and a port in use, a host that is not ours, an unwritable log or output folder are
reported as errors of their option. `qfc inject` reports the plant's refusal of a value it cannot take."""

from __future__ import annotations

import argparse
import socket

import pytest

from qfc.argtypes import Address, Number
from qfc.cli import build_parser
from qfc.cli import main as qfc_main
from tests.support import LOOPBACK, run_qfc


def qfc_error(capsys, argv: list[str]) -> tuple[int, str]:
    """Run ``qfc ARGV`` in this process; (exit status, stderr). An exception other than SystemExit (a
    traceback on the command line) fails the test."""
    try:
        code = qfc_main(argv)
    except SystemExit as exc:
        code = exc.code
    return code, capsys.readouterr().err


def assert_one_line_error(code: int, err: str, option: str) -> None:
    errors = [ln for ln in err.splitlines() if "error:" in ln]
    assert code == 2, (code, err)
    assert len(errors) == 1 and f"argument {option}" in errors[0], err
    assert "Traceback" not in err and "usage:" not in err, err


BAD_NUMBERS = [
    (["inject", "loe", "--rotor", "1", "--value", "1e300"], "--value"),
    (["inject", "loe", "--rotor", "1", "--value", "0.1", "--at", "inf"], "--at"),
    (["inject", "loe", "--rotor", "1", "--value", "0.1", "--at", "-1"], "--at"),
    (["inject", "loe", "--rotor", "1", "--value", "0.1", "--until", "nan"], "--until"),
    (["inject", "clear", "--timeout", "-1"], "--timeout"),
    (["inject", "off", "--rotor", "2", "--timeout", "0"], "--timeout"),
    (["inject", "clear", "--plant", "127.0.0.1:99999"], "--plant"),
    (["land", "--gcs", "127.0.0.1:0"], "--gcs"),
    (["land", "--timeout", "nan"], "--timeout"),
    (["sitl", "--port", "99999"], "--port"),
    (["sitl", "--port", "-1"], "--port"),
    (["sitl", "--duration", "nan"], "--duration"),
    (["sitl", "--duration", "0"], "--duration"),
    (["sitl", "--idle-timeout", "inf"], "--idle-timeout"),
    (["sitl", "--seed", "-3"], "--seed"),
    (["fly", "--duration", "nan"], "--duration"),
    (["fly", "--gcs-rate", "0"], "--gcs-rate"),
    (["fly", "--gcs-port", "99999"], "--gcs-port"),
    (["fly", "--gcs-target", "127.0.0.1:70000"], "--gcs-target"),
    (["fly", "--idle-timeout", "-1"], "--idle-timeout"),
    (["fly", "--port", "70000"], "--port"),
    (["fly", "--plant", "127.0.0.1:99999"], "--plant"),
    (["demo", "--duration", "-5"], "--duration"),
    (["calibrate", "fd_nominal", "--flights", "0"], "--flights"),
    (["calibrate", "fd_nominal", "--margin", "nan"], "--margin"),
    (["report", "fd", "fd_thesis", "--seeds", "0"], "--seeds"),
    (["report", "compare", "--jobs", "0"], "--jobs"),
    (["report", "fac", "--loe", "2"], "--loe"),
    (["report", "ftc", "--duration", "inf"], "--duration"),
    (["monitor", "--refresh", "0"], "--refresh"),
    (["record", "x.mcap", "--wait", "inf"], "--wait"),
    (["plot", "x.mcap", "--t0", "nan"], "--t0"),
    (["synth", "aem", "--gamma-xi", "-1"], "--gamma-xi"),
    (["router", "--duration", "nan"], "--duration"),
]


@pytest.mark.parametrize("argv, option", BAD_NUMBERS, ids=[" ".join(a) for a, _ in BAD_NUMBERS])
def test_a_bad_number_is_one_line_naming_the_option(capsys, argv, option):
    code, err = qfc_error(capsys, argv)
    assert_one_line_error(code, err, option)


def numeric_actions(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from numeric_actions(sub, (*prefix, name))
        elif action.option_strings and isinstance(action.type, Number | Address) or action.type in (int, float):
            yield prefix, action


def test_every_numeric_option_of_every_verb_is_checked():
    actions = list(numeric_actions(build_parser()))
    assert len(actions) > 50
    for verb, action in actions:
        assert isinstance(action.type, Number | Address), (verb, action.option_strings)
        if isinstance(action.type, Number) and not action.type.float32:
            for bad in ("nan", "inf", "-inf", "x"):
                with pytest.raises(argparse.ArgumentTypeError):
                    action.type(bad)


def test_a_port_in_use_and_a_host_that_is_not_ours_name_their_option(capsys, tmp_path):
    busy = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    busy.bind((LOOPBACK, 0))
    port = str(busy.getsockname()[1])
    log = str(tmp_path / "truth.csv")
    try:
        for argv, option in (
            (["sitl", "--scenario", "hover", "--port", port, "--log", log], "--port"),
            (["sitl", "--scenario", "hover", "--host", "192.0.2.1", "--port", "0", "--log", log], "--host"),
            (["fly", "--scenario", "hover", "--port", port, "--plant", "127.0.0.1:9"], "--port"),
            (["fly", "--scenario", "hover", "--gcs-port", port, "--plant", "127.0.0.1:9"], "--gcs-port"),
        ):
            code, err = qfc_error(capsys, argv)
            assert_one_line_error(code, err, option)
            assert "cannot bind UDP" in err
    finally:
        busy.close()


def test_an_unwritable_log_or_output_folder_names_its_option(capsys, tmp_path):
    not_a_folder = tmp_path / "a-file"
    not_a_folder.write_text("")
    code, err = qfc_error(capsys, ["sitl", "--scenario", "hover", "--port", "0", "--log",
                                   str(not_a_folder / "truth.csv")])
    assert_one_line_error(code, err, "--log")
    code, err = qfc_error(capsys, ["demo", "--scenario", "hover", "--out", str(not_a_folder / "demo")])
    assert_one_line_error(code, err, "--out")


def test_the_installed_command_prints_no_traceback_for_a_user_error():
    for argv, option in ((["inject", "loe", "--rotor", "1", "--value", "1e300"], "--value"),
                         (["sitl", "--port", "99999"], "--port")):
        result = run_qfc(argv, timeout=60)
        assert result.returncode == 2 and "Traceback" not in result.stderr + result.stdout, result.stderr
        assert f"argument {option}" in result.stderr and len(result.stderr.strip().splitlines()) == 1


def test_inject_reports_the_plants_refusal_of_a_value_it_cannot_take(plant, capsys):
    """`--value inf` reaches the plant (it decides what a loss may be), which refuses it: not "accepted"."""
    sitl, port = plant("--scenario", "hover", "--duration", "1", "--idle-timeout", "60")
    address = f"{LOOPBACK}:{port}"
    for value in ("inf", "nan"):
        code = qfc_main(["inject", "loe", "--rotor", "1", "--value", value, "--plant", address])
        out = capsys.readouterr().out
        assert code == 1, out
        assert f"PARAM LOE1 = {value}: REFUSED (plant holds 0)" in out and "plant says: LOE1 refused" in out, out
        assert "accepted" not in out
    assert sitl.proc.poll() is None
