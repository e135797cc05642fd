"""The one control cycle (gimbal_rt.cycle): the lifted loop against an independent re-derivation
of the old loop, truth only where simulated, goals and commands through the inbox (real
threads), the lifecycle's reactions, bridging of stale measurements, clocks and timing stats.
No wall-clock time is asserted."""

from __future__ import annotations

import dataclasses
import gc
import math
import os
import threading
import time
import warnings
from typing import Any

import numpy as np
import pytest

from gimbal_rt.control.controller import GimbalController
from gimbal_rt.cycle import (
    COLUMNS,
    FIELDS,
    NCOL,
    CallbackSink,
    Cycle,
    CycleRecord,
    EventList,
    GoalInbox,
    LockstepClock,
    RealtimeClock,
    RecordSink,
    State,
    Ticket,
    TimingStats,
    field_slice,
    state_from_code,
)
from gimbal_rt.cycle.phase import PhaseGuard
from gimbal_rt.cycle.record import row_builder
from gimbal_rt.cycle.timing import HIST_BINS_US
from gimbal_rt.hardware import Cause, CauseKind
from gimbal_rt.model import default_params
from gimbal_rt.planner import FeedForward, Planner, PlannerConfig
from gimbal_rt.sim.hardware import ModelHardware
from gimbal_rt.sim.runner import SimRunner, spec_from_scenario
from gimbal_rt.sim.scenario import DT, scenario_from_dict
from gimbal_rt.sim.summary import Metrics, MetricsSink
from gimbal_rt.synthesis.gains import default_gains

from helpers.pointing import angle_deg, optical_axis_world

GAINS = default_gains(default_params())
GOAL = {"target": [1.0, 1.0, 0.5], "tilt": 0.0, "arrive": 0.4}


def _sc(**kw: Any) -> Any:
    return scenario_from_dict({"duration": 0.6, "seed": 5, **kw})


def _old_loop(sc: Any) -> np.ndarray:
    """The pre-lift SimRunner.run loop, re-derived from its documented semantics (docs/design.md
    "One cycle"): read(k); goals due at k to the planner; reference (planner or setpoints,
    plus sines, with their derivatives when feeding forward); controller; row; write(tau)."""
    params = default_params()
    hw = ModelHardware(sc, params)
    ctrl = GimbalController(GAINS, sc.controller, params=params)
    ctrl.reset(sc.q0, sc.qd0, hold=not sc.feedforward)
    ff = FeedForward(params) if sc.feedforward else None
    planner = (Planner(PlannerConfig.from_mapping({"dt": DT, **sc.planner}), sc.q0)
               if sc.goals else None)
    rows = np.zeros((sc.cycles, 38))
    base = list(sc.q0)
    q_ref, qd_ref, qdd_ref, tau_ff = np.array(base), np.zeros(3), np.zeros(3), np.zeros(3)
    for k in range(sc.cycles):
        hw.read(k)
        s = hw.truth()
        assert s is not None
        if planner is not None:
            for g in sc.goals:
                if round(g.at / DT) == k:
                    planner.submit(dict(g.fields), k)
            planner.sample(k, q_ref, qd_ref, qdd_ref)
            r = q_ref.tolist()
        else:
            for sp in sc.setpoints:
                if round(sp.at / DT) <= k:
                    base = list(sp.q)
            r = list(base)
            qd_ref[:] = 0.0
            qdd_ref[:] = 0.0
        for sn in sc.sines:
            k0, w = round(sn.start / DT), 2.0 * math.pi / sn.period
            if k0 <= k < round(sn.end / DT):
                arg = w * (k - k0) * DT + sn.phase
                r[sn.axis - 1] += sn.amplitude * math.sin(arg)
                qd_ref[sn.axis - 1] += sn.amplitude * w * math.cos(arg)
                qdd_ref[sn.axis - 1] -= sn.amplitude * w * w * math.sin(arg)
        if ff is not None:
            q_ref[:] = r
            ff.compute(q_ref, qd_ref, qdd_ref, tau_ff)
            tau = ctrl.step(hw.q_meas, hw.qd_meas, r, tau_ff, None, None, qd_ref)
        else:
            tau = ctrl.step(hw.q_meas, hw.qd_meas, r)
        if ctrl.ftc is not None:
            ax = ctrl.ftc.axes
            hat = [a.q_hat for a in ax] + [a.qd_hat for a in ax]
            est = ([a.est_q.gamma for a in ax] + [a.est_q.offset for a in ax]
                   + [a.est_qd.gamma for a in ax] + [a.est_qd.offset for a in ax])
        else:
            hat = list(ctrl.q_used) + list(ctrl.v_used)
            est = [1.0] * 3 + [0.0] * 3 + [1.0] * 3 + [0.0] * 3
        rows[k] = [k, k * DT, *r, *hw.q_meas, *hw.qd_meas, *hat, *tau, *est, *s]
        hw.write(tau)
    return rows


@pytest.mark.parametrize("doc", [
    {"controller": {"mode": "lpv-ftc"}, "goal": [{"at": 0.05, **GOAL}],
     "fault": [{"axis": 2, "sensor": "velocity", "start": 0.3, "gain": 0.7}]},
    {"controller": {"mode": "lpv"}, "setpoint": [{"at": 0.1, "q": [0.2, 0.1, -0.1]}],
     "sine": [{"axis": 3, "amplitude": 0.1, "period": 0.5}]},
    {"controller": {"mode": "lpv", "feedforward": True},
     "sine": [{"axis": 2, "amplitude": 0.3, "period": 0.4, "start": 0.1}]},
], ids=["goal-ftc-ff", "setpoint-sine", "sine-ff"])
def test_cycle_reproduces_the_old_loop_to_the_bit(doc: dict[str, Any]) -> None:
    sc = _sc(**doc)
    rec = SimRunner(sc, gains=GAINS).run().record
    assert rec is not None and rec.n == sc.cycles
    want = _old_loop(sc)
    assert np.array_equal(rec.data[:, :38], want)
    assert rec.state[0] in (State.HOLDING.code, State.MOVING.code)
    assert np.all(rec.compute_us == 0.0)  # lockstep does not time: records stay bit-exact


def test_goal_scenarios_default_to_the_feedforward() -> None:
    assert _sc(goal=[{"at": 0.0, **GOAL}]).feedforward
    assert not _sc(goal=[{"at": 0.0, **GOAL}], controller={"feedforward": False}).feedforward
    assert not _sc(sine=[{"axis": 1, "amplitude": 0.1, "period": 1.0}]).feedforward
    assert not _sc(controller={"mode": "drive-pid"}, goal=[{"at": 0.0, **GOAL}]).feedforward


