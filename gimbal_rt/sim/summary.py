"""The summary of a run (DESIGN.md "Summary"), accumulated chunk by chunk from the record.

Owns :class:`Metrics`: cycles, deadline misses (0 in lockstep), real-time factor, pointing error
(angle between the optical axis at the true state and at the reference state), per-axis step
metrics (overshoot and 2 % settling time of the last [[setpoint]] step, when the run is a pure
setpoint run), RMS tracking error and peak torque, the goals' results and the FTC estimates.
Memory does not grow with the run length: :meth:`Metrics.update` folds a block of rows into
running sums. Must not run the loop or write files.
"""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drive_emulator.sensors import GimbalSensors
from gimbal_rt.model import GimbalParams
from gimbal_rt.model.kinematics import optical_axis_frame0
from gimbal_rt.sim.record import COLUMNS
from gimbal_rt.sim.scenario import DT, Scenario

__all__ = ["Metrics", "format_summary", "SETTLING_BAND"]

SETTLING_BAND = 0.02  # 2 % of the step

_C = {name: i for i, name in enumerate(COLUMNS)}
_QREF = slice(_C["q_ref[0]"], _C["q_ref[0]"] + 3)
_Q = slice(_C["q[0]"], _C["q[0]"] + 3)
_TAU = slice(_C["tau[0]"], _C["tau[0]"] + 3)
_CYCLE = _C["cycle"]


_z3 = optical_axis_frame0


