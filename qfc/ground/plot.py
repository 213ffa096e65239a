"""``qfc plot FILE.mcap``: thesis-style PNG figures from a ``qfc record`` recording.

positions.png (x, y, z against the references, with the plant's truth when it was recorded), trajectory.png
(3-D path against the reference helix), angles.png (phi, theta, psi against phi*, theta*, psi_d), thrusts.png
(T1..T4 and T_max), rms.png (the RMS index (21) of e_x, e_y, e_z, ||e_xi||, e_psi; its min/mean/max table
from t0 on is printed, as Table 5), and, when a diagnoser published them, residuals.png (the test functions
mu(chi3) against +-D (40)) and alarms.png (alarms A_i and LOE estimates against the true LOE).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from qfc.ground.record import read_recording
from qfc.metrics import format_table, index_table
from qfc.studies.figures import pyplot, save_figure

ROTOR_COLORS = ("tab:blue", "tab:orange", "tab:green", "tab:red")


def _series(samples: list[dict[str, Any]], field: str) -> tuple[np.ndarray, np.ndarray]:
    """(t, values) of one field, sorted by t, duplicates (same seq) removed."""
    rows = {}
    for s in samples:
        if field in s and s[field] is not None:
            rows[s.get("seq", len(rows))] = (s["t"], s[field])
    items = sorted(rows.values(), key=lambda r: r[0])
    if not items:
        return np.zeros(0), np.zeros((0,))
    t = np.array([r[0] for r in items], dtype=float)
    v = np.array([r[1] for r in items], dtype=float)
    return t, v


def tracking_errors(samples: dict[str, list[dict[str, Any]]]) -> tuple[np.ndarray, dict[str, np.ndarray], str]:
    """Errors against the recorded reference: from the plant's truth when recorded, else the measured pose."""
    tr, ref_p = _series(samples.get("reference", []), "position")
    _, ref_yaw = _series(samples.get("reference", []), "yaw")
    source = "truth" if samples.get("truth") else "state"
    t, pos = _series(samples.get(source, []), "position")
    _, att = _series(samples.get(source, []), "attitude")
    if len(t) < 2 or len(tr) < 2:
        raise ValueError("the recording has too few state/reference samples for tracking errors")
    inside = (t >= tr[0]) & (t <= tr[-1])
    t, pos, att = t[inside], pos[inside], att[inside]
    ref = np.column_stack([np.interp(t, tr, ref_p[:, k]) for k in range(3)])
    e = pos - ref
    epsi = np.angle(np.exp(1j * (att[:, 2] - np.interp(t, tr, ref_yaw))))
    return t, {"x": e[:, 0], "y": e[:, 1], "z": e[:, 2], "xi": np.linalg.norm(e, axis=1), "psi": epsi}, source


