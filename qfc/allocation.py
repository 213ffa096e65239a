"""Allocation: the inverse of the mixer (2) with thrust saturation 0 <= T_i <= T_max.

T = M^-1 (u_z, tau_phi, tau_theta, tau_psi). When that leaves the box, yaw is given up first: the yaw
moment is scaled by the largest alpha in [0, 1] that keeps T0 + alpha dT_psi inside, where T0 carries
thrust, roll and pitch; what is still outside is clipped. ``saturated`` flags the ticks where anything
was given up.

With a supervisor (qfc.supervisor) the allocation also takes, per vehicle and rotor, the effectiveness
e_i = 1 - gamma_i the supervisor accommodates and the rotor it has given up:

- Fault accommodation (52): T = M^-1 u + f_hat with f_hat = Gamma_hat T, the fault on the thrust actually
  commanded (51), so T_i = (M^-1 u)_i / (1 - gamma_hat_i). The allocation works on the thrusts the rotors
  deliver, D = M^-1 u inside 0 <= D_i <= e_i T_max, and commands T_i = D_i / e_i.
  (54a)-(54b) are the same compensation written on the virtual controls (nu and tau raised by the fault's
  wrench M f_hat); it is applied once, here, so that it works under any position or attitude law.
- Rotor failure (Ch. 5, (60)): rotor r's column is gone and yaw is given up, (61)-(62). The three healthy
  rotors deliver (u_z, tau_phi, tau_theta) exactly, D_h = M3^-1 (u_z, tau_phi, tau_theta). The failed rotor is
  commanded ``failed_rotor_thrust``: a real failed
  motor delivers nothing whatever it is sent, and a small command keeps it visible to the diagnoser, so a
  rotor that comes back clears its alarm.

Saturation (``saturation``): "clip" is the plain mixer's rule above; "collective" keeps roll and pitch first,
the collective thrust second and yaw last, as PX4's mixer does: yaw is scaled down until u_z fits, then the
collective is moved to the value nearest u_z that keeps every rotor inside (D = D_moments + c n, n the thrusts
of a unit u_z with no moment), and if no collective fits, roll and pitch are scaled down together until one
does. A rotor that has lost effectiveness has less room, and clipping it takes roll or pitch away exactly
when they are needed; the three-rotor allocation always works this way.
"""

from __future__ import annotations

import numpy as np

from qfc.config import Section
from qfc.jit import kernel
from qfc.messages import RotorThrusts, Wrench
from qfc.model import QBall2Params, mixer_matrix
from qfc.registry import register

HEALTHY = {r: [i for i in range(4) if i != r - 1] for r in range(1, 5)}  # healthy columns without rotor r
SATURATION = ("clip", "collective")