# ---------------------------------------------------------------------------- hardware fakes
class _Bench(ModelHardware):
    """The busless model with what a real bus can do to it: no truth, a cause, stale axes."""

    def __init__(self, sc: Any, truth: bool = True) -> None:
        super().__init__(sc, default_params())
        self.has_truth = truth
        self.cause: Cause | None = None
        self.stale: dict[int, set[int]] = {}  # cycle -> axes whose TPDO1 is "missing"
        self.enable_calls = 0
        self.quick_stops = 0

    def read(self, k: int) -> None:
        keep = list(self.q_meas), list(self.qd_meas)
        super().read(k)
        for i in range(3):
            self.fresh[i] = i not in self.stale.get(k, ())
            if not self.fresh[i]:
                self.q_meas[i], self.qd_meas[i] = keep[0][i], keep[1][i]

    def truth(self) -> tuple[float, ...] | None:
        return super().truth() if self.has_truth else None

    def health(self) -> Cause | None:
        return self.cause

    def quick_stop(self) -> None:
        self.quick_stops += 1
        super().quick_stop()

    def enable(self) -> None:
        self.enable_calls += 1
        super().enable()


def _cycle(sc: Any, hw: Any, **kw: Any) -> tuple[Cycle, EventList, RecordSink]:
    ev, rec = EventList(), RecordSink(cycles=sc.cycles)
    spec = spec_from_scenario(sc, GAINS, default_params())
    return Cycle(spec, hw, sinks=[ev, rec], **kw), ev, rec


def test_truth_is_nan_where_the_hardware_is_not_simulated() -> None:
    sc = _sc(goal=[{"at": 0.0, **GOAL}])
    c, ev, rec = _cycle(sc, _Bench(sc, truth=False))
    c.run(sc.cycles)
    r = rec.record
    assert np.all(np.isnan(r.q)) and np.all(np.isnan(r.qd)) and np.all(np.isfinite(r.tau))
    # the pointing error at arrival from the sensors then (a real gimbal's only pose),
    # checked against this file's own kinematics (helpers.pointing, from the thesis' tables)
    reached = [e for e in ev.events if e.kind == "goal_reached"]
    assert len(reached) == 1 and reached[0].data["from"] == "sensors"
    q = [float(x) for x in r.q_meas[reached[0].k]]
    want = angle_deg(optical_axis_world(q), tuple(GOAL["target"]))  # type: ignore[arg-type]
    assert abs(reached[0].data["error_deg"] - want) < 1e-9, (reached[0].data, want)


# ---------------------------------------------------------------------------- inbox, tickets
def test_goals_and_commands_from_other_threads_are_answered_by_the_cycle() -> None:
    sc = _sc(duration=2.0, goal=[{"at": 0.0, **GOAL}])
    hw = _Bench(sc)
    inbox = GoalInbox()
    c, ev, _ = _cycle(sc, hw, inbox=inbox)
    tickets: dict[str, Ticket] = {}
    requests: dict[str, Any] = {
        "ok": {**GOAL, "target": [1.0, 0.0, 0.2], "arrive": 0.8, "id": "a"},
        "nan": {**GOAL, "target": [float("nan"), 1.0, 0.0]},
        "late": {**GOAL, "arrive": 0.001, "queue": True},
        "typo": {**GOAL, "tilr": 0.1},
        "cmd": {"command": "reboot"},
        "json": ["not", "an", "object"],
    }
    started = threading.Event()

    def producer() -> None:
        started.wait(5.0)
        for name, req in requests.items():
            tickets[name] = t = Ticket()
            inbox.put(req, t)

    th = threading.Thread(target=producer)
    th.start()
    for _ in range(50):
        c.step()
    started.set()
    th.join(5.0)
    answers: dict[str, Any] = {}
    for _ in range(1000):  # the cycle answers within its next cycles
        c.step()
        if len(tickets) == len(requests) and all(t.done for t in tickets.values()):
            answers = {n: t.wait(0.0) for n, t in tickets.items()}
            break
    assert answers["ok"]["ok"] and answers["ok"]["id"] == "a"
    assert answers["ok"]["t_arrive"] == pytest.approx(c.k * DT, abs=0.9)
    assert not answers["nan"]["ok"] and answers["nan"]["field"] == "target"
    assert "finite" in answers["nan"]["error"]
    assert not answers["late"]["ok"] and answers["late"]["field"] == "arrive"
    assert not answers["typo"]["ok"] and "tilr" in answers["typo"]["error"]
    assert not answers["cmd"]["ok"] and "reboot" in answers["cmd"]["error"]
    assert not answers["json"]["ok"] and "JSON object" in answers["json"]["error"]
    # The scenario's goal (sent at cycle 0) was replaced by "a", with the time, not reached.
    first = next(e for e in ev.events if e.kind == "goal_accepted")
    repl = [e for e in ev.events if e.kind == "goal_replaced"]
    assert [(e.data["id"], e.data["by"]) for e in repl] == [(first.data["id"], "a")]
    assert 0.05 <= repl[0].t < 0.4  # mid-motion, before its arrive time
    assert first.data["id"] not in [e.data["id"] for e in ev.events if e.kind == "goal_reached"]
    # the raw requests are in the events (a service log replays from them exactly)
    assert first.data["request"] == {**GOAL}
    typo = next(e for e in ev.events if e.kind == "goal_refused" and "tilr" in e.data["error"])
    assert typo.data["request"] == requests["typo"]
    assert next(e for e in ev.events if e.kind == "goal_refused"
                and "JSON object" in e.data["error"]).data["request"] == ["not", "an", "object"]
    assert Ticket().wait(0.0) is None  # unanswered: None, no exception


def test_inbox_is_bounded_and_refuses_beyond_capacity_at_once() -> None:
    inbox = GoalInbox(capacity=2, per_cycle=1)
    ts = [Ticket() for _ in range(3)]
    for t in ts:
        inbox.put(dict(GOAL), t)
    assert len(inbox) == 2 and not ts[0].done and not ts[1].done
    full = ts[2].wait(0.0)
    assert full is not None and not full["ok"] and "full" in full["error"]
    sc = _sc(goal=[{"at": 0.0, **GOAL}])
    c, ev, _ = _cycle(sc, _Bench(sc), inbox=inbox)
    c.step()  # per_cycle = 1: the scenario goal, then the first of the two, not both
    assert sum(1 for e in ev.events if e.kind.startswith("goal_")) == 1
    c.step()
    c.step()
    assert ts[0].done and ts[1].done


