"""A site's zenoh files as `gimbal-rt zenoh-credentials` writes them, enforced by a real router.

The router is a python zenoh session in router mode opened from the generated router.json5 (no
zenohd here); the two gateways g1 and g2 are the service's own zenoh side (ZenohIO, opened
through zenoh_config from the generated service-site-<id>.json5 with a [zenoh] table that sets
nothing: the file's client mode and router endpoint are what the sessions use) on real
GoalInboxes; a small thread per gateway stands in for the cycle (pulls the goal ring like the
cycle, answers tickets, says what it took as an event). The operator and the attacker are
plain zenoh sessions: the operator with operator-site.json5, the attacker with g2's generated
credentials. The judge is zenoh's access control, not code of this project.

Also: the shipped templates (placeholder password) are refused in one line, exit 2, by the
service and by the command-line clients; and, end to end in a private network namespace
(``unshare -rn``, as tests/test_deploy_many.py: this file is then also the driver, ``python
tests/test_zenoh_site.py OUT.json``), a real ``gimbal-rt run`` g1 on a drive emulator whose
gimbal-rt.toml names only the generated site file: its ``ready`` line names the router
endpoint the file gave, the operator's ``gimbal-rt goal --zenoh-config operator-site.json5``
(no --connect: the file's endpoint) is accepted, and g2's credentials can neither put a goal
g1 takes nor forge g1's events.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
import zenoh

from gimbal_rt.cli import main
from gimbal_rt.cycle.inbox import GoalInbox
from gimbal_rt.service.config import ZenohSection, session_endpoints
from gimbal_rt.service.zenoh_io import (
    EventSink,
    StateSink,
    ZenohIO,
    open_session,
    zenoh_config,
)

from helpers.net import free_port, set_json
from helpers.netns import driver_result, needs_msgpack, needs_unshare
from helpers.procs import Proc

ROOT = Path(__file__).resolve().parents[1]
ZENOH_DIR = ROOT / "deploy" / "zenoh"
SETTLE = 0.5  # s for declarations to reach the router and back
PLACEHOLDER_MSG = ("transport/auth/usrpwd/password is the shipped placeholder; run gimbal-rt "
                   "zenoh-credentials (deploy/README.md)")


class Gateway:
    """One gimbal's zenoh side on its generated site file; a thread stands in for the cycle."""

    def __init__(self, gid: str, site_file: Path) -> None:
        self.id = gid
        self.inbox = GoalInbox()
        self.events = EventSink()
        self.taken: list[dict[str, Any]] = []
        cfg = zenoh_config(ZenohSection(config_file=str(site_file)))
        self.mode, self.listen, self.connect = session_endpoints(cfg.get_json)
        self.io = ZenohIO(open_session(cfg, gid), gid, self.inbox,
                          lambda: {"state": "holding", "taken": len(self.taken)},
                          StateSink(every=1), self.events, state_hz=50.0)
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._cycle, daemon=True)
        self._t.start()

    def _cycle(self) -> None:
        while not self._stop.wait(0.002):
            self.inbox.pull()
            item = self.inbox.take()
            if item is None:
                continue
            req, ticket = item
            if isinstance(req, Exception):
                continue
            self.taken.append(dict(req))
            self.events.local("goal_accepted" if "target" in req else "command",
                              {"id": req.get("id"), "gimbal": self.id})
            if ticket is not None:
                ticket.set({"ok": True, "id": req.get("id")})

    def close(self) -> None:
        self._stop.set()
        self._t.join(2.0)
        self.io.close()


