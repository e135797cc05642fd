"""The simulation loop (``gimbal-rt sim``): controller and planner against the simulated gimbal.

Owns :class:`SimRunner`: the reference (planner goals, setpoint steps, sines), the controller
(gimbal_rt.control, with FTC) and the per-cycle record and metrics, around a hardware interface
(gimbal_rt.sim.hardware): the busless model (``--bus none``: plant + sensor model with the
scenario's faults) or the emulated drives behind the fieldbus master (``--bus embedded``). Each
cycle is read -> update -> write, in lockstep with the fieldbus loop's timing (DESIGN.md): at
SYNC k the sensors are latched from the plant state at t_k, the controller computes tau_k from
them, and tau_k acts over [t_{k+1}, t_{k+2}] (one cycle of delay; over [t_k, t_{k+1}] the plant
gets tau_{k-1}). Everything is tied to the cycle count k.
Must not write files or log (the per-cycle record and the ``hook`` are for the logger).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from gimbal_rt.control.controller import GimbalController
from gimbal_rt.model import default_params, optical_axis
from gimbal_rt.planner import FeedForward, GoalError, Planner, PlannerConfig
from gimbal_rt.sim.hardware import EmbeddedHardware, ModelHardware, embedded_hardware
from gimbal_rt.sim.record import NCOL, CycleRecord
from gimbal_rt.sim.scenario import DT, Scenario, ScenarioError
from gimbal_rt.sim.summary import Metrics
from gimbal_rt.synthesis.gains import Gains, default_gains, load_gains

__all__ = ["SimRunner", "SimResult", "Hook", "SimHardware", "run_scenario"]

#: Called once per cycle with the row just recorded (values in record.COLUMNS order).
Hook = Callable[[tuple[float, ...]], None]

_CHUNK = 4096

SimHardware = ModelHardware | EmbeddedHardware


@dataclass
class SimResult:
    summary: dict[str, Any]
    record: CycleRecord | None
    estimates: list[dict[str, Any]] = field(default_factory=list)


def _load_dict(load: Any) -> dict[str, Any] | None:
    """The master's start-up bus-load figures (protocol.busload.BusLoad) for the summary."""
    if load is None:
        return None
    return {"bitrate": load.bitrate, "nominal_pct": 100 * load.nominal,
            "worst_pct": 100 * load.worst, "cyclic_nominal_pct": 100 * load.cyclic_nominal,
            "cyclic_worst_pct": 100 * load.cyclic_worst}


class _DrivePid:
    """Mode "drive-pid": the drives' own CSP cascade (drive_emulator.cascade.PidCascade, with
    its factory gains) closes each axis on the raw sensors; the master only sends targets."""

    def __init__(self, limits: tuple[float, float, float]) -> None:
        from drive_emulator.cascade import PidCascade, factory_gains

        self.tau = np.zeros(3)
        self._limits = limits
        self._axes = [PidCascade(factory_gains(i + 1), DT) for i in range(3)]
        self.q_used = [0.0, 0.0, 0.0]
        self.v_used = [0.0, 0.0, 0.0]
        self.ftc = None

    def step(self, q: list[float], qd: list[float], r: list[float]) -> np.ndarray:
        tau, lim = self.tau, self._limits
        qu, vu = self.q_used, self.v_used
        for i, ax in enumerate(self._axes):
            tau[i] = ax.step(r[i], q[i], qd[i], lim[i])
            qu[i] = q[i]
            vu[i] = qd[i]
        return tau


