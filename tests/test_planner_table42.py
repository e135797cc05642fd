"""Thesis Table 4.2 through planner + controller (busless): the planner's closed-loop evidence.

Each run is 50 s of simulated time (about 3 s of CPU).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

sim = pytest.importorskip("gimbal_rt.sim.runner")
scen = pytest.importorskip("gimbal_rt.sim.scenario")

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
def test_default_reaches_every_waypoint_within_half_a_degree() -> None:
    s = _run("table-4-2.toml")
    goals = s["goals"]
    assert len(goals) == 4 and all(g["accepted"] for g in goals)
    assert all(g["error_deg_at_arrive"] <= 0.5 for g in goals), goals
    assert s["pointing_error_deg"]["rms"] < 0.5
    assert max(a["max_abs_torque_nm"] for a in s["axes"]) < 8.3  # never saturates


@pytest.mark.slow
def test_continuous_reference_tracks_better_than_5_hz() -> None:
    """The Section 4.3 trade-off on the shipped controller, no feed-forward: sampling the
    reference at 5 Hz (zero-order hold) costs tracking; 1 kHz is the better default."""
    fast = _run("table-4-2-noff.toml")
    slow = _run("table-4-2-noff.toml", {"sample_rate_hz": 5.0})
    assert fast["pointing_error_deg"]["max"] < slow["pointing_error_deg"]["max"]
    assert all(f["error_deg_at_arrive"] < s_["error_deg_at_arrive"]
               for f, s_ in zip(fast["goals"], slow["goals"], strict=True))


@pytest.mark.slow
def test_thesis_fault_experiment_on_the_table_4_2_path() -> None:
    """Section 5.4 with the thesis' setting (0.6 s controller, 5 Hz planner): with FTC the
    faults of Tables 5.2-5.5 cost at most 25 % RMS pointing error over the fault-free run;
    without FTC they cost clearly more (at least double)."""
    rms = {name: _run(f"table-4-2-thesis-ts0.6-5hz{name}.toml")["pointing_error_deg"]["rms"]
           for name in ("", "-faults-noftc", "-ftc", "-faults-ftc")}
    assert rms["-faults-ftc"] <= 1.25 * rms["-ftc"], rms
    assert rms["-faults-noftc"] >= 2.0 * rms[""], rms
