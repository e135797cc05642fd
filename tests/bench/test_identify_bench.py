"""``gimbal-rt identify`` at its defaults, issue [I] #22: the excitation <= 120 s of gimbal time
(from what identify reports: the plan's description it prints into the parameter file, and
the cycles it recorded), and the fit (filtering, weighted least squares, breakaway estimate,
the physical parameter set) <= 10 s of CPU on the 2-core build machine, timed in the process's
CPU time around the fit only, median of 3 runs, load-scaled as tests/bench/budget.py says.
The excitation runs on the busless model (the same plan and recording as on the drives)."""

from __future__ import annotations

import re
import time
from collections.abc import Sequence

from budget import Load, check, median

from gimbal_rt.identify import excitation as ex
from gimbal_rt.identify import fit as ft
from gimbal_rt.model import default_params
from gimbal_rt.sim.runner import sim_hardware
from gimbal_rt.sim.scenario import scenario_from_dict

EXCITATION_S = 120.0
FIT_S = 10.0


def test_identify_default_excitation_and_fit_cpu() -> None:
    model = default_params()
    cfg, limits = ex.ExcitationConfig(), ex.Limits()
    plans: list[ex.Plan] = []

    def plan_for(q0: Sequence[float]) -> ex.Plan:
        plans.append(ex.build_plan(q0, cfg, limits, model))
        return plans[-1]

    hw = sim_hardware(scenario_from_dict({"duration": 1.0}, "identify"), bus="none")
    try:
        rec = ex.run_excitation(hw, plan_for, limits, model)
    finally:
        hw.close()
    said = plans[-1].describe()  # what identify prints into the file's header
    m = re.match(r"([0-9.]+) s of gimbal time", said)
    assert m is not None, said
    recorded = rec.cycles * rec.dt
    print(f"\nidentify excitation: {said}; recorded {rec.cycles} cycles")
    check("identify_excitation", "planned", float(m.group(1)), EXCITATION_S, unit="s gimbal")
    check("identify_excitation", "recorded (hold included)", recorded, EXCITATION_S,
          unit="s gimbal")

    ft.physical_params(ft.fit(ft.samples(rec), model, rec=rec), model)  # warm-up: caches
    load = Load()
    cpu_s = []
    for _ in range(3):
        load.sample()
        c0 = time.process_time()
        result = ft.fit(ft.samples(rec), model, rec=rec)
        ft.physical_params(result, model)
        cpu_s.append(time.process_time() - c0)
    load.sample()
    print(f"fit rows {result.rows}, CPU per run {', '.join(f'{c:.2f}' for c in cpu_s)} s")
    check("identify_fit", "median", median(cpu_s), FIT_S, load, unit="s CPU")
