"""The MCAP sink of the cycle: hand each row, event and bus frame over; a writer elsewhere logs.

Owns :class:`McapSink` (the cycle's ``Sink``: ``on_cycle``, ``on_event``, ``close``, plus
``frame_tap`` for the hardware's ``/can/frames``), :class:`RotatingMcapSink` (the service's:
one series of files in a directory, rotated by size or time) and :class:`HelperWatch` (the
health of helpers and their restart budget; the service's zenoh threads use it too).

On the cycle's thread each call only copies into a bounded queue: a row into a ring of float64
rows, a frame into a ring of frame rows (gimbal_rt.log.ring), an event into a queue (events are
rare). Encoding, compression and writing happen in the writer (gimbal_rt.log.writer.serve),
by default in a separate **process** fed through shared memory. Why a process: a writer thread
encoding JSON in Python holds the GIL, and a cycle thread waking from its sleep then waits for
the GIL up to the interpreter's switch interval (5 ms); the figures: docs/design.md "MCAP log". The
thread mode (``mode="thread"``) stays for tests and measurements.

A full ring drops the record and counts it (``dropped``; the writer logs a ``log_dropped``
event); ``lossless=True`` (lockstep simulation, where there is no deadline to keep) waits for
room instead. The event queue is bounded too (``EVENT_QUEUE``; drops counted, logged as a
``log_dropped`` event with ``queue: "events"``). An event that cannot be pickled (too deep:
RecursionError; too big; not picklable) is replaced by a placeholder of the same kind,
``{"unlogged": why}``, and counted (``unlogged``); the forwarder goes on (one that pickles but
cannot be encoded, or any in thread mode: the writer does the same, gimbal_rt.log.writer).

The writer's end is watched, not only read at close: the thread reading its answers sees its
stdout close the moment it dies (disk full, any error, killed), and the forwarder sees its
pipe break. A rotating sink then restarts it (:meth:`McapSink._writer_lost`): the old process
ended first (one consumer of the rings at a time), a new one on the next file of the series,
said through the :class:`HelperWatch` (``helper_failed``, ``helper_restarted``), within its
budget. Not when the writer's error is a full disk (ENOSPC, EDQUOT, EROFS: the next file would
fail too), past the budget, or for a single file: the sink is then *failed*:
:meth:`McapSink.health` says so (``state``, ``error``, ``dropped``: cycle rows not logged,
counting from the rows it had not written), the callback of :meth:`McapSink.on_failure` is
called once (the service turns it into a ``log_failed`` event), and from then on the cycle's
calls only count. The forwarder thread is watched too (a new one on the same queue). The
writer process runs in a session of its own and ignores SIGINT and SIGTERM
(gimbal_rt.log.writer): the service ends it, after its last row.
Must not encode or do I/O on the caller's thread beyond this hand-over.
"""

from __future__ import annotations

import collections
import errno
import json
import os
import pickle
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import replace
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from gimbal_rt.log import channels as ch
from gimbal_rt.log.ring import RowRing
from gimbal_rt.log.writer import (
    CHILD_COMMAND,
    FRAME_WIDTH,
    METADATA_ITEM,
    LogConfig,
    rotated_path,
    serve,
)

__all__ = ["McapSink", "RotatingMcapSink", "HelperWatch", "EVENT_QUEUE", "EVENT_BYTES",
           "RESTARTS", "RESTART_WINDOW_S"]

_START_TIMEOUT_S = 60.0
_CLOSE_TIMEOUT_S = 60.0
_END_TIMEOUT_S = 20.0  # a writer told to end (a restart) finishes its file within this
#: Events (and metadata updates) waiting for the forwarder; more are dropped, counted.
EVENT_QUEUE = 4096
#: An event whose pickle is longer than this is logged as a placeholder.
EVENT_BYTES = 1 << 18
_ERROR_MAX = 200  # characters of an error kept in status and events

#: A helper restarted this many times within RESTART_WINDOW_S is not restarted again (failed).
RESTARTS = 3
RESTART_WINDOW_S = 60.0
#: errno values of a writer's error that a new file would meet again: failed at once.
_NO_ROOM = frozenset((errno.ENOSPC, errno.EDQUOT, errno.EROFS))

HelperReport = Callable[[str, dict[str, Any]], None]


