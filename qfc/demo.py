"""``qfc demo``: plant and companion as two processes over UDP loopback, then the RMS table (21).

Each demo writes a fresh signing key (qfc.wire.signing) into its output folder and gives it to both processes,
so that no other local process can fly the vehicle or feed the companion poses during the demo.
"""

from __future__ import annotations

import signal
import time
from pathlib import Path

from qfc.argtypes import OptionError
from qfc.metrics import format_table, index_table, tracking_errors
from qfc.procs import fly_pair
from qfc.scenario import load_scenario
from qfc.wire.signing import KeyFileError, write_key
from sitl.truthlog import read_truth

KEY_FILE = "mavlink.key"  # the demo's signing key, in its output folder


def run_demo(scenario: str, realtime: bool = False, duration: float | None = None, seed: int | None = None,
             out: Path | None = None) -> int:
    from qfc.loop import build_stack

    scn = load_scenario(scenario)
    out = out or Path("runs") / f"demo-{time.strftime('%Y%m%d-%H%M%S')}"
    key = out / KEY_FILE
    try:
        out.mkdir(parents=True, exist_ok=True)
        write_key(key, force=True)
    except (OSError, KeyFileError) as exc:
        raise OptionError("--out", f"cannot write into {out}: {getattr(exc, 'strerror', None) or exc}") from None
    log = out / "truth.csv"
    common = ["--scenario", scn.source, "--key", str(key)] + (["--realtime"] if realtime else []) + \
        (["--duration", str(duration)] if duration else [])
    plant_args = common + (["--seed", str(seed)] if seed is not None else [])
    mode = "real time" if realtime else "lockstep"
    print(f"qfc demo: {scn.name} ({scn.description}), {mode}; logs in {out}; links signed with {key}", flush=True)
    def on_term(signum, frame):
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, on_term)  # SIGTERM stops the children too, as Ctrl-C does
    try:
        plant, fly, wall = fly_pair(plant_args, common, log)
    except KeyboardInterrupt:
        print("\nqfc demo: interrupted; plant and companion stopped", flush=True)
        return 130
    finally:
        signal.signal(signal.SIGTERM, previous)
    if plant.proc.returncode != 0 or fly.proc.returncode != 0:
        print(f"qfc demo: plant exited {plant.proc.returncode}, companion {fly.proc.returncode}")
        return 1
    truth = read_truth(log)
    stack, _ = build_stack(scn.source, None, None)
    t0 = 5.0 if truth["t"][-1] >= 5.0 else 0.0  # from take-off (5 s) on; a shorter flight from its start
    table = index_table(truth["t"], tracking_errors(truth, stack.trajectory), t0=t0)
    sim = truth["t"][-1] + (truth["t"][1] - truth["t"][0])
    print()
    print(format_table(table, f"RMS index (21), DeltaT = 2 s, from t = {t0:g} s; {scn.name}, seed "
                              f"{seed if seed is not None else scn.seed}, {mode}"))
    print(f"\n{len(truth['t'])} steps, {sim:.1f} s simulated in {wall:.1f} s wall "
          f"({len(truth['t']) / wall:.0f} steps/s, {sim / wall:.2f}x real time)")
    return 0
