"""Comparative study of the tracking controllers (thesis 2.3.4, its [44]): ``qfc report compare``.

Flies one scenario (default: helix (47), realistic profile, lab-fan gusts) with each controller of a comparison
file (configs/compare/helix47.toml: per controller, a companion config and overrides; [compare.overrides] is
merged into every controller that flies the scenario's companion) over n seeded trials, the n trials of a
controller on one vehicle as one batch flight (qfc.studies.batch: trial i is the in-process flight of seed i,
qfc.sim, at a fraction of its cost), and prints per controller:

- min / mean / max after t_o of the trial-averaged RMS index (21) for x, y, z, the position norm and psi:
  the index functions F_i(t) of the n_t trials are averaged sample-wise first, F_bar(t) = (1/n_t) sum F_i(t),
  then min / mean / max over t >= t_o (20) (Tables 5, 6);
- the peak |roll| and |pitch| after t_o (largest over trials);
- the control effort: the RMS over t >= t_o of the per-rotor thrust commands' deviation from hover,
  sqrt(mean_t (1/4) sum_i (T_i - m g / 4)^2), and the RMS of their step-to-step change (thrust chattering),
  both in N and averaged over trials; the share of ticks on which the allocation saturated.

It saves PNG plots (trial-averaged position vs reference, roll/pitch, one trial's thrusts, the RMS index).

Drawn vehicles (docs/realism.md): with ``vehicle_draws`` in the file or ``--vehicles 1-10``, every controller
flies the n seeded trials on each drawn vehicle (the same seeds on every vehicle: the spread is the vehicles'),
on the plant ``profile`` (the file's ``profile`` or ``--profile``, e.g. ``lab``; default: the scenario's, where a
draw gets the default ``[vehicle_spread]``). The table above is then over all flights (the mean over vehicles of
each vehicle's mean), and two more follow: per controller the mean and the spread (min / max over vehicles of
each vehicle's mean index (20)) of x, y, z, psi, the peak roll / pitch, and how many vehicles stayed airborne
(z - floor >= 0.1 m and finite after t_o) and within +-10 deg of roll / pitch; and one row per controller and
vehicle. ``--thesis`` (or ``thesis = true`` in the file) prints the thesis's hardware Table 5 (CTC, 10 trials,
2.3.3) next to each controller's block. A controller table may carry ``plant = {...}``: plant overrides for it
alone (applied after the draw: one effect switched off or changed, configs/compare/thesis_effects.toml).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from qfc.config import CONFIG_DIR, ConfigError, Section, load_toml, merge, resolve
from qfc.metrics import AXES, reference_samples, rms_index, tracking_errors
from qfc.studies.figures import pyplot, save_figure

DEFAULT_SPEC = "helix47"
AIRBORNE_HEIGHT = 0.1  # m above the floor that every sample after t_o must keep for a flight to count as airborne
TILT_BAR_DEG = 10.0  # deg: the issue 11 bar on the peak roll / pitch
# Thesis 2.3.3, Table 5: the CTC (17) on the QBall2 hardware, helix (47) under the lab fan's gusts, n_t = 10
# trials, DeltaT = 2 s, from t_o = 5 s: (min, mean, max) of the trial-averaged RMS index (20)-(21); m, psi in rad.
THESIS_TABLE_5 = {"x": (0.0044, 0.0459, 0.2846), "y": (0.0040, 0.0596, 0.2008), "z": (0.0028, 0.0107, 0.0309),
                  "xi": (0.0283, 0.0843, 0.3156), "psi": (0.0238, 0.2053, 0.6044)}


@dataclass
class ControllerEntry:
    """One controller of a comparison: a companion config with overrides (and plant overrides for it alone)."""

    name: str
    companion: str | None  # None: the scenario's
    overrides: dict[str, Any]
    label: str = ""
    plant: dict[str, Any] = field(default_factory=dict)  # plant overrides for this entry, after the draw


@dataclass
class CompareSpec:
    """A comparison file (configs/compare/NAME.toml)."""

    scenario: str
    trials: int
    t0: float
    window: float
    controllers: list[ControllerEntry]
    source: str = ""
    profile: str | None = None  # plant profile instead of the scenario's (configs/sitl/NAME.toml)
    vehicle_draws: list[int] = field(default_factory=list)  # empty: the profile's / scenario's vehicle
    thesis: bool = False  # print Table 5 next to every controller's block


def parse_draws(text: str) -> list[int]:
    """``--vehicles``: ``1-10``, ``1,3,5`` or ``1-3,7`` -> the drawn vehicles' numbers (each >= 0, no repeats)."""
    draws: list[int] = []
    for part in text.split(","):
        part = part.strip()
        lo, sep, hi = part.partition("-")
        try:
            a, b = (int(lo), int(hi)) if sep else (int(part), int(part))
        except ValueError:
            raise ConfigError(f"--vehicles: {text!r} is not a list of draws like 1-10 or 1,3,5") from None
        if a < 0 or b < a:
            raise ConfigError(f"--vehicles: {part!r} is not a range of draws >= 0 (like 1-10)")
        draws.extend(range(a, b + 1))
    if len(set(draws)) != len(draws):
        raise ConfigError(f"--vehicles: {text!r} names a draw twice")
    return draws


