"""Calibrated disturbance bounds (41) and D (40): the file ``qfc calibrate`` writes and the diagnoser reads.

A bounds file (configs/diagnoser/NAME.toml) says what it was calibrated on ([calibration]: scenarios, seeds, the
SITL profile and, for a campaign over drawn vehicles, the vehicle draw and seed of every flight) and holds the observed
extremes of the test function mu(chi3) over
fault-free flights, the margin, the bounds (41) = (1 + margin) * observed extremes (each widened away from
zero, with zero always inside [lower, upper]) and D_n = max(|lower_n|, |upper_n|). It also records the
observer and test-function settings it was measured with (bounds are only valid for those settings: the
diagnoser refuses others) and the companion it flew with ([companion], every key but the diagnoser's, the
supervisor's and the loop's, flattened): the residuals' disturbance part depends on the closed loop, so a
companion that differs draws a warning naming the keys (a user may fly other gains on purpose, e.g. to test
the bounds).
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from qfc.config import CONFIG_DIR, ConfigError, Section, load_toml, resolve
from qfc.diagnosers.isolation import DisturbanceBounds
from qfc.diagnosers.reduced_ftsmo import CHANNELS

# Settings that change the residuals or the test function: a bounds file is valid only for the same values.
SETTINGS = ("delta", "recursive_coefficients", "discretization", "window", "start_time", "trim", "trim_start",
            "trim_end", "trim_limit", "drift_time", "bridge_gaps")
# What a bounds file written before a setting existed measured (the setting's default then: no trim).
SETTING_DEFAULTS: dict[str, Any] = {"trim": False, "trim_start": 4.0, "trim_end": 13.0, "trim_limit": 0.12,
                                    "drift_time": 10.0, "bridge_gaps": 0.0}
# What the newer settings mean, written next to them (qfc/diagnosers/fd.py read_settings, class Trim).
SETTING_NOTES = {
    "trim": "the residuals are the trimmed model's (qfc/diagnosers/fd.py, class Trim)",
    "trim_start": "s after the first pose: the trim window (the vehicle's own trim, learnt in flight) starts",
    "trim_end": "s after the first pose: ... and ends; the diagnoser arms at trim_end + window",
    "trim_limit": "largest |apparent LOE| (fraction of the thrust) of a healthy rotor's trim",
    "drift_time": "s: time constant of the tracker of a loss common to the four rotors (battery sag)",
    "bridge_gaps": "s: gaps in the poses up to this long are bridged by the residual observer's model",
}
# Settings that cannot change the residuals while another one has a given value (no trim learnt: its window,
# limit and tracker do not matter).
IRRELEVANT_UNLESS = {"trim_start": "trim", "trim_end": "trim", "trim_limit": "trim", "drift_time": "trim"}
# Companion tables that do not change the residuals of fault-free flight (the diagnoser's own settings are
# checked by SETTINGS; the supervisor acts on faults only; the pose gate and the failsafe act only on refused or
# missing poses).
COMPANION_IGNORED = ("diagnoser", "loop", "supervisor", "pose_gate", "failsafe")


def flatten(config: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested tables as dotted keys: {"observer": {"delta": 10}} -> {"observer.delta": 10}."""
    out: dict[str, Any] = {}
    for key, value in config.items():
        if not prefix and key in COMPANION_IGNORED:
            continue
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, name + "."))
        else:
            out[name] = value
    return out


def companion_differences(recorded: dict[str, Any], config: dict[str, Any]) -> list[str]:
    """Keys where ``config`` (a companion config) differs from the flattened one a calibration recorded."""
    mine = flatten(config)
    theirs = {k: v for k, v in recorded.items() if k.split(".", 1)[0] not in COMPANION_IGNORED}
    return sorted(k for k in set(theirs) | set(mine) if theirs.get(k, "<absent>") != mine.get(k, "<absent>"))


