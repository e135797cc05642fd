"""A process writing with the MCAP sink, killed with SIGKILL mid-run (its writer process too):
`log recover` keeps every complete chunk, at most the last second lost."""

from __future__ import annotations

import json
import mmap
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

from mcap.reader import make_reader

from gimbal_rt.cli import main

WRITER = r"""
import mmap, struct, sys, time
from gimbal_rt.cycle.record import NCOL
from gimbal_rt.log.sink import McapSink

out, counter = sys.argv[1], sys.argv[2]
with open(counter, "r+b") as f:
    mm = mmap.mmap(f.fileno(), 8)
sink = McapSink(out, metadata={"kind": "test"})
row = [0.25] * NCOL
t0 = time.monotonic()
k = 0
while True:  # a 1 kHz loop until killed
    d = t0 + k * 1e-3 - time.monotonic()
    if d > 0:
        time.sleep(d)
    row[0] = k
    row[1] = k * 1e-3
    sink.on_cycle(tuple(row))
    sink.frame_tap(time.monotonic(), 0x181, bytes(8), True)
    mm[0:8] = struct.pack("<q", k)
    k += 1
"""


def test_sigkill_then_recover_keeps_all_but_at_most_the_last_second(
        tmp_path: Path, capsys: object) -> None:
    script = tmp_path / "writer.py"
    script.write_text(WRITER)
    counter = tmp_path / "k"
    counter.write_bytes(bytes(8))
    out = tmp_path / "cut.mcap"
    proc = subprocess.Popen([sys.executable, str(script), str(out), str(counter)],
                            start_new_session=True)
    try:
        with open(counter, "rb") as f:
            mm = mmap.mmap(f.fileno(), 8, prot=mmap.PROT_READ)
            deadline = time.monotonic() + 60
            while struct.unpack("<q", mm[:8])[0] < 3000:
                assert proc.poll() is None, "writer died"
                assert time.monotonic() < deadline, "writer too slow"
                time.sleep(0.05)
            k_kill = struct.unpack("<q", mm[:8])[0]
            # its writer process too, as systemd's final SIGKILL to the unit's cgroup (the
            # writer has a session of its own: a signal to the loop's group misses it)
            for task in Path(f"/proc/{proc.pid}/task").iterdir():
                for c in (task / "children").read_text().split():
                    os.kill(int(c), signal.SIGKILL)
            os.killpg(proc.pid, signal.SIGKILL)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()
    time.sleep(0.2)
    with open(out, "rb") as f:  # cut short: no footer, the mcap reader wants recovery
        data = f.read()
    assert not data.endswith(b"\x89MCAP0\r\n")
    fixed = tmp_path / "fixed.mcap"
    assert main(["log", "recover", str(out), "-o", str(fixed)]) == 0
    with open(fixed, "rb") as f:
        reader = make_reader(f)
        ks = [json.loads(m.data)["cycle"] for _s, _c, m in
              reader.iter_messages(topics=["/gimbal/cycle"])]
        md = next(m for m in reader.iter_metadata() if m.name == "gimbal_rt").metadata
    assert md["kind"] == "test"
    assert ks == list(range(len(ks)))  # every chunk up to the cut, nothing missing between
    lost_s = (k_kill - ks[-1]) * 1e-3
    assert lost_s <= 1.0, f"lost {lost_s:.3f} s"
