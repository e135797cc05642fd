"""A bus that is harder to fool (docs/fieldbus.md "Frames that cannot be the drives'"): frames
injected by a second python-can bus on the drives' channel, or by a relay between the drives'
and the master's channels (a man in the middle), against the real master and emulated drives
in lockstep; the RPDO deadline on the drives' own clock after a SIGKILL of the master, over
udp_multicast in a private network namespace (a drive-emulator process, a master process).

Figures: the hold's drift is taken against the simulated truth (no code under test in it); the
acceleration bound of the TPDO1 check is recomputed here from the model and the datasheet
torque (8.3 N m); the kill test's deadline is the configured one, its margin stated below."""

from __future__ import annotations

import json
import math
import sys
import textwrap
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from gimbal_rt.cycle import Cycle, EventList, State, Ticket
from gimbal_rt.fieldbus import Cia402Master, MasterConfig
from gimbal_rt.fieldbus.master import accel_bound
from gimbal_rt.model import default_params
from gimbal_rt.model.dynamics import gravity_torque, mass_matrix
from gimbal_rt.sim.hardware import EmbeddedHardware, embedded_hardware
from gimbal_rt.sim.runner import spec_from_scenario
from gimbal_rt.sim.scenario import DT, scenario_from_dict
from gimbal_rt.synthesis.gains import default_gains
from protocol.cia301 import NmtState
from protocol.cia402 import State as DriveState

from helpers.bus import virtual_bus
from helpers.netns import LO_MULTICAST, needs_msgpack, needs_unshare, run_in_netns

pytestmark = pytest.mark.usefixtures("close_virtual_buses")

GAINS = default_gains(default_params())
Q0 = (0.2, 0.3, -0.2)  # a hold against gravity
WARM = 400  # cycles: armed and settled before anything is injected


def _scenario(ftc: bool) -> Any:
    return scenario_from_dict({"duration": 5.0, "seed": 3, "initial": {"q": list(Q0)},
                               "controller": {"mode": "lpv-ftc" if ftc else "lpv"}})


def _frame(cob: int, data: bytes) -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def _run(c: Cycle, hw: EmbeddedHardware, n: int, ref: np.ndarray) -> float:
    """n cycles; the largest deviation (rad) of the simulated truth from ``ref`` meanwhile."""
    worst = 0.0
    for _ in range(n):
        c.step()
        worst = max(worst, float(np.max(np.abs(np.asarray(hw.truth()[:3]) - ref))))
    return worst


def _truth(hw: EmbeddedHardware) -> np.ndarray:
    return np.asarray(hw.truth()[:3], dtype=float)


def _lockstep(channel: str) -> tuple[Cia402Master, DriveEmulator]:
    emu = DriveEmulator(virtual_bus(channel))

    def pump() -> None:
        emu.poll()
        emu.lockstep_tick()
    master = Cia402Master(bus=virtual_bus(channel), pump=pump, report=None)
    master.start()
    return master, emu


def _cycles(master: Cia402Master, n: int) -> None:
    for _ in range(n):
        master.sync()
        master.send_torques((0.0, 0.0, 0.0))


def test_the_acceleration_bound_is_the_models_torque_limited_one() -> None:
    """Recomputed here on a finer grid: (|M^-1| tau_max + |M^-1 g|) at the worst pose, x2."""
    p = default_params()
    best = np.zeros(3)
    for q2 in np.linspace(-math.pi, math.pi, 37):
        for q3 in np.linspace(-math.pi, math.pi, 37):
            q = (0.0, q2, q3)
            m_inv = np.linalg.inv(mass_matrix(q, p))
            best = np.maximum(best, np.abs(m_inv) @ np.full(3, 8.3)
                              + np.abs(m_inv @ gravity_torque(q, p)))
    got = np.asarray(accel_bound((8.3, 8.3, 8.3)))
    # the coarser grid of the master may miss a sliver of the peak, never add to it
    assert np.all(got <= 2.0 * best * 1.000001) and np.all(got >= 2.0 * best * 0.98), (got, best)


