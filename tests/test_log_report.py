"""`gimbal-rt report`: one static page, rendered in headless Chromium (loopback only) with a
screenshot taken here; every plot present and non-empty; a log with faults has fault panels."""

from __future__ import annotations

import base64
import re
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np
import pytest

from gimbal_rt.cli import main

from helpers.logs import short_scenario

SCENARIO = short_scenario("report-test", 1.0, "lpv-ftc", goal=((1.0, 1.0, 0.3), 0.8),
                          fault={"axis": 1, "sensor": "position", "start": 0.3, "end": 0.8,
                                 "gain": 0.7})

CHROMIUM = "/usr/bin/chromium"


@pytest.fixture(scope="module")
def page(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("report")
    (tmp / "s.toml").write_text(SCENARIO)
    log = tmp / "run.mcap"
    assert main(["sim", str(tmp / "s.toml"), "--bus", "none", "--out", str(log)]) == 0
    assert main(["report", str(log), "--out", str(tmp / "rep")]) == 0
    return tmp / "rep" / "index.html"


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