@pytest.fixture
def site(tmp_path: Path) -> Iterator[dict[str, Any]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    code = main(["zenoh-credentials", "--gimbal", "g1", "--gimbal", "g2", "--router", endpoint,
                 "--dictionary", str(tmp_path / "users.txt"), "--out", str(tmp_path)])
    assert code == 0
    opened: list[zenoh.Session] = []
    gateways: list[Gateway] = []
    try:
        opened.append(zenoh.open(zenoh.Config.from_file(str(tmp_path / "router.json5"))))
        for gid in ("g1", "g2"):
            gateways.append(Gateway(gid, tmp_path / f"service-site-{gid}.json5"))

        def client(name: str) -> zenoh.Session:
            cfg = zenoh.Config.from_file(str(tmp_path / name))
            set_json(cfg, "connect/timeout_ms", 0)  # fail now, not retry for ever
            set_json(cfg, "connect/exit_on_failure", True)
            s = zenoh.open(cfg)
            opened.append(s)
            return s

        yield {"dir": tmp_path, "endpoint": endpoint, "client": client,
               "gw": {g.id: g for g in gateways}}
    finally:
        for g in gateways:
            g.close()
        for s in reversed(opened):
            s.close()


def _replies(session: zenoh.Session, key: str, payload: str | None = None) -> list[Any]:
    return [json.loads(r.ok.payload.to_bytes()) for r in
            session.get(key, payload=payload, timeout=1.0) if r.ok is not None]


def test_credentials_files(site: dict[str, Any]) -> None:
    d: Path = site["dir"]
    users = dict(line.split(":", 1) for line in (d / "users.txt").read_text().splitlines())
    assert sorted(users) == ["g1", "g2", "operator"]
    assert len(set(users.values())) == 3 and all(len(p) >= 32 for p in users.values())
    for f in d.iterdir():
        assert f.stat().st_mode & 0o077 == 0, f  # passwords: owner only
        assert "@GIMBAL_RT" not in f.read_text(), f
    g1 = json.loads(zenoh.Config.from_file(str(d / "service-site-g1.json5"))
                    .get_json("transport/auth/usrpwd"))
    assert g1["user"] == "g1" and g1["password"] == users["g1"]
    # the gateway's session uses the file's mode and endpoint: the [zenoh] table set nothing
    gw = site["gw"]["g1"]
    assert (gw.mode, gw.listen, gw.connect) == ("client", (), (site["endpoint"],))
    # a second run keeps what is there
    code = main(["zenoh-credentials", "--gimbal", "g1", "--router", site["endpoint"],
                 "--out", str(d)])
    assert code == 2 and users == dict(
        line.split(":", 1) for line in (d / "users.txt").read_text().splitlines())


def test_each_gateway_only_its_own_keys_operator_commands(site: dict[str, Any]) -> None:
    g1, g2 = site["gw"]["g1"], site["gw"]["g2"]
    operator = site["client"]("operator-site.json5")
    # the attacker: g2's own generated credentials, in two more sessions of that identity (one
    # puts and queries, one listens and answers: a session answers its own queries locally)
    cfg = zenoh.Config.from_file(str(site["dir"] / "service-site-g2.json5"))
    set_json(cfg, "connect/timeout_ms", 0)
    set_json(cfg, "connect/exit_on_failure", True)
    mallory, spy = zenoh.open(cfg), zenoh.open(cfg)
    events: list[tuple[str, dict[str, Any]]] = []
    goals_seen_by_g2: list[Any] = []
    try:
        _sub = operator.declare_subscriber(
            "gimbal/*/events",
            lambda s: events.append((str(s.key_expr), json.loads(s.payload.to_bytes()))))
        # g2 tries to listen to g1's goals and to answer g1's commands
        _spy = spy.declare_subscriber("gimbal/g1/goal", lambda s: goals_seen_by_g2.append(
            s.payload.to_string()))
        _fake = spy.declare_queryable("gimbal/g1/command", lambda q: q.reply(
            "gimbal/g1/command", json.dumps({"ok": True, "id": "forged"})))
        time.sleep(SETTLE)

        mallory.put("gimbal/g1/goal", json.dumps({"target": [1, 1, 0], "arrive": 5.0,
                                                  "id": "from-g2"}))
        mallory.put("gimbal/g1/events", json.dumps({"k": None, "t": None, "kind": "quick_stop",
                                                    "id": "forged"}))
        assert _replies(mallory, "gimbal/g1/command",
                        json.dumps({"target": [1, 0, 0], "arrive": 5.0, "id": "g2-cmd"})) == []
        # the operator: a goal and a command to g1, a goal to g2
        operator.put("gimbal/g1/goal", json.dumps({"target": [1, 1, 0], "arrive": 5.0,
                                                   "id": "op-goal"}))
        answered = _replies(operator, "gimbal/g1/command", json.dumps({"command": "stop"}))
        operator.put("gimbal/g2/goal", json.dumps({"target": [1, 0, 1], "arrive": 5.0,
                                                   "id": "op-g2"}))
        # everyone may read: g2's identity sees g1's status, `status --all` sees both
        assert [r["gimbal"] for r in _replies(mallory, "gimbal/g1/status")] == ["g1"]
        assert sorted(r["gimbal"] for r in _replies(operator, "gimbal/*/status")) == ["g1", "g2"]
        time.sleep(SETTLE)
    finally:
        mallory.close()
        spy.close()

    # only g1 answered the operator's command (not g2's forged queryable)
    assert answered == [{"ok": True, "id": None}], answered
    # g1 took the operator's goal and command (the inbox serves commands first), nothing else
    assert sorted(map(json.dumps, g1.taken)) == sorted(map(json.dumps, [
        {"target": [1, 1, 0], "arrive": 5.0, "id": "op-goal"}, {"command": "stop"}])), g1.taken
    assert [t.get("id") for t in g2.taken] == ["op-g2"], g2.taken
    assert goals_seen_by_g2 == []
    # the operator got g1's and g2's own events, never the forged one
    kinds = sorted((k, e["kind"], e.get("id")) for k, e in events)
    assert kinds == [("gimbal/g1/events", "command", None),
                     ("gimbal/g1/events", "goal_accepted", "op-goal"),
                     ("gimbal/g2/events", "goal_accepted", "op-g2")], kinds


def test_unknown_user_and_wrong_password_are_refused(site: dict[str, Any]) -> None:
    for user, password in (("mallory", "guess"), ("g1", "wrong")):
        cfg = zenoh.Config.from_file(str(site["dir"] / "operator-site.json5"))
        set_json(cfg, "transport/auth/usrpwd", {"user": user, "password": password})
        set_json(cfg, "connect/timeout_ms", 0)
        set_json(cfg, "connect/exit_on_failure", True)
        with pytest.raises(zenoh.ZError):
            zenoh.open(cfg).close()
    assert site["gw"]["g1"].taken == []


# ---- the shipped placeholder is refused ----------------------------------------------------

def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gimbal_rt.cli", *args], capture_output=True,
                          text=True, cwd=ROOT, timeout=60)


