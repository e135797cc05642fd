"""The service's zenoh I/O (gimbal_rt.service.zenoh_io) against a real GoalInbox and a plain
zenoh client session (the zenoh API itself, not the project's client code), on loopback with
multicast scouting off. A small thread stands in for the cycle: it drains the inbox and answers
tickets the way the Cycle contract says."""

from __future__ import annotations

import json
import math
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from gimbal_rt.cycle.events import Event
from gimbal_rt.cycle.inbox import GoalInbox
from gimbal_rt.cycle.lifecycle import State
from gimbal_rt.cycle.record import FIELDS, NCOL
from gimbal_rt.service.config import ZenohSection
from gimbal_rt.service.zenoh_io import (
    EventSink,
    StateSink,
    ZenohError,
    ZenohIO,
    open_session,
    zenoh_config,
)

ROOT = Path(__file__).resolve().parent.parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def plain_client(port: int) -> zenoh.Session:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)


class FakeCycle:
    """Drains the inbox like the cycle: answers goals with a t_arrive, commands with ok."""

    def __init__(self, inbox: GoalInbox, answer: bool = True) -> None:
        self.inbox = inbox
        self.answer = answer
        self.seen: list[Any] = []
        self.events: EventSink | None = None  # where it refuses malformed goal puts
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._run, daemon=True)
        self._t.start()

    def _run(self) -> None:
        while not self._stop.wait(0.001):
            item = self.inbox.take()
            if item is None:
                continue
            req, ticket = item
            if isinstance(req, Exception):  # a malformed put polled from the goal ring
                if self.events is not None:  # the real cycle emits goal_refused too
                    self.events.local("goal_refused", {"id": None, "error": str(req)})
                continue
            self.seen.append(req)
            if ticket is None or not self.answer:
                continue
            if "command" in req:
                ticket.set({"ok": True, "command": req["command"]})
            elif not all(math.isfinite(v) for v in req["target"]):
                ticket.set({"ok": False, "error": "target[0]: is not a number (NaN)"})
            else:
                ticket.set({"ok": True, "id": req.get("id"), "t_arrive": 1.5 + req["arrive"]})

    def stop(self) -> None:
        self._stop.set()
        self._t.join()


class Rig:
    def __init__(self, answer: bool = True, reply_timeout: float = 2.0) -> None:
        self.port = free_port()
        self.inbox = GoalInbox()
        self.cycle = FakeCycle(self.inbox, answer)
        self.state = StateSink(every=4)
        self.events = EventSink()
        self.cycle.events = self.events
        section = ZenohSection(listen=(f"tcp/127.0.0.1:{self.port}",))
        self.io = ZenohIO(open_session(zenoh_config(section), "test"), "t1", self.inbox,
                          lambda: {"state": "holding", "goal_queue": len(self.inbox)},
                          self.state, self.events, state_hz=100.0,
                          context=lambda: {"drive_states": ["OPERATION ENABLED"] * 3},
                          reply_timeout=reply_timeout)
        self.client = plain_client(self.port)

    def query(self, key: str, payload: Any = None) -> list[dict[str, Any]]:
        body = payload if isinstance(payload, bytes | None) else json.dumps(payload)
        out = []
        for r in self.client.get(f"gimbal/t1/{key}", payload=body, timeout=5.0):
            assert r.ok is not None, r.err
            out.append(json.loads(r.ok.payload.to_bytes()))
        return out

    def close(self) -> None:
        self.client.close()
        self.io.close()
        self.cycle.stop()


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = Rig()
    yield r
    r.close()
    assert r.io.session.is_closed()


