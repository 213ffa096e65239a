"""Pose plausibility gate: what comes off the wire is checked before it changes any state of the companion.

The companion (qfc.loop.Companion) asks :meth:`PoseGate.check` about each decoded ATT_POS_MOCAP (qfc.wire's
:class:`~qfc.wire.mavlink.Pose`, thesis frames) before the yaw unwrapper, the observer or its own clock see it.
A pose is accepted only if

- every number is finite (``nonfinite``; the wire decoder already drops NaN/inf, the gate checks again);
- its position lies in the configured flight volume, thesis world frame, metres (``outside_volume``);
- its time stamp is within a window of the expected next one (``time_ahead``): in lockstep at most
  ``lockstep_periods_ahead`` periods after the last pose answered (the plant sends the next pose, or a few
  ahead; one further ahead is held, below, and refused only if it turns out not to be the plant's); in real
  time at most ``time_window`` s after the last accepted stamp plus the wall time since it arrived. Late stamps
  (a plant that stalled and catches up) are not refused here; stamps that do not move forward are the
  companion's ``time_backwards``;
- its jump from the last accepted pose is what the vehicle can physically do in the elapsed (sim) time dt:
  |p - p_last| <= position_noise + max_speed dt + max_acceleration dt^2 / 2 (``position_jump``); the angle between
  the two thrust axes (body z) <= attitude_noise + max_tilt_rate dt and the angle of the whole rotation between
  the two attitudes <= attitude_noise + max_angular_rate dt (``attitude_jump``: the first bounds roll and pitch,
  the second mostly yaw, which spins fast once a rotor is given up). The bounds grow with dt, so tracking is
  re-acquired after a dropout;
- its position is where the companion's observer expects the vehicle (``prediction_jump``; :func:`predict`: its
  estimate one period on, moved on along its velocity estimate over a gap of h s since its last tick):
  |p - p_predicted| <= prediction_noise + prediction_speed_error h + max_acceleration h^2 / 2. The motion bound
  above must allow any speed up to max_speed, 2 cm in one period, so a 3 cm single-frame outlier (a marker swap,
  sitl.mocap) sat at its edge; the observer knows the speed, and every clean pose of the shipped scenarios is
  within a few millimetres of its prediction (docs/realism.md). The check is armed only while the observer
  tracks the poses (the last accepted pose within ARMED_SHARE of the bound of its prediction): an outlier is a
  jump away from a tracked pose, a drift away from the prediction is the model's error (a vehicle held down, a
  wall or the floor the model does not know: the floor stops a vehicle at 4 m/s, the observer does not) and is
  flown. And only one pose in a row is refused for it (or after any refused pose, coasted): a second one is the
  model's error too (a knock) and is flown, and the check waits until a pose is close to its prediction again,
  so it cannot lock the real poses out. Off with ``prediction_noise = 0``, and past PREDICTION_PERIODS periods
  of gap (where the estimators re-acquire anyway).

A rejected pose changes nothing here (not the last accepted pose, not the clock; it only disarms the prediction
check until a pose is close to its prediction again); it is counted by reason in ``rejected``. In
lockstep the companion still answers it from a coasted measurement if it is the next pose
(:meth:`is_next`) and tells the gate with :meth:`answered` (the plant's clock moved on, the last accepted pose
did not).

Lockstep over a lossy link (sitl.mocap: dropped frames, latency jitter): the plant sends only the frames the link
delivers, in order, and waits for the answer to each one it sends, so the pose after a gap is the next pose it
waits on, however far its stamp is from the last one answered. A pose the gate cannot place at once (stamped past
the ``lockstep_periods_ahead`` window, or refused and stamped further ahead than the next period) is held
(:meth:`hold`), unanswered and changing nothing, until the next pose that arrives says whose it is
(:meth:`confirms`): its resend (the plant waits for it) or a pose stamped after it (the plant's stream went on past
it, and the plant sends in order) makes it the plant's, and it is checked again without the time window
(``confirmed``) and flown or coasted; a pose stamped between the clock and it shows that it was not the plant's
next pose (a crafted stamp): it is dropped, counted, and moves no clock. What this does not stop: a sender that
forges both a far-future pose and the one after it (the plant's own address and, with signing, its key).
Settings: the ``[pose_gate]`` table of the companion config.
"""