# ---------------------------------------------------------------------------- lifecycle
def test_health_cause_quick_stops_then_fault_then_reset_holds_the_current_pose() -> None:
    sc = _sc(duration=3.0, goal=[{"at": 0.0, **{**GOAL, "arrive": 2.0}}])
    hw = _Bench(sc)
    c, ev, rec = _cycle(sc, hw)
    c.run(300)
    assert c.state is State.MOVING
    hw.cause = Cause(CauseKind.HEARTBEAT_LOST, "node 2: heartbeat lost", node=2)
    c.run(5)
    assert hw.quick_stops == 1 and c.state is State.FAULT
    states = [(e.data["from"], e.data["to"]) for e in ev.events if e.kind == "state"]
    assert states[-2:] == [("moving", "quick-stopped"), ("quick-stopped", "fault")]
    stops = [e.data for e in ev.events if e.kind == "quick_stop"]
    assert stops == [{"cause": "node 2: heartbeat lost", "cause_kind": "heartbeat_lost",
                      "node": 2}]
    assert [e.data["by"] for e in ev.events if e.kind == "goal_replaced"] == ["quick_stop"]
    assert np.all(rec.record.tau[-4:] == 0.0)
    assert c.status()["faults"] == ["node 2: heartbeat lost"] and c.status()["state"] == "fault"
    assert c.status()["fault_kinds"] == ["heartbeat_lost"] and c.cause == hw.cause
    t = Ticket()
    c.inbox.put(dict(GOAL), t)
    c.step()
    refused = t.wait(0.0)
    assert refused is not None and not refused["ok"] and refused["field"] == "state"
    # The cause still there: fault_reset asks the drives but the cycle stays in FAULT.
    c.inbox.put({"command": "fault_reset"})
    c.run(3)
    assert hw.enable_calls == 1 and c.state is State.FAULT
    hw.cause = None
    c.step()
    assert c.state is State.HOLDING
    pose = list(hw.q_meas)
    assert rec.record.q_ref[-1].tolist() == pose  # holds where it is, not where it was going
    assert "enabled" in ev.kinds() and "fault_reset" in ev.kinds()
    # the enable that did not take (the cause still there) was said, once
    failed = [e for e in ev.events if e.kind == "enable_failed"]
    assert [(e.data["cause"], e.data["cause_kind"]) for e in failed] == [
        ("node 2: heartbeat lost", "heartbeat_lost")]
    t2 = Ticket()
    c.inbox.put({**GOAL, "arrive": 1.0}, t2)
    c.step()
    ok = t2.wait(0.0)
    assert ok is not None and ok["ok"]
    assert state_from_code(rec.record.state[-1]) is State.MOVING


def test_stop_decelerates_to_rest_then_holds_and_overruns_in_a_row_are_a_cause() -> None:
    # stop: no longer a step to the reference's pose (a jump in velocity) but a deceleration
    # at half the planner's acceleration limit (gimbal_rt.cycle.cycle STOP_DECEL), then held
    sc = _sc(duration=2.0, goal=[{"at": 0.0, **{**GOAL, "arrive": 1.5}}])
    c, ev, rec = _cycle(sc, _Bench(sc))
    c.run(200)
    ticket = Ticket()
    c.inbox.put({"command": "stop"}, ticket)
    c.step()
    assert c.state is State.STOPPING and not ticket.done
    c.run(1200)
    assert c.state is State.HOLDING
    assert ticket.wait(0.0) == {"ok": True, "command": "stop", "state": "holding"}
    held = rec.record.q_ref[-1].copy()
    c.run(50)
    assert np.all(rec.record.q_ref[-50:] == held)
    q = rec.record.q_ref[199:]  # from the last planned cycle on
    acc = np.abs(np.diff(q, 2, axis=0)) / DT**2
    limit = np.asarray(c.planner_cfg.max_acceleration)
    assert np.all(acc.max(axis=0) <= 0.5 * limit * 1.01 + 1e-6), acc.max(axis=0)
    assert np.abs(np.diff(q[-60:], axis=0)).max() == 0.0  # at rest
    assert [e.data["by"] for e in ev.events if e.kind == "goal_replaced"] == ["stop"]
    assert c.timing.misses == 0  # lockstep: no deadlines


def test_late_cycles_that_run_are_counted_never_a_stop() -> None:
    """A 10 us period, which no cycle in Python meets: every cycle ends late, but each one
    ran and sent its torque; with no stall (re-anchoring off) that is counted, not a cause."""
    sc = _sc(duration=1.0, goal=[{"at": 0.0, **GOAL}])
    hw = _Bench(sc)
    spec = dataclasses.replace(spec_from_scenario(sc, GAINS, default_params()), overrun_limit=3)
    c = Cycle(spec, hw, RealtimeClock(1e-5, lock_memory=False, warn=lambda m: None,
                                      stall_periods=10**9), [EventList()])
    c.run(10)
    assert c.state.running and hw.quick_stops == 0
    assert c.timing.misses == 10 and c.timing.overruns == 10 and c.timing.skipped_in_a_row == 0


def test_cycles_skipped_in_a_row_stop_the_gimbal() -> None:
    """The same 10 us period with stalls re-anchored after 2 periods: each cycle skips those
    it overran; once 30 skipped cycles add up with no cycle on time between them (the late
    ones that ran do not end the run), the loop quick-stops, naming the count."""
    sc = _sc(duration=1.0, goal=[{"at": 0.0, **GOAL}])
    hw = _Bench(sc)
    spec = dataclasses.replace(spec_from_scenario(sc, GAINS, default_params()), overrun_limit=30)
    ev = EventList()
    c = Cycle(spec, hw, RealtimeClock(1e-5, lock_memory=False, warn=lambda m: None,
                                      stall_periods=2), [ev])
    c.run(200)
    assert c.state is State.FAULT and hw.quick_stops == 1
    assert c.cause is not None and c.cause.kind is CauseKind.LOOP_STALLED, c.cause
    n = c.cause.count
    assert n is not None and n >= 30 and "cycles missed in a row" in c.cause.text, c.cause
    timing = [e for e in ev.events if e.kind == "timing"]
    skipped = sum(e.data["skipped"] for e in timing)
    assert skipped >= 30 and c.timing.skipped >= 30, (skipped, c.timing.skipped)