def test_a_spoofed_boot_up_is_counted_reported_and_the_hold_goes_on() -> None:
    sc = _scenario(ftc=False)
    hw = embedded_hardware(sc, default_params(), channel="sp-boot")
    spoof = virtual_bus("sp-boot")
    ev = EventList()
    try:
        c = Cycle(spec_from_scenario(sc, GAINS, default_params()), hw, sinks=[ev])
        c.run(WARM)
        assert c.state is State.HOLDING
        ref = _truth(hw)
        spoof.send(_frame(0x702, b"\x00"))  # node 2 "booted", while it answers every SYNC
        drift = _run(c, hw, 1200, ref)
        m = hw.master
        assert m.spoofed_boot == [0, 1, 0] and m.health() is None
        assert c.state is State.HOLDING and not [e for e in ev.events if e.kind == "quick_stop"]
        assert drift <= 1e-3, drift
        spoofs = [(e.data["what"], e.data["node"], e.data["n"], e.data["total"])
                  for e in ev.events if e.kind == "bus_spoof"]
        assert spoofs == [("spoofed_boot", 2, 1, 1)]
        assert c.status()["bus"] == {"nodes": [1, 2, 3], "implausible": [0, 0, 0],
                                     "duplicate": [0, 0, 0], "spoofed_boot": [0, 1, 0],
                                     "heartbeat": [0, 0, 0], "unsent_counter": [0, 0, 0],
                                     "foreign_sync": 0, "stale": [0, 0, 0]}
        assert hw.emulator.nodes[2].nmt == NmtState.OPERATIONAL
    finally:
        hw.close()


def test_a_boot_up_taken_for_a_restart_is_recovered_by_fault_reset() -> None:
    """A boot-up when the node's TPDO1 is silent too (here: its TPDO1 invalidated) is taken for
    a restart, and the drive, never restarted, is still OPERATIONAL: enable() takes it to
    PRE-OPERATIONAL before re-mapping it (CiA 301 forbids re-mapping in OPERATIONAL: SDO abort
    0x08000022 before), so fault_reset recovers without a restart and the loop holds again."""
    sc = _scenario(ftc=False)
    hw = embedded_hardware(sc, default_params(), channel="sp-restart")
    spoof = virtual_bus("sp-restart")
    ev = EventList()
    try:
        c = Cycle(spec_from_scenario(sc, GAINS, default_params()), hw, sinks=[ev])
        c.run(WARM)
        hw.master.sdo_write(2, 0x1800, 1, 0x80000182)
        spoof.send(_frame(0x702, b"\x00"))
        c.run(400)
        assert c.state is State.FAULT
        assert str(c.cause) == "node 2: boot-up seen (the drive restarted)"
        assert hw.emulator.nodes[2].nmt == NmtState.OPERATIONAL  # it never restarted
        ticket = Ticket()
        c.inbox.put({"command": "fault_reset"}, ticket)
        n = 0
        while not ticket.done and n < 1500:  # answered once the walk ended (holding)
            c.run(1)
            n += 1
        answer = ticket.wait(0.0)
        assert answer is not None and answer["ok"] is True, answer
        n = 0
        while c.state is not State.HOLDING and n < 300:
            c.run(1)
            n += 1
        assert c.state is State.HOLDING, (c.state, c.cause)
        c.run(WARM)  # armed while the gimbal was falling (disabled meanwhile): settled now
        ref = _truth(hw)
        assert _run(c, hw, 300, ref) <= 1e-3  # and holds there
        assert hw.master.fresh == [True, True, True] and hw.master.health() is None
        node = hw.emulator.nodes[2]
        assert node.nmt == NmtState.OPERATIONAL and node.state is DriveState.OPERATION_ENABLED
        assert [e.kind for e in ev.events if e.kind in ("enabled", "enable_failed")] \
            == ["enabled"]
    finally:
        hw.close()