from __future__ import annotations

import math
from collections import Counter
from dataclasses import dataclass

from qfc.config import Section
from qfc.wire.mavlink import Pose

REASONS = ("nonfinite", "outside_volume", "time_ahead", "position_jump", "attitude_jump", "prediction_jump")
# The prediction is checked only this many periods after the observer's last tick (qfc.loop.GAP_PERIODS: beyond,
# the estimators re-acquire from the poses).
PREDICTION_PERIODS = 10
# The prediction check is armed after a pose within this share of prediction_noise (plus the speed and
# acceleration terms) of its prediction: the observer tracks the poses. A collision with the floor at 4 m/s
# leaves the observer 6 mm off at the first pose and 14 mm at the second (ftc_case1): not armed by the first.
ARMED_SHARE = 0.25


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
    # before it is held until the plant's stream confirms it (a pose after dropped frames: module docstring)
    time_window: float = 0.05  # s, real time: how far past the expected stamp a pose may be
    prediction_noise: float = 0.012  # m a pose may be from the observer's prediction (mocap noise, latency
    # jitter, the observer's error one period on; clean poses: < 8 mm, a marker swap: 3 cm); 0: no such check
    prediction_speed_error: float = 1.0  # m/s: error of the observer's velocity, over the time since its last tick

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
            s.number("prediction_noise", d.prediction_noise, lo=0.0),
            s.number("prediction_speed_error", d.prediction_speed_error, lo=0.0),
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
class Prediction:
    """Where the companion's observer expects the vehicle at a pose's stamp (m, thesis world), and how long after
    its last tick that stamp is (s)."""

    position: tuple[float, float, float]
    horizon: float


def predict(stack, t: float) -> Prediction | None:
    """The observer's predicted position for sim time t (``stack``: a qfc.loop.FlightStack of one vehicle): the
    measurement it would coast on (FlightStack.coasted_measurement: its estimate one period on), moved on along
    its velocity estimate for the rest of a longer gap; None before its first tick or more than
    PREDICTION_PERIODS periods after its last one."""
    if stack.last_t is None:
        return None
    horizon = t - stack.last_t
    period = stack.dt_nominal
    if not 0.0 < horizon <= PREDICTION_PERIODS * period + 1e-9:
        return None
    position = stack.coasted_measurement(t).position[0]
    if getattr(getattr(stack.observer, "hosm", None), "discretization", "euler") != "implicit":
        position = position + (horizon - period) * stack.observer.estimate().xi2[0]  # already one period on
    return Prediction((float(position[0]), float(position[1]), float(position[2])), horizon)


