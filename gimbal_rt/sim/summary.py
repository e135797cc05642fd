"""The summary of a run (docs/design.md "Summary"), accumulated chunk by chunk from the record.

Owns :class:`Metrics`: cycles, deadline misses (0 in lockstep), real-time factor, pointing error
(angle between the optical axis at the true state and at the reference state), per-axis step
metrics (overshoot and 2 % settling time of the last [[setpoint]] step, when the run is a pure
setpoint run), RMS tracking error and peak torque, the goals' results and the FTC estimates.
Memory does not grow with the run length: :meth:`Metrics.update` folds a block of rows into
running sums. :class:`MetricsSink` is the cycle's sink (gimbal_rt.cycle.sinks) that feeds it:
rows in fixed blocks of ``CHUNK`` (the same blocks whatever else listens, so a summary is the
same to the bit with or without a record), folded on the cycle's thread in lockstep or on a
worker thread under a real-time clock; goal events into the summary's goal list. Must not run
the loop or write files.
"""

from __future__ import annotations

import json
import math
import queue
import threading
import time
from collections import deque
from typing import Any

import numpy as np
from numpy.typing import NDArray

from drive_emulator.sensors import GimbalSensors
from gimbal_rt.cycle.events import Event
from gimbal_rt.cycle.record import COLUMNS, NCOL, CycleRecord
from gimbal_rt.model.kinematics import optical_axis_frame0
from gimbal_rt.sim.scenario import DT, Scenario

__all__ = ["Metrics", "MetricsSink", "format_summary", "SETTLING_BAND", "CHUNK"]

CHUNK = 4096  # rows per Metrics.update

SETTLING_BAND = 0.02  # 2 % of the step

_C = {name: i for i, name in enumerate(COLUMNS)}
_QREF = slice(_C["q_ref[0]"], _C["q_ref[0]"] + 3)
_Q = slice(_C["q[0]"], _C["q[0]"] + 3)
_TAU = slice(_C["tau[0]"], _C["tau[0]"] + 3)
_CYCLE = _C["cycle"]


_z3 = optical_axis_frame0


