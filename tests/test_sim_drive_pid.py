"""Mode "drive-pid", the industrial baseline, as a user gets it: the master puts the drives in
CSP (0x6060 = 8), sends the planner's positions (0x607A) every SYNC, and each drive's own
cascade (drive_emulator.cascade, factory gains in 0x2010) closes the loop; busless, the same
cascade code runs in gimbal_rt.sim.hardware.ModelHardware. Guards the comparison on thesis
Table 4.2's path (scenarios/table-4-2-drive-pid.toml against table-4-2.toml, LPV +
feed-forward on its robust gains: 0.00038 / 0.0073 deg RMS / max over the embedded bus; with
the thesis gains 0.0136 / 0.0515)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gimbal_rt.cycle import Cycle
from gimbal_rt.model import default_params
from gimbal_rt.sim.hardware import ModelHardware
from gimbal_rt.sim.runner import SimRunner, run_scenario, sim_hardware, spec_from_scenario
from gimbal_rt.sim.scenario import load_scenario
from gimbal_rt.synthesis.gains import default_gains
from protocol.cia402 import Mode

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"
PID = SCENARIOS / "table-4-2-drive-pid.toml"


def test_drive_pid_over_the_embedded_bus_runs_the_drives_in_csp() -> None:
    sc = load_scenario(PID)
    assert sc.mode == "drive-pid" and not sc.feedforward
    hw = sim_hardware(sc, "embedded")
    try:
        s = SimRunner(sc, hardware=hw, record=False).run().summary
        m = hw.master  # type: ignore[attr-defined]
        # the drives show CSP (0x6061, read back now), the master sends RPDO2 position targets
        assert [m.sdo_read(n, 0x6061, 0) for n in m.nodes] == [Mode.CSP] * 3
        assert m.csp and all(msg.arbitration_id == 0x300 + n
                             for msg, n in zip(m._rpdo, m.nodes, strict=True))
    finally:
        hw.close()
    assert s["bus"] == "fieldbus" and s["fieldbus"]["missed_tpdo"] == 0
    pe = s["pointing_error_deg"]
    # measured 0.0422 deg RMS, 0.4754 deg max (LPV + feed-forward on the same path and bus:
    # 0.00038 / 0.0073): within 2x, and not the LPV's figures (at least half the measured)
    assert 0.021 <= pe["rms"] <= 0.085
    assert 0.24 <= pe["max"] <= 0.95
    # max torque the drives reported (TPDO2), measured 0.689 / 0.988 / 0.008 N m
    tau = [a["max_abs_torque_nm"] for a in s["axes"]]
    assert tau[0] <= 1.4 and tau[1] <= 2.0 and tau[2] <= 0.016
    assert tau[1] >= 0.5  # link 2's gravity, held by the drive's integrator
    assert all(g["accepted"] and g["error_deg_at_arrive"] < 0.025 for g in s["goals"])  # 2x 0.0123


def test_busless_drive_pid_is_the_drives_cascade_to_the_bit() -> None:
    """Busless and over the bus, the same cascade code on the same sensors: the same motion
    to the bit. (The torque column differs: over the bus it is the drive's report, TPDO2, on
    change at most every 10 ms, per mille; so does qd_meas, which the bus carries in whole
    velocity units of 0x606C while the drive's cascade uses its encoder's value.)"""
    sc = dataclasses.replace(load_scenario(PID), duration=2.0)
    none = run_scenario(sc, bus="none").record
    bus = run_scenario(sc, bus="embedded").record
    assert none is not None and bus is not None
    for field in ("q", "qd", "q_meas", "q_ref"):
        assert np.array_equal(none.field(field), bus.field(field)), field
    assert np.abs(none.q_ref[-1] - none.q_ref[0]).max() > 0.03  # it moved (0.045 rad)


def test_drive_pid_needs_position_mode_hardware_and_only_it() -> None:
    sc = dataclasses.replace(load_scenario(PID), duration=0.1)
    model = default_params()
    spec = spec_from_scenario(sc, default_gains(model), model)
    with pytest.raises(ValueError, match="position mode"):
        Cycle(spec, ModelHardware(sc, default_params()))
    lpv = load_scenario(SCENARIOS / "table-4-2.toml")
    with pytest.raises(ValueError, match="position mode"):
        Cycle(spec_from_scenario(lpv, default_gains(model), model),
              ModelHardware(lpv, model, position_mode=True))
