"""A plain 1 kHz loop on the project's RealtimeClock, as a process: the probe of the harness.

Run as ``python rt_probe.py CYCLES PRIORITY [CPU]``; prints one JSON object: the wake-up
lateness histogram figures of the loop (it does nothing but wait for each deadline), its process
CPU per cycle (os.times: the clock's spin and its sleeps' system time) and what the clock could
not have (SCHED_FIFO, affinity, mlockall). Used by test_rt_bench.py; owns nothing
else.
"""

from __future__ import annotations

import json
import os
import sys

from gimbal_rt.cycle.clock import RealtimeClock
from gimbal_rt.cycle.timing import HIST_BINS_US, TimingStats


def probe(cycles: int, priority: int, cpu: int | None) -> dict[str, object]:
    warnings: list[str] = []
    clock = RealtimeClock(1e-3, priority=priority, cpu=cpu, warn=warnings.append)
    stats = TimingStats()
    clock.start()
    t0 = os.times()
    try:
        wait, record = clock.wait, stats.record
        for k in range(cycles):
            late_ns = round(wait(k) * 1e9)
            record(late_ns, 0, 0, late_ns > clock.period_ns)
    finally:
        t1 = os.times()
        clock.stop()
    cpu_s = (t1.user + t1.system) - (t0.user + t0.system)
    bins = stats.lateness.bins
    return {"cycles": stats.cycles, "bins": bins[:HIST_BINS_US], "overflow": bins[HIST_BINS_US],
            "max_us": stats.lateness.max_ns / 1e3, "snapshot": stats.snapshot(),
            "warnings": warnings, "cpu_per_cycle_us": cpu_s / max(1, cycles) * 1e6,
            "spin_us": clock.spin_ns / 1e3}


if __name__ == "__main__":
    n, prio = int(sys.argv[1]), int(sys.argv[2])
    cpu = int(sys.argv[3]) if len(sys.argv) > 3 else None
    print(json.dumps(probe(n, prio, cpu)))
