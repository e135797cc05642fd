"""The service loop in real time (issue [R]): `gimbal-rt run` against a `drive-emulator`
process on udp_multicast, both in one private network namespace (``unshare -n`` as root:
SCHED_FIFO and mlockall permitted), measured against cyclictest run right before in the same
namespace, same priority (the service's configured one), same number of cycles.

Budgets (issues [R], [H] #24), the figures from the service's own ``status`` (docs/design.md
"zenoh") and its log:

- main run, 60 s, loaded (a goal every 100 ms, ``state`` subscribed at 50 Hz): wake-up
  lateness p99 <= 1.5 x cyclictest's p99; late cycles (overruns, and a stall once, as
  cyclictest counts a late wake-up once) <= the transport floor's round trips later than
  500 us (udp_floor.py, measured in the same session) + cyclictest's wake-ups later than
  500 us + 0.05 % of the cycles; the service's process CPU per cycle <= 250 us; compute per
  cycle (TPDOs in -> RPDOs out) median <= 150 us; SIGTERM -> exit 0 in 2 s;
- in one service run (rt_service.py, 3.), quiet, loaded and flooded windows rotated over
  ``ROUNDS`` (>= 6) rounds, every cycle's lateness from the service's log, pooled per
  setting: the loaded windows (a goal every 100 ms, state at 50 Hz), and the flooded ones
  (10,000 goal puts/s from tests/reliability/flood.py, its own process; issue [D]), each
  add at most 0.2 % of the cycles later than 100 us against the quiet windows (no p99
  ratios: p99 sits in the histograms' first 1 us bin when the host is calm);
- every run holds or moves the gimbal to its end (no quick stop) and takes >= 90 % of the goals;
- ``sim --bus external`` in lockstep against a ``drive-emulator --scenario`` process: >= 3 x
  real time;
- what a user sees: the goals of tests/bench/pointing.toml through ``run`` against the
  emulator process and through lockstep ``sim --bus external``: pointing error RMS in real
  time <= 0.6 x lockstep (the test's docstring says why).

``GIMBAL_BENCH_REGRESSION`` (regression.py) puts a known regression back for the session, to
see the budget it is meant to fail fail.

The emulated drives run under SCHED_FIFO one below the service (real drives answer a SYNC in
hardware, not when a shared VM schedules them). CPUs as installed (deploy/gimbal-rt.toml
``realtime.cpu = "last"``): the service's cycle alone on the last CPU, cyclictest and the
transport floor's pinger there too; the emulator, the flooder and the driver, which stand for
other machines, on the others (rt_service.py ``CPUS``). Printed beside the status figures: the
service's process CPU per cycle (/proc: the clock's spin and the bus wait included), the
clock's phase hops (gimbal_rt.cycle.phase.PhaseGuard), and per window setting the drives'
answer time (SYNC out to the last TPDO1 in, from the log's frames: what the stand-in took).
The session (rt_service.py) runs once per module; each budget is its own test.
"""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from budget import check
from regression import REGRESSIONS, active
from rt import ensure_cyclictest, in_netns

ROOT = Path(__file__).resolve().parents[2]
SESSION = Path(__file__).resolve().with_name("rt_service.py")
MAIN_S = 60.0
WINDOW_S = 5.0
ROUNDS = 6
SCENARIO = "scenarios/table-4-2.toml"
POINTING = "tests/bench/pointing.toml"
#: A cycle later than this (us) counts as late in the windows' budgets (issue [H] #24).
LATE_US = 100.0
#: Interleaved quiet / other window pairs the windows' budgets pool, at least.
MIN_PAIRS = 6
#: Comma-separated parts of the session to run (rt_service.PARTS; unset: all).
PARTS_ENV = "GIMBAL_BENCH_PARTS"


def _need(session: dict[str, Any], *parts: str) -> None:
    """Skip a budget whose part of the session ``GIMBAL_BENCH_PARTS`` left out (a regression's
    run of only the part it is meant to fail; a plain run has every part)."""
    missing = [p for p in parts if p not in session]
    if missing and os.environ.get(PARTS_ENV):
        pytest.skip(f"{PARTS_ENV}={os.environ[PARTS_ENV]}: {', '.join(missing)} not run")


def _regression(session: dict[str, Any]) -> str:
    """The note's tail naming the regression put back (regression.py), if any."""
    name = session.get("regression")
    return f"; REGRESSION {name}: {REGRESSIONS[name]}" if name else ""


