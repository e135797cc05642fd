"""A log back in memory: the record as an array (columns by name), events, frames, metadata.

Owns :class:`LogData` and :func:`read_log`, which decode with the ``mcap`` library's reader and
plain ``json`` (no code of the writer's), so what they return is what any outside tool sees.
Must not change the file.
"""

from __future__ import annotations

import json
import math
import struct
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.log import channels as ch

__all__ = ["LogData", "LogError", "read_log", "iter_records"]


class LogError(ValueError):
    """A log cannot be read (not MCAP, cut short, not a gimbal_rt log); names the file."""


@dataclass
class LogData:
    path: str
    metadata: dict[str, str]
    fields: tuple[tuple[str, int], ...]
    data: NDArray[np.float64]  # (cycles, columns), record order; truth NaN where not logged
    events: list[dict[str, Any]] = field(default_factory=list)  # goal + event channels, by k
    frames: list[dict[str, Any]] = field(default_factory=list)
    counts: dict[str, int] = field(default_factory=dict)  # messages per topic
    tf: list[tuple[int, list[Any]]] = field(default_factory=list)  # (log ns, transforms raw)

    def __post_init__(self) -> None:
        self._sl = ch.field_slices(self.fields)

    def field(self, name: str) -> NDArray[np.float64]:
        try:
            a, b = self._sl[name]
        except KeyError:
            raise KeyError(f"{self.path}: no record field {name!r} (fields: "
                           f"{', '.join(n for n, _ in self.fields)})") from None
        return self.data[:, a] if b == a + 1 else self.data[:, a:b]

    def has(self, name: str) -> bool:
        return name in self._sl

    @property
    def n(self) -> int:
        return len(self.data)

    @property
    def dt(self) -> float:
        return float(self.metadata.get("dt", "0.001"))


def _fields_from(md: dict[str, str], path: str) -> tuple[tuple[str, int], ...]:
    try:
        raw = json.loads(md["fields"])
        return tuple((str(n), int(k)) for n, k in raw)
    except (KeyError, ValueError, TypeError) as exc:
        raise LogError(f"{path}: metadata 'fields' missing or malformed ({exc}); not a "
                       "gimbal_rt log?") from None


def _open_reader(path: str) -> Any:
    from mcap.exceptions import McapError
    from mcap.reader import make_reader

    p = Path(path)
    if not p.is_file():
        raise LogError(f"{path}: no such file")
    f = open(p, "rb")  # noqa: SIM115 - closed by the caller through reader._stream
    try:
        reader = make_reader(f)
        reader.get_header()
        if reader.get_summary() is None:
            raise LogError(f"{path}: no summary (the file was cut short?): run "
                           f"`gimbal-rt log recover {path}` first")
    except LogError:
        f.close()
        raise
    except (McapError, ValueError, OSError, EOFError, struct.error) as exc:
        f.close()
        raise LogError(f"{path}: not a readable MCAP file ({type(exc).__name__}: {exc}); "
                       "cut short? try `gimbal-rt log recover`") from None
    return f, reader


def iter_records(path: str) -> Iterator[tuple[str, int, bytes]]:
    """(topic, log time ns, payload) of every message, in log-time order."""
    f, reader = _open_reader(path)
    try:
        for _schema, channel, message in reader.iter_messages(log_time_order=True):
            yield channel.topic, message.log_time, message.data
    finally:
        f.close()


def read_log(path: str | Path, frames: bool = True, tf: bool = False,
             progress: Callable[[int, int], None] | None = None) -> LogData:
    """Read a whole log; ``progress(done, total)`` is called now and then (messages)."""
    path = str(path)
    f, reader = _open_reader(path)
    try:
        md: dict[str, str] = {}
        for m in reader.iter_metadata():
            if m.name == ch.METADATA_NAME:  # a later record updates (gimbal_rt.log.writer)
                md.update(m.metadata)
        if not md:
            raise LogError(f"{path}: no '{ch.METADATA_NAME}' metadata record; not a gimbal_rt "
                           "log")
        fields = _fields_from(md, path)
        summary = reader.get_summary()
        stats = summary.statistics if summary is not None else None
        total = int(stats.message_count) if stats is not None else 0
        by_id = {c.id: c.topic for c in summary.channels.values()} if summary else {}
        n_cycle = 0
        if stats is not None:
            for cid, cnt in stats.channel_message_counts.items():
                if by_id.get(cid) == ch.CYCLE:
                    n_cycle = int(cnt)
        sl = ch.field_slices(fields)
        ncol = sum(n for _, n in fields)
        cycle_names = [(n, sl[n][0], k) for n, k in fields if n not in ch.TRUTH]
        truth_names = [(n, sl[n][0], k) for n, k in fields if n in ch.TRUTH]
        data = np.full((n_cycle, ncol), math.nan)
        k0: int | None = None
        rows = 0
        events: list[dict[str, Any]] = []
        frame_list: list[dict[str, Any]] = []
        tf_list: list[tuple[int, list[Any]]] = []
        counts: dict[str, int] = {}
        loads = json.loads
        step = max(1, total // 100)
        done = 0
        truth_rows: list[tuple[int, dict[str, Any]]] = []
        for _schema, channel, message in reader.iter_messages(log_time_order=False):
            topic = channel.topic
            counts[topic] = counts.get(topic, 0) + 1
            done += 1
            if progress is not None and done % step == 0:
                progress(done, total)
            if topic == ch.CYCLE:
                obj = loads(message.data)
                k = int(obj["cycle"])
                if k0 is None:
                    k0 = k
                i = k - k0
                if i >= len(data):
                    data = np.concatenate((data, np.full((max(i + 1, 2 * len(data)) - len(data),
                                                          ncol), math.nan)))
                row = data[i]
                for name, a, n in cycle_names:
                    v = obj[name]
                    if n == 1:
                        row[a] = math.nan if v is None else v
                    else:
                        row[a:a + n] = [math.nan if x is None else x for x in v]
                rows = max(rows, i + 1)
            elif topic == ch.TRUTH_TOPIC:
                truth_rows.append((0, loads(message.data)))
            elif topic in (ch.GOAL, ch.EVENTS):
                ev = loads(message.data)
                ev["topic"] = topic
                events.append(ev)
            elif topic == ch.CAN and frames:
                obj = loads(message.data)
                for fr in obj["frames"]:
                    fr["cycle"] = obj["cycle"]
                    frame_list.append(fr)
            elif topic == ch.TF and tf:
                tf_list.append((message.log_time, [message.data]))
        data = data[:rows]
        if k0 is not None:
            for _, obj in truth_rows:
                i = int(obj["cycle"]) - k0
                if 0 <= i < rows:
                    for name, a, n in truth_names:
                        v = obj[name]
                        data[i, a:a + n] = [math.nan if x is None else x for x in v]
        if progress is not None:
            progress(total, total)
        events.sort(key=lambda e: (e["cycle"], 0 if e["topic"] == ch.GOAL else 1))
        return LogData(path, md, fields, data, events, frame_list, counts, tf_list)
    finally:
        f.close()