class HelperWatch:
    """The health of the service's helpers (threads, the writer process): status
    ``helpers`` = ``{name: {"state": running | restarted | failed, "restarts", "error"}}``,
    and each death or restart said through ``report(kind, data)`` (kinds ``helper_failed``:
    helper, error, restarts, restart (bool), why_not (if not restarted); ``helper_restarted``:
    helper, restarts, and what the owner adds, e.g. the new file). The owner of a helper
    restarts it; this keeps the budget: at most ``restarts`` within ``window_s`` per helper.
    Any thread; the report is called outside the lock and must only hand over (a bounded
    queue)."""

    def __init__(self, report: HelperReport | None = None, restarts: int = RESTARTS,
                 window_s: float = RESTART_WINDOW_S,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.report = report
        self.budget = restarts
        self.window_s = window_s
        self._clock = clock
        self._lock = threading.Lock()
        self._h: dict[str, dict[str, Any]] = {}
        self._times: dict[str, collections.deque[float]] = {}

    def start(self, name: str) -> None:
        """``name`` runs (first start: state running; after a restart it stays restarted)."""
        with self._lock:
            self._h.setdefault(name, {"state": "running", "restarts": 0, "error": None})

    def died(self, name: str, error: str, why_not: str | None = None) -> bool:
        """``name`` ended with ``error``; True: restart it (within the budget). ``why_not``:
        it cannot be restarted (said in the event); then, or past the budget, it is failed."""
        with self._lock:
            h = self._h.setdefault(name, {"state": "running", "restarts": 0, "error": None})
            times = self._times.setdefault(name, collections.deque())
            now = self._clock()
            while times and now - times[0] > self.window_s:
                times.popleft()
            if why_not is None and len(times) >= self.budget:
                why_not = (f"{len(times)} restarts within {self.window_s:g} s: a failure "
                           "that recurs")
            h["error"] = error[:_ERROR_MAX]
            if why_not is None:
                times.append(now)
            else:
                h["state"] = "failed"
            data = {"helper": name, "error": h["error"], "restarts": h["restarts"],
                    "restart": why_not is None}
            if why_not is not None:
                data["why_not"] = why_not
        self._say("helper_failed", data)
        return why_not is None

    def restarted(self, name: str, **info: Any) -> None:
        """``name`` runs again after :meth:`died` said to restart it."""
        with self._lock:
            h = self._h.setdefault(name, {"state": "running", "restarts": 0, "error": None})
            h["state"] = "restarted"
            h["restarts"] += 1
            data = {"helper": name, "restarts": h["restarts"], **info}
        self._say("helper_restarted", data)

    def failed(self) -> list[str]:
        """The helpers failed for good."""
        with self._lock:
            return [n for n, h in self._h.items() if h["state"] == "failed"]

    def snapshot(self) -> dict[str, dict[str, Any]]:
        with self._lock:
            return {n: dict(h) for n, h in self._h.items()}

    def _say(self, kind: str, data: dict[str, Any]) -> None:
        if self.report is not None:
            try:
                self.report(kind, data)
            except Exception:  # the state stays in snapshot(); the helper's thread lives
                pass



class McapSink:
    """Log every cycle to ``path`` (or per ``cfg``). See the module docstring.

    ``capacity``: rows the queue holds (rounded up to a power of two; 16384 = 16 s at 1 kHz);
    frames get 8 per row. ``mode``: "process" (default) or "thread". ``watch``: where the
    helpers' health goes (the service's :class:`HelperWatch`; None: a watch of its own).
    """

    def __init__(self, path: str | Path | None = None, *, cfg: LogConfig | None = None,
                 metadata: Mapping[str, str] | None = None, mode: str = "process",
                 capacity: int = 16384, lossless: bool = False,
                 watch: HelperWatch | None = None, **cfg_kw: Any) -> None:
        if cfg is None:
            if path is None:
                raise ValueError("McapSink: give a path or a LogConfig")
            cfg = LogConfig(path=str(path), metadata=dict(metadata or {}), **cfg_kw)
        elif metadata is not None:
            cfg = replace(cfg, metadata={**cfg.metadata, **metadata})
        if mode not in ("process", "thread"):
            raise ValueError(f"McapSink mode: expected process or thread, got {mode!r}")
        parent = Path(cfg.path).parent
        parent.mkdir(parents=True, exist_ok=True)
        if not os.access(parent, os.W_OK):
            raise ValueError(f"{parent}: log directory not writable")
        self.cfg = cfg
        self.mode = mode
        self.lossless = lossless
        width = sum(n for _, n in cfg.fields)
        self._kcol = ch.field_slices(cfg.fields)["cycle"][0]
        shared = mode == "process"
        self.rows = RowRing(capacity, width, shared=shared)
        self.frames = RowRing(capacity * 8, FRAME_WIDTH, shared=shared)
        self._next_k = 0  # the cycle the next bus frames belong to
        self.stats: dict[str, Any] | None = None
        self._closed = False
        self._final_dropped: int | None = None
        self._final_rows = 0
        self._proc: Any = None
        self._thread: threading.Thread | None = None
        self._events: queue.Queue[Any] = queue.Queue(maxsize=EVENT_QUEUE)
        # this cycle's events, bounded like the queue they go to (a full one: counted)
        self._pending: collections.deque[Any] = collections.deque()
        self.events_dropped = 0  # the cycle's thread counts these (idle)
        self._fwd_dropped = 0  # and the forwarder these (the writer gone)
        self._sent_drops = 0  # events_dropped said in the log so far (the forwarder's)
        self._other_dropped = 0  # events of other threads refused by a full queue
        self.unlogged = 0  # events logged as a placeholder (the forwarder's count)
        self._failure: str | None = None
        self._dead = False  # the writer is gone: the cycle's calls only count
        self._unwritten = 0  # rows in the ring when the writer failed
        self._lost_rows = 0  # rows handed over after it failed
        self._lost_frames = 0
        self._done = False  # the writer answered "done"
        self._fail_lock = threading.Lock()
        self._failure_cb: Callable[[dict[str, Any]], None] | None = None
        #: Set by the service: the forwarder waits for room before the cycle's wake-up
        #: (gimbal_rt.cycle.gate.HelperGate, any object with ``wait()``); None: no wait.
        self.gate: Any = None
        self._result: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        self._stdin: Any = None  # the pipe to the current writer process (the forwarder's)
        self._gen = 0  # the writer process in use: a restart makes the next one
        self._ending = False  # close() began: the writer's end is expected
        self._wlock = threading.Lock()  # a restart against another one and against close()
        self.restarts = 0  # writer processes started after the first
        self.watch = watch if watch is not None else HelperWatch()
        if mode == "process":
            self._spawn(cfg)
            self._thread = threading.Thread(target=self._forward_watched,
                                            name="gimbal-rt-log-events", daemon=True)
            self.watch.start("log-events")
            self._thread.start()
        else:
            def main() -> None:
                try:
                    stats = serve(cfg, self.rows, self.frames, self._events.get_nowait)
                    self._done = True
                    self._result.put(("done", stats))
                except BaseException as exc:
                    why = f"{type(exc).__name__}: {exc}"
                    self.watch.died("log-writer", why, "thread mode: no process to restart")
                    self._fail(why)
                    self._result.put(("error", why))

            self.watch.start("log-writer")

            self._thread = threading.Thread(target=main, name="gimbal-rt-log", daemon=True)
            self._thread.start()

    # ------------------------------------------------------------------ the writer process
    def _spawn(self, cfg: LogConfig) -> None:
        """A writer process on ``cfg`` and the thread reading its answers; returns once it is
        ready (OSError: it did not start). The caller holds no lock the answers need."""
        # A fresh interpreter (not multiprocessing, which would re-import the caller's
        # main module): rings by name, events pickled over its stdin by a forwarder thread
        # that sleeps in queue.get between events, answers as JSON lines on its stdout.
        # Its own session: a Ctrl-C or a signal to the service's process group does not
        # reach it; it ignores SIGINT and SIGTERM from its first statement (CHILD_COMMAND).
        width = self.rows.width
        proc = subprocess.Popen(
            [sys.executable, "-c", CHILD_COMMAND, "gimbal_rt.log.writer"],  # named in ps
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, start_new_session=True)
        assert proc.stdin is not None
        result: queue.SimpleQueue[tuple[str, Any]] = queue.SimpleQueue()
        gen = self._gen
        self._proc, self._result = proc, result
        try:
            pickle.dump((cfg, self.rows.name, self.rows.capacity, width, self.frames.name,
                         self.frames.capacity, os.getpid()), proc.stdin)
            proc.stdin.flush()
        except OSError:  # it died at once: its answers (none) say so below
            pass
        self.watch.start("log-answers")
        threading.Thread(target=self._answers_watched, args=(gen, proc, result),
                         name="gimbal-rt-log-answers", daemon=True).start()
        self._expect("ready", _START_TIMEOUT_S)
        self._stdin = proc.stdin
        self.watch.start("log-writer")

    def _answers_watched(self, gen: int, proc: Any,
                         result: queue.SimpleQueue[tuple[str, Any]]) -> None:
        """:meth:`_read_answers`; an exception of its own is the writer's loss too."""
        try:
            self._read_answers(gen, proc, result)
        except BaseException as exc:  # noqa: BLE001 - any end of this thread is reported
            why = f"{type(exc).__name__}: {exc}"
            result.put(("error", why))
            self._writer_lost(gen, "log-answers", why, None)
            self._end_process(proc)  # not watched any more: it must not outlive its watch

    def _read_answers(self, gen: int, proc: Any,
                      result: queue.SimpleQueue[tuple[str, Any]]) -> None:
        """The writer's answers; its stdout at EOF is its end (the watch of the writer)."""
        assert proc.stdout is not None
        for line in proc.stdout:
            try:
                msg = json.loads(line)
                kind, value = msg[0], msg[1]
            except (ValueError, IndexError, KeyError, TypeError):
                continue
            result.put((kind, value))  # first: a restart waits for it holding the lock
            if kind == "done":
                self._done = True
            elif kind == "error":
                code = msg[2] if len(msg) > 2 and isinstance(msg[2], int) else None
                self._writer_lost(gen, "log-writer", str(value), code)
        why = f"writer process ended (exit code {proc.wait()})"
        result.put(("error", why))
        if not self._ending:
            self._writer_lost(gen, "log-writer", why, None)

    def _writer_lost(self, gen: int, helper: str, why: str, code: int | None) -> None:
        """Writer process ``gen`` is gone or cannot be reached (seen by ``helper``): a new
        one on the next file of the series, within the restart budget; else failed."""
        with self._wlock:
            if gen != self._gen or self._ending or self._failure is not None:
                return  # seen already (the other thread), or the end is expected
            self._gen += 1
            old, self._stdin = self._proc, None
            if code in _NO_ROOM:
                why_not: str | None = "the disk is full: a new file would fail too"
            elif not self.cfg.rotating:
                why_not = "a single file: no series to go on with"
            else:
                why_not = None
            restart = self.watch.died(helper, why, why_not)
            self._end_process(old)
            if not restart:
                self._fail(why)
                return
            cfg = replace(self.cfg, first_index=self._next_index())
            try:
                self._spawn(cfg)
            except OSError as exc:
                self.watch.died("log-writer", str(exc), "the new writer did not start")
                self._fail(f"{why}; restart: {exc}")
                return
            self.restarts += 1
            self.watch.restarted(helper, file=rotated_path(cfg.path, cfg.first_index))

    @staticmethod
    def _end_process(proc: Any) -> None:
        """The old writer ended before a new one reads the rings (one consumer at a time):
        SIGUSR1 (it stops taking rows: gimbal_rt.log.writer), its stdin closed (it finishes
        its file), killed if it does not end within ``_END_TIMEOUT_S``."""
        if proc is None:
            return
        if proc.poll() is None:
            try:
                # out of SCHED_IDLE first: on a busy machine it would not finish for minutes
                os.sched_setscheduler(proc.pid, os.SCHED_OTHER, os.sched_param(0))
            except (OSError, AttributeError):  # not allowed, or gone: it ends all the same
                pass
            try:
                os.kill(proc.pid, signal.SIGUSR1)
            except OSError:  # gone in between
                pass
        try:
            proc.stdin.close()
        except (OSError, ValueError):
            pass
        try:
            proc.wait(timeout=_END_TIMEOUT_S)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def _next_index(self) -> int:
        """The first index of the series with no file yet (the writer that died may have
        rotated on its own)."""
        p = Path(self.cfg.path)
        used = [-1]
        for f in p.parent.glob(f"{p.stem}-*{p.suffix or '.mcap'}"):
            tail = f.stem[len(p.stem) + 1:]
            if tail.isdigit():
                used.append(int(tail))
        return max(used) + 1

    def _fail(self, why: str) -> None:
        """The writer is gone for good (any thread): failed, counted from its unwritten rows,
        the callback told once."""
        with self._fail_lock:
            if self._failure is not None:
                return
            if self._final_dropped is None:  # the rings are not released yet
                self._unwritten = self.rows.pending()
            self._failure = why
            self._dead = True
            cb = self._failure_cb
        if cb is not None:
            try:
                cb(self.health())
            except Exception:  # the failure stays in health(); this thread must live
                pass

    def on_failure(self, callback: Callable[[dict[str, Any]], None]) -> None:
        """``callback(health)`` once the writer fails (from the thread that saw it; at once
        if it already has). It must only hand over (the service queues an event)."""
        with self._fail_lock:
            self._failure_cb = callback
            failed = self._failure is not None
        if failed:
            callback(self.health())

    def health(self) -> dict[str, Any]:
        """``state`` ok | failed | closed, ``error`` (the writer's, or None), ``file`` (the
        run's path; rotated files are NAME-NNNN), ``dropped`` (cycle rows not logged: a full
        ring's, and since a failure every row the writer had not written), ``frames_dropped``,
        ``events_dropped``, ``unlogged`` (events logged as a placeholder), ``restarts``
        (writer processes started after a loss). Any thread."""
        with self._fail_lock:  # not while close() releases the rings
            if self._final_dropped is None:
                rows, frames = self.rows.dropped, self.frames.dropped
            else:
                rows, frames = self._final_rows, self._final_dropped - self._final_rows
        state = "failed" if self._failure is not None else "closed" if self._closed else "ok"
        return {"state": state, "error": self._failure, "file": self.cfg.path,
                "dropped": rows + self._unwritten + self._lost_rows,
                "frames_dropped": frames + self._lost_frames,
                "events_dropped": self.events_dropped + self._fwd_dropped + self._other_dropped,
                "unlogged": self.unlogged, "restarts": self.restarts}

    def _pickled(self, item: Any) -> bytes:
        """``item`` pickled, or its placeholder (counted) if it cannot be, or is too big."""
        try:
            data = pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL)
            if len(data) <= EVENT_BYTES:
                return data
            why = f"{len(data)} bytes pickled, more than {EVENT_BYTES}"
        except Exception as exc:  # RecursionError, PicklingError, TypeError: this item only
            why = f"{type(exc).__name__}: {str(exc)[:160]}"
        self.unlogged += 1
        if item[0] == METADATA_ITEM:
            return pickle.dumps((METADATA_ITEM, {"unlogged": why}))
        return pickle.dumps((item[0], item[1], item[2], {"unlogged": why}))

    def _forward_watched(self) -> None:
        """:meth:`_forward`; its end by an exception is a helper's death: a new forwarder on
        the same queue (within the budget), else the log is failed (its writer, told the end,
        finishes its file) and what comes is counted."""
        try:
            self._forward()
            return
        except BaseException as exc:  # noqa: BLE001 - any end of this thread is reported
            why = f"{type(exc).__name__}: {exc}"
        if self._ending and self._events.empty():
            return  # the end was handed over already: nothing left to forward
        if self.watch.died("log-events", why):
            self._thread = threading.Thread(target=self._forward_watched,
                                            name="gimbal-rt-log-events", daemon=True)
            self.watch.restarted("log-events")  # first: the new thread may die before
            self._thread.start()
            return
        self._fail(f"event forwarder: {why}")
        with self._wlock:
            stdin, self._stdin = self._stdin, None
        self._close_pipe(stdin)
        while self._events.get() is not None:  # drained, counted, to the end
            self._fwd_dropped += 1

    @staticmethod
    def _close_pipe(stdin: Any) -> None:
        if stdin is not None:
            try:
                stdin.close()
            except (OSError, ValueError):
                pass

    def _forward(self) -> None:
        """Events to the current writer's stdin, in batches. A pipe that breaks (the writer
        gone, or the pipe itself) is the writer's loss (:meth:`_writer_lost`: a new writer);
        the batch is then sent once more, to the new one."""
        while True:
            item = self._events.get()
            batch = [item]
            while item is not None:
                try:
                    item = self._events.get_nowait()
                except queue.Empty:
                    break
                batch.append(item)
            items = [it for it in batch if it is not None]
            if self.gate is not None:  # once per batch, room for it (ZenohIO._publisher)
                self.gate.wait(len(batch))
            try:
                out = [self._pickled(it) for it in items]
                drops = self.events_dropped
                if drops > self._sent_drops:  # what the full queue refused, said in the log
                    k = max(self._next_k - 1, 0)
                    out.append(pickle.dumps((k, k * self.cfg.dt, "log_dropped", {
                        "n": drops - self._sent_drops, "total": drops, "queue": "events"})))
                    self._sent_drops = drops
                data = b"".join(out)
            except Exception:  # this batch only: the forwarder must reach the end
                self._fwd_dropped += len(items)
                data = b""
            for _attempt in range(2):
                if not data:
                    break
                with self._wlock:  # not while a restart replaces the writer
                    gen, stdin, proc = self._gen, self._stdin, self._proc
                if stdin is None or self._dead:
                    self._fwd_dropped += len(items)
                    break
                try:
                    stdin.write(data)
                    stdin.flush()
                    break
                except (OSError, ValueError) as exc:  # BrokenPipe, or a pipe closed under us
                    try:  # the writer died (the usual cause): said as its death
                        why = f"writer process ended (exit code {proc.wait(timeout=1.0)})"
                        helper = "log-writer"
                    except subprocess.TimeoutExpired:  # it lives: the pipe itself broke
                        why = f"pipe to the writer: {type(exc).__name__}: {exc}"
                        helper = "log-events"
                    self._writer_lost(gen, helper, why, None)
            else:
                self._fwd_dropped += len(items)
            if batch[-1] is None:
                break
        with self._wlock:
            stdin = self._stdin
        self._close_pipe(stdin)

    def _expect(self, what: str, timeout: float) -> Any:
        try:
            kind, value = self._result.get(timeout=timeout)
        except queue.Empty:
            raise OSError(errno.EIO, f"the log writer did not answer within {timeout:.0f} s",
                          self.cfg.path) from None
        if kind == "error":
            raise OSError(errno.EIO, f"log writer failed: {value}", self.cfg.path)
        if kind != what:
            raise OSError(errno.EIO, f"log writer said {kind!r}, expected {what!r}",
                          self.cfg.path)
        return value

    # ------------------------------------------------------------------ the cycle's side
    def on_cycle(self, row: tuple[float, ...]) -> None:
        """Hand one record row over (a copy into the ring; no encoding, no I/O)."""
        if self._dead:  # the writer is gone (see the module docstring): counted, not queued
            self._lost_rows += 1
            return
        self._next_k = int(row[self._kcol]) + 1
        if not self.rows.put(row) and self.lossless:
            self._wait_put(self.rows, row)

    def _wait_put(self, ring: RowRing, row: Any) -> None:
        """Lockstep only: not a drop, wait for room (while the writer lives)."""
        ring.unput_drop()
        while not ring.put(row):
            ring.unput_drop()
            if self._dead:
                if ring is self.rows:
                    self._lost_rows += 1
                else:
                    self._lost_frames += 1
                return
            time.sleep(0.0005)

    def on_event(self, event: Any) -> None:
        """Hand one event over (``k``, ``t``, ``kind``, ``data`` of gimbal_rt's Event); it
        reaches the writer's queue at :meth:`idle` (or :meth:`close`)."""
        if len(self._pending) >= EVENT_QUEUE:  # idle() not called: bounded all the same
            self.events_dropped += 1
            return
        self._pending.append((int(event.k), float(event.t), str(event.kind), dict(event.data)))

    def idle(self) -> None:
        """After the cycle's work (gimbal_rt.cycle.sinks.Sink): the events of this cycle go to
        the queue now, so the thread that forwards them wakes outside the cycle's timed part."""
        pending = self._pending
        while pending:
            item = pending.popleft()
            try:
                self._events.put_nowait(item)
            except queue.Full:  # the forwarder is behind: counted, said in the log
                self.events_dropped += 1

    def log_event(self, kind: str, data: Mapping[str, Any]) -> None:
        """An event raised off the cycle (the service's ``helper_*``), logged at the cycle the
        sink has reached. Any thread but the cycle's; a full queue drops it, counted."""
        k = max(self._next_k - 1, 0)
        try:
            self._events.put_nowait((k, k * self.cfg.dt, str(kind), dict(data)))
        except queue.Full:
            self._other_dropped += 1

    def update_metadata(self, extra: Mapping[str, str]) -> None:
        """Metadata keys known only once the run started (the service: the drives' torque
        quantum); written as a further ``gimbal_rt`` record (see McapFileWriter.metadata).
        Any thread; not for the cycle's (it copies a dict)."""
        if self._closed:
            raise ValueError("McapSink.update_metadata: the sink is closed")
        md = {str(k): str(v) for k, v in extra.items()}
        self.cfg = replace(self.cfg, metadata={**self.cfg.metadata, **md})  # a new writer's
        try:
            self._events.put((METADATA_ITEM, md), timeout=1.0)
        except queue.Full:
            self._other_dropped += 1

    def frame_tap(self, t: float, can_id: int, data: bytes, is_rx: bool) -> None:
        """The hardware's tap: every CAN frame sent or received (classic CAN, <= 8 bytes)."""
        if self._dead:
            self._lost_frames += 1
            return
        row = (self._next_k, t, can_id, 1.0 if is_rx else 0.0, len(data),
               int.from_bytes(data[:4], "little"), int.from_bytes(data[4:8], "little"))
        if not self.frames.put(row) and self.lossless:
            self._wait_put(self.frames, row)

    @property
    def dropped(self) -> int:
        """Rows and frames refused so far because the queue was full."""
        if self._final_dropped is not None:
            return self._final_dropped
        return self.rows.dropped + self.frames.dropped

    # ------------------------------------------------------------------ end
    def close(self) -> None:
        """Hand the end over, wait for the writer to finish the file(s); ``stats`` then says
        ``files``, ``messages``, ``dropped``."""
        if self._closed:
            return
        self._closed = True
        with self._wlock:  # after a restart in progress; none after this
            self._ending = True
        self.rows.close_producer()
        self.idle()
        self._put_end()
        try:
            self.stats = self._expect("done", _CLOSE_TIMEOUT_S)
        finally:
            if self._thread is not None:
                self._thread.join(timeout=10.0)
            if self._proc is not None:
                try:
                    self._proc.wait(timeout=10.0)
                except subprocess.TimeoutExpired:
                    self._proc.kill()
                    self._proc.wait()
            with self._fail_lock:
                self._final_rows = self.rows.dropped
                self._final_dropped = self.rows.dropped + self.frames.dropped
                self.rows.release()
                self.frames.release()

    def _put_end(self) -> None:
        """The end (None) into the queue, whatever: a queue full for 5 s (the forwarder stuck)
        gives up its oldest item."""
        while True:
            try:
                self._events.put(None, timeout=5.0)
                return
            except queue.Full:
                try:
                    self._events.get_nowait()
                    self.events_dropped += 1
                except queue.Empty:
                    pass

    @property
    def files(self) -> list[str]:
        return list(self.stats["files"]) if self.stats is not None else []

    def __enter__(self) -> McapSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


class RotatingMcapSink(McapSink):
    """The service's log: ``DIRECTORY/PREFIX-<UTC start>-NNNN.mcap``, a new file past
    ``rotate_bytes`` or ``rotate_s`` of cycle time (at least one of them)."""

    def __init__(self, directory: str | Path, *, prefix: str = "gimbal",
                 rotate_bytes: int | None = 256 << 20, rotate_s: float | None = 3600.0,
                 metadata: Mapping[str, str] | None = None, **kw: Any) -> None:
        if rotate_bytes is None and rotate_s is None:
            raise ValueError("log rotation: give rotate_bytes or rotate_s")
        stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
        path = Path(directory) / f"{prefix}-{stamp}.mcap"
        kw.setdefault("time_base_ns", time.time_ns())
        super().__init__(path, metadata=metadata, rotate_bytes=rotate_bytes,
                         rotate_s=rotate_s, **kw)
