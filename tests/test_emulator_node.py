"""One drive on the bus: NMT, heartbeat, PDOs and their timing, SYNC semantics, EMCY, faults."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import pytest
from test_emulator_support import Rig, SdoError, frames

from drive_emulator.cli import config_from_scenario
from drive_emulator.emulator import EmulatorConfig
from protocol.cia301 import Emcy
from protocol.cia402 import State, decode_state

EMCY = struct.Struct("<HBIB")


def test_boot_up_then_heartbeats_in_pre_operational() -> None:
    with Rig() as rig:
        assert [(m.arbitration_id, bytes(m.data)) for m in rig.boot_frames] == [
            (0x701, b"\0"), (0x702, b"\0"), (0x703, b"\0")]
        rig.emu.tick(10.0)  # the first tick starts the 100 ms heartbeat timers
        assert rig.drain() == []
        rig.emu.tick(10.05)
        assert rig.drain() == []
        rig.emu.tick(10.1)
        assert frames(rig.drain(), 0x702) == [b"\x7f"]
        rig.nmt(0x01, 2)
        rig.emu.tick(10.2)
        assert frames(rig.drain(), 0x702) == [b"\x05"]
        rig.nmt(0x02, 2)
        rig.emu.tick(10.3)
        got = rig.drain()
        assert frames(got, 0x702) == [b"\x04"] and frames(got, 0x701) == [b"\x7f"]
        rig.write(1, 0x1017, 0, 0, "u16")  # heartbeat off
        rig.emu.tick(11.0)
        assert frames(rig.drain(), 0x701) == []


def test_pdos_only_in_operational() -> None:
    with Rig() as rig:
        rig.rpdo1(1, 0x06)
        assert frames(rig.sync(), 0x181) == []  # pre-operational: no TPDO, RPDO ignored
        assert rig.emu.nodes[1].state is State.SWITCH_ON_DISABLED
        rig.nmt(0x01)
        out = rig.sync()
        assert len(frames(out, 0x181)) == 1 and len(frames(out, 0x183)) == 1
        rig.nmt(0x80)
        assert frames(rig.sync(), 0x181) == []


def test_reset_node_and_reset_communication() -> None:
    with Rig() as rig:
        rig.write(1, 0x6072, 0, 400, "u16")
        rig.write(1, 0x1017, 0, 500, "u16")
        rig.nmt(0x01)
        out = rig.nmt(0x82, 1)  # reset communication: 0x1xxx only
        assert frames(out, 0x701) == [b"\0"]
        assert rig.emu.nodes[1].nmt == 0x7F
        assert rig.read(1, 0x1017, 0, "u16") == 100
        assert rig.read(1, 0x6072, 0, "u16") == 400
        out = rig.nmt(0x81, 1)  # reset node: everything
        assert frames(out, 0x701) == [b"\0"]
        assert rig.read(1, 0x6072, 0, "u16") == 1000
        assert rig.emu.nodes[2].nmt == 0x05  # the others were not addressed


def test_remap_in_pre_operational_is_honoured() -> None:
    with Rig(EmulatorConfig(q0=(0.0, 0.3, 0.0))) as rig:  # a position zero cannot fake
        w = rig.write
        w(2, 0x1800, 1, 0x80000182, "u32")
        w(2, 0x1A00, 0, 0, "u8")
        for i, entry in enumerate((0x60410010, 0x60640020, 0x60770010), start=1):
            w(2, 0x1A00, i, entry, "u32")
        w(2, 0x1A00, 0, 3, "u8")
        w(2, 0x1800, 2, 2, "u8")  # every second SYNC
        w(2, 0x1800, 1, 0x00000192, "u32")  # valid again, new id
        rig.nmt(0x01)
        got = [frames(rig.sync(), 0x192) for _ in range(4)]
        assert [len(g) for g in got] == [0, 1, 0, 1]
        sw, pos, tq = struct.unpack("<HiH", got[1][0])
        assert decode_state(sw) is State.SWITCH_ON_DISABLED
        # 0.3 rad in counts of the 2^18 encoder: 12516.45; measured 12516 (noise 0.42
        # counts RMS, link 2 sinks ~1 count in the two SYNCs); bound 3 counts
        assert abs(pos - 0.3 * 2**18 / (2 * math.pi)) <= 3
        assert frames(rig.log, 0x182) == []


def test_sync_semantics_targets_at_sync_sensors_latched_at_sync() -> None:
    with Rig() as rig:
        rig.enable_cst(nodes=(3,))
        plant = rig.emu.plant
        rig.rpdo1(3, 0x0F, 200)
        rig.emu.poll()
        assert rig.emu.torques[2] == 0.0  # received, not yet in effect
        q_before = float(plant.q[2])
        k = plant.k
        out = rig.sync()
        assert rig.emu.torques[2] == 200 * 8300 / 1e6
        assert plant.k == k + 1
        # TPDO1 carries the position latched at the SYNC (before this period's step)
        (pos, _vel), = [struct.unpack("<ii", f) for f in frames(out, 0x183)]
        noise_free = round(q_before * 2**18 / (2 * math.pi))
        assert abs(pos - noise_free) <= 3
        assert float(plant.q[2]) != q_before


def test_tpdo2_on_change_with_inhibit_and_event_timer() -> None:
    with Rig() as rig:
        rig.nmt(0x01)
        sent = [len(frames(rig.sync(), 0x281)) for _ in range(250)]
        assert sent[0] == 1  # first SYNC in operational
        assert [i for i, s in enumerate(sent) if s] == [0, 100, 200]  # event timer 100 ms
        rig.rpdo1(1, 0x06)
        got = frames(rig.sync(), 0x281)
        # statusword changed at the SYNC; the inhibit time (10 ms) has long passed
        assert len(got) == 1 and decode_state(struct.unpack("<Hh", got[0])[0]) is \
            State.READY_TO_SWITCH_ON
        rig.rpdo1(1, 0x07)
        assert frames(rig.sync(), 0x281) == []  # changed again, but within the inhibit time
        later = [len(frames(rig.sync(), 0x281)) for _ in range(10)]
        assert later.index(1) == 8  # 10 SYNCs after the previous transmission


def test_emcy_payload_and_fault_reset() -> None:
    with Rig() as rig:
        rig.sync(7)
        rig.write(2, 0x2000, 1, Emcy.OVER_TEMPERATURE, "u16")
        (em,) = frames(rig.log, 0x082)
        code, reg, k, _ = EMCY.unpack(em)
        assert (code, reg, k) == (0x4310, 0x09, 7)  # generic + temperature, SYNC count
        assert rig.read(2, 0x603F, 0, "u16") == 0x4310
        assert rig.read(2, 0x1001, 0, "u8") == 0x09
        assert rig.read(2, 0x2000, 2, "u16") == 0x4310
        assert decode_state(rig.statusword(2)) is State.FAULT
        rig.write(2, 0x6040, 0, 0x80, "u16")
        assert EMCY.unpack(frames(rig.log, 0x082)[-1])[:2] == (0, 0)
        assert rig.read(2, 0x603F, 0, "u16") == 0 and rig.read(2, 0x1001, 0, "u8") == 0
        assert decode_state(rig.statusword(2)) is State.SWITCH_ON_DISABLED


@pytest.mark.parametrize("code", [Emcy.OVER_TEMPERATURE, Emcy.FOLLOWING_ERROR, Emcy.OVER_SPEED])
def test_injected_drive_faults(code: int) -> None:
    with Rig() as rig:
        rig.enable_cst()
        rig.write(1, 0x2000, 1, code, "u16")
        em = [EMCY.unpack(f) for f in frames(rig.log, 0x081)]
        assert em[-1][0] == code
        rig.sync(3)
        assert rig.emu.nodes[1].state is State.FAULT
        assert rig.emu.nodes[2].state is State.OPERATION_ENABLED
        rig.rpdo1(1, 0x80)
        rig.sync()
        assert rig.emu.nodes[1].state is State.SWITCH_ON_DISABLED


def test_over_speed_is_detected_from_the_measured_velocity() -> None:
    with Rig() as rig:
        rig.enable_cst(nodes=(3,))
        rig.write(3, 0x2020, 1, 2.0, "f32")
        n = 0
        while rig.emu.nodes[3].state is State.OPERATION_ENABLED and n < 1000:
            rig.rpdo1(3, 0x0F, 500)  # 4.15 N m: link 3 runs up to 4 rad/s
            rig.sync()
            n += 1
        assert rig.emu.nodes[3].fault_code == Emcy.OVER_SPEED
        # from the measured velocity (2.28 rad/s measured; the true one was 1.42)
        assert abs(rig.emu.sensors.qd_meas[2]) > 2.0
        # the fault stays while the axis is still too fast, and resets once it slowed down
        rig.sync(300)
        rig.rpdo1(3, 0x80)
        rig.sync()
        assert rig.emu.nodes[3].state is State.SWITCH_ON_DISABLED


def test_following_error_in_csp() -> None:
    with Rig() as rig:
        rig.nmt(0x01)
        rig.write(1, 0x6060, 0, 8, "i8")
        rig.write(1, 0x607A, 0, 0, "i32")
        for cw in (0x06, 0x07, 0x0F):
            rig.rpdo1(1, cw)
            rig.sync()
        assert rig.emu.nodes[1].state is State.OPERATION_ENABLED
        rig.write(1, 0x607A, 0, 20000, "i32")  # window is 10000 counts
        rig.sync()
        assert rig.emu.nodes[1].fault_code == Emcy.FOLLOWING_ERROR
        assert rig.statusword(1) & 0x2000


def test_torque_limit_in_per_mille() -> None:
    with Rig() as rig:
        rig.enable_cst(nodes=(2,))
        rig.write(2, 0x6072, 0, 300, "u16")
        rig.rpdo1(2, 0x0F, 800)
        rig.sync()
        assert rig.emu.torques[1] == 300 * 8300 / 1e6
        assert rig.read(2, 0x6077, 0, "i16") == 300
        assert rig.statusword(2) & 0x0800  # internal limit active


def test_rpdo_deadline_faults_when_enabled() -> None:
    """0x1400:05 runs on the drive's own clock (``tick``), not on SYNCs: with no SYNC and no
    RPDO at all (the master gone) the drive faults once 5 ms of its time have passed."""
    with Rig() as rig:
        rig.write(1, 0x1400, 5, 5, "u16")  # 5 ms
        rig.write(1, 0x1006, 0, 0, "u32")  # no SYNC watchdog: only the deadline may fire
        rig.enable_cst(nodes=(1,))
        rig.rpdo1(1, 0x0F, 0)
        rig.pump()
        rig.emu.tick(50.0)  # the last RPDO seen at 50.0 s
        rig.sync(20)  # SYNCs alone do not feed the deadline, nor does their count fire it
        rig.emu.tick(50.0049)
        assert rig.emu.nodes[1].state is State.OPERATION_ENABLED
        emcy = rig.emu.nodes[1].emcy_sent
        rig.emu.tick(50.0052)
        assert rig.emu.nodes[1].fault_code == Emcy.RPDO_TIMEOUT
        assert rig.emu.nodes[1].emcy_sent == emcy + 1


def test_sync_loss_after_1_5_periods() -> None:
    with Rig() as rig:
        rig.enable_cst(nodes=(1,))
        rig.sync()
        rig.emu.tick(100.0)
        rig.emu.tick(100.0014)
        assert rig.emu.nodes[1].state is State.OPERATION_ENABLED
        rig.emu.tick(100.0016)
        assert rig.emu.nodes[1].fault_code == Emcy.SYNC_LOSS
        assert rig.emu.nodes[2].fault_code == 0  # not enabled: nothing to protect
        with pytest.raises(SdoError):
            rig.write(1, 0x1006, 0, 249, "u32")  # below the documented 250 us


def test_heartbeat_consumer() -> None:
    with Rig() as rig:
        rig.write(1, 0x1016, 1, (0x7F << 16) | 50, "u32")  # master id 0x7F, 50 ms
        rig.write(1, 0x1006, 0, 0, "u32")  # no SYNC watchdog: this test's ticks are far apart
        rig.enable_cst(nodes=(1,))
        rig.send(0x77F, b"\x05")
        rig.pump()
        rig.emu.tick(5.0)
        rig.emu.tick(5.04)
        assert rig.emu.nodes[1].state is State.OPERATION_ENABLED
        rig.emu.tick(5.06)
        assert rig.emu.nodes[1].fault_code == Emcy.HEARTBEAT


def test_leaving_operational_while_enabled_faults() -> None:
    with Rig() as rig:
        rig.enable_cst(nodes=(1, 2))
        rig.nmt(0x80, 1)
        assert rig.emu.nodes[1].fault_code == Emcy.COMMUNICATION
        assert rig.emu.nodes[2].state is State.OPERATION_ENABLED


def test_sensor_fault_objects_act_on_the_reported_position() -> None:
    with Rig() as rig:
        rig.nmt(0x01)
        rig.write(2, 0x2001, 1, 0.5, "f32")
        rig.write(2, 0x2001, 2, 0.25, "f32")
        out = rig.sync()
        (pos, _v), = [struct.unpack("<ii", f) for f in frames(out, 0x182)]
        q2 = float(rig.emu.sensors.q_clean[1])
        assert pos == pytest.approx((0.5 * q2 + 0.25) * 2**18 / (2 * math.pi), abs=3)
        for sub, healthy in ((1, 1.0), (2, 0.0)):
            rig.write(2, 0x2001, sub, healthy, "f32")
        out = rig.sync()
        (pos, _v), = [struct.unpack("<ii", f) for f in frames(out, 0x182)]
        assert abs(pos - round(float(rig.emu.sensors.q_clean[1]) * 2**18 / (2 * math.pi))) <= 1


def test_scenario_faults_and_initial_state_reach_the_drives(tmp_path: Path) -> None:
    path = tmp_path / "s.toml"
    path.write_text('name = "t"\nduration = 1.0\nseed = 4\n[initial]\nq = [0.2, 0.0, 0.0]\n'
                    '[[fault]]\naxis = 1\nsensor = "position"\nstart = 0.0\nend = 0.002\n'
                    'gain = 0.5\n')
    cfg = config_from_scenario(path)
    assert cfg.seed == 4 and cfg.q0 == (0.2, 0.0, 0.0)
    with Rig(cfg) as rig:
        rig.nmt(0x01)
        got = []
        for _ in range(3):
            (pos, _v), = [struct.unpack("<ii", f) for f in frames(rig.sync(), 0x181)]
            got.append(pos * 2 * math.pi / 2**18)
        assert got[0] == pytest.approx(0.1, abs=1e-3)  # gain 0.5 while 0 <= t < 2 ms
        assert got[1] == pytest.approx(0.1, abs=1e-3)
        assert got[2] == pytest.approx(0.2, abs=1e-3)  # healthy again
