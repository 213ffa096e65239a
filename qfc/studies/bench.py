"""`qfc bench`: speed benchmarks that print tables.

`qfc bench loop`: the companion's real-time loop as it flies, two processes on loopback (`qfc sitl --realtime`
and `qfc fly --realtime --stage-times`): median, p99, p99.9 and max of every stage of a tick (qfc.timing), the
whole tick, and the missed deadlines (a deadline is the pose period; a pose skipped because the loop was busy
counts as missed), against the goals of a tick p99 <= 150 us and no missed deadline.

`qfc bench lockstep`: plant and companion as two processes in lockstep over UDP loopback (the `qfc demo`
pipeline): steps per second, the factor over real time, and the CPU each process spends per step, against the
goal of 10x real time (5,000 steps/s).

`qfc bench batch`: vehicle-steps per second of batch flights (qfc.studies.batch) for several batch sizes.
Each size flies the scenario's whole loop (plant, observer, diagnosers, supervisor, controllers, allocation;
the codec left out) for ``--duration`` s of sim time with seeds 1..N, after one untimed short flight of the
same size (imports, the estimators' setup), once per ``--threads`` count (qfc.studies.batch: the batch in that
many parts at once, the same numbers) and once per ``--processes`` count (qfc.studies.batch.fly_batch_processes:
the parts in forked processes started together; the same numbers again). Two rates: per second of wall time (the
goal's) and per second of CPU time (every thread's or part's; what a loaded machine leaves of the speed).
``--profile`` adds the functions that take the time at the largest size (cProfile, by own time; one thread).
"""

from __future__ import annotations

import cProfile
import io
import json
import os
import pstats
import socket
import tempfile
import time
from pathlib import Path

from qfc.argtypes import COUNT, SECONDS
from qfc.studies.batch import BatchFlight, fly_batch, fly_batch_processes

GOAL_N, GOAL_RATE = 1000, 1_000_000  # issue 13: whole loop, vehicle-steps/s at N = 1,000
GOAL_TICK_P99_US = 150.0  # issue 13: whole tick p99 with the diagnoser and telemetry on
GOAL_LOCKSTEP = 10.0  # issue 13: two processes in lockstep, times real time (helix, diagnoser on)


def _paragraph(start: str) -> str:
    """The module docstring's paragraphs from the one that begins with ``start`` to the next benchmark's."""
    paragraphs = __doc__.split("\n\n")
    i = next(k for k, text in enumerate(paragraphs) if text.startswith(start))
    j = next((k for k in range(i + 1, len(paragraphs)) if paragraphs[k].startswith("`qfc bench ")), len(paragraphs))
    return " ".join(paragraphs[i:j]).replace("\n", " ")


