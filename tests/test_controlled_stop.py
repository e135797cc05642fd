"""Controlled stops, the drives' holding brake, bumpless re-enable, honest replies (issue 23).

- the brake (drive_emulator.drive, EDS 0x60FE / 0x2050): a drive not enabled holds link 2
  against gravity; with its holding torque under the gravity torque it slips;
- re-enable over the bus in lockstep (the service's cycle, the real master and emulated
  drives): after a fault the first torque is the gravity torque of the measured pose (the
  model's ``gravity_torque``, computed here), the pose held within 1 mrad, and ``fault_reset``
  is answered once the cycle holds again, with that state;
- end to end (``drive-emulator`` and ``gimbal-rt run`` on udp_multicast in a private network
  namespace, this file being the driver there, as tests/test_service_e2e.py): an exception in
  the cycle is an event and a controlled stop, the service answers and comes back on
  ``fault_reset``; a second ``gimbal-rt run`` on the bus is refused (exit 2, naming the SYNCs it
  heard) and the first goes on untouched; ``gimbal-rt enable`` with the drives dead exits 1;
  SIGTERM mid-motion: exit 0 within 3 s, the reference decelerated within the planner's limits,
  at rest at the end, link 2 not moving by 1 mrad in the second after (the drives' true
  position, object 0x2041, read over the bus while this driver sends the SYNCs).
"""

from __future__ import annotations

import json
import signal
import socket
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

import can
import numpy as np

from drive_emulator.emulator import DriveEmulator, EmulatorConfig
from gimbal_rt.cycle import Cycle, RecordSink, State, Ticket
from gimbal_rt.fieldbus.hardware import FieldbusHardware
from gimbal_rt.fieldbus.master import Cia402Master, MasterConfig
from gimbal_rt.model import default_params
from gimbal_rt.model.dynamics import gravity_torque
from gimbal_rt.planner.config import DEFAULT_MAX_ACCELERATION
from gimbal_rt.service.config import load_config
from gimbal_rt.service.service import build_spec
from gimbal_rt.synthesis.gains import default_gains

from helpers.bus import virtual_bus
from helpers.net import query, zenoh_client
from helpers.netns import driver_result, needs_msgpack, needs_unshare
from helpers.procs import Proc

Q0 = (0.0, 0.3, 0.2)  # link 2 pulled by gravity: 0.9 N m here


def _sync(emu: DriveEmulator, n: int) -> None:
    for _ in range(n):
        emu._on_sync(b"")


# ------------------------------------------------------------------ the brake
def test_a_drive_not_enabled_holds_link_2_against_gravity() -> None:
    g2 = float(gravity_torque(Q0)[1])
    assert g2 > 0.5  # the load the brake must hold (model)
    emu = DriveEmulator(virtual_bus("cs-brake"), EmulatorConfig(q0=Q0))
    node = emu.nodes[2]
    _sync(emu, 1000)  # 1 s of SYNCs, the drives never enabled
    assert node.v[node.S_OUTPUTS] & 1  # 0x60FE:01 bit 0: brake set
    assert abs(emu.plant.q[1] - Q0[1]) < 1e-3 and abs(emu.plant.qd[1]) < 0.01
    # a holding torque under the load: the brake slips, link 2 falls
    emu2 = DriveEmulator(virtual_bus("cs-slip"), EmulatorConfig(q0=Q0))
    weak = emu2.nodes[2]
    weak.v[weak.S_BRAKE_T] = round(0.5 * g2 * 1e3)  # mN m
    _sync(emu2, 300)
    assert emu2.plant.q[1] - Q0[1] < -0.05


# ------------------------------------------------------------------ re-enable, replies
def _lockstep_cycle(channel: str) -> tuple[Cycle, RecordSink, Cia402Master, DriveEmulator]:
    emu = DriveEmulator(virtual_bus(channel), EmulatorConfig(q0=Q0))

    def pump() -> None:
        emu.poll()
        emu.lockstep_tick()
    cfg = load_config(None)
    master = Cia402Master(MasterConfig(cycle=cfg.fieldbus.period, sync_watchdog=False),
                          bus=virtual_bus(channel), pump=pump, report=None)
    master.start(enable=False)
    rec = RecordSink(cycles=6000)
    hw = FieldbusHardware(master, truth=lambda: emu.latched)
    model = default_params()
    cycle = Cycle(build_spec(cfg, default_gains(model), model), hw, sinks=[rec])
    return cycle, rec, master, emu


