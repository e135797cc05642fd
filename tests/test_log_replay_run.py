"""``gimbal-rt replay --verify`` on the log of ``gimbal-rt run``; ``run --foxglove`` on loopback.

One service run, in a child process (the service installs signal handlers, so it must own a
main thread): the service of gimbal_rt.service.Service on a python-can ``virtual`` bus, the
emulated drives (drive_emulator) on the same bus in a thread of that process, its MCAP log in
a temporary folder, a Foxglove server on a free loopback port. This test, from outside, talks
to it with a plain zenoh client (the zenoh API itself, loopback, scouting off): a goal, a NaN
goal (refused), a goal that replaces the first, ``stop``; then SIGTERM. Then:
- ``replay LOG --verify`` passes on that log (every cycle, wall-clock fields aside);
- on a copy with one measured input of one cycle moved by 1e-9 rad it exits 1 naming that
  cycle (the change reaches the outputs of the very cycle it was measured in);
- the Foxglove server listened on 127.0.0.1 only while the service ran, and is gone when the
  service's shut-down has closed its sinks (seen from inside the child, before it exits).

Real time is not asked for (priority 0, no mlockall: the machine is shared); the health limits
are loosened further than in tests/test_service_e2e.py (the drives and the service share one
interpreter here, and a loaded 2-core VM stalls for whole seconds): nothing but SIGTERM may stop
this run. The replay then has the goals to follow.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
from mcap.reader import make_reader

from gimbal_rt.cli import main

from helpers.inproc import drives_beside
from helpers.logs import copy_log_with_change
from helpers.net import free_port, query, zenoh_client
from helpers.procs import LineReader

ROOT = Path(__file__).resolve().parent.parent


def _listening(port: int) -> list[str]:
    """Local addresses (hex, /proc/net/tcp) in state LISTEN on ``port``."""
    out = []
    for name in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = Path(name).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, st = line.split()[1], line.split()[3]
            addr, p = local.split(":")
            if int(p, 16) == port and st == "0A":
                out.append(addr)
    return out


# ------------------------------------------------------------------ the child (the service)
def child(work: Path, zport: int) -> int:
    """The service on a virtual bus with the emulated drives beside it (see the docstring)."""
    from gimbal_rt.service.service import Service

    with drives_beside(work, zport, "rp", "replay-run") as drives:
        svc = Service(drives.cfg, foxglove=0)
        code = svc.run()
    port = svc.foxglove_bound
    end = time.monotonic() + 10  # the server's task ends shortly after its stop()
    while port is not None and _listening(port) and time.monotonic() < end:
        time.sleep(0.05)
    print("child: " + json.dumps({"code": code, "foxglove_port": port,
                                  "listening_after": _listening(port) if port else None}),
          flush=True)
    return code


# ------------------------------------------------------------------ the test's side
class _Lines(LineReader):
    def wait_for(self, prefix: str, timeout: float) -> str | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            hit = next((s for s in self.lines if s.startswith(prefix)), None)
            if hit is not None or self.p.poll() is not None:
                time.sleep(0.05)
                return next((s for s in self.lines if s.startswith(prefix)), None)
            time.sleep(0.02)
        return None


@pytest.fixture(scope="module")
def service_run(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    work = tmp_path_factory.mktemp("replay-run")
    zport = free_port()
    p = subprocess.Popen([sys.executable, __file__, str(work), str(zport)], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    out = _Lines(p)
    res: dict[str, Any] = {"work": work}
    session = None
    try:
        # start-up (imports, the writer process, the drives' boot) takes seconds on a quiet
        # machine, a minute or more on a loaded one
        fox = out.wait_for("foxglove: ws://", 240)
        ready = out.wait_for("ready:", 240)
        assert fox is not None and ready is not None, "\n".join(out.lines)
        fport = int(fox.split("ws://127.0.0.1:")[1].split()[0])
        res["foxglove_port"] = fport
        res["listening_while_up"] = _listening(fport)
        session = zenoh_client(zport)
        key = "gimbal/rp/command"
        res["first"] = query(session, key, json.dumps(
            {"target": [1.0, 1.0, 0.5], "arrive": 1.5, "id": "first"}))
        time.sleep(0.3)
        res["nan"] = query(session, key, '{"target": [NaN, 1.0, 0.5], "arrive": 1.0}')
        time.sleep(0.3)
        res["second"] = query(session, key, json.dumps(
            {"target": [1.0, -1.0, 0.3], "arrive": 1.0, "tilt": 0.1}))
        time.sleep(0.6)
        res["stop"] = query(session, key, json.dumps({"command": "stop"}))
        time.sleep(0.5)
    finally:
        if session is not None:
            session.close()
        if p.poll() is None:
            p.send_signal(signal.SIGTERM)
        try:
            res["code"] = p.wait(30)
        except subprocess.TimeoutExpired:
            p.kill()
            res["code"] = p.wait(10)
        out.join()
    res["output"] = out.lines
    line = next((s for s in out.lines if s.startswith("child: ")), None)
    res["child"] = json.loads(line[len("child: "):]) if line else None
    res["logs"] = sorted((work / "logs").glob("*.mcap"))
    return res


def _why(res: dict[str, Any]) -> str:
    return "\n".join(res["output"][-60:])


def test_the_service_ran_took_goals_and_stopped_cleanly(service_run: dict[str, Any]) -> None:
    r = service_run
    assert r["code"] == 0 and r["child"] is not None and r["child"]["code"] == 0, _why(r)
    assert r["first"]["ok"] is True and r["second"]["ok"] is True, _why(r)
    assert r["nan"]["ok"] is False and r["nan"]["error"].startswith("target"), _why(r)
    assert r["stop"]["ok"] is True, _why(r)
    assert len(r["logs"]) == 1, _why(r)


def test_replay_verify_passes_on_the_log_of_run(service_run: dict[str, Any],
                                               capsys: pytest.CaptureFixture[str]) -> None:
    log = service_run["logs"][0]
    assert main(["replay", str(log), "--verify"]) == 0, capsys.readouterr().err
    out = capsys.readouterr().out
    n = int(out.split(" cycles identical")[0].split()[-1])
    # every cycle the log has (a count of cycles in a wall-clock time is the host's: the clock
    # skips the cycles of a stall), the goals' among them
    with open(log, "rb") as f:
        rows = sum(1 for _ in make_reader(f).iter_messages(topics=["/gimbal/cycle"]))
    assert n == rows, out
    assert _goal_cycle(log, "first") < n, out


def _goal_cycle(log: Path, goal_id: str) -> int:
    with open(log, "rb") as f:
        for _s, _c, m in make_reader(f).iter_messages(topics=["/gimbal/goal"]):
            obj = json.loads(m.data)
            if obj["kind"] == "goal_accepted" and obj["data"]["id"] == goal_id:
                return int(obj["cycle"])
    raise AssertionError(f"no goal_accepted {goal_id} in {log}")


def _stale_cycles(log: Path, axis: int) -> set[int]:
    """Cycles whose measurement of ``axis`` did not arrive (the ``bridged`` runs the cycle
    logged: "start" at the first stale cycle, "end" at the first fresh one); the logged value
    there is the cycle's prediction, not a measured input."""
    out: set[int] = set()
    start: int | None = None
    with open(log, "rb") as f:
        for _s, _c, m in make_reader(f).iter_messages(topics=["/gimbal/events"]):
            obj = json.loads(m.data)
            if obj["kind"] != "bridged" or obj["data"]["axis"] != axis:
                continue
            if obj["data"].get("phase") == "start":
                start = int(obj["cycle"])
            elif obj["data"].get("phase") == "end" and start is not None:
                out.update(range(start, int(obj["cycle"])))
                start = None
    if start is not None:
        out.update(range(start, start + 10**6))  # stale until the log ends
    return out


def test_replay_verify_names_the_cycle_of_a_changed_input(
        service_run: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    log = service_run["logs"][0]
    k = _goal_cycle(log, "first") + 200  # mid-motion, where axis 3 was measured
    stale = _stale_cycles(log, 3)
    while k in stale:
        k += 1
    bad = tmp_path / "bad.mcap"
    copy_log_with_change(log, bad, k, index=2)  # q_meas[2]
    assert main(["replay", str(bad), "--verify"]) == 1
    err = capsys.readouterr().err
    assert f"DIFFERS at cycle {k}:" in err, err


def test_foxglove_served_on_loopback_only_and_closed_with_the_service(
        service_run: dict[str, Any]) -> None:
    r = service_run
    assert r["listening_while_up"] == ["0100007F"], _why(r)  # 127.0.0.1, nothing else
    assert r["child"] is not None and r["child"]["foxglove_port"] == r["foxglove_port"]
    assert r["child"]["listening_after"] == [], _why(r)


if __name__ == "__main__":
    raise SystemExit(child(Path(sys.argv[1]), int(sys.argv[2])))
