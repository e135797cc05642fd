"""Benchmark: every LMI design and its verification together (``gimbal-rt synth`` without I/O).

Target from the issue: under 3 s median on the 2-core build machine. Not asserted (timing is
never asserted); run with ``make bench``.
"""

from __future__ import annotations

from typing import Any

from gimbal_rt.model import control_model
from gimbal_rt.synthesis.design import synthesize


def test_synthesis_all_designs(benchmark: Any) -> None:
    control_model()  # the model is built once per parameter set and cached; not timed here
    gains = benchmark.pedantic(synthesize, rounds=5, iterations=1, warmup_rounds=1)
    assert len(gains.regions) > 20
