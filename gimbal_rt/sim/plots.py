"""Plots of one simulated run: tracking and pointing, torques, fault estimates.

Owns turning a :class:`gimbal_rt.sim.record.CycleRecord` (and its summary) into PNG figures.
Must not run simulations or read logs (the MCAP-based ``report`` command will feed the same
figures from a log).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from gimbal_rt.model.kinematics import optical_axis_frame0
from gimbal_rt.sim.record import CycleRecord

__all__ = ["plot_run"]


def _pointing_deg(q: np.ndarray, q_ref: np.ndarray) -> np.ndarray:
    out = np.empty(len(q))
    for i in range(len(q)):
        a = optical_axis_frame0(*(float(x) for x in q[i]))
        b = optical_axis_frame0(*(float(x) for x in q_ref[i]))
        c = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
        out[i] = math.degrees(math.acos(max(-1.0, min(1.0, c))))
    return out


def plot_run(record: CycleRecord, summary: dict[str, Any], out: Path,
             stride: int = 10) -> list[Path]:
    """Write tracking.png, torques.png and (with FTC) faults.png into ``out``; return them."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    sl = slice(None, None, stride)
    t = record.t[sl]
    q, q_ref, tau = record.q[sl], record.q_ref[sl], record.tau[sl]
    files: list[Path] = []
    name = summary.get("scenario", "run")

    fig, axes = plt.subplots(4, 1, figsize=(9, 9), sharex=True)
    for i in range(3):
        axes[i].plot(t, q_ref[:, i], "--", label="reference")
        axes[i].plot(t, q[:, i], label="true q")
        axes[i].plot(t, record.q_meas[sl][:, i], ":", lw=0.8, label="sensor")
        axes[i].set_ylabel(f"q{i + 1} (rad)")
        axes[i].grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[3].plot(t, _pointing_deg(q, q_ref))
    axes[3].set(ylabel="pointing error (deg)", xlabel="t (s)")
    axes[3].grid(alpha=0.3)
    pe = summary.get("pointing_error_deg", {})
    fig.suptitle(f"{name}: tracking (pointing RMS {pe.get('rms', float('nan')):.3f} deg, "
                 f"max {pe.get('max', float('nan')):.3f} deg)")
    fig.tight_layout()
    files.append(out / "tracking.png")
    fig.savefig(files[-1], dpi=80)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(9, 3.5))
    for i in range(3):
        ax.plot(t, tau[:, i], label=f"tau{i + 1}")
    ax.set(title=f"{name}: commanded torque", xlabel="t (s)", ylabel="N m")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    files.append(out / "torques.png")
    fig.savefig(files[-1], dpi=80)
    plt.close(fig)

    if "ftc" in summary:
        fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
        for col, (g, f, what) in enumerate((("gamma_q", "offset_q", "position"),
                                            ("gamma_qd", "offset_qd", "velocity"))):
            for i in range(3):
                axes[0, col].plot(t, record.field(g)[sl][:, i], label=f"axis {i + 1}")
                axes[1, col].plot(t, record.field(f)[sl][:, i], label=f"axis {i + 1}")
            axes[0, col].set(title=f"{what} sensor: gain estimate")
            axes[1, col].set(title=f"{what} sensor: offset estimate", xlabel="t (s)")
            for a in axes[:, col]:
                a.grid(alpha=0.3)
        axes[0, 0].legend(fontsize=8)
        fig.suptitle(f"{name}: fault estimates (RLS, Eq 5.3)")
        fig.tight_layout()
        files.append(out / "faults.png")
        fig.savefig(files[-1], dpi=80)
        plt.close(fig)
    return files
