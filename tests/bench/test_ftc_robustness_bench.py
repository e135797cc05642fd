"""Benchmark: the FTC on the plant family (issue 21), busless and lockstep, Table 4.2 path.

Plants: tests/bench/robust.py's set (the nominal model, ``GIMBAL_FTC_BENCH_N`` seeded family
members, default 50, and the four corners). Per plant six runs, all with the default
controller of scenarios/table-4-2.toml: healthy sensors without FTC (``table-4-2``) and with it
(``table-4-2-ftc``), the Tables 5.2-5.5 faults without FTC (``table-4-2-faults-noftc``) and
with it (``table-4-2-faults-ftc``), and both again with ``ftc.estimator = "kinematic"``
(``table-4-2-kinematic-ftc``, ``table-4-2-faults-kinematic-ftc``). Prints median / p95 / max
of each column and of the ratios.

"Declared": an estimator episode opened (``FaultRls.episodes``, the FTC's own "a residual says
this sensor changed", which is what lets an estimate move) or any estimate off (1, 0).

Asserted on every plant: with healthy sensors nothing is declared and FTC <= 1.3 x no FTC;
with the faults, FTC <= no FTC (the run-away guard, FtcConfig.guard: an axis whose observer
carried more model error than the guard while healthy falls back to its raw sensors).
With the kinematic estimator: with the faults, pointing RMS <= ``KINEMATIC_FAULTS_RMS`` and
no FTC >= ``KINEMATIC_NOFTC_RATIO`` x FTC on every plant; with healthy sensors nothing declared
and the no-FTC run to the bit. NOT asserted: FTC <= 2 x the fault-free run (fault-free is
~0.001 deg with these gains: unreachable, docs/ftc.md), and for the thesis' estimator off the
model no FTC >= 5 x FTC; they are printed, with how many plants meet them, and the plants whose
axes fell back.

Cost: six 50 s runs per plant: the default 55 plants take well over an hour on the shared
2-CPU VM (``GIMBAL_FTC_BENCH_N=0``: the nominal model and the corners only).
"""

from __future__ import annotations

import multiprocessing
import os
from dataclasses import replace
from pathlib import Path

import numpy as np
from robust import Plant, plants

from gimbal_rt.sim.runner import SimRunner
from gimbal_rt.sim.scenario import Scenario, load_scenario

ROOT = Path(__file__).resolve().parents[2]
RUNS = ("table-4-2", "table-4-2-ftc", "table-4-2-faults-noftc", "table-4-2-faults-ftc",
        "table-4-2-kinematic-ftc", "table-4-2-faults-kinematic-ftc")
# With the faults, ftc.estimator = "kinematic" (docs/ftc.md): pointing RMS on every plant
# (deg; the target of docs/ftc.md, 1.3x the largest measured on the nominal model and the four
# corners, 0.078) and its ratio to no FTC (measured >= 220 there).
KINEMATIC_FAULTS_RMS = 0.1
KINEMATIC_NOFTC_RATIO = 5.0


def _scenario(run: str, plant: Plant) -> Scenario:
    """``run`` with the default controller: scenarios/table-4-2.toml (whatever its gains), the
    FTC switched on for the "-ftc" runs, the faults of table-4-2-faults-ftc.toml for "faults"."""
    sc = replace(load_scenario(ROOT / "scenarios" / "table-4-2.toml"), plant=plant.params,
                 plant_path=None, name=run)
    if "faults" in run:
        faults = load_scenario(ROOT / "scenarios" / "table-4-2-faults-ftc.toml").faults
        sc = replace(sc, faults=faults)
    if run.endswith("-ftc"):
        ftc = sc.controller.ftc
        if "kinematic" in run:
            ftc = replace(ftc, estimator="kinematic")
        sc = replace(sc, mode="lpv-ftc", controller=replace(sc.controller, mode="lpv-ftc",
                                                            ftc=ftc))
    return sc


