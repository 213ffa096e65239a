"""Motion capture and its link as the companion sees them: the true pose, noisy, late, sometimes lost or wrong.

OptiTrack-like: position noise sigma_p (m) per axis, attitude noise sigma_a (rad) per Euler angle, and a
latency rounded up to whole plant steps. ``record(k, ...)`` takes the camera's sample of the true pose at
step k; ``report(k)`` is what reaches the companion at step k, ``delivered(k)`` whether anything new reached it.

Without the link effects below, the frame of step k is the sample of step max(0, k - delay) and every frame is
delivered. With them (each off by default, each with its own random streams):

- latency jitter: sample j's latency is latency + jitter (2 u_j - 1), u_j ~ U[0, 1) (uniform within +-jitter
  around the mean: an assumption, Wi-Fi's delay has a longer tail), rounded up to whole steps d_j; it arrives at
  step j + d_j. The receiver keeps the newest sample that has arrived: a step at which none newer than the last
  one arrived delivers nothing, and a sample overtaken by a newer one is never delivered.
- dropped frames (:class:`GilbertElliott`): the frame that would be delivered at a step is lost while the
  link is in its bad state.
- outliers (:class:`MarkerSwaps`): a sample off by a few centimetres (a marker swap), for that sample only.

A frame that is not delivered is not sent (sitl.server) and ``report`` gives the last delivered pose again
(a consumer that ignores ``delivered`` sees the pose stand still).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from qfc.jit import kernel
from sitl.noise import NormalStreams, UniformStreams


class GilbertElliott:
    """Bursty frame loss: a two-state Markov chain per vehicle (Gilbert, Bell Syst. Tech. J. 39, 1960; Elliott,
    ibid. 42, 1963) with loss probability 0 in the good state and 1 in the bad one (Gilbert's special case).

    Per frame, good -> bad with probability p = rate / ((1 - rate) burst), bad -> good with q = 1 / burst: the
    stationary loss rate is p / (p + q) = ``rate`` and a burst lasts a geometric number of frames with mean
    ``burst``. The chain starts good. ``step()`` moves it one frame on and says which vehicles lose that frame.
    """

    def __init__(self, uniforms: UniformStreams, rate: float, burst: float):
        reason = self.check(rate, burst)
        if reason:
            raise ValueError(reason)
        self.uniforms = uniforms  # width 1
        self.rate, self.burst = rate, burst
        self.p_bad = rate / ((1.0 - rate) * burst)
        self.p_good = 1.0 / burst
        self.bad = np.zeros(len(uniforms.generators), dtype=bool)

    @staticmethod
    def check(rate: float, burst: float) -> str | None:
        if not 0.0 <= rate < 1.0:
            return f"drop rate must be in [0, 1), got {rate:g}"
        if burst < 1.0:
            return f"mean burst length must be >= 1 frame, got {burst:g}"
        if rate > burst / (burst + 1.0):
            return f"a drop rate of {rate:g} needs bursts of at least {rate / (1.0 - rate):.3g} frames"
        return None

    def step(self) -> np.ndarray:
        u = self.uniforms.draw()[:, 0]
        self.bad = np.where(self.bad, u >= self.p_good, u < self.p_bad)
        return self.bad.copy()


class MarkerSwaps:
    """Outliers: with probability ``rate`` per sample, the sample's position is off by ``distance`` (m) in a
    uniformly random direction and its Euler angles by ``angle`` (rad) along a random direction: what a
    swapped or ghost marker does to a rigid body's fit for one frame. Figures: an assumption (the marker
    spacing of a small rigid body is a few centimetres)."""

    def __init__(self, uniforms: UniformStreams, directions: NormalStreams, rate: float, distance: float,
                 angle: float):
        self.uniforms = uniforms  # width 1
        self.directions = directions  # width 6
        self.rate, self.distance, self.angle = rate, distance, angle
        self.count = np.zeros(len(uniforms.generators), dtype=int)

    def apply(self, position: np.ndarray, eta1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        hit = self.uniforms.draw()[:, 0] < self.rate
        d = self.directions.draw()
        if not hit.any():
            return position, eta1
        self.count += hit
        dp = d[:, :3] / np.linalg.norm(d[:, :3], axis=1, keepdims=True)
        de = d[:, 3:] / np.linalg.norm(d[:, 3:], axis=1, keepdims=True)
        h = hit[:, None]
        return position + h * self.distance * dp, eta1 + h * self.angle * de


class MotionCapture:
    def __init__(
        self,
        noise: NormalStreams | None,
        step: float,
        position_sigma: float = 0.0,
        attitude_sigma: float = 0.0,
        latency: float = 0.0,
        jitter: float = 0.0,
        jitter_noise: UniformStreams | None = None,
        drops: GilbertElliott | None = None,
        outliers: MarkerSwaps | None = None,
    ):
        """``noise``: the vehicles' streams, ``width`` = 3 per noisy quantity (position, then attitude);
        ``jitter`` (s) needs ``jitter_noise`` (width 1)."""
        self.noise = noise
        self.step = step
        self.position_sigma = position_sigma
        self.attitude_sigma = attitude_sigma
        self.latency = latency
        self.jitter = jitter if jitter_noise is not None else 0.0
        self.jitter_noise = jitter_noise
        self.drops = drops
        self.outliers = outliers
        self.delay_steps = self._steps(latency - self.jitter)  # the least delay: poses known this far ahead
        self.max_delay_steps = self._steps(latency + self.jitter)
        span = self.max_delay_steps - self.delay_steps
        # The samples a frame can still be made of: the last ``window``, sample k in slot k % window (steps are
        # recorded in order), as arrays (allocated at the first sample, when N is known).
        self.window = span + 2
        self._index = np.full(self.window, -1)  # the step of each slot's sample, -1: none yet
        self._positions = np.empty((self.window, 0, 3))  # (window, N, 3)
        self._etas = np.empty((self.window, 0, 3))
        self._arrivals = np.empty((self.window, 0), dtype=np.int64)  # (window, N): the step each sample arrives at
        self._frames: deque[tuple[int, np.ndarray, np.ndarray, np.ndarray]] = deque(maxlen=self.delay_steps + 2)
        self._resolved = -1  # the last step whose frame is known
        self._newest: np.ndarray | None = None  # (N,) index of the newest sample that arrived (delivered or not)
        self._held: tuple[np.ndarray, np.ndarray] | None = None  # the last delivered pose
        self._kept = np.zeros(0, dtype=np.bool_)  # (N,) no frame dropped: the drops of a link without them
        self.sent = 0  # vehicle-frames delivered
        self.lost = 0  # vehicle-frames not delivered (dropped, or nothing new arrived)

    def _steps(self, latency: float) -> int:
        return int(np.ceil(latency / self.step - 1e-9)) if latency > 0 else 0

    @property
    def lossy(self) -> bool:
        """Frames can go undelivered (jitter or drops)."""
        return self.jitter > 0 or self.drops is not None

    @staticmethod
    def noise_width(position_sigma: float, attitude_sigma: float) -> int:
        """Normals per vehicle and sample: 3 for a noisy position, 3 for a noisy attitude."""
        return 3 * (position_sigma > 0) + 3 * (attitude_sigma > 0)

    def record(self, k: int, position: np.ndarray, eta1: np.ndarray) -> None:
        """The camera's noisy sample of the true pose ((N, 3), (N, 3)) at step k; resolves the frames of the
        steps up to k + delay_steps (no later sample can reach them)."""
        p, e = position, eta1  # read only: the sample is copied into its slot
        if self.noise is not None and self.noise.width:
            draw = self.noise.draw()
            if self.position_sigma > 0:
                p = p + self.position_sigma * draw[:, :3]
            if self.attitude_sigma > 0:
                e = e + self.attitude_sigma * draw[:, -3:]
        if self.outliers is not None:
            p, e = self.outliers.apply(p, e)
        n = len(p)
        if self.jitter > 0:
            u = self.jitter_noise.draw()[:, 0]
            late = np.ceil((self.latency + self.jitter * (2.0 * u - 1.0)) / self.step - 1e-9).astype(int)
            arrival = k + np.minimum(np.maximum(late, self.delay_steps), self.max_delay_steps)  # np.clip's numbers
        else:
            arrival = k + self.delay_steps
        if self._positions.shape[1] != n:
            self._positions = np.empty((self.window, n, 3))
            self._etas = np.empty((self.window, n, 3))
            self._arrivals = np.empty((self.window, n), dtype=np.int64)
        slot = k % self.window
        self._index[slot] = k
        self._positions[slot] = p
        self._etas[slot] = e
        self._arrivals[slot] = arrival
        for m in range(self._resolved + 1, k + self.delay_steps + 1):
            self._frames.append((m, *self._resolve(m, n)))
        self._resolved = k + self.delay_steps

    def _resolve(self, m: int, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(position, eta1, delivered) of the frame of step m."""
        if not self.lossy:  # one sample per step, in order: the sample of step max(0, m - delay)
            want = max(0, m - self.delay_steps)
            slot = want % self.window
            if self._index[slot] != want:
                raise LookupError(f"mocap sample of step {want} is not recorded")
            return self._positions[slot].copy(), self._etas[slot].copy(), np.ones(n, dtype=bool)
        if self._newest is None:
            self._newest = np.full(n, -1)
            oldest = int(self._index[self._index >= 0].min()) % self.window
            self._held = (self._positions[oldest].copy(), self._etas[oldest].copy())
        if self.drops is not None:
            lost = self.drops.step()
        else:
            if len(self._kept) != n:
                self._kept = np.zeros(n, dtype=np.bool_)
            lost = self._kept
        held_p, held_e = self._held
        p, e, delivered = _lossy_frame(m, self._index, self._arrivals, self._positions, self._etas, lost,
                                       self._newest, held_p, held_e)
        sent = int(np.count_nonzero(delivered))
        self.sent += sent
        self.lost += n - sent
        return p, e, delivered

    def _frame(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        for index, p, e, delivered in self._frames:
            if index == k:
                return p, e, delivered
        raise LookupError(f"mocap frame of step {k} is not resolved (have {[f[0] for f in self._frames]})")

    def report(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The pose that reaches the companion at step k (the last delivered one where ``delivered(k)`` is
        False)."""
        p, e, _ = self._frame(k)
        return p, e

    def delivered(self, k: int) -> np.ndarray:
        """(N,) bool: a new frame reaches the companion at step k."""
        return self._frame(k)[2]


@kernel
def _lossy_frame(m, index, arrivals, positions, etas, lost, newest, held_p, held_e):  # pragma: no cover - compiled
    """The frame of step m over a link with effects (module docstring), per vehicle v: the newest sample that has
    arrived by m (the largest step index[w] of the slots w with arrivals[w, v] <= m; before any has arrived, the
    oldest sample kept) is delivered if it is newer than ``newest[v]`` (or none has arrived yet) and the frame is
    not ``lost[v]``; a frame not delivered repeats the last delivered pose (held_p, held_e). Updates ``newest``
    and the held pose in place; returns (position (N, 3), eta1 (N, 3), delivered (N,)), new arrays."""
    n = arrivals.shape[1]
    position = np.empty((n, 3))
    eta1 = np.empty((n, 3))
    delivered = np.empty(n, dtype=np.bool_)
    oldest = -1
    for w in range(index.shape[0]):
        if index[w] >= 0 and (oldest < 0 or index[w] < index[oldest]):
            oldest = w
    for v in range(n):
        slot = -1
        for w in range(index.shape[0]):
            if index[w] >= 0 and arrivals[w, v] <= m and (slot < 0 or index[w] > index[slot]):
                slot = w
        fresh = slot < 0 or index[slot] > newest[v]
        if slot >= 0:
            newest[v] = max(newest[v], index[slot])
        else:
            slot = oldest  # before the first sample arrives the sample of step 0 is repeated
        delivered[v] = fresh and not lost[v]
        for c in range(3):
            if delivered[v]:
                held_p[v, c] = positions[slot, v, c]
                held_e[v, c] = etas[slot, v, c]
            position[v, c] = held_p[v, c]
            eta1[v, c] = held_e[v, c]
    return position, eta1, delivered