def observed_extremes(runs: Iterable[tuple[np.ndarray, np.ndarray]],
                      start_time: float) -> tuple[list[tuple[np.ndarray, np.ndarray]], np.ndarray, np.ndarray]:
    """Extremes of mu(chi3) per channel at t >= start_time over fault-free runs of (t (K,), mu (K, 4)):
    each run's (lowest, highest) and the overall lowest and highest, which (41) widens."""
    per_run = []
    for t, mu in runs:
        kept = mu[t >= start_time]
        per_run.append((kept.min(axis=0), kept.max(axis=0)))
    return (per_run, np.min([lo for lo, _ in per_run], axis=0), np.max([hi for _, hi in per_run], axis=0))


def widen(observed_lower: np.ndarray, observed_upper: np.ndarray, margin: float) -> DisturbanceBounds:
    """Bounds (41) from observed extremes: (1 + margin) times each extreme, zero kept inside."""
    lower = (1.0 + margin) * np.minimum(observed_lower, 0.0)
    upper = (1.0 + margin) * np.maximum(observed_upper, 0.0)
    return DisturbanceBounds(lower, upper)


@dataclass
class Calibration:
    bounds: DisturbanceBounds
    observed_lower: np.ndarray
    observed_upper: np.ndarray
    margin: float
    settings: dict[str, Any]
    provenance: dict[str, Any] = field(default_factory=dict)
    companion: dict[str, Any] = field(default_factory=dict)  # flattened, see flatten(); empty: not recorded

    def to_toml(self) -> str:
        def vec(v: np.ndarray) -> str:
            return "[" + ", ".join(f"{x:.6g}" for x in v) + "]"

        prov = self.provenance
        lines = [
            "# Disturbance bounds (41) and D (40) of the fault diagnoser, written by `qfc calibrate`.",
            f"# Command: {prov.get('command', '')}",
            f"# Channels: {', '.join(CHANNELS)} (residual units: m/s^2 for z, rad/s^2 for the angles).",
            f"# bounds = (1 + margin) * observed extremes of mu(chi3), margin = {self.margin:g}",
            f"# ({self.margin * 100:.0f} % beyond the largest excursion seen in fault-free flight).",
            "", "[calibration]",
            f'scenario = "{prov.get("scenario", "")}"',
            f"flights = {prov.get('flights', 0)}",
            f"seeds = [{', '.join(str(s) for s in prov.get('seeds', []))}]",
            f"duration = {prov.get('duration', 0.0):g}",
            f'date = "{prov.get("date", "")}"',
            f"margin = {self.margin:g}",
        ]
        if prov.get("profile"):
            lines.append(f'profile = "{prov["profile"]}"  # the SITL profile the flights flew (configs/sitl/)')
        if prov.get("vehicles"):
            lines += [f"vehicles = [{', '.join(str(v) for v in prov['vehicles'])}]  # [plant] vehicle_draw of "
                      "each flight (0: the nominal vehicle)",
                      f"flight_seeds = [{', '.join(str(s) for s in prov.get('flight_seeds', []))}]  # and its seed"]
        lines += ["", "[settings]  # the diagnoser refuses these bounds if its own settings differ"]
        for key in SETTINGS:
            value = self.settings.get(key, SETTING_DEFAULTS.get(key))
            if isinstance(value, bool):
                note = f"  # {SETTING_NOTES[key]}" if key in SETTING_NOTES else ""
                lines.append(f"{key} = {'true' if value else 'false'}{note}")
            elif key in SETTING_NOTES:
                lines.append(f"{key} = {value:g}  # {SETTING_NOTES[key]}")
            elif isinstance(value, str):
                lines.append(f'{key} = "{value}"')
            else:
                lines.append(f"{key} = {vec(np.asarray(value)) if isinstance(value, list | tuple) else f'{value:g}'}")
        armed = "start_time" if not self.settings.get("trim") else "trim_end + window (the arming)"
        lines += ["", f"[observed]  # extremes of mu(chi3) over all calibration flights, t >= {armed}",
                  f"lower = {vec(self.observed_lower)}", f"upper = {vec(self.observed_upper)}",
                  "", "[bounds]", f"lower = {vec(self.bounds.lower)}  # (41) d_lower",
                  f"upper = {vec(self.bounds.upper)}  # (41) d_upper",
                  f"D = {vec(self.bounds.D)}  # (40) D3..D6 = max(|lower|, |upper|)", ""]
        if self.companion:
            lines += ["[companion]  # the companion the bounds were measured with; another one draws a warning"]
            lines += [f"{json.dumps(k)} = {json.dumps(v)}" for k, v in sorted(self.companion.items())]
            lines.append("")
        return "\n".join(lines)


