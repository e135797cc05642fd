"""The FTC on plants that are not its model (issue 21): the three fixed plants of the family
(tests/data/plant-*.toml), busless, on the first 12 s of the Table 4.2 path.

Healthy sensors: no fault is declared (no estimator episode opens, every estimate stays exactly
(1, 0)) and the pointing is within 1.3x of the same run without FTC. The thesis' gate alone
(kinematic_gate 0, loop on q_hat) declares faults on the same healthy sensors: that is what
the kinematic gate is for (docs/ftc.md "Plants that are not the model"). With the Tables
5.2-5.5 faults the thesis' estimators fall back to the raw sensors (the run-away guard), and
``estimator = "kinematic"`` compensates them on every plant (a 12 s schedule of them).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import pytest

from gimbal_rt.ftc.pipeline import FtcPipeline
from gimbal_rt.sim.runner import SimRunner
from gimbal_rt.sim.scenario import Scenario, load_scenario, with_plant

ROOT = Path(__file__).resolve().parents[1]
PLANTS = ("heavy", "light", "sticky")
DURATION = 12.0  # s: the first leg of the path and the start of the second


def _scenario(with_ftc: bool, plant: str, **ftc: Any) -> Scenario:
    """Table 4.2 with the default controller (scenarios/table-4-2.toml, whatever its gains),
    with or without the FTC in front of it."""
    sc = with_plant(load_scenario(ROOT / "scenarios" / "table-4-2.toml"),
                    ROOT / "tests" / "data" / f"plant-{plant}.toml")
    sc = dataclasses.replace(sc, duration=DURATION)
    if with_ftc:
        ctrl = dataclasses.replace(sc.controller, mode="lpv-ftc",
                                   ftc=dataclasses.replace(sc.controller.ftc, **ftc))
        sc = dataclasses.replace(sc, mode="lpv-ftc", controller=ctrl)
    return sc


def _run(sc: Scenario) -> tuple[float, FtcPipeline | None]:
    runner = SimRunner(sc, record=False)
    rms = float(runner.run().summary["pointing_error_deg"]["rms"])
    return rms, getattr(runner.controller, "ftc", None)


def _declared(ftc: FtcPipeline) -> int:
    """Episodes opened by the six estimators (the FTC's own "a fault is suspected")."""
    return sum(a.est_q.episodes + a.est_qd.episodes for a in ftc.axes)


@pytest.mark.parametrize("plant", PLANTS)
def test_healthy_sensors_no_fault_declared_and_no_cost(plant: str) -> None:
    base, _ = _run(_scenario(False, plant))
    rms, ftc = _run(_scenario(True, plant))
    assert ftc is not None
    assert _declared(ftc) == 0
    for a in ftc.axes:
        assert (a.gamma_q, a.offset_q, a.gamma_qd, a.offset_qd) == (1.0, 0.0, 1.0, 0.0)
        # healthy sensors are kinematically consistent to quantisation and noise (~0.05
        # mrad), an order below the 0.5 mrad gate, whatever the plant
        assert abs(a.kin_residual) < 2.5e-4
    # measured: equal (the loop is on the sensors while nothing is suspected)
    assert rms <= 1.3 * base
    # the kinematic estimator (docs/ftc.md): nothing declared, the raw sensors to the bit
    rms_k, ftc_k = _run(_scenario(True, plant, estimator="kinematic"))
    assert ftc_k is not None
    assert _declared(ftc_k) == 0 and ftc_k.fallbacks == 0
    for a in ftc_k.axes:
        assert (a.gamma_q, a.offset_q, a.gamma_qd, a.offset_qd) == (1.0, 0.0, 1.0, 0.0)
    assert rms_k == base


def test_thesis_gate_alone_declares_faults_on_healthy_sensors() -> None:
    rms_new, _ = _run(_scenario(True, "heavy"))
    rms, ftc = _run(_scenario(True, "heavy", kinematic_gate=0.0,
                              loop_on_sensor=False))
    assert ftc is not None
    assert _declared(ftc) > 0
    assert rms > 3.0 * rms_new


def _at_rest(plant: str, observer: str, fault: bool) -> tuple[float, FtcPipeline | None]:
    """Link 2 held at 0.5 rad; optionally the position sensor of link 2 gets +0.2 rad at 3 s.
    Returns the largest deviation of the true q2 from 0.5 after 2 s (rad)."""
    from gimbal_rt.sim.scenario import scenario_from_dict

    d: dict[str, Any] = {"duration": 6.0, "seed": 4, "controller": {"mode": "lpv-ftc"},
                         "ftc": {"observer": observer}, "initial": {"q": [0.3, 0.5, 0.2]},
                         "setpoint": [{"at": 0.0, "q": [0.3, 0.5, 0.2]}]}
    if fault:
        d["fault"] = [{"axis": 2, "sensor": "position", "start": 3.0, "offset": 0.2}]
    sc = with_plant(scenario_from_dict(d), ROOT / "tests" / "data" / f"plant-{plant}.toml")
    runner = SimRunner(sc)
    rec = runner.run().record
    assert rec is not None
    after = rec.t >= 2.0
    return float(abs(rec.q[after, 1] - 0.5).max()), getattr(runner.controller, "ftc", None)


@pytest.mark.parametrize("plant", PLANTS)
def test_offset_at_rest_caught_with_the_disturbance_observer(plant: str) -> None:
    """ftc.observer = "disturbance" (not the default, see docs/ftc.md): it learns the plant's
    error while the sensors are trusted, so a jump of q2's sensor at rest is explained by an
    offset and the camera does not move more than fault-free. Measured: the same deviation as
    fault-free (the plant's own hold error, 0.09 to 3.1 mrad); the estimate explains the
    reading to 0.4 mrad."""
    clean, _ = _at_rest(plant, "disturbance", False)
    dev, ftc = _at_rest(plant, "disturbance", True)
    assert ftc is not None
    assert dev <= 2.0 * clean + 1e-4
    a2 = ftc.axes[1]
    assert a2.gamma_q * 0.5 + a2.offset_q == pytest.approx(0.7, abs=1.5e-3)


def test_offset_at_rest_lost_with_the_thesis_observer_on_a_heavy_plant() -> None:
    """The thesis' observers carry the plant's error (their velocity row of L is ~0): on the
    heavy plant the same jump is fitted against a wrong q_hat and the camera is driven away
    (measured 0.96 rad)."""
    dev, _ = _at_rest("heavy", "thesis", True)
    assert dev > 0.1


@pytest.mark.parametrize("field, value", [("observer", "kalman"), ("kinematic_gate", -1e-3),
                                          ("kinematic_memory", 0.0), ("loop_on_sensor", 1),
                                          ("observer_bandwidth", float("nan")),
                                          ("estimator", "kalman"), ("guard", -1.0),
                                          ("kinematic_persist", 0),
                                          ("kinematic_settle", -0.1)])
def test_new_options_validated(field: str, value: object) -> None:
    from gimbal_rt.ftc.pipeline import FtcConfig

    with pytest.raises(ValueError, match=f"ftc.{field}"):
        FtcConfig(**{field: value})  # type: ignore[arg-type]


def _faults_scenario(with_ftc: bool, plant: str | None, shipped: bool = False) -> Scenario:
    """The first DURATION s of table-4-2-faults-ftc.toml's faults (the first interval starts at
    10 s on both axes) with the default controller, or with the shipped gains of
    table-4-2-faults-ftc.toml itself (``shipped``); ``plant`` None: the model itself."""
    name = "table-4-2-faults-ftc.toml" if shipped else "table-4-2.toml"
    sc = load_scenario(ROOT / "scenarios" / name)
    if plant is not None:
        sc = with_plant(sc, ROOT / "tests" / "data" / f"plant-{plant}.toml")
    faults = load_scenario(ROOT / "scenarios" / "table-4-2-faults-ftc.toml").faults
    mode = "lpv-ftc" if with_ftc else "lpv"
    return dataclasses.replace(sc, duration=DURATION, faults=faults, mode=mode,
                               controller=dataclasses.replace(sc.controller, mode=mode))


# Measured, pointing RMS (deg) over the first 12 s, FTC / no FTC (equal to the bit: the guard
# hands both faulted axes their raw sensors at the first evidence).
FAULTS_12S = {"heavy": 9.09, "light": 9.14, "sticky": 9.10}


@pytest.mark.parametrize("plant", PLANTS)
def test_faults_on_a_plant_off_the_model_never_worse_than_no_ftc(plant: str) -> None:
    """The run-away guard (FtcConfig.guard): on these plants the observers are 44 to 340 mrad
    off their healthy sensors before the first fault (the model's error), so at the first
    fault evidence the two faulted axes fall back to their raw sensors instead of fitting the
    fault against that q_hat (which made the FTC 1.04 to 3.3x worse than no FTC)."""
    base, _ = _run(_faults_scenario(False, plant))
    rms, ftc = _run(_faults_scenario(True, plant))
    assert ftc is not None
    assert [a.fallbacks for a in ftc.axes] == [1, 1, 0]
    assert min(a.model_error for a in ftc.axes[:2]) > ftc.config.guard
    assert rms <= base * (1.0 + 1e-9)
    assert rms <= 2.0 * FAULTS_12S[plant]


def test_guard_does_not_act_on_the_model_itself() -> None:
    """On the model itself the observers stay within ~1.3 mrad of the healthy sensors (a
    quarter of the 5 mrad guard), so the thesis' scheme runs as before: no fallback and the
    faults are compensated (the pointing far below no FTC)."""
    base, _ = _run(_faults_scenario(False, None, shipped=True))
    rms, ftc = _run(_faults_scenario(True, None, shipped=True))
    assert ftc is not None
    assert ftc.fallbacks == 0
    assert max(a.model_error for a in ftc.axes) < 0.5 * ftc.config.guard
    assert rms < 0.1 * base


# The Tables 5.2-5.5 faults on a 12 s schedule (faults of table-4-2-faults-ftc.toml moved): the
# [10, 20) s ones at [2, 4) (onset while moving), the [40, 45) s ones (gain and offset on both
# sensors) at [4, 6) (a change of fault while moving), healthy from 6 s (an end while moving),
# and link 1's [30, 40) s ones at [10, 12) (onset at rest, q1 offset + qd1 gain: a tie of the
# minimum-cardinality diagnosis, the last-known position gain kept). Link 2's [30, 40) s pair
# (q2 gain, qd2 offset) is left out: at 10 s link 2 rests at q2 = 0, where a position gain is
# invisible, so both hypotheses tie and the last-known gain (1) is wrong (docs/ftc.md).
SHORT = {10.0: (2.0, 4.0), 40.0: (4.0, 6.0), 30.0: (10.0, 12.0)}
# Measured pointing RMS over the 12 s, deg (no FTC: 12.41 to 12.43 on all four).
KINEMATIC_12S = {None: 0.0309, "heavy": 0.0325, "light": 0.0628, "sticky": 0.0174}


def _short_faults_scenario(with_ftc: bool, plant: str | None) -> Scenario:
    sc = load_scenario(ROOT / "scenarios" / "table-4-2.toml")
    if plant is not None:
        sc = with_plant(sc, ROOT / "tests" / "data" / f"plant-{plant}.toml")
    faults = tuple(dataclasses.replace(f, start=SHORT[f.start][0], end=SHORT[f.start][1])
                   for f in load_scenario(ROOT / "scenarios" / "table-4-2-faults-ftc.toml").faults
                   if not (f.start == 30.0 and f.axis == 2))
    mode = "lpv-ftc" if with_ftc else "lpv"
    ctrl = dataclasses.replace(sc.controller, mode=mode, ftc=dataclasses.replace(
        sc.controller.ftc, estimator="kinematic"))
    return dataclasses.replace(sc, duration=DURATION, faults=faults, mode=mode, controller=ctrl)


@pytest.mark.parametrize("plant", (None, *PLANTS))
def test_kinematic_estimator_compensates_the_faults_on_every_plant(plant: str | None) -> None:
    """ftc.estimator = "kinematic": both sensors of an axis from kinematics (plant-independent)
    and the onset's continuity, on the model itself and on the three plants (robust gains of
    table-4-2.toml). Budget: 2x the measured RMS, and at least 5x better than no FTC (measured
    ~200x); no axis falls back."""
    base, _ = _run(_short_faults_scenario(False, plant))
    rms, ftc = _run(_short_faults_scenario(True, plant))
    assert ftc is not None
    assert ftc.fallbacks == 0
    assert [a.kinest.episodes if a.kinest is not None else -1 for a in ftc.axes] == [4, 3, 0]
    assert rms <= 2.0 * KINEMATIC_12S[plant]
    assert rms <= base / 5.0
