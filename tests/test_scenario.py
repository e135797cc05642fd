"""Scenario files: every shipped one loads; bad input gets a clear error naming the key."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import pytest

from gimbal_rt.sim.scenario import ScenarioError, load_scenario, scenario_from_dict

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
MINE = sorted(p for p in SCENARIOS.glob("*.toml")
              if not p.name.startswith("table-4-2") and ".gains" not in p.name)


@pytest.mark.parametrize("path", MINE, ids=lambda p: p.name)
def test_shipped_scenarios_load(path: Path) -> None:
    sc = load_scenario(path)
    assert sc.duration > 0 and sc.cycles == round(sc.duration * 1000)


def test_defaults_and_design_md_example() -> None:
    sc = scenario_from_dict({
        "name": "x", "duration": 45.0, "seed": 1, "initial": {"q": [0.0, 0.0, 0.0]},
        "controller": {"mode": "lpv-ftc"},
        "setpoint": [{"at": 0.0, "q": [0.5, 0.5, 0.5]}],
        "sine": [{"axis": 2, "amplitude": 0.5, "period": 10.0, "start": 0.0, "end": 40.0}],
        "fault": [{"axis": 1, "sensor": "position", "start": 10.0, "end": 20.0, "gain": 0.7,
                   "offset": 0.0, "drift": 0.0}],
    })
    assert sc.mode == "lpv-ftc" and sc.controller.ipd.torque_limit == (8.3, 8.3, 8.3)
    assert sc.faults[0].gain == 0.7 and sc.sines[0].axis == 2
    assert sc.controller.ftc.memory == 0.1 and sc.controller.ftc.forgetting() == pytest.approx(0.9)
    assert scenario_from_dict({"duration": 1.0, "fault": [
        {"axis": 2, "sensor": "velocity", "start": 0.5}]}).faults[0].end == math.inf


BASE: dict[str, Any] = {"duration": 2.0}


@pytest.mark.parametrize("patch, key", [
    ({"durration": 3.0}, "durration"),
    ({"duration": "long"}, "duration"),
    ({"duration": -1.0}, "duration"),
    ({"duration": math.inf}, "duration"),
    ({"seed": 1.5}, "seed"),
    ({"initial": {"q": [0.0, 0.0]}}, "initial.q"),
    ({"initial": {"q": [0.0, 0.0, 9.0]}}, "initial.q[2]"),
    ({"initial": {"angle": 1}}, "initial.angle"),
    ({"controller": {"mode": "pid"}}, "controller.mode"),
    ({"controller": {"torque_limit": -2.0}}, "controller.torque_limit"),
    ({"controller": {"torque_limit": [8.3, 0.0, 8.3]}}, "controller.torque_limit"),
    ({"controller": {"bumpless": "yes"}}, "controller.bumpless"),
    ({"controller": {"kp": 1.0}}, "controller.kp"),
    ({"ftc": {"memory": 0.005}}, "ftc.memory"),
    ({"ftc": {"estimator": "kalman"}}, "ftc.estimator"),
    ({"ftc": {"decimation": 2.5}}, "ftc.decimation"),
    ({"ftc": {"open_loop": True}, "controller": {"mode": "lpv"}}, "ftc.open_loop"),
    ({"ftc": {"lambda": 0.9}}, "ftc.lambda"),
    ({"sensors": {"position_counts_per_rev": 0}}, "sensors.position_counts_per_rev"),
    ({"sensors": {"velocity_noise_std": -1.0}}, "sensors.velocity_noise_std"),
    ({"setpoint": [{"at": 3.0, "q": [0, 0, 0]}]}, "setpoint[0].at"),
    ({"setpoint": [{"at": 0.0}]}, "setpoint[0].q"),
    ({"setpoint": {"at": 0.0}}, "setpoint"),
    ({"sine": [{"axis": 4, "amplitude": 0.1, "period": 1.0}]}, "sine[0].axis"),
    ({"sine": [{"amplitude": 0.1, "period": 1.0}]}, "sine[0].axis"),
    ({"sine": [{"axis": 1, "amplitude": 0.1, "period": 0.0}]}, "sine[0].period"),
    ({"sine": [{"axis": 1, "amplitude": 0.1, "period": 1.0, "start": 1.0, "end": 0.5}]},
     "sine[0].end"),
    ({"fault": [{"axis": 1, "sensor": "position", "start": 0.0, "gain": 0.0}]}, "fault[0].gain"),
    ({"fault": [{"axis": 1, "sensor": "torque", "start": 0.0}]}, "fault[0].sensor"),
    ({"fault": [{"axis": 1, "sensor": "position"}]}, "fault[0].start"),
    ({"fault": [{"axis": 1, "sensor": "position", "start": 1.0, "end": 1.0}]}, "fault[0].end"),
    ({"fault": [{"axis": 1, "sensor": "position", "start": 0.0, "bias": 1.0}]}, "fault[0].bias"),
    ({"controller": {"feedforward": True}, "setpoint": [{"at": 0.0, "q": [0, 0, 0]}]},
     "controller.feedforward"),
    ({"goal": [{"at": 0.0, "target": [0.0, 0.0, 0.0], "arrive": 1.0}]}, "goal[0].target"),
    ({"goal": [{"at": 0.0, "target": [1.0, 0.0, 0.0]}]}, "goal[0].arrive"),
    ({"goal": [{"at": 0.0, "target": [1.0, 0.0, 0.0], "arrive": 1.0, "speed": 2}]},
     "goal[0].speed"),
    ({"goal": [{"at": 0.0, "target": [1, 0, 0], "arrive": 1.0}],
      "setpoint": [{"at": 0.0, "q": [0, 0, 0]}]}, "setpoint"),
    ({"planner": {"blend_s": 1.0}}, "planner"),
])
def test_bad_scenarios_name_the_key(patch: dict[str, Any], key: str) -> None:
    with pytest.raises(ScenarioError) as info:
        scenario_from_dict({**BASE, **patch}, "s.toml")
    msg = str(info.value)
    assert msg.startswith("s.toml: ")
    assert key in msg, msg


def test_file_errors(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError, match="cannot read"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("duration = = 3\n")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)
