"""End to end: ``drive-emulator`` and ``gimbal-rt run`` as two processes on udp_multicast in a
private network namespace (``unshare -rn``: loopback only), driven by a plain zenoh client
(the zenoh API itself, not the project's client code).

The pytest process cannot reach the namespace's loopback, so this file is also the driver: run
as a script inside the namespace (``python tests/test_service_e2e.py OUT.json``) it starts the
two processes, talks to the service over zenoh, kills and restarts the emulator, stops the
service with SIGTERM, and writes what it saw; the test then checks it:
- a goal is accepted with its planned arrival, and the measured pose reaches the target
  direction within 0.5 deg (the optical axis computed here from the thesis' DH table);
- a NaN goal is refused with a reason naming the field;
- the emulator killed -> a quick-stop event within 100 ms of cycle time after the drives fell
  silent; ``status`` still answers, in state fault, naming the cause;
- the emulator restarted -> after ``enable`` the service holds again and takes goals;
- SIGTERM -> exit 0 within 2 s (the issue's bound), the drives' shut-down printed, the
  MCAP log written.
Inside ``unshare -rn`` SCHED_FIFO is refused: the service warns once and goes on.
"""

from __future__ import annotations

import collections
import json
import os
import re
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from helpers.net import query, zenoh_client
from helpers.netns import (
    driver_result,
    needs_msgpack,
    needs_unshare,
    relaxed_service_toml,
)
from helpers.pointing import angle_deg, optical_axis_world
from helpers.procs import Proc

ROOT = Path(__file__).resolve().parent.parent
TARGET = (1.0, 1.0, 0.5)  # m, world frame (Table 4.1)
ARRIVE = 1.5  # s


