"""Trace one severity-sweep flight tick by tick: what the truth did and what the companion had.

    python3 tools/trace_fault.py --rotor 2 --loe 0.5 --seed 4 [--companion default] [--every 10]

Flies fac_sweep (helix (47), gusts, realistic profile, the loss from 30 s) in-process for 34 s and prints the peak
position error after the onset, the supervisor's transitions, and from 29.98 to 32 s every ``--every``-th tick:
the tracking errors, roll and pitch (truth), the four thrust commands, rotor ``--rotor``'s delivered thrust
(truth), the accommodated loss, the fast estimate and the Ch. 3 identification (45) of that rotor.
"""

from __future__ import annotations

import argparse

import numpy as np

from qfc.studies.compare import plant_overrides
from qfc.studies.flights import FlightSpec, fly

ONSET = 30.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--rotor", type=int, default=2, choices=(1, 2, 3, 4))
    ap.add_argument("--loe", type=float, default=0.5)
    ap.add_argument("--seed", type=int, default=4)
    ap.add_argument("--companion", default="default", help="companion config (name or path)")
    ap.add_argument("--every", type=int, default=10, help="print every N-th tick (default 10: 20 ms)")
    args = ap.parse_args()
    spec = FlightSpec("fac_sweep", args.seed, companion=args.companion, duration=ONSET + 4.0,
                      plant_overrides={**plant_overrides("fac_sweep", None, None),
                                       "faults": [{"rotor": args.rotor, "loe": args.loe, "at": ONSET}]})
    r = fly(spec)
    tr, e = r.truth, r.errors
    after = tr["t"] >= ONSET
    i = int(np.argmax(e["xi"][after]))
    print(f"peak ||e_xi|| {e['xi'][after][i]:.3f} m at {tr['t'][after][i]:.3f} s; "
          + ", ".join(f"|e_{k}| {np.abs(e[k][after]).max():.3f}" for k in ("x", "y", "z")))
    for t, _, mode, reason in r.events:
        print(f"  t={t:.3f} s  {mode}: {reason}")
    j = args.rotor - 1
    print("     t     ex     ey     ez    phi  theta   Tc1   Tc2   Tc3   Tc4  Tdel   loe  fast  (45)")
    for k in np.flatnonzero((tr["t"] >= ONSET - 0.02) & (tr["t"] <= ONSET + 2.0))[::args.every]:
        c = min(int(np.searchsorted(r.t, tr["t"][k])), len(r.t) - 1)
        print(f"{tr['t'][k]:6.2f} {e['x'][k]:6.3f} {e['y'][k]:6.3f} {e['z'][k]:6.3f} "
              f"{np.rad2deg(tr['phi'][k]):6.1f} {np.rad2deg(tr['theta'][k]):6.1f} "
              + " ".join(f"{v:5.1f}" for v in r.thrust[c])
              + f" {tr[f'T_del{args.rotor}'][k]:5.1f} {r.loe[c, j]:5.2f} {r.fast_loe[c, j]:5.2f}"
              f" {r.identified[c, j]:5.2f}")


if __name__ == "__main__":
    main()