def _until(pred: Any, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return False


def test_goal_put_reaches_the_inbox_and_bad_json_is_an_event(rig: Rig) -> None:
    got: list[dict[str, Any]] = []
    sub = rig.client.declare_subscriber("gimbal/t1/events",
                                        lambda s: got.append(json.loads(s.payload.to_bytes())))
    time.sleep(0.2)  # the subscription reaches the service before we put
    goal = {"target": [1.0, 1.0, 0.0], "tilt": 0.0, "arrive": 2.0, "id": "a"}
    rig.client.put("gimbal/t1/goal", json.dumps(goal))
    assert _until(lambda: goal in rig.cycle.seen)
    rig.client.put("gimbal/t1/goal", b"{not json")
    rig.client.put("gimbal/t1/goal", json.dumps({"command": "stop"}))
    assert _until(lambda: len(got) == 2), got
    assert got[0]["kind"] == "goal_refused" and "malformed JSON" in got[0]["error"]
    assert got[0]["k"] is None
    assert "command" in got[1]["error"]
    assert rig.cycle.seen == [goal]  # nothing malformed reached the cycle
    sub.undeclare()


def test_command_queries_get_the_cycles_answer(rig: Rig) -> None:
    goal = {"target": [1.0, 0.0, 0.5], "arrive": 3.0, "id": "g-7"}
    (reply,) = rig.query("command", goal)
    assert reply == {"ok": True, "id": "g-7", "t_arrive": 4.5}
    (reply,) = rig.query("command", {"command": "fault_reset"})
    assert reply == {"ok": True, "command": "fault_reset"}
    # a NaN literal is refused by the zenoh side's parser (payload limits), naming the field,
    # before the cycle sees it
    (reply,) = rig.query("command", b'{"target": [NaN, 1, 0], "arrive": 1}')
    assert reply["ok"] is False and reply["error"].startswith("target: NaN"), reply
    assert reply["field"] == "target" and rig.cycle.seen[-1] == {"command": "fault_reset"}


@pytest.mark.parametrize("payload, words", [
    (b"{oops", "malformed JSON"),
    (b"[1, 2]", "expected a JSON object"),
    (None, "empty payload"),
    (b'{"command": "self_destruct"}', "command: unknown 'self_destruct'"),
    (b'{"command": "stop", "arrive": 1}', "arrive: unknown key beside command"),
])
def test_malformed_and_unknown_commands_never_reach_the_cycle(rig: Rig, payload: bytes | None,
                                                              words: str) -> None:
    (reply,) = rig.query("command", payload)
    assert reply["ok"] is False and words in reply["error"], reply
    assert rig.cycle.seen == []


def test_no_answer_from_the_cycle_is_an_error_reply() -> None:
    r = Rig(answer=False, reply_timeout=0.2)
    try:
        (reply,) = r.query("command", {"command": "stop"})
        assert reply == {"ok": False, "error": "no answer from the cycle within 0.2 s"}
    finally:
        r.close()


def test_status_answers(rig: Rig) -> None:
    (reply,) = rig.query("status")
    # the zenoh side's own counters ride along (payload refusals, input errors)
    zc = {"goal_puts": 0, "goal_puts_refused": 0, "commands_refused": 0, "input_errors": 0,
          "events_dropped": 0}
    assert reply == {"ok": True, "gimbal": "t1", "state": "holding", "goal_queue": 0,
                     "zenoh": zc}


def _row(k: int) -> tuple[float, ...]:
    row = [0.0] * NCOL
    c = 0
    for name, n in FIELDS:
        for i in range(n):
            row[c + i] = {"cycle": k, "t": k * 1e-3, "q_meas": 0.1 * (i + 1),
                          "q": math.nan, "state": State.MOVING.code}.get(name, 0.5)
        c += n
    return tuple(row)


def test_state_is_published_decimated_with_names_and_events_as_they_come(rig: Rig) -> None:
    states: list[dict[str, Any]] = []
    events: list[dict[str, Any]] = []
    subs = [rig.client.declare_subscriber(
                "gimbal/t1/state", lambda s: states.append(json.loads(s.payload.to_bytes()))),
            rig.client.declare_subscriber(
                "gimbal/t1/events", lambda s: events.append(json.loads(s.payload.to_bytes())))]
    time.sleep(0.2)
    for k in range(1, 4):
        rig.state.on_cycle(_row(k))
    assert rig.state.latest is None  # every 4th cycle only
    rig.state.on_cycle(_row(4))
    rig.events.on_event(Event(k=4, t=0.004, kind="quick_stop", data={"cause": "node 1: x"}))
    assert _until(lambda: states and events)
    s = states[-1]
    assert s["k"] == 4 and s["t"] == 0.004
    assert s["q"] == [0.1, 0.2, 0.30000000000000004] and s["q_ref"] == [0.5] * 3
    assert s["state"] == "moving" and s["drive_states"] == ["OPERATION ENABLED"] * 3
    assert set(s["ftc"]) == {"gamma_q", "offset_q", "gamma_qd", "offset_qd"}
    assert "q_true" not in s
    assert events == [{"k": 4, "t": 0.004, "kind": "quick_stop", "cause": "node 1: x"}]
    n = len(states)
    time.sleep(0.1)
    assert len(states) == n  # the same row is not published twice
    for sub in subs:
        sub.undeclare()


def test_an_endpoint_in_use_is_one_line() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        section = ZenohSection(listen=(f"tcp/127.0.0.1:{port}",))
        with pytest.raises(ZenohError) as err:
            open_session(zenoh_config(section), "listen")
    assert "\n" not in str(err.value) and " at /" not in str(err.value)


# ------------------------------------------------------------------ the command-line clients
def _cli(*args: str, timeout: float = 60) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gimbal_rt.cli", *args], capture_output=True,
                          text=True, timeout=timeout, cwd=ROOT)