def load_spec(name: str | Path = DEFAULT_SPEC) -> CompareSpec:
    """Read a comparison file; ``name`` is a file in configs/compare/ or a path."""
    path = resolve(name, "compare")
    raw = load_toml(path)
    root = Section(raw, str(path))
    root.check_known({"compare", "controllers"})
    c = root.sub("compare")
    c.check_known({"scenario", "companion", "trials", "t0", "window", "overrides", "profile", "vehicle_draws",
                   "thesis"})
    default_companion = c.string("companion", None) if "companion" in c.table else None
    shared = c.sub("overrides").table  # merged into every entry that flies the scenario's companion
    draws = c.table.get("vehicle_draws", [])
    if not isinstance(draws, list) or any(isinstance(d, bool) or not isinstance(d, int) or d < 0 for d in draws) \
            or len(set(draws)) != len(draws):
        raise c._fail("vehicle_draws", f"must be a list of distinct integers >= 0, got {draws!r}")
    ctl = root.sub("controllers")
    if not ctl.table:
        raise ctl._fail("controllers", "needs at least one [controllers.NAME] table")
    entries = []
    for key in ctl.table:
        e = ctl.sub(key)
        overrides = {k: v for k, v in e.table.items() if k not in ("companion", "label", "plant")}
        companion = e.string("companion", None) if "companion" in e.table else None
        if companion is None:
            overrides = merge(shared, overrides)
            companion = default_companion
        entries.append(ControllerEntry(key, companion, overrides, e.string("label", key), e.sub("plant").table))
    return CompareSpec(c.string("scenario", "helix47_gusts"), c.integer("trials", 5, lo=1),
                       c.number("t0", 5.0, lo=0.0), c.number("window", 2.0, lo=0.0, lo_open=True), entries,
                       str(path), c.string("profile", None) if "profile" in c.table else None, list(draws),
                       c.boolean("thesis", False))


def plant_overrides(scenario: str, profile: str | None, draw: int | None,
                    entry: dict[str, Any] | None = None) -> dict[str, Any]:
    """What :func:`qfc.sim.simulate` gets as plant overrides for one flight: the ``profile``'s tables (with its
    base) under the scenario's own (so that the scenario's gusts, faults and so on still apply), the vehicle
    ``draw``, then the entry's plant overrides (which win, a draw included)."""
    out: dict[str, Any] = {}
    if profile is not None:
        from qfc.scenario import load_scenario
        from sitl.plant import profile_data

        _, data = profile_data(profile)
        out = merge(data, load_scenario(scenario).plant_overrides)
    if draw is not None:
        out = merge(out, {"plant": {"vehicle_draw": int(draw)}})
    return merge(out, entry or {})


@dataclass
class Trial:
    """One seeded flight of one controller (on one drawn vehicle)."""

    t: np.ndarray
    index: dict[str, np.ndarray]  # RMS index (21) per axis
    position: np.ndarray  # (n, 3)
    reference: np.ndarray  # (n, 4): x_d, y_d, z_d, psi_d
    psi: np.ndarray
    tilt: np.ndarray  # (n, 2) roll, pitch (rad)
    thrust: np.ndarray  # (n, 4) commands (N)
    saturated: int
    nonfinite: int
    draw: int | None = None  # the drawn vehicle (None: the profile's / scenario's)
    seed: int = 0
    floor: float = 0.0