class _Booting(_Bench):
    """Drives not yet enabled at cycle 0: ``enable()`` walks them there in ``walk`` cycles
    (or fails with ``fail`` after them); the torque quantum is known only once enabled."""

    def __init__(self, sc: Any, walk: int = 4, fail: Cause | None = None) -> None:
        super().__init__(sc)
        self._enabled = False
        self.walk, self.fail = walk, fail
        self.left: int | None = None

    @property
    def torque_quantum(self) -> tuple[float, ...] | None:
        return (8.3e-3,) * 3 if self._enabled else (0.0, 0.0, 0.0)

    @torque_quantum.setter
    def torque_quantum(self, value: Any) -> None:
        pass

    def enable(self) -> None:
        self.enable_calls += 1
        self.left = self.walk

    def read(self, k: int) -> None:
        super().read(k)
        if self.left is not None:
            self.left -= 1
            if self.left <= 0:
                self.left = None
                if self.fail is None:
                    self._enabled = True
                else:
                    self.cause = self.fail


def test_booting_enables_the_drives_in_its_own_cycles_and_then_sets_the_quantum() -> None:
    sc = _sc(goal=[{"at": 0.0, **GOAL}])
    hw = _Booting(sc)
    c, ev, rec = _cycle(sc, hw)
    c.run(20)
    assert hw.enable_calls == 1  # asked once, in cycle 0
    states = [(e.k, e.data["from"], e.data["to"]) for e in ev.events if e.kind == "state"]
    assert states[0] == (4, "booting", "holding")
    assert np.all(rec.record.tau[:4] == 0.0) and np.any(rec.record.tau[4:] != 0.0)
    ctrl = c.controller
    assert isinstance(ctrl, GimbalController) and ctrl._quantum == (8.3e-3,) * 3
    # a walk that fails: FAULT with the cause, said as enable_failed; enable retries
    hw2 = _Booting(sc, fail=Cause(CauseKind.ENABLE_FAILED,
                                  "node 1, enable: not OPERATION ENABLED after 1 s", node=1))
    c2, ev2, _ = _cycle(sc, hw2)
    c2.run(10)
    assert c2.state is State.FAULT and c2.cause == hw2.fail
    assert [e.data for e in ev2.events if e.kind == "enable_failed"] == [hw2.fail.fields()]
    to_fault = [e.data for e in ev2.events if e.kind == "state" and e.data["to"] == "fault"]
    assert [d["cause_kind"] for d in to_fault] == ["enable_failed"]
    hw2.fail, hw2.cause = None, None
    c2.inbox.put({"command": "enable"})
    c2.run(10)
    assert hw2.enable_calls == 2 and c2.state.running


def test_the_loop_closes_only_on_a_cycle_whose_every_axis_was_measured() -> None:
    """Drives enabled at cycle 4, link 2's TPDO1 missing at 4 and 5: HOLDING from cycle 6
    (cycle._arm says why: a pose taken from what the hardware kept is one no log row has)."""
    sc = _sc(goal=[{"at": 0.0, **GOAL}])
    hw = _Booting(sc)
    hw.stale = {4: {1}, 5: {1}}
    c, ev, rec = _cycle(sc, hw)
    c.run(8)
    states = [(e.k, e.data["from"], e.data["to"]) for e in ev.events if e.kind == "state"]
    assert states[0] == (6, "booting", "holding")
    assert np.all(rec.record.tau[:6] == 0.0) and np.any(rec.record.tau[6:] != 0.0)
    assert not [e for e in ev.events if e.kind == "bridged"]  # nothing stale once closed


class _Stalling(_Bench):
    """One read that blocks for ``stall_s`` (a loop stalled by something else)."""

    def __init__(self, sc: Any, at: int, stall_s: float) -> None:
        super().__init__(sc)
        self.at, self.stall_s = at, stall_s
        self.clock: RealtimeClock | None = None
        self.t0_before = 0

    def read(self, k: int) -> None:
        if k == self.at:
            assert self.clock is not None
            self.t0_before = self.clock.t0_ns
            threading.Event().wait(self.stall_s)
        super().read(k)


@pytest.mark.parametrize("limit", [None, 3])
def test_a_stall_is_counted_once_and_the_deadlines_reanchored(limit: int | None) -> None:
    """A 60 ms stall on a 2 ms clock: about 30 cycles never ran. Counted once (one timing
    event, the skipped cycles as misses), the clock re-anchored: no backlog of cycles run
    back to back. With an overrun limit the stall is a cause (the loop stalled)."""
    sc = _sc(duration=2.0, goal=[{"at": 0.0, **GOAL}])
    hw = _Stalling(sc, at=10, stall_s=0.06)
    spec = dataclasses.replace(spec_from_scenario(sc, GAINS, default_params()), overrun_limit=limit)
    ev = EventList()
    clock = RealtimeClock(2e-3, lock_memory=False, warn=lambda m: None)
    hw.clock = clock
    c = Cycle(spec, hw, clock, [ev])
    c.run(40)
    # the injected stall: one event, at the wake-up after it (cycle 11: cycle 10's read
    # stalled); this VM may add stalls of its own elsewhere, which are counted alike
    stalls = [e for e in ev.events if e.kind == "timing" and "skipped" in e.data and e.k == 11]
    assert len(stalls) == 1, ev.events
    skipped = stalls[0].data["skipped"]
    assert skipped >= 25 and stalls[0].data["stall_ms"] >= 50.0  # the sleep is >= 60 ms
    assert c.timing.misses >= skipped
    # re-anchored: the deadlines moved on by the skipped cycles (cycle 11 ran at once)
    assert clock.t0_ns - hw.t0_before >= skipped * 2_000_000
    if limit is None:
        assert c.state.running
    else:
        assert c.state is State.FAULT and c.cause is not None
        assert c.cause.kind is CauseKind.LOOP_STALLED and "stalled" in c.cause.text


