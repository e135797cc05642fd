"""Many gimbals on one key space: the router.json5 + service-site.json5 that
`gimbal-rt zenoh-credentials` writes for a site of g1 and g2, on loopback.

A python zenoh session opened in router mode from the generated router.json5 joins two
"service" sessions g1 and g2, each opened from its generated service-site-<id>.json5 (client
mode, its own id and random password). An operator's put to gimbal/g2/goal reaches g2 only;
one viewer (a read-only user added to the generated dictionary by hand, as deploy/README.md
says) sees the state of both and can query the status of every gimbal with one
`gimbal/*/status` get; the router's access control keeps the viewer from commanding. The
judge is zenoh's router, not code of this project.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from gimbal_rt.cli import main

from helpers.net import free_port, set_json

SETTLE = 0.5  # s for declarations to reach the router and back


@pytest.fixture
def site(tmp_path: Path) -> Iterator[dict[str, Any]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    users = tmp_path / "users.txt"
    assert main(["zenoh-credentials", "--gimbal", "g1", "--gimbal", "g2", "--router", endpoint,
                 "--dictionary", str(users), "--out", str(tmp_path)]) == 0
    with users.open("a") as f:
        f.write("viewer:view-pw-2\n")
    passwords = dict(line.split(":", 1) for line in users.read_text().splitlines())
    opened: list[zenoh.Session] = []

    def site_client(user: str, fail_fast: bool = False, password: str | None = None
                    ) -> zenoh.Session:
        name = f"service-site-{user}.json5" if user in ("g1", "g2") else "operator-site.json5"
        cfg = zenoh.Config.from_file(str(tmp_path / name))
        if fail_fast:  # the shipped config retries for ever (the router may boot later)
            set_json(cfg, "connect/timeout_ms", 0)
            set_json(cfg, "connect/exit_on_failure", True)
        set_json(cfg, "transport/auth/usrpwd",
                 {"user": user, "password": password or passwords[user]})
        s = zenoh.open(cfg)
        opened.append(s)
        return s

    try:
        rcfg = zenoh.Config.from_file(str(tmp_path / "router.json5"))
        assert json.loads(rcfg.get_json("mode")) == "router"
        assert json.loads(rcfg.get_json("listen/endpoints")) == [endpoint]
        opened.append(zenoh.open(rcfg))

        gimbals: dict[str, dict[str, Any]] = {}
        for gid in ("g1", "g2"):
            s = site_client(gid)
            got: dict[str, Any] = {"goals": [], "session": s}

            def on_goal(sample: zenoh.Sample, got: dict[str, Any] = got) -> None:
                got["goals"].append(json.loads(sample.payload.to_string()))

            def on_query(query: zenoh.Query, gid: str = gid) -> None:
                # reply on the concrete key: replies to a wildcard get on query.key_expr would
                # all carry the same key and be consolidated into one
                query.reply(f"gimbal/{gid}/{str(query.key_expr).rsplit('/', 1)[-1]}",
                            json.dumps({"ok": True, "id": gid}))

            got["entities"] = [s.declare_subscriber(f"gimbal/{gid}/goal", on_goal),
                               s.declare_queryable(f"gimbal/{gid}/command", on_query),
                               s.declare_queryable(f"gimbal/{gid}/status", on_query)]
            got["state"] = s.declare_publisher(f"gimbal/{gid}/state")
            gimbals[gid] = got
        yield {"gimbals": gimbals, "client": site_client}
    finally:
        for s in reversed(opened):
            s.close()


def _ids(session: zenoh.Session, key: str, payload: str = "{}") -> list[str]:
    out = [json.loads(r.ok.payload.to_string())["id"]
           for r in session.get(key, payload=payload, timeout=1.0) if r.ok is not None]
    return sorted(out)


def test_goal_reaches_only_its_gimbal_and_one_client_sees_all(site: dict[str, Any]) -> None:
    g = site["gimbals"]
    operator = site["client"]("operator", fail_fast=True)
    viewer = site["client"]("viewer", fail_fast=True)
    states: list[dict[str, Any]] = []
    _sub = viewer.declare_subscriber("gimbal/*/state",
                                     lambda s: states.append(json.loads(s.payload.to_string())))
    time.sleep(SETTLE)

    operator.put("gimbal/g2/goal", json.dumps({"target": [1, 1, 0], "arrive": 5.0, "id": "a"}))
    # one query, every gimbal that answers (what `gimbal-rt status --all` does)
    assert _ids(viewer, "gimbal/*/status") == ["g1", "g2"]
    assert _ids(operator, "gimbal/g2/command", json.dumps({"command": "stop"})) == ["g2"]
    for gid in ("g1", "g2"):
        g[gid]["state"].put(json.dumps({"id": gid, "t": 1.0}))
    # the viewer may read but not command, through the router too
    viewer.put("gimbal/g1/goal", json.dumps({"target": [1, 0, 0], "arrive": 5.0, "id": "v"}))
    assert _ids(viewer, "gimbal/g1/command", json.dumps({"command": "stop"})) == []
    time.sleep(SETTLE)

    assert [x["id"] for x in g["g2"]["goals"]] == ["a"]
    assert g["g1"]["goals"] == []
    assert sorted(s["id"] for s in states) == ["g1", "g2"]


def test_router_refuses_unknown_users(site: dict[str, Any]) -> None:
    with pytest.raises(zenoh.ZError):
        site["client"]("mallory", fail_fast=True, password="guess")
