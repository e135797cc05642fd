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
3. the windows run: one drive-emulator + ``gimbal-rt run`` whose ``rounds`` x 3 windows of
   ``window_s`` each are quiet, loaded (as the main run) or flooded (10,000 goal puts/s from
   tests/reliability/flood.py, its own process started once, ``--gate``), the order rotated
   each round; every cycle's lateness read back from the service's MCAP log (``/gimbal/cycle``,
   plain mcap + json) by the window's cycle numbers (``status`` ``k`` at its edges), the first
   ``SETTLE_S`` of each window left out; and, from the same log's ``/can/frames``, each cycle's
   drives' answer time (SYNC out to the last TPDO1 in), what the drives' stand-in took;
4. ``gimbal-rt sim SCENARIO --bus external`` in lockstep against ``drive-emulator
   --scenario SCENARIO``: the summary's real-time factor;
5. pointing: the goals of ``pointing`` (tests/bench/pointing.toml) through ``gimbal-rt run``
   against a ``drive-emulator --scenario`` of it, then through ``sim --bus external`` in
   lockstep against another; the pointing error of each from its log.

``GIMBAL_BENCH_REGRESSION`` (regression.py) puts a known regression back for the session's
service runs; a plan's ``parts`` selects which of 1.-5. run (all by default).

Why windows in one run, not runs of their own: runs of their own differed in where their
deadlines fell against the kernel's tick (gimbal_rt.cycle.phase: quiet runs had 0.1 to
14 % late cycles before the clock chose its phase) and in the host's load, which drifts over
minutes; windows of a few seconds in one run, rotated and pooled, share both, so what differs
between the settings is the setting.
"""

from __future__ import annotations

import json
import math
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

import regression
import zenoh
from rt import run_cyclictest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "tests"))  # tests/helpers: plain zenoh queries, the kinematics
BIN = Path(sys.executable).parent
GIMBAL = "g1"
ENDPOINT = "tcp/127.0.0.1:7447"  # the service's default; the namespace is private
READY_S = 30.0  # s for `gimbal-rt run` to print its ready line
TERM_S = 5.0  # s for it to exit after SIGTERM (its budget is 2 s, issue [R]; measured here)
GOALS = ({"target": [1.0, 1.0, 0.5], "tilt": 0.1, "arrive": 1.0},
         {"target": [1.0, -0.5, 0.2], "tilt": -0.1, "arrive": 1.0})
SETTLE_S = 0.5  # s at the start of a window not counted (the last window's backlog drains)
SETTINGS = ("quiet", "loaded", "flood")
#: The parts of a session (module docstring, 1.-5.); a plan's ``parts`` may name fewer (a
#: regression run: only the part whose budget it is meant to fail).
PARTS = ("main", "windows", "lockstep", "pointing")
POINTING = "tests/bench/pointing.toml"  # the pointing part's goals (5.), relative to ROOT
#: The CPUs of the installed service (deploy/gimbal-rt.toml ``realtime.cpu = "last"``): its
#: cycle alone on the last CPU, everything else on the others. The drives' emulator, the
#: flooder and this driver (its zenoh client, its readers) stand for other machines: they run
#: on the others too (main() moves this process there; its children are born there), so what
#: reaches the cycle's CPU is what would reach it on a gateway. cyclictest and the transport's
#: floor measure on the cycle's CPU.
CPUS = sorted(os.sched_getaffinity(0))
CYCLE_CPU = CPUS[-1]
OTHER_CPUS = set(CPUS[:-1]) or {CYCLE_CPU}


def _emulator(priority: int) -> list[str]:
    """``drive-emulator`` under SCHED_FIFO ``priority``: the drives answer a SYNC in time, as
    real drives (hardware) do, instead of waiting for a shared VM's scheduler; what is measured
    is then the service's loop, not the emulator's turn on the CPU."""
    return ["chrt", "-f", str(max(1, priority)), str(BIN / "drive-emulator")]


def _all_cpus(argv: list[str]) -> list[str]:
    """``argv`` on every CPU (a child of this driver is born on the others only): the service
    reserves its cycle's CPU itself, the lockstep pair uses them all."""
    return ["taskset", "-c", ",".join(map(str, CPUS)), *argv]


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
                emulator_priority: int, ready_s: float = READY_S,
                emulator_args: tuple[str, ...] = ()) -> Iterator[Rig]:
    """The emulator on udp_multicast ``channel`` (``emulator_args`` added, e.g. its
    ``--scenario``), then the service with ``config`` once its nodes have booted, ready
    (started through regression.py where the benchmark puts a regression back); whatever
    happens, everything is stopped at the end."""
    emu = Proc(_emulator(emulator_priority) + ["-i", "udp_multicast", "-c", channel,
                                               *emulator_args],
               f"{tag}-emulator", run_dir)
    svc: Proc | None = None
    rig: Rig | None = None
    try:
        time.sleep(1.0)  # the emulator's nodes boot before the master looks for them
        svc = Proc(_all_cpus([*regression.service_argv(BIN / "gimbal-rt"), "run",
                              "--config", str(config)]),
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


def thread_cpu_s(pid: int) -> dict[str, float]:
    """User + system CPU time (s) of each thread of a process so far, by ``tid name``."""
    out: dict[str, float] = {}
    for tid in os.listdir(f"/proc/{pid}/task"):
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                text = f.read()
        except OSError:
            continue  # the thread ended
        name = text[text.index("(") + 1:text.rindex(")")]
        fields = text.rsplit(")", 1)[1].split()
        out[f"{tid} {name}"] = (int(fields[11]) + int(fields[12])) / _clk_tck()
    return out


class Proc:
    """A child process whose stdout lines are collected by a thread (so it never blocks)."""

    def __init__(self, argv: list[str], name: str, log_dir: Path, stdin: bool = False) -> None:
        self.name = name
        self.err_path = log_dir / f"{name}.stderr"
        self._err = open(self.err_path, "w")  # closed in stop()
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=self._err, text=True,
                                  cwd=ROOT, stdin=subprocess.PIPE if stdin else None)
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

    def wait_line(self, word: str, after: int, timeout: float = 10.0) -> None:
        """Until a line ``word`` comes after the first ``after`` lines."""
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if word in self.lines[after:]:
                return
            if self.p.poll() is not None:
                break
            time.sleep(0.01)
        raise RuntimeError(f"{self.name}: no {word!r} line within {timeout:g} s: stderr: "
                           f"{self.stderr_tail()}")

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

    def say(self, line: str) -> None:
        """A line to its stdin (``stdin=True``)."""
        assert self.p.stdin is not None
        self.p.stdin.write(line + "\n")
        self.p.stdin.flush()

    def finish(self, timeout: float = TERM_S) -> tuple[int | None, float]:
        """End of its input, then as :meth:`stop` once it has exited or ``timeout`` passed."""
        if self.p.stdin is not None and not self.p.stdin.closed:
            try:
                self.p.stdin.close()
            except OSError:
                pass  # it exited already
        try:
            self.p.wait(timeout)
        except subprocess.TimeoutExpired:
            pass
        return self.stop()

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
    from helpers.net import query

    body = query(session, f"gimbal/{GIMBAL}/status", None, timeout)
    if not isinstance(body, dict) or "zenoh_error" in body:
        raise RuntimeError(f"status: no answer ({body})")
    return body


