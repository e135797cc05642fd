"""Scenario files (docs/design.md "Scenario file"): parsing and validation, before anything runs.

The one reader of the scenario format: ``gimbal-rt sim`` and ``drive-emulator --scenario``
(which takes from it what concerns the drives: seed, initial state, sensors, faults) both read
scenarios here. Layering: drive_emulator may use protocol and gimbal_rt.model; its command line
(drive_emulator/cli.py) may also import gimbal_rt.sim.scenario, the one reader of the scenario
format. So this module imports nothing of drive_emulator but its sensor model's config types.

Owns :class:`Scenario` and :func:`load_scenario` / :func:`scenario_from_dict`. Every key is
checked: unknown keys, wrong types and impossible values raise :class:`ScenarioError`, whose
message names the file and the key (``fault[2].gain: ...``). Goals are validated by the
planner's own :func:`gimbal_rt.planner.validate_goal` (imported only when a scenario has goals).
Must not run anything.

Beyond the basic keys (all optional, defaults in brackets):
- ``[controller]``: ``torque_limit`` (N m, one number or three [8.3]); ``feedforward`` (track a
  smooth reference: add the model torque of the reference, gimbal_rt.planner.FeedForward, and
  let the reference into the P and D terms [true with [[goal]]s, else false]; not with
  [[setpoint]] steps);
  ``bumpless`` [true]; ``region_hysteresis`` (rad [0.001]); ``anti_windup`` [true]; ``gains``
  (gains file, relative to the scenario [the shipped gains]); ``delay_cycles`` [gains' value];
- ``[ftc]``: ``open_loop`` (estimate from the faulty sensors while the controller gets the
  fault-free ones, thesis Table 5.1 [false]) and any field of gimbal_rt.ftc.FtcConfig
  (``estimator`` "rls" | "pinv", ``compensate``, ``memory``, ``grace``, thresholds, ...);
- ``[sensors]``: any field of drive_emulator.sensors.SensorConfig (resolutions, noise);
- ``[initial] qd`` (rad/s [0, 0, 0]); ``[[sine]] phase`` (rad [0]); ``[[fault]] end`` may be
  left out (the fault lasts to the end of the run);
- ``[planner]``: any field of gimbal_rt.planner.PlannerConfig (checked by it);
- ``[plant] file``: the plant's parameter file (gimbal_rt.model.load_params' format, relative
  to the scenario), loaded and checked here: what the simulated gimbal (busless model or
  emulated drives) is, apart from the model the controller believes [the shipped parameters].
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from drive_emulator.sensors import SensorConfig, SensorFault
from gimbal_rt.control.controller import ControllerConfig
from gimbal_rt.control.ipd import FHA_MAX_TORQUE_NM, IpdConfig
from gimbal_rt.ftc.pipeline import FtcConfig
from gimbal_rt.model.params import GimbalParams, ParamsError, load_params, read_toml

__all__ = ["Scenario", "ScenarioError", "Setpoint", "Sine", "GoalEvent", "load_scenario",
           "scenario_from_dict", "with_plant", "MODES"]

MODES = ("lpv", "lpv-ftc", "drive-pid")
DT = 1e-3
MAX_DURATION = 1e5  # s; longer runs are a typo, not an experiment


class ScenarioError(ValueError):
    """A scenario file is malformed; the message names the file and the key."""


@dataclass(frozen=True)
class Setpoint:
    at: float
    q: tuple[float, float, float]


@dataclass(frozen=True)
class Sine:
    axis: int
    amplitude: float
    period: float
    start: float
    end: float
    phase: float = 0.0


@dataclass(frozen=True)
class GoalEvent:
    at: float
    fields: Mapping[str, Any]  # the goal without ``at``, as validate_goal takes it


@dataclass(frozen=True)
class Scenario:
    """A validated scenario."""

    name: str
    duration: float
    seed: int
    q0: tuple[float, float, float]
    qd0: tuple[float, float, float]
    mode: str
    controller: ControllerConfig
    sensors: SensorConfig
    feedforward: bool = False
    gains_path: str | None = None
    setpoints: tuple[Setpoint, ...] = ()
    sines: tuple[Sine, ...] = ()
    faults: tuple[SensorFault, ...] = ()
    goals: tuple[GoalEvent, ...] = ()
    planner: Mapping[str, Any] = field(default_factory=dict)
    source: str = "scenario"
    #: The simulated plant's parameters (``[plant] file``); None: the shipped ones.
    plant: GimbalParams | None = None
    plant_path: str | None = None

    @property
    def cycles(self) -> int:
        return round(self.duration / DT)

    @property
    def gains_file(self) -> Path | None:
        """``[controller] gains`` resolved against the scenario's folder (None: shipped gains)."""
        if self.gains_path is None:
            return None
        p = Path(self.gains_path)
        return p if p.is_absolute() else Path(self.source).parent / p


