"""``qfc report fac``: fault accommodation (Ch. 4) against the baseline.

- Table 8 (``fac_table8``: helix (47), gusts, LOE 20 % on rotor 1 from 15 s and on rotor 3 from 45 s): the
  baseline (configs/companion/baseline.toml), the thesis's FAC (configs/companion/fac.toml: (52) with f_hat
  of (45), the baseline's gains) and the product (configs/companion/default.toml) on the same seeds. The mean
  of the RMS index (21) (DeltaT = 2 s, from t_o = 5 s; index functions averaged over seeds first, (20)) of
  e_x, e_y, e_z and e_psi, and each one's ratio to the baseline's, next to the thesis's hardware ratios.
- ``--sweep`` (``fac_sweep``: the same helix, one rotor's LOE from 30 s): for each rotor and size, the peak
  position error ||e_xi|| after the onset (worst seed) and the peak roll/pitch of the baseline and of the
  product, how many flights were lost (tipped past 60 deg) and the product's reaction (onset to the first
  accommodation, worst seed).
- ``--vehicles 1-5`` (issue 11): every flight on each drawn vehicle (sitl/vehicle.py, docs/realism.md; the same
  seeds on every vehicle), on the plant ``--profile`` if given (else the scenario's, where a draw gets the default
  ``[vehicle_spread]``); Table 8 then per vehicle and over all of them.
The flights fly on the batch engine (qfc.studies.flights.fly_many_batched: the seeds of one case as one batch
flight), or one by one in-process with ``--single`` (the same flights to the last bits of the vectorized
kernels: docs/tuning/sweep.md).
PNG figures in the style of Figs 21-25 (positions, yaw, identification of gamma_1 and gamma_3, thrusts).
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np

from qfc.metrics import rms_index
from qfc.studies.compare import plant_overrides
from qfc.studies.flights import FlightRecord, FlightSpec, fly_specs, lost

TABLE8_COMPANIONS = ("baseline", "fac", "default")
THESIS_TABLE8 = {"FAC": (0.0683, 0.0750, 0.0754, 0.7092), "CTC": (0.1158, 0.1323, 0.1695, 1.3391)}
THESIS_RATIOS = tuple(f / c for f, c in zip(THESIS_TABLE8["FAC"], THESIS_TABLE8["CTC"], strict=True))
AXES = ("x", "y", "z", "psi")
SWEEP_LOE = (0.1, 0.2, 0.3, 0.4, 0.5)
SWEEP_COMPANIONS = ("baseline", "default")
SWEEP_BAR_M = 0.3  # issue 9: peak ||e_xi|| after the onset, every flight


def mean_index(records: list[FlightRecord], axis: str, t0: float = 5.0, window: float = 2.0) -> float:
    """Mean over t >= t0 of the RMS index (21) averaged over the flights sample by sample (20)."""
    n = min(len(r.truth["t"]) for r in records)
    t = records[0].truth["t"][:n]
    curve = np.mean([rms_index(t, r.errors[axis][:n], window) for r in records], axis=0)
    return float(curve[t >= t0].mean())


def table8(seeds: list[int], jobs: int, companions: tuple[str, ...] = TABLE8_COMPANIONS,
           duration: float | None = None, single: bool = False, draw: int | None = None,
           profile: str | None = None) -> dict[str, list[FlightRecord]]:
    plant = plant_overrides("fac_table8", profile, draw)
    specs = [FlightSpec("fac_table8", s, companion=c, duration=duration, plant_overrides=plant, label=c)
             for c in companions for s in seeds]
    flown = fly_specs(specs, jobs, single)
    return {c: [r for r in flown if r.spec.companion == c] for c in companions}


def format_table8(results: dict[str, list[FlightRecord]], title: str = "Table 8: fac_table8") -> str:
    """Mean RMS index per companion over all flights, and the ratios to the baseline over the flights where no
    companion lost the vehicle (a lost flight's RMS says only that it was lost)."""
    seeds = [r.spec.seed for r in results["baseline"]]
    kept = [i for i in range(len(seeds)) if not any(lost(recs[i], 5.0) for recs in results.values())]
    paired = {c: [recs[i] for i in kept] for c, recs in results.items()}
    base = {a: mean_index(paired["baseline"], a) for a in AXES} if kept else None
    lines = [f"{title}, {len(seeds)} flights (seeds {', '.join(map(str, seeds))}), mean RMS index (21) from 5 s "
             f"(m; psi rad), averaged over flights (20); ratios over the {len(kept)} flights no companion lost "
             f"({', '.join(str(seeds[i]) for i in kept) or 'none'})",
             f"{'companion':<12}" + "".join(f"{a:>10}" for a in AXES) + "".join(f"{a + '/base':>10}" for a in AXES)
             + f"{'lost':>6}"]
    for c, recs in results.items():
        vals = [mean_index(recs, a) for a in AXES]
        ratios = [mean_index(paired[c], a) / base[a] for a in AXES] if base else [float("nan")] * len(AXES)
        n_lost = sum(lost(r, 5.0) for r in recs)
        lines.append(f"{label(c):<12}" + "".join(f"{v:>10.4f}" for v in vals) + "".join(f"{q:>10.2f}" for q in ratios)
                     + f"{n_lost:>6}")
    lines.append("per seed (mean RMS index of ||e_xi||, m; * lost):")
    for c, recs in results.items():
        lines.append(f"  {label(c):<10}" + "".join(f"{mean_index([r], 'xi'):>9.4f}{'*' if lost(r, 5.0) else ' '}"
                                            for r in recs))
    lines.append(f"{'thesis FAC':<12}" + "".join(f"{v:>10.4f}" for v in THESIS_TABLE8["FAC"])
                 + "".join(f"{q:>10.2f}" for q in THESIS_RATIOS) + "   (hardware)")
    lines.append(f"{'thesis CTC':<12}" + "".join(f"{v:>10.4f}" for v in THESIS_TABLE8["CTC"]))
    return "\n".join(lines)


def sweep(seeds: list[int], jobs: int, rotors: tuple[int, ...] = (1, 2, 3, 4), sizes: tuple[float, ...] = SWEEP_LOE,
          companions: tuple[str, ...] = SWEEP_COMPANIONS, onset: float = 30.0,
          duration: float | None = None, single: bool = False, draw: int | None = None,
          profile: str | None = None) -> dict[tuple[str, int, float], list[FlightRecord]]:
    base = plant_overrides("fac_sweep", profile, draw)
    specs = []
    for c in companions:
        for r in rotors:
            for g in sizes:
                for s in seeds:
                    plant = {**base, "faults": [{"rotor": r, "loe": g, "at": onset}]}
                    specs.append(FlightSpec("fac_sweep", s, companion=c, duration=duration, label=f"{c} r{r} {g:g}",
                                            plant_overrides=plant))
    flown = fly_specs(specs, jobs, single)
    out: dict[tuple[str, int, float], list[FlightRecord]] = {}
    for spec, rec in zip(specs, flown, strict=True):
        fault = spec.plant_overrides["faults"][0]
        out.setdefault((spec.companion or "", fault["rotor"], fault["loe"]), []).append(rec)
    return out


def peak_after(records: list[FlightRecord], onset: float) -> tuple[float, float, int]:
    """Worst seed's peak ||e_xi|| (m) and peak roll/pitch (deg) after ``onset``, and the flights lost."""
    peaks, tilts = [], []
    for r in records:
        m = r.truth["t"] >= onset
        peaks.append(float(r.errors["xi"][m].max()))
        tilts.append(float(np.rad2deg(np.max(np.abs(np.column_stack([r.truth["phi"][m], r.truth["theta"][m]]))))))
    return max(peaks), max(tilts), sum(lost(r, onset) for r in records)


def reaction(records: list[FlightRecord], onset: float) -> float:
    """Worst seed's delay from ``onset`` to the first accommodated gamma (s; inf: never accommodated)."""
    delays = []
    for r in records:
        acted = np.flatnonzero((r.t >= onset) & (r.loe.max(axis=1) > 0))
        delays.append(float(r.t[acted[0]] - onset) if acted.size else np.inf)
    return max(delays)


def format_sweep(results: dict[tuple[str, int, float], list[FlightRecord]], onset: float = 30.0,
                 bar: float = SWEEP_BAR_M) -> str:
    companions = sorted({k[0] for k in results}, key=lambda c: SWEEP_COMPANIONS.index(c)
                        if c in SWEEP_COMPANIONS else 9)
    n = len(next(iter(results.values())))
    lines = [f"Severity sweep: fac_sweep, one rotor's LOE from {onset:g} s, {n} seeds each; peak ||e_xi|| after the "
             "onset (worst seed, m; * above the bar), peak roll/pitch (deg), flights lost (tipped past 60 deg); "
             "react: onset to the first accommodation (worst seed, s)",
             f"{'rotor':>5}{'LOE':>6}" + "".join(f"{label(c) + ' peak':>{_width(c)}}{'tilt':>7}{'lost':>6}"
                                                 for c in companions)
             + f"{'react':>8}  per seed ({label(companions[-1])})"]
    worst = {c: 0.0 for c in companions}
    over = {c: 0 for c in companions}
    for rotor, size in sorted({(k[1], k[2]) for k in results}):
        row = f"{rotor:>5}{size:>6.0%}"
        for c in companions:
            peak, tilt, n_lost = peak_after(results[(c, rotor, size)], onset)
            worst[c] = max(worst[c], peak if not n_lost else np.inf)
            over[c] += bool(n_lost) or peak > bar
            row += f"{peak:>{_width(c) - 1}.3f}{'*' if peak > bar else ' '}{tilt:>7.1f}{n_lost:>6}"
        last = results[(companions[-1], rotor, size)]
        row += f"{reaction(last, onset):>8.3f}  " + " ".join(f"{peak_after([r], onset)[0]:.3f}" for r in last)
        lines.append(row)
    lines.append("worst peak (inf: a flight lost): " + ", ".join(f"{label(c)} {w:.3f} m" for c, w in worst.items()))
    lines.append(f"cases above {bar:g} m or with a flight lost: "
                 + ", ".join(f"{label(c)} {k} of {len(results) // len(companions)}" for c, k in over.items()))
    return "\n".join(lines)


def label(companion: str) -> str:
    """A companion's name in tables: the config's name, or a config file's stem."""
    return Path(companion).stem if companion.endswith(".toml") else companion


def _width(companion: str) -> int:
    return max(16, len(label(companion)) + 6)


def save_table8_figures(results: dict[str, list[FlightRecord]], folder: Path) -> list[Path]:
    from qfc.studies.figures import pyplot, save_figure

    plt = pyplot()
    folder.mkdir(parents=True, exist_ok=True)
    first = {c: recs[0] for c, recs in results.items()}
    ref = first["baseline"]
    paths = []
    fig, axes = plt.subplots(3, 1, figsize=(9, 7), sharex=True)
    for i, (ax, name) in enumerate(zip(axes, ("x", "y", "z"), strict=True)):
        ax.plot(ref.t, ref.reference[:, i], "k--", lw=1, label="reference")
        for c, r in first.items():
            ax.plot(r.truth["t"], r.truth[name], lw=0.9, label=c)
        ax.set_ylabel(f"{name} (m)")
        ax.axvspan(15, 45, color="0.93")
        ax.axvspan(45, ref.t[-1], color="0.85")
    axes[0].legend(loc="upper left", fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("Fig. 21 style: positions (light: f1 active, dark: f1 and f3)")
    paths.append(save_figure(fig, folder / "fig21_positions.png"))
    fig, ax = plt.subplots(figsize=(9, 3.5))
    for c, r in first.items():
        ax.plot(r.truth["t"], np.rad2deg(r.truth["psi"]), lw=0.9, label=c)
    ax.set_ylabel("psi (deg)")
    ax.set_xlabel("t (s)")
    ax.legend(fontsize=8)
    fig.suptitle("Fig. 22 style: yaw")
    paths.append(save_figure(fig, folder / "fig22_yaw.png"))
    for rotor, name in ((1, "fig23_identification_rotor1.png"), (3, "fig24_identification_rotor3.png")):
        fig, ax = plt.subplots(figsize=(9, 3.5))
        ax.plot(ref.truth["t"], ref.truth[f"gamma{rotor}"], "k--", lw=1, label="gamma (truth)")
        for c, r in first.items():
            if c == "baseline":
                continue
            ax.plot(r.t, r.identified[:, rotor - 1], lw=0.8, label=f"{c}: gamma_hat (45)")
            ax.plot(r.t, r.loe[:, rotor - 1], lw=0.8, label=f"{c}: accommodated")
        ax.set_ylabel(f"gamma_{rotor}")
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=8)
        fig.suptitle(f"Fig. {23 if rotor == 1 else 24} style: identification of rotor {rotor}'s LOE")
        paths.append(save_figure(fig, folder / name))
    fig, axes = plt.subplots(4, 1, figsize=(9, 8), sharex=True)
    for i, ax in enumerate(axes):
        for c, r in first.items():
            ax.plot(r.t, r.thrust[:, i], lw=0.6, label=c)
        ax.set_ylabel(f"T{i + 1} (N)")
    axes[0].legend(fontsize=8, loc="upper left")
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("Fig. 25 style: thrust commands")
    paths.append(save_figure(fig, folder / "fig25_thrusts.png"))
    return paths


def run_report_fac(args) -> int:
    seeds = list(range(args.seed0, args.seed0 + args.seeds))
    jobs = max(1, args.jobs)
    draws: list[int | None] = list(args.vehicles) if args.vehicles else [None]
    # The baseline always flies: the ratios and the sweep's comparison are against it.
    chosen = tuple(dict.fromkeys(c for c in args.companions or () if c != "baseline"))
    table_companions = ("baseline", *chosen) if chosen else TABLE8_COMPANIONS
    sweep_companions = ("baseline", *chosen) if chosen else SWEEP_COMPANIONS
    if not args.sweep_only:
        per_vehicle = {}
        for draw in draws:
            results = table8(seeds, jobs, table_companions, duration=args.duration, single=args.single, draw=draw,
                             profile=args.profile)
            per_vehicle[draw] = results
            print()
            print(format_table8(results, _title("Table 8: fac_table8", draw, args.profile)))
            print(events_text({c: recs[0] for c, recs in results.items()}))
        if len(draws) > 1:
            pooled = {c: [r for res in per_vehicle.values() for r in res[c]] for c in table_companions}
            print()
            print(format_table8(pooled, _title(f"Table 8 over vehicles {_draw_list(draws)}", None, args.profile)))
        if not args.no_plots:
            folder = args.out or Path("runs") / f"fac-{time.strftime('%Y%m%d-%H%M%S')}"
            print("figures: " + ", ".join(str(p) for p in save_table8_figures(per_vehicle[draws[0]], folder)))
    if args.sweep or args.sweep_only:
        rotors = tuple(args.rotors)
        sizes = tuple(args.loe) if args.loe else SWEEP_LOE
        for draw in draws:
            res = sweep(seeds, jobs, rotors, sizes, sweep_companions, single=args.single, draw=draw,
                        profile=args.profile)
            print()
            if draw is not None or args.profile:
                print(_title("vehicle", draw, args.profile))
            print(format_sweep(res))
    return 0


def _title(head: str, draw: int | None, profile: str | None) -> str:
    parts = [head] + ([f"drawn vehicle {draw}"] if draw is not None else []) + ([f"profile {profile}"] if profile
                                                                              else [])
    return ", ".join(parts)


def _draw_list(draws: list[int | None]) -> str:
    return ", ".join(str(d) for d in draws)


def events_text(first: dict[str, FlightRecord]) -> str:
    lines = ["Supervisor transitions (first seed):"]
    for c, r in first.items():
        if not r.events:
            lines.append(f"  {label(c)}: none" + (" (no supervisor)" if c == "baseline" else ""))
        for t, _, mode, reason in r.events:
            lines.append(f"  {label(c)}: t={t:7.3f} s  {mode:<17} {reason}")
    return "\n".join(lines)


def add_fac_parser(sub) -> None:
    q = sub.add_parser("fac", help="fault accommodation (Ch. 4): Table 8 and the severity sweep", description=(
        "Fly the Table 8 scenario (fac_table8) with the baseline, the thesis's FAC and the default (fault-"
        "tolerant) companion on the same seeds and print the mean RMS index (21) of x, y, z, psi and its ratio to "
        "the baseline's; with --sweep also a single-rotor LOE of 10-50 %% on every rotor (fac_sweep), peak "
        "position error per case for the baseline and the default companion. Saves Figs 21-25 style PNGs."))
    q.add_argument("--seeds", type=int, default=5, help="seeded flights per case (default 5)")
    q.add_argument("--seed0", type=int, default=1, help="first seed (default 1)")
    q.add_argument("--jobs", type=int, default=1, help="flights in parallel (default 1)")
    q.add_argument("--duration", type=float, help="Table 8 flight length in s (default: the scenario's 60)")
    q.add_argument("--sweep", action="store_true", help="also the severity sweep")
    q.add_argument("--sweep-only", action="store_true", help="only the severity sweep")
    q.add_argument("--rotors", type=int, nargs="+", default=[1, 2, 3, 4], choices=(1, 2, 3, 4),
                   help="rotors of the sweep (default all)")
    q.add_argument("--loe", type=float, nargs="+", help="LOE sizes of the sweep (default 0.1 0.2 0.3 0.4 0.5)")
    q.add_argument("--out", type=Path, help="folder for the PNG figures (default runs/fac-<time>)")
    q.add_argument("--no-plots", action="store_true", help="print the tables only")
    q.add_argument("--single", action="store_true",
                   help="fly each flight in-process on its own (qfc.sim.simulate) instead of on the batch engine")
    q.add_argument("--vehicles", type=_draws,
                   help="drawn vehicles to fly every case on, e.g. 1-5 or 1,3 (docs/realism.md; default: the "
                        "scenario's vehicle)")
    q.add_argument("--profile", help="plant profile instead of the scenario's (configs/sitl/NAME.toml, e.g. lab)")
    q.add_argument("--companions", nargs="+", metavar="CONFIG",
                   help="companion configs to fly beside the baseline (configs/companion/NAME.toml or a path; "
                        "default: fac default for Table 8, default for the sweep), e.g. default sequential")


def _draws(text: str) -> list[int]:
    from qfc.studies.compare import parse_draws

    return parse_draws(text)
