"""The fault campaign's runner: one row per fault, figures in JSON and a Markdown table.

Owns the list of faults (:data:`FAULTS`: what is injected, through which real path, what the
row must show) and running those whose injector needs nothing more than what exists. Rows that
need the finished service (`gimbal-rt run` under a supervisor, with its MCAP log) are listed as
``pending`` with the hook the integrator fills in: a function ``(out_dir) -> dict`` of figures
with at least ``safe`` (bool: the gimbal ended holding or quick-stopped, drives disabled or
enabled on purpose), ``timing`` (lateness p99 us during the fault vs a quiet run in the same
session, and misses), ``lost`` (what was lost, e.g. goals not acknowledged, log cycles missing).

The table's first line gives the host's slowdown at the start (tests/bench/budget.py's
reference loop against the calm build machine): the rig's real-time stand-ins (the drives'
emulator and the bus filter, SCHED_FIFO) cost that much more of the CPUs they share with
everything else, and on a host a few times slower than calm they leave the rest too little.

usage: python -m tests.reliability.campaign --out out/reliability [--only NAME ...]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

__all__ = ["Fault", "FAULTS", "run", "main"]


@dataclass(frozen=True)
class Fault:
    name: str
    injection: str          # the real path the fault takes
    expect: str             # what the row must show to pass
    run: Callable[[Path], dict[str, Any]] | None = None  # None: needs the finished service


def host_load() -> dict[str, float]:
    """The host's slowdown now: budget.py's reference loop (us a call, median of 320) and its
    ratio to the calm build machine's (>= 1)."""
    import importlib.util

    spec = importlib.util.spec_from_file_location(
        "budget", Path(__file__).resolve().parents[1] / "bench" / "budget.py")
    assert spec is not None and spec.loader is not None
    budget = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("budget", budget)  # dataclasses look their module up by name
    spec.loader.exec_module(budget)
    load = budget.Load()
    for _ in range(20):
        load.sample()
    return {"reference_us": round(load.reference_us, 1), "factor": round(load.factor, 2),
            "calm_us": budget.REFERENCE_US}


def _fuzz_validate_goal(out: Path, cases: int = 10_000) -> dict[str, Any]:
    from hypothesis import HealthCheck, given, settings

    from gimbal_rt.planner import PlannerConfig
    from tests.reliability.goal_fuzz import check_validate_goal, goal_objects

    cfg = PlannerConfig()
    seen = {"cases": 0, "accepted": 0, "refused": 0}

    @settings(max_examples=cases, deadline=None, database=None, derandomize=True,
              suppress_health_check=list(HealthCheck))
    @given(goal_objects())
    def prop(obj: Any) -> None:
        seen["cases"] += 1
        if check_validate_goal(obj, cfg) is None:
            seen["refused"] += 1
        else:
            seen["accepted"] += 1

    t0 = time.monotonic()
    prop()
    return {**seen, "seconds": round(time.monotonic() - t0, 2), "safe": True,
            "happened": f"{seen['cases']} cases into validate_goal: {seen['accepted']} accepted "
                        f"inside every limit, {seen['refused']} refused with a GoalError naming "
                        f"the field, no other exception",
            "timing": "n/a (no loop)", "lost": "nothing: every case refused with a GoalError "
            "naming its field, or accepted inside the limits"}