def _until(pred: Any, timeout: float, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return False


def _cpus(text: str) -> list[int]:
    """A kernel CPU list ("0-2,5") as numbers."""
    out: list[int] = []
    for part in text.strip().split(","):
        lo, _, hi = part.partition("-")
        out.extend(range(int(lo), int(hi or lo) + 1))
    return out


def _affinity(pid: int) -> dict[str, Any]:
    """Where the kernel lets each thread of ``pid`` and of its child processes run
    (/proc/PID/task/TID/status, Cpus_allowed_list), by thread name."""
    threads: list[tuple[str, list[int]]] = []
    children: list[int] = []
    for tid in sorted(Path(f"/proc/{pid}/task").iterdir()):
        fields = dict(line.split(":\t", 1) for line in (tid / "status").read_text().splitlines()
                      if ":\t" in line)
        threads.append((fields["Name"], _cpus(fields["Cpus_allowed_list"])))
        children += [int(c) for c in (tid / "children").read_text().split()]
    kids = {}
    for c in children:
        st = Path(f"/proc/{c}/status").read_text()
        policy = int(Path(f"/proc/{c}/stat").read_text().rsplit(")", 1)[1].split()[38])
        kids[Path(f"/proc/{c}/cmdline").read_text().replace("\0", " ")[-40:]] = {
            "cpus": _cpus(st.split("Cpus_allowed_list:\t", 1)[1].splitlines()[0]),
            "policy": policy}  # proc(5) stat field 41: 0 SCHED_OTHER, 5 SCHED_IDLE
    return {"threads": threads, "children": kids, "packages": _mapped_packages(pid)}


def _mapped_packages(pid: int) -> list[str]:
    """The site-packages distributions whose files ``pid`` maps (/proc/PID/maps)."""
    names = set()
    for line in Path(f"/proc/{pid}/maps").read_text().splitlines():
        _, sep, rest = line.partition("site-packages/")
        if sep:
            names.add(rest.split("/", 1)[0])
    return sorted(names)


def driver(out: Path) -> None:
    work = out.parent
    log = work / "processes.log"
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = work / "svc.toml"
    cfg.write_text(relaxed_service_toml("e2e", port, work / "logs"))
    py = sys.executable
    emu_args = [py, "-m", "drive_emulator.cli", "-i", "udp_multicast"]
    res: dict[str, Any] = {"steps": []}
    procs: list[Proc] = []
    session = None

    def step(name: str, **kw: Any) -> None:
        res["steps"].append(name)
        res[name] = kw

    try:
        emu = Proc("emu", emu_args, log)
        procs.append(emu)
        # the emulator is up once it printed its start-up report
        step("emulator_up", ok=emu.wait_line("nodes 1 2 3", 20))
        svc = Proc("svc", [py, "-m", "gimbal_rt.cli", "run", "--config", str(cfg)], log)
        procs.append(svc)
        step("ready", ok=svc.wait_line("ready:", 30))
        if not res["ready"]["ok"]:
            return
        step("affinity", **_affinity(svc.p.pid))
        session = zenoh_client(port)
        states: list[dict[str, Any]] = []
        events: list[dict[str, Any]] = []
        subs = [session.declare_subscriber(
                    "gimbal/e2e/state", lambda s: states.append(json.loads(s.payload.to_bytes()))),
                session.declare_subscriber(
                    "gimbal/e2e/events", lambda s: events.append(json.loads(s.payload.to_bytes())))]
        step("state_flows", ok=_until(lambda: len(states) >= 3, 5))

        # ---- a goal, and the pose it reaches
        reply = query(session, "gimbal/e2e/command",
                      {"target": list(TARGET), "arrive": ARRIVE, "id": "first"})
        t_arrive = reply.get("t_arrive") if isinstance(reply, dict) else None
        ok = isinstance(t_arrive, int | float) and _until(
            lambda: states[-1]["t"] >= t_arrive + 0.5, ARRIVE + 10)

        def err(st: dict[str, Any]) -> float:
            return angle_deg(optical_axis_world(st["q"]), TARGET)

        # Reached: a published pose within 0.5 deg by 3.5 s of cycle time after the arrival
        # (``trace``: the way there). On a loaded host TPDO1s come late and are bridged; a
        # bridge that moves the readings makes the FTC see sensor faults and miss the goal by
        # degrees (docs/benchmarks.md "The pointing budget").
        if ok:
            _until(lambda: err(states[-1]) < 0.5 or states[-1]["t"] >= t_arrive + 3.5, 10)
        last = states[-1] if states else {}
        trace = [(round(st["t"], 3), round(err(st), 3), st.get("state")) for st in states[::25]
                 if None not in st.get("q", [None])]
        step("goal", reply=reply, state=last, trace=trace,
             error_deg=angle_deg(optical_axis_world(last["q"]), TARGET)
             if ok and None not in last.get("q", [None]) else None)

        # ---- a NaN goal
        step("nan_goal", reply=query(session, "gimbal/e2e/command",
                                     '{"target": [NaN, 1.0, 0.5], "arrive": 1.0}'))

        # ---- the drives vanish
        t_before = states[-1]["t"]
        emu.p.send_signal(signal.SIGKILL)
        emu.p.wait(10)
        got = _until(lambda: any(e["kind"] == "quick_stop" for e in events), 10)
        qs = next((e for e in events if e["kind"] == "quick_stop"), None)
        # The drives fell silent at the start of the run of cycles, up to the quick stop, in
        # which the named node's TPDO1 was missing (bridged; node = axis); earlier bridged
        # runs are late frames of a loaded machine.
        k_silent = None
        m = re.match(r"node (\d+): ", qs["cause"]) if qs is not None else None
        if qs is not None and m is not None:
            # the cycle logs a bridged run by its "start" (first stale cycle) and "end"
            axis = int(m.group(1))
            starts = [e["k"] for e in events if e["kind"] == "bridged"
                      and e.get("axis") == axis and e.get("phase") == "start"
                      and e["k"] <= qs["k"]]
            k_silent = max(starts) if starts else qs["k"]
        _until(lambda: any(e["kind"] == "state" and e.get("to") == "fault" for e in events), 10)
        step("killed", quick_stop=qs, got=got, t_last_state=t_before, k_silent=k_silent,
             status=query(session, "gimbal/e2e/status"))

        # ---- the drives come back; enable; goals again
        emu2 = Proc("emu2", emu_args, log)
        procs.append(emu2)
        emu2.wait_line("nodes 1 2 3", 20)
        # An operator's enable: again if the first did not take (a re-configuration SDO of a
        # loaded emulator can time out; the cause is then in status), at most three times.
        attempts: list[Any] = []
        held = False
        for _ in range(3):
            enable = query(session, "gimbal/e2e/command", {"command": "enable"})
            held = _until(lambda: (query(session, "gimbal/e2e/status") or {}).get("state")
                          == "holding", 5, 0.2)
            attempts.append({"enable": enable, "held": held,
                             "faults": (query(session, "gimbal/e2e/status") or {}).get("faults")})
            if held:
                break
        again = query(session, "gimbal/e2e/command",
                      {"target": [1.0, -1.0, 0.3], "arrive": 1.0, "id": "again"})
        step("restarted", enable=enable, held=held, goal=again, attempts=attempts)

        # ---- SIGTERM
        for sub in subs:
            sub.undeclare()
        session.close()
        session = None
        t0 = time.monotonic()
        svc.p.send_signal(signal.SIGTERM)
        try:
            code: int | None = svc.p.wait(10)
        except subprocess.TimeoutExpired:
            code = None
        step("sigterm", code=code, seconds=time.monotonic() - t0)
        time.sleep(0.2)
        res["service_output"] = list(svc.lines)
        res["logs"] = {p.name: p.stat().st_size for p in (work / "logs").glob("*.mcap")}
        res["event_kinds"] = dict(collections.Counter(e["kind"] for e in events))
    finally:
        if session is not None:
            session.close()
        for p in procs:
            p.stop()
        out.write_text(json.dumps(res, indent=1, default=str))


# ------------------------------------------------------------------ the test
@needs_unshare
@needs_msgpack
def test_service_end_to_end_in_a_private_namespace(tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    res, why = driver_result(__file__, out, keep=6000)
    assert res["emulator_up"]["ok"] and res["ready"]["ok"], why
    assert res["state_flows"]["ok"], why
    # realtime.cpu "last": the cycle's thread alone on the highest CPU this process may use,
    # every other thread and the log writer off it (one CPU: nothing moves, all share it)
    allowed = sorted(os.sched_getaffinity(0))
    last, threads = allowed[-1], res["affinity"]["threads"]
    # what it loaded: numpy's compiled libraries, never scipy's (docs/benchmarks.md "Soak":
    # under mlockall what an import touches stays resident)
    pkgs = res["affinity"]["packages"]
    assert "numpy" in pkgs and not any(p.startswith("scipy") for p in pkgs), why
    if len(allowed) > 1:
        assert [c for _n, c in threads].count([last]) == 1, why
        assert all(last not in c for _n, c in threads if c != [last]), why
        assert len(threads) >= 5, why  # the main thread, the cycle, zenoh's and ours
        kids = res["affinity"]["children"]
        writer = [v for k, v in kids.items() if "gimbal_rt.log.writer" in k]
        assert len(writer) == 1 and writer[0]["policy"] == os.SCHED_OTHER, why  # not starved
        assert all(last not in v["cpus"] for v in kids.values()), why
        said = f"realtime: the cycle on CPU {last} alone"
        assert any(s.startswith(said) for s in res["service_output"]), why
    # a goal: accepted with its planned arrival, reached within 0.5 deg (measured pose)
    g = res["goal"]
    assert g["reply"]["ok"] is True and g["reply"]["id"] == "first", why
    assert g["reply"]["t_arrive"] > 0, why
    assert g["error_deg"] is not None and g["error_deg"] < 0.5, why
    assert g["state"]["state"] == "holding", why
    assert g["state"]["drive_states"] == ["OPERATION ENABLED"] * 3, why
    # NaN: refused naming the field
    nan = res["nan_goal"]["reply"]
    assert nan["ok"] is False and nan["error"].startswith("target"), why
    # drives gone: quick stop within 100 ms of cycle time after they fell silent
    k = res["killed"]
    assert k["got"] and k["quick_stop"] is not None, why
    # found by the TPDO1 rule (80 cycles, the configured limit) or, on a host so loaded that
    # 300 ms pass before 80 cycles have run, by the heartbeat consumer (3 x 100 ms)
    cause = k["quick_stop"]["cause"]
    assert re.fullmatch(r"node [123]: (80 TPDO1 missing in a row|heartbeat lost \(.*\))",
                        cause), why
    # cycles are 1 ms (k numbers the cycles that ran): the 100 ms the bound
    assert 0 < k["quick_stop"]["k"] - k["k_silent"] <= 100, why
    st = k["status"]
    assert st is not None and st["ok"] is True and st["state"] == "fault", why
    assert st["faults"] and "node" in st["faults"][0], why
    # back again after enable
    rs = res["restarted"]
    assert rs["enable"]["ok"] is True and rs["held"], why
    assert rs["goal"]["ok"] is True and rs["goal"]["id"] == "again", why
    # SIGTERM: exit 0 within the 2 s
    assert res["sigterm"]["code"] == 0 and res["sigterm"]["seconds"] < 2.0, why
    outp = res["service_output"]
    warnings = [s for s in outp if "warning:" in s and "SCHED_FIFO" in s]
    assert len(warnings) == 1, why  # refused inside unshare -rn: said once, and it went on
    assert any(s.startswith("stopping (SIGTERM)") for s in outp), why
    # the MCAP log of the run, closed by the shut-down (its content is gimbal_rt.log's tests')
    (name, size), = res["logs"].items()
    assert name.startswith("gimbal-e2e-") and size > 100_000, why


if __name__ == "__main__":
    driver(Path(sys.argv[1]))
