"""A rotor switched off over the wire, in real time, as a user would do it from a shell.

For each rotor: ``qfc sitl --realtime`` and ``qfc fly --realtime --gcs-port N`` as two processes, hover for
``--settle`` s, ``qfc inject off --rotor R``, wait ``--hold`` s, ``qfc land``, wait for the touchdown; then read
the plant's truth log and the companion's log. Prints per rotor: when the failure was injected (sim time),
failure -> FTC engaged, how long the vehicle stayed up after it (tipped past 60 deg or on the floor ends it),
whether the land command was accepted and the vehicle landed, and the touchdown vertical speed.

    python3 tools/ftc_wire_check.py                      # hover, realistic profile, rotors 1-4
    python3 tools/ftc_wire_check.py --scenario NAME --mirror  # a scenario whose (74) disturbances are
                                                              # mirrored onto the failed rotor
"""

from __future__ import annotations

import argparse
import re
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from qfc.procs import Child, start_plant  # noqa: E402
from sitl.truthlog import read_truth  # noqa: E402
from tests.support import free_udp_port, run_qfc  # noqa: E402

TRANSITION = re.compile(r"\[fly t=\s*([\d.]+)\] mode (\w+): (.*)")


def one(rotor: int, scenario: str, settle: float, hold: float, land_wait: float, folder: Path,
        extra: list[str]) -> dict:
    log = folder / f"truth-rotor{rotor}.csv"
    duration = settle + hold + land_wait + 10.0
    plant, port = start_plant(["--scenario", scenario, "--realtime", "--duration", str(duration), "--log", str(log),
                               *extra], echo=False)
    gcs = free_udp_port()
    fly = Child(["fly", "--scenario", scenario, "--realtime", "--duration", str(duration), "--plant",
                 f"127.0.0.1:{port}", "--gcs-port", str(gcs)], echo=False)
    try:
        plant.wait_for(re.compile(r"the flight's clock starts"), 120)  # at the companion's first command
        time.sleep(settle)
        inject = run_qfc(["inject", "off", "--rotor", str(rotor), "--plant", f"127.0.0.1:{port}"], timeout=30)
        injected = re.search(r"t=\s*([\d.]+)\] rotor \d FAILED", plant.output)
        time.sleep(hold)
        land = run_qfc(["land", "--gcs", f"127.0.0.1:{gcs}", "--timeout", "3"], timeout=30)
        time.sleep(land_wait)
    finally:
        fly.stop()
        plant.stop()
    truth = read_truth(log)
    events = [(float(m.group(1)), m.group(2), m.group(3)) for m in map(TRANSITION.search, fly.lines) if m]
    t_f = float(injected.group(1)) if injected else None
    out = {"rotor": rotor, "inject": inject.returncode, "t_fail": t_f, "events": events,
           "land": land.stdout.strip().splitlines()[0] if land.stdout.strip() else land.stderr.strip()}
    if t_f is None:
        return out
    t = truth["t"]
    engaged = next((e[0] for e in events if e[1] == "rotor_failure" and e[0] >= t_f), None)
    out["engaged"] = None if engaged is None else engaged - t_f
    tilt = np.rad2deg(np.maximum(np.abs(truth["phi"]), np.abs(truth["theta"])))
    t_land = next((e[0] for e in events if e[1] == "emergency_landing"), None)
    after = t >= t_f
    on_floor = truth["on_ground"] > 0.5
    bad = after & ((tilt > 60.0) | (on_floor & (t_land is None or t < t_land)))
    out["up_for"] = float(t[np.flatnonzero(bad)[0]] - t_f) if np.any(bad) else float(t[-1] - t_f)
    out["landed"] = any(e[1] == "landed" for e in events)
    contact = np.flatnonzero(on_floor & (t >= (t_land or np.inf)))
    out["touchdown_vz"] = float(truth["vz"][max(int(contact[0]) - 1, 0)]) if contact.size else None
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="hover")
    ap.add_argument("--rotors", type=int, nargs="+", default=[1, 2, 3, 4])
    ap.add_argument("--settle", type=float, default=8.0, help="s of hover before the failure (default 8)")
    ap.add_argument("--hold", type=float, default=22.0, help="s between the failure and qfc land (default 22)")
    ap.add_argument("--land-wait", type=float, default=25.0, help="s to wait for the touchdown (default 25)")
    ap.add_argument("--mirror", action="store_true", help="mirror the scenario's (74) disturbances onto the rotor")
    args = ap.parse_args()
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        for rotor in args.rotors:
            scenario = args.scenario
            if args.mirror:
                path = folder / f"mirror{rotor}.toml"
                path.write_text(f'[scenario]\nbase = "{args.scenario}"\n\n[disturbances]\nsinusoid_mirror = {rotor}\n')
                scenario = str(path)
            rows.append(one(rotor, scenario, args.settle, args.hold, args.land_wait, folder, []))
            print(f"rotor {rotor}: {rows[-1]}", flush=True)
    print(f"\n{args.scenario}{' (disturbances mirrored)' if args.mirror else ''}, real time, two processes: "
          f"qfc inject off after {args.settle:g} s, qfc land {args.hold:g} s later")
    print(f"{'rotor':>5} {'failed at':>10} {'engaged':>8} {'up for':>8} {'land':>22} {'landed':>7} {'vz_td':>7}")
    for r in rows:
        eng = "-" if r.get("engaged") is None else f"{r['engaged']:.3f}"
        vz = "-" if r.get("touchdown_vz") is None else f"{r['touchdown_vz']:.2f}"
        print(f"{r['rotor']:>5} {r['t_fail'] if r['t_fail'] is not None else '-':>10} {eng:>8} "
              f"{r.get('up_for', float('nan')):>8.1f} {r['land'][:22]:>22} {str(r.get('landed', '-')):>7} {vz:>7}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
