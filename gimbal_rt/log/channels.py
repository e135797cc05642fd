"""The MCAP log's channels: names, schemas and the encoding of each message (docs/design.md).

Owns what a message on each channel looks like, for the writer (encoding), the readers
(replay, report, export, recover) and outside tools (the schemas are embedded in every file):

- ``/gimbal/cycle`` (json, jsonschema generated from the record's ``FIELDS`` minus the truth
  columns): one message per cycle, every record field by name, ``cycle`` as an integer;
- ``/gimbal/truth`` (json; simulation only, where the truth columns are finite): ``q``, ``qd``;
- ``/gimbal/goal`` (json): goal and command events (kinds ``goal_*`` and ``command``);
- ``/gimbal/events`` (json): every other event (state changes, drive faults, ``log_dropped``...);
- ``/tf`` (foxglove.FrameTransforms, protobuf via foxglove-sdk's own schema and encoder):
  ``base -> link1 -> link2 -> link3``, decimated;
- ``/gimbal/target`` (foxglove.SceneUpdate): an arrow from the axes' intersection toward the
  current goal's target;
- ``/can/frames`` (json): every bus frame seen by the hardware's ``frame_tap``, one message
  per cycle holding that cycle's frames in order (a message per frame would be 7 or more per
  cycle, and per-message costs dominate writing and reading).

Times: a message's MCAP log time is ``time_base_ns + cycle * dt`` (the cycle's own time, so
lockstep and real-time runs stamp alike); wall-clock values are fields named ``*_us`` or
``wall*`` in the payloads. JSON floats are written with ``repr`` (Python's shortest round-trip
form), so decoding a payload gives back the very bits that were logged; a non-finite value
becomes ``null``. Must not do I/O or run on the cycle's thread (this is the writer's work).
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from gimbal_rt.cycle.record import FIELDS
from gimbal_rt.model.kinematics import R_WORLD_0, link_rotations

__all__ = ["FIELDS", "TRUTH", "CYCLE", "TRUTH_TOPIC", "GOAL", "EVENTS", "TF", "TARGET", "CAN",
           "METADATA_NAME", "GOAL_KINDS", "INT_FIELDS", "RowEncoder", "cycle_schema",
           "truth_schema", "event_schema", "frame_schema", "json_schema_bytes", "encode_event",
           "encode_frames", "frame_rotations", "quaternion", "tf_message", "target_message",
           "is_wall_clock", "field_slices"]

CYCLE = "/gimbal/cycle"
TRUTH_TOPIC = "/gimbal/truth"
GOAL = "/gimbal/goal"
EVENTS = "/gimbal/events"
TF = "/tf"
TARGET = "/gimbal/target"
CAN = "/can/frames"
METADATA_NAME = "gimbal_rt"

#: Record fields that are the simulated truth (NaN where the hardware is real).
TRUTH = ("q", "qd")
#: Record fields written as JSON integers.
INT_FIELDS = ("cycle", "state")
#: Event kinds that go to /gimbal/goal (the rest go to /gimbal/events).
GOAL_KINDS = ("goal_accepted", "goal_refused", "goal_replaced", "goal_reached", "command")
#: The frames of /tf, parent first.
TF_FRAMES = ("base", "link1", "link2", "link3")


def is_wall_clock(name: str) -> bool:
    """A wall-clock field (differs between runs of the same inputs): ``*_us`` or ``wall*``."""
    return name.endswith("_us") or name.startswith("wall")


def field_slices(fields: tuple[tuple[str, int], ...] = FIELDS) -> dict[str, tuple[int, int]]:
    """Column range [start, stop) of each field of a record row, found by name."""
    out: dict[str, tuple[int, int]] = {}
    c = 0
    for name, n in fields:
        out[name] = (c, c + n)
        c += n
    return out


# ---------------------------------------------------------------------------- schemas


def _prop(name: str, n: int) -> dict[str, Any]:
    kind = "integer" if name in INT_FIELDS else "number"
    if n == 1:
        return {"type": [kind, "null"]}
    return {"type": "array", "items": {"type": [kind, "null"]}, "minItems": n, "maxItems": n}


def cycle_schema(fields: tuple[tuple[str, int], ...] = FIELDS) -> dict[str, Any]:
    """JSON schema of /gimbal/cycle: every record field except the truth columns."""
    keep = [(n, k) for n, k in fields if n not in TRUTH]
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "gimbal_rt.Cycle", "type": "object",
            "description": "One 1 kHz control cycle. Wall-clock fields end in _us or start "
                           "with wall; every other field is a function of the cycle count "
                           "and the inputs.",
            "properties": {n: _prop(n, k) for n, k in keep},
            "required": [n for n, _ in keep]}


def truth_schema(fields: tuple[tuple[str, int], ...] = FIELDS) -> dict[str, Any]:
    keep = [(n, k) for n, k in fields if n in TRUTH or n in ("cycle", "t")]
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "gimbal_rt.Truth", "type": "object",
            "description": "The simulated true joint state at the cycle's SYNC.",
            "properties": {n: _prop(n, k) for n, k in keep},
            "required": [n for n, _ in keep]}


def event_schema(title: str) -> dict[str, Any]:
    return {"$schema": "https://json-schema.org/draft/2020-12/schema", "title": title,
            "type": "object",
            "properties": {"cycle": {"type": "integer"}, "t": {"type": "number"},
                           "kind": {"type": "string"}, "data": {"type": "object"}},
            "required": ["cycle", "t", "kind", "data"]}


def frame_schema() -> dict[str, Any]:
    frame = {"type": "object",
             "properties": {"wall_t": {"type": "number",
                                       "description": "CLOCK_MONOTONIC time, s"},
                            "id": {"type": "integer"}, "dlc": {"type": "integer"},
                            "data": {"type": "string", "description": "payload, hex"},
                            "rx": {"type": "boolean", "description": "received (else sent)"}},
             "required": ["wall_t", "id", "dlc", "data", "rx"]}
    return {"$schema": "https://json-schema.org/draft/2020-12/schema",
            "title": "gimbal_rt.CanFrames", "type": "object",
            "description": "The CAN frames the master sent and received in one cycle, in order.",
            "properties": {"cycle": {"type": "integer"},
                           "frames": {"type": "array", "items": frame}},
            "required": ["cycle", "frames"]}


def json_schema_bytes(schema: Mapping[str, Any]) -> bytes:
    return json.dumps(schema, separators=(",", ":")).encode()


# ---------------------------------------------------------------------------- rows


class RowEncoder:
    """Record rows (float tuples in ``FIELDS`` order) to the JSON payloads of /gimbal/cycle and
    /gimbal/truth, through one %-format template per channel (about 5 us a row)."""

    def __init__(self, fields: tuple[tuple[str, int], ...] = FIELDS) -> None:
        self.fields = fields
        sl = field_slices(fields)
        self.ncol = sum(n for _, n in fields)
        self.cycle_col = sl["cycle"][0]
        self.t_col = sl["t"][0]
        self.truth_cols = [c for name in TRUTH if name in sl for c in range(*sl[name])]
        self._cycle_fmt, self._cycle_idx = self._template(
            [(n, k) for n, k in fields if n not in TRUTH], sl)
        self._truth_fmt, self._truth_idx = self._template(
            [(n, k) for n, k in fields if n in TRUTH or n in ("cycle", "t")], sl)
        self._cycle_names = [(n, k, sl[n][0]) for n, k in fields if n not in TRUTH]
        self._truth_names = [(n, k, sl[n][0]) for n, k in fields
                             if n in TRUTH or n in ("cycle", "t")]

    @staticmethod
    def _template(keep: list[tuple[str, int]],
                  sl: dict[str, tuple[int, int]]) -> tuple[str, list[int]]:
        parts: list[str] = []
        idx: list[int] = []
        for name, n in keep:
            spec = "%d" if name in INT_FIELDS else "%r"
            a = sl[name][0]
            if n == 1:
                parts.append(f'"{name}":{spec}')
            else:
                parts.append(f'"{name}":[' + ",".join([spec] * n) + "]")
            idx.extend(range(a, a + n))
        return "{" + ",".join(parts) + "}", idx

    def has_truth(self, row: tuple[float, ...]) -> bool:
        return all(math.isfinite(row[c]) for c in self.truth_cols) and bool(self.truth_cols)

    def cycle(self, row: tuple[float, ...]) -> bytes:
        return self._encode(row, self._cycle_fmt, self._cycle_idx, self._cycle_names)

    def truth(self, row: tuple[float, ...]) -> bytes:
        return self._encode(row, self._truth_fmt, self._truth_idx, self._truth_names)

    @staticmethod
    def _encode(row: tuple[float, ...], fmt: str, idx: list[int],
                names: list[tuple[str, int, int]]) -> bytes:
        vals = tuple(row[i] for i in idx)
        if all(math.isfinite(v) for v in vals):
            return (fmt % vals).encode()
        # Rare path: JSON has no NaN / inf, they become null.
        obj: dict[str, Any] = {}
        for name, n, a in names:
            cells = [_finite_or_none(row[a + j], name in INT_FIELDS) for j in range(n)]
            obj[name] = cells[0] if n == 1 else cells
        return json.dumps(obj, separators=(",", ":")).encode()


def _finite_or_none(v: float, integer: bool) -> float | int | None:
    if not math.isfinite(v):
        return None
    return int(v) if integer else float(v)


def _jsonable(v: Any) -> Any:
    if isinstance(v, float):
        return v if math.isfinite(v) else None
    if isinstance(v, Mapping):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [_jsonable(x) for x in v]
    if isinstance(v, np.generic):
        return _jsonable(v.item())
    if isinstance(v, np.ndarray):
        return _jsonable(v.tolist())
    if v is None or isinstance(v, bool | int | str):
        return v
    return str(v)


def encode_event(k: int, t: float, kind: str, data: Mapping[str, Any]) -> bytes:
    return json.dumps({"cycle": int(k), "t": float(t), "kind": kind, "data": _jsonable(data)},
                      separators=(",", ":")).encode()


def encode_frames(k: int, frames: list[tuple[float, int, bytes, bool]]) -> bytes:
    """One /can/frames message: the frames (wall_t, id, data, rx) of cycle ``k``."""
    items = ",".join(
        f'{{"wall_t":{t!r},"id":{i},"dlc":{len(d)},"data":"{d.hex()}",'
        f'"rx":{"true" if rx else "false"}}}' for t, i, d, rx in frames)
    return f'{{"cycle":{k},"frames":[{items}]}}'.encode()


# ---------------------------------------------------------------------------- 3D


def quaternion(r: NDArray[np.float64]) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix (Shepperd's method: the largest of
    the four squared components is taken first, for accuracy)."""
    m = np.asarray(r, dtype=float)
    tr = m[0, 0] + m[1, 1] + m[2, 2]
    cand = (tr, m[0, 0], m[1, 1], m[2, 2])
    i = int(np.argmax(cand))
    if i == 0:
        s = 2.0 * math.sqrt(max(0.0, 1.0 + tr))
        w, x = 0.25 * s, (m[2, 1] - m[1, 2]) / s
        y, z = (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s
    elif i == 1:
        s = 2.0 * math.sqrt(max(0.0, 1.0 + m[0, 0] - m[1, 1] - m[2, 2]))
        w, x = (m[2, 1] - m[1, 2]) / s, 0.25 * s
        y, z = (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s
    elif i == 2:
        s = 2.0 * math.sqrt(max(0.0, 1.0 + m[1, 1] - m[0, 0] - m[2, 2]))
        w, x = (m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s
        y, z = 0.25 * s, (m[1, 2] + m[2, 1]) / s
    else:
        s = 2.0 * math.sqrt(max(0.0, 1.0 + m[2, 2] - m[0, 0] - m[1, 1]))
        w, x = (m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s
        y, z = (m[1, 2] + m[2, 1]) / s, 0.25 * s
    n = math.sqrt(w * w + x * x + y * y + z * z)
    if w < 0.0:  # one of the two signs, for stable output
        n = -n
    return x / n, y / n, z / n, w / n


def frame_rotations(q: Any) -> tuple[NDArray[np.float64], ...]:
    """Parent-relative rotations of link1, link2, link3 for /tf: base (the world frame of
    thesis Table 4.1, z up) -> link1 = R_W0 R_01, link1 -> link2 = R_12, link2 -> link3 = R_23
    (DH frames of Table 2.1, Eq 2.2), so base -> link3 is R_W0 T_0^3 (Eq 2.3)."""
    r01, r02, r03 = link_rotations(q)
    return R_WORLD_0 @ r01, r01.T @ r02, r02.T @ r03


def tf_message(q: Any, log_ns: int) -> bytes:
    """foxglove.FrameTransforms of the three links at joint angles ``q``, protobuf."""
    from foxglove.messages import (
        FrameTransform,
        FrameTransforms,
        Quaternion,
        Timestamp,
        Vector3,
    )

    ts = Timestamp(log_ns // 1_000_000_000, log_ns % 1_000_000_000)
    out = []
    for parent, child, r in zip(TF_FRAMES[:-1], TF_FRAMES[1:], frame_rotations(q),
                                strict=True):
        x, y, z, w = quaternion(r)
        out.append(FrameTransform(timestamp=ts, parent_frame_id=parent, child_frame_id=child,
                                  translation=Vector3(x=0.0, y=0.0, z=0.0),
                                  rotation=Quaternion(x=x, y=y, z=z, w=w)))
    return bytes(FrameTransforms(transforms=out).encode())


def target_message(target: Any, log_ns: int) -> bytes:
    """foxglove.SceneUpdate: an arrow in ``base`` from the origin toward ``target`` (m)."""
    from foxglove.messages import (
        ArrowPrimitive,
        Color,
        Pose,
        Quaternion,
        SceneEntity,
        SceneUpdate,
        Timestamp,
        Vector3,
    )

    v = np.asarray(target, dtype=float)
    dist = float(np.linalg.norm(v))
    d = v / dist if dist > 0 else np.array([1.0, 0.0, 0.0])
    # Rotation taking +x (the arrow's direction) to d: about x cross d.
    axis = np.cross([1.0, 0.0, 0.0], d)
    s, c = float(np.linalg.norm(axis)), float(d[0])
    if s < 1e-12:
        qx, qy, qz, qw = (0.0, 0.0, 0.0, 1.0) if c > 0 else (0.0, 0.0, 1.0, 0.0)
    else:
        half = 0.5 * math.atan2(s, c)
        a = axis / s * math.sin(half)
        qx, qy, qz, qw = float(a[0]), float(a[1]), float(a[2]), math.cos(half)
    ts = Timestamp(log_ns // 1_000_000_000, log_ns % 1_000_000_000)
    arrow = ArrowPrimitive(pose=Pose(position=Vector3(x=0.0, y=0.0, z=0.0),
                                     orientation=Quaternion(x=qx, y=qy, z=qz, w=qw)),
                           shaft_length=max(0.2, min(dist, 2.0)), shaft_diameter=0.01,
                           head_length=0.05, head_diameter=0.03,
                           color=Color(r=1.0, g=0.4, b=0.1, a=1.0))
    ent = SceneEntity(timestamp=ts, frame_id="base", id="target", frame_locked=True,
                      arrows=[arrow])
    return bytes(SceneUpdate(entities=[ent]).encode())
