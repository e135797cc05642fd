"""Hostile payloads over zenoh against the running service: ``drive-emulator`` and ``gimbal-rt
run`` as two processes on udp_multicast in a private network namespace (``unshare -rn``), a
plain zenoh client (the zenoh API itself), as in tests/test_service_e2e.py.

The driver (this file run as a script inside the namespace) sends, while the gimbal holds and
moves: a 401-digit int; a goal and a command nested 100,000 deep (over the size limit) and
20,000 deep (within it: the JSON scanner's recursion guard); an ``id`` nested 500 deep (put and
query); 1, 5 and 10 MB arrays and a 10 MB ``id``; a 100 KB put; 3,000 queued goals; 1,000
payloads drawn by hypothesis with a fixed seed (random bytes, arbitrary JSON with NaN,
Infinity and huge ints, goal-shaped objects with arbitrary fields, truncated goals) as fast
puts (16 at a time, each batch let through the parser: every one is parsed, none lost in
zenoh's ring), and 100 of them as command queries. Every payload is built before the suite.
Quiet windows (the gimbal holding, nothing sent): 3 s before the suite, and one as long as the
suite after it.

The test checks: the service is up after all of it, ``status`` and ``stop`` answer within 1 s
each and a goal is still accepted; SIGTERM exits 0; no traceback in its output, no echoed line
longer than the echo's bound allows; every string in every event it published within
ECHO_MAX; the limits' refusals were counted (status ``zenoh``, ``inbox``) and said (events naming
the limit, the planner's queue bound); the planner never held more than 32 goals; the MCAP log
has a row for every cycle the service ran (no gap in cycle numbers, as many rows as the cycles
it reported on exit). The loop's longest stall (the largest wake-up lateness of a logged
cycle) during the suite, in each of its parts, and in the quiet windows is printed; the
suite's must be within max(2 x quiet, quiet + 20 ms), quiet being the larger of the two quiet
windows' stalls. The 20 ms floor is this shared 2-CPU VM's noise without SCHED_FIFO inside
``unshare -rn`` (quiet windows alone showed single stalls of 5 to 50 ms while other test
runs loaded the machine); parsing on the cycle's thread had stalled it 40 ms for the 1 MB
array and 242 ms for 10 MB. The sender runs at nice 19 once the service is up: deployed, the
cycle is SCHED_FIFO and a local attacker cannot take its CPU; in the namespace, without
real-time privileges, the sender's own CPU (3,000 puts in 0.3 s on two CPUs) would otherwise
be measured as the service's stall.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from helpers.net import query, zenoh_client
from helpers.netns import needs_msgpack, needs_unshare, relaxed_service_toml, run_driver_in_netns
from helpers.procs import Proc

ROOT = Path(__file__).resolve().parent.parent
ECHO_MAX = 200  # gimbal_rt.service.zenoh_io.ECHO_MAX, the bound on echoed strings
N_DRAWN = 1000
QUIET_S = 3.0  # s of the quiet window before the suite (the one after is as long as it)
SEED = 20261220


# ------------------------------------------------------------------ the hostile payloads
def drawn_payloads() -> list[bytes]:
    """N_DRAWN payloads drawn by hypothesis, fixed seed (generate phase only)."""
    from hypothesis import HealthCheck, Phase, given, seed, settings
    from hypothesis import strategies as st

    leaf = (st.none() | st.booleans() | st.integers()
            | st.integers(min_value=-(10 ** 400), max_value=10 ** 400)
            | st.floats(allow_nan=True, allow_infinity=True) | st.text(max_size=80))
    value = st.recursive(leaf, lambda ch: st.lists(ch, max_size=6)
                         | st.dictionaries(st.text(max_size=12), ch, max_size=6), max_leaves=24)
    number = st.floats(allow_nan=True, allow_infinity=True) | st.integers()
    goalish = st.fixed_dictionaries(
        {"target": value | st.lists(number, max_size=5), "arrive": value | number},
        optional={"tilt": value | number, "id": value, "queue": value, "stretch": value,
                  "command": value, "extra": value})
    text = st.one_of(value.map(json.dumps), goalish.map(json.dumps),
                     st.tuples(goalish.map(json.dumps), st.integers(0, 60))
                     .map(lambda t: t[0][:t[1]]))
    payload = st.binary(max_size=300) | text.map(str.encode)
    out: list[bytes] = []

    @seed(SEED)
    @settings(max_examples=N_DRAWN, phases=[Phase.generate], database=None, deadline=None,
              suppress_health_check=list(HealthCheck))
    @given(payload)
    def draw(p: bytes) -> None:
        out.append(p)

    draw()
    return out


def _nested(n: int, inner: str = "") -> str:
    return "[" * n + inner + "]" * n


# ------------------------------------------------------------------ the driver (in the netns)
def _until(pred: Any, timeout: float, step: float = 0.02) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return False


def _timed(session: Any, key: str, payload: Any = None, timeout: float = 5.0
           ) -> tuple[Any, float]:
    t0 = time.monotonic()
    r = query(session, key, payload, timeout)
    return r, time.monotonic() - t0


def driver(out: Path) -> None:
    work = out.parent
    log = work / "processes.log"
    drawn = drawn_payloads()  # before anything runs: not part of the suite's time
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = work / "svc.toml"
    cfg.write_text(relaxed_service_toml("h", port, work / "logs"))
    py = sys.executable
    res: dict[str, Any] = {"steps": [], "drawn": len(drawn)}
    procs: list[Proc] = []
    session = None
    p = "gimbal/h"

    def step(name: str, **kw: Any) -> None:
        res["steps"].append(name)
        res[name] = kw

    try:
        emu = Proc("emu", [py, "-m", "drive_emulator.cli", "-i", "udp_multicast"], log)
        procs.append(emu)
        step("emulator_up", ok=emu.wait_line("nodes 1 2 3", 20))
        svc = Proc("svc", [py, "-m", "gimbal_rt.cli", "run", "--config", str(cfg)], log)
        procs.append(svc)
        step("ready", ok=svc.wait_line("ready:", 30))
        if not res["ready"]["ok"]:
            return
        # the attacker below the service, as SCHED_FIFO puts it where it is deployed: the
        # stall measured is the service's own cost of the input, not this VM's 2 CPUs shared
        # with the sender (threads made from here on, zenoh's included, inherit it)
        os.nice(19)
        import zenoh  # late, as helpers.net does: the driver runs in the namespace's child
        session = zenoh_client(port)
        events: list[bytes] = []
        sub = session.declare_subscriber(f"{p}/events",
                                         lambda s: events.append(s.payload.to_bytes()))
        time.sleep(0.3)  # the subscription reaches the service

        def status() -> dict[str, Any]:
            return query(session, f"{p}/status") or {}

        # ---- every payload built beforehand: the driver's own work is not the suite's
        big = "1" + "0" * 400
        huge_int = f'{{"target":[{big},1,1],"arrive":1}}'
        deep_goal = '{"target":' + _nested(100_000) + ',"arrive":1}'
        deep_goal20 = '{"target":' + _nested(20_000) + ',"arrive":1}'
        deep_cmd20_body = '{"command":' + _nested(20_000, '"stop"') + "}"
        deep_id = '{"target":[1,1,0.5],"arrive":1,"id":' + _nested(500, '"x"') + "}"
        arrays = [b"[" + b"0," * (n // 2 - 1) + b"0]" for n in (1_000_000, 5_000_000,
                                                               10_000_000)]
        big_id = json.dumps({"target": [1, 1, 0.5], "arrive": 1, "id": "i" * 10_000_000})
        over = b"[" + b"0," * 50_000 + b"0]"  # 100 KB: ours to refuse (under zenoh's limit)
        queued_goals = [json.dumps({
            "target": [1.0, 1.0 if i % 2 else -1.0, 0.5], "arrive": 0.5, "queue": True,
            "stretch": True, "id": f"q{i}"}) for i in range(3000)]

        # ---- a quiet window first (QUIET_S), another after the suite (as long as it)
        qa0 = status().get("k")
        time.sleep(QUIET_S)
        qa1 = status().get("k")

        # ---- the suite (marks: the cycle at the end of each part, for the stall's print)
        k0, t0 = status().get("k"), time.monotonic()
        marks: list[tuple[str, Any]] = []

        def mark(name: str) -> None:
            marks.append((name, status().get("k")))
        session.put(f"{p}/goal", huge_int)
        session.put(f"{p}/goal", deep_goal)
        session.put(f"{p}/goal", deep_goal20)
        deep_cmd, t_deep = _timed(session, f"{p}/command", deep_goal)
        deep_cmd20, _ = _timed(session, f"{p}/command", deep_cmd20_body)
        after_deep, t_after = _timed(session, f"{p}/command", {"command": "stop"})
        mark("huge int, deep goal and command")
        session.put(f"{p}/goal", deep_id)
        deep_id_cmd, _ = _timed(session, f"{p}/command", deep_id)
        for a in arrays:
            session.put(f"{p}/goal", a)
        session.put(f"{p}/goal", big_id)
        # blocking: behind 26 MB of fragments the sender's queue is full, and a dropping put
        # (zenoh's default) may be lost before it leaves: its refusal is asserted below
        session.put(f"{p}/goal", over, congestion_control=zenoh.CongestionControl.BLOCK)
        time.sleep(0.2)
        mark("deep id, 1/5/10 MB, 10 MB id, 100 KB")
        for i, g in enumerate(queued_goals):
            session.put(f"{p}/goal", g)
            if i % 100 == 99:
                time.sleep(0.01)  # puts, not a single burst: goals reach the planner
        queued = status().get("goal_queue", [])
        mark("3000 queued goals")
        queue_max = len(queued)
        # the drawn set: fast puts, 16 at a time (half zenoh's ring of 32, which keeps the
        # newest), each batch let through the parser before the next, so that every one of
        # them is parsed (counted by the service) rather than overwritten in the ring
        puts0 = (status().get("zenoh") or {}).get("goal_puts", 0)
        for i in range(0, len(drawn), 16):
            for d in drawn[i:i + 16]:
                session.put(f"{p}/goal", d)
            want = puts0 + min(i + 16, len(drawn))
            _until(lambda w=want: (status().get("zenoh") or {}).get("goal_puts", 0) >= w,
                   2.0, 0.005)
        drawn_parsed = (status().get("zenoh") or {}).get("goal_puts", 0) - puts0
        mark("1000 drawn puts")
        answers = [query(session, f"{p}/command", d, timeout=3.0) for d in drawn[:100]]
        mark("100 drawn queries")
        time.sleep(0.5)  # what is in flight arrives
        queue_max = max(queue_max, len(status().get("goal_queue", [])))
        st_after, t_status = _timed(session, f"{p}/status")
        stop, t_stop = _timed(session, f"{p}/command", {"command": "stop"})
        k1, suite_s = st_after.get("k") if st_after else None, time.monotonic() - t0
        step("suite", k0=k0, k1=k1, seconds=suite_s, deep_cmd=deep_cmd, t_deep=t_deep,
             deep_cmd20=deep_cmd20, after_deep=after_deep, t_after=t_after,
             deep_id_cmd=deep_id_cmd, queue_max=queue_max, drawn_parsed=drawn_parsed,
             answered=sum(1 for a in answers if isinstance(a, dict) and "ok" in a),
             status=st_after, t_status=t_status, stop=stop, t_stop=t_stop, marks=marks)

        # ---- a quiet window as long as the suite
        q0 = status().get("k")
        time.sleep(suite_s)
        q1 = status().get("k")
        step("quiet", k0=q0, k1=q1, before=(qa0, qa1))

        # ---- still serving
        goal, t_goal = _timed(session, f"{p}/command",
                              {"target": [1.0, -1.0, 0.3], "arrive": 1.0, "id": "after"})
        st_end, t_st_end = _timed(session, f"{p}/status")
        stop_end, t_stop_end = _timed(session, f"{p}/command", {"command": "stop"})
        step("after", goal=goal, t_goal=t_goal, status=st_end, t_status=t_st_end,
             stop=stop_end, t_stop=t_stop_end)
        time.sleep(0.3)
        sub.undeclare()
        session.close()
        session = None

        # ---- SIGTERM
        t_term = time.monotonic()
        svc.p.send_signal(signal.SIGTERM)
        try:
            code: int | None = svc.p.wait(10)
        except subprocess.TimeoutExpired:
            code = None
        step("sigterm", code=code, seconds=time.monotonic() - t_term)
        time.sleep(0.2)
        res["service_output"] = list(svc.lines)
        decoded = [json.loads(e) for e in events]
        res["events"] = {
            "n": len(decoded), "max_bytes": max((len(e) for e in events), default=0),
            "kinds": {k: sum(1 for e in decoded if e["kind"] == k)
                      for k in {e["kind"] for e in decoded}},
            "longest_string": max((len(v) for e in decoded for v in _strings(e)), default=0),
            "refusals": sorted({f"{e.get('field')}: {e.get('error')}"[:160] for e in decoded
                                if e["kind"] == "goal_refused"}),
        }
    finally:
        if session is not None:
            session.close()
        for pr in procs:
            pr.stop()
        out.write_text(json.dumps(res, indent=1, default=str))


def _strings(obj: Any) -> list[str]:
    if isinstance(obj, str):
        return [obj]
    if isinstance(obj, dict):
        return [s for k, v in obj.items() for s in (*_strings(k), *_strings(v))]
    if isinstance(obj, list):
        return [s for v in obj for s in _strings(v)]
    return []


# ------------------------------------------------------------------ the log, read back
def _cycles(logs: Path) -> dict[int, float]:
    """Cycle number -> wake-up lateness (us) of every /gimbal/cycle row (mcap's reader)."""
    from mcap.reader import make_reader

    out: dict[int, float] = {}
    for f in sorted(logs.glob("*.mcap")):
        with open(f, "rb") as fh:
            for _s, _c, m in make_reader(fh).iter_messages(topics=["/gimbal/cycle"]):
                obj = json.loads(m.data)
                late = obj["lateness_us"]
                out[int(obj["cycle"])] = float(late) if late is not None else 0.0
    return out


# ------------------------------------------------------------------ the test
@needs_unshare
@needs_msgpack
def test_the_service_survives_hostile_payloads(tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    r, plog = run_driver_in_netns(__file__, out, timeout=180)
    assert r.returncode == 0 and out.exists(), r.stderr + plog
    res = json.loads(out.read_text())
    why = json.dumps({k: v for k, v in res.items() if k != "service_output"},
                     indent=1)[:8000] + "\n" + plog[-4000:]
    assert res["emulator_up"]["ok"] and res["ready"]["ok"], why
    assert res["drawn"] >= 1000, why
    assert res["suite"]["drawn_parsed"] >= 1000, why  # each reached the service's parser
    s = res["suite"]
    # the deep command is refused (over the size limit), and the next command is answered:
    # the command worker lives (the issue: every later command timed out after 5 s)
    assert s["deep_cmd"]["ok"] is False and s["deep_cmd"]["field"] == "payload", why
    assert s["deep_cmd20"]["ok"] is False and s["deep_cmd20"]["field"] == "depth", why
    assert s["after_deep"]["ok"] is True and s["t_after"] < 1.0, why
    assert s["deep_id_cmd"] == {"ok": False, "error": s["deep_id_cmd"]["error"],
                                "field": "depth"}, why
    assert s["answered"] == 100, why  # every drawn payload sent as a query got an answer
    assert s["queue_max"] <= 32, why
    # status and stop within 1 s each, after the suite and at the end; a goal still taken
    assert s["status"]["ok"] is True and s["t_status"] < 1.0, why
    assert s["stop"]["ok"] is True and s["t_stop"] < 1.0, why
    a = res["after"]
    assert a["goal"]["ok"] is True and a["goal"]["id"] == "after", why
    assert a["status"]["ok"] is True and a["t_status"] < 1.0, why
    assert a["stop"]["ok"] is True and a["t_stop"] < 1.0, why
    # refusals counted where status shows them
    z, inbox = a["status"]["zenoh"], a["status"]["inbox"]
    assert z["goal_puts_refused"] >= 5 and z["commands_refused"] >= 3, why
    assert inbox["malformed"] >= z["goal_puts_refused"] - inbox["dropped"], why
    assert z["input_errors"] == 0, why  # nothing raised in a helper: all refused by rule
    # ... and said, naming the limit
    ev = res["events"]
    refusals = "\n".join(ev["refusals"])
    for words in ("target: an integer of 401 digits", "payload: 100003 B over the 65536 B",
                  "depth: nested deeper than 2 levels", "queue: 32 goals queued (the limit)"):
        assert words in refusals, words + "\n" + why
    assert ev["longest_string"] <= ECHO_MAX, why
    # SIGTERM: exit 0; no traceback; no echoed line beyond the echo's bounds
    outp = res["service_output"]
    assert res["sigterm"]["code"] == 0, why
    assert not any("Traceback" in line for line in outp), "\n".join(outp[-50:])
    longest = max(len(line) for line in outp)
    assert longest < 12 * ECHO_MAX, longest
    # the log: a row for every cycle run, no gap
    cycles = _cycles(tmp_path / "logs")
    ks = sorted(cycles)
    timing = next(line for line in outp if line.startswith("timing: "))
    ran = int(timing.split("cycles=")[1].split()[0])
    print(f"\nlog rows {len(ks)}, cycles {ks[0]}..{ks[-1]}, the service reported {ran}")
    assert ks == list(range(ks[0], ks[-1] + 1)), "gap in the log's cycle numbers"
    assert len(ks) == ran, (len(ks), ran)
    # the loop's longest stall: suite against a quiet window of the same length
    suite = max(cycles[k] for k in range(s["k0"], s["k1"]) if k in cycles)
    q = res["quiet"]
    quiet_after = max(cycles[k] for k in range(q["k0"], q["k1"]) if k in cycles)
    quiet_before = max(cycles[k] for k in range(*q["before"]) if k in cycles)
    quiet = max(quiet_before, quiet_after)
    print(f"suite {s['seconds']:.1f} s ({s['k1'] - s['k0']} cycles): longest stall "
          f"{suite / 1e3:.2f} ms; quiet windows before ({QUIET_S:g} s) and after ("
          f"{q['k1'] - q['k0']} cycles): {quiet_before / 1e3:.2f} and {quiet_after / 1e3:.2f} ms;"
          f" events {ev['n']} (largest {ev['max_bytes']} B), zenoh {z}, inbox {inbox}, "
          f"longest output line {longest}")
    k = s["k0"]
    for name, k_end in [*s["marks"], ("settle, status, stop", s["k1"])]:
        part = max((cycles[i] for i in range(k, k_end) if i in cycles), default=0.0)
        print(f"  {name}: cycles {k}..{k_end}, longest stall {part / 1e3:.2f} ms")
        k = k_end
    assert suite <= max(2.0 * quiet, quiet + 20_000.0), (suite, quiet)


if __name__ == "__main__":
    driver(Path(sys.argv[1]))