# ---------------------------------------------------------------------------- bridging
@pytest.mark.parametrize("mode", ["lpv", "lpv-ftc"])
def test_a_missing_tpdo1_is_bridged_and_counted(mode: str) -> None:
    sc = _sc(duration=1.5, controller={"mode": mode},
             sine=[{"axis": 2, "amplitude": 0.3, "period": 1.0}])
    hw = _Bench(sc)
    hw.stale = {1200: {1}, 1201: {1}}
    c, ev, rec = _cycle(sc, hw)
    c.run(sc.cycles)
    r = rec.record
    bridged = [e for e in ev.events if e.kind == "bridged"]
    # one event where bridging starts, one where it ends with the count: not one per cycle
    assert [(e.k, e.data["axis"], e.data["phase"]) for e in bridged] == [
        (1200, 2, "start"), (1202, 2, "end")]
    assert bridged[1].data["cycles"] == 2
    assert c.bridged == 2 and c.status()["bridged_axes"] == [0, 2, 0]
    truth = r.q[1199:1203, 1]
    seen = r.q_meas[1199:1203, 1]
    if mode == "lpv":  # last value advanced by its rate
        assert seen[1] == seen[0] + r.qd_meas[1199, 1] * DT
    # The bridge is a prediction: within 2x the sensor's own error of the truth, while the
    # stale value (what the master keeps) lags by one cycle of motion.
    sensor_err = float(np.max(np.abs(r.q_meas[1100:1199, 1] - r.q[1100:1199, 1])))
    assert np.all(np.abs(seen[1:3] - truth[1:3]) <= 2.0 * sensor_err + 2e-4)


@pytest.mark.parametrize("estimator", ["kinematic", "rls"])
def test_bridged_runs_are_no_sensor_fault(estimator: str) -> None:
    """Healthy sensors, TPDO1s lost now and then while the gimbal moves (a loaded bus): the
    FTC must keep every estimate at the healthy sensor (gamma 1, offset 0: nothing injected).
    Bridging on the observer's position put its model error into the readings for the
    bridged cycles, a jump there and back that the kinematic estimator took for a fault."""
    sc = _sc(duration=3.0, controller={"mode": "lpv-ftc"}, ftc={"estimator": estimator},
             goal=[{"at": 1.2, "target": [1.0, 1.0, 0.5], "tilt": 0.1, "arrive": 1.5}])
    hw = _Bench(sc)
    # 1, 2 or 3 cycles lost on one axis or all, every 37 cycles from the grace's end on
    hw.stale = {k + j: ({1} if n % 2 else {0, 1, 2})
                for n, k in enumerate(range(1100, 2900, 37)) for j in range(1 + n % 3)}
    c, ev, rec = _cycle(sc, hw)
    c.run(sc.cycles)
    r = rec.record
    assert c.bridged >= 100 and c.state.running
    est = np.concatenate([r.gamma_q - 1.0, r.offset_q, r.gamma_qd - 1.0, r.offset_qd], axis=1)
    assert np.max(np.abs(est[1000:])) == 0.0, np.argwhere(est[1000:] != 0.0)[:5] + [1000, 0]


# ---------------------------------------------------------------------------- clocks, timing
def test_timing_stats_percentiles_and_fixed_memory() -> None:
    ts = TimingStats()
    rng = np.random.default_rng(3)
    lat = rng.integers(0, 400_000, 5000)  # ns
    for i, x in enumerate(lat.tolist()):
        ts.record(x, 2 * x, 0, missed=i in (10, 11, 12, 40))
    ts.record(50_000_000, 0, 0, False)  # 50 ms: the overflow bin, max kept exactly
    snap = ts.snapshot()
    assert len(ts.lateness.bins) == HIST_BINS_US + 1
    assert snap["cycles"] == 5001 and snap["misses"] == 4 and snap["max_misses_in_a_row"] == 3
    all_us = np.append(lat, 50_000_000) / 1000.0
    for p in (50, 99):
        assert abs(snap[f"lateness_p{p}_us"] - np.percentile(all_us, p)) <= 1.5
    assert snap["lateness_max_us"] == 50_000.0
    assert abs(snap["compute_p99_us"] - np.percentile(2 * all_us[:-1], 99)) <= 2.5


def test_realtime_clock_deadlines_are_absolute_and_it_restores_what_it_took() -> None:
    msgs: list[str] = []
    clock = RealtimeClock(2e-3, priority=10, cpu=0, lock_memory=True, warn=msgs.append)
    gc_before = gc.isenabled()
    clock.start()
    try:
        assert not gc.isenabled()
        assert len(msgs) == (1 if clock.missing else 0)
        for item in clock.missing:  # the one warning names everything missing
            assert item.split(" (")[0] in msgs[0]
        lates = [clock.wait(k) for k in range(20)]
        assert all(x >= 0.0 for x in lates)
        assert clock.now_ns() >= clock.deadline_ns(19)
        # No drift: deadline k is t0 + (k + 1) period exactly, whatever the waits took.
        assert clock.deadline_ns(3_600_000) - clock.deadline_ns(0) == 3_600_000 * 2_000_000
    finally:
        clock.stop()
    assert gc.isenabled() == gc_before


def test_cycle_on_a_realtime_clock_in_its_thread_answers_status_and_stops() -> None:
    sc = _sc(duration=100.0, goal=[{"at": 0.0, **GOAL}])
    msgs: list[str] = []
    c, ev, _ = _cycle(sc, _Bench(sc), clock=RealtimeClock(1e-3, lock_memory=False,
                                                          warn=msgs.append))
    stop = threading.Event()
    th = threading.Thread(target=c.run, args=(None, stop))
    th.start()
    statuses = []
    try:
        while c.k < 200 and th.is_alive():
            statuses.append(c.status())
            threading.Event().wait(0.01)
    finally:
        stop.set()
        th.join(10.0)
    assert not th.is_alive()
    s = c.status()
    assert s["state"] in ("holding", "moving") and s["timing"]["cycles"] == c.k >= 200
    assert s["timing"]["phase_hops"] == c.clock.hops  # type: ignore[attr-defined]
    assert s["timing"]["lateness_p99_us"] is not None and statuses
    assert "goal_accepted" in ev.kinds()


def test_sim_realtime_reports_misses_from_the_timing_stats() -> None:
    sc = _sc(duration=0.2, sine=[{"axis": 1, "amplitude": 0.1, "period": 1.0}])
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        s = SimRunner(sc, realtime=True, record=False).run().summary
    assert len([w for w in caught if "real-time clock" in str(w.message)]) <= 1
    assert s["realtime"] and s["timing"]["cycles"] == 200
    assert s["deadline_misses"] == s["timing"]["misses"]


