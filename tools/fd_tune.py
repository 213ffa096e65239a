"""Tune the fault diagnoser on recorded flights: fly once, replay many settings.

The diagnoser does not act on the loop (no fault accommodation yet), so what it sees of a seeded flight (the
pose from the wire and the commanded thrusts) does not depend on its settings. `record` flies a scenario's
seeds with the residual monitor and saves those inputs with the plant's truth (for scoring only); `replay`
runs them through the real diagnoser (qfc.diagnosers.fd.FaultDiagnoser) with changed settings and prints
the tables of `qfc report fd`. A replay of 100 s costs about a quarter of the flight.

    python3 tools/fd_tune.py record fd_thesis --seeds 5 --out runs/rec/fd_thesis
    python3 tools/fd_tune.py record fd_nominal --seeds 10 --seed0 1001 --out runs/rec/fd_nominal
    python3 tools/fd_tune.py replay runs/rec/fd_thesis --set model_uncertainty=0.03
    python3 tools/fd_tune.py replay runs/rec/fd_thesis --nominal runs/rec/fd_nominal --set 'delta=[1.68, 30, 30, 0.42]'

Observer or test-function settings that differ from the scenario's bounds file need bounds measured with
them: `--nominal DIR` calibrates them from recorded fault-free flights (as `qfc calibrate` would, same margin
rule) instead of reading the scenario's bounds file.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import tomllib
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np

from qfc.config import ConfigError, Section
from qfc.diagnosers.bounds import Calibration, check_settings, flatten, load_calibration, observed_extremes, widen
from qfc.diagnosers.fd import FaultDiagnoser, ResidualMonitor, read_settings
from qfc.model import load_vehicle
from qfc.studies.fd_flights import Flight, companion_of, recorded_ticks, replay_flight
from qfc.studies.fd_report import report_flights, settings_text

TRUTH_KEYS = ("phi", "theta", "T_cmd1", "T_cmd2", "T_cmd3", "T_cmd4")


def record_one(scenario: str, seed: int, duration: float | None, out: Path) -> str:
    from qfc.sim import simulate

    rows: list[np.ndarray] = []

    def tap(record, plant) -> None:
        m = record.measurement
        rows.append(np.concatenate([[m.t], m.position[0], m.eta1[0], record.rotors.thrust[0]]))

    truth, stack = simulate(scenario, {"diagnoser": {"type": "residuals"}}, duration=duration, seed=seed,
                            on_tick=tap)
    data = np.array(rows)
    n = len(data)
    gamma = np.stack([truth[f"gamma{i}"][:n] for i in range(1, 5)], axis=1)
    meta = {"scenario": scenario, "seed": seed, "dt": stack.dt_nominal,
            "rotor_bandwidth": stack.rotor_model.bandwidth, "date": time.strftime("%Y-%m-%d %H:%M:%S UTC")}
    path = out / f"seed{seed}.npz"
    np.savez_compressed(path, inputs=data, gamma=gamma, meta=json.dumps(meta),
                        **{f"truth_{k}": truth[k][:n] for k in TRUTH_KEYS})
    return str(path)


def record(args: argparse.Namespace) -> int:
    args.out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(args.seed0, args.seed0 + args.seeds))
    print(f"recording {args.scenario}, seeds {seeds[0]}..{seeds[-1]} -> {args.out}", flush=True)
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        futures = [pool.submit(record_one, args.scenario, s, args.duration, args.out) for s in seeds]
        for f in futures:
            print(f"  {f.result()}", flush=True)
    return 0


def load_recordings(folder: Path) -> list[dict[str, Any]]:
    paths = sorted(folder.glob("seed*.npz"), key=lambda p: int(p.stem[4:]))
    if not paths:
        raise ConfigError(f"{folder}: no recordings (seed*.npz); make them with `tools/fd_tune.py record`")
    out = []
    for p in paths:
        z = np.load(p)
        out.append({"inputs": z["inputs"], "gamma": z["gamma"], "meta": json.loads(str(z["meta"])),
                    "truth": {k: z[f"truth_{k}"] for k in TRUTH_KEYS}})
    return out


def ticks(rec: dict[str, Any]):
    """(Measurement, expected thrust) per tick: the companion's rotor model replayed over the commands."""
    return recorded_ticks(rec["inputs"], rec["meta"]["rotor_bandwidth"], rec["meta"]["dt"])


