"""The service's zenoh side: goals and commands in, state, status and events out.

Owns the session (opened from :class:`~gimbal_rt.service.config.ZenohSection`: explicit
endpoints, multicast scouting off unless configured), the key space ``gimbal/<id>/...`` of
docs/design.md "zenoh", the JSON payloads, and the two sinks that hand the cycle's rows and
events to the publisher thread (:class:`StateSink`, :class:`EventSink`). Must not touch the
cycle's state: goals and commands only enter the :class:`~gimbal_rt.cycle.inbox.GoalInbox`
(the cycle polls it; nothing here runs on the cycle's thread), status comes from a callable.

Payload limits (:func:`parse_payload`, for goal puts and command queries alike; docs/design.md
"zenoh"): at most ``MAX_PAYLOAD`` bytes, checked on the ZBytes' length before it is copied out
or parsed (zenoh's own ``transport/link/rx/max_message_size`` drops some larger puts before us,
uncounted, but not all: this check is the one that holds); then JSON with no NaN / Infinity
literal and no non-finite number, no int beyond 2**53 (a huge literal is never converted), at
most ``MAX_DEPTH`` containers deep (the goal object and its target list), ``MAX_ITEMS`` keys or
items per container, ``MAX_STRING`` characters per string or key (an ``id`` is one). A refusal
is a :class:`PayloadError` naming the field or limit, counted (status ``zenoh``), and a
``goal_refused`` event; refusal texts are cut to ``ECHO_MAX`` characters. So whatever comes in,
what reaches the cycle, its events and the log is small and shallow.

Keys (``<p>`` = ``gimbal/<id>``):
- ``<p>/goal`` (subscriber on zenoh's own ring channel, ``GOAL_RING`` samples: no Python runs
  per sample on zenoh's threads, so a goal flood cannot hold the GIL against the cycle): a goal
  object. The "zenoh-goals" thread takes the samples from the ring and parses them within the
  limits, then puts the request into the inbox (or, refused, ``GoalInbox.put_malformed``);
  the cycle validates it and answers with a ``goal_accepted`` / ``goal_refused`` event (a
  refused payload: field naming the limit, ``payload`` for malformed JSON or a command on this
  key). Why a thread, not the cycle: a payload's parse costs up to its size (a 1 MB array
  stalled a cycle-thread parse 40 ms), and no limit is checked before a parse on the thread
  that must not stall. It is woken every ``GOAL_WAKE_EVERY`` cycles after the cycle's work
  (:class:`GoalWake`, a sink's ``idle``) and asks the HelperGate before each payload, like the
  publisher, so a flood's parsing neither takes the GIL at the cycle's wake-up nor runs into
  it. A ring overflow (more than ``GOAL_RING`` samples between two wakes) overwrites the oldest
  samples, uncounted: for replacing goals that is what coalescing does anyway.
- ``<p>/command`` (queryable): a goal object or ``{"command": "fault_reset" | "stop" |
  "enable"}``; the reply is the cycle's answer ``{"ok": true, "id": ..., "t_arrive": ...}`` or
  ``{"ok": false, "error": "why"}``. Malformed JSON, unknown commands and extra keys beside
  ``command`` are refused here (with the reason and its ``field``; counted, an event), on the
  command worker; no answer from the cycle within the timeout is an error reply too.
- ``<p>/state`` (publisher, ``state_hz``): the latest cycle, see :func:`state_message`.
- ``<p>/status`` (queryable): ``{"ok": true, "gimbal": id, **cycle.status(), "zenoh":
  counts()}``.
- ``<p>/events`` (publisher): ``{"k", "t", "kind", **data}`` per cycle event (Event.as_dict;
  ``k``/``t`` null for an event raised here, e.g. a refused command query, ``input_error``).

Threads: zenoh's own (callbacks: hand a query over, answer status; nothing that waits), one
command worker (waits for tickets), one publisher (state and events), one goal parser. No input
ends any of them: what raises on one item is caught there, counted (``input_errors``) and
said (local event ``input_error``: thread, error, total), and the thread goes on. A thread
that ends all the same (an OSError of the stdout echo: not an input's fault) is watched
(gimbal_rt.log.sink.HelperWatch): ``helper_failed``, a new thread on the same queue,
``helper_restarted``; past the budget ``on_lost`` tells the service, which stops. The cycle's
sinks only store a reference (state) or append to a bounded deque (events): O(1), no encoding.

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

from gimbal_rt.cycle.events import Event
from gimbal_rt.cycle.gate import HelperGate
from gimbal_rt.cycle.inbox import COMMANDS, Ticket
from gimbal_rt.cycle.lifecycle import state_from_code
from gimbal_rt.cycle.record import FIELDS
from gimbal_rt.log.sink import HelperWatch
from gimbal_rt.service.config import ZenohSection

__all__ = ["COMMANDS", "ZenohIO", "StateSink", "EventSink", "open_session", "zenoh_config",
           "client_config", "state_message", "event_message", "parse_request", "parse_goal",
           "GOAL_RING", "ZenohError"]

REPLY_TIMEOUT = 2.0  # s a command waits for the cycle's answer
ZENOH_MAX_MESSAGE = 1 << 20  # B: zenoh's own receive limit (transport/link/rx), unless the file's
GOAL_RING = 32  # goal samples zenoh's ring keeps between two wakes of the parser (the newest)
GOAL_WAKE_EVERY = 2  # cycles between two wakes of the goal parser (GoalWake)
GOAL_POLL_S = 0.002  # the goal parser's own timer when no cycle wakes it (tests, start-up)

#: Payload limits (docs/design.md "zenoh"): checked before parsing / while walking the parse.
MAX_PAYLOAD = 65536  # B of one goal put or command query
MAX_DEPTH = 2  # containers deep: the goal object and its target list
MAX_ITEMS = 16  # keys of an object, items of an array
MAX_STRING = 64  # characters of any string or key (an id: goals.ID_MAX, the same)
MAX_INT = 2 ** 53  # |int| a float holds exactly
_INT_DIGITS = 17  # an int literal longer than this (sign included) is beyond MAX_INT
ECHO_MAX = 200  # characters of any text in a refusal (and of a value echoed on stdout)
ECHO_GOALS_PER_S = 10  # goal events echoed (printed) per second at most
_ECHO_LIMITED = frozenset(("goal_accepted", "goal_refused", "goal_replaced", "goal_reached"))


class ZenohError(ValueError):
    """A zenoh session cannot be opened as configured; the message says why."""


class Inbox(Protocol):
    def put(self, request: Mapping[str, Any], ticket: Ticket | None = None) -> None: ...

    def put_malformed(self, error: Exception) -> None: ...


# ------------------------------------------------------------------------------- sessions
def _insert(cfg: zenoh.Config, key: str, value: Any) -> None:
    cfg.insert_json5(key, json.dumps(value))


def zenoh_config(section: ZenohSection) -> zenoh.Config:
    """The zenoh configuration of the service: the JSON5 file if any, then the keys the TOML
    set on top of it (docs/design.md "Service config"): a None key of ``section`` is the
    file's; what neither sets is the built-in default (config.ZENOH_DEFAULTS: a peer listens on
    loopback only, never on zenoh's own every-interface default; multicast scouting off).
    The transport's receive limit is ZENOH_MAX_MESSAGE unless the file sets one.
    ZenohError: the file is unreadable, still holds the shipped placeholder password, or the
    result has nothing to listen on or connect to."""
    from gimbal_rt.service.config import SHIPPED_PASSWORDS, ZENOH_DEFAULTS, zenoh_endpoints

    where = section.config_file or "zenoh config"
    try:
        cfg = (zenoh.Config.from_file(section.config_file) if section.config_file
               else zenoh.Config())
        stock = zenoh.Config()
        if json.loads(cfg.get_json("transport/auth/usrpwd/password")) in SHIPPED_PASSWORDS:
            raise ZenohError(f"{where}: transport/auth/usrpwd/password is the shipped "
                             "placeholder; run gimbal-rt zenoh-credentials (deploy/README.md)")
        d = ZENOH_DEFAULTS
        mode = str(section.mode or json.loads(cfg.get_json("mode")) or d.mode)
        _insert(cfg, "mode", mode)
        if section.listen is not None:
            _insert(cfg, "listen/endpoints", list(section.listen))
        elif (mode == "peer" and d.listen is not None
              and cfg.get_json("listen/endpoints") == stock.get_json("listen/endpoints")):
            _insert(cfg, "listen/endpoints", list(d.listen))  # the file says nothing
        if section.connect is not None:
            _insert(cfg, "connect/endpoints", list(section.connect))
        if section.scouting is not None:
            _insert(cfg, "scouting/multicast/enabled", section.scouting)
        elif json.loads(cfg.get_json("scouting/multicast/enabled")) is None:
            _insert(cfg, "scouting/multicast/enabled", bool(d.scouting))
        if (cfg.get_json("transport/link/rx/max_message_size")
                == stock.get_json("transport/link/rx/max_message_size")):
            _insert(cfg, "transport/link/rx/max_message_size", ZENOH_MAX_MESSAGE)
        listen = zenoh_endpoints(json.loads(cfg.get_json("listen/endpoints")), mode)
        connect = zenoh_endpoints(json.loads(cfg.get_json("connect/endpoints")), mode)
    except zenoh.ZError as exc:
        raise ZenohError(f"{where}: {_first_line(exc)}") from None
    if mode == "client" and not connect:
        raise ZenohError(f"{where}: mode client needs connect/endpoints (the TOML's [zenoh] "
                         "connect or the file's)")
    if not listen and not connect:
        raise ZenohError(f"{where}: nothing to listen on or connect to ([zenoh] listen / "
                         "connect or the file's listen/endpoints, connect/endpoints)")
    return cfg


def client_config(connect: Iterable[str] | None, config_file: str | None = None
                  ) -> zenoh.Config:
    """A client session for the command-line tools: connect only, no scouting, no listening.

    ``config_file``: a zenoh JSON5 file (credentials, TLS) applied first; ``connect`` (the
    command line's endpoints) overrides its connect/endpoints; None: the file's, or without
    any ``tcp/127.0.0.1:7447``. Mode client, no listening and no scouting are set on top."""
    from gimbal_rt.service.config import DEFAULT_LISTEN, SHIPPED_PASSWORDS

    where = config_file or "zenoh config"
    try:
        cfg = zenoh.Config.from_file(config_file) if config_file else zenoh.Config()
        if json.loads(cfg.get_json("transport/auth/usrpwd/password")) in SHIPPED_PASSWORDS:
            raise ZenohError(f"{where}: transport/auth/usrpwd/password is the shipped "
                             "placeholder; run gimbal-rt zenoh-credentials (deploy/README.md)")
        endpoints = list(connect) if connect is not None else []
        if not endpoints:
            endpoints = json.loads(cfg.get_json("connect/endpoints"))
            if not isinstance(endpoints, list) or not endpoints:
                endpoints = [DEFAULT_LISTEN]
        _insert(cfg, "mode", "client")
        _insert(cfg, "connect/endpoints", endpoints)
        _insert(cfg, "listen/endpoints", [])
        _insert(cfg, "scouting/multicast/enabled", False)
        if (cfg.get_json("transport/link/rx/max_message_size")
                == zenoh.Config().get_json("transport/link/rx/max_message_size")):
            _insert(cfg, "transport/link/rx/max_message_size", ZENOH_MAX_MESSAGE)
    except zenoh.ZError as exc:
        raise ZenohError(f"{where}: {_first_line(exc)}") from None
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


class PayloadError(ValueError):
    """A payload refused before it reaches the cycle; ``field`` names the culprit (a goal
    field, ``command``, or the limit: ``payload``, ``depth``, ``key``), the message why."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field


class _BigInt:
    """An integer literal of more digits than a float holds exactly (never converted)."""

    __slots__ = ("digits",)

    def __init__(self, digits: int) -> None:
        self.digits = digits


class _Constant:
    """A NaN / Infinity / -Infinity literal (Python's json accepts them, JSON has none)."""

    __slots__ = ("name",)

    def __init__(self, name: str) -> None:
        self.name = name


def _parse_int(text: str) -> int | _BigInt:
    # converting a 60,000-digit literal is quadratic (and refused beyond 4300 digits): never
    return _BigInt(len(text.lstrip("-"))) if len(text) > _INT_DIGITS else int(text)


def _short(text: str, limit: int = ECHO_MAX) -> str:
    """``text`` cut to ``limit`` characters, "..." saying so."""
    return text if len(text) <= limit else text[:limit - 3] + "..."


def _check(v: Any, field: str, depth: int) -> None:
    """The limits of the module docstring on one parsed value (``field``: the top-level key it
    is under; ``depth``: containers above it). Bounded work: at most MAX_ITEMS per level and
    MAX_DEPTH levels are looked at."""
    if isinstance(v, dict | list):
        if depth >= MAX_DEPTH:
            raise PayloadError("depth", f"nested deeper than {MAX_DEPTH} levels (the limit) "
                               f"under {field!r}")
        if len(v) > MAX_ITEMS:
            raise PayloadError(field, f"{len(v)} items, over the {MAX_ITEMS} limit")
        if isinstance(v, list):
            for x in v:
                _check(x, field, depth + 1)
            return
        for key, x in v.items():
            if len(key) > MAX_STRING:
                raise PayloadError("key", f"a key of {len(key)} characters, over the "
                                   f"{MAX_STRING} limit")
            _check(x, key if depth == 0 else field, depth + 1)
    elif isinstance(v, str):
        if len(v) > MAX_STRING:
            raise PayloadError(field, f"a string of {len(v)} characters, over the "
                               f"{MAX_STRING} limit")
    elif isinstance(v, bool) or v is None:
        return
    elif isinstance(v, float):
        if not math.isfinite(v):
            raise PayloadError(field, f"{v} is beyond the float range (finite numbers only)")
    elif isinstance(v, int):
        if abs(v) > MAX_INT:
            raise PayloadError(field, f"the integer {v} is beyond 2**53, what a float holds "
                               f"exactly")
    elif isinstance(v, _BigInt):
        raise PayloadError(field, f"an integer of {v.digits} digits, beyond 2**53, what a "
                           f"float holds exactly")
    elif isinstance(v, _Constant):
        raise PayloadError(field, f"{v.name} is not a JSON number (finite numbers only)")


def parse_payload(payload: bytes | None, allow_commands: bool = True
                  ) -> dict[str, Any] | PayloadError:
    """A well-formed goal or command within the limits, or the PayloadError saying why.

    The size is checked before anything else (callers holding a zenoh ZBytes check its length
    before copying it out: :func:`payload_too_large`); the JSON is parsed with its numbers and
    constants hooked (no int conversion of a huge literal, no NaN / Infinity), then walked
    with the limits. Only the shape is checked here (JSON object; a command is a known name
    and nothing else, as the cycle requires too); goal fields are the cycle's to validate
    (the planner's own ``validate_goal``), so scenario and zenoh goals are judged alike.
    """
    if not payload:
        return PayloadError("payload", "empty payload: expected a JSON object")
    if len(payload) > MAX_PAYLOAD:
        return PayloadError("payload", f"{len(payload)} B over the {MAX_PAYLOAD} B limit")
    try:
        obj = json.loads(payload, parse_int=_parse_int, parse_constant=_Constant)
    except RecursionError:  # the C scanner's own guard, long before 64 KiB of brackets
        return PayloadError("depth", f"nested deeper than {MAX_DEPTH} levels (the limit)")
    except (ValueError, UnicodeDecodeError) as exc:
        return PayloadError("payload", _short(f"malformed JSON: {exc}"))
    if not isinstance(obj, dict):
        return PayloadError("payload", f"expected a JSON object, got {type(obj).__name__}")
    try:
        _check(obj, "payload", 0)
    except PayloadError as exc:
        return exc
    if "command" in obj:
        if not allow_commands:
            return PayloadError("command", "commands go to the command key, not goal")
        name = obj["command"]
        if name not in COMMANDS:
            return PayloadError("command", f"unknown {_short(repr(name), 80)} (known: "
                                f"{', '.join(COMMANDS)})")
        extra = sorted(set(obj) - {"command"})
        if extra:
            return PayloadError(extra[0], "unknown key beside command")
    return obj


def payload_too_large(size: int) -> PayloadError | None:
    """The refusal of a payload of ``size`` bytes over MAX_PAYLOAD (None: within it)."""
    if size > MAX_PAYLOAD:
        return PayloadError("payload", f"{size} B over the {MAX_PAYLOAD} B limit")
    return None


def parse_request(payload: bytes | None, allow_commands: bool = True
                  ) -> tuple[dict[str, Any] | None, str | None]:
    """(request, None) for a well-formed goal or command, else (None, why): see
    :func:`parse_payload`."""
    out = parse_payload(payload, allow_commands)
    return (None, str(out)) if isinstance(out, PayloadError) else (out, None)


def parse_goal(payload: bytes) -> dict[str, Any] | Exception:
    """A put on ``goal``: the goal object, or the PayloadError saying why it is refused
    (commands belong on ``command``)."""
    return parse_payload(payload, allow_commands=False)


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


class GoalWake:
    """Wakes the goal parser ("zenoh-goals") every ``every``-th cycle, in ``idle``: after the
    cycle's work, like the publisher, never at its wake-up (a sink of the cycle; rows unused)."""

    rows = False  # the cycle skips on_cycle (gimbal_rt.cycle.sinks)

    def __init__(self, every: int = GOAL_WAKE_EVERY) -> None:
        self.every = max(1, int(every))
        self._n = 0
        self.wake = threading.Event()

    def on_cycle(self, row: tuple[float, ...]) -> None:
        pass

    def idle(self) -> None:
        self._n += 1
        if self._n >= self.every:
            self._n = 0
            self.wake.set()

    def on_event(self, event: Event) -> None:
        pass

    def close(self) -> None:
        pass


# ------------------------------------------------------------------------------- the I/O
class ZenohIO:
    """Declares the service's keys on ``session`` and runs its two threads until :meth:`close`.

    ``status``: the cycle's ``status()`` (called on a zenoh thread); ``context``: extra fields
    of every state message (lifecycle state, drive states, faults), called on the publisher;
    ``echo``: called with every event message after publishing it (the service prints them;
    goal events at most ``ECHO_GOALS_PER_S`` per second); ``echo_line``: gets the one line per
    second that says how many goal events were not echoed (None: not said); ``goals``: the
    cycle's sink that wakes the goal parser (None: it polls on its own timer, GOAL_POLL_S).
    ``watch``: the helpers' health (a thread that ends while the I/O runs, whatever the
    exception, is reported there and a new one started on the same queue, within its budget;
    None: a watch of its own); ``on_lost(name, error)``: a thread failed for good (the
    service then stops, controlled: nobody could command or see the gimbal).
    """

    def __init__(self, session: zenoh.Session, gimbal_id: str, inbox: Inbox,
                 status: Callable[[], Mapping[str, Any]],
                 state: StateSink, events: EventSink, state_hz: float,
                 context: Callable[[], Mapping[str, Any]] | None = None,
                 reply_timeout: float = REPLY_TIMEOUT,
                 echo: Callable[[Mapping[str, Any]], None] | None = None,
                 echo_line: Callable[[str], None] | None = None,
                 goals: GoalWake | None = None, watch: HelperWatch | None = None,
                 on_lost: Callable[[str, str], None] | None = None) -> None:
        self.session = session
        self.id = gimbal_id
        self.prefix = p = f"gimbal/{gimbal_id}"
        self.inbox = inbox
        self._status = status
        self._state = state
        self._events = events
        #: Set by the service: the publisher's work waits for room before the cycle's wake-up
        #: (gimbal_rt.cycle.gate.HelperGate); None: no wait (tests, no real-time clock).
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
        #: Counters (status "zenoh"): goal puts taken from the ring, of which refused here
        #: (the limits, malformed: the cycle answers them with goal_refused); command queries
        #: refused here; inputs that raised in a helper (caught, the thread goes on).
        self.goal_puts = 0
        self.goal_puts_refused = 0
        self.commands_refused = 0
        self.input_errors = 0
        self._goal_wake = goals.wake if goals is not None else threading.Event()
        self._goal_timeout = 25.0 * GOAL_POLL_S if goals is not None else GOAL_POLL_S
        self._pub_state = session.declare_publisher(f"{p}/state", encoding="application/json")
        self._pub_events = session.declare_publisher(f"{p}/events",
                                                     encoding="application/json")
        self._goal_sub = session.declare_subscriber(f"{p}/goal",
                                                    zenoh.handlers.RingChannel(GOAL_RING))
        self._decls: list[Any] = [
            self._goal_sub,
            session.declare_queryable(f"{p}/command", self._on_command),
            session.declare_queryable(f"{p}/status", self._on_status),
        ]
        self.watch = watch if watch is not None else HelperWatch()
        self._on_lost = on_lost
        self.commands_busy = 0  # command queries answered busy: the worker's queue was full
        self._threads: list[threading.Thread] = []  # the current one of each helper
        for name, target in (("zenoh-commands", self._command_worker),
                             ("zenoh-publisher", self._publisher),
                             ("zenoh-goals", self._goal_parser)):
            self.watch.start(name)
            self._start(name, target)

    def _start(self, name: str, target: Callable[[], None]) -> None:
        t = threading.Thread(target=self._watched, args=(name, target), name=name, daemon=True)
        self._threads = [*(o for o in self._threads if o.name != name), t]
        t.start()

    def _watched(self, name: str, target: Callable[[], None]) -> None:
        """``target`` in its thread; its end while the I/O runs is a helper's death: said
        (HelperWatch), then a new thread on the same queue, or, past the budget, ``on_lost``."""
        try:
            target()
            why = "the thread returned while the service runs"
        except BaseException as exc:  # noqa: BLE001 - whatever ends a helper is reported
            why = _short(f"{type(exc).__name__}: {exc}")
        if self._stop.is_set():
            return  # closing: the end is expected
        if self.watch.died(name, why):
            self.watch.restarted(name)  # first: the new thread may die before we say it
            self._start(name, target)
        elif self._on_lost is not None:
            try:
                self._on_lost(name, why)
            except Exception:  # the failure stays in the watch's status
                pass

    def counts(self) -> dict[str, int]:
        """The counters of the zenoh side (status "zenoh")."""
        return {"goal_puts": self.goal_puts, "goal_puts_refused": self.goal_puts_refused,
                "commands_refused": self.commands_refused, "input_errors": self.input_errors,
                "events_dropped": self._events.dropped}

    def _input_error(self, thread: str, exc: BaseException) -> None:
        """An input made a helper raise: counted, said (local event), the thread goes on."""
        self.input_errors += 1
        self._events.local("input_error", {
            "thread": thread, "error": _short(f"{type(exc).__name__}: {exc}"),
            "total": self.input_errors})

    # ---- the goal parser: zenoh's ring -> bounded parse -> the inbox (off the cycle)
    def _goal_parser(self) -> None:
        """Woken after the cycle's work (GoalWake), it takes what zenoh's ring holds (at most
        two rings' worth a wake), each payload's size checked before it is copied out, parsed
        within the limits, and hands the request (or the refusal) to the inbox. Before each
        payload it asks the gate for room in proportion to its size."""
        wake = self._goal_wake
        while not self._stop.is_set():
            wake.wait(self._goal_timeout)
            wake.clear()
            for _ in range(2 * GOAL_RING):
                try:
                    sample = self._goal_sub.try_recv()
                except zenoh.ZError:  # undeclared (closing): nothing more
                    return
                if sample is None:
                    break
                try:
                    self._take_goal(sample.payload)
                except Exception as exc:  # no input may end this thread
                    self._input_error("zenoh-goals", exc)

    def _take_goal(self, payload: zenoh.ZBytes) -> None:
        size = len(payload)
        if self.gate is not None:
            self.gate.wait(1 + min(size, MAX_PAYLOAD) // 16384)
        self.goal_puts += 1
        req = payload_too_large(size) or parse_goal(payload.to_bytes())
        if isinstance(req, Exception):
            self.goal_puts_refused += 1
            self.inbox.put_malformed(req)
        else:
            self.inbox.put(req)

    # ---- callbacks (zenoh's threads: short, never wait)

    def _on_command(self, query: zenoh.Query) -> None:
        try:
            self._queries.put_nowait(query)
        except queue.Full:
            self.commands_busy += 1
            self._reply(query, {"ok": False, "error": "busy: too many commands waiting"})

    def _on_status(self, query: zenoh.Query) -> None:
        try:
            body = {"ok": True, "gimbal": self.id, **self._status(), "zenoh": self.counts()}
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
            try:
                self._command(query)
            except Exception as exc:  # no input may end this thread
                self._input_error("zenoh-commands", exc)
                try:
                    self._reply(query, {"ok": False, "error": _short(
                        f"internal error: {type(exc).__name__}: {exc}")})
                except Exception:  # the query is gone: nothing to tell
                    pass

    def _command(self, query: zenoh.Query) -> None:
        payload = query.payload
        req: dict[str, Any] | PayloadError
        if payload is None:
            req = PayloadError("payload", "empty payload: expected a JSON object")
        else:
            req = payload_too_large(len(payload)) or parse_payload(payload.to_bytes())
        if isinstance(req, PayloadError):
            self.commands_refused += 1
            self._events.local("goal_refused", {"id": None, "error": str(req),
                                                "field": req.field, "request": None})
            self._reply(query, {"ok": False, "error": str(req), "field": req.field})
            return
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
                batch = self._events.drain()
                for i, msg in enumerate(batch):
                    try:
                        text = _safe_dumps(msg)
                    except Exception as exc:  # too deep, a type JSON cannot take: not ours
                        self._input_error("zenoh-publisher", exc)
                        continue
                    self._pub_events.put(text)
                    self.published_events += 1
                    if self._echo is not None:
                        try:
                            self._echo_limited(msg)
                        except (zenoh.ZError, OSError):
                            # stdout gone (BrokenPipe): not an input's fault; this thread
                            # ends (watched: a new one), the rest of the batch is counted
                            self._events.dropped += len(batch) - i - 1
                            raise
                        except Exception as exc:  # an echo that cannot format the event
                            self._input_error("zenoh-publisher", exc)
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
        self._stop.set()
        self._events.wake.set()
        self._goal_wake.set()
        try:
            self._queries.put(None, timeout=1.0)
        except queue.Full:  # the worker is gone or stuck: its thread is a daemon
            pass
        for t in list(self._threads):
            t.join(timeout=1.0)
        try:
            for msg in self._events.drain():
                self._pub_events.put(_safe_dumps(msg))
                if self._echo is not None:
                    self._echo_limited(msg)
            if self._echo_held and self._echo_line is not None:
                self._echo_line(f"... {self._echo_held} more goal events suppressed")
        except Exception:  # zenoh closing, an event that cannot be encoded: shut-down goes on
            pass
        for d in (*self._decls, self._pub_state, self._pub_events):
            try:
                d.undeclare()
            except zenoh.ZError:
                pass
        self.session.close()
