"""Named messages between the loop's modules (as PX4's uORB topics): modules read and write these,
never each other's insides. Every array has a leading vehicle axis N.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class Measurement:
    """Pose from the wire in thesis frames; psi unwrapped."""

    t: float
    position: np.ndarray  # (N, 3) xi1
    eta1: np.ndarray  # (N, 3) phi, theta, psi


@dataclass
class Reference:
    """Desired trajectory and its analytic derivatives."""

    position: np.ndarray  # (N, 3) xi_d
    velocity: np.ndarray  # (N, 3)
    acceleration: np.ndarray  # (N, 3)
    yaw: np.ndarray  # (N,) psi_d
    yaw_rate: np.ndarray  # (N,)
    yaw_acceleration: np.ndarray  # (N,)
    # (N,) bool, or None for none: yaw is not tracked (a rotor has failed) and ``yaw``/``yaw_rate`` are the
    # measured psi and the observer's psi' that (66)-(67) use.
    yaw_free: np.ndarray | None = None


@dataclass
class StateEstimate:
    """Output of an observer: states and disturbance identifications (7)."""

    xi1: np.ndarray  # (N, 3) position
    xi2: np.ndarray  # (N, 3) velocity
    xi3: np.ndarray  # (N, 3) d_xi estimate
    eta1: np.ndarray  # (N, 3) angles
    eta2: np.ndarray  # (N, 3) angular rates
    eta3: np.ndarray  # (N, 3) d_eta estimate


@dataclass
class AttitudeReference:
    """Output of the position controller (10): main thrust and desired angles with derivatives."""

    thrust: np.ndarray  # (N,) u_z in N
    angles: np.ndarray  # (N, 3) phi*, theta*, psi_d
    rates: np.ndarray  # (N, 3)
    accelerations: np.ndarray  # (N, 3)


@dataclass
class Wrench:
    """Main thrust and body moments, the input of the mixer (2)."""

    thrust: np.ndarray  # (N,) u_z
    torque: np.ndarray  # (N, 3) tau_phi, tau_theta, tau_psi


@dataclass
class RotorThrusts:
    """Per-rotor thrust commands in N after allocation."""

    thrust: np.ndarray  # (N, 4)
    saturated: np.ndarray  # (N,) bool: the allocation had to give something up


@dataclass
class Diagnosis:
    """Output of a fault diagnoser (Ch. 3), per rotor i = 1..4 in columns 0..3.

    Residual channels are (z, phi, theta, psi) as in (38).
    """

    residuals: np.ndarray  # (N, 4) chi3 of (38)
    filtered: np.ndarray  # (N, 4) moving-average test function mu(chi3)
    detected: np.ndarray  # (N,) bool, detection (40)
    alarms: np.ndarray  # (N, 4) bool, per-rotor alarm A_i (Algorithms 1, 2)
    fault_estimate: np.ndarray  # (N, 4) f_hat (45), N
    loe_estimate: np.ndarray  # (N, 4) gamma_hat_i = f_hat_i / T_i
    loe_interval: np.ndarray | None = None  # (N, 4) half-width of a 95 % confidence interval of gamma_hat_i
    # (0 where no alarm); None: the diagnoser gives none (the thesis's (45))


@dataclass
class FaultEstimate:
    """Output of a fast rotor-fault estimator (the supervisor's first reaction), rotors 1..4 in columns 0..3."""

    unexplained: np.ndarray  # (N, 4) acceleration the healthy model leaves unexplained, per channel (z, phi,
    # theta, psi): disturbance and faults, d - zeta M Gamma T (38), from a filter without a rate limit
    change: np.ndarray  # (N, 4) its change since the fault-free baseline
    loe: np.ndarray  # (N, 4) gamma_hat of the best single/pair fault hypothesis (0 where not in it)
    statistic: np.ndarray  # (N,) likelihood-ratio statistic of that hypothesis against "no fault"
    suspected: np.ndarray  # (N, 4) bool: the hypothesis has held its persistence


@dataclass
class SupervisorDecision:
    """What the supervisor decided this tick, per vehicle: the law and allocation the loop runs."""

    mode: np.ndarray  # (N,) int, index into qfc.supervisor.modes.MODES
    failed_rotor: np.ndarray  # (N,) int: 1..4 for the rotor given up (rotor-failure control), 0 for none
    loe: np.ndarray  # (N, 4) gamma the accommodation compensates (52): T = M^-1 u + f_hat, f_hat = gamma T
    margins: np.ndarray  # (N, 3) constraint margins: (69) for the failed rotor, (71) roll and pitch rates
    reference: Reference  # the reference the position controller flies (the landing spiral while landing)
