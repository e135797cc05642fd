"""The MCAP sink of the cycle: hand each row, event and bus frame over; a writer elsewhere logs.

Owns :class:`McapSink` (the cycle's ``Sink``: ``on_cycle``, ``on_event``, ``close``, plus
``frame_tap`` for the hardware's ``/can/frames``) and :class:`RotatingMcapSink` (the service's:
one series of files in a directory, rotated by size or time).

On the cycle's thread each call only copies into a bounded queue: a row into a ring of float64
rows, a frame into a ring of frame rows (gimbal_rt.log.ring), an event into a queue (events are
rare). Encoding, compression and writing happen in the writer (gimbal_rt.log.writer.serve),
by default in a separate **process** fed through shared memory. Why a process: a writer thread
encoding JSON in Python holds the GIL, and a cycle thread waking from its sleep then waits for
the GIL up to the interpreter's switch interval (5 ms); measured on this machine (1 kHz loop,
sleep-then-spin wake-up, 20 s per setting, interleaved): see docs/design.md "MCAP log". The
thread mode (``mode="thread"``) stays for tests and measurements.

A full ring drops the record and counts it (``dropped``; the writer logs a ``log_dropped``
event); ``lossless=True`` (lockstep simulation, where there is no deadline to keep) waits for
room instead. The event queue is bounded too (``EVENT_QUEUE``; drops counted, logged as a
``log_dropped`` event with ``queue: "events"``). An event that cannot be pickled (too deep:
RecursionError; too big; not picklable) is replaced by a placeholder of the same kind,
``{"unlogged": why}``, and counted (``unlogged``); the forwarder goes on (one that pickles but
cannot be encoded, or any in thread mode: the writer does the same, gimbal_rt.log.writer).

The writer's end is watched, not only read at close: the thread reading its answers sees its
stdout close the moment it dies (disk full, any error, killed). The sink is then *failed*:
:meth:`McapSink.health` says so (``state``, ``error``, ``dropped``: cycle rows not logged,
counting from the rows it had not written), the callback of :meth:`McapSink.on_failure` is
called once (the service turns it into a ``log_failed`` event), and from then on the cycle's
calls only count. The writer is not restarted: the log stays failed until the service restarts
(a full disk would fail the next file too). The writer process runs in a session of its own
and ignores SIGINT and SIGTERM (gimbal_rt.log.writer): the service ends it, after its last row.
Must not encode or do I/O on the caller's thread beyond this hand-over.
"""

from __future__ import annotations

import collections
import errno
import json
import os
import pickle
import queue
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
from gimbal_rt.log.writer import CHILD_COMMAND, FRAME_WIDTH, METADATA_ITEM, LogConfig, serve

__all__ = ["McapSink", "RotatingMcapSink", "EVENT_QUEUE", "EVENT_BYTES"]

_START_TIMEOUT_S = 60.0
_CLOSE_TIMEOUT_S = 60.0
#: Events (and metadata updates) waiting for the forwarder; more are dropped, counted.
EVENT_QUEUE = 4096
#: An event whose pickle is longer than this is logged as a placeholder.
EVENT_BYTES = 1 << 18


