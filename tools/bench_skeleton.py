#!/usr/bin/env python3
"""Acceptance benchmark of the walking skeleton (issue [skeleton]).

Flies plant and companion as two real processes over UDP loopback in lockstep and prints, from the plant's
ground-truth log:
- the RMS index (21) table for helix (47) on the ideal profile without disturbance;
- the same for the realistic profile with wind gusts, for a seed, that seed again (the truth logs must be
  identical) and further seeds;
- steps per second and the speed-up over real time of each flight.

    python3 tools/bench_skeleton.py [--duration 60] [--seeds 1 2] [--out runs/bench]
"""

from __future__ import annotations

import argparse
import filecmp
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from qfc.loop import build_stack  # noqa: E402
from qfc.metrics import format_table, index_table, tracking_errors  # noqa: E402
from qfc.procs import fly_pair  # noqa: E402
from sitl.truthlog import read_truth  # noqa: E402


def fly(scenario: str, seed: int, duration: float, log: Path) -> tuple[dict, float, int, float, float]:
    args = ["--scenario", scenario, "--duration", str(duration)]
    plant, companion, wall = fly_pair([*args, "--seed", str(seed)], args, log, echo=False)
    if plant.proc.returncode or companion.proc.returncode:
        raise SystemExit(f"{scenario} seed {seed}: plant exited {plant.proc.returncode}, companion "
                         f"{companion.proc.returncode}\n{plant.output[-2000:]}\n{companion.output[-2000:]}")
    truth = read_truth(log)
    stack, _ = build_stack(scenario, None, None)
    return (index_table(truth["t"], tracking_errors(truth, stack.trajectory)), wall, len(truth["t"]),
            plant.cpu_seconds, companion.cpu_seconds)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--out", type=Path, default=Path("runs/bench_skeleton"))
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    speed_rows = []
    verdicts = []

    table, wall, steps, cpu_plant, cpu_fly = fly("helix47_ideal", 1, args.duration, args.out / "ideal.csv")
    print(format_table(table, f"helix (47), ideal profile, no disturbance, {args.duration:g} s, UDP lockstep"))
    speed_rows.append(("ideal seed 1", steps, wall, cpu_plant, cpu_fly))
    ok = all(table[a]["mean"] <= 0.005 and table[a]["rms"] <= 0.005 for a in "xyz")
    verdicts.append(("ideal: RMS <= 5 mm per axis after 5 s", ok))
    print()

    runs = [(args.seeds[0], "a")] + [(args.seeds[0], "b")] + [(s, "a") for s in args.seeds[1:]]
    logs = {}
    for seed, tag in runs:
        log = args.out / f"gusts_seed{seed}_{tag}.csv"
        table, wall, steps, cpu_plant, cpu_fly = fly("helix47_gusts", seed, args.duration, log)
        logs[(seed, tag)] = log
        print(format_table(table, f"helix (47), realistic profile, wind gusts, seed {seed} (run {tag}), "
                                  f"{args.duration:g} s, UDP lockstep"))
        print()
        speed_rows.append((f"gusts seed {seed} run {tag}", steps, wall, cpu_plant, cpu_fly))
        ok = all(table[a]["mean"] <= 0.05 and table[a]["rms"] <= 0.05 for a in "xy") and \
            table["z"]["mean"] <= 0.02 and table["z"]["rms"] <= 0.02
        verdicts.append((f"realistic + gusts seed {seed} run {tag}: x, y <= 5 cm, z <= 2 cm", ok))
    same = filecmp.cmp(logs[(args.seeds[0], "a")], logs[(args.seeds[0], "b")], shallow=False)
    verdicts.append((f"seed {args.seeds[0]} twice: identical truth logs", same))

    load = os.getloadavg()[0]
    print(f"{'flight':<24}{'steps':>8}{'wall s':>9}{'steps/s':>10}{'x real time':>13}"
          f"{'plant CPU us/step':>19}{'companion CPU us/step':>23}")
    for name, steps, wall, cpu_plant, cpu_fly in speed_rows:
        sim = steps * 0.002
        print(f"{name:<24}{steps:>8}{wall:>9.2f}{steps / wall:>10.0f}{sim / wall:>13.2f}"
              f"{cpu_plant / steps * 1e6:>19.0f}{cpu_fly / steps * 1e6:>23.0f}")
    print(f"(CPU figures include each process's start-up; load average at the end {load:.2f} on "
          f"{os.cpu_count()} CPUs)")
    verdicts.append(("lockstep >= 3x real time (median of flights)",
                     sorted(r[1] * 0.002 / r[2] for r in speed_rows)[len(speed_rows) // 2] >= 3.0))
    print()
    for text, ok in verdicts:
        print(f"{'PASS' if ok else 'FAIL'}  {text}")
    return 0 if all(ok for _, ok in verdicts) else 1


if __name__ == "__main__":
    sys.exit(main())
