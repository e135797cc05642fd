"""The FTC scheme of thesis Fig 5.15 against the full model with the shipped scenarios:
Table 5.1 (open-loop estimation), Tables 5.2-5.5 (closed loop, with / without FTC, fault-free),
excitation and start-up behaviour (thesis 5.2, Fig 5.20)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from gimbal_rt.sim.record import CycleRecord
from gimbal_rt.sim.runner import SimRunner
from gimbal_rt.sim.scenario import load_scenario, scenario_from_dict

SCENARIOS = Path(__file__).resolve().parents[1] / "scenarios"

# Table 5.1: (start, end, gamma, f) of each 10 s interval.
TABLE_5_1 = [(0, 10, 1.0, 0.0), (10, 20, 1.0, 0.0), (20, 30, 0.6, 0.0), (30, 40, 1.0, 0.0),
             (40, 50, 1.0, 0.3), (50, 60, 1.0, 0.0)]


@pytest.fixture(scope="module")
def table_5_1() -> CycleRecord:
    rec = SimRunner(load_scenario(SCENARIOS / "table-5-1-open-loop.toml")).run().record
    assert rec is not None
    return rec


def _settle_time(t: np.ndarray, g: np.ndarray, f: np.ndarray, t0: float, t1: float,
                 gt: float, ft: float, tol: float) -> float:
    """Time after t0 from which (g, f) stay within tol of (gt, ft) until t1."""
    sel = (t >= t0) & (t < t1)
    bad = np.nonzero((np.abs(g[sel] - gt) > tol) | (np.abs(f[sel] - ft) > tol))[0]
    return 0.0 if len(bad) == 0 else float(t[sel][bad[-1]] - t0 + 1e-3)


@pytest.mark.parametrize("sensor, axis", [("position", 1), ("position", 2), ("position", 3),
                                          ("velocity", 1), ("velocity", 2), ("velocity", 3)])
def test_table_5_1_estimates_converge_within_half_a_second(table_5_1: CycleRecord, sensor: str,
                                                           axis: int) -> None:
    rec = table_5_1
    i = axis - 1
    g = (rec.gamma_q if sensor == "position" else rec.gamma_qd)[:, i]
    f = (rec.offset_q if sensor == "position" else rec.offset_qd)[:, i]
    # Settling (to the thesis' 0.02): measured at most 0.140 s (position) and 0.403 s
    # (velocity): position bounded at 2x, velocity at the thesis' half second.
    settle = 0.3 if sensor == "position" else 0.5
    # Error over the last second of each interval: measured at most 8.2e-4 (position) and
    # 3.0e-3 (velocity, link 1); bounds at about 2x.
    final = 1.7e-3 if sensor == "position" else 6e-3
    for t0, t1, gt, ft in TABLE_5_1:
        assert _settle_time(rec.t, g, f, t0, t1, gt, ft, 0.02) <= settle, (t0, gt, ft)
        end = (rec.t >= t1 - 1.0) & (rec.t < t1)
        assert np.max(np.abs(g[end] - gt)) <= final and np.max(np.abs(f[end] - ft)) <= final


def test_table_5_1_link1_needs_the_scheduled_input_gain(table_5_1: CycleRecord) -> None:
    """With the constant mean b1 = 10.8 (Eq 3.4) where the true 1/B11(q) is 9.9 to 11.7, link
    1's velocity regressor is the model's open-loop prediction and its estimates miss the
    tolerance; scheduling b1(q_hat) (and the Coriolis diagonal) is what brings them in."""
    sc = load_scenario(SCENARIOS / "table-5-1-open-loop.toml")
    ftc = dataclasses.replace(sc.controller.ftc, schedule_input=False)
    short = dataclasses.replace(sc, duration=30.0,
                                controller=dataclasses.replace(sc.controller, ftc=ftc))
    rec = SimRunner(short).run().record
    assert rec is not None
    sel = (rec.t >= 20.5) & (rec.t < 30.0)
    miss = np.maximum(np.abs(rec.gamma_qd[sel, 0] - 0.6), np.abs(rec.offset_qd[sel, 0]))
    assert np.max(miss) > 0.02  # the tolerance the scheduled observer meets (above)
    for r, rms in ((rec, 2.5e-3), (table_5_1, 1e-3)):  # velocity error of the observer
        sel = r.t > 1.0
        err = r.qd_hat[sel, 0] - r.qd[sel, 0]
        assert (np.sqrt(np.mean(err ** 2)) > rms) if r is rec else (
            np.sqrt(np.mean(err ** 2)) < rms)


def test_table_5_1_no_false_alarm_in_fault_free_stretches(table_5_1: CycleRecord) -> None:
    rec = table_5_1
    for t0, t1 in ((0, 20), (30, 40), (50, 60)):
        sel = (rec.t >= t0 + 0.5) & (rec.t < t1)
        # measured at most 0.0026 (gamma) and 0.00053 (offset) on the position sensors
        assert np.max(np.abs(rec.gamma_q[sel] - 1.0)) <= 0.0055
        assert np.max(np.abs(rec.offset_q[sel])) <= 0.0011
        for i in (0, 1, 2):
            # measured at most 0.0177 (gamma) and 0.0063 (offset): the thesis' 0.03 and
            # 0.01 are within 2x
            assert np.max(np.abs(rec.gamma_qd[sel, i] - 1.0)) <= 0.03
            assert np.max(np.abs(rec.offset_qd[sel, i])) <= 0.01
    # Before any fault nothing moved at all, and after a fault the sensors are found healthy
    # again: exactly nominal by the end of the stretch.
    assert np.all(rec.gamma_q[rec.t < 20] == 1.0) and np.all(rec.offset_qd[rec.t < 20] == 0.0)
    end = rec.t >= 59.0
    assert np.all(rec.gamma_q[end] == 1.0) and np.all(rec.offset_q[end] == 0.0)


@pytest.fixture(scope="module")
def tables_5_2_5_5() -> dict[str, dict[str, object]]:
    out = {}
    for name in ("faultfree", "ftc", "noftc"):
        sc = load_scenario(SCENARIOS / f"tables-5-2-5-5-{name}.toml")
        out[name] = SimRunner(sc, record=False).run().summary
    return out


def test_tables_5_2_5_5_ftc_keeps_pointing_and_without_it_is_worse(
        tables_5_2_5_5: dict[str, dict[str, object]]) -> None:
    rms = {k: v["pointing_error_deg"]["rms"] for k, v in tables_5_2_5_5.items()}  # type: ignore
    # measured 9.265 against 9.276 deg fault-free (0.999): bound 1.02 (issue's line 1.25)
    assert rms["ftc"] <= 1.02 * rms["faultfree"]
    assert rms["noftc"] >= 1.5 * rms["faultfree"]  # measured 16.85 deg: 1.82
    # The estimates at the end match the last interval (40-45 s) of the tables (thesis
    # Tables 5.2-5.5). Position sensors closely; velocity gains need acceleration, and these
    # slow sines have at most 0.09 rad/s^2: the offset takes what gamma cannot (exact at the
    # current velocity). Tolerances (gamma, offset) at about 2x the measured deviations:
    # q1 (0.0004, 0.0002), qd1 (0.1125, 0.0207), q2 (0.0010, 0.0003), qd2 (0.0097, 0.0008).
    want = {(1, "position"): (0.8, 0.2, 0.001, 0.001),
            (1, "velocity"): (0.9, 0.15, 0.23, 0.042),
            (2, "position"): (0.9, 0.15, 0.0021, 0.001),
            (2, "velocity"): (0.8, 0.2, 0.02, 0.002)}
    for s in tables_5_2_5_5["ftc"]["ftc"]["sensors"]:  # type: ignore[index]
        if (s["axis"], s["sensor"]) in want:
            g, f, gtol, ftol = want[(s["axis"], s["sensor"])]
            assert (s["gamma_injected"], s["offset_injected"]) == (g, f)
            assert s["gamma"] == pytest.approx(g, abs=gtol)
            assert s["offset"] == pytest.approx(f, abs=ftol)
            # never "detected nothing": every injected fault is >= 0.1 from (1, 0)
            assert max(abs(s["gamma"] - 1.0), abs(s["offset"])) > 0.1, s
        else:
            assert (s["gamma"], s["offset"]) == (1.0, 0.0)


def _base(**extra: object) -> dict[str, object]:
    return {"duration": 8.0, "seed": 4, "controller": {"mode": "lpv-ftc"}, **extra}


def test_at_rest_nothing_is_invented_and_a_jump_is_still_caught() -> None:
    """Thesis Fig 5.20: link 2 does not move, so gamma cannot be identified. Fault-free: the
    estimates stay nominal. With an offset fault on q2 at rest: the offset is taken, gamma
    holds, the camera stays where it was."""
    rest = SimRunner(scenario_from_dict(_base(initial={"q": [0.3, 0.5, 0.2]},
                                                  setpoint=[{"at": 0.0,
                                                             "q": [0.3, 0.5, 0.2]}]))).run()
    for s in rest.summary["ftc"]["sensors"]:
        assert (s["gamma"], s["offset"]) == (1.0, 0.0)
    faulty = SimRunner(scenario_from_dict(_base(
        initial={"q": [0.3, 0.5, 0.2]}, setpoint=[{"at": 0.0, "q": [0.3, 0.5, 0.2]}],
        fault=[{"axis": 2, "sensor": "position", "start": 3.0, "offset": 0.2}]))).run()
    q2 = [s for s in faulty.summary["ftc"]["sensors"] if s["axis"] == 2][0]
    assert q2["gamma"] == pytest.approx(1.0, abs=3e-6)  # measured 1.1e-6 from 1
    # the jumped reading explained at rest: measured 4.2e-6 rad off
    assert q2["gamma"] * 0.5 + q2["offset"] == pytest.approx(0.7, abs=1e-5)
    rec = faulty.record
    assert rec is not None
    assert np.max(np.abs(rec.q[:, 1] - 0.5)) < 1.2e-3  # hardly moved: measured 0.60 mrad


def test_coast_takes_link2_gravity_at_the_observer_not_at_the_jumped_sensor() -> None:
    """An offset of 0.2 rad on q2 at rest: while the position observer coasts, link 2's
    gravity is evaluated at its own position (ftc.coast_gravity, default). At the jumped
    virtual sensor it was a phantom acceleration that put q_hat, and so the camera, 2 mrad
    off (0.005 mrad now)."""
    dev = {}
    for on in (True, False):
        rec = SimRunner(scenario_from_dict(_base(
            duration=5.0, ftc={"coast_gravity": on}, initial={"q": [0.3, 0.5, 0.2]},
            setpoint=[{"at": 0.0, "q": [0.3, 0.5, 0.2]}],
            fault=[{"axis": 2, "sensor": "position", "start": 3.0, "offset": 0.2}]))).run().record
        assert rec is not None
        dev[on] = float(np.max(np.abs(rec.q[rec.t >= 3.0, 1] - 0.5)))
    assert dev[True] < 1.1e-5 < 1e-3 < dev[False]  # measured 5.3e-6 and 2.18e-3 rad


def test_start_up_grace_period() -> None:
    """Thesis 5.2: the observer starts away from the truth (here the gimbal moves at start),
    and during the grace period the FTC does not act: no estimate, the loop on the raw
    sensors. Afterwards a fault is caught as usual."""
    from gimbal_rt.control.controller import GimbalController

    sc = scenario_from_dict(_base(
        duration=3.0, initial={"q": [0.2, 0.0, 0.0], "qd": [0.5, 0.0, 0.0]},
        ftc={"grace": 1.0}, sine=[{"axis": 1, "amplitude": 0.3, "period": 4.0}],
        fault=[{"axis": 1, "sensor": "position", "start": 1.5, "offset": 0.1}]))
    runner = SimRunner(sc)
    seen: list[tuple[float, float]] = []
    ctrl = runner.controller
    assert isinstance(ctrl, GimbalController)
    runner.hook = lambda row: seen.append((ctrl.q_used[0], row[5]))  # used vs q_meas[0]
    rec = runner.run().record
    assert rec is not None
    grace = rec.t < 1.0
    assert np.all(rec.offset_q[grace] == 0.0) and np.all(rec.gamma_qd[grace] == 1.0)
    assert all(u == m for u, m in seen[:1000])  # raw sensor in the loop during the grace
    assert any(u != m for u, m in seen[1000:])  # q_hat afterwards
    assert rec.offset_q[-1, 0] == pytest.approx(0.1, abs=2.2e-4)  # measured 1.08e-4 off


def test_open_loop_mode_does_not_let_faults_move_the_gimbal() -> None:
    sc = load_scenario(SCENARIOS / "table-5-1-open-loop.toml")
    short = dataclasses.replace(sc, duration=25.0)
    with_faults = SimRunner(short, record=False).run().summary
    without = SimRunner(dataclasses.replace(short, faults=()), record=False).run().summary
    assert with_faults["pointing_error_deg"] == without["pointing_error_deg"]


def test_thesis_alternatives_only_compare() -> None:
    """Why RLS is the default (thesis 5.1): on the Tables 5.2-5.5 run the Eq 5.5 pseudo-
    inverse wanders whenever an axis slows down; with the compensated sensor (Eq 5.6-5.8) that
    loses the pointing (38 deg RMS), without it the position observer's coast now catches most
    of it (9.271 deg against RLS's 9.265; 13.3 deg while the coast evaluated link 2's gravity at
    the jumped sensor, 36 deg without a coast), and on top of RLS the compensation buys
    nothing."""
    sc = load_scenario(SCENARIOS / "tables-5-2-5-5-ftc.toml")
    rms = {}
    for name, kw in (("rls", {}), ("rls+comp", {"compensate": True}),
                     ("pinv", {"estimator": "pinv"}),
                     ("pinv+comp", {"estimator": "pinv", "compensate": True})):
        ctrl = dataclasses.replace(sc.controller,
                                   ftc=dataclasses.replace(sc.controller.ftc, **kw))
        s = SimRunner(dataclasses.replace(sc, controller=ctrl), record=False).run().summary
        rms[name] = s["pointing_error_deg"]["rms"]
    # measured (deg): rls 9.2646, pinv 9.2679, rls+comp 10.444 (1.127), pinv+comp 45.96
    # (4.96); ratio bounds at half the measured excess
    assert rms["pinv+comp"] > 2.5 * rms["rls"]
    assert rms["pinv"] >= rms["rls"]
    assert rms["rls+comp"] >= 1.06 * rms["rls"]


def test_table_4_2_path_low_residual_gate_without_false_alarms() -> None:
    """The 2 mrad position gate (possible because the scheduled observer's model error is well
    below it): fault-free, no estimator moves once; with the Tables 5.2-5.5 faults a gain
    identified over little motion is re-examined as the axis moves on (1.6 deg RMS with the
    constant b1 and an 8 mrad gate). Fault-free the loop now closes on the sensors (nothing is
    suspected: kinematic gate), so the reference is the no-FTC figure, 0.0131 deg (0.0272 while
    it closed on q_hat); with the faults 0.0243 deg (0.0332 before): 1.86x, within the issue's
    2x (the old 25 % was of the old, worse reference)."""
    clean = SimRunner(load_scenario(SCENARIOS / "table-4-2-ftc.toml"), record=False)
    clean_rms = clean.run().summary["pointing_error_deg"]["rms"]
    assert clean_rms < 0.027  # measured 0.0131 deg
    ftc = getattr(clean.controller, "ftc", None)
    assert ftc is not None
    assert [(a.est_q.updates, a.est_qd.updates) for a in ftc.axes] == [(0, 0)] * 3
    faulty = SimRunner(load_scenario(SCENARIOS / "table-4-2-faults-ftc.toml"), record=False)
    faulty_rms = faulty.run().summary["pointing_error_deg"]["rms"]
    assert faulty_rms <= 2.0 * clean_rms and faulty_rms < 0.05  # measured 0.0243 deg


def test_table_4_2_path_excitation_aware_hold() -> None:
    """ftc.span_position (default 0.02 rad): an episode that opens while the axis barely moves
    stays open until the motion makes the gain identifiable, instead of closing after ``hold``
    with a
    (gamma, f) pair fitted at one operating point: 0.033 deg RMS with the faults against
    0.129 deg with span 0 (close after hold), 0.027 deg fault-free."""
    sc = load_scenario(SCENARIOS / "table-4-2-faults-ftc.toml")
    assert sc.controller.ftc.span_position > 0.0
    ftc = dataclasses.replace(sc.controller.ftc, span_position=0.0)
    old = SimRunner(dataclasses.replace(sc, controller=dataclasses.replace(sc.controller,
                                                                           ftc=ftc)),
                    record=False).run().summary["pointing_error_deg"]["rms"]
    new = SimRunner(sc, record=False).run().summary["pointing_error_deg"]["rms"]
    assert new < 0.035 < 0.1 < old
