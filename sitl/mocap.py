"""Motion capture as the companion sees it: the true pose, noisy and delayed.

OptiTrack-like: position noise sigma_p (m) per axis, attitude noise sigma_a (rad) per Euler angle, and a
latency rounded up to whole plant steps. ``record(k, ...)`` takes the camera's sample of the true pose at
step k; ``report(k)`` is what reaches the companion at step k, the sample of step max(0, k - delay).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from sitl.noise import NormalStreams


class MotionCapture:
    def __init__(
        self,
        noise: NormalStreams | None,
        step: float,
        position_sigma: float = 0.0,
        attitude_sigma: float = 0.0,
        latency: float = 0.0,
    ):
        """``noise``: the vehicles' streams, ``width`` = 3 per noisy quantity (position, then attitude)."""
        self.noise = noise
        self.position_sigma = position_sigma
        self.attitude_sigma = attitude_sigma
        self.delay_steps = int(np.ceil(latency / step - 1e-9)) if latency > 0 else 0
        self._samples: deque[tuple[int, np.ndarray, np.ndarray]] = deque(maxlen=self.delay_steps + 2)

    @staticmethod
    def noise_width(position_sigma: float, attitude_sigma: float) -> int:
        """Normals per vehicle and sample: 3 for a noisy position, 3 for a noisy attitude."""
        return 3 * (position_sigma > 0) + 3 * (attitude_sigma > 0)

    def record(self, k: int, position: np.ndarray, eta1: np.ndarray) -> None:
        """The camera's noisy sample of the true pose ((N, 3), (N, 3)) at step k."""
        p = position.copy()
        e = eta1.copy()
        if self.noise is not None and self.noise.width:
            draw = self.noise.draw()
            if self.position_sigma > 0:
                p = p + self.position_sigma * draw[:, :3]
            if self.attitude_sigma > 0:
                e = e + self.attitude_sigma * draw[:, -3:]
        self._samples.append((k, p, e))

    def report(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The pose that reaches the companion at step k."""
        want = max(0, k - self.delay_steps)
        for index, p, e in self._samples:
            if index == want:
                return p, e
        raise LookupError(f"mocap sample of step {want} is not recorded (have "
                          f"{[s[0] for s in self._samples]})")