def test_cli_clients_against_the_zenoh_side(rig: Rig) -> None:
    ep = ["--connect", f"tcp/127.0.0.1:{rig.port}", "--id", "t1"]
    r = _cli("goal", "1", "1", "0", "--arrive", "2.5", "--goal-id", "cli-1", *ep)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "accepted id cli-1 arrives at t = 4.000 s"
    assert {"target": [1.0, 1.0, 0.0], "tilt": 0.0, "arrive": 2.5, "queue": False,
            "stretch": False, "id": "cli-1"} in rig.cycle.seen
    r = _cli("stop", *ep)
    assert r.returncode == 0 and r.stdout.startswith("ok"), r.stderr
    assert {"command": "stop"} in rig.cycle.seen
    r = _cli("status", "--all", "--connect", f"tcp/127.0.0.1:{rig.port}")
    assert r.returncode == 0 and r.stdout.startswith("t1: {"), r.stdout + r.stderr


def test_cli_refusal_exits_1_and_no_service_exits_2(rig: Rig) -> None:
    ep = ["--connect", f"tcp/127.0.0.1:{rig.port}", "--id", "t1"]
    # the fake cycle refuses a NaN target as the planner does; nan passes argparse's float
    r = _cli("goal", "nan", "1", "0", *ep)
    assert r.returncode == 2 and "x: must be a finite number" in r.stderr  # caught locally
    rig.cycle.answer = False
    r = _cli("enable", "--timeout", "5", *ep)
    assert r.returncode == 1 and "refused: no answer from the cycle" in r.stderr, r.stderr
    r = _cli("status", "--id", "nobody", "--timeout", "0.5", "--connect",
             f"tcp/127.0.0.1:{rig.port}")
    assert r.returncode == 2 and "no service answered on gimbal/nobody/status" in r.stderr
    r = _cli("fault-reset", "--connect", f"tcp/127.0.0.1:{free_port()}")
    assert r.returncode == 2 and r.stderr.count("\n") == 1, r.stderr
    assert "no service reachable at tcp/127.0.0.1:" in r.stderr
    r = _cli("goal", "1", "1", "0", "--id", "a/b")
    assert r.returncode == 2 and "--id: 'a/b' is not one zenoh key chunk" in r.stderr


def test_event_sink_wakes_the_publisher_after_the_cycle_not_in_it() -> None:
    """The cycle's events are queued in ``on_event`` (the middle of the cycle: a publisher
    woken there takes the GIL from it) and the publisher is woken in ``idle``."""
    sink = EventSink()
    sink.on_event(Event(7, 0.007, "goal_accepted", {"id": "a"}))
    assert not sink.wake.is_set()
    sink.idle()
    assert sink.wake.is_set()
    sink.wake.clear()
    sink.idle()  # nothing new: no wake
    assert not sink.wake.is_set()
    assert [m["kind"] for m in sink.drain()] == ["goal_accepted"]
