"""MCAP log timing (issue [L]), run by `make bench` only.

Budgets (issue [L]):
- `replay --verify` of a 45 s run <= 5 s; `report` of the same <= 20 s (CPU time of this
  process, load-scaled, as tests/bench/budget.py says). Printed: the log's size per hour
  (simulation over the embedded fieldbus: every cycle, every bus frame, /tf at 50 Hz), which
  is what the service writes per hour at 1 kHz.
- The service with logging against without, in one benchmark run: wake-up lateness p99 within
  10 % (+ 1 us, the histograms' resolution: with the spinning clock and the PM QoS hold p99 is
  a few us, where 10 % is below one bin), 0 records dropped over 10 minutes at 1 kHz. The
  session (this file run as a script, ``python test_log_bench.py PLAN.json``, inside one
  private network namespace, ``unshare -n`` as root so that SCHED_FIFO and mlockall are
  permitted): ``drive-emulator`` + ``gimbal-rt run``
  on udp_multicast, fresh processes per run, ``PAIRS`` pairs of runs of ``PAIR_S`` s with the
  log on and off, interleaved (on/off, then off/on: the VM's stalls and drifts fall on both
  settings), then one run of ``DROP_S`` s with the log on, whose dropped records are counted
  (the ``log_dropped`` events the writer logs, and /gimbal/cycle messages against the cycles
  the service ran). Lateness is the service's own (``status`` timing since its start). The
  durations may be shortened for a quick look: GIMBAL_BENCH_LOG_PAIRS, GIMBAL_BENCH_LOG_PAIR_S,
  GIMBAL_BENCH_LOG_DROP_S (the defaults are the issue's: 4 x 60 s per setting, 600 s).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import pytest
from budget import Load, check

from gimbal_rt.log.replay import replay
from gimbal_rt.log.report import write_report
from gimbal_rt.log.simlog import run_scenario_logged
from gimbal_rt.sim.scenario import load_scenario

SCENARIOS = Path(__file__).resolve().parents[2] / "scenarios"
REPLAY_S = 5.0
REPORT_S = 20.0
LATENESS_RATIO = 1.10  # issue [L]: lateness p99 with the log within 10 % of without
PAIRS = int(os.environ.get("GIMBAL_BENCH_LOG_PAIRS", "4"))
PAIR_S = float(os.environ.get("GIMBAL_BENCH_LOG_PAIR_S", "60"))
DROP_S = float(os.environ.get("GIMBAL_BENCH_LOG_DROP_S", "600"))
CHANNEL = "239.74.163.9"  # udp_multicast group inside the private namespace
READY_S = 180.0  # s for `gimbal-rt run` to be ready (imports and boot on a loaded VM)


@pytest.fixture(scope="module")
def log45(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The thesis' Table 4.2 path with the faults, first 45 s, on the embedded fieldbus."""
    tmp = tmp_path_factory.mktemp("bench")
    text = (SCENARIOS / "table-4-2-faults-ftc.toml").read_text().replace(
        "duration = 50.0", "duration = 45.0")
    assert "duration = 45.0" in text
    (tmp / "s.toml").write_text(text)
    out = tmp / "run45.mcap"
    run_scenario_logged(load_scenario(tmp / "s.toml"), bus=True, out=out, record=False)
    size = out.stat().st_size
    print(f"\nBENCH log_size: {size / 1e6:.2f} MB for 45 s -> {size / 45 * 3600 / 1e9:.2f} GB "
          "per hour (1 kHz cycles + bus frames + /tf 50 Hz, zstd)", flush=True)
    return out


def _cpu(fn: object) -> float:
    t0 = time.process_time()
    fn()  # type: ignore[operator]
    return time.process_time() - t0


def test_replay_verify_45s(log45: Path) -> None:
    load = Load()
    load.sample()
    s = _cpu(lambda: replay(log45, verify=True))
    load.sample()
    check("replay_verify_45s", "cpu", s, REPLAY_S, load, unit="s")