def _until(cycle: Cycle, pred: Any, n: int) -> bool:
    for _ in range(n):
        if pred():
            return True
        cycle.step()
    return bool(pred())


def test_re_enable_is_bumpless_and_fault_reset_replies_the_state_after() -> None:
    cycle, rec, master, emu = _lockstep_cycle("cs-reenable")
    assert _until(cycle, lambda: cycle.state is State.HOLDING, 500)
    cycle.run(300)
    master.sdo_write(1, 0x2000, 1, 0x4310)  # node 1 over-temperature: every axis stops
    assert _until(cycle, lambda: cycle.state is State.FAULT, 2000)
    k_fault = cycle.k
    cycle.run(500)  # 0.5 s disabled: the brakes hold
    r = rec.record
    assert np.abs(r.q[k_fault:cycle.k, 1] - r.q[k_fault, 1]).max() < 1e-3
    ticket = Ticket()
    cycle.inbox.put({"command": "fault_reset"}, ticket)
    assert _until(cycle, lambda: ticket.done, 1400)
    answer = ticket.wait(0.0)
    assert answer == {"ok": True, "command": "fault_reset", "state": "holding"}, answer
    codes = r.state[:cycle.k]
    k_arm = int(np.nonzero(codes == State.HOLDING.code)[0][-1])
    while codes[k_arm - 1] == State.HOLDING.code:
        k_arm -= 1
    cycle.run(500)
    q_arm = r.q_meas[k_arm]
    g = np.asarray(gravity_torque(q_arm))  # the model's, at the measured pose
    tau = r.tau[k_arm]
    assert abs(tau[1] - g[1]) <= 0.1 * abs(g[1]), (tau, g)  # within 10 %
    assert np.all(np.abs(tau - g) <= 0.1 * np.abs(g) + 0.02), (tau, g)
    held = r.q_meas[k_arm:k_arm + 500] - q_arm
    assert np.abs(held).max() < 1e-3, np.abs(held).max(axis=0)
    master.shutdown()
    assert all(n.v[n.S_OUTPUTS] & 1 for n in emu.nodes.values())  # brakes engaged again


# ------------------------------------------------------------------ end to end (the driver)
def _wait(pred: Any, timeout: float, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())


def _true_q2(bus: can.BusABC) -> float | None:
    """Node 2's 0x2041 (the emulator's true position, REAL64) by a segmented SDO upload
    (CiA 301: initiate, then segments with the toggle bit)."""
    while bus.recv(0.0) is not None:
        pass

    def ask(data: bytes) -> bytes | None:
        bus.send(can.Message(arbitration_id=0x602, data=data, is_extended_id=False))
        end = time.monotonic() + 2.0
        while (left := end - time.monotonic()) > 0:
            m = bus.recv(left)
            if m is not None and m.arbitration_id == 0x582:
                return bytes(m.data)
        return None
    r = ask(b"\x40\x41\x20\x00\0\0\0\0")
    if r is None or r[0] != 0x41:
        return None
    size, buf, toggle = int.from_bytes(r[4:8], "little"), b"", 0
    while len(buf) < size:
        seg = ask(bytes((0x60 | toggle << 4,)) + bytes(7))
        if seg is None:
            return None
        buf += seg[1:8 - ((seg[0] >> 1) & 7)]
        toggle ^= 1
        if seg[0] & 1:
            break
    return float(struct.unpack_from("<d", buf)[0]) if len(buf) >= 8 else None


