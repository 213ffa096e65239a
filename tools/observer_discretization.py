"""FT-SMO (6) discretization study: explicit Euler vs implicit Euler (qfc.observers.hosm) on the realistic
profile.

For each discretization it flies the scenario (default: helix (47), realistic profile, lab-fan gusts) over
``--trials`` seeds with the in-process simulator and prints, averaged over the trials:

- the ripple of the disturbance estimates xi3_hat (m/s^2) and eta3_hat (rad/s^2): the RMS of the estimate minus
  its centred 0.1 s moving average (the high-frequency part: numerical chattering plus amplified mocap noise),
- the RMS of the angular-rate estimate's ripple eta2_hat (rad/s), which the attitude laws differentiate on,
- the RMS error of the disturbance estimate against the plant's true external disturbance (truth log), which
  also contains the model mismatch the observer rightly absorbs (rotor lag, ground contact),
- the tracking RMS (21) of the position norm and psi (mean of the index after t_o = 5 s, (20) over trials),
  and the peak roll/pitch.

    python3 tools/observer_discretization.py [--trials 3] [--duration 60] [--scenario helix47_gusts]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from qfc.metrics import index_table, tracking_errors  # noqa: E402
from qfc.sim import simulate  # noqa: E402

T0 = 5.0


def moving_average(x: np.ndarray, n: int) -> np.ndarray:
    """Centred moving average along axis 0 (edges use the available samples)."""
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    idx = np.arange(len(x))
    lo = np.maximum(idx - n // 2, 0)
    hi = np.minimum(idx + n // 2 + 1, len(x))
    return (c[hi] - c[lo]) / (hi - lo)[:, None]


def ripple(x: np.ndarray, dt: float, window: float = 0.1) -> np.ndarray:
    """Per-channel RMS of x minus its centred moving average over ``window`` seconds."""
    hf = x - moving_average(x, max(3, int(round(window / dt))))
    return np.sqrt(np.mean(hf**2, axis=0))


def fly(scenario: str, discretization: str, seed: int, duration: float | None, extra: dict) -> dict:
    est_rows: list[np.ndarray] = []

    def tap(record, plant) -> None:
        e = record.estimate
        est_rows.append(np.concatenate([e.xi3[0], e.eta3[0], e.eta2[0]]))

    overrides = {"observer": {"discretization": discretization, **extra}}
    truth, stack = simulate(scenario, overrides, duration=duration, seed=seed, on_tick=tap)
    t = truth["t"]
    est = np.array(est_rows)
    m = t >= T0
    dt = float(np.median(np.diff(t)))
    d_true = np.column_stack([truth[k] for k in ("d_x", "d_y", "d_z", "d_phi", "d_theta", "d_psi")])
    rip = ripple(est[m], dt)
    err = np.sqrt(np.mean((est[m, :6] - d_true[m]) ** 2, axis=0))
    table = index_table(t, tracking_errors(truth, stack.trajectory), T0)
    tilt = np.rad2deg(max(np.abs(truth["phi"][m]).max(), np.abs(truth["theta"][m]).max()))
    return {
        "ripple_xi3": float(np.linalg.norm(rip[0:3])), "ripple_eta3": float(np.linalg.norm(rip[3:6])),
        "ripple_eta2": float(np.linalg.norm(rip[6:9])),
        "err_xi3": float(np.linalg.norm(err[0:3])), "err_eta3": float(np.linalg.norm(err[3:6])),
        "xi": table["xi"]["mean"], "psi": table["psi"]["mean"], "tilt": float(tilt),
        "sat": stack.saturated_ticks,
    }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default="helix47_gusts")
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--duration", type=float, help="flight length in s (default: the scenario's)")
    ap.add_argument("--delta", type=float, help="observer Lipschitz bound delta (default: the config's)")
    args = ap.parse_args(argv)
    extra = {"delta": args.delta} if args.delta is not None else {}
    cols = ("ripple_xi3", "ripple_eta3", "ripple_eta2", "err_xi3", "err_eta3", "xi", "psi", "tilt", "sat")
    print(f"FT-SMO discretization, {args.scenario}, {args.trials} trial(s) (seeds 1..{args.trials}), "
          f"means over trials; ripple = RMS of estimate minus its 0.1 s centred mean, after {T0:g} s")
    print(f"{'discretization':<15}{'rip xi3':>9}{'rip eta3':>10}{'rip eta2':>10}{'err xi3':>9}{'err eta3':>10}"
          f"{'RMS xi m':>10}{'RMS psi':>9}{'tilt deg':>9}{'sat':>6}")
    for disc in ("euler", "implicit"):
        runs = [fly(args.scenario, disc, seed, args.duration, extra) for seed in range(1, args.trials + 1)]
        mean = {c: float(np.mean([r[c] for r in runs])) for c in cols}
        print(f"{disc:<15}{mean['ripple_xi3']:>9.4f}{mean['ripple_eta3']:>10.3f}{mean['ripple_eta2']:>10.4f}"
              f"{mean['err_xi3']:>9.4f}{mean['err_eta3']:>10.3f}{mean['xi']:>10.5f}{mean['psi']:>9.5f}"
              f"{mean['tilt']:>9.2f}{mean['sat']:>6.0f}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
