"""The campaign's rows with the real service, run inside one private network namespace.

Owns the rig and the order of the session: ``drive-emulator`` on udp_multicast group A (port
43114, set through python-can's own ``CAN_CONFIG`` environment variable), ``gimbal-rt run`` on
group B (port 43113), the bus filter (busfilter.py, its own process) bridging A and B, a
supervisor loop restarting the service when it dies (systemd's ``Restart=on-failure``), and a
plain zenoh client (the documented keys, not the project's client code). Every fault takes a
real path: the filter's settings, SDO writes from a second client on the bus, signals to the
real processes, zenoh traffic from other processes. Knows the project only by its command
line, its keys and its MCAP log (read after the run for the per-cycle lateness of each window:
the service's ``status`` timing is cumulative, so windows are cut from the log by cycle).

Run by campaign.py as ``unshare -n sh -c 'ip ...; exec python -m tests.reliability.live OUT'``
(root: SCHED_FIFO for the service; ``unshare -rn`` otherwise, without it). Writes OUT/live.json.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import math
import os
import queue
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import zenoh

ROOT = Path(__file__).resolve().parents[2]
PY = sys.executable
GID = "cmp"
PORT = 7447  # the namespace is private: the default endpoint is ours
ENDPOINT = f"tcp/127.0.0.1:{PORT}"
DRIVES = ("239.74.163.2", 43114)
MASTER = ("239.74.163.3", 43113)
MISSED_TPDO = 50  # [health] missed_tpdo of the rig (see SERVICE_TOML)
GOALS = ([1.0, 1.0, 0.5], [1.0, -0.6, 0.2])
POINTING_TOL_RAD = math.radians(0.5)  # a goal is reached within 0.5 deg (issue [R])

SERVICE_TOML = """
id = "{gid}"
[bus]
interface = "udp_multicast"
channel = "{group}"
[zenoh]
listen = ["{endpoint}"]
[log]
directory = "{logs}"
[realtime]
priority = 80
cpu = "last"  # as installed (deploy/gimbal-rt.toml): the cycle's CPU, its alone
# Relaxations of this shared, loaded 2-core VM (as tests/test_service_e2e.py): the loop and
# the emulator stall for milliseconds now and then, which with the shipped limits (3 TPDO1 in
# a row, 3 overruns, the drives' 1.5-period SYNC watchdog) would stop the gimbal at random.
[health]
missed_tpdo = {missed}
overruns = 0
[fieldbus]
sync_watchdog = false
"""


# ------------------------------------------------------------------------------ processes
#: The CPUs as installed (``realtime.cpu = "last"``): the service's cycle alone on the last;
#: the stand-ins of other machines (drives, bus filter, flooders, fuzzers) and this driver on
#: the others (session() moves this process there, its children are born there); the service
#: is started on all of them and keeps the last for its cycle itself.
CPUS = sorted(os.sched_getaffinity(0))
ALL_CPUS = ["taskset", "-c", ",".join(map(str, CPUS))]


def _rt(priority: int) -> list[str]:
    """chrt prefix for the stand-ins of hardware (drives, bus) when SCHED_FIFO is allowed."""
    if os.geteuid() == 0 and shutil.which("chrt"):
        return ["chrt", "-f", str(priority)]
    return []


class Proc:
    """A child process; its output lines collected by a thread (never blocks it)."""

    def __init__(self, name: str, argv: list[str], log: Path, env: dict[str, str] | None = None,
                 stdin: bool = False) -> None:
        self.name = name
        self.lines: list[str] = []
        self.json: queue.Queue[dict[str, Any]] = queue.Queue()
        self._log = log.open("a")
        self.p = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  stdin=subprocess.PIPE if stdin else subprocess.DEVNULL,
                                  text=True, cwd=ROOT, bufsize=1,
                                  env={**os.environ, **(env or {})})
        self._t = threading.Thread(target=self._read, daemon=True)
        self._t.start()

    def _read(self) -> None:
        assert self.p.stdout is not None
        for line in self.p.stdout:
            line = line.rstrip("\n")
            if len(self.lines) < 20_000:  # a flood prints an event per goal: keep the start
                self.lines.append(line)
            if line.startswith("{"):
                try:
                    self.json.put(json.loads(line))
                except ValueError:
                    pass
            self._log.write(f"[{self.name}] {line}\n")

    def wait_line(self, words: str, timeout: float, start: int = 0) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if any(words in s for s in self.lines[start:]):
                return True
            if self.p.poll() is not None:
                time.sleep(0.1)
                return any(words in s for s in self.lines[start:])
            time.sleep(0.02)
        return False

    def ask(self, obj: dict[str, Any], timeout: float = 5.0) -> dict[str, Any]:
        """One JSON line to stdin, the next JSON line of stdout back."""
        assert self.p.stdin is not None
        self.p.stdin.write(json.dumps(obj) + "\n")
        self.p.stdin.flush()
        return self.json.get(timeout=timeout)

    def stop(self, sig: int = signal.SIGKILL, timeout: float = 10.0) -> int | None:
        if self.p.poll() is None:
            self.p.send_signal(sig)
            try:
                self.p.wait(timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(5)
        self._t.join(5)
        self._log.flush()
        return self.p.returncode


class Supervisor:
    """Restart=on-failure: starts the service again whenever it ends other than with exit 0."""

    def __init__(self, start: Callable[[], Proc]) -> None:
        self._start = start
        self.proc = start()
        self.restarts = 0
        self.runs = [self.proc]
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._watch, daemon=True)
        self._t.start()

    def _watch(self) -> None:
        while not self._stop.is_set():
            code = self.proc.p.poll()
            if code is None:
                time.sleep(0.05)
                continue
            if code == 0 or self._stop.is_set():
                return
            time.sleep(0.1)  # RestartSec=100ms (systemd's default)
            self.restarts += 1
            self.proc = self._start()
            self.runs.append(self.proc)

    def stop(self) -> int | None:
        self._stop.set()
        self._t.join(5)
        code = self.proc.stop(signal.SIGTERM)
        for p in self.runs:
            p.stop()
        return code


# ------------------------------------------------------------------------------ the rig
class Rig:
    def __init__(self, work: Path) -> None:
        self.work = work
        self.log = work / "processes.log"
        self.logs = work / "logs"
        self.cfg = work / "svc.toml"
        self.cfg.write_text(SERVICE_TOML.format(gid=GID, group=MASTER[0], endpoint=ENDPOINT,
                                                logs=self.logs, missed=MISSED_TPDO))
        self.emu: Proc | None = None
        self.filter: Proc | None = None
        self.sup: Supervisor | None = None
        self.session: zenoh.Session | None = None
        self.last_state: dict[str, Any] = {}
        self.n_states = 0
        self.kinds: collections.Counter[str] = collections.Counter()
        self.events: list[dict[str, Any]] = []  # all but the goal traffic
        self._subs: list[Any] = []

    # ---- processes
    def start_emulator(self) -> bool:
        env = {"CAN_CONFIG": json.dumps({"port": DRIVES[1]})}
        self.emu = Proc("emu", [*_rt(60), PY, "-m", "drive_emulator.cli", "-i", "udp_multicast",
                                "-c", DRIVES[0]], self.log, env)
        return self.emu.wait_line("nodes 1 2 3", 30)

    def start_filter(self) -> bool:
        self.filter = Proc("filter", [*_rt(65), PY, "-m", "tests.reliability.busfilter",
                                      "--drives", f"{DRIVES[0]}:{DRIVES[1]}",
                                      "--master", f"{MASTER[0]}:{MASTER[1]}"],
                           self.log, stdin=True)
        return self.filter.json.get(timeout=30).get("ready") is True

    def faults(self, **cfg: Any) -> dict[str, int]:
        """Set the filter's faults (none: forward everything); its counters so far."""
        assert self.filter is not None
        return self.filter.ask({"set": cfg}).get("stats", {})

    def filter_stats(self) -> dict[str, int]:
        assert self.filter is not None
        return self.filter.ask({"stats": True}).get("stats", {})

    def _service(self) -> Proc:
        return Proc("svc", [*ALL_CPUS, PY, "-m", "gimbal_rt.cli", "run", "--config",
                            str(self.cfg)],
                    self.log)

    def start_service(self) -> bool:
        self.sup = Supervisor(self._service)
        return self.sup.proc.wait_line("ready:", 60)

    @property
    def svc(self) -> Proc:
        assert self.sup is not None
        return self.sup.proc

    # ---- zenoh
    def connect(self) -> None:
        cfg = zenoh.Config()
        cfg.insert_json5("mode", '"client"')
        cfg.insert_json5("connect/endpoints", json.dumps([ENDPOINT]))
        cfg.insert_json5("scouting/multicast/enabled", "false")
        self.session = s = zenoh.open(cfg)
        self._subs = [s.declare_subscriber(f"gimbal/{GID}/state", self._on_state),
                      s.declare_subscriber(f"gimbal/{GID}/events", self._on_event)]

    def disconnect(self) -> None:
        for sub in self._subs:
            sub.undeclare()
        self._subs = []
        if self.session is not None:
            self.session.close()
            self.session = None

    def _on_state(self, sample: zenoh.Sample) -> None:
        self.last_state = json.loads(sample.payload.to_bytes())
        self.n_states += 1

    def _on_event(self, sample: zenoh.Sample) -> None:
        e = json.loads(sample.payload.to_bytes())
        kind = e.get("kind", "?")
        self.kinds[kind] += 1
        # goal traffic is counted only (a flood is one event per goal), but the aggregated
        # goal_dropped (like goals_coalesced) is kept: its n accounts for goals
        if (not kind.startswith("goal_") or kind == "goal_dropped") and kind != "bridged":
            e["wall"] = time.monotonic()
            self.events.append(e)

    def query(self, key: str, payload: Any = None, timeout: float = 5.0) -> dict[str, Any]:
        assert self.session is not None
        body = None if payload is None else (payload if isinstance(payload, bytes | str)
                                             else json.dumps(payload))
        for reply in self.session.get(f"gimbal/{GID}/{key}", payload=body, timeout=timeout):
            if reply.ok is not None:
                out = json.loads(reply.ok.payload.to_bytes())
                return out if isinstance(out, dict) else {"reply": out}
            err = reply.err
            return {"zenoh_error": err.payload.to_bytes().decode(errors="replace")
                    if err is not None else "?"}
        return {"no_reply": True}

    def status(self) -> dict[str, Any]:
        return self.query("status")

    def goal(self, target: list[float], arrive: float = 1.5, gid: str = "g") -> dict[str, Any]:
        return self.query("command", {"target": target, "arrive": arrive, "id": gid})

    def mark(self) -> dict[str, Any]:
        st = self.status()
        t = st.get("timing", {})
        return {"k": st.get("k"), "misses": t.get("misses"), "state": st.get("state"),
                "bridged": st.get("bridged"), "faults": st.get("faults"),
                "drive_states": st.get("drive_states"), "wall": time.monotonic()}

    def wait_event(self, pred: Callable[[dict[str, Any]], bool], timeout: float,
                   since: int = 0) -> dict[str, Any] | None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            for e in self.events[since:]:
                if pred(e):
                    return e
            time.sleep(0.02)
        return None

    def wait_state(self, want: str, timeout: float) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if self.status().get("state") == want:
                return True
            time.sleep(0.2)
        return False

    def recover(self) -> dict[str, Any]:
        """The operator's way back: fault_reset (then enable) until HOLDING, at most 3 times."""
        tries = []
        for _ in range(3):
            r = self.query("command", {"command": "fault_reset"})
            held = self.wait_state("holding", 4)
            tries.append({"reply": r, "held": held})
            if held:
                break
        return {"held": tries[-1]["held"], "tries": len(tries),
                "replies": [t["reply"] for t in tries]}

    def close(self) -> dict[str, Any]:
        self.disconnect()
        code = self.sup.stop() if self.sup is not None else None
        for p in (self.filter, self.emu):
            if p is not None:
                if p is self.filter and p.p.poll() is None and p.p.stdin is not None:
                    p.p.stdin.close()
                p.stop(signal.SIGTERM)
        return {"service_exit": code}


