"""The run report's figures come out of a real (short) FTC run."""

from __future__ import annotations

from pathlib import Path

from gimbal_rt.sim.plots import plot_run
from gimbal_rt.sim.runner import SimRunner
from gimbal_rt.sim.scenario import scenario_from_dict


def test_plot_run_writes_tracking_torques_and_faults(tmp_path: Path) -> None:
    sc = scenario_from_dict({"duration": 1.5, "controller": {"mode": "lpv-ftc"},
                             "sine": [{"axis": 2, "amplitude": 0.2, "period": 2.0}],
                             "fault": [{"axis": 2, "sensor": "velocity", "start": 1.0,
                                        "offset": 0.1}]})
    res = SimRunner(sc).run()
    assert res.record is not None
    files = plot_run(res.record, res.summary, tmp_path)
    assert [f.name for f in files] == ["tracking.png", "torques.png", "faults.png"]
    assert all(f.stat().st_size > 10_000 for f in files)
