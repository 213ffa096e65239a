"""The companion's model of its rotors: what thrust the commanded thrust turns into.

The observers' model terms need the thrust the rotors deliver, not the command. With the rotors modelled
as first-order lags T' = omega_r (T_cmd - T) (Quanser's Qball-X4 actuator model, omega_r = 15 rad/s),
the estimate is propagated exactly over a zero-order-held step: T <- T + (1 - exp(-omega_r dt)) (T_cmd - T).
Without this model the disturbance estimate absorbs the lag and its compensation in (11) closes a loop
that the lag destabilizes. ``rotor_bandwidth = 0`` means ideal rotors (T = T_cmd).
"""

from __future__ import annotations

import numpy as np

from qfc.config import Section


class RotorModel:
    def __init__(self, n_vehicles: int, bandwidth: float):
        self.bandwidth = bandwidth
        self.thrust = np.zeros((n_vehicles, 4))
        self._gain: tuple[float, float] = (np.nan, 0.0)  # (dt, 1 - exp(-omega_r dt)) of the last step

    @classmethod
    def from_config(cls, s: Section, n: int) -> RotorModel:
        s.check_known({"rotor_bandwidth"})
        return cls(n, s.number("rotor_bandwidth", 15.0, lo=0.0))

    def step(self, command: np.ndarray, dt: float) -> np.ndarray:
        """Advance the estimate over one step with ``command`` (N, 4) held; returns the new estimate."""
        if self.bandwidth <= 0:
            self.thrust = command.copy()
        else:
            if self._gain[0] != dt:
                self._gain = (dt, float(1.0 - np.exp(-self.bandwidth * dt)))
            self.thrust = self.thrust + self._gain[1] * (command - self.thrust)
        return self.thrust

    def reachable(self, horizon: float, t_max: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The thrusts (N, 4) the rotors can reach within ``horizon`` s from the present estimate, commanded
        0 and ``t_max`` throughout: T e^(-omega_r h) and T + (1 - e^(-omega_r h)) (t_max - T); None for ideal
        rotors (anything is reached at once)."""
        if self.bandwidth <= 0 or horizon <= 0:
            return None
        a = float(np.exp(-self.bandwidth * horizon))
        return self.thrust * a, self.thrust + (1.0 - a) * (t_max - self.thrust)
