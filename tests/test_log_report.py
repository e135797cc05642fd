"""`gimbal-rt report`: one static page, rendered in headless Chromium (loopback only) with a
screenshot taken here; every plot present and non-empty; a log with faults has fault panels.
A log flooded with 10,000 noise events still lists every goal, stop and reset, and counts the
noise by kind; torque panels of small torques are scaled to them (axis range read from the
page, the torques from the log with mcap's reader)."""

from __future__ import annotations

import base64
import html
import json
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from gimbal_rt.cli import main

from helpers.logs import copy_log, short_scenario

SCENARIO = short_scenario("report-test", 1.0, "lpv-ftc", goal=((1.0, 1.0, 0.3), 0.8),
                          fault={"axis": 1, "sensor": "position", "start": 0.3, "end": 0.8,
                                 "gain": 0.7})

CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("report")
    (tmp / "s.toml").write_text(SCENARIO)
    log = tmp / "run.mcap"
    assert main(["sim", str(tmp / "s.toml"), "--bus", "none", "--out", str(log)]) == 0
    return log


@pytest.fixture(scope="module")
def page(run: Path) -> Path:
    assert main(["report", str(run), "--out", str(run.parent / "rep")]) == 0
    return run.parent / "rep" / "index.html"


def test_every_plot_is_inline_and_non_empty(page: Path) -> None:
    text = page.read_text()
    assert "http://" not in text and "https://" not in text and "<script" not in text
    imgs = dict(re.findall(r"<img id='plot-(\w+)'[^>]*src='data:image/png;base64,([^']+)'",
                           text))
    assert set(imgs) == {"tracking", "torques", "pointing", "faults", "timing"}
    for name, b64 in imgs.items():
        png = base64.b64decode(b64)
        assert png.startswith(b"\x89PNG") and len(png) > 10_000, name
    assert "<table id='events'>" in text and "goal_accepted" in text
    assert "injected faults</th><td>1<" in text


def test_report_renders_in_headless_chromium(page: Path, tmp_path: Path) -> None:
    assert shutil.which(CHROMIUM), "chromium missing: apt-get install -y chromium"
    shot = tmp_path / "shot.png"
    with tempfile.TemporaryDirectory() as profile:
        subprocess.run([CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu",
                        "--disable-quic", "--no-first-run", "--disable-background-networking",
                        "--disable-component-update", "--disable-sync",
                        f"--user-data-dir={profile}", f"--screenshot={shot}",
                        "--window-size=1400,3000", page.resolve().as_uri()],
                       check=True, capture_output=True, timeout=120)
    assert shot.stat().st_size > 50_000
    import matplotlib.image as mpimg

    img = mpimg.imread(shot)
    assert img.shape[:2] == (3000, 1400)
    # Not a blank page: plots put ink over a good part of it.
    ink = float(np.mean(img[..., :3].mean(axis=2) < 0.9))
    assert ink > 0.02, ink


def _event(k: int, kind: str, data: dict[str, object]) -> bytes:
    return json.dumps({"cycle": k, "t": k * 1e-3, "kind": kind, "data": data}).encode()


def _count(log: Path, topic: str, kind: str) -> int:
    with open(log, "rb") as f:
        return sum(1 for _s, _c, m in make_reader(f).iter_messages(topics=[topic])
                   if json.loads(m.data)["kind"] == kind)


# What matters, planted among the noise: (cycle, channel, kind, data with a unique mark)
PLANTED = [(120, "/gimbal/goal", "goal_accepted", {"id": "mark-goal-a", "target": [1, 0, 0]}),
           (300, "/gimbal/goal", "goal_replaced", {"id": "mark-goal-a", "by": "mark-goal-b"}),
           (310, "/gimbal/goal", "goal_refused", {"id": "mark-goal-c", "error": "tilt"}),
           (450, "/gimbal/events", "quick_stop", {"cause": "mark-stop-1"}),
           (460, "/gimbal/events", "state", {"from": "running", "to": "quick_stop",
                                             "cause": "mark-state-1"}),
           (700, "/gimbal/goal", "command", {"command": "fault_reset", "ok": True,
                                             "error": "mark-cmd-1"}),
           (701, "/gimbal/events", "fault_reset", {"mark": "mark-reset-1"}),
           (702, "/gimbal/events", "enabled", {"mark": "mark-enabled-1"}),
           (900, "/gimbal/goal", "goal_reached", {"id": "mark-goal-b", "error_deg": 0.01})]
