"""`log export --can`: the logged bus frames through python-can's writers, read back with
python-can's LogReader equal to the logged frames."""

from __future__ import annotations

import json
from pathlib import Path

import can
import pytest
from mcap.reader import make_reader

from gimbal_rt.cli import main
from gimbal_rt.log.simlog import run_scenario_logged
from gimbal_rt.sim.scenario import load_scenario

from helpers.logs import short_scenario

SCENARIO = short_scenario("export-test", 0.2, "lpv", setpoint=(0.0, (0.1, 0.0, 0.0)))


@pytest.fixture(scope="module")
def log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    tmp = tmp_path_factory.mktemp("export")
    (tmp / "s.toml").write_text(SCENARIO)
    out = tmp / "run.mcap"
    run_scenario_logged(load_scenario(tmp / "s.toml"), bus=True, out=out)
    return out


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
