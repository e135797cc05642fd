"""The goal inbox under load (gimbal_rt.cycle.inbox) and the cycle's drain of it: ticketless
replacing goals coalesce, queued goals are bounded, a full inbox answers a ticket at once and
counts what it drops, the cycle submits at most one goal per cycle and reports the counts as
one aggregated event per second at most. Real threads; no wall-clock time is asserted."""

from __future__ import annotations

import json
import threading
from typing import Any

from gimbal_rt.cycle import Cycle, EventList, GoalInbox, Ticket
from gimbal_rt.cycle.events import EVENT_KINDS
from gimbal_rt.cycle.inbox import COMMAND_RESERVE, REPLACE_EVERY_S
from gimbal_rt.model import default_params
from gimbal_rt.sim.hardware import ModelHardware
from gimbal_rt.sim.runner import spec_from_scenario
from gimbal_rt.sim.scenario import DT, scenario_from_dict
from gimbal_rt.synthesis.gains import default_gains

GAINS = default_gains(default_params())
GOAL = {"target": [1.0, 1.0, 0.5], "tilt": 0.0, "arrive": 0.4}


def _goal(i: int, **kw: Any) -> dict[str, Any]:
    return {**GOAL, "id": f"g{i}", **kw}


def _drain_all(inbox: GoalInbox) -> list[Any]:
    out = []
    while (item := inbox.take()) is not None:
        out.append(item)
    return out


def _cycle(inbox: GoalInbox, duration: float = 4.0) -> tuple[Cycle, EventList]:
    # a scenario with one (scenario) goal: the cycle has a planner; the rest comes in the inbox
    sc = scenario_from_dict({"duration": duration, "seed": 5,
                             "goal": [{"at": 0.0, **GOAL, "id": "scenario"}]})
    ev = EventList()
    c = Cycle(spec_from_scenario(sc, GAINS, default_params()), ModelHardware(sc, default_params()),
              sinks=[ev], inbox=inbox)
    return c, ev


def test_ticketless_replacing_goals_coalesce_to_the_newest() -> None:
    inbox = GoalInbox(capacity=4)
    for i in range(100):
        inbox.put(_goal(i))
    assert len(inbox) == 1
    ((req, ticket),) = _drain_all(inbox)
    assert req["id"] == "g99" and ticket is None
    c = inbox.counts()
    assert c["superseded"] == 99 and c["dropped"] == 0 and c["put"] == 100
    assert c["pending"] == 0


def test_coalescing_keeps_the_order_with_what_came_between() -> None:
    inbox = GoalInbox()
    t = Ticket()
    inbox.put(_goal(0))
    inbox.put({"command": "stop"})
    inbox.put(_goal(1, queue=True))  # queued: never coalesced
    inbox.put(_goal(2), t)  # ticketed: never coalesced, never supersedes
    inbox.put(_goal(3))  # supersedes g0, which is behind the others: g3 comes after them
    inbox.put(_goal(4))  # supersedes g3 (nothing between): in place
    got = [r.get("id", r.get("command")) for r, _ in _drain_all(inbox)]
    assert got == ["stop", "g1", "g2", "g4"]
    assert inbox.counts()["superseded"] == 2


def test_queued_goals_are_appended_but_bounded_and_drops_counted() -> None:
    inbox = GoalInbox(capacity=5)
    for i in range(8):
        inbox.put(_goal(i, queue=True))
    assert len(inbox) == 5
    c = inbox.counts()
    assert c["dropped"] == 3 and c["superseded"] == 0 and c["refused_full"] == 0
    assert [r["id"] for r, _ in _drain_all(inbox)] == [f"g{i}" for i in range(5)]


def test_full_inbox_answers_a_ticket_at_once_and_commands_still_get_in() -> None:
    inbox = GoalInbox(capacity=2)
    ts = [Ticket() for _ in range(3)]
    for i, t in enumerate(ts):
        inbox.put(_goal(i), t)
    assert not ts[0].done and not ts[1].done
    assert ts[2].wait(0.0) == {"ok": False, "error": "inbox full (2 pending)"}
    inbox.put(_goal(9, queue=True))  # ticketless: dropped, counted
    c = inbox.counts()
    assert c["refused_full"] == 1 and c["dropped"] == 1
    # a stop behind a full inbox of goals still gets in (COMMAND_RESERVE places)
    cmd = [Ticket() for _ in range(COMMAND_RESERVE + 1)]
    for t in cmd:
        inbox.put({"command": "stop"}, t)
    assert not any(t.done for t in cmd[:COMMAND_RESERVE])
    last = cmd[-1].wait(0.0)
    assert last is not None and "inbox full" in last["error"]
    assert len(inbox) == 2 + COMMAND_RESERVE


