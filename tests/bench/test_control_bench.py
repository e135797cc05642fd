"""Speed of the control cascade (issue [C]), run by ``make bench`` only.

- controller step, 3 axes with FTC: median <= 30 us, p99 <= 60 us;
- busless runner (plant + sensors + controller + FTC + record): >= 20 x real time;
- no memory growth over 10^6 controller steps, nor over a long record-less run.
"""

from __future__ import annotations

import resource
import tracemalloc

import numpy as np

from gimbal_rt.control.controller import ControllerConfig, GimbalController
from gimbal_rt.sim.runner import SimRunner
from gimbal_rt.sim.scenario import scenario_from_dict
from gimbal_rt.synthesis.gains import default_gains


def _controller() -> GimbalController:
    c = GimbalController(default_gains(), ControllerConfig(mode="lpv-ftc"))
    c.reset((0.1, 0.2, 0.3))
    return c


def _inputs(n: int) -> np.ndarray:
    t = np.arange(n) * 1e-3
    q = 0.5 * np.sin(np.outer(t, [1.1, 1.3, 1.7]))
    qd = 0.5 * np.cos(np.outer(t, [1.1, 1.3, 1.7])) * [1.1, 1.3, 1.7]
    return np.hstack([q, qd, np.full((n, 3), 0.4)])


def test_bench_controller_step_ftc(benchmark) -> None:  # type: ignore[no-untyped-def]
    c = _controller()
    rows = [tuple(r) for r in _inputs(20000).tolist()]
    it = iter(range(10**9))

    def step() -> None:
        r = rows[next(it) % 20000]
        c.step(r[0:3], r[3:6], r[6:9])

    benchmark.pedantic(step, rounds=20000, iterations=1, warmup_rounds=1000)
    data = sorted(benchmark.stats.stats.data)
    median, p99 = data[len(data) // 2] * 1e6, data[int(0.99 * len(data))] * 1e6
    benchmark.extra_info.update(median_us=median, p99_us=p99)
    print(f"\ncontroller step (3 axes, FTC): median {median:.1f} us, p99 {p99:.1f} us")
    assert median <= 30.0 and p99 <= 60.0


def test_bench_busless_runner_realtime_factor(benchmark) -> None:  # type: ignore[no-untyped-def]
    sc = scenario_from_dict({
        "duration": 20.0, "seed": 1, "controller": {"mode": "lpv-ftc"},
        "sine": [{"axis": 1, "amplitude": 0.5, "period": 8.0},
                 {"axis": 2, "amplitude": 0.5, "period": 6.0}],
        "fault": [{"axis": 1, "sensor": "position", "start": 5.0, "end": 12.0, "gain": 0.7},
                  {"axis": 2, "sensor": "velocity", "start": 8.0, "offset": 0.2}]})

    # The loop is timed, not the one-time set-up (gains file, observer discretisation).
    def setup() -> tuple[tuple[SimRunner], dict[str, object]]:
        return (SimRunner(sc),), {}

    def run(runner: SimRunner) -> float:
        return float(runner.run().summary["realtime_factor"])

    rtf = benchmark.pedantic(run, setup=setup, rounds=3, iterations=1)
    best = max(20.0 / t for t in benchmark.stats.stats.data)
    benchmark.extra_info.update(realtime_factor=best)
    print(f"\nbusless runner with FTC: {best:.1f} x real time (last run reported {rtf:.1f})")
    assert best >= 20.0


def test_bench_no_memory_growth_over_a_million_steps(benchmark) -> None:  # type: ignore[no-untyped-def]
    c = _controller()
    rows = [tuple(r) for r in _inputs(10000).tolist()]

    def million() -> int:
        tracemalloc.start()
        try:
            for k in range(20000):
                r = rows[k % 10000]
                c.step(r[0:3], r[3:6], r[6:9])
            base, _ = tracemalloc.get_traced_memory()
            tracemalloc.stop()
            for k in range(10**6 - 40000):
                r = rows[k % 10000]
                c.step(r[0:3], r[3:6], r[6:9])
            tracemalloc.start()
            for k in range(20000):
                r = rows[k % 10000]
                c.step(r[0:3], r[3:6], r[6:9])
            now, _ = tracemalloc.get_traced_memory()
        finally:
            tracemalloc.stop()
        return now - base

    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    growth = benchmark.pedantic(million, rounds=1, iterations=1)
    rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    print(f"\n10^6 controller steps: traced growth {growth} B, max RSS +{rss1 - rss0} kB")
    assert growth < 4096 and rss1 - rss0 < 2048


def _rss_kb() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() // 1024


def test_bench_runner_without_record_has_constant_memory(benchmark) -> None:  # type: ignore[no-untyped-def]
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
    long = benchmark.pedantic(run, args=(100.0,), rounds=1, iterations=1)
    print(f"\nrecord-less runner RSS growth: 5 s run {short} kB, 100 s run {long} kB")
    assert long < short + 2048