def wait_cycle(session: zenoh.Session, k: int, timeout: float, step: float
               ) -> dict[str, Any]:
    """``status`` once the service has run cycle ``k`` (``k`` numbers the cycles that ran: a
    stall's skipped ones have none), or the last one after ``timeout`` s."""
    end = time.monotonic() + timeout
    status = query_status(session)
    while int(status["k"]) < k and time.monotonic() < end:
        time.sleep(step)
        status = query_status(session)
    return status


def command(session: zenoh.Session, body: dict[str, Any], timeout: float = 3.0
            ) -> dict[str, Any]:
    """A query on ``command`` (a goal, or a command) and its reply."""
    from helpers.net import query

    reply = query(session, f"gimbal/{GIMBAL}/command", body, timeout)
    return reply if isinstance(reply, dict) else {"ok": False, "error": "no reply"}


def service_config(tmp: Path, channel: str, priority: int, missed_tpdo: int = 50) -> Path:
    """The installed file's settings (deploy/gimbal-rt.toml: the defaults, the cycle's CPU
    "last") but for the bus, the log folder, (explicitly) the priority, and the stop policy:
    this benchmark measures the loop's timing over whole runs, so overruns and late TPDOs are
    counted, not stops, and the drives' 1.5-period SYNC watchdog is off (this VM stalls for
    milliseconds, cyclictest's max shows it too). The stops themselves are tested
    in tests/test_cycle.py, tests/test_master_health.py and the fault campaign."""
    path = tmp / "gimbal-rt.toml"
    realtime = regression.config_lines("realtime")
    if not any(line.startswith("priority") for line in realtime):
        realtime.append(f"priority = {priority}")
    fieldbus = ["sync_watchdog = false", *regression.config_lines("fieldbus")]
    path.write_text(f'id = "{GIMBAL}"\n[bus]\ninterface = "udp_multicast"\n'
                    f'channel = "{channel}"\n[zenoh]\nlisten = ["{ENDPOINT}"]\n'
                    f'[log]\ndirectory = "{tmp / "log"}"\n[realtime]\n'
                    + "".join(f"{line}\n" for line in realtime) + 'cpu = "last"\n'
                    f'[health]\nmissed_tpdo = {missed_tpdo}\noverruns = 0\n[fieldbus]\n'
                    + "".join(f"{line}\n" for line in fieldbus))
    return path