class SimRunner:
    """One scenario, run as fast as the CPU allows (lockstep). See the module docstring."""

    def __init__(self, scenario: Scenario, gains: Gains | None = None, record: bool = True,
                 hook: Hook | None = None, realtime: bool = False,
                 hardware: SimHardware | None = None) -> None:
        """``record``: keep every cycle's row (else only the running metrics, constant memory);
        ``hook``: called with each row; ``realtime``: pace cycles to the wall clock (a cycle
        that ends after its deadline counts as a deadline miss); ``hardware``: what the loop
        reads and writes (default: the busless model; see gimbal_rt.sim.hardware)."""
        self.scenario = sc = scenario
        self.realtime = realtime
        self.params = default_params()
        if gains is None:
            if sc.gains_path is not None:
                gp = Path(sc.gains_path)
                if not gp.is_absolute():
                    gp = Path(sc.source).parent / gp
                gains = load_gains(gp, self.params)
            else:
                gains = default_gains(self.params)
        self.gains = gains
        self.record = CycleRecord(sc.cycles) if record else None
        self.hook = hook
        if hardware is None:
            hardware = ModelHardware(sc, self.params)
        self.hardware = hardware
        self.sensors = hardware.sensors
        self.controller: GimbalController | _DrivePid
        if sc.mode == "drive-pid":
            self.controller = _DrivePid(sc.controller.ipd.torque_limit)
        else:
            self.controller = GimbalController(gains, sc.controller)
            self.controller.reset(sc.q0, sc.qd0, hold=not sc.feedforward)
            self.controller.set_torque_quantum(hardware.torque_quantum)
        self.planner: Any = None
        self.feedforward: Any = None
        self.goal_results: list[dict[str, Any]] = []
        self._goal_k: list[tuple[int, int]] = []  # (cycle the goal is sent, index)
        if sc.goals:
            pcfg = PlannerConfig.from_mapping({"dt": DT, **sc.planner}, "planner")
            self.planner = Planner(pcfg, sc.q0)
            self._goal_k = [(round(g.at / DT), i) for i, g in enumerate(sc.goals)]
        if sc.feedforward:
            self.feedforward = FeedForward(self.params)
        self.metrics = Metrics(sc, self.params)

    # ------------------------------------------------------------------ the loop
    def run(self) -> SimResult:
        sc = self.scenario
        n_cycles = sc.cycles
        hw, ctrl = self.hardware, self.controller
        rec = self.record
        hook = self.hook
        data = rec.data if rec is not None else np.zeros((_CHUNK, NCOL))
        chunked = rec is None
        metrics = self.metrics
        ftc = getattr(ctrl, "ftc", None)
        ax = ftc.axes if ftc is not None else None
        open_loop = sc.controller.ftc_open_loop
        # Reference sources.
        sp = [(round(s.at / DT), s.q) for s in sc.setpoints]
        sp_i = 0
        base = [float(sc.q0[0]), float(sc.q0[1]), float(sc.q0[2])]
        sines = [(s.axis - 1, round(s.start / DT), round(s.end / DT), s.amplitude,
                  2.0 * math.pi / s.period, s.phase) for s in sc.sines]
        planner, ff = self.planner, self.feedforward
        q_ref = np.array(base)
        qd_ref = np.zeros(3)
        qdd_ref = np.zeros(3)
        tau_ff = np.zeros(3)
        ref = [0.0, 0.0, 0.0]
        goal_k = list(self._goal_k)
        arrive_k: list[tuple[int, int]] = []
        qm, qdm, qc, qdc = hw.q_meas, hw.qd_meas, hw.q_clean, hw.qd_clean
        read, write, truth = hw.read, hw.write, hw.truth
        row_j = 0
        realtime = self.realtime
        misses = 0
        wall0 = time.perf_counter()
        for k in range(n_cycles):
            read(k)  # SYNC k: the sensors latch the state at t_k
            s = truth()
            # ---- reference
            if planner is not None:
                while goal_k and goal_k[0][0] <= k:
                    self._submit(goal_k.pop(0)[1], k, arrive_k)
                planner.sample(k, q_ref, qd_ref, qdd_ref)
                r1, r2, r3 = q_ref.tolist()
            else:
                while sp_i < len(sp) and sp[sp_i][0] <= k:
                    base[0], base[1], base[2] = sp[sp_i][1]
                    sp_i += 1
                r1, r2, r3 = base
                if ff is not None:
                    qd_ref[:] = 0.0
                    qdd_ref[:] = 0.0
            if sines:
                for i, k0, k1, amp, w, ph in sines:
                    if k0 <= k < k1:
                        arg = w * (k - k0) * DT + ph
                        val = amp * math.sin(arg)
                        if i == 0:
                            r1 += val
                        elif i == 1:
                            r2 += val
                        else:
                            r3 += val
                        if ff is not None:
                            qd_ref[i] += amp * w * math.cos(arg)
                            qdd_ref[i] -= amp * w * w * math.sin(arg)
            ref[0] = r1
            ref[1] = r2
            ref[2] = r3
            # ---- controller
            if ff is not None:
                q_ref[0], q_ref[1], q_ref[2] = r1, r2, r3
                ff.compute(q_ref, qd_ref, qdd_ref, tau_ff)
                tau = ctrl.step(qm, qdm, ref, tau_ff, qc, qdc, qd_ref)  # type: ignore[call-arg]
            elif open_loop:
                tau = ctrl.step(qm, qdm, ref, None, qc, qdc)  # type: ignore[call-arg]
            else:
                tau = ctrl.step(qm, qdm, ref)
            t1, t2, t3 = tau.tolist()
            # ---- record
            if ax is not None:
                a1, a2, a3 = ax
                e1q, e2q, e3q = a1.est_q, a2.est_q, a3.est_q
                e1v, e2v, e3v = a1.est_qd, a2.est_qd, a3.est_qd
                row = (k, k * DT, r1, r2, r3, qm[0], qm[1], qm[2], qdm[0], qdm[1], qdm[2],
                       a1.q_hat, a2.q_hat, a3.q_hat, a1.qd_hat, a2.qd_hat, a3.qd_hat,
                       t1, t2, t3, e1q.gamma, e2q.gamma, e3q.gamma,
                       e1q.offset, e2q.offset, e3q.offset, e1v.gamma, e2v.gamma, e3v.gamma,
                       e1v.offset, e2v.offset, e3v.offset, *s)
            else:
                qu, vu = ctrl.q_used, ctrl.v_used
                row = (k, k * DT, r1, r2, r3, qm[0], qm[1], qm[2], qdm[0], qdm[1], qdm[2],
                       qu[0], qu[1], qu[2], vu[0], vu[1], vu[2], t1, t2, t3,
                       1.0, 1.0, 1.0, 0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0, *s)
            if chunked:
                data[row_j] = row
                row_j += 1
                if row_j == _CHUNK:
                    metrics.update(data, row_j)
                    row_j = 0
            else:
                data[k] = row
            if hook is not None:
                hook(row)
            while arrive_k and arrive_k[0][0] <= k:
                self._arrived(arrive_k.pop(0)[1], s)
            # ---- tau_k acts from SYNC k+1 (over [t_k, t_{k+1}] the drives hold tau_{k-1})
            write(tau)
            if realtime:
                late = time.perf_counter() - (wall0 + (k + 1) * DT)
                if late > 0.0:
                    misses += 1
                else:
                    time.sleep(-late)
        wall = time.perf_counter() - wall0
        if chunked:
            if row_j:
                metrics.update(data, row_j)
        else:
            assert rec is not None
            rec.n = n_cycles
            for j in range(0, n_cycles, _CHUNK):  # the same blocks as without a record
                n = min(_CHUNK, n_cycles - j)
                metrics.update(data[j:j + n], n)
        estimates = ftc.estimates() if ftc is not None else []
        summary = metrics.summary(wall, self.goal_results, estimates, self.sensors)
        summary["bus"] = "none" if isinstance(hw, ModelHardware) else "fieldbus"
        if isinstance(hw, EmbeddedHardware):
            summary["fieldbus"] = {"missed_tpdo": hw.missed,
                                   "bus_load": _load_dict(hw.master.load)}
        summary["deadline_misses"] = misses
        summary["realtime"] = realtime
        return SimResult(summary, rec, estimates)

    # ------------------------------------------------------------------ goals
    def _submit(self, i: int, k: int, arrive_k: list[tuple[int, int]]) -> None:
        g = self.scenario.goals[i]
        res: dict[str, Any] = {"index": i, "at": g.at, "target": list(g.fields["target"]),
                               "accepted": False, "error": None, "error_deg_at_arrive": None}
        try:
            info = self.planner.submit(dict(g.fields), k)
        except GoalError as exc:
            res["error"] = str(exc)
        else:
            res["accepted"] = True
            res["t_arrive"] = info.t_arrive
            res["stretched"] = info.stretched
            kk = int(info.k_arrive)
            if kk < self.scenario.cycles:
                arrive_k.append((kk, len(self.goal_results)))
                arrive_k.sort()
        self.goal_results.append(res)

    def _arrived(self, j: int, state: tuple[float, ...]) -> None:
        res = self.goal_results[j]
        target = np.asarray(res["target"], dtype=float)
        axis = optical_axis(np.asarray(state[:3]))
        c = float(np.dot(axis, target) / (np.linalg.norm(axis) * np.linalg.norm(target)))
        res["error_deg_at_arrive"] = math.degrees(math.acos(max(-1.0, min(1.0, c))))


def run_scenario(scenario: Scenario, bus: bool = True, interface: str = "virtual",
                 channel: str | None = None, bitrate: int | None = None, report: bool = False,
                 **kwargs: Any) -> SimResult:
    """Run ``scenario`` once: over the fieldbus (emulated drives on ``interface``/``channel``,
    default an in-process virtual bus) or, with ``bus=False``, on the busless model.

    ``kwargs`` go to :class:`SimRunner`; the bus and the drives are shut down however the run
    ends. ``report``: print the master's start-up bus-load table.
    """
    hardware = None
    if bus:
        if scenario.mode == "drive-pid":
            raise ScenarioError(f"{scenario.source}: controller.mode \"drive-pid\" runs the "
                                "drives' CSP cascade in the busless model only; the master "
                                "drives CST (torque) today: use --bus none")
        hardware = embedded_hardware(scenario, default_params(), interface=interface,
                                     channel=channel, bitrate=bitrate, report=report)
    try:
        return SimRunner(scenario, hardware=hardware, **kwargs).run()
    finally:
        if hardware is not None:
            hardware.close()
