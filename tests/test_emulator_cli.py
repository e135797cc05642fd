"""The ``drive-emulator`` process: start-up report, argument errors, and two processes on
udp_multicast inside a private network namespace (``unshare -rn``: loopback only)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from protocol.bus import in_private_netns

from helpers.netns import LO_MULTICAST, needs_msgpack, needs_unshare, run_in_netns

ROOT = Path(__file__).resolve().parent.parent
CLI = [sys.executable, "-m", "drive_emulator.cli"]


def _run(args: list[str], timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run(CLI + args, capture_output=True, text=True, timeout=timeout, cwd=ROOT)


def test_runs_and_prints_the_bus_load() -> None:
    r = _run(["-i", "virtual", "-c", "cli-test", "--duration", "0.3"])
    assert r.returncode == 0, r.stderr
    assert "nodes 1 2 3 on virtual 'cli-test'" in r.stdout
    assert "62.5 % nominal,  75.5 % worst case" in r.stdout  # SYNC with its counter byte
    assert "0 internal errors" in r.stdout


def test_serves_with_its_start_up_objects_out_of_the_collectors_reach() -> None:
    """The objects of the start-up are frozen before the drives serve (a full collection of
    them took 15-57 ms, SYNCs unanswered meanwhile); what is frozen is CPython's own count."""
    code = ("import gc, sys\nfrom drive_emulator.cli import main\n"
            "rc = main(['-i', 'virtual', '-c', 'gc-test', '--duration', '0.2'])\n"
            "print('frozen', gc.get_freeze_count())\nsys.exit(rc)\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=60, cwd=ROOT)
    assert r.returncode == 0, r.stderr
    frozen = int(r.stdout.strip().splitlines()[-1].split()[1])
    assert frozen > 10_000  # the imports alone hold tens of thousands of objects


@pytest.mark.parametrize("args, words", [
    (["--nodes", "4"], "nodes must be distinct axis numbers"),
    (["--period", "0.5"], "period must be in"),
    (["-b", "5"], "bitrate"),
    (["--scenario", "/nonexistent.toml"], "/nonexistent.toml: cannot read"),
    (["--scenario", "scenarios/table-4-2.toml", "--period", "0.002"], "--period: the scenario"),
    (["--duration", "nan"], "--duration: must be in (0, 1e+07] s"),
])
def test_bad_arguments_exit_2_naming_the_problem(args: list[str], words: str) -> None:
    r = _run(args)
    assert r.returncode == 2
    assert words in r.stderr and "drive-emulator: error:" in r.stderr
    assert len(r.stderr.splitlines()) == 1 and "Traceback" not in r.stderr


def test_scenario_errors_name_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("duration = 3.0\nseed = 1\n[[fault]]\naxis = 1\nsensor = 'position'\n"
                   "start = 1.0\nend = 2.0\ngian = 0.5\n")
    r = _run(["--scenario", str(bad)])
    assert r.returncode == 2 and f"{bad}: fault[0].gian: unknown key" in r.stderr
    assert len(r.stderr.splitlines()) == 1 and "Traceback" not in r.stderr


@pytest.mark.skipif(in_private_netns(), reason="needs the host's network namespace")
def test_udp_multicast_refused_in_the_host_namespace() -> None:
    r = _run(["-i", "udp_multicast", "--duration", "0.1"])
    assert r.returncode == 2 and "private network namespace" in r.stderr


MASTER = textwrap.dedent("""
    import json, struct, sys, time
    import can
    from protocol.bus import BusConfig, open_bus
    bus = open_bus(BusConfig("udp_multicast"))
    def send(cob, data=b""):
        bus.send(can.Message(arbitration_id=cob, data=data, is_extended_id=False))
    def recv_until(pred, timeout=5.0):
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            m = bus.recv(0.05)
            if m is not None and pred(m):
                return m
        return None
    # the emulator was started first: ask for its heartbeat state by resetting communication
    boot = None
    for _ in range(50):
        send(0x000, bytes((0x82, 0)))
        boot = recv_until(lambda m: m.arbitration_id == 0x701, 0.2)
        if boot is not None:
            break
    def sdo_write(node, index, sub, fmt, value):
        data = struct.pack(fmt, value)
        send(0x600 + node, bytes((0x23 | (4 - len(data)) << 2,)) + struct.pack("<HB", index, sub)
             + data.ljust(4, b"\\0"))
        r = recv_until(lambda m: m.arbitration_id == 0x580 + node)
        return r is not None and r.data[0] == 0x60
    ok = all(sdo_write(n, 0x6060, 0, "<b", 10) for n in (1, 2, 3))
    send(0x000, bytes((0x01, 0)))
    positions = {1: [], 2: [], 3: []}
    states = {}
    for k in range(300):
        cw = 0x06 if k < 2 else 0x07 if k < 4 else 0x0F
        for n in (1, 2, 3):
            send(0x200 + n, struct.pack("<Hh", cw, 80 if k >= 6 else 0))
        send(0x080)
        end = time.monotonic() + 0.5
        got = set()
        while got != {1, 2, 3} and time.monotonic() < end:
            m = bus.recv(0.05)
            if m is None:
                continue
            if 0x181 <= m.arbitration_id <= 0x183:
                n = m.arbitration_id - 0x180
                positions[n].append(struct.unpack("<ii", m.data)[0])
                got.add(n)
            elif 0x281 <= m.arbitration_id <= 0x283:
                states[m.arbitration_id - 0x280] = struct.unpack("<Hh", m.data)[0]
    print(json.dumps({"boot": boot is not None, "sdo": ok, "states": states,
                      "tpdo1": {n: len(v) for n, v in positions.items()},
                      "moved": {n: v[-1] - v[0] for n, v in positions.items()}}))
""")


@needs_unshare
@needs_msgpack
def test_two_processes_on_udp_multicast_in_a_private_namespace(tmp_path: Path) -> None:
    master = tmp_path / "master.py"
    master.write_text(MASTER)
    script = textwrap.dedent(f"""
        set -e
        {LO_MULTICAST}
        {sys.executable} -m drive_emulator.cli -i udp_multicast --period 0.01 --duration 30 \\
            > {tmp_path}/emu.out 2>&1 &
        EMU=$!
        {sys.executable} {master} > {tmp_path}/master.out
        kill -TERM $EMU
        wait $EMU
    """)
    r = run_in_netns(script, timeout=120)
    emu_out = (tmp_path / "emu.out").read_text()
    assert r.returncode == 0, r.stderr + emu_out
    result = json.loads((tmp_path / "master.out").read_text())
    assert result["boot"] and result["sdo"]
    assert all(result["tpdo1"][n] >= 290 for n in "123"), result  # a TPDO1 per SYNC
    assert all(result["states"][n] & 0x6F == 0x27 for n in "123"), result  # OPERATION ENABLED
    assert all(abs(result["moved"][n]) > 100 for n in "123"), result
    assert "0 internal errors" in emu_out
