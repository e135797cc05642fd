"""The robustness benchmark's parts: the plants drawn from the family and one run per plant.

Owns :func:`plants` (the benchmark's plant set: the nominal model, ``n`` seeded family members
and the four corners), :func:`run_plant` (Table 4.2, busless ``--bus none``, lockstep, on one
plant with one controller: the pointing RMS / max) and :func:`run_all` (many of them over the
CPUs), for tests/bench/test_robustness_bench.py and any other benchmark on the same plants
(e.g. FTC columns). Must not assert budgets and must not write anything.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Sequence
from dataclasses import dataclass, replace
from pathlib import Path

from gimbal_rt.model.family import FAMILY
from gimbal_rt.model.params import GimbalParams, default_params
from gimbal_rt.sim.runner import run_scenario
from gimbal_rt.sim.scenario import Scenario, load_scenario
from gimbal_rt.synthesis.gains import Gains, load_gains

__all__ = ["ROOT", "SEED", "N_PLANTS", "CONTROLLERS", "Plant", "Run", "plants", "scenario_for",
           "run_plant", "run_all"]

ROOT = Path(__file__).resolve().parents[2]
SEED = 21  # issue 21; any seed gives a plant set of the same family
N_PLANTS = 50

#: Controller name -> the Table 4.2 scenario that runs it (its [controller] table says how).
CONTROLLERS: dict[str, Path] = {
    "lpv-ff": ROOT / "scenarios" / "table-4-2.toml",
    "drive-pid": ROOT / "scenarios" / "table-4-2-drive-pid.toml",
}


@dataclass(frozen=True)
class Plant:
    name: str  # "nominal", "family-007", "corner-heavy-sticky", a file's stem
    params: GimbalParams


@dataclass(frozen=True)
class Run:
    plant: str
    controller: str
    rms_deg: float  # pointing error RMS over the whole run
    max_deg: float


def plants(n: int = N_PLANTS, seed: int = SEED, corners: bool = True,
           nominal: bool = True) -> list[Plant]:
    """The nominal model (optional), plants 0..n-1 of ``seed`` and the four corners."""
    nom = default_params()
    out = [Plant("nominal", nom)] if nominal else []
    out += [Plant(f"family-{i:03d}", FAMILY.draw(seed, i, nom)) for i in range(n)]
    if corners:
        out += [Plant(f"corner-{k}", p) for k, p in FAMILY.corners(nom).items()]
    return out


def scenario_for(controller: str, plant: GimbalParams, duration: float | None = None) -> Scenario:
    """The controller's Table 4.2 scenario on ``plant``; ``duration`` (s) shortens it."""
    sc = replace(load_scenario(CONTROLLERS[controller]), plant=plant, plant_path=None)
    return replace(sc, duration=duration) if duration is not None else sc


def run_plant(plant: Plant, controller: str, duration: float | None = None,
              gains: Gains | str | Path | None = None) -> Run:
    """Table 4.2 busless and lockstep on ``plant``; ``gains``: other gains (a Gains or a file)
    than the scenario's."""
    sc = scenario_for(controller, plant.params, duration)
    g = load_gains(gains, default_params()) if isinstance(gains, str | Path) else gains
    res = run_scenario(sc, bus="none", record=False, gains=g)
    pe = res.summary["pointing_error_deg"]
    return Run(plant.name, controller, float(pe["rms"]), float(pe["max"]))


def _job(args: tuple[Plant, str, float | None, str | None]) -> Run:
    return run_plant(*args)


def run_all(plant_set: Sequence[Plant], controllers: Sequence[str],
            duration: float | None = None, gains: str | Path | None = None,
            processes: int | None = None) -> list[Run]:
    """Every (plant, controller) pair, over ``processes`` worker processes (default: the CPUs
    this process may use); in the order plants x controllers."""
    jobs = [(p, c, duration, str(gains) if gains is not None else None)
            for p in plant_set for c in controllers]
    n = processes or len(os.sched_getaffinity(0))
    if n <= 1:
        return [_job(j) for j in jobs]
    with multiprocessing.get_context("spawn").Pool(n) as pool:
        return list(pool.imap(_job, jobs, chunksize=1))