def test_producer_threads_lose_nothing_uncounted() -> None:
    inbox = GoalInbox(capacity=8)
    n_threads, per = 4, 2000
    taken: list[Any] = []
    done = threading.Event()

    def producer(j: int) -> None:
        for i in range(per):
            inbox.put(_goal(j * per + i, queue=(i % 10 == 0)))

    def consumer() -> None:
        while not done.is_set() or len(inbox):
            e = inbox.take_entry()
            if e is not None:
                taken.append(e[0])

    cons = threading.Thread(target=consumer)
    cons.start()
    prods = [threading.Thread(target=producer, args=(j,)) for j in range(n_threads)]
    for p in prods:
        p.start()
    for p in prods:
        p.join(30.0)
    done.set()
    cons.join(30.0)
    taken += [r for r, _ in _drain_all(inbox)]
    c = inbox.counts()
    assert c["put"] == n_threads * per
    assert len(taken) + c["superseded"] + c["dropped"] == n_threads * per
    assert len({r["id"] for r in taken}) == len(taken)  # nothing taken twice
    assert c["pending"] == 0


def test_the_cycle_submits_one_goal_per_cycle_and_all_commands() -> None:
    inbox = GoalInbox()
    c, ev = _cycle(inbox)
    c.run(20)  # holding, the scenario goal under way
    ts = [Ticket() for _ in range(5)]
    for i, t in enumerate(ts):
        inbox.put(_goal(i, arrive=1.0), t)
    for _ in range(3):
        inbox.put({"command": "enable"})  # cheap: all of them in the cycle they are reached
    k0 = c.k
    c.step()
    assert sum(t.done for t in ts) == 1
    for _ in range(4):
        c.step()
    assert all(t.done for t in ts) and all(t.wait(0.0)["ok"] for t in ts)  # type: ignore[index]
    acc = [e for e in ev.events if e.kind == "goal_accepted" and e.k >= k0]
    assert [e.k for e in acc] == [k0 + i for i in range(5)]  # one per cycle
    cmds = [e for e in ev.events if e.kind == "command" and e.k >= k0]
    assert [e.k for e in cmds] == [k0 + 4] * 3  # behind the goals, in order, all at once
    # a refused goal counts as the cycle's goal too: the next waits for the next cycle
    bad = [Ticket(), Ticket()]
    inbox.put({**GOAL, "target": [float("nan"), 0.0, 0.0]}, bad[0])
    inbox.put(_goal(7, arrive=1.0), bad[1])
    c.step()
    assert bad[0].done and not bad[1].done
    c.step()
    assert bad[1].done


def test_a_flood_is_reported_as_aggregated_events_at_most_once_per_second() -> None:
    assert {"goals_coalesced", "goal_dropped"} <= set(EVENT_KINDS)
    inbox = GoalInbox(capacity=4)
    c, ev = _cycle(inbox, duration=4.0)
    c.run(5)
    stop = threading.Event()
    started = threading.Event()

    def flood() -> None:
        i = 0
        while not stop.is_set():
            inbox.put(_goal(i, arrive=2.0))
            if i % 7 == 0:
                inbox.put(_goal(i, arrive=2.0, queue=True))  # fills the inbox: drops
            i += 1
            started.set()

    th = threading.Thread(target=flood)
    th.start()
    started.wait(10.0)
    per_s = round(1.0 / c.dt)
    try:
        for _ in range(2 * per_s):
            c.step()
    finally:
        stop.set()
        th.join(10.0)
    c.run(per_s + 10)  # the inbox drains; the last counts reported
    coal = [e for e in ev.events if e.kind == "goals_coalesced"]
    drop = [e for e in ev.events if e.kind == "goal_dropped"]
    assert coal and drop
    for evs in (coal, drop):
        ks = [e.k for e in evs]
        assert all(b - a >= per_s for a, b in zip(ks, ks[1:], strict=False))
        assert set(evs[0].data) == set(EVENT_KINDS[evs[0].kind])
    counts = inbox.counts()
    assert sum(e.data["n"] for e in coal) == coal[-1].data["total"] == counts["superseded"]
    assert sum(e.data["n"] for e in drop) == drop[-1].data["total"] == counts["dropped"]
    assert c.status()["inbox"] == counts
    # every goal put is accounted for: reached the cycle (accepted or refused), or counted
    seen = sum(1 for e in ev.events if e.kind in ("goal_accepted", "goal_refused")
               and e.data["id"] != "scenario")
    assert seen + counts["superseded"] + counts["dropped"] == counts["put"] - 1  # - scenario
    # and the cycle took at most one goal per cycle
    ks = [e.k for e in ev.events if e.kind in ("goal_accepted", "goal_refused")]
    assert len(ks) == len(set(ks))


