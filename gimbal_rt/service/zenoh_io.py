"""The service's zenoh side: goals and commands in, state, status and events out.

Owns the session (opened from :class:`~gimbal_rt.service.config.ZenohSection`: explicit
endpoints, multicast scouting off unless configured), the key space ``gimbal/<id>/...`` of
docs/design.md "zenoh", the JSON payloads, and the two sinks that hand the cycle's rows and
events to the publisher thread (:class:`StateSink`, :class:`EventSink`). Must not touch the
cycle's state: goals and commands only enter the :class:`~gimbal_rt.cycle.inbox.GoalInbox`
(the cycle polls it; nothing here runs on the cycle's thread), status comes from a callable.

Keys (``<p>`` = ``gimbal/<id>``):
- ``<p>/goal`` (subscriber on zenoh's own ring channel, ``GOAL_RING`` samples: no Python runs
  per sample on zenoh's threads, so a goal flood cannot hold the GIL against the cycle): a goal
  object; the cycle polls the ring through the inbox (``GoalInbox.attach``: a few samples per
  cycle, parsed by :func:`parse_goal` on the cycle's thread, ~2 us each), validates it and
  answers with a ``goal_accepted`` / ``goal_refused`` event. Malformed JSON (or a command on
  this key): a ``goal_refused`` event saying why (field ``payload``), nothing planned. A ring
  overflow (more than ``GOAL_RING`` samples between two polls) overwrites the oldest samples,
  uncounted: for replacing goals that is what coalescing does anyway (the newest is planned).
- ``<p>/command`` (queryable): a goal object or ``{"command": "fault_reset" | "stop" |
  "enable"}``; the reply is the cycle's answer ``{"ok": true, "id": ..., "t_arrive": ...}`` or
  ``{"ok": false, "error": "why"}``. Malformed JSON, unknown commands and extra keys beside
  ``command`` are refused here with the reason; no answer from the cycle within the timeout is
  an error reply too.
- ``<p>/state`` (publisher, ``state_hz``): the latest cycle, see :func:`state_message`.
- ``<p>/status`` (queryable): ``{"ok": true, "gimbal": id, **cycle.status()}``.
- ``<p>/events`` (publisher): ``{"k", "t", "kind", **data}`` per cycle event (Event.as_dict;
  ``k``/``t`` null for an event raised here, e.g. a malformed goal).

Threads: zenoh's own (callbacks: hand a query over, answer status; nothing that waits), one
command worker (waits for tickets), one publisher (state and events). The cycle's sinks only
store a reference (state) or append to a bounded deque (events): O(1), no encoding.

Under a goal flood: every event the cycle produced is published (the events deque bounded:
what the publisher could not keep up with is dropped, counted (``EventSink.dropped``) and
said once per second at most by a local ``events_dropped`` event);
the ``echo`` (the service's stdout) gets at most ``ECHO_GOALS_PER_S`` goal events per second
(goal_accepted / refused / replaced / reached), then one "... N more goal events suppressed"
line per second through ``echo_line``.
"""

from __future__ import annotations

import collections
import json
import math
import queue
import threading
import time
from collections.abc import Callable, Iterable, Mapping
from typing import Any, Protocol

import zenoh

from gimbal_rt.cycle.clock import HelperGate
from gimbal_rt.cycle.events import Event
from gimbal_rt.cycle.inbox import COMMANDS, Ticket
from gimbal_rt.cycle.lifecycle import state_from_code
from gimbal_rt.cycle.record import FIELDS
from gimbal_rt.service.config import ZenohSection

__all__ = ["COMMANDS", "ZenohIO", "StateSink", "EventSink", "open_session", "zenoh_config",
           "client_config", "state_message", "event_message", "parse_request", "parse_goal",
           "GOAL_RING", "ZenohError"]

REPLY_TIMEOUT = 2.0  # s a command waits for the cycle's answer
GOAL_RING = 32  # goal samples zenoh's ring keeps between two polls of the cycle (the newest)
ECHO_GOALS_PER_S = 10  # goal events echoed (printed) per second at most
_ECHO_LIMITED = frozenset(("goal_accepted", "goal_refused", "goal_replaced", "goal_reached"))


