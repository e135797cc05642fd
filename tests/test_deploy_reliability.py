"""Smoke tests of the fault campaign's injectors (tests/reliability/), without the service.

- the bus filter, on python-can virtual buses: loss rate within binomial bounds of its setting
  (seeded), bursts exactly as long as configured, corruption changes one byte and keeps the id
  and length, other frames untouched, both directions forwarded;
- the SDO injector against the emulated drives: a drive fault is answered by the EMCY code
  written (CiA 301 EMCY on 0x080 + node), a sensor fault outside the dictionary's limits
  (0x2001:1 HighLimit 20.0 in protocol/gimbal_drive.eds) is aborted;
- the goal fuzzer's property on a few hundred cases (the campaign runs 10,000);
- the flooder, against a plain zenoh subscriber on loopback.
"""

from __future__ import annotations

import json
import socket
import struct
import sys
import threading
import time
import uuid
from collections.abc import Iterator

import can
import pytest
import zenoh
from hypothesis import given, settings

from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from gimbal_rt.planner import PlannerConfig
from tests.reliability.busfilter import BusFilter, FilterConfig
from tests.reliability.flood import client_config, flood
from tests.reliability.goal_fuzz import check_validate_goal, draw, goal_objects, payloads
from tests.reliability.sdo_faults import (
    SdoAbort,
    inject_drive_fault,
    sdo_upload,
    set_sensor_fault,
    true_position,
)

from helpers.netns import LO_MULTICAST, needs_msgpack, needs_unshare, run_in_netns


def _bus(channel: str) -> can.BusABC:
    return can.Bus(interface="virtual", channel=channel, receive_own_messages=False)


def _frame(can_id: int, data: bytes = bytes(range(8))) -> can.Message:
    return can.Message(arbitration_id=can_id, data=data, is_extended_id=False)


def test_filter_drop_burst_corrupt_decisions() -> None:
    f = BusFilter(_bus("unused-a"), _bus("unused-b"), FilterConfig(drop=0.2, seed=7))
    n = 3000
    kept = sum(f.decide(_frame(0x181 + i % 3)) is not None for i in range(n))
    # binomial(3000, 0.2): mean 600 lost, sd 21.9; 5 sd either side
    assert 600 - 110 <= n - kept <= 600 + 110
    assert f.stats.dropped == n - kept and f.stats.matched == n
    assert f.decide(_frame(0x281)) is not None and f.decide(_frame(0x080, b"")) is not None
    assert f.stats.matched == n  # TPDO2 and SYNC are not TPDO1: untouched

    b = BusFilter(_bus("unused-c"), _bus("unused-d"), FilterConfig(burst_every=100, burst_len=9))
    kept_b = [b.decide(_frame(0x181)) is not None for _ in range(1000)]
    assert kept_b.count(False) == 90 and b.stats.longest_gap == 9
    assert kept_b[91:100] == [False] * 9 and all(kept_b[:91])

    c = BusFilter(_bus("unused-e"), _bus("unused-f"), FilterConfig(corrupt=1.0, seed=3))
    orig = _frame(0x182)
    out = c.decide(orig)
    assert out is not None and out.arbitration_id == 0x182 and len(out.data) == 8
    assert sum(x != y for x, y in zip(out.data, orig.data, strict=True)) == 1
    with pytest.raises(ValueError, match="drop"):
        FilterConfig(drop=1.5)


def test_filter_forwards_both_ways_on_virtual_buses() -> None:
    tag = uuid.uuid4().hex
    drives_side, master_side = _bus(f"drives-{tag}"), _bus(f"master-{tag}")
    drive, master = _bus(f"drives-{tag}"), _bus(f"master-{tag}")
    try:
        with BusFilter(drives_side, master_side, FilterConfig(drop=0.5, seed=1)) as f:
            for i in range(200):
                drive.send(_frame(0x181 + i % 3))
            master.send(_frame(0x080, b""))
            got_down = drive.recv(timeout=2.0)
            got_up = []
            while (m := master.recv(timeout=0.5)) is not None:
                got_up.append(m)
        assert got_down is not None and got_down.arbitration_id == 0x080
        assert len(got_up) == 200 - f.stats.dropped == f.stats.forwarded_up
        assert f.stats.forwarded_down == 1
    finally:
        for bus in (drives_side, master_side, drive, master):
            bus.shutdown()


