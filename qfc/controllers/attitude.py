"""Attitude control (11b) with a choice of the laws (14)-(19) for tau_bar.

    tau = J^-1 (tau_bar - Xi w_eta(eta2_hat) + Lambda_eta eta2_hat + eta_d'' - eta3_hat)   (11b)

with e = eta1 - eta_d (measured angles, psi unwrapped, the yaw error wrapped to [-pi, pi)) and
eps = eta2_hat - eta_d'. Laws, per axis q:

- ``pid`` (14):   tau_bar = -(k1 int(e) + k2 e + k3 eps)           (minus-sign convention as (12))
- ``sta`` (16):   s = eps + k1 e;  tau_bar = v - k2 [s]^(1/2);  v' = -k3 [s]^0            Table 1
- ``ctc`` (17):   tau_bar = v - k1 [e]^(1/3) - k2 [eps]^(1/2);  v' = -k3 [e]^0 - k4 [eps]^0   Table 2
- ``stsmc`` (18): s = eps + k1 [e]^(2/3);  tau_bar = v - k2 [s]^(1/2);  v' = -k3 [s]^0      Table 3
- ``ntsmc`` (19): s = e + k1 [eps]^(3/2); tau_bar = v - k2 [s]^(1/3);  v' = -k3 [s]^0      Table 4

Gains come from the table's rule for a chosen zeta (per axis) or are given explicitly. The integral
states (v or int(e)) are integrated with explicit Euler at the loop's step.
"""

from __future__ import annotations

import numpy as np

from qfc.config import Section
from qfc.jit import kernel
from qfc.messages import AttitudeReference, Measurement, StateEstimate
from qfc.model import QBall2Params
from qfc.registry import register

PID, CTC, STA, STSMC, NTSMC = range(5)  # the laws' codes in the kernels

# Gain rules: coefficient and power of zeta for each gain, per set.
CTC_TABLE_2 = {
    1: ((25.0, 2 / 3), (15.0, 1 / 2), (2.3, 1.0), (1.1, 1.0)),
    2: ((19.0, 2 / 3), (10.0, 1 / 2), (2.3, 1.0), (1.1, 1.0)),
    3: ((13.0, 2 / 3), (7.5, 1 / 2), (2.3, 1.0), (1.1, 1.0)),
    4: ((7.0, 2 / 3), (5.0, 1 / 2), (2.3, 1.0), (1.1, 1.0)),
}
NTSMC_TABLE_4 = {
    1: ((20.0, -1 / 2), (4.4, 2 / 3), (2.5, 1.0)),
    2: ((28.7, -1 / 2), (4.5, 2 / 3), (2.0, 1.0)),
    3: ((7.7, -1 / 2), (7.5, 2 / 3), (2.0, 1.0)),
    4: ((1.0, -1 / 2), (16.0, 2 / 3), (7.0, 1.0)),
}
SUPER_TWISTING_TABLE = ((1.5, 1 / 2), (1.1, 1.0))  # Tables 1 and 3: k2, k3 (k1 > 0 is free)


def gains_from_rule(rule, zeta: np.ndarray) -> np.ndarray:
    """(n_gains, 3) gains from ((coefficient, power), ...) and zeta per axis (3,)."""
    return np.array([c * zeta**p for c, p in rule])