class McapSink:
    """Log every cycle to ``path`` (or per ``cfg``). See the module docstring.

    ``capacity``: rows the queue holds (rounded up to a power of two; 16384 = 16 s at 1 kHz);
    frames get 8 per row. ``mode``: "process" (default) or "thread".
    """

    def __init__(self, path: str | Path | None = None, *, cfg: LogConfig | None = None,
                 metadata: Mapping[str, str] | None = None, mode: str = "process",
                 capacity: int = 16384, lossless: bool = False, **cfg_kw: Any) -> None:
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
        self._pending: collections.deque[Any] = collections.deque()  # this cycle's events
        self.events_dropped = 0  # the cycle's thread counts these (idle)
        self._fwd_dropped = 0  # and the forwarder these (the writer gone)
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
        if mode == "process":
            # A fresh interpreter (not multiprocessing, which would re-import the caller's
            # main module): rings by name, events pickled over its stdin by a forwarder thread
            # that sleeps in queue.get between events, answers as JSON lines on its stdout.
            # Its own session: a Ctrl-C or a signal to the service's process group does not
            # reach it; it ignores SIGINT and SIGTERM from its first statement (CHILD_COMMAND).
            self._proc = subprocess.Popen(
                [sys.executable, "-c", CHILD_COMMAND, "gimbal_rt.log.writer"],  # named in ps
                stdin=subprocess.PIPE,
                stdout=subprocess.PIPE, start_new_session=True)
            assert self._proc.stdin is not None
            pickle.dump((cfg, self.rows.name, self.rows.capacity, width, self.frames.name,
                         self.frames.capacity, os.getpid()), self._proc.stdin)
            self._proc.stdin.flush()
            threading.Thread(target=self._read_answers, name="gimbal-rt-log-answers",
                             daemon=True).start()
            self._expect("ready", _START_TIMEOUT_S)
            self._thread = threading.Thread(target=self._forward, name="gimbal-rt-log-events",
                                            daemon=True)
            self._thread.start()
        else:
            def main() -> None:
                try:
                    stats = serve(cfg, self.rows, self.frames, self._events.get_nowait)
                    self._done = True
                    self._result.put(("done", stats))
                except BaseException as exc:
                    why = f"{type(exc).__name__}: {exc}"
                    self._fail(why)
                    self._result.put(("error", why))

            self._thread = threading.Thread(target=main, name="gimbal-rt-log", daemon=True)
            self._thread.start()

    def _read_answers(self) -> None:
        """The writer's answers; its stdout at EOF is its end (the watch of the writer)."""
        assert self._proc is not None and self._proc.stdout is not None
        for line in self._proc.stdout:
            try:
                kind, value = json.loads(line)
            except ValueError:
                continue
            if kind == "done":
                self._done = True
            elif kind == "error":
                self._fail(str(value))
            self._result.put((kind, value))
        why = f"writer process ended (exit code {self._proc.wait()})"
        if not self._done:
            self._fail(why)
        self._result.put(("error", why))

    def _fail(self, why: str) -> None:
        """The writer is gone (any thread): failed, counted from its unwritten rows, the
        callback told once."""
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
        ``events_dropped``, ``unlogged`` (events logged as a placeholder). Any thread."""
        with self._fail_lock:  # not while close() releases the rings
            if self._final_dropped is None:
                rows, frames = self.rows.dropped, self.frames.dropped
            else:
                rows, frames = self._final_rows, self._final_dropped - self._final_rows
        state = "failed" if self._failure is not None else "closed" if self._closed else "ok"
        return {"state": state, "error": self._failure, "file": self.cfg.path,
                "dropped": rows + self._unwritten + self._lost_rows,
                "frames_dropped": frames + self._lost_frames,
                "events_dropped": self.events_dropped + self._fwd_dropped,
                "unlogged": self.unlogged}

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

    def _forward(self) -> None:
        assert self._proc is not None and self._proc.stdin is not None
        stdin = self._proc.stdin
        broken = False  # the writer is gone: what comes is drained and counted, to the end
        sent_drops = 0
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
            if not broken:
                try:
                    if self.gate is not None:  # once per batch, room for it (ZenohIO._publisher)
                        self.gate.wait(len(batch))
                    out = [self._pickled(it) for it in items]
                    drops = self.events_dropped
                    if drops > sent_drops:  # what the full queue refused, said in the log
                        k = max(self._next_k - 1, 0)
                        out.append(pickle.dumps((k, k * self.cfg.dt, "log_dropped", {
                            "n": drops - sent_drops, "total": drops, "queue": "events"})))
                        sent_drops = drops
                    stdin.write(b"".join(out))
                    stdin.flush()
                except (OSError, ValueError):  # BrokenPipe: the answers' thread reports it
                    broken = True
                    self._fwd_dropped += len(items)
                except Exception:  # this batch only: the forwarder must reach the end
                    self._fwd_dropped += len(items)
            else:
                self._fwd_dropped += len(items)
            if batch[-1] is None:
                break
        try:
            stdin.close()
        except OSError:
            pass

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

    def update_metadata(self, extra: Mapping[str, str]) -> None:
        """Metadata keys known only once the run started (the service: the drives' torque
        quantum); written as a further ``gimbal_rt`` record (see McapFileWriter.metadata).
        Any thread; not for the cycle's (it copies a dict)."""
        if self._closed:
            raise ValueError("McapSink.update_metadata: the sink is closed")
        try:
            self._events.put((METADATA_ITEM, {str(k): str(v) for k, v in extra.items()}),
                             timeout=1.0)
        except queue.Full:
            self.events_dropped += 1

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
