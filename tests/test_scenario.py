"""Scenario files: one reader (gimbal_rt.sim.scenario) for ``gimbal-rt sim`` and
``drive-emulator --scenario``; every shipped file is accepted by both, the two agree on what a
file says about the drives, and bad input gets a clear error naming the key."""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import can
import pytest

from drive_emulator import cli as emulator_cli
from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from gimbal_rt.model import default_params
from gimbal_rt.sim.hardware import ModelHardware
from gimbal_rt.sim.scenario import DT, ScenarioError, load_scenario, scenario_from_dict

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
SHIPPED = sorted(SCENARIOS.glob("*.toml"))

# What the drive-emulator's old parser refused: [sensors], [initial] qd, a fault without end;
# and keys that are the controller's business only ([controller], [ftc], [planner], [[goal]]).
RICH = """
name = "rich"
duration = 2.0
seed = 12345
[initial]
q = [0.3, -0.2, 0.1]
qd = [0.05, 0.0, -0.1]
[sensors]
position_counts_per_rev = 65536
velocity_noise_std = 0.002
[controller]
mode = "lpv-ftc"
[ftc]
memory = 0.2
[planner]
[[goal]]
at = 0.0
target = [1.0, 0.0, 0.0]
arrive = 1.0
[[fault]]
axis = 1
sensor = "position"
start = 0.0
end = 0.002
gain = 0.5
offset = 0.01
[[fault]]
axis = 2
sensor = "velocity"
start = 0.003
gain = 1.5
drift = 0.2
"""


@pytest.fixture
def rich(tmp_path: Path) -> Path:
    path = tmp_path / "rich.toml"
    path.write_text(RICH)
    return path


def test_every_shipped_file_is_tested() -> None:
    # 18 shipped when the reader became one; a new file is covered by the glob automatically.
    assert len(SHIPPED) >= 18, [p.name for p in SHIPPED]


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
def test_shipped_scenarios_load(path: Path) -> None:
    sc = load_scenario(path)
    assert sc.duration > 0 and sc.cycles == round(sc.duration * 1000)
    if sc.gains_file is not None:
        assert sc.gains_file.is_file(), sc.gains_file


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.name)
@pytest.mark.usefixtures("keep_signals")
def test_drive_emulator_accepts_every_shipped_scenario(
        path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sc = load_scenario(path)
    code = emulator_cli.main(["-i", "virtual", "-c", f"scenario-{path.stem}", "--scenario",
                              str(path), "--duration", "0.01"])
    out, err = capsys.readouterr()
    assert code == 0, err
    assert err == ""
    assert (f"1 ms per SYNC, seed {sc.seed}, {len(sc.faults)} scenario sensor fault(s)"
            in out), out


def _emulator(cfg: EmulatorConfig) -> tuple[DriveEmulator, can.BusABC]:
    bus = can.Bus(interface="virtual", channel="scenario-agree", receive_own_messages=False)
    return DriveEmulator(bus, cfg, boot=False), bus


@pytest.mark.parametrize("name", [p.name for p in SHIPPED] + ["rich"])
def test_both_programs_agree_on_the_drives(name: str, rich: Path) -> None:
    """drive-emulator's EmulatorConfig against the busless ModelHardware of gimbal-rt sim:
    same initial state, seed, sensors and faults, and so the same readings, bit for bit."""
    path = rich if name == "rich" else SCENARIOS / name
    cfg = emulator_cli.config_from_scenario(path)
    model = ModelHardware(load_scenario(path), default_params())
    assert cfg.period == DT == model.plant.dt
    assert (cfg.q0, cfg.qd0) == (model.plant.state[:3], model.plant.state[3:])
    assert cfg.seed == model.sensors.seed
    assert cfg.sensor_config == model.sensors.config
    assert cfg.faults == model.sensors.faults
    emu, bus = _emulator(cfg)
    try:
        assert emu.plant.state == model.plant.state
        # The same true trajectory through both sensor models, at every fault's edges.
        ks = sorted({0, 1, 2, 3, 4} | {k for f in cfg.faults for k in
                                       (round(f.start / DT), round(f.start / DT) + 1)
                                       if k < round(load_scenario(path).duration / DT)})
        faulty = 0
        for j, k in enumerate(ks):
            q = (0.3 + 1e-3 * j, -0.2 + 2e-3 * j, 0.1 - 1e-3 * j)
            emu.sensors.sample(q, q, k)
            model.sensors.sample(q, q, k)
            assert emu.sensors.q_meas == model.sensors.q_meas, k
            assert emu.sensors.qd_meas == model.sensors.qd_meas, k
            faulty += emu.sensors.q_meas != emu.sensors.q_clean
            faulty += emu.sensors.qd_meas != emu.sensors.qd_clean
        # The faults are in effect in both, not vacuously absent.
        assert (faulty > 0) == bool(cfg.faults)
        # Same plant (parameters, integrator): same motion under the same torques.
        for _ in range(5):
            emu.plant.step([0.5, -0.3, 0.2])
            model.plant.step([0.5, -0.3, 0.2])
        assert emu.plant.state == model.plant.state
    finally:
        bus.shutdown()


def test_rich_scenario_reaches_the_drives(rich: Path) -> None:
    cfg = emulator_cli.config_from_scenario(rich, (2, 3))
    assert cfg.nodes == (2, 3) and cfg.seed == 12345
    assert cfg.q0 == (0.3, -0.2, 0.1) and cfg.qd0 == (0.05, 0.0, -0.1)
    assert cfg.sensor_config.position_counts_per_rev == 65536
    assert cfg.sensor_config.velocity_noise_std == 0.002 and cfg.sensor_config.dt == DT
    assert [(f.axis, f.sensor, f.end) for f in cfg.faults] == [
        (1, "position", 0.002), (2, "velocity", math.inf)]


@pytest.mark.parametrize("text, key", [
    ("duration = 1.0\n[[fault]]\naxis = 1\nsensor = 'position'\nstart = 0.0\ngain = 0.04\n",
     "fault[0].gain"),
    ("duration = 1.0\n[[fault]]\naxis = 1\nsensor = 'position'\nstart = 0.0\ngain = 25.0\n",
     "fault[0].gain"),
    ("duration = 1.0\n[planner]\nblend_s = 1.0\n", "planner"),
    ("duration = 1.0\n[controller]\nmode = 'pid'\n", "controller.mode"),
    ("seed = 1\n", "duration"),
])
@pytest.mark.usefixtures("keep_signals")
def test_both_programs_refuse_alike(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                    text: str, key: str) -> None:
    """One reader, so one verdict: drive-emulator's error line is the reader's message."""
    path = tmp_path / "bad.toml"
    path.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert f"{path}: {key}" in str(info.value)
    assert emulator_cli.main(["--scenario", str(path)]) == 2
    err = capsys.readouterr().err
    assert err == f"drive-emulator: error: {info.value}\n"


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