def test_report_45s(log45: Path, tmp_path: Path) -> None:
    load = Load()
    load.sample()
    s = _cpu(lambda: write_report(log45, tmp_path / "rep"))
    load.sample()
    check("report_45s", "cpu", s, REPORT_S, load, unit="s")


# ------------------------------------------------------------------ service: log on vs off
def _config(run_dir: Path, logging: bool, priority: int) -> Path:
    """The shipped defaults but for the bus, the log folder / switch and the priority."""
    from rt_service import ENDPOINT, GIMBAL

    path = run_dir / "gimbal-rt.toml"
    path.write_text(f'id = "{GIMBAL}"\n[bus]\ninterface = "udp_multicast"\n'
                    f'channel = "{CHANNEL}"\n[zenoh]\nlisten = ["{ENDPOINT}"]\n'
                    f'[log]\nenabled = {str(logging).lower()}\n'
                    f'directory = "{run_dir / "log"}"\n[realtime]\npriority = {priority}\n'
                    # What is measured is the loop's wake-up and the log; a drive stop would
                    # end the run. On this shared VM the emulator (a normal process) can miss
                    # 3 TPDO1s in a row, so only a dead emulator may stop the service here
                    # (as in tests/test_service_e2e.py).
                    '[health]\nmissed_tpdo = 50\noverruns = 0\n'
                    '[fieldbus]\nsync_watchdog = false\n')
    return path


def _log_counts(folder: Path) -> dict[str, int]:
    """/gimbal/cycle messages (from the files' summaries) and records the writer reported
    dropped (its ``log_dropped`` events), over every file of the run (mcap's own reader)."""
    from mcap.reader import make_reader

    cycles = dropped = files = 0
    for path in sorted(folder.glob("*.mcap")):
        files += 1
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None and summary.statistics is not None, path
            ids = {c.id for c in summary.channels.values() if c.topic == "/gimbal/cycle"}
            cycles += sum(n for cid, n in summary.statistics.channel_message_counts.items()
                          if cid in ids)
            for _s, _c, m in reader.iter_messages(topics=["/gimbal/events"]):
                ev = json.loads(m.data)
                if ev.get("kind") == "log_dropped":
                    dropped += int(ev.get("data", {}).get("n", 0))
    return {"files": files, "logged_cycles": cycles, "dropped": dropped}


def service_log_run(tmp: Path, seconds: float, logging: bool, tag: str, priority: int
                    ) -> dict[str, Any]:
    """drive-emulator + `gimbal-rt run` for ``seconds`` after ready; the service's timing;
    with the log, what it holds. What went wrong as ``error`` (the session goes on)."""
    from rt_service import query_status, service_rig

    run_dir = tmp / tag
    run_dir.mkdir()
    try:
        # The drives are hardware on the gateway; here a process, given SCHED_FIFO below the
        # service's loop so that the VM's other load does not make it late.
        with service_rig(run_dir, tag, CHANNEL, _config(run_dir, logging, priority),
                         priority - 10, READY_S) as rig:
            assert rig.session is not None
            load0 = os.getloadavg()[0]
            time.sleep(seconds)
            status = query_status(rig.session)
            rc, _took = rig.stop()
        out: dict[str, Any] = {"tag": tag, "logging": logging, "seconds": seconds,
                               "timing": status.get("timing", {}), "k": status.get("k"),
                               "state": status.get("state"), "exit_code": rc,
                               "loadavg": [round(load0, 1), round(os.getloadavg()[0], 1)]}
        if logging:
            out.update(_log_counts(run_dir / "log"))
        return out
    except Exception as exc:
        return {"tag": tag, "logging": logging, "error": f"{type(exc).__name__}: {exc}"}


def log_session(plan: dict[str, Any]) -> dict[str, Any]:
    """The whole comparison (see the module docstring), in the namespace."""
    prio = int(plan["priority"])
    out: dict[str, Any] = {"plan": plan, "pairs": []}
    with tempfile.TemporaryDirectory(prefix="gimbal-logbench-") as d:
        tmp = Path(d)
        for i in range(int(plan["pairs"])):
            order = (True, False) if i % 2 == 0 else (False, True)
            out["pairs"].append([service_log_run(tmp, plan["pair_s"], on,
                                                 f"{'on' if on else 'off'}{i}", prio)
                                 for on in order])
        out["long"] = service_log_run(tmp, plan["drop_s"], True, "long", prio)
    return out


