"""The service benchmark's session, run inside one private network namespace (``unshare -n``).

Run as ``python rt_service.py PLAN.json`` by test_service_bench.py (through ``rt.in_netns``);
prints one JSON object with every figure. Owns the order of the session; knows the project
only by its command line (``drive-emulator``, ``gimbal-rt run`` / ``sim``) and its documented
zenoh keys (docs/design.md "zenoh": ``gimbal/<id>/goal`` put, ``.../state`` and ``.../events``
published, ``.../status`` queried), spoken with plain eclipse-zenoh, not the project's client.

The session, in this order (the VM stalls now and then: the yardstick right before, the two
settings interleaved and repeated):

1. cyclictest at the service's priority for as many cycles as the main run, then the transport's
   own floor for as many (udp_floor.py: a ping answered by three frames, python-can only);
2. the main run: drive-emulator + ``gimbal-rt run`` on udp_multicast for ``main_s``, loaded
   (a goal every 100 ms, a subscriber to ``state`` at 50 Hz and to ``events``); the service's
   own ``status`` timing at the end, its process CPU time, SIGTERM and its exit code;
3. ``pairs`` x (quiet run, loaded run, flooded run: 10,000 goal puts/s from
   tests/reliability/flood.py) of ``pair_s`` each, fresh processes each time;
4. ``gimbal-rt sim SCENARIO --bus external`` in lockstep against ``drive-emulator
   --scenario SCENARIO``: the summary's real-time factor.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import zenoh
from rt import run_cyclictest

ROOT = Path(__file__).resolve().parents[2]
BIN = Path(sys.executable).parent
GIMBAL = "g1"
ENDPOINT = "tcp/127.0.0.1:7447"  # the service's default; the namespace is private
READY_S = 30.0  # s for `gimbal-rt run` to print its ready line
TERM_S = 5.0  # s for it to exit after SIGTERM (its budget is 2 s, issue [R]; measured here)
GOALS = ({"target": [1.0, 1.0, 0.5], "tilt": 0.1, "arrive": 1.0},
         {"target": [1.0, -0.5, 0.2], "tilt": -0.1, "arrive": 1.0})


def _emulator(priority: int) -> list[str]:
    """``drive-emulator`` under SCHED_FIFO ``priority``: the drives answer a SYNC in time, as
    real drives (hardware) do, instead of waiting for a shared VM's scheduler; what is measured
    is then the service's loop, not the emulator's turn on the CPU."""
    return ["chrt", "-f", str(max(1, priority)), str(BIN / "drive-emulator")]


class Rig:
    """A running ``drive-emulator`` + ``gimbal-rt run`` pair and a zenoh client session."""

    def __init__(self, svc: Proc, session: zenoh.Session) -> None:
        self.svc = svc
        self.session: zenoh.Session | None = session

    def stop(self) -> tuple[int | None, float]:
        """Close the client, SIGTERM the service: (exit code, seconds it took)."""
        if self.session is not None:
            self.session.close()
            self.session = None
        return self.svc.stop()


@contextmanager
def service_rig(run_dir: Path, tag: str, channel: str, config: Path,
                emulator_priority: int, ready_s: float = READY_S) -> Iterator[Rig]:
    """The emulator on udp_multicast ``channel``, then the service with ``config`` once its
    nodes have booted, ready; whatever happens, everything is stopped at the end."""
    emu = Proc(_emulator(emulator_priority) + ["-i", "udp_multicast", "-c", channel],
               f"{tag}-emulator", run_dir)
    svc: Proc | None = None
    rig: Rig | None = None
    try:
        time.sleep(1.0)  # the emulator's nodes boot before the master looks for them
        svc = Proc([str(BIN / "gimbal-rt"), "run", "--config", str(config)],
                   f"{tag}-service", run_dir)
        svc.wait_ready(ready_s)
        rig = Rig(svc, client())
        yield rig
    finally:
        if rig is not None:
            rig.stop()
        elif svc is not None:
            svc.stop()
        emu.stop()


def _clk_tck() -> int:
    return int(os.sysconf("SC_CLK_TCK"))


def cpu_s(pid: int) -> float:
    """User + system CPU time (s) of a process and its threads so far, from /proc."""
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / _clk_tck()


class Proc:
    """A child process whose stdout lines are collected by a thread (so it never blocks)."""

    def __init__(self, argv: list[str], name: str, log_dir: Path) -> None:
        self.name = name
        self.err_path = log_dir / f"{name}.stderr"
        self._err = open(self.err_path, "w")  # closed in stop()
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self._err, text=True,
                                  cwd=ROOT)
        self.lines: list[str] = []
        self._ready = threading.Event()
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            self.lines.append(line.rstrip("\n"))
            if line.startswith("ready"):
                self._ready.set()

    def wait_ready(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self._ready.wait(0.1):
                return
            if self.p.poll() is not None:
                break
        out = " | ".join(self.lines[-2:]) or "(no stdout)"
        rc = self.p.poll()
        what = (f"exited ({rc}) before" if rc is not None
                else f"still not ready after {timeout:g} s,")
        raise RuntimeError(f"{self.name} {what} its ready line: stderr: {self.stderr_tail()}; "
                           f"stdout: {out}")

    def stderr_tail(self) -> str:
        self._err.flush()
        lines = self.err_path.read_text().strip().splitlines()
        return " | ".join(lines[-3:]) if lines else "(no stderr)"

    def stop(self, timeout: float = TERM_S) -> tuple[int | None, float]:
        """SIGTERM; the exit code and how long the exit took (None: killed after timeout)."""
        t0 = time.monotonic()
        rc: int | None
        if self.p.poll() is None:
            self.p.terminate()
            try:
                rc = self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait()
                rc = None
        else:
            rc = self.p.returncode
        took = time.monotonic() - t0
        self._reader.join(1.0)
        self._err.close()
        return rc, took


def client() -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([ENDPOINT]))
    conf.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(conf)


def query_status(session: zenoh.Session, timeout: float = 3.0) -> dict[str, Any]:
    for reply in session.get(f"gimbal/{GIMBAL}/status", timeout=timeout):
        if reply.ok is not None:
            body: dict[str, Any] = json.loads(reply.ok.payload.to_string())
            return body
    raise RuntimeError("status: no answer")


def service_config(tmp: Path, channel: str, priority: int) -> Path:
    """The shipped defaults but for the bus, the log folder, (explicitly) the priority, and
    the stop policy: this benchmark measures the loop's timing over whole runs, so overruns and
    late TPDOs are counted, not stops, and the drives' 1.5-period SYNC watchdog is off (this
    VM stalls for milliseconds, cyclictest's max shows it too). The stops themselves are tested
    in tests/test_cycle.py, tests/test_master_health.py and the fault campaign."""
    path = tmp / "gimbal-rt.toml"
    path.write_text(f'id = "{GIMBAL}"\n[bus]\ninterface = "udp_multicast"\n'
                    f'channel = "{channel}"\n[zenoh]\nlisten = ["{ENDPOINT}"]\n'
                    f'[log]\ndirectory = "{tmp / "log"}"\n[realtime]\npriority = {priority}\n'
                    '[health]\nmissed_tpdo = 50\noverruns = 0\n[fieldbus]\nsync_watchdog = false\n')
    return path


def service_run(tmp: Path, seconds: float, loaded: bool, tag: str, priority: int,
                flood: bool = False) -> dict[str, Any]:
    """drive-emulator + `gimbal-rt run` for ``seconds`` after ready, quiet or loaded, or
    flooded (tests/reliability/flood.py, its own process: 10,000 goal puts/s); what went wrong
    as ``error`` (the rest of the session goes on)."""
    try:
        return _service_run(tmp, seconds, loaded, tag, priority, flood)
    except Exception as exc:
        return {"tag": tag, "loaded": loaded, "error": f"{type(exc).__name__}: {exc}"}


def _service_run(tmp: Path, seconds: float, loaded: bool, tag: str, priority: int,
                 flood: bool = False) -> dict[str, Any]:
    channel = "239.74.163.7"
    run_dir = tmp / tag
    run_dir.mkdir()
    config = service_config(run_dir, channel, priority)
    with service_rig(run_dir, tag, channel, config, priority - 1) as rig:
        session, svc = rig.session, rig.svc
        assert session is not None
        states: list[float] = []
        events: list[dict[str, Any]] = []
        subs = []
        if loaded:
            subs.append(session.declare_subscriber(
                f"gimbal/{GIMBAL}/state", lambda s: states.append(time.monotonic())))
            subs.append(session.declare_subscriber(
                f"gimbal/{GIMBAL}/events",
                lambda s: events.append(json.loads(s.payload.to_string()))))
        flooder = None
        if flood:
            flooder = Proc([sys.executable, "-m", "tests.reliability.flood", "--connect",
                            ENDPOINT, "--key", f"gimbal/{GIMBAL}/goal", "--rate", "10000",
                            "--duration", f"{seconds:g}"], f"{tag}-flood", run_dir)
        cpu0, t0 = cpu_s(svc.p.pid), time.monotonic()
        k0 = query_status(session).get("k", 0)
        sent = 0
        end = next_goal = t0
        end += seconds
        while (now := time.monotonic()) < end:
            if loaded and now >= next_goal:  # a goal every 100 ms, each replacing the last
                session.put(f"gimbal/{GIMBAL}/goal", json.dumps(GOALS[sent % 2]))
                sent += 1
                next_goal += 0.1
            time.sleep(max(0.0, (min(next_goal, end) if loaded else end) - time.monotonic()))
        status = query_status(session)
        cpu1, t1 = cpu_s(svc.p.pid), time.monotonic()
        flood_out = None
        if flooder is not None:
            flooder.stop(timeout=10.0)
            flood_out = flooder.lines[-1:] or None
        for s in subs:
            s.undeclare()
        rc, took = rig.stop()
        cycles = max(1, int(status.get("k", 0)) - int(k0))
        accepted = sum(1 for e in events if e.get("kind") == "goal_accepted")
        return {"tag": tag, "loaded": loaded, "seconds": t1 - t0, "status": status,
                "cpu_per_cycle_us": (cpu1 - cpu0) / cycles * 1e6, "cycles_measured": cycles,
                "goals_sent": sent, "goals_accepted": accepted,
                "state_hz": len(states) / (t1 - t0) if loaded else None,
                "exit_code": rc, "exit_s": took, "service_tail": svc.lines[-3:],
                "flood": flood_out}


def transport_floor(cycles: int, priority: int) -> dict[str, Any]:
    """udp_floor.py: the udp_multicast round trip between two processes, python-can only."""
    r = subprocess.run([sys.executable, str(Path(__file__).with_name("udp_floor.py")),
                        str(cycles), str(priority), "239.74.163.6"], cwd=ROOT,
                       capture_output=True, text=True, timeout=60 + 3 * cycles * 1e-3)
    if r.returncode != 0:
        return {"error": f"udp_floor.py: exit {r.returncode}: {r.stderr.strip()[-300:]}"}
    out: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def lockstep(tmp: Path, scenario: str) -> dict[str, Any]:
    try:
        return _lockstep(tmp, scenario)
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def _lockstep(tmp: Path, scenario: str) -> dict[str, Any]:
    channel = "239.74.163.8"
    run_dir = tmp / "lockstep"
    run_dir.mkdir()
    emu = Proc([str(BIN / "drive-emulator"), "-i", "udp_multicast", "-c", channel,
                "--scenario", scenario], "lockstep-emulator", run_dir)
    try:
        time.sleep(1.0)
        summary = run_dir / "summary.json"
        t0 = time.monotonic()
        r = subprocess.run([str(BIN / "gimbal-rt"), "sim", scenario, "--bus", "external",
                            "-i", "udp_multicast", "-c", channel, "--summary", str(summary)],
                           cwd=ROOT, capture_output=True, text=True, timeout=600)
        wall = time.monotonic() - t0
        if r.returncode != 0:
            return {"error": f"sim --bus external: exit {r.returncode}: "
                             + " | ".join(r.stderr.strip().splitlines()[-3:])}
        s = json.loads(summary.read_text())
        return {"scenario": scenario, "realtime_factor": s.get("realtime_factor"),
                "cycles": s.get("cycles"), "duration_s": s.get("duration_s"),
                "pointing_rms_deg": (s.get("pointing_error_deg") or {}).get("rms"),
                "wall_s_with_startup": wall}
    finally:
        emu.stop()


def main(plan: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"plan": plan}
    with tempfile.TemporaryDirectory(prefix="gimbal-bench-") as d:
        tmp = Path(d)
        out["cyclictest"] = run_cyclictest(int(plan["main_s"] * 1000), plan["priority"]
                                           ).as_dict()
        out["transport"] = transport_floor(int(plan["main_s"] * 1000), int(plan["priority"]))
        prio = int(plan["priority"])
        out["main"] = service_run(tmp, plan["main_s"], True, "main", prio)
        out["pairs"] = []
        out["floods"] = []
        for i in range(plan["pairs"]):
            out["pairs"].append([service_run(tmp, plan["pair_s"], False, f"quiet{i}", prio),
                                 service_run(tmp, plan["pair_s"], True, f"loaded{i}", prio)])
            out["floods"].append(service_run(tmp, plan["pair_s"], False, f"flood{i}", prio,
                                             flood=True))
        out["lockstep"] = lockstep(tmp, plan["scenario"])
    return out


if __name__ == "__main__":
    result = main(json.loads(Path(sys.argv[1]).read_text()))
    print(json.dumps(result))
