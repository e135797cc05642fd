"""``gimbal-rt sim`` over the fieldbus: master + emulated drives on a python-can virtual bus.

The same scenario through the bus and without it must tell the same story: the bus adds only
per-mille torque quantisation (8.3 mN m) and the count <-> SI scaling the master reads from
the drives' dictionaries; timing (one cycle of delay) is the same by construction.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gimbal_rt.cli import main
from gimbal_rt.model import default_params
from gimbal_rt.sim.runner import run_scenario
from gimbal_rt.sim.scenario import scenario_from_dict

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def _run(doc: dict[str, Any], bus: bool) -> Any:
    return run_scenario(scenario_from_dict(doc), bus=bus)


def test_embedded_bus_matches_the_busless_loop() -> None:
    doc = {"duration": 2.0, "seed": 2, "controller": {"mode": "lpv"},
           "setpoint": [{"at": 0.0, "q": [0.5, -0.4, 0.3]}]}
    none, bus = _run(doc, False), _run(doc, True)
    q_none, q_bus = none.record.q, bus.record.q
    assert np.abs(q_none[-1] - [0.5, -0.4, 0.3]).max() < 0.2  # it really moved
    # Same trajectory up to the torque quantum: 8.3 mN m is 4.5 rad/s^2 on link 3, which
    # leaves ~2e-4 rad there and ~3e-5 rad on links 1 and 2.
    assert np.abs(q_none - q_bus).max() < 1e-3
    assert bus.summary["bus"] == "fieldbus" and none.summary["bus"] == "none"
    assert bus.summary["fieldbus"]["missed_tpdo"] == 0
    # Torques really went through the per-mille quantisation of 0x6071 (not a bypass).
    assert not np.array_equal(q_none, q_bus)


def test_faults_injected_in_the_drives_reach_the_ftc_through_the_bus() -> None:
    doc = {"duration": 6.0, "seed": 4, "controller": {"mode": "lpv-ftc"},
           "sine": [{"axis": 1, "amplitude": 0.5, "period": 4.0}],
           "fault": [{"axis": 1, "sensor": "position", "start": 3.0, "gain": 0.7}]}
    res = _run(doc, True)
    gamma_q1 = res.record.gamma_q[:, 0]
    t = res.record.t
    assert np.all(np.abs(gamma_q1[t < 2.9] - 1.0) < 0.03)
    assert abs(gamma_q1[-1] - 0.7) < 0.03


def test_cli_over_a_named_virtual_channel(capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["sim", str(SCENARIOS / "fig-3-8-steps.toml"), "-i", "virtual", "-c",
                 "gimbal-test-cli"])
    out = capsys.readouterr().out
    assert code == 0
    assert "62.5" in out  # the master's start-up bus-load table (SYNC-driven share, %)
    assert '"bus": "fieldbus"' in out


def test_cli_refuses_contradictory_bus_options(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", str(SCENARIOS / "fig-3-8-steps.toml"), "--bus", "none", "-i",
                 "virtual"]) == 2
    assert "either --bus none or a bus" in capsys.readouterr().err


def test_cli_drive_pid_runs_over_the_bus(tmp_path: Path,
                                        capsys: pytest.CaptureFixture[str]) -> None:
    p = tmp_path / "pid.toml"
    p.write_text('duration = 0.5\n[controller]\nmode = "drive-pid"\n'
                 '[[setpoint]]\nat = 0.0\nq = [0.1, 0.1, 0.1]\n')
    assert main(["sim", str(p)]) == 0
    out = capsys.readouterr().out
    assert '"mode": "drive-pid"' in out and '"bus": "fieldbus"' in out


def _ftc_updates(runner: Any) -> list[tuple[int, int]]:
    return [(a.est_q.updates, a.est_qd.updates) for a in runner.controller.ftc.axes]


def test_ftc_over_the_bus_knows_the_torque_quantum(monkeypatch: pytest.MonkeyPatch) -> None:
    """The drives apply whole per-mille torque steps (8.3 mN m); the controller rounds to them
    so that its observers are told the torque really applied. Told the float behind it, the
    FTC raises false alarms on link 2 on the fault-free Table 4.2 path. The kinematic gate and
    the loop on the sensor (docs/ftc.md) are turned off: they would hide those alarms, and what
    is tested here is the torque the observers are told."""
    import tomllib

    from gimbal_rt.sim.hardware import embedded_hardware
    from gimbal_rt.sim.runner import SimRunner

    doc = tomllib.loads((SCENARIOS / "table-4-2-ftc.toml").read_text())
    doc["duration"] = 22.0
    doc["ftc"] = {**doc.get("ftc", {}), "kinematic_gate": 0.0, "loop_on_sensor": False}
    sc = scenario_from_dict(doc)
    updates = {}
    for aware in (True, False):
        hw = embedded_hardware(sc, default_params())
        try:
            runner = SimRunner(sc, record=False, hardware=hw)
            assert hw.torque_quantum == pytest.approx((8.3e-3,) * 3)
            if not aware:  # the cycle hands the controller what the hardware says: nothing
                monkeypatch.setattr(type(hw), "torque_quantum", property(lambda self: None))
            runner.run()
            updates[aware] = _ftc_updates(runner)
        finally:
            hw.close()
    assert updates[True] == [(0, 0)] * 3
    assert updates[False] != [(0, 0)] * 3
