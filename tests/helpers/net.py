"""Loopback networking for tests: a free TCP port, a zenoh client session (explicit endpoint,
scouting off), a query with its JSON answer."""

from __future__ import annotations

import json
import socket
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import zenoh


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def set_json(cfg: zenoh.Config, key: str, value: Any) -> None:
    cfg.insert_json5(key, json.dumps(value))


def zenoh_client(port: int) -> Any:
    import zenoh  # here, not at the top: the drivers run in a child that imports it late

    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("connect/endpoints", json.dumps([f"tcp/127.0.0.1:{port}"]))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    return zenoh.open(cfg)


def query(session: Any, key: str, payload: Any = None, timeout: float = 5.0) -> Any:
    """The first reply to a get on ``key``, as JSON (a dict with ``zenoh_error`` for an error
    reply); None without a reply. A payload that is not str/bytes is sent as JSON."""
    body = None if payload is None else (payload if isinstance(payload, str | bytes)
                                         else json.dumps(payload))
    for reply in session.get(key, payload=body, timeout=timeout):
        if reply.ok is not None:
            return json.loads(reply.ok.payload.to_bytes())
        return {"zenoh_error": reply.err.payload.to_bytes().decode(errors="replace")}
    return None
