"""Rigid-body dynamics of the QBall2 (1)-(3) with first-order rotors and ground contact.

State per vehicle, shape (N, 16): xi1 (3), xi2 (3), eta1 (3), eta2 (3), rotor states x (4).
Integrated with classic RK4 over ``substeps`` equal sub-steps per call, so the accuracy does not depend
on the rate at which the controller answers.

The rotors (sitl.rotors.Rotors): by default the thrust itself, T_i' = omega_r (sat(T_cmd_i) - T_i) (Quanser
models the Qball-X4 rotor as a first-order lag, omega_r = 15 rad/s); with ``rotor_bandwidth = None`` the rotor is
ideal (T = sat(T_cmd)); the ``esc`` model lags the rotor speed and gives T = x^2. The delivered thrust is
(1 - gamma_i) g_i T_i (3), g_i the rotor's gain held over a step (its efficiency times the battery's factor,
sitl.plant; 1 by default), times the ground effect's gain at the current height where one is modelled.

The body: by default the nominal parameters; ``body`` (sitl.vehicle.VehicleBody) gives each vehicle its own
mass, inertia, damping, L, K_tau and centre-of-mass offset (its mixer).

Ground contact: the vehicle rests on a floor at z = ``floor`` (0 by default). While it touches the floor and the
net vertical acceleration points down, the floor holds it (no motion). A touchdown (z below the floor after a
sub-step) sets it level on the floor at rest.

The arithmetic is compiled (qfc.jit): one kernel per public method, each a loop over the leading vehicle axis
around the same per-vehicle functions (:func:`_thrusts`, :func:`_rates`, :func:`_rk4`), so that N = 1 in real
time and batches of N = 1,000 run the same code. What differs between rotor models, floors and ground effects is
data, not code: the plant's constant numbers are packed once in ``__init__`` into a per-vehicle body table
(:data:`BODY_SIZE` columns) and one settings vector (:data:`SETTINGS_SIZE`), the rotor model as its code
(sitl.rotors.Rotors.code). The kernels evaluate every expression in the order the numpy formulation of (1)-(3)
did, without fused multiply-adds, so that they give its numbers bit for bit; the mixer's sum over the rotors is
(T_1 m_1 + T_3 m_3) + (T_2 m_2 + T_4 m_4), the order numpy's einsum summed them in.
"""

from __future__ import annotations

import numpy as np

from qfc.jit import contiguous, kernel
from qfc.model import QBall2Params
from sitl.rotors import ROTOR_ESC, ROTOR_IDEAL, GroundEffect, Rotors
from sitl.vehicle import VehicleBody, draw_vehicles

XI1 = slice(0, 3)
XI2 = slice(3, 6)
ETA1 = slice(6, 9)
ETA2 = slice(9, 12)
ROTORS = slice(12, 16)
STATE_SIZE = 16

# Columns of the body table (NB, BODY_SIZE), NB = 1 (one body for every vehicle) or N: the mixer transposed with
# its columns scaled by (1/m, 1/Jx, 1/Jy, 1/Jz) (rows are rotors, 16 numbers row by row), Lambda_xi, Lambda_eta, Xi.
_MIX, _LXI, _LETA, _XI = 0, 16, 19, 22
BODY_SIZE = 25
# Entries of the settings vector.
(_MODEL, _BANDWIDTH, _GROUND, _FLOOR, _EFFECT, _RADIUS, _ROTOR_HEIGHT, _EFFECT_FLOOR, _MIN_HEIGHT, _T_MAX, _G,
 _SUBSTEPS) = range(12)
SETTINGS_SIZE = 12


