"""`log export --can`: the logged bus frames through python-can's writers, read back with
python-can's LogReader equal to the logged frames, stamped in wall time (the log's wall-clock
start, bracketed by time.time() read here around the run); an old log without it is exported
with its monotonic times and a note."""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import can
import pytest
from mcap.reader import make_reader

from gimbal_rt.cli import main
from gimbal_rt.log.simlog import run_scenario_logged
from gimbal_rt.sim.scenario import load_scenario

from helpers.logs import copy_log, short_scenario

SCENARIO = short_scenario("export-test", 0.2, "lpv", setpoint=(0.0, (0.1, 0.0, 0.0)))


_RUN: dict[str, float] = {}  # time.time() right before and after the run


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("export")
    (tmp / "s.toml").write_text(SCENARIO)
    out = tmp / "run.mcap"
    scenario = load_scenario(tmp / "s.toml")
    _RUN["before"] = time.time()
    run_scenario_logged(scenario, bus=True, out=out)
    _RUN["after"] = time.time()
    return out


def _metadata(path: Path) -> dict[str, str]:
    md: dict[str, str] = {}
    with open(path, "rb") as f:
        for m in make_reader(f).iter_metadata():
            if m.name == "gimbal_rt":
                md.update(m.metadata)
    return md


def _frames(path: Path) -> list[dict[str, Any]]:
    with open(path, "rb") as f:
        return [fr for _s, _c, m in make_reader(f).iter_messages(topics=["/can/frames"])
                for fr in json.loads(m.data)["frames"]]


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_export_round_trip(log: Path, tmp_path: Path, suffix: str) -> None:
    with open(log, "rb") as f:
        logged = [fr for _s, _c, m in make_reader(f).iter_messages(topics=["/can/frames"])
                  for fr in json.loads(m.data)["frames"]]
    assert len(logged) >= 7 * 200  # SYNC + 3 RPDO1 + 3 TPDO1 per cycle at least
    out = tmp_path / f"bus{suffix}"
    assert main(["log", "export", str(log), "--can", str(out)]) == 0
    back = list(can.LogReader(str(out)))
    assert len(back) == len(logged)
    t0, b0 = logged[0]["wall_t"], back[0].timestamp
    for a, b in zip(logged, back, strict=True):
        assert b.arbitration_id == a["id"]
        assert bytes(b.data) == bytes.fromhex(a["data"]) and b.dlc == a["dlc"]
        assert abs((b.timestamp - b0) - (a["wall_t"] - t0)) < 2e-5
        if suffix != ".log":  # candump -L has no direction
            assert b.is_rx == a["rx"]
    ids = {f["id"] for f in logged}
    assert {0x080, 0x181, 0x182, 0x183, 0x201, 0x202, 0x203} <= ids


def test_export_refuses_unknown_suffix(log: Path, tmp_path: Path,
                                       capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["log", "export", str(log), "--can", str(tmp_path / "x.txt")]) == 2
    assert "expected a file ending in .log, .asc, .blf" in capsys.readouterr().err


def _read_back(out: Path, monkeypatch: pytest.MonkeyPatch) -> list[can.Message]:
    if out.suffix != ".asc":
        return list(can.LogReader(str(out)))
    # absolute times: the Begin Triggerblock line plus the offsets; the header is UTC, which
    # python-can's reader takes as local time: read it in UTC
    monkeypatch.setenv("TZ", "UTC")
    time.tzset()
    try:
        return list(can.ASCReader(str(out), relative_timestamp=False))
    finally:
        monkeypatch.undo()
        time.tzset()