class Load:
    """The main run's load, switched on and off: a goal every 100 ms (each replacing the last)
    and subscribers to ``state`` and ``events``; what it saw, counted."""

    def __init__(self, session: zenoh.Session) -> None:
        self.session = session
        self.states = 0
        self.events: list[dict[str, Any]] = []
        self.sent = 0
        self.seconds = 0.0

    def _state(self, _s: zenoh.Sample) -> None:
        self.states += 1

    def _event(self, s: zenoh.Sample) -> None:
        self.events.append(json.loads(s.payload.to_string()))

    def run(self, seconds: float) -> None:
        """The load for ``seconds``, subscribers declared for as long."""
        subs = [self.session.declare_subscriber(f"gimbal/{GIMBAL}/state", self._state),
                self.session.declare_subscriber(f"gimbal/{GIMBAL}/events", self._event)]
        t0 = next_goal = time.monotonic()
        end = t0 + seconds
        while (now := time.monotonic()) < end:
            if now >= next_goal:
                self.session.put(f"gimbal/{GIMBAL}/goal", json.dumps(GOALS[self.sent % 2]))
                self.sent += 1
                next_goal += 0.1
            time.sleep(max(0.0, min(next_goal, end) - time.monotonic()))
        for sub in subs:
            sub.undeclare()
        self.seconds += time.monotonic() - t0

    def figures(self) -> dict[str, Any]:
        accepted = sum(1 for e in self.events if e.get("kind") == "goal_accepted"
                       and not str(e.get("id")).startswith("flood-"))
        return {"goals_sent": self.sent, "goals_accepted": accepted,
                "state_hz": self.states / self.seconds if self.seconds else None}


def service_run(tmp: Path, seconds: float, tag: str, priority: int) -> dict[str, Any]:
    """drive-emulator + `gimbal-rt run`, loaded for ``seconds`` after ready; what went wrong
    as ``error`` (the rest of the session goes on)."""
    try:
        return _service_run(tmp, seconds, tag, priority)
    except Exception as exc:
        return {"tag": tag, "loaded": True, "error": f"{type(exc).__name__}: {exc}"}


def _service_run(tmp: Path, seconds: float, tag: str, priority: int) -> dict[str, Any]:
    channel = "239.74.163.7"
    run_dir = tmp / tag
    run_dir.mkdir()
    config = service_config(run_dir, channel, priority)
    with service_rig(run_dir, tag, channel, config, priority - 1) as rig:
        session, svc = rig.session, rig.svc
        assert session is not None
        load = Load(session)
        cpu0, t0, thr0 = cpu_s(svc.p.pid), time.monotonic(), thread_cpu_s(svc.p.pid)
        k0 = query_status(session).get("k", 0)
        load.run(seconds)
        status = query_status(session)
        cpu1, t1, thr1 = cpu_s(svc.p.pid), time.monotonic(), thread_cpu_s(svc.p.pid)
        rc, took = rig.stop()
        cycles = max(1, int(status.get("k", 0)) - int(k0))
        threads = {name: round((s - thr0.get(name, 0.0)) / cycles * 1e6, 1)
                   for name, s in thr1.items()}
        top = dict(sorted(threads.items(), key=lambda kv: -kv[1])[:6])
        return {"tag": tag, "loaded": True, "seconds": t1 - t0, "status": status,
                "cpu_per_cycle_us": (cpu1 - cpu0) / cycles * 1e6, "cycles_measured": cycles,
                "thread_cpu_per_cycle_us": top,
                **load.figures(), "exit_code": rc, "exit_s": took,
                "service_tail": svc.lines[-3:]}


