"""``gimbal-rt sim --bus external``: the master against a ``drive-emulator --scenario`` process
(two processes on udp_multicast inside a private network namespace, ``unshare -rn``: loopback
only) gives the summary ``--bus embedded`` gives, figure for figure; and a bus with no drives on
it is one line on stderr, exit code 2."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import textwrap
from pathlib import Path

from helpers.netns import LO_MULTICAST, needs_msgpack, needs_unshare, run_in_netns

ROOT = Path(__file__).resolve().parent.parent

SCENARIO = """\
name = "external-check"
duration = 1.5
seed = 3

[initial]
q = [0.1, 0.2, 0.0]

[controller]
mode = "lpv"
feedforward = true

[[goal]]
at = 0.0
target = [1.0, 0.3, 0.2]
arrive = 1.0

[[fault]]
axis = 2
sensor = "velocity"
start = 0.5
end = 1.2
gain = 0.8
"""

# Wall-clock figures, and the embedded run's bus block (the external one has no start-up table
# in the summary: the runner adds it for embedded hardware only).
WALL = {"realtime_factor", "fieldbus", "wall_s", "timing"}


def _sim(args: list[str], timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "gimbal_rt.cli", "sim", *args],
                          capture_output=True, text=True, timeout=timeout, cwd=ROOT)


@needs_unshare
@needs_msgpack
def test_external_drives_give_the_embedded_summary(tmp_path: Path) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text(SCENARIO)
    emb = _sim([str(scenario), "--bus", "embedded", "--summary", str(tmp_path / "emb.json")])
    assert emb.returncode == 0, emb.stderr
    py = sys.executable
    script = textwrap.dedent(f"""
        set -e
        {LO_MULTICAST}
        {py} -m drive_emulator.cli -i udp_multicast --scenario {scenario} --duration 100 \\
            > {tmp_path}/emu.out 2>&1 &
        EMU=$!
        for i in $(seq 200); do grep -q "drive-emulator: nodes" {tmp_path}/emu.out && break; \\
            sleep 0.05; done
        rc=0
        {py} -m gimbal_rt.cli sim {scenario} --bus external -i udp_multicast \\
            --summary {tmp_path}/ext.json > {tmp_path}/sim.out 2>&1 || rc=$?
        kill -TERM $EMU
        wait $EMU || true
        exit $rc
    """)
    r = run_in_netns(script, timeout=180)
    sim_out = (tmp_path / "sim.out").read_text()
    emu_out = (tmp_path / "emu.out").read_text()
    assert r.returncode == 0, r.stderr + sim_out + emu_out
    a = json.loads((tmp_path / "emb.json").read_text())
    b = json.loads((tmp_path / "ext.json").read_text())
    assert a["bus"] == b["bus"] == "fieldbus"
    assert a["fieldbus"]["missed_tpdo"] == b["fieldbus"]["missed_tpdo"] == 0  # any fieldbus
    # the plant is the drives' own: unknown to a master on an external bus, so the external
    # summary has none; the emulator names it, and it is the one the embedded run simulated
    assert b["plant_hash"] is None and f"plant {a['plant_hash']}" in emu_out, emu_out
    same = {k: v for k, v in a.items() if k not in WALL | {"plant_hash"}}
    assert same == {k: v for k, v in b.items() if k not in WALL | {"plant_hash"}}
    assert a["goals"] and a["pointing_error_deg"]["rms"] > 0  # a run worth comparing
    # the drive process advanced one period per SYNC: the scenario's cycles after the restart,
    # then the shut-down's quick-stop ramp (at most SHUTDOWN_RAMP_S of SYNCs) and its last one
    from gimbal_rt.fieldbus.master import SHUTDOWN_RAMP_S

    syncs = int(re.search(r"(\d+) SYNCs", emu_out)[1])  # type: ignore[index]
    assert 1501 <= syncs <= 1502 + SHUTDOWN_RAMP_S / 0.8e-3, emu_out
    assert "0 internal errors" in emu_out, emu_out
    assert "TPDO3 x3" in sim_out  # the emulated drives' truth channel was mapped


@needs_unshare
@needs_msgpack
def test_external_without_drives_is_one_line_and_exit_2(tmp_path: Path) -> None:
    scenario = tmp_path / "s.toml"
    scenario.write_text(SCENARIO)
    script = (f"{LO_MULTICAST}; exec {sys.executable} -m gimbal_rt.cli sim {scenario} "
              "--bus external -i udp_multicast")
    r = run_in_netns(script, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in r.stderr, r.stderr
    assert lines[0].startswith("gimbal-rt sim: error: node 1, boot, 0x701 boot-up: none within")


def test_external_needs_a_bus() -> None:
    r = _sim(["scenarios/fig-3-8-steps.toml", "--bus", "external"], timeout=60)
    assert r.returncode == 2
    assert r.stderr.strip() == ("gimbal-rt sim: error: --bus external: give the bus the drives "
                                "are on (-i IFACE -c CHAN)")


def test_a_bus_that_cannot_be_opened_is_one_line() -> None:
    r = _sim(["scenarios/fig-3-8-steps.toml", "--bus", "external", "-i", "socketcan", "-c",
              "nosuchcan0"], timeout=60)
    assert r.returncode == 2, r.stderr
    assert r.stderr.strip().startswith("gimbal-rt sim: error: cannot open socketcan bus "
                                       "'nosuchcan0'"), r.stderr
    assert len(r.stderr.strip().splitlines()) == 1