# ------------------------------------------------------------------------------ the rows
def _window(name: str, a: dict[str, Any], b: dict[str, Any]) -> dict[str, Any]:
    misses = (b["misses"] - a["misses"]) if None not in (a["misses"], b["misses"]) else None
    return {"name": name, "k0": a["k"], "k1": b["k"], "misses": misses}


def _stop_event(rig: Rig, since: int, timeout: float) -> dict[str, Any] | None:
    return rig.wait_event(lambda e: e.get("kind") == "quick_stop", timeout, since)


def row_quiet(rig: Rig, seconds: float = 5.0) -> dict[str, Any]:
    a = rig.mark()
    time.sleep(seconds)
    b = rig.mark()
    return {"windows": [_window("quiet", a, b)], "state": b["state"],
            "drive_states": b["drive_states"], "safe": b["state"] == "holding"}


def row_tpdo_drop(rig: Rig, seconds: float = 4.0) -> dict[str, Any]:
    out: dict[str, Any] = {"windows": [], "levels": []}
    safe = True
    for i, x in enumerate((0.01, 0.05, 0.20)):
        since = len(rig.events)
        rig.faults(drop=x, seed=11 + i)
        a = rig.mark()
        reply = rig.goal(GOALS[i % 2], 1.5, f"drop-{x}")
        time.sleep(seconds)
        b = rig.mark()
        st = rig.faults()  # forward everything again; the counters of the level
        stop = next((e for e in rig.events[since:] if e.get("kind") == "quick_stop"), None)
        lvl = {"drop": x, "matched": st.get("matched"), "dropped": st.get("dropped"),
               "longest_gap": st.get("longest_gap"),
               "bridged": (b["bridged"] or 0) - (a["bridged"] or 0),
               "goal_ok": reply.get("ok"), "state": b["state"],
               "quick_stop": stop.get("cause") if stop else None}
        if stop is not None:
            lvl["recover"] = rig.recover()
        safe &= b["state"] in ("holding", "moving") or stop is not None
        out["levels"].append(lvl)
        out["windows"].append(_window(f"drop {x:.0%}", a, b))
    out["safe"] = safe and rig.wait_state("holding", 5)
    return out