class QuadrotorDynamics:
    """One integrator for N vehicles; ``step`` advances the state by ``dt``. The settings (body, rotors, floor,
    ground effect, substeps) are packed for the kernels here, once: change them by making another."""

    def __init__(
        self,
        params: QBall2Params,
        rotor_bandwidth: float | None,
        ground: bool,
        substeps: int = 2,
        floor: float = 0.0,
        body: VehicleBody | None = None,
        rotors: Rotors | None = None,
        ground_effect: GroundEffect | None = None,
    ):
        self.p = params
        self.body = body if body is not None else draw_vehicles(params, [0])  # (1, ...) broadcasts over N
        self.M_T = np.swapaxes(self.body.mixer, 1, 2)  # (N, 4, 4): rows are rotors
        self.rotors = rotors if rotors is not None else Rotors(rotor_bandwidth)
        self.rotor_bandwidth = self.rotors.bandwidth
        self.ground = ground
        self.floor = floor
        self.ground_effect = ground_effect
        self.substeps = substeps
        self._Lxi = self.body.Lambda_xi
        self._Leta = self.body.Lambda_eta
        self._Jinv = self.body.J_inv
        self._Xi = self.body.Xi
        scale = np.concatenate([(1.0 / self.body.mass)[:, None], self._Jinv], axis=1)  # (N or 1, 4)
        nb = self.body.n
        self._body = np.ascontiguousarray(np.concatenate(
            [(self.M_T * scale[:, None, :]).reshape(nb, 16), self._Lxi, self._Leta, self._Xi], axis=1))
        ge = ground_effect
        self._settings = np.array([
            self.rotors.code, self.rotors.bandwidth or 0.0, float(ground), floor, float(ge is not None),
            ge.R if ge else 0.0, ge.rotor_height if ge else 0.0, ge.floor if ge else 0.0,
            ge.min_height * ge.R if ge else 0.0, params.T_max, params.g, float(substeps),
        ])
        self._ones: np.ndarray = np.ones((0, 4))  # the rotor gains g = 1 (rotor_gain None), grown as needed

    def _unit_gains(self, n: int) -> np.ndarray:
        """(n, 4) ones: the rotor gains g where ``rotor_gain`` is None (x * 1.0 is x: the numbers of leaving g
        out)."""
        if self._ones.shape[0] != n:
            self._ones = np.ones((n, 4))
        return self._ones

    def _inputs(self, s: np.ndarray, gamma: np.ndarray, d_xi: np.ndarray, d_eta: np.ndarray,
                rotor_gain: np.ndarray | None) -> tuple[np.ndarray, ...]:
        """The kernels' inputs: C-contiguous float arrays with N rows (broadcast where given with fewer)."""
        s = np.ascontiguousarray(s, dtype=float)
        if s.ndim != 2 or s.shape[1] != STATE_SIZE:
            raise ValueError(f"state must be (N, {STATE_SIZE}), got {s.shape}")
        n = s.shape[0]
        if self._body.shape[0] not in (1, n):
            raise ValueError(f"{self._body.shape[0]} vehicle bodies for {n} states")
        gain = self._unit_gains(n) if rotor_gain is None else _rows(rotor_gain, n, 4)
        return s, _rows(gamma, n, 4), gain, _rows(d_xi, n, 3), _rows(d_eta, n, 3)

    def derivative(
        self,
        s: np.ndarray,
        thrust_cmd: np.ndarray,
        gamma: np.ndarray,
        d_xi: np.ndarray,
        d_eta: np.ndarray,
        rotor_gain: np.ndarray | None = None,
    ) -> np.ndarray:
        """ds/dt at state ``s`` (N, 16) with the inputs held (the command as given, not saturated)."""
        s, gamma, gain, d_xi, d_eta = self._inputs(s, gamma, d_xi, d_eta, rotor_gain)
        return _derivative_kernel(s, _rows(thrust_cmd, s.shape[0], 4), gamma, gain, d_xi, d_eta, self._body,
                                  self._settings)

    def delivered(self, s: np.ndarray, gamma: np.ndarray, rotor_gain: np.ndarray | None = None) -> np.ndarray:
        """(N, 4) the thrust each rotor delivers at state ``s``: (1 - gamma) g T (3)."""
        s = np.ascontiguousarray(s, dtype=float)
        n = s.shape[0]
        gain = self._unit_gains(n) if rotor_gain is None else _rows(rotor_gain, n, 4)
        return _delivered_kernel(s, _rows(gamma, n, 4), gain, self._settings)

    def contact(self, s: np.ndarray) -> np.ndarray:
        """(N,) bool: the vehicle touches the floor."""
        return s[:, 2] <= self.floor

    def step(
        self,
        s: np.ndarray,
        thrust_cmd: np.ndarray,
        gamma: np.ndarray,
        d_xi: np.ndarray,
        d_eta: np.ndarray,
        dt: float,
        rotor_gain: np.ndarray | None = None,
    ) -> np.ndarray:
        """Advance (N, 16) state ``s`` by ``dt`` with the command (saturated to [0, T_max]), faults, rotor gains
        and disturbances held; a new array (``s`` is not changed)."""
        s, gamma, gain, d_xi, d_eta = self._inputs(s, gamma, d_xi, d_eta, rotor_gain)
        return _step_kernel(s, _rows(thrust_cmd, s.shape[0], 4), gamma, gain, d_xi, d_eta, float(dt), self._body,
                            self._settings)

    def accelerations(
        self, s: np.ndarray, gamma: np.ndarray, d_xi: np.ndarray, d_eta: np.ndarray,
        rotor_gain: np.ndarray | None = None,
    ) -> np.ndarray:
        """(N, 6) linear and angular accelerations at state ``s`` (for the truth log)."""
        ds = self.derivative(s, self.rotors.thrust(s[:, ROTORS]), gamma, d_xi, d_eta, rotor_gain)
        return np.concatenate([ds[:, XI2], ds[:, ETA2]], axis=1)


