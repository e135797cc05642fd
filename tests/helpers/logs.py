"""Short scenarios for the logging tests, and MCAP logs copied with a message changed or added
(mcap's own reader and writer, plain json)."""

from __future__ import annotations

import json
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path

from mcap.reader import make_reader
from mcap.writer import Writer


def short_scenario(name: str, duration: float, mode: str, *, seed: int | None = None,
                   q0: Sequence[float] = (0.0, 0.0, 0.0),
                   goal: tuple[Sequence[float], float] | None = None,
                   setpoint: tuple[float, Sequence[float]] | None = None,
                   fault: Mapping[str, object] | None = None) -> str:
    """Scenario TOML: name, duration, seed, start pose and controller mode, then one goal at
    t = 0 (target, arrive), one setpoint (at, q) and one sensor fault (its keys in order)."""
    lines = ["", f'name = "{name}"', f"duration = {duration}"]
    if seed is not None:
        lines.append(f"seed = {seed}")
    lines += ["[initial]", f"q = {list(q0)}", "[controller]", f'mode = "{mode}"']
    if goal is not None:
        lines += ["[[goal]]", "at = 0.0", f"target = {list(goal[0])}", f"arrive = {goal[1]}"]
    if setpoint is not None:
        lines += ["[[setpoint]]", f"at = {setpoint[0]}", f"q = {list(setpoint[1])}"]
    if fault is not None:
        lines.append("[[fault]]")
        lines += [f"{k} = {json.dumps(v)}" for k, v in fault.items()]
    return "\n".join(lines) + "\n"


def copy_log(src: Path, dst: Path, edit: Callable[[str, bytes], bytes] | None = None,
             extra: Sequence[tuple[str, int, bytes]] = (),
             metadata: Callable[[dict[str, str]], dict[str, str]] | None = None) -> None:
    """dst = src message for message (schemas, channels and metadata kept), each message's data
    through ``edit(topic, data)``, each metadata record through ``metadata(record)``, then the
    ``extra`` messages (topic, log time in ns, data; published at their log time) appended."""
    with open(src, "rb") as f, open(dst, "wb") as g:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary is not None
        w = Writer(g)
        w.start()
        sids = {sid: w.register_schema(s.name, s.encoding, s.data)
                for sid, s in summary.schemas.items()}
        cids = {cid: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id])
                for cid, c in summary.channels.items()}
        for md in reader.iter_metadata():
            w.add_metadata(md.name, md.metadata if metadata is None
                           else metadata(dict(md.metadata)))
        for _s, c, m in reader.iter_messages():
            data = m.data if edit is None else edit(c.topic, m.data)
            w.add_message(cids[c.id], m.log_time, data, m.publish_time)
        by_topic = {c.topic: cids[cid] for cid, c in summary.channels.items()}
        for topic, t, data in extra:
            w.add_message(by_topic[topic], t, data, t)
        w.finish()


def copy_log_with_change(src: Path, dst: Path, k: int, field: str = "q_meas",
                         index: int = 1) -> None:
    """dst = src with ``field``[index] of cycle k on /gimbal/cycle moved by 1e-9 rad."""
    def edit(topic: str, data: bytes) -> bytes:
        if topic == "/gimbal/cycle":
            obj = json.loads(data)
            if obj["cycle"] == k:
                obj[field][index] += 1e-9
                return json.dumps(obj).encode()
        return data

    copy_log(src, dst, edit)
