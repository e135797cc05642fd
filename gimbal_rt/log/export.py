"""``gimbal-rt log export run.mcap --can FILE``: the logged bus frames for candump and CAN tools.

Owns :func:`export_can`: the ``/can/frames`` messages of a log as ``can.Message`` objects,
written by python-can's own writer for the file's suffix (``can.Logger``: ``.log`` candump -L,
``.asc`` Vector ASCII, ``.blf`` Vector binary), one message at a time (a long log is never held
in memory). Frames are logged with the master's CLOCK_MONOTONIC readings (``wall_t``); the
log's metadata pair ``start_unix_ns`` / ``start_monotonic_ns`` (gimbal_rt.log.meta) maps them to
wall time (Unix seconds, UTC). The ``.asc`` header lines (``date``: the log's start,
``Begin Triggerblock``: the first frame) are written in UTC. A log without the pair (older
logs) is exported with the monotonic times, and a one-line note says so. Must not change the
log.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Iterator
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import can

from gimbal_rt.log import channels as ch
from gimbal_rt.log.reader import _open_reader, iter_records

__all__ = ["export_can", "frames_as_messages", "clock_origin", "SUFFIXES"]

SUFFIXES = (".log", ".asc", ".blf")

_NS_DIGITS = 24  # a Unix or monotonic time in ns has 19 digits: more is not a time


def clock_origin(path: str | Path) -> tuple[tuple[int, int] | None, str | None]:
    """((``start_unix_ns``, ``start_monotonic_ns``), None) from the log's metadata, or
    (None, why not)."""
    f, reader = _open_reader(str(path))
    md: dict[str, str] = {}
    try:
        for m in reader.iter_metadata():
            if m.name == ch.METADATA_NAME:  # later records update (gimbal_rt.log.writer)
                md.update(m.metadata)
    finally:
        f.close()
    keys = ("start_unix_ns", "start_monotonic_ns")
    if not all(k in md for k in keys):
        return None, "no wall-clock start in the log's metadata (a log from before it was kept)"
    vals: list[int] = []
    for k in keys:
        text = md[k]
        if len(text) > _NS_DIGITS or not text.isdigit():
            return None, f"metadata {k} is not a time in ns ({text[:40]!r})"
        vals.append(int(text))
    return (vals[0], vals[1]), None


def frames_as_messages(path: str | Path, channel: str = "can0",
                       offset: float = 0.0) -> Iterator[can.Message]:
    """Every logged frame, in log order, stamped ``wall_t + offset`` (s)."""
    for topic, _ns, data in iter_records(str(path)):
        if topic != ch.CAN:
            continue
        msg: dict[str, Any] = json.loads(data)
        for f in msg["frames"]:
            yield can.Message(timestamp=float(f["wall_t"]) + offset, arbitration_id=int(f["id"]),
                              is_extended_id=int(f["id"]) > 0x7FF,
                              data=bytes.fromhex(f["data"]), dlc=int(f["dlc"]),
                              is_rx=bool(f["rx"]), channel=channel)


class _AscWriter(can.ASCWriter):
    """python-can's ASC writer, its header lines in UTC and its ``date`` line the log's start
    (python-can writes the local time of the export there)."""

    def __init__(self, file: str, start: float | None, **kw: Any) -> None:
        self._date = start  # taken by the first header line python-can formats: ``date``
        super().__init__(file, **kw)

    def _format_header_datetime(self, dt: datetime) -> str:
        if self._date is not None:
            dt, self._date = datetime.fromtimestamp(self._date, UTC), None
        else:  # python-can hands a naive local time (datetime.fromtimestamp)
            dt = dt.astimezone(UTC)
        # milliseconds in three digits: python-can 4.6 writes 51 ms as ".51", which its own
        # reader (and any strptime %f) takes for 510 ms
        return (dt.strftime("%a %b %d %H:%M:%S.") + f"{dt.microsecond // 1000:03d}"
                + dt.strftime(" %Y"))


def _stderr_note(text: str) -> None:
    sys.stderr.write(text + "\n")


def export_can(path: str | Path, out: str | Path, channel: str = "can0",
               note: Callable[[str], None] | None = _stderr_note) -> int:
    """Write every logged frame of ``path`` to ``out``; the number of frames. ``note``: told
    one line when the frames cannot be put in wall time (None: not told)."""
    out = Path(out)
    if out.suffix.lower() not in SUFFIXES:
        raise ValueError(f"--can {out}: expected a file ending in {', '.join(SUFFIXES)}")
    if not out.parent.is_dir():
        raise ValueError(f"--can {out}: no such directory {out.parent}")
    origin, why = clock_origin(path)
    if origin is None and note is not None:
        note(f"gimbal-rt log export: note: {path}: {why}; frames keep their monotonic times "
             "(seconds since the machine's boot)")
    offset = 0.0 if origin is None else (origin[0] - origin[1]) * 1e-9
    msgs = frames_as_messages(path, channel, offset)
    first = next(msgs, None)  # read before the file is created: a bad log leaves no file
    n = 0
    logger: Any
    if out.suffix.lower() == ".asc":
        logger = _AscWriter(str(out), None if origin is None else origin[0] * 1e-9)
    else:
        logger = can.Logger(str(out))
    with logger:
        if first is not None:
            logger.on_message_received(first)
            n += 1
        for m in msgs:
            logger.on_message_received(m)
            n += 1
    return n