@pytest.fixture(scope="module")
def log_vs_nolog(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    import tomllib

    from rt import in_netns

    with open(Path(__file__).resolve().parents[2] / "deploy" / "gimbal-rt.toml", "rb") as f:
        prio = int(tomllib.load(f).get("realtime", {}).get("priority", 80))
    plan = {"pairs": PAIRS, "pair_s": PAIR_S, "drop_s": DROP_S, "priority": prio}
    path = tmp_path_factory.mktemp("log-bench") / "plan.json"
    path.write_text(json.dumps(plan))
    r = subprocess.run(in_netns([sys.executable, __file__, str(path)]),
                       cwd=Path(__file__).resolve().parents[2], capture_output=True, text=True,
                       timeout=300 + (2 * PAIRS + 1) * (READY_S + 20) + 2 * PAIRS * PAIR_S
                       + DROP_S)
    lines = r.stdout.strip().splitlines()
    if r.returncode != 0 or not lines:
        pytest.fail(f"log bench session failed (exit {r.returncode}): "
                    + " | ".join(r.stderr.strip().splitlines()[-5:]))
    res: dict[str, Any] = json.loads(lines[-1])
    runs = [run for pair in res["pairs"] for run in pair] + [res["long"]]
    for run in runs:
        t = run.get("timing", {})
        print(f"\nBENCH log_service {run['tag']:>5}: "
              + (run["error"] if "error" in run else
                 f"lateness p50/p99/max {t.get('lateness_p50_us')}/{t.get('lateness_p99_us')}/"
                 f"{t.get('lateness_max_us')} us, misses {t.get('misses')} of "
                 f"{t.get('cycles')} cycles, compute p99 {t.get('compute_p99_us')} us, "
                 f"load average {run.get('loadavg')}"
                 + (f", logged {run['logged_cycles']} cycles in {run['files']} file(s), "
                    f"dropped {run['dropped']}" if run.get("logging") else "")), flush=True)
    return res


def _p99s(res: dict[str, Any], logging: bool) -> list[float]:
    return [float(run["timing"]["lateness_p99_us"]) for pair in res["pairs"] for run in pair
            if run.get("logging") is logging and "error" not in run]


def test_service_lateness_with_log_within_10_percent(log_vs_nolog: dict[str, Any]) -> None:
    res = log_vs_nolog
    errors = [run for pair in res["pairs"] for run in pair if "error" in run
              or run.get("exit_code") != 0]
    assert not errors, errors
    on, off = _p99s(res, True), _p99s(res, False)
    med_on, med_off = statistics.median(on), statistics.median(off)
    budget = LATENESS_RATIO * med_off + 1.0
    print(f"\nBENCH log_service lateness p99 median: log on {med_on:.1f} us {on}, off "
          f"{med_off:.1f} us {off}: ratio {med_on / max(med_off, 1.0):.3f} (budget "
          f"{LATENESS_RATIO} x off + 1 us = {budget:.1f} us)", flush=True)
    assert med_on <= budget, (on, off)


def test_service_log_drops_nothing(log_vs_nolog: dict[str, Any]) -> None:
    long = log_vs_nolog["long"]
    assert "error" not in long and long["exit_code"] == 0, long
    print(f"\nBENCH log_service long run: {long['seconds']:.0f} s, {long['k']} cycles at the "
          f"status query, {long['logged_cycles']} logged, {long['dropped']} dropped", flush=True)
    assert long["dropped"] == 0, long
    assert long["logged_cycles"] >= long["k"], long  # every cycle run is in the log
    for pair in log_vs_nolog["pairs"]:
        for run in pair:
            if run.get("logging"):
                assert run["dropped"] == 0, run


if __name__ == "__main__":
    print(json.dumps(log_session(json.loads(Path(sys.argv[1]).read_text()))))
