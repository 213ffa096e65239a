"""Re-acquisition of an estimator's state after a gap in its measurements.

When the companion itself was stopped (a stalled process, a swapped-out machine) its estimators miss every pose
of the gap. Integrating their model across it in one step is unstable, and clamping the step (what the loop does:
at most 10 periods) leaves them with a stale state: in a 0.29 s stall during which the plant's ESC timeout spun
the rotors down, the FT-SMO still believed the vehicle at rest when it was falling at 1.2 m/s, the controller
reacted late, and the residual observers' third states ramped at their sign rate for a second, until the Ch. 3
diagnoser named a rotor (a false accommodation; after a 0.5 s stall a false rotor failure and a landing).

The estimators instead start again from the measurements, keeping what the gap did not change:

- the first pose after the gap becomes the position (angle) estimate;
- the derivative estimate becomes the slope of the measurements over the next ``samples`` samples (20 ms at the
  loop rate: mocap noise of 0.3 mm / 0.1 deg gives 0.02 m/s / 0.12 rad/s of slope noise), during which the
  estimator steps as usual on its stale derivative;
- the disturbance estimate (the third state) is held over the window: the vehicle's disturbances did not move
  with the companion's clock, and the window's transient would wind it up.

:class:`SlopeWindow` is the bookkeeping every estimator shares.
"""

from __future__ import annotations

import numpy as np

REACQUIRE_WINDOW = 0.02  # s of measurements whose slope re-seeds a derivative estimate after a gap
MIN_SPAN = 0.005  # s: a window shorter than this gives no slope (the derivative estimate is kept)


class SlopeWindow:
    """The anchor sample, and the slope of the measurements from it, over ``samples`` samples after a gap."""

    def __init__(self) -> None:
        self.left = 0  # samples still to come in the window (0: not re-acquiring)
        self.anchor: np.ndarray | None = None
        self.span = 0.0  # s since the anchor

    @property
    def active(self) -> bool:
        return self.left > 0

    def start(self, samples: int) -> None:
        """The next sample is the first after a gap; the slope is taken over the ``samples`` after it."""
        self.left = max(1, int(samples)) + 1
        self.anchor, self.span = None, 0.0

    def step(self, y: np.ndarray, dt: float) -> tuple[str, np.ndarray | None]:
        """Account for sample ``y`` (``dt`` s after the one before): ("anchor", None) for the first sample of the
        window, ("window", None) inside it, ("done", slope) at its last sample."""
        if self.anchor is None:
            self.anchor = np.array(y, dtype=float)
            return "anchor", None
        self.span += dt
        self.left -= 1
        if self.left > 1:
            return "window", None
        self.left = 0
        if self.span < MIN_SPAN:  # stamps that hardly moved (clamped steps): no slope to trust
            return "done", None
        return "done", (np.asarray(y, dtype=float) - self.anchor) / self.span
