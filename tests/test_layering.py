"""The layers of docs/design.md "Architecture", enforced.

import-linter (the contracts in pyproject.toml ``[tool.importlinter]``) checks the import graph
of gimbal_rt, drive_emulator and protocol, function-level imports included; an AST scan of our
own checks that no private name (``_x``, or a module ``_x``) is imported across packages. Each
check is also run once on a copy of the tree with violations put back, so that it is shown to
fail when it should.
"""

from __future__ import annotations

import ast
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path
from typing import Any

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("gimbal_rt", "drive_emulator", "protocol")
LINT = Path(sys.executable).with_name("lint-imports")


def _lint(root: Path) -> subprocess.CompletedProcess[str]:
    env = {**os.environ, "PYTHONPATH": str(root)}  # the copy's packages before the installed
    return subprocess.run([str(LINT), "--no-cache", "--no-logo", str(root / "pyproject.toml")],
                          cwd=root, env=env, capture_output=True, text=True, timeout=120)


def _contracts() -> dict[str, dict[str, Any]]:
    cfg = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]
    return {c["id"]: c for c in cfg["contracts"]}


def _children(pkg: Path) -> set[str]:
    """The modules and packages directly in ``pkg`` (a folder), by name."""
    return {p.stem for p in pkg.iterdir()
            if (p.suffix == ".py" and p.stem != "__init__")
            or (p.is_dir() and (p / "__init__.py").exists())}


def test_contracts_kept() -> None:
    r = _lint(ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "0 broken" in r.stdout


def test_every_module_has_its_place() -> None:
    """A new module or package cannot slip past the contracts unlisted."""
    c = _contracts()
    layered = {m.strip() for layer in c["layers"]["layers"]
               for m in layer.replace(":", "|").split("|")}
    top = _children(ROOT / "gimbal_rt")
    service = {f"service.{m}" for m in _children(ROOT / "gimbal_rt" / "service")}
    assert (top - {"service"}) | service == layered, "every module of gimbal_rt in a layer"
    everything = {f"gimbal_rt.{m}" for m in top}
    assert set(c["drive-emulator"]["forbidden_modules"]) == everything - {"gimbal_rt.model"}
    assert set(c["emulator-only-in-sim"]["source_modules"]) == everything - {"gimbal_rt.sim"}


# One violation per rule of docs/design.md "Architecture", put back into a copy of the tree:
# (module file, the import added, the contract that must break).
VIOLATIONS = [
    ("gimbal_rt/log/replay.py", "from gimbal_rt.service.service import Service", "layers"),
    ("gimbal_rt/sim/cli.py", "from gimbal_rt.cli import main", "layers"),
    ("gimbal_rt/demo.py", "from gimbal_rt.cli import main", "layers"),
    ("gimbal_rt/cycle/cycle.py", "from gimbal_rt.sim.runner import SimRunner", "layers"),
    ("gimbal_rt/cycle/spec.py", "import can", "cycle-no-bus"),
    ("protocol/pdo.py", "from gimbal_rt.model import params", "protocol"),
    ("drive_emulator/drive.py", "from gimbal_rt.sim.scenario import Scenario",
     "drive-emulator"),
    ("gimbal_rt/fieldbus/master.py", "import drive_emulator.drive", "emulator-only-in-sim"),
]


def test_contracts_break_on_a_violation(tmp_path: Path) -> None:
    for pkg in PACKAGES:
        shutil.copytree(ROOT / pkg, tmp_path / pkg,
                        ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    for path, line, _ in VIOLATIONS:
        f = tmp_path / path
        f.write_text(f.read_text() + f"\n{line}  # noqa\n")
    r = _lint(tmp_path)
    assert r.returncode == 1, r.stdout + r.stderr
    names = {cid: str(c["name"]) for cid, c in _contracts().items()}
    for path, _, cid in VIOLATIONS:
        assert f"{names[cid]} BROKEN" in " ".join(r.stdout.split()), (cid, r.stdout)
        module = path.removesuffix(".py").replace("/", ".")
        assert module in r.stdout, (module, r.stdout)


def _package_of(module: str, is_package: bool) -> str:
    return module if is_package else module.rpartition(".")[0]


def _module_info(path: Path) -> tuple[str, bool]:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    is_package = parts[-1] == "__init__"
    if is_package:
        parts.pop()
    return ".".join(parts), is_package


def _is_package(module: str) -> bool:
    return (ROOT / module.replace(".", "/") / "__init__.py").exists()


def private_imports(source: str, module: str, is_package: bool) -> list[str]:
    """The private names (``_x``) and private modules that ``source`` (the text of
    ``module``) imports from another package of ours, as "line: what"."""
    here = _package_of(module, is_package)
    out: list[str] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = here.split(".")[:len(here.split(".")) - node.level + 1]
                src = ".".join(base + ([node.module] if node.module else []))
            else:
                src = node.module or ""
            if src.split(".")[0] not in PACKAGES:
                continue
            owner = src if _is_package(src) else src.rpartition(".")[0]
            for a in node.names:
                private = a.name.startswith("_") or any(
                    c.startswith("_") and not c.startswith("__") for c in src.split("."))
                if private and owner != here:
                    out.append(f"{node.lineno}: from {src} import {a.name}")
        elif isinstance(node, ast.Import):
            for a in node.names:
                parts = a.name.split(".")
                if parts[0] in PACKAGES and ".".join(parts[:-1]) != here and any(
                        c.startswith("_") and not c.startswith("__") for c in parts):
                    out.append(f"{node.lineno}: import {a.name}")
    return out


def test_no_private_name_across_packages() -> None:
    found = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            module, is_package = _module_info(path)
            found += [f"{path.relative_to(ROOT)}:{hit}"
                      for hit in private_imports(path.read_text(), module, is_package)]
    assert found == [], "private names imported across packages:\n" + "\n".join(found)


@pytest.mark.parametrize("source, module, hits", [
    ("from gimbal_rt.sim.runner import _bus", "gimbal_rt.log.simlog", 1),
    ("from gimbal_rt.model import _generated as gen", "gimbal_rt.planner.feedforward", 1),
    ("from gimbal_rt.model._generated import mass_matrix", "gimbal_rt.ftc.pipeline", 1),
    ("import gimbal_rt.model._generated", "gimbal_rt.ftc.pipeline", 1),
    ("def f():\n    from ..sim.summary import _json_default", "gimbal_rt.log.simlog", 1),
    # inside one package, private names are the package's own business
    ("from gimbal_rt.model import _generated as gen", "gimbal_rt.model.dynamics", 0),
    ("from .clock import _why", "gimbal_rt.cycle.gate", 0),
    ("from gimbal_rt.sim.runner import bus_kind", "gimbal_rt.log.simlog", 0),
])
def test_private_scan_sees_a_private_import(source: str, module: str, hits: int) -> None:
    assert len(private_imports(source, module, False)) == hits
