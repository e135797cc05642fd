"""Frames matched to their SYNC (issue 24): the CiA-301 SYNC counter (0x1019) from the master to
the drives, each drive's TPDO1 carrying the counter of the SYNC it answers (0x2051), and the
master using a TPDO1 only for the SYNC it belongs to.

Over real python-can virtual buses, the drive emulator in lockstep. Expected values come from
CiA 301 (the counter runs 1..overflow and wraps to 1; 0x1019 only while 0x1006 is 0; abort
codes of table 22) and from the test's own schedule of delayed frames, never from the master.
The log of the delayed-frames run is verified by ``gimbal-rt replay --verify``.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest
from mcap.reader import make_reader
from test_emulator_support import Rig, SdoError, frames

from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from gimbal_rt.cli import main
from gimbal_rt.fieldbus import Cia402Master, MasterConfig
from gimbal_rt.log.simlog import run_scenario_logged
from gimbal_rt.model import default_params
from gimbal_rt.sim.hardware import EmbeddedHardware
from gimbal_rt.sim.scenario import DT, load_scenario

from helpers.bus import virtual_bus
from helpers.logs import short_scenario

pytestmark = pytest.mark.usefixtures("close_virtual_buses")

#: CiA 301 table 22
ABORT_STATE = 0x08000022  # data cannot be transferred because of the present device state
ABORT_INVALID = 0x06090030  # invalid value for parameter
ABORT_HIGH = 0x06090031  # value of parameter written too high


def test_the_drive_takes_0x1019_as_cia_301_says_and_latches_the_counter() -> None:
    with Rig() as rig:
        with pytest.raises(SdoError) as err:  # 0x1006 is set (the factory 1000 us)
            rig.write(1, 0x1019, 0, 240, "u8")
        assert err.value.code == ABORT_STATE
        rig.write(1, 0x1006, 0, 0, "u32")
        for bad, code in ((1, ABORT_INVALID), (241, ABORT_HIGH)):
            with pytest.raises(SdoError) as err:
                rig.write(1, 0x1019, 0, bad, "u8")
            assert err.value.code == code, bad
        rig.write(1, 0x1019, 0, 240, "u8")
        rig.write(1, 0x1006, 0, 1000, "u32")
        assert rig.read(1, 0x1019, 0, "u8") == 240
        rig.nmt(0x01)  # operational: TPDO1 on every SYNC
        for counter in (1, 2, 240, 7):
            rig.send(0x080, bytes((counter,)))
            out = rig.pump()
            for node in (1, 2, 3):
                (f,) = frames(out, 0x180 + node)
                assert len(f) == 8 and f[7] == counter, (node, counter, f.hex())
        rig.send(0x080)  # a SYNC without a counter: 0 in the sample's counter
        (f,) = frames(rig.pump(), 0x181)
        assert f[7] == 0


def _lockstep(channel: str, overflow: int) -> tuple[Cia402Master, DriveEmulator, can.BusABC]:
    emu = DriveEmulator(virtual_bus(channel))
    sniff = virtual_bus(channel)

    def pump() -> None:
        emu.poll()
        emu.lockstep_tick()
    master = Cia402Master(MasterConfig(sync_overflow=overflow), bus=virtual_bus(channel),
                          pump=pump, report=None)
    master.start()
    return master, emu, sniff


def test_the_master_writes_0x1019_and_its_syncs_count_1_to_overflow() -> None:
    master, emu, sniff = _lockstep("sc-count", 5)
    try:
        assert all(int(n.store.get(0x1019, 0)) == 5 for n in emu.nodes.values())
        while sniff.recv(0.0) is not None:
            pass  # the start-up's
        for _ in range(12):
            master.sync()
            master.send_torques((0.0, 0.0, 0.0))
        syncs: list[bytes] = []
        tpdo1: dict[int, list[int]] = {1: [], 2: [], 3: []}
        while (m := sniff.recv(0.0)) is not None:
            if m.arbitration_id == 0x080:
                syncs.append(bytes(m.data))
            elif 0x181 <= m.arbitration_id <= 0x183:
                tpdo1[m.arbitration_id - 0x180].append(m.data[7])
        counters = [s[0] for s in syncs]
        assert all(len(s) == 1 for s in syncs), syncs
        # CiA 301: +1 per SYNC, after the overflow value back to 1 (never 0)
        assert all(b == (a % 5) + 1 for a, b in zip(counters[:-1], counters[1:], strict=True)), \
            counters
        assert set(counters) == {1, 2, 3, 4, 5}
        assert all(v == counters for v in tpdo1.values()), (counters, tpdo1)
        assert master.fresh == [True, True, True]
        assert master.stale == master.unsent_counter == [0, 0, 0]
    finally:
        master.shutdown()


def test_the_overflow_value_is_validated() -> None:
    for bad in (0, 1, 241, 2.0, True):
        with pytest.raises(ValueError, match="sync_overflow"):
            MasterConfig(sync_overflow=bad)  # type: ignore[arg-type]


class _LagRelay:
    """Between the drives' channel and the master's: forwards every frame, except that the
    TPDO1s answering a SYNC of ``lag`` (counted from :meth:`arm`) are held back and delivered
    right after the next SYNC, before that SYNC's own answers (a drive one SYNC late)."""

    def __init__(self, channel: str) -> None:
        self.d = virtual_bus(f"{channel}-d")
        self.m = virtual_bus(f"{channel}-m")
        self.lag: set[int] = set()
        self.n = -1  # SYNCs forwarded since arm() (-1: not armed)
        self.held: list[can.Message] = []
        self.delivered_late = 0

    def arm(self) -> None:
        self.n = 0

    def forward(self, emu: DriveEmulator) -> None:
        sync = False
        while (msg := self.m.recv(0.0)) is not None:
            sync = sync or msg.arbitration_id == 0x080
            self.d.send(msg)
        emu.poll()
        emu.lockstep_tick()
        if sync and self.n >= 0:
            self.n += 1
        late, self.held = self.held, []
        for msg in late:  # the last SYNC's answers, after this SYNC went out
            self.m.send(msg)
            self.delivered_late += 1
        hold = sync and self.n in self.lag
        while (msg := self.d.recv(0.0)) is not None:
            if hold and 0x181 <= msg.arbitration_id <= 0x183:
                self.held.append(msg)
            else:
                self.m.send(msg)