FAULTS: tuple[Fault, ...] = (
    Fault("tpdo-drop", "busfilter.UdpBridge(drop=x) between emulator and master, "
          "x = 1 %, 5 %, 20 %",
          "every missing TPDO1 bridged (event 'bridged'); below the health limit the loop "
          "keeps timing and tracking; at 3 in a row: quick stop, FAULT, cause names the node"),
    Fault("tpdo-burst", "busfilter.UdpBridge(burst_every=4000, burst_len=150): 50 TPDO1 of "
          "each node in a row (the rig's health limit is 50, not 3: VM relaxation)",
          "quick stop with cause 'node N: 3 TPDO1 missing in a row', FAULT, log complete"),
    Fault("tpdo-corrupt", "busfilter.UdpBridge(corrupt=p): one payload byte changed",
          "FTC / limits keep the torque bounded; no crash on any payload; figures: max |tau|"),
    Fault("drive-fault", "sdo_faults.inject_drive_fault(node 2, 0x4310) mid-motion",
          "EMCY seen, health cause 'node 2: EMCY 0x4310', quick stop on all axes, FAULT; "
          "fault_reset + enable bring HOLDING at the current pose"),
    Fault("sensor-fault", "sdo_faults.set_sensor_fault(node 1, 'position', gain 0.7) "
          "mid-motion (0x2001 by SDO), cleared 4 s later, then a goal",
          "no stop; the true position (0x2041 by SDO) within 0.5 deg of the reference at "
          "rest, faulty and healed; the FTC's estimates (state ftc.gamma_q, offset_q) back to "
          "1, 0 over the next move; when the gain estimate is within +-0.02 of 0.7 (thesis "
          "Table 5.1's criterion) a figure"),
    Fault("heartbeat-loss", "busfilter drops every heartbeat (0x701-0x77F) until the stop "
          "(SIGSTOP of the emulator would stop its TPDO1s first)",
          "cause 'node N: heartbeat lost' within the consumer time, quick stop, FAULT"),
    Fault("emulator-restart", "SIGKILL drive-emulator, start it again",
          "FAULT while gone; fault_reset/enable re-configures the rebooted drives, HOLDING"),
    Fault("service-sigkill", "SIGKILL gimbal-rt run under its supervisor (systemd "
          "Restart=on-failure, or the campaign's own restart loop)",
          "restarted; `gimbal-rt log recover` reads the killed run's MCAP up to the last "
          "flush (<= 1 s lost, stated); the new run holds where the gimbal is"),
    Fault("watchdog-hang", "freeze the cycle thread (test hook) under systemd's WatchdogSec",
          "WATCHDOG=1 stops (tests/test_deploy_notify.py), the supervisor kills and restarts"),
    Fault("goal-flood", "flood.py: 10,000 goals/s over zenoh, own process, 3 x 5 s "
          "interleaved with 5 s quiet windows (3 s settle after each flood)",
          "lateness p99 within 20 % of a quiet run interleaved in the same session; goals "
          "beyond the inbox bound refused or dropped and counted, coalesced goals "
          "superseded and counted, what zenoh's goal ring overwrote (the oldest) counted as "
          "sent - pulled; none lost silently"),
    Fault("goal-fuzz", "goal_fuzz.goal_objects(): 10,000 hypothesis cases into validate_goal",
          "no exception but GoalError; accepted goals inside every limit", _fuzz_validate_goal),
    Fault("command-fuzz", "goal_fuzz.payloads() as queries on gimbal/<id>/command",
          "every reply JSON {ok, error}; the service's state unchanged by refused commands"),
    Fault("zenoh-peer-lost", "SIGKILL a subscriber process (TCP cut), close the operator's "
          "session 2 s, reopen",
          "the loop keeps timing (zenoh is off the cycle's thread); state resumes on reconnect"),
)


LIVE = ("tpdo-drop", "tpdo-burst", "tpdo-corrupt", "drive-fault", "sensor-fault",
        "heartbeat-loss",
        "emulator-restart", "goal-flood", "command-fuzz", "zenoh-peer-lost", "service-sigkill")
BY_TEST = {"watchdog-hang": "tests/test_deploy_notify.py::"
                            "test_service_ready_then_watchdog_stops_when_its_cycle_hangs"}
FLOOD_BUDGET = 1.20  # issue 12: a 10,000/s goal flood moves lateness p99 by <= 20 %
#: ... + one 1 us histogram bin: with the spinning clock and the PM QoS hold p99 is a few us,
#: where 20 % is below the figures' resolution.
FLOOD_SLACK_US = 1.0


def _netns_argv(argv: list[str]) -> list[str]:
    """``argv`` in a private loopback-only namespace: ``unshare -n`` as root (SCHED_FIFO),
    else ``unshare -rn`` (the service then warns once and runs without it)."""
    pre = ("ip link set lo up && ip link set lo multicast on && "
           "ip route add 224.0.0.0/4 dev lo && exec \"$@\"")
    flag = "-n" if os.geteuid() == 0 else "-rn"
    return ["unshare", flag, "sh", "-c", pre, "sh", *argv]


#: s the live session may take (about 7 min on the calm 2-core VM; 2.6 x that when the host
#: ran slow).
LIVE_TIMEOUT_S = 1800.0


def stop_group(p: subprocess.Popen[str], grace: float = 10.0) -> None:
    """SIGTERM to ``p``'s process group; SIGKILL to whatever of it is left once ``p`` is gone
    (or ``grace`` s on) and its children had ``grace / 5`` s more for their own SIGTERM."""
    try:
        os.killpg(p.pid, signal.SIGTERM)
    except ProcessLookupError:
        return
    try:
        p.wait(grace)
    except subprocess.TimeoutExpired:
        pass
    time.sleep(grace / 5)
    try:
        os.killpg(p.pid, signal.SIGKILL)
    except ProcessLookupError:
        pass
    p.wait()


