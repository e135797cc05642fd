"""The goal inbox: goals and commands from any thread into the cycle, which never blocks.

Owns :class:`GoalInbox` and :class:`Ticket`. ``put`` (any thread: a zenoh callback, the CLI, the
cycle itself for scenario goals) appends to a bounded deque; the cycle takes requests at the
start of each cycle (at most ``per_cycle``, and at most ONE goal: the planner's submit is the
expensive part, so the cycle's cost is bounded whatever arrives), validates them (the planner's
own validate_goal) and answers through the request's :class:`Ticket`. A request is a goal
object (docs/design.md "zenoh" fields plus an optional ``id``) or ``{"command": "stop" |
"fault_reset" | "enable"}``. Must not validate or plan (that is the cycle's, with the
planner's rules).

Under load (a goal flood):

- coalescing: a ticketless goal that replaces (``queue`` absent or false: a zenoh put on
  ``goal``) supersedes the ticketless replacing goal still pending (it would be replaced on the
  cycle after anyway); the older one never reaches the planner and is counted (``superseded``).
  ``queue`` = true goals and goals with a ticket are never coalesced. A superseded goal is not
  looked at: if the newer one is then refused (invalid), the older one is lost all the same
  (counted);
- bounds: at most ``capacity`` goals pending; a goal beyond it is refused at once through its
  ticket (``{"ok": false, "error": "inbox full (N pending)"}``, counted ``refused_full``) or,
  ticketless, dropped and counted (``dropped``). Commands have ``COMMAND_RESERVE`` places more,
  so a ``stop`` still gets in behind a full inbox of goals;
- pace: the cycle takes a ticketless replacing goal at most every ``REPLACE_EVERY_S`` (20 ms;
  :meth:`take_entry` ``replacing``), holding it at the head meanwhile, where the puts behind it
  coalesce into it: a stream of puts (a joystick, a flood) is planned at 50 Hz at most, its
  newest goal always. Goals with a ticket, queued goals and commands are not paced. While it
  holds such a goal (:attr:`GoalInbox.replace_pending`) the cycle pulls nothing from the source
  (the puts behind would only coalesce into it): under a flood it parses payloads in two
  cycles of every 20 (taking one, then the next one to hold), not in every cycle (parsing
  payloads every cycle doubles the cycle's compute time: docs/benchmarks.md "Figures behind
  the code"). What a polled put behind the held
  goal asks for (a queued goal, a malformed payload to refuse) waits until it is taken;
- ``counts()``: these counters (the cycle puts them in its status and reports them as one
  aggregated event per second at most).

Scenario goals (``put(..., scenario=True)``, by the cycle itself at their cycle) are exempt from
coalescing, bounds and the one-goal-per-cycle budget: a simulation is the same bit for bit
whatever the inbox's rules.

Threads: producers serialise on a lock; the cycle only ``acquire(blocking=False)``s it (a
producer inside: nothing taken this cycle, the next cycle tries again): it never waits.

Malformed payloads (:meth:`GoalInbox.put_malformed`, from a parser thread such as the
service's "zenoh-goals", gimbal_rt.service.zenoh_io): the exception saying why, as an entry
the cycle answers with a ``goal_refused`` event (``take`` returns ``(exception, None)``);
counted ``malformed``, at most ``capacity`` pending (beyond: dropped, counted ``dropped``),
so a flood of garbage costs the cycle no more than a flood of goals. The service parses
off the cycle's thread and hands over parsed dicts only: the cycle never sees bytes.

A polled source (:meth:`GoalInbox.attach`): a producer that runs no Python per request, whose
payloads the cycle parses itself (cheap, trusted sources only: the service no longer attaches
one, since a payload's parse is bounded only by its size). The cycle pulls at most
``source_per_cycle`` payloads from it per cycle (:meth:`GoalInbox.pull`, inside the drain,
on the cycle's thread: ``poll()`` returns the next payload or None, ``parse(payload)`` the
request or an Exception saying why it is malformed) and feeds them through the same
coalescing and bounds as ``put`` (ticketless). A malformed payload becomes an entry the cycle
answers with a ``goal_refused`` event (``take`` returns ``(exception, None)`` for it).
What the source holds beyond what is pulled is the source's to bound.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable, Mapping
from typing import Any

__all__ = ["GoalInbox", "Ticket", "COMMANDS", "COMMAND_RESERVE", "REPLACE_EVERY_S",
           "SOURCE_PER_CYCLE"]

COMMANDS = ("stop", "fault_reset", "enable")
COMMAND_RESERVE = 16  # places for commands beyond the goals' capacity

SOURCE_PER_CYCLE = 4  # payloads pulled from an attached source per cycle at most
REPLACE_EVERY_S = 0.02  # a ticketless replacing goal is taken at most this often (s)

# Entry kinds: [request, ticket, kind] lists in the deque (_BAD: request is the Exception of
# a malformed payload from the source).
_CMD, _GOAL, _REPLACE, _SCENARIO, _DEAD, _BAD = 0, 1, 2, 3, 4, 5


class Ticket:
    """The answer to one request: set once by the cycle, awaited by whoever put it."""

    __slots__ = ("_done", "_result")

    def __init__(self) -> None:
        self._done = threading.Event()
        self._result: dict[str, Any] | None = None

    def set(self, result: dict[str, Any]) -> None:
        """The cycle's answer (``{"ok": True, ...}`` or ``{"ok": False, "error": ...}``)."""
        if self._done.is_set():
            return  # answered once; a second answer would be a bug, not news
        self._result = result
        self._done.set()

    @property
    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> dict[str, Any] | None:
        """The answer, or None if it did not come within ``timeout`` seconds."""
        if self._done.wait(timeout):
            return self._result
        return None


