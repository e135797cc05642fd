"""The part of a scenario file (DESIGN.md "Scenario file") that the drives' world needs.

Owns reading ``seed``, ``[initial] q`` and the ``[[fault]]`` entries into an
:class:`~drive_emulator.emulator.EmulatorConfig`. The rest of the file (goals, set-points,
sines, controller) belongs to the controller side and is checked there; here it is only
required to be of the documented kind, so a typo in a top-level key still fails, naming it.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

from drive_emulator.emulator import EmulatorConfig
from drive_emulator.sensors import SensorFault
from gimbal_rt.model.params import read_toml

__all__ = ["ScenarioError", "load_scenario", "config_from_scenario"]

TOP_LEVEL = {"name", "duration", "seed", "initial", "controller", "goal", "setpoint", "sine",
             "fault"}
FAULT_KEYS = {"axis", "sensor", "start", "end", "gain", "offset", "drift"}


class ScenarioError(ValueError):
    """The scenario file is unusable; the message names the file and key."""


def _num(where: str, v: Any) -> float:
    if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
        raise ScenarioError(f"{where}: expected a finite number, got {v!r}")
    return float(v)


def load_scenario(path: Path) -> dict[str, Any]:
    data = read_toml(path, ScenarioError)
    unknown = sorted(set(data) - TOP_LEVEL)
    if unknown:
        raise ScenarioError(f"scenario {path}: unknown key {unknown[0]!r}")
    return data


def config_from_scenario(path: Path, base: EmulatorConfig | None = None) -> EmulatorConfig:
    """``base`` (default config) with the scenario's seed, initial q and sensor faults."""
    data = load_scenario(path)
    cfg = base if base is not None else EmulatorConfig()
    seed = data.get("seed", cfg.seed)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise ScenarioError(f"scenario {path}: seed: expected an integer >= 0, got {seed!r}")
    q0 = cfg.q0
    initial = data.get("initial", {})
    if not isinstance(initial, dict):
        raise ScenarioError(f"scenario {path}: initial: expected a table")
    for key in initial:
        if key != "q":
            raise ScenarioError(f"scenario {path}: initial.{key}: unknown key")
    if "q" in initial:
        q = initial["q"]
        if not isinstance(q, list) or len(q) != 3:
            raise ScenarioError(f"scenario {path}: initial.q: expected 3 numbers, got {q!r}")
        q0 = (_num("initial.q", q[0]), _num("initial.q", q[1]), _num("initial.q", q[2]))
    faults = []
    entries = data.get("fault", [])
    if not isinstance(entries, list):
        raise ScenarioError(f"scenario {path}: fault: expected [[fault]] entries")
    for i, f in enumerate(entries):
        where = f"scenario {path}: fault[{i}]"
        if not isinstance(f, dict):
            raise ScenarioError(f"{where}: expected a table")
        unknown = sorted(set(f) - FAULT_KEYS)
        if unknown:
            raise ScenarioError(f"{where}.{unknown[0]}: unknown key")
        for key in ("axis", "sensor", "start", "end"):
            if key not in f:
                raise ScenarioError(f"{where}.{key}: missing")
        if isinstance(f["axis"], bool) or not isinstance(f["axis"], int):
            raise ScenarioError(f"{where}.axis: expected 1, 2 or 3, got {f['axis']!r}")
        if not isinstance(f["sensor"], str):
            raise ScenarioError(f"{where}.sensor: expected 'position' or 'velocity'")
        try:
            faults.append(SensorFault(
                axis=f["axis"], sensor=f["sensor"], start=_num(f"{where}.start", f["start"]),
                end=_num(f"{where}.end", f["end"]),
                gain=_num(f"{where}.gain", f.get("gain", 1.0)),
                offset=_num(f"{where}.offset", f.get("offset", 0.0)),
                drift=_num(f"{where}.drift", f.get("drift", 0.0))))
        except ValueError as exc:
            raise ScenarioError(f"{where}: {exc}") from None
    return replace(cfg, seed=seed, q0=q0, faults=tuple(faults))