def _one(args: tuple[Plant, str]) -> tuple[str, str, float, int, float]:
    """(plant, run, RMS deg, episodes (with the faults: axes fallen back), largest
    |estimate - (1, 0)|)."""
    plant, run = args
    sc = _scenario(run, plant)
    runner = SimRunner(sc, record=False)
    rms = float(runner.run().summary["pointing_error_deg"]["rms"])
    ftc = getattr(runner.controller, "ftc", None)
    if ftc is None:
        return plant.name, run, rms, 0, 0.0
    ep = sum(a.est_q.episodes + a.est_qd.episodes for a in ftc.axes)
    if "faults" in run and "kinematic" not in run:
        ep = ftc.fallbacks  # with the faults: how many axes fell back to their raw sensors
    dev = max(max(abs(a.gamma_q - 1.0), abs(a.offset_q), abs(a.gamma_qd - 1.0),
                  abs(a.offset_qd)) for a in ftc.axes)
    return plant.name, run, rms, ep, dev


def _stats(name: str, x: list[float]) -> str:
    a = np.asarray(x)
    return (f"{name:28s} median {np.median(a):9.4f}  p95 {np.percentile(a, 95):9.4f}  "
            f"max {np.max(a):9.4f}")


def test_ftc_on_the_plant_family() -> None:
    n = int(os.environ.get("GIMBAL_FTC_BENCH_N", "50"))
    ps = plants(n)
    jobs = [(p, r) for p in ps for r in RUNS]
    with multiprocessing.get_context("spawn").Pool(len(os.sched_getaffinity(0))) as pool:
        out = pool.map(_one, jobs, chunksize=1)
    res = {(p, r): (rms, ep, dev) for p, r, rms, ep, dev in out}
    names = [p.name for p in ps]
    col = {r: [res[(p, r)][0] for p in names] for r in RUNS}
    healthy_ratio = [res[(p, "table-4-2-ftc")][0] / res[(p, "table-4-2")][0] for p in names]
    fault_ratio = [res[(p, "table-4-2-faults-ftc")][0] / res[(p, "table-4-2")][0] for p in names]
    noftc_ratio = [res[(p, "table-4-2-faults-noftc")][0] / res[(p, "table-4-2-faults-ftc")][0]
                   for p in names]
    print(f"\nFTC on the plant family: {len(ps)} plants (nominal, {n} drawn, 4 corners), "
          "pointing RMS (deg)")
    for r in RUNS:
        print(_stats(r, col[r]))
    print(_stats("healthy FTC / no FTC", healthy_ratio))
    print(_stats("faults FTC / fault-free", fault_ratio))
    print(_stats("faults no FTC / FTC", noftc_ratio))
    print(f"faults: FTC <= 2 x fault-free on {sum(x <= 2.0 for x in fault_ratio)} of "
          f"{len(ps)}, no FTC >= 5 x FTC on {sum(x >= 5.0 for x in noftc_ratio)}")
    fb = [p for p in names if res[(p, "table-4-2-faults-ftc")][1]]
    print(f"faults: axes fell back to the raw sensors on {len(fb)} of {len(ps)}: {fb}")
    for p in names:
        ftc_rms = res[(p, "table-4-2-faults-ftc")][0]
        noftc_rms = res[(p, "table-4-2-faults-noftc")][0]
        assert ftc_rms <= noftc_rms * (1.0 + 1e-9), (p, ftc_rms, noftc_rms)
    for p, hr in zip(names, healthy_ratio, strict=True):
        _, ep, dev = res[(p, "table-4-2-ftc")]
        assert ep == 0 and dev == 0.0, (p, ep, dev)
        assert hr <= 1.3, (p, hr)
    kin = col["table-4-2-faults-kinematic-ftc"]
    kin_ratio = [res[(p, "table-4-2-faults-noftc")][0] / k for p, k in zip(names, kin, strict=True)]
    print(_stats("faults no FTC / kinematic", kin_ratio))
    for p, rms, ratio in zip(names, kin, kin_ratio, strict=True):
        assert rms <= KINEMATIC_FAULTS_RMS, (p, rms)
        assert ratio >= KINEMATIC_NOFTC_RATIO, (p, ratio)
        # healthy sensors: nothing declared, the raw sensors exactly (the no-FTC run)
        rms_h, ep, dev = res[(p, "table-4-2-kinematic-ftc")]
        assert ep == 0 and dev == 0.0, (p, ep, dev)
        assert rms_h == res[(p, "table-4-2")][0], (p, rms_h)
