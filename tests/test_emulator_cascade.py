"""The CSP position -> velocity -> torque cascade: tuning, on the full model, through the bus."""

from __future__ import annotations

import math

import pytest
from test_emulator_support import Rig

from drive_emulator.cascade import SETTLING_TIME, CascadeGains, PidCascade, factory_gains, tune
from drive_emulator.sensors import GimbalSensors, SensorConfig
from gimbal_rt.model import Plant, control_model
from protocol.cia402 import State


def test_tuning_rules() -> None:
    g = tune(b=50.0, f_v=1.0, settling_time=2.0, velocity_bandwidth=100.0)
    assert g.kp == 2.0
    assert g.kv == pytest.approx(100.0 / 50.0)  # w_v J
    assert g.ki == pytest.approx(100.0 * 1.0)  # PI zero on the pole f_v / J: ki / kv = f_v b
    cm = control_model()
    for axis in (1, 2, 3):
        fg = factory_gains(axis)
        assert fg.kp == pytest.approx(4.0 / SETTLING_TIME[axis - 1])
        assert fg.kv == pytest.approx(100.0 / cm.b[axis - 1])
    with pytest.raises(ValueError, match="kff"):
        CascadeGains(1.0, 1.0, 1.0, kff=1.5)
    with pytest.raises(ValueError, match="kp"):
        CascadeGains(-1.0, 1.0, 1.0)


def _step_response(target: tuple[float, float, float], seconds: float,
                   limit: float = 8.3) -> tuple[list[list[float]], list[float]]:
    dt = 1e-3
    plant = Plant(dt=dt)
    sensors = GimbalSensors(SensorConfig(), seed=2)
    cascades = [PidCascade(factory_gains(a), dt) for a in (1, 2, 3)]
    traj: list[list[float]] = [[], [], []]
    peak_tau = [0.0, 0.0, 0.0]
    tau = [0.0, 0.0, 0.0]
    for _ in range(round(seconds / dt)):
        sensors.sample(plant.q, plant.qd, plant.k)
        for i in range(3):
            tau[i] = cascades[i].step(target[i], sensors.q_meas[i], sensors.qd_meas[i], limit)
            peak_tau[i] = max(peak_tau[i], abs(tau[i]))
            traj[i].append(float(plant.q[i]))
        plant.step(tau)
    return traj, peak_tau


def test_step_settles_in_the_design_time_on_the_coupled_model() -> None:
    target = (0.5, 0.5, 0.5)
    traj, _ = _step_response(target, 4.0)
    for i in range(3):
        y = traj[i]
        ts = SETTLING_TIME[i]
        band = 0.02 * target[i]
        last_out = max((k for k, v in enumerate(y) if abs(v - target[i]) > band), default=0)
        assert last_out * 1e-3 < 1.25 * ts, (i, last_out)  # first-order design: t_s = 4 / kp
        assert max(y) < target[i] * 1.05  # no real overshoot
        assert abs(y[-1] - target[i]) < 0.005


def test_saturation_does_not_wind_up() -> None:
    # a torque limit far below what the step asks for: the integrator must not run away
    traj, peak = _step_response((0.0, 1.0, 0.0), 6.0, limit=1.6)
    assert peak[1] == pytest.approx(1.6)
    y = traj[1]
    assert max(y) < 1.08  # a wound-up integrator overshoots far more
    assert abs(y[-1] - 1.0) < 0.01


def test_feed_forward_from_the_cyclic_target() -> None:
    c = PidCascade(CascadeGains(kp=0.0, kv=1.0, ki=0.0, kff=1.0), dt=1e-3)
    assert c.step(0.0, 0.0, 0.0, 10.0) == 0.0  # first call primes, no spike
    assert c.step(0.001, 0.0, 0.0, 10.0) == pytest.approx(1.0)  # 1 rad/s target slope
    c.reset()
    assert c.step(5.0, 0.0, 0.0, 10.0) == 0.0


def test_csp_through_the_bus() -> None:
    with Rig() as rig:
        rig.nmt(0x01)
        counts = [round(0.4 * a * 2**18 / (2 * math.pi)) for a in (1, 2, 3)]
        for node in (1, 2, 3):
            rig.write(node, 0x6060, 0, 8, "i8")
            rig.write(node, 0x6065, 0, 0xFFFFFFFF, "u32")  # no following-error check
        for cw in (0x06, 0x07, 0x0F):
            for node in (1, 2, 3):
                rig.rpdo1(node, cw)
            rig.sync()
        for node in (1, 2, 3):
            rig.write(node, 0x607A, 0, counts[node - 1], "i32")
        for _ in range(4000):
            for node in (1, 2, 3):
                rig.rpdo1(node, 0x0F)
            rig.send(0x080)
            rig.emu.poll()
            rig.master.recv(0.0)  # keep the master's queue short
            rig.drain()
        for node in (1, 2, 3):
            assert rig.emu.nodes[node].state is State.OPERATION_ENABLED
            assert rig.read(node, 0x6061, 0, "i8") == 8
            pos = rig.read(node, 0x6064, 0, "i32")
            assert abs(pos - counts[node - 1]) < 0.005 * 2**18 / (2 * math.pi)