class Metrics:
    """Running metrics of one run (see the module docstring)."""

    def __init__(self, scenario: Scenario, params: GimbalParams) -> None:
        self.scenario = scenario
        del params  # the kinematics do not depend on the mass parameters
        self.cycles = 0
        self.point_sq = 0.0
        self.point_max = 0.0
        self.err_sq = np.zeros(3)
        self.tau_max = np.zeros(3)
        self.max_abs_err = np.zeros(3)
        # Step metrics only for a pure setpoint run (no sines, no goals).
        self.step_k: int | None = None
        self.step_r: NDArray[np.float64] = np.zeros(3)
        if scenario.setpoints and not scenario.sines and not scenario.goals:
            last = scenario.setpoints[-1]
            self.step_k = round(last.at / DT)
            self.step_r = np.array(last.q, dtype=float)
        self.step_q0: NDArray[np.float64] | None = None
        self.step_excursion = np.full(3, -math.inf)
        self.step_last_out = np.full(3, -1, dtype=np.int64)
        self._ref_cache: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None

    def update(self, data: NDArray[np.float64], n: int) -> None:
        """Fold rows 0..n-1 of ``data`` (record layout) into the running metrics."""
        if n <= 0:
            return
        d = data[:n]
        q = d[:, _Q]
        r = d[:, _QREF]
        err = q - r
        self.err_sq += np.sum(err * err, axis=0)
        self.max_abs_err = np.maximum(self.max_abs_err, np.max(np.abs(err), axis=0))
        self.tau_max = np.maximum(self.tau_max, np.max(np.abs(d[:, _TAU]), axis=0))
        # Pointing error: angle between optical axes (rotation-invariant, so frame 0 is fine).
        cache = self._ref_cache
        sq = 0.0
        mx = self.point_max
        for (q1, q2, q3), (r1, r2, r3) in zip(q.tolist(), r.tolist(), strict=True):
            a = _z3(q1, q2, q3)
            rk = (r1, r2, r3)
            if cache is None or cache[0] != rk:
                cache = (rk, _z3(r1, r2, r3))
            b = cache[1]
            dot = a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
            cx = a[1] * b[2] - a[2] * b[1]
            cy = a[2] * b[0] - a[0] * b[2]
            cz = a[0] * b[1] - a[1] * b[0]
            ang = math.atan2(math.sqrt(cx * cx + cy * cy + cz * cz), dot)  # exact near 0
            sq += ang * ang
            if ang > mx:
                mx = ang
        self._ref_cache = cache
        self.point_sq += sq
        self.point_max = mx
        # Step metrics.
        if self.step_k is not None:
            cyc = d[:, _CYCLE]
            sel = cyc >= self.step_k
            if np.any(sel):
                qs = q[sel]
                ks = cyc[sel].astype(np.int64)
                if self.step_q0 is None:
                    self.step_q0 = qs[0].copy()
                size = self.step_r - self.step_q0
                for i in range(3):
                    if abs(size[i]) < 1e-9:
                        continue
                    sgn = 1.0 if size[i] > 0 else -1.0
                    exc = sgn * (qs[:, i] - self.step_r[i]) / abs(size[i])
                    self.step_excursion[i] = max(self.step_excursion[i], float(np.max(exc)))
                    out = np.abs(qs[:, i] - self.step_r[i]) > SETTLING_BAND * abs(size[i])
                    if np.any(out):
                        self.step_last_out[i] = int(ks[np.nonzero(out)[0][-1]])
        self.cycles += n

    def summary(self, wall_s: float, goals: list[dict[str, Any]],
                estimates: list[dict[str, Any]], sensors: GimbalSensors) -> dict[str, Any]:
        n = max(self.cycles, 1)
        sc = self.scenario
        sim_t = self.cycles * DT
        axes = []
        for i in range(3):
            ax: dict[str, Any] = {
                "axis": i + 1,
                "overshoot_pct": None,
                "settling_time_s": None,
                "rms_error_rad": math.sqrt(float(self.err_sq[i]) / n),
                "max_abs_error_rad": float(self.max_abs_err[i]),
                "max_abs_torque_nm": float(self.tau_max[i]),
            }
            if self.step_k is not None and self.step_q0 is not None:
                size = float(self.step_r[i] - self.step_q0[i])
                if abs(size) >= 1e-9:
                    ax["overshoot_pct"] = max(0.0, float(self.step_excursion[i])) * 100.0
                    last = int(self.step_last_out[i])
                    ax["settling_time_s"] = (0.0 if last < 0 else
                                             (last + 1 - self.step_k) * DT)
                    if last >= self.cycles - 1:
                        ax["settling_time_s"] = None  # never settled within the run
                    ax["step_rad"] = size
            axes.append(ax)
        out: dict[str, Any] = {
            "scenario": sc.name,
            "mode": sc.mode,
            "bus": "none",
            "cycles": self.cycles,
            "duration_s": sim_t,
            "deadline_misses": 0,
            "realtime_factor": (sim_t / wall_s) if wall_s > 0 else None,
            "pointing_error_deg": {"rms": math.degrees(math.sqrt(self.point_sq / n)),
                                   "max": math.degrees(self.point_max)},
            "axes": axes,
            "goals": goals,
        }
        if estimates or sc.faults:
            k_end = max(self.cycles - 1, 0)
            injected = sensors.active(k_end)
            sens = []
            for e in estimates:
                idx = (int(e["axis"]) - 1) + (0 if e["sensor"] == "position" else 3)
                g, o = injected[idx]
                sens.append({**e, "gamma_injected": g, "offset_injected": o})
            out["ftc"] = {
                "in_loop": sc.mode == "lpv-ftc" and not sc.controller.ftc_open_loop,
                "estimator": sc.controller.ftc.estimator if estimates else None,
                "sensors": sens,
                "faults": [{"axis": f.axis, "sensor": f.sensor, "start": f.start,
                            "end": f.end if math.isfinite(f.end) else None, "gain": f.gain,
                            "offset": f.offset, "drift": f.drift} for f in sc.faults],
            }
        return out


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as printed by ``gimbal-rt sim``: a few readable lines, then the JSON."""
    lines = [f"scenario {summary['scenario']} ({summary['mode']}, bus {summary['bus']}): "
             f"{summary['cycles']} cycles, {summary['duration_s']:.3f} s simulated, "
             f"real-time factor {summary['realtime_factor']:.1f}, deadline misses "
             f"{summary['deadline_misses']}",
             f"pointing error: rms {summary['pointing_error_deg']['rms']:.4f} deg, "
             f"max {summary['pointing_error_deg']['max']:.4f} deg"]
    for a in summary["axes"]:
        extra = ""
        if a["overshoot_pct"] is not None:
            st = a["settling_time_s"]
            extra = (f", overshoot {a['overshoot_pct']:.2f} %, settling "
                     f"{'never' if st is None else f'{st:.3f} s'}")
        lines.append(f"axis {a['axis']}: rms error {a['rms_error_rad']:.5f} rad, max |tau| "
                     f"{a['max_abs_torque_nm']:.3f} N m{extra}")
    for g in summary["goals"]:
        if g["accepted"]:
            e = g["error_deg_at_arrive"]
            lines.append(f"goal {g['index']} at {g['at']:g} s: accepted, error at arrival "
                         f"{'n/a' if e is None else f'{e:.4f} deg'}")
        else:
            lines.append(f"goal {g['index']} at {g['at']:g} s: refused: {g['error']}")
    if "ftc" in summary:
        for s in summary["ftc"]["sensors"]:
            lines.append(f"ftc axis {s['axis']} {s['sensor']}: gamma {s['gamma']:.4f} "
                         f"(injected {s['gamma_injected']:.4f}), offset {s['offset']:.4f} "
                         f"(injected {s['offset_injected']:.4f})")
    return "\n".join(lines) + "\n" + json.dumps(summary, indent=2, default=_json_default)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.floating | np.integer):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
