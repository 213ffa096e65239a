"""``qfc report ftc``: rotor-failure control (Ch. 5), Cases 1-3 for every rotor, ideal and realistic profiles.

Case 1 (``ftc_case1``): helix (73), disturbances (74), rotor 1 fails completely at 50 s. Case 2 (``ftc_case2``):
d_theta of (75), for which (69a) fails; with the constraint monitors the supervisor lands, without them
(``auto_land = false``, the row "no auto-land") the thesis loses control near 66.3 s. Case 3 (``ftc_case3``):
the landing starts at the failure. For rotors 2, 3, 4 the fault moves to that rotor and the attitude
disturbances are mirrored onto it (``sinusoid_mirror``, sitl/disturbances.py), so that the same constraint
holds for it. The ``_realistic`` twins fly the realistic profile. The flights fly on the batch engine (the
seeds of a case as one batch flight: qfc.studies.flights.fly_many_batched), or one by one in-process with
``--single``.

Per flight: the outcome (tracked to the end / landed / landing (not down by the end) / lost: tipped past
60 deg, on the floor without a landing, or onto the floor faster than 1 m/s or tilted past 45 deg), failure ->
FTC engaged (the supervisor's rotor_failure transition), position RMS after the failure against the reference
flown (the landing spiral included), peak and steady |psi'| (mean over the last 10 s of flight before any
landing), commanded thrust minimum and maximum per rotor after the failure, the smallest (69) and (71) margins,
touchdown vertical speed and roll/pitch, and every supervisor transition.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qfc.studies.fac import label as label_of
from qfc.studies.flights import FlightRecord, FlightSpec, fly_specs
from qfc.supervisor.modes import ROTOR_FAILURE

CASES = {1: "ftc_case1", 2: "ftc_case2", 3: "ftc_case3"}
FAILURE_TIME = 50.0
CRASH_SPEED = 1.0  # m/s: touching the floor faster than this is a crash, not a landing
CRASH_TILT = 45.0  # deg


@dataclass
class Outcome:
    record: FlightRecord
    case: str
    rotor: int
    outcome: str  # tracked | landed | lost
    engaged: float | None  # s from the failure to the rotor_failure transition
    rms_after: float  # m, ||e_xi|| RMS from the failure to the landing's start (or the end)
    yaw_rate_peak: float
    yaw_rate_steady: float
    thrust_min: np.ndarray  # (4,) after the failure
    thrust_max: np.ndarray
    margin69: float  # smallest averaged (69) margin after the failure (rad/s^2)
    margin71: float  # smallest (71) margin (rad/s)
    touchdown_speed: float | None  # m/s, vertical speed at first floor contact after the landing started
    touchdown_tilt: float | None  # deg, max(|roll|, |pitch|) then
    lost_at: float | None


def spec_for(case: int, rotor: int, seed: int, realistic: bool, auto_land: bool = True,
             duration: float | None = None, vehicle: str | None = None,
             companion_name: str | None = None) -> FlightSpec:
    """One flight of Case ``case``; ``companion_name``: the companion config (None: the scenario's)."""
    scenario = CASES[case] + ("_realistic" if realistic else "")
    plant: dict = {"faults": [{"rotor": rotor, "loe": 1.0, "at": FAILURE_TIME}],
                   "disturbances": {"sinusoid_mirror": rotor}}
    companion: dict = {} if auto_land else {"supervisor": {"auto_land": False}}
    if vehicle:  # plant and companion alike (the companion's thrust scale on the wire is T_max)
        plant["plant"] = {"vehicle": vehicle}
        companion["vehicle"] = {"name": vehicle}
    label = (f"case {case}{'' if auto_land else ' no auto-land'} rotor {rotor} {'realistic' if realistic else 'ideal'}"
             + (f" {vehicle}" if vehicle else "") + (f" [{label_of(companion_name)}]" if companion_name else ""))
    return FlightSpec(scenario, seed, companion_name, companion, plant, duration, label)


def score(rec: FlightRecord, case: str, rotor: int, t_f: float = FAILURE_TIME) -> Outcome:
    tr = rec.truth
    t = tr["t"]
    after = t >= t_f
    tilt = np.rad2deg(np.maximum(np.abs(tr["phi"]), np.abs(tr["theta"])))
    landing_starts = [e[0] for e in rec.events if e[2] == "emergency_landing"]
    t_land = landing_starts[0] if landing_starts else None
    on_floor = tr["on_ground"] > 0.5
    bad = after & ((tilt > 60.0) | (on_floor & (t_land is None or t < t_land)))
    lost_at = float(t[np.flatnonzero(bad)[0]]) if np.any(bad) else None
    landed = any(e[2] == "landed" for e in rec.events)
    engaged = next((e[0] - t_f for e in rec.events if e[2] == "rotor_failure" and e[0] >= t_f), None)
    track = after & (t < (t_land if t_land is not None else np.inf))
    if lost_at is not None:
        track &= t < lost_at
    err = np.linalg.norm(np.column_stack([tr["x"], tr["y"], tr["z"]]) - rec.reference, axis=1)
    rms = float(np.sqrt(np.mean(err[track] ** 2))) if np.any(track) else float("nan")
    k = rec.t >= t_f
    yaw = np.abs(tr["r"])  # the true psi'

    yaw_after = yaw[after & ~bad] if np.any(after & ~bad) else yaw[after]
    steady_end = t_land if t_land is not None else (lost_at if lost_at is not None else t[-1])
    steady = after & (t >= steady_end - 10.0) & (t < steady_end)
    thrust = rec.thrust[k]
    margins = rec.margins[k & (rec.mode == ROTOR_FAILURE)]
    touchdown_speed = touchdown_tilt = None
    if t_land is not None:
        contact = np.flatnonzero(on_floor & (t >= t_land))
        if contact.size:
            i = max(int(contact[0]) - 1, 0)
            touchdown_speed = float(tr["vz"][i])
            touchdown_tilt = float(tilt[i])
            if lost_at is None and (touchdown_speed < -CRASH_SPEED or touchdown_tilt > CRASH_TILT):
                lost_at = float(t[contact[0]])  # a landing that hits the floor is a crash
    if lost_at is not None:
        outcome = "lost"
    elif t_land is not None:
        outcome = "landed" if landed else "landing"
    else:
        outcome = "tracked"
    return Outcome(rec, case, rotor, outcome, engaged, rms, float(yaw_after.max()) if yaw_after.size else 0.0,
                   float(yaw[steady].mean()) if np.any(steady) else float("nan"),
                   thrust.min(axis=0) if thrust.size else np.full(4, np.nan),
                   thrust.max(axis=0) if thrust.size else np.full(4, np.nan),
                   float(np.nanmin(margins[:, 0])) if margins.size else float("nan"),
                   float(np.nanmin(margins[:, 1:])) if margins.size else float("nan"),
                   touchdown_speed, touchdown_tilt, lost_at)


def format_outcomes(outcomes: list[Outcome]) -> str:
    width = max([38] + [len(o.record.label) + 1 for o in outcomes])
    lines = ["Rotor failure at 50 s: outcome, failure -> FTC engaged, position RMS after the failure (to the end or "
             "the landing), |psi'| peak / steady (rad/s), thrust commands min..max after the failure (N), smallest "
             "(69) margin (rad/s^2) and (71) margin (rad/s), touchdown vertical speed (m/s) and tilt (deg)",
             f"{'flight':<{width}}{'seed':>5} {'outcome':<9}{'engaged':>8}{'RMS':>8}{'psi_pk':>8}{'psi_ss':>8}"
             f"  {'T min..max per rotor':<38}{'(69)':>9}{'(71)':>8}{'vz_td':>8}{'tilt':>7}"]
    for o in outcomes:
        eng = "-" if o.engaged is None else f"{o.engaged:.3f}"
        thr = " ".join(f"{lo:.1f}..{hi:.1f}" for lo, hi in zip(o.thrust_min, o.thrust_max, strict=True))
        vz = "-" if o.touchdown_speed is None else f"{o.touchdown_speed:.2f}"
        tl = "-" if o.touchdown_tilt is None else f"{o.touchdown_tilt:.1f}"
        out = o.outcome + (f"@{o.lost_at:.1f}" if o.lost_at is not None else "")
        lines.append(f"{o.record.label:<{width}}{o.record.spec.seed:>5} {out:<9}{eng:>8}{o.rms_after:>8.3f}"
                     f"{o.yaw_rate_peak:>8.2f}{o.yaw_rate_steady:>8.2f}  {thr:<38}{o.margin69:>9.2f}"
                     f"{o.margin71:>8.1f}{vz:>8}{tl:>7}")
    return "\n".join(lines)


def format_events(outcomes: list[Outcome]) -> str:
    lines = ["Supervisor transitions:"]
    for o in outcomes:
        for t, _, mode, reason in o.record.events:
            lines.append(f"  {o.record.label} seed {o.record.spec.seed}: t={t:7.3f} s  {mode:<17} {reason}")
    return "\n".join(lines)


def save_case_figures(o: Outcome, folder: Path) -> list[Path]:
    """Figs 26-31 (and 32-43) style for one flight: positions, disturbance identification, constraints,
    orientation, thrusts."""
    from qfc.studies.figures import pyplot, save_figure

    plt = pyplot()
    folder.mkdir(parents=True, exist_ok=True)
    r, tr = o.record, o.record.truth
    stem = r.label.replace(" ", "_")
    paths = []
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, ("x", "y", "z"), strict=True)):
        ax.plot(r.t, r.reference[:, i], "k--", lw=1, label="reference")
        ax.plot(tr["t"], tr[name], lw=0.9, label="vehicle")
        ax.axvline(FAILURE_TIME, color="r", lw=0.8)
        ax.set_ylabel(f"{name} (m)")
    axes[0].legend(fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(f"{r.label}: positions (Figs 26/32/38 style)")
    paths.append(save_figure(fig, folder / f"{stem}_positions.png"))
    fig, axes = plt.subplots(2, 3, figsize=(11, 5.5), sharex=True)
    names = ("d_x", "d_y", "d_z", "d_phi", "d_theta", "d_psi")
    for j, (ax, name) in enumerate(zip(axes.ravel(), names, strict=True)):
        ax.plot(tr["t"], tr[name], "k--", lw=1, label="truth")
        ax.plot(r.t, r.disturbance[:, j], lw=0.7, label="identified")
        ax.set_title(name, fontsize=9)
    axes[0, 0].legend(fontsize=7)
    fig.suptitle(f"{r.label}: disturbance identification (64) (Figs 27-28 style)")
    paths.append(save_figure(fig, folder / f"{stem}_disturbances.png"))
    fig, axes = plt.subplots(2, 1, figsize=(9, 5), sharex=True)
    axes[0].plot(r.t, r.margins[:, 0], lw=0.8)
    axes[0].axhline(0.0, color="r", lw=0.8)
    axes[0].set_ylabel("(69) margin (rad/s^2)")
    axes[1].plot(r.t, r.margins[:, 1], lw=0.8, label="roll rate")
    axes[1].plot(r.t, r.margins[:, 2], lw=0.8, label="pitch rate")
    axes[1].axhline(0.0, color="r", lw=0.8)
    axes[1].set_ylabel("(71) margin (rad/s)")
    axes[1].legend(fontsize=8)
    axes[1].set_xlabel("t (s)")
    fig.suptitle(f"{r.label}: constraints (69), (71) (Fig. 29 style)")
    paths.append(save_figure(fig, folder / f"{stem}_constraints.png"))
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    for ax, name in zip(axes[:3], ("phi", "theta", "psi"), strict=True):
        ax.plot(tr["t"], np.rad2deg(tr[name]), lw=0.8)
        ax.set_ylabel(f"{name} (deg)")
    axes[3].plot(r.t, r.yaw_rate, lw=0.8)
    axes[3].set_ylabel("psi' (rad/s)")
    axes[3].set_xlabel("t (s)")
    fig.suptitle(f"{r.label}: orientation (Fig. 30 style)")
    paths.append(save_figure(fig, folder / f"{stem}_orientation.png"))
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    for i, ax in enumerate(axes):
        ax.plot(r.t, r.thrust[:, i], lw=0.6)
        ax.axhline(r.t_max, color="r", lw=0.6)
        ax.set_ylabel(f"T{i + 1} (N)")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle(f"{r.label}: thrust commands (Fig. 31 style)")
    paths.append(save_figure(fig, folder / f"{stem}_thrusts.png"))
    return paths


def run_report_ftc(args) -> int:
    specs = []
    for case in args.cases:
        for realistic in [p == "realistic" for p in args.profiles]:
            seeds = list(range(args.seed0, args.seed0 + (args.seeds if realistic else 1)))
            for rotor in args.rotors:
                for seed in seeds:
                    for name in args.companions or [None]:
                        specs.append(spec_for(case, rotor, seed, realistic, duration=args.duration,
                                              vehicle=args.vehicle, companion_name=name))
                        if case == 2 and not args.skip_no_landing:
                            specs.append(spec_for(case, rotor, seed, realistic, auto_land=False,
                                                  duration=args.duration, vehicle=args.vehicle, companion_name=name))
    flown = fly_specs(specs, max(1, args.jobs), args.single)
    outcomes = [score(r, r.spec.scenario, r.spec.plant_overrides["faults"][0]["rotor"]) for r in flown]
    print()
    print(format_outcomes(outcomes))
    print()
    print(format_events(outcomes))
    if not args.no_plots:
        folder = args.out or Path("runs") / f"ftc-{time.strftime('%Y%m%d-%H%M%S')}"
        paths = []
        for o in outcomes:
            if o.record.spec.seed == args.seed0 and o.rotor in (args.rotors[0],):
                paths += save_case_figures(o, folder)
        print("figures: " + ", ".join(str(p) for p in paths))
    return 0


def add_ftc_parser(sub) -> None:
    q = sub.add_parser("ftc", help="rotor-failure control (Ch. 5): Cases 1-3, every rotor, both profiles",
                       description=(
        "Fly the Ch. 5 cases (ftc_case1..3: helix (73), disturbances (74)/(75), a rotor fails completely at 50 s; "
        "the disturbances mirrored onto rotors 2-4) on the ideal and the realistic profile and print per flight: "
        "outcome (tracked / landed / lost), failure -> FTC engaged, position RMS after the failure, peak and "
        "steady |psi'|, thrust minima and maxima, constraint margins (69), (71), touchdown speed and tilt, and "
        "every supervisor transition. Case 2 also flies without the automatic landing. PNGs in the style of "
        "Figs 26-43 for the first rotor and seed."))
    q.add_argument("--cases", type=int, nargs="+", default=[1, 2, 3], choices=(1, 2, 3))
    q.add_argument("--rotors", type=int, nargs="+", default=[1, 2, 3, 4], choices=(1, 2, 3, 4))
    q.add_argument("--profiles", nargs="+", default=["ideal", "realistic"], choices=("ideal", "realistic"))
    q.add_argument("--seeds", type=int, default=5, help="seeds on the realistic profile (default 5; ideal: 1)")
    q.add_argument("--seed0", type=int, default=1)
    q.add_argument("--jobs", type=int, default=1, help="flights in parallel (default 1)")
    q.add_argument("--duration", type=float, help="flight length in s (default: the scenario's 100)")
    q.add_argument("--vehicle", help="vehicle file for plant and companion (default: the scenario's qball2; "
                                     "qball2_t8, qball2_t15: T_max 8 or 15 N)")
    q.add_argument("--skip-no-landing", action="store_true", help="leave out Case 2 without automatic landing")
    q.add_argument("--companions", nargs="+", metavar="CONFIG",
                   help="companion configs to fly each case with (configs/companion/NAME.toml or a path; default: "
                        "the scenarios' default), e.g. default sequential")
    q.add_argument("--out", type=Path, help="folder for the PNG figures (default runs/ftc-<time>)")
    q.add_argument("--no-plots", action="store_true", help="print the tables only")
    q.add_argument("--single", action="store_true", help="fly each flight in-process on its own (qfc.sim.simulate) "
                   "instead of on the batch engine (the seeds of a case as one batch flight)")