class ZenohError(ValueError):
    """A zenoh session cannot be opened as configured; the message says why."""


class Inbox(Protocol):
    def put(self, request: Mapping[str, Any], ticket: Ticket | None = None) -> None: ...

    def attach(self, poll: Callable[[], bytes | None],
               parse: Callable[[bytes], Mapping[str, Any] | Exception]) -> None: ...

    def detach(self) -> None: ...


# ------------------------------------------------------------------------------- sessions
def _insert(cfg: zenoh.Config, key: str, value: Any) -> None:
    cfg.insert_json5(key, json.dumps(value))


def zenoh_config(section: ZenohSection) -> zenoh.Config:
    """The zenoh configuration of the service: the JSON5 file if any, then our keys on top."""
    try:
        cfg = (zenoh.Config.from_file(section.config_file) if section.config_file
               else zenoh.Config())
        _insert(cfg, "mode", section.mode)
        _insert(cfg, "listen/endpoints", list(section.listen))
        _insert(cfg, "connect/endpoints", list(section.connect))
        _insert(cfg, "scouting/multicast/enabled", section.scouting)
    except zenoh.ZError as exc:
        where = section.config_file or "zenoh config"
        raise ZenohError(f"{where}: {_first_line(exc)}") from None
    return cfg


def client_config(connect: Iterable[str], config_file: str | None = None) -> zenoh.Config:
    """A client session for the command-line tools: connect only, no scouting, no listening.

    ``config_file``: a zenoh JSON5 file (credentials, TLS) applied first; mode, endpoints and
    scouting are set on top of it."""
    try:
        cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
        _insert(cfg, "mode", "client")
        _insert(cfg, "connect/endpoints", list(connect))
        _insert(cfg, "listen/endpoints", [])
        _insert(cfg, "scouting/multicast/enabled", False)
    except zenoh.ZError as exc:
        raise ZenohError(f"{config_file or 'zenoh config'}: {_first_line(exc)}") from None
    return cfg


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
    return text.split(" at /")[0]  # zenoh appends the Rust source location


def open_session(cfg: zenoh.Config, what: str) -> zenoh.Session:
    """``zenoh.open`` with a one-line error naming ``what`` (endpoint in use, none reachable)."""
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise ZenohError(f"zenoh ({what}): {_first_line(exc)}") from None


# ------------------------------------------------------------------------------- payloads
def _f(v: float) -> float | None:
    return v if math.isfinite(v) else None  # JSON has no NaN: "unknown" is null


def _index() -> dict[str, slice]:
    out: dict[str, slice] = {}
    c = 0
    for name, n in FIELDS:
        out[name] = slice(c, c + n)
        c += n
    return out


_IDX = _index()


def _vec(row: tuple[float, ...], name: str) -> list[float | None]:
    return [_f(v) for v in row[_IDX[name]]]


def _one(row: tuple[float, ...], name: str) -> float | None:
    return _f(row[_IDX[name].start])


def state_message(row: tuple[float, ...], context: Mapping[str, Any]) -> dict[str, Any]:
    """The ``state`` JSON of one cycle's row (columns found by name in record.FIELDS).

    ``q``/``qd`` are the measurements (the service has no truth); ``q_hat``/``qd_hat`` and
    ``ftc`` the FTC estimates (gamma: sensor gain, offset: sensor bias, thesis Eq 5.1);
    ``context`` adds what the row does not hold (lifecycle state, drive states, faults).
    """
    msg: dict[str, Any] = {
        "k": int(row[_IDX["cycle"].start]), "t": _one(row, "t"),
        "q": _vec(row, "q_meas"), "qd": _vec(row, "qd_meas"), "q_ref": _vec(row, "q_ref"),
        "tau": _vec(row, "tau"), "q_hat": _vec(row, "q_hat"), "qd_hat": _vec(row, "qd_hat"),
        "ftc": {name: _vec(row, name) for name in ("gamma_q", "offset_q", "gamma_qd",
                                                   "offset_qd")},
    }
    msg["state"] = state_from_code(row[_IDX["state"].start]).value
    msg["lateness_us"] = _one(row, "lateness_us")
    msg["compute_us"] = _one(row, "compute_us")
    msg.update(context)
    return msg


