"""``gimbal-rt identify --report DIR`` (and with ``--from LOG``): the page is written with each
panel named, and its H1 estimates at the excited lines match the plant's linearised joint
response, computed here from the plant's own parameters (not from the fit).

The run is the busless model on the nominal plant (no Coulomb or static friction: the
linearised model is then the plant's exact small-signal response) at 40 s of gimbal time:
the shortest whose multisine segments hold the 3 two-second windows an H1 estimate averages
(at 20 s they hold one, whose coherence is 1 by definition). Margins: the H1 estimate within
10 % in magnitude and 8 degrees in phase of the expected response where the coherence is
above 0.9 (measured here: at most 5 % and 5 degrees, the largest on the held-out operating
point's highest lines); the identified model's response within 2 % of it (measured: 0.03 %).
"""

from __future__ import annotations

import json
import math
from html.parser import HTMLParser
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from gimbal_rt.cli import main
from gimbal_rt.model import default_params
from gimbal_rt.model import dynamics as dyn
from gimbal_rt.model.params import GimbalParams

# the excitation's PD loop on the joints not excited at a line (ExcitationConfig's defaults,
# written out: the expected response must not come from the code under test)
KP = (10.0, 15.0, 5.0)
KD = (1.0, 1.0, 0.3)
DT = 1e-3


class _Page(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.imgs: dict[str, dict[str, str]] = {}
        self.headings: list[str] = []
        self._in_h2 = False

    def handle_starttag(self, tag: str, attrs: list[tuple[str, str | None]]) -> None:
        a = {k: v or "" for k, v in attrs}
        if tag == "img" and "id" in a:
            self.imgs[a["id"]] = a
        self._in_h2 = tag == "h2"

    def handle_data(self, data: str) -> None:
        if self._in_h2:
            self.headings.append(data)
            self._in_h2 = False


def _page(d: Path) -> _Page:
    text = (d / "index.html").read_text()
    assert "<script" not in text and "http" not in text  # self-contained
    p = _Page()
    p.feed(text)
    return p


def _expected(p: GimbalParams, q0: np.ndarray, f: float, axis: int) -> complex:
    """Position over torque of joint ``axis`` at ``f`` Hz, linearised at rest at ``q0``: mass
    matrix, viscous friction, gravity stiffness (central differences of the model's gravity
    torque), the other joints under the PD loop, and the torque acting 1.5 cycles after it
    was computed (the middle of the cycle after the SYNC it was computed at)."""
    s = 2j * math.pi * f
    lag = complex(np.exp(-1.5 * DT * s))
    h = 1e-5
    stiff = np.column_stack([
        (np.asarray(dyn.gravity_torque(q0 + h * e, p)) - np.asarray(dyn.gravity_torque(
            q0 - h * e, p))) / (2 * h) for e in np.eye(3)])
    z = (np.asarray(dyn.mass_matrix(q0, p)) * s**2 + np.diag(p.viscous_axes) * s + stiff
         ).astype(complex)
    for j in range(3):
        if j != axis:
            z[j, j] += (KP[j] + KD[j] * s) * lag
    return complex(lag * np.linalg.inv(z)[axis, axis])


def _check_bode(entries: list[dict[str, Any]]) -> int:
    true = default_params()
    compared = 0
    for b in entries:
        axis = int(b["axis"]) - 1
        q0 = np.array(b["q0"])
        for f, h1, coh, ident in zip(b["f"], b["h1"], b["coherence"], b["identified"],
                                     strict=True):
            if coh <= 0.9:
                continue
            g = _expected(true, q0, f, axis)
            r = complex(*h1) / g
            assert abs(abs(r) - 1.0) < 0.10, (b["axis"], f, abs(r))
            assert abs(math.degrees(np.angle(r))) < 8.0, (b["axis"], f, np.angle(r))
            assert abs(complex(*ident) / g - 1.0) < 0.02, (b["axis"], f)
            compared += 1
    return compared


@pytest.mark.slow
def test_report_page_and_its_frequency_response(tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    log, rep = tmp_path / "run.mcap", tmp_path / "report"
    assert main(["identify", "--out", str(tmp_path / "p.toml"), "--bus", "none",
                 "--duration", "40", "--log", str(log), "--report", str(rep)]) == 0
    out, _ = capsys.readouterr()
    assert f"wrote {rep / 'index.html'}" in out
    page = _page(rep)
    assert {"plot-holdout", "plot-friction", "plot-bode"} <= set(page.imgs)
    heads = " | ".join(page.headings)
    for name in ("Measured against predicted torque", "Friction curve per axis",
                 "Frequency response per axis (Bode, H1 estimate, coherence)"):
        assert name in heads, heads
    entries = json.loads(page.imgs["plot-bode"]["data-bode"])
    # 4 multisine segments (3 fitted, 1 held out) x 3 axes, each with its 6 or 7 lines
    assert len(entries) == 12 and {e["axis"] for e in entries} == {1, 2, 3}
    lines = sum(len(e["f"]) for e in entries)
    compared = _check_bode(entries)
    assert compared >= 0.9 * lines, (compared, lines)
    # a friction point per sweep: on the nominal plant (viscous 1 N m s/rad, no Coulomb) the
    # friction torque is the speed (in N m), within 0.001 N m (measured: 0.00025)
    pts = json.loads(page.imgs["plot-friction"]["data-points"])
    assert {p[0] for p in pts} == {1, 2, 3}
    for _, v, t in pts:
        assert abs(t - 1.0 * v) < 0.001, (v, t)

    # the refit of the log writes the same page's figures
    rep2 = tmp_path / "again"
    assert main(["identify", "--from", str(log), "--out", str(tmp_path / "q.toml"),
                 "--report", str(rep2)]) == 0
    again = _page(rep2)
    assert json.loads(again.imgs["plot-bode"]["data-bode"]) == entries
    assert json.loads(again.imgs["plot-friction"]["data-points"]) == pts


def test_report_folder_that_is_a_file_is_refused(tmp_path: Path,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "file"
    bad.write_text("x")
    code = main(["identify", "--out", str(tmp_path / "p.toml"), "--bus", "none",
                 "--duration", "20", "--report", str(bad)])
    _, err = capsys.readouterr()
    assert code == 2
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "--report" in lines[0] and "Traceback" not in err
    assert not (tmp_path / "p.toml").exists() and bad.read_text() == "x"