class Metrics:
    """Running metrics of one run (see the module docstring)."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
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
        #: Release the GIL every 128 rows while folding (set when folding off the cycle's
        #: thread: a fold holds it for milliseconds otherwise, up to the 5 ms switch interval).
        self.yield_gil = False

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
        yg = self.yield_gil
        for j, ((q1, q2, q3), (r1, r2, r3)) in enumerate(zip(q.tolist(), r.tolist(),
                                                             strict=True)):
            if yg and not j & 127:
                time.sleep(0)  # hand the GIL to a waiting real-time cycle (see MetricsSink)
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
                estimates: list[dict[str, Any]],
                sensors: GimbalSensors | None) -> dict[str, Any]:
        """The summary (docs/design.md "Summary"). ``sensors``: the sensor model the drives
        ran, for the injected-fault figures (None, e.g. real drives: those figures None)."""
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
            injected = sensors.active(k_end) if sensors is not None else None
            sens = []
            for e in estimates:
                idx = (int(e["axis"]) - 1) + (0 if e["sensor"] == "position" else 3)
                g, o = injected[idx] if injected is not None else (None, None)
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


class MetricsSink:
    """Feeds :class:`Metrics` from the cycle (see the module docstring); ``goals``: the
    summary's goal list, one entry per scenario goal in the order the cycle answered them.

    ``background``: fold full blocks on a worker thread (a block costs milliseconds, which a
    real-time cycle must not spend); the blocks and their order are the same either way.
    ``record``: a record that another sink fills with every row: the rows are then folded
    from it at :meth:`close` (same blocks), instead of being copied twice per cycle.
    """

    def __init__(self, metrics: Metrics, background: bool = False,
                 record: CycleRecord | None = None) -> None:
        self.metrics = metrics
        self._record = record
        self.rows = record is None  # no on_cycle calls when folding from the record
        self.goals: list[dict[str, Any]] = []
        self._by_id: dict[str, dict[str, Any]] = {}
        self._buf = np.zeros((CHUNK, NCOL))
        self._j = 0
        self._free: deque[Any] = deque()
        self._work: queue.SimpleQueue[Any] | None = None
        self._thread: threading.Thread | None = None
        self._error: BaseException | None = None
        if background and record is None:
            metrics.yield_gil = True
            self._work = queue.SimpleQueue()
            self._free.extend(np.zeros((CHUNK, NCOL)) for _ in range(3))
            self._thread = threading.Thread(target=self._worker, name="metrics", daemon=True)
            self._thread.start()

    def on_cycle(self, row: tuple[float, ...]) -> None:
        j = self._j
        self._buf[j] = row
        j += 1
        if j == CHUNK:
            self._hand_over(j)
            j = 0
        self._j = j

    def _hand_over(self, n: int) -> None:
        work = self._work
        if work is None:
            self.metrics.update(self._buf, n)
            return
        full = self._buf
        try:
            self._buf = self._free.popleft()
        except IndexError:
            self._buf = np.zeros((CHUNK, NCOL))  # the worker is behind: one more block
        work.put((full, n))

    def _worker(self) -> None:
        work = self._work
        assert work is not None
        while True:
            item = work.get()
            if item is None:
                return
            buf, n = item
            try:
                self.metrics.update(buf, n)
            except BaseException as exc:  # reported by close(), on the caller's thread
                self._error = exc
            self._free.append(buf)

    def on_event(self, event: Event) -> None:
        d = event.data
        kind = event.kind
        if kind == "goal_accepted" or kind == "goal_refused":
            i = len(self.goals)
            goals = self.metrics.scenario.goals
            if i < len(goals):
                at, target = goals[i].at, list(goals[i].fields["target"])
            else:  # a goal from elsewhere (not the scenario's)
                at, target = event.t, list(d.get("target") or [])
            res: dict[str, Any] = {"index": i, "at": at, "target": target,
                                   "accepted": kind == "goal_accepted",
                                   "error": d.get("error"), "error_deg_at_arrive": None}
            if kind == "goal_accepted":
                res["t_arrive"] = d["t_arrive"]
                res["stretched"] = d["stretched"]
                self._by_id[str(d["id"])] = res
            self.goals.append(res)
        elif kind == "goal_reached":
            r = self._by_id.get(str(d["id"]))
            if r is not None:
                r["error_deg_at_arrive"] = d["error_deg"]
        elif kind == "goal_replaced":
            r = self._by_id.get(str(d["id"]))
            if r is not None:
                r["replaced"] = {"by": d["by"], "t": event.t}

    def close(self) -> None:
        """Fold what is left and stop the worker; the metrics are complete afterwards."""
        if self._work is not None and self._thread is not None:
            self._work.put(None)
            self._thread.join()
            self._work = None
            self._thread = None
        if self._j:
            self.metrics.update(self._buf, self._j)
            self._j = 0
        rec = self._record
        if rec is not None:
            self._record = None
            for j in range(0, rec.n, CHUNK):  # the same blocks as row by row
                n = min(CHUNK, rec.n - j)
                self.metrics.update(rec.data[j:j + n], n)
        if self._error is not None:
            raise self._error


def format_summary(summary: dict[str, Any]) -> str:
    """The summary as printed by ``gimbal-rt sim``: a few readable lines, then the JSON."""
    lines = [f"scenario {summary['scenario']} ({summary['mode']}, bus {summary['bus']}): "
             f"{summary['cycles']} cycles, {summary['duration_s']:.3f} s simulated, "
             f"real-time factor {summary['realtime_factor']:.1f}, deadline misses "
             f"{summary['deadline_misses']}",
             f"pointing error: rms {summary['pointing_error_deg']['rms']:.4f} deg, "
             f"max {summary['pointing_error_deg']['max']:.4f} deg"]
    tm = summary.get("timing")
    if tm:
        def us(x: float | None) -> str:
            return "n/a" if x is None else f"{x:.0f}"
        lines.append(f"timing: wake-up lateness p50 {us(tm['lateness_p50_us'])} / p99 "
                     f"{us(tm['lateness_p99_us'])} / max {us(tm['lateness_max_us'])} us, "
                     f"compute p99 {us(tm['compute_p99_us'])} us, {tm['misses']} deadline "
                     f"misses in {tm['cycles']} cycles")
    for a in summary["axes"]:
        extra = ""
        if a["overshoot_pct"] is not None:
            st = a["settling_time_s"]
            extra = (f", overshoot {a['overshoot_pct']:.2f} %, settling "
                     f"{'never' if st is None else f'{st:.3f} s'}")
        lines.append(f"axis {a['axis']}: rms error {a['rms_error_rad']:.5f} rad, max |tau| "
                     f"{a['max_abs_torque_nm']:.3f} N m{extra}")
    for g in summary["goals"]:
        e = g["error_deg_at_arrive"]
        if g["accepted"] and "replaced" in g:
            lines.append(f"goal {g['index']} at {g['at']:g} s: accepted, replaced at "
                         f"{g['replaced']['t']:g} s by {g['replaced']['by']}")
        elif g["accepted"]:
            lines.append(f"goal {g['index']} at {g['at']:g} s: accepted, error at arrival "
                         f"{'n/a' if e is None else f'{e:.4f} deg'}")
        else:
            lines.append(f"goal {g['index']} at {g['at']:g} s: refused: {g['error']}")
    if "ftc" in summary:
        for s in summary["ftc"]["sensors"]:
            lines.append(f"ftc axis {s['axis']} {s['sensor']}: gamma {s['gamma']:.4f} "
                         f"(injected {s['gamma_injected']:.4f}), offset {s['offset']:.4f} "
                         f"(injected {s['offset_injected']:.4f})")
    return "\n".join(lines) + "\n" + json.dumps(summary, indent=2, default=json_default)


def json_default(o: Any) -> Any:
    """``json.dumps``' ``default`` for a summary: numpy scalars as Python numbers."""
    if isinstance(o, np.floating | np.integer):
        return o.item()
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")