def _kind(request: Any, ticket: Ticket | None) -> int:
    if isinstance(request, Mapping):
        if "command" in request:
            return _CMD
        if ticket is None and request.get("queue", False) is False:
            return _REPLACE
    return _GOAL


class GoalInbox:
    """Requests waiting for the cycle (see the module docstring).

    ``capacity``: goals held at most (commands: ``COMMAND_RESERVE`` more); ``per_cycle``:
    requests the cycle takes per cycle at most (of which one goal).
    """

    def __init__(self, capacity: int = 64, per_cycle: int = 16) -> None:
        if capacity < 1 or per_cycle < 1:
            raise ValueError(f"inbox: capacity and per_cycle must be >= 1, got {capacity}, "
                             f"{per_cycle}")
        self.capacity = capacity
        self.per_cycle = per_cycle
        #: [request, ticket, kind] entries, oldest first; the cycle pops from the left.
        self.queue: deque[list[Any]] = deque()
        self._lock = threading.Lock()
        self._goals = 0  # live goals pending (not scenario, not superseded)
        self._cmds = 0
        self._bad = 0  # malformed entries pending
        self._replace: list[Any] | None = None  # the pending ticketless replacing goal
        #: Counters since the start (read with :meth:`counts`).
        self.put_total = 0
        self.superseded = 0
        self.dropped = 0
        self.refused_full = 0
        self.pulled = 0  # payloads taken from the attached source
        self.malformed = 0  # of which malformed (refused by the cycle)
        #: The attached source ``(poll, parse)``, or None (see :meth:`attach`).
        self.source: tuple[Callable[[], bytes | None],
                           Callable[[bytes], Mapping[str, Any] | Exception]] | None = None
        self.source_per_cycle = SOURCE_PER_CYCLE

    def attach(self, poll: Callable[[], bytes | None],
               parse: Callable[[bytes], Mapping[str, Any] | Exception],
               per_cycle: int = SOURCE_PER_CYCLE) -> None:
        """A source the cycle polls (see the module docstring): ``poll()`` the next payload or
        None (never blocks), ``parse(payload)`` the request or an Exception (malformed); at
        most ``per_cycle`` payloads per cycle. One source at a time (a second replaces it)."""
        if per_cycle < 1:
            raise ValueError(f"inbox: source per_cycle must be >= 1, got {per_cycle}")
        self.source_per_cycle = per_cycle
        self.source = (poll, parse)

    @property
    def replace_pending(self) -> bool:
        """A ticketless replacing goal waits (held by the cycle's pace, or not yet taken)."""
        return self._replace is not None

    def detach(self) -> None:
        """No source any more (its owner closes it)."""
        self.source = None

    def pull(self) -> int:
        """The consumer's side: up to ``source_per_cycle`` payloads from the source into the
        inbox (coalesced and bounded as ``put``; malformed ones as entries to refuse). Never
        waits: a producer holding the lock -> nothing pulled (the source keeps them). Returns
        the number pulled."""
        src = self.source
        if src is None:
            return 0
        lock = self._lock
        if not lock.acquire(False):
            return 0
        try:
            poll, parse = src
            n = 0
            for _ in range(self.source_per_cycle):
                payload = poll()
                if payload is None:
                    break
                n += 1
                request = parse(payload)
                if isinstance(request, Mapping):
                    self.put_total += 1
                    if self._add(request, None, _kind(request, None)) is not None:
                        self.dropped += 1
                else:
                    self._add_bad(request)
            self.pulled += n
            return n
        finally:
            lock.release()

    def put_malformed(self, error: Exception) -> None:
        """A payload a producer found malformed (``error`` says why): the cycle refuses it with
        a ``goal_refused`` event. Bounded (see the module docstring); never blocks for long."""
        with self._lock:
            self._add_bad(error)

    def _add_bad(self, error: Exception) -> None:
        """The lock is held."""
        self.malformed += 1
        if self._bad >= self.capacity:
            self.dropped += 1
            return
        self._bad += 1
        self.queue.append([error, None, _BAD])

    def _add(self, request: Mapping[str, Any], ticket: Ticket | None, kind: int) -> int | None:
        """Append (or coalesce) one non-scenario request; the lock is held. None when taken,
        else the number pending (full: the caller counts and answers)."""
        q = self.queue
        if kind == _CMD:
            if self._goals + self._cmds < self.capacity + COMMAND_RESERVE:
                self._cmds += 1
                q.append([request, ticket, kind])
                return None
            return self._goals + self._cmds
        old = self._replace
        if kind == _REPLACE and old is not None:
            self.superseded += 1
            if q and q[-1] is old:
                old[0] = request  # nothing between them: in place
                return None
            old[2] = _DEAD  # skipped by the cycle; the live count moves over
            new: list[Any] = [request, None, _REPLACE]
            self._replace = new
            q.append(new)
            return None
        if self._goals < self.capacity:
            self._goals += 1
            e: list[Any] = [request, ticket, kind]
            if kind == _REPLACE:
                self._replace = e
            q.append(e)
            return None
        return self._goals + self._cmds

    def put(self, request: Mapping[str, Any], ticket: Ticket | None = None,
            scenario: bool = False) -> None:
        """Hand a goal or command to the cycle; never blocks for long. The answer comes on
        ``ticket``; a full inbox answers it at once (see the module docstring)."""
        kind = _SCENARIO if scenario else _kind(request, ticket)
        with self._lock:
            self.put_total += 1
            if kind == _SCENARIO:
                self.queue.append([request, ticket, kind])
                return
            full = self._add(request, ticket, kind)
            if full is None:
                return
            if ticket is None:
                self.dropped += 1
            else:
                self.refused_full += 1
        if ticket is not None:
            ticket.set({"ok": False, "error": f"inbox full ({full} pending)"})

    def take_entry(self, goals: bool = True, replacing: bool = True) -> list[Any] | None:
        """The cycle's side: the oldest live entry ``[request, ticket, kind]``, or None (empty;
        the head is a goal and ``goals`` is False, or a ticketless replacing goal and
        ``replacing`` is False; a producer holds the lock). The cycle never waits here."""
        lock = self._lock
        if not lock.acquire(False):
            return None
        try:
            q = self.queue
            while q:
                e = q[0]
                kind = e[2]
                if kind == _DEAD:
                    q.popleft()
                    continue
                if not goals and (kind == _GOAL or kind == _REPLACE):
                    return None
                if not replacing and kind == _REPLACE:
                    return None
                q.popleft()
                if kind == _CMD:
                    self._cmds -= 1
                elif kind == _BAD:
                    self._bad -= 1
                elif kind == _GOAL or kind == _REPLACE:
                    self._goals -= 1
                    if e is self._replace:
                        self._replace = None
                return e
            return None
        finally:
            lock.release()

    def take(self) -> tuple[Any, Ticket | None] | None:
        """The oldest request and its ticket, or None (for a consumer other than the cycle;
        it pulls from the source first). A malformed payload from the source: ``(exception,
        None)``."""
        self.pull()
        e = self.take_entry()
        return None if e is None else (e[0], e[1])

    @staticmethod
    def is_malformed(entry: list[Any]) -> bool:
        """A malformed payload from the source (``entry[0]`` is the Exception saying why)."""
        return entry[2] == _BAD

    @staticmethod
    def is_replacing(entry: list[Any]) -> bool:
        """A ticketless replacing goal (a zenoh put on ``goal`` without ``queue``)."""
        return entry[2] == _REPLACE

    @staticmethod
    def is_goal(entry: list[Any]) -> bool:
        """A goal that counts against the cycle's one goal per cycle (not a scenario's)."""
        return entry[2] == _GOAL or entry[2] == _REPLACE

    def counts(self) -> dict[str, int]:
        """Pending requests, and since the start: put, superseded, dropped, refused_full,
        pulled (from the source), malformed (put_malformed's and the source's)."""
        return {"pending": self._goals + self._cmds, "put": self.put_total,
                "superseded": self.superseded, "dropped": self.dropped,
                "refused_full": self.refused_full, "pulled": self.pulled,
                "malformed": self.malformed}

    def __len__(self) -> int:
        return self._goals + self._cmds + sum(1 for e in list(self.queue)
                                              if e[2] == _SCENARIO or e[2] == _BAD)