def windows_run(tmp: Path, rounds: int, window_s: float, priority: int) -> dict[str, Any]:
    """The windows run (module docstring, 3.); what went wrong as ``error``."""
    try:
        return _windows_run(tmp, rounds, window_s, priority)
    except Exception as exc:
        return {"tag": "windows", "error": f"{type(exc).__name__}: {exc}"}


def _windows_run(tmp: Path, rounds: int, window_s: float, priority: int) -> dict[str, Any]:
    channel = "239.74.163.5"
    run_dir = tmp / "windows"
    run_dir.mkdir()
    config = service_config(run_dir, channel, priority)
    windows: list[dict[str, Any]] = []
    with service_rig(run_dir, "windows", channel, config, priority - 1) as rig:
        session = rig.session
        assert session is not None
        load = Load(session)
        flooder = Proc([sys.executable, "-m", "tests.reliability.flood", "--connect",
                        ENDPOINT, "--key", f"gimbal/{GIMBAL}/goal", "--rate", "10000",
                        "--duration", "3600", "--gate"], "windows-flood", run_dir,
                       stdin=True)
        try:
            flooder.wait_line("off", 0)  # its session is open, the gate read
            for r in range(rounds):
                for i in range(len(SETTINGS)):
                    name = SETTINGS[(i + r) % len(SETTINGS)]
                    if name == "flood":
                        n = len(flooder.lines)
                        flooder.say("on")
                        flooder.wait_line("on", n)
                    time.sleep(SETTLE_S)
                    k0 = query_status(session)["k"]
                    if name == "loaded":
                        load.run(window_s)
                    else:
                        time.sleep(window_s)
                    k1 = query_status(session)["k"]
                    if name == "flood":
                        n = len(flooder.lines)
                        flooder.say("off")
                        flooder.wait_line("off", n)
                    windows.append({"name": name, "round": r, "k0": k0, "k1": k1})
            status = query_status(session)
        finally:
            flooder.finish()
        rc, took = rig.stop()
    lateness, answer = _log_lateness(run_dir / "log", windows)
    return {"tag": "windows", "loaded": False, "status": status, "windows": windows,
            "lateness_us": lateness, "drives_answer_us": answer, **load.figures(),
            "flood": flooder.lines[-1:] or None, "exit_code": rc, "exit_s": took}


def _log_lateness(folder: Path, windows: list[dict[str, Any]]
                  ) -> tuple[dict[str, list[float]], dict[str, list[float]]]:
    """Every logged cycle's ``lateness_us`` inside the windows, pooled per setting; each window
    gets the number of its cycles the log holds (``logged``; a writer that fell behind drops
    rows, counted in the log's own ``log_dropped`` events). Beside it, per setting, the drives'
    answer time of each cycle: from the SYNC the master sent to the last of the three TPDO1s
    it received, by the frames' own times in ``/can/frames`` (the socket's receive times; the
    master's send time), so that what the drives' stand-in took is told apart from what the
    cycle took (printed only)."""
    from mcap.reader import make_reader

    where: dict[int, dict[str, Any]] = {}
    for w in windows:
        w["logged"] = 0
        for k in range(int(w["k0"]), int(w["k1"])):
            where[k] = w
    pooled: dict[str, list[float]] = {name: [] for name in SETTINGS}
    answer: dict[str, list[float]] = {name: [] for name in SETTINGS}
    for path in sorted(folder.glob("*.mcap")):
        with open(path, "rb") as f:
            for _schema, channel, msg in make_reader(f).iter_messages(
                    topics=["/gimbal/cycle", "/can/frames"]):
                row = json.loads(msg.data)
                win = where.get(int(row["cycle"]))
                if win is None:
                    continue
                if channel.topic == "/can/frames":
                    a = _answer_us(row["frames"])
                    if a is not None:
                        answer[win["name"]].append(a)
                elif row["lateness_us"] is not None:
                    win["logged"] += 1
                    pooled[win["name"]].append(float(row["lateness_us"]))
    return pooled, answer


def _answer_us(frames: list[dict[str, Any]]) -> float | None:
    """SYNC (0x080, sent) to the last TPDO1 (0x181-0x183, received) of one cycle's frames, us
    (None: not all of them in this cycle)."""
    sync = [f["wall_t"] for f in frames if f["id"] == 0x80 and not f["rx"]]
    tpdo = [f["wall_t"] for f in frames if 0x181 <= f["id"] <= 0x183 and f["rx"]]
    if not sync or len(tpdo) < 3:
        return None
    return (max(tpdo) - sync[0]) * 1e6


