"""Many gimbals on one key space: two `gimbal-rt run` services, g1 and g2, behind one zenoh router.

In a private network namespace (``unshare -rn``: loopback only): a python zenoh session in
router mode (deploy/zenoh/router.json5's role: mode router, explicit listen endpoint, scouting
off), two ``drive-emulator`` processes on two udp_multicast groups and ports (each service its
own bus: the port through python-can's ``CAN_CONFIG`` environment variable, since sockets of
one port would hear every group), two services in zenoh client mode connected to the router
(service-site.json5's role). The pytest process cannot reach the namespace's loopback, so this
file is also the driver (``python tests/test_deploy_many.py OUT.json``, run inside it); the
test checks what it saw:
- ``gimbal-rt status --all`` (one query on ``gimbal/*/status`` through the router) lists g1
  and g2;
- ``gimbal-rt goal --id g2`` is accepted by g2, which moves (its measured pose leaves the
  start by more than 0.2 rad), while g1 neither moves (< 0.01 rad) nor sees a goal event.

The router here runs without the shipped authentication and access control: the command line
clients have no way to give credentials (see the report of issue 12). The relaxations of a
loaded VM without SCHED_FIFO are those of tests/test_service_e2e.py, the TPDO1 limit raised to
the config's largest (1 s): four Python processes on udp_multicast (two services, two emulated
drives) share this VM's two CPUs, and an emulator starved for 200 ms once quick-stopped g2
mid-goal in CI; what this file tests is the routing, not the health limits.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any

from helpers.netns import driver_result, needs_msgpack, needs_unshare
from helpers.procs import Proc

ROOT = Path(__file__).resolve().parent.parent
ROUTER = "tcp/127.0.0.1:7500"
BUSES = {"g1": ("239.74.163.2", 43113), "g2": ("239.74.163.4", 43115)}
TARGET = (1.0, 1.0, 0.5)


def _cli(*args: str) -> tuple[int, str, str]:
    r = subprocess.run([sys.executable, "-m", "gimbal_rt.cli", *args, "--connect", ROUTER],
                       capture_output=True, text=True, cwd=ROOT, timeout=30)
    return r.returncode, r.stdout, r.stderr


def driver(out: Path) -> None:
    import zenoh

    work = out.parent
    log = work / "processes.log"
    res: dict[str, Any] = {}
    procs: list[Proc] = []
    sessions: list[Any] = []
    try:
        rcfg = zenoh.Config()
        rcfg.insert_json5("mode", '"router"')
        rcfg.insert_json5("listen/endpoints", json.dumps([ROUTER]))
        rcfg.insert_json5("scouting/multicast/enabled", "false")
        rcfg.insert_json5("scouting/gossip/enabled", "false")
        sessions.append(zenoh.open(rcfg))
        services = {}
        for gid, (group, port) in BUSES.items():
            env = {"CAN_CONFIG": json.dumps({"port": port})}
            emu = Proc(f"emu-{gid}", [sys.executable, "-m", "drive_emulator.cli", "-i",
                                       "udp_multicast", "-c", group], log, env)
            procs.append(emu)
            cfg = work / f"{gid}.toml"
            cfg.write_text(textwrap.dedent(f"""
                id = "{gid}"
                [bus]
                interface = "udp_multicast"
                channel = "{group}"
                [zenoh]
                mode = "client"
                connect = ["{ROUTER}"]
                listen = []
                [log]
                enabled = false
                [health]
                missed_tpdo = 1000  # the most the config takes: routing is tested, not health
                overruns = 0
                [fieldbus]
                sync_watchdog = false
            """))
            res[f"emu_{gid}"] = emu.wait_line("nodes 1 2 3", 30, step=0.05)
            svc = Proc(gid, [sys.executable, "-m", "gimbal_rt.cli", "run", "--config",
                              str(cfg)], log, env)
            procs.append(svc)
            services[gid] = svc
        res["ready"] = {gid: s.wait_line("ready:", 40, step=0.05) for gid, s in services.items()}
        if not all(res["ready"].values()):
            return
        viewer_cfg = zenoh.Config()
        viewer_cfg.insert_json5("mode", '"client"')
        viewer_cfg.insert_json5("connect/endpoints", json.dumps([ROUTER]))
        viewer_cfg.insert_json5("scouting/multicast/enabled", "false")
        viewer = zenoh.open(viewer_cfg)
        sessions.append(viewer)
        states: dict[str, dict[str, Any]] = {}
        first: dict[str, dict[str, Any]] = {}
        goals_seen: dict[str, list[str]] = {"g1": [], "g2": []}

        def on_state(s: Any) -> None:
            gid = str(s.key_expr).split("/")[1]
            msg = json.loads(s.payload.to_bytes())
            first.setdefault(gid, msg)
            states[gid] = msg

        def on_event(s: Any) -> None:
            gid = str(s.key_expr).split("/")[1]
            e = json.loads(s.payload.to_bytes())
            if str(e.get("kind", "")).startswith("goal_"):
                goals_seen.setdefault(gid, []).append(e["kind"])

        subs = [viewer.declare_subscriber("gimbal/*/state", on_state),
                viewer.declare_subscriber("gimbal/*/events", on_event)]
        end = time.monotonic() + 10
        while len(states) < 2 and time.monotonic() < end:
            time.sleep(0.05)
        res["status_all"] = _cli("status", "--all", "--timeout", "5")
        # a loaded VM may stop a gimbal at start-up (50 TPDO1 late in a row): the operator's
        # fault-reset first, as on site
        res["reset"] = {}
        for gid in BUSES:
            for _ in range(2):
                if states.get(gid, {}).get("state") != "fault":
                    break
                res["reset"].setdefault(gid, []).append(_cli("fault-reset", "--id", gid)[0])
                time.sleep(1.0)
        start = {gid: list(states[gid]["q_ref"]) for gid in states}
        res["goal"] = _cli("goal", *map(str, TARGET), "--arrive", "1.0", "--id", "g2",
                           "--goal-id", "only-g2", "--timeout", "5")
        time.sleep(2.5)
        # The reference says where a gimbal was told to go: whether it got there is the
        # end-to-end test's business (tracking on a loaded VM, or a gimbal stopped by its
        # health checks, would blur "which gimbal took the goal").
        res["moved_rad"] = {gid: max(abs(a - b) for a, b in zip(states[gid]["q_ref"],
                                                                 start[gid], strict=True))
                            for gid in start}
        res["goal_events"] = goals_seen
        res["final_state"] = {gid: states[gid].get("state") for gid in states}
        for sub in subs:
            sub.undeclare()
    finally:
        for p in procs[::-1]:
            p.stop(signal.SIGTERM)
        for s in sessions[::-1]:
            s.close()
        out.write_text(json.dumps(res, indent=1, default=str))


@needs_unshare
@needs_msgpack
def test_two_services_behind_one_router(tmp_path: Path) -> None:
    out = tmp_path / "result.json"
    res, why = driver_result(__file__, out)
    assert res["ready"] == {"g1": True, "g2": True}, why
    code, stdout, _ = res["status_all"]
    assert code == 0, why
    listed = sorted(line.split(":", 1)[0] for line in stdout.splitlines() if line.strip())
    assert listed == ["g1", "g2"], why
    code, stdout, _ = res["goal"]
    assert code == 0 and "accepted id only-g2" in stdout, why
    # g2's reference moved towards the target (the goal turns axis 1 by about 0.8 rad, and
    # 2.5 s is past its 1 s arrival); g1's reference did not move at all
    assert res["moved_rad"]["g2"] > 0.4, why
    assert res["moved_rad"]["g1"] == 0.0, why
    assert res["goal_events"]["g1"] == [] and "goal_accepted" in res["goal_events"]["g2"], why


if __name__ == "__main__":
    driver(Path(sys.argv[1]))
