"""Thesis Table 4.2 through planner + controller (busless): the planner's closed-loop evidence.

Each run is 50 s of simulated time (about 3 s of CPU).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

import gimbal_rt.sim.runner as sim
import gimbal_rt.sim.scenario as scen

SCENARIOS = Path(__file__).resolve().parent.parent / "scenarios"


def _run(name: str, planner: dict[str, Any] | None = None) -> dict[str, Any]:
    sc = scen.load_scenario(SCENARIOS / name)
    if planner:
        sc = scen.scenario_from_dict({**_toml(name), "planner": planner}, str(SCENARIOS / name))
    r = sim.SimRunner(sc, record=False)
    summary: dict[str, Any] = r.run().summary
    return summary


def _toml(name: str) -> dict[str, Any]:
    import tomllib

    return tomllib.loads((SCENARIOS / name).read_text())


@pytest.mark.slow
def test_default_reaches_every_waypoint_within_a_twentieth_of_a_degree() -> None:
    """The product's default (robust gains, docs/gains.md "The robust default") on the nominal
    plant; the thesis' gains gave 0.0131 deg RMS, 0.0443 max, 0.0293 at the worst arrival."""
    s = _run("table-4-2.toml")
    goals = s["goals"]
    assert len(goals) == 4 and all(g["accepted"] for g in goals)
    # Bounds at about 2x the measured figures (seeded sensor noise, same every run).
    # Measured: 0.00022 deg at arrival (worst goal, the first; the others <= 0.0002 deg).
    assert all(g["error_deg_at_arrive"] <= 0.0005 for g in goals), goals
    assert s["pointing_error_deg"]["rms"] < 0.0008  # measured 0.00038 deg
    assert s["pointing_error_deg"]["max"] < 0.015  # measured 0.0073 deg
    # measured 1.41 N m (link 2): far below the 8.3 N m saturation
    assert max(a["max_abs_torque_nm"] for a in s["axes"]) < 2.8


@pytest.mark.slow
def test_continuous_reference_tracks_better_than_5_hz() -> None:
    """The Section 4.3 trade-off on the shipped controller, no feed-forward: sampling the
    reference at 5 Hz (zero-order hold) costs tracking; 1 kHz is the better default."""
    fast = _run("table-4-2-noff.toml")
    slow = _run("table-4-2-noff.toml", {"sample_rate_hz": 5.0})
    # Measured: max 19.53 deg against 21.30 deg (ratio 0.917); at arrival 0.87-0.88 of the
    # 5 Hz error on every goal. Bounds at half the measured gain.
    assert fast["pointing_error_deg"]["max"] < 0.96 * slow["pointing_error_deg"]["max"]
    assert all(f["error_deg_at_arrive"] < 0.94 * s_["error_deg_at_arrive"]
               for f, s_ in zip(fast["goals"], slow["goals"], strict=True))
    # Without feed-forward the lag is large (RMS 8.11 deg measured); a tenfold worse
    # tracking still fails this.
    assert fast["pointing_error_deg"]["rms"] < 16.0


@pytest.mark.slow
def test_thesis_fault_experiment_on_the_table_4_2_path() -> None:
    """Section 5.4 with the thesis' setting (0.6 s controller, 5 Hz planner): with FTC the
    faults of Tables 5.2-5.5 cost at most 25 % RMS pointing error over the fault-free run;
    without FTC they cost clearly more (at least double)."""
    rms = {name: _run(f"table-4-2-thesis-ts0.6-5hz{name}.toml")["pointing_error_deg"]["rms"]
           for name in ("", "-faults-noftc", "-ftc", "-faults-ftc")}
    # Measured: 2.0940 with the faults against 2.0952 deg fault-free (ratio 0.9995): the
    # faults cost nothing measurable; bound 1.02 (the line was 1.25).
    assert rms["-faults-ftc"] <= 1.02 * rms["-ftc"], rms
    # Measured: 17.31 deg without FTC against 2.094 deg (ratio 8.26); bound at half of it.
    assert rms["-faults-noftc"] >= 4.0 * rms[""], rms
    assert rms[""] < 4.2, rms  # measured 2.094 deg (0.6 s controller, 5 Hz planner)