def run_plot(recording: Path, out: Path | None = None, t0: float = 5.0) -> int:
    plt = pyplot()

    samples, meta = read_recording(recording)
    out = out or recording.with_name(recording.stem + "-plots")
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []

    def save(fig, name: str) -> None:
        written.append(save_figure(fig, out / name))

    ts, pos = _series(samples.get("state", []), "position")
    tr, ref = _series(samples.get("reference", []), "position")
    tt, truth_pos = _series(samples.get("truth", []), "position")
    if len(ts) == 0:
        print(f"qfc plot: {recording} holds no qfc/<vehicle>/state samples")
        return 1

    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(8, 7))
    for k, (ax, name) in enumerate(zip(axes, ("x", "y", "z"), strict=True)):
        ax.plot(ts, pos[:, k], label=f"{name} (measured)", lw=1.0)
        if len(tr):
            ax.plot(tr, ref[:, k], "--", label=f"{name}_d (reference)", lw=1.0)
        if len(tt):
            ax.plot(tt, truth_pos[:, k], ":", label=f"{name} (truth)", lw=1.0)
        ax.set_ylabel(f"{name} [m]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title("Position against the reference")
    save(fig, "positions.png")

    fig = plt.figure(figsize=(7, 6))
    ax3 = fig.add_subplot(projection="3d")
    ax3.plot(pos[:, 0], pos[:, 1], pos[:, 2], lw=1.0, label="measured")
    if len(tr):
        ax3.plot(ref[:, 0], ref[:, 1], ref[:, 2], "--", lw=1.0, label="reference")
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    ax3.legend()
    ax3.set_title("Trajectory")
    save(fig, "trajectory.png")

    _, att = _series(samples.get("state", []), "attitude")
    tra, att_ref = _series(samples.get("reference", []), "attitude")
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(8, 7))
    for k, (ax, name) in enumerate(zip(axes, ("phi", "theta", "psi"), strict=True)):
        ax.plot(ts, np.degrees(att[:, k]), label=name, lw=1.0)
        if len(tra):
            ax.plot(tra, np.degrees(att_ref[:, k]), "--", label=f"{name}* (reference)", lw=1.0)
        ax.set_ylabel(f"{name} [deg]")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper right", fontsize=7)
    axes[-1].set_xlabel("t [s]")
    axes[0].set_title("Attitude against the reference")
    save(fig, "angles.png")

    tth, thrust = _series(samples.get("thrust", []), "thrust")
    if len(tth):
        t_max = samples["thrust"][-1].get("t_max")
        fig, ax = plt.subplots(figsize=(8, 4))
        for i in range(4):
            ax.plot(tth, thrust[:, i], lw=0.8, color=ROTOR_COLORS[i], label=f"T{i + 1}")
        if t_max:
            ax.axhline(t_max, color="k", ls=":", lw=0.8, label="T_max")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("thrust [N]")
        ax.set_title("Rotor thrust commands")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7, ncol=5)
        save(fig, "thrusts.png")

    table = None
    try:
        t_err, errors, source = tracking_errors(samples)
        if t_err[-1] > t0:
            table = index_table(t_err, errors, t0=t0)
        from qfc.metrics import rms_index

        fig, axes = plt.subplots(5, 1, sharex=True, figsize=(8, 9))
        for ax, (name, e) in zip(axes, errors.items(), strict=True):
            ax.plot(t_err, rms_index(t_err, e), lw=1.0)
            ax.set_ylabel(f"{name} RMS [{'rad' if name == 'psi' else 'm'}]", fontsize=8)
            ax.grid(True, alpha=0.3)
        axes[0].set_title(f"RMS index (21), window 2 s, from the {source} against the recorded reference")
        axes[-1].set_xlabel("t [s]")
        save(fig, "rms.png")
    except ValueError as exc:
        print(f"qfc plot: no RMS index: {exc}")

    tres, mu = _series(samples.get("residuals", []), "filtered")
    if len(tres):
        thresholds = next((s.get("thresholds") for s in reversed(samples["residuals"]) if s.get("thresholds")),
                          None)
        fig, axes = plt.subplots(4, 1, sharex=True, figsize=(8, 8))
        for k, (ax, ch) in enumerate(zip(axes, ("z", "phi", "theta", "psi"), strict=True)):
            ax.plot(tres, mu[:, k], lw=0.8, label=f"mu(chi3_{ch})")
            if thresholds:
                ax.axhline(thresholds[k], color="r", ls="--", lw=0.8, label="+-D (40)")
                ax.axhline(-thresholds[k], color="r", ls="--", lw=0.8)
            ax.set_ylabel(ch)
            ax.grid(True, alpha=0.3)
            ax.legend(loc="upper right", fontsize=7)
        axes[0].set_title("Residual test functions against the detection threshold")
        axes[-1].set_xlabel("t [s]")
        save(fig, "residuals.png")
    tfd, alarms = _series(samples.get("fd", []), "alarms")
    if len(tfd):
        _, loe_hat = _series(samples["fd"], "loe_estimate")
        _, loe_true = _series(samples.get("truth", []), "loe")
        fig, axes = plt.subplots(2, 1, sharex=True, figsize=(8, 6))
        for i in range(4):
            axes[0].step(tfd, alarms[:, i] * (1 - 0.05 * i), where="post", color=ROTOR_COLORS[i], label=f"A{i + 1}")
            axes[1].plot(tfd, loe_hat[:, i], color=ROTOR_COLORS[i], lw=1.0, label=f"gamma_hat{i + 1}")
            if len(tt) and len(loe_true):
                axes[1].plot(tt, loe_true[:, i], ":", color=ROTOR_COLORS[i], lw=1.0, label=f"gamma{i + 1} (truth)")
        axes[0].set_ylabel("alarm")
        axes[1].set_ylabel("LOE")
        axes[1].set_xlabel("t [s]")
        for ax in axes:
            ax.grid(True, alpha=0.3)
            ax.legend(fontsize=7, ncol=4)
        axes[0].set_title("Rotor alarms and LOE estimates")
        save(fig, "alarms.png")
    elif not len(tres):
        print("qfc plot: no /fd or /residuals in the recording (no diagnoser): no residuals.png, alarms.png")

    if table is not None:
        print(format_table(table, f"RMS index (21) from t0 = {t0:g} s ({recording.name})"))
    summary = meta.get("summary", {})
    if summary:
        gaps = sum(s.get("gaps", 0) for s in summary.values())
        print(f"recording: {sum(s.get('samples', 0) for s in summary.values())} samples, {gaps} sequence gaps")
    for path in written:
        print(f"wrote {path}")
    return 0