def _rows(x: np.ndarray, n: int, width: int) -> np.ndarray:
    """``x`` as a C-contiguous float (n, width) array: itself where it already is one, else broadcast."""
    x = np.ascontiguousarray(x, dtype=float)
    return x if x.shape == (n, width) else contiguous(x, (n, width))


# ---------------------------------------------------------------------------------------------- step kernels
# Per-vehicle functions first, then one kernel per public method. The per-vehicle functions take few arrays (a
# compiled call passes each array with a reference count taken and dropped): one vehicle's held inputs in one
# vector (the _SP.. slots below), its states and rates as rows of one scratch array ``work``.

# Slots of a vehicle's held inputs (HELD_SIZE,): the rotor set-points x_sp (4), the faulty mixer (4 x 4, row i:
# rotor i), d_xi - G (3), d_eta (3), and its body's Lambda_xi (3), Lambda_eta (3) and Xi (3).
_SP, _MX, _ACC, _ANG, _HLXI, _HLETA, _HXI = 0, 4, 20, 23, 26, 29, 32
HELD_SIZE = 35


@kernel
def _thrusts(x0, x1, x2, x3, z, settings):  # pragma: no cover - compiled
    """The healthy rotors' thrusts (T_1, .., T_4) at rotor states x_i and height z: T = x, or x^2 for the esc
    model, times the ground effect's gain 1 / (1 - (R / 4 z_r)^2), z_r = max(z - floor + rotor height,
    min_height R) (sitl.rotors.GroundEffect), where one is modelled."""
    if settings[_MODEL] == ROTOR_ESC:
        x0, x1, x2, x3 = x0 * x0, x1 * x1, x2 * x2, x3 * x3
    if settings[_EFFECT] == 0.0:
        return x0, x1, x2, x3
    zr = z - settings[_EFFECT_FLOOR] + settings[_ROTOR_HEIGHT]
    zr = zr if (zr >= settings[_MIN_HEIGHT] or zr != zr) else settings[_MIN_HEIGHT]  # numpy's maximum
    r = settings[_RADIUS] / (4.0 * zr)
    gain = 1.0 / (1.0 - r * r)
    return x0 * gain, x1 * gain, x2 * gain, x3 * gain


@kernel
def _held_inputs(v, command, gamma, gain, d_xi, d_eta, body, settings, saturate,  # pragma: no cover - compiled
                 held):
    """What vehicle v holds over a step, into ``held`` (HELD_SIZE,): the set-point x_sp of its command c (sqrt(c)
    for the esc model, else c; c saturated to [0, T_max] first where ``saturate``), the faulty mixer
    (1 - gamma_i) g_i M^T_i scaled by (1/m, 1/J) (row i: rotor i), d_xi - G, d_eta and its damping and Xi."""
    b = v if body.shape[0] > 1 else 0
    t_max = settings[_T_MAX]
    for i in range(4):
        c = command[v, i]
        if saturate:  # min(max(c, 0), T_max) as numpy's minimum and maximum give it (a NaN stays NaN)
            c = c if (c >= 0.0 or c != c) else 0.0
            c = c if (c <= t_max or c != c) else t_max
        held[_SP + i] = np.sqrt(c) if settings[_MODEL] == ROTOR_ESC else c
        effective = (1.0 - gamma[v, i]) * gain[v, i]
        for j in range(4):
            held[_MX + 4 * i + j] = effective * body[b, _MIX + 4 * i + j]
    held[_ACC] = d_xi[v, 0] - 0.0
    held[_ACC + 1] = d_xi[v, 1] - 0.0
    held[_ACC + 2] = d_xi[v, 2] - settings[_G]
    for c in range(3):
        held[_ANG + c] = d_eta[v, c]
        held[_HLXI + c] = body[b, _LXI + c]
        held[_HLETA + c] = body[b, _LETA + c]
        held[_HXI + c] = body[b, _XI + c]


