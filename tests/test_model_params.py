"""Parameter files: the shipped one loads; every malformed one is refused naming the key."""

from __future__ import annotations

import tomllib
from importlib import resources
from pathlib import Path

import pytest

from gimbal_rt.model import ParamsError, default_params, load_params

SHIPPED = resources.files("gimbal_rt.data").joinpath("gimbal_params.toml").read_text()


def test_shipped_parameters() -> None:
    p = default_params()
    assert p.link1.mass == 2.4292  # Table 2.2 (see the data file for why not 2.492)
    assert p.link2.com == (-0.00631, 0.0, -0.07338)
    assert p.viscous == 1.0 and p.gravity == 9.81
    assert len(p.hash) == 16


def _write(tmp_path: Path, text: str) -> Path:
    f = tmp_path / "p.toml"
    f.write_text(text)
    return f


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda s: s.replace("mass = 1.624", 'mass = "heavy"'), "link2.mass: expected a number"),
        (lambda s: s.replace("mass = 1.624", "mass = -1.624"), "link2.mass: must be > 0"),
        (lambda s: s.replace("mass = 1.624", "masse = 1.624"), "link2: unknown key(s) masse"),
        (lambda s: s.replace("viscous = 1.0", "viscous = nan"), "friction.viscous: must be"),
        (lambda s: s.replace("com = [0.0, 0.0, 0.031]", "com = [0.0, 0.031]"), "link3.com"),
        (lambda s: s.replace("[environment]", "[environ]"), "unknown key(s) environ"),
        (lambda s: s.replace("izz = 0.0018648", "izz = 0.01"), "triangle inequality"),
        (lambda s: s + "\n[extra]\n", "unknown key(s) extra"),
        (lambda s: s.replace("[link1]", "[link1"), "not valid TOML"),
    ],
)
def test_bad_parameter_files_are_refused(tmp_path: Path, edit, message: str) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ParamsError, match=message.replace("(", r"\(").replace(")", r"\)")
                       .replace("[", r"\[")):
        load_params(_write(tmp_path, edit(SHIPPED)))


def test_missing_file(tmp_path: Path) -> None:
    with pytest.raises(ParamsError, match="cannot read"):
        load_params(tmp_path / "nope.toml")


def test_hash_changes_with_any_value(tmp_path: Path) -> None:
    text = SHIPPED.replace("iyy = 0.0006552", "iyy = 0.0006553")
    assert tomllib.loads(text) != tomllib.loads(SHIPPED)
    assert load_params(_write(tmp_path, text)).hash != default_params().hash
    assert load_params(_write(tmp_path, SHIPPED)).hash == default_params().hash


def test_oversized_or_endless_files_are_refused_before_parsing(tmp_path: Path) -> None:
    # A valid document padded past the 1 MiB bound: refused for its size, not parsed.
    big = _write(tmp_path, SHIPPED + "#" + "x" * (1 << 20) + "\n")
    with pytest.raises(ParamsError, match=r"p\.toml: larger than 1048576 bytes"):
        load_params(big)
    # An endless source reads at most the bound plus one byte, then refuses.
    with pytest.raises(ParamsError, match="larger than"):
        load_params("/dev/zero")
    assert load_params(_write(tmp_path, SHIPPED)).hash == default_params().hash


def test_oversized_scenario_is_one_line_exit_2(tmp_path: Path) -> None:
    import subprocess
    import sys
    f = tmp_path / "huge.toml"
    f.write_text('name = "x"\nduration = 1.0\n#' + "y" * (2 << 20) + "\n")
    r = subprocess.run([sys.executable, "-m", "gimbal_rt.cli", "sim", str(f), "--bus", "none"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "huge.toml" in lines[0] and "larger than" in lines[0], r.stderr
