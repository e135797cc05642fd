"""Probe of the real-time harness (issue [R]): a plain 1 kHz loop on the project's
RealtimeClock against cyclictest measured right before, same priority, same number of cycles.

Budget (the clock's share of the service's, issue [R]): wake-up lateness p99 <= 1.5 x
cyclictest's p99. The two are printed side by side with the wake-ups later than 500 us.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

from budget import check
from rt import latency_from_bins, run_cyclictest

CYCLES = 10_000  # 10 s at 1 kHz
PRIORITY = 80
PROBE = Path(__file__).resolve().with_name("rt_probe.py")


def test_bench_realtime_clock_vs_cyclictest() -> None:
    ref = run_cyclictest(CYCLES, PRIORITY)
    r = subprocess.run([sys.executable, str(PROBE), str(CYCLES), str(PRIORITY)],
                       capture_output=True, text=True, timeout=60 + CYCLES * 2e-3)
    assert r.returncode == 0, r.stderr[-500:]
    out = json.loads(r.stdout)
    assert not out["warnings"], out["warnings"]  # root: FIFO and mlockall must be had
    loop = latency_from_bins("clock probe", out["bins"], out["max_us"], out["overflow"])
    print(f"\n{ref.line()}\n{loop.line()}  CPU {out['cpu_per_cycle_us']:.0f} us/cycle "
          f"(spin {out['spin_us']:.0f} us)")
    check("realtime_clock_lateness_vs_cyclictest", "p99", loop.p99_us, 1.5 * ref.p99_us,
          note=f"1.5 x cyclictest p99 {ref.p99_us:.0f} us")