def _config(path: Path, gid: str, port: int, logs: Path | None) -> None:
    path.write_text(textwrap.dedent(f"""
        id = "{gid}"
        [bus]
        interface = "udp_multicast"
        [zenoh]
        listen = ["tcp/127.0.0.1:{port}"]
        [log]
        directory = "{logs}"
        [health]
        missed_tpdo = 500
        overruns = 0
        [fieldbus]
        sync_watchdog = false
    """))  # as tests/test_service_e2e.py, more lenient still: a loaded 2-CPU VM stalls the
    # loop for tens of ms; the drives' death is found by their heartbeats (300 ms)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def driver(out: Path) -> None:
    from protocol.bus import BusConfig, open_bus

    work = out.parent
    log = work / "processes.log"
    port, port2 = _port(), _port()
    cfg, cfg2 = work / "svc.toml", work / "svc2.toml"
    _config(cfg, "cs", port, work / "logs")
    _config(cfg2, "cs2", port2, work / "logs2")
    py = sys.executable
    emu_args = [py, "-m", "drive_emulator.cli", "-i", "udp_multicast"]
    res: dict[str, Any] = {"logs_dir": str(work / "logs")}
    procs: list[Proc] = []
    session = None
    try:
        emu = Proc("emu", emu_args, log)
        procs.append(emu)
        res["emulator_up"] = emu.wait_line("nodes 1 2 3", 20)
        svc = Proc("svc", [py, "-m", "gimbal_rt.cli", "run", "--config", str(cfg)], log,
                   env={"GIMBAL_RT_TEST_RAISE_SIGNAL": "USR2"})
        procs.append(svc)
        res["ready"] = svc.wait_line("ready:", 30)
        if not res["ready"]:
            return
        session = zenoh_client(port)
        events: list[dict[str, Any]] = []
        sub = session.declare_subscriber(
            "gimbal/cs/events", lambda s: events.append(json.loads(s.payload.to_bytes())))
        time.sleep(0.3)

        # ---- a second master on the bus: refused, the first untouched
        n_before = len(events)
        two = subprocess.run([py, "-m", "gimbal_rt.cli", "run", "--config", str(cfg2),
                              "--no-log"], capture_output=True, text=True, timeout=60)
        time.sleep(0.3)
        res["second"] = {"code": two.returncode, "stderr": two.stderr[-2000:],
                         "events_after": events[n_before:],
                         "status": query(session, "gimbal/cs/status")}

        # ---- an exception in the cycle, mid-motion: an event, a stop, the service answers
        res["goal1"] = query(session, "gimbal/cs/command",
                             {"target": [1.0, 1.0, 0.5], "arrive": 1.5})
        time.sleep(0.5)
        svc.p.send_signal(signal.SIGUSR2)
        _wait(lambda: any(e["kind"] == "state" and e.get("to") == "fault" for e in events), 10)
        time.sleep(0.3)
        res["error"] = {"events": [e for e in events if e["kind"] in ("cycle_error", "state")],
                        "status": query(session, "gimbal/cs/status")}
        res["fault_reset"] = query(session, "gimbal/cs/command", {"command": "fault_reset"})
        time.sleep(0.5)

        # ---- the drives dead: `gimbal-rt enable` exits 1 naming why
        emu.stop()
        _wait(lambda: (query(session, "gimbal/cs/status") or {}).get("state") == "fault", 10,
              0.2)
        cli = subprocess.run([py, "-m", "gimbal_rt.cli", "enable", "--id", "cs", "--connect",
                              f"tcp/127.0.0.1:{port}"], capture_output=True, text=True,
                             timeout=60)
        res["enable_dead"] = {"code": cli.returncode, "stdout": cli.stdout[-1000:],
                              "stderr": cli.stderr[-1000:]}
        emu2 = Proc("emu2", emu_args, log)
        procs.append(emu2)
        emu2.wait_line("nodes 1 2 3", 20)
        attempts = []
        for _ in range(3):
            attempts.append(query(session, "gimbal/cs/command", {"command": "enable"}))
            if _wait(lambda: (query(session, "gimbal/cs/status") or {}).get("state")
                     == "holding", 5, 0.2):
                break
        res["enable_again"] = attempts
        time.sleep(0.5)  # held a while before it moves again

        # ---- SIGTERM mid-motion
        res["goal2"] = query(session, "gimbal/cs/command",
                             {"target": [1.0, -1.0, 0.3], "arrive": 1.0})
        time.sleep(0.4)
        res["moving"] = (query(session, "gimbal/cs/status") or {}).get("state")
        sub.undeclare()
        session.close()
        session = None
        t0 = time.monotonic()
        svc.p.send_signal(signal.SIGTERM)
        try:
            code: int | None = svc.p.wait(10)
        except subprocess.TimeoutExpired:
            code = None
        res["sigterm"] = {"code": code, "seconds": time.monotonic() - t0}
        # the brake: the true position of link 2, then again after 1 s of SYNCs (physics)
        bus = open_bus(BusConfig(interface="udp_multicast"))
        try:
            q_a = _true_q2(bus)
            t_end = time.monotonic() + 1.0
            sync = can.Message(arbitration_id=0x080, data=b"", is_extended_id=False)
            n = 0
            while time.monotonic() < t_end:
                bus.send(sync)
                n += 1
                time.sleep(0.001)
            q_b = _true_q2(bus)
        finally:
            bus.shutdown()
        res["brake"] = {"q_a": q_a, "q_b": q_b, "syncs": n}
        time.sleep(0.2)
        res["service_output"] = list(svc.lines)[-80:]
    finally:
        if session is not None:
            session.close()
        for p in procs:
            p.stop()
        out.write_text(json.dumps(res, indent=1, default=str))