def test_a_reconfiguration_that_fails_is_an_error_in_the_answer() -> None:
    """fault_reset must not answer ok when the drive cannot be re-configured (here: node 2 now
    says it is another device); the cause names node, step and object."""
    sc = _scenario(ftc=False)
    hw = embedded_hardware(sc, default_params(), channel="sp-fail")
    spoof = virtual_bus("sp-fail")
    try:
        c = Cycle(spec_from_scenario(sc, GAINS, default_params()), hw, sinks=[])
        c.run(WARM)
        node = hw.emulator.nodes[2]
        hw.master.sdo_write(2, 0x1800, 1, 0x80000182)  # silent: the boot-up is a restart
        spoof.send(_frame(0x702, b"\x00"))
        c.run(400)
        assert c.state is State.FAULT, c.state
        node.v[node.store.slot(0x1000)] = 0x00010191  # a CiA 401 I/O module: not the EDS one
        ticket = Ticket()
        c.inbox.put({"command": "fault_reset"}, ticket)
        c.run(2)
        answer = ticket.wait(1.0)
        assert answer is not None and answer["ok"] is False, answer
        assert answer["error"].startswith("node 2, identify, 0x1000:00"), answer
    finally:
        hw.close()


class _Relay:
    """Between the drives' channel and the master's: forwards every frame, and on the burst's
    cycles tampers with node 1's TPDO1 (a frame 0.5 rad off replacing it, or added before or
    after it)."""

    def __init__(self, channel: str) -> None:
        self.d = virtual_bus(f"{channel}-d")
        self.m = virtual_bus(f"{channel}-m")
        self.mode = ""  # "", "replace", "before", "after", "drop"
        self.offset = 0

    def forward(self, emu: DriveEmulator) -> None:
        while (msg := self.m.recv(0.0)) is not None:
            self.d.send(msg)
        emu.poll()
        emu.lockstep_tick()
        while (msg := self.d.recv(0.0)) is not None:
            if msg.arbitration_id != 0x181 or not self.mode:
                self.m.send(msg)
                continue
            if self.mode == "drop":  # lost on the way: no frame at all
                continue
            pos, vel = np.frombuffer(bytes(msg.data), "<i4")
            fake = _frame(0x181, np.array([pos + self.offset, vel], "<i4").tobytes())
            if self.mode == "after":
                self.m.send(msg)
            self.m.send(fake)
            if self.mode == "before":
                self.m.send(msg)


def _relayed(channel: str, sc: Any) -> tuple[EmbeddedHardware, _Relay]:
    relay = _Relay(channel)
    emu = DriveEmulator(virtual_bus(f"{channel}-d"), EmulatorConfig(
        period=DT, q0=sc.q0, qd0=sc.qd0, seed=sc.seed, sensors=sc.sensors,
        params=default_params()))
    master = Cia402Master(MasterConfig(cycle=DT), bus=virtual_bus(f"{channel}-m"),
                          pump=lambda: relay.forward(emu), report=None)
    master.start()
    emu.restart_physics()
    return EmbeddedHardware(master, emu, ()), relay


def test_spoofed_tpdo1s_are_not_used_the_hold_and_the_ftc_are_undisturbed() -> None:
    sc = _scenario(ftc=True)
    hw, relay = _relayed("sp-tpdo", sc)
    ev = EventList()
    try:
        c = Cycle(spec_from_scenario(sc, GAINS, default_params()), hw, sinks=[ev])
        c.run(WARM)
        assert c.state is State.HOLDING
        relay.offset = round(0.5 / hw.master.scaling[1].rad_per_count)
        ref = _truth(hw)
        drift = 0.0
        # 20 added after the drive's (duplicates), 20 before it (jumps), 20 in its place
        # (jumps, bridged), each of these with a clean cycle after it
        for mode in ["after"] * 20 + ["before"] * 20 + ["replace", ""] * 20:
            relay.mode = mode
            drift = max(drift, _run(c, hw, 1, ref))
        relay.mode = ""
        drift = max(drift, _run(c, hw, 1100, ref))
        m = hw.master
        assert m.implausible == [40, 0, 0] and m.duplicate == [20, 0, 0]
        assert c.bridged_axes == [20, 0, 0]  # the replaced ones: no TPDO1 of the drive's
        assert c.state is State.HOLDING and m.health() is None
        assert drift <= 1e-3, drift
        ftc = c.controller.ftc  # type: ignore[attr-defined]
        for est in ftc.estimates():
            # the FTC's own trust threshold (|gamma - 1| <= 0.03) and no offset worth a count
            assert abs(float(est["gamma"]) - 1.0) <= 0.03, est
            assert abs(float(est["offset"])) <= 1e-3, est
        spoofs = {(e.data["what"], e.data["node"]): e.data["total"]
                  for e in ev.events if e.kind == "bus_spoof"}
        assert spoofs == {("implausible", 1): 40, ("duplicate", 1): 20}
    finally:
        hw.close()
        relay.d.shutdown()
        relay.m.shutdown()