def calibrate_from(folder: Path, settings: dict[str, Any], margin: float, p) -> Calibration:
    recs = load_recordings(folder)
    runs = []
    for rec in recs:
        if np.any(rec["gamma"] > 0):
            raise ConfigError(f"{folder} seed {rec['meta']['seed']}: has faults; calibration needs fault-free flights")
        mon = ResidualMonitor(p, 1, rec["meta"]["dt"], settings)
        mu = np.array([mon.residuals(meas, thrust, rec["meta"]["dt"])[1][0] for meas, thrust in ticks(rec)])
        runs.append((rec["inputs"][:, 0], mu))
    _, lo, hi = observed_extremes(runs, settings["start_time"])
    seeds = [r["meta"]["seed"] for r in recs]
    return Calibration(widen(lo, hi, margin), lo, hi, margin, settings,
                       {"source": f"replay of {folder} (seeds {seeds[0]}..{seeds[-1]})"},
                       flatten(companion_of(recs[0]["meta"]["scenario"])))


def replay_one(rec: dict[str, Any], settings: dict[str, Any], cal: Calibration) -> Flight:
    dt = rec["meta"]["dt"]
    return replay_flight(FaultDiagnoser(load_vehicle(), 1, dt, settings, cal), rec["inputs"],
                         rec["meta"]["rotor_bandwidth"], dt, rec["meta"]["seed"], rec["gamma"], rec["truth"])


def parse_sets(items: list[str]) -> dict[str, Any]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item}: expected KEY=VALUE (a TOML value, e.g. delta=[1, 10, 10, 0.2])")
        try:
            out[key.strip()] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"--set {item}: {value!r} is not a TOML value ({exc})") from None
    return out


def replay(args: argparse.Namespace) -> int:
    recs = load_recordings(args.folder)
    scenario = recs[0]["meta"]["scenario"]
    table = dict(companion_of(scenario).get("diagnoser", {}), **parse_sets(args.set))
    table["type"] = "reduced_ftsmo"
    bounds_name = table.pop("bounds", "")
    settings = read_settings(Section(table, f"{scenario} [diagnoser] with --set", ("diagnoser",)))
    p = load_vehicle()
    if args.nominal is not None:
        cal = calibrate_from(args.nominal, settings, args.margin, p)
    else:
        cal = load_calibration(bounds_name, f"{scenario} [diagnoser]")
        check_settings(cal, settings, "--set (give --nominal DIR to calibrate bounds for them)")
    print(f"replay: {scenario}, {len(recs)} recorded flights from {args.folder}\n{settings_text(settings, cal)}\n"
          f"  D {np.array2string(cal.bounds.D, precision=4)}", flush=True)
    with ProcessPoolExecutor(max_workers=max(1, args.jobs)) as pool:
        flights = list(pool.map(replay_one, recs, [settings] * len(recs), [cal] * len(recs)))
    return report_flights(f"{scenario}-replay", flights, settings, cal, args.figures or False)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n\n".join(__doc__.split("\n\n")[1:]))
    sub = ap.add_subparsers(dest="verb", required=True)
    r = sub.add_parser("record", help="fly seeded flights of a scenario and save the diagnoser's inputs")
    r.add_argument("scenario")
    r.add_argument("--seeds", type=int, default=5, help="number of seeds (default 5)")
    r.add_argument("--seed0", type=int, default=1, help="first seed (default 1)")
    r.add_argument("--duration", type=float, default=None, help="seconds (default: the scenario's)")
    r.add_argument("--jobs", type=int, default=2, help="flights at once (default 2)")
    r.add_argument("--out", type=Path, required=True, help="folder for seed*.npz")
    p = sub.add_parser("replay", help="replay recorded flights through the diagnoser with changed settings")
    p.add_argument("folder", type=Path, help="a folder written by `record`")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="a [diagnoser] setting, TOML value (repeatable), e.g. --set trend_horizon=0.2")
    p.add_argument("--nominal", type=Path, default=None,
                   help="recorded fault-free flights to calibrate bounds from (needed when observer settings change)")
    p.add_argument("--margin", type=float, default=0.5, help="calibration margin with --nominal (default 0.5)")
    p.add_argument("--figures", type=Path, default=None, help="save Figs 13-18 there (default: no figures)")
    p.add_argument("--jobs", type=int, default=2, help="replays at once (default 2)")
    args = ap.parse_args(argv)
    try:
        return record(args) if args.verb == "record" else replay(args)
    except ConfigError as exc:
        print(f"fd_tune: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