def fly_trial(args: tuple) -> Trial:
    """Fly one trial: ``(scenario, entry, seed, duration, window[, profile, draw])`` (a single flight,
    qfc.sim.simulate; :func:`fly_trials` flies them as one batch)."""
    from qfc.sim import simulate

    scenario, entry, seed, duration, window, *rest = args
    profile, draw = rest if rest else (None, None)
    plant = plant_overrides(scenario, profile, draw, entry.plant)
    truth, stack = simulate(scenario, entry.overrides, plant or None, duration=duration, seed=seed,
                            companion=entry.companion)
    return _trial(truth, stack.trajectory, reference_samples(stack.trajectory, truth["t"]), window,
                  stack.saturated_ticks, stack.nonfinite_outputs, draw, seed, _floor(scenario, plant))


def fly_trials(args: tuple) -> list[Trial]:
    """Fly the trials of one controller on one drawn vehicle, one per seed, as one batch flight
    (qfc.studies.batch.fly_batch): ``(scenario, entry, seeds, duration, window, profile, draw)``. Trial i is
    :func:`fly_trial` of seed i (tests/test_compare_batch.py), at the batch's cost per flight."""
    from qfc.studies.batch import fly_batch

    scenario, entry, seeds, duration, window, profile, draw = args
    plant = plant_overrides(scenario, profile, draw, entry.plant)
    flight = fly_batch(scenario, seeds, duration, entry.companion, entry.overrides, plant or None)
    floor = _floor(scenario, plant)
    trajectory = flight.stack.trajectory  # every vehicle flies the same reference
    t = flight.truth["t"][:, 0]
    reference = reference_samples(trajectory, t)
    per_vehicle = len(flight.stacks) > 1  # a lossy link: one one-vehicle stack per vehicle
    trials = []
    for i, seed in enumerate(flight.seeds):
        stack, row = (flight.stacks[i], 0) if per_vehicle else (flight.stack, i)
        trials.append(_trial(flight.vehicle(i), trajectory, reference, window,
                             int(stack.saturated_by_vehicle[row]), int(stack.nonfinite_by_vehicle[row]), draw,
                             seed, floor))
    return trials


def _trial(truth: dict[str, np.ndarray], trajectory: Any, reference: np.ndarray, window: float, saturated: int,
           nonfinite: int, draw: int | None, seed: int, floor: float) -> Trial:
    """One flight's :class:`Trial` from its truth log: the RMS index (21) per axis and the logged series."""
    t = truth["t"]
    errors = tracking_errors(truth, trajectory, reference)
    index = {axis: rms_index(t, errors[axis], window) for axis in AXES}
    return Trial(t, index, np.column_stack([truth["x"], truth["y"], truth["z"]]), reference, truth["psi"],
                 np.column_stack([truth["phi"], truth["theta"]]),
                 np.column_stack([truth[f"T_cmd{i}"] for i in range(1, 5)]), saturated, nonfinite, draw, seed,
                 floor)


def _floor(scenario: str, plant: dict[str, Any]) -> float:
    """The plant's floor height (m) for a flight of ``scenario`` with these plant overrides."""
    from qfc.scenario import load_scenario
    from sitl.plant import plant_config

    scn = load_scenario(scenario)
    return float(plant_config(scn.profile, merge(scn.plant_overrides, plant), scn.source).floor)


@dataclass
class VehicleRow:
    """One controller on one drawn vehicle: its trials averaged as (20)."""

    draw: int | None
    mean: dict[str, float]  # per axis: mean after t_o of the vehicle's trial-averaged index
    peak_roll_deg: float
    peak_pitch_deg: float
    airborne: bool  # every trial: finite, z - floor >= AIRBORNE_HEIGHT after t_o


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
    vehicles: list[VehicleRow] = field(default_factory=list)  # one per drawn vehicle (one row without draws)
    spread: dict[str, tuple[float, float]] = field(default_factory=dict)  # min, max over vehicles of their means

    @property
    def airborne(self) -> int:
        """How many vehicles stayed airborne on every trial."""
        return sum(v.airborne for v in self.vehicles)

    @property
    def within_tilt(self) -> int:
        """How many vehicles kept |roll| and |pitch| within TILT_BAR_DEG after t_o."""
        return sum(max(v.peak_roll_deg, v.peak_pitch_deg) <= TILT_BAR_DEG for v in self.vehicles)


