"""`qfc bench batch`: vehicle-steps per second of batch flights (qfc.studies.batch) for several batch sizes.

Each size flies the scenario's whole loop (plant, observer, diagnosers, supervisor, controllers, allocation;
the codec left out) for ``--duration`` s of sim time with seeds 1..N, after one untimed short flight of the
same size (imports, the estimators' setup). ``--profile`` adds the functions that take the time at the largest
size (cProfile, by own time).
"""

from __future__ import annotations

import cProfile
import io
import os
import pstats
import time

from qfc.argtypes import COUNT, SECONDS
from qfc.studies.batch import fly_batch

GOAL_N, GOAL_RATE = 1000, 1_000_000  # issue 13: whole loop, vehicle-steps/s at N = 1,000


def add_bench_parser(sub) -> None:
    p = sub.add_parser("bench", help="speed benchmarks (sub-commands)", description=(
        "Speed benchmarks that print tables. `batch`: vehicle-steps/s of in-process batch flights."))
    bsub = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    q = bsub.add_parser("batch", help="vehicle-steps/s of batch flights for several batch sizes", description=(
        __doc__.split("\n\n", 1)[1].replace("\n", " ")))
    q.add_argument("--scenario", default="helix47_gusts", help="scenario to fly (default helix47_gusts)")
    q.add_argument("--sizes", type=COUNT, nargs="+", default=[1, 10, 100, 1000, 10000],
                   help="batch sizes N (default 1 10 100 1000 10000)")
    q.add_argument("--duration", type=SECONDS, default=1.0, help="sim time per size in s (default 1)")
    q.add_argument("--profile", action="store_true", help="print where the time goes at the largest size")


def run_bench(args) -> int:
    if args.bench != "batch":
        raise SystemExit(f"qfc bench: unknown benchmark {args.bench!r}")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(f"[bench] batch flights of {args.scenario}, {args.duration:g} s of sim time per size, seeds 1..N; "
          f"load {load:.2f} on {os.cpu_count()} cores", flush=True)
    print(f"{'N':>7} {'steps':>6} {'wall s':>8} {'ms/step':>9} {'us/vehicle-step':>16} {'vehicle-steps/s':>16} "
          f"{'x real time':>11}")
    rates = {}
    for n in args.sizes:
        seeds = list(range(1, n + 1))
        fly_batch(args.scenario, seeds, duration=min(args.duration, 0.02), keep_truth=False)  # warm-up
        profile = cProfile.Profile() if args.profile and n == max(args.sizes) else None
        if profile is not None:
            profile.enable()
        flight = fly_batch(args.scenario, seeds, duration=args.duration, keep_truth=False)
        if profile is not None:
            profile.disable()
        rate = rates[n] = flight.vehicle_steps_per_s
        step_s = flight.wall_s / flight.steps
        print(f"{n:>7} {flight.steps:>6} {flight.wall_s:>8.2f} {step_s * 1e3:>9.3f} {1e6 / rate:>16.2f} "
              f"{rate:>16,.0f} {flight.plant.cfg.step / step_s:>11.2f}", flush=True)
        if profile is not None:
            out = io.StringIO()
            pstats.Stats(profile, stream=out).sort_stats("tottime").print_stats(25)
            print(out.getvalue())
    if GOAL_N in rates:
        verdict = "met" if rates[GOAL_N] >= GOAL_RATE else f"not met ({GOAL_RATE / rates[GOAL_N]:.1f}x short)"
        print(f"[bench] goal >= {GOAL_RATE:,} vehicle-steps/s at N = {GOAL_N:,}: {verdict}")
    print(f"[bench] done at {time.strftime('%H:%M:%S')}")
    return 0