# ---------------------------------------------------------------------------- sinks, record
def test_metrics_sink_gives_the_same_summary_inline_background_or_from_the_record() -> None:
    sc = _sc(duration=5.0, goal=[{"at": 0.0, **{**GOAL, "arrive": 3.0}}],
             fault=[{"axis": 1, "sensor": "position", "start": 4.0, "gain": 0.8}])
    rec = CycleRecord(sc.cycles)
    sinks = [MetricsSink(Metrics(sc), background=b) for b in (False, True)]
    sinks.append(MetricsSink(Metrics(sc), record=rec))
    c = Cycle(spec_from_scenario(sc, GAINS, default_params()), ModelHardware(sc, default_params()),
              sinks=[*sinks, RecordSink(rec)])
    c.run(sc.cycles)
    out = []
    for m in sinks:
        m.close()
        out.append(m.metrics.summary(1.0, m.goals, [], c.hardware.sensors))  # type: ignore[attr-defined]
    assert out[0] == out[1] == out[2]
    g = out[0]["goals"][0]
    assert g["accepted"] and g["error_deg_at_arrive"] < 0.05


def test_record_layout_by_name() -> None:
    assert [n for n, _ in FIELDS][-4:] == ["lateness_us", "compute_us", "bus_wait_us", "state"]
    assert NCOL == len(COLUMNS) == sum(n for _, n in FIELDS)
    assert all(n.endswith("_us") for n, _ in FIELDS if n.endswith("_us") or n.startswith("wall"))
    r = CycleRecord(0)
    for k in range(3000):  # grows past its preallocation
        r.append(tuple(float(k) for _ in range(NCOL)))
    assert r.n == 3000 and r.field("state")[-1] == 2999.0
    assert field_slice("q_ref") == slice(2, 5)
    with pytest.raises(KeyError, match="fields"):
        r.field("nope")


class _Recording(_Bench):
    """The busless model that keeps the torque of each ``write``."""

    def __init__(self, sc: Any) -> None:
        super().__init__(sc)
        self.written: list[float] = [math.nan] * 3

    def write(self, tau: Any) -> None:
        self.written = [float(x) for x in tau]
        super().write(tau)


@pytest.mark.parametrize("mode", ["lpv", "lpv-ftc"])
def test_the_row_holds_each_field_by_its_name_in_fields(mode: str) -> None:
    """Each column of every row, found by its name in FIELDS, against the object it reports
    at that cycle (the cycle's reference, the hardware's measurement and torque, the observers'
    estimates, the lifecycle code); every field of FIELDS is checked, and a row builder whose
    sources lack a field of FIELDS, have one more or the wrong width is refused, naming it."""
    sc = _sc(duration=0.3, controller={"mode": mode}, goal=[{"at": 0.0, **GOAL}])
    hw = _Recording(sc)
    c: Cycle
    checked: set[str] = set()

    def expected() -> dict[str, list[float]]:
        ftc = c.ftc
        if ftc is not None:
            ax = ftc.axes
            hat = ([a.q_hat for a in ax], [a.qd_hat for a in ax])
            est = ([a.est_q.gamma for a in ax], [a.est_q.offset for a in ax],
                   [a.est_qd.gamma for a in ax], [a.est_qd.offset for a in ax])
        else:
            hat = (list(c.controller.q_used), list(c.controller.v_used))
            est = ([1.0] * 3, [0.0] * 3, [1.0] * 3, [0.0] * 3)
        truth = hw.truth()
        assert truth is not None
        return {"cycle": [c.k], "t": [c.k * DT], "q_ref": list(c.ref), "q_meas": list(hw.q_meas),
                "qd_meas": list(hw.qd_meas), "q_hat": hat[0], "qd_hat": hat[1],
                "tau": hw.written, "gamma_q": est[0], "offset_q": est[1], "gamma_qd": est[2],
                "offset_qd": est[3], "q": list(truth[:3]), "qd": list(truth[3:]),
                "lateness_us": [0.0], "compute_us": [0.0], "bus_wait_us": [0.0],
                "state": [c.state.code]}

    def on_row(row: tuple[float, ...]) -> None:
        want = expected()
        assert list(want) == [n for n, _ in FIELDS]  # this test knows every field
        for name, values in want.items():
            sl = field_slice(name)
            got = [row[sl]] if isinstance(sl, int) else list(row[sl])
            assert got == values, (c.k, name, got, values)
            checked.add(name)

    c = Cycle(spec_from_scenario(sc, GAINS, default_params()), hw,
              sinks=[CallbackSink(on_row)])
    c.run(120)
    assert checked == {n for n, _ in FIELDS} and c.state is State.MOVING
    full = {name: ("0.0",) * n for name, n in FIELDS}
    assert len(row_builder(("x",), full)(1)) == NCOL
    with pytest.raises(ValueError, match="'state'"):
        row_builder(("x",), {n: v for n, v in full.items() if n != "state"})
    with pytest.raises(ValueError, match="'extra'"):
        row_builder(("x",), {**full, "extra": ("0.0",)})
    with pytest.raises(ValueError, match="'q_ref' is 3 wide, 2 given"):
        row_builder(("x",), {**full, "q_ref": ("0.0", "0.0")})


def test_timing_stats_count_overruns_and_stalls_apart_from_the_cycles_a_stall_skipped() -> None:
    ts = TimingStats()
    for i in range(100):
        ts.record(1000, 1000, 0, missed=i in (5, 6))
    ts.record_stall(12)  # one stall of 12 periods
    ts.record(1000, 1000, 0, missed=False)
    snap = ts.snapshot()
    assert (snap["overruns"], snap["stalls"], snap["skipped"]) == (2, 1, 12)
    assert snap["misses"] == 2 + 12  # every cycle that was not done by its deadline
    assert snap["max_misses_in_a_row"] == 12


def _pm_qos() -> int | None:
    import os
    import struct

    from gimbal_rt.cycle.clock import PM_QOS_PATH
    try:
        with open(PM_QOS_PATH, "rb") as f:  # reading gives the effective request (s32)
            return int(struct.unpack("=i", f.read(4))[0])
    except OSError:
        return None if os.geteuid() == 0 else -1