def add_bench_parser(sub) -> None:
    p = sub.add_parser("bench", help="speed benchmarks (sub-commands)", description=(
        "Speed benchmarks that print tables. `batch`: vehicle-steps/s of in-process batch flights."))
    bsub = p.add_subparsers(dest="bench", required=True, metavar="BENCH")
    q = bsub.add_parser("batch", help="vehicle-steps/s of batch flights for several batch sizes", description=(
        _paragraph("`qfc bench batch`")))
    q.add_argument("--scenario", default="helix47_gusts", help="scenario to fly (default helix47_gusts)")
    q.add_argument("--sizes", type=COUNT, nargs="+", default=[1, 10, 100, 1000, 10000],
                   help="batch sizes N (default 1 10 100 1000 10000)")
    q.add_argument("--duration", type=SECONDS, default=1.0, help="sim time per size in s (default 1)")
    q.add_argument("--threads", type=COUNT, nargs="+", default=None,
                   help="threads to fly each size in (default: 1 and the machine's cores)")
    q.add_argument("--processes", type=COUNT, nargs="+", default=None,
                   help="also fly each size in this many processes at once (default: the machine's cores, if "
                        "more than 1)")
    q.add_argument("--profile", action="store_true", help="print where the time goes at the largest size")
    q = bsub.add_parser("loop", help="per-stage tick durations and missed deadlines of the real-time loop",
                        description=_paragraph("`qfc bench loop`"))
    q.add_argument("--scenario", default="hover", help="scenario to fly (default hover)")
    q.add_argument("--duration", type=SECONDS, default=30.0, help="flight length in s (default 30)")
    q.add_argument("--config", help="companion config (default: the scenario's)")
    q.add_argument("--telemetry", action="store_true",
                   help="the companion publishes its telemetry (zenoh peer on a free loopback port)")
    q.add_argument("--priority", type=int, choices=range(0, 100), metavar="0-99",
                   help="qfc fly --priority and qfc sitl --priority (SCHED_FIFO; default: theirs, 10 in real "
                        "time; 0: the normal class)")
    q.add_argument("--cpu", type=int, help="qfc fly --cpu (default: the config's)")
    q.add_argument("--keep", type=Path, metavar="DIR", help="keep the stage times, logs and truth in DIR")
    q = bsub.add_parser("lockstep", help="steps/s and CPU per step of a two-process lockstep flight",
                        description=_paragraph("`qfc bench lockstep`"))
    q.add_argument("--scenario", default="helix47_gusts", help="scenario to fly (default helix47_gusts)")
    q.add_argument("--duration", type=SECONDS, default=10.0, help="sim time in s (default 10)")
    q.add_argument("--config", help="companion config (default: the scenario's)")
    q.add_argument("--cpus", type=int, nargs=2, metavar=("PLANT", "COMPANION"),
                   help="pin the plant and the companion to these CPUs (qfc sitl --cpu, qfc fly --cpu; default: "
                        "any)")
    q.add_argument("--priority", type=int, choices=range(0, 100), metavar="0-99",
                   help="SCHED_FIFO priority of both processes (qfc sitl --priority, qfc fly --priority; default: "
                        "the normal class, as lockstep flies)")


def run_bench(args) -> int:
    if args.bench == "loop":
        return run_loop_bench(args)
    if args.bench == "lockstep":
        return run_lockstep_bench(args)
    if args.bench != "batch":
        raise SystemExit(f"qfc bench: unknown benchmark {args.bench!r}")
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    cores = os.cpu_count() or 1
    thread_counts = args.threads or sorted({1, cores})
    print(f"[bench] batch flights of {args.scenario}, {args.duration:g} s of sim time per size, seeds 1..N; "
          f"load {load:.2f} on {cores} cores", flush=True)
    process_counts = args.processes if args.processes is not None else ([cores] if cores > 1 else [])
    print(f"{'N':>7} {'parts':>9} {'steps':>6} {'wall s':>8} {'ms/step':>9} {'us/vehicle-step':>16} "
          f"{'vehicle-steps/s':>16} {'per CPU s':>12} {'x real time':>11}")
    rates: dict[int, float] = {}
    for n in args.sizes:
        seeds = list(range(1, n + 1))
        for threads in [t for t in thread_counts if t == 1 or t <= n]:
            fly_batch(args.scenario, seeds, duration=min(args.duration, 0.02), keep_truth=False,
                      threads=threads)  # warm-up
            profile = cProfile.Profile() if args.profile and n == max(args.sizes) and threads == 1 else None
            if profile is not None:
                profile.enable()
            flight = fly_batch(args.scenario, seeds, duration=args.duration, keep_truth=False, threads=threads)
            if profile is not None:
                profile.disable()
            used = max(1, len(flight.parts))  # no more threads than vehicles
            rates[n] = max(rates.get(n, 0.0), _print_rate(n, f"{used} thr", flight))
            if profile is not None:
                out = io.StringIO()
                pstats.Stats(profile, stream=out).sort_stats("tottime").print_stats(25)
                print(out.getvalue())
        for processes in [p for p in process_counts if 1 < p <= n]:
            fly_batch_processes(args.scenario, seeds, processes, duration=min(args.duration, 0.02))  # warm-up
            flight = fly_batch_processes(args.scenario, seeds, processes, duration=args.duration)
            rates[n] = max(rates.get(n, 0.0), _print_rate(n, f"{processes} procs", flight))
    if GOAL_N in rates:
        verdict = "met" if rates[GOAL_N] >= GOAL_RATE else f"not met ({GOAL_RATE / rates[GOAL_N]:.1f}x short)"
        print(f"[bench] goal >= {GOAL_RATE:,} vehicle-steps/s (wall) at N = {GOAL_N:,}: {verdict}")
    print(f"[bench] done at {time.strftime('%H:%M:%S')}; load {os.getloadavg()[0]:.2f}")
    return 0


