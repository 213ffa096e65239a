"""Performance indices of the thesis, computed from the plant's ground-truth log, and event times of flags.

RMS index (21): F_RMS(t) = ( (1/DeltaT) int_{t-DeltaT}^{t} ||F(s)||^2 ds )^(1/2), DeltaT = 2 s, and its
min / mean / max from the take-off time t_o = 5 s on (Table 5). Averaging over n_t trials follows (20):
the index functions are averaged sample-wise over trials first.
"""

from __future__ import annotations

import numpy as np

from qfc.trajectory import Trajectory

AXES = ("x", "y", "z", "xi", "psi")
LOST_TILT_DEG = 60.0  # deg: past this roll or pitch the vehicle is lost (every report's and qfc campaign's default)


def reference_samples(trajectory: Trajectory, t: np.ndarray) -> np.ndarray:
    """(n, 4): the reference x_d, y_d, z_d, psi_d at the times ``t`` (the same for every vehicle of a batch)."""
    return np.array([np.concatenate([r[0], [r[3]]]) for r in (trajectory.point(ti) for ti in t)])


def tracking_errors(truth: dict[str, np.ndarray], trajectory: Trajectory,
                    reference: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """Per-sample errors e_x, e_y, e_z, ||e_xi|| and e_psi (wrapped to (-pi, pi]) against the reference
    (``reference``: :func:`reference_samples` at truth["t"], where the caller has it already)."""
    ref = reference_samples(trajectory, truth["t"]) if reference is None else reference
    ex, ey, ez = truth["x"] - ref[:, 0], truth["y"] - ref[:, 1], truth["z"] - ref[:, 2]
    epsi = np.angle(np.exp(1j * (truth["psi"] - ref[:, 3])))
    return {"x": ex, "y": ey, "z": ez, "xi": np.sqrt(ex**2 + ey**2 + ez**2), "psi": epsi}


def first_tilt_past(phi: np.ndarray, theta: np.ndarray, tilt_deg: float = LOST_TILT_DEG) -> int | None:
    """Index of the first sample whose |roll| or |pitch| (rad) exceeds ``tilt_deg``; None where none does."""
    over = np.flatnonzero(np.degrees(np.maximum(np.abs(phi), np.abs(theta))) > tilt_deg)
    return int(over[0]) if over.size else None


def rms_index(t: np.ndarray, error: np.ndarray, window: float = 2.0) -> np.ndarray:
    """(21): at each sample t_k, the RMS of the samples in the trailing ``window`` seconds (t_k - window, t_k].

    The window is one of time, not of samples: on a lossy link (dropped or late poses) a fixed sample count
    would span more than ``window`` seconds. Uniform sampling at dt gives the last round(window / dt) samples
    (half a sample of tolerance on the window's edge, so that float round-off in t does not move it)."""
    t = np.asarray(t, dtype=float)
    if len(t) == 0:
        return np.zeros(0)
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 1.0
    sq = np.concatenate([[0.0], np.cumsum(np.asarray(error, dtype=float) ** 2)])
    idx = np.arange(1, len(t) + 1)
    lo = np.minimum(np.searchsorted(t, t - window + 0.5 * dt, side="left"), idx - 1)
    return np.sqrt((sq[idx] - sq[lo]) / (idx - lo))


def index_table(
    t: np.ndarray, errors: dict[str, np.ndarray], t0: float = 5.0, window: float = 2.0
) -> dict[str, dict[str, float]]:
    """min / mean / max of the RMS index (21) after ``t0``, and the plain RMS after ``t0``, per axis."""
    mask = t >= t0
    out = {}
    for axis, e in errors.items():
        idx = rms_index(t, e, window)[mask]
        out[axis] = {
            "min": float(idx.min()), "mean": float(idx.mean()), "max": float(idx.max()),
            "rms": float(np.sqrt(np.mean(e[mask] ** 2))),
        }
    return out


def format_table(table: dict[str, dict[str, float]], title: str = "") -> str:
    lines = [title] if title else []
    lines.append(f"{'axis':<6}{'min(e_RMS)':>12}{'e_RMS-Mean':>12}{'max(e_RMS)':>12}{'RMS':>12}")
    for axis, row in table.items():
        unit = "rad" if axis == "psi" else "m"
        lines.append(f"{axis:<6}{row['min']:>12.5f}{row['mean']:>12.5f}{row['max']:>12.5f}{row['rms']:>12.5f}"
                     f"  {unit}")
    return "\n".join(lines)


def windows(t: np.ndarray, active: np.ndarray) -> list[tuple[float, float | None]]:
    """[start, end) intervals where ``active`` holds; end None if it still holds at the last sample."""
    edges = np.diff(np.concatenate([[0], active.astype(np.int8), [0]]))
    starts = np.flatnonzero(edges == 1)
    ends = np.flatnonzero(edges == -1)
    return [(float(t[s]), float(t[e]) if e < len(t) else None) for s, e in zip(starts, ends, strict=True)]


def first_after(t: np.ndarray, flag: np.ndarray, t0: float, value: bool = True) -> float | None:
    idx = np.flatnonzero((t >= t0) & (flag == value))
    return float(t[idx[0]]) if idx.size else None


def rising(t: np.ndarray, flag: np.ndarray) -> np.ndarray:
    return t[1:][(~flag[:-1]) & flag[1:]]


def falling(t: np.ndarray, flag: np.ndarray) -> np.ndarray:
    return t[1:][flag[:-1] & (~flag[1:])]