@pytest.mark.parametrize("name", ["service-site.json5", "router.json5", "operator-site.json5"])
def test_shipped_files_hold_the_placeholder(name: str) -> None:
    with pytest.raises(ValueError, match="is the shipped placeholder"):
        zenoh_config(ZenohSection(config_file=str(ZENOH_DIR / name)))


def test_the_password_earlier_releases_shipped_is_refused_too(tmp_path: Path) -> None:
    old = tmp_path / "service-site.json5"
    old.write_text('{ mode: "client", connect: { endpoints: ["tcp/127.0.0.1:9"] }, transport: '
                   '{ auth: { usrpwd: { user: "g1", password: "change-me" } } } }')
    with pytest.raises(ValueError, match="is the shipped placeholder"):
        zenoh_config(ZenohSection(config_file=str(old)))


def test_service_refuses_the_shipped_site_file_in_one_line(tmp_path: Path) -> None:
    toml = tmp_path / "g1.toml"
    site_file = ZENOH_DIR / "service-site.json5"
    toml.write_text(f'[zenoh]\nconfig_file = "{site_file}"\n[log]\nenabled = false\n'
                    '[bus]\ninterface = "udp_multicast"\n')
    r = _cli("run", "--config", str(toml))
    assert r.returncode == 2 and r.stdout == "", (r.stdout, r.stderr)
    assert r.stderr.strip() == f"gimbal-rt run: error: {site_file}: {PLACEHOLDER_MSG}", r.stderr