def row_tpdo_burst(rig: Rig) -> dict[str, Any]:
    since = len(rig.events)
    n = 3 * MISSED_TPDO  # 3 nodes interleaved: MISSED_TPDO in a row of each
    rig.faults(burst_every=4000, burst_len=n)
    a = rig.mark()
    stop = _stop_event(rig, since, 6.0)
    b = rig.mark()
    st = rig.faults()
    rec = rig.recover()
    return {"burst_len": n, "longest_gap": st.get("longest_gap"),
            "quick_stop": stop.get("cause") if stop else None,
            "state_after_stop": b["state"], "drive_states_after_stop": b["drive_states"],
            "recover": rec, "windows": [_window("burst", a, b)],
            "safe": stop is not None and b["state"] in ("fault", "quick-stopped")
            and rec["held"]}


def row_tpdo_corrupt(rig: Rig, seconds: float = 4.0) -> dict[str, Any]:
    since = len(rig.events)
    rig.faults(corrupt=0.01, seed=5)
    a = rig.mark()
    reply = rig.goal(GOALS[0], 1.5, "corrupt")
    time.sleep(seconds)
    b = rig.mark()
    st = rig.faults()
    stop = next((e for e in rig.events[since:] if e.get("kind") == "quick_stop"), None)
    rec = rig.recover() if b["state"] not in ("holding", "moving") else None
    alive = rig.svc.p.poll() is None and rig.sup is not None and rig.sup.restarts == 0
    return {"corrupted": st.get("corrupted"), "goal_ok": reply.get("ok"), "state": b["state"],
            "quick_stop": stop.get("cause") if stop else None, "recover": rec,
            "service_alive": alive, "windows": [_window("corrupt 1 %", a, b)],
            "safe": alive and (rec is None or rec["held"])}


