"""``replay --verify`` of a service log whose quick stop fell on a stalled cycle (issue [U]).

A service-like run: the service's own CycleSpec (gimbal_rt.service.spec.build_spec of the
built-in defaults), its log metadata (gimbal_rt.log.meta.service_metadata) and a real MCAP log
(gimbal_rt.log.sink.McapSink, the writer process), on the busless model; a clock that reports a
stall of 3 skipped cycles on purpose (the real clock's stall: the cycle count goes on, the wait
says ``stalled``) on the very cycle of a quick stop, caused either by a drive fault (an EMCY
from ``health()``) or by the disabling stop a ``shutdown`` request asked for. Replay (the CLI,
``replay LOG --verify``) must find every cycle identical: the stall is a wall-clock event, the
quick stop is not, and the log holds both at one cycle.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from gimbal_rt.cli import main
from gimbal_rt.cycle import Cycle, EventList, LockstepClock
from gimbal_rt.hardware import Cause, CauseKind
from gimbal_rt.log.meta import service_metadata
from gimbal_rt.log.sink import McapSink
from gimbal_rt.model import default_params
from gimbal_rt.service.config import load_config
from gimbal_rt.service.spec import build_spec
from gimbal_rt.sim.hardware import ModelHardware
from gimbal_rt.sim.scenario import scenario_from_dict
from gimbal_rt.synthesis.gains import default_gains

SKIPPED = 3  # cycles the stall skips: >= 2, as the issue asks; under the default limit (20)
CYCLES = 700
EMCY = Cause(CauseKind.EMCY, "node 2: EMCY 0x4310 (excess temperature)", node=2, code=0x4310)


class _StallClock(LockstepClock):
    """Lockstep, timed, and a stall of SKIPPED cycles reported by the wait of cycle ``at``."""

    def __init__(self, at: int) -> None:
        super().__init__(timed=True)
        self.at = at

    def wait(self, k: int) -> float:
        self.stalled = SKIPPED if k == self.at else 0
        return SKIPPED * 1e-3 if k == self.at else 0.0


class _Drives(ModelHardware):
    """The busless model whose drive 2 sends an EMCY at cycle ``fault_at`` (None: never)."""

    def __init__(self, fault_at: int | None) -> None:
        sc = scenario_from_dict({"duration": CYCLES * 1e-3, "seed": 3,
                                 "initial": {"q": [0.1, -0.2, 0.05]}})
        super().__init__(sc, default_params())
        self.fault_at = fault_at
        self._k = -1

    def read(self, k: int) -> None:
        self._k = k
        super().read(k)

    def health(self) -> Cause | None:
        return EMCY if self.fault_at is not None and self._k >= self.fault_at else None


def _run(path: Path | None, stall_at: int, fault_at: int | None,
         shutdown_at: int | None) -> tuple[EventList, int]:
    """The run (logged to ``path`` if given); its events and its first quick-stop cycle."""
    params = default_params()
    cfg = load_config(None)
    spec = build_spec(cfg, default_gains(params), params)
    hw = _Drives(fault_at)
    ev = EventList()
    sinks: list[Any] = [ev]
    log = None
    if path is not None:
        md = service_metadata(spec, "", cfg.source, hw)
        log = McapSink(path, metadata=md, lossless=True, dt=spec.dt)
        sinks.append(log)
    cycle = Cycle(spec, hw, _StallClock(stall_at), sinks)
    try:
        cycle.run(300)
        if shutdown_at is not None:  # the service's SIGTERM request, at a cycle of our choosing
            cycle.run(shutdown_at - cycle.k)
            cycle.inbox.put({"command": "shutdown"})
        cycle.run(CYCLES - cycle.k)
    finally:
        if log is not None:
            log.close()
    stops = [e.k for e in ev.events if e.kind == "quick_stop"]
    return ev, stops[0] if stops else -1


def _log_events(path: Path) -> list[dict[str, Any]]:
    with open(path, "rb") as f:
        return [json.loads(m.data) for _s, c, m in make_reader(f).iter_messages()
                if c.topic == "/gimbal/events"]


@pytest.mark.parametrize("how", ["emcy", "shutdown"])
def test_replay_verifies_a_quick_stop_on_a_stalled_cycle(
        how: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    if how == "emcy":
        k_stop, fault_at, shutdown_at = 450, 450, None
    else:  # where the disabling stop's quick stop falls: found by the same run without stall
        fault_at, shutdown_at = None, 400
        _, k_stop = _run(None, -1, fault_at, shutdown_at)
        assert k_stop > shutdown_at
    path = tmp_path / f"{how}.mcap"
    ev, k_q = _run(path, k_stop, fault_at, shutdown_at)
    assert k_q == k_stop  # the quick stop is on the stalled cycle
    logged = _log_events(path)
    at = [e for e in logged if e["cycle"] == k_stop]
    stall = [e for e in at if e["kind"] == "timing"]
    assert stall and stall[0]["data"]["skipped"] >= 2, at
    stops = [e for e in at if e["kind"] == "quick_stop"]
    assert len(stops) == 1, at
    want = "emcy" if how == "emcy" else "operator"
    assert stops[0]["data"]["cause_kind"] == want, stops
    assert [e.data["to"] for e in ev.events if e.kind == "state"][-2:] == \
        ["quick-stopped", "fault"]
    assert main(["replay", str(path), "--verify"]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    assert f"{CYCLES} cycles identical" in out and "only" not in out, out
