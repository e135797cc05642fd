"""Thesis Table 4.2 on the three fixed plants of the family (tests/data/plant-*.toml) with the
identified model and the gains re-designed on it (issue 22): the controller of
scenarios/table-4-2.toml (LPV + feed-forward) on ``--params tests/data/identified-<plant>.toml
--gains tests/data/identified-<plant>-gains.toml`` (made by ``gimbal-rt commission``:
tests/data/identified-make.sh; tests/test_identify_fit.py checks that a fresh identification
still agrees with them), against the drives' own CSP cascade (scenarios/table-4-2-drive-pid.toml)
on the same plant, run here. Busless, lockstep, shortened to the first 12 s (the first move,
arriving at 10 s, and 2 s at rest) as tests/test_robust_control.py does, to keep the suite
short; the whole 50 s over the family is tests/bench/test_commission_bench.py.

Budgets (the issue's): pointing RMS <= 0.03 deg and <= 0.35 x drive-pid's.
"""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest

from gimbal_rt.model.params import load_params
from gimbal_rt.sim.runner import run_scenario
from gimbal_rt.sim.scenario import load_scenario, with_plant
from gimbal_rt.synthesis.gains import load_gains

ROOT = Path(__file__).resolve().parent.parent
DATA = ROOT / "tests" / "data"
DURATION = 12.0
RMS_BUDGET = 0.03  # deg
PID_RATIO = 0.35


def _rms(scenario: str, plant: str, **kwargs: Any) -> float:
    sc = with_plant(load_scenario(ROOT / "scenarios" / scenario), DATA / f"plant-{plant}.toml")
    res = run_scenario(replace(sc, duration=DURATION), bus="none", record=False, **kwargs)
    return float(res.summary["pointing_error_deg"]["rms"])


@pytest.mark.slow
@pytest.mark.parametrize("plant", ["heavy", "light", "sticky"])
def test_table_4_2_on_the_identified_model_and_its_gains(plant: str) -> None:
    params = load_params(DATA / f"identified-{plant}.toml")
    gains = load_gains(DATA / f"identified-{plant}-gains.toml", params)  # made for that model
    ident = _rms("table-4-2.toml", plant, params=params, gains=gains)
    pid = _rms("table-4-2-drive-pid.toml", plant)
    print(f"\nTable 4.2 (first {DURATION:g} s) on plant-{plant}: identified model + re-designed "
          f"gains {ident:.5f} deg rms, drive-pid {pid:.5f} deg rms, ratio {ident / pid:.3f}")
    assert ident <= RMS_BUDGET, ident
    assert ident <= PID_RATIO * pid, (ident, pid)