def event_message(event: Event) -> dict[str, Any]:
    """The ``events`` JSON: ``{"k", "t", "kind", **data}`` (Event.as_dict, as in the log)."""
    return event.as_dict()


def _dumps(obj: Any) -> str:
    return json.dumps(obj, default=str, allow_nan=False)


def _safe_dumps(obj: Any) -> str:
    try:
        return _dumps(obj)
    except ValueError:  # a NaN somewhere in free-form data (events, status): null it
        return json.dumps(_denan(obj), default=str)


def _denan(obj: Any) -> Any:
    if isinstance(obj, float):
        return _f(obj)
    if isinstance(obj, Mapping):
        return {str(k): _denan(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_denan(v) for v in obj]
    return obj


def parse_request(payload: bytes | None, allow_commands: bool = True
                  ) -> tuple[dict[str, Any] | None, str | None]:
    """(request, None) for a well-formed goal or command, else (None, why).

    Only the shape is checked here (JSON object; a command is a known name and nothing else,
    as the cycle requires too); goal fields are the cycle's to validate (the planner's own
    ``validate_goal``), so scenario and zenoh goals are judged the same way.
    """
    if not payload:
        return None, "empty payload: expected a JSON object"
    try:
        obj = json.loads(payload)
    except (ValueError, UnicodeDecodeError) as exc:
        return None, f"malformed JSON: {exc}"
    if not isinstance(obj, dict):
        return None, f"expected a JSON object, got {type(obj).__name__}"
    if "command" in obj:
        if not allow_commands:
            return None, "command: commands go to the command key, not goal"
        name = obj["command"]
        if name not in COMMANDS:
            return None, f"command: unknown {name!r} (known: {', '.join(COMMANDS)})"
        extra = sorted(set(obj) - {"command"})
        if extra:
            return None, f"{extra[0]}: unknown key beside command"
    return obj, None


def parse_goal(payload: bytes) -> dict[str, Any] | Exception:
    """A put on ``goal`` (the cycle's thread, polled from the ring): the goal object, or a
    ValueError saying why it is malformed (commands belong on ``command``)."""
    req, why = parse_request(payload, allow_commands=False)
    return req if req is not None else ValueError(why)


# ------------------------------------------------------------------------------- sinks
class StateSink:
    """Keeps the row of every ``every``-th cycle for the publisher (cycle thread, O(1)) and
    wakes the publisher (``wake``, set by ZenohIO) in ``idle``, after the cycle's work: the
    state goes out in the time left before the next deadline, at the cycle's own rate."""

    def __init__(self, every: int) -> None:
        self.every = max(1, int(every))
        self._n = 0
        self.latest: tuple[float, ...] | None = None  # one reference store: atomic
        self.wake: threading.Event | None = None
        self._new = False

    def on_cycle(self, row: tuple[float, ...]) -> None:
        self._n += 1
        if self._n >= self.every:
            self._n = 0
            self.latest = row
            self._new = True

    def idle(self) -> None:
        if self._new:
            self._new = False
            if self.wake is not None:
                self.wake.set()

    def on_event(self, event: Event) -> None:
        pass

    def close(self) -> None:
        pass


class EventSink:
    """Queues the cycle's events for the publisher (bounded: the oldest are dropped, counted);
    the publisher is woken in ``idle`` (gimbal_rt.cycle.sinks.Sink), after the cycle's work."""

    def __init__(self, capacity: int = 4096) -> None:
        self._q: collections.deque[dict[str, Any] | Event] = collections.deque(maxlen=capacity)
        self.dropped = 0
        self.wake = threading.Event()
        self._pending = False

    def on_cycle(self, row: tuple[float, ...]) -> None:
        pass

    def on_event(self, event: Event) -> None:
        q = self._q
        if len(q) == q.maxlen:
            self.dropped += 1
        q.append(event)  # deque.append is atomic: no lock on the cycle's thread
        self._pending = True

    def idle(self) -> None:
        if self._pending:
            self._pending = False
            self.wake.set()

    def local(self, kind: str, data: Mapping[str, Any]) -> None:
        """An event raised here (malformed goal), not by the cycle: no cycle number."""
        q = self._q
        if len(q) == q.maxlen:
            self.dropped += 1
        q.append({"k": None, "t": None, "kind": kind, **data})
        self.wake.set()

    def pending(self) -> int:
        """Events waiting (any thread; a snapshot)."""
        return len(self._q)

    def drain(self) -> list[dict[str, Any]]:
        out: list[dict[str, Any]] = []
        q = self._q
        while q:
            e = q.popleft()
            out.append(e if isinstance(e, dict) else event_message(e))
        return out

    def close(self) -> None:
        pass


# ------------------------------------------------------------------------------- the I/O
class ZenohIO:
    """Declares the service's keys on ``session`` and runs its two threads until :meth:`close`.

    ``status``: the cycle's ``status()`` (called on a zenoh thread); ``context``: extra fields
    of every state message (lifecycle state, drive states, faults), called on the publisher;
    ``echo``: called with every event message after publishing it (the service prints them;
    goal events at most ``ECHO_GOALS_PER_S`` per second); ``echo_line``: gets the one line per
    second that says how many goal events were not echoed (None: not said).
    """

    def __init__(self, session: zenoh.Session, gimbal_id: str, inbox: Inbox,
                 status: Callable[[], Mapping[str, Any]],
                 state: StateSink, events: EventSink, state_hz: float,
                 context: Callable[[], Mapping[str, Any]] | None = None,
                 reply_timeout: float = REPLY_TIMEOUT,
                 echo: Callable[[Mapping[str, Any]], None] | None = None,
                 echo_line: Callable[[str], None] | None = None) -> None:
        self.session = session
        self.id = gimbal_id
        self.prefix = p = f"gimbal/{gimbal_id}"
        self.inbox = inbox
        self._status = status
        self._state = state
        self._events = events
        #: Set by the service: the publisher's work waits for room before the cycle's wake-up
        #: (gimbal_rt.cycle.clock.HelperGate); None: no wait (tests, no real-time clock).
        self.gate: HelperGate | None = None
        state.wake = events.wake  # one publisher, woken by either sink after the cycle's work
        self._period = 1.0 / state_hz
        self._context = context
        self._echo = echo
        self._echo_line = echo_line
        self._echo_t0 = time.monotonic()
        self._echo_n = 0  # goal events echoed in the current second
        self._echo_held = 0  # goal events not echoed in the current second
        self.echo_suppressed = 0  # since the start
        self._drops_said = 0
        self._timeout = reply_timeout
        self._stop = threading.Event()
        self._queries: queue.Queue[zenoh.Query | None] = queue.Queue(maxsize=64)
        self.published_states = 0
        self.published_events = 0
        self._pub_state = session.declare_publisher(f"{p}/state", encoding="application/json")
        self._pub_events = session.declare_publisher(f"{p}/events",
                                                     encoding="application/json")
        self._goal_sub = session.declare_subscriber(f"{p}/goal",
                                                    zenoh.handlers.RingChannel(GOAL_RING))
        inbox.attach(self._poll_goal, parse_goal)
        self._decls: list[Any] = [
            self._goal_sub,
            session.declare_queryable(f"{p}/command", self._on_command),
            session.declare_queryable(f"{p}/status", self._on_status),
        ]
        self._threads = [threading.Thread(target=self._command_worker, name="zenoh-commands",
                                          daemon=True),
                         threading.Thread(target=self._publisher, name="zenoh-publisher",
                                          daemon=True)]
        for t in self._threads:
            t.start()

    # ---- the goal ring, polled by the cycle (its thread; never waits: try_recv)
    def _poll_goal(self) -> bytes | None:
        try:
            sample = self._goal_sub.try_recv()
        except zenoh.ZError:  # undeclared (closing): nothing more
            return None
        return None if sample is None else sample.payload.to_bytes()

    # ---- callbacks (zenoh's threads: short, never wait)

    def _on_command(self, query: zenoh.Query) -> None:
        try:
            self._queries.put_nowait(query)
        except queue.Full:
            self._reply(query, {"ok": False, "error": "busy: too many commands waiting"})

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            body = {"ok": True, "gimbal": self.id, **self._status()}
        except Exception as exc:  # the service must keep answering whatever status() does
            body = {"ok": False, "error": f"status unavailable: {exc}"}
        self._reply(query, body, f"{self.prefix}/status")

    def _reply(self, query: zenoh.Query, body: Mapping[str, Any], key: str | None = None
               ) -> None:
        try:
            query.reply(key or f"{self.prefix}/command", _safe_dumps(body),
                        encoding="application/json")
        except zenoh.ZError:
            pass  # the querier went away (timeout); nothing to tell
        finally:
            query.drop()  # finalise now: the querier's get() ends without waiting its timeout

    # ---- the command worker: waits for the cycle's answers, one command at a time
    def _command_worker(self) -> None:
        while True:
            query = self._queries.get()
            if query is None:
                return
            payload = query.payload
            req, why = parse_request(payload.to_bytes() if payload is not None else None)
            if req is None:
                self._reply(query, {"ok": False, "error": why})
                continue
            ticket = Ticket()
            self.inbox.put(req, ticket)
            answer = ticket.wait(self._timeout)
            if answer is None:
                answer = {"ok": False, "error": f"no answer from the cycle within "
                                                f"{self._timeout:g} s"}
            self._reply(query, answer)

    # ---- the publisher: state at state_hz, events as they come
    def _publisher(self) -> None:
        """Woken by the cycle after its work (StateSink and EventSink ``idle``): a new state
        row (every ``every``-th cycle: the state rate is the cycle's), events. Its own timer,
        two state periods, only matters while the cycle does not run (a thread that woke on
        a timer of its own would take the GIL from the cycle in the middle of it)."""
        last: tuple[float, ...] | None = None
        wake = self._events.wake
        while not self._stop.is_set():
            wake.wait(2.0 * self._period)
            wake.clear()
            # One gate check per batch, with room for the batch (its events and the state):
            # a check per message let a flood's events outrun the publisher.
            if self.gate is not None:
                self.gate.wait(self._events.pending() + 1)
            try:
                for msg in self._events.drain():
                    self._pub_events.put(_safe_dumps(msg))
                    self.published_events += 1
                    if self._echo is not None:
                        self._echo_limited(msg)
                now = time.monotonic()
                if now - self._echo_t0 >= 1.0:
                    self._second(now)
                row = self._state.latest
                if row is not None and row is not last:
                    last = row
                    ctx = self._context() if self._context is not None else {}
                    self._pub_state.put(_safe_dumps(state_message(row, ctx)))
                    self.published_states += 1
            except zenoh.ZError:
                if self.session.is_closed():
                    return

    def _echo_limited(self, msg: Mapping[str, Any]) -> None:
        assert self._echo is not None
        if msg.get("kind") in _ECHO_LIMITED:
            if self._echo_n >= ECHO_GOALS_PER_S:
                self._echo_held += 1
                self.echo_suppressed += 1
                return
            self._echo_n += 1
        self._echo(msg)

    def _second(self, now: float) -> None:
        """Once per second (publisher thread): what the echo held back, new event drops."""
        if self._echo_held and self._echo_line is not None:
            self._echo_line(f"... {self._echo_held} more goal events suppressed (all of them "
                            f"on {self.prefix}/events and in the log)")
        self._echo_t0 = now
        self._echo_n = 0
        self._echo_held = 0
        dropped = self._events.dropped
        if dropped != self._drops_said:
            self._events.local("events_dropped", {"n": dropped - self._drops_said,
                                                  "total": dropped})
            self._drops_said = dropped

    def close(self) -> None:
        """Stop the threads (flushing the events queued so far), undeclare, close the session."""
        self.inbox.detach()  # the cycle polls the ring no more
        self._stop.set()
        self._events.wake.set()
        self._queries.put(None)
        for t in self._threads:
            t.join(timeout=1.0)
        try:
            for msg in self._events.drain():
                self._pub_events.put(_safe_dumps(msg))
                if self._echo is not None:
                    self._echo_limited(msg)
            if self._echo_held and self._echo_line is not None:
                self._echo_line(f"... {self._echo_held} more goal events suppressed")
        except zenoh.ZError:
            pass
        for d in (*self._decls, self._pub_state, self._pub_events):
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self.session.close()