# ---------------------------------------------------------------------------- helpers


class _Ctx:
    def __init__(self, source: str) -> None:
        self.source = source

    def err(self, key: str, msg: str) -> ScenarioError:
        return ScenarioError(f"{self.source}: {key}: {msg}")

    def table(self, data: Any, key: str) -> dict[str, Any]:
        if not isinstance(data, dict):
            raise self.err(key, f"expected a table, got {type(data).__name__}")
        return data

    def known(self, table: Mapping[str, Any], allowed: tuple[str, ...], where: str) -> None:
        unknown = sorted(set(table) - set(allowed))
        if unknown:
            w = f"{where}." if where else ""
            raise self.err(f"{w}{unknown[0]}", f"unknown key (allowed here: "
                           f"{', '.join(allowed)})")

    def num(self, table: Mapping[str, Any], key: str, where: str, default: float | None = None,
            lo: float = -math.inf, hi: float = math.inf, lo_open: bool = False) -> float:
        name = f"{where}.{key}" if where else key
        if key not in table:
            if default is None:
                raise self.err(name, "missing (required)")
            return default
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, int | float):
            raise self.err(name, f"expected a number, got {type(v).__name__} {v!r}")
        f = float(v)
        if not math.isfinite(f):
            raise self.err(name, f"must be finite, got {f}")
        if f < lo or (lo_open and f == lo) or f > hi:
            lo_s = "(" if lo_open else "["
            raise self.err(name, f"{f:g} is out of range {lo_s}{lo:g}, {hi:g}]")
        return f

    def integer(self, table: Mapping[str, Any], key: str, where: str, default: int,
                lo: int, hi: int) -> int:
        name = f"{where}.{key}" if where else key
        if key not in table:
            return default
        v = table[key]
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.err(name, f"expected an integer, got {type(v).__name__} {v!r}")
        if not lo <= v <= hi:
            raise self.err(name, f"{v} is out of range [{lo}, {hi}]")
        return v

    def flag(self, table: Mapping[str, Any], key: str, where: str, default: bool) -> bool:
        if key not in table:
            return default
        v = table[key]
        if not isinstance(v, bool):
            raise self.err(f"{where}.{key}", f"expected true or false, got {v!r}")
        return v

    def string(self, table: Mapping[str, Any], key: str, where: str, default: str | None,
               choices: tuple[str, ...] | None = None) -> str | None:
        name = f"{where}.{key}" if where else key
        if key not in table:
            return default
        v = table[key]
        if not isinstance(v, str):
            raise self.err(name, f"expected a string, got {type(v).__name__} {v!r}")
        if choices is not None and v not in choices:
            raise self.err(name, f"expected one of {', '.join(choices)}, got {v!r}")
        return v

    def triple(self, table: Mapping[str, Any], key: str, where: str,
               default: tuple[float, float, float] | None = None,
               lo: float = -math.inf, hi: float = math.inf) -> tuple[float, float, float]:
        name = f"{where}.{key}" if where else key
        if key not in table:
            if default is None:
                raise self.err(name, "missing (required)")
            return default
        v = table[key]
        if not isinstance(v, list) or len(v) != 3:
            raise self.err(name, f"expected 3 numbers, got {v!r}")
        out = []
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, int | float) or not math.isfinite(x):
                raise self.err(f"{name}[{i}]", f"expected a finite number, got {x!r}")
            if not lo <= float(x) <= hi:
                raise self.err(f"{name}[{i}]", f"{x} is out of range [{lo:g}, {hi:g}]")
            out.append(float(x))
        return (out[0], out[1], out[2])

    def dataclass_from(self, cls: Any, table: Mapping[str, Any], where: str, **fixed: Any) -> Any:
        """Build the frozen config ``cls`` from ``table``: each value must have the type of the
        field's default; ranges are checked by ``cls`` itself (its message names the key)."""
        kw: dict[str, Any] = dict(fixed)
        for f in fields(cls):
            if f.name not in table:
                continue
            v = table[f.name]
            want = type(f.default)
            name = f"{where}.{f.name}"
            if want is bool:
                if not isinstance(v, bool):
                    raise self.err(name, f"expected true or false, got {v!r}")
            elif want is int:
                if isinstance(v, bool) or not isinstance(v, int):
                    raise self.err(name, f"expected an integer, got {type(v).__name__} {v!r}")
            elif want is float:
                if isinstance(v, bool) or not isinstance(v, int | float):
                    raise self.err(name, f"expected a number, got {type(v).__name__} {v!r}")
                if not math.isfinite(v):
                    raise self.err(name, f"must be finite, got {v}")
                v = float(v)
            elif want is str and not isinstance(v, str):
                raise self.err(name, f"expected a string, got {type(v).__name__} {v!r}")
            kw[f.name] = v
        try:
            return cls(**kw)
        except ValueError as exc:
            msg = str(exc)
            if not msg.startswith(where):
                msg = f"{where}: {msg}"
            raise ScenarioError(f"{self.source}: {msg}") from None

    def array(self, data: Mapping[str, Any], key: str) -> list[dict[str, Any]]:
        if key not in data:
            return []
        v = data[key]
        if not isinstance(v, list) or not all(isinstance(x, dict) for x in v):
            raise self.err(key, f"expected an array of tables ([[{key}]])")
        return v