def test_clients_refuse_the_shipped_site_file_in_one_line() -> None:
    site_file = ZENOH_DIR / "operator-site.json5"
    r = _cli("status", "--zenoh-config", str(site_file), "--timeout", "0.1")
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip() == (f"gimbal-rt status: error: --zenoh-config {site_file}: "
                                f"{PLACEHOLDER_MSG}"), r.stderr


def test_service_warns_when_its_config_file_leaves_it_loopback_only(tmp_path: Path) -> None:
    """A config file was given, yet the session only listens on loopback and connects to
    nothing: one warning line on stderr (then the bus, absent here, stops the start)."""
    port = free_port()
    (tmp_path / "z.json5").write_text(f'{{ listen: {{ endpoints: ["tcp/127.0.0.1:{port}"] }} }}')
    toml = tmp_path / "g1.toml"
    toml.write_text('[zenoh]\nconfig_file = "z.json5"\n[log]\nenabled = false\n'
                    '[bus]\ninterface = "socketcan"\nchannel = "gimbalrt-none0"\n')
    r = _cli("run", "--config", str(toml))
    assert r.returncode == 2, r.stderr
    warned = [x for x in r.stderr.splitlines() if "only listens on loopback" in x]
    assert warned == [f"gimbal-rt run: warning: zenoh: {tmp_path / 'z.json5'} given, but the "
                      f"session only listens on loopback (listen tcp/127.0.0.1:{port}) and "
                      "connects to nothing"], r.stderr