def _airborne(tr: Trial, m: np.ndarray) -> bool:
    z = tr.position[m, 2]
    return bool(np.all(np.isfinite(tr.position[m])) and np.all(np.isfinite(tr.tilt[m]))
                and np.all(z - tr.floor >= AIRBORNE_HEIGHT))


def _peaks(trials: list[Trial], m: np.ndarray) -> tuple[float, float]:
    tilt = np.max([np.nanmax(np.abs(tr.tilt[m]), axis=0) for tr in trials], axis=0)
    roll, pitch = (float(v) for v in np.rad2deg(tilt))
    return roll, pitch


def vehicle_rows(trials: list[Trial], t0: float) -> list[VehicleRow]:
    """Group the trials by drawn vehicle (in order of first appearance); each vehicle's trials averaged (20)."""
    m = trials[0].t >= t0
    groups: dict[int | None, list[Trial]] = {}
    for tr in trials:
        groups.setdefault(tr.draw, []).append(tr)
    rows = []
    for draw, group in groups.items():
        mean = {axis: float(np.mean(np.mean([tr.index[axis] for tr in group], axis=0)[m])) for axis in AXES}
        roll, pitch = _peaks(group, m)
        rows.append(VehicleRow(draw, mean, roll, pitch, all(_airborne(tr, m) for tr in group)))
    return rows


def summarize(entry: ControllerEntry, trials: list[Trial], t0: float, hover_thrust: float) -> ControllerResult:
    """Tables 5, 6 over all ``trials`` (every vehicle's), the control effort, and the spread over vehicles."""
    t = trials[0].t
    m = t >= t0
    res = ControllerResult(entry, trials)
    for axis in AXES:
        mean_index = np.mean([tr.index[axis] for tr in trials], axis=0)[m]  # (20)
        res.table[axis] = {"min": float(np.min(mean_index)), "mean": float(np.mean(mean_index)),
                           "max": float(np.max(mean_index))}
    res.peak_roll_deg, res.peak_pitch_deg = _peaks(trials, m)
    res.effort = float(np.mean([np.sqrt(np.mean((tr.thrust[m] - hover_thrust) ** 2)) for tr in trials]))
    res.chatter = float(np.mean([np.sqrt(np.mean(np.diff(tr.thrust[m], axis=0) ** 2)) for tr in trials]))
    res.saturated_pct = float(100.0 * np.mean([tr.saturated / len(t) for tr in trials]))
    res.vehicles = vehicle_rows(trials, t0)
    for axis in AXES:
        values = [v.mean[axis] for v in res.vehicles]
        res.spread[axis] = (float(np.min(values)), float(np.max(values)))
    return res


def run_campaign(spec: CompareSpec, trials: int | None = None, duration: float | None = None, jobs: int = 1,
                 seed0: int = 1, only: list[str] | None = None) -> list[ControllerResult]:
    """Fly every controller (``only``: these) for ``trials`` seeds from ``seed0`` on each of the spec's drawn
    vehicles (the same seeds on each) and summarize."""
    from qfc.model import load_vehicle

    n = trials or spec.trials
    entries = [e for e in spec.controllers if not only or e.name in only]
    if only and len(entries) != len(only):
        known = ", ".join(e.name for e in spec.controllers)
        raise ConfigError(f"{spec.source}: unknown controller in --only {only} (known: {known})")
    window = spec.window
    draws: list[int | None] = list(spec.vehicle_draws) or [None]
    per = n * len(draws)
    # One batch flight per controller and drawn vehicle, its seeds the batch's vehicles (fly_trials).
    work = [(spec.scenario, e, [seed0 + k for k in range(n)], duration, window, spec.profile, d)
            for e in entries for d in draws]
    if jobs > 1:
        import multiprocessing as mp

        with mp.get_context("fork").Pool(jobs) as pool:
            groups = pool.map(fly_trials, work)
    else:
        groups = [fly_trials(w) for w in work]
    flown = [trial for group in groups for trial in group]
    hover = load_vehicle("qball2").hover_thrust
    return [summarize(e, flown[i * per:(i + 1) * per], spec.t0, float(np.mean(hover)))
            for i, e in enumerate(entries)]