_UDP_FILTER = """
import json, can
from tests.reliability.busfilter import FilterConfig, UdpBridge
def bus(group, port):  # a port a group: a socket on a port hears every group joined on it
    return can.Bus(interface="udp_multicast", channel=group, port=port, fd=False)
A, B = ("239.74.163.21", 43117), ("239.74.163.22", 43118)
drive, master = bus(*A), bus(*B)
with UdpBridge(A, B, FilterConfig(drop=0.5, corrupt=0.5, seed=1)) as f:
    sent = [bytes([i, 0, 0, 0, 0, 0, 0, i]) for i in range(200)]
    for i, data in enumerate(sent):
        drive.send(can.Message(arbitration_id=0x181 + i % 3, data=data, is_extended_id=False))
    drive.send(can.Message(arbitration_id=0x281, data=bytes(4), is_extended_id=False))
    master.send(can.Message(arbitration_id=0x080, data=b"", is_extended_id=False))
    down, up = [], []
    while (m := drive.recv(timeout=1.0)) is not None:
        down.append(m.arbitration_id)
    def changed(data):  # bytes changed against the frame sent (its index in bytes 0 and 7)
        return min(sum(a != b for a, b in zip(data, sent[i])) for i in (data[0], data[7])
                   if i < len(sent))
    while (m := master.recv(timeout=1.0)) is not None:
        if m.arbitration_id != 0x080:
            up.append([m.arbitration_id, -1 if m.arbitration_id == 0x281 else changed(m.data)])
f.shutdown()
print(json.dumps({"down": down, "up": up, "stats": f.stats.as_dict()}))
for b in (drive, master):
    b.shutdown()
"""


@needs_unshare
@needs_msgpack
def test_udp_bridge_forwards_each_frame_once_and_damages_only_tpdo1() -> None:
    """The campaign's set-up: two udp_multicast groups (inside a private namespace), the
    bridge's own datagrams coming back to it on each. Every frame crosses once (an echo
    forwarded again would come back as a second SYNC, or as more TPDO1s than the drive sent);
    TPDO1s are dropped or damaged in one byte as configured, the TPDO2 passes untouched."""
    r = run_in_netns(f"{LO_MULTICAST}; {sys.executable} -c '{_UDP_FILTER}'", timeout=60)
    assert r.returncode == 0, r.stderr
    got, st = json.loads(r.stdout), json.loads(r.stdout)["stats"]
    # the drive's own frames come back to the drive; the SYNC arrives once, through the bridge
    assert got["down"].count(0x080) == 1 and st["forwarded_down"] == 1
    assert st["matched"] == 200 and len(got["up"]) == 201 - st["dropped"] == st["forwarded_up"]
    assert 50 <= st["dropped"] <= 150  # binomial(200, 0.5): mean 100, sd 7.1; 7 sd either side
    damaged = [d for i, d in got["up"] if i != 0x281 and d != 0]
    assert len(damaged) == st["corrupted"] > 0 and set(damaged) == {1}
    assert [i for i, _ in got["up"]].count(0x281) == 1  # not a TPDO1: untouched, once


@pytest.fixture
def emulator() -> Iterator[tuple[can.BusABC, can.BusABC]]:
    """(SDO client bus, listener bus) beside the emulated drives on one virtual channel."""
    channel = f"sdo-{uuid.uuid4().hex}"
    emu_bus, client, listener = _bus(channel), _bus(channel), _bus(channel)
    stop = threading.Event()
    emu = DriveEmulator(emu_bus, EmulatorConfig())
    t = threading.Thread(target=emu.serve, args=(stop,), daemon=True)
    t.start()
    try:
        yield client, listener
    finally:
        stop.set()
        t.join(timeout=5)
        for bus in (emu_bus, client, listener):
            bus.shutdown()


