"""``gimbal-rt run | goal | status | fault-reset | stop | enable | zenoh-credentials``: the
service, its clients and a site's zenoh credentials.

Owns the sub-commands of docs/design.md "Command line": ``run`` starts the service
(gimbal_rt.service.service); ``goal`` ... ``enable`` are one zenoh query each on
``gimbal/<id>/command`` or ``.../status`` from a client session (mode client, multicast scouting
off; ``--zenoh-config FILE``: a zenoh JSON5 file with credentials / TLS / the router's endpoint
applied first; ``--connect`` overrides its endpoints, default ``tcp/127.0.0.1:7447`` when neither
says), print the answer and exit 0 (ok), 1 (the service refused) or 2 (no service answered, bad
arguments). ``zenoh-credentials`` writes a site's zenoh files from the templates in
deploy/zenoh (random passwords, one block of router rules per gimbal). Must not hold service
logic.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import re
import secrets
import sys
from pathlib import Path
from typing import Any

from protocol.bus import INTERFACES

__all__ = ["register", "run_service", "goal", "status", "command", "query",
           "zenoh_credentials", "site_files"]

DEFAULT_CONNECT = "tcp/127.0.0.1:7447"
FOXGLOVE_PORT = 8765  # foxglove-sdk's default (gimbal_rt.log.live.DEFAULT_PORT)
QUERY_TIMEOUT = 3.0  # s: the service answers a command within its own 2 s ticket timeout
#: The shipped templates (a source tree's; an installed gateway's copies in /etc/gimbal-rt/zenoh).
TEMPLATES = (Path(__file__).resolve().parents[2] / "deploy" / "zenoh",
             Path("/etc/gimbal-rt/zenoh"))
TEMPLATE_ROUTER = "tcp/192.0.2.1:7447"  # the documentation address in the templates
TEMPLATE_PEERS = '["tcp/198.51.100.1:7447"]'
TEMPLATE_DICTIONARY = "/etc/zenoh/users.txt"
PASSWORD_BYTES = 24  # secrets.token_urlsafe: 32 characters, 192 random bits
_USER = re.compile(r"^[A-Za-z0-9_.-]+$")  # a dictionary user name and a key chunk


class NoService(ValueError):
    """Nothing answered the query (no service on that endpoint or with that id)."""


def _client_args(p: argparse.ArgumentParser, many: bool = False) -> None:
    p.add_argument("--id", default="g1", help="the gimbal's id (keys gimbal/<id>/..., "
                                              "default g1)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="zenoh endpoint of the service or a router (default: the "
                        f"--zenoh-config file's, else {DEFAULT_CONNECT}; repeat for several)")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="zenoh JSON5 configuration (user/password, TLS certificates, the "
                        "router's endpoint) applied first; mode client, --connect and "
                        "scouting off are set on top of it")
    p.add_argument("--timeout", type=float, default=QUERY_TIMEOUT,
                   help=f"s to wait for the answer (default {QUERY_TIMEOUT:g})")


def register(subparsers: argparse._SubParsersAction) -> None:
    p = subparsers.add_parser(
        "run", help="the real-time service: drives on the bus, goals over zenoh",
        description="Boot the drives, hold the gimbal where it is, take goals over zenoh "
                    "(gimbal/<id>/goal, .../command), publish state/events, answer status; "
                    "stop the drives safely on a fault; exit 0 on SIGTERM / Ctrl-C.")
    p.add_argument("--config", help="service configuration (TOML; shipped default "
                                    "deploy/gimbal-rt.toml; without it the built-in defaults)")
    p.add_argument("-i", "--interface", choices=INTERFACES, help="python-can interface "
                                                                 "(overrides [bus])")
    p.add_argument("-c", "--channel", help="python-can channel (overrides [bus])")
    p.add_argument("-b", "--bitrate", type=int, help="bit rate in bit/s (overrides [bus])")
    p.add_argument("--id", dest="gimbal_id", help="the gimbal's id (overrides the config)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="zenoh endpoint to listen on (overrides [zenoh] listen; repeat)")
    p.add_argument("--no-log", action="store_true", help="do not write MCAP logs")
    p.add_argument("--log-dir", metavar="DIR",
                   help="folder of the MCAP logs (overrides [log] directory)")
    p.add_argument("--params", metavar="FILE",
                   help="the controller's model: a parameter file (format of "
                        "gimbal_rt/data/gimbal_params.toml; overrides [model] params)")
    p.add_argument("--gains", metavar="FILE",
                   help="gains file computed for that model (gimbal-rt synth; overrides "
                        "[model] gains)")
    p.add_argument("--foxglove", nargs="?", const=FOXGLOVE_PORT, type=int, metavar="PORT",
                   help="serve live data to Foxglove on ws://127.0.0.1:PORT (loopback only; "
                        f"default port {FOXGLOVE_PORT})")
    p.set_defaults(func=run_service)

    p = subparsers.add_parser(
        "goal", help="send one goal to the service, print its acceptance or refusal",
        description="Point the camera at X Y Z (world frame, m) with image rotation --tilt, "
                    "arriving --arrive s after receipt. Exit 0 accepted, 1 refused, 2 no "
                    "service answered.")
    for axis in ("x", "y", "z"):
        p.add_argument(axis, type=float, help=f"target {axis} (m)")
    p.add_argument("--tilt", type=float, default=0.0, help="image rotation, rad (default 0)")
    p.add_argument("--arrive", type=float, default=5.0,
                   help="s after receipt when the camera points at the target (default 5)")
    p.add_argument("--queue", action="store_true",
                   help="append to the current motion instead of replacing it")
    p.add_argument("--stretch", action="store_true",
                   help="if the limits forbid --arrive, arrive as early as they allow")
    p.add_argument("--goal-id", help="an id echoed in the acknowledgement and events")
    _client_args(p)
    p.set_defaults(func=goal)

    p = subparsers.add_parser("status", help="print the service's status (JSON)",
                              description="Query gimbal/<id>/status; --all: every gimbal that "
                                          "answers gimbal/*/status.")
    _client_args(p)
    p.add_argument("--all", action="store_true", help="every gimbal that answers")
    p.set_defaults(func=status)

    for name, text in (("fault-reset", "reset the drives' faults and re-enable, holding the "
                                       "current pose"),
                       ("stop", "decelerate to rest within the limits and hold there"),
                       ("enable", "enable the drives again (e.g. after a drive came back)")):
        p = subparsers.add_parser(name, help=text, description=text + ". Exit 0 ok, 1 "
                                  "refused, 2 no service answered.")
        _client_args(p)
        p.set_defaults(func=command, command_name=name.replace("-", "_"))

    p = subparsers.add_parser(
        "zenoh-credentials", help="write a site's zenoh files: random passwords, per-gimbal "
                                  "router rules",
        description="From the templates in deploy/zenoh, write to --out: users.txt (the "
                    "router's user:password dictionary), router.json5 (one block of access "
                    "rules per --gimbal), service-site-<id>.json5 per gimbal and "
                    "operator-site.json5, each with a fresh random password, mode 0600. "
                    "Existing files are kept unless --force.")
    p.add_argument("--gimbal", action="append", required=True, metavar="ID",
                   help="a gimbal of the site (its [id]); repeat for each")
    p.add_argument("--router", required=True, metavar="ENDPOINT",
                   help="the site router's endpoint (it listens there, the services connect)")
    p.add_argument("--peer-router", action="append", default=[], metavar="ENDPOINT",
                   help="another site's router this one connects to (repeat; default none)")
    p.add_argument("--dictionary", default=TEMPLATE_DICTIONARY, metavar="PATH",
                   help=f"where the router reads users.txt (default {TEMPLATE_DICTIONARY})")
    p.add_argument("--out", required=True, metavar="DIR", help="folder to write to")
    p.add_argument("--templates", metavar="DIR",
                   help="the template folder (default: " + ", else ".join(map(str, TEMPLATES))
                        + ")")
    p.add_argument("--force", action="store_true", help="overwrite existing files")
    p.set_defaults(func=zenoh_credentials)


# ------------------------------------------------------------------------------- the service
def run_service(args: argparse.Namespace) -> int:
    from dataclasses import replace

    from gimbal_rt.service.config import load_config, validate_id, with_bus
    from gimbal_rt.service.service import Service

    cfg = with_bus(load_config(args.config), args.interface, args.channel, args.bitrate)
    if args.gimbal_id is not None:
        try:
            cfg = replace(cfg, id=validate_id(args.gimbal_id))
        except ValueError as exc:
            raise ValueError(f"--id: {exc}") from None
    if args.listen:
        from gimbal_rt.service.config import ConfigError, config_from_dict

        try:
            z = config_from_dict({"zenoh": {"listen": args.listen}}, "--listen").zenoh
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        cfg = replace(cfg, zenoh=replace(cfg.zenoh, listen=z.listen))
    from gimbal_rt.service.zenoh_io import zenoh_config

    zenoh_config(cfg.zenoh)  # the file parsed, a placeholder refused: before anything starts
    if args.no_log:
        cfg = replace(cfg, log=replace(cfg.log, enabled=False))
    if args.log_dir is not None:
        if not args.log_dir:
            raise ValueError("--log-dir: expected a folder, got ''")
        # relative to where the command runs, as any path on a command line
        cfg = replace(cfg, log=replace(cfg.log, directory=str(Path(args.log_dir).expanduser())))
    if args.foxglove is not None and not 0 <= args.foxglove <= 65535:
        raise ValueError(f"--foxglove {args.foxglove}: expected a port 0..65535")
    from gimbal_rt.service.spec import load_model

    model = load_model(cfg, args.params, args.gains)  # bad file: one line, before any start
    return Service(cfg, foxglove=args.foxglove, model=model).run()


# ------------------------------------------------------------------------------- clients
def _zenoh_config_file(args: argparse.Namespace) -> str | None:
    """``--zenoh-config``, checked before anything is opened (a wrong file: exit 2)."""
    path = getattr(args, "zenoh_config", None)
    if path is None:
        return None
    if not Path(path).is_file():
        raise ValueError(f"--zenoh-config {path}: no such file")
    from gimbal_rt.service.zenoh_io import ZenohError, client_config

    try:
        client_config(None, path)  # parsed now: a JSON5 error, a placeholder: bad input
    except ZenohError as exc:
        raise ValueError(f"--zenoh-config {exc}") from None
    return str(path)


def query(key: str, payload: dict[str, Any] | None, connect: list[str] | None,
          timeout: float, config_file: str | None = None) -> list[tuple[str, dict[str, Any]]]:
    """One zenoh query; the (key, JSON body) of every reply. NoService if none answered.
    ``config_file``: a zenoh JSON5 file applied first (see :func:`client_config`)."""
    import zenoh

    from gimbal_rt.service.zenoh_io import ZenohError, client_config, open_session

    cfg = client_config(connect or None, config_file)  # ZenohError (a ValueError): bad input
    endpoints = [str(e) for e in json.loads(cfg.get_json("connect/endpoints"))]
    try:
        session = open_session(cfg, "connect " + " ".join(endpoints))
    except ZenohError as exc:
        raise NoService(f"no service reachable at {' '.join(endpoints)} ({exc})") from None
    out: list[tuple[str, dict[str, Any]]] = []
    try:
        body = json.dumps(payload, allow_nan=True) if payload is not None else None
        for reply in session.get(key, payload=body, timeout=timeout):
            if reply.ok is not None:
                raw = reply.ok.payload.to_bytes()
                rkey = str(reply.ok.key_expr)
            else:
                assert reply.err is not None
                raw = reply.err.payload.to_bytes()
                rkey = key
            try:
                obj = json.loads(raw)
            except ValueError:
                obj = {"ok": False, "error": f"unreadable reply {raw[:80]!r}"}
            out.append((rkey, obj if isinstance(obj, dict) else {"ok": False,
                                                                  "error": repr(obj)}))
    except zenoh.ZError as exc:
        raise NoService(f"query {key}: {exc}") from None
    finally:
        session.close()
    if not out:
        raise NoService(f"no service answered on {key} within {timeout:g} s "
                        f"(connected to {' '.join(endpoints)})")
    return out


def _answer(name: str, key: str, payload: dict[str, Any], args: argparse.Namespace) -> int:
    zcfg = _zenoh_config_file(args)
    try:
        (_, reply), *_ = query(key, payload, args.connect, args.timeout, zcfg)
    except NoService as exc:
        print(f"gimbal-rt {name}: error: {exc}", file=sys.stderr)
        return 2
    if reply.get("ok") is True:
        print(_format_ok(name, reply))
        return 0
    print(f"gimbal-rt {name}: refused: {reply.get('error', reply)}", file=sys.stderr)
    return 1


def _format_ok(name: str, reply: dict[str, Any]) -> str:
    if name == "goal":
        parts = ["accepted"]
        if reply.get("id") is not None:
            parts.append(f"id {reply['id']}")
        t_arrive = reply.get("t_arrive")
        if isinstance(t_arrive, int | float):
            parts.append(f"arrives at t = {t_arrive:.3f} s")
        if reply.get("stretched"):
            parts.append("(stretched to the earliest the limits allow)")
        return " ".join(parts)
    extra = {k: v for k, v in reply.items() if k != "ok"}
    return "ok" + (f" {json.dumps(extra)}" if extra else "")


def goal(args: argparse.Namespace) -> int:
    payload: dict[str, Any] = {"target": [args.x, args.y, args.z], "tilt": args.tilt,
                               "arrive": args.arrive, "queue": bool(args.queue),
                               "stretch": bool(args.stretch)}
    if args.goal_id is not None:
        payload["id"] = args.goal_id
    for k, v in (("x", args.x), ("y", args.y), ("z", args.z), ("--tilt", args.tilt),
                 ("--arrive", args.arrive)):
        if not math.isfinite(v):
            raise ValueError(f"{k}: must be a finite number, got {v}")
    return _answer("goal", f"gimbal/{_id(args)}/command", payload, args)


def command(args: argparse.Namespace) -> int:
    return _answer(args.command, f"gimbal/{_id(args)}/command",
                   {"command": args.command_name}, args)


def status(args: argparse.Namespace) -> int:
    key = "gimbal/*/status" if args.all else f"gimbal/{_id(args)}/status"
    zcfg = _zenoh_config_file(args)
    try:
        replies = query(key, None, args.connect, args.timeout, zcfg)
    except NoService as exc:
        print(f"gimbal-rt status: error: {exc}", file=sys.stderr)
        return 2
    if args.all:
        for rkey, body in sorted(replies):
            gid = rkey.split("/")[1] if rkey.count("/") >= 2 else rkey
            print(f"{gid}: {json.dumps(body, sort_keys=True)}")
    else:
        print(json.dumps(replies[0][1], indent=2, sort_keys=True))
    return 0 if all(b.get("ok") is True for _, b in replies) else 1


def _id(args: argparse.Namespace) -> str:
    from gimbal_rt.service.config import validate_id

    try:
        return validate_id(args.id)
    except ValueError as exc:
        raise ValueError(f"--id: {exc}") from None


# ------------------------------------------------------------------------------- credentials
def _template_dir(given: str | None) -> Path:
    for d in [Path(given)] if given else TEMPLATES:
        if (d / "router.json5").is_file():
            return d
    where = given or " or ".join(map(str, TEMPLATES))
    raise ValueError(f"--templates {where}: no router.json5 there")


def _block(text: str, name: str, ids: list[str]) -> str:
    """The ``begin/end gimbal NAME`` block of the router template, once per id (written from
    the block of "g1": the id replaced in its names and keys)."""
    m = re.search(rf"^[ \t]*// ---- begin gimbal {name}[^\n]*\n(.*?)^[ \t]*// ---- end gimbal "
                  rf"{name}[^\n]*\n", text, re.S | re.M)
    if m is None:
        raise ValueError(f"router.json5: no '// ---- begin gimbal {name}' ... 'end' block")
    one = m.group(1)
    # only "g1" as a whole name or key chunk: "gimbal/g1/goal", ["g1"], "g1-serve-in"
    blocks = "".join(re.sub(r'(?<=["/])g1(?=["/-])', gid, one) for gid in ids)
    return text[:m.start(1)] + blocks + text[m.end(1):]


def site_files(ids: list[str], router: str, peers: list[str], dictionary: str,
               templates: Path) -> dict[str, str]:
    """File name -> text of a site's zenoh files, each with fresh random passwords (checked:
    every JSON5 text parses as a zenoh configuration). ValueError: a bad id or endpoint."""
    import zenoh

    from gimbal_rt.service.config import PASSWORD_PLACEHOLDER, config_from_dict

    for gid in ids:
        if not _USER.match(gid):
            raise ValueError(f"--gimbal {gid!r}: expected letters, digits, '_', '.', '-' only")
    if len(set(ids)) != len(ids) or "operator" in ids:
        raise ValueError(f"--gimbal {' '.join(ids)}: ids must be distinct and not 'operator'")
    try:
        config_from_dict({"zenoh": {"connect": [router, *peers]}}, "--router/--peer-router")
    except ValueError as exc:
        raise ValueError(str(exc)) from None
    password = {u: secrets.token_urlsafe(PASSWORD_BYTES) for u in [*ids, "operator", "router"]}

    def fill(name: str, user: str) -> str:
        text = (templates / name).read_text()
        if PASSWORD_PLACEHOLDER not in text:
            raise ValueError(f"{templates / name}: no {PASSWORD_PLACEHOLDER} to replace")
        return (text.replace(PASSWORD_PLACEHOLDER, password[user])
                .replace("@GIMBAL_RT_ID@", user)
                .replace(json.dumps(TEMPLATE_ROUTER), json.dumps(router)))

    router_text = fill("router.json5", "router").replace(TEMPLATE_PEERS, json.dumps(peers))
    router_text = router_text.replace(json.dumps(TEMPLATE_DICTIONARY), json.dumps(dictionary))
    for name in ("rules", "subjects", "policies"):
        router_text = _block(router_text, name, ids)
    out = {"router.json5": router_text, "operator-site.json5": fill("operator-site.json5",
                                                                    "operator")}
    for gid in ids:
        out[f"service-site-{gid}.json5"] = fill("service-site.json5", gid)
    for name, text in out.items():
        try:
            zenoh.Config.from_json5(text)
        except zenoh.ZError as exc:
            raise ValueError(f"{name}: the template does not make a zenoh configuration "
                             f"({str(exc).splitlines()[0] if str(exc) else exc})") from None
    out["users.txt"] = "".join(f"{u}:{password[u]}\n" for u in [*ids, "operator"])
    return out


def zenoh_credentials(args: argparse.Namespace) -> int:
    files = site_files(list(args.gimbal), args.router, list(args.peer_router), args.dictionary,
                       _template_dir(args.templates))
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise ValueError(f"--out {out}: not a folder")
    there = [n for n in files if (out / n).exists()]
    if there and not args.force:
        raise ValueError(f"--out {out}: {', '.join(there)} already there (--force overwrites)")
    out.mkdir(parents=True, exist_ok=True)
    for name, text in files.items():
        path = out / name
        # passwords: never readable by others, whatever the umask (install.sh: root:gimbal 0640)
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            os.fchmod(fd, 0o600)
            os.write(fd, text.encode())
        finally:
            os.close(fd)
        print(f"wrote {path}")
    print(f"site: gimbals {' '.join(args.gimbal)}; router {args.router} (users.txt -> "
          f"{args.dictionary}); each gateway: [zenoh] config_file = service-site-<id>.json5")
    return 0
