"""The QBall2 model (1)-(3), shared by the plant and the companion.

Thesis frame: world x forward, y left, z up; body axes the same at zero attitude. Euler angles
eta1 = (phi, theta, psi) in the Z-Y-X convention, R = Rz(psi) Ry(theta) Rx(phi), so that the third
column of R is g_xi(eta1) of (1).

Every function takes arrays with a leading vehicle axis: shape (N, 3) for a vector per vehicle.

- xi2'  = g_xi(eta1) u_z/m - G - Lambda_xi xi2 + d_xi                          (1a)
- eta2' = J tau + Xi w_eta(eta2) - Lambda_eta eta2 + d_eta                      (1b)
- u_z = T1+T2+T3+T4, tau_phi = L(T3-T4), tau_theta = L(T1-T2),
  tau_psi = K_tau(T1+T2-T3-T4)                                                 (2)
- delivered thrust = (I - Gamma) T, Gamma = diag(gamma_i)                      (3)
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from pathlib import Path
from typing import Any

import numpy as np

GRAVITY = 9.81


@dataclass(frozen=True)
class QBall2Params:
    """Physical parameters of the vehicle (thesis Appendix B, given by Quanser)."""

    mass: float = 1.79
    Jx: float = 0.03
    Jy: float = 0.03
    Jz: float = 0.04
    ax: float = 0.021
    ay: float = 0.021
    az: float = 0.021
    a_phi: float = 0.009
    a_theta: float = 0.009
    a_psi: float = 0.012
    L: float = 0.2
    K_tau: float = 0.0057
    g: float = GRAVITY
    T_max: float = 10.0

    @classmethod
    def from_table(cls, table: dict[str, Any], where: str = "[vehicle]") -> QBall2Params:
        from qfc.config import ConfigError

        known = set(cls.__dataclass_fields__)
        values: dict[str, float] = {}
        for key, value in table.items():
            if key not in known:
                raise ConfigError(f"{where} {key}: unknown vehicle parameter (known: {', '.join(sorted(known))})")
            if not isinstance(value, int | float) or isinstance(value, bool) or not np.isfinite(value):
                raise ConfigError(f"{where} {key}: must be a finite number, got {value!r}")
            if value <= 0:
                raise ConfigError(f"{where} {key}: must be > 0, got {value!r}")
            values[key] = float(value)
        return cls(**values)

    @cached_property
    def J_inv(self) -> np.ndarray:
        """J = diag(1/Jx, 1/Jy, 1/Jz) as a (3,) vector."""
        return np.array([1.0 / self.Jx, 1.0 / self.Jy, 1.0 / self.Jz])

    @cached_property
    def inertia(self) -> np.ndarray:
        return np.array([self.Jx, self.Jy, self.Jz])

    @cached_property
    def Xi(self) -> np.ndarray:
        """Xi = diag((Jy-Jz)/Jx, (Jz-Jx)/Jy, (Jx-Jy)/Jz) as a (3,) vector."""
        return np.array(
            [(self.Jy - self.Jz) / self.Jx, (self.Jz - self.Jx) / self.Jy, (self.Jx - self.Jy) / self.Jz]
        )

    @cached_property
    def Lambda_xi(self) -> np.ndarray:
        return np.array([self.ax, self.ay, self.az])

    @cached_property
    def Lambda_eta(self) -> np.ndarray:
        return np.array([self.a_phi / self.Jx, self.a_theta / self.Jy, self.a_psi / self.Jz])

    @property
    def hover_thrust(self) -> float:
        """Per-rotor thrust that holds the vehicle at rest."""
        return self.mass * self.g / 4.0


def load_vehicle(name: str | Path = "qball2", seen: tuple[str, ...] = ()) -> QBall2Params:
    """A vehicle file (configs/vehicle/NAME.toml); ``base = "NAME"`` in its [vehicle] table starts from another
    vehicle file and states only what differs. The companion's nominal model and the plant's vehicle both come
    from here (the plant: sitl.plant)."""
    from qfc.config import ConfigError, load_toml, resolve

    path = resolve(name, "vehicle")
    table = dict(load_toml(path).get("vehicle", {}))
    base = table.pop("base", None)
    if base is not None:
        if not isinstance(base, str) or str(path) in seen:
            raise ConfigError(f"{path} [vehicle] base: must name another vehicle file, without cycles")
        params = load_vehicle(base, seen + (str(path),))
        table = {**{k: getattr(params, k) for k in params.__dataclass_fields__}, **table}
    return QBall2Params.from_table(table, f"{path} [vehicle]")


def mixer_matrix(p: QBall2Params) -> np.ndarray:
    """M of (2): (u_z, tau_phi, tau_theta, tau_psi) = M (T1, T2, T3, T4)."""
    L, K = p.L, p.K_tau
    return np.array(
        [
            [1.0, 1.0, 1.0, 1.0],
            [0.0, 0.0, L, -L],
            [L, -L, 0.0, 0.0],
            [K, K, -K, -K],
        ]
    )


def g_xi(eta1: np.ndarray) -> np.ndarray:
    """Thrust direction g_xi(eta1) of (1), (N, 3) -> (N, 3): third column of R."""
    c = np.cos(eta1)
    s = np.sin(eta1)
    out = np.empty_like(eta1)
    cphi_sth = c[:, 0] * s[:, 1]
    out[:, 0] = cphi_sth * c[:, 2] + s[:, 0] * s[:, 2]
    out[:, 1] = cphi_sth * s[:, 2] - s[:, 0] * c[:, 2]
    out[:, 2] = c[:, 0] * c[:, 1]
    return out


def w_eta(eta2: np.ndarray) -> np.ndarray:
    """Gyroscopic coupling w_eta(eta2) = (theta' psi', phi' psi', phi' theta'), (N, 3) -> (N, 3)."""
    out = np.empty_like(eta2)
    out[:, 0] = eta2[:, 1] * eta2[:, 2]
    out[:, 1] = eta2[:, 0] * eta2[:, 2]
    out[:, 2] = eta2[:, 0] * eta2[:, 1]
    return out