def test_sdo_injection_reaches_the_drive(emulator: tuple[can.BusABC, can.BusABC]) -> None:
    bus, listener = emulator  # the drive sends its EMCY before the SDO answer: listen apart
    set_sensor_fault(bus, 1, "position", gain=0.7, offset=0.01)  # confirmed (0x60) or raises
    with pytest.raises(SdoAbort, match="0x2001:1 aborted"):
        set_sensor_fault(bus, 1, "position", gain=50.0)  # beyond HighLimit 20.0
    # read back: the gain as REAL32, the device type CiA 402 servo drive (0x0192 = profile 402,
    # 0x0002 = servo drive in its additional information: CiA 402-1), the true position
    # (REAL64: a segmented upload) the configured initial pose, 0, with no SYNC yet
    assert sdo_upload(bus, 1, 0x2001, 1) == struct.pack("<f", 0.7)
    assert sdo_upload(bus, 1, 0x1000, 0) == (0x00020192).to_bytes(4, "little")
    assert true_position(bus, 1) == 0.0
    with pytest.raises(SdoAbort, match="0x5FFF:0 aborted 0x06020000"):  # object does not exist
        sdo_upload(bus, 1, 0x5FFF, 0)
    inject_drive_fault(bus, 2, 0x4310)
    end = time.monotonic() + 2.0
    codes = []
    while time.monotonic() < end:
        m = listener.recv(timeout=0.2)
        if m is not None and m.arbitration_id == 0x082 and len(m.data) == 8:
            codes.append(int.from_bytes(m.data[:2], "little"))
            break
    assert codes == [0x4310]


@settings(max_examples=300, deadline=None, database=None, derandomize=True)
@given(goal_objects())
def test_goal_fuzz_property(obj: object) -> None:
    check_validate_goal(obj, PlannerConfig())


def test_fuzz_cases_drawn_ahead_are_the_same_every_run_and_of_every_kind() -> None:
    """The live session's cases, drawn before its rig starts: as many as asked, repeatable (a
    finding can be replayed), and of each kind payloads() makes: JSON objects, other JSON, and
    bytes that are not UTF-8."""
    cases = draw(payloads(), 300)
    assert len(cases) == 300 and all(isinstance(c, bytes) for c in cases)
    assert cases == draw(payloads(), 300)

    def kind(c: bytes) -> str:
        try:
            obj = json.loads(c)
        except UnicodeDecodeError:
            return "not utf-8"
        except ValueError:
            return "not json"
        return "object" if isinstance(obj, dict) else "other json"

    assert {kind(c) for c in cases} == {"object", "other json", "not json", "not utf-8"}


def test_flood_reaches_a_subscriber() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("listen/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    got: list[str] = []
    with zenoh.open(cfg) as svc:
        _sub = svc.declare_subscriber("gimbal/g1/goal",
                                      lambda x: got.append(json.loads(x.payload.to_string())["id"]))
        with zenoh.open(client_config(endpoint)) as user:
            time.sleep(0.3)
            r = flood(user, "gimbal/g1/goal", rate=1000.0, duration=0.3)
            time.sleep(0.3)
    assert r.sent > 0 and got[:3] == ["flood-0", "flood-1", "flood-2"]
    assert len(got) == r.sent  # loopback, one subscriber: nothing lost at this rate
    with pytest.raises(ValueError, match="loopback"):
        client_config("tcp/192.0.2.1:7447")


def _gone(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/status") as f:
            return any(line.split()[1] == "Z" for line in f if line.startswith("State:"))
    except FileNotFoundError:
        return True


def test_campaign_stops_an_overrunning_session_with_everything_it_started() -> None:
    """The campaign's live session runs in a process group of its own; ``stop_group`` ends
    every process in it, those that ignore SIGTERM too (SIGKILL after the grace): a session
    that overran its timeout once left the service running for half an hour."""
    import subprocess

    from tests.reliability.campaign import stop_group

    script = 'trap "" TERM; sleep 300 & echo $!; sleep 300 & echo $!; wait'
    with subprocess.Popen(["sh", "-c", script], stdout=subprocess.PIPE, text=True,
                          start_new_session=True) as p:
        assert p.stdout is not None
        kids = [int(p.stdout.readline()), int(p.stdout.readline())]
        assert not any(_gone(k) for k in kids)
        stop_group(p, grace=0.5)
    assert p.returncode == -9  # the shell ignored SIGTERM too
    deadline = time.monotonic() + 5.0
    while not all(_gone(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert all(_gone(k) for k in kids), kids