@register("allocation", "inverse_mixer")
class InverseMixer:
    def __init__(self, params: QBall2Params, failed_rotor_thrust: float = 1.0, saturation: str = "clip",
                 lag_horizon: float = 0.0):
        self.T_max = params.T_max
        self.lag_horizon = lag_horizon
        self.M = mixer_matrix(params)
        self.M_inv = np.linalg.inv(self.M)
        self._MinvT = self.M_inv.T
        self.failed_rotor_thrust = failed_rotor_thrust
        self.saturation = saturation
        self._collective4 = self.M_inv[:, 0]
        # Three-rotor inverses of the (u_z, tau_phi, tau_theta) rows, and their collective directions.
        self._three = {r: np.linalg.inv(self.M[:3][:, cols]) for r, cols in HEALTHY.items()}

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, n: int, dt: float) -> InverseMixer:
        s.check_known({"type", "failed_rotor_thrust", "saturation", "lag_horizon"})
        return cls(params, s.number("failed_rotor_thrust", 1.0, lo=0.0, hi=params.T_max),
                   s.string("saturation", "clip", choices=SATURATION), s.number("lag_horizon", 0.0, lo=0.0))

    def step(self, wrench: Wrench, effectiveness: np.ndarray | None = None,
             failed_rotor: np.ndarray | None = None,
             reach: tuple[np.ndarray, np.ndarray] | None = None) -> RotorThrusts:
        """``effectiveness`` (N, 4) in (0, 1] and ``failed_rotor`` (N,) in 0..4 (0: none) come from the
        supervisor; without them this is the plain inverse mixer. ``reach`` (lo, hi), each (N, 4): the healthy
        thrusts the rotors can reach within ``lag_horizon`` (:meth:`qfc.actuators.RotorModel.reachable`), used
        with ``effectiveness`` on four rotors (:meth:`_within_reach`)."""
        if effectiveness is None and failed_rotor is None:
            return self._four(wrench.thrust, wrench.torque, None)
        n = len(wrench.thrust)
        e = np.ones((n, 4)) if effectiveness is None else np.clip(effectiveness, 1e-3, 1.0)
        failed = np.zeros(n, dtype=int) if failed_rotor is None else failed_rotor
        if not failed.any():
            out = self._four(wrench.thrust, wrench.torque, e)
            return out if reach is None else self._within_reach(out, wrench.thrust, e, reach)
        thrust = np.empty((n, 4))
        saturated = np.zeros(n, dtype=bool)
        for r in np.unique(failed):
            rows = np.flatnonzero(failed == r)
            u_z, tau = wrench.thrust[rows], wrench.torque[rows]
            if r == 0:
                out = self._four(u_z, tau, e[rows])
            else:
                out = self._three_rotor(int(r), u_z, tau, e[rows])
            thrust[rows], saturated[rows] = out.thrust, out.saturated
        return RotorThrusts(thrust, saturated)

    def _four(self, u_z: np.ndarray, tau: np.ndarray, e: np.ndarray | None) -> RotorThrusts:
        """All four rotors; delivered-thrust limits e_i T_max when ``e`` is given, commands D_i / e_i
        (:func:`_inverse_mixer`; the collective rule's refit, rare, in :func:`fit_collective`)."""
        n = len(u_z)
        effectiveness = np.ones((n, 4)) if e is None else np.ascontiguousarray(e, dtype=float)
        thrust, outside, moments = np.empty((n, 4)), np.empty(n, dtype=np.bool_), np.empty((n, 4))
        u_z = np.ascontiguousarray(u_z, dtype=float)
        _inverse_mixer(u_z, np.ascontiguousarray(tau, dtype=float), effectiveness, self.M_inv, self.T_max,
                       self.saturation == "clip", thrust, outside, moments)
        if self.saturation != "clip" and np.any(outside):
            rows = np.flatnonzero(outside)
            upper = self.T_max * effectiveness[rows]
            thrust[rows] = fit_collective(moments[rows], self._collective4, upper, u_z[rows]) / effectiveness[rows]
        return RotorThrusts(thrust, outside)

    def _within_reach(self, out: RotorThrusts, u_z: np.ndarray, e: np.ndarray,
                      reach: tuple[np.ndarray, np.ndarray]) -> RotorThrusts:
        """Where the allocation asks a rotor for a delivered thrust its lag cannot reach within the horizon,
        allocate again inside what each rotor can reach, e_i [lo_i, hi_i], by the collective rule (roll and
        pitch first); a rotor held at its lower reach is commanded 0 (it falls as fast as it can), one held at
        its upper reach keeps at least the command the instant allocation gave it (T_max pushed in its place,
        held over the longer steps of a loop that flies only some poses, tipped the vehicle); the others are
        set against what those will deliver, not against what the instant model promised. The case it is for: a rotor
        that lost half its effectiveness, commanded T_max at the first reaction, delivers its new maximum only
        after ~ 1 / omega_r; its partner on the axis was kept as high as the instant model allowed, and the
        pitch or roll the loss started kept building meanwhile."""
        lo, hi = reach
        delivered = out.thrust * e
        lower, upper = e * lo, e * np.minimum(hi, self.T_max)
        rows = np.flatnonzero(np.any((delivered > upper + 1e-9) | (delivered < lower - 1e-9), axis=1))
        if rows.size == 0:
            return out
        moments = delivered[rows] - u_z[rows, None] * self._collective4[None, :]
        fitted = fit_collective(moments, self._collective4, upper[rows], u_z[rows], lower[rows])
        command = fitted / e[rows]
        at_hi = (fitted >= upper[rows] - 1e-9) & (hi[rows] < self.T_max)
        at_lo = (fitted <= lower[rows] + 1e-9) & (lo[rows] > 0.0)
        command = np.where(at_hi, np.maximum(out.thrust[rows], command), np.where(at_lo, 0.0, command))
        thrust = out.thrust.copy()
        thrust[rows] = command
        saturated = out.saturated.copy()
        saturated[rows] = True
        return RotorThrusts(thrust, saturated)

    def _three_rotor(self, rotor: int, u_z: np.ndarray, tau: np.ndarray, e: np.ndarray) -> RotorThrusts:
        """Rotor ``rotor`` given up: (u_z, tau_phi, tau_theta) on the other three, yaw free (61)-(62)."""
        cols = HEALTHY[rotor]
        inv = self._three[rotor]
        upper = self.T_max * e[:, cols]  # (K, 3) delivered-thrust limits of the healthy rotors
        moments = np.column_stack([np.zeros_like(u_z), tau[:, 0], tau[:, 1]]) @ inv.T
        delivered = fit_collective(moments, inv[:, 0], upper, u_z)
        thrust = np.full((len(u_z), 4), self.failed_rotor_thrust)
        thrust[:, cols] = delivered / e[:, cols]
        saturated = np.any(np.abs(delivered - (moments + u_z[:, None] * inv[None, :, 0])) > 1e-9, axis=1)
        return RotorThrusts(thrust, saturated)


