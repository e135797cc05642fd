"""The busless runner and ``gimbal-rt sim --bus none``: timing model, summary, record, goals,
modes, the command line."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gimbal_rt.cli import main
from gimbal_rt.sim.hardware import ModelHardware
from gimbal_rt.sim.record import COLUMNS, NCOL
from gimbal_rt.sim.runner import SimRunner
from gimbal_rt.sim.scenario import scenario_from_dict

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"


def _sc(**kw: Any) -> Any:
    return scenario_from_dict({"duration": 1.0, "seed": 3, **kw})


def test_one_cycle_of_delay_between_torque_and_plant() -> None:
    """tau_k is computed from the sensors of SYNC k and acts over [t_{k+1}, t_{k+2}]."""
    runner = SimRunner(_sc(duration=0.05, controller={"mode": "lpv"},
                               setpoint=[{"at": 0.0, "q": [0.5, 0.0, 0.0]}]))
    applied: list[list[float]] = []
    hw = runner.hardware
    assert isinstance(hw, ModelHardware)
    step = hw.plant.step

    def spy(tau: Any) -> None:
        applied.append([float(t) for t in tau])
        step(tau)

    hw.plant.step = spy  # type: ignore[method-assign]
    rec = runner.run().record
    assert rec is not None
    assert applied[0] == [0.0, 0.0, 0.0]  # nothing commanded before SYNC 0
    for k in range(1, 50):
        assert applied[k] == list(rec.tau[k - 1])


def test_summary_has_the_design_md_fields_and_is_json() -> None:
    s = SimRunner(load := _sc(controller={"mode": "lpv-ftc"},
                                  fault=[{"axis": 1, "sensor": "position", "start": 0.5,
                                          "offset": 0.1}])).run().summary
    del load
    for key in ("cycles", "deadline_misses", "realtime_factor", "pointing_error_deg", "axes",
                "goals", "ftc"):
        assert key in s
    assert s["cycles"] == 1000 and s["deadline_misses"] == 0
    assert set(s["pointing_error_deg"]) == {"rms", "max"}
    assert [set(a) >= {"overshoot_pct", "settling_time_s", "rms_error_rad", "max_abs_torque_nm"}
            for a in s["axes"]] == [True] * 3
    assert len(s["ftc"]["sensors"]) == 6 and s["ftc"]["faults"][0]["end"] is None
    json.dumps(s)


def test_record_without_rows_gives_the_same_summary_and_hook_sees_every_row() -> None:
    sc = _sc(duration=9.0, controller={"mode": "lpv-ftc"},
             sine=[{"axis": 2, "amplitude": 0.4, "period": 3.0}],
             fault=[{"axis": 2, "sensor": "velocity", "start": 4.0, "gain": 0.7}])
    rows: list[tuple[float, ...]] = []
    full = SimRunner(sc, hook=rows.append).run()
    lean = SimRunner(sc, record=False).run()
    for key in ("pointing_error_deg", "axes", "ftc"):
        assert lean.summary[key] == full.summary[key]
    assert full.record is not None and lean.record is None
    assert len(rows) == 9000 and len(rows[0]) == NCOL == len(COLUMNS)
    assert np.array_equal(np.array(rows), full.record.data)


def test_runs_are_deterministic_to_the_bit() -> None:
    sc = _sc(duration=2.0, sine=[{"axis": 1, "amplitude": 0.3, "period": 2.0}],
             fault=[{"axis": 1, "sensor": "position", "start": 1.0, "gain": 0.8}])
    a = SimRunner(sc).run().record
    b = SimRunner(sc).run().record
    assert a is not None and b is not None
    assert np.array_equal(a.data, b.data)


def test_goals_go_through_the_planner_and_report_their_error() -> None:
    sc = _sc(duration=6.0, controller={"mode": "lpv", "feedforward": True}, goal=[
        {"at": 0.0, "target": [1.0, 1.0, 0.5], "tilt": 0.0, "arrive": 4.0, "queue": False},
        {"at": 0.5, "target": [1.0, 0.0, 0.0], "arrive": 0.001, "queue": True}])
    s = SimRunner(sc).run().summary
    g0, g1 = s["goals"]
    assert g0["accepted"] and g0["error"] is None
    assert g0["error_deg_at_arrive"] < 0.0025  # 2x the 0.0012 deg measured
    assert not g1["accepted"] and "arrive" in g1["error"]


def test_drive_pid_mode_runs_the_drives_cascade() -> None:
    s = SimRunner(_sc(duration=4.0, controller={"mode": "drive-pid"},
                          setpoint=[{"at": 0.0, "q": [0.3, 0.3, 0.3]}])).run().summary
    # 2x the settling times measured (2.90, 1.94, 1.44 s)
    assert [a["settling_time_s"] <= lim for a, lim in zip(s["axes"], (5.8, 3.9, 2.9),
                                                           strict=True)] == [True] * 3
    assert "ftc" not in s


def test_cli_sim_bus_none_prints_and_writes_the_summary(tmp_path: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "s.json"
    code = main(["sim", str(SCENARIOS / "fig-3-8-steps.toml"), "--bus", "none",
                 "--summary", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    assert "overshoot" in printed and '"cycles": 10000' in printed
    s = json.loads(out.read_text())
    assert s["cycles"] == 10000 and s["axes"][2]["overshoot_pct"] <= 0.001  # 2x 0.0004 %
    assert math.isfinite(s["realtime_factor"])


def test_cli_sim_bad_scenario_is_one_clear_line(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "bad.toml"
    p.write_text('duration = 1.0\n[[fault]]\naxis = 1\nsensor = "position"\nstart = 0.0\n'
                 'gain = "big"\n')
    assert main(["sim", str(p), "--bus", "none"]) == 2
    err = capsys.readouterr().err
    assert "fault[0].gain" in err and "Traceback" not in err
