"""Rotor faults of the plant: losses of effectiveness gamma_i in [0, 1] (3), now or scheduled.

gamma_i(t) = 1 while rotor i is failed (MAV_CMD_INJECT_FAILURE, type OFF), else the largest of its
immediate LOE and the values of its scheduled windows [at, until) that contain t.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

N_ROTORS = 4


@dataclass
class LoeWindow:
    rotor: int  # 1..4
    value: float
    at: float
    until: float | None = None  # None: never ends

    def active(self, t: float) -> bool:
        return t >= self.at and (self.until is None or t < self.until)


@dataclass
class FaultSchedule:
    failed: np.ndarray = field(default_factory=lambda: np.zeros(N_ROTORS, dtype=bool))
    immediate: np.ndarray = field(default_factory=lambda: np.zeros(N_ROTORS))
    windows: list[LoeWindow] = field(default_factory=list)

    @staticmethod
    def check(rotor: int, value: float, at: float = 0.0, until: float | None = None) -> str | None:
        """Why a fault is refused, or None if it is acceptable."""
        if rotor not in (1, 2, 3, 4):
            return f"rotor must be 1..4, got {rotor}"
        if not np.isfinite(value) or not 0.0 <= value <= 1.0:
            return f"LOE must be in [0, 1], got {value:g}"
        if not np.isfinite(at) or at < 0:
            return f"start must be >= 0 s, got {at:g}"
        if until is not None and (not np.isfinite(until) or until <= at):
            return f"end must be after start {at:g} s, got {until:g}"
        return None

    def schedule(self, rotor: int, value: float, at: float, until: float | None) -> None:
        reason = self.check(rotor, value, at, until)
        if reason:
            raise ValueError(reason)
        self.windows.append(LoeWindow(rotor, float(value), float(at), None if until is None else float(until)))

    def set_immediate(self, rotor: int, value: float) -> None:
        reason = self.check(rotor, value)
        if reason:
            raise ValueError(reason)
        self.immediate[rotor - 1] = value

    def fail(self, rotor: int) -> None:
        self.failed[rotor - 1] = True

    def clear(self, rotor: int | None = None) -> None:
        """Clear every fault of ``rotor`` (1..4), or of all rotors."""
        rotors = range(1, N_ROTORS + 1) if rotor is None else [rotor]
        for r in rotors:
            self.failed[r - 1] = False
            self.immediate[r - 1] = 0.0
        self.windows = [w for w in self.windows if w.rotor not in rotors]

    def gamma(self, t: float) -> np.ndarray:
        g = self.immediate.copy()
        for w in self.windows:
            if w.active(t):
                g[w.rotor - 1] = max(g[w.rotor - 1], w.value)
        g[self.failed] = 1.0
        return g