# ---------------------------------------------------------------------------- parsing

_TOP = ("name", "duration", "seed", "initial", "controller", "ftc", "sensors", "planner", "goal",
        "setpoint", "sine", "fault", "plant")
_CONTROLLER = ("mode", "torque_limit", "feedforward", "bumpless", "region_hysteresis",
               "anti_windup", "gains", "delay_cycles")
_FTC = tuple(f.name for f in fields(FtcConfig) if f.name != "dt")
_SENSORS = tuple(f.name for f in fields(SensorConfig) if f.name != "dt")
_JOINT_LIMIT = 2.0 * math.pi


def scenario_from_dict(data: Mapping[str, Any], source: str = "scenario") -> Scenario:
    """Validate a parsed scenario document (see the module docstring for the keys)."""
    c = _Ctx(source)
    if not isinstance(data, Mapping):
        raise ScenarioError(f"{source}: expected a table at the top level")
    c.known(data, _TOP, "")
    name = c.string(data, "name", "", Path(source).stem) or "scenario"
    duration = c.num(data, "duration", "", None, 0.0, MAX_DURATION, lo_open=True)
    if duration < DT:
        raise c.err("duration", f"{duration:g} s is shorter than one cycle ({DT:g} s)")
    seed = c.integer(data, "seed", "", 0, 0, 2**63 - 1)

    init = c.table(data.get("initial", {}), "initial")
    c.known(init, ("q", "qd"), "initial")
    q0 = c.triple(init, "q", "initial", (0.0, 0.0, 0.0), -math.pi, math.pi)
    qd0 = c.triple(init, "qd", "initial", (0.0, 0.0, 0.0), -4.0 * math.pi, 4.0 * math.pi)

    ct = c.table(data.get("controller", {}), "controller")
    c.known(ct, _CONTROLLER, "controller")
    mode = c.string(ct, "mode", "controller", "lpv-ftc", MODES) or "lpv-ftc"
    lim_raw = ct.get("torque_limit", FHA_MAX_TORQUE_NM)
    if isinstance(lim_raw, list):
        lim = c.triple(ct, "torque_limit", "controller", None, 0.0, 1e3)
        if min(lim) <= 0.0:
            raise c.err("controller.torque_limit", "must be > 0 N m")
    else:
        v = c.num(ct, "torque_limit", "controller", FHA_MAX_TORQUE_NM, 0.0, 1e3, lo_open=True)
        lim = (v, v, v)
    ipd = IpdConfig(torque_limit=lim, dt=DT,
                    bumpless=c.flag(ct, "bumpless", "controller", True),
                    region_hysteresis=c.num(ct, "region_hysteresis", "controller", 1e-3, 0.0,
                                            0.099),
                    anti_windup=c.flag(ct, "anti_windup", "controller", True))
    # Goal-driven motion tracks with the model feed-forward unless the scenario says not to.
    feedforward = c.flag(ct, "feedforward", "controller",
                         bool(data.get("goal")) and mode != "drive-pid")
    gains_path = c.string(ct, "gains", "controller", None)
    delay = ct.get("delay_cycles")
    if delay is not None:
        delay = c.integer(ct, "delay_cycles", "controller", 1, 0, 10)

    ft = c.table(data.get("ftc", {}), "ftc")
    c.known(ft, ("open_loop", *_FTC), "ftc")
    ftc = c.dataclass_from(FtcConfig, {k: v for k, v in ft.items() if k != "open_loop"}, "ftc",
                           dt=DT)
    open_loop = c.flag(ft, "open_loop", "ftc", False)
    if open_loop and mode != "lpv-ftc":
        raise c.err("ftc.open_loop", f"needs controller.mode = \"lpv-ftc\", got {mode!r}")
    cmode = mode if mode != "drive-pid" else "lpv"
    controller = ControllerConfig(mode=cmode, ipd=ipd, ftc=ftc, ftc_open_loop=open_loop,
                                  delay_cycles=delay)

    st = c.table(data.get("sensors", {}), "sensors")
    c.known(st, _SENSORS, "sensors")
    sensors = c.dataclass_from(SensorConfig, st, "sensors", dt=DT)

    setpoints = []
    for i, t in enumerate(c.array(data, "setpoint")):
        w = f"setpoint[{i}]"
        c.known(t, ("at", "q"), w)
        setpoints.append(Setpoint(c.num(t, "at", w, None, 0.0, duration),
                                  c.triple(t, "q", w, None, -_JOINT_LIMIT, _JOINT_LIMIT)))
    for i in range(1, len(setpoints)):
        if setpoints[i].at < setpoints[i - 1].at:
            raise c.err(f"setpoint[{i}].at", "setpoints must be in time order")

    sines = []
    for i, t in enumerate(c.array(data, "sine")):
        w = f"sine[{i}]"
        c.known(t, ("axis", "amplitude", "period", "start", "end", "phase"), w)
        axis = c.integer(t, "axis", w, 0, 1, 3)
        if "axis" not in t:
            raise c.err(f"{w}.axis", "missing (required)")
        start = c.num(t, "start", w, 0.0, 0.0, duration)
        end = c.num(t, "end", w, duration, start, math.inf)
        if end <= start:
            raise c.err(f"{w}.end", f"must be after start ({start:g} s), got {end:g}")
        sines.append(Sine(axis, c.num(t, "amplitude", w, None, -math.pi, math.pi),
                          c.num(t, "period", w, None, 2.0 * DT, 1e6, lo_open=True), start, end,
                          c.num(t, "phase", w, 0.0, -1e3, 1e3)))

    faults = []
    for i, t in enumerate(c.array(data, "fault")):
        w = f"fault[{i}]"
        c.known(t, ("axis", "sensor", "start", "end", "gain", "offset", "drift"), w)
        if "axis" not in t:
            raise c.err(f"{w}.axis", "missing (required)")
        if "sensor" not in t:
            raise c.err(f"{w}.sensor", "missing (required)")
        axis = c.integer(t, "axis", w, 0, 1, 3)
        sensor = c.string(t, "sensor", w, None, ("position", "velocity")) or "position"
        start = c.num(t, "start", w, None, 0.0, duration)
        end = c.num(t, "end", w, math.inf, -math.inf, math.inf) if "end" in t else math.inf
        if end <= start:
            raise c.err(f"{w}.end", f"must be after start ({start:g} s), got {end:g}")
        gain = c.num(t, "gain", w, 1.0, 0.05, 20.0)
        offset = c.num(t, "offset", w, 0.0, -100.0, 100.0)
        drift = c.num(t, "drift", w, 0.0, -100.0, 100.0)
        faults.append(SensorFault(axis, sensor, start, end, gain, offset, drift))

    goals = []
    planner_tbl = c.table(data.get("planner", {}), "planner")
    raw_goals = c.array(data, "goal")
    if raw_goals:
        from gimbal_rt.planner import PlannerConfig, validate_goal

        try:
            pcfg = PlannerConfig.from_mapping({"dt": DT, **planner_tbl}, "planner")
        except ValueError as exc:
            raise ScenarioError(f"{source}: {exc}") from None
        for i, t in enumerate(raw_goals):
            w = f"goal[{i}]"
            at = c.num(t, "at", w, None, 0.0, duration)
            rest = {k: v for k, v in t.items() if k != "at"}
            try:
                validate_goal(rest, pcfg)
            except ValueError as exc:
                raise ScenarioError(f"{source}: {w}.{exc}") from None
            goals.append(GoalEvent(at, rest))
        for i in range(1, len(goals)):
            if goals[i].at < goals[i - 1].at:
                raise c.err(f"goal[{i}].at", "goals must be in time order")
        if setpoints:
            raise c.err("setpoint", "a scenario drives the reference either with [[goal]] "
                        "(the planner) or with [[setpoint]] steps (bypassing it), not both")
    elif planner_tbl:
        raise c.err("planner", "given without any [[goal]]")
    if feedforward and setpoints:
        raise c.err("controller.feedforward", "needs a smooth reference ([[goal]] or "
                    "[[sine]]): with [[setpoint]] steps the weighted P term would kick")
    if feedforward and mode == "drive-pid":
        raise c.err("controller.feedforward", "not available with mode \"drive-pid\" (the "
                    "drives' cascade has no torque feed-forward input)")

    pt = c.table(data.get("plant", {}), "plant")
    c.known(pt, ("file",), "plant")
    plant_path = c.string(pt, "file", "plant", None)
    if "plant" in data and plant_path is None:
        raise c.err("plant.file", "missing (required in a [plant] table)")
    plant = None
    if plant_path is not None:
        pp = Path(plant_path)
        try:
            plant = load_params(pp if pp.is_absolute() else Path(source).parent / pp)
        except ParamsError as exc:
            raise c.err("plant.file", str(exc)) from None

    return Scenario(name=name, duration=duration, seed=seed, q0=q0, qd0=qd0, mode=mode,
                    controller=controller, sensors=sensors, feedforward=feedforward,
                    gains_path=gains_path, setpoints=tuple(setpoints), sines=tuple(sines),
                    faults=tuple(faults), goals=tuple(goals), planner=dict(planner_tbl),
                    source=source, plant=plant, plant_path=plant_path)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario TOML file."""
    return scenario_from_dict(read_toml(path, ScenarioError), str(path))


def with_plant(scenario: Scenario, path: str | Path | None) -> Scenario:
    """``scenario`` on the plant file ``path`` (``--plant``: over its ``[plant]``, if any);
    None: unchanged. ParamsError naming the file and key."""
    if path is None:
        return scenario
    return replace(scenario, plant=load_params(path), plant_path=str(path))
