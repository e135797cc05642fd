"""The soak benchmark (issue [H] "Bounded memory"; ``make soak``, not part of ``make bench``:
pytest collects ``test_*.py`` only, and this file is run as a script).

``python tests/bench/soak.py`` (as root) re-runs itself in a private, loopback-only network
namespace (``unshare -n``: SCHED_FIFO and mlockall permitted; rt.in_netns) and there runs, for
``SOAK_S`` seconds (environment; default 3600), the drive emulator and ``gimbal-rt run`` on
udp_multicast as the service benchmark does (rt_service.service_rig: the installed settings,
the cycle alone on the last CPU, the emulator one priority below), loaded as its main run (a
goal every 100 ms, ``state`` and ``events`` subscribed: rt_service.Load). Knows the service
only by its command line, its documented zenoh keys and its MCAP log.

Prints the service process' RSS every ``SAMPLE_S`` (the curve; its children, the log writer's
process, beside it) and asserts:

- RSS stays within 5 MB of its value after the warm-up (``WARMUP_S``, or a tenth of a shorter
  run) until the end;
- RSS <= 200 MiB throughout;
- the loop worked to the end: the gimbal holding or moving, no fault, >= 90 % of the goals
  taken (a faulted loop computes little, and its memory and lateness are not a working one's);
- lateness p99 over the last 10 minutes <= 1.2 x the first 10 after the warm-up (every cycle's
  ``lateness_us`` from the log's ``/gimbal/cycle``, pooled by the cycle numbers ``status``
  gave at the windows' edges). A run shorter than 20 minutes plus the warm-up compares its
  first and last halves instead (each window is printed).

Exit 0: every budget held; 1: one failed (the line says which); 2: bad ``SOAK_S``, not root.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from pathlib import Path
from typing import Any

BENCH = Path(__file__).resolve().parent
ROOT = BENCH.parents[1]
INNER = "GIMBAL_SOAK_INNER"  # set on the run inside the namespace
DEFAULT_S = 3600.0
MIN_S = 120.0  # a warm-up and two windows of a few minutes' cycles at least
SAMPLE_S = 60.0  # the RSS curve's spacing (a tenth of a shorter run)
WARMUP_S = 60.0
WINDOW_S = 600.0
RSS_DRIFT_MB = 5.0  # MB = 1e6 bytes, the figure
RSS_MAX_MIB = 200.0
P99_RATIO = 1.2
CHANNEL = "239.74.163.10"
READY_S = 90.0  # s to the ready line: the drives boot over a bus a loaded VM delays
#: TPDO1s missing in a row before a stop: the config's largest. This VM stalls for tens of ms
#: now and then (docs/benchmarks.md "Soak"), and the benchmark's 50 stops the loop within an
#: hour; the soak measures an hour of a working loop, the stops are tested elsewhere
#: (rt_service.service_config).
MISSED_TPDO = 1000
GOALS_TAKEN = 0.9  # of the goals sent, at least: the loop worked to the end


def soak_seconds(env: dict[str, str]) -> float:
    """``SOAK_S`` from ``env``, validated (ValueError names what was wrong)."""
    text = env.get("SOAK_S", "").strip()
    if not text:
        return DEFAULT_S
    try:
        s = float(text)
    except ValueError:
        raise ValueError(f"SOAK_S: expected seconds (a number), got {text!r}") from None
    if not MIN_S <= s <= 7 * 86400:
        raise ValueError(f"SOAK_S: expected {MIN_S:g} s to 7 days, got {text!r}")
    return s


def rss_mib(pid: int) -> float:
    """A process' resident set (VmRSS), MiB."""
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return 0.0


def children_rss_mib(pid: int) -> float:
    total = 0.0
    for task in Path(f"/proc/{pid}/task").iterdir():
        try:
            kids = (task / "children").read_text().split()
        except OSError:
            continue
        for kid in kids:
            try:
                total += rss_mib(int(kid))
            except OSError:
                pass  # it exited meanwhile
    return total


