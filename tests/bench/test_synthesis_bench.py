"""Every LMI design and its verification together (``gimbal-rt synth`` without I/O), issue [S]:
median <= 3 s on the 2-core build machine. Timed in the CPU time of the process (the solver's
threads included; time preempted by other users excluded), median of 3 runs after one warm-up,
load-scaled as tests/bench/budget.py says."""

from __future__ import annotations

import time

from budget import Load, check, median

from gimbal_rt.model import control_model
from gimbal_rt.synthesis.design import synthesize

SYNTH_S = 3.0


def test_synthesis_all_designs() -> None:
    control_model()  # the model is built once per parameter set and cached; not timed here
    gains = synthesize()  # warm-up: solver imports and caches
    assert len(gains.regions) > 20
    load = Load()
    cpu_s, wall_s = [], []
    for _ in range(3):
        load.sample()
        c0, w0 = time.process_time(), time.perf_counter()
        synthesize()
        cpu_s.append(time.process_time() - c0)
        wall_s.append(time.perf_counter() - w0)
    load.sample()
    print(f"\nsynthesis wall time: median {median(wall_s):.2f} s")
    check("synthesis_all_designs", "median", median(cpu_s), SYNTH_S, load, unit="s CPU")