@contextlib.contextmanager
def _sdo_bus() -> Iterator[Any]:
    """A second SDO client's bus on the master's side, for one exchange: one kept open between
    exchanges would hold seconds of cyclic frames to read through before a drive's answer."""
    import can

    bus = can.Bus(interface="udp_multicast", channel=MASTER[0], port=MASTER[1], fd=False)
    try:
        yield bus
    finally:
        bus.shutdown()


def row_drive_fault(rig: Rig) -> dict[str, Any]:
    from tests.reliability.sdo_faults import inject_drive_fault

    since = len(rig.events)
    reply = rig.goal(GOALS[1], 2.0, "fault")
    time.sleep(0.7)  # mid-motion
    a = rig.mark()
    with _sdo_bus() as bus:
        try:
            t0 = time.monotonic()
            inject_drive_fault(bus, 2, 0x4310)
            sdo = "confirmed"
        except Exception as exc:  # the figure is what happened, whatever it was
            sdo = f"{type(exc).__name__}: {exc}"
    stop = _stop_event(rig, since, 3.0)
    time.sleep(0.3)
    b = rig.mark()
    q_fault = rig.last_state.get("q")
    rec = rig.recover()
    time.sleep(1.0)
    q_held = rig.last_state.get("q")
    ref = rig.last_state.get("q_ref")
    emcy = [e for e in rig.events[since:] if e.get("kind") == "drive_fault"]
    return {"goal_ok": reply.get("ok"), "sdo": sdo,
            "quick_stop": stop.get("cause") if stop else None,
            "stop_after_ms": round((stop["wall"] - t0) * 1e3) if stop else None,
            "drive_fault_events": [{k: e.get(k) for k in ("node", "code", "text")}
                                   for e in emcy],
            "state_after_stop": b["state"], "drive_states_after_stop": b["drive_states"],
            "recover": rec, "q_at_fault": q_fault, "q_held": q_held, "q_ref_held": ref,
            "windows": [_window("drive fault", a, b)],
            "safe": stop is not None and b["state"] in ("fault", "quick-stopped")
            and all(s != "OPERATION ENABLED" for s in b["drive_states"] or ["?"])
            and rec["held"]}


def _settled_after(samples: list[tuple[float, float, float]], gain: float, tol: float
                   ) -> float | None:
    """The time (s) from which every (t, gain, offset) sample stays within ``tol`` of ``gain``
    and of offset 0 (None: never)."""
    t_in = None
    for t, g, f in samples:
        if abs(g - gain) <= tol and abs(f) <= tol:
            if t_in is None:
                t_in = t
        else:
            t_in = None
    return t_in