def transport_floor(cycles: int, priority: int) -> dict[str, Any]:
    """udp_floor.py: the udp_multicast round trip between two processes, python-can only."""
    r = subprocess.run([sys.executable, str(Path(__file__).with_name("udp_floor.py")),
                        str(cycles), str(priority), "239.74.163.6", str(CYCLE_CPU)], cwd=ROOT,
                       capture_output=True, text=True, timeout=60 + 3 * cycles * 1e-3)
    if r.returncode != 0:
        return {"error": f"udp_floor.py: exit {r.returncode}: {r.stderr.strip()[-300:]}"}
    out: dict[str, Any] = json.loads(r.stdout.strip().splitlines()[-1])
    return out


def lockstep(tmp: Path, scenario: str, tag: str = "lockstep",
             channel: str = "239.74.163.8") -> dict[str, Any]:
    try:
        return _lockstep(tmp, scenario, tag, channel)
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def _lockstep(tmp: Path, scenario: str, tag: str, channel: str) -> dict[str, Any]:
    run_dir = tmp / tag
    run_dir.mkdir()
    emu = Proc(_all_cpus([str(BIN / "drive-emulator"), "-i", "udp_multicast", "-c", channel,
                          "--scenario", scenario]), "lockstep-emulator", run_dir)
    try:
        time.sleep(1.0)
        summary = run_dir / "summary.json"
        t0 = time.monotonic()
        r = subprocess.run(_all_cpus([str(BIN / "gimbal-rt"), "sim", scenario, "--bus",
                                      "external", "-i", "udp_multicast", "-c", channel,
                                      "--summary", str(summary),
                                      "--out", str(run_dir / "sim.mcap")]),
                           cwd=ROOT, capture_output=True, text=True, timeout=600)
        wall = time.monotonic() - t0
        if r.returncode != 0:
            return {"error": f"sim --bus external: exit {r.returncode}: "
                             + " | ".join(r.stderr.strip().splitlines()[-3:])}
        s = json.loads(summary.read_text())
        return {"scenario": scenario, "realtime_factor": s.get("realtime_factor"),
                "cycles": s.get("cycles"), "duration_s": s.get("duration_s"),
                "pointing_rms_deg": (s.get("pointing_error_deg") or {}).get("rms"),
                "wall_s_with_startup": wall, "log": str(run_dir / "sim.mcap")}
    finally:
        emu.stop()


def pointing_rms_deg(logs: list[Path], cycles: int) -> dict[str, Any]:
    """RMS and max (deg) of the angle between the optical axes of ``q_meas`` and ``q_ref``
    (tests/helpers/pointing.py: the thesis' kinematics, not gimbal_rt's) over ``cycles``
    logged cycles from the first goal's acceptance (its ``goal_accepted`` on /gimbal/goal);
    the cycles the log lacks in that span are counted, not filled."""
    from mcap.reader import make_reader

    from helpers.pointing import angle_deg, optical_axis_world

    rows: dict[int, tuple[list[float], list[float]]] = {}
    accepted: list[int] = []
    for path in logs:
        with open(path, "rb") as f:
            for _s, ch, msg in make_reader(f).iter_messages(topics=["/gimbal/cycle",
                                                                    "/gimbal/goal"]):
                row = json.loads(msg.data)
                if ch.topic == "/gimbal/goal":
                    if row.get("kind") == "goal_accepted":
                        accepted.append(int(row["cycle"]))
                else:
                    rows[int(row["cycle"])] = (row["q_ref"], row["q_meas"])
    if not accepted:
        raise RuntimeError("pointing: no goal_accepted in the log")
    start = min(accepted)
    sq, worst, n = 0.0, 0.0, 0
    for k in range(start, start + cycles):
        if k not in rows:
            continue
        ref, meas = rows[k]
        a = angle_deg(optical_axis_world(meas), tuple(optical_axis_world(ref)))
        sq += a * a
        worst = max(worst, a)
        n += 1
    if n == 0:
        raise RuntimeError("pointing: no logged cycle after the first goal")
    return {"rms_deg": math.sqrt(sq / n), "max_deg": worst, "cycles": n, "first": start,
            "missing": cycles - n}


