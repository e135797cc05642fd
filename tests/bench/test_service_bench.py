"""The service loop in real time (issue [R]): `gimbal-rt run` against a `drive-emulator`
process on udp_multicast, both in one private network namespace (``unshare -n`` as root:
SCHED_FIFO and mlockall permitted), measured against cyclictest run right before in the same
namespace, same priority (the service's configured one), same number of cycles.

Budgets (issue [R]), the figures from the service's own ``status`` (docs/design.md "zenoh"):

- main run, 60 s, loaded (a goal every 100 ms, ``state`` subscribed at 50 Hz): wake-up
  lateness p99 <= 1.5 x cyclictest's p99; deadline misses (overruns, and a stall once, as
  cyclictest counts a late wake-up once) <= cyclictest's wake-ups later than 500 us (printed
  beside: the transport's own floor, udp_floor.py); compute per cycle (TPDOs in -> RPDOs out)
  median <= 150 us; SIGTERM -> exit 0 in 2 s;
- a goal every 100 ms and state at 50 Hz move lateness p99 by <= 10 % against quiet: in one
  service run (rt_service.py, 3.), quiet, loaded and flooded windows rotated over ``ROUNDS``
  rounds, every cycle's lateness from the service's log, pooled per setting: loaded p99 <=
  1.1 x quiet p99 + 1 us (the histograms' resolution: the spinning clock keeps p99 at a few
  us when the host is calm, where 10 % is below one bin);
- a flood of 10,000 goal puts/s (tests/reliability/flood.py, its own process; issue [D]) moves
  lateness p99 by <= 20 % against quiet, the same windows: flooded p99 <= 1.2 x quiet + 1 us;
- every run holds or moves the gimbal to its end (no quick stop) and takes >= 90 % of the goals;
- ``sim --bus external`` in lockstep against a ``drive-emulator --scenario`` process: >= 3 x
  real time.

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
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from budget import check
from rt import ensure_cyclictest, in_netns

ROOT = Path(__file__).resolve().parents[2]
SESSION = Path(__file__).resolve().with_name("rt_service.py")
MAIN_S = 60.0
WINDOW_S = 5.0
ROUNDS = 6
SCENARIO = "scenarios/table-4-2.toml"


def _priority() -> int:
    """The SCHED_FIFO priority the shipped configuration gives the cycle (cyclictest's too)."""
    with open(ROOT / "deploy" / "gimbal-rt.toml", "rb") as f:
        return int(tomllib.load(f).get("realtime", {}).get("priority", 80))


@pytest.fixture(scope="module")
def session(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    ensure_cyclictest()
    plan = {"main_s": MAIN_S, "window_s": WINDOW_S, "rounds": ROUNDS, "priority": _priority(),
            "scenario": SCENARIO}
    path = tmp_path_factory.mktemp("service-bench") / "plan.json"
    path.write_text(json.dumps(plan))
    r = subprocess.run(in_netns([sys.executable, str(SESSION), str(path)]), cwd=ROOT,
                       capture_output=True, text=True,
                       timeout=360 + 4 * MAIN_S + 3 * ROUNDS * (WINDOW_S + 2))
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
    c = res["cyclictest"]
    print(f"\n{'':<14}{'cycles':>8}{'p50 us':>9}{'p99 us':>9}{'max us':>10}{'misses':>8}")
    print(f"{'cyclictest':<14}{c['cycles']:>8}{c['p50_us']:>9.0f}{c['p99_us']:>9.0f}"
          f"{c['max_us']:>10.0f}{c['late']:>8}   (misses: wake-ups > 500 us)")
    f = res.get("transport", {})
    if "error" in f:
        print(f"{'udp floor':<14}error: {f['error']}")
    elif f:
        print(f"{'udp floor':<14}{f['cycles']:>8}{f['p50_us']:>9.0f}{f['p99_us']:>9.0f}"
              f"{f['max_us']:>10.0f}{f['slow']:>8}   (round trip ping -> 3 frames, python-can "
              f"only; misses: > {f['slow_us']} us, {f['lost']} lost)")
    for run in (res["main"], res["windows"]):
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
    w = res["windows"]
    if "error" not in w:
        for name, values in w["lateness_us"].items():
            per = []
            for x in w["windows"]:
                if x["name"] == name:
                    per.append(f"{x['k1'] - x['k0']}/{x['logged']}")
            late = 100 * sum(1 for v in values if v > 10.0) / max(1, len(values))
            ans = sorted(w.get("drives_answer_us", {}).get(name) or [float("nan")])
            print(f"  windows {name:<7} {len(values):>6} cycles logged, lateness p99 "
                  f"{p99_us(values) if values else float('nan'):.0f} us, max "
                  f"{max(values, default=float('nan')):.0f} us, {late:.2f} % later than 10 us "
                  f"(cycles/logged per window: {' '.join(per)}); the drives' answer (SYNC to "
                  f"the last TPDO1) p50 {ans[len(ans) // 2]:.0f} p99 "
                  f"{ans[math.ceil(0.99 * len(ans)) - 1]:.0f} us")
        print(f"  flood: {w.get('flood')}")
    print(f"lockstep: {res['lockstep']}")


def test_bench_service_runs_without_a_stop(session: dict[str, Any]) -> None:
    """The figures below are a working loop's only if the service held or moved the gimbal the
    whole run (a quick stop leaves a loop with nothing to compute) and took the goals."""
    runs = [session["main"], session["windows"]]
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
    t, c = _timing(session["main"]), session["cyclictest"]
    check("service_lateness_vs_cyclictest", "p99", t["lateness_p99_us"], 1.5 * c["p99_us"],
          note=f"1.5 x cyclictest p99 {c['p99_us']:.0f} us, {c['cycles']} cycles, same "
               f"priority")


def test_bench_service_misses_vs_cyclictest(session: dict[str, Any]) -> None:
    """Late cycles counted as cyclictest counts its late wake-ups: a cycle that overran its
    period once each, a stall of the VM once (cyclictest, woken late, skips the periods it
    missed and counts one wake-up; the service's ``misses`` also counts every cycle a stall
    skipped, printed beside)."""
    t, c = _timing(session["main"]), session["cyclictest"]
    late = t["overruns"] + t["stalls"]
    floor = session.get("transport", {})
    check("service_deadline_misses", "count", late, c["late"], unit="",
          note=f"cyclictest's wake-ups later than 500 us; service: {t['overruns']} overruns + "
               f"{t['stalls']} stalls (which skipped {t['skipped']} cycles); the transport's "
               f"own round trips over {floor.get('slow_us')} us in as many cycles: "
               f"{floor.get('slow', floor.get('error'))}")


def test_bench_service_compute_per_cycle(session: dict[str, Any]) -> None:
    t = _timing(session["main"])
    check("service_compute_per_cycle", "median", t["compute_p50_us"], 150.0)


def test_bench_service_exits_on_sigterm(session: dict[str, Any]) -> None:
    run = session["main"]
    _timing(run)
    print(f"\nBENCH service_sigterm: exit {run['exit_code']} after {run['exit_s']:.2f} s "
          f"(budget exit 0 within 2 s)")
    assert run["exit_code"] == 0 and run["exit_s"] <= 2.0


def test_bench_service_load_moves_lateness_little(session: dict[str, Any]) -> None:
    w = _windows(session)
    assert w["state_hz"] >= 45.0, f"state at {w['state_hz']:.1f} Hz in the loaded windows"
    q, ld = p99_us(w["lateness_us"]["quiet"]), p99_us(w["lateness_us"]["loaded"])
    check("service_lateness_loaded_vs_quiet", "p99", ld, 1.1 * q + 1.0,
          note=f"1.1 x quiet p99 {q:.0f} us + 1 us; {ROUNDS} windows of {WINDOW_S:g} s each, "
               "pooled, one run")


def test_bench_service_goal_flood_moves_lateness_little(session: dict[str, Any]) -> None:
    """Issue [D]: a flood of 10,000 goal puts/s (its own process) moves lateness p99 by
    <= 20 % against quiet (+ 1 us, the histograms' resolution): the windows of one run."""
    w = _windows(session)
    flood = w.get("flood") or []
    rate = json.loads(flood[-1]).get("rate", 0) if flood else 0
    assert rate >= 9000, f"the flood ran at {rate}/s, not 10,000/s: {flood}"
    q, fl = p99_us(w["lateness_us"]["quiet"]), p99_us(w["lateness_us"]["flood"])
    check("service_lateness_flood_vs_quiet", "p99", fl, 1.2 * q + 1.0,
          note=f"1.2 x quiet p99 {q:.0f} us + 1 us; {ROUNDS} windows of {WINDOW_S:g} s each, "
               f"pooled, one run; flood {rate}/s")


def test_bench_sim_external_lockstep(session: dict[str, Any]) -> None:
    ls = session["lockstep"]
    if "error" in ls:
        pytest.fail(f"lockstep sim --bus external: {ls['error']}")
    print(f"\nlockstep {SCENARIO}: {ls['cycles']} cycles, pointing error RMS "
          f"{ls['pointing_rms_deg']} deg")
    assert ls["cycles"] == round(ls["duration_s"] * 1000), ls  # the whole run, not a stop
    check("sim_external_lockstep", "run", float(ls["realtime_factor"]), 3.0,
          unit="x real time", higher_is_better=True, note=SCENARIO)