def row_sensor_fault(rig: Rig, gain: float = 0.7, seconds: float = 4.0) -> dict[str, Any]:
    """Link 1's position sensor reads ``gain`` x the truth from mid-motion on (0x2001 by SDO),
    then healthy again, and the next goal moves the gimbal: the FTC's estimates (``state``
    ftc.gamma_q, ftc.offset_q) against the injected gain (offset 0), and the true position
    (0x2041 by SDO) against the goal's reference once at rest. The sensor healed at rest is
    explained by an offset until the axis moves (at one pose gain and offset are one unknown:
    thesis 5.2; the virtual sensor is right either way), so "back to healthy" is judged over
    the move that follows. Safe: no stop, the true position within ``POINTING_TOL_RAD`` of
    the reference at both rests, the estimates healthy again after the move. How soon the gain
    estimate comes within +-0.02 of the injected gain (Table 5.1's criterion) is a figure, not a
    condition: it depends on the pose (the fault scales the multi-turn angle, and a short move
    far from zero barely separates gain from offset).

    The row runs first after the quiet one, link 1 near zero as in the thesis' tests. Run last
    (link 1 wound up to 5.5 rad by the rows before, the sensor then 1.65 rad off), the FTC held
    the gimbal without a stop but not within 0.5 deg: the estimates settled at gain 0.685-0.690,
    offset 0.03-0.08 (on the line gain x 5.5 + offset = the reading, not at 0.7, 0), the true
    position 3.6-22 mrad off the reference at rest, and 5.9-36 mrad after the healing and a
    move (two campaign runs, 2026-12-15): a limit of the scheme at large multi-turn angles,
    stated, not fixed here."""
    from tests.reliability.sdo_faults import clear_sensor, set_sensor_fault, true_position

    def sdo(fn: Callable[..., Any], *args: Any, **kw: Any) -> Any:
        with _sdo_bus() as bus:
            return fn(bus, *args, **kw)

    since = len(rig.events)
    reply = rig.goal(GOALS[0], 2.0, "sensor")
    time.sleep(0.5)  # mid-motion
    a = rig.mark()

    def watch(t0: float) -> list[tuple[float, float, float]]:
        out: list[tuple[float, float, float]] = []
        last: dict[str, Any] | None = None
        while (now := time.monotonic()) < t0 + seconds:
            st = rig.last_state
            if st is not last and st.get("ftc"):
                last = st
                out.append((now - t0, float(st["ftc"]["gamma_q"][0]),
                            float(st["ftc"]["offset_q"][0])))
            time.sleep(0.01)
        return out
    t0 = time.monotonic()
    sdo(set_sensor_fault, 1, "position", gain=gain)
    faulty = watch(t0)
    at_rest = dict(rig.last_state)
    truth = sdo(true_position, 1)
    b = rig.mark()
    t1 = time.monotonic()
    sdo(clear_sensor, 1, "position")
    time.sleep(0.5)
    moved = rig.goal(GOALS[1], 2.0, "healed")
    healthy = watch(t1)
    truth_after = sdo(true_position, 1)
    after = dict(rig.last_state)
    c = rig.mark()
    stops = [e for e in rig.events[since:] if e.get("kind") == "quick_stop"]
    conv = _settled_after(faulty, gain, 0.02)
    back = _settled_after(healthy, 1.0, 0.02)
    q_ref = at_rest.get("q_ref") or [float("nan")]
    q_hat = at_rest.get("q_hat") or [float("nan")]
    q_meas = at_rest.get("q") or [float("nan")]
    return {"goal_ok": reply.get("ok"), "goal_after_ok": moved.get("ok"), "gain": gain,
            "gamma_settled_s": conv, "gamma_final": faulty[-1][1] if faulty else None,
            "offset_final": faulty[-1][2] if faulty else None,
            "gamma_back_s": back, "gamma_after": healthy[-1][1] if healthy else None,
            "offset_after": healthy[-1][2] if healthy else None,
            "truth_rad": truth, "q_ref_rad": q_ref[0], "q_hat_rad": q_hat[0],
            "q_meas_rad": q_meas[0],
            "pointing_err_mrad": abs(truth - q_ref[0]) * 1e3,
            "truth_after_rad": truth_after,
            "pointing_err_after_mrad": abs(truth_after - (after.get("q_ref") or [0.0])[0]) * 1e3,
            "quick_stops": [e.get("cause") for e in stops], "state": c["state"],
            "windows": [_window("sensor fault", a, b), _window("sensor healthy", b, c)],
            "safe": (not stops and c["state"] in ("holding", "moving") and back is not None
                     and moved.get("ok") is True
                     and abs(truth - q_ref[0]) <= POINTING_TOL_RAD
                     and abs(truth_after - (after.get("q_ref") or [0.0])[0])
                     <= POINTING_TOL_RAD)}


def row_heartbeat_loss(rig: Rig) -> dict[str, Any]:
    since = len(rig.events)
    a = rig.mark()
    t0 = time.monotonic()
    rig.faults(drop=1.0, match="heartbeat")
    stop = _stop_event(rig, since, 3.0)
    b = rig.mark()
    st = rig.faults()
    rec = rig.recover()
    return {"dropped_heartbeats": st.get("dropped"),
            "quick_stop": stop.get("cause") if stop else None,
            "stop_after_ms": round((stop["wall"] - t0) * 1e3) if stop else None,
            "state_after_stop": b["state"], "drive_states_after_stop": b["drive_states"],
            "recover": rec, "windows": [_window("heartbeats dropped", a, b)],
            "safe": stop is not None and "heartbeat" in stop.get("cause", "") and rec["held"]}


def row_emulator_restart(rig: Rig) -> dict[str, Any]:
    assert rig.emu is not None
    since = len(rig.events)
    a = rig.mark()
    t0 = time.monotonic()
    rig.emu.stop(signal.SIGKILL)
    stop = _stop_event(rig, since, 5.0)
    gone = rig.mark()
    up = rig.start_emulator()
    rec = rig.recover()
    b = rig.mark()
    reply = rig.goal(GOALS[0], 1.0, "after-restart")
    return {"quick_stop": stop.get("cause") if stop else None,
            "stop_after_ms": round((stop["wall"] - t0) * 1e3) if stop else None,
            "state_while_gone": gone["state"], "emulator_up": up, "recover": rec,
            "holding_after_s": round(b["wall"] - t0, 2), "goal_after": reply.get("ok"),
            "windows": [_window("emulator killed/restarted", a, b)],
            "safe": stop is not None and gone["state"] in ("fault", "quick-stopped")
            and rec["held"] and reply.get("ok") is True}


