"""What telemetry adds to the control loop, per tick (issue 5 budget: <= 10 us median).

Part 1, in-process (qfc.sim.simulate, helix (47), gusts): every tick the FlightStack step and each tap are
timed with perf_counter_ns. Variants: no taps; the zenoh CompanionTelemetry publishing to a `qfc record`
process on loopback (a real subscriber, so the worker thread really encodes and sends); the MAVLink GCS view
with a pymavlink-like UDP client; both. The tap's own time is the added cost on the loop thread; the stack's
step time shows what the worker threads take indirectly (GIL), against the no-tap run.

Part 2 (--realtime S): `qfc sitl --realtime` + `qfc fly --realtime` for S seconds without and with
--telemetry --gcs-port, and the companion's own latency line (pose received -> thrust sent) and missed
deadlines. On a shared 2-core machine this is noisy: it shows the order of magnitude, not a budget.

    python3 tools/bench_telemetry.py [--duration 20] [--rounds 4] [--realtime 15]
"""

from __future__ import annotations

import argparse
import re
import socket
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from qfc.procs import Child, start_plant  # noqa: E402


def free_tcp_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def in_process(variant: str, duration: float, endpoint: str) -> dict[str, np.ndarray]:
    import qfc.sim as sim
    from qfc.ground.gcs import GcsView
    from qfc.ground.publisher import CompanionTelemetry
    from qfc.ground.session import SessionSettings, TelemetryConfig

    taps: list = []
    tap_ns: list[int] = []
    step_ns: list[int] = []
    made: dict = {}
    original_step = sim.FlightStack.step

    def timed_step(self, meas):
        t0 = time.perf_counter_ns()
        rec = original_step(self, meas)
        step_ns.append(time.perf_counter_ns() - t0)
        return rec

    gcs_client = None

    def on_tick(rec, plant):
        nonlocal gcs_client
        if "stack" not in made:
            return
        if "started" not in made:
            made["started"] = True
            stack = made["stack"]
            if variant in ("zenoh", "both"):
                cfg = TelemetryConfig.load()
                cfg.vehicle = "bench"
                taps.append(CompanionTelemetry(stack, cfg, SessionSettings("peer", [], [endpoint])))
            if variant in ("gcs", "both"):
                view = GcsView(stack, 0)
                taps.append(view)
                gcs_client = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                gcs_client.setblocking(False)
                gcs_client.sendto(b"\xfd\x09", view.address)  # any datagram makes the view send to us
            if taps:
                time.sleep(0.5)  # let the sessions connect
        t0 = time.perf_counter_ns()
        for tap in taps:
            tap(rec)
        tap_ns.append(time.perf_counter_ns() - t0)
        if gcs_client is not None:
            try:
                while True:
                    gcs_client.recv(4096)
            except BlockingIOError:
                pass

    original_init = sim.FlightStack.__init__

    def capture_init(self, *a, **k):
        original_init(self, *a, **k)
        made["stack"] = self

    sim.FlightStack.__init__ = capture_init
    sim.FlightStack.step = timed_step
    try:
        sim.simulate("helix47_gusts", duration=duration, on_tick=on_tick)
    finally:
        sim.FlightStack.__init__ = original_init
        sim.FlightStack.step = original_step
        for tap in taps:
            tap.close()
        if gcs_client is not None:
            gcs_client.close()
    return {"tap": np.array(tap_ns[:]) / 1e3, "step": np.array(step_ns[50:]) / 1e3}


def realtime(seconds: float, with_telemetry: bool) -> str:
    endpoint = free_tcp_endpoint()
    extra_plant = ["--telemetry", "--zenoh-connect", endpoint] if with_telemetry else []
    extra_fly = (["--telemetry", "--zenoh-connect", endpoint, "--zenoh-listen", "tcp/127.0.0.1:0",
                  "--gcs-port", "0"] if with_telemetry else [])
    with tempfile.TemporaryDirectory() as tmp:
        rec = None
        if with_telemetry:  # a real subscriber, so that the companion really sends
            rec = Child(["record", f"{tmp}/rt.mcap", "--zenoh-listen", endpoint], echo=False)
            rec.wait_for(re.compile(r"\[record\] recording"), 20)
        plant, port = start_plant(["--scenario", "helix47_gusts", "--realtime", "--duration", str(seconds),
                                   "--log", f"{tmp}/truth.csv", *extra_plant], echo=False)
        fly = Child(["fly", "--scenario", "helix47_gusts", "--realtime", "--duration", str(seconds), "--plant",
                     f"127.0.0.1:{port}", *extra_fly], echo=False)
        try:
            fly.wait(seconds + 60)
            plant.wait(30)
        finally:
            fly.stop()
            plant.stop()
            if rec is not None:
                rec.stop()
        m = re.search(r"ticks=\d+ latency_us .*?skipped_poses=\d+", fly.output)
        return m.group(0) if m else "no latency line:\n" + fly.output[-500:]


