"""How close the shipped scenarios' fault-free and faulty flights come to the pose gate's bounds (qfc/pose_gate.py).

Every scenario is flown in-process (qfc.sim.simulate: the poses go through the wire codec as on UDP) with its
companion; each pose the companion got is put to a PoseGate built from that companion's [pose_gate] table, as
the lockstep companion would (accepting each one), and the table says, per scenario, the largest fraction of
each bound a pose used (position jump, attitude jump, flight volume) and how many poses the gate would have
refused. A flight the gate never interrupts flies bit for bit as before it existed.

    python3 tools/pose_gate_audit.py                      # every scenario in configs/scenarios/
    python3 tools/pose_gate_audit.py hover ftc_case2 --duration 20
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from qfc.config import Section  # noqa: E402
from qfc.loop import companion_config  # noqa: E402
from qfc.pose_gate import PoseGate, attitude_quaternion, axis_angle, rotation_angle, thrust_axis  # noqa: E402
from qfc.scenario import load_scenario  # noqa: E402
from qfc.sim import simulate  # noqa: E402
from qfc.wire.mavlink import Pose  # noqa: E402
from sitl.plant import plant_config  # noqa: E402

SCENARIOS = Path(__file__).resolve().parent.parent / "configs" / "scenarios"


def audit(scenario: str, duration: float | None) -> dict[str, float]:
    """Largest used fraction of each bound over one flight, and the poses the gate would refuse."""
    worst = {"position": 0.0, "tilt": 0.0, "attitude": 0.0, "volume": 0.0, "rejected": 0}
    scn = load_scenario(scenario)
    cfg, source = companion_config(scn.companion, scn.companion_overrides)
    step = plant_config(scn.profile, scn.plant_overrides, scn.source).step
    gate = PoseGate.from_config(Section(cfg, source).sub("pose_gate"), step, True)
    s = gate.s

    def on_tick(record, plant) -> None:
        m = record.measurement
        pose = Pose(int(round(m.t * 1e6)), m.position[0].copy(), m.eta1[0].copy())
        if gate.check(pose, 0.0) is not None:
            worst["rejected"] += 1
        for axis in range(3):
            half = 0.5 * (s.volume_max[axis] - s.volume_min[axis])
            centre = 0.5 * (s.volume_max[axis] + s.volume_min[axis])
            worst["volume"] = max(worst["volume"], abs(float(pose.position[axis]) - centre) / half)
        last = gate.last
        if last is not None:
            dt = (pose.time_usec - last.time_usec) * 1e-6
            jump = math.dist(tuple(float(v) for v in pose.position), last.position)
            bound = s.position_noise + s.max_speed * dt + 0.5 * s.max_acceleration * dt * dt
            worst["position"] = max(worst["position"], jump / bound)
            q = attitude_quaternion(pose.eta1)
            tilt = axis_angle(thrust_axis(q), thrust_axis(last.quaternion))
            worst["tilt"] = max(worst["tilt"], tilt / (s.attitude_noise + s.max_tilt_rate * dt))
            turn = rotation_angle(q, last.quaternion)
            worst["attitude"] = max(worst["attitude"], turn / (s.attitude_noise + s.max_angular_rate * dt))
        gate.accept(pose, 0.0)

    simulate(scenario, duration=duration, on_tick=on_tick)
    return worst


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("scenarios", nargs="*", help="scenario names (default: every shipped scenario)")
    ap.add_argument("--duration", type=float, default=None, help="s of each flight (default: the scenario's)")
    args = ap.parse_args()
    names = args.scenarios or sorted(p.stem for p in SCENARIOS.glob("*.toml"))
    print(f"{'scenario':<28} {'s':>6} {'position':>9} {'tilt':>9} {'rotation':>9} {'volume':>7} {'refused':>8}")
    for name in names:
        scn = load_scenario(name)
        w = audit(name, args.duration)
        print(f"{name:<28} {args.duration or scn.duration:6.1f} {w['position']:9.3f} {w['tilt']:9.3f} "
              f"{w['attitude']:9.3f} "
              f"{w['volume']:7.3f} {w['rejected']:8d}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