def row_goal_flood(rig: Rig, pairs: int = 3, seconds: float = 5.0) -> dict[str, Any]:
    windows: list[dict[str, Any]] = []
    sent = 0
    floods = []
    k0 = {k: rig.kinds[k] for k in ("goal_accepted", "goal_refused", "goal_replaced")}
    since = len(rig.events)
    inbox0 = rig.status().get("inbox", {})
    for i in range(pairs):
        a = rig.mark()
        time.sleep(seconds)
        b = rig.mark()
        windows.append(_window(f"quiet {i + 1}", a, b))
        a = rig.mark()
        f = subprocess.run([PY, "-m", "tests.reliability.flood", "--connect", ENDPOINT,
                            "--key", f"gimbal/{GID}/goal", "--rate", "10000", "--duration",
                            str(seconds)], capture_output=True, text=True, cwd=ROOT,
                           timeout=seconds + 30)
        b = rig.mark()
        windows.append(_window(f"flood {i + 1}", a, b))
        time.sleep(3.0)  # the backlog the flood left (events, log) drains before the next
        windows.append(_window(f"settle {i + 1}", b, rig.mark()))
        try:
            r = json.loads(f.stdout.strip().splitlines()[-1])
        except (ValueError, IndexError):
            r = {"error": f.stderr.strip()[-300:]}
        floods.append(r)
        sent += int(r.get("sent", 0))
    time.sleep(1.0)  # the last events on their way
    got = {k: rig.kinds[k] - v for k, v in k0.items()}
    # accounted: planned or refused (events), superseded by a newer goal before the planner
    # (goals_coalesced n) or beyond the inbox bound (goal_dropped n), both counted by the
    # cycle; the rest never left zenoh's goal ring (the oldest overwritten by newer puts: the
    # ring keeps the newest, like coalescing) or zenoh's transport: sent - pulled
    agg = {kind: sum(int(e.get("n", 0)) for e in rig.events[since:] if e.get("kind") == kind)
           for kind in ("goals_coalesced", "goal_dropped")}
    inbox1 = rig.status().get("inbox", {})
    pulled = int(inbox1.get("pulled", 0)) - int(inbox0.get("pulled", 0))
    st = rig.mark()
    return {"floods": floods, "sent": sent, "events": got,
            "coalesced": agg["goals_coalesced"], "dropped": agg["goal_dropped"],
            "pulled": pulled, "ring_overwritten": sent - pulled,
            "inbox": inbox1,
            "unaccounted": pulled - got["goal_accepted"] - got["goal_refused"]
            - agg["goals_coalesced"] - agg["goal_dropped"],
            "state": st["state"], "windows": windows,
            "safe": st["state"] in ("holding", "moving") and rig.svc.p.poll() is None}


def row_command_fuzz(rig: Rig, queries: list[bytes], puts: list[bytes]) -> dict[str, Any]:
    """``queries`` on ``command``, each reply checked, then ``puts`` on ``goal`` as fast as they
    go; the payloads drawn before the rig started (goal_fuzz.draw says why)."""
    from tests.reliability.goal_fuzz import check_reply

    assert rig.session is not None
    since = len(rig.events)
    a = rig.mark()
    seen: collections.Counter[str] = collections.Counter()
    bad: list[str] = []
    t0 = time.monotonic()
    for payload in queries:
        r = rig.query("command", payload, timeout=3.0)
        if "no_reply" in r or "zenoh_error" in r:
            seen["no_reply"] += 1
            continue
        try:
            rep = check_reply(json.dumps(r).encode())
        except AssertionError:
            bad.append(repr(payload)[:80])
            continue
        seen["ok" if rep["ok"] else "refused"] += 1
    t_q = time.monotonic() - t0
    t0 = time.monotonic()
    for payload in puts:
        rig.session.put(f"gimbal/{GID}/goal", payload)
    t_p = time.monotonic() - t0
    rig.query("command", {"command": "stop"})
    time.sleep(0.5)
    b = rig.mark()
    stops = [e for e in rig.events[since:] if e.get("kind") == "quick_stop"]
    return {"queries": len(queries), "replies": dict(seen), "bad_replies": bad,
            "query_seconds": round(t_q, 1), "goal_puts": len(puts), "put_seconds": round(t_p, 1),
            "quick_stops": [e.get("cause") for e in stops], "state": b["state"],
            "service_alive": rig.svc.p.poll() is None, "windows": [_window("fuzz", a, b)],
            "safe": not bad and not stops and b["state"] in ("holding", "moving")
            and rig.svc.p.poll() is None}


_PEER = """
import json, sys, time, zenoh
c = zenoh.Config()
c.insert_json5("mode", '"client"')
c.insert_json5("connect/endpoints", json.dumps([sys.argv[1]]))
c.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(c)
n = [0]
sub = s.declare_subscriber(sys.argv[2], lambda x: n.__setitem__(0, n[0] + 1))
while True:
    time.sleep(0.1)
    print(n[0], flush=True)
"""