@pytest.mark.parametrize("suffix", [".log", ".asc", ".blf"])
def test_export_is_stamped_in_wall_time(log: Path, tmp_path: Path, suffix: str,
                                        monkeypatch: pytest.MonkeyPatch) -> None:
    md = _metadata(log)
    start = int(md["start_unix_ns"]) * 1e-9
    # the log's wall-clock start lies within the run, as time.time() saw it here
    assert _RUN["before"] <= start <= _RUN["after"]
    out = tmp_path / f"bus{suffix}"
    assert main(["log", "export", str(log), "--can", str(out)]) == 0
    back = _read_back(out, monkeypatch)
    first = back[0].timestamp
    assert abs(first - start) < 1.0
    assert _RUN["before"] - 1.0 <= first <= _RUN["after"]
    # every frame: the logged monotonic time moved by the metadata's clock pair (BLF's header
    # keeps the start to the millisecond)
    offset = (int(md["start_unix_ns"]) - int(md["start_monotonic_ns"])) * 1e-9
    logged = _frames(log)
    for a, b in zip(logged[::97], back[::97], strict=True):
        assert abs(b.timestamp - (float(a["wall_t"]) + offset)) < 2e-3


def test_asc_header_is_the_logs_start_in_utc(log: Path, tmp_path: Path) -> None:
    out = tmp_path / "bus.asc"
    assert main(["log", "export", str(log), "--can", str(out)]) == 0
    start = int(_metadata(log)["start_unix_ns"]) * 1e-9
    lines = out.read_text().splitlines()
    fmt = "%a %b %d %H:%M:%S.%f %Y"
    date = datetime.strptime(lines[0].removeprefix("date "), fmt).replace(tzinfo=UTC)
    trig = next(x for x in lines if x.startswith("Begin Triggerblock "))
    block = datetime.strptime(trig.removeprefix("Begin Triggerblock "), fmt).replace(tzinfo=UTC)
    assert abs(date.timestamp() - start) < 2e-3  # the header keeps milliseconds
    assert abs(block.timestamp() - start) < 1.0
    assert datetime.fromtimestamp(start, UTC).year >= 2024  # not 1970


def _copy_metadata_changed(src: Path, dst: Path,
                           change: Callable[[dict[str, str]], dict[str, str]]) -> None:
    """dst = src with every metadata record through ``change``."""
    copy_log(src, dst, metadata=change)


def test_old_log_exports_monotonic_with_a_note(log: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    old = tmp_path / "old.mcap"
    _copy_metadata_changed(log, old, lambda md: {
        k: v for k, v in md.items() if k not in ("start_unix_ns", "start_monotonic_ns")})
    out = tmp_path / "bus.log"
    assert main(["log", "export", str(old), "--can", str(out)]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no wall-clock start" in err[0] and "monotonic" in err[0]
    logged = _frames(old)
    back = list(can.LogReader(str(out)))
    assert len(back) == len(logged)
    assert abs(back[0].timestamp - float(logged[0]["wall_t"])) < 2e-5


def test_asc_milliseconds_under_100_read_back(log: Path, tmp_path: Path,
                                              monkeypatch: pytest.MonkeyPatch) -> None:
    """A start at 51 ms past the second (both clocks moved alike: the frames keep their wall
    times) is written ".051" and read back so by python-can's reader."""
    md = _metadata(log)
    unix, mono = int(md["start_unix_ns"]), int(md["start_monotonic_ns"])
    shift = (unix // 10**9 * 10**9 + 51_000_000) - unix

    def change(m: dict[str, str]) -> dict[str, str]:
        return {**m, "start_unix_ns": str(unix + shift), "start_monotonic_ns": str(mono + shift)}

    moved = tmp_path / "moved.mcap"
    _copy_metadata_changed(log, moved, change)
    out = tmp_path / "bus.asc"
    assert main(["log", "export", str(moved), "--can", str(out)]) == 0
    assert out.read_text().splitlines()[0].endswith(
        datetime.fromtimestamp((unix + shift) * 1e-9, UTC).strftime("%H:%M:%S.051 %Y"))
    first = _read_back(out, monkeypatch)[0].timestamp
    expect = float(_frames(log)[0]["wall_t"]) + (unix - mono) * 1e-9
    assert abs(first - expect) < 2e-3