class AttitudeLaw:
    """tau_bar for the three axes from (e, eps); state shape (N, 3). Each law is one case of the compiled
    :func:`_law` (its ``code``), which :class:`AttitudeController`'s kernel calls too."""

    n_gains = 0
    code = -1

    def __init__(self, gains: np.ndarray, n_vehicles: int):
        gains = np.asarray(gains, dtype=float)
        if gains.shape == (self.n_gains,):
            gains = np.tile(gains[:, None], (1, 3))
        if gains.shape != (self.n_gains, 3) or np.any(gains <= 0) or not np.all(np.isfinite(gains)):
            raise ValueError(f"{type(self).__name__} needs {self.n_gains} positive gains per axis, got {gains}")
        self.k = gains
        self._k4 = np.zeros((4, 3))  # the gains as the kernels take them (unused rows zero)
        self._k4[:self.n_gains] = gains
        self.v = np.zeros((n_vehicles, 3))

    def step(self, e: np.ndarray, eps: np.ndarray, dt: float) -> np.ndarray:
        tau_bar = np.empty_like(self.v)
        _law_step(self.code, self._k4, self.v, np.ascontiguousarray(e, dtype=float),
                  np.ascontiguousarray(eps, dtype=float), dt, tau_bar)
        return tau_bar


class PIDLaw(AttitudeLaw):
    """(14), Hurwitz (15) with the minus-sign convention."""

    n_gains = 3
    code = PID


class CTCLaw(AttitudeLaw):
    """Continuous twisting (17)."""

    n_gains = 4
    code = CTC


class STALaw(AttitudeLaw):
    """Super-twisting on s = eps + k1 e (16)."""

    n_gains = 3
    code = STA


class STSMCLaw(AttitudeLaw):
    """Singular terminal sliding mode, s = eps + k1 [e]^(2/3) (18)."""

    n_gains = 3
    code = STSMC


class NTSMCLaw(AttitudeLaw):
    """Nonsingular terminal sliding mode, s = e + k1 [eps]^(3/2), tau_bar = v - k2 [s]^(1/3) (19)."""

    n_gains = 3
    code = NTSMC


@kernel
def _spow(x, power):  # pragma: no cover - compiled
    """[x]^power = |x|^power sign(x) (qfc.observers.hosm.spow; power 1/2 through sqrt, as numpy takes it)."""
    magnitude = np.sqrt(abs(x)) if power == 0.5 else abs(x) ** power
    return np.sign(x) * magnitude


@kernel
def _law(code, k1, k2, k3, k4, v, e, eps, dt):  # pragma: no cover - compiled
    """(tau_bar, v after the step) of law ``code`` on one axis (module docstring): (14) integrates v = int(e)
    first; (16)-(19) give tau_bar = v - k2 [s]^a on their surface s and step v' = -k3 [s]^0; (17) has its own
    form."""
    if code == PID:
        v_next = v + dt * e
        return -(k1 * v_next + k2 * e + k3 * eps), v_next
    if code == CTC:
        tau_bar = v - k1 * _spow(e, 1.0 / 3.0) - k2 * _spow(eps, 0.5)
        return tau_bar, v + dt * (-k3 * np.sign(e) - k4 * np.sign(eps))
    power = 0.5
    if code == STA:
        surface = eps + k1 * e
    elif code == STSMC:
        surface = eps + k1 * _spow(e, 2.0 / 3.0)
    else:  # NTSMC
        surface = e + k1 * _spow(eps, 1.5)
        power = 1.0 / 3.0
    return v - k2 * _spow(surface, power), v + dt * (-k3 * np.sign(surface))


@kernel
def _law_step(code, k, v, e, eps, dt, tau_bar):  # pragma: no cover - compiled
    """:func:`_law` over (N, 3); the state ``v`` in place."""
    for i in range(e.shape[0]):
        for a in range(3):
            tau_bar[i, a], v[i, a] = _law(code, k[0, a], k[1, a], k[2, a], k[3, a], v[i, a], e[i, a], eps[i, a], dt)


