"""The open-loop study command writes its plots and numbers (thesis Fig 2.3-2.5, 3.1, 3.4)."""

from __future__ import annotations

import json
from pathlib import Path

from gimbal_rt.cli import main


def test_openloop_command_writes_report(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    assert main(["openloop", "--out", str(tmp_path), "--duration", "1.5"]) == 0
    numbers = json.loads((tmp_path / "openloop.json").read_text())
    assert {p.name for p in tmp_path.glob("*.png")} == {
        "fig2_3_sine_position.png", "fig2_4_sine_velocity.png", "fig2_5_constant_velocity.png",
        "fig3_1_3_4_link2_models.png"}
    diff = numbers["link2_velocity_vs_full"]
    assert 0 < diff["simplified"]["rms_rad_s"] < 0.05
    # link 3 settles at tau / f_v within a few time constants (1.86 ms)
    assert abs(numbers["constant_torque"]["qd_final_rad_s"][2] - 0.05) < 1e-3
    assert "open-loop study written to" in capsys.readouterr().out


def test_openloop_rejects_bad_duration(capsys) -> None:  # type: ignore[no-untyped-def]
    for bad in ("-1", "0", "1e5", "nan"):
        assert main(["openloop", "--duration", bad, "--out", "/nonexistent/never"]) == 2
        err = capsys.readouterr().err
        assert "--duration: must be in (0, 600] s" in err and err.count("\n") == 1


def test_openloop_refuses_an_unusable_out_before_the_study(tmp_path, capsys) -> None:  # type: ignore[no-untyped-def]
    f = tmp_path / "file"
    f.write_text("x")
    assert main(["openloop", "--out", str(f)]) == 2
    assert f"--out {f}: not a folder" in capsys.readouterr().err
    assert f.read_text() == "x"  # nothing written