@kernel
def _rates(work, src, dst, held, settings):  # pragma: no cover - compiled
    """ds/dt (16,) of one vehicle at the state s = work[src], into work[dst], with its ``held`` inputs:

        xi1' = xi2,   xi2' = g_xi(eta1) u_z/m - G + d_xi - Lambda_xi xi2                                  (1a)
        eta1' = eta2, eta2' = J tau + Xi w_eta(eta2) - Lambda_eta eta2 + d_eta                              (1b)
        (u_z/m, J tau) = sum_i (1 - gamma_i) g_i T_i (M^T_i scaled),  x' = omega_r (x_sp - x)              (2), (3)

    (x' = 0 for ideal rotors). On the floor (z <= floor) with a downward net vertical acceleration, the floor
    holds the body: its 12 rates are 0. The rows are indexed in place (work[src, c]), not taken as views (a view
    costs a reference count taken and dropped: 20 % of the kernel's time at N = 1,000)."""
    t0, t1, t2, t3 = _thrusts(work[src, 12], work[src, 13], work[src, 14], work[src, 15], work[src, 2], settings)
    m = _MX
    # (T_1 m_1 + T_3 m_3) + (T_2 m_2 + T_4 m_4): the order numpy's einsum summed the rotors in (two-lane SIMD)
    w0 = (t0 * held[m] + t2 * held[m + 8]) + (t1 * held[m + 4] + t3 * held[m + 12])
    w1 = (t0 * held[m + 1] + t2 * held[m + 9]) + (t1 * held[m + 5] + t3 * held[m + 13])
    w2 = (t0 * held[m + 2] + t2 * held[m + 10]) + (t1 * held[m + 6] + t3 * held[m + 14])
    w3 = (t0 * held[m + 3] + t2 * held[m + 11]) + (t1 * held[m + 7] + t3 * held[m + 15])
    cphi, sphi = np.cos(work[src, 6]), np.sin(work[src, 6])
    cth, sth = np.cos(work[src, 7]), np.sin(work[src, 7])
    cpsi, spsi = np.cos(work[src, 8]), np.sin(work[src, 8])
    cphi_sth = cphi * sth
    gx = cphi_sth * cpsi + sphi * spsi  # g_xi(eta1): the third column of R
    gy = cphi_sth * spsi - sphi * cpsi
    gz = cphi * cth
    p, q, r = work[src, 9], work[src, 10], work[src, 11]
    for c in range(3):
        work[dst, c] = work[src, 3 + c]
        work[dst, 6 + c] = work[src, 9 + c]
    work[dst, 3] = gx * w0 + held[_ACC] - held[_HLXI] * work[src, 3]
    work[dst, 4] = gy * w0 + held[_ACC + 1] - held[_HLXI + 1] * work[src, 4]
    work[dst, 5] = gz * w0 + held[_ACC + 2] - held[_HLXI + 2] * work[src, 5]
    work[dst, 9] = w1 + held[_HXI] * (q * r) - held[_HLETA] * p + held[_ANG]  # w_eta(eta2) = (q r, p r, p q)
    work[dst, 10] = w2 + held[_HXI + 1] * (p * r) - held[_HLETA + 1] * q + held[_ANG + 1]
    work[dst, 11] = w3 + held[_HXI + 2] * (p * q) - held[_HLETA + 2] * r + held[_ANG + 2]
    ideal = settings[_MODEL] == ROTOR_IDEAL
    bandwidth = settings[_BANDWIDTH]
    for i in range(4):
        work[dst, 12 + i] = 0.0 if ideal else bandwidth * (held[_SP + i] - work[src, 12 + i])
    if settings[_GROUND] != 0.0 and work[src, 2] <= settings[_FLOOR] and work[dst, 5] <= 0.0:
        for c in range(12):
            work[dst, c] = 0.0