def _priority() -> int:
    """The SCHED_FIFO priority the shipped configuration gives the cycle (cyclictest's too)."""
    with open(ROOT / "deploy" / "gimbal-rt.toml", "rb") as f:
        return int(tomllib.load(f).get("realtime", {}).get("priority", 80))


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    ensure_cyclictest()
    try:
        active()  # an unknown GIMBAL_BENCH_REGRESSION is refused before anything runs
    except ValueError as exc:
        pytest.fail(str(exc))
    plan = {"main_s": MAIN_S, "window_s": WINDOW_S, "rounds": ROUNDS, "priority": _priority(),
            "scenario": SCENARIO, "pointing": POINTING}
    if os.environ.get(PARTS_ENV):
        plan["parts"] = os.environ[PARTS_ENV].split(",")
    path = tmp_path_factory.mktemp("service-bench") / "plan.json"
    path.write_text(json.dumps(plan))
    r = subprocess.run(in_netns([sys.executable, str(SESSION), str(path)]), cwd=ROOT,
                       capture_output=True, text=True,
                       timeout=420 + 4 * MAIN_S + 3 * ROUNDS * (WINDOW_S + 2))
    lines = r.stdout.strip().splitlines()
    if r.returncode != 0 or not lines:
        pytest.fail(f"service bench session failed (exit {r.returncode}): "
                    + " | ".join(r.stderr.strip().splitlines()[-5:]))
    res: dict[str, Any] = json.loads(lines[-1])
    _print(res)
    yield res


def _timing(run: dict[str, Any]) -> dict[str, Any]:
    """The status timing of a run whose loop worked to its end (else the test fails: a loop
    after a quick stop computes nothing, and its figures would flatter it)."""
    if "error" in run:
        pytest.fail(f"service run {run['tag']}: {run['error']}")
    st = run["status"]
    if st.get("state") not in ("holding", "moving"):
        pytest.fail(f"service run {run['tag']}: the loop stopped (state {st.get('state')}, "
                    f"faults {st.get('faults')}): its figures are not a working loop's "
                    f"(printed above)")
    t: dict[str, Any] = st["timing"]
    return t


def p99_us(values: list[float]) -> float:
    """The 99th percentile as the service's status gives it (gimbal_rt.cycle.timing): the upper
    edge of the 1 us bin holding the ceil(0.99 n)-th smallest value. Computed here, from the
    values, not by the code under test."""
    a = sorted(values)
    return float(math.floor(a[math.ceil(0.99 * len(a)) - 1]) + 1)


def _windows(res: dict[str, Any]) -> dict[str, Any]:
    """The windows run, if it worked to its end (else the test fails, saying why)."""
    w: dict[str, Any] = res["windows"]
    if "error" in w:
        pytest.fail(f"windows run: {w['error']}")
    _timing(w)
    for name, values in w["lateness_us"].items():
        cycles = sum(x["k1"] - x["k0"] for x in w["windows"] if x["name"] == name)
        if len(values) < 0.99 * cycles:  # the figure must be of (nearly) every cycle
            pytest.fail(f"windows run: the log holds {len(values)} of the {cycles} {name} "
                        "cycles")
    return w