def _priority() -> int:
    with open(ROOT / "deploy" / "gimbal-rt.toml", "rb") as f:
        return int(tomllib.load(f).get("realtime", {}).get("priority", 80))


def log_lateness(folder: Path, windows: dict[str, tuple[int, int]]
                 ) -> tuple[dict[str, list[float]], list[str]]:
    """Every logged cycle's ``lateness_us`` in each window [k0, k1), by the row's cycle, read
    front to back (a file whose end is not written is read up to it); what each file held
    or where it ended early, for the printout."""
    from mcap.reader import NonSeekingReader

    out: dict[str, list[float]] = {name: [] for name in windows}
    files: list[str] = []
    for path in sorted(folder.glob("*.mcap")):
        rows, why = 0, "whole"
        with open(path, "rb") as f:
            try:
                for _s, c, msg in NonSeekingReader(f).iter_messages():
                    if c.topic != "/gimbal/cycle":
                        continue
                    row = json.loads(msg.data)
                    rows += 1
                    k, late = int(row["cycle"]), row["lateness_us"]
                    if late is None:
                        continue
                    for name, (k0, k1) in windows.items():
                        if k0 <= k < k1:
                            out[name].append(float(late))
            except Exception as exc:  # a file cut short: what came before it still counts
                why = f"ends early ({type(exc).__name__})"
        files.append(f"{path.name} {path.stat().st_size / 1e6:.1f} MB {rows} rows {why}")
    return out, files


def session(seconds: float) -> dict[str, Any]:
    """The soak itself (module docstring); every figure, and the budgets' verdicts."""
    sys.path.insert(0, str(BENCH))
    import rt_service as rs
    from budget import percentile

    os.sched_setaffinity(0, rs.OTHER_CPUS)  # as rt_service.main: the load stands for others
    warmup = min(WARMUP_S, seconds / 10)
    window = min(WINDOW_S, (seconds - warmup) / 2)
    sample = min(SAMPLE_S, seconds / 10)
    prio = _priority()
    with tempfile.TemporaryDirectory(prefix="gimbal-soak-") as d:
        tmp = Path(d)
        config = rs.service_config(tmp, CHANNEL, prio, missed_tpdo=MISSED_TPDO)
        with rs.service_rig(tmp, "soak", CHANNEL, config, prio - 1, ready_s=READY_S) as rig:
            assert rig.session is not None
            pid = rig.svc.p.pid
            load = rs.Load(rig.session)
            worker = threading.Thread(target=load.run, args=(seconds,), daemon=True)
            t0 = time.monotonic()
            k_start = int(rs.query_status(rig.session)["k"])
            worker.start()
            edges = {"first": (t0 + warmup, t0 + warmup + window),
                     "last": (t0 + seconds - window, t0 + seconds)}
            ks: dict[str, list[int]] = {"first": [], "last": []}
            curve: list[tuple[float, float, float]] = []
            next_sample = t0
            marks = sorted((t, name) for name, pair in edges.items() for t in pair)
            while worker.is_alive() or marks:
                now = time.monotonic()
                if marks and now >= marks[0][0] - 0.05:
                    _t, name = marks.pop(0)
                    ks[name].append(int(rs.query_status(rig.session)["k"]))
                    continue
                if now >= next_sample:
                    point = (now - t0, rss_mib(pid), children_rss_mib(pid))
                    curve.append(point)
                    print(f"SOAK t {point[0]:7.1f} s: RSS {point[1]:7.1f} MiB (children "
                          f"{point[2]:.1f} MiB)", flush=True)
                    next_sample += sample
                if not worker.is_alive() and not marks:
                    break
                wake = min([next_sample] + [m[0] for m in marks[:1]])
                time.sleep(max(0.01, min(1.0, wake - time.monotonic())))
            worker.join()
            end = (time.monotonic() - t0, rss_mib(pid), children_rss_mib(pid))
            curve.append(end)
            status = rs.query_status(rig.session)
            rc, took = rig.stop()
        windows = {name: (k[0], k[1]) for name, k in ks.items()}
        late, files = log_lateness(tmp / "log", windows)
    after = [c for c in curve if c[0] >= warmup]
    warm = after[0][1]
    p99 = {name: percentile(v, 99) if v else None for name, v in late.items()}
    return {"seconds": seconds, "warmup_s": warmup, "window_s": window, "k_start": k_start,
            "curve": curve, "rss_warm_mib": warm, "rss_end_mib": end[1],
            "rss_max_mib": max(c[1] for c in curve),
            "rss_drift_mb": max(abs(c[1] - warm) for c in after) * 1.048576,
            "windows": windows, "window_cycles": {n: len(v) for n, v in late.items()},
            "lateness_p99_us": p99,
            "lateness_p50_us": {n: percentile(v, 50) if v else None for n, v in late.items()},
            "log_files": files, "timing": status.get("timing"), "state": status.get("state"),
            "faults": status.get("faults"),
            "stops": [e for e in load.events if e.get("kind") == "quick_stop"][:3],
            **load.figures(), "exit_code": rc, "exit_s": took}


