"""Process and link faults in a real-time hover, measured: what the vehicle did (plant's truth), what the
companion said and how it ended (tests/process_faults.py does the flying).

Cases (each its own flight, the fault at sim time --at):
    plant_stall      SIGSTOP of `qfc sitl` for --seconds, then SIGCONT
    companion_stall  SIGSTOP of `qfc fly` for --seconds (the plant's ESC timeout's business)
    pose_drop        both running, the plant's poses dropped for --seconds (a relay between them)
    pose_drop_long   the same for 3 s (the failsafe lands)
    plant_kill       kill -9 of the plant (the companion must exit non-zero and say why)

    python3 tools/failsafe_check.py                       # every case
    python3 tools/failsafe_check.py plant_stall --seconds 0.5
Run from another checkout's folder (with PYTHONPATH=that folder) to measure its processes instead.
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tests.process_faults import (  # noqa: E402
    longest_constant_command,
    mode_lines,
    read_flight,
    recovery_numbers,
    stall,
    start_realtime_hover,
)

CASES = ("plant_stall", "companion_stall", "pose_drop", "pose_drop_long", "plant_kill")


def run_case(case: str, at: float, seconds: float, duration: float, folder: Path, scenario: str = "hover") -> dict:
    log = folder / f"{case}.csv"
    flight = start_realtime_hover(log, duration, relay=case.startswith("pose_drop"),
                                  fly_args=("--idle-timeout", "2") if case == "plant_kill" else (),
                                  scenario=scenario)
    out: dict = {"case": case}
    try:
        flight.wait_until(at)
        t_event = flight.sim_time()
        if case == "plant_stall":
            stall(flight.plant, seconds)
        elif case == "companion_stall":
            stall(flight.fly, seconds)
        elif case.startswith("pose_drop"):
            assert flight.relay is not None
            flight.relay.drop_poses(3.0 if case == "pose_drop_long" else seconds)
        elif case == "plant_kill":
            os.kill(flight.plant.proc.pid, signal.SIGKILL)
            killed = time.monotonic()
            out["fly_rc"] = flight.fly.wait(30)
            out["exit_after_s"] = round(time.monotonic() - killed, 2)
            out["last_line"] = next((ln for ln in reversed(flight.fly.lines) if "lost the plant" in ln
                                     or "no pose" in ln), flight.fly.lines[-1] if flight.fly.lines else "")
        if case != "plant_kill":
            out["plant_rc"], out["fly_rc"] = flight.finish(60)
    finally:
        flight.stop()
    truth = read_flight(log)
    out["t_event"] = round(t_event, 3)
    out.update({k: round(v, 3) for k, v in recovery_numbers(truth, t_event - 0.05).items()})
    out["longest_constant_command_steps"] = longest_constant_command(truth, t_event - 0.05)
    if flight.relay is not None:
        out["poses_dropped"] = flight.relay.dropped
    out["modes"] = [f"t={t:.3f} {m}: {r}" for t, m, r in mode_lines(flight.fly)]
    out["gate"] = next((ln for ln in flight.fly.lines if "[fly] pose gate" in ln), "")
    out["loop"] = next((ln for ln in flight.fly.lines if "latency_us" in ln), "")
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("cases", nargs="*", default=[], help=f"cases: {', '.join(CASES)} (default: all)")
    ap.add_argument("--at", type=float, default=7.0, help="sim time of the fault, s (default 7)")
    ap.add_argument("--seconds", type=float, default=0.5, help="length of a stall or dropout, s (default 0.5)")
    ap.add_argument("--duration", type=float, default=13.0, help="flight length, s (default 13)")
    ap.add_argument("--scenario", default="hover", help="the hover scenario or one based on it (e.g. another "
                    "[plant] command_timeout)")
    args = ap.parse_args()
    unknown = [c for c in args.cases if c not in CASES]
    if unknown:
        ap.error(f"unknown case {unknown[0]!r}; choose from {', '.join(CASES)}")
    with tempfile.TemporaryDirectory(prefix="failsafe-check-") as tmp:
        for case in args.cases or CASES:
            result = run_case(case, args.at, args.seconds, args.duration, Path(tmp), args.scenario)
            modes = result.pop("modes")
            print(" ".join(f"{k}={v}" for k, v in result.items() if k not in ("gate", "loop", "last_line")))
            for key in ("last_line", "gate", "loop"):
                if result.get(key):
                    print(f"    {result[key]}")
            for line in modes:
                print(f"    {line}")
            sys.stdout.flush()
    return 0


if __name__ == "__main__":
    sys.exit(main())
