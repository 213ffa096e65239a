"""Random numbers of a batch of simulated vehicles, each vehicle with its own streams.

A batch flight (qfc.studies.batch) flies N vehicles with seeds s_0 .. s_{N-1} in one plant; row i must be the
single flight of seed s_i. Each vehicle therefore keeps its own generator per stream (numpy's default
generator seeded with ``[seed, stream]``), and a stream hands out, per call, the next ``width`` numbers of every
vehicle's generator as one (N, width) array: standard normals (:class:`NormalStreams`) or uniforms on [0, 1)
(:class:`UniformStreams`). It draws them in blocks (one call per vehicle every ``block`` calls, not one per
vehicle and call): numpy's generators give the same sequence for one call of (block, width) as for ``block``
calls of ``width``, so a block changes no number.

Every random effect of the plant has its own stream number (sitl.plant), so that switching one effect on or
off changes no number of another.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

BLOCK = 256  # draws per vehicle and refill


class RandomStreams:
    """Per-vehicle streams of ``width`` numbers per draw (module docstring); :meth:`_fill` says which numbers."""

    def __init__(self, seeds: Sequence[int], stream: int, width: int, block: int = BLOCK):
        self.generators = [np.random.default_rng([int(s), stream]) for s in seeds]
        self.width = width
        self.block = block
        self._buffer = np.empty((len(self.generators), block, width))
        self._next = block  # index of the next unused draw in the buffer

    @staticmethod
    def _fill(g: np.random.Generator, out: np.ndarray) -> None:
        """Fill ``out`` (block, width) with g's next numbers (the numbers of one call of that shape)."""
        raise NotImplementedError

    def draw(self) -> np.ndarray:
        """The next ``width`` numbers of every vehicle, (N, width)."""
        if self._next == self.block:
            for i, g in enumerate(self.generators):
                self._fill(g, self._buffer[i])  # in place: no array per vehicle and refill
            self._next = 0
        out = self._buffer[:, self._next].copy()  # the buffer is refilled in place
        self._next += 1
        return out


class NormalStreams(RandomStreams):
    """Standard normals."""

    @staticmethod
    def _fill(g: np.random.Generator, out: np.ndarray) -> None:
        g.standard_normal(out=out)


class UniformStreams(RandomStreams):
    """Uniforms on [0, 1)."""

    @staticmethod
    def _fill(g: np.random.Generator, out: np.ndarray) -> None:
        g.random(out=out)
