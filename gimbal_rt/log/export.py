"""``gimbal-rt log export run.mcap --can FILE``: the logged bus frames for candump and CAN tools.

Owns :func:`export_can`: the ``/can/frames`` messages of a log as ``can.Message`` objects,
written by python-can's own writer for the file's suffix (``can.Logger``: ``.log`` candump -L,
``.asc`` Vector ASCII, ``.blf`` Vector binary; anything else python-can knows, too). Frame times
are the master's CLOCK_MONOTONIC readings (``wall_t``). Must not change the log.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import can

from gimbal_rt.log import channels as ch
from gimbal_rt.log.reader import iter_records

__all__ = ["export_can", "frames_as_messages", "SUFFIXES"]

SUFFIXES = (".log", ".asc", ".blf")


def frames_as_messages(path: str | Path, channel: str = "can0") -> Iterator[can.Message]:
    import json

    for topic, _ns, data in iter_records(str(path)):
        if topic != ch.CAN:
            continue
        msg: dict[str, Any] = json.loads(data)
        for f in msg["frames"]:
            yield can.Message(timestamp=float(f["wall_t"]), arbitration_id=int(f["id"]),
                              is_extended_id=int(f["id"]) > 0x7FF,
                              data=bytes.fromhex(f["data"]), dlc=int(f["dlc"]),
                              is_rx=bool(f["rx"]), channel=channel)


def export_can(path: str | Path, out: str | Path, channel: str = "can0") -> int:
    """Write every logged frame of ``path`` to ``out``; the number of frames."""
    out = Path(out)
    if out.suffix.lower() not in SUFFIXES:
        raise ValueError(f"--can {out}: expected a file ending in {', '.join(SUFFIXES)}")
    if not out.parent.is_dir():
        raise ValueError(f"--can {out}: no such directory {out.parent}")
    msgs = list(frames_as_messages(path, channel))
    n = 0
    with can.Logger(str(out)) as logger:
        for m in msgs:
            logger.on_message_received(m)
            n += 1
    return n