def test_lost_tpdo1s_are_no_spoof_and_a_spoof_after_them_is_still_not_used() -> None:
    """TPDO1s lost on the way (a noisy bus) make no count of their own; the answers the node
    then owes do not let a spoofed frame through later."""
    sc = _scenario(ftc=False)
    hw, relay = _relayed("sp-lost", sc)
    try:
        c = Cycle(spec_from_scenario(sc, GAINS, default_params()), hw, sinks=[])
        c.run(WARM)
        relay.offset = round(0.5 / hw.master.scaling[1].rad_per_count)
        ref = _truth(hw)
        drift = 0.0
        for mode in ["drop", "", "", "drop", "drop", ""] * 10:
            relay.mode = mode
            drift = max(drift, _run(c, hw, 1, ref))
        m = hw.master
        assert m.implausible == m.duplicate == [0, 0, 0] and c.bridged_axes == [30, 0, 0]
        for mode in ["after", ""] * 5:
            relay.mode = mode
            drift = max(drift, _run(c, hw, 1, ref))
        drift = max(drift, _run(c, hw, 300, ref))
        assert m.implausible[0] + m.duplicate[0] == 5 and c.bridged_axes == [30, 0, 0]
        assert c.state is State.HOLDING and drift <= 1e-3, drift
    finally:
        hw.close()
        relay.d.shutdown()
        relay.m.shutdown()


def test_a_heartbeat_contradicting_the_pdos_is_counted() -> None:
    master, emu = _lockstep("sp-hb")
    spoof = virtual_bus("sp-hb")
    _cycles(master, 300)  # the drives' own heartbeats (operational) meanwhile: no count
    assert master.hb_contradiction == [0, 0, 0]
    spoof.send(_frame(0x703, b"\x7f"))  # "pre-operational", while its TPDO1s flow
    spoof.send(_frame(0x703, b"\x33"))  # no NMT state at all
    _cycles(master, 300)
    assert master.hb_contradiction == [0, 0, 2] and master.health() is None
    assert master.bus_report() == [("heartbeat", 3, 2, 2)]


def test_a_foreign_sync_is_counted_and_the_own_echo_is_not() -> None:
    """On a bus that hands the master its own frames back (udp_multicast does; a virtual bus
    with receive_own_messages here) the master's SYNCs are no foreign ones; a SYNC from
    another sender is, and is reported."""
    emu = DriveEmulator(virtual_bus("sp-sync"))
    bus = can.Bus(interface="virtual", channel="sp-sync", receive_own_messages=True)
    spoof = virtual_bus("sp-sync")
    try:
        def pump() -> None:
            emu.poll()
            emu.lockstep_tick()
        master = Cia402Master(bus=bus, pump=pump, report=None)
        master.start()
        _cycles(master, 100)
        assert master.foreign_sync == 0 and master.bus_report() == []
        for _ in range(3):
            spoof.send(_frame(0x080, b""))
            _cycles(master, 1)
        _cycles(master, 10)
        assert master.foreign_sync == 3
        report = master.bus_report()
        assert ("foreign_sync", None, 3, 3) in report
        # each foreign SYNC (no counter) made the drives answer twice in one interval (and
        # their physics step twice): every extra answer counted, its counter one this master
        # never sent (0), a duplicate or a jump, and not used
        assert master.unsent_counter == [3, 3, 3]
        assert all(d + j + u >= 3 for d, j, u in zip(master.duplicate, master.implausible,
                                                     master.unsent_counter, strict=True))
        assert master.bus_report() == []  # said once
    finally:
        bus.shutdown()