def _print_rate(n: int, parts: str, flight: BatchFlight) -> float:
    """One row of the batch table; returns the wall-time rate."""
    rate = flight.vehicle_steps_per_s
    step_s = flight.wall_s / flight.steps
    print(f"{n:>7} {parts:>9} {flight.steps:>6} {flight.wall_s:>8.2f} {step_s * 1e3:>9.3f} {1e6 / rate:>16.2f} "
          f"{rate:>16,.0f} {flight.vehicle_steps_per_cpu_s:>12,.0f} {flight.plant.cfg.step / step_s:>11.2f}",
          flush=True)
    return rate


def _free_tcp_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def run_loop_bench(args) -> int:
    """`qfc bench loop` (module docstring)."""
    from qfc.procs import fly_pair
    from qfc.scenario import load_scenario

    scn = load_scenario(args.scenario)  # a bad name fails here with one line, before anything starts
    out = args.keep or Path(tempfile.mkdtemp(prefix="qfc-bench-loop-"))
    out.mkdir(parents=True, exist_ok=True)
    times = out / "stage_times.json"
    common = ["--scenario", scn.source, "--realtime", "--duration", str(args.duration)]
    fly = [*common, "--stage-times", str(times)]
    if args.config:
        fly += ["--config", args.config]
    plant = list(common)
    if args.priority is not None:  # the plant stands in for the rig's motion capture: it gets the same class
        fly += ["--priority", str(args.priority)]
        plant += ["--priority", str(args.priority)]
    if args.cpu is not None:
        fly += ["--cpu", str(args.cpu)]
    if args.telemetry:
        fly += ["--telemetry", "--zenoh-listen", f"tcp/127.0.0.1:{_free_tcp_port()}"]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    what = f"{scn.name}, real time, {args.duration:g} s, telemetry {'on' if args.telemetry else 'off'}"
    print(f"[bench] loop: {what}; load {load:.2f} on {os.cpu_count()} cores", flush=True)
    plant, companion, wall = fly_pair(plant, fly, out / "truth.csv", echo=False,
                                      timeout=args.duration + 120.0)
    if plant.proc.returncode != 0 or companion.proc.returncode != 0 or not times.exists():
        print(f"[bench] the flight failed: plant exited {plant.proc.returncode}, companion "
              f"{companion.proc.returncode}\n" + "\n".join(companion.lines[-15:]))
        return 1
    doc = json.loads(times.read_text())
    print(f"[bench] companion: {', '.join(f'{k}={v}' for k, v in doc['modules'].items())}; "
          f"loop: {'; '.join(doc['loop']) or 'defaults'}")
    print(f"{'stage':<16} {'ticks':>7} {'median us':>10} {'p99 us':>9} {'p99.9 us':>9} {'max us':>9}")
    for name, row in doc["stages"].items():
        print(f"{name:<16} {row['ticks']:>7} {row['median_us']:>10.1f} {row['p99_us']:>9.1f} "
              f"{row['p999_us']:>9.1f} {row['max_us']:>9.1f}")
    ticks, missed = doc["ticks"], doc["missed_deadlines"]
    deadlines = ticks + doc["skipped_poses"]
    share = 100.0 * missed / deadlines if deadlines else float("nan")
    tick_p99 = doc["stages"].get("tick", {}).get("p99_us", float("nan"))
    print(f"[bench] {ticks} ticks, {missed} missed deadlines of {deadlines} ({share:.2f} %), "
          f"{doc['skipped_poses']} poses skipped; latency p99 {doc['latency_us']['p99']:.0f} us, max "
          f"{doc['latency_us']['max']:.0f} us; garbage collections between ticks {doc['gc_collections']}")
    print(f"[bench] goal tick p99 <= {GOAL_TICK_P99_US:g} us: {'met' if tick_p99 <= GOAL_TICK_P99_US else 'not met'} "
          f"({tick_p99:.0f} us); goal 0 missed deadlines: {'met' if missed == 0 else 'not met'}; plant CPU "
          f"{plant.cpu_seconds or 0:.1f} s, companion CPU {companion.cpu_seconds or 0:.1f} s over {wall:.1f} s wall")
    if args.keep is None:
        print(f"[bench] stage times in {times}")
    return 0