def verdicts(res: dict[str, Any]) -> list[tuple[str, bool]]:
    """Each budget's line and whether it held."""
    p99 = res["lateness_p99_us"]
    first, last = p99["first"], p99["last"]
    ok_p99 = first is not None and last is not None and last <= P99_RATIO * first
    taken = res["goals_accepted"] >= GOALS_TAKEN * res["goals_sent"]
    return [
        (f"BENCH soak_loop_worked: state {res['state']} at the end, faults {res['faults']}, "
         f"{res['goals_accepted']} of {res['goals_sent']} goals accepted (budget holding or "
         f"moving, no fault, >= {GOALS_TAKEN:.0%}); the first stops: {res['stops']}",
         res["state"] in ("holding", "moving") and not res["faults"] and taken),
        (f"BENCH soak_rss_drift: {res['rss_drift_mb']:.2f} MB from {res['rss_warm_mib']:.1f} "
         f"MiB after the warm-up (budget {RSS_DRIFT_MB:g} MB)",
         res["rss_drift_mb"] <= RSS_DRIFT_MB),
        (f"BENCH soak_rss_max: {res['rss_max_mib']:.1f} MiB (budget {RSS_MAX_MIB:g} MiB)",
         res["rss_max_mib"] <= RSS_MAX_MIB),
        (f"BENCH soak_lateness_p99: last {last} us vs first {first} us "
         f"(budget {P99_RATIO:g} x first; {res['window_s']:.0f} s windows, "
         f"{res['window_cycles']['first']} / {res['window_cycles']['last']} cycles)", ok_p99),
    ]


def inner() -> int:
    seconds = soak_seconds(dict(os.environ))
    res = session(seconds)
    print("SOAK " + json.dumps({k: v for k, v in res.items() if k != "curve"}), flush=True)
    held = True
    for line, ok in verdicts(res):
        print(line + ("" if ok else "  FAILED"), flush=True)
        held = held and ok
    return 0 if held else 1


def outer() -> int:
    try:
        seconds = soak_seconds(dict(os.environ))
    except ValueError as exc:
        print(f"soak: {exc}", file=sys.stderr)
        return 2
    if os.geteuid() != 0:
        print("soak: needs root (unshare -n, SCHED_FIFO, mlockall): run `make soak` as root",
              file=sys.stderr)
        return 2
    sys.path.insert(0, str(BENCH))
    from rt import in_netns

    print(f"soak: {seconds:g} s (SOAK_S), the RSS every {min(SAMPLE_S, seconds / 10):g} s",
          flush=True)
    env = {**os.environ, INNER: "1", "PYTHONPATH": str(ROOT)}
    return subprocess.run(in_netns([sys.executable, str(Path(__file__).resolve())]),
                          cwd=ROOT, env=env).returncode


if __name__ == "__main__":
    sys.exit(inner() if os.environ.get(INNER) else outer())
