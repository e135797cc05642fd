"""``gimbal-rt sim SCENARIO --out run.mcap``: a simulation with the MCAP sink on its cycle.

Owns :func:`run_scenario_logged`: gimbal_rt.sim's own wiring (``sim_hardware`` for every bus,
:class:`gimbal_rt.sim.runner.SimRunner`) with a :class:`McapSink` added to the cycle's sinks
and to the hardware's ``frame_tap``, and the metadata to re-run the scenario (its TOML text,
the model and the gains as run, ``position_mode``). It imports gimbal_rt.sim (hence the
emulated drives) only when called: it wires a simulation, as the ``sim`` command does. Must
not hold cycle logic.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from gimbal_rt.log.meta import sim_metadata
from gimbal_rt.log.sink import McapSink

__all__ = ["run_scenario_logged"]


def check_out(out: str | Path, option: str = "--out") -> Path:
    """The MCAP file ``option`` names, checked before anything runs."""
    p = Path(out)
    if p.suffix != ".mcap":
        raise ValueError(f"{option} {out}: expected a file ending in .mcap")
    if not p.parent.is_dir():
        raise ValueError(f"{option} {out}: no such directory {p.parent}")
    return p


def run_scenario_logged(scenario: Any, bus: Any = "embedded", interface: str | None = None,
                        channel: str | None = None, bitrate: int | None = None,
                        report: bool = False, hardware: Any = None, realtime: bool = False,
                        gains: Any = None, *, out: str | Path, record: bool = True,
                        mode: str = "process", params: Any = None,
                        params_path: str | None = None, **kwargs: Any) -> Any:
    """gimbal_rt.sim.runner.run_scenario with every cycle logged to ``out`` (the same
    arguments: every bus, "none" / "embedded" / "external", and mode "drive-pid", whose drives
    take position targets); the SimResult's summary gains ``log`` (files, dropped).
    ``params`` / ``gains``: the controller's model and gains, as for SimRunner, which decides
    them (None: the shipped ones); the metadata records what it decided, and
    ``params_path`` (the file ``params`` came from)."""
    from gimbal_rt.sim.runner import SimRunner, bus_kind, plant_hash, sim_hardware

    out = check_out(out)
    try:
        text = Path(scenario.source).read_text()
    except OSError as exc:
        raise ValueError(f"{scenario.source}: cannot read the scenario for the log's "
                         f"metadata ({exc.strerror or exc})") from None
    b = bus_kind(bus)
    own = hardware is None
    hw = hardware if hardware is not None else sim_hardware(
        scenario, bus, interface, channel, bitrate, report=report, realtime=realtime)
    try:
        where = (b if b != "external" and interface in (None, "virtual")
                 else f"{b} {interface}:{channel or ''}")
        # the runner decides model and gains once; the metadata records what it decided
        runner = SimRunner(scenario, gains=gains, params=params, record=record,
                           realtime=realtime, hardware=hw, **kwargs)
        md = sim_metadata(scenario, text, runner.gains, runner.params, hw, where, realtime,
                          params_path if params is not None else None)
        md["position_mode"] = json.dumps(bool(getattr(hw, "position_mode", False)))
        md["plant_hash"] = plant_hash(scenario, hw) or ""
        sink = McapSink(out, metadata=md, lossless=not realtime, mode=mode)
        runner.extra_sinks.append(sink)
        try:
            if hasattr(hw, "frame_tap"):
                hw.frame_tap = sink.frame_tap
            result = runner.run()
        finally:
            if hasattr(hw, "frame_tap"):
                hw.frame_tap = None
            sink.close()
    finally:
        if own:
            hw.close()
    result.summary["log"] = {"files": sink.files,
                             "dropped": sink.stats["dropped"] if sink.stats else None}
    return result