#: Delayed SYNCs: 20 bursts of two in a row (the frames of two consecutive SYNCs each one
#: SYNC late: two cycles without a TPDO1 of their own, under max_missed = 3), every 30 SYNCs,
#: all before the cycle's once-a-second report at cycle 1000
BURSTS = 20
EVERY = 30
LAG = {s for b in range(BURSTS) for s in (300 + EVERY * b, 301 + EVERY * b)}
Q0 = (0.2, 0.3, -0.2)  # a hold against gravity


def test_a_drive_one_sync_late_is_stale_bridged_logged_and_replays(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    toml = tmp_path / "lag.toml"
    toml.write_text(short_scenario("lag", 1.2, "lpv-ftc", seed=3, q0=Q0))
    sc = load_scenario(toml)
    relay = _LagRelay("sc-lag")
    emu = DriveEmulator(virtual_bus("sc-lag-d"), EmulatorConfig(
        period=DT, q0=sc.q0, qd0=sc.qd0, seed=sc.seed, sensors=sc.sensors,
        faults=tuple(sc.faults), params=default_params()))
    master = Cia402Master(MasterConfig(cycle=DT), bus=virtual_bus("sc-lag-m"),
                          pump=lambda: relay.forward(emu), report=None)
    master.start()
    emu.restart_physics()
    hw = EmbeddedHardware(master, emu, ())
    fresh_seen: list[list[bool]] = []
    read = hw.read

    def read_and_look(k: int) -> None:
        read(k)
        fresh_seen.append(list(hw.fresh))
    hw.read = read_and_look  # type: ignore[method-assign]
    relay.lag = LAG
    relay.arm()
    out = tmp_path / "lag.mcap"
    try:
        run_scenario_logged(sc, hardware=hw, out=out)
        counts = hw.bus_counts()
        health = hw.health()
    finally:
        hw.close()
    n = 2 * BURSTS  # every delayed SYNC's TPDO1, per node
    assert relay.delivered_late == 3 * n
    assert counts["stale"] == [n, n, n], counts
    for what in ("implausible", "duplicate", "unsent_counter"):
        assert counts[what] == [0, 0, 0], counts
    assert health is None, health
    # the cycles of a delayed SYNC had no TPDO1 of their own: not fresh, on every axis
    lagged = [i for i, f in enumerate(fresh_seen) if not any(f)]
    assert len(lagged) == n and not [f for f in fresh_seen if any(f) and not all(f)]
    assert np.all(np.diff(lagged)[1::2] == EVERY - 1) and np.all(np.diff(lagged)[::2] == 1), \
        lagged

    events = _events(out)
    bridged = [e["data"] for e in events if e["kind"] == "bridged"
               and e["data"]["phase"] == "end"]
    assert sorted({e["axis"] for e in bridged}) == [1, 2, 3]
    assert all(e["cycles"] == 2 for e in bridged) and len(bridged) == 3 * BURSTS, bridged
    stale = {e["data"]["node"]: e["data"]["total"] for e in events
             if e["kind"] == "bus_spoof" and e["data"]["what"] == "stale"}
    assert stale == {1: n, 2: n, 3: n}, stale  # the log has the counts too
    assert [e["kind"] for e in events if e["kind"] not in ("bridged", "bus_spoof")] \
        == ["state"], events  # booting -> holding, and nothing stopped the hold

    assert main(["replay", str(out), "--verify"]) == 0, capsys.readouterr().err
    assert "1200 cycles identical" in capsys.readouterr().out


def _events(path: Path) -> list[dict[str, Any]]:
    with open(path, "rb") as f:
        return [json.loads(m.data) for _s, _c, m in
                make_reader(f).iter_messages(topics=["/gimbal/events"])]
