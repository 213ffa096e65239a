"""The command line: every verb's --help, `qfc demo` to the end and interrupted (SIGINT to it, Ctrl-C to its
process group, SIGTERM), leaving no child process behind (checked in /proc)."""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from qfc.cli import build_parser
from qfc.cli import main as qfc_main
from qfc.config import resolve
from tests.support import REPO, alive, free_udp_port, pids_with_argument, run_qfc


def verb_paths(parser: argparse.ArgumentParser, prefix: tuple[str, ...] = ()) -> list[tuple[str, ...]]:
    """Every (sub)command of the parser, as argument prefixes: ("sitl",), ("inject", "loe"), ..."""
    out = []
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                out.append((*prefix, name))
                out += verb_paths(sub, (*prefix, name))
    return out


VERBS = verb_paths(build_parser())


def test_the_issue_verbs_exist():
    assert {("sitl",), ("fly",), ("demo",), ("inject",), ("inject", "loe"), ("inject", "off"),
            ("inject", "clear")} <= set(VERBS)


@pytest.mark.parametrize("verb", VERBS, ids=[" ".join(v) for v in VERBS])
def test_each_verb_has_help(verb, capsys):
    with pytest.raises(SystemExit) as exc:
        qfc_main([*verb, "--help"])
    assert exc.value.code == 0
    out = capsys.readouterr().out
    assert out.startswith(f"usage: qfc {' '.join(verb)}")
    assert len(out.splitlines()) >= 3


def test_qfc_help_from_the_installed_command():
    exe = shutil.which("qfc")
    args = [exe, "--help"] if exe else [sys.executable, "-m", "qfc", "--help"]
    result = subprocess.run(args, capture_output=True, text=True, timeout=30, cwd=REPO)
    assert result.returncode == 0
    for verb in ("sitl", "fly", "demo", "inject"):
        assert verb in result.stdout


def test_qfc_without_a_verb_or_with_a_bad_argument_exits_2():
    assert run_qfc([], timeout=30).returncode == 2
    result = run_qfc(["inject", "loe", "--rotor", "5", "--value", "0.2"], timeout=30)
    assert result.returncode == 2 and "--rotor" in result.stderr
    result = run_qfc(["fly", "--plant", "localhost:notaport"], timeout=30)
    assert result.returncode == 2 and "HOST:PORT" in result.stderr


def private_scenario(tmp_path: Path, duration: float) -> Path:
    """A copy of the hover scenario under a unique path: it appears in the command line of the demo's
    children, which is how /proc tells them apart from anyone else's."""
    text = resolve("hover", "scenarios").read_text().replace("duration = 20.0", f"duration = {duration}")
    path = tmp_path / f"hover_{os.getpid()}_{time.monotonic_ns()}.toml"
    path.write_text(text)
    return path