def pointing(tmp: Path, scenario: str, priority: int) -> dict[str, Any]:
    """The goals of ``scenario`` (tests/bench/pointing.toml) through ``gimbal-rt run`` against
    a ``drive-emulator --scenario`` of it, sent as ``command`` queries (each reply says it was
    taken) once the service has run as many cycles as the first goal's ``at``; then through
    ``sim --bus external`` in lockstep against another such emulator; the pointing error of
    both from their logs (:func:`pointing_rms_deg`)."""
    try:
        return _pointing(tmp, scenario, priority)
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}"}


def _pointing(tmp: Path, scenario: str, priority: int) -> dict[str, Any]:
    import tomllib

    channel = "239.74.163.9"
    with open(ROOT / scenario, "rb") as f:
        scen = tomllib.load(f)
    duration = float(scen["duration"])
    k_goals = round(float(scen["goal"][0]["at"]) * 1000)  # every goal sent at the first's
    cycles = round(duration * 1000) - 1 - k_goals  # lockstep logs cycles 0 .. duration - 1
    run_dir = tmp / "pointing"
    run_dir.mkdir()
    config = service_config(run_dir, channel, priority)
    with service_rig(run_dir, "pointing", channel, config, priority - 1,
                     emulator_args=("--scenario", str(ROOT / scenario))) as rig:
        session = rig.session
        assert session is not None
        # as command queries: each reply says the goal was taken (a put, or an event
        # published before this session's subscriber reached the router, can be lost)
        k0 = int(wait_cycle(session, k_goals, 30.0, 0.05)["k"])  # the same hold first
        replies = [command(session, {"target": g["target"], "tilt": g.get("tilt", 0.0),
                                     "arrive": g["arrive"],
                                     "queue": bool(g.get("queue", False))})
                   for g in scen["goal"]]
        # the span in cycles, as lockstep's, whatever wall time it takes (at most three times)
        status = wait_cycle(session, k0 + cycles + 100, 3 * (duration - k_goals / 1000), 0.5)
        rig.stop()
    rt = pointing_rms_deg(sorted((run_dir / "log").glob("*.mcap")), cycles)
    ls = lockstep(tmp, scenario, "pointing-lockstep", "239.74.163.10")
    if "error" in ls:
        return {"error": f"lockstep: {ls['error']}", "realtime": rt}
    lk = pointing_rms_deg([Path(ls["log"])], cycles)
    t = status.get("timing", {})
    return {"scenario": scenario, "realtime": rt, "lockstep": lk,
            "goals_sent": len(replies), "goals_accepted": sum(r.get("ok") is True
                                                              for r in replies),
            "refusals": [r for r in replies if r.get("ok") is not True],
            "sim_summary_rms_deg": ls.get("pointing_rms_deg"), "state": status.get("state"),
            "faults": status.get("faults"),
            "timing": {k: t.get(k) for k in ("cycles", "misses", "overruns", "stalls",
                                             "lateness_p99_us")},
            "missed_tpdo": status.get("missed_tpdo", t.get("missed_tpdo"))}


def main(plan: dict[str, Any]) -> dict[str, Any]:
    out: dict[str, Any] = {"plan": plan, "cpus": {"cycle": CYCLE_CPU,
                                                  "others": sorted(OTHER_CPUS)},
                           "regression": regression.active()}
    parts = set(plan.get("parts") or PARTS)
    os.sched_setaffinity(0, OTHER_CPUS)  # before any thread of this process (CPUS above)
    with tempfile.TemporaryDirectory(prefix="gimbal-bench-") as d:
        tmp = Path(d)
        prio = int(plan["priority"])
        if "main" in parts:
            out["cyclictest"] = run_cyclictest(int(plan["main_s"] * 1000), prio,
                                               cpu=CYCLE_CPU).as_dict()
            out["transport"] = transport_floor(int(plan["main_s"] * 1000), prio)
            out["main"] = service_run(tmp, plan["main_s"], "main", prio)
        if "windows" in parts:
            out["windows"] = windows_run(tmp, int(plan["rounds"]), float(plan["window_s"]),
                                         prio)
        if "lockstep" in parts:
            out["lockstep"] = lockstep(tmp, plan["scenario"])
        if "pointing" in parts:
            out["pointing"] = pointing(tmp, plan.get("pointing", POINTING), prio)
    return out


if __name__ == "__main__":
    result = main(json.loads(Path(sys.argv[1]).read_text()))
    print(json.dumps(result))
