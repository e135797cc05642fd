"""Commissioning benchmark (issue 22), run by `make bench` only: Table 4.2 on plants of the
family with the identified model and the gains re-designed on it.

Plants: the first ``GIMBAL_COMMISSION_BENCH_N`` (default 50) seeded members of the plant
family (tests/bench/robust.py's seed, docs/model.md "The plant family"). Each is commissioned
as a user would: ``gimbal-rt commission --bus none --duration 20 --plant FILE`` (identify with
the tests' 20 s excitation, the default design spec and its fallback, a short verification),
then the whole 50 s Table 4.2 busless with the controller of scenarios/table-4-2.toml on the
files it wrote (``--params DIR/params.toml --gains DIR/gains.toml``) and the drives' CSP
cascade (scenarios/table-4-2-drive-pid.toml) on the same plant, over the CPUs this process
may use.

Budgets (the issue's, on every plant): pointing RMS <= 0.03 deg and <= 0.35 x drive-pid's.
Prints every plant's figures, the spec its gains were designed with, and the distribution.
"""

from __future__ import annotations

import contextlib
import io
import multiprocessing
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from robust import SEED, plants, scenario_for

from gimbal_rt.cli import main
from gimbal_rt.model.params import load_params, params_to_toml
from gimbal_rt.sim.runner import run_scenario
from gimbal_rt.synthesis.gains import load_gains

N_DEFAULT = 50
RMS_BUDGET = 0.03  # deg
PID_RATIO = 0.35


@dataclass(frozen=True)
class Result:
    plant: str
    spec: str  # the spec the gains were designed with
    ident_rms: float
    pid_rms: float


def _commissioned(job: tuple[str, str]) -> Result:
    name, plant_toml = job
    with tempfile.TemporaryDirectory() as tmp:
        plant_file = Path(tmp) / f"{name}.toml"
        plant_file.write_text(plant_toml)
        out = Path(tmp) / "commissioned"
        text = io.StringIO()
        with contextlib.redirect_stdout(text):
            code = main(["commission", "--out-dir", str(out), "--bus", "none", "--duration",
                         "20", "--plant", str(plant_file), "--verify-duration", "4"])
        assert code == 0, (name, text.getvalue()[-2000:])
        params = load_params(out / "params.toml")
        gains = load_gains(out / "gains.toml", params)
        spec = (out / "gains.toml").read_text().splitlines()[1].removeprefix("# spec ")
        truth = load_params(plant_file)
        runs = []
        for controller, kwargs in (("lpv-ff", {"params": params, "gains": gains}),
                                   ("drive-pid", {})):
            res = run_scenario(scenario_for(controller, truth), bus="none", record=False,
                               **kwargs)  # type: ignore[arg-type]
            runs.append(float(res.summary["pointing_error_deg"]["rms"]))
    return Result(name, spec.split(" ")[0], runs[0], runs[1])


def test_commission_on_the_plant_family() -> None:
    n = int(os.environ.get("GIMBAL_COMMISSION_BENCH_N", str(N_DEFAULT)))
    jobs = [(p.name, params_to_toml(p.params))
            for p in plants(n, SEED, corners=False, nominal=False)]
    cpus = len(os.sched_getaffinity(0))
    if cpus <= 1 or len(jobs) <= 1:
        results = [_commissioned(j) for j in jobs]
    else:
        with multiprocessing.get_context("spawn").Pool(min(cpus, len(jobs))) as pool:
            results = list(pool.imap(_commissioned, jobs, chunksize=1))
    print(f"\nTable 4.2 (50 s, busless) on {len(results)} plants of the family, commissioned "
          f"(identified model + re-designed gains) against drive-pid:")
    for r in results:
        print(f"  {r.plant}: {r.ident_rms:.5f} deg rms, drive-pid {r.pid_rms:.5f}, ratio "
              f"{r.ident_rms / r.pid_rms:.3f} ({r.spec})")
    ident = np.array([r.ident_rms for r in results])
    ratio = ident / np.array([r.pid_rms for r in results])
    print(f"  rms median {np.median(ident):.5f}, p95 {np.percentile(ident, 95):.5f}, max "
          f"{ident.max():.5f} deg; ratio median {np.median(ratio):.3f}, max {ratio.max():.3f}")
    bad = [r for r in results if r.ident_rms > RMS_BUDGET or r.ident_rms > PID_RATIO * r.pid_rms]
    assert not bad, bad