def _print(res: dict[str, Any]) -> None:
    print(f"\nservice bench, regression put back: {res.get('regression') or 'none'}")
    c = res.get("cyclictest", {"cycles": 0, "p50_us": 0, "p99_us": 0, "max_us": 0, "late": 0})
    print(f"\n{'':<14}{'cycles':>8}{'p50 us':>9}{'p99 us':>9}{'max us':>10}{'misses':>8}")
    print(f"{'cyclictest':<14}{c['cycles']:>8}{c['p50_us']:>9.0f}{c['p99_us']:>9.0f}"
          f"{c['max_us']:>10.0f}{c['late']:>8}   (misses: wake-ups > 500 us)")
    f = res.get("transport", {})
    if "error" in f:
        print(f"{'udp floor':<14}error: {f['error']}")
    elif f:
        print(f"{'udp floor':<14}{f['cycles']:>8}{f['p50_us']:>9.0f}{f['p99_us']:>9.0f}"
              f"{f['max_us']:>10.0f}{f['slow']:>8}   (round trip ping -> 3 frames, python-can "
              f"only; misses: > {f['slow_us']} us, {f['lost']} lost; the pinger's CPU "
              f"{f.get('cpu_per_cycle_us', float('nan')):.0f} us/cycle)")
    for run in [res[n] for n in ("main", "windows") if n in res]:
        if "error" in run:
            print(f"{run['tag']:<14}error: {run['error']}")
            continue
        t = run["status"]["timing"]
        print(f"{'service ' + run['tag']:<14}{t['cycles']:>8}{t['lateness_p50_us']:>9.0f}"
              f"{t['lateness_p99_us']:>9.0f}{t['lateness_max_us']:>10.0f}{t['misses']:>8}"
              f"   compute p50 {t['compute_p50_us']:.0f} p99 {t['compute_p99_us']:.0f} us, "
              f"bus wait p50 {t.get('bus_wait_p50_us') or 0:.0f} p99 "
              f"{t.get('bus_wait_p99_us') or 0:.0f} us, {t.get('phase_hops', 0)} phase hops"
              + (f", process CPU {run['cpu_per_cycle_us']:.0f} us/cycle"
                 if "cpu_per_cycle_us" in run else "")
              + (f", state {run['state_hz']:.1f} Hz, goals {run['goals_accepted']}/"
                 f"{run['goals_sent']} accepted" if run.get("state_hz") else ""))
    w = res.get("windows", {"error": "not run"})
    if "error" not in w:
        for name, values in w["lateness_us"].items():
            per = []
            for x in w["windows"]:
                if x["name"] == name:
                    per.append(f"{x['k1'] - x['k0']}/{x['logged']}")
            late = 100 * sum(1 for v in values if v > 10.0) / max(1, len(values))
            late100 = 100 * sum(1 for v in values if v > LATE_US) / max(1, len(values))
            ans = sorted(w.get("drives_answer_us", {}).get(name) or [float("nan")])
            print(f"  windows {name:<7} {len(values):>6} cycles logged, lateness p99 "
                  f"{p99_us(values) if values else float('nan'):.0f} us, max "
                  f"{max(values, default=float('nan')):.0f} us, {late:.2f} % later than 10 us, "
                  f"{late100:.3f} % later than {LATE_US:g} us "
                  f"(cycles/logged per window: {' '.join(per)}); the drives' answer (SYNC to "
                  f"the last TPDO1) p50 {ans[len(ans) // 2]:.0f} p99 "
                  f"{ans[math.ceil(0.99 * len(ans)) - 1]:.0f} us")
        print(f"  flood: {w.get('flood')}")
    print(f"lockstep: {res.get('lockstep')}")
    print(f"pointing: {res.get('pointing')}")
    if res.get("regression"):
        print(f"REGRESSION put back: {res['regression']}: {REGRESSIONS[res['regression']]}")


def test_bench_service_runs_without_a_stop(session: dict[str, Any]) -> None:
    """The figures below are a working loop's only if the service held or moved the gimbal the
    whole run (a quick stop leaves a loop with nothing to compute) and took the goals."""
    _need(session, "main", "windows")
    runs = [session[n] for n in ("main", "windows") if n in session]
    bad = []
    for run in runs:
        if "error" in run:
            bad.append(f"{run['tag']}: {run['error']}")
            continue
        st = run["status"]
        if st.get("state") not in ("holding", "moving") or st.get("faults"):
            bad.append(f"{run['tag']}: state {st.get('state')}, faults {st.get('faults')}, "
                       f"drives {st.get('drive_states')}")
        elif run["goals_accepted"] < 0.9 * run["goals_sent"]:
            bad.append(f"{run['tag']}: {run['goals_accepted']} of {run['goals_sent']} goals "
                       "accepted")
        elif run["exit_code"] != 0:
            bad.append(f"{run['tag']}: exit {run['exit_code']} after SIGTERM")
    print(f"\nBENCH service_runs_without_a_stop: {len(runs) - len(bad)} of {len(runs)} runs "
          "(budget all)")
    assert not bad, "; ".join(bad)


def test_bench_service_lateness_vs_cyclictest(session: dict[str, Any]) -> None:
    _need(session, "main")
    t, c = _timing(session["main"]), session["cyclictest"]
    check("service_lateness_vs_cyclictest", "p99", t["lateness_p99_us"], 1.5 * c["p99_us"],
          note=f"1.5 x cyclictest p99 {c['p99_us']:.0f} us, {c['cycles']} cycles, same "
               f"priority")


