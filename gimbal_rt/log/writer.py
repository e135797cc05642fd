"""The log writer: rows, events and bus frames in, MCAP files out (zstd chunks, rotation).

Owns :class:`LogConfig` (what and where to write), :class:`McapFileWriter` (one MCAP file at a
time, or a rotated series, through the ``mcap`` library's own ``Writer``) and :func:`serve`,
the writer's loop: it empties the rings and the event queue that :class:`gimbal_rt.log.sink.
McapSink` fills, encodes (gimbal_rt.log.channels), writes, and finishes a chunk at least every
``flush_s`` seconds, so a process killed outright loses at most that much. It runs in a
process of its own (the default) or a thread; never on the cycle's thread.

The writer process ignores SIGINT and SIGTERM (set before anything else, by the command line
gimbal_rt.log.sink starts it with, and again in :func:`_child_main`) and runs in a session of
its own: a Ctrl-C, a ``kill -TERM -PGID`` or systemd's stop reach the service only, which ends
the writer after the last record. It ends by itself when its parent is gone (its stdin at EOF,
or ``getppid`` changed), finishing the file. An event it cannot encode is logged as a
placeholder (same kind, ``{"unlogged": why}``) and counted; the loop goes on.

Must not touch the cycle or the hardware; it only reads what the sink handed over.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np
from mcap.writer import CompressionType, Writer
from numpy.typing import NDArray

from gimbal_rt.log import channels as ch
from gimbal_rt.log.meta import clock_origin
from gimbal_rt.log.ring import RowRing

__all__ = ["LogConfig", "McapFileWriter", "serve", "FRAME_WIDTH", "METADATA_ITEM",
           "CHILD_COMMAND", "frame_bytes", "rotated_path"]

#: First element of an event-queue item that updates the metadata (not an event).
METADATA_ITEM = "metadata"

#: A bus frame in the frame ring: cycle, monotonic time, id, rx, dlc, data[0:4], data[4:8]
#: (each 4-byte half as a little-endian integer, exact in a float64).
FRAME_WIDTH = 7


def frame_bytes(dlc: float, lo: float, hi: float) -> bytes:
    n = int(dlc)
    return (int(lo).to_bytes(4, "little") + int(hi).to_bytes(4, "little"))[:n]


@dataclass(frozen=True)
class LogConfig:
    """``path``: the file (with rotation, the first of ``NAME-0000.mcap``, ``NAME-0001.mcap``..).
    ``metadata``: the Metadata record ``gimbal_rt`` (strings), repeated in every rotated file.
    ``time_base_ns``: log time of cycle 0 (0 for a simulation; the service's start, Unix ns).
    ``rotate_bytes`` / ``rotate_s``: start a new file past this size / span of cycle time.
    ``idle``: the writer process runs SCHED_IDLE (false: normal scheduling, for a service that
    keeps its cycle's CPU for itself, gimbal_rt.cycle.cpu.reserve_cpu).
    ``first_index``: the index of the first file of a rotated series (a writer started after
    one that died goes on with a new file, never over an old one)."""

    path: str
    metadata: Mapping[str, str] = field(default_factory=dict)
    fields: tuple[tuple[str, int], ...] = ch.FIELDS
    dt: float = 1e-3
    time_base_ns: int = 0
    tf_every: int = 20  # /tf at 50 Hz
    flush_s: float = 0.5
    chunk_bytes: int = 1 << 20
    compression: str = "zstd"
    rotate_bytes: int | None = None
    rotate_s: float | None = None
    idle: bool = True  # the writer process at SCHED_IDLE (see _child_main)
    first_index: int = 0  # of a rotated series: where a restarted writer goes on (sink.py)

    def __post_init__(self) -> None:
        if self.compression not in ("zstd", "lz4", "none"):
            raise ValueError(f"log compression: expected zstd, lz4 or none, got "
                             f"{self.compression!r}")
        if not self.flush_s > 0 or self.flush_s > 1.0:
            raise ValueError(f"log flush_s: must be in (0, 1] s, got {self.flush_s}")
        if self.rotate_bytes is not None and self.rotate_bytes < 1 << 16:
            raise ValueError(f"log rotate_bytes: at least 65536, got {self.rotate_bytes}")
        if self.rotate_s is not None and self.rotate_s < 1.0:
            raise ValueError(f"log rotate_s: at least 1 s, got {self.rotate_s}")
        if not isinstance(self.first_index, int) or self.first_index < 0:
            raise ValueError(f"log first_index: an int >= 0, got {self.first_index!r}")

    @property
    def rotating(self) -> bool:
        return self.rotate_bytes is not None or self.rotate_s is not None


def rotated_path(path: str, index: int) -> str:
    p = Path(path)
    return str(p.with_name(f"{p.stem}-{index:04d}{p.suffix or '.mcap'}"))


_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


class McapFileWriter:
    """Writes the channels of gimbal_rt.log.channels to one MCAP file, or a rotated series."""

    def __init__(self, cfg: LogConfig) -> None:
        self.cfg = cfg
        self.enc = ch.RowEncoder(cfg.fields)
        sl = ch.field_slices(cfg.fields)
        self._q_hat = sl["q_hat"][0] if "q_hat" in sl else None
        self._q_true = sl["q"][0] if "q" in sl else None
        self._dt_ns = round(cfg.dt * 1e9)
        self.files: list[str] = []
        self.messages = 0
        self.dropped_seen = 0
        self.unlogged = 0  # events written as a placeholder (see _write_item)
        self._index = cfg.first_index
        self._stream: IO[bytes] | None = None
        self._w: Writer | None = None
        self._start_k: int | None = None
        self._last_target: Any = None
        self._last_k = -1
        self._open()

    # ------------------------------------------------------------------ files
    def _open(self) -> None:
        cfg = self.cfg
        path = rotated_path(cfg.path, self._index) if cfg.rotating else cfg.path
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        self._stream = open(path, "wb")  # noqa: SIM115 - closed in _close
        w = Writer(self._stream, chunk_size=cfg.chunk_bytes,
                   compression=_COMPRESSION[cfg.compression])
        w.start(profile="", library="gimbal_rt")
        from foxglove.messages import FrameTransforms, SceneUpdate

        js = "jsonschema"
        sid = {
            ch.CYCLE: w.register_schema("gimbal_rt.Cycle", js,
                                        ch.json_schema_bytes(ch.cycle_schema(cfg.fields))),
            ch.TRUTH_TOPIC: w.register_schema("gimbal_rt.Truth", js,
                                              ch.json_schema_bytes(ch.truth_schema(cfg.fields))),
            ch.GOAL: w.register_schema("gimbal_rt.Goal", js,
                                       ch.json_schema_bytes(ch.event_schema("gimbal_rt.Goal"))),
            ch.EVENTS: w.register_schema("gimbal_rt.Event", js, ch.json_schema_bytes(
                ch.event_schema("gimbal_rt.Event"))),
            ch.CAN: w.register_schema("gimbal_rt.CanFrames", js,
                                      ch.json_schema_bytes(ch.frame_schema())),
        }
        for topic, msg in ((ch.TF, FrameTransforms), (ch.TARGET, SceneUpdate)):
            s = msg.get_schema()
            sid[topic] = w.register_schema(s.name, s.encoding, bytes(s.data))
        self._chan: dict[str, int] = {}
        for topic, schema_id in sid.items():
            enc = "protobuf" if topic in (ch.TF, ch.TARGET) else "json"
            self._chan[topic] = w.register_channel(topic, enc, schema_id)
        md = dict(cfg.metadata)
        md.setdefault("fields", _fields_json(cfg.fields))
        md.setdefault("dt", repr(cfg.dt))
        md.setdefault("time_base_ns", str(cfg.time_base_ns))
        md["file_index"] = str(self._index)
        self._origin = clock_origin()  # this file's wall-clock start (gimbal_rt.log.meta)
        md.update(self._origin)
        w.add_metadata(ch.METADATA_NAME, md)
        self._w = w
        self.files.append(path)
        self._start_k = None
        if self._last_target is not None:  # a new file of a series shows the current goal
            self._target(self._last_k, self._last_target)

    def _close(self) -> None:
        if self._w is not None:
            self._w.finish()
            self._w = None
        if self._stream is not None:
            self._stream.close()
            self._stream = None

    def _maybe_rotate(self, k: int) -> None:
        cfg = self.cfg
        if not cfg.rotating or self._start_k is None:
            return
        assert self._stream is not None
        big = cfg.rotate_bytes is not None and self._stream.tell() >= cfg.rotate_bytes
        old = cfg.rotate_s is not None and (k - self._start_k) * cfg.dt >= cfg.rotate_s
        if big or old:
            self._close()
            self._index += 1
            self._open()

    def _ns(self, k: int) -> int:
        return self.cfg.time_base_ns + k * self._dt_ns

    def _add(self, topic: str, k: int, data: bytes) -> None:
        assert self._w is not None
        ns = self._ns(max(k, 0))
        self._w.add_message(self._chan[topic], ns, data, ns)
        self.messages += 1

    # ------------------------------------------------------------------ content
    def rows(self, rows: NDArray[np.float64]) -> None:
        enc = self.enc
        kc = enc.cycle_col
        every = self.cfg.tf_every
        qh, qt = self._q_hat, self._q_true
        for row_arr in rows:
            row = tuple(row_arr.tolist())
            k = int(row[kc])
            self._maybe_rotate(k)
            if self._start_k is None:
                self._start_k = k
            self._last_k = k
            self._add(ch.CYCLE, k, enc.cycle(row))
            truth = enc.has_truth(row)
            if truth:
                self._add(ch.TRUTH_TOPIC, k, enc.truth(row))
            if every and k % every == 0:
                src = qt if truth and qt is not None else qh
                if src is not None:
                    self._add(ch.TF, k, ch.tf_message(row[src:src + 3], self._ns(k)))

    def event(self, k: int, t: float, kind: str, data: Mapping[str, Any]) -> None:
        topic = ch.GOAL if kind in ch.GOAL_KINDS else ch.EVENTS
        self._add(topic, k, ch.encode_event(k, t, kind, data))
        if kind == "goal_accepted" and "target" in data:
            self._last_target = list(data["target"])
            self._target(k, self._last_target)

    def metadata(self, extra: Mapping[str, str]) -> None:
        """Keys known only after the start (the service's torque quantum, read from the drives
        at their start-up): a further ``gimbal_rt`` Metadata record holding the whole record
        with ``extra`` merged in (readers take the last record), kept for rotated files."""
        from dataclasses import replace

        self.cfg = replace(self.cfg, metadata={**self.cfg.metadata, **extra})
        md = dict(self.cfg.metadata)
        md.setdefault("fields", _fields_json(self.cfg.fields))
        md.setdefault("dt", repr(self.cfg.dt))
        md.setdefault("time_base_ns", str(self.cfg.time_base_ns))
        md["file_index"] = str(self._index)
        md.update(self._origin)
        assert self._w is not None
        self._w.add_metadata(ch.METADATA_NAME, md)

    def _target(self, k: int, target: Any) -> None:
        self._add(ch.TARGET, k, ch.target_message(target, self._ns(max(k, 0))))

    def frames(self, frames: NDArray[np.float64]) -> None:
        """Frames in the order seen; one message per run of frames of the same cycle."""
        batch: list[tuple[float, int, bytes, bool]] = []
        k_batch = -1
        for f in frames.tolist():
            k = int(f[0])
            if k != k_batch and batch:
                self._add(ch.CAN, k_batch, ch.encode_frames(k_batch, batch))
                batch = []
            k_batch = k
            batch.append((f[1], int(f[2]), frame_bytes(f[4], f[5], f[6]), bool(f[3])))
        if batch:
            self._add(ch.CAN, k_batch, ch.encode_frames(k_batch, batch))

    def flush(self) -> None:
        """Finish the chunk in progress and hand it to the OS (survives a killed process)."""
        if self._w is not None:
            self._w.flush()

    def close(self) -> None:
        self._close()


def _fields_json(fields: tuple[tuple[str, int], ...]) -> str:
    import json

    return json.dumps([[n, k] for n, k in fields])


EventGet = Callable[[], Any]


def _write_item(w: McapFileWriter, item: Any) -> None:
    """One event-queue item into the file; one that cannot be encoded (too deep, not JSON-able,
    malformed) becomes a placeholder of the same kind. OSError (the disk) is the writer's end."""
    try:
        if len(item) == 2 and item[0] == METADATA_ITEM:
            w.metadata(item[1])
        else:
            w.event(*item)
        return
    except OSError:
        raise
    except Exception as exc:  # RecursionError, TypeError, ValueError: this item only
        why = f"{type(exc).__name__}: {str(exc)[:160]}"
    w.unlogged += 1
    try:
        k, t, kind = int(item[0]), float(item[1]), str(item[2])[:64]
    except Exception:  # not even an event's head
        k, t, kind = 0, 0.0, "unlogged"
    w.event(k, t, kind, {"unlogged": why})


def serve(cfg: LogConfig, rows: RowRing, frames: RowRing, get_event: EventGet,
          poll_s: float = 0.01, parent_pid: int | None = None,
          handover: Callable[[], bool] | None = None) -> dict[str, Any]:
    """The writer's loop, until the producer's sentinel (``None`` from ``get_event``) and empty
    rings, or the parent process is gone (then what it handed over is still written).

    ``get_event()`` returns the next ``(k, t, kind, data)``, ``(METADATA_ITEM, {key: value})``
    (a metadata update, see :meth:`McapFileWriter.metadata`), ``None`` (the end), or raises
    ``queue.Empty`` (nothing now). ``handover()`` true: a new writer takes over the rings
    (gimbal_rt.log.sink restarts one): stop taking rows at once, write the events still
    coming until the end, finish the file (the rings have one consumer at a time).
    Returns statistics (files, messages, dropped)."""
    import queue

    w = McapFileWriter(cfg)
    done = False
    next_flush = time.monotonic() + cfg.flush_s
    last_k = -1
    try:
        while True:
            while True:  # events first: the sentinel comes after the producer's last row
                try:
                    item = get_event()
                except queue.Empty:
                    break
                if item is None:
                    done = True
                    break
                _write_item(w, item)
            if handover is not None and handover():  # the rings are the next writer's
                if done:  # every event sent to us is in (stdin at EOF)
                    break
                time.sleep(poll_s)
                continue
            r = rows.take()
            if len(r):
                w.rows(r)
                last_k = int(r[-1, w.enc.cycle_col])
            f = frames.take()
            if len(f):
                w.frames(f)
            dropped = rows.dropped + frames.dropped
            if dropped > w.dropped_seen:
                n = dropped - w.dropped_seen
                w.dropped_seen = dropped
                w.event(last_k, last_k * cfg.dt, "log_dropped",
                        {"n": n, "total": dropped})
            now = time.monotonic()
            if now >= next_flush:
                w.flush()
                next_flush = now + cfg.flush_s
            if parent_pid is not None and os.getppid() != parent_pid:
                done = True  # orphaned: write what is there and finish the file
            if done and rows.pending() == 0 and frames.pending() == 0:
                break
            if not len(r):
                time.sleep(poll_s)
    finally:
        w.close()
    return {"files": w.files, "messages": w.messages, "dropped": w.dropped_seen,
            "unlogged": w.unlogged}


#: ``python -c`` text of the writer process: SIGINT and SIGTERM ignored first, before any
#: import that takes time (numpy, mcap; a signal then would end it with a traceback), then
#: :func:`_child_main`, which ignores them again (for ``python -m gimbal_rt.log.writer``).
CHILD_COMMAND = ("import signal; signal.signal(signal.SIGINT, signal.SIG_IGN); "
                 "signal.signal(signal.SIGTERM, signal.SIG_IGN); "
                 "from gimbal_rt.log.writer import child_exit; child_exit()")


def _child_main() -> int:
    """``python -m gimbal_rt.log.writer``: the writer process of gimbal_rt.log.sink.McapSink.

    stdin: one pickled set-up tuple, then pickled events, EOF at the end (or when the parent
    dies); stdout: JSON lines ``["ready", null]``, then ``["done", stats]`` or ``["error", why,
    errno]`` (errno: the OSError's, else null; the sink does not restart a writer whose
    errno says the disk is full, gimbal_rt.log.sink).
    """
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the service ends us (module docstring)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    import json
    import pickle
    import queue
    import sys
    import threading
    from multiprocessing import resource_tracker

    # Below everything: SCHED_IDLE runs the writer only on CPU time nobody else wants. A nice
    # level is not enough on two cores: a niced writer still takes its share from the service's
    # normal-priority threads, and one of them preempted while it holds the GIL keeps the
    # real-time cycle thread waiting (docs/benchmarks.md "Figures behind the code"). With
    # the cycle's CPU reserved (LogConfig.idle false) the writer cannot run there, the helpers
    # that hold the GIL run SCHED_FIFO, and it stays at normal scheduling: SCHED_IDLE starved
    # it on the other CPUs when they were busy (rows dropped, counted; none at normal
    # scheduling).
    stdin = sys.stdin.buffer
    cfg, rows_name, rows_cap, width, frames_name, frames_cap, parent = pickle.load(stdin)
    if cfg.idle:
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
        except (OSError, AttributeError):
            try:
                os.nice(19)
            except OSError:
                pass
    rows = RowRing(rows_cap, width, name=rows_name)
    frames = RowRing(frames_cap, FRAME_WIDTH, name=frames_name)
    for ring in (rows, frames):  # the parent owns the memory: our tracker must not unlink it
        resource_tracker.unregister(f"/{ring.name}" if not str(ring.name).startswith("/")
                                    else str(ring.name), "shared_memory")
    events: queue.SimpleQueue[Any] = queue.SimpleQueue()

    def read_events() -> None:
        try:
            while True:
                events.put(pickle.load(stdin))
        except (EOFError, OSError, pickle.UnpicklingError):
            events.put(None)  # the end, or the parent is gone

    def answer(kind: str, value: Any, *more: Any) -> None:
        try:
            sys.stdout.write(json.dumps([kind, value, *more]) + "\n")
            sys.stdout.flush()
        except OSError:  # the parent is gone (BrokenPipe): nobody to tell, the file is done
            pass

    threading.Thread(target=read_events, daemon=True).start()
    # SIGUSR1: the sink hands the rings to a new writer (a restart): we stop taking rows
    handover = threading.Event()
    signal.signal(signal.SIGUSR1, lambda _s, _f: handover.set())
    try:
        answer("ready", None)
        stats = serve(cfg, rows, frames, events.get_nowait, parent_pid=parent,
                      handover=handover.is_set)
    except Exception as exc:
        code = exc.errno if isinstance(exc, OSError) else None
        answer("error", f"{type(exc).__name__}: {exc}", code)
        return 1
    finally:
        rows.release()
        frames.release()
    answer("done", stats)
    return 0


def child_exit() -> None:
    """:func:`_child_main`, then the process's end without the interpreter's finalization: its
    reader thread may be inside a read of stdin (the parent alive, the writer failed), and
    finalizing then aborts ("Fatal Python error: _enter_buffered_busy"). Everything is
    written, answered and flushed by then."""
    import sys

    code = _child_main()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except OSError:  # the parent is gone
            pass
    os._exit(code)


if __name__ == "__main__":
    child_exit()