def format_tables(results: list[ControllerResult], spec: CompareSpec, n_trials: int,
                  thesis: bool | None = None) -> str:
    """The printed report: per controller Tables 5, 6 (with Table 5 of the thesis beside it where ``thesis``,
    default the spec's), the summary, and with drawn vehicles the spread over vehicles and one row per vehicle."""
    thesis = spec.thesis if thesis is None else thesis
    draws = spec.vehicle_draws
    where = f" on plant profile {spec.profile}" if spec.profile else ""
    on = (f", on each of {len(draws)} drawn vehicle(s) ({_draw_list(draws)}){where}" if draws else where)
    lines = [f"Comparative study: {spec.scenario}, {n_trials} trial(s) per controller{on}, RMS index (21) with "
             f"DeltaT = {spec.window:g} s averaged over trials (20), from t_o = {spec.t0:g} s"]
    if draws:
        lines.append("(the blocks and the summary average every flight of a controller, all vehicles together)")
    for r in results:
        lines.append("")
        lines.append(f"[{r.entry.name}] {r.entry.label}")
        head = f"{'axis':<6}{'min(e_RMS)':>12}{'e_RMS-Mean':>12}{'max(e_RMS)':>12}"
        if thesis:
            head += f"   | Table 5: {'min':>8}{'mean':>8}{'max':>8}  mean/T5"
        lines.append(head)
        for axis in AXES:
            row = r.table[axis]
            unit = "rad" if axis == "psi" else "m"
            line = f"{axis:<6}{row['min']:>12.5f}{row['mean']:>12.5f}{row['max']:>12.5f}  {unit:<3}"
            if thesis:
                lo, mean, hi = THESIS_TABLE_5[axis]
                line += f"|          {lo:>8.4f}{mean:>8.4f}{hi:>8.4f}  {row['mean'] / mean:>7.3f}"
            lines.append(line)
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
    if draws:
        lines += format_spread(results)
    return "\n".join(lines)


def _draw_list(draws: list[int]) -> str:
    if len(draws) > 2 and draws == list(range(draws[0], draws[0] + len(draws))):
        return f"draws {draws[0]}-{draws[-1]}"
    return "draws " + ", ".join(str(d) for d in draws)


def _cell(value: float, lo: float, hi: float, scale: float, digits: int) -> str:
    return f"{value * scale:.{digits}f} [{lo * scale:.{digits}f}, {hi * scale:.{digits}f}]"