@kernel
def _inverse_mixer(u_z, tau, e, M_inv, T_max, clip, thrust, outside, moments):  # pragma: no cover - compiled
    """T = M^-1 (u_z, tau) per vehicle into ``thrust`` (N, 4), inside 0 <= e_i T_i <= e_i T_max (module
    docstring): where it leaves the box, ``outside`` (N,) is set, the yaw moment is scaled by the largest alpha in
    [0, 1] that keeps the delivered thrusts D = base + alpha yaw inside, and ``moments`` (N, 4) receives D less
    its collective part u_z (M^-1)_col (for the caller's collective refit); with ``clip`` what is still outside
    is clipped, else ``thrust`` holds D unclipped. Commands are D / e. Every row on its own (a batch's rows
    never touch each other, to the bit). The two per-vehicle scratch vectors are allocated once per call, not once
    per vehicle (an allocation per vehicle was half the kernel's time at N = 1,000)."""
    base = np.empty(4)
    yaw = np.empty(4)
    for v in range(u_z.shape[0]):
        out = False
        for i in range(4):
            base[i] = M_inv[i, 0] * u_z[v] + M_inv[i, 1] * tau[v, 0] + M_inv[i, 2] * tau[v, 1]
            yaw[i] = tau[v, 2] * M_inv[i, 3]
            total = base[i] + yaw[i]
            if total < 0.0 or total > T_max * e[v, i]:
                out = True
        scale = 1.0
        if out:
            for i in range(4):
                if yaw[i] > 0:
                    scale = min(scale, (T_max * e[v, i] - base[i]) / yaw[i])
                elif yaw[i] < 0:
                    scale = min(scale, (0.0 - base[i]) / yaw[i])
            scale = max(scale, 0.0)
        outside[v] = out
        for i in range(4):
            delivered = base[i] + scale * yaw[i]
            moments[v, i] = base[i] - u_z[v] * M_inv[i, 0] + scale * yaw[i]
            if out and clip:
                delivered = min(max(delivered, 0.0), T_max * e[v, i])
            thrust[v, i] = delivered / e[v, i]


def fit_collective(moments: np.ndarray, n_dir: np.ndarray, upper: np.ndarray, u_z: np.ndarray,
                   lower: np.ndarray | None = None) -> np.ndarray:
    """Thrusts moments + c n inside [lower, upper] (lower 0 if not given) with c nearest u_z; where no c fits,
    the moments are scaled down (bisection on the scale) until one does. Shapes (K, m), (m,), (K, m), (K,)
    -> (K, m). (With lower > 0 a scale may not exist even at 0; the last bisection point is taken then.)"""
    if lower is None:
        lower = np.zeros_like(upper)
    lo, hi = _collective_interval(moments, n_dir, upper, lower)
    bad = lo > hi
    if np.any(bad):
        a_lo, a_hi = np.zeros(bad.sum()), np.ones(bad.sum())
        for _ in range(30):
            mid = 0.5 * (a_lo + a_hi)
            l_, h_ = _collective_interval(mid[:, None] * moments[bad], n_dir, upper[bad], lower[bad])
            ok = l_ <= h_
            a_lo, a_hi = np.where(ok, mid, a_lo), np.where(ok, a_hi, mid)
        moments = moments.copy()
        moments[bad] *= a_lo[:, None]
        lo, hi = _collective_interval(moments, n_dir, upper, lower)
    c = np.minimum(np.maximum(u_z, lo), np.maximum(lo, hi))
    return np.clip(moments + c[:, None] * n_dir[None, :], lower, upper)


def _collective_interval(moments: np.ndarray, n_dir: np.ndarray, upper: np.ndarray,
                         lower: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The collectives c with lower <= moments + c n <= upper for every rotor, as [lo, hi] (lo > hi: none)."""
    lo = np.full(len(moments), -np.inf)
    hi = np.full(len(moments), np.inf)
    for j, nj in enumerate(n_dir):
        if nj > 1e-12:
            lo = np.maximum(lo, (lower[:, j] - moments[:, j]) / nj)
            hi = np.minimum(hi, (upper[:, j] - moments[:, j]) / nj)
        elif nj < -1e-12:
            lo = np.maximum(lo, (upper[:, j] - moments[:, j]) / nj)
            hi = np.minimum(hi, (lower[:, j] - moments[:, j]) / nj)
        else:  # the collective does not move this rotor: its moment share must fit by itself
            out = (moments[:, j] < lower[:, j] - 1e-12) | (moments[:, j] > upper[:, j] + 1e-12)
            lo = np.where(out, np.inf, lo)
            hi = np.where(out, -np.inf, hi)
    return lo, hi