def test_bench_service_misses_vs_floor(session: dict[str, Any]) -> None:
    """Late cycles against the floor measured in the same run (issue [H] #24): a cycle that
    overran its period once each, a stall of the VM once (cyclictest, woken late, skips the
    periods it missed and counts one wake-up; the service's ``misses`` also counts every cycle
    a stall skipped, printed beside), at most the transport's own late round trips (udp_floor:
    a bare python-can ping-pong, same rate, priority and CPU) + cyclictest's late wake-ups
    (the OS's) + 0.05 % of the cycles (what the service's own path may add)."""
    _need(session, "main")
    t, c = _timing(session["main"]), session["cyclictest"]
    floor = session.get("transport", {})
    if "error" in floor or not floor:
        pytest.fail(f"the transport's floor was not measured: {floor.get('error')}")
    late = t["overruns"] + t["stalls"]
    budget = floor["slow"] + c["late"] + 0.0005 * t["cycles"]
    check("service_deadline_misses", "count", late, budget, unit="",
          note=f"udp floor's round trips over {floor['slow_us']} us {floor['slow']} + "
               f"cyclictest's wake-ups over 500 us {c['late']} + 0.05 % of {t['cycles']} "
               f"cycles; service: {t['overruns']} overruns + {t['stalls']} stalls (which "
               f"skipped {t['skipped']} cycles){_regression(session)}")


def test_bench_service_cpu_per_cycle(session: dict[str, Any]) -> None:
    """What a gimbal costs its gateway (issue [H] #24): the service's process CPU (every
    thread's user + system time from /proc/PID/stat over the loaded main run) per cycle,
    <= 250 us of each 1 ms period, in the run whose late cycles
    test_bench_service_misses_vs_floor budgets. The threads that took most printed beside."""
    _need(session, "main")
    run = session["main"]
    _timing(run)
    top = ", ".join(f"{name} {us:.0f}" for name, us in
                    (run.get("thread_cpu_per_cycle_us") or {}).items())
    floor = session.get("transport", {}).get("cpu_per_cycle_us", float("nan"))
    check("service_cpu_per_cycle", "mean", float(run["cpu_per_cycle_us"]), 250.0,
          note=f"{run['cycles_measured']} cycles; by thread (us/cycle): {top}; the udp "
               f"floor's pinger (1 frame out, 3 in, python-can only) {floor:.0f} us/cycle"
               f"{_regression(session)}")


def test_bench_service_compute_per_cycle(session: dict[str, Any]) -> None:
    _need(session, "main")
    t = _timing(session["main"])
    check("service_compute_per_cycle", "median", t["compute_p50_us"], 150.0)


def test_bench_service_exits_on_sigterm(session: dict[str, Any]) -> None:
    _need(session, "main")
    run = session["main"]
    _timing(run)
    print(f"\nBENCH service_sigterm: exit {run['exit_code']} after {run['exit_s']:.2f} s "
          f"(budget exit 0 within 2 s)")
    assert run["exit_code"] == 0 and run["exit_s"] <= 2.0


def _extra_late(w: dict[str, Any], name: str) -> tuple[float, str]:
    """The extra fraction (%) of the ``name`` windows' cycles later than ``LATE_US`` against
    the quiet windows', each pooled over its windows (>= ``MIN_PAIRS`` of each, interleaved in
    one run); and how it came about, for the note."""
    pairs = min(sum(1 for x in w["windows"] if x["name"] == n) for n in ("quiet", name))
    assert pairs >= MIN_PAIRS, f"{pairs} quiet / {name} window pairs, need {MIN_PAIRS}"
    q, o = w["lateness_us"]["quiet"], w["lateness_us"][name]
    lq, lo = sum(1 for v in q if v > LATE_US), sum(1 for v in o if v > LATE_US)
    extra = 100.0 * (lo / len(o) - lq / len(q))
    return extra, (f"{name} {lo} of {len(o)} cycles later than {LATE_US:g} us, quiet {lq} of "
                   f"{len(q)}; {pairs} pairs of {WINDOW_S:g} s windows, interleaved, pooled")