def law_gains(law: str, s: Section) -> np.ndarray:
    """Explicit ``gains`` (one list per axis or one for all), or the table rule for ``zeta``."""
    n = LAWS[law].n_gains
    if "gains" in s.table:
        raw = s.table["gains"]
        if isinstance(raw, list) and raw and all(isinstance(r, list) for r in raw):
            if len(raw) != 3:
                raise s._fail("gains", "give one list per axis (phi, theta, psi) or one list for all")
            rows = [Section({"g": r}, s.source).vector("g", n, lo=0.0) for r in raw]
            return np.array(rows).T
        return np.array(s.vector("gains", n, lo=0.0))
    zeta = np.array(s.vector("zeta", 3, lo=0.0))
    if np.any(zeta <= 0):
        raise s._fail("zeta", "must be > 0")
    gain_set = s.integer("gain_set", 1, lo=1, hi=4)
    if law == "ctc":
        return gains_from_rule(CTC_TABLE_2[gain_set], zeta)
    if law == "ntsmc":
        return gains_from_rule(NTSMC_TABLE_4[gain_set], zeta)
    if law in ("sta", "stsmc"):
        k1 = np.array(s.vector("k1", 3, lo=0.0))
        return np.vstack([k1[None, :], gains_from_rule(SUPER_TWISTING_TABLE, zeta)])
    raise s._fail("zeta", f"the {law} law has no gain table; give gains = [k1, k2, k3]")


LAWS: dict[str, type[AttitudeLaw]] = {
    "pid": PIDLaw, "sta": STALaw, "ctc": CTCLaw, "stsmc": STSMCLaw, "ntsmc": NTSMCLaw,
}


def attitude_error(eta1: np.ndarray, angles: np.ndarray) -> np.ndarray:
    """e = eta1 - eta_d (N, 3) with the yaw error wrapped to [-pi, pi): after a rotor failure psi has turned many
    times, and a vehicle that gets its yaw back turns the short way to psi_d."""
    e = eta1 - angles
    e[:, 2] = np.remainder(e[:, 2] + np.pi, 2.0 * np.pi) - np.pi
    return e


class AttitudeController:
    """(11b) around one of the laws."""

    def __init__(self, params: QBall2Params, law: AttitudeLaw):
        self.p = params
        self.law = law

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> AttitudeController:
        name = s.string("type")
        s.check_known({"type", "zeta", "gain_set", "gains", "k1"})
        with s.refusals("gains"):
            return cls(params, LAWS[name](law_gains(name, s), n))

    def step(self, ref: AttitudeReference, est: StateEstimate, meas: Measurement, dt: float) -> np.ndarray:
        p, law = self.p, self.law
        torque = np.empty((len(meas.eta1), 3))
        _attitude_step(law.code, law._k4, law.v, np.ascontiguousarray(meas.eta1, dtype=float), ref.angles, ref.rates,
                       ref.accelerations, est.eta2, est.eta3, p.inertia, p.Xi, p.Lambda_eta, dt, torque)
        return torque


@kernel
def _attitude_step(code, k, v, eta1, angles, rates, accelerations, eta2, eta3, inertia, Xi, Lambda_eta, dt,
                   torque):  # pragma: no cover - compiled
    """(11b) for one tick: e = eta1 - eta_d (the yaw error wrapped as :func:`attitude_error`), eps = eta2_hat -
    eta_d', tau_bar of the law ``code`` (:func:`_law`, its state ``v`` in place), and tau (N, 3)."""
    for i in range(eta1.shape[0]):
        gyro = (eta2[i, 1] * eta2[i, 2], eta2[i, 0] * eta2[i, 2], eta2[i, 0] * eta2[i, 1])  # w_eta of (1b)
        for a in range(3):
            e = eta1[i, a] - angles[i, a]
            if a == 2:
                e = (e + np.pi) % (2.0 * np.pi) - np.pi
            eps = eta2[i, a] - rates[i, a]
            tau_bar, v[i, a] = _law(code, k[0, a], k[1, a], k[2, a], k[3, a], v[i, a], e, eps, dt)
            torque[i, a] = inertia[a] * (tau_bar - Xi[a] * gyro[a] + Lambda_eta[a] * eta2[i, a] + accelerations[i, a]
                                         - eta3[i, a])


for _name in LAWS:
    register("attitude_controller", _name)(AttitudeController)