def run_lockstep_bench(args) -> int:
    """`qfc bench lockstep` (module docstring)."""
    from qfc.procs import fly_pair
    from qfc.scenario import load_scenario

    scn = load_scenario(args.scenario)
    out = Path(tempfile.mkdtemp(prefix="qfc-bench-lockstep-"))
    common = ["--scenario", scn.source, "--duration", str(args.duration)]
    fly = [*common, "--config", args.config] if args.config else list(common)
    plant_args = list(common)
    if args.cpus:
        plant_args += ["--cpu", str(args.cpus[0])]
        fly += ["--cpu", str(args.cpus[1])]
    if args.priority is not None:
        plant_args += ["--priority", str(args.priority)]
        fly += ["--priority", str(args.priority)]
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    pinned = (f"; plant on CPU {args.cpus[0]}, companion on CPU {args.cpus[1]}" if args.cpus else "") + \
        (f"; SCHED_FIFO {args.priority}" if args.priority else "")
    print(f"[bench] lockstep: {scn.name}, {args.duration:g} s of sim time; load {load:.2f} on {os.cpu_count()} "
          f"cores{pinned}", flush=True)
    plant, companion, wall = fly_pair(plant_args, fly, out / "truth.csv", echo=False,
                                      timeout=args.duration * 100 + 120)
    if plant.proc.returncode != 0 or companion.proc.returncode != 0:
        print(f"[bench] the flight failed: plant exited {plant.proc.returncode}, companion "
              f"{companion.proc.returncode}\n" + "\n".join(companion.lines[-15:]))
        return 1
    summary = next((line for line in plant.lines if line.startswith("[sitl] ") and " steps to t=" in line), "")
    fly_summary = next((line for line in companion.lines if "flight_cpu_s=" in line and "ticks=" in line), "")
    steps = int(summary.split()[1]) if summary else 0
    sim_s = float(summary.split("steps to t=")[1].split()[0]) if summary else float("nan")
    plant_wall, plant_cpu = _field(summary, "flight_wall_s"), _field(summary, "flight_cpu_s")
    companion_cpu = _field(fly_summary, "flight_cpu_s")
    modules = next((line.split("; ", 1)[1] for line in companion.lines if line.startswith("[fly] lockstep with")),
                   "")
    rate = steps / plant_wall if plant_wall > 0 else float("nan")
    factor = sim_s / plant_wall if plant_wall > 0 else float("nan")
    print(f"[bench] companion: {modules}")
    print(f"{'steps':>7} {'flight wall s':>13} {'steps/s':>9} {'x real time':>11} {'plant CPU us/step':>18} "
          f"{'companion CPU us/step':>22}")
    print(f"{steps:>7} {plant_wall:>13.2f} {rate:>9.0f} {factor:>11.2f} {1e6 * plant_cpu / max(steps, 1):>18.0f} "
          f"{1e6 * companion_cpu / max(steps, 1):>22.0f}")
    print(f"[bench] goal >= {GOAL_LOCKSTEP:g}x real time: {'met' if factor >= GOAL_LOCKSTEP else 'not met'}; "
          f"from the companion's first command to the end (start-up left out; {wall:.1f} s with it)")
    return 0



def _field(line: str, name: str) -> float:
    """The value of ``name=VALUE`` in a summary line (NaN if absent)."""
    for word in line.split():
        if word.startswith(name + "="):
            return float(word.split("=", 1)[1])
    return float("nan")