def test_realtime_clock_holds_the_pm_qos_latency_while_running_and_gives_it_back() -> None:
    """cyclictest holds /dev/cpu_dma_latency at 0 while it measures; the clock does the same
    (else one warning names it). The kernel's own reading of the request is the check."""
    before = _pm_qos()
    msgs: list[str] = []
    clock = RealtimeClock(1e-3, lock_memory=False, cpu_dma_latency_us=0, warn=msgs.append)
    clock.start()
    try:
        during = _pm_qos()
    finally:
        clock.stop()
    after = _pm_qos()
    if before is None or before == -1:  # no device, or not root: named in the warning
        assert any("/dev/cpu_dma_latency 0 us" in m for m in msgs), msgs
        return
    assert during == 0 and not any("cpu_dma_latency" in m for m in msgs)
    assert after == before
    with pytest.raises(ValueError, match="cpu_dma_latency_us"):
        RealtimeClock(1e-3, cpu_dma_latency_us=-5)


def test_quiet_phase_puts_the_deadlines_where_no_interrupt_straddles_them() -> None:
    """Interrupts starting at 0-15 us and at 500 us of every 1 ms period (a tick, a second
    source): 10 us bins, a 120 us window before the deadline. By hand: the windows holding no
    gap end at bins 13..49 (deadlines 140..500 us) and 62..99 (630..1000 us); the longer run's
    middle, bin 81, is the deadline at 820 us."""
    from gimbal_rt.cycle.phase import quiet_phase

    period = 1_000_000
    gaps = [k * period + off for k in range(50) for off in (3_000, 15_000, 500_000)]
    phase = quiet_phase(gaps, period)
    assert phase == 820_000
    assert not any(0 <= (phase - g) % period <= 120_000 for g in gaps)
    assert quiet_phase([], period) is None  # nothing seen: the deadlines stay where they fall


def _sweep(guard: PhaseGuard | None, x_ns: int, drift_ns: int, cycles: int,
           ticks: tuple[tuple[int, int], ...] = (), gap_ns: int = 7_500,
           spin_ns: int = 200_000) -> tuple[int, int]:
    """An interrupt every period, beginning ``x_ns`` before the deadline and ``drift_ns``
    later each cycle (negative: nearer the deadline), and ``ticks`` (x_ns, every n cycles) at a
    fixed phase: the cycles it straddles (late) and the hops the guard made."""
    late = hops = 0
    shift = 0
    for k in range(cycles):
        seen = sorted(g for g in [x_ns] + [x + shift for x, n in ticks if k % n == 0]
                      if 0 <= g < spin_ns)
        late += any(g < gap_ns for g in seen)
        hop = 0
        if guard is not None:  # what the spin sees: its last two gaps
            hop = guard.hop(k, *(seen + [None, None])[:2])
        if hop:
            hops += 1
            x_ns += hop  # later deadlines: the interrupt falls further before them
            shift += hop
        x_ns -= drift_ns
    return late, hops


def test_phase_guard_keeps_a_drifting_interrupt_off_the_deadlines() -> None:
    """The hypervisor's 1 kHz tick measured on this VM: ~7.5 us every period, drifting 25-30
    us/s against the guest's clock (gimbal_rt.cycle.phase "Guard"). By hand, without a
    guard, it straddles 7,500 / 30 = 250 deadlines in a row at each crossing. With the guard:
    none as it drifts in (seen coming in the spin), at most the two that show it recurring as
    it drifts out (it comes from after the deadline, unseen), one hop a crossing; with the
    kernel's tick every 4th cycle 55 us before the deadline as well, still none and one hop
    (a plain hop of 7.5 + 20 us would have put that tick under the guard's 25 us); a single
    gap is no reason to hop, and a tick that sits on the deadline is hopped away from."""
    assert _sweep(None, 150_000, 30, 10_000) == (250, 0)
    assert _sweep(None, -50_000, -30, 10_000) == (250, 0)
    assert _sweep(PhaseGuard(), 150_000, 30, 10_000) == (0, 1)
    late, hops = _sweep(PhaseGuard(), -50_000, -30, 10_000)
    assert late <= 2 and hops == 1
    assert _sweep(PhaseGuard(), 150_000, 30, 10_000, ticks=((55_000, 4),)) == (0, 1)
    lone = PhaseGuard()
    assert all(lone.hop(k, 10_000 if k % 50 == 0 else None) == 0 for k in range(1000))
    late, hops = _sweep(PhaseGuard(), 400_000, 0, 1000, ticks=((3_000, 4),))
    assert late <= 2 and hops == 1
    with pytest.raises(ValueError, match="phase guard"):
        PhaseGuard(guard_ns=0)


def test_realtime_clock_moves_its_deadlines_and_phase_by_the_guards_hop() -> None:
    """A hop of 30 us after cycle 3: cycle 4 and every later one due 30 us later, the phase
    with them (a re-anchoring keeps it), counted once (the cycle's timing counts the clock's
    hops: test_cycle_on_a_realtime_clock_in_its_thread_answers_status_and_stops). No stall
    re-anchors the deadlines in between (``stall_periods``: a busy host cannot move them)."""
    class Hop30:
        def hop(self, k: int, near_ns: int | None, before_ns: int | None = None) -> int:
            return 30_000 if k == 3 else 0

    clock = RealtimeClock(2e-3, lock_memory=False, warn=lambda m: None, stall_periods=1000)
    clock.start()
    try:
        clock.guard = Hop30()  # type: ignore[assignment]
        for k in range(3):
            clock.wait(k)
        before, ph = clock.deadline_ns(4), clock.phase_ns
        clock.wait(3)
        assert clock.hopped == 30_000 and clock.hops == 1
        assert clock.deadline_ns(4) - before == 30_000
        if ph is not None:
            assert clock.phase_ns == (ph + 30_000) % clock.period_ns
            clock.reanchor(9)
            assert clock.deadline_ns(9) % clock.period_ns == clock.phase_ns
        clock.wait(9)
        assert clock.hopped == 0 and clock.hops == 1
    finally:
        clock.stop()
    assert RealtimeClock(1e-3, guard=False).guard is None


def test_realtime_clock_keeps_its_deadlines_at_the_phase_it_chose() -> None:
    """At start, after a re-anchoring and after a stall, every deadline is at the phase the
    start-up spin chose (when it saw interrupts; else anywhere) and at least one period on."""
    clock = RealtimeClock(2e-3, lock_memory=False, warn=lambda m: None)
    clock.start()
    try:
        ph, p = clock.phase_ns, clock.period_ns
        t = time.monotonic_ns()
        phases = [clock.deadline_ns(0) % p]
        assert clock.deadline_ns(0) - t <= 2 * p
        clock.reanchor(7)
        t = time.monotonic_ns()
        due = clock.deadline_ns(7)
        phases.append(due % p)
        assert 0 < due - t <= 2 * p
        clock.wait(7)
        time.sleep(0.02)  # a stall of ten periods
        clock.wait(8)
        assert clock.stalled >= 5
        after = clock.deadline_ns(9)
        phases.append(after % p)
        assert 0 < after - time.monotonic_ns() <= 2 * p
        if ph is not None:
            assert set(phases) == {ph}
    finally:
        clock.stop()
    unaligned = RealtimeClock(2e-3, lock_memory=False, warn=lambda m: None, align=False)
    unaligned.start()
    unaligned.stop()
    assert unaligned.phase_ns is None


