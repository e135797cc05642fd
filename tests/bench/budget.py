"""How the benchmarks in tests/bench are timed, checked against their budgets and printed.

Owns the timing method and the load reference; knows nothing of the code under test. Every
benchmark asserts the budget its issue set and prints one line per figure, e.g.
``BENCH controller_step_ftc: median 13.8 us (budget 30 us)``.

The machine is shared (2 cores, several users at once), so:

- the timed region holds the thing itself: inputs are built before timing, each call sits
  between two ``perf_counter_ns`` reads, and the cost of two back-to-back reads (measured in the
  same run) is subtracted; no iterator, modulo or slicing of the benchmark inside;
- the figure is the median over all samples (a sample preempted by another user is an outlier,
  not the median); long runs are timed in the CPU time of the thread or process, which the time
  spent preempted does not count;
- the budget is scaled by the machine's slowdown measured in the same run: a plain-Python
  reference loop, whose cost on the idle build machine is ``REFERENCE_US``, is timed interleaved
  with the subject (a few calls before every round), and ``load = max(1, reference median /
  REFERENCE_US)``. A regression of the code slows the subject and not the reference, so it still
  fails; a loaded machine slows both. The load is printed beside each figure.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

__all__ = ["REFERENCE_US", "Load", "check", "clock_overhead_ns", "median", "percentile",
           "reference_work", "time_calls"]

#: Cost of one ``reference_work()`` call on the unloaded 2-core build machine, us: the 5th
#: percentile of 960 calls spread over 3 s (minimum 8.26 us, median 12.8 us at load average 2),
#: measured 2026-12-15. A slower machine reads as a loaded one; a faster one gets load 1.
REFERENCE_US = 8.5


def reference_work() -> float:
    """Scalar float arithmetic in a Python loop: the kind of work the 1 kHz path does (the
    controller, the model and the planner are scalar Python), of a cost that does not change
    with the project's code."""
    x, y = 0.5, 0.25
    for _ in range(200):
        x = x * 0.999 + y * 0.001
        y = (y + x) * 0.5
    return x + y


@dataclass
class Load:
    """The machine's slowdown in this run, from reference calls interleaved with the subject."""

    samples_ns: list[int] = field(default_factory=list)

    def sample(self, n: int = 16) -> None:
        pc = time.perf_counter_ns
        work = reference_work
        for _ in range(n):
            t0 = pc()
            work()
            self.samples_ns.append(pc() - t0)

    @property
    def reference_us(self) -> float:
        if not self.samples_ns:
            self.sample()
        return statistics.median(self.samples_ns) / 1e3

    @property
    def factor(self) -> float:
        return max(1.0, self.reference_us / REFERENCE_US)


def clock_overhead_ns(n: int = 5000) -> float:
    """Median of two back-to-back ``perf_counter_ns`` reads: what a timed call costs empty."""
    pc = time.perf_counter_ns
    d = []
    for _ in range(n):
        t0 = pc()
        d.append(pc() - t0)
    return float(statistics.median(d))


def time_calls(fn: Callable[..., object], args: Sequence[tuple[object, ...]], load: Load,
               chunks: int = 10, warmup: int = 200) -> list[float]:
    """Per-call times (us) of ``fn(*a)`` for the ``args`` after the first ``warmup`` (called
    untimed), in ``chunks`` runs each preceded by a load sample. Only the call sits between the
    clock reads; the empty clock pair is subtracted. ``args`` is consumed in order, once (a
    stateful subject gets its cycles in order; repeat the list for a stateless one)."""
    pc = time.perf_counter_ns
    for a in args[:warmup]:
        fn(*a)
    timed = args[warmup:]
    if not timed:
        raise ValueError("time_calls: no arguments left after the warm-up")
    step = -(-len(timed) // chunks)
    raw: list[int] = []
    for c in range(0, len(timed), step):
        load.sample()
        for a in timed[c:c + step]:
            t0 = pc()
            fn(*a)
            t1 = pc()
            raw.append(t1 - t0)
    load.sample()
    empty = clock_overhead_ns()
    return [(x - empty) / 1e3 for x in raw]


def percentile(samples: Iterable[float], p: float) -> float:
    """The p-th percentile (0..100) by the nearest-rank rule."""
    s = sorted(samples)
    if not s:
        raise ValueError("no samples")
    i = min(len(s) - 1, max(0, int(-(-p * len(s) // 100)) - 1))
    return s[i]


def check(name: str, stat: str, value: float, budget: float, load: Load | float = 1.0,
          unit: str = "us", higher_is_better: bool = False, note: str = "") -> None:
    """Print ``BENCH name: stat value unit (budget ...)`` and assert value within budget x load
    (for a figure where higher is better, value x load >= budget); ``note``: how the budget
    was come by, when it is measured in the same run."""
    f = load.factor if isinstance(load, Load) else max(1.0, float(load))
    sign = ">= " if higher_is_better else ""
    scaled = f"; load x{f:.2f} -> {sign}{budget / f if higher_is_better else budget * f:.4g}"
    print(f"\nBENCH {name}: {stat} {value:.4g} {unit} (budget {sign}{budget:.4g} {unit}"
          f"{scaled if f > 1.0 else ''}{'; ' + note if note else ''})", flush=True)
    if higher_is_better:
        assert value * f >= budget, (f"{name}: {stat} {value:.4g} {unit} below the budget "
                                     f"{budget:.4g} (load x{f:.2f})")
    else:
        assert value <= budget * f, (f"{name}: {stat} {value:.4g} {unit} over the budget "
                                     f"{budget:.4g} (load x{f:.2f})")


def median(samples: Sequence[float]) -> float:
    return float(statistics.median(samples))
