"""Ground-truth log of a flight: true state, commanded and delivered thrusts, faults, disturbances.

A CSV file with a header row, written in chunks and flushed at least every ``flush_rows`` rows and on
close, so that a killed plant loses at most one chunk. For evaluation only: the companion never reads it.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

COLUMNS = (
    ["t", "x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r"]
    + [f"T_cmd{i}" for i in range(1, 5)]
    + [f"T_del{i}" for i in range(1, 5)]
    + [f"gamma{i}" for i in range(1, 5)]
    + ["d_x", "d_y", "d_z", "d_phi", "d_theta", "d_psi", "on_ground"]
)


class TruthLog:
    def __init__(self, path: str | Path, flush_rows: int = 500):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = self.path.open("w")
        self._file.write(",".join(COLUMNS) + "\n")
        self._rows = np.empty((flush_rows, len(COLUMNS)))
        self._n = 0
        self.rows_written = 0

    def append(self, row: np.ndarray) -> None:
        self._rows[self._n] = row
        self._n += 1
        if self._n == len(self._rows):
            self.flush()

    def flush(self) -> None:
        if self._n:
            np.savetxt(self._file, self._rows[: self._n], fmt="%.9g", delimiter=",")
            self.rows_written += self._n
            self._n = 0
        self._file.flush()

    def close(self) -> None:
        if not self._file.closed:
            self.flush()
            self._file.close()


def read_truth(path: str | Path) -> dict[str, np.ndarray]:
    """Columns of a truth log by name (empty columns for a flight that never started: a header only)."""
    with Path(path).open() as f:
        names = f.readline().strip().split(",")
        if not f.readline():
            return {name: np.empty(0) for name in names}
    data = np.loadtxt(path, delimiter=",", skiprows=1, ndmin=2)
    return {name: data[:, i] for i, name in enumerate(names)}