_RESERVE = """
import json, os, threading
from gimbal_rt.cycle.cpu import reserve_cpu
before = threading.Thread(target=threading.Event().wait, daemon=True)
before.start()  # a thread that exists before the reservation (as the BLAS workers do)
r = reserve_cpu("last")
seen = {}
t = threading.Thread(target=lambda: seen.update(born=sorted(os.sched_getaffinity(0))))
t.start(); t.join()
tasks = {tid: sorted(os.sched_getaffinity(int(tid))) for tid in os.listdir("/proc/self/task")}
r.release()
back = sorted(os.sched_getaffinity(before.native_id))
print(json.dumps({"cpu": r.cpu, "others": sorted(r.others), "tasks": tasks, "back": back,
                  **seen}))
"""


def test_reserve_cpu_moves_every_thread_off_the_cycles_cpu_and_back() -> None:
    """realtime.cpu "last" (a child process: it moves every thread of its process): the
    highest CPU this process may use (os.sched_getaffinity, not the code under test) is kept
    free: the threads there before and the calling one move to the others, a thread started
    later is born there, and ``release`` gives them all back; a CPU not allowed is refused
    naming the allowed ones."""
    import json
    import subprocess
    import sys

    from gimbal_rt.cycle.cpu import reserve_cpu

    allowed = sorted(os.sched_getaffinity(0))
    if len(allowed) < 2:
        pytest.skip("one CPU: nothing to keep free")
    r = subprocess.run([sys.executable, "-c", _RESERVE], capture_output=True, text=True,
                       timeout=60, check=True)
    got = json.loads(r.stdout)
    assert got["cpu"] == allowed[-1] and got["others"] == allowed[:-1]
    assert all(cpus == allowed[:-1] for cpus in got["tasks"].values()), got
    assert got["born"] == allowed[:-1] and got["back"] == allowed
    assert reserve_cpu(None).cpu is None and not reserve_cpu(None).others
    with pytest.raises(ValueError, match=r"realtime.cpu 4096: not one of the CPUs this "
                                         r"process may use \(0"):
        reserve_cpu(4096)


def test_sinks_idle_is_called_once_per_cycle_after_the_row() -> None:
    """Sinks hand over to their threads in ``idle`` (after the cycle's work), never in the
    middle of it: the order of the calls the cycle makes."""
    calls: list[str] = []

    class _Idle:
        def on_cycle(self, row: tuple[float, ...]) -> None:
            calls.append("row")

        def on_event(self, event: Any) -> None:
            calls.append("event")

        def idle(self) -> None:
            calls.append("idle")

        def close(self) -> None:
            pass

    sc = _sc(duration=0.01, goal=[{"at": 0.0, **GOAL}])
    spec = spec_from_scenario(sc, GAINS, default_params())
    c = Cycle(spec, _Bench(sc), LockstepClock(), [_Idle()])
    c.run(10)
    assert calls.count("row") == calls.count("idle") == 10
    rows = [i for i, x in enumerate(calls) if x == "row"]
    idles = [i for i, x in enumerate(calls) if x == "idle"]
    assert all(r < i for r, i in zip(rows, idles, strict=True))
    assert "event" in calls and calls[-1] == "idle"


def test_helper_gate_raises_each_helper_thread_once_to_its_priority() -> None:
    """``priority``: a helper thread that waits at the gate runs SCHED_FIFO at that priority
    from then on (read back with os.sched_getscheduler / sched_getparam: the kernel's word);
    the thread that made the gate, which never waited, keeps its policy; an out-of-range
    priority is refused."""
    from gimbal_rt.cycle.gate import HelperGate

    with pytest.raises(ValueError, match=r"helper priority: expected 1..99, got 0"):
        HelperGate(RealtimeClock(0.01), lambda: 0, priority=0)
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(1))
        os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
    except PermissionError:
        pytest.skip("SCHED_FIFO not permitted here")
    clock = RealtimeClock(0.01, lock_memory=False, switch_interval=None, warn=lambda m: None,
                          align=False)
    gate = HelperGate(clock, lambda: 0, priority=3)
    seen: dict[str, Any] = {}

    def helper() -> None:
        gate.wait()
        gate.wait()
        seen["policy"] = os.sched_getscheduler(0)
        seen["priority"] = os.sched_getparam(0).sched_priority
        seen["tid"] = threading.get_native_id()

    clock.start()
    try:
        t = threading.Thread(target=helper)
        t.start()
        t.join(10)
    finally:
        clock.stop()
    assert seen["policy"] == os.SCHED_FIFO and seen["priority"] == 3, seen
    assert gate.raised == {seen["tid"]}
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def test_helper_gate_keeps_helper_work_out_of_the_cycles_wake_up() -> None:
    """A helper about to work: at once while the cycle's next wake-up is far, else after the
    wake-up and the cycle's work (sleep never returns early: the order is what is checked)."""
    from gimbal_rt.cycle.gate import HelperGate

    clock = RealtimeClock(0.01, lock_memory=False, switch_interval=None, warn=lambda m: None)
    gate = HelperGate(clock, lambda: 0, need_s=300e-6, work_s=600e-6)
    gate.wait()  # the clock does not run: no wait
    assert gate.waits == 0
    clock.start()
    try:
        clock.t0_ns = time.monotonic_ns()  # cycle 0 wakes in 9.8 ms: room
        gate.wait()
        assert gate.waits == 0
        # cycle 0 wakes in 100 us: the helper waits until 600 us after that wake-up
        wake = time.monotonic_ns() + 100_000
        clock.t0_ns = wake + clock.spin_ns - clock.period_ns
        gate.wait()
        assert gate.waits == 1 and time.monotonic_ns() >= wake + gate.work_ns
        clock.t0_ns -= 50 * clock.period_ns  # the cycle far behind (a stall): no wait
        gate.wait()
        assert gate.waits == 1
    finally:
        clock.stop()
