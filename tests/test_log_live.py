"""FoxgloveSink: a foxglove-sdk WebSocket server on 127.0.0.1 only, fed off the cycle's path,
closed cleanly; the shipped layout is the one gimbal_rt.log.layout builds."""

from __future__ import annotations

import json
import socket
import time
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import pytest

from gimbal_rt.cycle.record import NCOL
from gimbal_rt.log.layout import DEPLOY_FILE, build_layout
from gimbal_rt.log.live import FoxgloveSink


def _listening(port: int) -> list[str]:
    out = []
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        local, st = line.split()[1], line.split()[3]
        addr, p = local.split(":")
        if int(p, 16) == port and st == "0A":  # LISTEN
            out.append(addr)
    return out


def test_foxglove_server_on_loopback_starts_publishes_and_closes() -> None:
    sink = FoxgloveSink(port=0, decimate=10)
    port = sink.port
    try:
        assert _listening(port) == ["0100007F"]  # 127.0.0.1, nothing else
        socket.create_connection(("127.0.0.1", port), timeout=2).close()
        for k in range(300):
            row = [0.0] * NCOL
            row[0] = float(k)
            sink.on_cycle(tuple(row))
            if k == 5:
                sink.on_event(SimpleNamespace(k=5, t=0.005, kind="goal_accepted",
                                              data={"id": "a", "target": [1.0, 0.0, 0.0]}))
            time.sleep(0.001)
        time.sleep(0.05)
    finally:
        sink.close()
    assert sink.published >= 1
    deadline = time.monotonic() + 10  # the server's task ends shortly after stop()
    while _listening(port) and time.monotonic() < deadline:
        time.sleep(0.05)
    assert _listening(port) == []


def test_deploy_layout_is_the_built_one() -> None:
    text = DEPLOY_FILE.read_text()
    assert text == build_layout()
    layout = json.loads(text)
    panels = []

    def walk(node: dict[str, Any]) -> None:
        if node.get("type") == "panel":
            panels.append(node["panelType"])
        for item in node.get("items", []):
            walk(item["content"])

    walk(layout["content"])
    assert panels.count("ThreeDee") == 1 and panels.count("Plot") == 8
    assert "RawMessages" in panels


def test_run_foxglove_on_a_port_in_use_is_one_line_exit_2(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    """`gimbal-rt run --foxglove PORT` with PORT taken: refused before the drives start (the
    bus is a private virtual channel with no drives on it: nothing would answer anyway)."""
    from gimbal_rt.cli import main

    with socket.socket() as z:
        z.bind(("127.0.0.1", 0))
        zport = z.getsockname()[1]
    cfg = tmp_path / "svc.toml"
    cfg.write_text(f'id = "fx"\n[bus]\ninterface = "virtual"\nchannel = "fx-{zport}"\n'
                   f'[zenoh]\nlisten = ["tcp/127.0.0.1:{zport}"]\n[log]\nenabled = false\n')
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        assert main(["run", "--config", str(cfg), "--foxglove", str(port)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and f"--foxglove {port}: cannot serve on 127.0.0.1:{port}" in err[0]
    assert _listening(zport) == []  # the zenoh session opened before it was closed again
