"""The payload limits of the zenoh side (gimbal_rt.service.zenoh_io.parse_payload), the goal
validation's robustness (gimbal_rt.planner.goals), the planner's queue bound, the inbox's bound
on malformed entries, and the helper threads surviving their input, on a real zenoh session
(loopback, scouting off) and a real GoalInbox.

Every limit is refused with its name and a payload just under it is accepted. The expected
figures are the limits' definitions: 2**53 (the largest integer up to which every integer is
exactly representable in an IEEE 754 binary64, ISO/IEC 60559), 64 KiB = 65536 B, and
sys.float_info.max for the float range.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest

from gimbal_rt.cycle.events import Event
from gimbal_rt.cycle.inbox import GoalInbox
from gimbal_rt.planner import GoalError, Planner, PlannerConfig, validate_goal
from gimbal_rt.planner.goals import ID_MAX
from gimbal_rt.planner.planner import MAX_QUEUE
from gimbal_rt.service.config import ZenohSection
from gimbal_rt.service.service import format_event
from gimbal_rt.service.zenoh_io import (
    ECHO_MAX,
    MAX_PAYLOAD,
    EventSink,
    PayloadError,
    StateSink,
    ZenohIO,
    open_session,
    parse_payload,
    zenoh_config,
)

from helpers.net import free_port, zenoh_client

GOAL = {"target": [1.0, 1.0, 0.5], "arrive": 1.0}


def _refused(payload: bytes | str, allow_commands: bool = True) -> PayloadError:
    raw = payload.encode() if isinstance(payload, str) else payload
    out = parse_payload(raw, allow_commands)
    assert isinstance(out, PayloadError), out
    return out


def _accepted(payload: bytes | str) -> dict[str, Any]:
    raw = payload.encode() if isinstance(payload, str) else payload
    out = parse_payload(raw)
    assert isinstance(out, dict), out
    return out


# ------------------------------------------------------------------ the parser's limits
def test_size_is_refused_over_64_kib_and_accepted_at_it() -> None:
    assert MAX_PAYLOAD == 64 * 1024
    body = json.dumps(GOAL).encode()
    at = body[:-1] + b" " * (MAX_PAYLOAD - len(body)) + b"}"  # whitespace pads a valid goal
    assert len(at) == 65536 and _accepted(at)["arrive"] == 1.0
    over = at[:-1] + b" }"
    e = _refused(over)
    assert str(e) == "payload: 65537 B over the 65536 B limit" and e.field == "payload"
    e = _refused(b"[" + b"0," * 500_000 + b"0]")  # the 1 MB array
    assert str(e) == "payload: 1000003 B over the 65536 B limit"


def test_depth_is_refused_beyond_the_schema_and_accepted_at_it() -> None:
    assert _accepted('{"target": [1, 1, 0.5], "arrive": 1}')["target"] == [1, 1, 0.5]
    e = _refused('{"target": [[1], 1, 0.5], "arrive": 1}')
    assert e.field == "depth" and "deeper than 2 levels" in str(e) and "'target'" in str(e)
    e = _refused('{"target": [1, 1, 0.5], "arrive": 1, "id": {"a": [1]}}')
    assert e.field == "depth" and "'id'" in str(e)
    # 20,000 deep within 64 KiB: the JSON scanner's own recursion guard, named as depth
    deep = '{"target": ' + "[" * 20_000 + "]" * 20_000 + ', "arrive": 1}'
    assert len(deep) < MAX_PAYLOAD
    e = _refused(deep)
    assert e.field == "depth", e
    e = _refused('{"target": [1, 1, 0.5], "arrive": 1, "id": ' + "[" * 500 + "]" * 500 + "}")
    assert e.field == "depth"


def test_integers_beyond_what_a_float_holds_exactly_are_refused() -> None:
    two53 = 2 ** 53
    assert float(two53) == two53 and float(two53 + 1) == two53  # binary64: 53-bit significand
    assert _accepted(f'{{"target": [{two53}, 1, 1], "arrive": 1}}')["target"][0] == two53
    assert _accepted(f'{{"target": [{-two53}, 1, 1], "arrive": 1}}')["target"][0] == -two53
    e = _refused(f'{{"target": [{two53 + 1}, 1, 1], "arrive": 1}}')
    assert e.field == "target" and "2**53" in str(e)
    big = "1" + "0" * 400  # the 401-digit int
    e = _refused(f'{{"target": [{big}, 1, 1], "arrive": 1}}')
    assert str(e) == ("target: an integer of 401 digits, beyond 2**53, what a float holds "
                      "exactly")
    e = _refused('{"target": [1, 1, 1], "arrive": -' + "9" * 30 + "}")
    assert e.field == "arrive"


@pytest.mark.parametrize("literal", ["NaN", "Infinity", "-Infinity", "1e400", "-1e999"])
def test_non_finite_numbers_are_refused_naming_the_field(literal: str) -> None:
    e = _refused(f'{{"target": [1, 1, 0.5], "arrive": 1, "tilt": {literal}}}')
    assert e.field == "tilt", e
    assert _accepted('{"target": [1, 1, 0.5], "arrive": 1, "tilt": 1.7976931348623157e308}')


def test_strings_keys_and_items_are_bounded() -> None:
    assert ID_MAX == 64
    ok = _accepted(json.dumps({**GOAL, "id": "x" * 64}))
    assert ok["id"] == "x" * 64
    e = _refused(json.dumps({**GOAL, "id": "x" * 65}))
    assert str(e) == "id: a string of 65 characters, over the 64 limit"
    e = _refused(json.dumps({**GOAL, "k" * 65: 1}))
    assert e.field == "key" and "65 characters" in str(e)
    assert _accepted(json.dumps({**GOAL, "k" * 64: 1}))  # the planner's to name as unknown
    e = _refused(json.dumps({"target": [1] * 17, "arrive": 1}))
    assert str(e) == "target: 17 items, over the 16 limit"
    assert len(_accepted(json.dumps({"target": [1] * 16, "arrive": 1}))["target"]) == 16
    e = _refused(json.dumps({f"k{i}": 1 for i in range(17)}))
    assert e.field == "payload" and "17 items" in str(e)


def test_shape_errors_name_what_is_wrong_and_are_bounded() -> None:
    assert _refused(b"").field == "payload"
    assert "malformed JSON" in str(_refused(b"{oops"))
    assert "expected a JSON object, got list" in str(_refused(b"[1, 2]"))
    assert str(_refused(b'{"command": "stop"}', allow_commands=False)).startswith("command:")
    e = _refused(json.dumps({"command": "x" * 60}))
    assert e.field == "command" and len(str(e)) <= ECHO_MAX
    assert _accepted(b'{"command": "stop"}') == {"command": "stop"}
    e = _refused(b"\xff\xfe{")  # not UTF-8
    assert e.field == "payload" and len(str(e)) <= ECHO_MAX


# ------------------------------------------------------------------ validate_goal
CFG = PlannerConfig()


@pytest.mark.parametrize("key, value", [
    ("tilt", 10 ** 400), ("arrive", -(10 ** 400)), ("tilt", float("inf")),
    ("arrive", float("nan")), ("tilt", "0.1"), ("queue", [1]), ("id", 7),
])
def test_validate_goal_names_the_field_whatever_it_holds(key: str, value: Any) -> None:
    with pytest.raises(GoalError) as ei:
        validate_goal({**GOAL, key: value}, CFG)
    assert ei.value.field == key and len(str(ei.value)) <= ECHO_MAX


def test_validate_goal_target_components_out_of_float_range() -> None:
    assert 10 ** 309 > sys.float_info.max
    with pytest.raises(GoalError) as ei:
        validate_goal({"target": [10 ** 309, 1, 1], "arrive": 1}, CFG)
    assert ei.value.field == "target" and "float range" in str(ei.value)
    with pytest.raises(GoalError) as ei:
        validate_goal({"target": ["x" * 10_000, 1, 1], "arrive": 1}, CFG)
    assert ei.value.field == "target" and len(str(ei.value)) < 200


def test_validate_goal_bounds_the_id() -> None:
    assert validate_goal({**GOAL, "id": "i" * ID_MAX}, CFG).id == "i" * ID_MAX
    with pytest.raises(GoalError) as ei:
        validate_goal({**GOAL, "id": "i" * 10_000_000}, CFG)
    assert str(ei.value) == "id: 10000000 characters, over the 64 limit"
    with pytest.raises(GoalError) as ei:
        validate_goal({**GOAL, "k" * 100_000: 1}, CFG)
    assert len(str(ei.value)) < 200


# ------------------------------------------------------------------ the planner's queue
def test_the_planner_queue_is_bounded_and_names_its_limit() -> None:
    assert MAX_QUEUE == 32
    p = Planner(CFG, (0.0, 0.0, 0.0))
    targets = ([1.0, 1.0, 0.5], [1.0, -1.0, 0.5])
    ends = []
    for i in range(MAX_QUEUE):
        info = p.submit({"target": targets[i % 2], "arrive": 1.0, "queue": True,
                         "stretch": True}, 0)
        ends.append(info.k_arrive)
    with pytest.raises(GoalError) as ei:
        p.submit({"target": targets[0], "arrive": 1.0, "queue": True, "stretch": True}, 0)
    assert str(ei.value) == "queue: 32 goals queued (the limit)" and ei.value.field == "queue"
    assert p.k_end == ends[-1]  # the refusal changed nothing
    # once the first goal is reached there is room for one more
    k = ends[0]
    p.sample(k, np.zeros(3), np.zeros(3), np.zeros(3))
    p.submit({"target": targets[0], "arrive": 1.0, "queue": True, "stretch": True}, k)
    with pytest.raises(GoalError):
        p.submit({"target": targets[1], "arrive": 1.0, "queue": True, "stretch": True}, k)
    # a replacing goal drops the queue: room again
    info = p.submit({"target": targets[1], "arrive": 5.0}, k)
    assert p.k_end == info.k_arrive
    p.submit({"target": targets[0], "arrive": 1.0, "queue": True, "stretch": True}, k)


# ------------------------------------------------------------------ the inbox, the echo
def test_malformed_entries_are_bounded_in_the_inbox() -> None:
    inbox = GoalInbox(capacity=4)
    for i in range(10):
        inbox.put_malformed(PayloadError("payload", f"bad {i}"))
    c = inbox.counts()
    assert c["malformed"] == 10 and c["dropped"] == 6
    got = []
    while (item := inbox.take()) is not None:
        got.append(str(item[0]))
    assert got == [f"payload: bad {i}" for i in range(4)]
    inbox.put_malformed(PayloadError("payload", "again"))  # room once taken
    assert inbox.counts()["dropped"] == 6 and len(inbox) == 1


def test_the_echo_cuts_every_value() -> None:
    line = format_event({"k": 1, "t": 0.001, "kind": "goal_refused", "id": "x" * 10_000,
                         "request": {"target": list(range(5_000))}, "field": "id"})
    assert len(line) < 3 * ECHO_MAX + 100
    assert "id='xxx" in line and "...' " not in line[:20] and "field='id'" in line
    assert line.count("...") == 2


# ------------------------------------------------------------------ on a real session
class _Inbox(GoalInbox):
    """A GoalInbox that notes which thread hands each request over."""

    def __init__(self) -> None:
        super().__init__()
        self.threads: list[str] = []

    def put(self, request: Any, ticket: Any = None, scenario: bool = False) -> None:
        self.threads.append(threading.current_thread().name)
        super().put(request, ticket, scenario)

    def put_malformed(self, error: Exception) -> None:
        self.threads.append(threading.current_thread().name)
        super().put_malformed(error)


class _Io:
    def __init__(self) -> None:
        port = free_port()
        self.inbox = _Inbox()
        self.events = EventSink()
        self.io = ZenohIO(open_session(zenoh_config(ZenohSection(
            listen=(f"tcp/127.0.0.1:{port}",))), "t"), "pl", self.inbox,
            lambda: {"state": "holding"}, StateSink(every=4), self.events, state_hz=50.0,
            reply_timeout=0.3)
        self.client = zenoh_client(port)
        self.seen: list[dict[str, Any]] = []
        self.sub = self.client.declare_subscriber(
            "gimbal/pl/events", lambda s: self.seen.append(json.loads(s.payload.to_bytes())))
        time.sleep(0.2)  # the subscription reaches the service's session

    def close(self) -> None:
        self.sub.undeclare()
        self.client.close()
        self.io.close()


@pytest.fixture
def io() -> Iterator[_Io]:
    r = _Io()
    yield r
    r.close()


def _until(pred: Any, timeout: float = 5.0) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.005)
    return False


def _drain(inbox: GoalInbox) -> list[Any]:
    out = []
    while (item := inbox.take()) is not None:
        out.append(item[0])
    return out


def test_goal_puts_are_parsed_off_the_cycle_within_the_limits(io: _Io) -> None:
    import zenoh

    # blocking puts: zenoh's default drops a put its sender's queue has no room for (a 100 KB
    # one's fragments), which would be the client's loss, not a refusal of the service's
    block = zenoh.CongestionControl.BLOCK
    io.client.put("gimbal/pl/goal", json.dumps({**GOAL, "id": "ok"}), congestion_control=block)
    io.client.put("gimbal/pl/goal", b"[" + b"0," * 50_000 + b"0]",  # 100 KB
                  congestion_control=block)
    io.client.put("gimbal/pl/goal", json.dumps({**GOAL, "id": "y" * 65}),
                  congestion_control=block)
    assert _until(lambda: io.io.goal_puts == 3)
    got = _drain(io.inbox)
    assert got[0] == {**GOAL, "id": "ok"}
    assert [str(e) for e in got[1:]] == ["payload: 100003 B over the 65536 B limit",
                                         "id: a string of 65 characters, over the 64 limit"]
    assert io.inbox.threads == ["zenoh-goals"] * 3
    assert io.io.counts()["goal_puts_refused"] == 2 and io.inbox.counts()["malformed"] == 2


def test_command_refusals_are_counted_replied_and_events(io: _Io) -> None:
    deep = b'{"target": ' + b"[" * 100_000 + b"]" * 100_000 + b', "arrive": 1}'
    t0 = time.monotonic()
    (r,) = list(io.client.get("gimbal/pl/command", payload=deep, timeout=5.0))
    assert r.ok is not None
    reply = json.loads(r.ok.payload.to_bytes())
    assert reply == {"ok": False, "error": f"payload: {len(deep)} B over the 65536 B limit",
                     "field": "payload"}
    # a later command still gets its answer (the worker lives): here the timeout's, as no
    # cycle runs, well within the 5 s the issue saw every command wait
    (r,) = list(io.client.get("gimbal/pl/command", payload=b'{"command": "stop"}',
                              timeout=5.0))
    assert r.ok is not None and "no answer from the cycle" in r.ok.payload.to_string()
    assert time.monotonic() - t0 < 3.0
    assert io.io.counts()["commands_refused"] == 1
    assert _until(lambda: any(e["kind"] == "goal_refused" for e in io.seen))
    ev = next(e for e in io.seen if e["kind"] == "goal_refused")
    assert ev["field"] == "payload" and ev["k"] is None


def test_the_publisher_survives_an_event_it_cannot_encode(io: _Io) -> None:
    deep: list[Any] = []
    cur = deep
    for _ in range(100_000):
        cur.append([])
        cur = cur[0]
    io.events.local("odd", {"v": deep})
    io.events.on_event(Event(5, 0.005, "fault_reset", {}))
    io.events.idle()
    assert _until(lambda: any(e["kind"] == "fault_reset" for e in io.seen))
    assert io.io.counts()["input_errors"] == 1
    assert _until(lambda: any(e["kind"] == "input_error" for e in io.seen))
    err = next(e for e in io.seen if e["kind"] == "input_error")
    assert err["thread"] == "zenoh-publisher" and "RecursionError" in err["error"]
    assert all(t.is_alive() for t in io.io._threads)
