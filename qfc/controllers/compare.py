"""Comparative study of the tracking controllers (thesis 2.3.4, its [44]): ``qfc report compare``.

Flies one scenario (default: helix (47), realistic profile, lab-fan gusts) with each controller of a comparison
file (configs/compare/helix47.toml: per controller, a companion config and overrides; [compare.overrides] is
merged into every controller that flies the scenario's companion) over n seeded trials with the in-process
simulator (qfc.sim), and prints per controller:

- min / mean / max after t_o of the trial-averaged RMS index (21) for x, y, z, the position norm and psi:
  the index functions F_i(t) of the n_t trials are averaged sample-wise first, F_bar(t) = (1/n_t) sum F_i(t),
  then min / mean / max over t >= t_o (20) (Tables 5, 6);
- the peak |roll| and |pitch| after t_o (largest over trials);
- the control effort: the RMS over t >= t_o of the per-rotor thrust commands' deviation from hover,
  sqrt(mean_t (1/4) sum_i (T_i - m g / 4)^2), and the RMS of their step-to-step change (thrust chattering),
  both in N and averaged over trials; the share of ticks on which the allocation saturated.

It saves PNG plots (trial-averaged position vs reference, roll/pitch, one trial's thrusts, the RMS index).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from qfc.config import CONFIG_DIR, ConfigError, Section, load_toml, merge, resolve
from qfc.figures import pyplot, save_figure
from qfc.metrics import AXES, rms_index, tracking_errors

DEFAULT_SPEC = "helix47"


@dataclass
class ControllerEntry:
    name: str
    companion: str | None  # None: the scenario's
    overrides: dict[str, Any]
    label: str = ""


@dataclass
class CompareSpec:
    scenario: str
    trials: int
    t0: float
    window: float
    controllers: list[ControllerEntry]
    source: str = ""


def load_spec(name: str | Path = DEFAULT_SPEC) -> CompareSpec:
    path = resolve(name, "compare")
    raw = load_toml(path)
    root = Section(raw, str(path))
    root.check_known({"compare", "controllers"})
    c = root.sub("compare")
    c.check_known({"scenario", "companion", "trials", "t0", "window", "overrides"})
    default_companion = c.string("companion", None) if "companion" in c.table else None
    shared = c.sub("overrides").table  # merged into every entry that flies the scenario's companion
    ctl = root.sub("controllers")
    if not ctl.table:
        raise ctl._fail("controllers", "needs at least one [controllers.NAME] table")
    entries = []
    for key in ctl.table:
        e = ctl.sub(key)
        overrides = {k: v for k, v in e.table.items() if k not in ("companion", "label")}
        companion = e.string("companion", None) if "companion" in e.table else None
        if companion is None:
            overrides = merge(shared, overrides)
            companion = default_companion
        entries.append(ControllerEntry(key, companion, overrides, e.string("label", key)))
    return CompareSpec(c.string("scenario", "helix47_gusts"), c.integer("trials", 5, lo=1),
                       c.number("t0", 5.0, lo=0.0), c.number("window", 2.0, lo=0.0, lo_open=True), entries,
                       str(path))


@dataclass
class Trial:
    t: np.ndarray
    index: dict[str, np.ndarray]  # RMS index (21) per axis
    position: np.ndarray  # (n, 3)
    reference: np.ndarray  # (n, 4): x_d, y_d, z_d, psi_d
    psi: np.ndarray
    tilt: np.ndarray  # (n, 2) roll, pitch (rad)
    thrust: np.ndarray  # (n, 4) commands (N)
    saturated: int
    nonfinite: int


def fly_trial(args: tuple) -> Trial:
    from qfc.sim import simulate

    scenario, entry, seed, duration, window = args
    truth, stack = simulate(scenario, entry.overrides, duration=duration, seed=seed, companion=entry.companion)
    t = truth["t"]
    errors = tracking_errors(truth, stack.trajectory)
    index = {axis: rms_index(t, errors[axis], window) for axis in AXES}
    ref = np.array([np.concatenate([r[0], [r[3]]]) for r in (stack.trajectory.point(ti) for ti in t)])
    return Trial(t, index, np.column_stack([truth["x"], truth["y"], truth["z"]]), ref, truth["psi"],
                 np.column_stack([truth["phi"], truth["theta"]]),
                 np.column_stack([truth[f"T_cmd{i}"] for i in range(1, 5)]), stack.saturated_ticks,
                 stack.nonfinite_outputs)


@dataclass
class ControllerResult:
    entry: ControllerEntry
    trials: list[Trial]
    table: dict[str, dict[str, float]] = field(default_factory=dict)
    peak_roll_deg: float = 0.0
    peak_pitch_deg: float = 0.0
    effort: float = 0.0
    chatter: float = 0.0
    saturated_pct: float = 0.0


def summarize(entry: ControllerEntry, trials: list[Trial], t0: float, hover_thrust: float) -> ControllerResult:
    t = trials[0].t
    m = t >= t0
    res = ControllerResult(entry, trials)
    for axis in AXES:
        mean_index = np.mean([tr.index[axis] for tr in trials], axis=0)[m]  # (20)
        res.table[axis] = {"min": float(np.min(mean_index)), "mean": float(np.mean(mean_index)),
                           "max": float(np.max(mean_index))}
    tilt = np.max([np.nanmax(np.abs(tr.tilt[m]), axis=0) for tr in trials], axis=0)
    res.peak_roll_deg, res.peak_pitch_deg = (float(v) for v in np.rad2deg(tilt))
    res.effort = float(np.mean([np.sqrt(np.mean((tr.thrust[m] - hover_thrust) ** 2)) for tr in trials]))
    res.chatter = float(np.mean([np.sqrt(np.mean(np.diff(tr.thrust[m], axis=0) ** 2)) for tr in trials]))
    res.saturated_pct = float(100.0 * np.mean([tr.saturated / len(t) for tr in trials]))
    return res


def run_campaign(spec: CompareSpec, trials: int | None = None, duration: float | None = None, jobs: int = 1,
                 seed0: int = 1, only: list[str] | None = None) -> list[ControllerResult]:
    from sitl.plant import load_vehicle

    n = trials or spec.trials
    entries = [e for e in spec.controllers if not only or e.name in only]
    if only and len(entries) != len(only):
        known = ", ".join(e.name for e in spec.controllers)
        raise ConfigError(f"{spec.source}: unknown controller in --only {only} (known: {known})")
    window = spec.window
    work = [(spec.scenario, e, seed0 + k, duration, window) for e in entries for k in range(n)]
    if jobs > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(jobs) as pool:
            flown = pool.map(fly_trial, work)
    else:
        flown = [fly_trial(w) for w in work]
    hover = load_vehicle("qball2").hover_thrust
    return [summarize(e, flown[i * n:(i + 1) * n], spec.t0, float(np.mean(hover))) for i, e in enumerate(entries)]


def format_tables(results: list[ControllerResult], spec: CompareSpec, n_trials: int) -> str:
    lines = [f"Comparative study: {spec.scenario}, {n_trials} trial(s) per controller, RMS index (21) with "
             f"DeltaT = {spec.window:g} s averaged over trials (20), from t_o = {spec.t0:g} s"]
    for r in results:
        lines.append("")
        lines.append(f"[{r.entry.name}] {r.entry.label}")
        lines.append(f"{'axis':<6}{'min(e_RMS)':>12}{'e_RMS-Mean':>12}{'max(e_RMS)':>12}")
        for axis in AXES:
            row = r.table[axis]
            unit = "rad" if axis == "psi" else "m"
            lines.append(f"{axis:<6}{row['min']:>12.5f}{row['mean']:>12.5f}{row['max']:>12.5f}  {unit}")
    lines.append("")
    lines.append("Summary (mean of the averaged index after t_o; x, y, z, xi in m, psi in rad; peaks in deg; "
                 "effort/chatter in N)")
    header = (f"{'controller':<12}{'x':>9}{'y':>9}{'z':>9}{'xi':>9}{'psi':>9}{'max xi':>9}{'roll':>7}"
              f"{'pitch':>7}{'effort':>8}{'chatter':>9}{'sat %':>7}")
    lines.append(header)
    for r in results:
        tb = r.table
        lines.append(f"{r.entry.name:<12}{tb['x']['mean']:>9.4f}{tb['y']['mean']:>9.4f}{tb['z']['mean']:>9.4f}"
                     f"{tb['xi']['mean']:>9.4f}{tb['psi']['mean']:>9.4f}{tb['xi']['max']:>9.4f}"
                     f"{r.peak_roll_deg:>7.2f}{r.peak_pitch_deg:>7.2f}{r.effort:>8.3f}{r.chatter:>9.4f}"
                     f"{r.saturated_pct:>7.2f}")
    finite = [r for r in results if np.isfinite(r.table["xi"]["mean"])]
    if finite:
        best = min(finite, key=lambda r: r.table["xi"]["mean"])
        lines.append(f"best (smallest mean position-norm index): {best.entry.name}")
    return "\n".join(lines)


def save_plots(results: list[ControllerResult], out: Path) -> list[Path]:
    plt = pyplot()

    out.mkdir(parents=True, exist_ok=True)
    files = []
    t = results[0].trials[0].t
    ref = results[0].trials[0].reference

    fig, axes = plt.subplots(4, 1, figsize=(10, 10), sharex=True)
    for i, label in enumerate(("x (m)", "y (m)", "z (m)", "psi (rad)")):
        axes[i].plot(t, ref[:, i], "k--", lw=1.2, label="reference")
        for r in results:
            sig = np.mean([tr.position[:, i] if i < 3 else tr.psi for tr in r.trials], axis=0)
            axes[i].plot(t, sig, lw=0.9, label=r.entry.name)
        axes[i].set_ylabel(label)
    axes[0].legend(ncol=4, fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("Position and yaw vs reference (mean over trials)")
    files.append(save_figure(fig, out / "position.png"))

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for i, label in enumerate(("roll phi (deg)", "pitch theta (deg)")):
        for r in results:
            axes[i].plot(t, np.rad2deg(np.mean([tr.tilt[:, i] for tr in r.trials], axis=0)), lw=0.8,
                         label=r.entry.name)
        axes[i].set_ylabel(label)
    axes[0].legend(ncol=4, fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("Roll and pitch (mean over trials)")
    files.append(save_figure(fig, out / "angles.png"))

    fig, axes = plt.subplots(len(results), 1, figsize=(10, 2.2 * len(results)), sharex=True, squeeze=False)
    for ax, r in zip(axes[:, 0], results, strict=True):
        for i in range(4):
            ax.plot(t, r.trials[0].thrust[:, i], lw=0.6, label=f"T{i + 1}")
        ax.set_ylabel(f"{r.entry.name} (N)")
    axes[0, 0].legend(ncol=4, fontsize=8)
    axes[-1, 0].set_xlabel("t (s)")
    fig.suptitle("Thrust commands (first trial)")
    files.append(save_figure(fig, out / "thrusts.png"))

    fig, axes = plt.subplots(2, 1, figsize=(10, 6), sharex=True)
    for i, (axis, label) in enumerate((("xi", "||e_xi|| RMS index (m)"), ("psi", "e_psi RMS index (rad)"))):
        for r in results:
            axes[i].semilogy(t, np.mean([tr.index[axis] for tr in r.trials], axis=0), lw=0.9, label=r.entry.name)
        axes[i].set_ylabel(label)
    axes[0].legend(ncol=4, fontsize=8)
    axes[-1].set_xlabel("t (s)")
    fig.suptitle("RMS index (21), averaged over trials (20)")
    files.append(save_figure(fig, out / "rms_index.png"))
    return files


def add_compare_parser(rsub) -> None:
    """`qfc report compare`: the CLI's arguments (qfc/cli.py calls this)."""
    q = rsub.add_parser("compare", help="comparative study of the tracking controllers (Tables 5, 6)",
                        description=(
        "Fly the comparison file's scenario (default configs/compare/helix47.toml: helix (47), realistic "
        "profile, wind gusts) with each controller (PID, STA, CTC, STSMC, NTSMC, AEM) for n seeded trials and "
        "print min / mean / max of the RMS index (21) for x, y, z, ||xi|| and psi averaged over trials (20), "
        "the peak roll/pitch and the control effort; save PNG plots."))
    q.add_argument("--spec", default=DEFAULT_SPEC, help=f"comparison file in {CONFIG_DIR / 'compare'} or a path "
                   f"(default {DEFAULT_SPEC})")
    q.add_argument("--trials", type=int, help="seeded trials per controller (default: the file's)")
    q.add_argument("--seed0", type=int, default=1, help="first seed (default 1)")
    q.add_argument("--duration", type=float, help="flight length in s (default: the scenario's)")
    q.add_argument("--scenario", help="override the file's scenario (e.g. helix47_ideal)")
    q.add_argument("--only", nargs="+", metavar="NAME", help="fly only these controllers")
    q.add_argument("--jobs", type=int, default=1, help="flights in parallel (default 1)")
    q.add_argument("--out", type=Path, help="folder for the PNG plots (default runs/compare-<time>)")
    q.add_argument("--no-plots", action="store_true", help="print the tables only")


def run_compare(args) -> int:
    spec = load_spec(args.spec)
    if args.scenario:
        spec.scenario = args.scenario
    if args.trials is not None and args.trials < 1:
        raise ConfigError("--trials must be >= 1")
    n = args.trials or spec.trials
    results = run_campaign(spec, n, args.duration, max(1, args.jobs), args.seed0, args.only)
    print(format_tables(results, spec, n))
    if not args.no_plots:
        out = args.out or Path("runs") / f"compare-{time.strftime('%Y%m%d-%H%M%S')}"
        files = save_plots(results, out)
        print("plots: " + ", ".join(str(f) for f in files))
    return 0
