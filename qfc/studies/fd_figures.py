"""The thesis's Figs 13-18 for a set of seeded flights: each seed dashed, the mean over seeds solid,
fault windows (of the first seed's truth) shaded."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from qfc.diagnosers.bounds import Calibration  # noqa: E402
from qfc.diagnosers.reduced_ftsmo import CHANNELS  # noqa: E402
from qfc.metrics import rms_index, windows  # noqa: E402
from qfc.studies.fd_flights import Flight  # noqa: E402
from qfc.studies.figures import save_figure  # noqa: E402

STRIDE = 10  # plot every 10th sample (20 ms)


def _shade(ax, f: Flight) -> None:
    for i in range(4):
        for a, b in windows(f.t, f.gamma[:, i] > 0):
            ax.axvspan(a, b if b is not None else f.t[-1], color="0.85", alpha=0.5, lw=0)


def _curves(ax, t: np.ndarray, ys: list[np.ndarray], label: str) -> None:
    for y in ys:
        ax.plot(t[::STRIDE], y[::STRIDE], "--", lw=0.6, alpha=0.6)
    ax.plot(t[::STRIDE], np.mean(ys, axis=0)[::STRIDE], "k-", lw=1.2, label=label)


def save_figures(flights: list[Flight], cal: Calibration | None, folder: Path, title: str) -> list[Path]:
    """Figs 13-18 into ``folder``; ``cal`` None (the sequential diagnoser, without bounds): Fig. 13 without the
    bounds, Fig. 14's upper panel max_n |mu_n| (not against D)."""
    folder.mkdir(parents=True, exist_ok=True)
    n = min(len(f.t) for f in flights)
    t = flights[0].t[:n]
    f0 = flights[0]
    D = cal.bounds.D if cal is not None else np.ones(4)
    paths = []

    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(9, 9))
    for c, ax in enumerate(axes):
        _shade(ax, f0)
        _curves(ax, t, [f.filtered[:n, c] for f in flights], "mean")
        if cal is not None:
            ax.axhline(D[c], color="r", lw=0.8)
            ax.axhline(-D[c], color="r", lw=0.8)
            ax.axhline(cal.bounds.lower[c], color="b", lw=0.6, ls=":")
            ax.axhline(cal.bounds.upper[c], color="b", lw=0.6, ls=":")
        ax.set_ylabel(f"mu(chi_{CHANNELS[c]})")
    axes[0].set_title(f"Fig. 13: filtered residuals, +-D (red), bounds (41) (blue); {title}")
    axes[-1].set_xlabel("t [s]")
    paths.append(save_figure(fig, folder / "fig13_residuals.png"))

    fig, axes = plt.subplots(2, 1, sharex=True, figsize=(9, 5))
    _shade(axes[0], f0)
    _curves(axes[0], t, [np.max(np.abs(f.filtered[:n]) / D, axis=1) for f in flights], "mean")
    if cal is not None:
        axes[0].axhline(1.0, color="r", lw=0.8)
    axes[0].set_yscale("log")
    axes[0].set_ylabel("max_n |mu_n| / D_n" if cal is not None else "max_n |mu_n|")
    axes[0].set_title(f"Fig. 14: fault detection (40); {title}")
    _shade(axes[1], f0)
    _curves(axes[1], t, [f.detected[:n].astype(float) for f in flights], "fraction of seeds")
    axes[1].set_ylabel("detected")
    axes[1].set_xlabel("t [s]")
    paths.append(save_figure(fig, folder / "fig14_detection.png"))

    fig, axes = plt.subplots(4, 1, sharex=True, figsize=(9, 8))
    for i, ax in enumerate(axes):
        ax.fill_between(t[::STRIDE], 0, (f0.gamma[:n, i] > 0)[::STRIDE], color="0.8", step="post", label="truth")
        _curves(ax, t, [f.alarms[:n, i].astype(float) for f in flights], "fraction of seeds")
        ax.set_ylabel(f"A_{i + 1}")
        ax.set_ylim(-0.1, 1.1)
    axes[0].set_title(f"Fig. 15: fault isolation (Algorithms 1, 2), truth shaded; {title}")
    axes[-1].set_xlabel("t [s]")
    paths.append(save_figure(fig, folder / "fig15_isolation.png"))

    faulty = [i for i in range(4) if np.any(f0.gamma[:n, i] > 0)]
    for i in faulty:
        fig, ax = plt.subplots(figsize=(9, 3.5))
        _curves(ax, t, [f.loe_estimate[:n, i] for f in flights], "mean gamma_hat")
        ax.plot(t[::STRIDE], f0.gamma[:n, i][::STRIDE], "r-", lw=1.0, label="gamma (truth)")
        ax.set_ylabel(f"gamma_{i + 1}")
        ax.set_xlabel("t [s]")
        ax.legend(loc="upper left")
        ax.set_title(f"Figs. 16-17: fault identification, rotor {i + 1}; {title}")
        paths.append(save_figure(fig, folder / f"fig16-17_identification_rotor{i + 1}.png"))

    if faulty:
        fig, axes = plt.subplots(len(faulty), 1, sharex=True, figsize=(9, 2.5 * len(faulty)), squeeze=False)
        for ax, i in zip(axes[:, 0], faulty, strict=True):
            _shade(ax, f0)
            _curves(ax, t, [rms_index(t, f.gamma[:n, i] - f.loe_estimate[:n, i], 1.0) for f in flights], "mean")
            ax.set_ylabel(f"e_{i + 1},RMS")
        axes[0, 0].set_title(f"Fig. 18: LOE error index (48), DeltaT = 1 s; {title}")
        axes[-1, 0].set_xlabel("t [s]")
        paths.append(save_figure(fig, folder / "fig18_loe_error.png"))
    return paths