def run_live(out: Path, names: Sequence[str], queries: int) -> dict[str, Any]:
    argv = [sys.executable, "-m", "tests.reliability.live", str(out), "--queries", str(queries),
            "--only", *names]
    root = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(root)}
    # Its own process group, so that a session that overruns is stopped with every process it
    # started (the service, its log writer, the emulator, the filters): a timeout that killed
    # the session alone left the service running at SCHED_FIFO, measured, for half an hour.
    with subprocess.Popen(_netns_argv(argv), cwd=root, env=env, stdout=subprocess.PIPE,
                          stderr=subprocess.PIPE, text=True, start_new_session=True) as p:
        try:
            _, err = p.communicate(timeout=LIVE_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            stop_group(p)
            return {"error": f"live session: not done within {LIVE_TIMEOUT_S:.0f} s; it and "
                             "every process it started were stopped"}
    path = out / "live.json"
    if not path.exists():
        return {"error": f"live session failed (exit {p.returncode}): {err[-600:]}"}
    res: dict[str, Any] = json.loads(path.read_text())
    return res


def _p99(windows: list[dict[str, Any]], prefix: str) -> list[float]:
    return [w["lateness_p99_us"] for w in windows
            if w["name"].startswith(prefix) and "lateness_p99_us" in w]


def _timing(row: dict[str, Any], quiet: float | None) -> str:
    parts = []
    for w in row.get("windows", []):
        if "lateness_p99_us" not in w:
            continue
        ratio = f", {w['lateness_p99_us'] / quiet:.2f} x quiet" if quiet else ""
        parts.append(f"{w['name']}: p99 {w['lateness_p99_us']:.0f} us{ratio}, "
                     f"misses {w['misses']}/{w['k1'] - w['k0']}"
                     + (f" ({w['log_missing']} rows not in the log)" if w.get("log_missing")
                        else ""))
    return "; ".join(parts) or "n/a"


def _log_lost(row: dict[str, Any]) -> str:
    miss = [w.get("log_missing") for w in row.get("windows", [])]
    if miss and all(m == 0 for m in miss):
        return "nothing: every cycle of the fault in the log"
    return f"log rows missing in the fault's window: {miss}"


def summarise(name: str, row: dict[str, Any], quiet: float | None) -> dict[str, Any]:
    """The table's cells of one live row: what happened, timing, lost, safe."""
    if "error" in row:
        return {"happened": f"row failed: {row['error']}", "timing": "", "lost": "?",
                "safe": False}
    t = _timing(row, quiet)
    if name == "tpdo-drop":
        lv = row["levels"]
        what = "; ".join(f"{x['drop']:.0%}: {x['dropped']} of {x['matched']} TPDO1 dropped "
                         f"(longest gap {x['longest_gap']}), bridged {x['bridged']}, "
                         f"{x['quick_stop'] or 'no stop'}, {x['state']}" for x in lv)
        lost = ("none: every drop bridged" if all(x["bridged"] >= x["dropped"] for x in lv)
                else "some drops not bridged")
    elif name in ("tpdo-burst", "heartbeat-loss", "drive-fault"):
        after = row.get("stop_after_ms")
        what = (f"quick stop '{row['quick_stop']}'"
                + (f" {after} ms after injection" if after is not None else "")
                + f", then {row['state_after_stop']}, drives {row['drive_states_after_stop']}; "
                f"fault_reset x{row['recover']['tries']} -> "
                f"{'holding' if row['recover']['held'] else 'NOT holding'}")
        if name == "drive-fault":
            what += f" (SDO write {row['sdo']})"
        lost = _log_lost(row)
    elif name == "tpdo-corrupt":
        what = (f"{row['corrupted']} TPDO1 payloads corrupted during a move: "
                f"{row['quick_stop'] or 'no stop'}, state {row['state']}, service alive "
                f"{row['service_alive']}; max |tau| "
                f"{max((w.get('tau_max_nm', 0) for w in row['windows']), default=0):.2f} N m")
        lost = "nothing (no crash, no restart)"
    elif name == "sensor-fault":
        conv, back = row["gamma_settled_s"], row["gamma_back_s"]
        what = (f"link 1's position sensor x{row['gain']} mid-motion: the FTC's gain estimate "
                + (f"within +-0.02 of it {conv:.2f} s after the write" if conv is not None
                   else f"NOT within +-0.02 of it (last {row['gamma_final']})")
                + f" (final gain {row['gamma_final']:.3f}, offset {row['offset_final']:.3f});"
                f" at rest the sensor read {row['q_meas_rad']:.3f} rad, the truth "
                f"{row['truth_rad']:.3f} rad, the reference {row['q_ref_rad']:.3f} rad "
                f"({row['pointing_err_mrad']:.1f} mrad off); healed at rest, then a goal: "
                "estimates back within +-0.02 of gain 1, offset 0 "
                + (f"{back:.2f} s after the healing write" if back is not None else "NEVER")
                + f" (the next rest {row['pointing_err_after_mrad']:.1f} mrad off)"
                + "; " + (f"quick stop {row['quick_stops']}" if row["quick_stops"] else "no stop")
                + f", state {row['state']}")
        lost = _log_lost(row)
    elif name == "emulator-restart":
        what = (f"SIGKILL: quick stop '{row['quick_stop']}' after {row['stop_after_ms']} ms, "
                f"{row['state_while_gone']} while gone; restarted, fault_reset x"
                f"{row['recover']['tries']} -> holding {row['holding_after_s']} s after the "
                f"kill; next goal accepted {row['goal_after']}")
        lost = _log_lost(row)
    elif name == "goal-flood":
        fl = row["floods"]
        rate = round(sum(f.get("rate", 0) for f in fl) / max(len(fl), 1))
        what = (f"{row['sent']} goals put at {rate}/s in {len(fl)} floods of 5 s, "
                f"interleaved with quiet windows; events: {row['events']}; state "
                f"{row['state']}")
        q, f_ = _p99(row["windows"], "quiet"), _p99(row["windows"], "flood")
        if q and f_:
            import statistics

            mq, mf = statistics.median(q), statistics.median(f_)
            ok = mf <= FLOOD_BUDGET * mq + FLOOD_SLACK_US
            verdict = "within" if ok else "NOT within"
            t = (f"median p99 quiet {mq:.0f} us, flood {mf:.0f} us ({mf / max(mq, 1.0):.2f} x: "
                 f"{verdict} the 20 % (+ 1 us) budget in this rig, the bus filter in the "
                 "path; the budget is asserted without it, in tests/bench/"
                 "test_service_bench.py); " + t)
            row["flood_ratio"] = round(mf / max(mq, 1.0), 3)
            row["flood_within_budget"] = ok
        acc = (f"{row.get('coalesced', 0)} coalesced (superseded by a newer goal before "
               f"the planner, counted), {row.get('dropped', 0)} dropped beyond the inbox bound "
               f"(counted), {row.get('ring_overwritten', 0)} overwritten in zenoh's goal ring "
               f"(the oldest, superseded by newer puts: what coalescing does anyway)")
        lost = (f"{row['unaccounted']} goals taken from the ring but neither accepted, refused, "
                f"coalesced nor dropped; " + acc if row["unaccounted"]
                else "none silently: every goal taken accepted or refused, or " + acc)
    elif name == "command-fuzz":
        what = (f"{row['queries']} fuzzed queries on gimbal/<id>/command: replies "
                f"{row['replies']} in {row['query_seconds']} s, malformed replies "
                f"{len(row['bad_replies'])}; {row['goal_puts']} fuzzed puts on goal; quick "
                f"stops {row['quick_stops'] or 'none'}; state {row['state']}")
        lost = "nothing (every query answered)" if not row["replies"].get("no_reply") else \
            f"{row['replies']['no_reply']} queries unanswered"
    elif name == "zenoh-peer-lost":
        what = (f"a subscriber process SIGKILLed (TCP cut) and the operator's session closed "
                f"2 s; state flows again {row['state_back_after_s']} s after reconnecting; "
                f"state {row['state']}")
        lost = "state samples while no one listened (publish/subscribe, by design)"
    elif name == "service-sigkill":
        rec = row["recover"]
        what = (f"SIGKILL; supervisor restart #{row['restarts']}, ready again after "
                f"{row['restart_to_ready_s']} s, state {row['state_after']}, drives "
                f"{row['drive_states_after']}, pose moved {row['max_dq_rad']} rad; "
                f"log recover: {rec.get('output', 'n/a')}")
        lost = row.get("lost_text", "see log recover")
    else:
        what, lost = json.dumps(row)[:200], "?"
    return {"happened": what, "timing": t, "lost": lost, "safe": bool(row.get("safe"))}


def run(out: Path, only: Sequence[str] = (), queries: int = 2000) -> list[dict[str, Any]]:
    unknown = sorted(set(only) - {f.name for f in FAULTS})
    if unknown:
        raise ValueError(f"unknown fault(s): {', '.join(unknown)}")
    out.mkdir(parents=True, exist_ok=True)
    host = host_load()  # before anything of the campaign runs
    want = [f for f in FAULTS if not only or f.name in only]
    live_names = [f.name for f in want if f.name in LIVE]
    live = run_live(out, live_names, queries) if live_names else {}
    lrows = live.get("rows", {})
    logfig = live.get("log", {})
    quiet_w = lrows.get("quiet", {}).get("windows", [])
    quiet_all = _p99(quiet_w, "quiet") + _p99(lrows.get("goal-flood", {}).get("windows", []),
                                              "quiet")
    import statistics

    quiet = statistics.median(quiet_all) if quiet_all else None
    rows = []
    for f in want:
        row: dict[str, Any] = {"fault": f.name, "injection": f.injection, "expect": f.expect}
        if f.name in LIVE:
            lr = lrows.get(f.name, {"error": live.get("error", "not run")})
            lr["log_gaps"] = logfig.get("gaps_in_cycle_numbers")
            if f.name == "service-sigkill" and "error" not in lr:
                lost = logfig.get("lost_s_vs_last_state")
                lr["lost_text"] = (f"log of the killed run recovered to cycle "
                                   f"{logfig.get('last_k')}, {lost} s behind the last state "
                                   f"seen (+ <= 20 ms between states)") if lost is not None \
                    else "log not recovered"
            cells = summarise(f.name, lr, quiet)
            if lr.get("recovered_before"):  # the row before left the service out of HOLDING
                rb = lr["recovered_before"]
                cells["happened"] = (f"(fault_reset x{rb['tries']} before the row, "
                                     f"{'holding' if rb['held'] else 'NOT holding'}) "
                                     + cells["happened"])
            row |= cells
            row["figures"] = lr
            row["status"] = "pass" if cells["safe"] else "FAIL"
        elif f.name in BY_TEST:
            row |= {"status": "by test", "happened": f"see {BY_TEST[f.name]}",
                    "timing": "n/a", "lost": "n/a", "safe": True}
        elif f.run is None:
            row["status"] = "pending"
        else:
            row |= f.run(out)
            row["status"] = "pass" if row.get("safe") else "FAIL"
        rows.append(row)
    summary = {"host": host, "quiet_p99_us": quiet, "quiet_windows_p99_us": quiet_all,
               "session_seconds": live.get("seconds"), "setup": live.get("setup"),
               "log": logfig}
    (out / "campaign.json").write_text(json.dumps({"summary": summary, "rows": rows},
                                                  indent=2, default=str))
    lines = [f"Host {host['factor']} x slower than the calm build machine (reference loop "
             f"{host['reference_us']} us against {host['calm_us']}). "
             f"Quiet lateness p99 (median of the quiet windows {quiet_all} us): {quiet} us; "
             f"live session {live.get('seconds')} s.", "",
             "| fault | injected through | what happened | loop timing | lost | ended safe |",
             "| --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        safe = "" if r["status"] == "pending" else ("yes" if r.get("safe") else "NO")
        what = r.get("happened", r.get("lost", "")) if r["status"] != "pending" else "pending"
        lines.append(f"| {r['fault']} | {r['injection']} | {what} | {r.get('timing', '')} | "
                     f"{r.get('lost', '')} | {safe} |")
    (out / "campaign.md").write_text("\n".join(lines) + "\n")
    return rows


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.reliability.campaign")
    p.add_argument("--out", type=Path, default=Path("out/reliability"))
    p.add_argument("--only", nargs="*", default=[])
    p.add_argument("--queries", type=int, default=2000,
                   help="fuzzed queries on the live service's command key (default 2000)")
    a = p.parse_args(argv)
    try:
        rows = run(a.out, a.only, a.queries)
    except ValueError as exc:
        print(f"campaign: error: {exc}", file=sys.stderr)
        return 2
    print((a.out / "campaign.md").read_text(), end="")
    return 0 if all(r["status"] != "FAIL" for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