def test_bench_service_load_moves_lateness_little(session: dict[str, Any]) -> None:
    """A goal every 100 ms and ``state`` at 50 Hz add at most 0.2 % of the cycles later than
    100 us against quiet (the windows of one run; not a p99 ratio: p99 sits in the
    histograms' first bin when the host is calm)."""
    _need(session, "windows")
    w = _windows(session)
    assert w["state_hz"] >= 45.0, f"state at {w['state_hz']:.1f} Hz in the loaded windows"
    extra, how = _extra_late(w, "loaded")
    check("service_late_cycles_loaded_vs_quiet", "extra", extra, 0.2, unit="% of the cycles",
          note=how + _regression(session))


def test_bench_service_goal_flood_moves_lateness_little(session: dict[str, Any]) -> None:
    """Issues [D], [H] #24: a flood of 10,000 goal puts/s (its own process) adds at most
    0.2 % of the cycles later than 100 us against quiet, pooled over >= 6 interleaved quiet /
    flooded window pairs of one run (not a p99 ratio: p99 sits in the histograms' first bin
    when the host is calm, where any ratio is one bin)."""
    _need(session, "windows")
    w = _windows(session)
    flood = w.get("flood") or []
    rate = json.loads(flood[-1]).get("rate", 0) if flood else 0
    assert rate >= 9000, f"the flood ran at {rate}/s, not 10,000/s: {flood}"
    extra, how = _extra_late(w, "flood")
    check("service_late_cycles_flood_vs_quiet", "extra", extra, 0.2, unit="% of the cycles",
          note=f"{how}; flood {rate}/s{_regression(session)}")


def test_bench_service_pointing_vs_lockstep(session: dict[str, Any]) -> None:
    """What a user sees (issue [H] #24): the goals of tests/bench/pointing.toml through
    ``gimbal-rt run`` against the emulator process and through ``sim --bus external`` in
    lockstep; the pointing error RMS in real time <= 0.6 x lockstep (both from their logs, by
    tests/helpers/pointing.py's kinematics, from the first goal's acceptance). Lockstep is the
    worse of the two on this scenario: its hold hunts by about 1 mrad on link 2 (the torque
    quantum against the integrators; the busless sim alike, 0.0056-0.0136 deg with the goals'
    start), which the real-time run's jitter breaks up. 0.6 x is about twice the measured
    ratio, and a bridge on the observer's position (the FTC takes the model's error for
    sensor faults) fails it (docs/benchmarks.md "The pointing budget")."""
    _need(session, "pointing")
    pt = session["pointing"]
    if "error" in pt:
        pytest.fail(f"pointing: {pt['error']}")
    if pt["state"] not in ("holding", "moving") or pt["faults"]:
        pytest.fail(f"pointing: the service stopped (state {pt['state']}, faults "
                    f"{pt['faults']}): {pt}")
    rt, ls = pt["realtime"], pt["lockstep"]
    # the same goal sequence only if the service took every goal (each a command query)
    assert pt["goals_accepted"] == pt["goals_sent"], (
        f"pointing: {pt['goals_accepted']} of {pt['goals_sent']} goals accepted: "
        f"{pt['refusals']}")
    assert ls["missing"] == 0, f"the lockstep log lacks {ls['missing']} cycles"
    assert rt["missing"] <= 0.01 * (rt["cycles"] + rt["missing"]), rt  # the log kept up
    check("service_pointing_vs_lockstep", "rms", rt["rms_deg"], 0.6 * ls["rms_deg"],
          unit="deg", note=f"0.6 x lockstep {ls['rms_deg']:.5f} deg (sim's own summary "
                           f"{pt['sim_summary_rms_deg']:.5f}); max {rt['max_deg']:.4f} vs "
                           f"{ls['max_deg']:.4f} deg over {rt['cycles']} cycles; the run's "
                           f"timing {pt['timing']}{_regression(session)}")


def test_bench_sim_external_lockstep(session: dict[str, Any]) -> None:
    _need(session, "lockstep")
    ls = session["lockstep"]
    if "error" in ls:
        pytest.fail(f"lockstep sim --bus external: {ls['error']}")
    print(f"\nlockstep {SCENARIO}: {ls['cycles']} cycles, pointing error RMS "
          f"{ls['pointing_rms_deg']} deg")
    assert ls["cycles"] == round(ls["duration_s"] * 1000), ls  # the whole run, not a stop
    check("sim_external_lockstep", "run", float(ls["realtime_factor"]), 3.0,
          unit="x real time", higher_is_better=True, note=SCENARIO)
