"""The shipped generated model code is exactly what a fresh symbolic derivation produces."""

from gimbal_rt.model import derive


def test_generated_code_equals_fresh_derivation() -> None:
    assert derive.GENERATED.read_text() == derive.generate()


def test_check_mode_reports_stale_file(tmp_path, monkeypatch) -> None:  # type: ignore[no-untyped-def]
    stale = tmp_path / "_generated.py"
    stale.write_text(derive.GENERATED.read_text().replace("k0", "k_0", 1))
    monkeypatch.setattr(derive, "GENERATED", stale)
    assert derive.main(["--check"]) == 1