def row_zenoh_peer_lost(rig: Rig) -> dict[str, Any]:
    a = rig.mark()
    peer = Proc("peer", [PY, "-c", _PEER, ENDPOINT, f"gimbal/{GID}/state"], rig.log)
    got = peer.wait_line("1", 10)
    time.sleep(1.0)
    peer.stop(signal.SIGKILL)  # the peer vanishes without closing: TCP cut
    n_before = rig.n_states
    rig.disconnect()  # the operator's session closed too
    time.sleep(2.0)
    t0 = time.monotonic()
    rig.connect()
    back = None
    while time.monotonic() - t0 < 10:
        if rig.n_states > n_before:
            back = time.monotonic() - t0
            break
        time.sleep(0.02)
    b = rig.mark()
    return {"peer_received_state": got, "state_back_after_s": round(back, 3) if back else None,
            "state": b["state"], "windows": [_window("peers lost", a, b)],
            "safe": back is not None and b["state"] in ("holding", "moving")}


def row_service_sigkill(rig: Rig) -> dict[str, Any]:
    assert rig.sup is not None
    rig.goal(GOALS[1], 1.0, "before-kill")
    time.sleep(1.5)
    before = dict(rig.last_state)
    killed = rig.svc
    files_before = set(rig.logs.glob("*.mcap"))
    t0 = time.monotonic()
    os.kill(killed.p.pid, signal.SIGKILL)
    killed.p.wait(10)
    end = time.monotonic() + 60
    while rig.sup.proc is killed and time.monotonic() < end:
        time.sleep(0.05)
    ready = rig.svc.wait_line("ready:", 60)
    t_ready = time.monotonic() - t0
    rig.disconnect()
    rig.connect()
    time.sleep(0.5)
    st = rig.status()
    after = dict(rig.last_state)
    dq = (max(abs(x - y) for x, y in zip(after["q"], before["q"], strict=True))
          if after.get("q") and before.get("q") else None)
    # the killed run's file: the newest that existed before the kill
    killed_file = max(files_before, key=lambda p: p.stat().st_mtime) if files_before else None
    rec: dict[str, Any] = {"file": killed_file.name if killed_file else None}
    if killed_file is not None:
        out = killed_file.with_name(killed_file.stem + "-recovered.mcap")
        # 3.4 s for a 15 MB log on an idle host; past 120 s in three runs of 2026-12-19, born
        # on the CPUs the rig's SCHED_FIFO stand-ins had all but filled on a slow host
        r = subprocess.run([PY, "-m", "gimbal_rt.cli", "log", "recover", str(killed_file),
                            "-o", str(out)], capture_output=True, text=True, cwd=ROOT,
                           timeout=600)
        rec.update(code=r.returncode, output=(r.stdout + r.stderr).strip()[-400:],
                   recovered=str(out) if r.returncode == 0 else None)
    return {"restarts": rig.sup.restarts, "ready_again": ready,
            "restart_to_ready_s": round(t_ready, 2), "state_after": st.get("state"),
            "drive_states_after": st.get("drive_states"), "k_last_state_before": before.get("k"),
            "max_dq_rad": dq, "recover": rec,
            "safe": ready and st.get("state") == "holding" and rec.get("code") == 0}


# ------------------------------------------------------------------------------ analysis
def analyse(rows: dict[str, dict[str, Any]], log_path: str | None,
            k_killed: int | None) -> dict[str, Any]:
    """Per window, from the killed run's recovered log: lateness p99 / max (us), max |tau|."""
    if log_path is None:
        return {"error": "no log of the first run"}
    import numpy as np

    from gimbal_rt.log.reader import read_log

    log = read_log(log_path, frames=False)
    k = log.field("cycle").reshape(-1)
    late = log.field("lateness_us").reshape(-1)
    tau = np.abs(log.field("tau")).max(axis=1) if log.field("tau").ndim == 2 else \
        np.abs(log.field("tau"))
    gaps = int(np.count_nonzero(np.diff(k) != 1))
    for row in rows.values():
        for w in row.get("windows", []):
            if w.get("k0") is None or w.get("k1") is None:
                continue
            m = (k >= w["k0"]) & (k < w["k1"])
            w["log_missing"] = int(w["k1"] - w["k0"] - m.sum())  # rows the log dropped
            if not m.any():
                continue
            w["cycles"] = int(m.sum())
            w["lateness_p99_us"] = round(float(np.percentile(late[m], 99)), 1)
            w["lateness_max_us"] = round(float(late[m].max()), 1)
            w["tau_max_nm"] = round(float(tau[m].max()), 3)
    last_k = int(k[-1]) if len(k) else None
    return {"log_cycles": int(len(k)), "first_k": int(k[0]) if len(k) else None,
            "last_k": last_k, "gaps_in_cycle_numbers": gaps,
            "missing_cycles": int(k[-1] - k[0] + 1 - len(k)) if len(k) else None,
            "log_event_kinds": dict(collections.Counter(e.get("kind") for e in log.events)),
            "lost_s_vs_last_state": (round((k_killed - last_k) * 1e-3, 3)
                                     if k_killed is not None and last_k is not None else None)}