def bounds_path(name: str) -> Path:
    return resolve(name, "diagnoser")


def load_calibration(name: str, where: str) -> Calibration:
    """Read a bounds file; a missing or broken one is a ConfigError saying how to make it."""
    how = (f"run `qfc calibrate SCENARIO --out {CONFIG_DIR.name}/diagnoser/{Path(name).stem}.toml` "
           "(fault-free flights of the scenario)")
    if not name:
        raise ConfigError(f"{where} bounds: missing: the diagnoser needs calibrated disturbance bounds (41); {how}")
    path = bounds_path(name)
    if not path.exists():
        raise ConfigError(f"{where} bounds: no bounds file {path}; {how}")
    data = load_toml(path)
    src = str(path)
    b = Section(data.get("bounds"), src, ("bounds",))
    o = Section(data.get("observed"), src, ("observed",))
    c = Section(data.get("calibration"), src, ("calibration",))
    s = Section(data.get("settings"), src, ("settings",))
    lower = np.array(b.vector("lower", 4))
    upper = np.array(b.vector("upper", 4))
    if np.any(lower > 0) or np.any(upper < 0):
        raise ConfigError(f"{src} [bounds]: lower must be <= 0 <= upper per channel")
    settings: dict[str, Any] = {}
    for key in SETTINGS:
        if key == "recursive_coefficients":
            settings[key] = s.vector(key, 3)
        elif key == "delta":
            settings[key] = s.vector(key, 4)
        elif key == "discretization":
            settings[key] = s.string(key, "euler")
        elif key == "trim":
            settings[key] = s.boolean(key, SETTING_DEFAULTS[key])
        else:
            settings[key] = s.number(key, SETTING_DEFAULTS[key]) if key in SETTING_DEFAULTS else s.number(key)
    return Calibration(DisturbanceBounds(lower, upper), np.array(o.vector("lower", 4)),
                       np.array(o.vector("upper", 4)), c.number("margin"), settings,
                       {"scenario": c.string("scenario", ""), "source": src, "profile": c.string("profile", ""),
                        "vehicles": [int(v) for v in c.table.get("vehicles", [])],
                        "flight_seeds": [int(v) for v in c.table.get("flight_seeds", [])]},
                       dict(data.get("companion", {})))


def check_settings(cal: Calibration, settings: dict[str, Any], where: str) -> None:
    for key in SETTINGS:
        mine, theirs = settings.get(key, SETTING_DEFAULTS.get(key)), cal.settings.get(key, SETTING_DEFAULTS.get(key))
        gate = IRRELEVANT_UNLESS.get(key)
        if gate is not None and not settings.get(gate) and not cal.settings.get(gate):
            continue
        if isinstance(mine, str | bool) or isinstance(theirs, str | bool):
            same = mine == theirs
        else:
            a, b = np.asarray(mine, float), np.asarray(theirs, float)
            same = a.shape == b.shape and np.allclose(a, b)
        if not same:
            raise ConfigError(f"{where} {key}: {mine} differs from the {theirs} that the bounds "
                              f"in {cal.provenance.get('source')} were calibrated with; recalibrate "
                              "(`qfc calibrate`) or use the same setting")
