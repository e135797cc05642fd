"""Physics through the bus: the emulated gimbal moves exactly as the model integrated directly."""

from __future__ import annotations

from test_emulator_support import Rig, frames

from drive_emulator.emulator import EmulatorConfig
from drive_emulator.sensors import GimbalSensors, SensorConfig
from gimbal_rt.model import Plant
from protocol.scaling import Scaling

SCALING = Scaling.from_objects(8300, (2**18, 50), (8000, 1), (50, 1))


def test_constant_torque_by_rpdo_matches_the_model_bit_for_bit() -> None:
    q0, qd0 = (0.3, -0.7, 0.2), (0.1, 0.0, -0.2)
    cfg = EmulatorConfig(q0=q0, qd0=qd0, seed=11)
    permille = (120, -80, 15)
    with Rig(cfg) as rig:
        for node in (1, 2, 3):  # the holding brake off (0 N m): the walk's SYNCs run free
            rig.write(node, 0x2050, 1, 0, "u32")
        rig.enable_cst(torque=0)  # three SYNCs, no torque yet
        ref = Plant(q0=q0, qd0=qd0, dt=1e-3)
        sensors = GimbalSensors(SensorConfig(), seed=11, q0=q0, qd0=qd0)
        tau = [SCALING.torque_to_si(p) for p in permille]
        assert tau[0] == 0.996 and tau[2] == 0.1245
        for _ in range(3):
            sensors.sample(ref.q, ref.qd, ref.k)
            ref.step((0.0, 0.0, 0.0))
        assert rig.emu.plant.state == ref.state
        for n in range(600):
            for node, p in zip((1, 2, 3), permille, strict=True):
                rig.rpdo1(node, 0x0F, p)
            out = rig.sync()
            sensors.sample(ref.q, ref.qd, ref.k)
            ref.step(tau)
            assert rig.emu.plant.state == ref.state, n  # same floats, not just close
            for axis in (1, 2, 3):
                # TPDO1: position INT32, velocity INT24, the SYNC's counter (none here: 0)
                (f,) = frames(out, 0x180 + axis)
                pos = int.from_bytes(f[0:4], "little", signed=True)
                vel = int.from_bytes(f[4:7], "little", signed=True)
                assert pos == sensors.position_counts[axis - 1]
                assert vel == SCALING.velocity_from_si(sensors.qd_meas[axis - 1])
                assert f[7] == 0
        moved = [abs(a - b) for a, b in zip(ref.state[:3], q0, strict=True)]
        assert min(moved) > 0.01  # the torques did move all three axes


def test_lockstep_runs_repeat_exactly() -> None:
    def run() -> tuple[tuple[float, ...], list[bytes]]:
        with Rig(EmulatorConfig(seed=5)) as rig:
            rig.enable_cst()
            for k in range(300):
                for node in (1, 2, 3):
                    rig.rpdo1(node, 0x0F, (k * 7 * node) % 400 - 200)
                rig.sync()
            return rig.emu.plant.state, [bytes(m.data) for m in rig.log]
    a, b = run(), run()
    assert a == b


def test_no_sync_no_time() -> None:
    with Rig() as rig:
        rig.enable_cst()
        state, k = rig.emu.plant.state, rig.emu.k
        for node in (1, 2, 3):
            rig.rpdo1(node, 0x0F, 500)
        rig.pump()
        rig.emu.tick(1e6)
        rig.write(1, 0x6072, 0, 900, "u16")
        assert (rig.emu.plant.state, rig.emu.k) == (state, k)
