"""``gimbal-rt log recover``: salvage an MCAP file cut short (no footer) up to its last whole chunk.

Owns :func:`recover`: the file is read front to back with the ``mcap`` library's own
``StreamReader`` (it needs no index or footer), each chunk checked against its CRC and
unpacked with ``mcap.stream_reader.breakup_chunk``; the first record that is cut short or fails
its check ends the salvage. Everything before it (schemas, channels, metadata, the messages of
every complete chunk) is written to a new, properly finished file with the ``mcap`` writer.
Must not change the damaged file.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from mcap.records import Channel, Chunk, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.writer import CompressionType, Writer

__all__ = ["RecoverResult", "recover"]


@dataclass(frozen=True)
class RecoverResult:
    messages: int
    chunks: int
    seconds: float  # span of the kept messages' log times
    first_ns: int
    last_ns: int
    complete: bool  # the source had its footer (nothing was missing)
    stopped_by: str | None  # why reading stopped early


def recover(src: str | Path, dst: str | Path) -> RecoverResult:
    """Copy what is whole in ``src`` to ``dst``; see the module docstring."""
    src, dst = Path(src), Path(dst)
    if not src.is_file():
        raise ValueError(f"{src}: no such file")
    if src.resolve() == dst.resolve():
        raise ValueError(f"{dst}: the output must not be the damaged file itself")
    with open(src, "rb") as f:
        if f.read(8) != b"\x89MCAP0\r\n":
            raise ValueError(f"{src}: not an MCAP file (bad magic)")
    messages = chunks = 0
    first_ns: int | None = None
    last_ns = 0
    complete = False
    stopped: str | None = None
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    pending_channels: dict[int, Channel] = {}
    tmp = dst.with_name(dst.name + ".part")
    with open(src, "rb") as fin, open(tmp, "wb") as fout:
        w = Writer(fout, compression=CompressionType.ZSTD)
        started = False

        def start(profile: str = "", library: str = "gimbal_rt recover") -> None:
            nonlocal started
            if not started:
                w.start(profile=profile, library=library)
                started = True

        def channel(c: Channel) -> None:
            sid = schema_ids.get(c.schema_id, 0) if c.schema_id else 0
            channel_ids[c.id] = w.register_channel(c.topic, c.message_encoding, sid,
                                                   dict(c.metadata))

        reader = StreamReader(fin, emit_chunks=True, record_size_limit=1 << 30)
        it = iter(reader.records)
        while True:
            try:
                rec = next(it)
            except StopIteration:
                break
            except Exception as exc:  # cut short inside a record: the end of what is whole
                stopped = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__
                break
            if isinstance(rec, Chunk):
                try:
                    inner = breakup_chunk(rec, validate_crc=True)
                except Exception as exc:
                    stopped = f"chunk {chunks}: {type(exc).__name__}: {exc}"
                    break
                chunks += 1
                batch = inner
            else:
                batch = [rec]
            for r in batch:
                if isinstance(r, Header):
                    start(r.profile, r.library)
                elif isinstance(r, Schema):
                    start()
                    if r.id not in schema_ids:
                        schema_ids[r.id] = w.register_schema(r.name, r.encoding, r.data)
                elif isinstance(r, Channel):
                    start()
                    if r.id not in channel_ids:
                        if r.schema_id and r.schema_id not in schema_ids:
                            pending_channels[r.id] = r
                        else:
                            channel(r)
                elif isinstance(r, Message):
                    start()
                    if r.channel_id not in channel_ids and r.channel_id in pending_channels:
                        channel(pending_channels.pop(r.channel_id))
                    if r.channel_id not in channel_ids:
                        continue  # a message of a channel never defined: nothing to decode it
                    w.add_message(channel_ids[r.channel_id], r.log_time, r.data,
                                  r.publish_time, r.sequence)
                    messages += 1
                    first_ns = r.log_time if first_ns is None else min(first_ns, r.log_time)
                    last_ns = max(last_ns, r.log_time)
                elif isinstance(r, Metadata):
                    start()
                    w.add_metadata(r.name, dict(r.metadata))
                elif isinstance(r, Footer):
                    complete = True
        start()
        w.finish()
    tmp.replace(dst)
    f0 = first_ns if first_ns is not None else 0
    return RecoverResult(messages, chunks, (last_ns - f0) / 1e9 if messages else 0.0, f0,
                         last_ns, complete, None if complete else stopped)