@needs_unshare
@needs_msgpack
def test_controlled_stops_end_to_end_in_a_private_namespace(tmp_path: Path) -> None:
    from gimbal_rt.log.reader import read_log

    out = tmp_path / "result.json"
    res, why = driver_result(__file__, out, timeout=240, keep=8000)
    assert res["emulator_up"] and res["ready"], why
    # a second master: refused before it sent anything, naming what it heard; the first holds
    two = res["second"]
    assert two["code"] == 2, why
    said = [s for s in two["stderr"].splitlines() if "another master on the bus" in s]
    assert len(said) == 1 and "SYNC seen (0x080, " in said[0], why
    assert "Traceback" not in two["stderr"], why
    assert two["status"]["state"] == "holding", why
    assert not [e for e in two["events_after"] if e["kind"] in ("drive_fault", "quick_stop",
                                                                "state")], why
    # an exception in the cycle: an event with its traceback, a controlled stop, fault; the
    # service answers and comes back on fault_reset, whose reply is the state after
    err = res["error"]
    ce = [e for e in err["events"] if e["kind"] == "cycle_error"]
    assert len(ce) == 1 and "test hook" in ce[0]["error"], why
    assert "Traceback" in ce[0]["traceback"] and "on_cycle" in ce[0]["traceback"], why
    walk = [(e["from"], e["to"]) for e in err["events"] if e["kind"] == "state"]
    assert ("moving", "stopping") in walk and walk[-1] == ("quick-stopped", "fault"), why
    assert err["status"]["ok"] is True and err["status"]["state"] == "fault", why
    assert res["fault_reset"] == {"ok": True, "command": "fault_reset", "state": "holding"}, why
    # enable with the drives dead: exit 1, the reason on stderr
    dead = res["enable_dead"]
    assert dead["code"] == 1 and "enable failed" in dead["stderr"], why
    assert any(a and a.get("ok") for a in res["enable_again"]), why
    # SIGTERM mid-motion: exit 0 within 3 s
    assert res["goal2"]["ok"] is True and res["moving"] == "moving", why
    assert res["sigterm"]["code"] == 0 and res["sigterm"]["seconds"] < 3.0, why
    # the brake: link 2 held within 1 mrad over the second after the shut-down
    br = res["brake"]
    assert br["q_a"] is not None and br["q_b"] is not None and br["syncs"] > 300, why
    assert abs(br["q_b"] - br["q_a"]) < 1e-3, why
    # the log: the stop's reference within the planner's acceleration limits, at rest at the
    # end; the first torque after each fault -> holding the gravity torque of the pose
    (path,) = sorted(Path(res["logs_dir"]).glob("*.mcap"))
    lg = read_log(path, frames=False)
    ks = [int(e["cycle"]) for e in lg.events
          if e["kind"] == "state" and (e.get("data") or {}).get("to") == "stopping"]
    assert len(ks) == 2, why
    k0 = int(lg.field("cycle")[0])
    q_ref = lg.field("q_ref")
    i = ks[-1] - k0
    acc = np.abs(np.diff(q_ref[i - 1:], 2, axis=0)) / lg.dt ** 2
    assert np.all(acc.max(axis=0) <= np.asarray(DEFAULT_MAX_ACCELERATION) * 1.01), \
        (acc.max(axis=0), why)
    assert np.abs(lg.field("qd_meas")[-1]).max() < 0.1, why  # at rest: a few counts' noise
    codes = lg.field("state")
    arms = [j for j in range(1, lg.n) if codes[j] == State.HOLDING.code
            and codes[j - 1] == State.FAULT.code]
    assert len(arms) == 2, why
    for j in arms:
        g = np.asarray(gravity_torque(lg.field("q_meas")[j]))
        tau = lg.field("tau")[j]
        assert abs(tau[1] - g[1]) <= 0.1 * abs(g[1]), (j, tau, g)
        # the pose of the arming cycle over its first 20 cycles; the hold through the brakes'
        # release, 500 cycles, is the lockstep test's (above): here a loaded VM stalls the
        # loop for ms on end, and a torque held over a stall moves a link by a mrad or two
        held = np.abs(lg.field("q_meas")[j:j + 20] - lg.field("q_meas")[j])
        assert np.all(codes[j:j + 20] == State.HOLDING.code), j
        assert held.max() < 1e-3, (j, held.max(axis=0))


if __name__ == "__main__":
    driver(Path(sys.argv[1]))
