"""What turns a thrust command into thrust: the rotor's dynamics, the battery and the floor (ground effect).

:class:`Rotors` is the rotor state's law, integrated with the rigid body in sitl.dynamics; :class:`Battery`
has its own state, stepped once per plant step; :class:`GroundEffect` is a factor of the height. Every array
has the leading vehicle axis N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from qfc.config import Section

ROTOR_MODELS = ("lag", "esc")
# Rotors.code: how the compiled plant step (sitl.dynamics) tells the laws apart.
ROTOR_IDEAL, ROTOR_LAG, ROTOR_ESC = 0, 1, 2


class Rotors:
    """The rotors' state x (N, 4) and the thrust it gives, for a command c (N, 4) held over a step, N.

    - ``lag`` (the realistic profile): the thrust itself lags, x = T, x' = omega_r (c - x) (Quanser's Qball-X4
      actuator model F = K omega/(s + omega) u, omega = 15 rad/s).
    - ``esc``: the ESC maps the command to a rotor speed set-point and the motor speed follows it with a
      first-order lag; the thrust is k Omega^2 (blade-element/momentum theory: thrust ~ speed squared). In the
      normalized speed x = sqrt(k) Omega (sqrt(N)): x_sp = sqrt(c), x' = omega_r (x_sp - x), T = x^2. A steady
      command c therefore gives T = c, what the companion's linear model says, while a change of command is
      not a first-order lag of the thrust: from rest, T(t) = c (1 - exp(-omega_r t))^2 (slower at first), and
      around a steady c the small-signal thrust lag is omega_r again.
    - ``bandwidth`` None: ideal rotors, T = c.

    The speed set-point sqrt(c) is an assumption (an ESC with speed control, or one calibrated so); an open-loop
    PWM ESC gives Omega ~ duty * V, which is how :class:`Battery` enters.
    """

    def __init__(self, bandwidth: float | None, model: str = "lag"):
        if model not in ROTOR_MODELS:
            raise ValueError(f"rotor model must be one of {ROTOR_MODELS}, got {model!r}")
        self.bandwidth = bandwidth
        self.model = model
        self.speed = model == "esc" and bandwidth is not None

    @property
    def ideal(self) -> bool:
        return self.bandwidth is None

    @property
    def code(self) -> int:
        """ROTOR_IDEAL (T = c), ROTOR_LAG (x = T, x' = omega_r (c - x)) or ROTOR_ESC (x' = omega_r (sqrt(c) - x),
        T = x^2): the law as a number, for the compiled step."""
        return ROTOR_IDEAL if self.ideal else ROTOR_ESC if self.speed else ROTOR_LAG

    def setpoint(self, command: np.ndarray) -> np.ndarray:
        """x_sp of a command (held over a step)."""
        return np.sqrt(command) if self.speed else command

    def derivative(self, x: np.ndarray, setpoint: np.ndarray) -> np.ndarray | float:
        return 0.0 if self.bandwidth is None else self.bandwidth * (setpoint - x)

    def thrust(self, x: np.ndarray) -> np.ndarray:
        """T(x) of a healthy nominal rotor at full battery and out of ground effect."""
        return x * x if self.speed else x

    def state_for(self, thrust: float | np.ndarray) -> float | np.ndarray:
        """The state that gives ``thrust`` (rotors already running at the start of a flight)."""
        return np.sqrt(thrust) if self.speed else thrust


@dataclass(frozen=True)
class BatterySettings:
    """The ``[battery]`` table (assumptions, see docs/realism.md)."""

    capacity: float = 27.75  # Wh usable: a 3-cell 2500 mAh LiPo, 11.1 V nominal
    v_full: float = 12.6  # V at take-off (4.2 V per cell): the voltage the command-to-thrust map holds at
    v_empty: float = 10.5  # V with the usable capacity drawn (3.5 V per cell)
    efficiency: float = 0.4  # ideal induced power / electrical power (figure of merit x motor x ESC)
    air_density: float = 1.225  # kg/m^3

    @classmethod
    def from_config(cls, s: Section) -> BatterySettings | None:
        s.check_known({"enabled", *cls.__dataclass_fields__})
        if not s.boolean("enabled", False):
            return None
        d = cls()
        out = cls(s.number("capacity", d.capacity, lo=0.0, lo_open=True),
                  s.number("v_full", d.v_full, lo=0.0, lo_open=True),
                  s.number("v_empty", d.v_empty, lo=0.0, lo_open=True),
                  s.number("efficiency", d.efficiency, lo=0.0, hi=1.0, lo_open=True),
                  s.number("air_density", d.air_density, lo=0.0, lo_open=True))
        if out.v_empty >= out.v_full:
            raise s._fail("v_empty", f"must be below v_full {out.v_full:g}, got {out.v_empty:g}")
        return out


class Battery:
    """Battery sag: the attainable thrust falls as the energy drawn E (N,) grows.

    Power: momentum theory gives a rotor's ideal hover power T^{3/2} / sqrt(2 rho A), A = pi R^2 (momentum
    theory, e.g. Leishman, Principles of Helicopter Aerodynamics, ch. 2); the electrical power is that divided by
    ``efficiency``; E' = sum_i P_i. Voltage: a linear fall with the energy drawn, V = v_full - (v_full - v_empty)
    E / E_cap, held at v_empty once the capacity is drawn (an assumption: a LiPo's discharge curve is flatter in
    its middle and steeper near empty; no internal resistance). Thrust: an ESC without voltage compensation sets
    the motor's duty, the speed is ~ duty V, the thrust ~ speed^2, so every rotor's thrust for a given command
    is scaled by :attr:`factor` = (V / v_full)^2, its maximum too.
    """

    def __init__(self, n: int, settings: BatterySettings, rotor_radius: float):
        self.s = settings
        self.capacity_j = settings.capacity * 3600.0
        self._ideal_power = 1.0 / np.sqrt(2.0 * settings.air_density * np.pi * rotor_radius**2)
        self.drawn = np.zeros(n)  # J

    @property
    def voltage(self) -> np.ndarray:
        s = self.s
        return s.v_full - (s.v_full - s.v_empty) * np.minimum(self.drawn / self.capacity_j, 1.0)

    @property
    def factor(self) -> np.ndarray:
        """(N, 1): thrust scale (V / v_full)^2."""
        return ((self.voltage / self.s.v_full) ** 2)[:, None]

    def power(self, thrust: np.ndarray) -> np.ndarray:
        """(N,) electrical power, W, of the rotors' thrusts (N, 4)."""
        t = np.maximum(thrust, 0.0)
        return (t * np.sqrt(t)).sum(axis=1) * self._ideal_power / self.s.efficiency

    def step(self, thrust: np.ndarray, dt: float) -> None:
        """Draw the energy of ``thrust`` (N, 4) held over ``dt``."""
        self.drawn = self.drawn + self.power(thrust) * dt