class _Ring:
    """A polled source like zenoh's ring channel: payloads in a list, None when empty."""

    def __init__(self, payloads: list[bytes]) -> None:
        self.payloads = list(payloads)
        self.polls = 0

    def poll(self) -> bytes | None:
        self.polls += 1
        return self.payloads.pop(0) if self.payloads else None


def _parse(payload: bytes) -> Any:
    try:
        obj = json.loads(payload)
    except ValueError as exc:
        return ValueError(f"malformed JSON: {exc}")
    return obj if isinstance(obj, dict) else ValueError("expected a JSON object")


def test_an_attached_source_is_pulled_a_bounded_number_per_cycle() -> None:
    inbox = GoalInbox()
    c, ev = _cycle(inbox)
    c.run(20)
    ring = _Ring([json.dumps(_goal(i, arrive=1.0)).encode() for i in range(10)])
    inbox.attach(ring.poll, _parse, per_cycle=4)
    every = round(REPLACE_EVERY_S / DT)
    k0 = c.k
    c.step()
    assert len(ring.payloads) == 6 and ring.polls == 4  # 4 pulled, not more
    c.step()  # 4 more, coalesced into one replacing goal (g7) that the pace holds back
    assert len(ring.payloads) == 2 and ring.polls == 8
    while c.k < k0 + every:
        c.step()
    assert ring.polls == 8  # nothing pulled while it is held: it would only coalesce
    c.step()  # due: the last two, then empty
    assert ring.payloads == [] and ring.polls == 11 and inbox.counts()["pulled"] == 10
    c.step()  # an empty source costs one poll a cycle, nothing else
    assert ring.polls == 12
    # ticketless replacing goals coalesce as put's do, and one is planned every 20 ms at
    # most (REPLACE_EVERY_S): the first at once, then the newest of those behind it
    acc = [e for e in ev.events if e.kind == "goal_accepted" and e.k >= k0]
    assert [e.data["id"] for e in acc] == ["g3", "g9"]
    assert [e.k for e in acc] == [k0, k0 + every]
    assert inbox.counts()["superseded"] == 8 and inbox.counts()["put"] == 1 + 10
    inbox.detach()
    polls = ring.polls
    c.step()
    assert ring.polls == polls


def test_a_malformed_payload_from_the_source_is_refused_with_an_event() -> None:
    inbox = GoalInbox()
    c, ev = _cycle(inbox)
    c.run(20)
    ring = _Ring([b"{not json", b"[1, 2]", json.dumps(_goal(1, arrive=1.0, queue=True)).encode(),
                  json.dumps({**GOAL, "id": "nan", "target": [float("nan"), 0, 0]}).encode()])
    inbox.attach(ring.poll, _parse)
    k0 = c.k
    c.step()
    ref = [e for e in ev.events if e.kind == "goal_refused" and e.k >= k0]
    assert [e.data["field"] for e in ref[:2]] == ["payload", "payload"]
    assert "malformed JSON" in ref[0].data["error"] and "JSON object" in ref[1].data["error"]
    assert set(ref[0].data) == set(EVENT_KINDS["goal_refused"])
    acc = [e for e in ev.events if e.kind == "goal_accepted" and e.k >= k0]
    assert [e.data["id"] for e in acc] == ["g1"]  # the queued goal: this cycle's one goal
    c.step()  # the NaN goal (well-formed JSON): the planner's own refusal, next cycle
    ref = [e for e in ev.events if e.kind == "goal_refused" and e.k >= k0]
    assert len(ref) == 3 and ref[2].data["id"] == "nan" and ref[2].data["field"] != "payload"
    assert inbox.counts()["malformed"] == 2 and inbox.counts()["pending"] == 0
    assert len(inbox) == 0


def test_a_full_inbox_drops_what_the_source_brings_and_counts_it() -> None:
    inbox = GoalInbox(capacity=2)
    ring = _Ring([json.dumps(_goal(i, queue=True)).encode() for i in range(5)])
    inbox.attach(ring.poll, _parse, per_cycle=8)
    assert inbox.pull() == 5
    c = inbox.counts()
    assert c["pending"] == 2 and c["dropped"] == 3 and c["pulled"] == 5
    assert [r["id"] for r, _ in _drain_all(inbox)] == ["g0", "g1"]