def plant_hook(duration: float, endpoint: str) -> np.ndarray:
    """PlantTelemetry.after_step's time per plant step (what the plant's loop pays), in us."""
    from qfc.ground.publisher import PlantTelemetry
    from qfc.ground.session import SessionSettings, TelemetryConfig
    from sitl.plant import Plant, plant_config

    cfg = plant_config("realistic", {"plant": {"duration": duration, "seed": 1}})
    plant = Plant(cfg)
    tcfg = TelemetryConfig.load()
    tcfg.vehicle = "bench"
    tele = PlantTelemetry(tcfg, SessionSettings("peer", [], [endpoint]))
    time.sleep(0.5)
    ns = []
    try:
        for _ in range(int(round(duration / cfg.step))):
            plant.step(np.full((1, 4), 4.4))
            t0 = time.perf_counter_ns()
            tele.after_step(plant)
            ns.append(time.perf_counter_ns() - t0)
    finally:
        tele.close()
    return np.array(ns) / 1e3


def row(name: str, x: np.ndarray) -> str:
    return (f"{name:<34}{np.median(x):>9.2f}{np.mean(x):>9.2f}{np.percentile(x, 90):>9.2f}"
            f"{np.percentile(x, 99):>9.2f}{x.max():>10.1f}{len(x):>8}")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="sim seconds per in-process variant")
    ap.add_argument("--rounds", type=int, default=4, help="interleaved rounds the duration is split into")
    ap.add_argument("--realtime", type=float, default=0.0, help="seconds of each real-time A/B flight (0: skip)")
    args = ap.parse_args()

    endpoint = free_tcp_endpoint()
    with tempfile.TemporaryDirectory() as tmp:
        rec = Child(["record", f"{tmp}/bench.mcap", "--vehicle", "bench", "--zenoh-listen", endpoint], echo=False)
        try:
            rec.wait_for(re.compile(r"\[record\] recording"), 20)
            # Rounds interleave the variants, so that a slow spell of a shared machine hits them all alike.
            results: dict[str, dict[str, np.ndarray]] = {}
            for _ in range(args.rounds):
                for v in ("none", "zenoh", "gcs", "both"):
                    got = in_process(v, args.duration / args.rounds, endpoint)
                    prev = results.get(v)
                    results[v] = got if prev is None else {k: np.concatenate([prev[k], got[k]]) for k in got}
            plant_ns = plant_hook(args.duration, endpoint)
        finally:
            rec.stop()
        summary = re.search(r"\[record\] .*: (\d+) samples", rec.output)

    print(f"\nper-tick cost in us, helix47_gusts, {args.duration:g} s of sim time at 500 Hz per variant "
          f"in {args.rounds} interleaved rounds")
    print(f"{'':<34}{'median':>9}{'mean':>9}{'p90':>9}{'p99':>9}{'max':>10}{'n':>8}")
    for v in ("zenoh", "gcs", "both"):
        print(row(f"taps, {v} (loop thread)", results[v]["tap"]))
    for v in ("none", "zenoh", "gcs", "both"):
        print(row(f"FlightStack.step, taps={v}", results[v]["step"]))
    print(row("plant: PlantTelemetry.after_step", plant_ns))
    print(f"the qfc record subscriber received {summary.group(1) if summary else '?'} samples")
    if args.realtime > 0:
        print(f"\nreal time, {args.realtime:g} s each, two processes (companion's own line):")
        print(f"  without telemetry:         {realtime(args.realtime, False)}")
        print(f"  with telemetry + GCS view: {realtime(args.realtime, True)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
