"""Random numbers of a batch of simulated vehicles, each vehicle with its own streams.

A batch flight (qfc.studies.batch) flies N vehicles with seeds s_0 .. s_{N-1} in one plant; row i must be the
single flight of seed s_i. Each vehicle therefore keeps its own generator per stream (numpy's default
generator seeded with ``[seed, stream]``), and :class:`NormalStreams` hands out, per call, the next ``width``
standard normals of every vehicle's generator as one (N, width) array. It draws them in blocks (one call per
vehicle every ``block`` calls, not one per vehicle and call): numpy's generators give the same sequence for
one call of (block, width) as for ``block`` calls of ``width``, so a block changes no number.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

BLOCK = 256  # draws per vehicle and refill


class NormalStreams:
    """Per-vehicle standard-normal streams of ``width`` numbers per draw (module docstring)."""

    def __init__(self, seeds: Sequence[int], stream: int, width: int, block: int = BLOCK):
        self.generators = [np.random.default_rng([int(s), stream]) for s in seeds]
        self.width = width
        self.block = block
        self._buffer = np.empty((len(self.generators), block, width))
        self._next = block  # index of the next unused draw in the buffer

    def draw(self) -> np.ndarray:
        """The next ``width`` normals of every vehicle, (N, width)."""
        if self._next == self.block:
            for i, g in enumerate(self.generators):
                self._buffer[i] = g.standard_normal((self.block, self.width))
            self._next = 0
        out = self._buffer[:, self._next].copy()  # the buffer is refilled in place
        self._next += 1
        return out
