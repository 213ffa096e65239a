"""Pose plausibility gate: what comes off the wire is checked before it changes any state of the companion.

The companion (qfc.loop.Companion) asks :meth:`PoseGate.check` about each decoded ATT_POS_MOCAP (qfc.wire's
:class:`~qfc.wire.mavlink.Pose`, thesis frames) before the yaw unwrapper, the observer or its own clock see it.
A pose is accepted only if

- every number is finite (``nonfinite``; the wire decoder already drops NaN/inf, the gate checks again);
- its position lies in the configured flight volume, thesis world frame, metres (``outside_volume``);
- its time stamp is within a window of the expected next one (``time_ahead``): in lockstep at most
  ``lockstep_periods_ahead`` periods after the last pose answered (the plant sends the next pose, or a few
  ahead); in real time at most ``time_window`` s after the last accepted stamp plus the wall time since it
  arrived. Late stamps (a plant that stalled and catches up) are not refused here; stamps that do not move
  forward are the companion's ``time_backwards``;
- its jump from the last accepted pose is what the vehicle can physically do in the elapsed (sim) time dt:
  |p - p_last| <= position_noise + max_speed dt + max_acceleration dt^2 / 2 (``position_jump``); the angle between
  the two thrust axes (body z) <= attitude_noise + max_tilt_rate dt and the angle of the whole rotation between
  the two attitudes <= attitude_noise + max_angular_rate dt (``attitude_jump``: the first bounds roll and pitch,
  the second mostly yaw, which spins fast once a rotor is given up). The bounds grow with dt, so tracking is
  re-acquired after a dropout.

A rejected pose changes nothing here (not the last accepted pose, not the clock); it is counted by reason in
``rejected``. In lockstep the companion still answers it from a coasted measurement if it is the next pose
(:meth:`is_next`) and tells the gate with :meth:`answered` (the plant's clock moved on, the last accepted pose
did not); a refused pose stamped further ahead moves no clock. Settings: the ``[pose_gate]``
table of the companion config.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from qfc.config import Section
from qfc.wire.mavlink import Pose

REASONS = ("nonfinite", "outside_volume", "time_ahead", "position_jump", "attitude_jump")


@dataclass(frozen=True)
class PoseGateSettings:
    """The ``[pose_gate]`` table (defaults cover every shipped scenario: tools/pose_gate_audit.py)."""

    volume_min: tuple[float, float, float] = (-10.0, -10.0, -5.0)  # m, thesis world x, y, z
    volume_max: tuple[float, float, float] = (10.0, 10.0, 10.0)  # m
    max_speed: float = 10.0  # m/s the vehicle may have at the last accepted pose
    max_acceleration: float = 40.0  # m/s^2 it may gain on top
    max_tilt_rate: float = 100.0  # rad/s the thrust axis may turn at (full roll torque: 67 rad/s^2)
    max_angular_rate: float = 400.0  # rad/s of the whole rotation (yaw spins once a rotor is given up)
    position_noise: float = 0.01  # m: mocap noise and jitter allowed on top of the motion
    attitude_noise: float = 0.02  # rad
    lockstep_periods_ahead: int = 4  # lockstep: how many periods after the last answered pose a stamp may be
    time_window: float = 0.05  # s, real time: how far past the expected stamp a pose may be

    @classmethod
    def from_config(cls, s: Section) -> PoseGateSettings:
        s.check_known(set(cls.__dataclass_fields__))
        d = cls()
        lo = tuple(s.vector("volume_min", 3, d.volume_min))
        hi = tuple(s.vector("volume_max", 3, d.volume_max))
        if any(a >= b for a, b in zip(lo, hi, strict=True)):
            raise s._fail("volume_max", f"must be above volume_min {list(lo)} on every axis, got {list(hi)}")
        return cls(
            lo, hi,  # type: ignore[arg-type]
            s.number("max_speed", d.max_speed, lo=0.0, lo_open=True),
            s.number("max_acceleration", d.max_acceleration, lo=0.0),
            s.number("max_tilt_rate", d.max_tilt_rate, lo=0.0, lo_open=True),
            s.number("max_angular_rate", d.max_angular_rate, lo=0.0, lo_open=True),
            s.number("position_noise", d.position_noise, lo=0.0),
            s.number("attitude_noise", d.attitude_noise, lo=0.0),
            s.integer("lockstep_periods_ahead", d.lockstep_periods_ahead, lo=1),
            s.number("time_window", d.time_window, lo=0.0, lo_open=True),
        )


def attitude_quaternion(eta1) -> tuple[float, float, float, float]:
    """(w, x, y, z) of the Z-Y-X Euler angles (phi, theta, psi): only the angle between two of them is used."""
    hr, hp, hy = 0.5 * float(eta1[0]), 0.5 * float(eta1[1]), 0.5 * float(eta1[2])
    cr, sr, cp, sp, cy, sy = math.cos(hr), math.sin(hr), math.cos(hp), math.sin(hp), math.cos(hy), math.sin(hy)
    return (cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy, cr * sp * cy + sr * cp * sy,
            cr * cp * sy - sr * sp * cy)


def thrust_axis(q: tuple[float, float, float, float]) -> tuple[float, float, float]:
    """The body z axis in the world frame (third column of the rotation) of a unit quaternion (w, x, y, z)."""
    w, x, y, z = q
    return (2.0 * (x * z + w * y), 2.0 * (y * z - w * x), 1.0 - 2.0 * (x * x + y * y))


def axis_angle(a: tuple[float, float, float], b: tuple[float, float, float]) -> float:
    """Angle (rad, 0..pi) between two unit vectors."""
    cx, cy, cz = a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]
    return math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), a[0] * b[0] + a[1] * b[1] + a[2] * b[2])


def rotation_angle(a: tuple[float, ...], b: tuple[float, ...]) -> float:
    """Angle (rad, 0..pi) of the rotation between two unit quaternions."""
    d = abs(a[0] * b[0] + a[1] * b[1] + a[2] * b[2] + a[3] * b[3])
    return 2.0 * math.atan2(math.sqrt(max(0.0, 1.0 - d * d)), d)


@dataclass(frozen=True)
class AcceptedPose:
    """The last pose the gate let through: its stamp, position, attitude and when it arrived (perf_counter s)."""

    time_usec: int
    position: tuple[float, float, float]
    quaternion: tuple[float, float, float, float]
    received: float


class PoseGate:
    """Plausibility checks of one vehicle's pose stream (module docstring), with counters by reason."""

    def __init__(self, settings: PoseGateSettings, period: float, lockstep: bool):
        self.s = settings
        self.period_usec = int(round(period * 1e6))
        self.lockstep = lockstep
        self.last: AcceptedPose | None = None
        self.clock_usec: int | None = None  # lockstep: the stamp of the last pose answered (accepted or coasted)
        self.accepted = 0
        self.rejected: Counter[str] = Counter()

    @classmethod
    def from_config(cls, s: Section, period: float, lockstep: bool) -> PoseGate:
        return cls(PoseGateSettings.from_config(s), period, lockstep)

    def check(self, pose: Pose, received: float) -> str | None:
        """Why ``pose`` (received at perf_counter time ``received``) is implausible, or None; changes nothing."""
        p = pose.position
        x, y, z = float(p[0]), float(p[1]), float(p[2])
        eta = pose.eta1
        if not all(math.isfinite(v) for v in (x, y, z, float(eta[0]), float(eta[1]), float(eta[2]))):
            return "nonfinite"
        s = self.s
        lo, hi = s.volume_min, s.volume_max
        if not (lo[0] <= x <= hi[0] and lo[1] <= y <= hi[1] and lo[2] <= z <= hi[2]):
            return "outside_volume"
        last = self.last
        if last is None:
            return None
        if self.lockstep:
            clock = self.clock_usec if self.clock_usec is not None else last.time_usec
            if pose.time_usec > clock + s.lockstep_periods_ahead * self.period_usec:
                return "time_ahead"
        elif pose.time_usec > last.time_usec + (received - last.received + s.time_window) * 1e6:
            return "time_ahead"
        dt = max(pose.time_usec - last.time_usec, 0) * 1e-6
        lp = last.position
        jump = math.sqrt((x - lp[0]) ** 2 + (y - lp[1]) ** 2 + (z - lp[2]) ** 2)
        if jump > s.position_noise + s.max_speed * dt + 0.5 * s.max_acceleration * dt * dt:
            return "position_jump"
        q = attitude_quaternion(eta)
        if axis_angle(thrust_axis(q), thrust_axis(last.quaternion)) > s.attitude_noise + s.max_tilt_rate * dt or \
                rotation_angle(q, last.quaternion) > s.attitude_noise + s.max_angular_rate * dt:
            return "attitude_jump"
        return None

    def accept(self, pose: Pose, received: float) -> None:
        """``pose`` passed :meth:`check` and is flown: it becomes the reference of the next checks."""
        p = pose.position
        self.last = AcceptedPose(pose.time_usec, (float(p[0]), float(p[1]), float(p[2])),
                                 attitude_quaternion(pose.eta1), received)
        self.clock_usec = pose.time_usec
        self.accepted += 1

    def reject(self, reason: str) -> None:
        self.rejected[reason] += 1

    def is_next(self, time_usec: int) -> bool:
        """Lockstep: ``time_usec`` is the stamp of the pose after the last one answered (the plant sends its
        poses in order): only such a pose, refused, is answered from a coasted measurement. A refused pose
        stamped further ahead is answered by nobody and moves no clock (the plant sends it again if it was
        its own)."""
        if self.last is None or self.clock_usec is None:
            return False
        return self.clock_usec < time_usec <= self.clock_usec + (3 * self.period_usec) // 2

    def answered(self, time_usec: int) -> None:
        """Lockstep: a rejected pose stamped ``time_usec`` was answered from a coasted measurement."""
        self.clock_usec = time_usec

    def summary(self) -> str:
        return f"accepted={self.accepted} " + " ".join(f"{r}={self.rejected[r]}" for r in REASONS)
