"""Open-loop studies of the model (thesis 2.3 and 3.1: Fig 2.3-2.5, 3.1, 3.4).

Owns the ``gimbal-rt openloop`` command: sinusoidal and constant torque responses of the full
model, and the full vs decoupled (Eq 3.1) vs simplified (Eq 3.4) comparison for link 2, written
as plots and a JSON file of numbers. Must not be used on the 1 kHz path (it plots).

The thesis gives no amplitudes for these runs; we use tau_i = A_i sin(2 pi f t) with
A = (0.5, 1.5, 0.05) N m, f = 0.5 Hz (a torque that swings each link through about a radian),
and constant tau = (0.5, 1.0, 0.05) N m, which exceeds link 2's peak gravity torque (0.94 N m)
so that link 2 turns over and over, the "erratic" velocity of Fig 2.5.
"""

from __future__ import annotations

import argparse
import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.model.control import decoupled_dynamics, simplified_dynamics
from gimbal_rt.model.dynamics import forward_dynamics

FloatArray = NDArray[np.float64]
Dynamics = Callable[[FloatArray, FloatArray, FloatArray], FloatArray]

SINE_AMPLITUDE = np.array([0.5, 1.5, 0.05])
SINE_HZ = 0.5
CONSTANT_TORQUE = np.array([0.5, 1.0, 0.05])


def simulate(
    dynamics: Dynamics,
    tau_fn: Callable[[float], FloatArray],
    duration: float,
    dt: float = 1e-3,
    q0: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """RK4 (two sub-steps per dt, torque held over dt) of any qdd = f(q, qd, tau).

    Returns times (n,) and states (n, 6) = [q, qd]. Used for the model comparisons, where the
    same scheme for every model keeps the differences those of the models.
    """
    n = int(round(duration / dt))
    x = np.zeros(6) if q0 is None else np.concatenate([q0, np.zeros(3)])
    out = np.empty((n + 1, 6))
    out[0] = x
    h = dt / 2

    def f(s: FloatArray, tau: FloatArray) -> FloatArray:
        return np.concatenate([s[3:], dynamics(s[:3], s[3:], tau)])

    for i in range(n):
        tau = tau_fn(i * dt)
        for _ in range(2):
            k1 = f(x, tau)
            k2 = f(x + h / 2 * k1, tau)
            k3 = f(x + h / 2 * k2, tau)
            k4 = f(x + h * k3, tau)
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        out[i + 1] = x
    times: FloatArray = np.arange(n + 1, dtype=np.float64) * dt
    return times, out


def study(duration: float = 20.0) -> dict[str, Any]:
    """Run the thesis' open-loop experiments; returns the series and the headline numbers."""
    def sine(t: float) -> FloatArray:
        return SINE_AMPLITUDE * math.sin(2 * math.pi * SINE_HZ * t)

    def const(_t: float) -> FloatArray:
        return CONSTANT_TORQUE

    t, sine_full = simulate(forward_dynamics, sine, duration)
    _, const_full = simulate(forward_dynamics, const, duration)
    _, const_dec = simulate(decoupled_dynamics, const, duration)
    _, const_simp = simulate(simplified_dynamics, const, duration)
    v_full = const_full[:, 4]

    def diff(other: FloatArray) -> dict[str, float]:
        d = other[:, 4] - v_full
        return {"max_abs_rad_s": float(np.abs(d).max()), "rms_rad_s": float(np.sqrt(np.mean(d**2))),
                "rms_relative": float(np.sqrt(np.mean(d**2)) / np.sqrt(np.mean(v_full**2)))}

    numbers = {
        "duration_s": duration,
        "sine_torque": {"amplitude_nm": SINE_AMPLITUDE.tolist(), "frequency_hz": SINE_HZ,
                        "q_peak_to_peak_rad": np.ptp(sine_full[:, :3], axis=0).tolist()},
        "constant_torque": {"tau_nm": CONSTANT_TORQUE.tolist(),
                            "qd_final_rad_s": const_full[-1, 3:].tolist(),
                            "qd2_range_rad_s": [float(v_full.min()), float(v_full.max())]},
        "link2_velocity_vs_full": {"decoupled": diff(const_dec), "simplified": diff(const_simp)},
    }
    series = {"t": t, "sine_full": sine_full, "const_full": const_full, "const_dec": const_dec,
              "const_simp": const_simp}
    return {"numbers": numbers, "series": series}


def write_report(result: dict[str, Any], out: Path) -> list[Path]:
    """Plots (PNG) and numbers (JSON) of :func:`study` into ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out.mkdir(parents=True, exist_ok=True)
    s = result["series"]
    t = s["t"]
    files = []
    figures = [
        ("fig2_3_sine_position.png", "q under sinusoidal torque (Fig 2.3)", s["sine_full"], 0,
         "rad"),
        ("fig2_4_sine_velocity.png", "qd under sinusoidal torque (Fig 2.4)", s["sine_full"], 3,
         "rad/s"),
        ("fig2_5_constant_velocity.png", "qd under constant torque (Fig 2.5)", s["const_full"], 3,
         "rad/s"),
    ]
    for name, title, data, col, unit in figures:
        fig, ax = plt.subplots(figsize=(8, 4))
        for i in range(3):
            ax.plot(t, data[:, col + i], label=f"link {i + 1}")
        ax.set(title=title, xlabel="t (s)", ylabel=unit)
        ax.legend()
        ax.grid(alpha=0.3)
        fig.tight_layout()
        fig.savefig(out / name, dpi=90)
        plt.close(fig)
        files.append(out / name)
    fig, ax = plt.subplots(figsize=(8, 4))
    ax.plot(t, s["const_full"][:, 4], label="full (Eq 2.4)")
    ax.plot(t, s["const_dec"][:, 4], "--", label="decoupled (Eq 3.1)")
    ax.plot(t, s["const_simp"][:, 4], ":", label="simplified, constant B^-1 (Eq 3.4)")
    ax.set(title="link 2 velocity under constant torque (Fig 3.1, 3.4)", xlabel="t (s)",
           ylabel="rad/s")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out / "fig3_1_3_4_link2_models.png", dpi=90)
    plt.close(fig)
    files.append(out / "fig3_1_3_4_link2_models.png")
    (out / "openloop.json").write_text(json.dumps(result["numbers"], indent=2) + "\n")
    files.append(out / "openloop.json")
    return files


#: s; the study keeps every step of four runs in memory (about 200 B per step)
MAX_DURATION = 600.0


def run(args: argparse.Namespace) -> int:
    # Checked before the study runs: a bad value or folder costs nothing.
    if not 0 < args.duration <= MAX_DURATION:
        raise ValueError(f"--duration: must be in (0, {MAX_DURATION:g}] s, got {args.duration}")
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: not a folder")
    out.mkdir(parents=True, exist_ok=True)  # OSError (unwritable): one line from gimbal-rt
    result = study(args.duration)
    files = write_report(result, out)
    print(json.dumps(result["numbers"]["link2_velocity_vs_full"], indent=2))
    print(f"open-loop study written to {Path(args.out).resolve()}: "
          + ", ".join(f.name for f in files))
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("openloop", help="open-loop model studies (thesis Fig 2.3-2.5, 3.1, 3.4)")
    p.add_argument("--out", default="out/openloop", help="output folder (default out/openloop)")
    p.add_argument("--duration", type=float, default=20.0, help="simulated seconds (default 20)")
    p.set_defaults(func=run)
