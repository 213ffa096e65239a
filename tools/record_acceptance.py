"""Issue 5 acceptance: a 60 s recording at 100 Hz holds every sample published (or the drop counter says how
many were lost), and `qfc plot` turns it into PNGs.

Four processes on loopback: `qfc record` (listening), `qfc sitl --telemetry` and `qfc fly --telemetry
--gcs-port 0` (connecting to it), real time by default (100 Hz of wall time). At the end the publishers'
own counts (their exit lines: state ticks, health ticks, mode samples, truth samples, queue drops) are set
against what the MCAP file holds, key by key, then `qfc plot` runs on it.

    python3 tools/record_acceptance.py [--duration 60] [--lockstep] [--out runs/record-acceptance]
"""

from __future__ import annotations

import argparse
import re
import socket
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from qfc.ground.record import read_recording  # noqa: E402
from qfc.procs import Child, start_plant  # noqa: E402


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--lockstep", action="store_true", help="lockstep instead of real time")
    ap.add_argument("--scenario", default="helix47_gusts")
    ap.add_argument("--out", type=Path, default=Path("runs") / f"record-acceptance-{time.strftime('%Y%m%d-%H%M%S')}")
    args = ap.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    mcap = args.out / "flight.mcap"
    mode = [] if args.lockstep else ["--realtime"]
    zenoh = ["--telemetry", "--vehicle", "acceptance", "--zenoh-connect", endpoint]
    rec = Child(["record", str(mcap), "--vehicle", "acceptance", "--zenoh-listen", endpoint, "--until-lost"],
                "[record] ")
    children = [rec]
    try:
        rec.wait_for(re.compile(r"\[record\] recording"), 20)
        plant, port = start_plant(["--scenario", args.scenario, "--duration", str(args.duration), *mode,
                                   "--log", str(args.out / "truth.csv"), *zenoh], echo=False)
        children.append(plant)
        start = time.monotonic()
        fly = Child(["fly", "--scenario", args.scenario, "--duration", str(args.duration), *mode,
                     "--plant", f"127.0.0.1:{port}", *zenoh, "--zenoh-listen", "tcp/127.0.0.1:0", "--gcs-port", "0"],
                    "[fly] ")
        children.append(fly)
        fly.wait(args.duration + 120)
        plant.wait(30)
        rec.wait(30)
        wall = time.monotonic() - start
    finally:
        for c in reversed(children):
            c.stop()
    m = re.search(r"telemetry: (\d+) state ticks, (\d+) health ticks, (\d+) mode samples; queued=(\d+) "
                  r"dropped=(\d+)", fly.output)
    mt = re.search(r"telemetry: (\d+) truth samples; queued=(\d+) dropped=(\d+)", plant.output)
    if not (m and mt):
        print("publisher summary lines missing")
        return 1
    n_state, n_health, n_mode, _, dropped = map(int, m.groups())
    n_truth, _, truth_dropped = map(int, mt.groups())
    published = {"state": n_state, "reference": n_state, "estimate": n_state, "thrust": n_state, "loop": n_health,
                 "mode": n_mode, "truth": n_truth}
    samples, meta = read_recording(mcap)
    print(f"\n{args.duration:g} s {'lockstep' if args.lockstep else 'real time'} flight ({wall:.1f} s wall), "
          f"recording {mcap} ({mcap.stat().st_size / 1e6:.1f} MB)")
    print(f"publisher queue drops: companion {dropped}, plant {truth_dropped}")
    print(f"{'key':<11}{'published':>10}{'recorded':>10}{'missing':>9}{'seq gaps':>10}{'sim Hz':>9}")
    ok = True
    for name, n in published.items():
        got = samples.get(name, [])
        seqs = sorted({s["seq"] for s in got})
        missing = n - len(seqs)
        t = [s["t"] for s in got]
        hz = (len(t) - 1) / (t[-1] - t[0]) if len(t) > 1 else float("nan")
        gaps = meta.get("summary", {}).get(name, {}).get("gaps", "?")
        print(f"{name:<11}{n:>10}{len(got):>10}{missing:>9}{gaps:>10}{hz:>9.2f}")
        ok &= missing == 0
    plots = args.out / "plots"
    plot = Child(["plot", str(mcap), "--out", str(plots)], "[plot] ")
    rc = plot.wait(120)
    pngs = sorted(p.name for p in plots.glob("*.png"))
    print(f"qfc plot exit {rc}: {len(pngs)} PNGs in {plots}: {', '.join(pngs)}")
    print("every published sample is in the recording" if ok else "SAMPLES MISSING from the recording")
    return 0 if ok and rc == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
