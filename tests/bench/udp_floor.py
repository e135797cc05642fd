"""The floor of the two-process udp_multicast transport: a SYNC-like ping answered by three
frames, python-can only (no project code), at the service's priority and period.

Run as ``python udp_floor.py CYCLES PRIORITY CHANNEL [CPU]`` inside the benchmark's private
network namespace (rt.in_netns); prints one JSON object: round-trip figures (us), the pinger's
process CPU per cycle (os.times: what python-can's send and receive cost, beside the service's)
and how many round trips took longer than the half period the service's cycle gives its TPDO1s
(``tpdo_timeout``), beyond which a cycle can overrun whatever the code does. Both processes run
SCHED_FIFO (the answerer one below) and hold the PM QoS CPU latency at 0 as cyclictest and the
service do.
Owns nothing else; used by rt_service.py beside cyclictest.
"""

from __future__ import annotations

import json
import os
import struct
import subprocess
import sys
import time

import can

#: A round trip longer than this (us) leaves the cycle less than half its period.
SLOW_US = 500
_PING, _ANSWERS = 0x080, (0x181, 0x182, 0x183)


def _realtime(priority: int) -> int:
    os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    fd = os.open("/dev/cpu_dma_latency", os.O_WRONLY)
    os.write(fd, struct.pack("=i", 0))
    return fd  # held open: the request lasts as long as the file


def answer(channel: str, priority: int, seconds: float) -> None:
    """Answer every ping with three 8-byte frames until ``seconds`` have passed."""
    _realtime(priority)
    bus = can.Bus(interface="udp_multicast", channel=channel)
    frames = [can.Message(arbitration_id=a, data=bytes(8), is_extended_id=False)
              for a in _ANSWERS]
    end = time.monotonic() + seconds
    try:
        while time.monotonic() < end:
            msg = bus.recv(0.1)
            if msg is not None and msg.arbitration_id == _PING:
                for f in frames:
                    bus.send(f)
    finally:
        bus.shutdown()


def ping(channel: str, priority: int, cycles: int, period_s: float = 1e-3) -> dict[str, object]:
    _realtime(priority)
    bus = can.Bus(interface="udp_multicast", channel=channel)
    sync = can.Message(arbitration_id=_PING, data=b"", is_extended_id=False)
    rtt: list[float] = []
    lost = 0
    try:
        time.sleep(0.5)  # the answerer joins the group
        t_next = time.monotonic_ns()
        cpu0 = os.times()
        for _ in range(cycles):
            t_next += round(period_s * 1e9)
            while bus.recv(0.0) is not None:  # echoes and late answers of the last ping
                pass
            t0 = time.monotonic_ns()
            bus.send(sync)
            got = 0
            while got < 3:
                msg = bus.recv(0.01)
                if msg is None:
                    lost += 1
                    break
                if msg.arbitration_id in _ANSWERS:
                    got += 1
            rtt.append((time.monotonic_ns() - t0) / 1e3)
            left = (t_next - time.monotonic_ns()) / 1e9
            if left > 0:
                time.sleep(left)
            else:
                t_next = time.monotonic_ns()  # late: skip, as cyclictest does
        cpu1 = os.times()
    finally:
        bus.shutdown()
    cpu_s = (cpu1.user + cpu1.system) - (cpu0.user + cpu0.system)
    rtt.sort()
    n = len(rtt)
    return {"cycles": n, "p50_us": rtt[n // 2], "p99_us": rtt[min(n - 1, int(n * 0.99))],
            "max_us": rtt[-1], "slow": sum(1 for x in rtt if x > SLOW_US), "lost": lost,
            "slow_us": SLOW_US, "cpu_per_cycle_us": cpu_s / max(1, cycles) * 1e6}


def main(cycles: int, priority: int, channel: str, cpu: int | None = None
         ) -> dict[str, object]:
    """``cpu``: the pinger's CPU (the service's cycle's); the answerer (the drives) stays on
    the CPUs this process was started on."""
    seconds = cycles * 1e-3 * 1.5 + 5.0
    child = subprocess.Popen([sys.executable, __file__, "--answer", channel,
                              str(max(1, priority - 1)), str(seconds)])
    if cpu is not None:
        os.sched_setaffinity(0, {cpu})
    try:
        return ping(channel, priority, cycles)
    finally:
        child.terminate()
        child.wait(10)


if __name__ == "__main__":
    if sys.argv[1] == "--answer":
        answer(sys.argv[2], int(sys.argv[3]), float(sys.argv[4]))
    else:
        print(json.dumps(main(int(sys.argv[1]), int(sys.argv[2]), sys.argv[3],
                              int(sys.argv[4]) if len(sys.argv) > 4 else None)))
