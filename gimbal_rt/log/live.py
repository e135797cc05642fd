"""``gimbal-rt run --foxglove [PORT]``: live data on a loopback Foxglove WebSocket (foxglove-sdk).

Owns :class:`FoxgloveSink`, a cycle Sink: ``on_cycle`` keeps a reference to every
``decimate``-th row (one attribute store), ``on_event`` appends to a deque; a publisher thread
wakes at the decimated rate and sends the newest row on the log's channels (``/gimbal/cycle``,
``/gimbal/truth`` where known, ``/tf``, ``/gimbal/target``, ``/gimbal/goal``,
``/gimbal/events``: the encodings of gimbal_rt.log.channels) through foxglove-sdk's WebSocket
server, bound to 127.0.0.1 only. Its work per wake-up is one row (tens of microseconds of GIL),
so it cannot hold the cycle off for long. Must not block or encode on the cycle's thread.
"""

from __future__ import annotations

import collections
import threading
from typing import Any

from gimbal_rt.log import channels as ch

__all__ = ["FoxgloveSink", "DEFAULT_PORT"]

DEFAULT_PORT = 8765


class FoxgloveSink:
    """Serve the cycle live on ``ws://127.0.0.1:PORT`` (0: any free port; see ``port``)."""

    def __init__(self, port: int = DEFAULT_PORT, decimate: int = 20, dt: float = 1e-3,
                 fields: tuple[tuple[str, int], ...] = ch.FIELDS, name: str = "gimbal_rt",
                 time_base_ns: int = 0) -> None:
        import foxglove
        from foxglove import Channel, Context
        from foxglove.messages import FrameTransforms, SceneUpdate

        if not 0 <= port <= 65535:
            raise ValueError(f"--foxglove {port}: expected a port 0..65535")
        if decimate < 1:
            raise ValueError(f"foxglove decimate: expected >= 1, got {decimate}")
        self.decimate = decimate
        self.dt = dt
        self._dt_ns = round(dt * 1e9)
        self._base = time_base_ns
        self._kcol = ch.field_slices(fields)["cycle"][0]
        self.enc = ch.RowEncoder(fields)
        sl = ch.field_slices(fields)
        self._qh = sl["q_hat"][0]
        self._ctx = Context()
        js = ch.json_schema_bytes
        self._ch = {
            ch.CYCLE: Channel(ch.CYCLE, schema=foxglove.Schema(
                name="gimbal_rt.Cycle", encoding="jsonschema",
                data=js(ch.cycle_schema(fields))), message_encoding="json", context=self._ctx),
            ch.TRUTH_TOPIC: Channel(ch.TRUTH_TOPIC, schema=foxglove.Schema(
                name="gimbal_rt.Truth", encoding="jsonschema",
                data=js(ch.truth_schema(fields))), message_encoding="json", context=self._ctx),
            ch.GOAL: Channel(ch.GOAL, schema=foxglove.Schema(
                name="gimbal_rt.Goal", encoding="jsonschema",
                data=js(ch.event_schema("gimbal_rt.Goal"))), message_encoding="json",
                context=self._ctx),
            ch.EVENTS: Channel(ch.EVENTS, schema=foxglove.Schema(
                name="gimbal_rt.Event", encoding="jsonschema",
                data=js(ch.event_schema("gimbal_rt.Event"))), message_encoding="json",
                context=self._ctx),
            ch.TF: Channel(ch.TF, schema=FrameTransforms.get_schema(),
                           message_encoding="protobuf", context=self._ctx),
            ch.TARGET: Channel(ch.TARGET, schema=SceneUpdate.get_schema(),
                               message_encoding="protobuf", context=self._ctx),
        }
        self.server = foxglove.start_server(name=name, host="127.0.0.1", port=port,
                                            context=self._ctx)
        self._latest: tuple[float, ...] | None = None
        self._sent: tuple[float, ...] | None = None
        self._events: collections.deque[Any] = collections.deque(maxlen=1024)
        self._stop = threading.Event()
        self.published = 0
        self._thread = threading.Thread(target=self._publish_loop, name="gimbal-rt-foxglove",
                                        daemon=True)
        self._thread.start()

    @property
    def port(self) -> int:
        return int(self.server.port)

    # ------------------------------------------------------------------ the cycle's side
    def on_cycle(self, row: tuple[float, ...]) -> None:
        if int(row[self._kcol]) % self.decimate == 0:
            self._latest = row

    def on_event(self, event: Any) -> None:
        self._events.append(event)

    # ------------------------------------------------------------------ publisher
    def _publish_loop(self) -> None:
        period = self.decimate * self.dt
        while not self._stop.wait(period):
            self._publish()
        self._publish()

    def _publish(self) -> None:
        while self._events:
            ev = self._events.popleft()
            k = int(ev.k)
            topic = ch.GOAL if ev.kind in ch.GOAL_KINDS else ch.EVENTS
            ns = self._base + k * self._dt_ns
            self._ch[topic].log(ch.encode_event(k, ev.t, ev.kind, ev.data), log_time=ns)
            if ev.kind == "goal_accepted" and "target" in ev.data:
                self._ch[ch.TARGET].log(ch.target_message(ev.data["target"], ns), log_time=ns)
        row = self._latest
        if row is None or row is self._sent:
            return
        self._sent = row
        k = int(row[self._kcol])
        ns = self._base + k * self._dt_ns
        self._ch[ch.CYCLE].log(self.enc.cycle(row), log_time=ns)
        truth = self.enc.has_truth(row)
        if truth:
            self._ch[ch.TRUTH_TOPIC].log(self.enc.truth(row), log_time=ns)
        src = self.enc.truth_cols[0] if truth else self._qh
        self._ch[ch.TF].log(ch.tf_message(row[src:src + 3], ns), log_time=ns)
        self.published += 1

    def close(self) -> None:
        if self._stop.is_set():
            return
        self._stop.set()
        self._thread.join(timeout=5.0)
        for c in self._ch.values():
            c.close()
        self.server.stop()