KILL_DRIVER = '''
import json, os, select, subprocess, sys, time
from pathlib import Path
import can

out = Path(sys.argv[1])
d = out.parent
py = sys.executable
emu_log = open(d / "emu.out", "w")
emu = subprocess.Popen([py, "-m", "drive_emulator.cli", "-i", "udp_multicast",
                        "--duration", "60"], stdout=emu_log, stderr=subprocess.STDOUT)
for _ in range(400):
    if "drive-emulator: nodes" in (d / "emu.out").read_text():
        break
    time.sleep(0.05)
MASTER = """
import json, time
from gimbal_rt.fieldbus import Cia402Master, MasterConfig
from protocol.bus import BusConfig
# nothing but the deadline may stop the drives: no SYNC watchdog, no heartbeats, and no
# stop of the master's own for late TPDO1s (a loaded host)
m = Cia402Master(MasterConfig(bus=BusConfig("udp_multicast"), rpdo_deadline_ms=DEADLINE,
                              sync_watchdog=False, heartbeat_ms=0, max_missed=10**6),
                 report=None)
m.start()
t0 = time.monotonic()
k = 0
while True:
    m.sync()
    m.send_torques((0.0, 0.0, 0.0))
    m.book_pending()
    k += 1
    if k == 500:
        cause = m.health()
        print("READY " + json.dumps([m.bus_counts(), cause and cause.fields(), m.enabled]),
              flush=True)
    left = t0 + k * 1e-3 - time.monotonic()
    if left > 0:
        time.sleep(left)
""".replace("DEADLINE", sys.argv[2])
master = subprocess.Popen([py, "-c", MASTER], stdout=subprocess.PIPE, text=True)
listen = can.Bus(interface="udp_multicast", channel="239.74.163.2")
ready = master.stdout.readline()
while listen.recv(0.0) is not None:
    pass  # what came before the kill
t_kill = time.monotonic()
master.kill()
emcy = {}
end = t_kill + 3.0
while len(emcy) < 3 and time.monotonic() < end:
    msg = listen.recv(0.05)
    if msg is not None and 0x81 <= msg.arbitration_id <= 0x83 and msg.data[:2] == b"\\x50\\x82":
        emcy.setdefault(msg.arbitration_id - 0x80, time.monotonic() - t_kill)
master.wait()
emu.terminate()
emu.wait(10)
listen.shutdown()
out.write_text(json.dumps({"ready": ready, "emcy_s": emcy}))
'''

DEADLINE_MS = 20
PERIOD_S = 1e-3
#: the emulator process's loop wakes every 1 ms to tick; 50 ms for scheduling on a shared
#: 2-CPU host (measured: the EMCYs 1-20 ms past the deadline)
MARGIN_S = 0.05


@needs_unshare
@needs_msgpack
def test_the_drives_quick_stop_on_their_own_clock_after_the_master_is_killed(
        tmp_path: Path) -> None:
    driver = tmp_path / "driver.py"
    driver.write_text(textwrap.dedent(KILL_DRIVER))
    out = tmp_path / "out.json"
    r = run_in_netns(f"set -e; {LO_MULTICAST}; {sys.executable} {driver} {out} {DEADLINE_MS}",
                     timeout=120)
    assert r.returncode == 0 and out.exists(), r.stderr + (tmp_path / "emu.out").read_text()
    got = json.loads(out.read_text())
    assert got["ready"].startswith("READY "), got
    counts, health, enabled = json.loads(got["ready"][len("READY "):])
    assert enabled and health is None, got  # the drives enabled when the master died
    # udp_multicast echoes the master's own SYNCs: none of them counted as foreign
    assert counts["foreign_sync"] == 0, counts
    emcy = {int(k): v for k, v in got["emcy_s"].items()}
    assert sorted(emcy) == [1, 2, 3], got  # every drive: EMCY 0x8250 (RPDO timeout)
    limit = DEADLINE_MS * 1e-3 + PERIOD_S + MARGIN_S
    assert all(0.0 < t <= limit for t in emcy.values()), (emcy, limit)
