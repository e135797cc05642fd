"""Speed of the control cascade (issue [C]), run by ``make bench`` only.

Budgets (issue [C]), timed as tests/bench/budget.py says (median, load-scaled):

- controller step, 3 axes with FTC: median <= 30 us, p99 <= 60 us (only the step is timed:
  inputs pre-built, one call between two clock reads, the empty clock pair subtracted);
- busless runner (plant + sensors + controller + FTC + record): >= 20 x real time, in the
  thread's CPU time (median of 3 runs; the one-time set-up is not timed);
- no memory growth over 10^6 controller steps (< 4 kB traced, < 2 MB RSS), nor over a long
  record-less run (a 100 s run grows < 2 MB more than a 5 s one).
"""

from __future__ import annotations

import resource
import time
import tracemalloc

import numpy as np
from budget import Load, check, median, percentile, time_calls

from gimbal_rt.control.controller import ControllerConfig, GimbalController
from gimbal_rt.model import default_params
from gimbal_rt.sim.runner import SimRunner
from gimbal_rt.sim.scenario import scenario_from_dict
from gimbal_rt.synthesis.gains import default_gains

Vec3 = tuple[float, float, float]


def _controller() -> GimbalController:
    c = GimbalController(default_gains(default_params()), ControllerConfig(mode="lpv-ftc"),
                         params=default_params())
    c.reset((0.1, 0.2, 0.3))
    return c


def _inputs(n: int) -> list[tuple[Vec3, Vec3, Vec3]]:
    """n cycles of (q_meas, qd_meas, q_ref): a smooth motion on all three axes."""
    t = np.arange(n) * 1e-3
    w = np.array([1.1, 1.3, 1.7])
    q = 0.5 * np.sin(np.outer(t, w))
    qd = 0.5 * np.cos(np.outer(t, w)) * w
    out: list[tuple[Vec3, Vec3, Vec3]] = []
    for a, b in zip(q.tolist(), qd.tolist(), strict=True):
        out.append(((a[0], a[1], a[2]), (b[0], b[1], b[2]), (0.4, 0.4, 0.4)))
    return out


def test_bench_controller_step_ftc() -> None:
    c = _controller()
    load = Load()
    us = time_calls(c.step, _inputs(2000) * 10, load)
    check("controller_step_ftc", "median", median(us), 30.0, load)
    check("controller_step_ftc", "p99", percentile(us, 99), 60.0, load)


def test_bench_busless_runner_realtime_factor() -> None:
    sc = scenario_from_dict({
        "duration": 20.0, "seed": 1, "controller": {"mode": "lpv-ftc"},
        "sine": [{"axis": 1, "amplitude": 0.5, "period": 8.0},
                 {"axis": 2, "amplitude": 0.5, "period": 6.0}],
        "fault": [{"axis": 1, "sensor": "position", "start": 5.0, "end": 12.0, "gain": 0.7},
                  {"axis": 2, "sensor": "velocity", "start": 8.0, "offset": 0.2}]})
    load = Load()
    factors = []
    for _ in range(3):
        runner = SimRunner(sc)  # the set-up (gains file, observer discretisation): not timed
        load.sample()
        t0 = time.thread_time_ns()
        runner.run()
        factors.append(20.0 / ((time.thread_time_ns() - t0) * 1e-9))
    load.sample()
    check("busless_runner_ftc", "median", median(factors), 20.0, load, unit="x real time",
          higher_is_better=True)


def test_bench_no_memory_growth_over_a_million_steps() -> None:
    c = _controller()
    inputs = _inputs(10000)

    def steps(n: int) -> None:
        for _ in range(n // len(inputs)):
            for q, qd, r in inputs:
                c.step(q, qd, r)

    steps(20000)  # warm: every cache and lazily built table exists
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    tracemalloc.start()
    try:
        steps(20000)
        base, _ = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        steps(10**6 - 40000)
        tracemalloc.start()
        steps(20000)
        now, _ = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    check("controller_1e6_steps_traced_growth", "total", now - base, 4096, unit="B")
    check("controller_1e6_steps_rss_growth", "total", rss1 - rss0, 2048, unit="kB")


def _rss_kb() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() // 1024


def test_bench_runner_without_record_has_constant_memory() -> None:
    """A record-less run keeps running sums only: a 100 s run needs no more memory than a 5 s
    one (a full record of 100 s would be 30 MB)."""
    def run(duration: float) -> int:
        sc = scenario_from_dict({"duration": duration, "controller": {"mode": "lpv-ftc"},
                                 "sine": [{"axis": 2, "amplitude": 0.4, "period": 5.0}]})
        before = _rss_kb()
        SimRunner(sc, record=False).run()
        return _rss_kb() - before

    run(5.0)  # warm up imports and caches
    short = run(5.0)
    long = run(100.0)
    print(f"\nrecord-less runner RSS growth: 5 s run {short} kB, 100 s run {long} kB")
    check("runner_100s_without_record_extra_rss", "total", long - short, 2048, unit="kB")
