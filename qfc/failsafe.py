"""Pose-loss failsafe of the companion: what it flies while the pose gate (qfc.pose_gate) accepts no pose.

The companion (qfc.loop.Companion) measures how long no pose has been accepted: wall time in real time, sim time
(the stamps of the rejected poses it still answers) in lockstep. Past ``hold_after`` it flies the failsafe law
below from a coasted estimate (the observer integrating its own model with the thrusts it commands,
qfc.loop.FlightStack.hold_step), at its loop rate; past ``land_after`` it lands:

    failsafe_hold   attitude level (phi* = theta* = 0, psi held), u_z = m (g + a_z*) / (cos phi cos theta)
                    with the model's hover terms, a_z* = Lambda_z z' - d_z_hat + k_v (v_d - z'), v_d = -hold
                    descent rate: hover thrust, descending slowly; a loss that begins on the floor (before a
                    take-off, after a landing) stops the rotors instead, and never lands
    failsafe_land   the same with v_d = -land descent rate, down to the floor: a touchdown when the coasted height
                    is within ``touchdown_height`` of it, then the thrusts ramp to zero over ``spin_down_time``
    landed          rotors stopped; stays so (a landed vehicle is not re-armed by poses that come back)

When the gate accepts a pose again the companion flies the mode it had (the supervisor's, which the failsafe
never changed); a vehicle that was already landing asks the supervisor, if there is one, to land from there with
the poses back (or after a gap in the poses that nobody flew: this process was stopped). For ``settle_time``
after that, and then until the diagnosers are quiet but at most ``settle_limit``, the supervisor acts on the
fault picture of before the loss
(qfc.loop.FlightStack.freeze_fault_picture): the diagnosers, which the failsafe did not run, see the jump from the
coasted estimate to the measured pose (3.5 deg of attitude after 0.5 s) as a fault, and a healthy vehicle was
given a failed rotor and crashed. Every transition has a reason in ``events`` (t, mode, reason), which the
companion prints (``[fly t=...] mode failsafe_hold: ...``) and telemetry's ``mode`` key carries
(qfc.ground.mode). The plant's ESC timeout (configs/sitl/, ``command_timeout``) stays the last line.
Settings: the ``[failsafe]`` table of the companion config.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from qfc.config import Section
from qfc.messages import AttitudeReference, Reference, StateEstimate
from qfc.model import QBall2Params

HOLD, LAND, LANDED = "failsafe_hold", "failsafe_land", "landed"
MIN_TILT_COSINE = 0.5  # the thrust's tilt compensation stops at 60 deg


@dataclass(frozen=True)
class FailsafeSettings:
    """The ``[failsafe]`` table."""

    hold_after: float = 0.05  # s without an accepted pose before the hold
    land_after: float = 1.0  # s without an accepted pose before the landing
    hold_descent_rate: float = 0.1  # m/s while holding
    land_descent_rate: float = 0.5  # m/s while landing (blind: the shorter the better)
    velocity_gain: float = 3.0  # 1/s, k_v of the vertical-speed loop on the coasted estimate
    floor: float = 0.0  # m, the floor's height in the world frame (default: [supervisor.landing] floor)
    touchdown_height: float = 0.05  # m above the floor
    spin_down_time: float = 0.5  # s
    settle_time: float = 1.5  # s after the poses return that the supervisor keeps the fault picture of before
    settle_limit: float = 4.0  # s: ... and after settle_time until the diagnosers are quiet, at most this long
    reacquire_time: float = 0.3  # s over which the offset of the coasted estimate to the poses back decays

    @classmethod
    def from_config(cls, s: Section, floor: float = 0.0) -> FailsafeSettings:
        """``floor``: the default of the ``floor`` key (the companion passes its supervisor's landing floor)."""
        s.check_known(set(cls.__dataclass_fields__))
        d = cls()
        hold_after = s.number("hold_after", d.hold_after, lo=0.0, lo_open=True)
        land_after = s.number("land_after", d.land_after, lo=0.0, lo_open=True)
        if land_after < hold_after:
            raise s._fail("land_after", f"must be >= hold_after ({hold_after:g} s), got {land_after:g}")
        settle_time = s.number("settle_time", d.settle_time, lo=0.0)
        return cls(
            hold_after, land_after,
            s.number("hold_descent_rate", d.hold_descent_rate, lo=0.0),
            s.number("land_descent_rate", d.land_descent_rate, lo=0.0, lo_open=True),
            s.number("velocity_gain", d.velocity_gain, lo=0.0, lo_open=True),
            s.number("floor", floor),
            s.number("touchdown_height", d.touchdown_height, lo=0.0, lo_open=True),
            s.number("spin_down_time", d.spin_down_time, lo=0.0, lo_open=True),
            settle_time,
            s.number("settle_limit", max(d.settle_limit, settle_time), lo=settle_time),
            s.number("reacquire_time", d.reacquire_time, lo=0.0),
        )


class PoseLossFailsafe:
    """State and law of the pose-loss failsafe of one vehicle (module docstring).

    ``mode`` is None while poses are accepted, else HOLD, LAND or LANDED; ``reason`` and ``since`` describe the
    last transition (also the recovery), ``events`` lists every one.
    """

    def __init__(self, settings: FailsafeSettings, params: QBall2Params):
        self.s = settings
        self.p = params
        self.mode: str | None = None
        self.reason = ""
        self.since = math.nan  # sim time of the last transition
        self.events: list[tuple[float, str, str]] = []
        self.activations = 0
        self.ticks = 0  # ticks flown by the failsafe law
        self.longest_loss = 0.0  # s
        self._yaw = 0.0
        self._xy = np.zeros(2)
        self._z0 = 0.0  # coasted height where the current descent started
        self._t0 = 0.0  # and when
        self._touchdown = math.nan
        self._grounded = False  # the loss began on the floor: rotors stopped, no take-off, no landing

    @classmethod
    def from_config(cls, s: Section, params: QBall2Params, floor: float = 0.0) -> PoseLossFailsafe:
        return cls(FailsafeSettings.from_config(s, floor), params)

    @property
    def active(self) -> bool:
        return self.mode is not None

    def due(self, lost_for: float) -> bool:
        """True if a loss of ``lost_for`` s is the failsafe's (it is active, or the loss is past hold_after)."""
        return self.mode is not None or lost_for >= self.s.hold_after

    def lost(self, lost_for: float, t: float, est: StateEstimate) -> None:
        """No pose accepted for ``lost_for`` s at sim time t; ``est`` the coasted estimate: the transitions."""
        s = self.s
        self.longest_loss = max(self.longest_loss, lost_for)
        z, vz = float(est.xi1[0, 2]), float(est.xi2[0, 2])
        if self.mode is None:
            if lost_for < s.hold_after:
                return
            self.activations += 1
            self._yaw = float(est.eta1[0, 2])
            self._xy = est.xi1[0, :2].copy()
            self._start_descent(t, z)
            self._grounded = z <= s.floor + s.touchdown_height
            if self._grounded:  # not taking off blind; poses back: the flight goes on
                self._transition(t, HOLD, f"no pose for {lost_for:.3f} s on the floor (z {z:.3f} m): rotors "
                                          f"stopped")
                return
            self._transition(t, HOLD, f"no pose for {lost_for:.3f} s: level, hover thrust, descending "
                                      f"{s.hold_descent_rate:g} m/s from z {z:.2f} m")
        if self.mode == HOLD and lost_for >= s.land_after and not self._grounded:
            self._start_descent(t, z)
            self._transition(t, LAND, f"no pose for {lost_for:.3f} s: landing at {s.land_descent_rate:g} m/s "
                                      f"from z {z:.2f} m (coasted)")
        if self.mode == LAND and z <= s.floor + s.touchdown_height:
            self._touchdown = t
            self._transition(t, LANDED, f"touchdown (coasted z {z:.3f} m, z' {vz:.2f} m/s): rotors spun down "
                                        f"over {s.spin_down_time:g} s")

    def recovered(self, t: float, lost_for: float, back_to: str) -> str | None:
        """A pose was accepted again at sim time t after ``lost_for`` s and the companion flies mode ``back_to``
        again; returns the failsafe mode left (None if none). A landed vehicle stays landed."""
        left = self.mode
        if left is None or left == LANDED:
            return None
        self.mode = None
        self._grounded = False
        self.since = t
        self.reason = f"poses back after {lost_for:.3f} s ({left} ended)"
        self.events.append((t, back_to, self.reason))
        return left

    def references(self, t: float, est: StateEstimate) -> tuple[Reference, AttitudeReference]:
        """The failsafe law at sim time t on the coasted estimate: the reference it flies (for telemetry) and
        the attitude reference and main thrust the attitude controller gets."""
        s, p = self.s, self.p
        rate = 0.0 if self.mode == LANDED else s.land_descent_rate if self.mode == LAND else s.hold_descent_rate
        z_d = max(self._z0 - rate * (t - self._t0), s.floor)
        v_d = -rate if z_d > s.floor else 0.0
        vz = est.xi2[:, 2]
        eta = est.eta1
        tilt = np.maximum(np.cos(eta[:, 0]) * np.cos(eta[:, 1]), MIN_TILT_COSINE)
        a_z = p.Lambda_xi[2] * vz - est.xi3[:, 2] + s.velocity_gain * (v_d - vz)
        thrust = np.maximum(p.mass * (p.g + a_z) / tilt, 0.0)
        zeros = np.zeros((1, 3))
        angles = np.array([[0.0, 0.0, self._yaw]])
        position = np.array([[self._xy[0], self._xy[1], z_d]])
        velocity = np.array([[0.0, 0.0, v_d]])
        ref = Reference(position, velocity, zeros, np.array([self._yaw]), np.zeros(1), np.zeros(1))
        return ref, AttitudeReference(thrust, angles, zeros, zeros)

    def thrust_scale(self, t: float) -> float:
        """1 before the touchdown, then a ramp to 0 over spin_down_time; 0 while holding on the floor."""
        if self._grounded:
            return 0.0
        if math.isnan(self._touchdown):
            return 1.0
        return min(max(1.0 - (t - self._touchdown) / self.s.spin_down_time, 0.0), 1.0)

    def _start_descent(self, t: float, z: float) -> None:
        self._t0, self._z0 = t, z

    def _transition(self, t: float, mode: str, reason: str) -> None:
        self.mode = mode
        self.since = t
        self.reason = reason
        self.events.append((t, mode, reason))