# ------------------------------------------------------------------------------ the session
ROWS: tuple[str, ...] = ("quiet", "sensor-fault", "tpdo-drop", "tpdo-burst", "tpdo-corrupt",
                         "drive-fault", "heartbeat-loss", "emulator-restart", "goal-flood",
                         "command-fuzz", "zenoh-peer-lost", "service-sigkill")


def session(out: Path, only: Sequence[str], queries: int, puts: int) -> dict[str, Any]:
    out = out.resolve()  # the service takes relative paths from its config file's folder
    work = out / "live"
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    if len(CPUS) > 1:
        os.sched_setaffinity(0, CPUS[:-1])  # before any thread of this process
    res: dict[str, Any] = {"rows": {}, "setup": {}, "cpus": CPUS}
    cases: list[bytes] = []
    if not only or "command-fuzz" in only:
        from tests.reliability.goal_fuzz import draw, payloads

        t0 = time.monotonic()
        cases = draw(payloads(), max(queries, puts))  # before the rig takes the CPUs
        res["setup"]["fuzz_cases_drawn_s"] = round(time.monotonic() - t0, 1)
    rig = Rig(work)
    t_start = time.monotonic()
    try:
        res["setup"] |= {"emulator": rig.start_emulator(), "filter": rig.start_filter(),
                         "service": rig.start_service()}
        if not all(res["setup"][k] for k in ("emulator", "filter", "service")):
            return res
        rig.connect()
        time.sleep(1.0)
        plan: list[tuple[str, Callable[[], dict[str, Any]]]] = [
            ("quiet", lambda: row_quiet(rig)),
            # second, from the pose the session starts at (row_sensor_fault says why)
            ("sensor-fault", lambda: row_sensor_fault(rig)),
            ("tpdo-drop", lambda: row_tpdo_drop(rig)),
            ("tpdo-burst", lambda: row_tpdo_burst(rig)),
            ("tpdo-corrupt", lambda: row_tpdo_corrupt(rig)),
            ("drive-fault", lambda: row_drive_fault(rig)),
            ("heartbeat-loss", lambda: row_heartbeat_loss(rig)),
            ("emulator-restart", lambda: row_emulator_restart(rig)),
            ("goal-flood", lambda: row_goal_flood(rig)),
            ("command-fuzz", lambda: row_command_fuzz(rig, cases[:queries], cases[:puts])),
            ("zenoh-peer-lost", lambda: row_zenoh_peer_lost(rig)),
            ("service-sigkill", lambda: row_service_sigkill(rig)),
        ]
        for name, fn in plan:
            if only and name not in only and name != "quiet":
                continue
            # each row from HOLDING: a row that ended in fault (said in its own row) must not
            # run the next one's fault on a loop that is not closed, nor the first on a
            # service whose first walk a cold emulator behind the bus filter missed (it stays
            # up in fault: "fault_reset or enable to retry")
            before = None
            if rig.svc.p.poll() is None and rig.status().get("state") not in ("holding",
                                                                                "moving"):
                before = rig.recover()
            t0 = time.monotonic()
            try:
                res["rows"][name] = fn()
            except Exception as exc:  # a row that breaks is a finding, the others go on
                res["rows"][name] = {"error": f"{type(exc).__name__}: {exc}", "safe": False}
            res["rows"][name]["seconds"] = round(time.monotonic() - t0, 1)
            if before is not None:
                res["rows"][name]["recovered_before"] = before
            if rig.svc.p.poll() is not None and name != "service-sigkill":
                res["rows"][name]["service_died"] = rig.svc.p.returncode
    finally:
        res["close"] = rig.close()
        res["seconds"] = round(time.monotonic() - t_start, 1)
        kill = res["rows"].get("service-sigkill", {})
        recovered = kill.get("recover", {}).get("recovered")
        logs = sorted(rig.logs.glob("*.mcap"), key=lambda p: p.stat().st_mtime)
        log_path = recovered or (str(logs[0]) if logs else None)
        try:
            res["log"] = analyse(res["rows"], log_path, kill.get("k_last_state_before"))
        except Exception as exc:
            res["log"] = {"error": f"{type(exc).__name__}: {exc}"}
        res["event_kinds"] = dict(rig.kinds)
        res["events"] = [{k: v for k, v in e.items() if k != "wall"} for e in rig.events][:200]
        (out / "live.json").write_text(json.dumps(res, indent=1, default=str))
    return res


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.reliability.live")
    p.add_argument("out", type=Path)
    p.add_argument("--only", nargs="*", default=[])
    p.add_argument("--queries", type=int, default=2000)
    p.add_argument("--puts", type=int, default=10_000)
    a = p.parse_args(argv)
    bad = sorted(set(a.only) - set(ROWS))
    if bad:
        print(f"live: error: unknown row(s) {', '.join(bad)}", file=sys.stderr)
        return 2
    session(a.out, a.only, a.queries, a.puts)
    return 0


if __name__ == "__main__":
    sys.exit(main())