def test_credentials_refuse_bad_input_in_one_line(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "x"
    for extra, words in ((["--gimbal", "g/1"], "--gimbal 'g/1': expected letters"),
                         (["--gimbal", "g1", "--gimbal", "g1"], "ids must be distinct"),
                         (["--gimbal", "operator"], "not 'operator'"),
                         (["--gimbal", "g1", "--router", "127.0.0.1:7447"],
                          "expected an endpoint")):
        argv = ["zenoh-credentials", "--router", "tcp/127.0.0.1:7447", *extra, "--out", str(out)]
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err and words in err, err
    assert not out.exists()  # nothing written


# ---- end to end: a real service behind the router (in a private network namespace) ---------

ROUTER = "tcp/127.0.0.1:7500"  # inside the namespace: its own loopback
GROUP = "239.74.163.6"


def _fail_fast(path: Path) -> zenoh.Config:
    cfg = zenoh.Config.from_file(str(path))
    set_json(cfg, "connect/timeout_ms", 0)
    set_json(cfg, "connect/exit_on_failure", True)
    return cfg


def driver(out: Path) -> None:
    work = out.parent
    log = work / "processes.log"
    res: dict[str, Any] = {}
    procs: list[Proc] = []
    sessions: list[zenoh.Session] = []
    try:
        res["credentials"] = main(["zenoh-credentials", "--gimbal", "g1", "--gimbal", "g2",
                                   "--router", ROUTER, "--dictionary", str(work / "users.txt"),
                                   "--out", str(work)])
        sessions.append(zenoh.open(zenoh.Config.from_file(str(work / "router.json5"))))
        emu = Proc("emu", [sys.executable, "-m", "drive_emulator.cli", "-i", "udp_multicast",
                           "-c", GROUP], log)
        procs.append(emu)
        toml = work / "g1.toml"
        toml.write_text(textwrap.dedent(f"""
            id = "g1"
            [bus]
            interface = "udp_multicast"
            channel = "{GROUP}"
            [zenoh]
            config_file = "service-site-g1.json5"
            [log]
            enabled = false
            [health]
            missed_tpdo = 200
            overruns = 0
            [fieldbus]
            sync_watchdog = false
        """))
        res["emulator"] = emu.wait_line("nodes 1 2 3", 30, step=0.05)
        svc = Proc("g1", [sys.executable, "-m", "gimbal_rt.cli", "run", "--config", str(toml)],
                   log)
        procs.append(svc)
        res["ready"] = svc.wait_line("ready:", 40, step=0.05)
        res["ready_line"] = next((x for x in svc.lines if "ready:" in x), None)
        res["warned"] = [x for x in svc.lines if "warning: zenoh" in x]
        if not res["ready"]:
            return
        operator = zenoh.open(_fail_fast(work / "operator-site.json5"))
        mallory = zenoh.open(_fail_fast(work / "service-site-g2.json5"))
        sessions += [operator, mallory]
        events: list[dict[str, Any]] = []
        _sub = operator.declare_subscriber(
            "gimbal/g1/events", lambda s: events.append(json.loads(s.payload.to_bytes())))
        time.sleep(SETTLE)
        status = _replies(operator, "gimbal/g1/status")
        if status and status[0].get("state") == "fault":  # a loaded VM's start: as on site
            _replies(operator, "gimbal/g1/command", json.dumps({"command": "fault_reset"}))
            time.sleep(1.0)
        mallory.put("gimbal/g1/goal", json.dumps({"target": [1.0, 1.0, 0.5], "arrive": 1.0,
                                                  "id": "from-g2"}))
        mallory.put("gimbal/g1/events", json.dumps({"k": None, "t": None, "kind": "quick_stop",
                                                    "id": "forged"}))
        res["g2_command"] = _replies(mallory, "gimbal/g1/command", json.dumps(
            {"target": [1.0, 1.0, 0.5], "arrive": 1.0, "id": "g2-cmd"}))
        time.sleep(SETTLE)
        res["goal_pulled_after_g2"] = (_replies(operator, "gimbal/g1/status") or [{}])[0]
        r = subprocess.run([sys.executable, "-m", "gimbal_rt.cli", "goal", "1", "1", "0.5",
                            "--arrive", "1.0", "--id", "g1", "--goal-id", "op-1",
                            "--zenoh-config", str(work / "operator-site.json5"),
                            "--timeout", "5"], capture_output=True, text=True, cwd=ROOT,
                           timeout=60)
        res["operator_goal"] = [r.returncode, r.stdout, r.stderr]
        time.sleep(SETTLE)
        res["events"] = [{"kind": e.get("kind"), "id": e.get("id")} for e in events]
    finally:
        for p in procs[::-1]:
            p.stop(signal.SIGTERM)
        for s in sessions[::-1]:
            s.close()
        out.write_text(json.dumps(res, indent=1, default=str))


@needs_unshare
@needs_msgpack
def test_real_service_behind_the_router_on_generated_credentials(tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    res, why = driver_result(__file__, out)
    assert res["credentials"] == 0 and res["emulator"] and res["ready"], why
    # the TOML set no endpoint: the session has the file's, and the ready line says so
    assert f"zenoh client on connect {ROUTER}:" in res["ready_line"], why
    assert res["warned"] == [], why  # it connects to the router: nothing to warn about
    assert res["g2_command"] == [], why
    code, stdout, _ = res["operator_goal"]
    assert code == 0 and "accepted id op-1" in stdout, why
    ids = [(e["kind"], e["id"]) for e in res["events"]]
    assert ("goal_accepted", "op-1") in ids, why
    # nothing of g2's reached g1 (no goal event for it) or the operator (no forged event)
    assert not [e for e in res["events"] if e["id"] in ("from-g2", "g2-cmd", "forged")], why
    # and after g2's attempts nothing waited in g1's queue
    assert res["goal_pulled_after_g2"].get("goal_queue") == [], why


if __name__ == "__main__":
    driver(Path(sys.argv[1]))