NOISE = 10_000


@pytest.fixture(scope="module")
def noisy(run: Path) -> tuple[Path, str]:
    log = run.parent / "noisy.mcap"
    extra = [("/gimbal/events", k * 1_000_000, _event(k, kind, data))
             for k, _topic, kind, data in PLANTED if _topic == "/gimbal/events"]
    extra += [("/gimbal/goal", k * 1_000_000, _event(k, kind, data))
              for k, _topic, kind, data in PLANTED if _topic == "/gimbal/goal"]
    extra += [("/gimbal/events", (i % 1000) * 1_000_000, _event(
        i % 1000, "bridged", {"axis": 1 + i % 3, "phase": "start", "count": i}))
        for i in range(NOISE)]
    copy_log(run, log, extra=extra)
    assert main(["report", str(log), "--out", str(run.parent / "noisy-rep")]) == 0
    return log, (run.parent / "noisy-rep" / "index.html").read_text()


def _table(text: str, tid: str) -> str:
    start = text.index(f"<table id='{tid}'>")
    return text[start:text.index("</table>", start)]


def test_noise_does_not_hide_what_mattered(noisy: tuple[Path, str]) -> None:
    log, text = noisy
    listed = _table(text, "events")
    where = []
    for _k, _topic, kind, data in PLANTED:
        mark = next(str(v) for v in data.values() if str(v).startswith("mark-"))
        row = next((r for r in listed.split("<tr>") if html.escape(mark) in r
                    and f"<td>{kind}</td>" in r), None)
        assert row is not None, (kind, mark)
        where.append(listed.index(row))
    assert where == sorted(where)  # in time order
    assert "<td>bridged</td>" not in listed  # the noise is counted, not listed
    kinds = _table(text, "event-kinds")
    n_bridged = _count(log, "/gimbal/events", "bridged")
    assert n_bridged >= NOISE
    assert re.search(rf"<tr><td>bridged</td><td>{n_bridged}</td><td>0\.000</td>"
                     rf"<td>0\.999</td><td>counted only</td></tr>", kinds), kinds[:2000]
    for kind in {p[2] for p in PLANTED}:
        assert f"<tr><td>{kind}</td>" in kinds


def _scaled_log(run: Path, name: str, factor: float) -> Path:
    def edit(topic: str, data: bytes) -> bytes:
        if topic != "/gimbal/cycle":
            return data
        obj = json.loads(data)
        obj["tau"] = [x * factor for x in obj["tau"]]
        return json.dumps(obj).encode()

    out = run.parent / name
    copy_log(run, out, edit)
    return out


def _torque_ylim(text: str) -> list[list[float]]:
    m = re.search(r"<img id='plot-torques'[^>]* data-ylim='([^']+)'", text)
    assert m is not None
    return json.loads(html.unescape(m.group(1)))  # type: ignore[no-any-return]


def test_small_torques_are_scaled_to_the_data(run: Path) -> None:
    log = _scaled_log(run, "small-tau.mcap", 0.01)
    with open(log, "rb") as f:
        taus = np.array([json.loads(m.data)["tau"] for _s, _c, m in
                         make_reader(f).iter_messages(topics=["/gimbal/cycle"])])
    peak = np.abs(taus).max(axis=0)
    assert 0 < peak.max() < 1.0, peak  # the case: torques under 1 N m
    assert main(["report", str(log), "--out", str(run.parent / "small-rep")]) == 0
    text = (run.parent / "small-rep" / "index.html").read_text()
    ylim = _torque_ylim(text)
    for i in range(3):
        lo, hi = ylim[i]
        assert lo == -hi and peak[i] <= hi <= 3 * max(peak[i], 1e-3), (i, ylim[i], peak[i])
    # the limit (8.3 N m here, far out of view) is noted, not drawn
    assert text.count("off scale") >= 3


def test_zero_torques_get_a_finite_range(run: Path) -> None:
    log = _scaled_log(run, "zero-tau.mcap", 0.0)
    assert main(["report", str(log), "--out", str(run.parent / "zero-rep")]) == 0
    ylim = _torque_ylim((run.parent / "zero-rep" / "index.html").read_text())
    for lo, hi in ylim:
        assert lo == -hi and 0 < hi <= 0.01