def format_spread(results: list[ControllerResult]) -> list[str]:
    """The spread over drawn vehicles: per controller the mean over vehicles and [min, max] of the vehicles' own
    means; peaks are the largest (and smallest) over vehicles; then one row per controller and vehicle."""
    lines = ["", "Spread over vehicles: mean [min, max over vehicles] of each vehicle's mean index (20) after t_o; "
             "x, y, z in cm, psi in rad, peak |roll|, |pitch| in deg [min, max over vehicles]; airborne: vehicles "
             f"with z - floor >= {AIRBORNE_HEIGHT:g} m after t_o; tilt: vehicles within +-{TILT_BAR_DEG:g} deg"]
    lines.append(f"{'controller':<12}{'x (cm)':>23}{'y (cm)':>23}{'z (cm)':>23}{'psi (rad)':>28}"
                 f"{'roll (deg)':>22}{'pitch (deg)':>22}{'airborne':>10}{'tilt':>7}")
    for r in results:
        nv = len(r.vehicles)
        cells = [_cell(r.table[a]["mean"], *r.spread[a], 100.0, 2) for a in ("x", "y", "z")]
        cells.append(_cell(r.table["psi"]["mean"], *r.spread["psi"], 1.0, 4))
        for attr in ("peak_roll_deg", "peak_pitch_deg"):
            v = [getattr(row, attr) for row in r.vehicles]
            cells.append(f"{max(v):.2f} [{min(v):.2f}, {max(v):.2f}]")
        lines.append(f"{r.entry.name:<12}" + "".join(f" {c:>{w - 1}}" for c, w in zip(cells, (23, 23, 23, 28, 22, 22),
                                                                                    strict=True))
                     + f"{f'{r.airborne}/{nv}':>10}{f'{r.within_tilt}/{nv}':>7}")
    lines += ["", "Per vehicle (each vehicle's mean index (20) after t_o; x, y, z in cm, psi in rad, peaks in deg)",
              f"{'controller':<12}{'draw':>5}{'x':>9}{'y':>9}{'z':>9}{'psi':>9}{'roll':>8}{'pitch':>8}  airborne"]
    for r in results:
        for v in r.vehicles:
            draw = "-" if v.draw is None else str(v.draw)
            lines.append(f"{r.entry.name:<12}{draw:>5} {v.mean['x'] * 100:>8.3f} {v.mean['y'] * 100:>8.3f} "
                         f"{v.mean['z'] * 100:>8.3f} {v.mean['psi']:>8.4f} {v.peak_roll_deg:>7.2f} "
                         f"{v.peak_pitch_deg:>7.2f}  {'yes' if v.airborne else 'NO'}")
    return lines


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
        "the peak roll/pitch and the control effort; save PNG plots. With drawn vehicles (--vehicles 1-10, or "
        "the file's vehicle_draws; --profile lab for the whole lab plant) every controller flies the same seeds "
        "on each vehicle, and the mean and spread (min / max over vehicles) of x, y, z, psi, the peak roll / "
        "pitch and the airborne count follow, with one row per vehicle."))
    q.add_argument("--spec", default=DEFAULT_SPEC, help=f"comparison file in {CONFIG_DIR / 'compare'} or a path "
                   f"(default {DEFAULT_SPEC})")
    q.add_argument("--trials", type=int, help="seeded trials per controller (default: the file's)")
    q.add_argument("--seed0", type=int, default=1, help="first seed (default 1)")
    q.add_argument("--duration", type=float, help="flight length in s (default: the scenario's)")
    q.add_argument("--scenario", help="override the file's scenario (e.g. helix47_ideal)")
    q.add_argument("--vehicles", metavar="DRAWS", help="fly every controller on these drawn vehicles (1-10, "
                   "1,3,5; docs/realism.md) with the same seeds on each, and print the spread over vehicles "
                   "(default: the file's vehicle_draws)")
    q.add_argument("--profile", help="plant profile in configs/sitl/ instead of the scenario's (e.g. lab: the "
                   "drawn vehicle with ESC rotors, battery, ground effect and the lossy link; default: the file's)")
    q.add_argument("--thesis", action="store_true", help="print the thesis's hardware Table 5 (CTC, 2.3.3) next "
                   "to every controller's block, with the ratio of the means")
    q.add_argument("--only", nargs="+", metavar="NAME", help="fly only these controllers")
    q.add_argument("--jobs", type=int, default=1, help="flights in parallel (default 1)")
    q.add_argument("--out", type=Path, help="folder for the PNG plots (default runs/compare-<time>)")
    q.add_argument("--no-plots", action="store_true", help="print the tables only")


def run_compare(args) -> int:
    """`qfc report compare`."""
    spec = load_spec(args.spec)
    if args.scenario:
        spec.scenario = args.scenario
    if getattr(args, "vehicles", None):
        spec.vehicle_draws = parse_draws(args.vehicles)
    if getattr(args, "profile", None):
        from sitl.plant import profile_data

        profile_data(args.profile)  # an unknown profile: one line before any flight
        spec.profile = args.profile
    if args.trials is not None and args.trials < 1:
        raise ConfigError("--trials must be >= 1")
    n = args.trials or spec.trials
    results = run_campaign(spec, n, args.duration, max(1, args.jobs), args.seed0, args.only)
    print(format_tables(results, spec, n, spec.thesis or getattr(args, "thesis", False)))
    if not args.no_plots:
        out = args.out or Path("runs") / f"compare-{time.strftime('%Y%m%d-%H%M%S')}"
        files = save_plots(results, out)
        print("plots: " + ", ".join(str(f) for f in files))
    return 0
