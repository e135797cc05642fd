"""deploy/zenoh/service-*.json5 enforce what they say, with real zenoh sessions on loopback.

The "service" session loads the shipped config file (only its listen endpoint, and the paths of
the throwaway dictionary and certificates, are replaced) and stands in for the planner: it
subscribes to gimbal/g1/goal and answers queries on gimbal/g1/command and gimbal/g1/status.
Remote users are client sessions. Certificates are generated here with openssl (a CA, the
service, an operator and a viewer, and an operator certificate from ANOTHER CA).
The judge is zenoh's own authentication and access control, not code of this project.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
import zenoh

from helpers.net import free_port, set_json

ZENOH_DIR = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
USERS = {"operator": "op-secret-1", "viewer": "view-secret-2"}
SETTLE = 0.3  # s for declarations to propagate before the first put


def client_config(endpoint: str, **settings: Any) -> zenoh.Config:
    cfg = zenoh.Config()
    set_json(cfg, "mode", "client")
    set_json(cfg, "connect/endpoints", [endpoint])
    set_json(cfg, "scouting/multicast/enabled", False)
    for key, value in settings.items():
        set_json(cfg, key.replace("__", "/"), value)
    return cfg


@dataclass
class Service:
    """Planner stand-in on the shipped config: records goals, answers command and status."""

    session: zenoh.Session
    goals: list[dict[str, Any]] = field(default_factory=list)
    commands: list[dict[str, Any]] = field(default_factory=list)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def declare(self, gid: str = "g1") -> None:
        def on_goal(sample: zenoh.Sample) -> None:
            with self.lock:
                self.goals.append(json.loads(sample.payload.to_string()))

        def on_command(query: zenoh.Query) -> None:
            payload = query.payload.to_string() if query.payload is not None else "{}"
            with self.lock:
                self.commands.append(json.loads(payload))
            query.reply(f"gimbal/{gid}/command", json.dumps({"ok": True, "id": gid}))

        def on_status(query: zenoh.Query) -> None:
            query.reply(f"gimbal/{gid}/status",
                        json.dumps({"ok": True, "id": gid, "state": "holding"}))

        self._entities = [
            self.session.declare_subscriber(f"gimbal/{gid}/goal", on_goal),
            self.session.declare_queryable(f"gimbal/{gid}/command", on_command),
            self.session.declare_queryable(f"gimbal/{gid}/status", on_status),
        ]
        self.state_pub = self.session.declare_publisher(f"gimbal/{gid}/state")


def open_service(config_name: str, endpoint: str, **settings: Any) -> Service:
    cfg = zenoh.Config.from_file(str(ZENOH_DIR / config_name))
    set_json(cfg, "listen/endpoints", [endpoint])
    for key, value in settings.items():
        set_json(cfg, key.replace("__", "/"), value)
    svc = Service(zenoh.open(cfg))
    svc.declare()
    return svc


def replies(session: zenoh.Session, key: str, payload: str = "{}",
            timeout: float = 1.0) -> list[dict[str, Any]]:
    out = []
    for r in session.get(key, payload=payload, timeout=timeout):
        if r.ok is not None:
            out.append(json.loads(r.ok.payload.to_string()))
    return out


def exercise(svc: Service, user: zenoh.Session, tag: str) -> tuple[bool, bool, bool, bool]:
    """(goal reached the planner, command answered, status answered, state received)."""
    states: list[str] = []
    sub = user.declare_subscriber("gimbal/g1/state", lambda s: states.append(s.payload.to_string()))
    time.sleep(SETTLE)
    with svc.lock:
        before = len(svc.goals)
    user.put("gimbal/g1/goal", json.dumps({"target": [1.0, 1.0, 0.0], "arrive": 5.0, "id": tag}))
    command = replies(user, "gimbal/g1/command", json.dumps({"command": "stop"}))
    status = replies(user, "gimbal/g1/status")
    svc.state_pub.put(json.dumps({"t": 0.0, "for": tag}))
    time.sleep(SETTLE)
    sub.undeclare()
    with svc.lock:
        got_goal = any(g.get("id") == tag for g in svc.goals[before:])
    return got_goal, bool(command), bool(status), bool(states)


@pytest.fixture
def sessions() -> Iterator[list[zenoh.Session]]:
    """Every session a test opens goes here and is closed, whatever happens."""
    opened: list[zenoh.Session] = []
    yield opened
    for s in reversed(opened):
        s.close()


def test_local_config_is_loopback_only() -> None:
    cfg = zenoh.Config.from_file(str(ZENOH_DIR / "service-local.json5"))
    assert json.loads(cfg.get_json("listen/endpoints")) == ["tcp/127.0.0.1:7447"]
    assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False
    for name in ("service-remote.json5", "service-mtls.json5", "service-site.json5",
                 "router.json5", "operator-site.json5"):
        cfg = zenoh.Config.from_file(str(ZENOH_DIR / name))
        assert json.loads(cfg.get_json("scouting/multicast/enabled")) is False, name


# ---- user/password + access control (service-remote.json5) ----------------------------------

@pytest.fixture
def remote(tmp_path: Path, sessions: list[zenoh.Session]) -> tuple[Service, str]:
    users = tmp_path / "users.txt"
    users.write_text("".join(f"{u}:{p}\n" for u, p in USERS.items()))
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    svc = open_service("service-remote.json5", endpoint,
                       transport__auth__usrpwd__dictionary_file=str(users))
    sessions.append(svc.session)
    return svc, endpoint


def _user(endpoint: str, name: str, password: str) -> zenoh.Config:
    return client_config(endpoint, transport__auth__usrpwd={"user": name, "password": password})


def test_remote_refuses_unauthenticated_and_wrong_password(
        remote: tuple[Service, str], sessions: list[zenoh.Session]) -> None:
    svc, endpoint = remote
    for cfg in (client_config(endpoint), _user(endpoint, "operator", "wrong"),
                _user(endpoint, "intruder", "op-secret-1")):
        with pytest.raises(zenoh.ZError):
            sessions.append(zenoh.open(cfg))
    assert svc.goals == [] and svc.commands == []


def test_remote_only_operator_commands_everyone_reads(
        remote: tuple[Service, str], sessions: list[zenoh.Session]) -> None:
    svc, endpoint = remote
    viewer = zenoh.open(_user(endpoint, "viewer", USERS["viewer"]))
    sessions.append(viewer)
    # the viewer: goals and commands never reach the planner; it still reads state and status
    assert exercise(svc, viewer, "from-viewer") == (False, False, True, True)
    assert svc.commands == []
    operator = zenoh.open(_user(endpoint, "operator", USERS["operator"]))
    sessions.append(operator)
    assert exercise(svc, operator, "from-operator") == (True, True, True, True)
    assert [g["id"] for g in svc.goals] == ["from-operator"]
    assert svc.commands == [{"command": "stop"}]


# ---- mutual TLS + access control on certificate common names (service-mtls.json5) -----------

def _openssl(*args: str, cwd: Path) -> None:
    subprocess.run(["openssl", *args], cwd=cwd, check=True, capture_output=True, timeout=60)


def _ca(d: Path, name: str) -> None:
    _openssl("req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.pem", "-days", "2",
             "-subj", f"/CN={name}", "-addext", "basicConstraints=critical,CA:TRUE",
             "-addext", "keyUsage=critical,keyCertSign,cRLSign", cwd=d)


def _leaf(d: Path, name: str, ca: str, server: bool) -> None:
    ext = d / f"{name}.ext"
    ext.write_text("basicConstraints=critical,CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                   + ("extendedKeyUsage=serverAuth,clientAuth\n"
                      "subjectAltName=IP:127.0.0.1,DNS:localhost\n" if server
                      else "extendedKeyUsage=clientAuth\n"))
    _openssl("req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:P-256", "-nodes",
             "-keyout", f"{name}.key", "-out", f"{name}.csr", "-subj", f"/CN={name}", cwd=d)
    _openssl("x509", "-req", "-in", f"{name}.csr", "-CA", f"{ca}.pem", "-CAkey", f"{ca}.key",
             "-CAcreateserial", "-out", f"{name}.pem", "-days", "2", "-extfile", ext.name, cwd=d)


@pytest.fixture(scope="module")
def certs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl not found: cannot make the test certificates")
    d = tmp_path_factory.mktemp("certs")
    _ca(d, "site-ca")
    _ca(d, "other-ca")
    _leaf(d, "service", "site-ca", server=True)
    _leaf(d, "operator", "site-ca", server=False)
    _leaf(d, "viewer", "site-ca", server=False)
    (d / "rogue").mkdir()
    _leaf(d, "operator", "other-ca", server=False)  # same CN, wrong CA: moved aside below
    for ext in ("pem", "key"):
        (d / f"operator.{ext}").rename(d / "rogue" / f"operator.{ext}")
    _leaf(d, "operator", "site-ca", server=False)
    return d


def _tls_client(endpoint: str, d: Path, who: str | None) -> zenoh.Config:
    tls: dict[str, Any] = {"root_ca_certificate": str(d / "site-ca.pem")}
    if who is not None:
        tls |= {"connect_certificate": str(d / f"{who}.pem"),
                "connect_private_key": str(d / f"{who}.key"), "enable_mtls": True}
    return client_config(endpoint, transport__link__tls=tls)


@pytest.fixture
def mtls(certs: Path, sessions: list[zenoh.Session]) -> tuple[Service, str]:
    endpoint = f"tls/127.0.0.1:{free_port()}"
    svc = open_service("service-mtls.json5", endpoint, transport__link__tls={
        "root_ca_certificate": str(certs / "site-ca.pem"),
        "listen_certificate": str(certs / "service.pem"),
        "listen_private_key": str(certs / "service.key"),
        "connect_certificate": str(certs / "service.pem"),
        "connect_private_key": str(certs / "service.key"),
        "enable_mtls": True, "verify_name_on_connect": True, "close_link_on_expiration": True})
    sessions.append(svc.session)
    return svc, endpoint


def test_mtls_refuses_other_ca_no_certificate_and_plain_tcp(
        mtls: tuple[Service, str], certs: Path, sessions: list[zenoh.Session]) -> None:
    svc, endpoint = mtls
    for cfg in (_tls_client(endpoint, certs, "rogue/operator"),   # CN operator, other CA
                _tls_client(endpoint, certs, None),               # no client certificate
                client_config(endpoint.replace("tls/", "tcp/"))):  # not even TLS
        with pytest.raises(zenoh.ZError):
            sessions.append(zenoh.open(cfg))
    assert svc.goals == [] and svc.commands == []


def test_mtls_common_name_decides(
        mtls: tuple[Service, str], certs: Path, sessions: list[zenoh.Session]) -> None:
    svc, endpoint = mtls
    viewer = zenoh.open(_tls_client(endpoint, certs, "viewer"))
    sessions.append(viewer)
    assert exercise(svc, viewer, "tls-viewer") == (False, False, True, True)
    operator = zenoh.open(_tls_client(endpoint, certs, "operator"))
    sessions.append(operator)
    assert exercise(svc, operator, "tls-operator") == (True, True, True, True)
    assert [g["id"] for g in svc.goals] == ["tls-operator"]