@dataclass(frozen=True)
class HeldPose:
    """Lockstep: a pose the gate could not place at once, and why it was refused (``time_ahead``: its stamp only)."""

    pose: Pose
    reason: str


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
        self.held: HeldPose | None = None  # lockstep: a pose waiting for the plant's stream to confirm it
        self.confirmed = 0  # lockstep: held poses the stream confirmed (poses after a gap of dropped frames)
        self.accepted = 0
        self.rejected: Counter[str] = Counter()
        # The prediction check is armed while the observer tracks the poses: the last accepted pose was within
        # ARMED_SHARE of the bound of its prediction, and the last pose was not refused (module docstring).
        self.prediction_armed = False

    @classmethod
    def from_config(cls, s: Section, period: float, lockstep: bool) -> PoseGate:
        return cls(PoseGateSettings.from_config(s), period, lockstep)

    def check(self, pose: Pose, received: float, confirmed: bool = False,
              predicted: Prediction | None = None) -> str | None:
        """Why ``pose`` (received at perf_counter time ``received``) is implausible, or None; changes nothing.
        ``confirmed``: lockstep, the pose is known to be the plant's next one (:meth:`confirms`, or an in-process
        flight): its stamp is not checked against the window. ``predicted``: where the observer expects the
        vehicle at the pose's stamp (:func:`predict`; None: not checked)."""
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
            if not confirmed and pose.time_usec > clock + s.lockstep_periods_ahead * self.period_usec:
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
        if self.prediction_armed and self.off_prediction(pose, predicted):
            return "prediction_jump"
        return None

    def off_prediction(self, pose: Pose, predicted: Prediction | None, share: float = 1.0) -> bool:
        """``pose`` is further from ``predicted`` than the prediction bound (module docstring) with ``share`` of
        prediction_noise in it; False without a prediction or with the check off."""
        s = self.s
        if predicted is None or s.prediction_noise <= 0:
            return False
        p, pp, h = pose.position, predicted.position, predicted.horizon
        miss = math.sqrt((float(p[0]) - pp[0]) ** 2 + (float(p[1]) - pp[1]) ** 2 + (float(p[2]) - pp[2]) ** 2)
        return miss > share * s.prediction_noise + s.prediction_speed_error * h + 0.5 * s.max_acceleration * h * h

    def accept(self, pose: Pose, received: float, predicted: Prediction | None = None) -> None:
        """``pose`` passed :meth:`check` and is flown: it becomes the reference of the next checks; the prediction
        check is armed for the next pose if this one was close to ``predicted`` (the prediction it was checked
        with; ARMED_SHARE): the observer tracks the poses."""
        p = pose.position
        self.last = AcceptedPose(pose.time_usec, (float(p[0]), float(p[1]), float(p[2])),
                                 attitude_quaternion(pose.eta1), received)
        self.clock_usec = pose.time_usec
        self.accepted += 1
        self.prediction_armed = predicted is not None and not self.off_prediction(pose, predicted, ARMED_SHARE)

    def reject(self, reason: str, answered: bool = True) -> None:
        """Count a refused pose. One the companion answers from a coasted measurement (``answered``; False: a held
        pose dropped as not the plant's, lockstep) disarms the prediction check until a pose is close to its
        prediction again: the observer then ran on its own model (and no two poses in a row are refused for
        prediction_jump)."""
        self.rejected[reason] += 1
        if answered:
            self.prediction_armed = False

    def is_next(self, time_usec: int) -> bool:
        """Lockstep: ``time_usec`` is the stamp of the pose after the last one answered (the plant sends its
        poses in order): such a pose, refused, is answered from a coasted measurement at once. A refused pose
        stamped further ahead is held (:meth:`holds`) and answered only once the plant's stream confirms it; until
        then it moves no clock."""
        if self.last is None or self.clock_usec is None:
            return False
        return self.clock_usec < time_usec <= self.clock_usec + (3 * self.period_usec) // 2

    def answered(self, time_usec: int) -> None:
        """Lockstep: a rejected pose stamped ``time_usec`` was answered from a coasted measurement."""
        self.clock_usec = time_usec

    def holds(self, time_usec: int) -> bool:
        """Lockstep: a pose stamped ``time_usec``, refused, is held rather than dropped (module docstring): the
        gate knows its clock and the stamp is later than the next period (:meth:`is_next`)."""
        return self.lockstep and self.last is not None and self.clock_usec is not None and \
            time_usec > self.clock_usec + (3 * self.period_usec) // 2

    def hold(self, pose: Pose, reason: str) -> None:
        """Lockstep: keep ``pose``, refused for ``reason`` (counted when it is settled: checked again once
        confirmed, counted as ``reason`` if dropped), unanswered until the next pose says whose it is; a pose held
        before is given up (the caller settles it first: :meth:`take_held`)."""
        self.held = HeldPose(pose, reason)

    def take_held(self) -> HeldPose | None:
        """The held pose, if any, no longer held (to be settled with :meth:`confirms`)."""
        held, self.held = self.held, None
        return held

    def confirms(self, held: HeldPose, time_usec: int) -> bool:
        """Lockstep: a pose stamped ``time_usec``, after the clock, arrived while ``held`` was held. The plant sends
        its poses in order and waits for each one it sends: the held pose again (its resend) or a later one means
        the held pose was the plant's next (True: answer it, counted in ``confirmed``); an earlier one means it
        was not (False: drop it)."""
        if time_usec >= held.pose.time_usec:
            self.confirmed += 1
            return True
        return False

    def summary(self) -> str:
        text = f"accepted={self.accepted} " + " ".join(f"{r}={self.rejected[r]}" for r in REASONS)
        return text + (f" held_answered={self.confirmed}" if self.lockstep else "")