class GroundEffect:
    """Thrust gain near the floor: T_IGE / T_OGE = 1 / (1 - (R / 4 z_r)^2) (Cheeseman and Bennett, "The effect
    of the ground on a helicopter rotor in forward flight", ARC R&M 3021, 1955, hover case), z_r the rotor
    plane's height above the floor, R the rotor radius. z_r = z - floor + ``rotor_height`` (the rotor plane's
    height when the vehicle rests on the floor; tilt neglected), held at >= ``min_height`` R: the formula is
    fitted for z_r/R above about 0.5 and diverges at z_r = R/4; at 0.5 R the gain is 4/3. One rotor's formula for
    each of the four, without their interaction (a multirotor's gain is somewhat larger: Sanchez-Cuevas et al.,
    "Characterization of the aerodynamic ground effect and its influence in multirotor control", Int. J.
    Aerospace Eng., 2017)."""

    def __init__(self, rotor_radius: float, rotor_height: float, floor: float = 0.0, min_height: float = 0.5):
        self.R = rotor_radius
        self.rotor_height = rotor_height
        self.floor = floor
        self.min_height = min_height

    def gain(self, z: np.ndarray) -> np.ndarray:
        """(N,) T_IGE / T_OGE at vehicle heights z (N,)."""
        zr = np.maximum(z - self.floor + self.rotor_height, self.min_height * self.R)
        r = self.R / (4.0 * zr)
        return 1.0 / (1.0 - r * r)