def test_demo_exits_0_prints_the_table_and_leaves_no_child(tmp_path):
    scenario = private_scenario(tmp_path, 6.0)
    result = run_qfc(["demo", "--scenario", str(scenario), "--out", str(tmp_path / "demo")], timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "RMS index (21)" in result.stdout
    table = [ln.split() for ln in result.stdout.splitlines() if ln[:2] in ("x ", "y ", "z ")]
    assert len(table) == 3 and all(float(row[4]) < 0.05 for row in table), result.stdout
    assert "steps/s" in result.stdout
    assert (tmp_path / "demo" / "truth.csv").stat().st_size > 0
    assert pids_with_argument(str(scenario)) == []
    # Both processes ran with the demo's own signing key: nothing else on the machine could fly the vehicle.
    key = tmp_path / "demo" / "mavlink.key"
    assert key.stat().st_mode & 0o777 == 0o600 and len(key.read_text().strip()) == 64
    assert "(signed MAVLink 2)" in result.stdout and "unauthenticated" not in result.stdout + result.stderr
    fly_wire = [ln for ln in result.stdout.splitlines() if "[fly] wire:" in ln]
    assert fly_wire and " unsigned=0 " in fly_wire[-1] and " bad_signature=0 " in fly_wire[-1], fly_wire


@pytest.mark.parametrize("how", ["sigint", "ctrl-c", "sigterm"])
def test_interrupted_demo_stops_its_children(tmp_path, how):
    scenario = private_scenario(tmp_path, 120.0)
    # A shell that starts the test run in the background (`cmd &`, nohup) leaves SIGINT ignored, and a process
    # that starts with SIGINT ignored keeps it ignored (Python installs its KeyboardInterrupt handler only over
    # the default): give the demo the default disposition, as a terminal starts it.
    demo = subprocess.Popen([sys.executable, "-m", "qfc", "demo", "--scenario", str(scenario), "--out",
                             str(tmp_path / "demo")], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            cwd=REPO, start_new_session=True,
                            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
    children: list[int] = []
    try:
        deadline = time.monotonic() + 60
        while len(children) < 2 and time.monotonic() < deadline:
            children = [p for p in pids_with_argument(str(scenario)) if p != demo.pid]
            time.sleep(0.1)
        assert len(children) == 2, children  # plant and companion
        time.sleep(1.5)  # flying
        assert demo.poll() is None and all(alive(p) for p in children)
        if how == "sigint":
            os.kill(demo.pid, signal.SIGINT)
        elif how == "ctrl-c":  # the terminal sends SIGINT to the whole foreground process group
            os.killpg(demo.pid, signal.SIGINT)
        else:
            os.kill(demo.pid, signal.SIGTERM)
        out, _ = demo.communicate(timeout=30)
    finally:
        if demo.poll() is None:
            os.killpg(demo.pid, signal.SIGKILL)
            demo.wait()
        for pid in children:  # never leave anything behind, even when the assertions below fail
            if alive(pid):
                os.kill(pid, signal.SIGKILL)
    assert demo.returncode == 130, out
    assert "interrupted; plant and companion stopped" in out
    assert not any(alive(p) for p in children), children
    assert pids_with_argument(str(scenario)) == []
    assert (tmp_path / "demo" / "truth.csv").stat().st_size > 0  # the plant closed its log on the way out


def test_realtime_demo_exits_0_and_reports_loop_health(tmp_path):
    """Real time: the plant steps on the wall clock; the companion prints its latency and missed deadlines."""
    scenario = private_scenario(tmp_path, 3.0)
    result = run_qfc(["demo", "--realtime", "--scenario", str(scenario), "--out", str(tmp_path / "demo")],
                     timeout=120)
    assert result.returncode == 0, result.stdout + result.stderr
    assert "real time" in result.stdout and "RMS index (21)" in result.stdout
    health = [ln for ln in result.stdout.splitlines() if "latency_us median=" in ln]
    assert health and "missed_deadlines=" in health[-1], result.stdout
    assert pids_with_argument(str(scenario)) == []


def test_plant_without_a_companion_and_companion_without_a_plant_give_up_clearly(tmp_path):
    result = run_qfc(["sitl", "--scenario", "hover", "--port", "0", "--idle-timeout", "0.5", "--log",
                      str(tmp_path / "truth.csv")], timeout=30)
    assert result.returncode == 3, result.stdout + result.stderr
    assert "no companion talked to the plant within 0.5 s" in result.stdout
    port = free_udp_port()
    result = run_qfc(["fly", "--scenario", "hover", "--plant", f"127.0.0.1:{port}", "--idle-timeout", "0.5"],
                     timeout=30)
    assert result.returncode == 2, result.stdout + result.stderr
    assert f"no pose from the plant at 127.0.0.1:{port}" in result.stdout and "qfc sitl" in result.stdout


def test_light_verbs_do_not_import_the_whole_stack():
    """`qfc inject` on a flying machine spent ~0.5 s of CPU importing scipy, the supervisor and the report
    modules only to build their sub-parsers; a command line naming a light verb builds placeholders for them."""
    code = ("import sys; from qfc.cli import build_parser; build_parser(['inject', 'clear']); "
            "print(sorted(m for m in ('scipy', 'qfc.supervisor.supervisor', 'qfc.studies.ftc', 'cvxpy') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "[]", out.stdout + out.stderr