@kernel
def _rk4(work, h, held, settings):  # pragma: no cover - compiled
    """One RK4 sub-step of length h of one vehicle's state y = work[0], in place:
    y <- y + h/6 (k1 + 2 k2 + 2 k3 + k4), k1 = f(y), k2 = f(y + h/2 k1), k3 = f(y + h/2 k2), k4 = f(y + h k3)
    (k_j in work[j], the stage's state in work[5]); then a touchdown (z below the floor) sets it level on the
    floor at rest."""
    half = 0.5 * h
    _rates(work, 0, 1, held, settings)
    for c in range(16):
        work[5, c] = work[0, c] + half * work[1, c]
    _rates(work, 5, 2, held, settings)
    for c in range(16):
        work[5, c] = work[0, c] + half * work[2, c]
    _rates(work, 5, 3, held, settings)
    for c in range(16):
        work[5, c] = work[0, c] + h * work[3, c]
    _rates(work, 5, 4, held, settings)
    sixth = h / 6.0
    for c in range(16):
        work[0, c] = work[0, c] + sixth * (work[1, c] + 2.0 * work[2, c] + 2.0 * work[3, c] + work[4, c])
    if settings[_GROUND] != 0.0 and work[0, 2] < settings[_FLOOR]:
        work[0, 2] = settings[_FLOOR]
        for c in range(3, 12):
            if c != 8:  # the yaw stays
                work[0, c] = 0.0


@kernel
def _step_kernel(s, command, gamma, gain, d_xi, d_eta, dt, body, settings):  # pragma: no cover - compiled
    """The state (N, 16) ``dt`` after ``s`` (a new array): per vehicle, the command saturated to [0, T_max]
    (ideal rotors: the rotor states set to it), then ``substeps`` RK4 sub-steps of dt / substeps (:func:`_rk4`)
    with the inputs held (:func:`_held_inputs`)."""
    out = np.empty_like(s)
    substeps = int(settings[_SUBSTEPS])
    h = dt / settings[_SUBSTEPS]
    ideal = settings[_MODEL] == ROTOR_IDEAL
    held = np.empty(HELD_SIZE)
    work = np.empty((6, 16))
    for v in range(s.shape[0]):
        _held_inputs(v, command, gamma, gain, d_xi, d_eta, body, settings, True, held)
        for c in range(16):
            work[0, c] = s[v, c]
        if ideal:
            for i in range(4):
                work[0, 12 + i] = held[_SP + i]
        for _ in range(substeps):
            _rk4(work, h, held, settings)
        for c in range(16):
            out[v, c] = work[0, c]
    return out


@kernel
def _derivative_kernel(s, command, gamma, gain, d_xi, d_eta, body, settings):  # pragma: no cover - compiled
    """ds/dt (N, 16) at ``s`` with the command (not saturated), faults, rotor gains and disturbances held
    (:func:`_rates`)."""
    ds = np.empty_like(s)
    held = np.empty(HELD_SIZE)
    work = np.empty((2, 16))
    for v in range(s.shape[0]):
        _held_inputs(v, command, gamma, gain, d_xi, d_eta, body, settings, False, held)
        for c in range(16):
            work[0, c] = s[v, c]
        _rates(work, 0, 1, held, settings)
        for c in range(16):
            ds[v, c] = work[1, c]
    return ds


@kernel
def _delivered_kernel(s, gamma, gain, settings):  # pragma: no cover - compiled
    """(N, 4) the delivered thrusts (1 - gamma_i) g_i T_i (3), T in ground effect where modelled
    (:func:`_thrusts`)."""
    out = np.empty((s.shape[0], 4))
    for v in range(s.shape[0]):
        thrust = _thrusts(s[v, 12], s[v, 13], s[v, 14], s[v, 15], s[v, 2], settings)
        for i in range(4):
            out[v, i] = ((1.0 - gamma[v, i]) * gain[v, i]) * thrust[i]
    return out
